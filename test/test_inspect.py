"""nac-inspect: the mistakes nac-demos marks, the scores against them, the report, cleaning for nac-train.

Real bags of the recorder's schema (nac-demos, small budgets), a camera-only foreign bag without step
records, and the commands as a user runs them (subprocesses, one line for bad input)."""
import base64
import json
import re
import subprocess
import sys

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from nac_ros.bags.demos import DemoConfig, record_demonstrations
from nac_ros.bags.reader import BagError, read_bags
from nac_ros.bags.schema import RecordError, check_step_record
from nac_ros.experiments import inspect
from nac_ros.experiments.inspect_files import report_dir_for, report_of
from rosgraph import ROOT
from sim import actions
from sim.demonstrator import ScriptedExpert

TS = get_typestore(Stores.ROS2_JAZZY)
QUICK = ["--pretrain-steps", "150", "--online-steps", "40", "--no-progress"]


def run(module, *args, timeout=300):
    return subprocess.run([sys.executable, "-m", f"nac_ros.cli.{module}", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def marked_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / "imperfect"
    rollout = record_demonstrations(path, DemoConfig(transitions=120, corrupt=(0.5,), seed=3, time_limit=50),
                                    progress=False)
    return path, rollout


@pytest.fixture(scope="module")
def inspected(marked_bag):
    """nac-inspect on the marked bag with its defaults but small budgets: the report beside the bag."""
    path, _ = marked_bag
    res = run("inspect", "--bag", path, *QUICK, "--worst", "4")
    assert res.returncode == 0, res.stderr[-3000:]
    return path, res


def copy_bag(src, dst, keep, edit_record=None):
    """A copy of the ``keep`` topics (raw CDR and QoS as they are), step records optionally rewritten."""
    with AnyReader([src], default_typestore=TS) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=TS, offered_qos_profiles=c.ext.offered_qos_profiles)
                 for c in reader.connections if c.topic in keep}
        for c, t, raw in reader.messages(connections=[c for c in reader.connections if c.id in conns]):
            if edit_record is not None and c.topic == "/episode/step":
                msg = reader.deserialize(raw, c.msgtype)
                raw = TS.serialize_cdr(TS.types["std_msgs/msg/String"](data=json.dumps(edit_record(json.loads(msg.data)))),
                                       c.msgtype)
            w.write(conns[c.id], t, raw)
    return dst


# ------------------------------------------------------------------ ground truth in the bags


def test_labelled_draws_have_mu_and_mark_only_the_worst_action():
    ex = ScriptedExpert(p=0.3, epsilon=0.1, seed=0)
    scores = np.array([0.0, 1.0, 5.0, -4.0, 2.0, 2.5, 0.5, 3.0, -1.0])  # best 2, worst 3
    draws = [ex.act_labelled(None, scores) for _ in range(20000)]
    acts = np.array([a for a, _, _ in draws])
    marks = np.array([m for _, m, _ in draws])
    np.testing.assert_allclose(np.bincount(acts, minlength=9) / len(acts), ex.action_probs(None, scores), atol=0.012)
    assert (acts[marks] == 3).all()
    assert marks.mean() == pytest.approx(0.9 * 0.3, abs=0.012)  # ε-random picks of action 3 are not marked
    assert ((acts == 3) & ~marks).any()


def test_nac_demos_marks_mistakes_and_the_reader_returns_them_with_stamps(marked_bag):
    path, rollout = marked_bag
    data = read_bags([path], obs="state")
    assert len(data.episodes) == len(rollout.mistakes)
    for ep, want in zip(data.episodes, rollout.mistakes):
        np.testing.assert_array_equal(ep.mistakes, want)
        assert len(ep.obs_stamps_ns) == len(ep) + 1 and (np.diff(ep.obs_stamps_ns) > 0).all()
        assert ep.record_ids[:, 1].tolist() == list(range(len(ep)))
    assert 0.2 < np.concatenate(rollout.mistakes).mean() < 0.6  # p = 0.5, ε = 0.01


def test_old_bags_without_the_field_still_read_and_a_bad_field_is_refused(marked_bag, tmp_path):
    path, _ = marked_bag
    everything = {"/camera/image_raw", "/odom", "/episode/step", "/track/description", "/cmd_vel", "/cmd_action", "/reward"}
    old = copy_bag(path, tmp_path / "old", everything, lambda r: {k: v for k, v in r.items() if k != "mistake"})
    data = read_bags([old], obs="state")
    assert data.transitions >= 120 and all(ep.mistakes is None for ep in data.episodes)
    with pytest.raises(RecordError, match="'mistake' must be true or false"):
        check_step_record({**json.loads('{"episode":0,"step":0,"obs_stamp_ns":0,"next_obs_stamp_ns":1,"action":1,'
                                        '"linear_x":0.5,"angular_z":0,"reward":1}'), "mistake": 1})
    bad = copy_bag(path, tmp_path / "bad", everything, lambda r: {**r, "mistake": "yes"})
    with pytest.raises(BagError, match="'mistake' must be true or false"):
        read_bags([bad], obs="state")


