"""DDS stays on this machine by default: the Fast DDS profile ``loopback.xml`` (package data beside this
file) and the environment that applies it, set by every node (nac_ros/nodes/common.py, before
``rclpy.init``) and by the launcher (nac_ros/nodes/launch.py) for the processes it starts.

The profile gives each participant shared memory plus UDP on 127.0.0.1 only (whitelist, unicast
metatraffic and initial peers on loopback, no multicast), so no socket is bound to another interface.
With it, ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is set to ``SUBNET``: under ``LOCALHOST`` the Jazzy rmw adds
UDP sockets of its own on 0.0.0.0 and on the host's address (measured: test/test_dds_loopback.py), while
the profile alone already keeps discovery on loopback. ``OFF`` is kept if the user set it.

Lifted (the rmw's own defaults, for a robot on another host) by ``NAC_ROS_DDS=network`` in the
environment or ``--ros-args -p dds_network:=true`` on a node; a profile file the user names in
``FASTDDS_DEFAULT_PROFILES_FILE`` / ``FASTRTPS_DEFAULT_PROFILES_FILE`` is used as it is.
"""
from __future__ import annotations

from collections.abc import MutableMapping, Sequence
from pathlib import Path

PROFILE = Path(__file__).with_name("loopback.xml")
PROFILE_VARIABLES = ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE")  # Fast DDS 2.x reads the latter
NETWORK_VARIABLE = "NAC_ROS_DDS"
NETWORK_PARAMETER = "dds_network"
_TRUE = ("true", "True", "1", "yes", "on")


def wants_network(argv: Sequence[str]) -> bool:
    """Whether the command line asks for the rmw's network defaults (``-p dds_network:=true``)."""
    for flag, value in zip(argv, list(argv)[1:]):
        if flag in ("-p", "--param") and value.partition(":=")[0] == NETWORK_PARAMETER:
            return value.partition(":=")[2] in _TRUE
    return False


def apply_dds_defaults(env: MutableMapping[str, str], *, network: bool = False) -> str:
    """Set ``env`` (os.environ, or a child's environment) up for loopback-only DDS unless lifted or the
    user chose a profile; returns which: "loopback", "network" or "user profile"."""
    if network or env.get(NETWORK_VARIABLE, "").lower() == "network":
        return "network"
    if any(env.get(name) for name in PROFILE_VARIABLES):
        return "user profile"
    for name in PROFILE_VARIABLES:
        env[name] = str(PROFILE)
    if env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "OFF":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    return "loopback"
