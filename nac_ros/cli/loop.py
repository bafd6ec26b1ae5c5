"""nac-loop: bring the driving loop up with one command, and down with Ctrl-C.

    nac-loop teleop                                  # real-time sim + browser cockpit (drive, record)
    nac-loop drive --checkpoint runs/x/policy.pt     # sim + policy_node, the cockpit to watch
    nac-loop drive --checkpoint runs/x/policy.pt --learn --record bags/x   # ... and it keeps learning
    nac-loop coach --checkpoint runs/x/policy.pt --record bags/c   # the policy drives, you take over

``teleop`` starts sim_node in real time and cockpit_node, and prints the page's address: drive with
the keyboard or a gamepad, start and stop recordings there (bags land in ``--bag-dir``). ``drive``
starts sim_node (lock-step: one step per command) and policy_node with a trained policy, the cockpit
watching (``--no-cockpit`` to leave it out) and, with ``--record BAG``, recorder_node (the drive starts once the
recorder is connected to each of the sim's topics, so the bag holds it from the first step). With ``--learn``
policy_node fine-tunes as it drives (``learn:=true``: checkpoints in ``--learn-dir``, resumed when
started again; ``--record`` keeps its experience as a bag for nac-train). Ctrl-C (or SIGTERM) stops every node, the
recorders first, so their bags are closed. The nodes' own output is shown prefixed with their name.

``coach`` starts sim_node in real time (5 Hz), policy_node advising (drive:=false) and cockpit_node as
the coach (coach:=true, nodes/cockpit/coach.py): once start is pressed on the page (or with
``--autostart``) the policy drives; holding any driving key takes over at once, and ``--grace`` seconds
after the last key is released the policy drives again. Each step record says who acted (``actor``)
and what the policy wanted (``policy_action``); ``--record`` and ``--learn`` work as in ``drive``.
"""
from __future__ import annotations

import argparse
import shutil
import signal
import time
from pathlib import Path

from nac_ros.bags import topics
from nac_ros.cli.common import fail
from nac_ros.learning.checkpoint import checkpoint_problem
from nac_ros.nodes.cockpit.coach import GRACE_S
from nac_ros.nodes.launch import STOP_SIGNALS, Launcher, NodeSpec, interrupt_on_stop_signals, run_until_interrupted

PROG = "nac-loop"
READY = {"sim_node": "sim_node ready", "policy_node": "policy_node ready", "cockpit_node": "cockpit at",
         "recorder_node": "recording"}
