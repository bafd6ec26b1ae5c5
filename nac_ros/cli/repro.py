"""nac-repro: the paper's experiments on our track, cell by cell, then figures and tables.

    nac-repro --preset quick --out runs/repro-quick            # whole grid, ~1 h on 2 cores
    nac-repro --preset pixels --out runs/repro-pixels --experiments imperfect --conditions 30% \\
              --methods nac,dqfd,bc
    nac-repro --preset quick --out runs/repro-quick --report-only

Every bag is one ``nac-demos`` command and every cell one ``nac-train`` command (their exact argv,
config, seed and budget are written in the cell's folder), so a single cell can be rerun by hand.
Ctrl-C stops the running cells at once, each keeping its last checkpoint (a ``STOP`` file in ``--out``
tells every worker, on every node); running the same command again resumes: finished cells are kept,
a stopped cell continues from its last checkpoint (``nac-train --resume``), a half-written bag is made
again. With Ray installed
(``pip install -r requirements-ray.txt``) cells run in parallel on a local Ray instance, or on a
cluster with ``--address`` (every node must see ``--out`` at the same path); without it they run one
after the other.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

from tqdm import tqdm

from nac_ros.cli.common import fail
from nac_ros.experiments.grid import EXPERIMENTS, PRESETS, BagSpec, Cell, Grid, GridworldCell, ReproPreset, build_grid
from nac_ros.experiments.report import keep_cell, kept_cell

PROG = "nac-repro"

BIN = Path(sys.executable).parent  # nac-demos / nac-train / nac-gridworld of this environment


def _env() -> dict:
    # one thread per cell: cells, not torch threads, use the cores
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


STOP_FILE = "STOP"  # in --out: asks every running cell, on any node, to stop at once (Ctrl-C writes it)


def _default_sigint() -> None:
    """In the child before exec: Ray workers ignore and block SIGINT, and a child inherits both."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _run(cmd: list[str], log: Path, stop: Path) -> tuple[int, float]:
    """Run ``cmd`` with its output in ``log``; if ``stop`` appears, Ctrl-C it (nac-train keeps its last
    checkpoint and exits 130) so that the next nac-repro resumes it."""
    exe = BIN / cmd[0]
    argv = [str(exe) if exe.exists() else cmd[0], *cmd[1:]]
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=_env(), preexec_fn=_default_sigint)
        try:
            while (rc := proc.poll()) is None:
                if stop.exists():
                    proc.send_signal(signal.SIGINT)
                    rc = proc.wait(timeout=120)
                    break
                time.sleep(0.5)
        except BaseException:  # the runner itself interrupted, or the wait above timed out
            proc.kill()
            raise
    return rc, time.perf_counter() - t0


def make_bag(spec: BagSpec, root: Path) -> dict:
    """The bag ``root/bags/<name>``; written under a temporary name and renamed, so it exists only whole."""
    final = root / "bags" / spec.name
    if (final / "metadata.yaml").exists():
        return {"id": spec.name, "status": "cached"}
    partial = root / "bags" / f".{spec.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    log = root / "bags" / f"{spec.name}.log"
    rc, wall = _run(spec.command(partial), log, root / STOP_FILE)
    if rc != 0:
        status = "stopped" if (root / STOP_FILE).exists() else "failed"
        return {"id": spec.name, "status": status, "rc": rc, "log": str(log)}
    partial.rename(final)
    (root / "bags" / f"{spec.name}.json").write_text(json.dumps(
        {"spec": asdict(spec), "command": spec.command(final), "written_as": str(partial), "wall_s": wall},
        indent=2) + "\n")
    return {"id": spec.name, "status": "done", "wall_s": wall}


