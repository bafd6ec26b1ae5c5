"""Real-camera frames end to end: 640x480 frames rendered by the sim, recorded as rgb8 Images and as
JPEG CompressedImages in one bag written with rosbags; nac-train trains on the compressed topic;
policy_node (a real process) drives from a client that publishes the same scene as bgr8, JPEG or
PNG. The 84x84 frames the node gives its network (``publish_input``) equal the bag reader's frames
of the same scene exactly (raw, PNG) or within JPEG error, and its actions are the policy's on them.

Run as ``python test/test_camera_images.py client ...`` this file is the client process.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
N_FRAMES = 24
WIDTH, HEIGHT = 640, 480
COMPRESSED_TOPIC = "/camera/image_raw/compressed"
JPEG_QUALITY = 90
# JPEG error at quality 90 on these frames after area-averaging to 84x84 (measured: mean abs 0.023
# grey levels, max 3); a swapped channel order or another crop rule is off by far more
JPEG_MEAN_ERR, JPEG_MAX_ERR = 0.25, 8


def record_camera_bag(path: Path) -> np.ndarray:
    """An expert's drive with a 640x480 rgb8 camera: /camera/image_raw (rgb8) and, for the same frames,
    /camera/image_raw/compressed (JPEG, as image_transport's compressed transport sends it). Returns
    the (N, 480, 640, 3) RGB frames in order."""
    from nac_ros.bags import schema, topics
    from nac_ros.bags.images import encode_compressed
    from nac_ros.bags.writer import DemoBagWriter, spec_qos
    from sim import actions
    from sim.camera import Camera, CameraConfig
    from sim.demonstrator import ScriptedExpert
    from sim.env import TrackEnv

    env = TrackEnv(obs_mode="pixels", time_limit=N_FRAMES - 1)
    camera = Camera(CameraConfig(width=WIDTH, height=HEIGHT, encoding="rgb8"), env.world.client)
    expert = ScriptedExpert(p=0.0, seed=0)
    frames = []
    with DemoBagWriter(path) as bag:
        T = bag.types
        compressed = bag.writer.add_connection(COMPRESSED_TOPIC, "sensor_msgs/msg/CompressedImage",
                                               typestore=bag.typestore, offered_qos_profiles=[spec_qos(topics.IMAGE)])

        def observe(t_ns: int) -> None:
            frame = camera.render(*env.car_pose())
            frames.append(frame)
            bag.write_observation(env, t_ns, frame)
            sec, nanosec = schema.split_ns(t_ns)
            header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                              frame_id=schema.CAMERA_FRAME)
            msg = T["sensor_msgs/msg/CompressedImage"](
                header=header, format="rgb8; jpeg compressed bgr8",
                data=np.frombuffer(encode_compressed(frame, "jpeg", JPEG_QUALITY), np.uint8))
            bag.writer.write(compressed, t_ns, bag.typestore.serialize_cdr(msg, "sensor_msgs/msg/CompressedImage"))

        bag.write_track(env.description(), 0)
        env.reset(seed=0)
        expert.reset(env, seed=0)
        t, setpoint, step, done = 0, 0.0, 0, False
        observe(t)
        while not done:
            a = expert.act(env)
            twist = actions.action_to_twist(a, setpoint)
            bag.write_command(a, twist.linear_x, twist.angular_z, t)
            _, reward, terminated, truncated, info = env.step(a)
            setpoint = info["speed_setpoint"]
            nxt = int(round(env.sim_time * 1e9))
            bag.write_step(schema.step_record(episode=0, step=step, obs_stamp_ns=t, next_obs_stamp_ns=nxt, action=a,
                                              linear_x=twist.linear_x, angular_z=twist.angular_z, reward=reward,
                                              reward_kind="lane", info=info, terminated=terminated,
                                              truncated=truncated), nxt)
            observe(nxt)
            t, step, done = nxt, step + 1, terminated or truncated
    env.close()
    return np.stack(frames)


@pytest.fixture(scope="module")
def camera_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("camera") / "bag"
    frames = record_camera_bag(path)
    np.savez(path.parent / "frames.npz", frames=frames)
    return path, frames


def read_frames(bag: Path, topic: str | None = None, fit: str = "center_crop") -> np.ndarray:
    from nac_ros.bags.reader import BagTopics, read_bags

    names = BagTopics(image=topic) if topic else BagTopics()
    data = read_bags(bag, obs="pixels", topics=names, image_fit=fit)
    assert len(data.episodes) == 1
    return data.episodes[0].observations


def test_the_bag_reader_gives_the_same_pixels_from_raw_and_jpeg_topics(camera_bag):
    bag, frames = camera_bag
    raw = read_frames(bag)
    jpeg = read_frames(bag, COMPRESSED_TOPIC)
    assert raw.shape == jpeg.shape == (len(frames), 84, 84) and raw.dtype == np.uint8
    err = np.abs(raw.astype(int) - jpeg)
    assert err.mean() < JPEG_MEAN_ERR and err.max() <= JPEG_MAX_ERR, (err.mean(), err.max())
    assert raw.std() > 10  # a real scene, not a blank frame
    # the crop rule is the one declared: other rules give other pixels, each consistent across topics
    stretched = read_frames(bag, fit="stretch")
    assert not np.array_equal(stretched, raw)
    assert np.abs(stretched.astype(int) - read_frames(bag, COMPRESSED_TOPIC, fit="stretch")).mean() < JPEG_MEAN_ERR


def test_a_bag_with_a_wrongly_typed_image_topic_is_one_clear_error(camera_bag):
    from nac_ros.bags.reader import BagError

    bag, _ = camera_bag
    with pytest.raises(BagError, match="topic /odom has type nav_msgs/msg/Odometry, expected sensor_msgs/msg/Image "
                                       "or sensor_msgs/msg/CompressedImage"):
        read_frames(bag, "/odom")


@pytest.fixture(scope="module")
def jpeg_policy(camera_bag, tmp_path_factory):
    """nac-train, as a user runs it, on the bag's compressed camera topic."""
    bag, _ = camera_bag
    run = tmp_path_factory.mktemp("run") / "jpeg"
    out = subprocess.run([sys.executable, "-m", "nac_ros.cli.train", "--bag", str(bag), "--obs", "pixels",
                          "--topic-image", COMPRESSED_TOPIC, "--pretrain-steps", "20", "--online-steps", "0",
                          "--eval-episodes", "1", "--out", str(run), "--no-progress"],
                         capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    assert f"{len(camera_bag[1]) - 1} transitions, obs=pixels (84, 84)" in out.stdout, out.stdout
    return run / "policy.pt"


def drive_with_client(policy_args: list[str], frames_npz: Path, as_: str, tmp_path: Path) -> dict:
    """policy_node (real process, started as the README says plus ``policy_args``) and this file's
    client publishing the frames ``as_`` one encoding; returns the client's results."""
    from rosgraph import log_has, ros_env, start_node, stop, wait_for

    env = ros_env()
    log = tmp_path / "policy.log"
    policy = start_node("policy_node", *policy_args, "publish_input:=true", env=env, log=log)
    result = tmp_path / "client.npz"
    try:
        wait_for(lambda: log_has(log, "policy_node ready") or policy.poll() is not None, 90, "policy_node start")
        assert policy.poll() is None, log.read_text()
        out = subprocess.run([sys.executable, __file__, "client", "--frames", str(frames_npz), "--as", as_,
                              "--out", str(result)], env=env, capture_output=True, text=True, timeout=900, cwd=ROOT)
        assert out.returncode == 0, out.stdout + out.stderr + log.read_text()
        assert policy.poll() is None, "policy_node died:\n" + log.read_text()
    finally:
        assert stop(policy) == 0, log.read_text()
    text = log.read_text()
    assert "Traceback" not in text and "dropping camera image" not in text, text
    got = dict(np.load(result))
    got["log"] = text
    return got


def replay_actions(checkpoint: Path, frames84: np.ndarray) -> list[int]:
    from nac_ros.learning.policy import Policy

    policy = Policy.from_checkpoint(checkpoint)
    return [policy.act(f) for f in frames84]


def test_trained_on_jpeg_acts_on_a_bgr8_camera_with_the_same_pixels(camera_bag, jpeg_policy, tmp_path):
    """Train on the compressed recording, act on a live 640x480 bgr8 camera showing the same scene."""
    bag, _ = camera_bag
    got = drive_with_client([f"checkpoint:={jpeg_policy}"], bag.parent / "frames.npz", "bgr8", tmp_path)
    trained_on = read_frames(bag, COMPRESSED_TOPIC)
    raw = read_frames(bag)
    assert (got["actions"] >= 0).all(), got["actions"]  # one command per new image, none lost
    assert np.array_equal(got["inputs"], raw)  # bgr8 live = rgb8 recorded, exactly
    err = np.abs(got["inputs"].astype(int) - trained_on)
    assert err.mean() < JPEG_MEAN_ERR and err.max() <= JPEG_MAX_ERR
    assert got["actions"].tolist() == replay_actions(jpeg_policy, raw)
    assert "camera raw 84x84 mono8 by center_crop" in got["log"]


@pytest.mark.parametrize("as_", ["jpeg", "png"])
def test_policy_node_decodes_compressed_images_as_the_bag_reader_does(camera_bag, jpeg_policy, tmp_path, as_):
    bag, _ = camera_bag
    got = drive_with_client([f"checkpoint:={jpeg_policy}", "image_transport:=compressed"], bag.parent / "frames.npz",
                            as_, tmp_path)
    assert (got["actions"] >= 0).all(), got["actions"]
    if as_ == "jpeg":  # the client encodes as the recording did: the same bytes, the same pixels
        assert np.array_equal(got["inputs"], read_frames(bag, COMPRESSED_TOPIC))
    else:  # lossless
        assert np.array_equal(got["inputs"], read_frames(bag))
    assert got["actions"].tolist() == replay_actions(jpeg_policy, got["inputs"])


def test_bad_image_parameters_are_one_clear_line(jpeg_policy, tmp_path):
    from rosgraph import ros_env, start_node

    for param, text in (("image_fit:=zoom", "image_fit must be one of center_crop, stretch, pad"),
                        ("image_transport:=theora", "'image_transport' must be raw or compressed")):
        log = tmp_path / f"{param.split(':')[0]}.log"
        proc = start_node("policy_node", f"checkpoint:={jpeg_policy}", param, env=ros_env(), log=log)
        assert proc.wait(60) == 2
        out = log.read_text()
        assert text in out and "Traceback" not in out, out


def test_the_crop_rule_training_used_travels_with_the_policy(jpeg_policy, tmp_path):
    """nac-train --image-fit is recorded in the run's config (policy.pt): policy_node applies it by
    default and warns when told another, and nac-export's spec declares it."""
    import shutil

    from nac_ros.cli.train import build_parser, new_config
    from nac_ros.learning.checkpoint import load_checkpoint, save_checkpoint
    from nac_ros.learning.export import load_spec
    from nac_ros.learning.policy import Policy
    from rosgraph import log_has, ros_env, start_node, stop, wait_for

    assert load_checkpoint(jpeg_policy)["config"]["image_fit"] == "center_crop"  # nac-train's default, written
    args = build_parser().parse_args(["--bag", "b", "--obs", "pixels", "--image-fit", "pad", "--out", "o"])
    assert new_config(args, "nac").image_fit == "pad"
    padded = tmp_path / "run" / "policy.pt"  # what nac-train --image-fit pad writes: the same, with its rule
    padded.parent.mkdir()
    state = load_checkpoint(jpeg_policy)
    save_checkpoint(padded, dict(state, config=dict(state["config"], image_fit="pad")))
    assert Policy.from_checkpoint(padded).spec.image_fit == "pad"
    done = subprocess.run([sys.executable, "-m", "nac_ros.cli.export", "--checkpoint", str(padded), "--format",
                           "torchscript"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    assert load_spec(padded.with_name("policy.torchscript.pt"))["_spec"].image_fit == "pad"

    for params, fit, warned in (([], "pad", False), (["image_fit:=center_crop"], "center_crop", True)):
        log = tmp_path / f"policy-{fit}.log"
        proc = start_node("policy_node", f"checkpoint:={padded}", *params, env=ros_env(), log=log)
        try:
            wait_for(lambda: log_has(log, "policy_node ready") or proc.poll() is not None, 90, "policy_node start")
        finally:
            assert stop(proc) == 0, log.read_text()
        text = log.read_text()
        assert f"84x84 mono8 by {fit})" in text, text
        assert ("trained on frames made square by pad" in text) == warned, text
    shutil.rmtree(padded.parent)


# --- the client process ---------------------------------------------------------------------------
def client(args) -> int:
    import rclpy
    from geometry_msgs.msg import Twist
    from sensor_msgs.msg import CompressedImage, Image
    from std_msgs.msg import UInt8

    from nac_ros.bags import topics
    from nac_ros.bags.images import encode_compressed
    from nac_ros.nodes.qos import profile

    frames = np.load(args.frames)["frames"]
    rclpy.init()
    node = rclpy.create_node("camera_client")
    compressed = args.as_ in ("jpeg", "png")
    spec = topics.IMAGE_COMPRESSED if compressed else topics.IMAGE
    pub = node.create_publisher(CompressedImage if compressed else Image, spec.name, profile(spec))
    actions_got, inputs_got = [], {}
    node.create_subscription(UInt8, topics.CMD_ACTION.name, lambda m: actions_got.append(int(m.data)),
                             profile(topics.CMD_ACTION))
    node.create_subscription(Twist, topics.CMD_VEL.name, lambda m: None, profile(topics.CMD_VEL))  # as a robot base

    def on_input(m):
        inputs_got[m.header.stamp.sec] = np.frombuffer(bytes(m.data), np.uint8).reshape(m.height, m.width)

    node.create_subscription(Image, "policy/input_image", on_input, 10)

    def spin_until(cond, seconds):
        end = time.monotonic() + seconds
        while not cond() and time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.01)
        return cond()

    if not spin_until(lambda: pub.get_subscription_count() >= 1 and node.count_publishers(topics.CMD_VEL.name) >= 1
                      and node.count_publishers("policy/input_image") >= 1, 60):
        print("policy_node not discovered", file=sys.stderr)
        return 1
    spin_until(lambda: False, 1.0)  # let the node discover our subscriptions too
    actions_out = []
    for i, frame in enumerate(frames):
        if compressed:
            msg = CompressedImage(format=f"rgb8; {args.as_} compressed bgr8",
                                  data=encode_compressed(frame, args.as_, JPEG_QUALITY))
        elif frame.ndim == 2:  # grey frames (test_export's recorded 84x84 frames)
            msg = Image(height=frame.shape[0], width=frame.shape[1], encoding="mono8", step=frame.shape[1],
                        data=frame.tobytes())
        else:
            pixels = np.ascontiguousarray(frame[..., ::-1]) if args.as_ == "bgr8" else frame
            msg = Image(height=frame.shape[0], width=frame.shape[1], encoding=args.as_, step=frame.shape[1] * 3,
                        data=pixels.tobytes())
        msg.header.stamp.sec, msg.header.frame_id = i + 1, "camera"
        before = len(actions_got)
        # Best-effort images: send again if one was lost (a repeat is never acted on twice). Raw 640x480
        # frames (0.9 MB) are lost often on a busy machine: bench_policy_latency.py measured 36-45 %, and
        # a starved one lost 10 tries in a row (20 s). A deadline, not a count.
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline:
            pub.publish(msg)
            if spin_until(lambda: len(actions_got) > before and (i + 1) in inputs_got, 2.0):
                break
        actions_out.append(actions_got[before] if len(actions_got) > before else -1)
    empty = np.zeros((84, 84), np.uint8)
    np.savez(args.out, actions=np.array(actions_out), inputs=np.stack([inputs_got.get(i + 1, empty)
                                                                       for i in range(len(frames))]))
    print(json.dumps({"frames": len(frames), "answered": sum(a >= 0 for a in actions_out)}))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("client", help="publish frames to policy_node; save its actions and input frames")
    c.add_argument("--frames", type=Path, required=True)
    c.add_argument("--as", dest="as_", choices=("mono8", "rgb8", "bgr8", "jpeg", "png"), required=True)
    c.add_argument("--out", type=Path, required=True)
    sys.path.insert(0, str(ROOT))
    raise SystemExit(client(parser.parse_args()))
