"""Small helpers every nac_ros node shares: start-up, clean shutdown, clear parameter errors."""
from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


class NodeConfigError(ValueError):
    """A parameter or input the node cannot work with; printed as one line, exit status 2."""


def ros_args_with_defaults(args: Sequence[str] | None, defaults: dict[str, str]) -> list[str]:
    """Prepend ``-p name:=value`` defaults; later ``--ros-args -p`` from the user override them."""
    argv = list(sys.argv if args is None else args)
    if not defaults:
        return argv
    head, tail = argv[:1], argv[1:]
    extra = ["--ros-args"]
    for name, value in defaults.items():
        extra += ["-p", f"{name}:={value}"]
    return head + extra + tail


def run_node(
    make_node: Callable[[], Node],
    args: Sequence[str] | None = None,
    *,
    param_defaults: dict[str, str] | None = None,
    on_shutdown: Callable[[Node], None] | None = None,
) -> int:
    """Init rclpy, build the node, spin until Ctrl-C / SIGTERM, always run ``on_shutdown``.

    rclpy's own signal handlers turn SIGINT and SIGTERM into a context shutdown, which ends
    ``spin`` with ExternalShutdownException (or KeyboardInterrupt); either way we clean up.
    """
    try:
        rclpy.init(args=ros_args_with_defaults(args, param_defaults or {}))
    except RCLError as exc:  # e.g. a malformed `--ros-args -p name:=value`
        print(f"error: bad ROS arguments: {exc}", file=sys.stderr)
        return 2
    node: Node | None = None
    try:
        try:
            node = make_node()
        except NodeConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if on_shutdown is not None:
                on_shutdown(node)
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
