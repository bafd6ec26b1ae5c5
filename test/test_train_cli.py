"""nac-train end to end, and one clear line for every kind of bad input."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from rosgraph import ROOT, ros_env, start_node, stop

# one xdist worker runs the module (make test-fast --dist loadgroup): its costly fixtures are made once
pytestmark = pytest.mark.xdist_group("trained_runs")

TS = get_typestore(Stores.ROS2_JAZZY)
REAL_BAG = ROOT.parent / "shared" / "data" / "real-bags" / "nav2_turtlebot.mcap"


def nac_train(*args, cwd=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "nac_ros.cli.train", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd or ROOT)


def image_msg(width, height, stamp_s):
    T = TS.types
    header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=stamp_s, nanosec=0), frame_id="camera")
    return T["sensor_msgs/msg/Image"](header=header, height=height, width=width, encoding="mono8", is_bigendian=0,
                                      step=width, data=np.zeros(width * height, np.uint8))


def write_bag(path, messages):
    """messages: (topic, msgtype, msg) in order; one connection per topic."""
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for i, (topic, msgtype, msg) in enumerate(messages):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=TS)
            if msg is not None:
                writer.write(conns[topic], i * 1000, TS.serialize_cdr(msg, msgtype))
    return path


def corrupt_copy(src, dst, how):
    shutil.copytree(src, dst)
    storage = next(dst.glob("*.mcap"))
    data = bytearray(storage.read_bytes())
    if how == "truncate":
        data = data[: len(data) // 2]
    else:
        data[len(data) // 3 : len(data) // 3 + 4000] = b"\0" * 4000
    storage.write_bytes(bytes(data))
    return dst


def bad_inputs(tmp, small_bag):
    String = TS.types["std_msgs/msg/String"]
    (tmp / "notabag").mkdir()
    (tmp / "notabag" / "readme.txt").write_text("hello")
    return {
        "missing path": (tmp / "nowhere", "no such file"),
        "folder that is not a bag": (tmp / "notabag", "not a rosbag2 folder"),
        "truncated storage file": (corrupt_copy(small_bag, tmp / "trunc", "truncate"), "cannot open bag"),
        "corrupt storage file": (corrupt_copy(small_bag, tmp / "corrupt", "zero"), "cannot read messages"),
        "required topics missing": (REAL_BAG, "required topic(s) missing"),
        "wrong message types": (write_bag(tmp / "types", [("/camera/image_raw", "std_msgs/msg/String", String(data="x"))]),
                                "has type std_msgs/msg/String, expected sensor_msgs/msg/Image"),
        "inconsistent image sizes": (write_bag(tmp / "sizes", [
            ("/camera/image_raw", "sensor_msgs/msg/Image", image_msg(84, 84, 1)),
            ("/camera/image_raw", "sensor_msgs/msg/Image", image_msg(64, 64, 2)),
            ("/cmd_vel", "geometry_msgs/msg/Twist", None), ("/reward", "std_msgs/msg/Float32", None)]),
            "images of inconsistent size"),
        "empty bag": (write_bag(tmp / "empty", [("/camera/image_raw", "sensor_msgs/msg/Image", None),
                                                 ("/cmd_vel", "geometry_msgs/msg/Twist", None),
                                                 ("/reward", "std_msgs/msg/Float32", None)]), "has no messages"),
    }


CASES = ["missing path", "folder that is not a bag", "truncated storage file", "corrupt storage file",
         "required topics missing", "wrong message types", "inconsistent image sizes", "empty bag"]


@pytest.mark.parametrize("case", CASES)
def test_bad_bag_is_one_clear_line(case, tmp_path, small_bag):
    path, expected = bad_inputs(tmp_path, small_bag)[case]
    if case == "required topics missing" and not path.exists():
        pytest.skip("../shared/data/real-bags not present")
    out = nac_train("--bag", path, "--obs", "pixels", "--out", tmp_path / "run", "--no-progress")
    assert out.returncode == 2, out.stdout + out.stderr
    lines = [line for line in out.stderr.splitlines() if line.strip() and not line.startswith("pybullet build")]
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith(f"nac-train: error: {path}") and expected in lines[0], lines[0]
    assert "Traceback" not in out.stderr
    if case == "required topics missing":
        assert "/odom [nav_msgs/msg/Odometry]" in lines[0]  # lists what the bag does contain
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_train_then_policy_node_drives_the_sim(tmp_path, small_bag):
    run = tmp_path / "run"
    out = nac_train("--bag", small_bag, "--obs", "state", "--algo", "nac", "--pretrain-steps", "200",
                    "--online-steps", "100", "--eval-episodes", "1", "--out", run, "--no-progress")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "transitions" in out.stdout and "final greedy evaluation" in out.stdout
    for name in ("policy.pt", "checkpoint.pt", "config.json", "metrics.csv", "learning_curve.png", "results.json",
                 "command.json"):
        assert (run / name).exists(), name
    results = json.loads((run / "results.json").read_text())
    assert results["demonstrations"]["transitions"] >= 150 and results["online_steps"] == 100
    config = json.loads((run / "config.json").read_text())
    assert config["method"] == "nac" and config["network"] == "mlp" and config["pretrain_updates"] == 200
    # the same --out again is refused (no silent overwrite); --resume of a finished run does no more work
    again = nac_train("--bag", small_bag, "--obs", "state", "--out", run, "--no-progress")
    assert again.returncode == 2 and "--resume" in again.stderr
    def work_done():  # metrics.csv is cut back to the checkpoint and results.json rewritten by the final
        # (deterministic) evaluation on resume: the same bytes when no training ran
        return {name: ((run / name).stat().st_mtime_ns if name.endswith(".pt") else None, (run / name).read_bytes())
                for name in ("checkpoint.pt", "metrics.csv", "policy.pt", "results.json")}

    work = work_done()
    updates = torch_load(run / "checkpoint.pt")["updates"]
    resumed = nac_train("--bag", small_bag, "--obs", "state", "--out", run, "--resume", "--no-progress")
    assert resumed.returncode == 0 and "resuming" in resumed.stdout, resumed.stderr[-2000:]
    # no update, no environment step, no evaluation row, no checkpoint or policy written again
    assert work_done() == work
    assert torch_load(run / "checkpoint.pt")["updates"] == updates >= 200

    # policy_node on that checkpoint drives the lock-step sim (state policy: odometry + track description)
    env = ros_env()
    logs = {n: tmp_path / f"{n}.log" for n in ("sim", "policy")}
    sim = start_node("sim_node", "mode:=lockstep", "seed:=0", env=env, log=logs["sim"])
    policy = start_node("policy_node", f"checkpoint:={run / 'policy.pt'}", env=env, log=logs["policy"])
    try:
        client = subprocess.Popen([sys.executable, "-c", WATCH_STEPS], env=env, stdout=subprocess.PIPE, text=True)
        watched, _ = client.communicate(timeout=120)
    finally:
        stop(policy)
        stop(sim)
    steps = json.loads(watched)
    assert len(steps) >= 30, (logs["policy"].read_text(), logs["sim"].read_text())
    # it drove: metres covered along its heading over the 30 steps (0.2 s each), not one forward tick
    distance = sum(max(s["reward_terms"]["speed"], 0.0) * 0.2 for s in steps)
    moving = sum(s["reward_terms"]["speed"] > 0.25 for s in steps)
    assert distance > 1.0 and moving >= 5, (distance, moving)


@pytest.mark.parametrize("online", [20, 0])
def test_the_end_policy_is_evaluated_once(tmp_path, small_bag, online):
    """A run that ends on an evaluation point (fine-tuning's last, or with --online-steps 0 the end of the
    demonstrations): the final evaluation (its own seeds) is that point of the curve, not a second
    evaluation of the same policy beside it."""
    run = tmp_path / "run"
    out = nac_train("--bag", small_bag, "--obs", "state", "--pretrain-steps", "300", "--online-steps", online,
                    "--eval-interval", "10", "--eval-episodes", "3", "--out", run, "--no-progress")
    assert out.returncode == 0, out.stderr[-3000:]
    from nac_ros.learning.runlog import read_csv

    evals = [(r["phase"], int(r["update"]), int(r["env_step"]), float(r["value"]))
             for r in read_csv(run / "metrics.csv") if r["name"] == "charts/eval_return"]
    end = [("pretrain", 300, 0), ("online", 300, 10), ("online", 300, 20)] if online else [("pretrain", 290, 0),
                                                                                          ("pretrain", 300, 0)]
    assert [e[:3] for e in evals][-len(end):] == end
    assert len({e[:3] for e in evals}) == len(evals)  # no point twice
    final = json.loads((run / "results.json").read_text())["final_eval"]
    assert evals[-1][3] == pytest.approx(final["mean_return"])


def torch_load(path):
    import torch

    return torch.load(path, weights_only=True)


WATCH_STEPS = """
import json, time, rclpy
from std_msgs.msg import String
from nac_ros.bags import topics
from nac_ros.nodes.qos import profile
rclpy.init(); node = rclpy.create_node("watch"); got = []
node.create_subscription(String, topics.EPISODE_STEP.name, lambda m: got.append(json.loads(m.data)), profile(topics.EPISODE_STEP))
end = time.monotonic() + 60
while len(got) < 30 and time.monotonic() < end:
    rclpy.spin_once(node, timeout_sec=0.05)
