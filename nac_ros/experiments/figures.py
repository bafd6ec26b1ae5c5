"""Figures as matplotlib PNGs: the one place that sets matplotlib up (headless, files only), and the
figures of nac-train and nac-sim-demo. The experiment report and the grid world draw their own
figures through :func:`pyplot`."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.track import Track


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed); imported on first use, as
    matplotlib is slow to import and most commands draw nothing."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: str | Path, dpi: int = 110) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)


def plot_learning_curve(metrics: list[dict], pretrain_updates: int, demo_return: float, title: str, path: Path) -> None:
    """nac-train's curve: greedy evaluations over updates on the demonstrations, then environment steps."""
    plt = pyplot()
    rows = [r for r in metrics if r["name"] == "charts/eval_return"]
    x = [r["update"] if r["phase"] == "pretrain" else pretrain_updates + r["env_step"] for r in rows]
    half = {(r["phase"], r["update"], r["env_step"]): r["value"] for r in metrics if r["name"] == "charts/eval_return_ci95"}
    err = [half.get((r["phase"], r["update"], r["env_step"]), float("nan")) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.errorbar(x, [r["value"] for r in rows], yerr=np.nan_to_num(err), marker="o", capsize=3,
                label="greedy evaluation (mean return, 95 % interval)")
    online = [r for r in metrics if r["name"] == "charts/episodic_return" and r["phase"] == "online"]
    if online:
        ax.plot([pretrain_updates + r["env_step"] for r in online], [r["value"] for r in online], ".", alpha=0.4,
                label="fine-tuning episodes")
    ax.axvline(pretrain_updates, color="k", lw=1, ls="--", label="fine-tuning starts")
    ax.axhline(demo_return, color="tab:green", lw=1, ls=":", label="demonstrations (mean return)")
    ax.set_xlabel("updates on demonstrations, then environment steps")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.legend(fontsize=8)
    save(fig, path, dpi=110)


def plot_topdown(track: Track, trajectories: dict[str, list], path: str | Path) -> None:
    """The track from above (walls, lane markings, obstacles) with driven trajectories."""
    plt = pyplot()
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(10, 5.2))
    s = np.linspace(0, track.length, 400)
    lines = ((track.wall_offset, "k", "-", 1.5), (-track.wall_offset, "k", "-", 1.5),  # walls
             (track.config.lane_width, "0.5", "-", 0.8), (-track.config.lane_width, "0.5", "-", 0.8),  # edges
             (0.0, "0.6", "--", 0.8))  # lane divider
    for d, colour, ls, lw in lines:
        pts = np.array([track.pose_at(si, d)[:2] for si in s] + [track.pose_at(0.0, d)[:2]])
        ax.plot(pts[:, 0], pts[:, 1], color=colour, ls=ls, lw=lw)
    for ob in track.obstacles:
        ax.add_patch(Polygon(ob.corners(), closed=True, color="tab:orange"))
    for label, poses in trajectories.items():
        xy = np.array([q[:2] for q in poses])
        ax.plot(xy[:, 0], xy[:, 1], lw=1.2, label=label)
    ax.plot([0, 0], [-track.config.radius - track.config.lane_width, -track.config.radius + track.config.lane_width],
            "r-", lw=2, label="start line")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"track seed {track.config.seed}: {track.length:.1f} m lap, {len(track.obstacles)} obstacles")
    ax.legend(loc="center", fontsize=8)
    save(fig, path, dpi=110)


def save_frames(frames: list[np.ndarray], steps: list[int], path: str | Path) -> None:
    """A strip of camera frames, each titled with its time at 5 Hz."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(frames), figsize=(1.6 * len(frames), 2.0))
    for ax, img, k in zip(np.atleast_1d(axes), frames, steps):
        ax.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        ax.set_title(f"t={k * 0.2:.1f}s", fontsize=8)
        ax.axis("off")
    save(fig, path, dpi=120)