# ------------------------------------------------------------------ scores


def test_auroc_and_precision_against_pair_counting():
    rng = np.random.default_rng(0)
    labels = rng.random(300) < 0.3
    suspicion = np.round(rng.normal(labels * 1.0, 1.0), 1)  # rounded: ties
    pos, neg = suspicion[labels], suspicion[~labels]
    pairs = ((pos[:, None] > neg[None, :]) + 0.5 * (pos[:, None] == neg[None, :])).mean()
    assert inspect.auroc(suspicion, labels) == pytest.approx(pairs)
    assert inspect.auroc(labels.astype(float), labels) == 1.0
    order = np.argsort(-suspicion, kind="mergesort")[:30]
    assert inspect.precision_at(suspicion, labels, 0.1) == pytest.approx(labels[order].mean())


def test_drop_flagged_splits_episodes_and_keeps_the_terminal_only_at_the_end():
    from sim.episode import Episode

    obs = np.arange(7, dtype=np.float32)[:, None]
    ep = Episode(obs, np.arange(6) % 9, np.ones(6, np.float32), True, False, np.full(6, np.nan, np.float32))
    adv = np.array([0.0, -5.0, 0.0, 0.0, -0.1, -9.0])
    pieces, dropped = inspect.drop_flagged([ep], [adv], 2 / 6)
    assert dropped == 2
    assert [p.actions.tolist() for p in pieces] == [[0], [2, 3, 4]]  # steps 1 and 5 dropped
    assert [p.observations[:, 0].tolist() for p in pieces] == [[0, 1], [2, 3, 4, 5]]
    assert [(p.terminated, p.truncated) for p in pieces] == [(False, True), (False, True)]
    pieces, _ = inspect.drop_flagged([ep], [np.where(adv < -8, 0.0, adv)], 1 / 6)  # only step 1 dropped
    assert pieces[-1].terminated and pieces[-1].actions.tolist() == [2, 3, 4, 5]
    with pytest.raises(ValueError):
        inspect.drop_flagged([ep], [adv], 1.0)


# ------------------------------------------------------------------ nac-inspect end to end


@pytest.mark.slow
def test_report_beside_the_bag_is_self_contained_and_says_what_was_flagged(inspected, marked_bag):
    path, res = inspected
    _, rollout = marked_bag
    assert report_of(path) == report_dir_for(path) / "report.html"
    page = report_of(path).read_text()
    assert not re.search(r"""(src|href)=["']?(https?:|//|/)""", page)  # nothing fetched: no server needed
    assert "<script" not in page and "<style>" in page
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) >= 3 and all(base64.b64decode(b)[:4] == b"\x89PNG" for b in images)
    report = json.loads((report_dir_for(path) / "report.json").read_text())
    steps = sum(len(m) for m in rollout.mistakes)
    assert report["summary"]["steps"] == steps and len(report["episodes"]) == len(rollout.mistakes)
    for ep in report["episodes"]:
        assert len(ep["advantage"]) == ep["steps"] and max(ep["advantage"]) <= 1e-6  # A = α log π <= 0
        for st in ep["stretches"]:
            assert ep["start_ns"] <= st["start_ns"] < st["end_ns"] <= ep["end_ns"]
            assert all(a < report["flag_below"] for a in ep["advantage"][st["first_step"]:st["last_step"] + 1])
    truth = report["truth"]
    assert truth["mistakes"] == int(sum(m.sum() for m in rollout.mistakes))
    assert set(truth["scorers"]) == {"NAC −A(s,a)", "BC −log π_BC(a|s)", "reward −r"}
    assert all(0.0 <= v["auroc"] <= 1.0 for v in truth["scorers"].values())
    worst = report["worst_moments"]
    assert len(worst) == 4 and [w["advantage"] for w in worst] == sorted(w["advantage"] for w in worst)
    assert all("t" in w["frames"] and w["policy_action"] in actions.ACTION_NAMES for w in worst)
    assert "AUROC" in res.stdout and f"report: {report_of(path)}" in res.stdout


@pytest.mark.slow
def test_camera_only_foreign_bag_scores_by_arrival(marked_bag, tmp_path):
    path, _ = marked_bag
    bare = copy_bag(path, tmp_path / "camera_only", {"/camera/image_raw", "/cmd_vel", "/reward"})
    out = tmp_path / "report"
    res = run("inspect", "--bag", bare, "--out", out, "--pretrain-steps", "30", "--worst", "3", "--no-progress")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "obs=pixels" in res.stdout  # no odometry or track description: the camera
    report = json.loads((out / "report.json").read_text())
    assert report["obs"] == "pixels" and report["truth"] is None and report["model"]["online_steps"] == 0
    assert any("no track description" in n for n in report["notes"])
    assert all(ep["record_episode"] is None for ep in report["episodes"])
    assert len(report["worst_moments"]) == 3 and all("t" in w["frames"] for w in report["worst_moments"])
    assert "does not mark the demonstrator's mistakes" in (out / "report.html").read_text()