print(json.dumps(got))
"""


@pytest.mark.slow
def test_train_on_pixels_writes_a_cnn_policy(tmp_path, small_bag):
    from nac_ros.learning.policy import Policy

    run = tmp_path / "px"
    out = nac_train("--bag", small_bag, "--obs", "pixels", "--algo", "dqfd", "--pretrain-steps", "20",
                    "--online-steps", "30", "--eval-episodes", "1", "--out", run, "--no-progress")
    assert out.returncode == 0, out.stderr[-3000:]
    policy = Policy.from_checkpoint(run / "policy.pt")
    assert policy.spec.mode == "pixels" and policy.spec.frame_stack == 4 and policy.spec.image_size == 84
    config = json.loads((run / "config.json").read_text())
    assert config["method"] == "dqfd" and config["network"] == "cnn"


@pytest.mark.parametrize("args, expected", [
    (["--device", "gpu"], "--device 'gpu' is not a torch device"),
    (["--from-scratch", "--pretrain-steps", "10"], "--from-scratch has no demonstrations"),
])
def test_bad_option_is_one_clear_line(args, expected, tmp_path, small_bag):
    out = nac_train("--bag", small_bag, "--obs", "state", "--out", tmp_path / "run", "--no-progress", *args)
    assert out.returncode == 2 and expected in out.stderr and "Traceback" not in out.stderr, out.stderr
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def _break(run, how):
    """A copy of ``run`` broken one way; returns what the error must say."""
    import torch

    replay = next(run.glob("replay-*.npz"))
    if how == "truncated checkpoint":
        data = (run / "checkpoint.pt").read_bytes()
        (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
        return "truncated or corrupt"
    if how == "pickle in the checkpoint":
        import pickle

        (run / "checkpoint.pt").write_bytes(pickle.dumps(__import__("collections").OrderedDict(a=1)))
        return "truncated or corrupt"
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    if how == "missing keys":
        del state["optimizer"]
    elif how == "weights of another network":
        state["q_net"] = {k: torch.zeros(3) for k in state["q_net"]}
    elif how == "bad replay file":
        replay.write_bytes(b"not an npz")
    elif how == "replay of another checkpoint":
        state["replay_next_pos"] += 7
    elif how == "replay file missing":
        replay.unlink()
    torch.save(state, run / "checkpoint.pt")
    return {"missing keys": "lacks 'optimizer'", "weights of another network": "cannot be resumed",
            "bad replay file": "not a readable replay buffer", "replay of another checkpoint": "does not belong",
            "replay file missing": "does not exist"}[how]


@pytest.mark.parametrize("how", ["truncated checkpoint", "pickle in the checkpoint", "missing keys",
                                 "weights of another network", "bad replay file", "replay of another checkpoint",
                                 "replay file missing"])
@pytest.mark.slow
def test_every_resume_failure_is_one_clear_line(tmp_path, small_bag, finetuned_run, how):
    run = tmp_path / "run"
    shutil.copytree(finetuned_run, run)
    expected = _break(run, how)
    out = nac_train("--bag", small_bag, "--obs", "state", "--out", run, "--resume", "--no-progress")
    assert out.returncode == 2, out.stdout[-2000:] + out.stderr[-2000:]
    lines = [line for line in out.stderr.splitlines() if line.strip() and not line.startswith("pybullet build")]
    assert len(lines) == 1 and lines[0].startswith("nac-train: error: --resume:") and expected in lines[0], lines
    assert "Traceback" not in out.stderr


def test_a_resumed_run_keeps_its_crop_rule(tmp_path, small_bag, finetuned_run):
    """--resume reads the bags with the --image-fit the run was trained with (config.json): another one
    is refused in one line before any bag is read, and leaving it out takes the run's."""
    from nac_ros.cli.train import build_parser, check_args

    run = tmp_path / "run"
    shutil.copytree(finetuned_run, run)
    before = (run / "checkpoint.pt").read_bytes()
    out = nac_train("--bag", small_bag, "--obs", "state", "--out", run, "--resume", "--image-fit", "pad", "--no-progress")
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    assert "--image-fit pad: the run in" in out.stderr and "made square by center_crop" in out.stderr, out.stderr
    assert (run / "checkpoint.pt").read_bytes() == before
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(dict(config, image_fit="pad")))
    args = build_parser().parse_args(["--bag", str(small_bag), "--out", str(run), "--resume"])
    assert check_args(args, "nac") is None and args.image_fit == "pad"
    args = build_parser().parse_args(["--bag", str(small_bag), "--out", str(tmp_path / "new")])
    assert check_args(args, "nac") is None and args.image_fit is None  # a new run: main() takes the default


def test_a_crash_between_the_replay_and_its_checkpoint_resumes_the_old_pair(tmp_path, small_bag, finetuned_run):
    """The replay of the next checkpoint is written under its own name before the checkpoint: a kill
    in between leaves the last checkpoint with the replay it was written with."""
    import torch

    from nac_ros.learning.replay import ReplayBuffer

    run = tmp_path / "run"
    shutil.copytree(finetuned_run, run)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    paired = ReplayBuffer.load(run / state["replay_file"])
    newer = ReplayBuffer.load(run / state["replay_file"])
    newer.start_episode(np.zeros(newer.obs_shape, np.float32))  # one step more, as the next checkpoint's would be
    newer.add(0, 0.0, np.zeros(newer.obs_shape, np.float32), False, False)
    newer.save(run / "replay-9999999999.npz")  # ... killed here, before checkpoint.pt was replaced
    from nac_ros.learning.learner import Learner
    from sim.env import TrackEnv

    env = TrackEnv(obs_mode="state")
    learner = Learner.resume(run, env.observation_space, 9)
    env.close()
    assert learner.replay.next_position == paired.next_position != newer.next_position
    learner.close()
