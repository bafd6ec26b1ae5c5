"""The learner: lr schedule, target sync, clip, exploration, demo mixing, logs, determinism, resume, and
evaluations that leave the learning alone."""
import json
from functools import partial

import gymnasium as gym
import numpy as np
import pytest
import torch

from nac_ros.learning import config as C
from nac_ros.learning.learner import Learner
from nac_ros.learning.losses import method_spec
from nac_ros.learning.policy import load_policy
from nac_ros.learning.replay import ReplayBuffer
from nac_ros.learning.runlog import read_csv
from nac_ros.learning.vector import make_vector_env
from sim import gridworld as G


def demo_buffer(env, n=3):
    buf = ReplayBuffer(1000, (), np.int64, 1, is_demo=True)
    for ep in G.record_demonstrations(env, G.PathDemonstrator(env.grid), n):
        buf.add_episode(ep.observations, ep.actions, ep.rewards, ep.terminated, ep.truncated, ep.behaviour_probs)
    return buf


def small_cfg(method="nac", **kw):
    base = dict(pretrain_updates=60, online_steps=120, learning_starts=8, target_update_interval=20,
                log_interval=10, checkpoint_interval=0)
    base.update(kw)
    return C.gridworld_config(method, **base)


def test_lr_schedule_is_the_papers():
    cfg = C.gridworld_config("dqn", optimizer="adam", lr_start=1e-4, lr_end=5e-5, pretrain_updates=1000,
                             online_steps=0)
    lrn = Learner(cfg, gym.spaces.Discrete(3), 4)
    assert lrn.learning_rate(0) == pytest.approx(1e-4)
    assert lrn.learning_rate(50) == pytest.approx(7.5e-5)  # halfway through the first tenth
    assert lrn.learning_rate(100) == pytest.approx(5e-5)
    assert lrn.learning_rate(900) == pytest.approx(5e-5)
    assert isinstance(lrn.optimizer, torch.optim.Adam)
    assert isinstance(Learner(small_cfg(), gym.spaces.Discrete(3), 4).optimizer, torch.optim.SGD)


def test_target_sync_every_T_updates_and_grad_clip():
    env = G.GridWorldEnv()
    lrn = Learner(small_cfg("dqn", target_update_interval=5, lr_start=1.0, lr_end=1.0, grad_clip=0.1),
                  env.observation_space, 4)
    demos = demo_buffer(env)
    with torch.no_grad():  # far from the targets: big TD errors, big gradients
        lrn.q_net.table.fill_(5.0)
        lrn.target_net.table.fill_(5.0)
    rng = np.random.default_rng(0)
    for i in range(4):
        terms = lrn.update(demos.sample(32, rng), online=False)
        assert terms["grad_norm"] > 0.1  # the raw norm is reported ...
    assert not torch.equal(lrn.q_net.table, lrn.target_net.table)
    before = lrn.q_net.table.detach().clone()
    lrn.update(demos.sample(32, rng), online=False)
    step = (lrn.q_net.table.detach() - before).norm().item()
    assert step == pytest.approx(0.1, rel=1e-4)  # ... and SGD's step is lr * clipped norm
    assert torch.equal(lrn.q_net.table, lrn.target_net.table)  # synced at update 5


def test_exploration_policies():
    space = gym.spaces.Discrete(2)
    lrn = Learner(small_cfg("dqn", epsilon=0.2), space, 4)
    with torch.no_grad():
        lrn.q_net.table[0] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    acts = [lrn.act(np.int64(0)) for _ in range(4000)]
    freq = np.bincount([a for a, _ in acts], minlength=4) / len(acts)
    assert freq == pytest.approx([0.05, 0.85, 0.05, 0.05], abs=0.02)
    assert dict(acts)[1] == pytest.approx(0.85) and dict(acts)[0] == pytest.approx(0.05)
    lrn = Learner(small_cfg("nac", alpha=0.5), space, 4)
    with torch.no_grad():
        lrn.q_net.table[0] = torch.tensor([0.0, 0.5 * np.log(3.0), 0.0, 0.0])  # pi = [1, 3, 1, 1] / 6
    acts = [lrn.act(np.int64(0)) for _ in range(6000)]
    freq = np.bincount([a for a, _ in acts], minlength=4) / len(acts)
    assert freq == pytest.approx([1 / 6, 0.5, 1 / 6, 1 / 6], abs=0.02)
    assert dict(acts)[1] == pytest.approx(0.5)


