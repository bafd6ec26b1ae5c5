"""nac-inspect: which parts of your demonstrations are bad, scored by NAC's soft advantage.

    nac-inspect --bag bags/teleop-20261216-190501            # trains NAC on it, writes bags/teleop-….inspect/
    nac-inspect --bag bags/mine --policy runs/mine/policy.pt # scores with a policy you trained
    nac-inspect --measure docs/results/inspect --seeds 5     # the check against the truth (make inspect-results)

Trains NAC on the bag (nac-train's quick preset; state observations when the bag has odometry and a
track description, else the camera), or loads ``--policy``, then scores every demonstrated step by
``A(s,a) = Q(s,a) − V_Q(s) = α log π_Q(a|s)`` and writes ``report.html`` (self-contained: open it in a
browser, no server) and ``report.json``: per episode a quality score and a timeline with its flagged
stretches (start / end stamps), the worst moments with their camera frames and what the policy would
have done, a summary of the bag; on bags that mark the demonstrator's mistakes (``nac-demos
--corrupt``), AUROC and precision against them, beside behaviour cloning's log-probability and the
step's reward.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

from nac_ros.bags.reader import BagError, BagTopics, read_bags
from nac_ros.cli.common import fail
from nac_ros.learning.config import TRAIN_PRESETS, train_preset

PROG = "nac-inspect"


def build_parser() -> argparse.ArgumentParser:
    from nac_ros.experiments.inspect_files import FLAG_BELOW, WORST_N

    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--bag", action="append", type=Path, help="demonstration bag (repeatable)")
    p.add_argument("--policy", type=Path, default=None,
                   help="score with this policy.pt / checkpoint.pt instead of training NAC on the bag")
    p.add_argument("--out", type=Path, default=None, help="report folder (default: <first bag>.inspect beside it)")
    p.add_argument("--obs", choices=("auto", "state", "pixels"), default="auto",
                   help="auto: state when the bag has odometry and a track description, else the camera")
    p.add_argument("--preset", choices=TRAIN_PRESETS, default="quick", help="nac-train preset of the scorer")
    p.add_argument("--pretrain-steps", type=int, default=None, help="updates on the demonstrations")
    p.add_argument("--online-steps", type=int, default=None,
                   help="environment steps of fine-tuning (needs the bag's track description)")
    p.add_argument("--no-baseline", action="store_true",
                   help="on bags that mark mistakes, do not train the behaviour-cloning baseline")
    p.add_argument("--flag-below", type=float, default=FLAG_BELOW,
                   help="flag a step where A(s,a) is below this (return units: what the demonstrated action "
                        "costs against the policy's soft value)")
    p.add_argument("--worst", type=int, default=WORST_N, help="how many worst moments to show")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--measure", type=Path, default=None, metavar="DIR",
                   help="instead of one bag: the check against the truth on 30 %% / 50 %% imperfect bags and "
                        "training on the cleaned ones; table and figure to DIR")
    p.add_argument("--seeds", type=int, default=5, help="--measure: seeds")
    p.add_argument("--work", type=Path, default=Path("runs/inspect-results"), help="--measure: bags and runs")
    for name in BagTopics.__dataclass_fields__:
        p.add_argument(f"--topic-{name.replace('_', '-')}", default=getattr(BagTopics(), name), metavar="NAME",
                       help=f"topic of the {name.replace('_', ' ')} messages")
    return p


def check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.measure is None and not args.bag:
        p.error("--bag is required (or --measure DIR)")
    if args.measure is not None and args.bag:
        p.error("--measure makes its own bags; drop --bag")
    if not math.isfinite(args.flag_below) or args.flag_below >= 0:
        p.error(f"--flag-below must be a negative number (A <= 0 always), got {args.flag_below}")
    if args.worst < 0 or args.seeds < 1:
        p.error("--worst must be >= 0 and --seeds >= 1")
    for name in ("pretrain_steps", "online_steps"):
        if getattr(args, name) is not None and getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0")


def bag_topics(args: argparse.Namespace) -> BagTopics:
    return BagTopics(**{f: getattr(args, f"topic_{f}") for f in BagTopics.__dataclass_fields__})


def choose_obs(args: argparse.Namespace, topics: BagTopics) -> str:
    """--obs auto: state observations when every bag has odometry and a track description."""
    if args.obs != "auto":
        return args.obs
    from nac_ros.bags.reader import bag_topic_names

    for bag in args.bag:
        present = bag_topic_names(bag)
        if topics.odom not in present or topics.track not in present:
            return "pixels"
    return "state"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_args(parser, args)
    if args.measure is not None:
        from nac_ros.experiments.inspect_results import measure

        table, figure = measure(args.work, args.measure, args.seeds, progress=not args.no_progress)
        print(table.read_text())
        print(f"table: {table}\nfigure: {figure}")
        return 0
    topics = bag_topics(args)
    if args.policy is not None and not args.policy.is_file():
        return fail(PROG, f"--policy {args.policy}: no such file")
    try:
        obs = choose_obs(args, topics)
        data = read_bags(args.bag, obs=obs, topics=topics)
    except (BagError, ValueError) as exc:
        return fail(PROG, str(exc))
    print(data.summary())
    from nac_ros.experiments import inspect
    from nac_ros.experiments.inspect_files import report_dir_for
    from nac_ros.experiments.inspect_report import ReportInput, write_report

    out = args.out if args.out is not None else report_dir_for(args.bag[0])
    if out.exists() and not out.is_dir():
        return fail(PROG, f"--out {out} exists and is not a folder")
    try:
        q_net, alpha, model, notes = scorer(args, data, obs, out)
        if args.policy is not None and not args.no_baseline:
            notes.append("the behaviour-cloning baseline is trained only with the scorer (not with --policy)")
    except (inspect.InspectError, ValueError) as exc:
        return fail(PROG, str(exc))
    scored = inspect.score_episodes(q_net, alpha, data, args.flag_below, progress=not args.no_progress)
    truth_marks = all(s.mistakes is not None for s in scored)
    if truth_marks and args.policy is None and not args.no_baseline:
        bc_cfg = replace(train_config(args, obs, "bc"), online_steps=0)
        inspect.add_bc_baseline(scored, inspect.train_on_bag(data, bc_cfg, out / "bc", None), data)
    moments = inspect.worst_moments(scored, args.worst)
    camera = topics.image if _has_topic(args.bag, topics.image) else None
    if camera is not None:
        inspect.attach_frames(moments, scored, camera)
    report = ReportInput([str(b) for b in args.bag], data.summary(), obs, model, alpha, args.flag_below, scored,
                         moments, inspect.truth_check(scored), camera, notes)
    html_path, json_path = write_report(report, out, progress=not args.no_progress)
    print_summary(report, html_path, json_path)
    return 0


def train_config(args: argparse.Namespace, obs: str, method: str):
    cfg = train_preset(args.preset, obs, method)
    overrides = {"seed": args.seed, "progress": not args.no_progress}
    if args.pretrain_steps is not None:
        overrides["pretrain_updates"] = args.pretrain_steps
    if args.online_steps is not None:
        overrides["online_steps"] = args.online_steps
    return replace(cfg, **overrides)


def scorer(args: argparse.Namespace, data, obs: str, out: Path):
    """(Q network, its α, how it came about, notes): ``--policy`` loaded, else NAC trained on the bag (in
    ``out/nac``), fine-tuned in the bag's track when the bag describes it."""
    from nac_ros.experiments import inspect, training

    if args.policy is not None:
        q_net, cfg = inspect.load_scorer(args.policy, data)
        return q_net, cfg.alpha, {"loaded": str(args.policy), "method": cfg.method}, []
    cfg = train_config(args, obs, "nac")
    notes, env = [], None
    if data.track_description is not None and cfg.online_steps:
        try:
            env = training.track_env(data, obs, training.reward_kind(data))
        except (KeyError, TypeError, ValueError) as exc:
            raise inspect.InspectError(f"{args.bag[0]}: track description cannot be used: {exc}") from exc
    elif cfg.online_steps:
        notes.append("the bag has no track description: NAC trained on the demonstrations only (no fine-tuning)")
    q_net = inspect.train_on_bag(data, cfg, out / "nac", env)
    if env is not None:
        env.close()
    model = {"trained": "nac", "preset": args.preset, "pretrain_updates": cfg.pretrain_updates,
             "online_steps": cfg.online_steps if env is not None else 0, "seed": cfg.seed,
             "policy": str(out / "nac" / "policy.pt")}
    return q_net, cfg.alpha, model, notes


def _has_topic(bags: list[Path], topic: str) -> bool:
    from nac_ros.bags.reader import bag_topic_names

    return all(topic in bag_topic_names(b) for b in bags)


def print_summary(report, html_path: Path, json_path: Path) -> None:
    from nac_ros.experiments.inspect_report import summary_dict

    s = summary_dict(report)
    print(f"\nflagged {s['flagged_steps']} of {s['steps']} steps ({100 * s['flagged_fraction']:.1f} %) in "
          f"{s['stretches']} stretch(es); mean episode quality {100 * s['mean_quality']:.0f} %")
    if report.truth is not None:
        t = report.truth
        print(f"against the {t['mistakes']} marked mistakes ({100 * t['base_rate']:.1f} % of steps):")
        for name, v in t["scorers"].items():
            print(f"  {name:<22} AUROC {v['auroc']:.3f}   precision at top {100 * t['top_fraction']:.0f} % "
                  f"{v['precision_at_top']:.3f}")
    print(f"report: {html_path}\njson:   {json_path}")


if __name__ == "__main__":
    raise SystemExit(main())
