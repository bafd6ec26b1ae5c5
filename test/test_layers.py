"""The layers of docs/ARCHITECTURE.md, enforced: imports run one way (sim → learning / bags →
experiments → nodes / web → cli), rclpy and the ROS message packages only in nodes/ and web/, torch
never in sim/ or bags/, matplotlib set up in one module, nothing imports cli/.

Every import statement counts, also the lazy ones inside functions."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# layer -> first-party layers it may import (itself included)
MAY_IMPORT = {
    "sim": {"sim"},
    "learning": {"sim", "learning"},
    "bags": {"sim", "bags"},
    "experiments": {"sim", "learning", "bags", "experiments"},
    "nodes": {"sim", "learning", "bags", "experiments", "nodes"},
    "web": {"sim", "learning", "bags", "experiments", "nodes", "web"},
    "cli": {"sim", "learning", "bags", "experiments", "nodes", "web", "cli"},
    "package": set(),  # nac_ros/__init__.py
}
ROS_PACKAGES = {"rclpy", "rosidl_runtime_py", "geometry_msgs", "sensor_msgs", "std_msgs", "nav_msgs",
                "rosgraph_msgs", "std_srvs", "builtin_interfaces", "rcl_interfaces"}
# third-party package -> the layers that may import it
THIRD_PARTY = {
    **{pkg: {"nodes", "web"} for pkg in ROS_PACKAGES},
    "torch": {"learning", "experiments", "nodes", "web", "cli"},
    "rosbags": {"bags", "experiments", "nodes", "web", "cli"},
    "mcap": {"bags"},  # MCAP records below rosbags: the repair (nac_ros/bags/repair.py)
}
MATPLOTLIB_OWNER = "nac_ros/experiments/figures.py"


def layer_of(rel: str) -> str:
    parts = Path(rel).parts
    if parts[0] == "sim":
        return "sim"
    if len(parts) == 2:  # nac_ros/__init__.py
        return "package"
    return parts[1]


def imported_modules(source: str, rel: str) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in a module, relative imports resolved."""
    out = []
    package = ".".join(Path(rel).with_suffix("").parts[:-1])
    for node in ast.walk(ast.parse(source, rel)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            out.append((node.lineno, name))
            if name in ("nac_ros", "sim"):  # `from nac_ros import learning` names a layer
                out += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
    return out


def violations(rel: str, source: str) -> list[str]:
    layer = layer_of(rel)
    found = []
    for line, module in imported_modules(source, rel):
        parts = module.split(".")
        where = f"{rel}:{line} imports {module}"
        if parts[0] == "sim":
            target = "sim"
        elif parts[0] == "nac_ros" and len(parts) > 1:
            target = parts[1]
        elif parts[0] == "nac_ros":
            continue
        else:
            allowed = THIRD_PARTY.get(parts[0])
            if allowed is not None and layer not in allowed:
                found.append(f"{where}: {parts[0]} is for {sorted(allowed)} only")
            if parts[0] == "matplotlib" and rel != MATPLOTLIB_OWNER:
                found.append(f"{where}: matplotlib is set up in {MATPLOTLIB_OWNER} (use its pyplot())")
            continue
        if target == "cli" and layer != "cli":
            found.append(f"{where}: nothing imports cli/ (it parses arguments and prints)")
        elif target not in MAY_IMPORT[layer]:
            found.append(f"{where}: {layer}/ may import {sorted(MAY_IMPORT[layer])} only")
    return found


def package_modules() -> list[Path]:
    return sorted(p for d in ("sim", "nac_ros") for p in (ROOT / d).rglob("*.py"))


def test_every_module_belongs_to_a_layer():
    for path in package_modules():
        rel = path.relative_to(ROOT).as_posix()
        assert layer_of(rel) in MAY_IMPORT, f"{rel} is in no layer of docs/ARCHITECTURE.md"


def test_imports_run_one_way():
    found = []
    for path in package_modules():
        rel = path.relative_to(ROOT).as_posix()
        found += violations(rel, path.read_text())
    assert not found, "imports against the layers (docs/ARCHITECTURE.md):\n" + "\n".join(found)


@pytest.mark.parametrize("rel, source, why", [
    ("nac_ros/learning/learner.py", "def f():\n    import rclpy\n", "rclpy"),
    ("nac_ros/learning/policy.py", "from nac_ros.bags.topics import IMAGE\n", "learning/ may import"),
    ("sim/env.py", "import torch\n", "torch"),
    ("nac_ros/bags/reader.py", "from nac_ros.learning.replay import ReplayBuffer\n", "bags/ may import"),
    ("nac_ros/experiments/report.py", "from nac_ros.cli.gridworld import load_results\n", "nothing imports cli"),
    ("nac_ros/nodes/sim_node.py", "from nac_ros.cli import train\n", "nothing imports cli"),
    ("nac_ros/experiments/grid.py", "from nac_ros import nodes\n", "experiments/ may import"),
    ("nac_ros/cli/train.py", "import matplotlib\n", "matplotlib"),
    ("nac_ros/bags/demos.py", "from ..learning import nets\n", "bags/ may import"),
])
def test_the_checker_flags_imports_against_the_layers(rel, source, why):
    found = violations(rel, source)
    assert len(found) == 1 and why in found[0], found


def test_the_checker_allows_what_the_layers_allow():
    assert violations("nac_ros/nodes/policy_node.py", "import rclpy\nfrom nac_ros.learning.policy import Policy\n") == []
    assert violations("nac_ros/cli/train.py", "from nac_ros.experiments.figures import pyplot\n") == []
    assert violations("nac_ros/bags/reader.py", "from sim.track import Track\nimport rosbags\n") == []


def _loaded_after(module: str) -> set[str]:
    code = f"import sys, {module}; print('\\n'.join(sorted(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return set(proc.stdout.split())


def test_policy_node_loads_a_network_without_the_learner_or_the_sim():
    """policy_node loads a network and computes state vectors: not the learner, the replay buffer,
    Gymnasium, PyBullet or the bag reader."""
    loaded = _loaded_after("nac_ros.nodes.policy_node")
    assert "torch" in loaded and "rclpy" in loaded
    for heavy in ("nac_ros.learning.learner", "nac_ros.learning.replay", "gymnasium", "pybullet", "nac_ros.bags.reader"):
        assert heavy not in loaded, heavy


def test_reading_bags_does_not_import_torch():
    loaded = _loaded_after("nac_ros.bags.reader")
    assert "rosbags" in {m.split(".")[0] for m in loaded}
    assert "torch" not in loaded and "rclpy" not in loaded and "pybullet" not in loaded
