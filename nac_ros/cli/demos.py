"""nac-demos: write demonstration bags straight from the scripted demonstrator (no DDS needed).

    nac-demos --out bags/expert_p30 --corrupt 0.3 --transitions 3000 --style expert --seed 0
    nac-demos --out bags/person --driver person --person-style normal --transitions 1500 --time-limit 400
    nac-demos --out bags/person --driver person --cockpit http://127.0.0.1:8765/ --transitions 1500
    nac-demos --out bags/person --driver person --launch-cockpit --track-seed 3 --time-limit 400 --transitions 1500
    nac-demos --out bags/coached --driver coach --checkpoint runs/mine/policy.pt --transitions 1500

With ``--driver coach`` a trained state policy drives and the person-like driver coaches it
(sim/coach.py: it takes over when the car is about to crash, leave the road, turn the wrong way or stand
still, and hands back once safe); each step record says who acted, as ``nac-loop coach`` records.

With ``--cockpit URL`` the person-like driver records through a running cockpit (``nac-loop teleop``)
in a real browser instead, as a person would (nac_ros/experiments/cockpit_person.py); the sim's own
settings (track, time limit, reward) are then the running sim_node's. ``--launch-cockpit`` starts that
sim_node (real time, on ``--track-seed`` with ``--time-limit`` and ``--reward``) and a cockpit_node on a
free port itself, and stops them once the bag is written.

The bag has the schema recorder_node writes (nac_ros/bags/demos.py), so nac-train and any rosbag2
reader treat it like a recording of sim_node driven by a human.
"""
from __future__ import annotations

import argparse
import io
import re
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from nac_ros.bags.demos import DRIVERS, PERSON_STYLES, STYLES, DemoConfig, record_demonstrations
from nac_ros.bags.reader import read_bags
from nac_ros.cli.common import fail

PROG = "nac-demos"


def build_parser() -> argparse.ArgumentParser:
    d = DemoConfig()
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="bag folder to create (must not exist)")
    p.add_argument("--corrupt", default="0", help="p: probability of the worst action; a comma list "
                   "(e.g. 0,0.3,0.5) makes a mixed-quality bag, episode i driven with the (i mod n)-th value")
    p.add_argument("--epsilon", type=float, default=d.epsilon, help="uniform random actions on top")
    p.add_argument("--transitions", type=int, default=d.transitions)
    p.add_argument("--style", choices=STYLES, default=d.style, help="the scripted driver's style")
    p.add_argument("--driver", choices=DRIVERS, default=d.driver,
                   help="scripted: the expert with the --corrupt knob; person: a keyboard driver who taps the "
                        "steering keys, holds a set-point, reacts late, slips and recovers (sim/person.py)")
    p.add_argument("--person-style", default=",".join(d.person_style),
                   help=f"the person driver's style, one of {', '.join(PERSON_STYLES)}; a comma list alternates by episode")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--track-seed", type=int, default=d.track_seed)
    p.add_argument("--n-obstacles", type=int, default=None)
    p.add_argument("--reward", choices=("lane", "speed2"), default=d.reward)
    p.add_argument("--time-limit", type=int, default=d.time_limit, help="steps per episode")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default=d.storage)
    p.add_argument("--cockpit", metavar="URL", default=None,
                   help="--driver person only: drive this running cockpit (nac-loop teleop) in Chromium and move "
                        "its recording to --out")
    p.add_argument("--launch-cockpit", action="store_true",
                   help="--driver person only: start nac-loop teleop's sim_node (real time, on --track-seed, "
                        "--time-limit, --reward) and cockpit_node on a free port, drive it in Chromium, stop them")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="--driver coach: the policy.pt (a state policy from nac-train) the person-like driver coaches")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.out.exists():
        return fail(PROG, f"{args.out} already exists; refusing to overwrite it")
    try:
        corrupt = tuple(float(v) for v in args.corrupt.split(","))
    except ValueError:
        return fail(PROG, f"--corrupt must be numbers separated by commas, got {args.corrupt!r}")
    cfg = DemoConfig(transitions=args.transitions, corrupt=corrupt, epsilon=args.epsilon, style=args.style,
                     seed=args.seed, track_seed=args.track_seed, n_obstacles=args.n_obstacles, reward=args.reward,
                     time_limit=args.time_limit, storage=args.storage, driver=args.driver,
                     person_style=tuple(args.person_style.split(",")),
                     checkpoint=None if args.checkpoint is None else str(args.checkpoint))
    try:
        cfg.validate()
    except ValueError as exc:
        return fail(PROG, str(exc))
    if args.cockpit is not None or args.launch_cockpit:
        failed = _through_cockpit(args, cfg)
        if failed is not None:
            return failed
    elif cfg.driver == "coach":
        from nac_ros.experiments.coaching import CoachedDriver
        from nac_ros.learning.checkpoint import CheckpointError

        try:
            driver = CoachedDriver.of(cfg.checkpoint, cfg.person_style[0], cfg.seed)
        except (CheckpointError, ValueError, OSError) as exc:
            return fail(PROG, f"--checkpoint: {exc}")
        record_demonstrations(args.out, cfg, progress=not args.no_progress, driver=driver)
        print(f"coached: {driver.takeovers} takeovers; the person drove {driver.steps['person']} steps, the policy "
              f"{driver.steps['policy']}")
    else:
        record_demonstrations(args.out, cfg, progress=not args.no_progress)
    print(read_bags([args.out], obs="state").summary())
    size = sum(f.stat().st_size for f in args.out.rglob("*") if f.is_file())
    print(f"wrote {args.out} ({size / 1e6:.1f} MB)")
    return 0


