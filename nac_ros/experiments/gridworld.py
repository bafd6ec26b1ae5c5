"""The toy-Minecraft experiment (paper sec. 5.4), run by ``nac-gridworld`` and by nac-repro's minecraft cell.

Tabular NAC and DQfD learn from demonstrations of the long path, then finetune in the grid; the
greedy path after each phase is printed as a table over seeds, and written with a PNG chart, the
per-run configs and logs under ``--out``. Expected (paper): both follow the long path from the demos;
after finetuning NAC takes the short path and DQfD keeps the long one (docs/LEARNING.md explains the
grid world's alpha, gamma, reward and time limit).
"""
from __future__ import annotations

import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from nac_ros.learning.config import gridworld_config
from nac_ros.learning.evaluate import evaluate
from nac_ros.learning.learner import Learner
from nac_ros.learning.replay import ReplayBuffer
from nac_ros.experiments.figures import pyplot, save
from sim import gridworld as G

GOAL_REWARD = 1.0  # the paper's reward: 1 at the goal, 0 otherwise
MAX_STEPS = 20  # time limit (truncation); the long path takes 12 steps, the short one 6
N_DEMO_EPISODES = 5


@dataclass
class PhaseResult:
    success: bool
    length: int  # greedy episode length (the path length when it succeeds)
    route: str  # "short", "long", "other" (reached the goal another way) or "fail"


@dataclass
class RunResult:
    method: str
    seed: int
    demos_only: PhaseResult
    finetuned: PhaseResult
    seconds: float


def _route(success: bool, length: int, short: int, long: int) -> str:
    if not success:
        return "fail"
    return "short" if length == short else "long" if length == long else "other"


def demo_buffer(env: G.GridWorldEnv, n_episodes: int = N_DEMO_EPISODES, seed: int = 0) -> ReplayBuffer:
    episodes = G.record_demonstrations(env, G.PathDemonstrator(env.grid), n_episodes, seed=seed)
    return ReplayBuffer.from_episodes(episodes, (), np.int64, is_demo=True)


def run_one(grid: G.GridMap, method: str, seed: int, out_dir: Path | None, **cfg_overrides) -> RunResult:
    """Pretrain then finetune one method for one seed; the greedy route after each phase."""
    torch.set_num_threads(1)  # tiny tables: threads only add overhead
    t0 = time.perf_counter()
    env = G.GridWorldEnv(grid, goal_reward=GOAL_REWARD, max_steps=MAX_STEPS)
    short, long = path_lengths(grid)
    cfg = gridworld_config(method, seed=seed, **cfg_overrides)
    run_dir = None if out_dir is None else out_dir / method / f"seed{seed}"
    lrn = Learner(cfg, env.observation_space, env.action_space.n, out_dir=run_dir)
    lrn.fit(demo_buffer(env))
    phases = []
    for phase in ("demos", "finetuned"):
        if phase == "finetuned":
            lrn.fit_online(env)
        ev = evaluate(lrn.q_net, env, 1, seed=seed)  # deterministic world + greedy: one episode says it all
        ok, length = bool(ev.successes[0]), ev.lengths[0]
        phases.append(PhaseResult(ok, length, _route(ok, length, short, long)))
    lrn.close()
    return RunResult(method, seed, phases[0], phases[1], time.perf_counter() - t0)


def run_experiment(grid: G.GridMap, seeds: list[int], out_dir: Path | None, methods=("nac", "dqfd"),
                   jobs: int = 1, **cfg_overrides) -> list[RunResult]:
    """Every (method, seed) run, in ``jobs`` processes (results do not depend on ``jobs``)."""
    tasks = [(method, seed) for method in methods for seed in seeds]
    if jobs <= 1:
        return [run_one(grid, m, s, out_dir, **cfg_overrides) for m, s in tasks]
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_one, grid, m, s, out_dir, **cfg_overrides) for m, s in tasks]
        return [f.result() for f in futures]