def run_cell(cell: Cell | GridworldCell, root: Path, bag_status: dict | None = None, keep: Path | None = None) -> dict:
    """One cell: skipped if finished (in ``root`` or kept in ``keep``), resumed if it has a checkpoint,
    otherwise started afresh; once finished, its summary is kept in ``keep`` (report.keep_cell)."""
    out = root / "cells" / cell.id
    if keep is not None and not isinstance(cell, GridworldCell) and kept_cell(keep, cell) is not None:
        return {"id": cell.id, "status": "kept"}
    if bag_status is not None and bag_status["status"] != "done" and bag_status["status"] != "cached":
        return {"id": cell.id, "status": bag_status["status"], "why": f"bag {bag_status['id']} {bag_status['status']}"}
    if (root / STOP_FILE).exists():
        return {"id": cell.id, "status": "stopped"}
    if (out / "cell.json").exists() and json.loads((out / "cell.json").read_text()).get("status") == "done":
        if keep is not None and not isinstance(cell, GridworldCell):
            keep_cell(keep, cell, out)
        return {"id": cell.id, "status": "cached"}
    cmd = cell.argv(root)
    if isinstance(cell, GridworldCell):
        shutil.rmtree(out, ignore_errors=True)  # a minute of tables: rerun rather than resume
        resumed = False
    else:
        resumed = (out / "checkpoint.pt").exists()
        if resumed:
            cmd.append("--resume")
        else:
            shutil.rmtree(out, ignore_errors=True)  # died before its first checkpoint
    out.mkdir(parents=True, exist_ok=True)
    rc, wall = _run(cmd, out / "train.log", root / STOP_FILE)
    status = "done" if rc == 0 else "stopped" if (root / STOP_FILE).exists() else "failed"
    record = {"id": cell.id, "status": status, "rc": rc, "wall_s": wall, "resumed": resumed, "command": cmd,
              "cell": asdict(cell), "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    (out / "cell.json").write_text(json.dumps(record, indent=2) + "\n")
    if status == "done" and keep is not None and not isinstance(cell, GridworldCell):
        keep_cell(keep, cell, out)
    return {"id": cell.id, "status": status, "rc": rc, "wall_s": wall, "log": str(out / "train.log")}


def run_serial(bags: list[BagSpec], cells: list, root: Path, bar: tqdm, keep: Path | None) -> list[dict]:
    results, bag_status = [], {}
    for spec in bags:
        bag_status[spec.name] = make_bag(spec, root)
        results.append(bag_status[spec.name])
        bar.update(1)
    for cell in cells:
        results.append(run_cell(cell, root, bag_status.get(getattr(cell, "bag", None)), keep))
        bar.set_postfix_str(f"{results[-1]['id']}: {results[-1]['status']}")
        bar.update(1)
    return results


def run_ray(bags: list[BagSpec], cells: list, root: Path, bar: tqdm, address: str | None, jobs: int,
            keep: Path | None) -> list[dict]:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # Ray's telemetry would leave this machine
    if not address or address.rsplit(":", 1)[0] in ("127.0.0.1", "localhost", "[::1]"):
        # Ray's single-machine switch: node IP 127.0.0.1, so its servers listen on the loopback interface
        # only (by default they listen on every interface), and a driver finds a loopback-only head.
        # Inherited by the workers it starts.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    if address:
        # Ray 2.60 clusters want a token (~/.ray/auth_token, or RAY_AUTH_TOKEN); a driver that only finds the
        # file does not send it unless told to. RAY_AUTH_MODE=disabled for a cluster without tokens.
        os.environ.setdefault("RAY_AUTH_MODE", "token")
    import ray

    if address:
        ray.init(address=address, log_to_driver=False)
    else:  # a private local instance on the loopback interface
        ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
    try:
        bag_task = ray.remote(num_cpus=1)(make_bag)
        cell_task = ray.remote(num_cpus=1)(run_cell)
        bag_refs = {b.name: bag_task.remote(b, root) for b in bags}
        # a cell waits for its bag: Ray resolves the ObjectRef argument before starting it
        refs = list(bag_refs.values()) + [cell_task.remote(c, root, bag_refs.get(getattr(c, "bag", None)), keep)
                                          for c in cells]
        results, pending = [], refs
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)  # the timeout lets Ctrl-C in
            for ref in done:
                results.append(ray.get(ref))
                bar.set_postfix_str(f"{results[-1]['id']}: {results[-1]['status']}")
                bar.update(1)
        return results
    finally:
        ray.shutdown()


