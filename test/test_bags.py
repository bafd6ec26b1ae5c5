"""Demonstration bags: nac-demos writes them in-process; the reader turns them back into transitions."""
import numpy as np
import pytest

from nac_ros.bags.demos import DemoConfig, record_demonstrations
from nac_ros.bags.reader import BagError, read_bags
from nac_ros.bags.summary import summarize_bag
from nac_ros.learning.replay import ReplayBuffer


@pytest.fixture(scope="module")
def demo_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "demo"
    cfg = DemoConfig(transitions=120, corrupt=(0.0, 0.3), seed=5, time_limit=50)
    rollout = record_demonstrations(path, cfg, progress=False)
    return path, rollout


def assert_same_episodes(read, expected, exact=True):
    assert len(read) == len(expected)
    for got, want in zip(read, expected):
        assert got.actions.tolist() == want.actions.tolist()
        assert (got.terminated, got.truncated) == (want.terminated, want.truncated)
        np.testing.assert_array_equal(got.rewards, want.rewards)
        np.testing.assert_array_equal(got.behaviour_probs, want.behaviour_probs)
        assert got.observations.shape == want.observations.shape
        if exact:
            np.testing.assert_array_equal(got.observations, want.observations)
        else:
            np.testing.assert_allclose(got.observations, want.observations, atol=1e-6)


def test_pixel_roundtrip_is_exact(demo_bag):
    path, rollout = demo_bag
    data = read_bags([path], obs="pixels")
    assert data.transitions == sum(len(e) for e in rollout.pixel_episodes) >= 120
    assert len(data.episodes) >= 3  # time_limit 50 with p = 0.3 ends several episodes
    assert_same_episodes(data.episodes, rollout.pixel_episodes)
    assert data.obs_shape == (84, 84) and data.obs_dtype == np.uint8


def test_state_rebuilt_from_odometry_and_track(demo_bag):
    path, rollout = demo_bag
    data = read_bags([path], obs="state")
    assert_same_episodes(data.episodes, rollout.state_episodes, exact=False)


def test_recomputed_reward_equals_recorded(demo_bag):
    path, rollout = demo_bag
    data = read_bags([path], obs="state", reward="lane")
    for got, want in zip(data.episodes, rollout.state_episodes):
        np.testing.assert_allclose(got.rewards, want.rewards, rtol=1e-5, atol=1e-5)
    speed2 = read_bags([path], obs="state", reward="speed2")
    assert not np.allclose(speed2.episodes[0].rewards, data.episodes[0].rewards)


def test_summary_and_replay(demo_bag):
    path, _ = demo_bag
    data = read_bags(path, obs="pixels")
    text = data.summary()
    assert f"{data.transitions} transitions" in text and "straight+accelerate" in text
    buf = ReplayBuffer.from_episodes(data.episodes, data.obs_shape, data.obs_dtype, frame_stack=4)
    assert len(buf) == data.transitions


def test_real_foreign_bag_is_refused_with_its_topics():
    real = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared/data/real-bags/nav2_turtlebot.mcap"
    if not real.exists():
        pytest.skip("../shared/data/real-bags not present")
    with pytest.raises(BagError) as err:
        read_bags([real], obs="pixels")
    msg = str(err.value)
    assert str(real) in msg and "/camera/image_raw" in msg and "/odom [nav_msgs/msg/Odometry]" in msg


