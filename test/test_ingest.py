"""Bag → replay buffer streaming: frames decoded once into the array the buffer adopts, with the very
replay contents the copying path (episodes copied slot by slot with ``add_episode``) gives."""
import hashlib
from pathlib import Path

import numpy as np
import pytest

from nac_ros.bags.demos import DemoConfig, record_demonstrations
from nac_ros.bags.frames import gather_in_place
from nac_ros.bags.reader import read_bags
from nac_ros.learning.replay import ReplayBuffer
from test_bags import _copy_without, filtered_copy

BUNDLED = Path(__file__).resolve().parents[1] / "bags" / "demo_mixed"
# Digests of the replay buffers that the reader before streaming (commit 15b40a1: episodes stacked one by
# one, then copied by from_episodes) built from bags/demo_mixed, every array except the state vectors
# (their last float bits follow numpy's vectorised trigonometry, which differs between CPUs; the test
# below compares them exactly with the copying path on this machine instead).
OLD_DIGESTS = {"pixels": "272acea6be02a892", "state": "25800544b5556325"}


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "demo"
    record_demonstrations(path, DemoConfig(transitions=150, corrupt=(0.0, 0.3), seed=5, time_limit=40), progress=False)
    return path


def digest(buf: ReplayBuffer, skip: tuple[str, ...] = ()) -> str:
    h = hashlib.sha256()
    for name, a in sorted(buf._arrays().items()):
        if name not in skip:
            a = np.ascontiguousarray(a)
            h.update(f"{name}{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()[:16]


def streamed_and_copied(bags, obs: str, **kw) -> tuple[ReplayBuffer, ReplayBuffer]:
    """The buffer of ``read_bags`` + ``from_episodes(release=True)`` (adopting the read's array), and the
    one the copying path fills from private copies of the same episodes."""
    stack = 4 if obs == "pixels" else 1
    data = read_bags(bags, obs=obs, **kw)
    copies = [type(ep)(**{**ep.__dict__, "observations": np.array(ep.observations)}) for ep in data.episodes]
    read_rows = data.episodes[0].observations.base
    streamed = ReplayBuffer.from_episodes(data.episodes, data.obs_shape, data.obs_dtype, stack, release=True)
    assert np.shares_memory(streamed._obs, read_rows), "the buffer copied the frames instead of adopting them"
    copied = ReplayBuffer.from_episodes(copies, data.obs_shape, data.obs_dtype, stack)
    assert not np.shares_memory(copied._obs, copies[0].observations)  # release=False: never adopted
    return streamed, copied


def assert_same_replay(a: ReplayBuffer, b: ReplayBuffer) -> None:
    assert (a.capacity, a.obs_shape, a.obs_dtype, a.frame_stack, len(a)) == (b.capacity, b.obs_shape, b.obs_dtype,
                                                                           b.frame_stack, len(b))
    for name, arr in a._arrays().items():
        np.testing.assert_array_equal(arr, b._arrays()[name], err_msg=name)
    for n_step in (1, 3):  # frame stacks and n-step windows gathered the same way
        x, y = a.all_transitions(n_step=n_step), b.all_transitions(n_step=n_step)
        for field in ("obs", "next_obs", "action", "reward", "terminated", "truncated", "nstep_next_obs",
                      "nstep_discount"):
            assert bool((getattr(x, field) == getattr(y, field)).all()), field


@pytest.mark.parametrize("obs", ["pixels", "state"])
def test_streamed_replay_equals_the_copying_path_on_a_nac_demos_bag(demo_bag, obs):
    data = read_bags([demo_bag], obs=obs)
    assert {ep.terminated for ep in data.episodes} == {True, False}  # terminals and time limits both in it
    streamed, copied = streamed_and_copied([demo_bag], obs)
    assert_same_replay(streamed, copied)
    assert streamed._terminated.any() and streamed._truncated.any()


@pytest.mark.parametrize("obs", ["pixels", "state"])
def test_bundled_bag_gives_the_replay_of_the_reader_before_streaming(obs):
    streamed, copied = streamed_and_copied([BUNDLED], obs)
    assert_same_replay(streamed, copied)
    # the arrays as they were before streaming; replaced_action came later (coaching), none in this bag
    assert digest(streamed, skip=("replaced_action", "obs") if obs == "state" else ("replaced_action",)) == OLD_DIGESTS[obs]
    assert (streamed._replaced == -1).all()


@pytest.mark.parametrize("obs", ["pixels", "state"])
def test_lost_frames_by_arrival_and_several_bags_stream_alike(demo_bag, tmp_path, obs):
    """Frames left out of every slot (a lost observation), a bag without step records (by arrival,
    odometry read for the resets) and two bags in one read: still one adopted array, same contents."""
    cut, bare = tmp_path / "cut", tmp_path / "bare"
    _copy_without(demo_bag, cut, lambda topic, stamp: stamp % 1_400_000_000 == 0)
    filtered_copy(demo_bag, bare, {"/camera/image_raw", "/odom", "/cmd_vel", "/reward", "/track/description"})
    for bags, kw in (([cut], {}), ([bare], {}), ([bare], {"reward": "lane"}), ([demo_bag, cut], {})):
        assert_same_replay(*streamed_and_copied(bags, obs, **kw))


def test_gather_in_place_moves_rows_without_a_second_array():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(5000, 3, 3), dtype=np.uint8)
    keep = np.sort(rng.choice(5000, size=4000, replace=False))  # gaps: frames in no slot
    for order in (np.arange(5000), keep, np.repeat(np.arange(2500, 5000), 2)):  # in place, gaps, repeats
        want = frames[order].copy()
        work = frames.copy()
        got = gather_in_place(work, order)
        np.testing.assert_array_equal(got, want)
        assert np.shares_memory(got, work)
    backwards = np.arange(5000)[::-1]  # a slot before its frame: gathered into a new array, still right
    got = gather_in_place(frames.copy(), backwards)
    np.testing.assert_array_equal(got, frames[backwards])


def test_from_episodes_adopts_only_consecutive_rows_it_was_given(demo_bag):
    data = read_bags([demo_bag], obs="pixels")
    eps = data.episodes
    swapped = [eps[1], eps[0], *eps[2:]]  # rows of one array, not in slot order: copied
    buf = ReplayBuffer.from_episodes(list(swapped), data.obs_shape, data.obs_dtype, 4, release=True)
    assert not np.shares_memory(buf._obs, eps[0].observations)
    np.testing.assert_array_equal(buf._obs[: len(eps[1].observations)], eps[1].observations)