START_TIMEOUT_S = 120.0  # a cold start imports torch and PyBullet on a busy machine
# Chromium-family browsers (the cockpit is tested in Debian's chromium) and Firefox, by their commands.
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "microsoft-edge",
            "brave-browser", "firefox")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = p.add_subparsers(dest="mode", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--seed", type=int, default=0, help="track seed")
    common.add_argument("--reward", choices=("lane", "speed2"), default="lane")
    common.add_argument("--host", default="127.0.0.1", help="address the cockpit listens on")
    common.add_argument("--port", type=int, default=8765, help="the cockpit's port")
    teleop = sub.add_parser("teleop", parents=[common], help="drive in the browser and record demonstrations",
                            formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    teleop.add_argument("--bag-dir", type=Path, default=Path("bags"), help="where the cockpit writes recordings")
    teleop.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    policy = argparse.ArgumentParser(add_help=False)  # what drive and coach share
    policy.add_argument("--checkpoint", type=Path, required=True, help="policy.pt from nac-train")
    policy.add_argument("--sample", action="store_true", help="sample π_Q instead of the greedy action")
    policy.add_argument("--record", type=Path, default=None, help="also record the drive to this bag folder")
    drive = sub.add_parser("drive", parents=[common, policy], help="a trained policy drives",
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    drive.add_argument("--realtime", action="store_true",
                       help="the real-time sim at 5 Hz (default: lock-step, one step per command; in real time a "
                            "policy that stands still waits with the sim, which steps only while the car is driven)")
    drive.add_argument("--no-cockpit", action="store_true", help="no browser page")
    coach = sub.add_parser("coach", parents=[common, policy], formatter_class=argparse.ArgumentDefaultsHelpFormatter,
                           help="the policy drives the real-time sim; hold a key in the cockpit to take over")
    coach.add_argument("--autostart", action="store_true", help="the policy drives at once (else: press start on the page)")
    coach.add_argument("--grace", type=float, default=GRACE_S,
                       help="seconds the person keeps the car after releasing the keys")
    for mode in (drive, coach):
        add_learning_options(mode)
    return p


def add_learning_options(mode: argparse.ArgumentParser) -> None:
    """--learn and its options (drive, coach)."""
    mode.add_argument("--learn", action="store_true",
                      help="keep fine-tuning while driving (policy_node learn:=true; needs the checkpoint.pt of the "
                           "nac-train run beside --checkpoint)")
    mode.add_argument("--learn-dir", type=Path, default=None,
                      help="--learn: the fine-tuning run's folder, resumed if it holds a checkpoint "
                           "(default: ros_finetune beside --checkpoint)")
    mode.add_argument("--learn-steps", type=int, default=0,
                      help="--learn: environment steps to fine-tune beyond the checkpoint's (0: the run's own budget)")


def plan(args: argparse.Namespace) -> list[NodeSpec]:
    """The nodes to start, in order (they stop in reverse)."""
    lockstep = args.mode == "drive" and not args.realtime  # the policy acts once per observation
    sim = {"mode": "lockstep" if lockstep else "realtime", "seed": args.seed, "reward": args.reward}
    cockpit = {"host": args.host, "port": args.port}
    if args.mode == "teleop":
        return [NodeSpec("sim_node", sim),
                NodeSpec("cockpit_node", {**cockpit, "bag_dir": str(args.bag_dir), "storage": args.storage})]
    nodes = [NodeSpec("sim_node", sim)]
    if args.record is not None:
        nodes.insert(0, NodeSpec("recorder_node", {"output": str(args.record)}))  # before the sim: misses nothing
    policy = {"checkpoint": str(args.checkpoint), "sample": args.sample}
    if args.mode == "coach":
        policy["drive"] = False  # it advises; the cockpit's coach decides who drives
    if args.learn:
        policy["learn"] = True
        policy["learn_steps"] = args.learn_steps
        if args.learn_dir is not None:
            policy["learn_dir"] = str(args.learn_dir)
    nodes.append(NodeSpec("policy_node", policy))
    if args.mode == "coach":
        nodes.append(NodeSpec("cockpit_node", {**cockpit, "coach": True, "autostart": args.autostart,
                                               "grace_s": float(args.grace)}))
    elif not args.no_cockpit:
        nodes.append(NodeSpec("cockpit_node", {**cockpit, "drive": False}))
    return nodes


def check(args: argparse.Namespace) -> str | None:
    if not 0 < args.port < 65536:
        return f"--port must be 1..65535, got {args.port}"
    if args.mode == "coach" and not 0.0 <= args.grace <= 60.0:
        return f"--grace must be 0..60 s, got {args.grace}"
    if args.mode in ("drive", "coach"):
        if not args.checkpoint.exists():
            return f"--checkpoint {args.checkpoint}: no such file (train one with nac-train)"
        if args.record is not None and args.record.exists():
            return f"--record {args.record} already exists; refusing to overwrite it"
        if args.checkpoint.suffix != ".onnx" and (problem := checkpoint_problem(args.checkpoint)):
            return f"--checkpoint: {problem}"  # a folder, results.json, a replay file: what to pass instead
        if args.learn and not (args.checkpoint.parent / "checkpoint.pt").is_file() and not (
                args.learn_dir is not None and (args.learn_dir / "checkpoint.pt").is_file()):
            return (f"--learn: no checkpoint.pt beside {args.checkpoint} (learning starts from a nac-train run's "
                    "checkpoint)")
        if args.learn_steps < 0:
            return f"--learn-steps must be >= 0, got {args.learn_steps}"
        if not args.learn and (args.learn_dir is not None or args.learn_steps):
            return "--learn-dir and --learn-steps go with --learn"
    return None


def recorder_matched_the_sim(launcher: Launcher, timeout: float) -> str | None:
    """Wait until recorder_node has a publisher matched on each sim_node topic it records; the first topic
    still unmatched at ``timeout``, or None. (A lock-step drive that started before would be missing from
    the bag: DDS delivers a volatile topic's messages only from the match on, and discovery under load
    can take a few seconds.)"""
    from nac_ros.nodes.recorder_node import MATCHED_LINE  # rclpy and rosbags: only when recording

    deadline = time.monotonic() + timeout
    for spec in topics.SIM_TOPICS:
        if spec in topics.TRAINING_TOPICS:  # what recorder_node records by default
            if not launcher.wait_for_line("recorder_node", f"{MATCHED_LINE} {spec.absolute} ",
                                          max(0.0, deadline - time.monotonic())):
                return spec.absolute
    return None


def browser_hint(port: int) -> str | None:
    """What to do when this machine has no browser to open the cockpit in (a server, a fresh container);
    None when one is on PATH."""
    if any(shutil.which(name) for name in BROWSERS):
        return None
    return (f"{PROG}: no web browser on this machine ({', '.join(BROWSERS[:3])}, firefox): install one "
            f"(Debian/Ubuntu: sudo apt install chromium), or open the page from your own computer through "
            f"ssh -L {port}:127.0.0.1:{port} <this machine> and http://127.0.0.1:{port}/ there")


def start_and_run(args: argparse.Namespace, launcher: Launcher) -> int:
    """Start the nodes one by one (each must say it is ready), then run until Ctrl-C or a node dies."""
    try:
        for spec in plan(args):
            launcher.start(spec)
            if not launcher.wait_for_line(spec.name, READY[spec.name], START_TIMEOUT_S):
                launcher.say(f"{PROG}: {spec.name} did not start; stopping the others")
                return 1
            if spec.name == "sim_node" and args.mode != "teleop" and args.record is not None:
                unmatched = recorder_matched_the_sim(launcher, START_TIMEOUT_S)
                if unmatched is not None:
                    launcher.say(f"{PROG}: recorder_node found no publisher on {unmatched} within "
                                 f"{START_TIMEOUT_S:.0f} s of sim_node starting; stopping the others")
                    return 1
                launcher.say(f"{PROG}: recorder_node is connected to sim_node; the drive starts")
    except KeyboardInterrupt:
        launcher.say(f"{PROG}: interrupted while starting")
        return 130
    if args.mode == "coach":
        start = "the policy drives" if args.autostart else "press start and the policy drives"
        launcher.say(f"{PROG} coach: open http://{args.host}:{args.port}/ in a browser: {start}; hold any driving "
                     "key to take over, release it to hand back; Ctrl-C stops every node")
        if (hint := browser_hint(args.port)) is not None:
            launcher.say(hint)
    elif args.mode == "teleop" or not args.no_cockpit:
        launcher.say(f"{PROG} {args.mode}: open http://{args.host}:{args.port}/ in a browser; Ctrl-C stops every node")
        if (hint := browser_hint(args.port)) is not None:
            launcher.say(hint)
    else:
        launcher.say(f"{PROG} {args.mode}: the policy drives; Ctrl-C stops every node")
    return run_until_interrupted(launcher)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    problem = check(args)
    if problem:
        return fail(PROG, problem)
    launcher = Launcher()
    interrupt_on_stop_signals()
    try:
        rc = start_and_run(args, launcher)
    finally:
        launcher.say(f"{PROG}: stopping")
        for sig in STOP_SIGNALS:  # a second Ctrl-C cannot cut a recorder's close short
            signal.signal(sig, signal.SIG_IGN)
        for name, code in launcher.stop_all():
            how = "while starting" if code == -signal.SIGTERM else f"(exit {code})"
            launcher.say(f"{PROG}: {name} stopped {how}")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
