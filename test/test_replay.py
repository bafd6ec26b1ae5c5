"""Replay buffer: hand-checked stacking, wraparound, n-step, sequences, demo flag, persistence.

Observations in most tests are int64 scalars named after their episode and step (e.g. 203 = episode 2,
step 3), so every expected stack can be read off by hand.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from nac_ros.learning.batch import Batch, SequenceBatch
from nac_ros.learning.replay import ReplayBuffer


def scalar_buffer(capacity=20, frame_stack=1, **kw) -> ReplayBuffer:
    return ReplayBuffer(capacity, (), np.int64, frame_stack=frame_stack, **kw)


def add_steps(buf: ReplayBuffer, episode: int, steps: int, terminated=False, truncated=False, reward0=1.0):
    """Episode `episode` with observations 100*episode + t, action t, reward reward0 + t."""
    buf.start_episode(100 * episode)
    for t in range(steps):
        last = t == steps - 1
        buf.add(t, reward0 + t, 100 * episode + t + 1, terminated=terminated and last,
                truncated=truncated and last)


# ---------------------------------------------------------------- stacking


def test_stacking_repeats_first_frame_and_never_crosses_episodes():
    buf = scalar_buffer(frame_stack=3)
    add_steps(buf, 1, 3, terminated=True)
    add_steps(buf, 2, 2, truncated=True)
    b = buf.all_transitions()
    assert len(buf) == 5
    assert b.obs.tolist() == [[100, 100, 100], [100, 100, 101], [100, 101, 102],
                              [200, 200, 200], [200, 200, 201]]
    assert b.next_obs.tolist() == [[100, 100, 101], [100, 101, 102], [101, 102, 103],
                                   [200, 200, 201], [200, 201, 202]]
    assert b.obs.dtype == torch.int64 and b.obs.shape == (5, 3)


def test_pixel_frames_keep_uint8_and_stack_shape():
    buf = ReplayBuffer(50, (84, 84), np.uint8, frame_stack=4)
    frames = [np.full((84, 84), v, dtype=np.uint8) for v in range(6)]
    buf.add_episode(frames, [0, 1, 2, 3, 4], [0.0] * 5, terminated=True, truncated=False)
    b = buf.sample(8, np.random.default_rng(0))
    assert b.obs.dtype == torch.uint8 and b.obs.shape == (8, 4, 84, 84)
    assert b.next_obs.shape == (8, 4, 84, 84)
    # each frame is constant; the stack of step a is frames max(a-3..a, 0)
    for a, obs, nxt in zip(b.action.tolist(), b.obs, b.next_obs):
        assert obs[:, 0, 0].tolist() == [max(a + j, 0) for j in range(-3, 1)]
        assert nxt[:, 0, 0].tolist() == [max(a + 1 + j, 0) for j in range(-3, 1)]


def test_frames_stored_once():
    buf = ReplayBuffer(1000, (84, 84), np.uint8, frame_stack=4)
    frame_bytes = 84 * 84 * 1000
    assert frame_bytes <= buf.nbytes < frame_bytes + 1000 * 40  # per slot: 1 frame + < 40 bytes


# ---------------------------------------------------------------- ring / wraparound


def test_wraparound_drops_transitions_whose_stack_was_overwritten():
    # capacity 8 slots, k = 3. Episode 1: 4 steps (slots 0..4), episode 2: 5 steps (positions 5..10).
    buf = scalar_buffer(capacity=8, frame_stack=3)
    add_steps(buf, 1, 4, terminated=True)
    add_steps(buf, 2, 5, terminated=True)
    # positions 0..10 written, oldest stored = 3: obs 103, 104 | 200..205.
    # Step at position 3 (obs 103) needs frames 101, 102 (gone) -> dropped. Position 4 has no step.
    b = buf.all_transitions()
    assert len(buf) == 5
    assert b.obs.tolist() == [[200, 200, 200], [200, 200, 201], [200, 201, 202], [201, 202, 203],
                              [202, 203, 204]]
    assert b.action.tolist() == [0, 1, 2, 3, 4]
    # One more episode overwrites the start of episode 2: its first step keeps needing 200.
    add_steps(buf, 3, 2, terminated=True)  # positions 11..13, oldest stored = 6 (obs 201)
    b = buf.all_transitions()
    # episode 2 steps at positions 6..9 (obs 201..204); stacks of 201 and 202 need 200 (overwritten)
    assert b.obs.tolist() == [[201, 202, 203], [202, 203, 204], [300, 300, 300], [300, 300, 301]]
    assert len(buf) == 4
    rng = np.random.default_rng(1)
    for _ in range(20):
        s = buf.sample(16, rng)
        assert set(s.obs[:, 0].tolist()) <= {201, 202, 300}


def test_episode_longer_than_capacity_keeps_newest_slots():
    buf = scalar_buffer(capacity=5, frame_stack=2)
    buf.add_episode(np.arange(10), np.arange(9), np.zeros(9), terminated=True, truncated=False)
    # newest 5 slots: observations 5..9; steps at 5..8; step 5 needs frame 4 (gone).
    b = buf.all_transitions()
    assert b.obs.tolist() == [[5, 6], [6, 7], [7, 8]]
    assert b.terminated.tolist() == [0.0, 0.0, 1.0]
    assert len(buf) == 3


def test_len_counts_transitions_not_slots():
    buf = scalar_buffer(capacity=100)
    assert len(buf) == 0
    buf.start_episode(0)
    assert len(buf) == 0
    add_steps(buf, 1, 3)  # closes the open step-less episode by reusing its slot
    assert len(buf) == 3


# ---------------------------------------------------------------- n-step


def test_nstep_stops_at_terminal_and_bootstraps_at_truncation():
    gamma = 0.5
    buf = scalar_buffer(frame_stack=1)
    add_steps(buf, 1, 3, terminated=True)  # rewards 1, 2, 3
    add_steps(buf, 2, 4, truncated=True)  # rewards 1, 2, 3, 4
    b = buf.all_transitions(n_step=3, gamma=gamma)
    # episode 1: 1 + .5*2 + .25*3 = 2.75 (terminal in window), 2 + .5*3 = 3.5, 3
    # episode 2: 1 + 1 + .75 = 2.75 (full window, γ^3), 2 + 1.5 + 1 = 4.5 (full), 3 + 2 = 5 (trunc), 4
    assert b.nstep_return.tolist() == [2.75, 3.5, 3.0, 2.75, 4.5, 5.0, 4.0]
    assert b.nstep_discount.tolist() == [0.0, 0.0, 0.0, 0.125, 0.125, 0.25, 0.5]
    assert b.nstep_next_obs.tolist() == [103, 103, 103, 203, 204, 204, 204]
    assert b.terminated.tolist() == [0, 0, 1, 0, 0, 0, 0]
    assert b.truncated.tolist() == [0, 0, 0, 0, 0, 0, 1]
    # 1-step fields and n_step=1 defaults
    one = buf.all_transitions(n_step=1, gamma=gamma)
    assert torch.equal(one.nstep_return, one.reward)
    assert torch.equal(one.nstep_next_obs, one.next_obs)
    assert one.nstep_discount.tolist() == [0.5, 0.5, 0.0, 0.5, 0.5, 0.5, 0.5]


def test_nstep_window_of_running_episode_stops_at_newest_step():
    buf = scalar_buffer()
    add_steps(buf, 1, 2)  # still open: rewards 1, 2; newest obs 102
    b = buf.all_transitions(n_step=5, gamma=0.5)
    assert b.nstep_return.tolist() == [2.0, 2.0]
    assert b.nstep_discount.tolist() == [0.25, 0.5]
    assert b.nstep_next_obs.tolist() == [102, 102]


def test_nstep_with_frame_stack_stacks_within_episode():
    buf = scalar_buffer(frame_stack=2)
    add_steps(buf, 1, 2, terminated=True)
    b = buf.all_transitions(n_step=10, gamma=0.9)
    assert b.nstep_next_obs.tolist() == [[101, 102], [101, 102]]
    assert b.nstep_return.tolist() == pytest.approx([1 + 0.9 * 2, 2.0])


# ---------------------------------------------------------------- sequences


def test_sequences_pad_after_episode_end():
    buf = scalar_buffer(frame_stack=2)
    add_steps(buf, 1, 2, terminated=True)  # two steps, rewards 1, 2
    seq = buf.sample_sequences(32, 3, np.random.default_rng(0))
    assert isinstance(seq, SequenceBatch)
    assert seq.obs.shape == (32, 4, 2)
    starts = seq.action[:, 0].tolist()
    assert set(starts) == {0, 1}
    for i, a0 in enumerate(starts):
        if a0 == 0:
            assert seq.obs[i].tolist() == [[100, 100], [100, 101], [101, 102], [101, 102]]
            assert seq.action[i].tolist() == [0, 1, 0]
            assert seq.reward[i].tolist() == [1.0, 2.0, 0.0]
            assert seq.mask[i].tolist() == [1.0, 1.0, 0.0]
            assert seq.last_index[i].item() == 2
        else:
            assert seq.obs[i].tolist() == [[100, 101], [101, 102], [101, 102], [101, 102]]
            assert seq.reward[i].tolist() == [2.0, 0.0, 0.0]
            assert seq.mask[i].tolist() == [1.0, 0.0, 0.0]
            assert seq.last_index[i].item() == 1
        assert seq.terminated[i].item() == 1.0


def test_sequences_full_window_not_terminated():
    buf = scalar_buffer()
    add_steps(buf, 1, 5, truncated=True)
    seq = buf.sample_sequences(16, 2, np.random.default_rng(3))
    for i in range(16):
        a0 = seq.action[i, 0].item()
        if a0 <= 3:  # both steps real, no end inside
            assert seq.mask[i].tolist() == [1.0, 1.0]
            assert seq.obs[i].tolist() == [100 + a0, 101 + a0, 102 + a0]
        assert seq.terminated[i].item() == 0.0  # truncated, never terminated


# ---------------------------------------------------------------- demo flag and sampling


def test_demo_flag_on_every_sample_of_a_demo_buffer():
    demo = scalar_buffer(is_demo=True)
    online = scalar_buffer()
    add_steps(demo, 1, 3, terminated=True)
    add_steps(online, 2, 3, terminated=True)
    rng = np.random.default_rng(0)
    assert demo.sample(8, rng).is_demo.tolist() == [1.0] * 8
    assert demo.sample_sequences(4, 2, rng).is_demo.tolist() == [1.0] * 4
    assert demo.all_transitions().is_demo.tolist() == [1.0] * 3
    assert online.sample(8, rng).is_demo.tolist() == [0.0] * 8
    assert online.sample(8, rng, is_demo=True).is_demo.tolist() == [1.0] * 8
    mixed = Batch.cat([demo.sample(2, rng), online.sample(3, rng)])
    assert mixed.is_demo.tolist() == [1, 1, 0, 0, 0]


def test_demo_buffer_never_overwrites():
    demo = scalar_buffer(capacity=6, is_demo=True)
    add_steps(demo, 1, 3, terminated=True)  # 4 slots
    with pytest.raises(ValueError, match="demo buffer is full"):
        demo.add_episode([200, 201, 202], [0, 1], [0.0, 0.0], True, False)  # would need 3 more
    assert demo.all_transitions().obs.tolist() == [100, 101, 102]
    demo.start_episode(200)
    demo.add(0, 0.0, 201, True, False)  # exactly fills 6 slots
    with pytest.raises(ValueError, match="demo buffer is full"):
        demo.start_episode(300)
    assert len(demo) == 4


def test_from_episodes_sizes_a_demo_buffer_exactly():
    from types import SimpleNamespace as Ep

    eps = [Ep(observations=[10, 11, 12], actions=[0, 1], rewards=[1.0, 2.0], terminated=True, truncated=False,
              behaviour_probs=[0.5, 0.25]),
           Ep(observations=[20, 21], actions=[3], rewards=[5.0], terminated=False, truncated=True)]
    demo = ReplayBuffer.from_episodes(eps, (), np.int64)
    assert demo.is_demo and demo.capacity == 5 and len(demo) == 3
    b = demo.all_transitions()
    assert b.obs.tolist() == [10, 11, 20] and b.next_obs.tolist() == [11, 12, 21]
    assert b.terminated.tolist() == [0, 1, 0] and b.truncated.tolist() == [0, 0, 1]
    assert b.behaviour_prob[:2].tolist() == [0.5, 0.25] and torch.isnan(b.behaviour_prob[2])
    assert b.is_demo.tolist() == [1, 1, 1]
    with pytest.raises(ValueError, match="episodes is empty"):
        ReplayBuffer.from_episodes([], (), np.int64)


def test_the_actions_takeovers_replaced_reach_the_batch_and_survive_pieces():
    """A coached episode's replaced_actions (sim.episode.Episode): on its steps in every batch, -1 on the
    steps of episodes without them and on online steps; a piece (--takeovers person) keeps its share."""
    from sim.episode import Episode

    coached = Episode(np.arange(5), np.array([4, 4, 1, 4]), np.ones(4, np.float32), False, True,
                      np.full(4, np.nan, np.float32), replaced_actions=np.array([-1, 7, 6, -1]))
    plain = Episode(np.arange(10, 13), np.array([2, 2]), np.ones(2, np.float32), True, False,
                    np.full(2, np.nan, np.float32))
    b = ReplayBuffer.from_episodes([coached, plain], (), np.int64).all_transitions()
    assert b.replaced_action.tolist() == [-1, 7, 6, -1, -1, -1]
    piece = coached.pieces(np.array([False, True, True, False]))[0]
    assert piece.replaced_actions.tolist() == [7, 6]
    assert ReplayBuffer.from_episodes([piece], (), np.int64).all_transitions().replaced_action.tolist() == [7, 6]
    online = scalar_buffer()
    add_steps(online, 0, 3)
    assert online.all_transitions().replaced_action.tolist() == [-1, -1, -1]
    for bad in (np.array([-2, 0, 0, 0]), np.array([0.5, 0, 0, 0]), np.array([0, 0])):
        with pytest.raises(ValueError, match="replaced_actions must"):
            ReplayBuffer.from_episodes([Episode(np.arange(5), coached.actions, coached.rewards, False, True,
                                                coached.behaviour_probs, replaced_actions=bad)], (), np.int64)


def test_sampling_is_seeded_and_uniform():
    buf = scalar_buffer(capacity=1000)
    for e in range(10):
        add_steps(buf, e, 10, terminated=True)
    a = buf.sample(64, np.random.default_rng(7))
    b = buf.sample(64, np.random.default_rng(7))
    assert torch.equal(a.obs, b.obs) and torch.equal(a.action, b.action)
    counts = np.bincount(buf.sample(20000, np.random.default_rng(0)).action.numpy(), minlength=10)
    assert counts.min() > 1700 and counts.max() < 2300  # 2000 expected per step index


def test_behaviour_prob_round_trip_and_default_nan():
    buf = scalar_buffer()
    buf.start_episode(0)
    buf.add(1, 0.0, 1, False, False, behaviour_prob=0.25)
    buf.add(2, 0.0, 2, True, False)
    mu = buf.all_transitions().behaviour_prob
    assert mu[0].item() == 0.25 and torch.isnan(mu[1])


def test_start_episode_on_open_episode_truncates_it():
    buf = scalar_buffer()
    add_steps(buf, 1, 2)  # left open
    add_steps(buf, 2, 1, terminated=True)
    b = buf.all_transitions(n_step=3, gamma=1.0)
    assert b.truncated.tolist() == [0.0, 1.0, 0.0]
    assert b.nstep_next_obs.tolist() == [102, 102, 201]


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize("kwargs, match", [
    (dict(capacity=1, obs_shape=(), obs_dtype=np.int64), "capacity"),
    (dict(capacity=10, obs_shape=(), obs_dtype=np.int64, frame_stack=0), "frame_stack"),
    (dict(capacity=10, obs_shape=(0, 3), obs_dtype=np.uint8), "obs_shape"),
    (dict(capacity=10, obs_shape=(3,), obs_dtype=object), "obs_dtype"),
])
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ReplayBuffer(**kwargs)


def test_bad_inputs_name_the_parameter():
    buf = ReplayBuffer(10, (84, 84), np.uint8, frame_stack=4)
    with pytest.raises(ValueError, match="start_episode"):
        buf.add(0, 0.0, np.zeros((84, 84), np.uint8), False, False)
    with pytest.raises(ValueError, match="obs must have shape"):
        buf.start_episode(np.zeros((84, 85), np.uint8))
    with pytest.raises(ValueError, match="obs has dtype float"):
        buf.start_episode(np.zeros((84, 84), np.float32))
    buf.start_episode(np.zeros((84, 84), np.uint8))
    frame = np.zeros((84, 84), np.uint8)
    with pytest.raises(ValueError, match="action"):
        buf.add(-1, 0.0, frame, False, False)
    with pytest.raises(ValueError, match="reward"):
        buf.add(0, float("nan"), frame, False, False)
    with pytest.raises(ValueError, match="behaviour_prob"):
        buf.add(0, 0.0, frame, False, False, behaviour_prob=1.5)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4, np.random.default_rng(0))
    with pytest.raises(ValueError, match="actions must be 1-D"):
        buf.add_episode(np.zeros((3, 84, 84), np.uint8), [0, 1, 2], [0.0] * 3, True, False)
    buf.add(0, 0.0, frame, False, False)
    with pytest.raises(ValueError, match="n_step"):
        buf.sample(4, np.random.default_rng(0), n_step=0)
    with pytest.raises(ValueError, match="batch_size"):
        buf.sample(0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        buf.sample(4, 0)


# ---------------------------------------------------------------- persistence


def test_save_load_round_trip(tmp_path):
    buf = ReplayBuffer(12, (2, 2), np.uint8, frame_stack=2, is_demo=True)
    for e in range(2):
        obs = np.arange(5 * 4, dtype=np.uint8).reshape(5, 2, 2) + 40 * e
        buf.add_episode(obs, [1, 2, 3, 4], [0.5, 1.0, 1.5, 2.0], terminated=e == 0, truncated=e == 1,
                        behaviour_probs=[0.5] * 4)
    path = tmp_path / "demo.npz"
    buf.save(path)
    loaded = ReplayBuffer.load(path)
    assert (loaded.capacity, loaded.obs_shape, loaded.obs_dtype, loaded.frame_stack, loaded.is_demo) == \
        (12, (2, 2), np.dtype(np.uint8), 2, True)
    assert len(loaded) == len(buf) == 8
    a, b = buf.all_transitions(n_step=3), loaded.all_transitions(n_step=3)
    for name in Batch.__dataclass_fields__:
        assert torch.equal(getattr(a, name), getattr(b, name)) or name == "behaviour_prob"
    assert torch.equal(a.behaviour_prob, b.behaviour_prob)
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    assert torch.equal(buf.sample(16, r1).obs, loaded.sample(16, r2).obs)


def test_a_takeovers_replaced_action_is_saved_and_old_files_read_without_it(tmp_path):
    """Coaching online (policy_node learn:=true under nac-loop coach) stores the replaced action with the
    step; the replay file keeps it, a file from before has none (-1), and a value below -1 is refused."""
    buf = scalar_buffer()
    buf.start_episode(0)
    buf.add(4, 1.0, 1, False, False, replaced_action=7)
    buf.add(4, 1.0, 2, False, False)
    buf.save(tmp_path / "r.npz")
    assert ReplayBuffer.load(tmp_path / "r.npz").all_transitions().replaced_action.tolist() == [7, -1]
    with np.load(tmp_path / "r.npz") as data:
        arrays = {k: data[k] for k in data.files}
    old = {k: v for k, v in arrays.items() if k != "replaced_action"}
    np.savez(tmp_path / "old.npz", **old)
    assert ReplayBuffer.load(tmp_path / "old.npz").all_transitions().replaced_action.tolist() == [-1, -1]
    np.savez(tmp_path / "bad.npz", **dict(arrays, replaced_action=np.full_like(arrays["replaced_action"], -5)))
    with pytest.raises(ValueError, match="bad.npz: array replaced_action holds values below -1"):
        ReplayBuffer.load(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="replaced_actions must"):
        buf.add(4, 1.0, 3, False, False, replaced_action=-3)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="missing.npz"):
        ReplayBuffer.load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        ReplayBuffer.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ValueError, match="lacks arrays"):
        ReplayBuffer.load(other)


# ---------------------------------------------------------------- cross-check against a loop reference


def reference_transitions(slots, capacity, k, n, gamma):
    """Per-transition Python loops over the slot history (independent of the vectorised code)."""
    oldest = max(0, len(slots) - capacity)
    out = []
    for p in range(oldest, len(slots) - 1):
        s = slots[p]
        if not s["has_step"]:
            continue
        frames = [max(p - k + 1 + j, s["start"]) for j in range(k)]
        if min(frames) < oldest:
            continue
        ret, m, terminal = 0.0, 0, False
        for j in range(n):
            q = p + j
            if q >= len(slots) - 1 or not slots[q]["has_step"]:
                break
            ret += gamma ** j * slots[q]["reward"]
            m += 1
            if slots[q]["term"]:
                terminal = True
                break
            if slots[q]["trunc"]:
                break
        stack = lambda at: [slots[max(at - k + 1 + j, s["start"])]["obs"] for j in range(k)]
        out.append((stack(p), s["action"], stack(p + 1), ret, 0.0 if terminal else gamma ** m, stack(p + m)))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_loop_reference_under_random_episodes_and_wraparound(seed):
    rng = np.random.default_rng(seed)
    capacity, k, n, gamma = 23, 3, 4, 0.9
    buf = scalar_buffer(capacity=capacity, frame_stack=k)
    slots = []  # the reference history: one dict per written slot
    obs_id = 0
    for episode in range(12):
        length = int(rng.integers(1, 9))
        end = rng.choice(["term", "trunc", "open"])
        obs_id += 1
        buf.start_episode(obs_id)
        if slots and slots[-1]["open"] and slots[-1]["start"] != len(slots) - 1:
            slots[-2]["trunc"] = True  # start_episode closes an open episode as truncated
        if slots and slots[-1]["open"] and slots[-1]["start"] == len(slots) - 1:
            slots.pop()  # an open episode without a step is replaced
        start = len(slots)
        slots.append(dict(obs=obs_id, start=start, has_step=False, term=False, trunc=False, open=True))
        for t in range(length):
            a, r = int(rng.integers(9)), float(rng.integers(-3, 4))
            term, trunc = t == length - 1 and end == "term", t == length - 1 and end == "trunc"
            obs_id += 1
            buf.add(a, r, obs_id, term, trunc)
            slots[-1].update(has_step=True, action=a, reward=r, term=term, trunc=trunc, open=False)
            slots.append(dict(obs=obs_id, start=start, has_step=False, term=False, trunc=False,
                              open=not (term or trunc)))
        expected = reference_transitions(slots, capacity, k, n, gamma)
        assert len(buf) == len(expected)
        if not expected:
            continue
        b = buf.all_transitions(n_step=n, gamma=gamma)
        assert b.obs.tolist() == [e[0] for e in expected]
        assert b.action.tolist() == [e[1] for e in expected]
        assert b.next_obs.tolist() == [e[2] for e in expected]
        assert b.nstep_return.tolist() == pytest.approx([e[3] for e in expected])
        assert b.nstep_discount.tolist() == pytest.approx([e[4] for e in expected])
        assert b.nstep_next_obs.tolist() == [e[5] for e in expected]


def test_loaded_buffer_keeps_recording_like_the_original(tmp_path):
    buf = scalar_buffer(capacity=9, frame_stack=2)
    add_steps(buf, 1, 4, terminated=True)
    add_steps(buf, 2, 2)  # left open: the loaded buffer continues it
    buf.save(tmp_path / "r.npz")
    loaded = ReplayBuffer.load(tmp_path / "r.npz")
    for b in (buf, loaded):
        b.add(7, 1.0, 203, terminated=True, truncated=False)
        add_steps(b, 3, 3, truncated=True)  # wraps the ring
    x, y = buf.all_transitions(n_step=2), loaded.all_transitions(n_step=2)
    # positions 0..12 written, oldest stored = 4 (obs 104): episode 2 keeps its start slot (200)
    assert len(buf) == len(loaded) == 6
    for name in ("obs", "action", "next_obs", "nstep_return", "nstep_discount", "terminated", "truncated"):
        assert torch.equal(getattr(x, name), getattr(y, name)), name
    assert y.obs.tolist() == [[200, 200], [200, 201], [201, 202], [300, 300], [300, 301], [301, 302]]
    assert y.action.tolist() == [0, 1, 7, 0, 1, 2]


def test_tiny_behaviour_prob_stays_positive_in_float32():
    buf = scalar_buffer()
    buf.start_episode(0)
    buf.add(0, 0.0, 1, False, False, behaviour_prob=1e-300)  # float32 would round this to 0
    buf.add_episode([5, 6], [1], [0.0], True, False, behaviour_probs=[1e-300])
    mu = buf.all_transitions().behaviour_prob
    assert mu.tolist() == [np.finfo(np.float32).tiny] * 2 and (mu > 0).all()


def test_stacks_match_gymnasium_frame_stack_observation():
    """The replay stacks exactly as Gymnasium's FrameStackObservation(padding_type="reset") acts."""
    import gymnasium as gym
    from gymnasium.wrappers import FrameStackObservation

    class Counter(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (2, 2), np.uint8)
        action_space = gym.spaces.Discrete(9)

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            self.t, self.length = 0, int(self.np_random.integers(1, 7))
            self.base = int(self.np_random.integers(0, 200))
            return np.full((2, 2), self.base, np.uint8), {}

        def step(self, action):
            self.t += 1
            obs = np.full((2, 2), self.base + self.t, np.uint8)
            return obs, 0.0, self.t == self.length, False, {}

    inner = Counter()
    env = FrameStackObservation(inner, 4, padding_type="reset")
    buf = ReplayBuffer(200, (2, 2), np.uint8, frame_stack=4)
    expected_obs, expected_next = [], []
    for episode in range(8):
        stacked, _ = env.reset(seed=episode)
        buf.start_episode(stacked[-1])
        done = False
        while not done:
            next_stacked, r, term, trunc, _ = env.step(0)
            buf.add(0, r, next_stacked[-1], term, trunc)
            expected_obs.append(stacked)
            expected_next.append(next_stacked)
            stacked, done = next_stacked, term or trunc
    b = buf.all_transitions()
    assert np.array_equal(b.obs.numpy(), np.stack(expected_obs))
    assert np.array_equal(b.next_obs.numpy(), np.stack(expected_next))


