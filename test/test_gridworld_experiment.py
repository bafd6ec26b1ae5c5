"""Toy Minecraft (paper sec. 5.4): from demos of the long path both methods follow it; after finetuning
NAC takes the short path and DQfD keeps the long one — over several seeds; the one setting for every
map (alpha from the demonstrations), the counts over generated maps, the phase diagram and the CLI."""
import json
import math

import pytest
import torch

from nac_ros.cli import gridworld as cli
from nac_ros.experiments import gridworld as X
from nac_ros.experiments.report import gridworld_section
from nac_ros.learning.config import gridworld_alpha, gridworld_config
from sim import gridworld as G

SEEDS = [0, 1, 2]


@pytest.fixture
def short_pretraining(monkeypatch):
    """800 updates on the demonstrations instead of 2000 (enough to learn the demonstrated route) for the
    tests of plumbing; runs in this process (jobs 1) see it."""
    def config(method="nac", **kw):
        return gridworld_config(method, **{"pretrain_updates": 800, **kw})

    monkeypatch.setattr(X, "gridworld_config", config)


@pytest.mark.slow
def test_nac_finds_the_short_path_dqfd_keeps_the_long_one():
    torch.set_num_threads(1)
    results = X.run_experiment(G.default_map(), SEEDS, None, jobs=2)
    by = {(r.method, r.seed): r for r in results}
    table = X.format_table(results)
    for seed in SEEDS:
        assert by["nac", seed].demos_only.route == "long", table
        assert by["dqfd", seed].demos_only.route == "long", table
        assert by["nac", seed].finetuned.route == "short", table
        assert by["dqfd", seed].finetuned.route == "long", table
        assert by["nac", seed].switched and not by["dqfd", seed].switched
    assert by["nac", 0].finetuned.length == 6 and by["dqfd", 0].finetuned.length == 12
    assert by["nac", 0].alpha == pytest.approx(0.6 ** 11 / math.log(4)) and by["nac", 0].gamma == 0.6


def test_one_setting_alpha_from_the_demonstrations():
    # alpha ln 4 = R gamma^(L-1): the demonstrations' discounted return (L steps, reward R at the end)
    assert gridworld_alpha(12) == pytest.approx(0.6 ** 11 / math.log(4)) == pytest.approx(0.002617, abs=1e-6)
    assert gridworld_alpha(5, gamma=0.5, demo_return=2.0, n_actions=2) == pytest.approx(2 * 0.5 ** 4 / math.log(2))
    assert gridworld_config().alpha == pytest.approx(gridworld_alpha(12)) and gridworld_config().gamma == 0.6
    assert gridworld_config(alpha=0.1, gamma=0.9).alpha == 0.1  # explicit values win
    for m in G.generate_maps(4, seed=11):
        short, long = X.path_lengths(m.grid)
        cfg = X.config_for(m.grid, "nac")
        assert cfg.alpha == pytest.approx(0.6 ** (long - 1) / math.log(4))
        assert X.config_for(m.grid, "nac", alpha_scale=2.0).alpha == pytest.approx(2 * cfg.alpha)
        assert X.time_limit(m.grid) == long + 8
    assert X.time_limit(G.default_map()) == 20
    with pytest.raises(ValueError, match="demo_steps"):
        gridworld_alpha(0)


def test_soft_optimal_route_shows_the_entropy_pitfall():
    g = G.default_map()
    assert X.soft_optimal_route(g, gridworld_alpha(12), 0.6) == "short"
    assert X.soft_optimal_route(g, 1e-4, 0.99) == "short"  # almost hard: the shortest route
    assert X.soft_optimal_route(g, 0.1, 0.99) == "fail"  # the paper's alpha, gamma: wandering beats the goal


def _run(method, seed, name, demos, finetuned):
    return X.RunResult(method, seed, X.PhaseResult(True, 1, demos), X.PhaseResult(finetuned != "fail", 1, finetuned),
                       0.0, name)


