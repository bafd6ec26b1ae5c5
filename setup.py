"""ament_python packaging for nac_ros: `colcon build` + `ros2 run nac_ros <exe>`, or `pip install -e .`."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "nac_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["nac_ros", "nac_ros.*", "sim", "sim.*"]),
    package_data={"sim": ["assets/*", "maps/*"], "nac_ros.web": ["*.html", "*.js", "*.css"],
                  "nac_ros.nodes.dds": ["*.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*")),
    ],
    # Runtime dependencies are pinned in requirements.txt (PyPI wheels, incl. ROS 2 Jazzy).
    install_requires=["setuptools"],
    extras_require={"ray": ["ray==2.60.0"],  # nac-repro's parallel cells; pins in requirements-ray.txt
                    "onnx": ["onnxruntime==1.31.1", "onnx==1.23.2", "onnxscript==0.7.2"]},  # requirements-onnx.txt
    zip_safe=True,
    maintainer="nac_ros developers",
    maintainer_email="dev@nac-ros.invalid",
    description="Normalized Actor-Critic from imperfect demonstrations, for a simulated car under ROS 2.",
    license="Apache-2.0",
    python_requires=">=3.11",
    entry_points={
        "console_scripts": [
            "nac-sim-demo = nac_ros.cli.sim_demo:main",
            "nac-gridworld = nac_ros.cli.gridworld:main",
            "nac-demos = nac_ros.cli.demos:main",
            "nac-train = nac_ros.cli.train:main",
            "nac-inspect = nac_ros.cli.inspect:main",
            "nac-repro = nac_ros.cli.repro:main",
            "nac-loop = nac_ros.cli.loop:main",
            "nac-d3rlpy = nac_ros.cli.d3rlpy_peer:main",
            "nac-export = nac_ros.cli.export:main",
            "nac-bag = nac_ros.cli.bag:main",
            # ROS 2 nodes: `ros2 run nac_ros <name>` finds these in lib/nac_ros/
            "sim_node = nac_ros.nodes.sim_node:main",
            "policy_node = nac_ros.nodes.policy_node:main",
            "recorder_node = nac_ros.nodes.recorder_node:main",
            "teleop_node = nac_ros.nodes.teleop_node:main",
            "cockpit_node = nac_ros.nodes.cockpit_node:main",
        ],
    },
)