def filtered_copy(src, dst, keep):
    """A bag of only the ``keep`` topics, raw messages and QoS copied as they are (what
    `ros2 bag record` of those topics would hold)."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([src], default_typestore=ts) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for c in reader.connections:
            if c.topic in keep:
                conns[c.id] = writer.add_connection(c.topic, c.msgtype, typestore=ts,
                                                    offered_qos_profiles=c.ext.offered_qos_profiles)
        for c, t, raw in reader.messages(connections=[c for c in reader.connections if c.id in conns]):
            writer.write(conns[c.id], t, raw)


def test_bag_without_step_records_aligns_by_arrival(demo_bag, tmp_path):
    from sim import actions

    path, rollout = demo_bag
    bare = tmp_path / "bare"
    filtered_copy(path, bare, {"/camera/image_raw", "/odom", "/cmd_vel", "/reward", "/track/description"})
    data = read_bags([bare], obs="pixels")
    want = rollout.pixel_episodes
    assert len(data.episodes) == len(want)  # resets found from the odometry jump
    for got, ep in zip(data.episodes, want):
        np.testing.assert_array_equal(got.observations, ep.observations)
        np.testing.assert_array_equal(got.rewards, ep.rewards)
        assert got.truncated and not got.terminated  # no episode/step: the end is unknown
        # decoded from the Twist: equal except where a set-point clamp hides accelerate/brake as hold
        for a_got, a_want in zip(got.actions, ep.actions):
            if a_got != a_want:
                assert actions.decompose(a_got)[0] == actions.decompose(a_want)[0]
                assert actions.decompose(a_got)[1] == 1
        assert np.isnan(got.behaviour_probs).all()
    recomputed = read_bags([bare], obs="state", reward="lane")
    for got, ep in zip(recomputed.episodes, rollout.state_episodes):
        # damage is unknown without episode/step: equal on every step without contact
        np.testing.assert_allclose(got.rewards[ep.rewards > -5], ep.rewards[ep.rewards > -5], rtol=1e-5, atol=1e-5)


def test_sqlite3_bags_and_several_bags_at_once(tmp_path, demo_bag):
    path, rollout = demo_bag
    sq = tmp_path / "sq"
    small = record_demonstrations(sq, DemoConfig(transitions=20, seed=9, time_limit=20, storage="sqlite3"),
                                  progress=False)
    assert next(sq.glob("*.db3"))
    both = read_bags([path, sq], obs="pixels")
    assert len(both.episodes) == len(rollout.pixel_episodes) + len(small.pixel_episodes)
    assert_same_episodes(both.episodes, rollout.pixel_episodes + small.pixel_episodes)
    assert both.sources == [str(path), str(sq)]


def test_topic_names_can_be_overridden(demo_bag, tmp_path):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from nac_ros.bags.reader import BagTopics

    path, rollout = demo_bag
    renamed = tmp_path / "renamed"
    ts = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([path], default_typestore=ts) as reader, Writer(renamed, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection("/car1" + c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        for c, t, raw in reader.messages():
            w.write(conns[c.id], t, raw)
    with pytest.raises(BagError, match="/camera/image_raw"):
        read_bags([renamed])
    names = BagTopics(**{k: "/car1" + v for k, v in BagTopics().__dict__.items()})
    assert_same_episodes(read_bags([renamed], topics=names).episodes, rollout.pixel_episodes)


def test_release_moves_episodes_into_replay_keeping_statistics(demo_bag):
    path, _ = demo_bag
    data = read_bags([path], obs="pixels")
    n, mean_return, hist = data.transitions, data.returns.mean(), data.action_histogram().copy()
    ref_data = read_bags([path], obs="pixels")
    reference = ReplayBuffer.from_episodes(ref_data.episodes, ref_data.obs_shape, ref_data.obs_dtype, frame_stack=4)
    buf = ReplayBuffer.from_episodes(data.episodes, data.obs_shape, data.obs_dtype, frame_stack=4, release=True)
    assert data.episodes == [] and len(buf) == len(reference) == n
    assert data.returns.mean() == mean_return and (data.action_histogram() == hist).all()
    batch, ref = buf.all_transitions(), reference.all_transitions()
    assert (batch.obs == ref.obs).all() and (batch.action == ref.action).all()


def test_missing_record_splits_the_episode_and_a_late_start_keeps_the_set_point(demo_bag, tmp_path):
    """A recording that lost one episode/step message, and one that starts mid-episode."""
    import json as _json

    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path, rollout = demo_bag
    ts = get_typestore(Stores.ROS2_JAZZY)
    long_ep = max(range(len(rollout.state_episodes)), key=lambda i: len(rollout.state_episodes[i]))
    cut = 5  # drop step 5 of the longest episode
    gappy = tmp_path / "gappy"
    with AnyReader([path], default_typestore=ts) as reader, Writer(gappy, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        for c, t, raw in reader.messages():
            if c.topic == "/episode/step":
                r = _json.loads(reader.deserialize(raw, c.msgtype).data)
                if (r["episode"], r["step"]) == (long_ep, cut):
                    continue
            w.write(conns[c.id], t, raw)
    data = read_bags([gappy], obs="state")
    assert len(data.episodes) == len(rollout.state_episodes) + 1
    before, after = data.episodes[long_ep], data.episodes[long_ep + 1]
    want = rollout.state_episodes[long_ep]
    assert len(before) == cut and before.truncated and not before.terminated
    np.testing.assert_allclose(before.observations, want.observations[: cut + 1], atol=1e-6)
    # the segment after the gap starts at step 6; its first state's set-point comes from its own command
    np.testing.assert_allclose(after.observations, want.observations[cut + 1 :], atol=1e-6)
    assert after.actions.tolist() == want.actions[cut + 1 :].tolist()
    assert after.terminated == want.terminated


def _copy_without(src, dst, drop):
    """``src`` rewritten to ``dst`` without the messages for which ``drop(topic, header_stamp_ns)``."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from nac_ros.bags.schema import stamp_ns

    ts = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([src], default_typestore=ts) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=ts) for c in reader.connections}
        for c, t, raw in reader.messages():
            if c.topic in ("/camera/image_raw", "/odom"):
                if drop(c.topic, stamp_ns(reader.deserialize(raw, c.msgtype).header)):
                    continue
            w.write(conns[c.id], t, raw)


