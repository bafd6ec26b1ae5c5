"""Figures and tables of a reproduction run (``nac-repro``), read back from its cell folders.

Learning curves follow the paper's figures: the mean greedy evaluation return over seeds, its 95 %
t-interval shaded, x = updates on the demonstrations and then environment steps, with a vertical line
where fine-tuning starts. Runs without demonstrations start at that line. Tables give the mean over
seeds with a 95 % Student-t confidence interval, after the demonstrations and at the end.
"""
from __future__ import annotations

import dataclasses
import json
import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nac_ros.experiments.figures import pyplot
from nac_ros.experiments.grid import CAMERA_VARIANTS, DRIVING_VARIANTS, PEER_METHODS, Cell, Experiment, Grid
from nac_ros.experiments.gridworld import load_results, phase_summary
from nac_ros.learning.evaluate import mean_ci, t95  # noqa: F401  (t95: part of this module's interface)
from nac_ros.learning.runlog import read_csv
from sim.observation import STATE_FIELDS


def fmt_ci(values: list[float]) -> str:
    m, h = mean_ci(values)
    if math.isnan(m):
        return "–"
    return f"{m:.1f}" if math.isnan(h) else f"{m:.1f} ± {h:.1f}"


@dataclass
class CellResult:
    cell: Cell
    curve_x: list[int]  # pretrain updates, then pretrain_updates + env steps
    curve_y: list[float]
    after_demos: float | None  # greedy return at the end of pretraining (None without demonstrations)
    final: float  # final greedy evaluation (mean over its episodes)
    demo_return: float
    final_crash_share: float = math.nan  # share of the final evaluation's episodes that ended terminated
    final_length: float = math.nan  # their mean length (steps)
    after_demos_crash_share: float = math.nan
    after_demos_length: float = math.nan
    demo_length: float = math.nan  # the demonstrations' mean episode length
    online_evals: list[tuple[int, float]] = field(default_factory=list)  # (env step, greedy return) while fine-tuning


KEPT_METRICS = "charts/eval_"  # the metrics.csv rows a kept cell summary holds: its evaluations


def keep_cell(keep: Path, cell: Cell, cell_dir: Path) -> Path:
    """A finished cell's small summary, ``keep/cells/<id>.json`` (a few KB: the cell, its command, config,
    results.json and evaluation rows), written atomically; committed, it makes the cell finished anywhere."""
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    record = json.loads((cell_dir / "cell.json").read_text()) if (cell_dir / "cell.json").exists() else {}
    summary = {"cell": json.loads(json.dumps(dataclasses.asdict(cell))), "state_fields": _state_fields(cell),
               "commit": commit or None,
               "command": record.get("command"), "wall_s": record.get("wall_s"), "finished": record.get("finished"),
               "config": json.loads((cell_dir / "config.json").read_text()),
               "results": json.loads((cell_dir / "results.json").read_text()),
               "evals": [r for r in read_csv(cell_dir / "metrics.csv") if r["name"].startswith(KEPT_METRICS)]}
    path = keep / "cells" / f"{cell.id}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=1) + "\n")
    tmp.replace(path)
    return path


def kept_cell(keep: Path, cell: Cell) -> dict | None:
    """The kept summary of ``cell`` if there is one for exactly this cell (same method, bag, seed, budgets,
    overrides and state vector layout), else None."""
    path = keep / "cells" / f"{cell.id}.json"
    if not path.exists():
        return None
    summary = json.loads(path.read_text())
    same = (summary.get("cell") == json.loads(json.dumps(dataclasses.asdict(cell)))
            and summary.get("state_fields") == _state_fields(cell))  # a state of another layout is another cell
    return summary if same else None


def _state_fields(cell: Cell) -> list[str] | None:
    return list(STATE_FIELDS) if cell.obs == "state" else None


