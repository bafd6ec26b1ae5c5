"""The coaching study (``nac-repro --experiments coaching``, ``make coaching``): the return a state policy
reaches, and the crashes on the way, against the *person* steps spent on it, three ways.

Arms (one chain of runs per arm and seed; each is a command a user runs)
    coach      the person-like driver records a first short bag (``nac-demos --driver person``);
               ``nac-train`` on it (the demonstrations only); then, round after round, that policy drives
               while the scripted coach (sim/coach.py) takes over where it is about to fail
               (``nac-demos --driver coach``), and ``nac-train`` learns again from every bag so far
               (``--takeovers`` as the chain's setting); the person steps are the first bag's plus every
               step the coach drove
    coach_lower  the same, learning with ``--set takeover_replaced=lower``: the policy's action a takeover
               replaced valued below the person's (PVP's proxy values); ``coach`` leaves it alone (HG-DAgger)
    record     the same driver records plain bags of growing size; ``nac-train`` on each
    finetune   the first policy fine-tuned online with nac-train's defaults: no person after the first bag

Data (nothing here was chosen on it)
    Demonstration seeds 500 + seed on track 5, episodes of 400 steps (a person resets after ~80 s), the
    quick preset's budgets, 20 greedy evaluation episodes per point.

Kept
    Each finished chain's points are kept in ``<keep>/chains/<arm>-s<seed>.json`` (committed), so the
    same command goes on with the chains not yet run, on any machine; ``report.md`` and ``coaching.png``
    are written from the kept chains.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

ARMS = ("coach", "coach_lower", "record", "finetune")
ARM_TRAIN_ARGS = {"coach_lower": ("--set", "takeover_replaced=lower")}  # nac-train options of an arm's own


@dataclass(frozen=True)
class CoachingPlan:
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    seed_base: int = 500  # demonstration and learner seeds 500 + seed: apart from every other study's
    track_seed: int = 5
    time_limit: int = 400
    first_steps: int = 300  # the first recording (one episode of 400 steps: a recording ends with its episode)
    round_steps: int = 600  # steps driven per coached round, the policy's and the person's
    rounds: int = 4
    record_steps: tuple[int, ...] = (300, 800, 1600, 2400)  # the plain recordings' sizes
    style: str = "normal"
    takeovers: str = "all"  # nac-train --takeovers for the coached bags
    eval_episodes: int = 20
    train_args: tuple[str, ...] = ()  # more nac-train options (smaller budgets, for a test)

    @classmethod
    def scaled(cls, seeds: int | None = None, demo_transitions: int | None = None, eval_episodes: int | None = None,
               train_args: tuple[str, ...] = ()) -> CoachingPlan:
        """The plan with nac-repro's overrides: ``seeds`` 0..N-1, every recording size scaled by
        ``demo_transitions`` / 300 (the first bag's size)."""
        plan = cls(train_args=tuple(train_args))
        if seeds is not None:
            plan = replace(plan, seeds=tuple(range(seeds)))
        if demo_transitions is not None:
            k = demo_transitions / plan.first_steps
            plan = replace(plan, first_steps=demo_transitions, round_steps=max(1, round(plan.round_steps * k)),
                           record_steps=tuple(max(1, round(n * k)) for n in plan.record_steps),
                           time_limit=min(plan.time_limit, max(20, demo_transitions)))
        return plan if eval_episodes is None else replace(plan, eval_episodes=eval_episodes)


def _run(cmd: list[str], log: Path) -> None:
    with open(log, "a") as f:
        f.write(f"$ {' '.join(map(str, cmd))}\n")
        f.flush()
        rc = subprocess.run([str(c) for c in cmd], stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        raise RuntimeError(f"{cmd[0]} exited {rc}: see {log}")


def _module(name: str) -> list[str]:
    return [sys.executable, "-m", name]


def _record(out: Path, plan: CoachingPlan, seed: int, steps: int, log: Path, checkpoint: Path | None = None) -> dict:
    """A bag of the person-like driver (or, with ``checkpoint``, of that policy coached by it): its counts."""
    if not (out / "metadata.yaml").exists():
        who = ["--driver", "coach", "--checkpoint", checkpoint] if checkpoint else ["--driver", "person"]
        _run([*_module("nac_ros.cli.demos"), "--out", out, *who, "--person-style", plan.style, "--transitions", steps,
              "--time-limit", plan.time_limit, "--seed", seed, "--track-seed", plan.track_seed, "--no-progress"], log)
    from nac_ros.bags.summary import summarize_records

    records = _records(out)  # read once: the summary's counts and who acted
    summary = summarize_records(records)
    person = sum(r.get("actor", "person") == "person" for r in records)
    return {"steps": summary["steps"], "person_steps": person, "crashes": sum(
        v for k, v in summary["end_reasons"].items() if k not in ("time_limit", "reset", "recording stopped"))}


def _records(bag: Path) -> list[dict]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from nac_ros.bags.schema import parse_step_record

    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        connections = [c for c in reader.connections if c.topic == "/episode/step"]
        return [parse_step_record(reader.deserialize(raw, c.msgtype).data)
                for c, _, raw in reader.messages(connections=connections)]


def _train(bags: list[Path], out: Path, seed: int, plan: CoachingPlan, log: Path, online: bool = False,
           arm_args: tuple[str, ...] = ()) -> dict:
    """nac-train as a user runs it (quick preset); its final evaluation and, online, the crashes while learning."""
    if not (out / "results.json").exists():
        budget = [] if online else ["--online-steps", "0"]
        _run([*_module("nac_ros.cli.train"), *(x for b in bags for x in ("--bag", b)), "--obs", "state", "--seed", seed, "--takeovers",
              plan.takeovers, "--eval-episodes", plan.eval_episodes, *budget, *arm_args, *plan.train_args, "--no-progress",
              "--out", out], log)
    final = json.loads((out / "results.json").read_text())["final_eval"]
    point = {k: final[k] for k in ("mean_return", "ci95_return", "crash_share", "mean_length")}
    if online:
        from nac_ros.learning.runlog import read_csv

        rows = read_csv(out / "metrics.csv")
        point["learning_crashes"] = int(sum(r["value"] for r in rows if r["name"] == "charts/episodic_crash"))
        point["curve"] = [(r["env_step"], r["value"]) for r in rows
                          if r["name"] == "charts/eval_return" and r["phase"] == "online"]
    return point


def run_chain(arm: str, seed: int, plan: CoachingPlan, root: Path) -> dict:
    """One arm for one seed, start to end (what is already in ``root`` is reused)."""
    s = plan.seed_base + seed
    work = root / f"{arm}-s{seed}"
    work.mkdir(parents=True, exist_ok=True)
    log, t0, points = work / "chain.log", time.perf_counter(), []
    extra = {}
    if arm == "record":
        expert = work / "expert"  # the reference: the scripted expert on the same track, seed and episodes
        if not (expert / "metadata.yaml").exists():
            _run([*_module("nac_ros.cli.demos"), "--out", expert, "--transitions", plan.time_limit * 3, "--time-limit",
                  plan.time_limit, "--seed", s, "--track-seed", plan.track_seed, "--no-progress"], log)
        from nac_ros.bags.summary import summarize_bag

        extra["expert_return"] = summarize_bag(expert).mean_return
        for n in plan.record_steps:
            bag = _record(work / f"person-{n}", plan, s, n, log)
            points.append({"person_steps": bag["person_steps"], "crashes": bag["crashes"],
                           **_train([work / f"person-{n}"], work / f"train-{n}", s, plan, log)})
    else:
        first = _record(work / "bag-0", plan, s, plan.first_steps, log)
        if arm == "finetune":
            points.append({"person_steps": first["person_steps"], "crashes": first["crashes"],
                           **_train([work / "bag-0"], work / "train-0", s, plan, log, online=True)})
        else:
            bags, person, crashes = [work / "bag-0"], first["person_steps"], first["crashes"]
            args = ARM_TRAIN_ARGS.get(arm, ())
            points.append({"person_steps": person, "crashes": crashes,
                           **_train(bags, work / "train-0", s, plan, log, arm_args=args)})
            for r in range(1, plan.rounds + 1):
                bag = _record(work / f"bag-{r}", plan, s * 100 + r, plan.round_steps, log,
                              checkpoint=work / f"train-{r - 1}" / "policy.pt")
                bags.append(work / f"bag-{r}")
                person, crashes = person + bag["person_steps"], crashes + bag["crashes"]
                points.append({"person_steps": person, "crashes": crashes, "round": r,
                               **_train(bags, work / f"train-{r}", s, plan, log, arm_args=args)})
    return {"arm": arm, "seed": seed, "plan": asdict(plan), "points": points, "wall_s": time.perf_counter() - t0,
            **extra}


def chains_to_run(plan: CoachingPlan, keep: Path) -> list[tuple[str, int]]:
    """The (arm, seed) chains not kept for exactly this plan."""
    todo = []
    for arm in ARMS:
        for seed in plan.seeds:
            path = keep / "chains" / f"{arm}-s{seed}.json"
            if not (path.exists() and json.loads(path.read_text()).get("plan") == json.loads(json.dumps(asdict(plan)))):
                todo.append((arm, seed))
    return todo


def run(plan: CoachingPlan, root: Path, keep: Path, jobs: int = 2) -> list[dict]:
    """Every chain not yet kept, ``jobs`` at once; each one kept as it finishes; then the report."""
    todo = chains_to_run(plan, keep)
    (keep / "chains").mkdir(parents=True, exist_ok=True)
    print(f"coaching study: {len(todo)} of {len(ARMS) * len(plan.seeds)} chains to run, {jobs} at once -> {root}",
          flush=True)
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(run_chain, arm, seed, plan, root) for arm, seed in todo]
        for done, future in enumerate(as_completed(futures), 1):
            chain = future.result()
            path = keep / "chains" / f"{chain['arm']}-s{chain['seed']}.json"
            path.write_text(json.dumps(chain, indent=1) + "\n")
            rate = (time.perf_counter() - t0) / done
            print(f"  {chain['arm']} seed {chain['seed']}: done in {chain['wall_s']:.0f} s ({done}/{len(todo)}, "
                  f"ETA {rate * (len(todo) - done) / 60:.0f} min)", flush=True)
    return write_report(plan, keep)


def _kept(keep: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((keep / "chains").glob("*.json"))]


def write_report(plan: CoachingPlan, keep: Path) -> list[dict]:
    """``report.md`` (a table per arm: person steps, return ± 95 % interval over seeds, crash share, length,
    crashes on the way) and ``coaching.png`` from the kept chains."""
    from nac_ros.learning.evaluate import mean_ci

    chains = _kept(keep)
    lines = ["# The coaching study", "", f"Plan: `{json.dumps(asdict(plan))}`", "",
             "| arm | point | person steps | return | crashed | length | crashes on the way | seeds |",
             "|---|---|---|---|---|---|---|---|"]
    curves = {}
    for arm in ARMS:
        mine = [c for c in chains if c["arm"] == arm]
        for i in range(max((len(c["points"]) for c in mine), default=0)):
            pts = [c["points"][i] for c in mine if len(c["points"]) > i]
            m, ci = mean_ci([p["mean_return"] for p in pts])
            steps = float(np.mean([p["person_steps"] for p in pts]))
            crashes = float(np.mean([p["crashes"] + p.get("learning_crashes", 0) for p in pts]))
            curves.setdefault(arm, []).append((steps, m, ci))
            lines.append(f"| {arm} | {i} | {steps:.0f} | {m:.1f} ± {ci:.1f} | "
                         f"{np.mean([p['crash_share'] for p in pts]):.0%} | {np.mean([p['mean_length'] for p in pts]):.0f} "
                         f"| {crashes:.1f} | {len(pts)} |")
    experts = [c["expert_return"] for c in chains if c.get("expert_return") is not None]
    if experts:
        m, ci = mean_ci(experts)
        lines += ["", f"The scripted expert on the same track, seeds and episodes: {m:.1f} ± {ci:.1f} per episode "
                      f"(0.9x: {0.9 * m:.1f})."]
    (keep / "report.md").write_text("\n".join(lines) + "\n")
    if curves:
        from nac_ros.experiments.figures import pyplot

        plt = pyplot()
        fig, ax = plt.subplots(figsize=(7, 4))
        for arm, pts in curves.items():
            x, y, ci = (np.array(v) for v in zip(*pts))
            ax.errorbar(x, y, yerr=ci, marker="o", capsize=3, label=arm)
        ax.set_xlabel("person steps spent")
        ax.set_ylabel("greedy return (20 episodes)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(keep / "coaching.png", dpi=110)
        plt.close(fig)
    return chains
