"""Checkpoints: atomic writes, ``weights_only=True`` loads, and RNG state that survives both.

A checkpoint is a plain dict of tensors / state_dicts / ints / floats / strings / lists / dicts
(the learner decides the keys: network, optimizer, step counters, ``rng_state(...)``). It is written
with ``torch.save`` to a temporary file in the target directory, fsynced and renamed over the old
file (``os.replace``), so a crash mid-write leaves the previous checkpoint intact, and read back with
``torch.load(weights_only=True)`` — no arbitrary pickled objects.

The replay buffer is saved separately (``ReplayBuffer.save``, an .npz) because it can be gigabytes.

Untrusted files. What a user passes as a checkpoint is sniffed before torch sees it
(:func:`checkpoint_problem`: a folder, JSON, CSV, a replay .npz, an exported model get one line
saying what to pass instead), and torch's refusal of a pickled object is never passed on (its text
advises ``weights_only=False``). A file a checkpoint names (its replay) is confined to the
checkpoint's folder (:func:`run_file`).
"""
from __future__ import annotations

import os
import pickle
import random
import re
import tempfile
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np

if TYPE_CHECKING:
    import torch


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated, corrupt or not a checkpoint dict."""


def save_checkpoint(path, state: dict) -> None:
    """Write ``state`` to ``path`` atomically (tmp file in the same dir + fsync + ``os.replace``)."""
    import torch  # here, not at import: checkpoint_problem serves nac-loop / nac-export without torch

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


# What a user passes where a checkpoint belongs, and what to pass instead (checkpoint_problem).
RUN_FILES = ("policy.pt", "checkpoint.pt")  # a nac-train run's checkpoints: the policy, the learner's
_ZIP_MAGIC, _PICKLE_MAGIC = b"PK\x03\x04", b"\x80"
_MAX_SNIFF = 4096


def _suggest(folder: Path) -> str:
    """What to pass instead of a file in (or the folder) ``folder``: the run's policy.pt if it has one."""
    found = [folder / name for name in RUN_FILES if (folder / name).is_file()]
    return f"pass {found[0]}" if found else "pass the policy.pt of a nac-train run"


def checkpoint_problem(path) -> str | None:
    """Why ``path`` is not a checkpoint file, as one line that names it and says what to pass instead
    (a folder, JSON, CSV, a replay .npz, an exported model, an empty file), or None if it may be one
    (torch then decides). Reads at most a few kB and the zip directory; never unpickles anything."""
    path = Path(path)
    if path.is_dir():
        found = [path / name for name in RUN_FILES if (path / name).is_file()]
        if found:
            return f"{path} is a folder, not a checkpoint: pass {found[0]}"
        return (f"{path} is a folder, not a checkpoint, and holds no {' or '.join(RUN_FILES)}: pass the "
                f"policy.pt of a nac-train run")
    if not path.exists():
        return f"checkpoint file {path} does not exist"
    if not path.is_file():
        return f"{path} is not a regular file: pass the policy.pt of a nac-train run"
    try:
        with path.open("rb") as f:
            head = f.read(_MAX_SNIFF)
    except OSError as exc:
        return f"checkpoint file {path} cannot be read: {exc.strerror}"
    kind = _not_a_checkpoint(path, head)
    return None if kind is None else f"{path} is {kind}, not a checkpoint: {_suggest(path.parent)}"


def _not_a_checkpoint(path: Path, head: bytes) -> str | None:
    """What kind of file ``head`` (its first bytes) shows that is not a torch checkpoint, or None."""
    if not head:
        return "empty (0 bytes; a write that never finished?)"
    if path.suffix == ".onnx":
        return "an exported ONNX model (policy_node drives it, nac-export made it)"
    if head.startswith(_ZIP_MAGIC):
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError, ValueError):
            return None  # a damaged checkpoint, perhaps: torch's message says how
        if any(n.endswith(".npy") for n in names):
            return "a numpy archive (.npz: a replay file?)"
        if any(n.endswith("/constants.pkl") or "/code/" in n for n in names):
            return "a TorchScript export (nac-export made it)"
        if not any(n.endswith("/data.pkl") for n in names):
            return "a zip archive that is no PyTorch file"
        return None
    if head.startswith(_PICKLE_MAGIC):
        return None  # torch's legacy format: torch reads it (weights only)
    text = head.lstrip()
    if text[:1] in (b"{", b"["):
        return "JSON"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 4:  # not merely a character cut at the sniffed length
            return "neither a PyTorch file nor text"
    return "a text file" + (f" ({path.suffix[1:].upper()})" if path.suffix else "")


def load_checkpoint(path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (``torch.load(weights_only=True)``).

    Raises :class:`CheckpointError` as one line naming the file: missing, a folder or another kind of
    file (:func:`checkpoint_problem`: what to pass instead), truncated or corrupt, or holding pickled
    objects other than tensors and plain data (refused unrun; torch's own message would advise
    loading it unsafely).
    """
    import torch

    path = Path(path)
    problem = checkpoint_problem(path)
    if problem:
        raise CheckpointError(problem)
    try:
        with warnings.catch_warnings():  # torch warns about a legacy pickle before refusing it: our error says it
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:  # torch's text suggests weights_only=False: never passed on
        found = re.search(r"unsupported global:? (?:GLOBAL )?([\w.]{1,200})", str(e), re.IGNORECASE)
        if found is None:  # an opcode the weights-only unpickler does not take: not what torch.save writes
            raise CheckpointError(f"checkpoint file {path} is truncated or corrupt: its data is no tensors and "
                                  f"plain data") from e
        raise CheckpointError(f"checkpoint file {path} holds pickled objects a nac_ros checkpoint never contains "
                              f"({found.group(1)}; only tensors and plain data are loaded); refused, nothing in it "
                              f"was run") from e
    except Exception as e:  # truncated zip, bad magic, ...
        raise CheckpointError(f"checkpoint file {path} is truncated or corrupt: {one_line(e)}") from e
    if not isinstance(state, dict):
        raise CheckpointError(f"checkpoint file {path} holds a {type(state).__name__}, expected a dict")
    return state


def run_file(run, name, what: str, pattern: str) -> Path:
    """The file ``name`` that a checkpoint in folder ``run`` names (e.g. its replay file), confined to
    that folder: a plain file name matching ``pattern`` (a regular expression), not a link, lying in
    ``run`` itself. Anything else (``../../etc/hostname``, an absolute path, a symlink out) is a
    :class:`CheckpointError`: a checkpoint must not make its reader touch other files."""
    run = Path(run)
    if not isinstance(name, str) or len(name) > 255 or not re.fullmatch(pattern, name):
        raise CheckpointError(f"{run / 'checkpoint.pt'}: its {what} {str(name)[:80]!r} is not a file name of the "
                              f"form the learner writes ({pattern}); refused")
    path = run / name
    if path.is_symlink() or (path.exists() and path.resolve().parent != run.resolve()):
        raise CheckpointError(f"{run / 'checkpoint.pt'}: its {what} {path} is a link out of the run folder; refused")
    return path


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
    import torch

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
    import torch

    np_rng.bit_generator.state = np_state
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss_next"]))
