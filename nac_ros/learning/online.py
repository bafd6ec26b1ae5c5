"""Fine-tuning from a stream of messages (policy_node ``learn:=true``): Alg. 1's online phase where the
environment is somewhere else, e.g. sim_node or a robot on the ROS graph.

:class:`OnlineLearner` wraps a :class:`~nac_ros.learning.learner.Learner` resumed from a nac-train run
and is fed what the graph carries, one message at a time, with no rclpy here:

* ``observe(stamp, obs)`` — every observation (a camera frame, or for state policies the odometry pose
  ``(x, y, yaw, speed)``), also those nobody acts on (the one after an episode's last step: a
  truncated transition bootstraps from it);
* ``record(step_record)`` — every ``episode/step`` record (nac_ros/bags/schema.py): action, reward,
  ``terminated`` / ``truncated`` and the stamps of the observations before and after the step;
* ``act(obs)`` — the action to take now, sampled from the method's exploration policy (π_Q for NAC) by
  a copy of the network that the updates refresh after every step's updates.

A record and the observation at its ``next_obs_stamp_ns`` make one transition, stored in the learner's
replay exactly as ``Learner._fit_online_single`` stores an in-process step (``start_episode`` at step 0,
``add`` after), counted as one environment step, and paid for with the same update credit
(``Learner._learn``: ``updates_per_step`` updates once ``learning_starts`` transitions are stored; the
same loss, learning-rate schedule and target updates). State observations are rebuilt from odometry
the way the bag reader does (``sim.observation.state_observation`` with the speed set-point of the
command before: 0 at an episode's start, ``clip(linear_x)`` after a step), so a run's experience is the
same whether it comes from a bag or from the graph. A record whose step is not the successor of the
last stored one (this node started mid-episode, or an observation was lost) starts a new piece of the
episode at its next observation, as the replay's ``start_episode`` allows.

Updates run in a worker thread of their own, so acting never waits for an update: the transition of
step t is learned from while the environment performs step t + 1. Acting waits only when the worker
falls more than ``max_lag`` steps behind (in lock-step this keeps the schedule of the in-process loop
within ``max_lag`` steps; a real-time environment never waits for a fast enough learner). So that the
updates do not slow acting down either: the worker runs at a lower CPU priority (``LEARNER_NICE``;
the acting thread and the sim come first), the interpreter switches threads every 0.5 ms instead of
5 ms (an observation that arrives during an update gets the GIL sooner), and acting uses one of two
copies of the network, the worker writing the other and swapping them, so acting never waits for a
copy of the weights.

Checkpoints are the learner's own (``Learner.save_checkpoint``: ``checkpoint.pt`` + ``replay-*.npz`` +
``policy.pt``, atomic) into the learning run's folder: at the first episode end after every
``checkpoint_interval`` environment steps (as in-process), when the budget ``online_steps`` is reached,
and on :meth:`close` (Ctrl-C). :func:`open_online_learner` resumes that folder when it holds a
checkpoint, and otherwise starts it as a copy of the nac-train run's checkpoint; ``nac-train --resume``
can continue the same folder in-process.
"""
from __future__ import annotations

import copy
import os
import queue
import shutil
import sys
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from nac_ros.learning import checkpoint as ckpt
from nac_ros.learning.config import FRAME_NETWORKS
from nac_ros.learning.learner import Learner, replay_file_of
from nac_ros.learning.policy import FrameStacker
from sim import actions
from sim.episode import replaced_action
from sim.observation import state_observation

MAX_WAITING_OBS = 64  # observations kept for records still to come (lock-step needs two)
MAX_WAITING_RECORDS = 16  # records whose next observation has not come; the oldest is given up beyond
LEARNER_NICE = 5  # the worker thread's niceness above the process's (Linux: per thread)
SWITCH_INTERVAL_S = 0.0005  # sys.setswitchinterval while the worker runs (Python's default: 5 ms)