def test_dqfd_mixes_demos_online_nac_does_not(monkeypatch):
    env = G.GridWorldEnv()
    demos = demo_buffer(env)
    for method, share in (("dqfd", 0.25), ("nac", 0.0)):
        lrn = Learner(small_cfg(method, pretrain_updates=5, online_steps=40), env.observation_space, 4)
        lrn.fit(demos)
        seen = []
        orig = lrn.update
        monkeypatch.setattr(lrn, "update", lambda b, online: (seen.append(float(b.is_demo.mean())), orig(b, online))[1])
        lrn.fit_online(env)
        assert seen and all(s == pytest.approx(share) for s in seen), (method, seen[:3])


def run_full(out_dir, method="nac", env=None, **kw):
    env = env or G.GridWorldEnv()
    lrn = Learner(small_cfg(method, **kw), env.observation_space, 4, out_dir=out_dir)
    demos = demo_buffer(G.GridWorldEnv())
    lrn.fit(demos)
    lrn.fit_online(env)
    lrn.close()
    return lrn


def test_same_seed_same_result_other_seed_differs(tmp_path):
    a = run_full(None, seed=3).q_net.table.detach()
    b = run_full(None, seed=3).q_net.table.detach()
    c = run_full(None, seed=4).q_net.table.detach()
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


class CrashAfter(gym.Wrapper):
    """Raises after ``n`` env steps: a run killed mid-episode."""

    def __init__(self, env, n):
        super().__init__(env)
        self.left = n

    def step(self, action):
        self.left -= 1
        if self.left < 0:
            raise KeyboardInterrupt("simulated kill")
        return self.env.step(action)


@pytest.mark.parametrize("method", ["nac", "dqfd", "pcl"])
def test_resume_after_a_crash_equals_an_uninterrupted_run(tmp_path, method):
    kw = dict(checkpoint_interval=15, tensorboard=False)
    full = run_full(tmp_path / "full", method, **kw)
    with pytest.raises(KeyboardInterrupt):
        run_full(tmp_path / "crash", method, env=CrashAfter(G.GridWorldEnv(), 77), **kw)
    env = G.GridWorldEnv()
    resumed = Learner.resume(tmp_path / "crash", env.observation_space, 4)
    assert 0 < resumed.env_steps < 77  # restarts from the last episode-end checkpoint, not from scratch
    resumed.fit(demo_buffer(env))  # pretraining already done: a no-op that hands over the demos
    resumed.fit_online(env)
    resumed.close()
    assert torch.equal(full.q_net.table, resumed.q_net.table)
    assert torch.equal(full.target_net.table, resumed.target_net.table)
    assert (full.updates, full.env_steps, full.episodes) == (resumed.updates, resumed.env_steps, resumed.episodes)
    # the logs agree too, except the wall-clock figures
    strip = lambda rows: [(r["phase"], r["update"], r["env_step"], r["name"], r["value"]) for r in rows
                          if r["name"] not in ("charts/SPS", "charts/updates_per_second")]
    assert strip(read_csv(tmp_path / "full" / "metrics.csv")) == strip(read_csv(tmp_path / "crash" / "metrics.csv"))


def test_periodic_greedy_evaluation_is_logged():
    env = G.GridWorldEnv()
    lrn = Learner(small_cfg("dqn", pretrain_updates=40, online_steps=30, eval_interval=20, eval_episodes=2),
                  env.observation_space, 4)
    lrn.fit(demo_buffer(env), eval_env=G.GridWorldEnv())
    lrn.fit_online(env, eval_env=G.GridWorldEnv())
    evals = [(r["phase"], r["update"], r["env_step"], r["value"]) for r in lrn.logger.rows
             if r["name"] == "charts/eval_return"]
    assert [(p, u) for p, u, _, _ in evals[:2]] == [("pretrain", 20), ("pretrain", 40)]
    assert [(p, e) for p, _, e, _ in evals[2:]] == [("online", 20)]
    assert all(v in (0.0, 1.0) for *_, v in evals)  # one reward of 1 at the goal, mean of 2 greedy episodes


def test_resume_after_a_crash_while_pretraining(tmp_path, monkeypatch):
    kw = dict(checkpoint_interval=15, tensorboard=False)
    full = run_full(tmp_path / "full", "nac", **kw)
    original = Learner.update

    def crashing_update(self, batch, online):
        if self.updates == 37:
            raise KeyboardInterrupt("simulated kill")
        return original(self, batch, online)

    monkeypatch.setattr(Learner, "update", crashing_update)
    with pytest.raises(KeyboardInterrupt):
        run_full(tmp_path / "crash", "nac", **kw)
    monkeypatch.setattr(Learner, "update", original)
    env = G.GridWorldEnv()
    resumed = Learner.resume(tmp_path / "crash", env.observation_space, 4)
    assert (resumed.updates, resumed.env_steps, resumed.replay) == (30, 0, None)  # last checkpoint: update 30
    resumed.fit(demo_buffer(env))
    resumed.fit_online(env)
    resumed.close()
    assert torch.equal(full.q_net.table, resumed.q_net.table)
    assert full.updates == resumed.updates and full.env_steps == resumed.env_steps


