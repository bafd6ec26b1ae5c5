"""The coaching study as a user runs it (nac-repro --experiments coaching), on tiny budgets: every arm's
chain runs, is kept, and the same command then has nothing left to run."""
import json
import subprocess
import sys

import pytest

TINY = ["--seeds", "1", "--demo-transitions", "40", "--pretrain-steps", "30", "--online-steps", "60",
        "--eval-interval", "60", "--eval-episodes", "1", "--jobs", "2"]


@pytest.mark.slow
def test_every_arm_runs_is_kept_and_reported(tmp_path):
    keep, out = tmp_path / "keep", tmp_path / "run"
    cmd = [sys.executable, "-m", "nac_ros.cli.repro", "--experiments", "coaching", "--out", str(out), "--keep",
           str(keep), *TINY]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    assert "4 of 4 chains to run" in done.stdout and "ETA" in done.stdout
    chains = {p.stem: json.loads(p.read_text()) for p in (keep / "chains").glob("*.json")}
    assert set(chains) == {"coach-s0", "coach_lower-s0", "record-s0", "finetune-s0"}
    for arm in ("coach", "coach_lower"):
        coach = chains[f"{arm}-s0"]["points"]
        assert len(coach) == 5 and all(a["person_steps"] <= b["person_steps"] for a, b in zip(coach, coach[1:]))
    lower = [json.loads(p.read_text())["takeover_replaced"] for p in out.rglob("coach_lower-s0/train-*/config.json")]
    assert lower == ["lower"] * 5, lower  # the arm's own nac-train option, in every run of its chain
    assert {json.loads(p.read_text())["takeover_replaced"] for p in out.rglob("coach-s0/train-*/config.json")} == {"none"}
    assert [p["person_steps"] for p in chains["record-s0"]["points"]] == sorted(
        p["person_steps"] for p in chains["record-s0"]["points"])
    assert "learning_crashes" in chains["finetune-s0"]["points"][0] and chains["record-s0"]["expert_return"] > 0
    report = (keep / "report.md").read_text()
    assert "| coach | 4 |" in report and "The scripted expert on the same track" in report and "| finetune | 0 |" in report and (keep / "coaching.png").stat().st_size > 0
    again = subprocess.run([*cmd, "--dry-run"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and "0 chains to run" in again.stdout, again.stdout + again.stderr
