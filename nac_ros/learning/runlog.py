"""Run logs: ``metrics.csv`` (long format) and TensorBoard, with CleanRL-style names
(``charts/episodic_return``, ``charts/eval_return``, ``losses/td_loss``, ``charts/SPS`` ...)."""
from __future__ import annotations

import csv
import time
from pathlib import Path

CSV_FIELDS = ("phase", "update", "env_step", "name", "value", "wall_time")


class RunLogger:
    """Appends ``(phase, update, env_step, name, value, wall_time)`` rows; ``out_dir=None`` logs nothing
    to disk but still keeps the rows in memory (``rows``) for tests and callers."""

    def __init__(self, out_dir: str | Path | None, tensorboard: bool = True):
        self.rows: list[dict] = []
        self._csv = None
        self._writer = None
        self._tb = None
        if out_dir is None:
            return
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        path = out / "metrics.csv"
        new = not path.exists()
        self._csv = path.open("a", newline="")
        self._writer = csv.DictWriter(self._csv, fieldnames=CSV_FIELDS)
        if new:
            self._writer.writeheader()
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter  # imported lazily: tensorboard is slow to import

            self._tb = SummaryWriter(str(out / "tb"))

    def log(self, phase: str, update: int, env_step: int, name: str, value: float) -> None:
        row = {"phase": phase, "update": int(update), "env_step": int(env_step), "name": name,
               "value": float(value), "wall_time": round(time.time(), 3)}
        self.rows.append(row)
        if self._writer is not None:
            self._writer.writerow(row)
        if self._tb is not None:
            # online charts are indexed by environment steps, pretraining by updates
            self._tb.add_scalar(name, float(value), env_step if phase == "online" else update)

    def flush(self) -> None:
        if self._csv is not None:
            self._csv.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        self.flush()
        if self._csv is not None:
            self._csv.close()
            self._csv = None
        if self._tb is not None:
            self._tb.close()
            self._tb = None


def truncate_csv(path: str | Path, update: int, env_step: int) -> None:
    """Drop rows logged after a checkpoint at ``(update, env_step)`` (they are redone on resume)."""
    p = Path(path)
    if not p.exists():
        return
    with p.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["update"]) <= update and int(r["env_step"]) <= env_step]
    with p.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)


def read_csv(path: str | Path) -> list[dict]:
    with Path(path).open(newline="") as f:
        return [dict(r, update=int(r["update"]), env_step=int(r["env_step"]), value=float(r["value"]))
                for r in csv.DictReader(f)]
