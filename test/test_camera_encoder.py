"""The CPU-sized camera encoder (network cnn_small) and DrQ's random shift (augment shift): what they
compute, that they are selectable by config beside the Nature CNN, and that the whole path — train,
checkpoint, policy, export — takes the small encoder as it takes the Nature CNN."""
import numpy as np
import pytest
import torch

from nac_ros.learning.augment import random_shift, shift_batch
from nac_ros.learning.config import LearnerConfig, parse_overrides
from nac_ros.learning.nets import NatureCNNQ, SmallCNNQ, make_q_network, parameter_count


@pytest.mark.parametrize("network, cls", [("cnn", NatureCNNQ), ("cnn_small", SmallCNNQ)])
def test_frame_networks_take_stacked_frames_and_count_their_parameters(network, cls):
    net = make_q_network(network, (84, 84), 9, frame_stack=4)
    assert isinstance(net, cls)
    q = net(torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8))
    assert q.shape == (3, 9) and torch.isfinite(q).all()
    counted = parameter_count(network, (84, 84), 9, None, 4, ())
    assert counted == sum(p.numel() for p in net.parameters())
    with pytest.raises(ValueError, match=f"{cls.__name__} takes"):
        net(torch.zeros(1, 3, 84, 84))


def test_the_small_encoder_is_a_fraction_of_the_nature_cnn():
    """Multiply-adds of one forward, counted from the layers (the bench measures time)."""
    def macs(net):
        total, x = 0, torch.zeros(1, 4, 84, 84)
        for layer in net.conv:
            y = layer(x)
            if isinstance(layer, torch.nn.Conv2d):
                total += y.numel() * layer.in_channels * layer.kernel_size[0] * layer.kernel_size[1]
            x = y
        return total + sum(m.in_features * m.out_features for m in net.head if isinstance(m, torch.nn.Linear))

    small, nature = macs(SmallCNNQ()), macs(NatureCNNQ())
    assert small * 6 < nature, (small, nature)


def test_random_shift_moves_each_sample_by_its_own_offset_within_pad():
    rng = np.random.default_rng(3)
    frames = torch.arange(2 * 2 * 10 * 10, dtype=torch.int64).reshape(2, 2, 10, 10).to(torch.uint8)
    out = random_shift(frames, 2, np.random.default_rng(3))
    dy, dx = rng.integers(0, 5, size=2), rng.integers(0, 5, size=2)  # the same draws, in the same order
    padded = torch.nn.functional.pad(frames.float(), (2, 2, 2, 2), mode="replicate").to(torch.uint8)
    for b in range(2):
        want = padded[b, :, dy[b]:dy[b] + 10, dx[b]:dx[b] + 10]
        assert torch.equal(out[b], want), b
    assert out.dtype == torch.uint8 and out.shape == frames.shape
    assert torch.equal(random_shift(frames, 0, rng), frames)


def test_shift_batch_shifts_s_and_next_s_apart_and_keeps_the_rest():
    from nac_ros.learning.batch import Batch

    b = 64
    frames = torch.randint(0, 256, (b, 4, 84, 84), dtype=torch.uint8)
    zeros = torch.zeros(b)
    batch = Batch(frames, torch.zeros(b, dtype=torch.int64), zeros, frames.clone(), zeros, zeros, zeros, zeros,
                  torch.full((b,), -1, dtype=torch.int64), zeros, frames.clone(), zeros)
    out = shift_batch(batch, 4, np.random.default_rng(0))
    assert not torch.equal(out.obs, out.next_obs)  # the same frames, shifted by other offsets
    assert torch.equal(out.action, batch.action) and torch.equal(out.reward, batch.reward)
    again = shift_batch(batch, 4, np.random.default_rng(0))
    assert torch.equal(out.obs, again.obs) and torch.equal(out.next_obs, again.next_obs)  # seeded


def test_config_selects_them_and_refuses_a_shift_of_state_vectors():
    cfg = LearnerConfig(**parse_overrides(["network=cnn_small", "augment=shift", "augment_pad=4"]))
    assert (cfg.network, cfg.augment, cfg.augment_pad) == ("cnn_small", "shift", 4)
    with pytest.raises(ValueError, match="augment"):
        LearnerConfig(network="mlp", augment="shift")
    with pytest.raises(ValueError, match="augment"):
        LearnerConfig(augment="crop")


@pytest.mark.slow  # trains and exports: the full suite
def test_the_small_encoder_trains_with_shifts_drives_as_a_policy_and_exports(tmp_path):
    """nac-train's learner on pixel demonstrations with network=cnn_small and augment=shift; the
    policy.pt it writes acts through Policy and exports to ONNX with the same Q values."""
    from nac_ros.bags.reader import read_bags
    from nac_ros.learning.export import export_policy
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.policy import Policy
    from nac_ros.learning.replay import ReplayBuffer
    from sim.env import TrackEnv

    data = read_bags(["bags/demo_mixed"], obs="pixels")
    episodes = data.episodes[:2]
    demos = ReplayBuffer.from_episodes(list(episodes), data.obs_shape, data.obs_dtype, frame_stack=4)
    env = TrackEnv(obs_mode="pixels")
    cfg = LearnerConfig(method="nac", network="cnn_small", augment="shift", pretrain_updates=20, online_steps=0,
                        batch_size=8, target_update_interval=10, eval_interval=0, checkpoint_interval=0,
                        progress=False, tensorboard=False)
    learner = Learner(cfg, env.observation_space, 9, out_dir=tmp_path)
    learner.fit(demos)
    learner.close()
    env.close()
    policy = Policy.from_checkpoint(tmp_path / "policy.pt")
    assert policy.spec.frame_stack == 4 and policy.spec.image_size == 84
    action = policy.act(episodes[0].observations[0])
    assert 0 <= action < 9
    onnx = pytest.importorskip("onnxruntime")
    model, _spec = export_policy(tmp_path / "policy.pt", "onnx", tmp_path / "policy.onnx")
    frames = np.stack([np.stack([episodes[0].observations[i]] * 4) for i in range(5)]).astype(np.uint8)
    session = onnx.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    got = session.run(None, {session.get_inputs()[0].name: frames})[0]
    want = learner.q_net.eval()(torch.from_numpy(frames)).detach().numpy()
    np.testing.assert_allclose(got, want, atol=1e-4)
