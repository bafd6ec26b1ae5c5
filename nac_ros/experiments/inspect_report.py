"""nac-inspect's report: one self-contained HTML file (inline CSS, PNGs as base64 data URIs, no script,
no server) and the same findings as JSON, written beside the bag by default (``<bag>.inspect/``, see
nac_ros/experiments/inspect_files.py), where the cockpit finds the report of a recording.

The figures are matplotlib PNGs drawn through nac_ros/experiments/figures.py: the bag's timeline of
the soft advantage, one timeline per episode with its flagged stretches shaded (and the true mistakes
ticked where the bag marks them), the ROC curves of NAC and the baselines against those marks.
"""
from __future__ import annotations

import base64
import html
import io
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from nac_ros.experiments.figures import pyplot, save
from nac_ros.experiments.inspect import EpisodeScores, Moment, stretches, suspicions
from nac_ros.experiments.inspect_files import REPORT_HTML, REPORT_JSON
from sim import actions


@dataclass
class ReportInput:
    """What the report shows; built by nac-inspect (nac_ros/cli/inspect.py)."""

    bags: list[str]
    dataset_summary: str
    obs: str
    model: dict  # how the scorer came about: trained (method, preset, updates, steps) or loaded (path)
    alpha: float
    flag_below: float
    scored: list[EpisodeScores]
    moments: list[Moment]
    truth: dict | None  # inspect.truth_check
    camera_topic: str | None  # None: the bag has no camera, the moments show no frames
    notes: list[str] = field(default_factory=list)


# ------------------------------------------------------------------ figures


def _png(fig) -> str:
    buf = io.BytesIO()
    save(fig, buf, dpi=80)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _frame_png(frame: np.ndarray) -> str:
    ok, data = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    return base64.b64encode(data.tobytes()).decode("ascii") if ok else ""


def _seconds(s: EpisodeScores) -> np.ndarray:
    """Each step's time in seconds from the episode's first observation (header stamps)."""
    st = s.stamps_ns[:-1].astype(np.float64)
    return (st - st[0]) * 1e-9


def episode_timeline(plt, s: EpisodeScores, alpha: float, flag_below: float) -> str:
    fig, ax = plt.subplots(figsize=(9, 1.9))
    x = _seconds(s)
    ax.plot(x, s.advantage, lw=1.0, color="#1f5fa8", label="A(s,a) = α log π_Q(a|s)")
    ax.axhline(flag_below, color="#c0392b", lw=0.8, ls="--", label=f"flag: A < {flag_below:g}")
    for st in stretches(s):
        i0 = int(np.searchsorted(s.steps, st["first_step"]))
        i1 = int(np.searchsorted(s.steps, st["last_step"]))
        ax.axvspan(x[i0] - 0.1, x[i1] + 0.1, color="#e74c3c", alpha=0.18, lw=0)
    if s.mistakes is not None and s.mistakes.any():
        lo = float(min(s.advantage.min(), flag_below))
        ax.plot(x[s.mistakes], np.full(int(s.mistakes.sum()), lo * 1.08), "|", color="black", ms=8,
                label="demonstrator's mistake (truth)")
    if s.takeovers is not None and s.takeovers.any():  # a coached bag: where the person drove
        hi = float(max(s.advantage.max(), 0.0))
        ax.plot(x[s.takeovers], np.full(int(s.takeovers.sum()), hi + 0.05 * abs(hi or 1.0)), "s", color="#e67e22",
                ms=3, label="the person drove (takeover)")
    ax.set_xlabel("s since the episode's first observation" if s.record_episode is not None
                  else "s since the segment's first observation (aligned by arrival)")
    ax.set_ylabel("A")
    ax.legend(loc="lower left", fontsize=10, ncol=3, frameon=False)
    return _png(fig)


def bag_timeline(plt, scored: list[EpisodeScores], alpha: float, flag_below: float) -> str:
    fig, ax = plt.subplots(figsize=(11, 2.4))
    offset = 0
    for s in scored:
        x = offset + np.arange(len(s))
        ax.plot(x, s.advantage, lw=0.7, color="#1f5fa8")
        if s.flags.any():
            ax.plot(x[s.flags], s.advantage[s.flags], ".", ms=2.5, color="#c0392b")
        offset += len(s)
        ax.axvline(offset - 0.5, color="#bbb", lw=0.4)
    ax.axhline(flag_below, color="#c0392b", lw=0.8, ls="--")
    ax.set_xlabel("demonstrated step (episodes in bag order, grey lines between them)")
    ax.set_ylabel("A(s,a)")
    return _png(fig)