@contextmanager
def launched_cockpit(track_seed: int = 0, time_limit: int = 0, reward: str = "lane",
                     n_obstacles: int | None = None) -> Iterator[str]:
    """``nac-loop teleop``'s nodes for one recording: sim_node in real time on track ``track_seed`` (episodes
    of ``time_limit`` steps, 0: the env's own) and cockpit_node on a free port of 127.0.0.1 writing into a
    folder of its own; yields the page's URL, stops both after. Their output is kept and shown only when they
    fail to start (CockpitDriveError with its last lines)."""
    from nac_ros.cli.loop import READY, START_TIMEOUT_S  # what nac-loop teleop waits for, and how long
    from nac_ros.experiments.cockpit_person import CockpitDriveError
    from nac_ros.nodes.launch import Launcher, NodeSpec

    sim = {"mode": "realtime", "seed": int(track_seed), "reward": reward, "time_limit": int(time_limit)}
    if n_obstacles is not None:
        sim["n_obstacles"] = int(n_obstacles)
    log = io.StringIO()
    launcher = Launcher(out=log)
    with tempfile.TemporaryDirectory(prefix="nac-cockpit-") as bag_dir:
        try:
            for spec in (NodeSpec("sim_node", sim),
                         NodeSpec("cockpit_node", {"host": "127.0.0.1", "port": 0, "bag_dir": bag_dir})):
                launcher.start(spec)
                if not launcher.wait_for_line(spec.name, READY[spec.name], START_TIMEOUT_S):
                    last = " | ".join(log.getvalue().strip().splitlines()[-3:])
                    raise CockpitDriveError(f"{spec.name} did not start within {START_TIMEOUT_S:.0f} s: {last}")
            found = next(m for line in launcher.lines["cockpit_node"] if (m := re.search(r"cockpit at (http://\S+)", line)))
            yield found.group(1)
        finally:
            launcher.stop_all()


def _through_cockpit(args: argparse.Namespace, cfg: DemoConfig) -> int | None:
    """The person-like driver at the cockpit's keys in Chromium (--cockpit URL, or --launch-cockpit: the nodes
    started here); the exit code of a refusal, None once the bag is at --out."""
    if cfg.driver != "person":
        return fail(PROG, "--cockpit / --launch-cockpit drive the cockpit with the person-like driver: add --driver person")
    if args.cockpit is not None and args.launch_cockpit:
        return fail(PROG, "--cockpit URL drives a running cockpit, --launch-cockpit starts one: give one of them")
    from nac_ros.experiments.cockpit_person import CockpitDriveError, chromium_path, drive_cockpit

    def drive(url: str) -> dict:
        return drive_cockpit(url, args.out, cfg.transitions, cfg.person_style[0], cfg.seed, progress=not args.no_progress)

    try:
        chromium_path()  # before any node starts
        if args.launch_cockpit:
            with launched_cockpit(cfg.track_seed, cfg.time_limit, cfg.reward, args.n_obstacles) as url:
                done = drive(url)
        else:
            url = args.cockpit
            done = drive(url)
    except CockpitDriveError as exc:
        return fail(PROG, str(exc))
    print(f"recorded {done['steps']} steps in {done['episodes']} episode(s) through {url} in {done['seconds']:.0f} s")
    return None


if __name__ == "__main__":
    raise SystemExit(main())
