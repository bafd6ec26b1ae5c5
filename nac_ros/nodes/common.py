"""Small helpers every nac_ros node shares: start-up, ``--help``, clean shutdown, clear parameter errors."""
from __future__ import annotations

import ctypes
import faulthandler
import inspect
import os
import signal
import sys
from collections.abc import Callable, Iterable, Sequence

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.signals import uninstall_signal_handlers
from rclpy.utilities import remove_ros_args

from nac_ros.nodes.dds import apply_dds_defaults, wants_network
from nac_ros.nodes.launch import LAUNCHER_PID

# rclpy's C errors, reached the way rclpy's own modules reach them (its implementation singleton), not by the
# private extension module's name; the other nodes take them from here.
RCLError = rclpy_implementation.RCLError
UnknownROSArgsError = rclpy_implementation.UnknownROSArgsError

HELP_FLAGS = ("-h", "--help")


class NodeConfigError(ValueError):
    """A parameter or input the node cannot work with; printed as one line, exit status 2."""


def ros_args_with_defaults(args: Sequence[str] | None, defaults: dict[str, str]) -> list[str]:
    """Prepend ``-p name:=value`` defaults; later ``--ros-args -p`` from the user override them.

    The defaults' ``--ros-args`` section is closed with ``--`` so that the user's own non-ROS
    arguments (``--help``) are not read as unknown ROS arguments."""
    argv = list(sys.argv if args is None else args)
    if not defaults:
        return argv
    head, tail = argv[:1], argv[1:]
    extra = ["--ros-args"]
    for name, value in defaults.items():
        extra += ["-p", f"{name}:={value}"]
    return head + extra + ["--"] + tail


def wants_help(argv: Sequence[str]) -> bool:
    """Whether ``-h``/``--help`` is among the non-ROS arguments (``--ros-args ... --`` sections are skipped)."""
    return any(arg in HELP_FLAGS for arg in remove_ros_args(list(argv))[1:])


def usage_of(make_node: Callable[[], Node]) -> str:
    """The node's usage text: the docstring of the module that defines it."""
    module = inspect.getmodule(make_node)
    return inspect.cleandoc((module.__doc__ if module else None) or make_node.__doc__ or "")


def reject_fixed_parameters(node: Node, fixed: Iterable[str], validate: dict[str, Callable] | None = None) -> None:
    """Make ``set_parameters`` on a running node refuse the parameters in ``fixed`` (they are read once
    at start-up, so accepting a new value would silently change nothing) and check the others with
    ``validate[name](value) -> error text or None``. The reason names the node and the parameter."""
    fixed, validate = frozenset(fixed), dict(validate or {})

    def on_set(params) -> SetParametersResult:
        for p in params:
            if p.name in fixed:
                return SetParametersResult(
                    successful=False,
                    reason=f"{node.get_name()}: parameter '{p.name}' cannot change at run time; "
                           f"restart the node with --ros-args -p {p.name}:=VALUE")
            problem = validate[p.name](p.value) if p.name in validate else None
            if problem:
                return SetParametersResult(successful=False, reason=f"{node.get_name()}: parameter '{p.name}' {problem}")
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_set)


def _print_usage(text: str) -> None:
    try:
        print(text, flush=True)
    except BrokenPipeError:  # `sim_node --help | head`: the reader left early, which is fine
        sys.stdout = open(os.devnull, "w")


# A steady timer wakes the executor this often: a stop signal whose wake-up the wait set missed still
# ends the spin within it (seen: 1 in ~50 Ctrl-Cs of a cockpit_node on a silent graph, which has no
# other timer or message to wake it, waited until the test's SIGKILL). One persistent timer costs
# ~3 us a spin; spin_once(timeout_sec=...) would create a timer per spin (~10-40 us).
SPIN_WAKE_S = 0.5


def spin_until_stopped(node: Node, stop_signals: list[int]) -> None:
    """rclpy.spin, but woken every SPIN_WAKE_S to look at the context and the signals run_node noted."""
    node.create_timer(SPIN_WAKE_S, lambda: None, clock=Clock(clock_type=ClockType.STEADY_TIME))
    executor = rclpy.get_global_executor()
    executor.add_node(node)
    try:
        while executor.context.ok() and not stop_signals:
            executor.spin_once()
    finally:
        executor.remove_node(node)


def info_log(node: Node) -> Callable[[str], None]:
    """``node``'s info log while its context runs, then a plain line with the node's name: after Ctrl-C
    rclpy can no longer publish to /rosout and would print "Failed to publish log message to rosout" for
    each line a closing node says (policy_node's last checkpoint)."""
    def log(text: str) -> None:
        if node.context.ok():
            node.get_logger().info(text)
        else:
            print(f"{node.get_name()}: {text}", flush=True)

    return log


