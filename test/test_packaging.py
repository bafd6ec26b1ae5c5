"""colcon build of the package in the test venv, then start each executable the way `ros2 run` finds it."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rosgraph import ROOT, ros_env

# Each node started with arguments it must refuse with its own one-line error (exit 2): that shows the
# installed entry point imports the package from the install tree and runs the node's own code.
NODES = {
    "sim_node": "mode:=warp",
    "policy_node": "checkpoint:=missing/policy.pt",
    "recorder_node": "output:=exists",
    "teleop_node": "rate_hz:=5.0",  # stdin is not a terminal here
}
CLIS = ["nac-sim-demo", "nac-gridworld"]


@pytest.fixture(scope="module")
def colcon_install(tmp_path_factory):
    base = tmp_path_factory.mktemp("colcon")
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        pytest.fail("colcon is not installed in the test venv (requirements.txt pins colcon-core)")
    result = subprocess.run(
        [str(colcon), "--log-base", str(base / "log"), "build", "--base-paths", str(ROOT),
         "--build-base", str(base / "build"), "--install-base", str(base / "install")],
        capture_output=True, text=True, timeout=300, cwd=base,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return base / "install"


def ros2_run_path(install: Path, executable: str) -> Path:
    """What `ros2 run nac_ros EXE` executes: <prefix from the ament index>/lib/nac_ros/EXE, after
    `source install/setup.bash`."""
    script = (
        f"source {install}/setup.bash && {sys.executable} -c "
        "\"from ament_index_python.packages import get_package_prefix; print(get_package_prefix('nac_ros'))\""
    )
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, check=True)
    return Path(out.stdout.strip()) / "lib" / "nac_ros" / executable


def test_layout(colcon_install):
    assert (colcon_install / "nac_ros/share/ament_index/resource_index/packages/nac_ros").exists()
    assert (colcon_install / "nac_ros/share/nac_ros/package.xml").exists()
    for exe in [*NODES, *CLIS]:
        path = ros2_run_path(colcon_install, exe)
        assert path.exists() and os.access(path, os.X_OK), path


@pytest.mark.parametrize("exe", NODES)
def test_node_executables_start(colcon_install, exe, tmp_path):
    path = ros2_run_path(colcon_install, exe)
    env = ros_env()
    # Run from the installed tree, not the source checkout: bash sources setup.bash first.
    script = f"source {colcon_install}/setup.bash && exec {path} --ros-args -p {NODES[exe]}"
    (tmp_path / "exists").mkdir()
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60, env=env, cwd=tmp_path,
                         stdin=subprocess.DEVNULL)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "error:" in out.stderr and "Traceback" not in out.stderr
    assert exe in out.stderr


@pytest.mark.parametrize("exe", ["sim_node", "nac-gridworld"])
def test_installed_executables_import_the_package_from_the_install_tree(colcon_install, exe, tmp_path):
    """The editable install of the venv also provides nac_ros: an exit code alone cannot tell which copy
    ran. Here the installed script runs as ros2 run would and reports the file its nac_ros came from."""
    path = ros2_run_path(colcon_install, exe)
    args = ["--ros-args", "-p", NODES[exe]] if exe in NODES else ["--help"]
    probe = ("import atexit, runpy, sys\n"
             "atexit.register(lambda: print('NAC_ROS_FROM', sys.modules['nac_ros'].__file__, file=sys.stderr))\n"
             f"sys.argv = [{str(path)!r}, *{args!r}]\n"
             f"runpy.run_path({str(path)!r}, run_name='__main__')\n")
    (tmp_path / "probe.py").write_text(probe)
    script = f"source {colcon_install}/setup.bash && exec {sys.executable} {tmp_path / 'probe.py'}"
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60, env=ros_env(),
                         cwd=tmp_path, stdin=subprocess.DEVNULL)
    origin = [line.split(" ", 1)[1] for line in out.stderr.splitlines() if line.startswith("NAC_ROS_FROM ")]
    assert len(origin) == 1, out.stdout + out.stderr
    assert Path(origin[0]).resolve().is_relative_to(colcon_install.resolve()), origin[0]
    assert not Path(origin[0]).resolve().is_relative_to((ROOT / "nac_ros").resolve()), origin[0]