@pytest.mark.slow
def test_a_trained_policy_scores_without_training(inspected, tmp_path):
    path, _ = inspected
    policy = report_dir_for(path) / "nac" / "policy.pt"
    out = tmp_path / "again"
    res = run("inspect", "--bag", path, "--policy", policy, "--out", out, "--no-progress")
    assert res.returncode == 0, res.stderr[-3000:]
    first = json.loads((report_dir_for(path) / "report.json").read_text())
    again = json.loads((out / "report.json").read_text())
    assert again["model"]["loaded"] == str(policy)
    assert [e["advantage"] for e in again["episodes"]] == [e["advantage"] for e in first["episodes"]]


@pytest.mark.parametrize("args, why", [
    (["--bag", "{tmp}/missing"], "{tmp}/missing: no such file or folder"),
    (["--bag", "{tmp}"], "not a rosbag2 folder"),
    (["--bag", "{bag}", "--policy", "{tmp}/none.pt"], "--policy {tmp}/none.pt: no such file"),
    (["--bag", "{bag}", "--policy", "{tmp}/junk.pt"], "--policy {tmp}/junk.pt:"),
    (["--bag", "{bag}", "--obs", "pixels", "--policy", "{policy}"], "a 'mlp' network cannot score pixels"),
])
@pytest.mark.slow
def test_bad_input_is_one_line(inspected, tmp_path, args, why):
    path, _ = inspected
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    fill = {"tmp": str(tmp_path), "bag": str(path), "policy": str(report_dir_for(path) / "nac" / "policy.pt")}
    res = run("inspect", *[a.format(**fill) for a in args], "--no-progress")
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert lines[-1].startswith("nac-inspect: error: ") and why.format(**fill) in lines[-1], res.stderr
    assert "Traceback" not in res.stderr


def test_bad_arguments_are_usage_errors():
    for args in (["--bag", "b", "--flag-below", "1"], []):
        res = run("inspect", *args)
        assert res.returncode == 2 and "usage: nac-inspect" in res.stderr and "Traceback" not in res.stderr


# ------------------------------------------------------------------ nac-train --drop-flagged


@pytest.mark.slow
def test_nac_train_drops_the_flagged_steps(inspected, tmp_path):
    path, _ = inspected
    policy = report_dir_for(path) / "nac" / "policy.pt"
    out = tmp_path / "clean"
    res = run("train", "--bag", path, "--obs", "state", "--drop-flagged", "0.25", "--flagged-by", policy,
              "--pretrain-steps", "50", "--online-steps", "20", "--eval-episodes", "1", "--out", out, "--no-progress")
    assert res.returncode == 0, res.stderr[-3000:]
    n = read_bags([path], obs="state").transitions
    assert f"dropped {int(0.25 * n)} of {n} steps" in res.stdout
    assert (out / "policy.pt").is_file()
    for args, why in ((["--drop-flagged", "1.5"], "--drop-flagged must be a fraction in [0, 1)"),
                      (["--drop-flagged", "0.1", "--flagged-by", tmp_path / "no.pt"], "no such file")):
        bad = run("train", "--bag", path, "--obs", "state", *args, "--out", tmp_path / "x", "--no-progress")
        assert bad.returncode == 2 and bad.stderr.strip().splitlines()[-1].startswith("nac-train: error: ")
        assert why in bad.stderr and "Traceback" not in bad.stderr


# ------------------------------------------------------------------ the cockpit links the report


def test_cockpit_links_the_report_beside_a_bag(inspected, tmp_path):
    import urllib.error
    import urllib.request

    from rosgraph import ros_env, start_node, stop, wait_for

    path, _ = inspected
    log = tmp_path / "cockpit.log"
    proc = start_node("cockpit_node", "port:=0", f"bag_dir:={path.parent}", "drive:=false", env=ros_env(), log=log)
    try:
        def url():
            match = re.search(rb"cockpit at (http://\S+)", log.read_bytes()) if log.exists() else None
            return match and match.group(1).decode().rstrip("/")
        base = wait_for(url, 60, "cockpit_node's URL in its log")
        bags = json.loads(urllib.request.urlopen(f"{base}/api/bags", timeout=30).read())["bags"]
        entry = next(b for b in bags if b["name"] == path.name)
        assert entry["report"] == f"/report/{path.name}"
        page = urllib.request.urlopen(f"{base}{entry['report']}", timeout=30)
        assert page.headers["Content-Type"].startswith("text/html") and page.read() == report_of(path).read_bytes()
        for bad in ("nothing-here", "..%2F..%2Fetc"):
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(f"{base}/report/{bad}", timeout=30)
            assert err.value.code == 404
    finally:
        stop(proc)
    assert "Traceback" not in log.read_text()