def roc_figure(plt, scored: list[EpisodeScores]) -> str:
    labels = np.concatenate([s.mistakes for s in scored])
    fig, ax = plt.subplots(figsize=(4.2, 4.0))
    for name, v in suspicions(scored).items():
        order = np.argsort(-v, kind="mergesort")
        tp = np.concatenate([[0], np.cumsum(labels[order])]) / max(labels.sum(), 1)
        fp = np.concatenate([[0], np.cumsum(~labels[order])]) / max((~labels).sum(), 1)
        ax.plot(fp, tp, label=name)
    ax.plot([0, 1], [0, 1], color="#999", lw=0.6, ls=":")
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate (mistakes found)")
    ax.legend(fontsize=10, loc="lower right")
    return _png(fig)


# ------------------------------------------------------------------ JSON


def _moment_dict(m: Moment, scored: list[EpisodeScores]) -> dict:
    s = scored[m.episode]
    a, g = int(s.actions[m.t]), int(s.policy_actions[m.t])
    return {"episode": m.episode, "record_episode": s.record_episode, "step": int(s.steps[m.t]),
            "stamp_ns": int(s.stamps_ns[m.t]), "source": s.source, "advantage": float(s.advantage[m.t]),
            "action": actions.ACTION_NAMES[a], "action_prob": float(s.taken_prob[m.t]),
            "policy_action": actions.ACTION_NAMES[g], "policy_prob": float(s.policy_prob[m.t]),
            "reward": float(s.rewards[m.t]),
            "mistake": None if s.mistakes is None else bool(s.mistakes[m.t]), "frames": sorted(m.frames)}


def summary_dict(rep: ReportInput) -> dict:
    flags = np.concatenate([s.flags for s in rep.scored])
    adv = np.concatenate([s.advantage for s in rep.scored])
    quality = np.array([s.quality for s in rep.scored])
    worst = np.argsort(quality, kind="mergesort")[:5]
    return {"episodes": len(rep.scored), "steps": int(len(flags)), "flagged_steps": int(flags.sum()),
            "flagged_fraction": float(flags.mean()), "mean_advantage": float(adv.mean()),
            "mean_quality": float(quality.mean()),
            "stretches": int(sum(len(stretches(s)) for s in rep.scored)),
            "mean_return": float(np.mean([s.rewards.sum() for s in rep.scored])),
            "worst_episodes": [int(i) for i in worst]}


def report_json(rep: ReportInput) -> dict:
    return {
        "bags": rep.bags, "obs": rep.obs, "model": rep.model, "alpha": rep.alpha, "flag_below": rep.flag_below,
        "rule": "A(s,a) = Q(s,a) - V_Q(s) = alpha * log pi_Q(a|s); a step is flagged where A(s,a) < flag_below",
        "summary": summary_dict(rep), "truth": rep.truth, "notes": rep.notes,
        "worst_moments": [_moment_dict(m, rep.scored) for m in rep.moments],
        "episodes": [{
            "episode": s.index, "record_episode": s.record_episode, "source": s.source, "steps": len(s),
            "return": float(s.rewards.sum()), "quality": s.quality, "mean_advantage": float(s.advantage.mean()),
            "flagged_steps": int(s.flags.sum()),
            **({"mistakes": int(s.mistakes.sum())} if s.mistakes is not None else {}),
            "start_ns": int(s.stamps_ns[0]), "end_ns": int(s.stamps_ns[-1]), "stretches": stretches(s),
            "step_index": s.steps.tolist(), "stamps_ns": s.stamps_ns[:-1].tolist(),
            "advantage": [round(float(v), 5) for v in s.advantage],
            "actions": s.actions.tolist(), "policy_actions": s.policy_actions.tolist(),
        } for s in rep.scored],
    }


# ------------------------------------------------------------------ HTML

