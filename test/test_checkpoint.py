"""Checkpoints: round trip, atomicity, weights_only, corrupt files, RNG state, exact resume."""
from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from torch import nn

from nac_ros.learning.checkpoint import CheckpointError, load_checkpoint, rng_state, save_checkpoint, set_rng_state
from nac_ros.learning.replay import ReplayBuffer


def test_round_trip_network_optimizer_counters(tmp_path):
    torch.manual_seed(0)
    net = nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net(torch.randn(4, 3)).sum().backward()
    opt.step()
    state = {"network": net.state_dict(), "optimizer": opt.state_dict(), "step": 1234,
             "episode": 7, "config": {"gamma": 0.99, "method": "nac"}}
    path = tmp_path / "run" / "ckpt.pt"  # parent created
    save_checkpoint(path, state)
    back = load_checkpoint(path)
    assert back["step"] == 1234 and back["episode"] == 7 and back["config"] == {"gamma": 0.99, "method": "nac"}
    for k, v in net.state_dict().items():
        assert torch.equal(back["network"][k], v)
    assert torch.equal(back["optimizer"]["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    assert sorted(p.name for p in path.parent.iterdir()) == ["ckpt.pt"]  # no temp file left


def test_failed_write_leaves_old_checkpoint_intact(tmp_path, monkeypatch):
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, {"step": 1})
    old_bytes = path.read_bytes()

    def crashing_save(obj, f):
        f.write(b"PK\x03\x04 half a zip")  # some bytes reach the disk, then the process "crashes"
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crashing_save)  # checkpoint.py imports torch when it writes
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"step": 2})
    assert path.read_bytes() == old_bytes
    assert load_checkpoint(path) == {"step": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]


class NotATensor:
    def __init__(self):
        self.x = 1


def test_weights_only_refuses_arbitrary_objects(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"obj": NotATensor()}, path)  # a file not written by save_checkpoint
    with pytest.raises(CheckpointError, match="evil.pt"):
        load_checkpoint(path)


def test_missing_truncated_corrupt_and_non_dict_files(tmp_path):
    with pytest.raises(CheckpointError, match="nope.pt does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    good = tmp_path / "good.pt"
    save_checkpoint(good, {"w": torch.arange(1000.0)})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated.pt is truncated or corrupt"):
        load_checkpoint(truncated)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="garbage.pt"):
        load_checkpoint(garbage)
    listfile = tmp_path / "list.pt"
    torch.save([1, 2], listfile)
    with pytest.raises(CheckpointError, match="list.pt holds a list"):
        load_checkpoint(listfile)
    assert issubclass(CheckpointError, ValueError)
    with pytest.raises(ValueError, match="state must be a dict"):
        save_checkpoint(tmp_path / "x.pt", [1])


def draws(np_rng):
    return (np_rng.random(3).tolist(), torch.rand(3).tolist(), [random.random() for _ in range(3)])


@pytest.mark.parametrize("bitgen", [np.random.PCG64, np.random.MT19937, np.random.Philox])
def test_rng_round_trip_through_a_checkpoint(tmp_path, bitgen):
    np_rng = np.random.Generator(bitgen(42))
    torch.manual_seed(3)
    random.seed(4)
    draws(np_rng)  # advance a little
    save_checkpoint(tmp_path / "rng.pt", {"rng": rng_state(np_rng)})
    expected = draws(np_rng)
    other = np.random.Generator(bitgen(999))
    torch.manual_seed(0)
    random.seed(0)
    set_rng_state(other, load_checkpoint(tmp_path / "rng.pt")["rng"])
    assert draws(other) == expected


def test_set_rng_state_rejects_mismatch():
    state = rng_state(np.random.Generator(np.random.PCG64(0)))
    with pytest.raises(ValueError, match="bit generator 'PCG64'"):
        set_rng_state(np.random.Generator(np.random.MT19937(0)), state)
    with pytest.raises(ValueError, match="lacks"):
        set_rng_state(np.random.default_rng(0), {"numpy": state["numpy"]})


# ---------------------------------------------------------------- exact resume


class Trainer:
    """A miniature learner: replay sampling, dropout, Adam, gradient clipping, step counter."""

    def __init__(self, seed: int):
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.net = nn.Sequential(nn.Linear(4, 16), nn.ReLU(), nn.Dropout(0.2), nn.Linear(16, 3))
        self.opt = torch.optim.Adam(self.net.parameters(), lr=1e-2)
        self.replay = ReplayBuffer(200, (4,), np.float32, frame_stack=2)
        self.step = 0

    def act_and_learn(self):
        if self.step % 10 == 0:
            self.replay.start_episode(self.rng.normal(size=4).astype(np.float32))
        obs = self.rng.normal(size=4).astype(np.float32)
        self.replay.add(int(self.rng.integers(3)), float(self.rng.normal()), obs,
                        terminated=self.step % 10 == 9, truncated=False)
        b = self.replay.sample(8, self.rng, n_step=3)
        q = self.net(b.obs.mean(dim=1)).gather(1, b.action[:, None]).squeeze(1)
        loss = ((q - b.nstep_return) ** 2).mean()
        self.opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(self.net.parameters(), 1.0)
        self.opt.step()
        self.step += 1

    def save(self, directory):
        save_checkpoint(directory / "ckpt.pt", {"network": self.net.state_dict(),
                                                "optimizer": self.opt.state_dict(),
                                                "step": self.step, "rng": rng_state(self.rng)})
        self.replay.save(directory / "replay.npz")

    def load(self, directory):
        state = load_checkpoint(directory / "ckpt.pt")
        self.net.load_state_dict(state["network"])
        self.opt.load_state_dict(state["optimizer"])
        self.step = state["step"]
        set_rng_state(self.rng, state["rng"])
        self.replay = ReplayBuffer.load(directory / "replay.npz")


def test_resume_continues_exactly_where_it_stopped(tmp_path):
    straight = Trainer(seed=1)
    for _ in range(30):
        straight.act_and_learn()

    first = Trainer(seed=1)
    for _ in range(15):
        first.act_and_learn()
    first.save(tmp_path)
    resumed = Trainer(seed=123)  # different fresh state, overwritten by the checkpoint
    resumed.load(tmp_path)
    for _ in range(15):
        resumed.act_and_learn()

    assert resumed.step == straight.step == 30
    for a, b in zip(straight.net.parameters(), resumed.net.parameters()):
        assert torch.equal(a, b)
    assert len(resumed.replay) == len(straight.replay)