def _have_ray() -> bool:
    import importlib.util

    return importlib.util.find_spec("ray") is not None  # not imported: run_ray sets its environment first


def _split(s: str | None) -> tuple[str, ...] | None:
    return None if s is None else tuple(v.strip() for v in s.split(",") if v.strip())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    p.add_argument("--out", type=Path, required=True, help="run folder (bags/, cells/, report/)")
    p.add_argument("--experiments", default=",".join(EXPERIMENTS), help="comma list")
    p.add_argument("--conditions", default=None, help="keep only these conditions, e.g. '30%%,50%%'")
    p.add_argument("--methods", default=None, help="keep only these methods, e.g. 'nac,dqfd,dqn (no demos)'")
    p.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default: the preset's)")
    p.add_argument("--pretrain-steps", type=int, default=None, help="override the preset's budget")
    p.add_argument("--online-steps", type=int, default=None, help="override the preset's budget")
    p.add_argument("--demo-transitions", type=int, default=None, help="override the preset's demonstration size")
    p.add_argument("--eval-interval", type=int, default=None, help="override the preset's evaluation interval")
    p.add_argument("--eval-episodes", type=int, default=None, help="override the preset's evaluation episodes")
    p.add_argument("--jobs", type=int, default=None, help="cells at once (default: CPU cores with Ray, else 1)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: a local Ray instance)")
    p.add_argument("--dry-run", action="store_true", help="print the bags and cells with their commands")
    p.add_argument("--report-only", action="store_true", help="only (re)write the figures and tables")
    p.add_argument("--keep", type=Path, default=None,
                   help="folder (committed) where each finished cell's small summary is kept; a cell kept there "
                        "counts as finished, so a long study continues on another machine (e.g. docs/results/driving)")
    return p


def check_args(args: argparse.Namespace) -> str | None:
    """What is wrong with the budget overrides and --seeds, or None."""
    for k, v in budget_overrides(args).items():
        low = 0 if k in ("pretrain_updates", "online_steps") else 1
        if v < low:
            flag = "pretrain-steps" if k == "pretrain_updates" else k.replace("_", "-")  # the option's own name
            return f"--{flag} must be >= {low}, got {v}"
    if args.seeds is not None and args.seeds < 1:
        return f"--seeds must be >= 1, got {args.seeds}"
    return None


def budget_overrides(args: argparse.Namespace) -> dict[str, int]:
    return {k: v for k, v in (("pretrain_updates", args.pretrain_steps), ("online_steps", args.online_steps),
                              ("demo_transitions", args.demo_transitions), ("eval_interval", args.eval_interval),
                              ("eval_episodes", args.eval_episodes)) if v is not None}


def preset_from_args(args: argparse.Namespace) -> ReproPreset:
    """--preset with the command line's budgets."""
    overrides: dict = budget_overrides(args)
    if "demo_transitions" in overrides:  # the amounts scale with it
        overrides["amounts"] = tuple(max(1, round(a * overrides["demo_transitions"] / PRESETS[args.preset].demo_transitions))
                                     for a in PRESETS[args.preset].amounts)
    return replace(PRESETS[args.preset], **overrides)