def test_wilson_interval_and_switch_counts():
    assert X.wilson(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    lo, hi = X.wilson(54, 60)
    assert lo == pytest.approx(0.7985, abs=1e-3) and hi == pytest.approx(0.9533, abs=1e-3)
    assert all(math.isnan(v) for v in X.wilson(0, 0))
    results = [_run("nac", 0, "a", "long", "short"), _run("dqfd", 0, "a", "long", "long"),
               _run("nac", 1, "a", "long", "other"), _run("dqfd", 1, "a", "long", "short"),
               _run("nac", 0, "b", "fail", "short"), _run("dqfd", 0, "b", "long", "long")]
    s = X.switch_summary(results)
    assert s["maps"] == 2 and (s["nac"]["k"], s["nac"]["n"]) == (1, 3) and (s["dqfd"]["k"], s["dqfd"]["n"]) == (1, 3)
    assert (s["both"]["k"], s["both"]["n"]) == (1, 3)  # only (a, 0): NAC switched and DQfD did not
    assert [(f["map"], f["seed"]) for f in s["failing"]["nac"]] == [("a", 1), ("b", 0)]
    assert [(f["map"], f["seed"]) for f in s["failing"]["dqfd"]] == [("a", 1)]
    assert "NAC switches, DQfD not" in X.format_table(results)


def test_cli_writes_table_png_and_configs(tmp_path, capsys, short_pretraining):
    rc = cli.main(["--seeds", "1", "--out", str(tmp_path), "--online-steps", "200", "--jobs", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "after finetuning" in out and "nac" in out and "dqfd" in out
    for name in ("results.txt", "results.json", "gridworld.png", "nac/seed0/config.json", "dqfd/seed0/metrics.csv"):
        assert (tmp_path / name).is_file(), name
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["max_steps"] == 20 and data["config"]["nac"]["alpha"] == pytest.approx(gridworld_alpha(12))


@pytest.mark.slow  # an experiment run: the full suite
def test_cli_generates_maps_and_counts_switches(tmp_path, capsys, short_pretraining):
    assert cli.main(["--generate", "3", "--seed", "5", "--maps-only", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in (tmp_path / "maps").iterdir()) == ["gen5_000.txt", "gen5_001.txt", "gen5_002.txt"]
    assert not (tmp_path / "results.json").exists()
    rc = cli.main(["--generate", "2", "--seed", "5", "--seeds", "1", "--online-steps", "100", "--jobs", "1",
                   "--out", str(tmp_path / "run")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "Wilson" in out and "gen5_001.txt" in out
    data = json.loads((tmp_path / "run" / "results.json").read_text())
    assert [m["name"] for m in data["maps"]] == ["gen5_000.txt", "gen5_001.txt"]
    assert data["summary"]["nac"]["n"] == 2 and data["how"]["generator_seed"] == 5
    assert {(r["map"], r["method"]) for r in data["results"]} == {(m, k) for m in ("gen5_000.txt", "gen5_001.txt")
                                                                 for k in ("nac", "dqfd")}
    for m in data["maps"]:  # alpha from each map's own demonstrations
        assert m["alpha"] == pytest.approx(gridworld_alpha(m["long_path"]))
    assert (tmp_path / "run" / "gridworld.png").stat().st_size > 5_000
    assert (tmp_path / "run" / "gen5_000" / "nac" / "seed0" / "config.json").is_file()
    loaded = X.load_results(data)
    assert len(loaded) == 4 and loaded[0].map == "gen5_000.txt"
    section = gridworld_section(tmp_path / "run")  # nac-repro's report of the minecraft cell
    assert "| NAC switches | " in section and "Wilson" in section and "| gen5_001.txt | " in section


@pytest.mark.slow  # an experiment run: the full suite
def test_phase_diagram_reads_routes_during_fine_tuning(tmp_path, short_pretraining):
    grid = G.default_map()
    rows = X.phase_diagram([("minecraft.txt", grid)], [0.6], [1.0], [60, 120], [0])
    assert {(r["method"], r["steps"]) for r in rows} == {(m, s) for m in ("nac", "dqfd") for s in (60, 120)}
    assert all(r["demos_only"] == "long" for r in rows)
    dqfd = [r for r in rows if r["method"] == "dqfd"]
    assert all(r["alpha_scale"] is None for r in dqfd)  # DQfD has no alpha: one run per gamma
    table = X.phase_table(rows)
    assert len(table) == 4 and all(t["seeds"] == 1 for t in table)
    assert "alpha/rule" in X.format_phase_table(table)
    X.plot_phase_diagram(rows, [("minecraft.txt", grid)], tmp_path / "phase.png")
    assert (tmp_path / "phase.png").stat().st_size > 5_000
    # the greedy route read during fine-tuning is the one a run of that budget ends with
    r60 = X.run_one(grid, "nac", 0, None, online_steps=60)
    assert r60.finetuned.route == next(r["route"] for r in rows if r["method"] == "nac" and r["steps"] == 60)


def exit_code(argv) -> int:
    """nac-gridworld's exit status whether main returns it or raises SystemExit (argparse does)."""
    try:
        return cli.main(argv)
    except SystemExit as e:
        return e.code


def test_cli_rejects_a_map_without_a_path(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("SWG\n")
    assert exit_code(["--map", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "no path" in capsys.readouterr().err
    assert exit_code(["--maps-only", "--out", str(tmp_path / "o")]) == 2
    assert "--maps-only needs --generate" in capsys.readouterr().err
    assert not (tmp_path / "o" / "results.json").exists()
