"""nac-repro: the experiment grid, its statistics, and real tiny runs (serial, resumed, through Ray)."""
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nac_ros.cli import demos as demos_cli
from nac_ros.cli import gridworld as gridworld_cli
from nac_ros.cli import train as train_cli
from nac_ros.experiments.grid import ESTIMATOR_LEVELS, ESTIMATOR_VARIANTS, EXPERIMENTS, PRESETS, build_grid
from nac_ros.experiments.report import mean_ci, mean_std_curve, t95
from rosgraph import ROOT

# one xdist worker runs the module (make test-fast --dist loadgroup): its costly fixtures are made once
pytestmark = pytest.mark.xdist_group("repro")

TINY = ["--pretrain-steps", "150", "--online-steps", "120", "--demo-transitions", "120", "--eval-interval", "60",
        "--eval-episodes", "1"]


def nac_repro(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "nac_ros.cli.repro", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_quick_grid_covers_the_papers_experiments_once_per_cell(tmp_path):
    grid = build_grid(PRESETS["quick"])
    assert [e.name for e in grid.experiments] == list(EXPERIMENTS)
    seeds = PRESETS["quick"].seeds
    # 8 methods with demos + 3 without (Fig. 3); 3 methods x 3 more imperfection levels; 3 x 2 more amounts;
    # 6 methods with speed^2; 6 with human-like demos: the expert bag's cells are shared, not repeated
    study = [c for c in grid.cells if c.variant]  # the estimator study: its own bags and seeds
    assert len(study) == len(ESTIMATOR_VARIANTS) * len(ESTIMATOR_LEVELS) * PRESETS["quick"].study_seeds
    assert len(grid.cells) - len(study) == (11 + 9 + 6 + 6 + 6) * seeds
    assert len({c.id for c in grid.cells}) == len(grid.cells)
    shared = [e.name for e in grid.experiments if any(c.id == "expert_3000-nac-s0" for c in e.cells)]
    assert shared == ["baselines", "imperfect", "amount"]
    assert sorted(grid.bags) == ["expert_1500", "expert_300", "expert_3000", "expert_3000_d1", "human_3000",
                                 "p30_3000", "p30_3000_d1", "p50_3000", "p50_3000_d1", "p80_3000"]
    assert grid.bags["p80_3000"].corrupt == 0.8 and grid.bags["human_3000"].style == "human-like"
    # every command is one the real CLIs accept, with the cell's budget and seed
    for c in grid.cells:
        args = train_cli.build_parser().parse_args(c.command(tmp_path / "bags" / c.bag, tmp_path / c.id)[1:])
        assert args.seed == c.seed and args.online_steps == (0 if c.variant else 20_000) and args.obs == "state"
        assert args.from_scratch == c.from_scratch
        assert args.pretrain_steps == (None if c.from_scratch else 5000)
        assert args.reward == ("speed2" if c.bag == "expert_3000" and c.reward == "speed2" else "bag")
    for b in grid.bags.values():
        args = demos_cli.build_parser().parse_args(b.command(tmp_path / b.name)[1:])
        assert args.transitions == b.transitions and args.time_limit == 200
    scratch = {c.label for c in grid.cells if c.from_scratch}
    assert scratch == {"dqn (no demos)", "soft_q (no demos)", "pcl_r (no demos)"}
    # toy Minecraft: 20 generated maps x 3 seeds, one nac-gridworld run
    cmd = grid.gridworld.command(tmp_path / "minecraft")
    args = gridworld_cli.build_parser().parse_args(cmd[1:])
    assert cmd[0] == "nac-gridworld" and (args.generate, args.seed, args.seeds, args.jobs) == (20, 0, 3, 1)


def test_filters_and_errors():
    grid = build_grid(PRESETS["pixels"], ("imperfect",), methods=("nac", "dqfd", "bc"), conditions=("30%",))
    assert [c.id for c in grid.cells] == [f"p30_3000-{m}-s{s}" for m in ("nac", "dqfd", "bc") for s in range(3)]
    assert all(c.obs == "pixels" for c in grid.cells) and list(grid.bags) == ["p30_3000"]
    only_scratch = build_grid(PRESETS["quick"], ("baselines",), seeds=[0], methods=("dqn (no demos)",))
    assert [c.id for c in only_scratch.cells] == ["expert_3000-dqn-scratch-s0"]
    with pytest.raises(ValueError, match="unknown experiments"):
        build_grid(PRESETS["quick"], ("fig9",))


def test_confidence_interval_and_curves():
    assert t95(2) == pytest.approx(4.303) and t95(100) == 1.96 and t95(25) == t95(20)
    m, h = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and h == pytest.approx(4.303 / math.sqrt(3))
    assert math.isnan(mean_ci([5.0])[1])
    x, mean, std = mean_std_curve([([0, 10, 20], [1.0, 2.0, 3.0]), ([0, 10], [3.0, 4.0])])
    assert list(x) == [0, 10] and list(mean) == [2.0, 3.0] and list(std) == [1.0, 1.0]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro") / "serial"
    args = ["--preset", "quick", "--out", out, "--experiments", "baselines", "--methods", "nac,dqn (no demos)",
            "--seeds", "1", "--jobs", "1", *TINY]
    res = nac_repro(*args)
    assert res.returncode == 0, res.stdout + res.stderr
    return out, args, res


@pytest.fixture(scope="module")
def nac_run(tmp_path_factory):
    """The fast tier's run: the bag and one NAC cell (tiny_run's second cell costs ~10 s more)."""
    out = tmp_path_factory.mktemp("repro") / "nac"
    args = ["--preset", "quick", "--out", out, "--experiments", "baselines", "--methods", "nac", "--seeds", "1",
            "--jobs", "1", *TINY]
    res = nac_repro(*args)
    assert res.returncode == 0, res.stdout + res.stderr
    return out, args, res


@pytest.mark.slow
def test_tiny_grid_runs_every_cell_and_writes_the_report(tiny_run):
    out, _, res = tiny_run
    assert "one at a time" in res.stdout and "3 done" in res.stdout  # the bag and two cells
    for cid, scratch in (("expert_120-nac-s0", False), ("expert_120-dqn-scratch-s0", True)):
        cell = json.loads((out / "cells" / cid / "cell.json").read_text())
        assert cell["status"] == "done" and cell["cell"]["seed"] == 0 and cell["command"][0] == "nac-train"
        assert ("--from-scratch" in cell["command"]) == scratch
        cfg = json.loads((out / "cells" / cid / "config.json").read_text())
        assert cfg["pretrain_updates"] == (0 if scratch else 150) and cfg["online_steps"] == 120
        results = json.loads((out / "cells" / cid / "results.json").read_text())
        assert results["from_scratch"] == scratch
    bag = json.loads((out / "bags" / "expert_120.json").read_text())
    assert bag["spec"]["transitions"] == 120 and bag["command"][0] == "nac-demos"
    assert json.loads((out / "grid.json").read_text())["preset"]["pretrain_updates"] == 150
    report = (out / "report" / "report.md").read_text()
    assert "| expert demonstrations | nac |" in report and "| expert demonstrations | dqn (no demos) | (no " in report
    assert (out / "report" / "baselines.png").stat().st_size > 10_000
    summary = json.loads((out / "report" / "summary.json").read_text())
    nac = summary["experiments"]["baselines"]["expert demonstrations"]["nac"]
    final = json.loads((out / "cells" / "expert_120-nac-s0" / "results.json").read_text())["final_eval"]
    assert nac["final"] == [final["mean_return"]] and len(nac["after_demos"]) == 1


@pytest.mark.slow
def test_rerun_keeps_finished_cells_and_resumes_an_interrupted_one(tiny_run):
    out, args, _ = tiny_run
    cell_dir = out / "cells" / "expert_120-nac-s0"
    before = json.loads((cell_dir / "results.json").read_text())["final_eval"]
    # as if killed after its last checkpoint but before finishing: the checkpoint stays, the results go
    (cell_dir / "cell.json").unlink()
    (cell_dir / "results.json").unlink()
    res = nac_repro(*args)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 done, 2 already finished" in res.stdout  # the bag and the other cell are kept
    cell = json.loads((cell_dir / "cell.json").read_text())
    assert cell["resumed"] and cell["command"][-1] == "--resume"
    assert "resuming" in (cell_dir / "train.log").read_text()
    assert json.loads((cell_dir / "results.json").read_text())["final_eval"] == before


@pytest.mark.slow
def test_bad_input_is_one_clear_line(tiny_run, tmp_path):
    out, args, _ = tiny_run
    res = nac_repro(*[a if a != "150" else "151" for a in args])  # a different budget in the same folder
    assert res.returncode == 2 and "different preset or budget" in res.stderr and "Traceback" not in res.stderr
    res = nac_repro("--out", tmp_path / "x", "--experiments", "fig9")
    assert res.returncode == 2 and "unknown experiments ['fig9']" in res.stderr
    res = nac_repro("--out", tmp_path / "x", "--conditions", "99%", "--experiments", "imperfect")
    assert res.returncode == 2 and "no cells left" in res.stderr


@pytest.mark.slow
def test_ray_runs_cells_in_parallel_with_the_same_results(tiny_run, tmp_path):
    pytest.importorskip("ray")
    serial_out, args, _ = tiny_run
    out = tmp_path / "ray"
    ray_args = [str(out) if a == serial_out else a for a in args]
    ray_args[ray_args.index("--jobs") + 1] = "2"
    res = nac_repro(*ray_args)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Ray local, 2 at once" in res.stdout and "3 done" in res.stdout
    for cid in ("expert_120-nac-s0", "expert_120-dqn-scratch-s0"):
        a = json.loads((serial_out / "cells" / cid / "results.json").read_text())["final_eval"]
        b = json.loads((out / "cells" / cid / "results.json").read_text())["final_eval"]
        assert np.allclose(a["returns"], b["returns"]), cid  # seeded cells do not depend on where they ran


@pytest.mark.slow
def test_address_connects_to_a_running_ray_cluster(tiny_run, tmp_path):
    """--address: the cells go to an existing Ray cluster (here a head on the loopback interface)."""
    pytest.importorskip("ray")
    head = subprocess.Popen([sys.executable, "-c", (
        "import os, sys; os.environ['RAY_USAGE_STATS_ENABLED'] = '0'\n"
        "os.environ['RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER'] = '0'  # a head on the loopback interface only\n"
        "import ray\nctx = ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)\n"
        "print(ctx.address_info['gcs_address'], flush=True)\nsys.stdin.read()\nray.shutdown()")],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        address = head.stdout.readline().strip()
        assert address.startswith("127.0.0.1:"), address
        serial_out, args, _ = tiny_run
        out = tmp_path / "cluster"
        cluster_args = [str(out) if a == serial_out else a for a in args]
        cluster_args[cluster_args.index("--jobs") + 1] = "2"
        res = nac_repro(*cluster_args, "--address", address, "--methods", "dqn (no demos)", timeout=240)
        assert res.returncode == 0, res.stdout + res.stderr
        assert f"Ray {address}" in res.stdout and "2 done" in res.stdout
        a = json.loads((serial_out / "cells" / "expert_120-dqn-scratch-s0" / "results.json").read_text())
        b = json.loads((out / "cells" / "expert_120-dqn-scratch-s0" / "results.json").read_text())
        assert a["final_eval"]["returns"] == b["final_eval"]["returns"]
    finally:
        head.stdin.close()
        head.wait(timeout=60)


@pytest.mark.slow
def test_ctrl_c_stops_running_cells_at_a_checkpoint_and_the_rerun_resumes_them(tmp_path):
    """Ctrl-C (SIGINT to the terminal's process group) under Ray: the cell stops with a checkpoint
    (Ray workers block SIGINT; nac-repro passes it on), the run exits 130, the same command resumes."""
    pytest.importorskip("ray")
    import os
    import signal
    import time

    def interrupted_run(out, pretrain_steps: int):
        args = ["--preset", "quick", "--out", out, "--experiments", "baselines", "--methods", "nac", "--seeds", "1",
                "--jobs", "2", "--pretrain-steps", str(pretrain_steps), "--online-steps", "50",
                "--demo-transitions", "120", "--eval-interval", str(pretrain_steps), "--eval-episodes", "1"]
        proc = subprocess.Popen([sys.executable, "-m", "nac_ros.cli.repro", *map(str, args)], cwd=ROOT, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        cell = out / "cells" / "expert_120-nac-s0"
        deadline = time.monotonic() + 300
        while not (cell / "checkpoint.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)  # polling for the first checkpoint (update 1000), with a deadline
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=300)
        return args, cell, proc.returncode, stdout, stderr

    # The signal must land between the first checkpoint and the end of the cell: a machine so fast that
    # the cell finished first gets a budget ten times larger (a fresh folder), until the signal wins.
    for attempt, steps in enumerate((4000, 40_000, 400_000)):
        out = tmp_path / f"stopped-{attempt}"
        args, cell, rc, stdout, stderr = interrupted_run(out, steps)
        if not (rc == 0 and (cell / "results.json").exists()):
            break
    assert rc == 130, stdout + stderr
    assert "stopped with" in stderr and "resumes the rest" in stderr
    record = json.loads((cell / "cell.json").read_text())
    assert record["status"] == "stopped" and not (cell / "results.json").exists()
    assert "nac-train: interrupted at update" in (cell / "train.log").read_text()
    assert not (out / "STOP").exists()
    res = nac_repro(*args)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "resuming" in (cell / "train.log").read_text()
    assert json.loads((cell / "cell.json").read_text())["status"] == "done"
    assert json.loads((cell / "results.json").read_text())["pretrain_updates"] == steps


def test_dry_run_prints_every_command_and_runs_nothing(tmp_path):
    """--dry-run (README): the bags' nac-demos and the cells' nac-train commands of the whole quick grid,
    each one the real CLI accepts; nothing is run or written."""
    import shlex

    out = tmp_path / "dry"
    res = nac_repro("--preset", "quick", "--out", out, "--dry-run", timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    from nac_ros.experiments.d3rlpy_peer import have_d3rlpy

    grid = build_grid(PRESETS["quick"], peers=have_d3rlpy())  # the d3rlpy peers when the extra is installed
    lines = [shlex.split(line) for line in res.stdout.splitlines() if line.startswith("nac-")]
    demos = [a for a in lines if a[0] == "nac-demos"]
    trains = [a for a in lines if a[0] == "nac-train"]
    peers = [a for a in lines if a[0] == "nac-d3rlpy"]
    assert len(demos) == len(grid.bags) and len(trains) + len(peers) == len(grid.cells)
    assert len(peers) == sum(c.method.startswith("d3rlpy_") for c in grid.cells)
    assert [a for a in lines if a[0] == "nac-gridworld"] == [grid.gridworld.command(out / "cells" / "minecraft")]
    counted = re.search(r"(\d+) bags, (\d+) cells", res.stdout)
    assert counted and (int(counted.group(1)), int(counted.group(2))) == (len(demos), len(lines) - len(demos))
    for a in trains:
        args = train_cli.build_parser().parse_args(a[1:])
        assert args.obs == "state" and str(args.out).startswith(str(out / "cells"))
    assert sorted(train_cli.build_parser().parse_args(a[1:]).seed for a in trains) == \
        sorted(c.seed for c in grid.cells if not c.method.startswith("d3rlpy_"))
    for a in demos:
        demos_cli.build_parser().parse_args(a[1:])
    assert not out.exists()  # nothing ran


def _files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_report_only_redraws_the_same_report_byte_for_byte(nac_run):
    """--report-only (README: "redraws"): in the run's own folder (the report names its paths), the
    report is drawn again from the cells, byte for byte the same, and no cell runs."""
    import shutil

    out, args, _ = nac_run
    report_before, cells_before = _files(out / "report"), _files(out / "cells")
    shutil.rmtree(out / "report")
    res = nac_repro(*args, "--report-only", timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert _files(out / "report") == report_before  # every PNG, report.md and summary.json, byte for byte
    assert _files(out / "cells") == cells_before and "done" not in res.stdout  # no cell ran


def test_more_seeds_after_fewer_run_only_the_new_seeds(nac_run, tmp_path):
    """--seeds 2 after --seeds 1 (README: "--seeds 5 after --seeds 3 adds only the new seeds"): the
    seed-0 cells and the bag are kept untouched, only the seed-1 cells run."""
    import shutil

    serial_out, args, _ = nac_run
    out = tmp_path / "copy"
    shutil.copytree(serial_out, out)
    kept = _files(out / "cells") | {Path("bags") / k: v for k, v in _files(out / "bags").items()}
    more = [str(out) if a == serial_out else a for a in args]
    more[more.index("--seeds") + 1] = "2"
    res = nac_repro(*more)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 done, 2 already finished" in res.stdout, res.stdout
    after = _files(out / "cells") | {Path("bags") / k: v for k, v in _files(out / "bags").items()}
    assert {k: after[k] for k in kept} == kept  # nothing of the first run was redone or rewritten
    cell = json.loads((out / "cells" / "expert_120-nac-s1" / "cell.json").read_text())
    assert cell["status"] == "done" and cell["cell"]["seed"] == 1 and not cell["resumed"]
    summary = json.loads((out / "report" / "summary.json").read_text())
    assert len(summary["experiments"]["baselines"]["expert demonstrations"]["nac"]["final"]) == 2


@pytest.mark.slow
def test_kept_cells_make_a_study_continue_on_a_fresh_machine(tmp_path):
    """--keep: each finished cell leaves a small summary there; a fresh run folder (another machine) with the
    same keep folder runs nothing again and still reports every cell, with crash share and episode length."""
    keep = tmp_path / "kept"
    args = ["--experiments", "driving", "--conditions", "expert", "--methods", "default", "--keep", keep, *TINY]
    first = nac_repro("--out", tmp_path / "machine1", *args)
    assert first.returncode == 0, first.stderr[-2000:]
    assert "4 done" in first.stdout  # the bag and its 3 cells
    kept = sorted((keep / "cells").glob("*.json"))
    assert [p.stem for p in kept] == [f"drv_expert_d1_t0-nac-default-s{s}" for s in (100, 101, 102)]
    summary = json.loads(kept[0].read_text())
    assert summary["cell"]["seed"] == 100 and summary["config"]["seed"] == 100
    assert summary["results"]["final_eval"]["crash_share"] in (0.0, 1.0) and summary["evals"]
    assert max(p.stat().st_size for p in kept) < 20_000  # small enough to commit
    second = nac_repro("--out", tmp_path / "machine2", *args)
    assert second.returncode == 0, second.stderr[-2000:]
    assert "0 done, 3 already finished" in second.stdout
    assert not (tmp_path / "machine2" / "cells").exists()  # nothing trained again
    report = (keep / "report.md").read_text()
    assert "| expert | default |" in report and "3/3" in report and "crashed" in report
    # a cell whose budget differs is not taken for a kept one
    third = nac_repro("--out", tmp_path / "machine3", *args[:-2], "--eval-episodes", "2", "--dry-run")
    assert third.returncode == 0



def _result(cell, share: float, crash: float = 0.0):
    """A finished driving cell: 100 after the demonstrations, ``share`` of a reference of 100 at the end."""
    from nac_ros.experiments.report import CellResult

    return CellResult(cell, [], [], 100.0, 100.0 * share, 100.0, final_crash_share=crash, final_length=200.0)


def test_the_driving_rule_keeps_changes_then_asks_for_and_judges_their_combination():
    """docs/LEARNING.md's rule: a change is kept for +0.05 on the final score; two or more kept ones run
    together next (of two that set one parameter, the better one's value); the choice is the best final
    score among default, kept and combined whose crash share is at most 20 %."""
    from dataclasses import replace

    from nac_ros.experiments.report import driving_verdict

    exp = build_grid(PRESETS["quick"], ("driving",)).experiments[0]
    # the single changes only, as before the verdict named their combination
    exp.conditions = [replace(cond, cells=[c for c in cond.cells if c.variant != "combined"]) for cond in exp.conditions]
    finals = {"mix": 0.9, "demos_25": 0.8, "demos_50": 0.85, "polyak": 0.32}
    results = {c.id: _result(c, finals.get(c.variant, 0.3)) for c in exp.cells}
    verdict = driving_verdict(exp, results)
    assert "Kept changes: mix, demos_25, demos_50." in verdict and "not yet" in verdict
    assert "`combined` = --set nac_v_hat=mix --set demo_fraction_online=0.5 (DRIVING_VARIANTS)" in verdict
    # the combination's cells, as DRIVING_VARIANTS would plan them
    exp.conditions = [replace(cond, cells=cond.cells + [replace(c, variant="combined") for c in cond.cells
                                                         if c.variant == "default"]) for cond in exp.conditions]
    combined = [c for c in exp.cells if c.variant == "combined"]
    results |= {c.id: _result(c, 0.95) for c in combined}
    assert "Choice among default, mix, demos_25, demos_50, combined: **combined**" in driving_verdict(exp, results)
    results |= {c.id: _result(c, 0.95, crash=0.5) for c in combined}  # crashing in half its episodes
    assert "Choice among default, mix, demos_25, demos_50: **mix**" in driving_verdict(exp, results)


def test_the_camera_study_reads_the_choice_bags_as_frames_and_its_rule_picks_a_safe_best():
    """--experiments camera: every CAMERA_VARIANTS x seed on the expert and person choice bags, as pixels;
    the verdict waits for every cell, then takes the best final score among variants crashing <= 20 %."""
    from nac_ros.experiments.grid import CAMERA_VARIANTS
    from nac_ros.experiments.report import camera_verdict

    grid = build_grid(PRESETS["quick"], ("camera",))
    exp = grid.experiments[0]
    assert [c.name for c in exp.conditions] == ["expert", "person normal"]
    assert len(exp.cells) == 2 * len(CAMERA_VARIANTS) * 3 and {c.obs for c in exp.cells} == {"pixels"}
    assert {c.eval_interval for c in exp.cells} == {5000}  # every other of the preset's points, as the judgement
    assert set(grid.bags) == {"drv_expert_d1_t0", "drv_person_normal_d1_t0"}  # the driving study's bags
    finals = {"nature": 0.5, "nature_shift": 0.6, "small": 0.55, "small_shift": 0.9}
    crash = {"small_shift": 0.4}
    results = {c.id: _result(c, finals[c.variant], crash.get(c.variant, 0.0)) for c in exp.cells[1:]}
    assert "not yet: 1 cells to run" in camera_verdict(exp, results)
    results[exp.cells[0].id] = _result(exp.cells[0], finals["nature"])
    verdict = camera_verdict(exp, results)
    assert "Choice among nature, nature_shift, small: **nature_shift** (the pixels preset: --set network=cnn " \
           "--set augment=shift)" in verdict, verdict


def test_the_driving_judgement_is_held_out_and_evaluates_where_the_targets_look():
    """--experiments driving_judge: seed 7 on track 3 (nothing chosen there), five bags, learner seeds 300-304;
    greedy evaluations every 5000 steps (after the demonstrations, at 10 000, 15 000 and the end); one bag
    recorded through the cockpit in a browser."""
    from nac_ros.experiments.grid import DRIVING_JUDGE_SEEDS

    grid = build_grid(PRESETS["quick"], ("driving_judge",))
    exp = grid.experiments[0]
    assert [c.name for c in exp.conditions] == ["expert", "50%", "person normal", "person careful", "person fast",
                                                "person cockpit"]
    assert {c.bag for c in exp.cells} == {"drv_expert_d7_t3", "drv_p50_d7_t3", "drv_person_normal_d7_t3",
                                          "drv_person_careful_d7_t3", "drv_person_fast_d7_t3",
                                          "drv_person_cockpit_d8_t3"}
    # the headline's recording: 1500 steps of the normal person-like driver through the browser cockpit
    cockpit = grid.bags["drv_person_cockpit_d8_t3"].command(Path("b"))
    assert "--launch-cockpit" in cockpit and cockpit[cockpit.index("--transitions") + 1] == "1500"
    assert cockpit[cockpit.index("--track-seed") + 1] == "3" and cockpit[cockpit.index("--time-limit") + 1] == "400"
    assert {c.seed for c in exp.cells} == set(DRIVING_JUDGE_SEEDS)
    trained = [c for c in exp.cells if c.online_steps]
    assert {c.eval_interval for c in trained} == {5000} and {c.pretrain_updates for c in trained} == {5000}
    assert {c.variant for c in trained} >= {"default", "paper", "bc"}


def test_the_judgement_reads_the_issues_targets_off_the_cells():
    """judge_verdict: one row per target (person bags: return per step and crashes; after the demonstrations:
    NAC against BC and CQL; after fine-tuning: the expert's share, crashes, no collapse); a target waits for
    all its cells, and a collapse after 10 000 steps fails it even when the final return is good."""
    from nac_ros.experiments.report import CellResult, judge_verdict

    exp = build_grid(PRESETS["quick"], ("driving_judge",), peers=True).experiments[0]
    after = {"default": 120.0, "paper": 50.0, "bc": 100.0, "d3rlpy_cql": 110.0}

    def result(c, curve=((10_000, 390.0), (15_000, 395.0), (20_000, 400.0))):
        name = c.variant or c.method
        person = c.bag.startswith("drv_person")
        final = {"default": 380.0 if not person else 560.0}.get(name, 200.0)
        return CellResult(c, [], [], after[name], final if c.online_steps else after[name],
                          600.0 if person else 400.0, final_crash_share=0.05, final_length=400.0 if person else 200.0,
                          demo_length=400.0 if person else 190.0, online_evals=list(curve))

    cells = exp.cells
    results = {c.id: result(c) for c in cells[1:]}
    verdict = judge_verdict(exp, results)
    assert "| after the demonstrations | expert | – | | waiting (" in verdict  # cells[0]: expert default s300
    results[cells[0].id] = result(cells[0])
    verdict = judge_verdict(exp, results)
    lines = {(line.split(" | ")[0].strip("| "), line.split(" | ")[1]): line for line in verdict.splitlines()
             if line.startswith("| ") and " | " in line}
    # person: 560/400 = 1.40 per step against 600/400 = 1.50: 0.93x, 5 % crashed
    assert lines[("default's return per step after fine-tuning", "person cockpit")].endswith("| yes |")
    assert "(0.93×)" in lines[("default's return per step after fine-tuning", "person cockpit")]
    assert lines[("after the demonstrations", "expert")].endswith("| yes |")  # 120 >= 100 (BC) and 110 (CQL)
    # 380 of the expert's 400 is 0.95x (>= 0.9 on expert, >= 0.8 on 50 %), and the curve holds within 30 %
    assert lines[("after 20 000 fine-tuning steps", "expert")].endswith("| yes |")
    collapsed = {c.id: result(c, ((10_000, 100.0), (15_000, 390.0), (20_000, 400.0))) for c in cells}
    verdict = judge_verdict(exp, collapsed)
    assert [line for line in verdict.splitlines() if line.startswith("| after 20 000 fine-tuning steps | 50%")
            ][0].endswith("| **no** |")


def test_the_quick_preset_is_the_driving_choice_and_the_paper_stays_a_few_sets_away():
    """nac-train --preset quick --obs state gives NAC the driving study's choice (QUICK_STATE_NAC) and no other
    method; the judgement's `paper` items turn every chosen field back to the paper's Alg. 1."""
    from dataclasses import replace

    from nac_ros.experiments.grid import DRIVING_JUDGE_VARIANTS
    from nac_ros.learning.config import QUICK_STATE_NAC, LearnerConfig, parse_overrides, train_preset

    nac = train_preset("quick", "state", "nac")
    assert {k: getattr(nac, k) for k in QUICK_STATE_NAC} == QUICK_STATE_NAC
    dqfd, pixels = train_preset("quick", "state", "dqfd"), train_preset("quick", "pixels", "nac")
    literal = LearnerConfig()
    for other in (dqfd, pixels):
        assert all(getattr(other, k) == getattr(literal, k) for k in QUICK_STATE_NAC)
    paper = replace(nac, **parse_overrides(list(DRIVING_JUDGE_VARIANTS["paper"][1])))
    assert (paper.nac_v_hat, paper.demo_fraction_online, paper.updates_per_step, paper.target_tau) == \
        ("one_sample", 0.0, 1.0, 0.0)
