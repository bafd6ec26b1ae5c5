"""Speed of the track world, side by side in one run (prints figures; not a test).

    python bench/bench_sim.py [--steps 400]

Rows: TrackEnv in ``state`` and ``pixels`` mode (with the split of env time into physics,
rendering and the rest: geometry, reward, observation, Python), (a) a bare PyBullet loop that
steps and renders the same scene (same world, same substeps, same camera, no env logic), and
(b) Gymnasium's CarRacing-v3 with discrete actions. Targets: ≥ 100 pixels-env steps/s on one core,
and pixels env within 1.3× of the bare loop. Resets are timed apart from steps.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from sim import actions
from sim.bullet import p
from sim.env import CONTROL_HZ, TrackEnv


class Timer:
    """Wraps a callable and accumulates the seconds spent in it."""

    def __init__(self, fn):
        self.fn, self.seconds, self.calls = fn, 0.0, 0

    def __call__(self, *a, **k):
        t = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.seconds += time.perf_counter() - t
            self.calls += 1


def driving_actions(n: int, seed: int) -> list[int]:
    """A seeded action sequence that mostly drives forward (so episodes are not all standstill)."""
    rng = np.random.default_rng(seed)
    steer = rng.choice(3, size=n, p=[0.25, 0.5, 0.25])
    throttle = rng.choice(3, size=n, p=[0.4, 0.45, 0.15])
    return [actions.action_index(int(s), int(t)) for s, t in zip(steer, throttle)]


def bench_env(obs_mode: str, steps: int) -> dict:
    env = TrackEnv(obs_mode=obs_mode, time_limit=200)
    physics = Timer(env.world.step_physics)
    env.world.step_physics = physics  # instance attribute shadows the method: the env calls the timer
    render = Timer(env.camera.render)
    env.camera.render = render
    acts = driving_actions(steps, seed=0)
    env.reset(seed=0)
    step_s = reset_s = 0.0
    resets = 0
    for a in acts:
        t = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(a)
        step_s += time.perf_counter() - t
        if terminated or truncated:
            t = time.perf_counter()
            render_before, physics_before = render.seconds, physics.seconds
            env.reset(seed=resets + 1)
            render.seconds, physics.seconds = render_before, physics_before  # reset time, not step time
            reset_s += time.perf_counter() - t
            resets += 1
    env.close()
    return {"steps_per_s": steps / step_s, "physics": physics.seconds / step_s,
            "render": render.seconds / step_s, "reset_ms": 1e3 * reset_s / max(resets, 1), "resets": resets}


def bench_bare(steps: int, render: bool) -> float:
    """The same scene and car, stepped and rendered with raw PyBullet calls: the floor for the env."""
    env = TrackEnv(obs_mode="pixels")
    env.reset(seed=0)
    w, cam, cid = env.world, env.camera, env.world.client
    substeps = w.drive.physics_hz // CONTROL_HZ
    wheel = [1.0 / w.drive.wheel_radius] * 2  # 1 m/s straight down the start straight
    dt = 0.0
    for k in range(steps):
        if k % 30 == 29:  # back to the start line before the turn (not timed)
            w.build(*env.track.pose_at(0.0, -0.4))
        t = time.perf_counter()
        for _ in range(substeps):
            p.setJointMotorControlArray(w.car, (2, 3), p.VELOCITY_CONTROL, targetVelocities=wheel, forces=[20, 20],
                                        physicsClientId=cid)
            p.setJointMotorControlArray(w.car, (4, 6), p.POSITION_CONTROL, targetPositions=[0.0, 0.0],
                                        forces=[20, 20], physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            p.getContactPoints(bodyA=w.car, physicsClientId=cid)
        if render:
            pos, orn = p.getBasePositionAndOrientation(w.car, physicsClientId=cid)
            yaw = p.getEulerFromQuaternion(orn)[2]
            p.getCameraImage(cam.config.width, cam.config.height, cam.view_matrix(pos[0], pos[1], yaw), cam._proj,
                             shadow=0, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
                             physicsClientId=cid)
        dt += time.perf_counter() - t
    env.close()
    return steps / dt


def bench_carracing(steps: int) -> tuple[float | None, str]:
    try:
        import gymnasium as gym

        env = gym.make("CarRacing-v3", continuous=False)
    except Exception as e:  # box2d / pygame missing
        return None, f"skipped: {type(e).__name__}: {e}"
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    step_s = 0.0
    for _ in range(steps):
        a = int(rng.choice(5, p=[0.1, 0.2, 0.2, 0.4, 0.1]))
        t = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(a)
        step_s += time.perf_counter() - t
        if terminated or truncated:
            env.reset()
    env.close()
    return steps / step_s, "96×96 RGB, Box2D + pygame software render"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=400, help="control steps per measurement")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds; each row keeps its best")
    args = ap.parse_args()
    n = args.steps
    # the machine is shared: interleave the rows over several rounds and keep each row's best round
    best: dict[str, object] = {}
    for _ in range(args.rounds):
        runs = {"state": bench_env("state", n), "pixels": bench_env("pixels", n),
                "bare_render": bench_bare(n, render=True), "bare_physics": bench_bare(n, render=False)}
        for k, v in runs.items():
            rate = v["steps_per_s"] if isinstance(v, dict) else v
            old = best.get(k)
            if old is None or rate > (old["steps_per_s"] if isinstance(old, dict) else old):
                best[k] = v
    state, pixels = best["state"], best["pixels"]
    bare_render, bare_physics = best["bare_render"], best["bare_physics"]
    racing, racing_note = bench_carracing(n)
    env = TrackEnv()
    substeps = env.world.drive.physics_hz // CONTROL_HZ
    env.close()

    print(f"bench_sim: {n} control steps per row, best of {args.rounds} interleaved rounds, 1 process, "
          f"{substeps} physics substeps per 0.2 s step ({substeps * CONTROL_HZ} Hz), 84×84 mono8 ER_TINY_RENDERER")
    print(f"{'what':<44} {'steps/s':>9} {'physics':>8} {'render':>8} {'rest':>6}")
    for name, r in (("TrackEnv state", state), ("TrackEnv pixels", pixels)):
        rest = 1 - r["physics"] - r["render"]
        print(f"{name:<44} {r['steps_per_s']:9.1f} {r['physics']:8.0%} {r['render']:8.0%} {rest:6.0%}"
              f"   (reset {r['reset_ms']:.0f} ms, {r['resets']} resets)")
    print(f"{'(a) bare PyBullet loop, step + render':<44} {bare_render:9.1f}")
    print(f"{'(a) bare PyBullet loop, step only':<44} {bare_physics:9.1f}")
    if racing is None:
        print(f"{'(b) CarRacing-v3 discrete':<44} {'-':>9}   {racing_note}")
    else:
        print(f"{'(b) CarRacing-v3 discrete':<44} {racing:9.1f}   ({racing_note})")
    print(f"time per step, env / bare loop: pixels {bare_render / pixels['steps_per_s']:.2f}× (target ≤ 1.3×), "
          f"state {bare_physics / state['steps_per_s']:.2f}×; "
          f"pixels env = {pixels['steps_per_s']:.0f} steps/s (target ≥ 100)"
          + (f"; pixels env / CarRacing-v3 = {pixels['steps_per_s'] / racing:.2f}×" if racing else ""))


if __name__ == "__main__":
    main()