def load_cell(cell: Cell, cell_dir: Path, pretrain_offset: int, keep: Path | None = None) -> CellResult | None:
    """The finished cell in ``cell_dir`` (or kept in ``keep``), or None if it has not finished."""
    res_path = cell_dir / "results.json"
    kept = kept_cell(keep, cell) if keep is not None else None
    if kept is not None:
        res, metrics = kept["results"], kept["evals"]
    elif res_path.exists():
        res, metrics = json.loads(res_path.read_text()), read_csv(cell_dir / "metrics.csv")
    else:
        return None
    rows = [r for r in metrics if r["name"] == "charts/eval_return"]
    xs, ys = [], []
    for r in rows:
        xs.append(int(r["update"]) if r["phase"] == "pretrain" else pretrain_offset + int(r["env_step"]))
        ys.append(float(r["value"]))
    pre = [float(r["value"]) for r in rows if r["phase"] == "pretrain" and int(r["update"]) == cell.pretrain_updates]

    def at_pretrain_end(name: str) -> float:
        v = [float(r["value"]) for r in metrics if r["name"] == name and r["phase"] == "pretrain"
             and int(r["update"]) == cell.pretrain_updates]
        return v[-1] if v else math.nan

    final, demos = res["final_eval"], res["demonstrations"]
    return CellResult(cell, xs, ys, pre[-1] if pre else None, float(final["mean_return"]), float(demos["mean_return"]),
                      float(final.get("crash_share", math.nan)), float(final.get("mean_length", math.nan)),
                      at_pretrain_end("charts/eval_crash_share"), at_pretrain_end("charts/eval_length"),
                      float(demos["transitions"]) / max(1, int(demos["episodes"])),
                      [(int(r["env_step"]), float(r["value"])) for r in rows if r["phase"] == "online"])


@dataclass
class MethodSummary:
    label: str
    seeds: list[int] = field(default_factory=list)
    after_demos: list[float] = field(default_factory=list)
    final: list[float] = field(default_factory=list)
    curves: list[tuple[list[int], list[float]]] = field(default_factory=list)
    demo_return: float = math.nan


def summarise(cells: list[Cell], results: dict[str, CellResult]) -> dict[str, MethodSummary]:
    out: dict[str, MethodSummary] = {}
    for c in cells:
        s = out.setdefault(c.label, MethodSummary(c.label))
        r = results.get(c.id)
        if r is None:
            continue
        s.seeds.append(c.seed)
        if r.after_demos is not None:
            s.after_demos.append(r.after_demos)
        s.final.append(r.final)
        s.curves.append((r.curve_x, r.curve_y))
        s.demo_return = r.demo_return
    return out


