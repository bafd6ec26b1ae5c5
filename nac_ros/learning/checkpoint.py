"""Checkpoints: atomic writes, ``weights_only=True`` loads, and RNG state that survives both.

A checkpoint is a plain dict of tensors / state_dicts / ints / floats / strings / lists / dicts
(the learner decides the keys: network, optimizer, step counters, ``rng_state(...)``). It is written
with ``torch.save`` to a temporary file in the target directory, fsynced and renamed over the old
file (``os.replace``), so a crash mid-write leaves the previous checkpoint intact, and read back with
``torch.load(weights_only=True)`` — no arbitrary pickled objects.

The replay buffer is saved separately (``ReplayBuffer.save``, an .npz) because it can be gigabytes.
"""
from __future__ import annotations

import os
import random
import tempfile
import warnings
from pathlib import Path
from collections.abc import Callable
from typing import Any, BinaryIO

import numpy as np
import torch


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated, corrupt or not a checkpoint dict."""


def save_checkpoint(path, state: dict) -> None:
    """Write ``state`` to ``path`` atomically (tmp file in the same dir + fsync + ``os.replace``)."""
    if not isinstance(state, dict):
        raise ValueError(f"state must be a dict, got {type(state).__name__}")
    atomic_write(path, lambda f: torch.save(state, f))


def atomic_write(path, write: Callable[[BinaryIO], None]) -> None:
    """Write a file so that a crash leaves either the old file or the complete new one: ``write``
    fills a temporary file in the same folder, which is fsynced and renamed over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)  # make the rename itself durable


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (torch's run to pages: the first line and how many follow)."""
    lines = [line.strip() for line in str(exc).strip().splitlines() if line.strip()] or [type(exc).__name__]
    return lines[0] + (f" (and {len(lines) - 1} more lines)" if len(lines) > 1 else "")


def load_checkpoint(path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (``torch.load(weights_only=True)``).

    Raises :class:`CheckpointError` naming the file if it is missing, truncated or corrupt.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} does not exist")
    try:
        with warnings.catch_warnings():  # torch warns about a legacy pickle before refusing it: our error says it
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, bad magic, disallowed pickled global, ...
        raise CheckpointError(f"checkpoint file {path} is truncated or corrupt "
                              f"(or holds objects weights_only=True refuses): {one_line(e)}") from e
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint file {path} holds a {type(state).__name__}, expected a dict")
    return state


# ---------------------------------------------------------------- RNG state


def _plain(x: Any) -> Any:
    """numpy arrays/scalars inside a bit-generator state → plain lists/ints (weights_only-safe)."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return {"__ndarray__": x.tolist(), "dtype": x.dtype.str}
    if isinstance(x, np.generic):
        return x.item()
    return x


def _unplain(x: Any) -> Any:
    if isinstance(x, dict):
        if "__ndarray__" in x:
            return np.asarray(x["__ndarray__"], dtype=np.dtype(x["dtype"]))
        return {k: _unplain(v) for k, v in x.items()}
    return x


def rng_state(np_rng: np.random.Generator) -> dict:
    """State of ``np_rng``, torch's CPU generator and Python's ``random``, as plain ints/lists/tensors."""
    if not isinstance(np_rng, np.random.Generator):
        raise ValueError(f"np_rng must be a numpy.random.Generator, got {type(np_rng).__name__}")
    version, internal, gauss_next = random.getstate()
    return {
        "numpy": _plain(np_rng.bit_generator.state),
        "torch": torch.get_rng_state(),
        "python": {"version": version, "internal": list(internal), "gauss_next": gauss_next},
    }


def set_rng_state(np_rng: np.random.Generator, state: dict) -> None:
    """Restore what :func:`rng_state` captured (``np_rng`` must use the same bit generator)."""
    if not isinstance(np_rng, np.random.Generator):
        raise ValueError(f"np_rng must be a numpy.random.Generator, got {type(np_rng).__name__}")
    missing = {"numpy", "torch", "python"} - set(state)
    if missing:
        raise ValueError(f"rng state lacks {sorted(missing)}")
    np_state = _unplain(state["numpy"])
    want = type(np_rng.bit_generator).__name__
    if np_state.get("bit_generator") != want:
        raise ValueError(f"rng state is for bit generator {np_state.get('bit_generator')!r}, "
                         f"np_rng uses {want!r}")
    np_rng.bit_generator.state = np_state
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss_next"]))
