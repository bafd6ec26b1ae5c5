"""nac-train: demonstration bags → pretrain → online fine-tune in the in-process sim → policy.pt.

    nac-train --bag bags/demo_mixed --algo nac --obs state --out runs/demo

Reads the bags (nac_ros/bags/reader.py), rebuilds the track they were recorded on from their
``track/description``, pretrains for ``--pretrain-steps`` updates on the demonstrations, fine-tunes
for ``--online-steps`` environment steps in that track (paper Alg. 1), evaluates greedily against
the demonstrations' own mean return, and leaves in ``--out``: ``policy.pt`` (for policy_node),
``checkpoint.pt`` (+ ``replay-<env step>.npz``) for ``--resume``, ``config.json``, ``metrics.csv``,
TensorBoard logs, ``learning_curve.png`` and ``results.json``.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nac_ros.bags.images import DEFAULT_IMAGE_FIT, IMAGE_FITS
from nac_ros.bags.reader import BagError, BagTopics, DemoDataset, read_bags
from nac_ros.bags.takeovers import TAKEOVERS, coaching_summary, takeover_demonstrations
from nac_ros.cli.common import fail
from nac_ros.experiments.advice import Recording, policy_advice, recording_advice
from nac_ros.learning.checkpoint import CheckpointError
from nac_ros.learning.config import (
    METHODS,
    TRAIN_PRESETS,
    LearnerConfig,
    load_config_json,
    parse_overrides,
    train_preset,
)

if TYPE_CHECKING:  # torch and PyBullet load after the argument and bag checks: a typo is refused at once
    from nac_ros.learning.evaluate import EvalResult
    from nac_ros.learning.learner import Learner
    from sim.env import TrackEnv

PROG = "nac-train"
ALGO_ALIASES = {"softq": "soft_q", "bc_q": "bc", "pclr": "pcl_r"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--bag", action="append", required=True, type=Path, help="demonstration bag (repeatable)")
    p.add_argument("--algo", default="nac", help=f"one of {', '.join(METHODS)} (softq = soft_q)")
    p.add_argument("--obs", choices=("pixels", "state"), default="pixels")
    p.add_argument("--image-fit", choices=IMAGE_FITS, default=None,
                   help=f"how non-square camera frames become square (policy_node's image_fit must match); "
                        f"default {DEFAULT_IMAGE_FIT}, on --resume the run's own")
    p.add_argument("--reward", choices=("bag", "lane", "speed2"), default="bag",
                   help="take the reward from the bag, or recompute it from odometry + track description")
    p.add_argument("--preset", choices=TRAIN_PRESETS, default="quick")
    p.add_argument("--pretrain-steps", type=int, default=None, help="updates on the demonstrations (k)")
    p.add_argument("--online-steps", type=int, default=None, help="environment steps of fine-tuning")
    p.add_argument("--eval-episodes", type=int, default=None)
    p.add_argument("--eval-interval", type=int, default=None,
                   help="greedy evaluation every N updates (pretraining) / environment steps (fine-tuning)")
    p.add_argument("--from-scratch", action="store_true",
                   help="no demonstrations: the bag only names the track and reward; no pretraining")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="overrides",
                   help="override one LearnerConfig field of the preset (repeatable), e.g. --set nac_n_step=10 "
                        "--set target_tau=0.005; docs/LEARNING.md lists them")
    p.add_argument("--takeovers", choices=TAKEOVERS, default="all",
                   help="a coached bag (nac-loop coach): every step is a demonstration (all), or only the steps the "
                        "person drove (person: HG-DAgger's choice)")
    p.add_argument("--drop-flagged", type=float, default=None, metavar="FRACTION",
                   help="train on the demonstrations without this fraction of their steps, those with the lowest "
                        "soft advantage under NAC trained on the bag first (nac-inspect's score; in OUT/flagged-by)")
    p.add_argument("--flagged-by", type=Path, default=None, metavar="POLICY",
                   help="--drop-flagged: score with this policy.pt instead of training NAC first")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="torch device: auto (cuda when there is one), cpu, cuda, cuda:1")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (logs only)")
    for field in BagTopics.__dataclass_fields__:
        p.add_argument(f"--topic-{field.replace('_', '-')}", default=getattr(BagTopics(), field), metavar="NAME",
                       help=f"topic of the {field.replace('_', ' ')} messages")
    return p


def resolve_device(name: str) -> str:
    """--device: ``auto`` is cuda when torch sees a GPU; a named device must exist here."""
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError as exc:
        raise ValueError(f"--device {name!r} is not a torch device ({exc})") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name!r}: torch sees no CUDA GPU on this machine")
    return name


def check_args(args: argparse.Namespace, method: str) -> str | None:
    """What is wrong with the arguments and --out before any bag is read, or None."""
    if method not in METHODS:
        return f"--algo must be one of {', '.join(METHODS)} (or softq), got {args.algo!r}"
    if args.from_scratch and args.pretrain_steps:
        return "--from-scratch has no demonstrations to pretrain on; drop --pretrain-steps"
    if (args.out / "checkpoint.pt").exists() and not args.resume:
        return f"{args.out} already holds a run; pass --resume to continue it or choose another --out"
    if args.resume and not (args.out / "checkpoint.pt").exists():
        return f"--resume: no checkpoint.pt in {args.out}"
    if args.drop_flagged is not None and not 0.0 <= args.drop_flagged < 1.0:
        return f"--drop-flagged must be a fraction in [0, 1), got {args.drop_flagged}"
    if args.drop_flagged is not None and args.from_scratch:
        return "--from-scratch has no demonstrations to clean; drop --drop-flagged"
    if args.resume and (problem := resolve_image_fit(args)) is not None:
        return problem
    if args.flagged_by is not None and (args.drop_flagged is None or not args.flagged_by.is_file()):
        return (f"--flagged-by {args.flagged_by}: no such file" if args.drop_flagged is not None
                else "--flagged-by scores the steps --drop-flagged drops; pass --drop-flagged FRACTION")
    return None


def resolve_image_fit(args: argparse.Namespace) -> str | None:
    """--resume: the bags are read with the crop rule the run was trained with (its config.json), so an
    --image-fit that differs is refused rather than feeding the network other pixels; the problem or None."""
    try:
        run_fit = load_config_json(args.out / "config.json").image_fit
    except ValueError as exc:
        return f"--resume: {exc}"
    if args.image_fit is not None and args.image_fit != run_fit:
        return (f"--image-fit {args.image_fit}: the run in {args.out} was trained on frames made square by "
                f"{run_fit}, and a resumed run keeps its rule; drop --image-fit or choose another --out")
    args.image_fit = run_fit
    return None


def bag_topics(args: argparse.Namespace) -> BagTopics:
    return BagTopics(**{f: getattr(args, f"topic_{f}") for f in BagTopics.__dataclass_fields__})


def new_config(args: argparse.Namespace, method: str) -> LearnerConfig:
    """The --preset's config with the command line's overrides; ValueError names a bad one."""
    cfg = train_preset(args.preset, args.obs, method)
    overrides = {"seed": args.seed, "progress": not args.no_progress, "device": resolve_device(args.device),
                 "image_fit": args.image_fit}
    if args.pretrain_steps is not None:
        overrides["pretrain_updates"] = args.pretrain_steps
    if args.online_steps is not None:
        overrides["online_steps"] = args.online_steps
    if args.eval_episodes is not None:
        overrides["eval_episodes"] = args.eval_episodes
    if args.eval_interval is not None:
        overrides["eval_interval"] = args.eval_interval
    if args.from_scratch:
        overrides["pretrain_updates"] = 0
    overrides.update(parse_overrides(args.overrides))  # --set last: it names the field explicitly
    return replace(cfg, **overrides)


def drop_flagged(args: argparse.Namespace, data: DemoDataset, env: TrackEnv) -> DemoDataset:
    """--drop-flagged: the demonstrations without their most suspect steps, scored by --flagged-by or by
    NAC trained on the bag with the run's preset, observations and seed (kept in OUT/flagged-by, which a
    --resume reuses)."""
    from nac_ros.experiments import inspect

    scorer = args.flagged_by if args.flagged_by is not None else args.out / "flagged-by" / "policy.pt"
    if scorer.is_file():
        q_net, scorer_cfg = inspect.load_scorer(scorer, data)
        alpha = scorer_cfg.alpha
    else:
        scorer_cfg = replace(new_config(args, "nac"), eval_interval=0, checkpoint_interval=0)
        q_net, alpha = inspect.train_on_bag(data, scorer_cfg, scorer.parent, env), scorer_cfg.alpha
    cleaned, dropped = inspect.clean_dataset(data, q_net, alpha, args.drop_flagged)
    print(f"--drop-flagged {args.drop_flagged:g}: dropped {dropped} of {data.transitions} steps, those with the lowest "
          f"soft advantage under {scorer}; {len(data.episodes)} episodes -> {len(cleaned.episodes)} pieces")
    return cleaned


def print_interrupted(learner: Learner, out: Path) -> None:
    print(f"\nnac-train: interrupted at update {learner.updates}, env step {learner.env_steps}; the last "
          f"checkpoint in {out} (every {learner.cfg.checkpoint_interval or 'end of phase'}) continues with: "
          f"nac-train --bag ... --out {out} --resume", file=sys.stderr)


def print_summary(out: Path, cfg: LearnerConfig, metrics: list[dict], demo_return: float, final: EvalResult,
                  recording: Recording) -> None:
    """The evaluations during training, the final one against the demonstrations, what the recording and
    the policy's crashes suggest (nac_ros/experiments/advice.py), and where the files are."""
    evals = [r for r in metrics if r["name"] == "charts/eval_return"]
    demo_length = recording.mean_length
    if evals:
        other = {(r["name"], r["phase"], r["update"], r["env_step"]): r["value"] for r in metrics}
        print("\ngreedy evaluations during training (mean return over "
              f"{cfg.eval_episodes} episodes; demonstrations: {demo_return:.2f}, episodes of {demo_length:.0f} steps)")
        print(f"  {'phase':<9}{'update':>8}{'env step':>10}{'return':>10}{'crashed':>9}{'length':>8}")
        for r in evals:
            key = (r["phase"], r["update"], r["env_step"])
            crashed, length = other.get(("charts/eval_crash_share", *key)), other.get(("charts/eval_length", *key))
            print(f"  {r['phase']:<9}{r['update']:>8}{r['env_step']:>10}{r['value']:>10.2f}"
                  f"{'' if crashed is None else f'{crashed:.0%}':>9}{'' if length is None else f'{length:.0f}':>8}")
    verdict = "above" if final.mean_return > demo_return else "below"
    print(f"\nfinal greedy evaluation over {cfg.eval_episodes} episodes: mean return {final.mean_return:.2f} "
          f"± {final.ci95_return:.2f} (95 % interval of the mean; std {final.std_return:.2f}; {verdict} the "
          f"demonstrations' {demo_return:.2f}); crashed {final.crash_share:.0%}, mean episode length "
          f"{final.mean_length:.0f} steps (demonstrations: {demo_length:.0f})")
    for line in policy_advice(final.crash_share, final.mean_length, recording) + recording_advice(recording):
        print(f"advice: {line}")
    print(f"policy:         {out / 'policy.pt'}   (ros2 run nac_ros policy_node --ros-args -p checkpoint:={out / 'policy.pt'})")
    print(f"learning curve: {out / 'learning_curve.png'}")
    print(f"results:        {out / 'results.json'}   config: {out / 'config.json'}   logs: {out / 'metrics.csv'}, {out / 'tb'}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    method = ALGO_ALIASES.get(args.algo, args.algo)
    if (problem := check_args(args, method)) is not None:
        return fail(PROG, problem)
    args.image_fit = args.image_fit or DEFAULT_IMAGE_FIT  # --resume: the run's own (check_args)
    topics = bag_topics(args)
    try:
        data = read_bags(args.bag, obs=args.obs, reward=args.reward, topics=topics, image_fit=args.image_fit)
    except (BagError, ValueError) as exc:
        return fail(PROG, str(exc))
    print(data.summary())
    if (coached := coaching_summary(data)) is not None:
        print(f"{coached}; --takeovers {args.takeovers}: "
              + ("every step is a demonstration" if args.takeovers == "all" else "only the person's steps are"))
        data = takeover_demonstrations(data, args.takeovers)
    recording = Recording.of(data.episodes)  # before the replay buffer takes the episodes
    for line in recording_advice(recording):
        print(f"advice: {line}")
    if data.track_description is None:
        return fail(PROG, f"{args.bag[0]}: no {topics.track} message: the track to fine-tune on is unknown")
    return _train(args, method, data, recording, sys.argv if argv is None else [PROG, *argv])


def _train(args: argparse.Namespace, method: str, data: DemoDataset, recording: Recording, argv: list[str]) -> int:
    """Build the sims and the learner, fine-tune, evaluate, write the results: the exit status."""
    from nac_ros.experiments import training  # torch and PyBullet, now that the arguments and bags are good

    kind = training.reward_kind(data, args.reward)
    try:
        env, eval_env = training.track_envs(data, args.obs, kind)
    except (KeyError, TypeError, ValueError) as exc:
        return fail(PROG, f"{args.bag[0]}: track description cannot be used: {exc}")
    try:
        cfg = None if args.resume else new_config(args, method)  # a resumed run keeps its own config
    except ValueError as exc:
        return fail(PROG, str(exc))
    if args.drop_flagged:
        try:
            data = drop_flagged(args, data, env)
        except ValueError as exc:  # inspect.InspectError: a --flagged-by policy that cannot score the bag
            return fail(PROG, str(exc))
    command = {"argv": argv, "bags": [str(b) for b in args.bag]}
    try:
        learner, demos = training.start_learner(args.out, cfg, data, env, from_scratch=args.from_scratch,
                                                command=command)
    except CheckpointError as exc:
        return fail(PROG, f"--resume: {exc}")
    if learner.cfg.num_envs > 1:  # the sims in processes of their own (the ones above named the track)
        env.close()
        eval_env.close()
        env, eval_env = training.vector_envs(data, args.obs, kind, learner.cfg.num_envs)
    if not training.train(learner, demos, env, eval_env):
        print_interrupted(learner, args.out)
        for e in (env, eval_env):
            try:
                e.close()
            except Exception:  # a vector env's workers got the same Ctrl-C and are gone already
                pass
        return 130
    final = training.final_evaluation(learner, eval_env)
    metrics = training.write_results(args.out, learner.cfg, data, args.obs, kind, final, from_scratch=args.from_scratch)
    print_summary(args.out, learner.cfg, metrics, float(np.mean(data.returns)), final, recording)
    env.close()
    eval_env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