def grid_from_args(args: argparse.Namespace, preset: ReproPreset) -> tuple[Grid, list]:
    """The grid narrowed by --experiments/--conditions/--methods/--seeds and its cells (the grid-world
    one last); ValueError if none is left."""
    from nac_ros.experiments.d3rlpy_peer import have_d3rlpy

    grid = build_grid(preset, _split(args.experiments), None if args.seeds is None else list(range(args.seeds)),
                      _split(args.methods), _split(args.conditions), peers=have_d3rlpy())
    if not have_d3rlpy() and {"baselines", "imperfect"} & set(_split(args.experiments) or ()):
        print("nac-repro: d3rlpy is not installed: its DiscreteCQL / DiscreteBC peers are left out "
              "(pip install --no-deps -r requirements-d3rlpy.txt)")
    cells: list = list(grid.cells) + ([grid.gridworld] if grid.gridworld else [])
    if not cells:
        raise ValueError("no cells left after --experiments/--conditions/--methods")
    return grid, cells


def check_plan(root: Path, preset: ReproPreset) -> str | None:
    """A folder that holds a run of another preset or budget is not mixed with this one."""
    plan = root / "grid.json"
    if plan.exists():
        old = json.loads(plan.read_text())
        if old["preset"] != json.loads(json.dumps(preset.to_dict())):
            return f"{root} holds a run of a different preset or budget ({plan}); choose another --out"
    return None


def print_dry_run(grid: Grid, cells: list, root: Path) -> None:
    for b in grid.bags.values():
        print(" ".join(b.command(root / "bags" / b.name)))
    for c in cells:
        print(" ".join(c.argv(root)))
    print(f"{len(grid.bags)} bags, {len(cells)} cells")


def write_plan(root: Path, grid: Grid, cells: list, preset: ReproPreset, argv: list[str] | None) -> None:
    """``grid.json``: the preset, the command and what it runs (check_plan compares the next run's preset)."""
    (root / "grid.json").write_text(json.dumps({"preset": preset.to_dict(), "argv": sys.argv if argv is None else
                                                ["nac-repro", *argv], "bags": [asdict(b) for b in grid.bags.values()],
                                                "cells": [c.id for c in cells]}, indent=2) + "\n")


def run_cells(args: argparse.Namespace, grid: Grid, cells: list, root: Path, preset: ReproPreset,
              argv: list[str] | None) -> tuple[int | None, list[dict]]:
    """Make the bags and run the cells (with Ray when there is more than one at once); the exit code if
    nac-repro must stop here (no Ray, or Ctrl-C: 130) else None, and the cells that failed."""
    write_plan(root, grid, cells, preset, argv)
    ray = _have_ray()
    jobs = args.jobs or ((os.cpu_count() or 1) if ray else 1)
    if (jobs > 1 or args.address) and not ray:
        return fail(PROG, "--jobs > 1 and --address need Ray: pip install -r requirements-ray.txt"), []
    bags = list(grid.bags.values())
    if args.keep is not None:  # a bag only kept cells use is not made again
        needed = {c.bag for c in cells if not isinstance(c, GridworldCell) and kept_cell(args.keep, c) is None}
        bags = [b for b in bags if b.name in needed]
    print(f"nac-repro {preset.name}: {len(bags)} bags, {len(cells)} cells, "
          f"{'Ray ' + (args.address or f'local, {jobs} at once') if jobs > 1 or args.address else 'one at a time'}"
          f" -> {root}")
    bar = tqdm(total=len(bags) + len(cells), desc="cells", unit="cell", dynamic_ncols=True)
    t0 = time.perf_counter()
    stop = root / STOP_FILE
    stop.unlink(missing_ok=True)

    def on_interrupt(signum, frame):  # first Ctrl-C: running cells checkpoint and stop, queued ones skip
        stop.touch()
        signal.signal(signal.SIGINT, signal.default_int_handler)  # a second one stops at once
        print("\nnac-repro: stopping: the running cells save a checkpoint (Ctrl-C again to abort)",
              file=sys.stderr)

    signal.signal(signal.SIGINT, on_interrupt)
    try:
        if jobs > 1 or args.address:
            results = run_ray(bags, cells, root, bar, args.address, jobs, args.keep)
        else:
            results = run_serial(bags, cells, root, bar, args.keep)
    except KeyboardInterrupt:
        bar.close()
        print("nac-repro: aborted; finished cells are kept, the same command resumes the rest", file=sys.stderr)
        return 130, []
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    bar.close()
    if stop.exists():
        stop.unlink()
        done = sum(r["status"] in ("done", "cached") for r in results)
        print(f"nac-repro: stopped with {done} of {len(results)} bags and cells finished; the same command "
              f"resumes the rest, each cell from its last checkpoint", file=sys.stderr)
        return 130, []
    failed = [r for r in results if r["status"] == "failed"]
    print_outcome(results, failed, time.perf_counter() - t0)
    return None, failed


