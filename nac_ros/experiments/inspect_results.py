"""The inspector against the truth, and what cleaning buys (``make inspect-results``).

For each imperfect bag (``nac-demos --corrupt 0.3`` / ``0.5``, 3000 transitions, 200-step episodes,
demonstrator seed 0, the mistakes marked) and each seed:

1. **NAC raw** — NAC trained on the bag with ``nac-train``'s quick preset on state observations (the
   LearnerConfig defaults of that preset: pretraining, then fine-tuning in the bag's track), exactly
   the scorer ``nac-inspect`` trains. Its soft advantages score the bag (AUROC, precision at the top
   10 %), and so do the step's reward and
2. **BC raw** — behaviour cloning on the bag (the preset's updates on the demonstrations, no
   fine-tuning: BC's log-probability is the baseline scorer).
3. **NAC / BC clean** — the same two trainings on the bag without the ``DROP_FRACTION`` of steps with
   the lowest advantage under that seed's NAC raw (:func:`inspect.drop_flagged`, what
   ``nac-train --drop-flagged`` does).

Every policy is evaluated greedily over ``EVAL_EPISODES`` episodes on the same held-out reset seeds.
Each run's result is kept in ``runs/<bag>/<run>/result.json``: rerunning the command skips finished
runs, so a stopped measurement continues, and more seeds add only the new ones. The table (mean and
95 % interval over seeds) and the figure go to ``out`` (docs/results/inspect/ in the Makefile).
"""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from nac_ros.bags.demos import DemoConfig, record_demonstrations
from nac_ros.bags.reader import DemoDataset, read_bags
from nac_ros.experiments import inspect, training
from nac_ros.experiments.figures import pyplot, save
from nac_ros.learning.config import train_preset
from nac_ros.learning.evaluate import evaluate, mean_ci
from sim.env import TrackEnv

CORRUPTIONS = (0.3, 0.5)
TRANSITIONS = 3000
TIME_LIMIT = 200
DROP_FRACTION = 0.2
EVAL_EPISODES = 20
EVAL_SEED = 50_000  # reset seeds EVAL_SEED .. EVAL_SEED + EVAL_EPISODES - 1, apart from training's
SCORERS = ("NAC −A(s,a)", "BC −log π_BC(a|s)", "reward −r")


def bag_name(p: float) -> str:
    return f"imperfect_{round(100 * p)}"


