"""Fixtures shared by the test modules."""
import functools
import os
import shutil
import warnings
from pathlib import Path

import pytest

CHROMIUM_ARGS = ["--no-sandbox", "--headless=new", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def browser_missing() -> str | None:
    if shutil.which("chromium") is None:
        return "chromium is not installed (Debian package `chromium`; .ci/run installs it)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is not installed (requirements.txt pins it)"
    return None


@pytest.fixture(scope="module")
def browser():
    missing = browser_missing()
    if missing:
        if os.environ.get("NAC_REQUIRE_BROWSER") == "1":
            pytest.fail(f"NAC_REQUIRE_BROWSER=1 but {missing}")
        pytest.skip(missing)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        # Playwright cannot download its own browsers here: Debian's chromium, nothing off this machine.
        b = p.chromium.launch(executable_path=shutil.which("chromium"), args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def state_policy(tmp_path_factory):
    """An untrained MLP state policy (policy.pt). Sampling π_Q it drives erratically, which is all the
    tests of the loop's plumbing need."""
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.learner import Learner
    from nac_ros.learning.policy import save_policy
    from sim.env import TrackEnv

    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    env = TrackEnv(obs_mode="state")
    cfg = LearnerConfig(method="nac", network="mlp", frame_stack=1, progress=False, tensorboard=False)
    learner = Learner(cfg, env.observation_space, 9)
    save_policy(path, learner.q_net, learner.net_kwargs, cfg)
    env.close()
    return path


@pytest.fixture(autouse=True)
def ros_domain():
    """Every test's node processes get a ROS domain of their own, locked for the test's duration
    (test/rosgraph.py: lease_domain), so runs side by side never see each other's nodes."""
    import rosgraph

    lease = rosgraph.lease_domain()
    rosgraph._current = lease
    try:
        yield lease.domain_id
    finally:
        rosgraph._current = None
        # A node the test did not stop would go on publishing into whichever test leases the domain next
        # (lease_domain skips a domain in use, but a straggler can also start late): reap it, and say so.
        left = rosgraph.reap_domain(lease.domain_id)
        lease.release()
        if left:
            warnings.warn(f"the test left {len(left)} process(es) on ROS domain {lease.domain_id}, killed: {left}")


# --- tiers: `make test-fast` leaves out the tests marked graph, browser or slow -----------------------
# graph and browser are found from the code a test runs (its body, its fixtures and the module's helpers
# it calls), so a new test that starts node processes is in the right tier without anyone marking it;
# slow is marked by hand (@pytest.mark.slow) on tests that train or run experiments for many seconds.
GRAPH_CALLS = ("start_node(", "start_loop(", "nac_ros.cli.loop", '"nac-loop"', "'nac-loop'", 'BIN / "nac-loop"',
               '"-m", "nac_ros.nodes', "tmux(", "start_in_terminal(", "wait_steps(", "wait_sim_idle(", "Launcher(")
BROWSER_CALLS = ("chromium", "playwright", "open_page(")


@functools.cache
def _source(obj) -> str:
    """``obj``'s source without its docstring; once per function (inspect.getsource tokenizes the file: seconds
    over a whole collection, on every xdist worker)."""
    import inspect

    try:
        text = inspect.getsource(obj)
    except (OSError, TypeError):
        return ""
    doc = inspect.getdoc(obj) or ""
    return text.replace(doc, "") if doc else text


def _code_of(item) -> str:
    """The source a test runs: its function, its fixtures (transitively) and the module functions it calls."""
    import inspect
    import re

    source = _source
    text = source(item.function)
    for defs in getattr(item, "_fixtureinfo", None).name2fixturedefs.values() if hasattr(item, "_fixtureinfo") else ():
        for fixturedef in defs:
            text += source(fixturedef.func)
    module = item.module
    for _ in range(2):  # module helpers the test calls, and the ones they call
        for name, obj in vars(module).items():
            if inspect.isfunction(obj) and obj.__module__ == module.__name__ and re.search(rf"\b{name}\(", text):
                body = source(obj)
                if body not in text:
                    text += body
    return text


def pytest_collection_modifyitems(config, items):
    for item in items:
        code = _code_of(item)
        if any(call in code for call in BROWSER_CALLS) or "browser" in item.fixturenames:
            item.add_marker(pytest.mark.browser)
        if any(call in code for call in GRAPH_CALLS):
            item.add_marker(pytest.mark.graph)


# --- runs shared by test_hostile_runs and test_train_cli (one xdist group, so made once) --------------------
@pytest.fixture(scope="session")
def small_bag(tmp_path_factory):
    """A nac-demos bag of 150 transitions, clean and 30 % imperfect episodes."""
    from nac_ros.bags.demos import DemoConfig, record_demonstrations

    path = tmp_path_factory.mktemp("bags") / "mixed"
    record_demonstrations(path, DemoConfig(transitions=150, corrupt=(0.0, 0.3), seed=1, time_limit=60), progress=False)
    return path


@pytest.fixture(scope="session")
def finetuned_run(tmp_path_factory, small_bag):
    """A finished short nac-train run with an online replay (its checkpoint names the replay file); tests
    copy it before they break it."""
    import subprocess
    import sys

    run = tmp_path_factory.mktemp("finetuned") / "run"
    out = subprocess.run([sys.executable, "-m", "nac_ros.cli.train", "--bag", str(small_bag), "--obs", "state",
                          "--pretrain-steps", "20", "--online-steps", "30", "--eval-episodes", "1", "--out", str(run),
                          "--no-progress"], capture_output=True, text=True, timeout=600,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr[-3000:]
    assert len(list(run.glob("replay-*.npz"))) == 1
    return run
