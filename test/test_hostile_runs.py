"""Hostile run folders (issue 24, items 11-15): an exported model's spec with fields missing or out of
range, a replay file declaring 10^12 slots, a replay of another run, a checkpoint naming a file
outside its run folder, and the wrong file (or a folder) passed as a checkpoint. Each is one line
naming the file and what is wrong (what to pass instead, where there is something to pass), through
the entry points a user runs: nac-train --resume, nac-loop, nac-export, policy_node."""
import io
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from nac_ros.learning.checkpoint import CheckpointError, load_checkpoint
from nac_ros.learning.export import ExportError, build_spec, load_spec, spec_path
from nac_ros.learning.online import start_run
from nac_ros.learning.policy import ObservationSpec
from nac_ros.learning.replay import ReplayBuffer
from rosgraph import ROOT, ros_env, start_node

# one xdist worker runs the module (make test-fast --dist loadgroup): its costly fixtures are made once
pytestmark = pytest.mark.xdist_group("trained_runs")


def cli(module: str, *args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", f"nac_ros.cli.{module}", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def error_lines(out: str) -> list[str]:
    return [line for line in out.splitlines() if line.strip() and not line.startswith("pybullet build")]


@pytest.fixture
def run(tmp_path, finetuned_run):
    """A copy of the finished run, under tmp_path/runs/run, to break."""
    copy = tmp_path / "runs" / "run"
    shutil.copytree(finetuned_run, copy)
    return copy


def edit_checkpoint(run: Path, **changes) -> None:
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state.update(changes)
    torch.save(state, run / "checkpoint.pt")


def edit_replay(path: Path, change) -> None:
    """The replay .npz rewritten as np.savez writes it, after ``change(arrays)``."""
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    change(arrays)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def resume_refusal(small_bag, run: Path) -> str:
    """nac-train --resume of ``run``: it must fail in one line (returned)."""
    out = cli("train", "--bag", small_bag, "--obs", "state", "--out", run, "--resume", "--no-progress")
    lines = error_lines(out.stderr)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("nac-train: error: --resume:"), lines
    return lines[0]


# ------------------------------------------------------------------ item 15: the wrong file as a checkpoint


def test_load_checkpoint_says_what_the_wrong_file_is_and_what_to_pass(run):
    """Item 15: results.json gave PyTorch's weights_only page (advising weights_only=False), a folder
    "no such file"; now one line each, naming the file's kind and the run's policy.pt."""
    policy = run / "policy.pt"
    cases = {run / "results.json": "is JSON, not a checkpoint", run / "metrics.csv": "is a text file (CSV)",
             next(run.glob("replay-*.npz")): "is a numpy archive (.npz: a replay file?)",
             run: "is a folder, not a checkpoint"}
    for path, kind in cases.items():
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(path)
        message = str(err.value)
        assert message.startswith(str(path)) and kind in message and f"pass {policy}" in message, message
        assert "\n" not in message and "weights_only" not in message
    empty = run / "empty"
    empty.mkdir()
    with pytest.raises(CheckpointError, match=r"is a folder, not a checkpoint, and holds no policy.pt or checkpoint.pt"):
        load_checkpoint(empty)


class Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_a_pickled_object_is_refused_without_torchs_unsafe_advice(tmp_path):
    """A .pt holding a pickled callable: refused unrun, and the line never suggests weights_only=False."""
    path = tmp_path / "evil.pt"
    torch.save({"x": Evil()}, path)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    message = str(err.value)
    assert message.startswith(f"checkpoint file {path} holds pickled objects") and "nothing in it was run" in message
    assert "weights_only" not in message and "\n" not in message


@pytest.mark.parametrize("which", ["results.json", "folder"])
def test_nac_loop_and_nac_export_refuse_the_wrong_file_in_one_line(run, which):
    """Item 15 through the entry points: nac-loop drive and nac-export say what to pass instead."""
    path = run / "results.json" if which == "results.json" else run
    kind = "is JSON, not a checkpoint" if which == "results.json" else "is a folder, not a checkpoint"
    for module, args in (("loop", ("drive", "--checkpoint", path)), ("export", ("--checkpoint", path))):
        out = cli(module, *args, timeout=120)
        lines = error_lines(out.stderr + out.stdout)
        assert out.returncode == 2 and len(lines) == 1, (module, out.stdout, out.stderr)
        assert kind in lines[0] and f"pass {run / 'policy.pt'}" in lines[0] and "weights_only" not in lines[0], lines


def test_policy_node_refuses_results_json_in_one_line(run, tmp_path):
    log = tmp_path / "policy.log"
    proc = start_node("policy_node", f"checkpoint:={run / 'results.json'}", env=ros_env(), log=log)
    assert proc.wait(90) == 2
    text = log.read_text()
    assert "is JSON, not a checkpoint" in text and f"pass {run / 'policy.pt'}" in text, text
    assert "weights_only" not in text and "Traceback" not in text, text


# ------------------------------------------------------------------ item 11: the exported model's spec


def write_spec(tmp_path: Path, change) -> Path:
    """A model path whose spec beside it is nac-export's, changed by ``change(doc)`` (or raw text)."""
    model = tmp_path / "policy.onnx"
    doc = build_spec(ObservationSpec("pixels", 4, 84, None, "center_crop"), 0.1, "nac", model.name, "onnx",
                     "runs/x/policy.pt", "center_crop")
    result = change(doc)
    spec_path(model).write_text(result if isinstance(result, str) else json.dumps(doc))
    return model


def _without(*keys):
    def change(doc):
        for key in keys:
            del doc[key]
    return change


def _set(field, value):
    def change(doc):
        *parents, last = field.split(".")
        d = doc
        for p in parents:
            d = d[p]
        d[last] = value
    return change


@pytest.mark.parametrize("change, field", [
    (_without("input"), "field 'input.name' is missing"),
    (_without("output"), "field 'output.name' is missing"),
    (_set("input", "obs"), "field 'input.name' must sit in an object"),
    (_set("input.shape", ["batch", 4, 84]), "field 'input.shape' must be ['batch', 4, 84, 84]"),
    (_set("input.dtype", "float32"), "field 'input.dtype' must be one of 'uint8'"),
    (_set("output.shape", ["batch", 3]), "field 'output.shape' must be ['batch', 9]"),
    (_set("observation.frame_stack", 1e308), "field 'observation.frame_stack' must be an integer in 1..64"),
    (_set("observation.image_size", "84"), "field 'observation.image_size' must be an integer in 8..1024"),
    (_set("observation", []), "field 'observation.mode' must sit in an object"),
    (_set("policy.alpha", True), "field 'policy.alpha' must be a number in (0, 1000]"),
    (lambda doc: json.dumps(doc).replace('"alpha": 0.1', '"alpha": NaN'), "not a JSON policy spec"),
    (lambda doc: json.dumps(doc).replace('"frame_stack": 4', '"frame_stack": Infinity'), "not a JSON policy spec"),
    (lambda doc: "[1, 2]", "field '(top level)' must be a JSON object"),
])
def test_a_spec_with_a_field_missing_or_out_of_range_is_one_line(tmp_path, change, field):
    """Item 11: a spec without input/output or with input a string gave KeyError / TypeError
    tracebacks; every field a runner reads is checked, the line naming the file and the field."""
    model = write_spec(tmp_path, change)
    with pytest.raises(ExportError) as err:
        load_spec(model)
    assert str(err.value).startswith(f"{spec_path(model)}: ") and field in str(err.value), str(err.value)
    assert "\n" not in str(err.value)


def test_nac_exports_own_spec_loads(tmp_path):
    doc = load_spec(write_spec(tmp_path, lambda doc: None))
    assert doc["_spec"] == ObservationSpec("pixels", 4, 84, None, "center_crop")


# ------------------------------------------------------------------ item 12: sizes a replay file declares


def test_a_replay_declaring_10_to_the_12_slots_is_refused_before_allocating(run, small_bag):
    """Item 12: meta capacity 10^12 gave numpy._ArrayMemoryError (47.3 TiB); now one line, from the
    library (ReplayBuffer.load) and from nac-train --resume."""
    replay = next(run.glob("replay-*.npz"))

    def claim(arrays):
        arrays["meta"][1] = 10**12

    edit_replay(replay, claim)
    with pytest.raises(ValueError, match=rf"replay file {replay} declares 1000000000000 slots of \d+ bytes, more than"):
        ReplayBuffer.load(replay)
    assert "has a capacity of 1000000000000 slots, its run's config says" in resume_refusal(small_bag, run)


def small_replay_members(tmp_path: Path) -> dict[str, bytes]:
    """The members (name -> .npy bytes) of a small replay file ReplayBuffer.save wrote."""
    buf = ReplayBuffer(10, (3,), np.float32)
    buf.start_episode(np.zeros(3, np.float32))
    buf.add(0, 1.0, np.ones(3, np.float32), False, False)
    buf.save(tmp_path / "small.npz")
    with zipfile.ZipFile(tmp_path / "small.npz") as z:
        return {name: z.read(name) for name in z.namelist()}


def write_members(path: Path, members: dict[str, bytes], deflated: dict[str, tuple[bytes, int]] = {}) -> None:
    """A zip of ``members`` (stored, as np.savez writes them) and of ``deflated`` ones: name -> (an .npy
    header, that many zero bytes of data after it), deflate-compressed as they are streamed in."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        for name, data in members.items():
            z.writestr(name, data)
        for name, (header, zeros) in deflated.items():
            info = zipfile.ZipInfo(name)
            info.compress_type = zipfile.ZIP_DEFLATED
            with z.open(info, "w", force_zip64=True) as f:
                f.write(header)
                block = bytes(1 << 20)
                for _ in range(zeros >> 20):
                    f.write(block)


def npy_header(shape: tuple, dtype) -> bytes:
    out = io.BytesIO()
    np.lib.format.write_array_header_1_0(out, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape})
    return out.getvalue()  # magic, version and header


def test_a_replay_array_declaring_more_than_it_holds_is_refused(tmp_path):
    """An .npy header inside the replay declaring 10^12 rows (its CRC intact): refused from the header,
    before numpy allocates what it declares."""
    members = small_replay_members(tmp_path)
    members["reward.npy"] = npy_header((10**12,), np.float32) + bytes(8)
    write_members(tmp_path / "claims.npz", members)
    with pytest.raises(ValueError, match=r"member reward.npy declares 4000000000000 bytes of data, its member holds \d+"):
        ReplayBuffer.load(tmp_path / "claims.npz")


def test_a_replay_with_a_compressed_member_is_refused_before_inflating_it(tmp_path):
    """A replay whose frames are a deflated member of 256 MiB of zeros (a file of 250 kB) is refused
    from the zip directory; numpy would have inflated all of it (np.savez never compresses)."""
    members = small_replay_members(tmp_path)
    del members["obs.npy"]
    rows = (256 << 20) // 12
    write_members(tmp_path / "bomb.npz", members, {"obs.npy": (npy_header((rows, 3), np.float32), rows * 12)})
    assert (tmp_path / "bomb.npz").stat().st_size < 1 << 20
    with pytest.raises(ValueError, match=r"member obs.npy is compressed or larger than the file"):
        ReplayBuffer.load(tmp_path / "bomb.npz")


# ------------------------------------------------------------------ item 13: a replay tied to its checkpoint


def test_a_replay_of_another_run_with_the_same_slot_count_is_refused(run, small_bag):
    """Item 13: another run's replay with the same slot count under the checkpoint's file name resumed
    silently (rc 0); the checkpoint and its replay now share a token written in both."""
    replay = next(run.glob("replay-*.npz"))

    def other_run(arrays):  # same slots, other content, written without this checkpoint's token
        arrays["reward"] = arrays["reward"] + 1.0
        arrays.pop("pair_token", None)

    edit_replay(replay, other_run)
    line = resume_refusal(small_bag, run)
    assert f"replay file {replay} does not belong to {run / 'checkpoint.pt'}: it was written with another checkpoint" \
        in line, line


@pytest.mark.slow
def test_a_run_from_before_the_tokens_still_resumes(run, small_bag):
    """The documented fallback: a checkpoint without replay_token (written before the change) is
    matched with its replay by name and slot count, as then."""
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    del state["replay_token"]
    torch.save(state, run / "checkpoint.pt")
    replay = next(run.glob("replay-*.npz"))
    edit_replay(replay, lambda arrays: arrays.pop("pair_token"))
    out = cli("train", "--bag", small_bag, "--obs", "state", "--out", run, "--resume", "--no-progress")
    assert out.returncode == 0, out.stderr[-3000:]


# ------------------------------------------------------------------ item 14: files a checkpoint names


def test_a_checkpoint_naming_a_file_outside_its_run_is_refused(run, tmp_path, small_bag):
    """Item 14: replay_file "../secret.txt" made policy_node's learner copy that file beside
    learn_dir; a checkpoint may only name replay-<step>.npz in its own folder."""
    secret = run.parent / "secret.txt"
    secret.write_text("not the learner's")
    edit_checkpoint(run, replay_file="../secret.txt")
    learn = tmp_path / "learn" / "run"
    with pytest.raises(CheckpointError, match=r"its replay file '../secret.txt' is not a file name of the form"):
        start_run(run / "policy.pt", learn)
    assert not (learn.parent / "secret.txt").exists() and not (learn / "secret.txt").exists()
    assert "its replay file '../secret.txt' is not a file name" in resume_refusal(small_bag, run)


def test_a_replay_file_that_is_a_link_out_of_the_run_is_refused(run, tmp_path):
    replay = next(run.glob("replay-*.npz"))
    outside = run.parent / "elsewhere.npz"
    replay.rename(outside)
    replay.symlink_to(outside)
    with pytest.raises(CheckpointError, match=rf"its replay file {replay} is a link out of the run folder"):
        start_run(run / "policy.pt", tmp_path / "learn")


def test_policy_node_learning_refuses_the_escape_in_one_line(run, tmp_path):
    """Item 14 through policy_node learn:=true: the node exits with the line, nothing copied."""
    (run.parent / "secret.txt").write_text("not the learner's")
    edit_checkpoint(run, replay_file="../secret.txt")
    learn, log = tmp_path / "learn" / "run", tmp_path / "policy.log"
    proc = start_node("policy_node", f"checkpoint:={run / 'policy.pt'}", "learn:=true", f"learn_dir:={learn}",
                      env=ros_env(), log=log)
    assert proc.wait(90) == 2
    text = log.read_text()
    assert "its replay file '../secret.txt' is not a file name" in text and "Traceback" not in text, text
    assert not (learn.parent / "secret.txt").exists()
