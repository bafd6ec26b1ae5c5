"""Fine-tuning over ROS against in-process fine-tuning: the same pretrained run, seed and budget, once with
``Learner.fit_online`` on an in-process env and once as policy_node ``learn:=true`` driving the lock-step
sim_node (separate processes, DDS on loopback); episodic returns side by side in a figure, environment
steps per second of both (target: ROS >= 0.7x in-process).

Each observation kind: ``nac-train --online-steps 0`` pretrains NAC on bags/demo_mixed (the track of
sim_node's seed 0, time limit 200); ``start_run`` (nac_ros/learning/online.py) copies that checkpoint
into two runs with a budget of ``--steps`` environment steps each; one fine-tunes in-process (one env,
the single-env loop of nac-train), the other over ROS. Steps per second are counted from the episode
rows of each run's metrics.csv after ``learning_starts`` (updates running), the same way for both. The
pair runs ``--rounds`` times, one after the other in each round (a loaded machine slows both alike,
roughly); the figure shows round 1, the table every round's steps/s and the median ratio.

    nice .venv/bin/python bench/bench_learn_ros.py                       # state and pixels
    nice .venv/bin/python bench/bench_learn_ros.py --obs state --state-steps 3000
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags" / "demo_mixed"  # recorded on TrackConfig(seed=0), time limit 200, lane reward


def pretrain(out: Path, obs: str, updates: int, seed: int) -> None:
    subprocess.run([sys.executable, "-m", "nac_ros.cli.train", "--bag", str(BAG), "--obs", obs, "--pretrain-steps",
                    str(updates), "--online-steps", "0", "--eval-interval", "0", "--eval-episodes", "1",
                    "--no-progress", "--seed", str(seed), "--out", str(out), "--set", "num_envs=1",
                    "--set", "tensorboard=false"], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def episode_rows(run: Path) -> list[dict]:
    from nac_ros.learning.runlog import read_csv

    return [r for r in read_csv(run / "metrics.csv") if r["name"] == "charts/episodic_return" and r["phase"] == "online"]


def steps_per_second(rows: list[dict], learning_starts: int) -> float:
    """Environment steps per wall second between the first and last episode end after learning_starts."""
    rows = [r for r in rows if r["env_step"] >= learning_starts]
    if len(rows) < 2:
        return float("nan")
    return (rows[-1]["env_step"] - rows[0]["env_step"]) / max(float(rows[-1]["wall_time"]) - float(rows[0]["wall_time"]), 1e-9)


def in_process(source: Path, out: Path, steps: int, obs: str) -> tuple[float, int]:
    from nac_ros.learning.online import start_run
    from sim.env import TrackEnv
    from sim.track import TrackConfig

    learner, _ = start_run(source, out, steps)
    env = TrackEnv(obs_mode=obs, track_config=TrackConfig(seed=0), reward="lane", time_limit=200)
    t0 = time.perf_counter()
    try:
        learner.fit_online(env)
    finally:
        env.close()
        learner.close()
    return time.perf_counter() - t0, learner.cfg.learning_starts


def start_node(name: str, params: list[str], env: dict, log: Path) -> subprocess.Popen:
    """``python -m nac_ros.nodes.<name> --ros-args -p k:=v ...`` with its output in ``log``."""
    args = [sys.executable, "-m", f"nac_ros.nodes.{name}", "--ros-args"] + [x for p in params for x in ("-p", p)]
    return subprocess.Popen(args, env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT, cwd=ROOT)


def stop_nodes(procs: list[subprocess.Popen]) -> None:
    """Ctrl-C each node, newest first; kill one that has not exited within 60 s."""
    for p in reversed(procs):
        p.send_signal(signal.SIGINT)
        try:
            p.wait(60)
        except subprocess.TimeoutExpired:
            p.kill()


def over_ros(source: Path, out: Path, steps: int, env: dict, logs: Path, timeout_s: float) -> float:
    """sim_node (lock-step) + policy_node learn:=true until the budget is spent; wall seconds."""
    procs = [start_node("sim_node", ["mode:=lockstep", "seed:=0", "time_limit:=200", "reward:=lane"], env,
                        logs / "sim_node.log")]
    t0 = time.perf_counter()
    try:
        procs.append(start_node("policy_node", [f"checkpoint:={source / 'policy.pt'}", "learn:=true",
                                                f"learn_dir:={out}", f"learn_steps:={steps}"], env,
                                logs / "policy_node.log"))
        log = logs / "policy_node.log"
        deadline = time.monotonic() + timeout_s
        while b"environment steps reached" not in (log.read_bytes() if log.exists() else b""):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                raise RuntimeError(f"the ROS run did not finish; see {logs}")
            time.sleep(0.2)
        return time.perf_counter() - t0
    finally:
        stop_nodes(procs)


COUNT_STEPS = r"""
import sys, time, rclpy
from std_msgs.msg import String
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("count_steps"); got = []
node.create_subscription(String, topics.EPISODE_STEP.name, lambda m: got.append(time.monotonic()),
                         profile(topics.EPISODE_STEP))