def format_table(results: list[RunResult]) -> str:
    lines = [f"{'method':<7} {'seed':>4}   {'demos only':<18} {'after finetuning':<18}",
             f"{'':<7} {'':>4}   {'route (length)':<18} {'route (length)':<18}"]
    for r in results:
        d, f = r.demos_only, r.finetuned
        lines.append(f"{r.method:<7} {r.seed:>4}   {f'{d.route} ({d.length})':<18} {f'{f.route} ({f.length})':<18}")
    lines.append("")
    lines.append(f"{'method':<7} {'phase':<11} {'success':>8} {'short':>6} {'long':>6} {'mean length':>12}")
    for row in phase_summary(results):
        lines.append(f"{row['method']:<7} {row['phase']:<11} {row['success']:>5}/{row['runs']:<2} "
                     f"{row['short']:>6} {row['long']:>6} {row['mean_length']:>12.1f}")
    return "\n".join(lines)


PHASES = (("demos only", "demos_only"), ("finetuned", "finetuned"))


def phase_summary(results: list[RunResult]) -> list[dict]:
    """Per method and phase: runs, successes, short / long routes and the mean greedy length."""
    rows = []
    for method in dict.fromkeys(r.method for r in results):
        rs = [r for r in results if r.method == method]
        for label, key in PHASES:
            ph = [getattr(r, key) for r in rs]
            rows.append({"method": method, "phase": label, "runs": len(ph), "success": sum(p.success for p in ph),
                         "short": sum(p.route == "short" for p in ph), "long": sum(p.route == "long" for p in ph),
                         "mean_length": float(np.mean([p.length for p in ph]))})
    return rows


def load_results(data: dict) -> list[RunResult]:
    """The runs of a results.json written by main()."""
    return [RunResult(r["method"], r["seed"], PhaseResult(**r["demos_only"]), PhaseResult(**r["finetuned"]),
                      r["seconds"]) for r in data["results"]]


def plot(results: list[RunResult], path: Path, short: int, long: int) -> None:
    plt = pyplot()
    methods = list(dict.fromkeys(r.method for r in results))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    width = 0.35
    for i, (label, key) in enumerate((("demos only", "demos_only"), ("after finetuning", "finetuned"))):
        means = [np.mean([getattr(r, key).length for r in results if r.method == m]) for m in methods]
        ax.bar(np.arange(len(methods)) + (i - 0.5) * width, means, width, label=label)
    ax.axhline(short, color="k", ls=":", lw=1)
    ax.axhline(long, color="k", ls="--", lw=1)
    ax.text(len(methods) - 0.6, short, "short path", va="bottom", ha="right", fontsize=8)
    ax.text(len(methods) - 0.6, long, "long path (demos)", va="bottom", ha="right", fontsize=8)
    ax.set_xticks(np.arange(len(methods)), [m.upper() for m in methods])
    ax.set_ylabel(f"greedy episode length (time limit {MAX_STEPS})")
    ax.set_title(f"Toy Minecraft, {len({r.seed for r in results})} seeds")
    ax.legend(loc="lower left", fontsize=8)
    ax.set_ylim(0, MAX_STEPS)
    save(fig, path, dpi=120)


def path_lengths(grid: G.GridMap) -> tuple[int, int]:
    """(shortest path, demonstrated long path) in steps."""
    return len(G.shortest_path(grid)) - 1, len(G.PathDemonstrator(grid).path) - 1


def write_results(grid: G.GridMap, results: list[RunResult], out: Path, cfg_overrides: dict) -> str:
    """results.txt, results.json (map, settings, every run) and gridworld.png in ``out``; returns the table."""
    table = format_table(results)
    short, long = path_lengths(grid)
    (out / "results.txt").write_text(grid.text + "\n\n" + table + "\n")
    (out / "results.json").write_text(json.dumps({
        "map": grid.text, "goal_reward": GOAL_REWARD, "max_steps": MAX_STEPS, "n_demo_episodes": N_DEMO_EPISODES,
        "short_path": short, "long_path": long, "config": {m: gridworld_config(m, **cfg_overrides).to_dict()
                                                           for m in ("nac", "dqfd")},
        "results": [asdict(r) for r in results]}, indent=2) + "\n")
    plot(results, out / "gridworld.png", short, long)
    return table
