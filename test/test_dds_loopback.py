"""DDS binds loopback only by default: the sockets of running nodes (read from /proc/<pid>/fd and
/proc/<pid>/net/*) are all on 127.0.0.1, discovery works between more than 4 participants, shared
memory is in use, and ``-p dds_network:=true`` lifts it (which also shows the check can fail)."""
from __future__ import annotations

import ipaddress
import os
import signal
import socket
import struct
from pathlib import Path

from nac_ros.nodes.dds import PROFILE, apply_dds_defaults, wants_network
from nac_ros.nodes.launch import loop_environment
from rosgraph import log_has, ros_env, start_node, stop, wait_for


def bound_sockets(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, local address, port) of every IP socket the process holds."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    found = []
    for proto in ("udp", "udp6", "tcp", "tcp6"):
        path = Path(f"/proc/{pid}/net/{proto}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            if fields[9] not in inodes:
                continue
            addr, port = fields[1].split(":")
            raw = b"".join(struct.pack("<I", int(addr[i:i + 8], 16)) for i in range(0, len(addr), 8))
            ip = socket.inet_ntop(socket.AF_INET if len(raw) == 4 else socket.AF_INET6, raw)
            found.append((proto, ip, int(port, 16)))
    return found


def non_loopback(sockets) -> list:
    return [s for s in sockets if not ipaddress.ip_address(s[1]).is_loopback]


def uses_shared_memory(pid: int) -> bool:
    return "/dev/shm/fastrtps_" in Path(f"/proc/{pid}/maps").read_text()


def test_nodes_bind_only_loopback_and_discover_more_than_four_participants(tmp_path):
    env = ros_env()  # as every test: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, no profile of its own
    sim = start_node("sim_node", "mode:=lockstep", env=env, log=tmp_path / "sim.log")
    recorders = [start_node("recorder_node", f"output:={tmp_path}/bag{k}", "topics:=[camera/image_raw]",
                            env=env, log=tmp_path / f"rec{k}.log") for k in range(5)]
    procs = [sim, *recorders]
    try:
        for k in range(5):  # six participants: each recorder gets the sim's (re-sent) camera image
            wait_for(lambda: log_has(tmp_path / f"rec{k}.log", "first message on /camera/image_raw"), 120,
                     f"recorder {k} to receive an image")
        for proc in procs:
            socks = bound_sockets(proc.pid)
            assert socks, "no socket found: the check reads nothing"
            assert non_loopback(socks) == [], f"pid {proc.pid} binds beyond loopback: {non_loopback(socks)}"
            assert uses_shared_memory(proc.pid)
    finally:
        for proc in reversed(procs):
            stop(proc, signal.SIGINT)
    assert all(proc.returncode == 0 for proc in procs)


def test_dds_network_parameter_lifts_the_loopback_profile(tmp_path):
    env = ros_env()
    sim = start_node("sim_node", "mode:=lockstep", "dds_network:=true", env=env, log=tmp_path / "sim.log")
    try:
        wait_for(lambda: log_has(tmp_path / "sim.log", "sim_node ready"), 120, "the sim to start")
        assert non_loopback(bound_sockets(sim.pid)), "the rmw defaults bind other interfaces too"
    finally:
        stop(sim, signal.SIGINT)


def test_environment_rules():
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    assert apply_dds_defaults(env) == "loopback"
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(PROFILE) and PROFILE.is_file()
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    mine = {"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/my.xml"}
    assert apply_dds_defaults(mine) == "user profile" and mine == {"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/my.xml"}
    assert apply_dds_defaults({"NAC_ROS_DDS": "network"}) == "network"
    off = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"}
    apply_dds_defaults(off)
    assert off["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "OFF"
    assert wants_network(["x", "--ros-args", "-p", "dds_network:=true"])
    assert not wants_network(["x", "--ros-args", "-p", "dds_network:=false", "-p", "seed:=1"])
    launched = loop_environment({"PATH": "/usr/bin"})
    assert launched["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(PROFILE)
    lifted = loop_environment({"NAC_ROS_DDS": "network"})
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in lifted and lifted["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
