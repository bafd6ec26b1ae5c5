"""d3rlpy as a peer (nac_ros/experiments/d3rlpy_peer.py, nac-d3rlpy): our episodes become d3rlpy's with
explicit terminals and timeouts, DiscreteCQL trains on a real nac-demos bag and is scored by our greedy
evaluator, and nac-repro puts the peers in the baselines and imperfect experiments."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nac_ros.experiments.d3rlpy_peer import have_d3rlpy, mdp_dataset
from nac_ros.experiments.grid import PEER_METHODS, PRESETS, build_grid
from sim.episode import Episode

pytestmark = pytest.mark.skipif(not have_d3rlpy(), reason="the d3rlpy extra is not installed "
                                                          "(make venv installs requirements-d3rlpy.txt)")
ROOT = Path(__file__).resolve().parents[1]


def episode(t: int, terminated: bool, start: float) -> Episode:
    obs = np.arange(t + 1, dtype=np.float32)[:, None] * np.ones((1, 3), np.float32) + start
    return Episode(obs, np.arange(t) % 9, np.ones(t, np.float32), terminated, not terminated,
                   np.full(t, np.nan, np.float32))


def test_episodes_keep_their_terminals_and_timeouts():
    ds = mdp_dataset([episode(4, True, 0.0), episode(3, False, 100.0)])
    eps = ds.episodes
    assert [len(e.actions) for e in eps] == [4, 3]
    assert [bool(e.terminated) for e in eps] == [True, False]
    np.testing.assert_array_equal(eps[1].observations[:, 0], [100.0, 101.0, 102.0])  # s_0..s_{T-1}
    np.testing.assert_array_equal(eps[0].actions.ravel(), [0, 1, 2, 3])


@pytest.mark.slow
def test_cql_trains_on_a_bag_and_is_scored_like_nac_train(tmp_path):
    bag = tmp_path / "bag"
    subprocess.run([sys.executable, "-m", "nac_ros.cli.demos", "--out", str(bag), "--transitions", "300",
                    "--time-limit", "60", "--seed", "0", "--no-progress"], check=True, cwd=ROOT, timeout=300)
    out = tmp_path / "cql"
    proc = subprocess.run([sys.executable, "-m", "nac_ros.cli.d3rlpy_peer", "--bag", str(bag), "--algo", "d3rlpy_cql",
                           "--pretrain-steps", "60", "--eval-episodes", "2", "--seed", "3", "--out", str(out),
                           "--no-progress"], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    res = json.loads((out / "results.json").read_text())
    assert res["method"] == "d3rlpy_cql" and res["pretrain_updates"] == 60 and res["online_steps"] == 0
    assert len(res["final_eval"]["returns"]) == 2 and res["demonstrations"]["episodes"] >= 5
    assert "pretrain,60,0,charts/eval_return" in (out / "metrics.csv").read_text()
    assert json.loads((out / "config.json").read_text())["matched"]["mlp_hidden"] == [128, 128]
    again = subprocess.run([sys.executable, "-m", "nac_ros.cli.d3rlpy_peer", "--bag", str(bag), "--out", str(out)],
                           capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert again.returncode == 2 and "already holds a finished run" in again.stderr
    assert "Traceback" not in again.stderr


def test_repro_grid_has_the_peers_after_the_demonstrations_only():
    grid = build_grid(PRESETS["quick"], ("baselines", "imperfect"), seeds=[0], peers=True)
    peers = [c for c in grid.cells if c.method in PEER_METHODS]
    assert {c.method for c in peers} == set(PEER_METHODS)
    assert {c.bag for c in peers} == {"expert_3000", "p30_3000", "p50_3000", "p80_3000"}
    assert all(c.online_steps == 0 and c.argv(Path("/r"))[0] == "nac-d3rlpy" for c in peers)
    assert not [c for c in build_grid(PRESETS["quick"], ("baselines",), seeds=[0]).cells if c.method in PEER_METHODS]
