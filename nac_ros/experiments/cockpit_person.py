"""The person-like driver at the keys of the browser cockpit: a recording made the way a person makes one.

    nac-loop teleop                                   # sim_node (real time) + cockpit_node, prints its URL
    nac-demos --driver person --cockpit http://127.0.0.1:8765/ --transitions 1500 --out bags/person
    nac-demos --driver person --launch-cockpit --track-seed 3 --time-limit 400 --transitions 1500 --out bags/p

A real Chromium page (Debian's ``chromium``, driven by Playwright) opens the cockpit. The driver
(``sim/person.py``) reads what the page shows — ``cockpit.state.odom`` and ``cockpit.track`` — decides
once per step (each new ``episode/step`` record the page receives) and holds the keys of that decision
until the next step, with real keydown / keyup events: a steering key for as long as it steers, ↑ / ↓
for one step per press. Its set-point is what it believes it set (0 at each episode start, ±0.5 a
press), as a person's is. It presses ● record, then reset (a recording that starts from rest), drives
until the recording holds ``transitions`` steps, releases every key, presses ■ stop and moves the bag
from the cockpit's ``bag_dir`` to ``out``. With ``--launch-cockpit`` nac-demos starts teleop's two nodes
itself (``nac_ros.cli.demos.launched_cockpit``: the track, time limit and reward its own options name) and stops them
after: a recording made the way a person makes one, in one command (nac-repro's cockpit bags). Slips are the driver's own; the cockpit records no
``mistake`` flags (a person's recording has none).
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path

from tqdm import tqdm

from sim import actions
from sim.person import PersonDriver
from sim.track import Track

# headless, and nothing off this machine (background networking, updates and sync would try to leave it)
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
STEER_KEYS = {0: "ArrowLeft", 2: "ArrowRight"}
THROTTLE_KEYS = {0: "ArrowUp", 2: "ArrowDown"}
POLL_S = 0.02  # how often the page's state is read (the sim steps every 0.2 s)
# sim_node publishes a step's record before the odometry after it: a decision taken on the record's arrival
# saw the car one step back and steered late (the driver oscillated and crashed in 12 of 13 episodes). It
# waits this long at most for the odometry to move past the one it last decided on.
ODOM_WAIT_S = 0.08
PERIOD_S = 0.2  # the real-time sim's control period (5 Hz)
READY = "window.cockpit && cockpit.connected && cockpit.track !== null && cockpit.state && cockpit.state.odom"
STEP = "cockpit.state && [cockpit.state.episode.episode, cockpit.state.episode.steps, cockpit.state.odom, " \
       "cockpit.state.recording, cockpit.state.episode.episodes_ended]"


class CockpitDriveError(RuntimeError):
    """The cockpit cannot be driven (no browser, no page, watch-only, a recording that did not start)."""


def chromium_path() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        raise CockpitDriveError("driving the cockpit needs a Chromium browser: apt-get install chromium "
                                "(Debian's package; Playwright drives it, downloading none)")
    return path


class _Keys:
    """The keys held down on the page; :meth:`hold` presses and releases only what changes."""

    def __init__(self, page) -> None:
        self.page, self.down = page, set()

    def hold(self, keys: set[str]) -> None:
        for key in sorted(self.down - keys):
            self.page.keyboard.up(key)
        for key in sorted(keys - self.down):
            self.page.keyboard.down(key)
        self.down = set(keys)


def _wait(page, expression: str, timeout_s: float, what: str) -> None:
    try:
        page.wait_for_function(expression, timeout=timeout_s * 1000)
    except Exception as exc:  # Playwright's TimeoutError, or the page went away
        raise CockpitDriveError(f"the cockpit page: {what} did not happen within {timeout_s:.0f} s") from exc


def drive_cockpit(url: str, out: Path, transitions: int, style: str = "normal", seed: int = 0,
                  progress: bool = True, timeout_s: float = 60.0) -> dict:
    """Record ``transitions`` steps of the person-like driver through the cockpit at ``url`` into ``out``
    (module docstring); returns what it did: the bag, steps, episodes, seconds."""
    from playwright.sync_api import sync_playwright

    browser_path = chromium_path()
    driver = PersonDriver(style, seed=seed)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=browser_path, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            try:
                page.goto(url, timeout=timeout_s * 1000)
            except Exception as exc:
                raise CockpitDriveError(f"cannot open the cockpit at {url} (is `nac-loop teleop` running?)") from exc
            _wait(page, READY, timeout_s, "connecting to the cockpit and receiving the track and odometry")
            if not page.evaluate("cockpit.hello && cockpit.hello.drive"):
                raise CockpitDriveError(f"the cockpit at {url} is watch-only (drive:=false)")
            track = Track.from_description(page.evaluate("cockpit.track"))
            return _record(page, driver, track, out, transitions, progress, timeout_s)
        finally:
            browser.close()


def _record(page, driver: PersonDriver, track: Track, out: Path, transitions: int, progress: bool,
            timeout_s: float) -> dict:
    keys = _Keys(page)
    page.click("#record")
    _wait(page, "cockpit.state.recording !== null", timeout_s, "the recording starting")
    page.click("#reset")  # from rest, at an episode's start
    bar = tqdm(total=transitions, desc="cockpit person", unit="step", disable=not progress, dynamic_ncols=True)
    seen, setpoint, episodes, steps, t0, recording = None, 0.0, set(), 0, time.monotonic(), None
    last_step_at = decided_at = time.monotonic()
    decided_on, arrived = None, None  # the odometry of the last decision; (step, when) a new record came
    driver.reset(None)
    ended = None  # episodes the page has seen end (a crash, the time limit, a reset)
    try:
        while steps < transitions:
            episode, n, odom, recording, ends = page.evaluate(STEP)
            now = time.monotonic()
            if ends != ended:  # an episode ended: the sim starts the next one at rest, set-point 0
                if ended is not None:
                    driver.reset(None)
                    setpoint = 0.0
                ended = ends
            if (episode, n) == seen or episode is None:
                # the real-time sim does not step while the car stands still and nobody accelerates: a
                # person waiting there still acts as time goes by, once a period
                if not (abs(odom["speed"]) < actions.STILL_SPEED and now - decided_at >= PERIOD_S):
                    if now - last_step_at > timeout_s:
                        raise CockpitDriveError(f"no step from the sim for {timeout_s:.0f} s (is sim_node running?)")
                    time.sleep(POLL_S)
                    continue
            else:
                if arrived is None or arrived[0] != (episode, n):
                    arrived = ((episode, n), now)
                if odom == decided_on and now - arrived[1] < ODOM_WAIT_S:  # the step's odometry is on its way
                    time.sleep(POLL_S)
                    continue
                episodes.add(episode)
                seen, last_step_at = (episode, n), now
                steps = recording["steps"] if recording else steps
            bar.update(steps - bar.n)
            action, _ = driver.decide(track, odom["x"], odom["y"], odom["yaw"], odom["speed"], setpoint)
            steer, throttle = actions.decompose(action)
            keys.hold({k for k in (STEER_KEYS.get(steer), THROTTLE_KEYS.get(throttle)) if k})
            setpoint = actions.next_speed_setpoint(action, setpoint)
            decided_at, decided_on = now, odom
    finally:
        bar.close()
        keys.hold(set())
    path = Path(recording["path"])
    page.click("#record")  # ■ stop
    _wait(page, "cockpit.state.recording === null", timeout_s, "the recording closing")
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(path), str(out))
    return {"bag": str(out), "steps": steps, "episodes": len(episodes), "seconds": time.monotonic() - t0}