def test_save_writes_only_the_slots_in_use_and_reads_full_size_files_too(tmp_path):
    big = ReplayBuffer(100_000, (84, 84), np.uint8, frame_stack=4)
    obs = np.random.default_rng(0).integers(0, 255, (11, 84, 84), dtype=np.uint8)
    big.add_episode(obs, list(range(10)), [1.0] * 10, terminated=True, truncated=False)
    big.save(tmp_path / "partial.npz")
    assert (tmp_path / "partial.npz").stat().st_size < 200_000  # 11 frames, not 100k (706 MB)
    loaded = ReplayBuffer.load(tmp_path / "partial.npz")
    assert loaded.capacity == 100_000 and len(loaded) == len(big)
    r1, r2 = np.random.default_rng(1), np.random.default_rng(1)
    assert torch.equal(big.sample(8, r1).obs, loaded.sample(8, r2).obs)
    # a file written before this change holds every slot: it still loads
    small = scalar_buffer(capacity=9, frame_stack=2)
    add_steps(small, 1, 4, terminated=True)
    meta = np.array([1, small.capacity, small.frame_stack, 0, small._next_pos, 0, small._num_steps], np.int64)
    np.savez(tmp_path / "full.npz", meta=meta, obs_shape=np.array(small.obs_shape, np.int64),
             obs_dtype=np.array(small.obs_dtype.str), **small._arrays())
    again = ReplayBuffer.load(tmp_path / "full.npz")
    assert again.all_transitions().obs.tolist() == small.all_transitions().obs.tolist()