def test_run_dir_has_config_logs_checkpoint_and_policy(tmp_path):
    lrn = run_full(tmp_path, "dqn", tensorboard=True)
    cfg = json.loads((tmp_path / "config.json").read_text())
    assert cfg["method"] == "dqn" and cfg["alpha"] == lrn.cfg.alpha
    assert C.load_config_json(tmp_path / "config.json") == lrn.cfg
    names = {r["name"] for r in read_csv(tmp_path / "metrics.csv")}
    assert {"losses/td_loss", "losses/loss", "charts/learning_rate", "charts/episodic_return",
            "charts/episodic_length", "charts/SPS"} <= names
    assert any((tmp_path / "tb").iterdir())
    net, cfg2 = load_policy(tmp_path / "policy.pt")
    assert torch.equal(net.table, lrn.q_net.table) and cfg2.method == "dqn"
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        load_policy(tmp_path / "bad.pt")


def test_bad_inputs_are_clear_errors():
    env = G.GridWorldEnv()
    lrn = Learner(small_cfg(), env.observation_space, 4)
    with pytest.raises(ValueError, match="demos"):
        lrn.fit(ReplayBuffer(10, (), np.int64, 1, is_demo=True))
    with pytest.raises(ValueError, match="obs_shape"):
        buf = ReplayBuffer(10, (3,), np.float32, 1, is_demo=True)
        buf.add_episode(np.zeros((2, 3), np.float32), [0], [0.0], True, False)
        lrn.fit(buf)
    with pytest.raises(ValueError, match="observation space"):
        Learner(small_cfg(), gym.spaces.MultiBinary(3), 4)


@pytest.mark.parametrize("network,space", [
    ("mlp", gym.spaces.Box(-1, 1, (5,), np.float32)),
    ("cnn", gym.spaces.Box(0, 255, (84, 84), np.uint8)),
])
def test_the_same_losses_run_on_mlp_and_cnn(network, space):
    cfg = C.LearnerConfig(method="nac", network=network, mlp_hidden=(16,), batch_size=4, pretrain_updates=2,
                          online_steps=0, progress=False, tensorboard=False, replay_capacity=100)
    lrn = Learner(cfg, space, 9)
    k = lrn.frame_stack
    demos = ReplayBuffer(100, space.shape, space.dtype, k, is_demo=True)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 255, (6, *space.shape)).astype(space.dtype)
    demos.add_episode(obs, rng.integers(0, 9, 5), rng.normal(size=5), True, False, np.full(5, 0.5))
    before = [p.detach().clone() for p in lrn.q_net.parameters()]
    for method in C.METHODS:
        lrn.method = method_spec(method)
        lrn.n_step = 3 if method == "dqfd" else 1
        batch = lrn._sample(demos, 4)
        terms = lrn.update(batch, online=False)
        assert np.isfinite(terms["loss"]), method
    assert any(not torch.equal(a, b) for a, b in zip(before, lrn.q_net.parameters()))


@pytest.mark.parametrize("num_envs", [1, 2])
def test_evaluating_more_or_less_often_leaves_the_learning_alone(num_envs):
    """A study may evaluate less often than nac-train's default (the judgement every 5000 steps): its final
    policy is then the one a user's run ends with, because an evaluation draws on nothing training uses."""
    def run(eval_interval):
        env = make_vector_env(partial(G.GridWorldEnv), num_envs) if num_envs > 1 else G.GridWorldEnv()
        eval_env = make_vector_env(partial(G.GridWorldEnv), num_envs) if num_envs > 1 else G.GridWorldEnv()
        try:
            lrn = Learner(small_cfg(num_envs=num_envs, pretrain_updates=40, eval_interval=eval_interval,
                                    eval_episodes=2, progress=False, tensorboard=False),
                          G.GridWorldEnv().observation_space, 4)
            lrn.fit(demo_buffer(G.GridWorldEnv()), eval_env=eval_env)
            lrn.fit_online(env, eval_env=eval_env)
        finally:
            for e in (env, eval_env):
                e.close()
        evals = sum(r["name"] == "charts/eval_return" for r in lrn.logger.rows)
        return lrn.q_net.table.detach().clone(), lrn.updates, evals

    often, rarely = run(20), run(0)
    assert often[2] > 4 and rarely[2] == 0
    assert often[1] == rarely[1] and torch.equal(often[0], rarely[0])
