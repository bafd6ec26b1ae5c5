"""The check that the rosbags internals nac_ros/bags/crashsafe.py's writers subclass are there: an
upgrade of the pinned rosbags that moves one fails at import in one line, not later in a recording."""
from __future__ import annotations

import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest
from rosbags.rosbag2 import Writer, storage_mcap

from nac_ros.bags import crashsafe

ROOT = Path(__file__).resolve().parents[1]


def _pinned() -> str:
    return next(line.split("==")[1].strip() for line in (ROOT / "requirements.txt").read_text().splitlines()
                if line.startswith("rosbags=="))


def test_the_installed_rosbags_has_what_the_writers_rely_on():
    assert crashsafe.rosbags_problem() is None
    crashsafe.check_rosbags()


@pytest.mark.parametrize("owner, name", [(storage_mcap.McapWriter, "close_chunk"), (storage_mcap, "write_channel"),
                                         (Writer, "STORAGE_PLUGINS"),
                                         (storage_mcap.PendingChunk.__dataclass_fields__, "msgs")])
def test_a_missing_internal_is_one_import_error_line_naming_both_versions(monkeypatch, owner, name):
    if isinstance(owner, dict):  # a dataclass field
        monkeypatch.delitem(owner, name)
    else:
        monkeypatch.delattr(owner, name)
    with pytest.raises(ImportError) as caught:
        crashsafe.check_rosbags()
    message = str(caught.value)
    assert "\n" not in message
    assert f"rosbags {version('rosbags')} is installed" in message
    assert f"requirements.txt pins {_pinned()}" in message
    assert "nac_ros/bags/crashsafe.py" in message and name in message


def test_importing_the_writer_runs_the_check():
    code = ("from rosbags.rosbag2.storage_mcap import McapWriter\ndel McapWriter.close_chunk\n"
            "import nac_ros.bags.crashsafe\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode != 0
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError: rosbags ") and "McapWriter has no close_chunk" in last, run.stderr