n, end = int(sys.argv[1]), time.monotonic() + float(sys.argv[2])
while len(got) < n and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
got = got[len(got) // 5:]  # after the start-up
print((len(got) - 1) / (got[-1] - got[0]) if len(got) > 2 else float("nan"))
"""


def bare_loop(source: Path, steps: int, env: dict, logs: Path) -> float:
    """Steps/s of the same lock-step loop without learning (policy_node sampling π_Q, no updates)."""
    procs = [start_node(name, params, env, logs / f"bare_{name}.log")
             for name, params in (("sim_node", ["mode:=lockstep", "seed:=0", "time_limit:=200"]),
                                  ("policy_node", [f"checkpoint:={source / 'policy.pt'}", "sample:=true"]))]
    try:
        out = subprocess.run([sys.executable, "-c", COUNT_STEPS, str(steps), "600"], env=env, capture_output=True,
                             text=True, cwd=ROOT)
        return float(out.stdout.strip() or "nan")
    finally:
        stop_nodes(procs)


def rolling(values: list[float], k: int = 5) -> np.ndarray:
    v = np.asarray(values, dtype=float)
    return np.array([v[max(0, i - k + 1): i + 1].mean() for i in range(len(v))])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--obs", default="state,pixels")
    p.add_argument("--state-steps", type=int, default=3000)
    p.add_argument("--pixel-steps", type=int, default=500)
    p.add_argument("--state-pretrain", type=int, default=2000)
    p.add_argument("--pixel-pretrain", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--state-rounds", type=int, default=3)
    p.add_argument("--pixel-rounds", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="keep the runs and write the figure here "
                                                         "(default: a temporary folder; the figure in docs/results)")
    p.add_argument("--figure", type=Path, default=ROOT / "docs" / "results" / "learn_over_ros.png")
    args = p.parse_args()
    sys.path.insert(0, str(ROOT / "test"))
    from rosgraph import lease_domain

    lease = lease_domain()
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(lease.domain_id),
               PYTHONUNBUFFERED="1")
    kinds = [k for k in args.obs.split(",") if k]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        base = args.out or Path(tmp)
        for obs in kinds:
            steps = args.state_steps if obs == "state" else args.pixel_steps
            folder = base / obs
            folder.mkdir(parents=True, exist_ok=True)
            print(f"{obs}: pretraining ({args.state_pretrain if obs == 'state' else args.pixel_pretrain} updates)",
                  flush=True)
            pretrain(folder / "pretrained", obs, args.state_pretrain if obs == "state" else args.pixel_pretrain,
                     args.seed)
            rounds = args.state_rounds if obs == "state" else args.pixel_rounds
            r = results[obs] = dict(steps=steps, sps_in=[], sps_ros=[], sps_bare=[])
            for k in range(rounds):
                print(f"{obs}, round {k + 1}/{rounds}: fine-tuning {steps} steps in-process, then over ROS", flush=True)
                wall_in, starts = in_process(folder / "pretrained", folder / f"in_process{k}", steps, obs)
                over_ros(folder / "pretrained", folder / f"ros{k}", steps, env, folder, timeout_s=max(600.0, 20 * wall_in))
                rows_in, rows_ros = episode_rows(folder / f"in_process{k}"), episode_rows(folder / f"ros{k}")
                r["sps_in"].append(steps_per_second(rows_in, starts))
                r["sps_ros"].append(steps_per_second(rows_ros, starts))
                r["sps_bare"].append(bare_loop(folder / "pretrained", min(steps, 1000), env, folder))
                print(f"  steps/s in-process {r['sps_in'][-1]:.1f}, over ROS {r['sps_ros'][-1]:.1f} "
                      f"(ratio {r['sps_ros'][-1] / r['sps_in'][-1]:.2f}); the ROS loop without learning "
                      f"{r['sps_bare'][-1]:.1f}", flush=True)
                if k == 0:
                    r.update(starts=starts, rows_in=rows_in, rows_ros=rows_ros)
    lease.release()
    plot_runs(results, kinds, args.seed, args.figure)
    print_table(results, kinds, args.seed, args.figure)


def plot_runs(results: dict, kinds: list[str], seed: int, figure: Path) -> None:
    """Episodic return against environment step, in-process and over ROS, one panel per observation kind."""
    from nac_ros.experiments.figures import pyplot, save

    plt = pyplot()
    fig, axes = plt.subplots(1, len(kinds), figsize=(6.5 * len(kinds), 4), squeeze=False)
    for ax, obs in zip(axes[0], kinds):
        r = results[obs]
        for rows, label, colour in ((r["rows_in"], "in-process (fit_online)", "tab:blue"),
                                    (r["rows_ros"], "over ROS (sim_node + policy_node learn:=true)", "tab:orange")):
            x, y = [row["env_step"] for row in rows], [row["value"] for row in rows]
            ax.plot(x, y, ".", color=colour, alpha=0.35)
            ax.plot(x, rolling(y), "-", color=colour, label=f"{label}, mean of 5")
        ax.axvline(r["starts"], color="grey", lw=0.8, ls=":")
        ax.set_title(f"NAC fine-tuning, {obs} observations, seed {seed}")
        ax.set_xlabel("environment step")
        ax.set_ylabel("episodic return")
        ax.legend(fontsize=8)
    figure.parent.mkdir(parents=True, exist_ok=True)
    save(fig, figure)


def print_table(results: dict, kinds: list[str], seed: int, figure: Path) -> None:
    """Steps per second in-process and over ROS (the ratio against the target), returns by half."""
    print(f"\nNAC fine-tuning from the same pretrained checkpoint, seed {seed}, in-process vs over ROS "
          f"(lock-step sim_node); figure: {figure}")
    print(f"  {'obs':<7}{'run':<12}{'steps':>7}{'episodes':>9}{'mean ret 1st half':>19}{'2nd half':>10}"
          f"{'steps/s (median, rounds)':>34}{'ratio':>7}  target >= 0.7")
    for obs in kinds:
        r = results[obs]
        ratio = float(np.median([b / a for a, b in zip(r["sps_in"], r["sps_ros"])]))
        for name, rows, sps in (("in-process", r["rows_in"], r["sps_in"]), ("over ROS", r["rows_ros"], r["sps_ros"])):
            half = r["steps"] / 2
            first = [row["value"] for row in rows if row["env_step"] <= half]
            second = [row["value"] for row in rows if row["env_step"] > half]
            each = ", ".join(f"{v:.1f}" for v in sps)
            verdict = "" if name == "in-process" else f"{ratio:>7.2f}  " + ("met" if ratio >= 0.7 else "NOT met")
            print(f"  {obs:<7}{name:<12}{r['steps']:>7}{len(rows):>9}{np.mean(first) if first else float('nan'):>19.2f}"
                  f"{np.mean(second) if second else float('nan'):>10.2f}{np.median(sps):>9.1f} ({each}){'':>4}{verdict}")
        bare = r["sps_bare"]
        print(f"  {obs:<7}{'the same ROS loop without learning':<55}{np.median(bare):>9.1f} "
              f"({', '.join(f'{v:.1f}' for v in bare)}); learning over ROS / it: "
              f"{np.median([a / b for a, b in zip(r['sps_ros'], bare)]):.2f}")


if __name__ == "__main__":
    main()