@pytest.mark.parametrize("obs, topic", [("pixels", "/camera/image_raw"), ("state", "/odom")])
def test_steps_without_their_observation_are_dropped_and_counted(demo_bag, tmp_path, obs, topic):
    """A recording that starts after the first step's observation, loses one mid-episode and ends
    before the last step's next observation still trains: those steps are dropped, the episode is
    split or truncated there, and the summary says how many and why."""
    import json as _json

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from nac_ros.bags import reader as R

    path, rollout = demo_bag
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as rd:
        records = [_json.loads(rd.deserialize(raw, c.msgtype).data)
                   for c, _, raw in rd.messages() if c.topic == "/episode/step"]
    eps = rollout.state_episodes
    long_ep = max(range(1, len(eps) - 1), key=lambda i: len(eps[i]))  # neither the first nor the last
    assert len(eps[long_ep]) > 8
    middle = next(r for r in records if r["episode"] == long_ep and r["step"] == 4)
    missing = {records[0]["obs_stamp_ns"], middle["next_obs_stamp_ns"], records[-1]["next_obs_stamp_ns"]}
    cut = tmp_path / "cut"
    _copy_without(path, cut, lambda t, stamp: t == topic and stamp in missing)
    data = read_bags([cut], obs=obs)
    assert data.dropped == {R.DROP_START: 1, R.DROP_LOST: 2, R.DROP_END: 1}
    assert data.transitions == sum(len(e) for e in rollout.state_episodes) - 4
    assert "dropped 4 step records without their observations" in data.summary()
    assert summarize_bag(cut).steps == data.transitions + 4  # the cockpit's count, and the summary says so:
    assert "the cockpit's bag list counts every step record, so it shows 4 more" in data.summary()
    assert len(data.episodes) == len(rollout.state_episodes) + 1  # the long episode split in two
    first, last = data.episodes[0], data.episodes[-1]
    assert len(first) == len(eps[0]) - 1 and first.actions.tolist() == eps[0].actions[1:].tolist()  # from step 1
    assert last.truncated and not last.terminated  # ends before its last step
    before = data.episodes[long_ep]
    assert len(before) == 4 and before.truncated  # steps 0-3; steps 4 and 5 lack the frame between them
    assert data.episodes[long_ep + 1].actions.tolist() == eps[long_ep].actions[6:].tolist()


def test_a_bag_whose_every_step_lacks_its_observation_says_why(demo_bag, tmp_path):
    path, _ = demo_bag
    cut = tmp_path / "noimages"
    _copy_without(path, cut, lambda t, stamp: t == "/camera/image_raw" and stamp % 400_000_000 == 0)
    with pytest.raises(BagError, match=r"no complete transition in the bag \(dropped \d+ step records without"):
        read_bags([cut], obs="pixels")


@pytest.mark.parametrize("field, value, why", [("action", 3.7, "'action' must be an integer"),
                                               ("reward", 1e30, "'reward' must be a number within")])
def test_a_bag_with_an_out_of_range_record_is_refused_naming_it(demo_bag, tmp_path, field, value, why):
    from bag_edit import rewrite_json

    path, _ = demo_bag
    bad = tmp_path / "bad"
    rewrite_json(path, bad, "/episode/step",
                 lambda r: r | {field: value} if (r["episode"], r["step"]) == (0, 3) else r)
    with pytest.raises(BagError, match=rf"/episode/step message at \d+ ns: .*{why}"):
        read_bags([bad], obs="state")
