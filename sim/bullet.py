"""PyBullet, imported once without its banner.

``import pybullet`` prints ``pybullet build time: …`` from C straight to file descriptor 2, before any
command has said a word: in a CLI's output and in every sim_node line of ``nac-loop``. The banner is
sent to /dev/null while the module loads; everything else PyBullet prints later still shows.
"""
from __future__ import annotations

import ctypes
import os
import sys


def _flush_c_streams() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to ask: the banner may show, nothing else changes
        pass


def _import_quietly():
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
            import pybullet
            _flush_c_streams()  # nothing of it left in a C buffer for later
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return pybullet


p = _import_quietly()