_CSS = """
body{font-family:system-ui,sans-serif;margin:24px auto;max-width:1100px;color:#222;line-height:1.4}
h1{font-size:1.5em;margin-bottom:0}h2{border-bottom:1px solid #ddd;padding-bottom:2px;margin-top:1.6em}
.sub{color:#666;margin-top:4px}table{border-collapse:collapse;margin:8px 0}
td,th{border:1px solid #ddd;padding:3px 8px;text-align:right;font-size:0.92em}th{background:#f4f4f4}
td.l,th.l{text-align:left}.bad{color:#c0392b;font-weight:600}.ok{color:#1e8449}
.moments{display:flex;flex-wrap:wrap;gap:12px}.moment{border:1px solid #ddd;border-radius:6px;padding:8px;width:520px}
.moment img{image-rendering:pixelated;margin-right:4px;border:1px solid #ccc}.frames{display:flex;gap:4px}
.cap{font-size:0.75em;color:#666;text-align:center}details{margin:6px 0}summary{cursor:pointer}
pre{background:#f7f7f7;padding:8px;font-size:0.85em;overflow-x:auto}img.fig{max-width:100%}
"""


def _e(text) -> str:
    return html.escape(str(text))


def _img(b64: str, cls: str = "fig", alt: str = "") -> str:
    return f'<img class="{cls}" alt="{_e(alt)}" src="data:image/png;base64,{b64}">'


def _secs(ns: int) -> str:
    return f"{ns * 1e-9:.1f} s"


def _truth_html(rep: ReportInput, plt) -> str:
    if rep.truth is None:
        return ("<h2>Against the truth</h2><p>This bag does not mark the demonstrator's mistakes "
                "(only <code>nac-demos --corrupt</code> bags do), so the flags cannot be scored here.</p>")
    t = rep.truth
    rows = "".join(f"<tr><td class=l>{_e(n)}</td><td>{v['auroc']:.3f}</td><td>{v['precision_at_top']:.3f}</td></tr>"
                   for n, v in t["scorers"].items())
    return (f"<h2>Against the truth</h2><p>{t['mistakes']} of {t['steps']} steps ({100 * t['base_rate']:.1f} %) were "
            f"the demonstrator's deliberate worst action. AUROC: the chance that a random mistake is more suspect "
            f"than a random good step; precision: the share of mistakes among the {100 * t['top_fraction']:.0f} % "
            f"most suspect steps.</p><table><tr><th class=l>scorer (suspicion)</th><th>AUROC</th>"
            f"<th>precision at top {100 * t['top_fraction']:.0f} %</th></tr>{rows}</table>"
            + _img(roc_figure(plt, rep.scored), alt="ROC curves"))


def _moment_html(m: Moment, rep: ReportInput) -> str:
    d = _moment_dict(m, rep.scored)
    truth = "" if d["mistake"] is None else (
        ' · <span class="bad">a deliberate mistake</span>' if d["mistake"] else ' · <span class="ok">not a marked mistake</span>')
    frames = "".join(f'<div>{_img(_frame_png(m.frames[k]), "", k)}<div class=cap>{_e(k)}</div></div>'
                     for k in ("t−1", "t", "t+1") if k in m.frames)
    frames = f"<div class=frames>{frames}</div>" if frames else "<p class=cap>(no camera frame in the bag)</p>"
    where = (f"episode {d['record_episode']} step {d['step']}" if d["record_episode"] is not None
             else f"segment {d['episode']} step {d['step']}")
    return (f"<div class=moment><b>{_e(where)}</b> at {_secs(d['stamp_ns'])} · A = {d['advantage']:.3f}{truth}<br>"
            f"demonstrated <b>{_e(d['action'])}</b> (π_Q {d['action_prob']:.3f}); the policy would "
            f"<b>{_e(d['policy_action'])}</b> (π_Q {d['policy_prob']:.2f}); reward {d['reward']:.2f}{frames}</div>")


