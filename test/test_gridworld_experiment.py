"""Toy Minecraft (paper sec. 5.4): from demos of the long path both methods follow it; after finetuning
NAC takes the short path and DQfD keeps the long one — over several seeds."""
import torch

from nac_ros.cli import gridworld as cli
from nac_ros.experiments import gridworld as X
from sim import gridworld as G

SEEDS = [0, 1, 2]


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
    assert by["nac", 0].finetuned.length == 6 and by["dqfd", 0].finetuned.length == 12


def test_cli_writes_table_png_and_configs(tmp_path, capsys):
    rc = cli.main(["--seeds", "1", "--out", str(tmp_path), "--online-steps", "200", "--jobs", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "after finetuning" in out and "nac" in out and "dqfd" in out
    for name in ("results.txt", "results.json", "gridworld.png", "nac/seed0/config.json", "dqfd/seed0/metrics.csv"):
        assert (tmp_path / name).is_file(), name


def test_cli_rejects_a_map_without_a_path(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("SWG\n")
    try:
        cli.main(["--map", str(bad), "--out", str(tmp_path / "o")])
    except SystemExit as e:
        assert e.code == 2
    assert "no path" in capsys.readouterr().err