def make_bag(root: Path, p: float, progress: bool) -> Path:
    path = root / "bags" / bag_name(p)
    if not (path / "metadata.yaml").exists():
        if path.exists():  # a bag whose writing was stopped: write it again
            import shutil

            shutil.rmtree(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        record_demonstrations(path, DemoConfig(transitions=TRANSITIONS, corrupt=(p,), time_limit=TIME_LIMIT, seed=0),
                              progress=progress)
    return path


def _dataset_like(data: DemoDataset, episodes: list) -> DemoDataset:
    return DemoDataset(episodes, data.obs_mode, data.obs_shape, data.obs_dtype, data.reward, data.track_description,
                       list(data.sources))


def _run(run_dir: Path, data: DemoDataset, method: str, seed: int, env: TrackEnv | None, eval_env: TrackEnv,
         progress: bool) -> tuple[dict, object]:
    """Train (or reuse a finished run), evaluate, and return (result, Q network or None if reused)."""
    res_path = run_dir / "result.json"
    if res_path.exists():
        return json.loads(res_path.read_text()), None
    cfg = replace(train_preset("quick", "state", method), seed=seed, progress=progress, tensorboard=False)
    if method == "bc":
        cfg = replace(cfg, online_steps=0)  # behaviour cloning: the demonstrations alone
    q_net = inspect.train_on_bag(data, cfg, run_dir, env if method != "bc" else None)
    ev = evaluate(q_net, eval_env, EVAL_EPISODES, seed=EVAL_SEED)
    result = {"method": method, "seed": seed, "transitions": data.transitions, "mean_return": ev.mean_return,
              "returns": ev.returns, "pretrain_updates": cfg.pretrain_updates,
              "online_steps": cfg.online_steps if method != "bc" else 0}
    return result, q_net


def _save(run_dir: Path, result: dict) -> None:
    (run_dir / "result.json").write_text(json.dumps(result, indent=1) + "\n")


def run_one(root: Path, bag: Path, seed: int, progress: bool) -> None:
    """The four runs of one bag and seed, with the scorers' AUROC / precision in NAC raw's result."""
    data = read_bags([bag], obs="state")
    env, eval_env = training.track_envs(data, "state", training.reward_kind(data))
    base = root / "runs" / bag.name
    nac_dir, bc_dir = base / f"nac-raw-s{seed}", base / f"bc-raw-s{seed}"
    nac_res, nac_net = _run(nac_dir, data, "nac", seed, env, eval_env, progress)
    bc_res, bc_net = _run(bc_dir, data, "bc", seed, None, eval_env, progress)
    alpha = train_preset("quick", "state", "nac").alpha
    if nac_net is None:
        nac_net, cfg = inspect.load_scorer(nac_dir / "policy.pt", data)
        alpha = cfg.alpha
    scored = inspect.score_episodes(nac_net, alpha, data, progress=False)
    if "truth" not in nac_res:
        bc_net = bc_net if bc_net is not None else inspect.load_scorer(bc_dir / "policy.pt", data)[0]
        inspect.add_bc_baseline(scored, bc_net, data)
        nac_res["alpha"] = alpha
        nac_res["truth"] = inspect.truth_check(scored)
        _save(bc_dir, bc_res)
        _save(nac_dir, nac_res)
    cleaned, dropped = inspect.drop_flagged(data.episodes, [s.advantage for s in scored], DROP_FRACTION)
    mistakes = np.concatenate([s.mistakes for s in scored])
    order = np.argsort(np.concatenate([s.advantage for s in scored]), kind="mergesort")[:dropped]
    clean_data = _dataset_like(data, cleaned)
    for method in ("nac", "bc"):
        run_dir = base / f"{method}-clean-s{seed}"
        res, _ = _run(run_dir, clean_data, method, seed, env, eval_env, progress)
        res.update(dropped=dropped, dropped_mistakes=int(mistakes[order].sum()),
                   mistakes_left=int(mistakes.sum() - mistakes[order].sum()))
        _save(run_dir, res)
    env.close()
    eval_env.close()


def _fmt(values: list[float], digits: int = 1) -> str:
    m, h = mean_ci(values)
    if math.isnan(m):
        return "–"
    return f"{m:.{digits}f}" if math.isnan(h) else f"{m:.{digits}f} ± {h:.{digits}f}"


def collect(root: Path) -> dict:
    """What the finished runs say: per bag, the scorers' AUROC / precision and each run's returns."""
    out = {}
    for p in CORRUPTIONS:
        base = root / "runs" / bag_name(p)
        runs: dict[str, list[dict]] = {}
        for f in sorted(base.glob("*/result.json")):
            runs.setdefault(f.parent.name.rsplit("-s", 1)[0], []).append(json.loads(f.read_text()))
        out[bag_name(p)] = runs
    return out


def write_table_and_figure(root: Path, out: Path) -> tuple[Path, Path]:
    results = collect(root)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# nac-inspect against the truth, and training on the cleaned demonstrations", "",
             f"Bags: nac-demos --corrupt P --transitions {TRANSITIONS} --time-limit {TIME_LIMIT} --seed 0 (state "
             f"observations). Mean ± 95 % interval (t) over seeds; n = seeds finished.", "",
             "## Flagging the demonstrator's mistakes", "",
             "| bag | mistakes | scorer | AUROC | precision at top 10 % | n |", "|---|---|---|---|---|---|"]
    for bag, runs in results.items():
        truths = [r["truth"] for r in runs.get("nac-raw", []) if r.get("truth")]
        if not truths:
            continue
        rate = 100 * truths[0]["base_rate"]
        for name in SCORERS:
            au = [t["scorers"][name]["auroc"] for t in truths if name in t["scorers"]]
            pr = [t["scorers"][name]["precision_at_top"] for t in truths if name in t["scorers"]]
            cell = name.replace("|", "\\|")  # π(a|s) inside a markdown table
            lines.append(f"| {bag} | {rate:.1f} % | {cell} | {_fmt(au, 3)} | {_fmt(pr, 3)} | {len(au)} |")
    lines += ["", f"## Greedy return over {EVAL_EPISODES} held-out episodes: raw vs cleaned "
              f"(the {100 * DROP_FRACTION:.0f} % of steps with the lowest NAC advantage dropped)", "",
              "| bag | method | raw | cleaned | n raw / cleaned | mistakes dropped / left |", "|---|---|---|---|---|---|"]
    for bag, runs in results.items():
        bag_dir = root / "bags" / bag
        if (bag_dir / "metadata.yaml").exists():
            demo = read_bags([bag_dir], obs="state")
            lines.append(f"| {bag} | demonstrations | {np.mean(demo.returns):.1f} (mean episode return) | | | |")
        for method in ("nac", "bc"):
            raw = [r["mean_return"] for r in runs.get(f"{method}-raw", [])]
            clean = runs.get(f"{method}-clean", [])
            drops = (f"{np.mean([r['dropped_mistakes'] for r in clean]):.0f} / "
                     f"{np.mean([r['mistakes_left'] for r in clean]):.0f}") if clean else "–"
            lines.append(f"| {bag} | {method} | {_fmt(raw)} | {_fmt([r['mean_return'] for r in clean])} | "
                         f"{len(raw)} / {len(clean)} | {drops} |")
    table = out / "results.md"
    table.write_text("\n".join(lines) + "\n")
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    figure = out / "inspect.png"
    _figure(results, figure)
    return table, figure