def print_outcome(results: list[dict], failed: list[dict], wall: float) -> None:
    print(f"ran {len(results)} bags and cells in {wall:.0f} s: "
          f"{sum(r['status'] == 'done' for r in results)} done, "
          f"{sum(r['status'] in ('cached', 'kept') for r in results)} already finished, {len(failed)} failed")
    for r in failed:
        print(f"  FAILED {r['id']}: {r.get('why') or 'exit ' + str(r.get('rc'))}, log {r.get('log')}",
              file=sys.stderr)


def write_report_for(grid: Grid, root: Path, preset: ReproPreset, keep: Path | None = None) -> None:
    """Figures and tables in ``root/report`` (and in ``keep``, if given) from the training cells finished so far."""
    from nac_ros.experiments.report import load_cell, write_report

    results_by_id = {c.id: r for c in grid.cells
                     if (r := load_cell(c, root / "cells" / c.id, preset.pretrain_updates, keep)) is not None}
    report = write_report(grid, root, results_by_id, root / "report" if keep is None else keep)
    print(f"report: {report} ({len(results_by_id)}/{len(grid.cells)} training cells finished)")


def run_coaching(args: argparse.Namespace) -> int:
    """--experiments coaching: the coaching study's chains (nac_ros/experiments/coaching_study.py), kept in
    --keep (default: the run folder)."""
    from nac_ros.experiments import coaching_study

    train = [f"--{k}" for k, v in (("pretrain-steps", args.pretrain_steps), ("online-steps", args.online_steps),
                                   ("eval-interval", args.eval_interval)) if v is not None]
    values = [str(v) for v in (args.pretrain_steps, args.online_steps, args.eval_interval) if v is not None]
    plan = coaching_study.CoachingPlan.scaled(args.seeds, args.demo_transitions, args.eval_episodes,
                                              tuple(x for pair in zip(train, values) for x in pair))
    keep = args.keep or args.out
    if args.dry_run:
        todo = coaching_study.chains_to_run(plan, keep)
        print(f"coaching study: {json.dumps(asdict(plan))}\n{len(todo)} chains to run: {todo}")
        return 0
    if args.report_only:
        coaching_study.write_report(plan, keep)
    else:
        coaching_study.run(plan, args.out, keep, jobs=args.jobs or 2)
    print(f"nac-repro: the coaching study's report: {keep / 'report.md'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    root: Path = args.out
    if (problem := check_args(args)) is not None:
        return fail(PROG, problem)
    if _split(args.experiments) == ("coaching",):
        return run_coaching(args)
    preset = preset_from_args(args)
    try:
        grid, cells = grid_from_args(args, preset)
    except ValueError as exc:
        return fail(PROG, str(exc))
    if (problem := check_plan(root, preset)) is not None:
        return fail(PROG, problem)
    if args.dry_run:
        print_dry_run(grid, cells, root)
        return 0
    root.mkdir(parents=True, exist_ok=True)
    failed: list[dict] = []
    if not args.report_only:
        rc, failed = run_cells(args, grid, cells, root, preset, argv)
        if rc is not None:
            return rc
    write_report_for(grid, root, preset, args.keep)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
