"""nac_ros.learning.policy: frame stacking like the replay buffer, greedy vs π_Q sampling."""
import numpy as np
import pytest
import torch

from nac_ros.learning.nets import MLPQ
from nac_ros.learning.policy import ObservationSpec, Policy


class LastFrameMean(torch.nn.Module):
    """Q(s, a) = a · mean of the newest frame: greedy picks the last action iff that mean is > 0."""

    def forward(self, obs):
        return obs[:, -1].float().mean(dim=(1, 2))[:, None] * torch.arange(3.0)


def test_frames_stack_like_replay_and_restart_per_episode():
    policy = Policy(LastFrameMean(), alpha=0.1, spec=ObservationSpec("pixels", 4, 2, None))
    frames = [np.full((2, 2), v, np.uint8) for v in (1, 2, 3)]
    stacked = policy.observe(frames[0])
    assert stacked.shape == (1, 4, 2, 2) and (stacked[0, :, 0, 0] == [1, 1, 1, 1]).all()
    policy.observe(frames[1])
    assert (policy.observe(frames[2])[0, :, 0, 0] == [1, 1, 2, 3]).all()
    policy.start_episode()
    assert (policy.observe(frames[2])[0, :, 0, 0] == [3, 3, 3, 3]).all()


def test_greedy_is_argmax_and_sampling_follows_softmax_q_over_alpha():
    net = MLPQ(obs_dim=2, n_actions=3, hidden=())
    with torch.no_grad():
        net.body[0].weight.zero_()
        net.body[0].bias.copy_(torch.tensor([0.0, 0.1, 0.2]))
    policy = Policy(net, alpha=0.1, spec=ObservationSpec("state", 1, None, 2), seed=3)
    obs = np.zeros(2, np.float32)
    assert policy.act(obs) == 2
    counts = np.bincount([policy.act(obs, sample=True) for _ in range(4000)], minlength=3) / 4000
    expected = np.exp([0.0, 1.0, 2.0]) / np.exp([0.0, 1.0, 2.0]).sum()  # softmax(Q / α)
    np.testing.assert_allclose(counts, expected, atol=0.03)
    again = Policy(net, alpha=0.1, spec=ObservationSpec("state", 1, None, 2), seed=3)
    first = Policy(net, alpha=0.1, spec=ObservationSpec("state", 1, None, 2), seed=3)
    assert [again.act(obs, sample=True) for _ in range(20)] == [first.act(obs, sample=True) for _ in range(20)]


def test_a_policy_file_that_asks_for_a_giant_network_is_refused_before_allocating(tmp_path):
    """A policy.pt whose net_kwargs ask for 2^20 x 2^20 layers would allocate terabytes."""
    from nac_ros.learning import checkpoint as ckpt
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.policy import CHECKPOINT_FORMAT, load_policy

    path = tmp_path / "policy.pt"
    kwargs = {"network": "mlp", "obs_shape": [2**20], "n_actions": 9, "n_states": None, "frame_stack": 1,
              "mlp_hidden": [2**20]}
    ckpt.save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "net_kwargs": kwargs, "q_net": {},
                                "config": LearnerConfig(network="mlp").to_dict()})
    with pytest.raises(ckpt.CheckpointError, match=r"asks for 1\.1e\+12 parameters"):
        load_policy(path)


def test_a_state_history_policy_stacks_states_trains_saves_and_exports(tmp_path):
    """state_history = 3 (the driving study's history_3): the MLP reads the last three state vectors,
    acting stacks them like the replay buffer, and the file and its ONNX export keep the stack."""
    from dataclasses import replace

    from nac_ros.learning.config import train_preset
    from nac_ros.learning.export import export_policy, load_onnx_policy
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.policy import save_policy
    from nac_ros.learning.replay import ReplayBuffer
    from sim.env import TrackEnv

    env = TrackEnv(obs_mode="state")
    cfg = replace(train_preset("quick", "state"), state_history=3, progress=False, tensorboard=False)
    learner = Learner(cfg, env.observation_space, 9)
    assert learner.frame_stack == 3 and learner.q_net.body[0].in_features == 3 * 17
    states = [env.reset(seed=0)[0]]
    for a in (3, 3, 0, 1):
        states.append(env.step(a)[0])
    replay = ReplayBuffer(16, (17,), np.float32, frame_stack=3)
    replay.add_episode(np.stack(states), np.array([3, 3, 0, 1]), np.ones(4), False, True)
    learner.update(replay.sample(8, np.random.default_rng(0)), online=True)  # (B, 3, 17) in
    path = tmp_path / "policy.pt"
    save_policy(path, learner.q_net, learner.net_kwargs, cfg)
    policy = Policy.from_checkpoint(path)
    assert policy.spec.frame_stack == 3 and policy.spec.state_dim == 17
    first = policy.observe(states[0])
    assert first.shape == (1, 3, 17) and (first[0] == states[0]).all()  # the first state fills the stack
    assert (policy.observe(states[1])[0, -1] == states[1]).all()
    model, _ = export_policy(path, "onnx", tmp_path / "policy.onnx")
    onnx, doc = load_onnx_policy(model)
    assert doc["input"]["shape"] == ["batch", 3, 17] and doc["observation"]["frame_stack"] == 3
    x = np.stack([states[0], states[1], states[2]])[None]
    np.testing.assert_allclose(onnx.q_values(x).numpy(), policy.q_values(x).numpy(), rtol=1e-5, atol=1e-5)
    env.close()