def _figure(results: dict, path: Path) -> None:
    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    bags = list(results)
    width = 0.25
    for k, name in enumerate(SCORERS):
        means, halves = [], []
        for bag in bags:
            vals = [r["truth"]["scorers"][name]["auroc"] for r in results[bag].get("nac-raw", [])
                    if r.get("truth") and name in r["truth"]["scorers"]]
            m, h = mean_ci(vals) if vals else (float("nan"), float("nan"))
            means.append(m)
            halves.append(0.0 if math.isnan(h) else h)
        ax1.bar(np.arange(len(bags)) + (k - 1) * width, means, width, yerr=halves, capsize=3, label=name)
    ax1.axhline(0.9, color="#c0392b", ls="--", lw=0.8, label="target 0.9")
    ax1.axhline(0.5, color="#999", ls=":", lw=0.8)
    ax1.set_xticks(range(len(bags)), bags)
    ax1.set_ylim(0.4, 1.0)
    ax1.set_ylabel("AUROC (mistake vs good step)")
    ax1.set_title("flagging the demonstrator's mistakes")
    ax1.legend(fontsize=7, loc="upper right")
    groups = [(bag, m) for bag in bags for m in ("nac", "bc")]
    for k, (kind, color) in enumerate((("raw", "#95a5a6"), ("clean", "#27ae60"))):
        means, halves = [], []
        for bag, m in groups:
            vals = [r["mean_return"] for r in results[bag].get(f"{m}-{kind}", [])]
            mm, h = mean_ci(vals) if vals else (float("nan"), float("nan"))
            means.append(mm)
            halves.append(0.0 if math.isnan(h) else h)
            x = len(means) - 1 + (k - 0.5) * 0.38
            ax2.plot(np.full(len(vals), x), vals, ".", color="black", ms=4, zorder=3)  # one dot per seed
        ax2.bar(np.arange(len(groups)) + (k - 0.5) * 0.38, means, 0.38, yerr=halves, capsize=3, color=color,
                label="raw bag" if kind == "raw" else f"cleaned ({100 * DROP_FRACTION:.0f} % dropped)")
    ax2.set_xticks(range(len(groups)), [f"{m.upper()}\n{b}" for b, m in groups], fontsize=8)
    ax2.set_ylabel(f"greedy return ({EVAL_EPISODES} held-out episodes)")
    ax2.set_title("training on raw vs cleaned demonstrations")
    ax2.legend(fontsize=7)
    save(fig, path)


def measure(root: Path, out: Path, seeds: int = 5, progress: bool = True) -> tuple[Path, Path]:
    """Every (seed, bag) in turn, seed-major (so a stopped run has whole seeds), then the table."""
    import torch

    torch.set_num_threads(1)  # small MLPs: one thread is as fast and leaves the other core free
    bags = [make_bag(root, p, progress) for p in CORRUPTIONS]
    for seed in range(seeds):
        for bag in bags:
            print(f"inspect-results: {bag.name} seed {seed}", flush=True)
            run_one(root, bag, seed, progress)
            write_table_and_figure(root, out)
    return write_table_and_figure(root, out)
