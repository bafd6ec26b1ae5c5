"""Track sanity (state observations, small budget): NAC pretrained on p = 0.3 expert demos drives clearly
better than DQN trained on the same demos, and better than random. Figures with more seeds:
``python bench/bench_track_sanity.py``."""
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import bench_track_sanity as B  # noqa: E402  (the benchmark owns the demo recording and the random policy)

from nac_ros.learning.config import track_state_config  # noqa: E402
from nac_ros.learning.evaluate import evaluate  # noqa: E402
from nac_ros.learning.learner import Learner  # noqa: E402
from sim.demonstrator import ScriptedExpert  # noqa: E402
from sim.env import TrackEnv  # noqa: E402


@pytest.mark.slow
def test_nac_beats_dqn_and_random_on_imperfect_demos():
    torch.set_num_threads(1)
    env = TrackEnv(obs_mode="state", time_limit=B.TIME_LIMIT)
    demos = B.record_expert(env, ScriptedExpert(p=0.3, seed=0), 2500, seed=0)
    returns = {"random": evaluate(B.RandomPolicy(0), env, 3, seed=1000).mean_return}
    for method in ("nac", "dqn"):
        lrn = Learner(track_state_config(method, seed=1, pretrain_updates=2500, progress=False, tensorboard=False),
                      env.observation_space, 9)
        lrn.fit(demos)
        returns[method] = evaluate(lrn.q_net, env, 3, seed=1000).mean_return
    # README (bench_track_sanity.py, more seeds and updates): NAC 157, DQN 23, random 3.2. This run's budget
    # (2500 updates, 3 episodes) gave NAC 91, DQN 21, random 3.2 (2026-12-16): the thresholds sit below
    # that with room for the seed, and fail a NAC that is merely "better than DQN".
    assert returns["nac"] > 60.0, returns
    assert returns["nac"] > 3.0 * max(returns["dqn"], 1.0), returns
    assert returns["nac"] > returns["random"] + 50.0, returns