def mean_std_curve(curves: list[tuple[list[int], list[float]]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std over seeds at the x values every seed has."""
    if not curves:
        return np.array([]), np.array([]), np.array([])
    common = sorted(set.intersection(*(set(x) for x, _ in curves)))
    ys = np.array([[dict(zip(x, y))[v] for v in common] for x, y in curves])
    return np.array(common), ys.mean(0), ys.std(0)


def mean_ci_curve(curves: list[tuple[list[int], list[float]]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over seeds and the half-width of its 95 % t-interval at the x values every seed has (0 for one seed)."""
    x, m, sd = mean_std_curve(curves)
    n = len(curves)
    half = sd * math.sqrt(n / (n - 1)) * t95(n - 1) / math.sqrt(n) if n > 1 else np.zeros_like(m)
    return x, m, half


# One colour per method in every figure (the order of the paper's legend).
METHOD_ORDER = ("nac", "nac_is", "dqfd", "dqn", "soft_q", "bc", "pcl", "pcl_r")


def method_style(label: str) -> dict:
    plt = pyplot()
    colors = plt.get_cmap("tab10").colors
    base = label.split(" ")[0]
    i = METHOD_ORDER.index(base) if base in METHOD_ORDER else len(METHOD_ORDER)
    return {"color": colors[i % len(colors)], "ls": "--" if "no demos" in label else "-",
            "lw": 2.2 if base == "nac" else 1.4}


def plot_experiment(exp: Experiment, results: dict[str, CellResult], pretrain_updates: int, path: Path,
                    title_suffix: str = "") -> None:
    plt = pyplot()
    n = len(exp.conditions)
    fig, axes = plt.subplots(1, n, figsize=(4.6 * n + 2.2, 3.8), squeeze=False)
    handles: dict[str, object] = {}
    for ax, cond in zip(axes[0], exp.conditions):
        summaries = summarise(cond.cells, results)
        for label, s in summaries.items():
            x, m, half = mean_ci_curve(s.curves)
            if x.size == 0:
                continue
            style = method_style(label)
            (line,) = ax.plot(x, m, **style)
            ax.fill_between(x, m - half, m + half, color=style["color"], alpha=0.13, lw=0)
            handles.setdefault(label, line)
        demo = next((s.demo_return for s in summaries.values() if not math.isnan(s.demo_return)), math.nan)
        if not math.isnan(demo):
            handles.setdefault("demonstrations", ax.axhline(demo, color="gray", lw=1, ls=":"))
        handles.setdefault("fine-tuning starts", ax.axvline(pretrain_updates, color="k", lw=1, ls="-."))
        seeds = max((len(s.curves) for s in summaries.values()), default=0)
        ax.set_title(f"{exp.name}: {cond.name}{title_suffix}, {seeds} seeds", fontsize=10)
        ax.set_xlabel("updates on demonstrations, then environment steps", fontsize=8)
        ax.set_ylabel("greedy evaluation return", fontsize=8)
        ax.tick_params(labelsize=8)
    fig.legend(list(handles.values()), list(handles), loc="center right", fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1 - 2.0 / (4.6 * n + 2.2), 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def demos_only(exp: Experiment) -> bool:
    """An experiment that stops after the demonstrations (the estimator study): bars, not curves."""
    return bool(exp.cells) and all(c.online_steps == 0 and not c.from_scratch for c in exp.cells)


def plot_bars(exp: Experiment, results: dict[str, CellResult], path: Path, title_suffix: str = "") -> None:
    """One panel per condition: the final greedy return of each method (mean over seeds, 95 % interval as
    the error bar, every seed as a dot), the demonstrations' return as a dotted line."""
    plt = pyplot()
    n = len(exp.conditions)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 0.42 * max(len(summarise(c.cells, results)) for c in exp.conditions)
                                            + 1.6), squeeze=False, sharey=True)
    for ax, cond in zip(axes[0], exp.conditions):
        summaries = list(summarise(cond.cells, results).values())
        for i, s in enumerate(summaries):
            m, h = mean_ci(s.final)
            if math.isnan(m):
                continue
            color = method_style(s.label)["color"]
            ax.barh(i, m, xerr=0 if math.isnan(h) else h, color=color, alpha=0.55, capsize=3)
            ax.plot(s.final, [i] * len(s.final), "k.", ms=3)
        demo = next((s.demo_return for s in summaries if not math.isnan(s.demo_return)), math.nan)
        if not math.isnan(demo):
            ax.axvline(demo, color="gray", lw=1, ls=":")
        ax.set_yticks(range(len(summaries)), [s.label for s in summaries], fontsize=8)
        ax.invert_yaxis()
        seeds = max((len(s.final) for s in summaries), default=0)
        ax.set_title(f"{cond.name} imperfect demonstrations{title_suffix}, {seeds} seeds", fontsize=9)
        ax.set_xlabel("greedy return after the demonstrations\n(bar: mean, 95 % interval; dots: seeds; "
                      "dotted: demonstrations)", fontsize=8)
        ax.tick_params(labelsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def experiment_table(exp: Experiment, results: dict[str, CellResult]) -> str:
    if demos_only(exp):
        lines = ["| demonstrations | method | greedy return after the demonstrations | seeds | demonstrations' return |",
                 "|---|---|---|---|---|"]
        for cond in exp.conditions:
            for label, s in summarise(cond.cells, results).items():
                total = sum(1 for c in cond.cells if c.label == label)
                demo = "–" if math.isnan(s.demo_return) else f"{s.demo_return:.1f}"
                lines.append(f"| {cond.name} | {label} | {fmt_ci(s.final)} | {len(s.final)}/{total} | {demo} |")
        return "\n".join(lines)
    lines = ["| condition | method | after demonstrations | final (after fine-tuning) | seeds | demonstrations |",
             "|---|---|---|---|---|---|"]
    for cond in exp.conditions:
        for label, s in summarise(cond.cells, results).items():
            total = sum(1 for c in cond.cells if c.label == label)
            after = fmt_ci(s.after_demos) if "no demos" not in label else "(no demonstrations)"
            demo = "–" if math.isnan(s.demo_return) else f"{s.demo_return:.1f}"
            lines.append(f"| {cond.name} | {label} | {after} | {fmt_ci(s.final)} | {len(s.final)}/{total} | {demo} |")
    return "\n".join(lines)


# The driving study's rule (docs/LEARNING.md, "The driving study"), fixed before its cells ran.
KEEP_GAIN = 0.05  # a change is kept if it raises the final score by this much (a share of the reference return)
KEEP_DEMOS_LOSS = 0.05  # ... and lowers the score after the demonstrations by no more than this
MAX_CRASH_SHARE = 0.2  # the new default is chosen among variants whose final episodes crash at most this often


def _reference(cond_name: str, exp: Experiment, results: dict[str, CellResult]) -> float:
    """A condition's reference return: its demonstrations' mean return, but for an imperfect bag the expert
    bag's (same seed and track): the imperfect demonstrator's own return says nothing of driving well."""
    name = "expert" if cond_name.endswith("%") else cond_name
    cond = next((c for c in exp.conditions if c.name == name), None)
    for c in cond.cells if cond is not None else []:
        if c.id in results:
            return results[c.id].demo_return
    return math.nan


def driving_scores(exp: Experiment, results: dict[str, CellResult]) -> dict[str, dict]:
    """Per variant: the rule's scores (mean over bags of the mean over seeds of return / reference, after the
    demonstrations and final), mean final crash share and episode length, and cells finished / planned."""
    out: dict[str, dict] = {}
    for v in dict.fromkeys(c.variant for c in exp.cells):
        finals, demos, crashes, lengths, done, total = [], [], [], [], 0, 0
        for cond in exp.conditions:
            ref = _reference(cond.name, exp, results)
            rs = [results[c.id] for c in cond.cells if c.variant == v and c.id in results]
            total += sum(c.variant == v for c in cond.cells)
            done += len(rs)
            if rs and ref > 0:
                finals.append(np.mean([r.final for r in rs]) / ref)
                demos.append(np.mean([r.after_demos for r in rs if r.after_demos is not None]) / ref)
                crashes += [r.final_crash_share for r in rs]
                lengths += [r.final_length for r in rs]
        complete = done == total and len(finals) == len(exp.conditions)
        out[v] = {"final": float(np.mean(finals)) if finals else math.nan,
                  "after_demos": float(np.mean(demos)) if demos else math.nan,
                  "crash_share": float(np.nanmean(crashes)) if crashes else math.nan,
                  "length": float(np.nanmean(lengths)) if lengths else math.nan,
                  "done": done, "total": total, "complete": complete}
    return out


_SCORE_HEADER = ("| variant | score after the demonstrations | final score | final crash share | final episode "
                 "length | cells")


def _score_row(variant: str, s: dict) -> str:
    """A variant's row of a verdict table (driving_scores), without its closing bar."""
    shown = {k: "–" if math.isnan(s[k]) else fmt.format(s[k]) for k, fmt in
             (("after_demos", "{:.3f}"), ("final", "{:.3f}"), ("crash_share", "{:.0%}"), ("length", "{:.0f}"))}
    return (f"| {variant} | {shown['after_demos']} | {shown['final']} | {shown['crash_share']} | {shown['length']} "
            f"| {s['done']}/{s['total']}")


COMBINED = "combined"  # the variant of every kept change together (docs/LEARNING.md, "The driving study")


def combination(kept: list[str], scores: dict[str, dict]) -> tuple[str, ...]:
    """The ``--set`` items of the kept changes together; where two kept changes set the same parameter
    (``demos_25`` and ``demos_50``), the one with the better final score gives it."""
    chosen: dict[str, tuple[float, str]] = {}
    for v in kept:
        for item in DRIVING_VARIANTS[v][1]:
            key = item.split("=", 1)[0]
            if key not in chosen or scores[v]["final"] > chosen[key][0]:
                chosen[key] = (scores[v]["final"], item)
    return tuple(item for _, item in chosen.values())


def driving_verdict(exp: Experiment, results: dict[str, CellResult]) -> str:
    """The rule applied to the finished cells: which single changes are kept, their combination, the choice."""
    scores = driving_scores(exp, results)
    base = scores.get("default")
    lines = [_SCORE_HEADER + " | kept |", "|---|---|---|---|---|---|---|"]
    kept = []
    for v, s in scores.items():
        keep = (v not in ("default", "bc", COMBINED) and base is not None and s["complete"] and base["complete"]
                and s["final"] - base["final"] >= KEEP_GAIN and s["after_demos"] >= base["after_demos"] - KEEP_DEMOS_LOSS)
        kept += [v] if keep else []
        lines.append(_score_row(v, s) + f" | {'yes' if keep else ''} |")
    singles = {v: s for v, s in scores.items() if v != COMBINED}
    if not all(s["complete"] for s in singles.values()):
        missing = sum(s["total"] - s["done"] for s in singles.values())
        return "\n".join(lines + ["", f"Verdict: not yet: {missing} cells to run."])
    combined = combination(kept, scores) if len(kept) > 1 else ()
    if combined and not scores.get(COMBINED, {}).get("complete"):
        return "\n".join(lines + ["", f"Kept changes: {', '.join(kept)}. Verdict: not yet: their combination runs "
                                       f"next, `{COMBINED}` = " + " ".join(f"--set {i}" for i in combined)
                                   + " (DRIVING_VARIANTS)."])
    candidates = [v for v in scores if v == "default" or v in kept or (v == COMBINED and combined)]
    safe = [v for v in candidates if scores[v]["crash_share"] <= MAX_CRASH_SHARE] or candidates
    choice = max(safe, key=lambda v: scores[v]["final"])
    return "\n".join(lines + ["", f"Kept changes: {', '.join(kept) or 'none'}"
                               + (f" (together: {' '.join(combined)})" if combined else "")
                               + f". Choice among {', '.join(safe)}: **{choice}**"])


def camera_verdict(exp: Experiment, results: dict[str, CellResult]) -> str:
    """The camera study's rule (docs/LEARNING.md): once every cell is in, the pixels preset takes the variant
    with the best final score among those whose final episodes crash at most MAX_CRASH_SHARE (all if none)."""
    scores = driving_scores(exp, results)
    lines = [_SCORE_HEADER + " |", "|---|---|---|---|---|---|"] + [_score_row(v, s) + " |" for v, s in scores.items()]
    if not all(s["complete"] for s in scores.values()):
        return "\n".join(lines + ["", f"Verdict: not yet: {sum(s['total'] - s['done'] for s in scores.values())} "
                                       "cells to run."])
    safe = [v for v in scores if scores[v]["crash_share"] <= MAX_CRASH_SHARE] or list(scores)
    choice = max(safe, key=lambda v: scores[v]["final"])
    return "\n".join(lines + ["", f"Choice among {', '.join(safe)}: **{choice}** (the pixels preset: "
                               + " ".join(f"--set {i}" for i in CAMERA_VARIANTS[choice][1]) + ")"])


# The driving issue's targets, judged on the held-out bags (docs/LEARNING.md, "Judgement")
PERSON_RETURN_SHARE = 0.8  # of the recording's return per step, with at most MAX_CRASH_SHARE crashed
EXPERT_SHARE = 0.9  # of the expert demonstrator's return after fine-tuning on expert demonstrations
IMPERFECT_SHARE = 0.8  # of the same expert's return after fine-tuning on 50 % imperfect ones
FINETUNED_MAX_CRASH = 0.1
COLLAPSE_FROM, COLLAPSE_BAND = 10_000, 0.3  # every evaluation from this env step on within 30 % of the final one
PEER = "d3rlpy_cql"


def _offline(r: CellResult) -> float:
    """A cell's return after the demonstrations (a peer's offline run has only its final one)."""
    return r.final if r.cell.method in PEER_METHODS or r.after_demos is None else r.after_demos


def judge_verdict(exp: Experiment, results: dict[str, CellResult]) -> str:
    """The issue's targets, one row each, for the chosen default on the judgement's bags: measured (mean over
    seeds ± 95 % interval), what the target asks, and whether it holds; a target waits for all its cells."""
    by: dict[tuple[str, str], list[CellResult]] = {}
    planned: dict[tuple[str, str], int] = {}
    for cond in exp.conditions:
        for c in cond.cells:
            key = (cond.name, c.variant or c.method)
            planned[key] = planned.get(key, 0) + 1
            if c.id in results:
                by.setdefault(key, []).append(results[c.id])
    rows = ["| target | bag | measured | needs | holds |", "|---|---|---|---|---|"]

    def ready(*keys) -> bool:
        return all(planned.get(k) and len(by.get(k, [])) == planned[k] for k in keys)

    def row(target: str, bag: str, keys: tuple, measure) -> None:
        keys = tuple(dict.fromkeys(keys))
        if not all(planned.get(k) for k in keys):
            return
        if not ready(*keys):
            done = sum(len(by.get(k, [])) for k in keys)
            rows.append(f"| {target} | {bag} | – | | waiting ({done}/{sum(planned[k] for k in keys)} cells) |")
            return
        shown, needs, holds = measure(*(by[k] for k in keys))
        rows.append(f"| {target} | {bag} | {shown} | {needs} | {'yes' if holds else '**no**'} |")

    for bag in [c.name for c in exp.conditions if c.name.startswith("person")]:
        def person(rs):
            per_step = [r.final / max(r.final_length, 1.0) for r in rs]
            demo = rs[0].demo_return / max(rs[0].demo_length, 1.0)
            crash = float(np.nanmean([r.final_crash_share for r in rs]))
            m, h = mean_ci(per_step)
            return (f"{m:.2f} ± {h:.2f} per step ({m / demo:.2f}×), {crash:.0%} crashed",
                    f"≥ {PERSON_RETURN_SHARE}× {demo:.2f}, ≤ {MAX_CRASH_SHARE:.0%}",
                    m >= PERSON_RETURN_SHARE * demo and crash <= MAX_CRASH_SHARE)
        row("default's return per step after fine-tuning", bag, ((bag, "default"),), person)

    def above(strict: bool):
        def measure(nac, *others):
            n = float(np.mean([_offline(r) for r in nac]))
            means = {name: float(np.mean([_offline(r) for r in rs])) for name, rs in zip(("BC", "CQL"), others)}
            ok = all(n > m if strict else n >= m for m in means.values())
            names = " and ".join(means)
            return (f"{fmt_ci([_offline(r) for r in nac])} ({', '.join(f'{k} {v:.1f}' for k, v in means.items())})",
                    f"above {names}" if strict else " and ".join(f"≥ {k}" for k in means), ok)
        return measure
    for bag, strict in (("expert", False), ("50%", True)):
        peers = ((bag, PEER),) if planned.get((bag, PEER)) else ()  # CQL where d3rlpy is installed
        row("after the demonstrations", bag, ((bag, "default"), (bag, "bc"), *peers), above(strict))

    def finetuned(bag: str, share: float):
        def measure(rs, *_):
            reference = _reference(bag, exp, results)  # the expert demonstrator's return on this track
            m = float(np.mean([r.final for r in rs]))
            crash = float(np.nanmean([r.final_crash_share for r in rs]))
            swings = [abs(y - r.final) / max(abs(r.final), 1e-9) for r in rs for x, y in r.online_evals
                      if x >= COLLAPSE_FROM]
            worst = max(swings, default=0.0)
            return (f"{fmt_ci([r.final for r in rs])} ({m / reference:.2f}×), {crash:.0%} crashed, evaluations from "
                    f"{COLLAPSE_FROM} steps within {worst:.0%} of the final",
                    f"≥ {share}× {reference:.1f}, ≤ {FINETUNED_MAX_CRASH:.0%}, within {COLLAPSE_BAND:.0%}",
                    m >= share * reference and crash <= FINETUNED_MAX_CRASH and worst <= COLLAPSE_BAND)
        return measure
    for bag, share in (("expert", EXPERT_SHARE), ("50%", IMPERFECT_SHARE)):
        row("after 20 000 fine-tuning steps", bag, ((bag, "default"), ("expert", "default")), finetuned(bag, share))
    return "\n".join(rows + ["", "The paper's literal NAC (`paper`), BC and CQL run beside on every bag: the table "
                                  "above. Targets: the driving issue; rule: docs/LEARNING.md, \"Judgement\"."])


# the studies whose report applies a rule
VERDICTS = {"driving": driving_verdict, "camera": camera_verdict, "driving_judge": judge_verdict}


def driving_table(exp: Experiment, results: dict[str, CellResult]) -> str:
    """Per bag and variant: return, crash share and episode length after the demonstrations and at the end."""
    lines = ["| bag | variant | after demonstrations: return | crashed | length | final: return | crashed | length "
             "| seeds | demonstrations (length) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for cond in exp.conditions:
        for v in dict.fromkeys(c.variant or c.method for c in cond.cells):
            rs = [results[c.id] for c in cond.cells if (c.variant or c.method) == v and c.id in results]
            total = sum((c.variant or c.method) == v for c in cond.cells)
            if not rs:
                lines.append(f"| {cond.name} | {v} | – | | | – | | | 0/{total} | |")
                continue
            after = [r.after_demos for r in rs if r.after_demos is not None]
            pct = lambda xs: "–" if not xs or all(math.isnan(x) for x in xs) else f"{np.nanmean(xs):.0%}"  # noqa: E731
            num = lambda xs: "–" if not xs or all(math.isnan(x) for x in xs) else f"{np.nanmean(xs):.0f}"  # noqa: E731
            lines.append(f"| {cond.name} | {v} | {fmt_ci(after)} | {pct([r.after_demos_crash_share for r in rs])} | "
                         f"{num([r.after_demos_length for r in rs])} | {fmt_ci([r.final for r in rs])} | "
                         f"{pct([r.final_crash_share for r in rs])} | {num([r.final_length for r in rs])} | "
                         f"{len(rs)}/{total} | {rs[0].demo_return:.1f} ({rs[0].demo_length:.0f}) |")
    return "\n".join(lines)


def gridworld_section(out: Path) -> str:
    res = out / "results.json"
    if not res.exists():
        return "_not run yet_"
    data = json.loads(res.read_text())
    if "maps" in data:
        return gridworld_maps_section(data)
    lines = [f"Short path {data['short_path']} steps, demonstrated long path {data['long_path']} steps.", "",
             "| method | phase | reached goal | short path | long path |", "|---|---|---|---|---|"]
    phase_names = {"demos only": "demonstrations only", "finetuned": "after fine-tuning"}
    for row in phase_summary(load_results(data)):
        lines.append(f"| {row['method']} | {phase_names[row['phase']]} | {row['success']}/{row['runs']} | {row['short']} | "
                     f"{row['long']} |")
    return "\n".join(lines)


def gridworld_maps_section(data: dict) -> str:
    """Generated maps: the switch fractions with Wilson intervals, then one row per map."""
    results = load_results(data)
    s = data["summary"]
    seeds = len({r.seed for r in results})
    lines = [f"{s['maps']} generated maps x {seeds} seeds (`{' '.join(data['how']['argv'])}`), one setting for all "
             f"maps (gamma {data['maps'][0]['gamma']:g}, alpha from each map's demonstrations, docs/LEARNING.md). "
             "A run *switches* when its greedy route is the demonstrated one after the demonstrations and the "
             "shortest one after fine-tuning.", "",
             "| (map, seed) runs | switched | fraction | 95 % Wilson interval |", "|---|---|---|---|"]
    for key, label in (("nac", "NAC switches"), ("dqfd", "DQfD switches"), ("both", "NAC switches and DQfD does not")):
        if key in s:
            c = s[key]
            lines.append(f"| {label} | {c['k']}/{c['n']} | {c['fraction']:.0%} | [{c['low']:.0%}, {c['high']:.0%}] |")
    lines += ["", "| map | shortest / demonstrated route | alpha | NAC after fine-tuning | DQfD after fine-tuning |",
              "|---|---|---|---|---|"]
    for m in data["maps"]:
        cells = []
        for method in ("nac", "dqfd"):
            rs = [r for r in results if r.map == m["name"] and r.method == method]
            routes: dict = {}
            for r in rs:
                routes[r.finetuned.route] = routes.get(r.finetuned.route, 0) + 1
            cells.append(", ".join(f"{k} {v}" for k, v in sorted(routes.items())) or "–")
        lines.append(f"| {m['name']} | {m['short_path']} / {m['long_path']} | {m['alpha']:.2g} | {cells[0]} | "
                     f"{cells[1]} |")
    return "\n".join(lines)


def write_report(grid: Grid, root: Path, results: dict[str, CellResult], report_dir: Path) -> Path:
    """``report_dir``: one PNG per experiment, report.md (tables + commands) and summary.json."""
    report_dir.mkdir(parents=True, exist_ok=True)
    p = grid.preset
    md = [f"# nac-repro results: preset `{p.name}`", "",
          f"{p.note}. Observations `{p.obs}`; per cell {p.pretrain_updates} updates on the demonstrations, then "
          f"{p.online_steps} environment steps; greedy evaluation every {p.eval_interval} with "
          f"{p.eval_episodes} episodes; demonstrations {p.demo_transitions} transitions, episodes of at most "
          f"{p.time_limit} steps. Returns: mean over seeds ± 95 % t-interval; curves: mean over seeds, shaded its 95 % "
          f"t-interval.", ""]
    summary: dict = {"preset": p.to_dict(), "experiments": {}}
    for exp in grid.experiments:
        md += [f"## {exp.name}", "", exp.question, ""]
        if exp.gridworld is not None:
            gdir = root / "cells" / exp.gridworld.id
            md += [gridworld_section(gdir), ""]
            if (gdir / "gridworld.png").exists():
                (report_dir / "minecraft.png").write_bytes((gdir / "gridworld.png").read_bytes())
                md += ["![minecraft](minecraft.png)", ""]
            continue
        png = report_dir / f"{exp.name}.png"
        if demos_only(exp):
            plot_bars(exp, results, png, f" ({p.name})")
        else:
            plot_experiment(exp, results, p.pretrain_updates, png, f" ({p.name})")
        if exp.name.startswith("driving") or exp.name == "camera":
            md += [f"![{exp.name}]({png.name})", "", driving_table(exp, results), ""]
            if exp.name in VERDICTS:
                title = "Against the driving issue's targets" if exp.name == "driving_judge" else "The rule's verdict"
                md += [f"### {title}", "", VERDICTS[exp.name](exp, results), ""]
        else:
            md += [f"![{exp.name}]({png.name})", "", experiment_table(exp, results), ""]
        summary["experiments"][exp.name] = {
            cond.name: {label: {"seeds": s.seeds, "after_demos": s.after_demos, "final": s.final,
                                "final_mean_ci95": mean_ci(s.final), "after_demos_mean_ci95": mean_ci(s.after_demos),
                                "demo_return": s.demo_return}
                        for label, s in summarise(cond.cells, results).items()}
            for cond in exp.conditions}
    md += ["## Commands", "", "Every cell's exact command is in its folder (`cell.json`, `command.json`, "
           "`config.json`); one per kind:", ""]
    if grid.cells:
        md += ["```", " ".join(grid.cells[0].argv(root)), "```", ""]
    (report_dir / "report.md").write_text("\n".join(md))
    (report_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    return report_dir / "report.md"
