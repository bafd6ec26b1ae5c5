"""nac-export: ONNX and TorchScript files that run without nac_ros and answer as the torch network
does (to 1e-5 on recorded frames and states), their spec JSON, and policy_node driving with the
ONNX file through onnxruntime across processes."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

# one xdist worker runs the module (make test-fast --dist loadgroup): its costly fixtures are made once
pytestmark = pytest.mark.xdist_group("export")

ROOT = Path(__file__).resolve().parents[1]
BAG = ROOT / "bags" / "demo_mixed"
TOL = 1e-5


def nac_export(*args):
    return subprocess.run([sys.executable, "-m", "nac_ros.cli.export", *map(str, args)], capture_output=True,
                          text=True, timeout=300, cwd=ROOT)


def trained_policy(out: Path, obs: str) -> tuple[Path, np.ndarray, np.ndarray]:
    """A policy pretrained briefly on the bundled bag's demonstrations (so its Q values are not the
    tiny ones of fresh weights), the bag's recorded observations of one episode, and the network's
    inputs made of them (stacked as policy_node stacks them)."""
    from nac_ros.bags.reader import read_bags
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.policy import Policy
    from nac_ros.learning.replay import ReplayBuffer
    from sim.env import TrackEnv

    data = read_bags(BAG, obs=obs)
    episodes = data.episodes[:2]
    stack = 4 if obs == "pixels" else 1
    demos = ReplayBuffer.from_episodes(list(episodes), data.obs_shape, data.obs_dtype, frame_stack=stack)
    env = TrackEnv(obs_mode=obs)
    cfg = LearnerConfig(method="nac", network="cnn" if obs == "pixels" else "mlp", pretrain_updates=30,
                        online_steps=0, batch_size=16, target_update_interval=10, eval_interval=0,
                        checkpoint_interval=0, progress=False, tensorboard=False, frame_stack=stack)
    learner = Learner(cfg, env.observation_space, 9, out_dir=out)
    learner.fit(demos)
    learner.close()
    env.close()
    policy = Policy.from_checkpoint(out / "policy.pt")
    inputs = []
    for ep in episodes:
        policy.start_episode()
        inputs += [policy.observe(o)[0] for o in ep.observations[:150]]
    return out / "policy.pt", episodes[0].observations[:60], np.stack(inputs)


@pytest.fixture(scope="module", params=["pixels", "state"])
def policy_and_inputs(request, tmp_path_factory):
    """(mode, policy.pt, recorded observations, network inputs), exported by nac-export as a user
    runs it to policy.onnx and policy.torchscript.pt beside the checkpoint."""
    out = tmp_path_factory.mktemp(f"export-{request.param}")
    checkpoint, observations, inputs = trained_policy(out, request.param)
    for fmt in ("onnx", "torchscript"):
        done = nac_export("--checkpoint", checkpoint, "--format", fmt)
        assert done.returncode == 0, done.stderr
        model = checkpoint.with_name("policy.onnx" if fmt == "onnx" else "policy.torchscript.pt")
        assert f"model: {model}" in done.stdout and f"spec:  {model}.json" in done.stdout
    return request.param, checkpoint, observations, inputs


def torch_q(checkpoint: Path, inputs: np.ndarray) -> np.ndarray:
    from nac_ros.learning.policy import load_policy

    net, _ = load_policy(checkpoint)
    with torch.no_grad():
        return net(torch.from_numpy(inputs)).numpy()


# What a program without nac_ros does with the files: it blocks every nac_ros / sim import first.
STANDALONE = r"""
import json, sys
sys.modules["nac_ros"] = None; sys.modules["sim"] = None  # any import of them now fails
import numpy as np
model, fmt, inputs, out = sys.argv[1:5]
spec = json.load(open(model + ".json"))
x = np.load(inputs)["x"]
assert x.dtype == np.dtype(spec["input"]["dtype"]), (x.dtype, spec["input"]["dtype"])
if fmt == "onnx":
    import onnxruntime as ort
    sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    one = np.concatenate([sess.run([spec["output"]["name"]], {spec["input"]["name"]: x[i:i + 1]})[0]
                          for i in range(len(x))])
    batch = sess.run(None, {spec["input"]["name"]: x})[0]
else:
    import torch
    net = torch.jit.load(model)
    with torch.no_grad():
        one = np.concatenate([net(torch.from_numpy(x[i:i + 1])).numpy() for i in range(len(x))])
        batch = net(torch.from_numpy(x)).numpy()