def stop_with_launcher() -> None:
    """A node started by nac-loop gets SIGTERM (a clean stop) when the launcher goes, however it goes
    (Linux prctl PR_SET_PDEATHSIG); if it went already, now. Elsewhere (``ros2 run``): nothing."""
    launcher = os.environ.get(LAUNCHER_PID, "")
    if not launcher.isdigit():
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the launcher's own stop is the only one
        return
    if os.getppid() != int(launcher):
        os.kill(os.getpid(), signal.SIGTERM)


def run_node(
    make_node: Callable[[], Node],
    args: Sequence[str] | None = None,
    *,
    param_defaults: dict[str, str] | None = None,
    on_shutdown: Callable[[Node], None] | None = None,
    usage: str | None = None,
) -> int:
    """Init rclpy, build the node, spin until Ctrl-C / SIGTERM, always run ``on_shutdown``.

    DDS binds loopback only unless lifted (nac_ros/nodes/dds: ``-p dds_network:=true`` or
    ``NAC_ROS_DDS=network``). ``-h`` / ``--help`` prints ``usage`` (default: the node module's docstring) and returns 0 without
    starting anything. rclpy's own signal handlers turn SIGINT and SIGTERM into a context shutdown,
    which ends ``spin`` (ExternalShutdownException, or RCLError from the next wait set); either way we
    clean up. Python's own SIGINT handler is replaced by one that only notes the signal (rclpy's C
    handler chains to it): its KeyboardInterrupt would otherwise surface wherever the main thread
    happens to be, e.g. inside a message conversion as pybind11's "Unable to convert call argument"
    RuntimeError, and the node would exit 1 on an ordinary Ctrl-C (seen in CI, cockpit_node and policy_node).
    """
    argv = list(sys.argv if args is None else args)
    faulthandler.enable()  # a crash in native code (DDS, PyBullet, torch) prints each thread's Python stack
    if wants_help(argv):
        _print_usage(usage if usage is not None else usage_of(make_node))
        return 0
    # Before rclpy.init: the rmw reads the DDS profile and discovery range from the environment.
    apply_dds_defaults(os.environ, network=wants_network(argv))
    stop_signals: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, _frame: stop_signals.append(signum))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    stop_with_launcher()
    failed = _init_rclpy(argv, param_defaults or {}, stop_signals)
    if failed is not None:
        return failed
    node: Node | None = None
    try:
        try:
            node = make_node()
        except NodeConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        spin_until_stopped(node, stop_signals)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # KeyboardInterrupt: a node's own quit (teleop_node's q key)
    except Exception:
        # A signal shuts the context down between two spins; rclpy then fails to build its wait set
        # ("the given context is not valid") or to take a message. That is the same clean stop.
        if not stop_signals and (node is None or node.context.ok()):
            raise
    finally:
        _tear_down(node, on_shutdown, previous)
    # A node that stopped itself on an error (recorder_node on a full disk) sets exit_status.
    return int(getattr(node, "exit_status", 0))


def _init_rclpy(argv: list[str], param_defaults: dict[str, str], stop_signals: list[int]) -> int | None:
    """rclpy.init with our parameter defaults; an exit status where the node must not start, else None."""
    try:
        rclpy.init(args=ros_args_with_defaults(argv, param_defaults))
    except (RCLError, UnknownROSArgsError) as exc:  # e.g. a malformed `--ros-args -p name:=value`
        print(f"error: bad ROS arguments: {exc} (see --help)", file=sys.stderr)
        return 2
    if stop_signals:  # stopped before rclpy's handlers were in place: nothing started, nothing to clean
        rclpy.try_shutdown()
        return 0
    return None


def _tear_down(node: Node | None, on_shutdown: Callable[[Node], None] | None, previous: dict) -> None:
    """rclpy's signal thread shuts the contexts down and triggers the executors' guard conditions; the spin
    can end (on the noted signal) before that thread is done, and the teardown frees what it touches.
    Uninstalling rclpy's handlers joins the thread first (a likely cause of sim_node exiting -11 once on an
    ordinary SIGINT, on a loaded machine). Python's handler stays: a second Ctrl-C is still only noted."""
    uninstall_signal_handlers()
    if node is not None:
        if on_shutdown is not None:
            on_shutdown(node)  # a second Ctrl-C is only noted: it cannot cut a bag's close short
        node.destroy_node()
    rclpy.try_shutdown()
    for sig, handler in previous.items():
        signal.signal(sig, handler)
