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