np.savez(out, one=one, batch=batch)
print(json.dumps({"actions": [a["name"] for a in spec["actions"]]}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_exported_network_runs_without_nac_ros_and_equals_torch(policy_and_inputs, fmt, tmp_path):
    mode, checkpoint, _, inputs = policy_and_inputs
    model = checkpoint.with_name("policy.onnx" if fmt == "onnx" else "policy.torchscript.pt")
    assert not list(checkpoint.parent.glob("*.data")), "the ONNX file must be self-contained"
    np.savez(tmp_path / "x.npz", x=inputs)
    run = subprocess.run([sys.executable, "-c", STANDALONE, str(model), fmt, str(tmp_path / "x.npz"),
                          str(tmp_path / "q.npz")], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    got = np.load(tmp_path / "q.npz")
    expected = torch_q(checkpoint, inputs)
    assert np.abs(expected).max() > 0.1, "a trained network's Q values, not near-zero fresh ones"
    for key in ("one", "batch"):
        assert np.abs(got[key] - expected).max() <= TOL, (key, np.abs(got[key] - expected).max())
    assert json.loads(run.stdout)["actions"][0] == "left+accelerate"


@pytest.mark.slow  # trains two policies and exports them: the full suite
def test_spec_declares_what_goes_in_and_comes_out(policy_and_inputs):
    mode, checkpoint, _, inputs = policy_and_inputs
    spec = json.loads(checkpoint.with_name("policy.onnx.json").read_text())
    assert spec["format"] == "nac_ros.policy-spec/1" and spec["model"] == "policy.onnx"
    assert spec["input"]["shape"] == ["batch", *inputs.shape[1:]]
    assert spec["input"]["dtype"] == ("uint8" if mode == "pixels" else "float32")
    assert spec["output"]["shape"] == ["batch", 9] and len(spec["actions"]) == 9
    assert spec["actions"][5] == {"index": 5, "name": "straight+brake", "steer": "straight", "throttle": "brake"}
    assert spec["twist"]["speed_step"] == 0.5 and spec["policy"]["alpha"] == pytest.approx(0.1)
    obs = spec["observation"]
    if mode == "pixels":
        assert (obs["frame_stack"], obs["image_size"], obs["image_fit"]) == (4, 84, "center_crop")
        assert "divides by 255" in obs["normalisation"]
        padded = checkpoint.with_name("padded.torchscript.pt")
        done = nac_export("--checkpoint", checkpoint, "--format", "torchscript", "--out", padded, "--image-fit", "pad")
        assert done.returncode == 0, done.stderr
        assert json.loads(Path(f"{padded}.json").read_text())["observation"]["image_fit"] == "pad"
    else:
        assert obs["state_dim"] == inputs.shape[1] == len(obs["fields"])


@pytest.mark.slow  # trains two policies and exports them: the full suite
def test_onnx_policy_acts_as_the_torch_policy(policy_and_inputs):
    """load_onnx_policy (what policy_node uses): greedy and sampled actions equal the torch Policy's."""
    from nac_ros.learning.export import load_onnx_policy
    from nac_ros.learning.policy import Policy

    mode, checkpoint, observations, _ = policy_and_inputs
    model = checkpoint.with_name("policy.onnx")
    for sample in (False, True):
        a, b = Policy.from_checkpoint(checkpoint, seed=3), load_onnx_policy(model, seed=3)[0]
        assert [a.act(o, sample) for o in observations] == [b.act(o, sample) for o in observations]


@pytest.mark.slow
def test_policy_node_drives_with_the_onnx_file(policy_and_inputs, tmp_path):
    """policy_node, a real process, given policy.onnx: its commands for the bag's recorded frames are
    the torch policy's greedy actions."""
    mode, checkpoint, observations, _ = policy_and_inputs
    if mode != "pixels":
        pytest.skip("the camera client drives pixel policies; state policies share the same loading path")
    from test_camera_images import drive_with_client, replay_actions

    model = checkpoint.with_name("policy.onnx")
    frames = observations[:30]
    np.savez(tmp_path / "frames.npz", frames=frames)
    got = drive_with_client([f"checkpoint:={model}"], tmp_path / "frames.npz", "mono8", tmp_path)
    assert "onnxruntime" in got["log"]
    assert np.array_equal(got["inputs"], frames)
    assert got["actions"].tolist() == replay_actions(checkpoint, frames)


@pytest.mark.slow  # trains two policies and exports them: the full suite
def test_bad_inputs_are_one_clear_line(policy_and_inputs, tmp_path):
    from rosgraph import ros_env, start_node

    mode, checkpoint, _, _ = policy_and_inputs
    if mode != "pixels":
        pytest.skip("checked once: bad files are refused the same way for either mode")
    missing = nac_export("--checkpoint", tmp_path / "nope.pt")
    assert missing.returncode == 2 and "nac-export: error: --checkpoint" in missing.stderr
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    bad = nac_export("--checkpoint", junk)
    assert bad.returncode == 2 and str(junk) in bad.stderr and "Traceback" not in bad.stderr
    # an ONNX file without its spec, and a corrupt one: policy_node exits 2 with one line naming it
    lonely = tmp_path / "lonely.onnx"
    lonely.write_bytes(b"\0" * 10)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\0" * 10)
    corrupt.with_name("corrupt.onnx.json").write_text(checkpoint.with_name("policy.onnx.json").read_text())
    for path, text in ((lonely, "cannot read the observation spec"), (corrupt, "corrupt.onnx")):
        log = tmp_path / f"{path.stem}.log"
        proc = start_node("policy_node", f"checkpoint:={path}", env=ros_env(), log=log)
        assert proc.wait(60) == 2
        out = log.read_text()
        assert text in out and "Traceback" not in out, out


def test_policy_node_imports_onnxruntime_only_for_an_onnx_checkpoint():
    code = "import sys, nac_ros.nodes.policy_node; print('\\n'.join(sorted(sys.modules)))"
    loaded = set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                                timeout=120, check=True).stdout.split())
    assert "onnxruntime" not in loaded and "nac_ros.learning.export" not in loaded and "onnx" not in loaded


def test_the_spec_knows_every_crop_rule_the_camera_pipeline_has():
    """learning/ may not import bags/: the spec's rule texts are kept beside images.IMAGE_FITS, checked here."""
    import inspect

    from nac_ros.bags.images import DEFAULT_IMAGE_FIT, IMAGE_FITS
    from nac_ros.learning.export import FIT_RULES, export_policy

    assert set(FIT_RULES) == set(IMAGE_FITS)
    from nac_ros.learning.config import LearnerConfig

    assert LearnerConfig().image_fit == DEFAULT_IMAGE_FIT  # a run records its rule; export declares it by default
    assert inspect.signature(export_policy).parameters["image_fit"].default is None