class _NoBar:
    """What Learner._learn / _after_env_steps report progress to when no terminal shows it."""

    def set_postfix(self, **_) -> None:
        pass

    def update(self, _=1) -> None:
        pass


def observation_space(net_kwargs: dict) -> gym.Space:
    """The space of one observation of the network a checkpoint describes (frames uint8, state float32)."""
    shape = tuple(net_kwargs["obs_shape"])
    if net_kwargs["network"] in FRAME_NETWORKS:
        return gym.spaces.Box(0, 255, shape=shape, dtype=np.uint8)
    if net_kwargs["network"] == "mlp":
        return gym.spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)
    raise ValueError(f"a {net_kwargs['network']!r} network cannot drive the car (needs one of {(*FRAME_NETWORKS, 'mlp')})")


def _run_folder(source: Path) -> Path:
    """The nac-train run folder a ``policy.pt`` / ``checkpoint.pt`` path (or the folder itself) names."""
    return source if source.is_dir() else source.parent


def start_run(source: str | Path, learn_dir: str | Path, learn_steps: int = 0) -> tuple[Learner, str]:
    """(the learner of the run in ``learn_dir``, "resumed" or "started from ..."): resumed from its
    checkpoint if it has one, else started there from the nac-train run ``source`` names (its
    ``checkpoint.pt``, + replay file, + metrics, are copied, so the nac-train run stays as it was).
    ``learn_steps`` > 0 sets the budget to that many environment steps beyond where the run stands: a
    new run's source, or a resumed run's own last checkpoint (so a node restarted with learn_steps
    learns that much more each time); 0 keeps the run's ``online_steps`` (a new run: the source's
    fine-tuning schedule; a resumed one: its own budget). The same start serves the in-process
    comparison (bench/bench_learn_ros.py: ``fit_online`` on it). Raises :class:`~nac_ros.learning.checkpoint.CheckpointError` or ValueError, one line."""
    out = Path(learn_dir)
    if learn_steps < 0:
        raise ValueError(f"learn_steps must be >= 0, got {learn_steps}")
    if not (out / "checkpoint.pt").is_file():
        run = _run_folder(Path(source))
        src = run / "checkpoint.pt"
        if not src.is_file():
            raise ckpt.CheckpointError(f"{src}: no such file (learning starts from a nac-train run's checkpoint.pt, "
                                       f"which lies beside its policy.pt)")
        if out.resolve() == run.resolve():
            raise ValueError(f"learn_dir {out} is the nac-train run itself; name a folder of its own")
        state = ckpt.load_checkpoint(src)
        replay = replay_file_of(state, run)  # confined to the run folder (a CheckpointError otherwise)
        out.mkdir(parents=True, exist_ok=True)
        if replay is not None and replay.is_file():  # a missing one is refused by Learner.resume, naming it
            shutil.copy2(replay, out / replay.name)
        for name in ("metrics.csv", "config.json"):
            if (run / name).is_file():
                shutil.copy2(run / name, out / name)
        started = f"started from {src}"
    else:
        state = ckpt.load_checkpoint(out / "checkpoint.pt")
        started = "resumed"
    budget = int(state["env_steps"]) + int(learn_steps) if learn_steps else state["config"].get("online_steps")
    if started != "resumed" or budget != state["config"].get("online_steps"):
        # the budget is part of the run's config, written atomically with the rest; a new run's first
        # write is the commit point: from here on it is a run
        state["config"] = dict(state["config"], online_steps=budget)
        ckpt.save_checkpoint(out / "checkpoint.pt", state)
    try:
        space = observation_space(state["net_kwargs"])
        n_actions = int(state["net_kwargs"]["n_actions"])
    except KeyError as exc:
        raise ckpt.CheckpointError(f"{out / 'checkpoint.pt'} lacks {exc}") from exc
    learner = Learner.resume(out, space, n_actions)
    learner.cfg = replace(learner.cfg, progress=False)
    if learner.demo_fraction > 0:
        learner.close()
        raise ValueError(f"method {learner.cfg.method!r} mixes demonstrations into its fine-tuning batches; "
                         "learning over ROS fine-tunes methods that learn from their own experience only")
    if learner.env_steps >= learner.cfg.online_steps:
        learner.close()
        raise ValueError(f"{out}: its fine-tuning budget is spent ({learner.env_steps} of online_steps "
                         f"{learner.cfg.online_steps} environment steps); set learn_steps to learn more")
    return learner, started


