"""Fine-tuning and evaluation over Gymnasium vector envs (nac_ros/learning/vector.py): the same episodes
give the same returns in parallel, every environment step lands in the replay, the updates-per-step ratio
holds, and a vector run checkpoints and resumes."""
from functools import partial

import numpy as np
import pytest
import torch

from nac_ros.learning import config as C
from nac_ros.learning.evaluate import evaluate
from nac_ros.learning.learner import Learner
from nac_ros.learning.nets import q_network_from_kwargs
from nac_ros.learning.vector import make_vector_env
from sim import gridworld as G
from sim.env import TrackEnv


def test_vector_evaluation_returns_the_serial_evaluations_episodes():
    env = TrackEnv(obs_mode="state", time_limit=60)
    torch.manual_seed(3)
    net = q_network_from_kwargs(dict(network="mlp", obs_shape=list(env.observation_space.shape), n_actions=9,
                                     n_states=None, frame_stack=1, mlp_hidden=[16, 16]))
    serial = evaluate(net, env, 5, seed=11)
    venv = make_vector_env(partial(TrackEnv, obs_mode="state", time_limit=60), 2)
    try:
        parallel = evaluate(net, venv, 5, seed=11)
        capped = evaluate(net, venv, 3, seed=11, max_steps=7)
    finally:
        venv.close()
        env.close()
    assert parallel.returns == serial.returns and parallel.lengths == serial.lengths
    assert len(set(np.round(serial.returns, 9))) > 1  # different episodes, not one repeated
    assert capped.lengths == [min(7, n) for n in serial.lengths[:3]]


def grid_config(**kw):
    base = dict(pretrain_updates=0, online_steps=300, learning_starts=20, batch_size=8, eval_interval=0,
                checkpoint_interval=0, log_interval=10)
    base.update(kw)
    return C.gridworld_config("nac", **base)


def test_vector_fine_tuning_stores_every_step_and_keeps_the_update_ratio(tmp_path):
    venv = make_vector_env(partial(G.GridWorldEnv), 3)
    try:
        lrn = Learner(grid_config(num_envs=3, updates_per_step=0.5), venv.single_observation_space, 4)
        lrn.fit_online(venv)
    finally:
        venv.close()
    assert lrn.env_steps == 300  # 100 vector steps of 3
    # every step of a finished episode is in the replay; the running ones are not yet
    assert 300 - 3 * G.GridWorldEnv().max_steps <= len(lrn.replay) <= 300
    assert lrn.episodes >= 3 and lrn.episodes_started == lrn.episodes + 3
    # half an update per environment step once the replay held learning_starts transitions
    assert 0.5 * (300 - 3 * 50 - 20) <= lrn.updates <= 150


def test_single_env_update_ratio():
    env = G.GridWorldEnv()
    for ratio, expected in ((1.0, 300 - 19), (2.0, 2 * (300 - 19)), (0.25, (300 - 19) // 4)):
        lrn = Learner(grid_config(updates_per_step=ratio), env.observation_space, 4)
        lrn.fit_online(env)
        assert lrn.updates == pytest.approx(expected, abs=1), ratio


def test_vector_run_checkpoints_and_resumes(tmp_path):
    venv = make_vector_env(partial(G.GridWorldEnv), 2)
    try:
        cfg = grid_config(num_envs=2, online_steps=100, checkpoint_interval=50, progress=False, tensorboard=False)
        lrn = Learner(cfg, venv.single_observation_space, 4, out_dir=tmp_path)
        lrn.fit_online(venv)
        lrn.close()
        resumed = Learner.resume(tmp_path, venv.single_observation_space, 4)
        assert (resumed.env_steps, resumed.updates, resumed.episodes_started) == \
               (lrn.env_steps, lrn.updates, lrn.episodes_started)
        assert len(resumed.replay) == len(lrn.replay)
        resumed.cfg = C.LearnerConfig(**{**cfg.to_dict(), "online_steps": 200})  # a longer budget
        resumed.fit_online(venv)
        resumed.close()
    finally:
        venv.close()
    assert resumed.env_steps == 200 and resumed.updates > lrn.updates and (tmp_path / "policy.pt").exists()


def test_train_freq_of_old_runs_reads_as_updates_per_step():
    cfg = C.config_from_dict({**C.LearnerConfig().to_dict(), "train_freq": 4} | {"updates_per_step": 1.0})
    assert cfg.updates_per_step == 0.25
    with pytest.raises(ValueError, match="updates_per_step"):
        C.LearnerConfig(updates_per_step=0)