def _episodes_html(rep: ReportInput, plt, progress: bool) -> str:
    marked = rep.scored and rep.scored[0].mistakes is not None
    rows, blocks = [], []
    order = sorted(range(len(rep.scored)), key=lambda i: rep.scored[i].quality)
    for i in tqdm(order, desc="nac-inspect report", unit="ep", disable=not progress, dynamic_ncols=True):
        s = rep.scored[i]
        st = stretches(s)
        name = f"episode {s.record_episode}" if s.record_episode is not None else f"segment {s.index}"
        cls = "bad" if s.quality < 0.8 else ""
        rows.append(f"<tr><td class=l><a href='#ep{s.index}'>{_e(name)}</a></td><td>{len(s)}</td>"
                    f"<td>{s.rewards.sum():.1f}</td><td class='{cls}'>{100 * s.quality:.0f} %</td>"
                    f"<td>{s.advantage.mean():.3f}</td><td>{len(st)}</td>"
                    + (f"<td>{int(s.mistakes.sum())}</td>" if marked else "") + "</tr>")
        spans = "".join(f"<li>{_secs(x['start_ns'])} – {_secs(x['end_ns'])}: steps {x['first_step']}–{x['last_step']} "
                        f"({x['steps']}), lowest A {x['min_advantage']:.3f}"
                        + (f", {x['mistakes']} marked mistake(s)" if "mistakes" in x else "") + "</li>" for x in st)
        blocks.append(f"<details id='ep{s.index}'{' open' if i in order[:3] else ''}><summary>{_e(name)} — quality "
                      f"{100 * s.quality:.0f} %, {len(st)} flagged stretch(es), {_e(Path(s.source).name)}</summary>"
                      + _img(episode_timeline(plt, s, rep.alpha, rep.flag_below), alt=name)
                      + (f"<ul>{spans}</ul>" if spans else "<p>nothing flagged</p>") + "</details>")
    head = ("<tr><th class=l>episode</th><th>steps</th><th>return</th><th>quality</th><th>mean A</th>"
            "<th>flagged stretches</th>" + ("<th>true mistakes</th>" if marked else "") + "</tr>")
    return (f"<h2>Episodes</h2><p>Worst first. Quality: the share of the episode's steps not flagged.</p>"
            f"<table>{head}{''.join(rows)}</table>{''.join(blocks)}")


def write_report(rep: ReportInput, out_dir: Path, progress: bool = True) -> tuple[Path, Path]:
    """``report.html`` and ``report.json`` in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    plt = pyplot()
    summ = summary_dict(rep)
    (out_dir / REPORT_JSON).write_text(json.dumps(report_json(rep), indent=1) + "\n")
    model = ", ".join(f"{k}: {v}" for k, v in rep.model.items())
    worst = "".join(f"<li>episode {rep.scored[i].record_episode if rep.scored[i].record_episode is not None else i}: "
                    f"quality {100 * rep.scored[i].quality:.0f} %</li>" for i in summ["worst_episodes"])
    notes = "".join(f"<li>{_e(n)}</li>" for n in rep.notes)
    moments = "".join(_moment_html(m, rep) for m in rep.moments)
    body = (
        f"<h1>nac-inspect: {_e(', '.join(Path(b).name for b in rep.bags))}</h1>"
        f"<p class=sub>{_e(', '.join(rep.bags))}</p>"
        f"<h2>Summary</h2><p><b>{summ['flagged_steps']}</b> of {summ['steps']} demonstrated steps flagged "
        f"({100 * summ['flagged_fraction']:.1f} %) in {summ['stretches']} stretch(es) over {summ['episodes']} episodes; "
        f"mean episode quality {100 * summ['mean_quality']:.0f} %. A step is flagged where its soft advantage under "
        f"the policy NAC learned from this bag, A(s,a) = Q(s,a) − V_Q(s) = α log π_Q(a|s) (α = {rep.alpha:g}), is "
        f"below {rep.flag_below:g}: the demonstrated action costs more than {-rep.flag_below:g} units of return "
        f"against what the policy would do.</p>"
        f"<p>Scorer: {_e(model)}; {_e(rep.obs)} observations.</p>"
        f"<p>Lowest-quality episodes:</p><ul>{worst}</ul>{f'<ul>{notes}</ul>' if notes else ''}"
        f"<details><summary>dataset</summary><pre>{_e(rep.dataset_summary)}</pre></details>"
        + _img(bag_timeline(plt, rep.scored, rep.alpha, rep.flag_below), alt="bag timeline")
        + _truth_html(rep, plt)
        + f"<h2>The {len(rep.moments)} worst moments</h2><p>The steps with the lowest advantage (at least 3 steps "
          f"apart), with the camera before the step (t−1, t) and after it (t+1).</p><div class=moments>{moments}</div>"
        + _episodes_html(rep, plt, progress)
    )
    page = (f"<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>nac-inspect report</title>"
            f"<style>{_CSS}</style></head><body>{body}</body></html>\n")
    (out_dir / REPORT_HTML).write_text(page, encoding="utf-8")
    return out_dir / REPORT_HTML, out_dir / REPORT_JSON