def open_online_learner(source: str | Path, learn_dir: str | Path, learn_steps: int = 0,
                        log: Callable[[str], None] = print, max_lag: int = 2) -> "OnlineLearner":
    """:func:`start_run`, learning from messages (policy_node learn:=true)."""
    learner, started = start_run(source, learn_dir, learn_steps)
    cfg = learner.cfg
    log(f"learning: {started} into {learner.out_dir} at env step {learner.env_steps}, update {learner.updates}; "
        f"budget online_steps {cfg.online_steps}, {cfg.method}, {cfg.updates_per_step:g} update(s) per step after "
        f"{cfg.learning_starts} transitions")
    return OnlineLearner(learner, log=log, max_lag=max_lag)


class OnlineLearner:
    """Assembles transitions from observations and step records, learns from them in a worker thread,
    and acts with a copy of the network (module docstring)."""

    def __init__(self, learner: Learner, log: Callable[[str], None] = print, max_lag: int = 2,
                 threaded: bool = True):
        if max_lag < 1:
            raise ValueError(f"max_lag must be >= 1, got {max_lag}")
        self.learner = learner
        self.log = log
        self.max_lag = int(max_lag)
        cfg = learner.cfg
        if learner.replay is None:
            from nac_ros.learning.replay import ReplayBuffer

            learner.replay = ReplayBuffer(cfg.replay_capacity, learner.obs_shape, learner.obs_dtype, learner.frame_stack)
        self.state_mode = cfg.network == "mlp"
        self.track = None  # sim.track.Track, for state observations (set_track)
        # acting: two copies of the network; acting uses `acting_net`, the worker refreshes the other
        # after each step's updates and swaps them (never the one an act is using)
        self.acting_net = copy.deepcopy(learner.q_net).eval().requires_grad_(False)
        self._spare_net = copy.deepcopy(self.acting_net)
        self._in_use = None
        self._weights = threading.Lock()
        self.act_rng = np.random.default_rng([cfg.seed, learner.env_steps, 1])
        self.stacker = FrameStacker(learner.frame_stack)
        self._started = False
        self._acted: OrderedDict[int, tuple[int, float]] = OrderedDict()  # obs stamp -> (action, mu)
        # transition assembly (on the caller's thread)
        self._obs: OrderedDict[int, object] = OrderedDict()
        self._records: deque[dict] = deque()
        self._open_stamp: int | None = None  # next-observation stamp of the last transition sent, episode open
        self.lost_records = 0
        # learning (worker thread): a queue of replay operations
        self._queue: queue.Queue = queue.Queue()
        self._sent = 0  # environment steps handed to the worker
        self._done = 0  # ... of which learned (their updates made)
        self._cond = threading.Condition()
        self._stopping = False
        self.finished = learner.env_steps >= cfg.online_steps
        self._bar = _NoBar()
        self._ep_return, self._ep_len = 0.0, 0
        self._last_ckpt = learner.env_steps
        self._t0: float | None = None
        self._s0 = learner.env_steps
        self.error: BaseException | None = None
        self._worker = threading.Thread(target=self._work, name="nac-learner", daemon=True) if threaded else None
        if self._worker is not None:
            sys.setswitchinterval(SWITCH_INTERVAL_S)
            self._worker.start()

    # ------------------------------------------------------------------ acting (caller's thread)

    def set_track(self, track) -> None:
        self.track = track

    def start_episode(self) -> None:
        """The next observation acted on is an episode's first (frames are stacked from it)."""
        self._started = False

    def act(self, obs, stamp: int | None = None) -> int:
        """The action for observation ``obs`` (the network's input: a frame or the state vector), sampled
        from the method's exploration policy. Waits while the updates lag more than ``max_lag`` steps."""
        if self.state_mode:
            obs = np.asarray(obs, dtype=np.float32)
        net_input = self.stacker.step(obs) if self._started else self.stacker.reset(obs)
        self._started = True
        with self._cond:
            while self._sent - self._done > self.max_lag and not self._stopping and self.error is None:
                self._cond.wait(0.1)
        with self._weights:
            net = self._in_use = self.acting_net
        try:
            action, mu = self.learner.act(net_input, net=net, rng=self.act_rng)
        finally:
            with self._weights:
                self._in_use = None
        if stamp is not None:
            self._acted[stamp] = (action, mu)
            while len(self._acted) > MAX_WAITING_OBS:
                self._acted.popitem(last=False)
        return action

    # ------------------------------------------------------------------ experience (caller's thread)

    def observe(self, stamp: int, obs) -> None:
        """An observation at ``stamp``: a frame, or for state policies the pose ``(x, y, yaw, speed)``."""
        self._obs[int(stamp)] = obs
        while len(self._obs) > MAX_WAITING_OBS:
            self._obs.popitem(last=False)
        self._assemble()

    def record(self, rec: dict) -> None:
        """A checked ``episode/step`` record (nac_ros.bags.schema.parse_step_record)."""
        self._records.append(rec)
        self._assemble()

    def restart(self) -> None:
        """The observation stream started again (a new sim): forget what waits but the newest observation
        (the new stream's first); the next piece starts fresh."""
        newest = self._obs.popitem() if self._obs else None
        self._obs.clear()
        if newest is not None:
            self._obs[newest[0]] = newest[1]
        self._records.clear()
        self._acted.clear()
        self._open_stamp = None

    def _observation(self, stamp: int, setpoint: float):
        raw = self._obs[stamp]
        if not self.state_mode:
            return raw
        x, y, yaw, speed = raw
        return state_observation(self.track, x, y, yaw, speed, setpoint)

    def _assemble(self) -> None:
        while self._records:
            rec = self._records[0]
            before, after = int(rec["obs_stamp_ns"]), int(rec["next_obs_stamp_ns"])
            step0 = int(rec["step"]) == 0
            ready = after in self._obs and (not step0 or before in self._obs)
            if ready and self.state_mode and self.track is None:
                ready = False
            if not ready:
                if len(self._records) > MAX_WAITING_RECORDS:
                    self._records.popleft()  # its observation was lost: the next record starts a new piece
                    self.lost_records += 1
                    self._open_stamp = None
                    continue
                return
            self._records.popleft()
            self._send(rec, before, after, step0)

    def _send(self, rec: dict, before: int, after: int, step0: bool) -> None:
        setpoint = actions.clamp_speed_setpoint(rec["linear_x"])  # the bag reader's rule
        next_obs = self._observation(after, setpoint)
        terminated, truncated = bool(rec.get("terminated", False)), bool(rec.get("truncated", False))
        action = int(rec["action"])
        mine = self._acted.pop(before, None)
        mu = mine[1] if mine is not None and mine[0] == action else float("nan")  # another driver's: unknown
        replaced = replaced_action(rec)  # coaching: what the policy wanted where the person drove
        if self.finished:
            return
        if self._open_stamp == before and not step0:
            self._put(("add", action, float(rec["reward"]), next_obs, terminated, truncated, mu, replaced))
        elif step0:
            self._put(("start", self._observation(before, 0.0)))
            self._put(("add", action, float(rec["reward"]), next_obs, terminated, truncated, mu, replaced))
        elif not (terminated or truncated):
            self._put(("start", next_obs))  # joined mid-episode: a piece starts at this observation
        self._open_stamp = None if terminated or truncated else after

    def _put(self, item: tuple) -> None:
        if item[0] == "add":
            with self._cond:
                self._sent += 1
        if self._worker is None:
            self._apply(item)
            with self._cond:
                self._done = self._sent
        else:
            self._queue.put(item)

    # ------------------------------------------------------------------ learning (worker thread)

    def _work(self) -> None:
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                           min(19, os.getpriority(os.PRIO_PROCESS, 0) + LEARNER_NICE))
        except (AttributeError, OSError):  # not Linux, or not allowed: the same priority as acting
            pass
        try:
            while True:
                item = self._queue.get()
                if item is None:
                    return
                self._apply(item)
                if item[0] == "add":
                    with self._cond:
                        self._done += 1
                        self._cond.notify_all()
        except BaseException as exc:  # noqa: BLE001 - reported by close() and the caller's checks
            self.error = exc
            self.log(f"learning stopped: {ckpt.one_line(exc)}")
            with self._cond:
                self._cond.notify_all()

    def _apply(self, item: tuple) -> None:
        lr = self.learner
        if self.finished:
            return
        if item[0] == "start":
            if self._ep_len:  # an episode piece that ended without its end (the replay closes it as truncated)
                self._ep_return, self._ep_len = 0.0, 0
            lr.replay.start_episode(item[1])
            return
        _, action, reward, next_obs, terminated, truncated, mu, replaced = item
        if self._t0 is None:
            self._t0, self._s0 = time.perf_counter(), lr.env_steps
        lr.replay.add(action, reward, next_obs, terminated, truncated, behaviour_prob=mu, replaced_action=replaced)
        lr.env_steps += 1
        self._ep_return += reward
        self._ep_len += 1
        lr._learn(1, None, 0, self._bar)  # the in-process loop's update credit, loss and schedule
        self._sync_weights()
        lr._after_env_steps(lr.env_steps - 1, None, self._t0, self._s0, self._bar)
        if terminated or truncated:
            lr._log_episode(self._ep_return, self._ep_len, {}, bool(terminated))
            self._ep_return, self._ep_len = 0.0, 0
            if lr.cfg.checkpoint_interval and lr.env_steps - self._last_ckpt >= lr.cfg.checkpoint_interval:
                self.save()
        if lr.env_steps >= lr.cfg.online_steps:
            self.save()
            self.finished = True
            self.log(f"learning: budget of {lr.cfg.online_steps} environment steps reached; "
                     "acting on with the final network")

    def _sync_weights(self) -> None:
        """Copy the learner's weights into the spare network and make it the acting one (skipped while an
        act still runs on the spare, the acting network before the last swap: the next step syncs)."""
        with self._weights:
            if self._in_use is self._spare_net:
                return
            spare = self._spare_net  # acting never picks the spare: it is ours until the swap
        with torch.no_grad():
            for dst, src in zip(spare.parameters(), self.learner.q_net.parameters()):
                dst.copy_(src)
        with self._weights:
            self._spare_net, self.acting_net = self.acting_net, spare

    def save(self) -> None:
        """A checkpoint of the run (call on the worker's thread, or after :meth:`close` stopped it)."""
        lr = self.learner
        lr.save_checkpoint()
        self._last_ckpt = lr.env_steps
        self.log(f"checkpoint: {lr.out_dir / 'checkpoint.pt'} at env step {lr.env_steps}, update {lr.updates}, "
                 f"{lr.episodes} episodes")

    # ------------------------------------------------------------------ state and shutdown

    @property
    def env_steps(self) -> int:
        return self.learner.env_steps

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Whether every step handed over has been learned from within ``timeout`` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._done < self._sent and self.error is None:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left if left is not None else 0.1)
        return True

    def close(self, save: bool = True) -> None:
        """Learn from what is queued, stop the worker, write the final checkpoint (Ctrl-C lands here)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._worker is not None and self._worker.is_alive():
            self._queue.put(None)
            self._worker.join()
        if save and self.error is None and not self.finished:
            self.save()
        self.learner.close()
