"""The one learner for every method (paper Alg. 1): ``fit`` pretrains k updates on demonstrations,
``fit_online`` then acts in a Gymnasium env and keeps learning with the same loss.

    for t in 1, 2, ...:
        if t <= k: batch <- demonstrations D
        else:      act (pi_Q sample, or epsilon-greedy for Q methods), store in M; batch <- M (+ D for DQfD)
        theta <- theta - lr(t) * clip(grad loss(batch), 10)
        if t mod T == 0: theta' <- theta

Run directory layout (``out_dir``): ``config.json``, ``metrics.csv``, ``tb/`` (TensorBoard),
``checkpoint.pt`` (+ ``replay-<env step>.npz`` once finetuning started, the replay that checkpoint goes
with) and ``policy.pt`` (network only).
Checkpoints are written atomically every ``checkpoint_interval`` updates while pretraining and at the
first episode end after every ``checkpoint_interval`` env steps while finetuning, and at the end of each
phase; :meth:`Learner.resume` continues a run from its last checkpoint. A checkpoint and its replay
file carry one random token (``replay_token``), checked on resume: a replay of another run or of
another checkpoint is refused whatever its name and slot count (checkpoints from before the token:
name and slot count alone). The replay file a checkpoint names is confined to its folder
(:func:`replay_file_of`).
"""
from __future__ import annotations

import copy
import secrets
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from nac_ros.learning import checkpoint as ckpt
from nac_ros.learning import targets
from nac_ros.learning.augment import shift_batch
from nac_ros.learning.batch import Batch, SequenceBatch
from nac_ros.learning.config import FRAME_NETWORKS, LearnerConfig, config_from_dict
from nac_ros.learning.evaluate import EvalResult, evaluate
from nac_ros.learning.losses import method_spec
from nac_ros.learning.nets import q_network_from_kwargs
from nac_ros.learning.policy import CHECKPOINT_FORMAT, FrameStacker, obs_tensor, save_policy
from nac_ros.learning.replay import ReplayBuffer
from nac_ros.learning.runlog import RunLogger, truncate_csv
from sim.env import episode_seed


def obs_spec(space: gym.Space) -> tuple[tuple, np.dtype, int | None]:
    """(obs_shape, obs_dtype, n_states) of one observation as the env returns it."""
    if isinstance(space, gym.spaces.Discrete):
        return (), np.dtype(np.int64), int(space.n)
    if isinstance(space, gym.spaces.Box):
        return tuple(space.shape), np.dtype(space.dtype), None
    raise ValueError(f"observation space must be Discrete or Box, got {space}")


def replay_file_name(env_steps: int) -> str:
    """The online replay's file for a checkpoint at ``env_steps``: a new name per checkpoint, so a crash
    while writing leaves the previous checkpoint with its own replay."""
    return f"replay-{env_steps:010d}.npz"


# The names replay_file_name gives (and replay.npz, of runs from before the pairing): the only files a
# checkpoint may name (ckpt.run_file)
REPLAY_FILE_PATTERN = r"replay-[0-9]{10,19}\.npz|replay\.npz"


def replay_file_of(state: dict, run: Path) -> Path | None:
    """The replay file the checkpoint ``state`` of the run folder ``run`` goes with (None: it has none),
    confined to that folder: a checkpoint naming ``../../etc/hostname`` is a CheckpointError."""
    if not state.get("has_replay") and not state.get("replay_file"):
        return None
    return ckpt.run_file(run, state.get("replay_file") or "replay.npz", "replay file", REPLAY_FILE_PATTERN)


class Learner:
    def __init__(self, cfg: LearnerConfig, observation_space: gym.Space, n_actions: int,
                 out_dir: str | Path | None = None):
        cfg.validate()
        self.cfg = cfg
        self.method = method_spec(cfg.method)
        self.obs_shape, self.obs_dtype, self.n_states = obs_spec(observation_space)
        self.n_actions = int(n_actions)
        self.device = torch.device(cfg.device)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        # A small MLP's update is fastest on one thread; more only contend with the envs and other runs
        # (measured in bench/bench_finetune.py). Process-wide: torch has no per-network setting.
        torch.set_num_threads(cfg.cpu_threads)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        frame_stack = (cfg.frame_stack if cfg.network in FRAME_NETWORKS else
                       cfg.state_history if cfg.network == "mlp" else 1)
        self.frame_stack = frame_stack
        self.net_kwargs = dict(network=cfg.network, obs_shape=list(self.obs_shape), n_actions=self.n_actions,
                               n_states=self.n_states, frame_stack=frame_stack, mlp_hidden=list(cfg.mlp_hidden))
        self.q_net = q_network_from_kwargs(self.net_kwargs).to(self.device)
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        params = self.q_net.parameters()
        if cfg.optimizer == "sgd":
            self.optimizer = torch.optim.SGD(params, lr=cfg.lr_start)
        else:
            self.optimizer = torch.optim.Adam(params, lr=cfg.lr_start)
        n_step = self.method.n_step
        self.n_step = int(getattr(cfg, n_step)) if isinstance(n_step, str) else int(n_step)
        self.demo_fraction = (self.method.demo_fraction_online if cfg.demo_fraction_online is None
                              else cfg.demo_fraction_online)
        # counters (all in the checkpoint)
        self.updates = 0
        self.env_steps = 0
        self.episodes = 0  # online episodes finished
        self.episodes_started = 0  # online episodes begun (the next one's reset seed)
        self.update_credit = 0.0  # updates owed to environment steps (cfg.updates_per_step)
        self.replay: ReplayBuffer | None = None  # online replay M, created by fit_online
        self.demos: ReplayBuffer | None = None  # demonstrations D, handed over by fit
        # A caller that evaluates the end policy itself (nac-train's final evaluation) sets this: the
        # curve's last point is then that evaluation (log_evaluation), not a second one of the same policy.
        self.end_evaluation_follows = False
        self.end_evaluation_skipped: str | None = None  # the phase whose last point the final evaluation is
        self.logger = RunLogger(self.out_dir, cfg.tensorboard)
        if self.out_dir is not None:
            cfg.save_json(self.out_dir / "config.json")

    # ------------------------------------------------------------------ one update

    def learning_rate(self, update: int) -> float:
        """Paper: linear from lr_start to lr_end over the first tenth of training, then constant."""
        anneal = self.cfg.lr_anneal_fraction * self.cfg.total_updates
        if anneal <= 0 or update >= anneal:
            return self.cfg.lr_end
        return self.cfg.lr_start + (update / anneal) * (self.cfg.lr_end - self.cfg.lr_start)

    def update(self, batch: Batch | SequenceBatch, online: bool) -> dict[str, float]:
        loss_fn = self.method.online_loss if online else self.method.pretrain_loss
        lr = self.learning_rate(self.updates)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        if self.cfg.augment == "shift" and isinstance(batch, Batch):  # DrQ (nac_ros/learning/augment.py)
            batch = shift_batch(batch, self.cfg.augment_pad, self.rng)
        terms = loss_fn(batch.to(self.device), self.q_net, self.target_net, self.cfg)
        self.optimizer.zero_grad(set_to_none=True)
        terms["loss"].backward()
        grad_norm = nn.utils.clip_grad_norm_(self.q_net.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self.updates += 1
        if self.cfg.target_tau > 0:  # Polyak averaging after every update
            with torch.no_grad():
                for target, online in zip(self.target_net.parameters(), self.q_net.parameters()):
                    target.lerp_(online, self.cfg.target_tau)
        elif self.updates % self.cfg.target_update_interval == 0:
            self.target_net.load_state_dict(self.q_net.state_dict())
        out = {k: float(v.detach()) for k, v in terms.items()}
        out["grad_norm"] = float(grad_norm)
        out["learning_rate"] = lr
        return out

    def _sample(self, buffer: ReplayBuffer, n: int) -> Batch | SequenceBatch:
        if self.method.sequences:
            return buffer.sample_sequences(n, self.cfg.pcl_rollout, self.rng)
        return buffer.sample(n, self.rng, n_step=self.n_step, gamma=self.cfg.gamma)

    def _log_terms(self, phase: str, terms: dict[str, float]) -> None:
        for k, v in terms.items():
            name = f"charts/{k}" if k == "learning_rate" else f"losses/{k}"
            self.logger.log(phase, self.updates, self.env_steps, name, v)

    def _evaluate(self, env, phase: str) -> float:
        res = evaluate(self.q_net, env, self.cfg.eval_episodes, seed=10_000 + self.cfg.seed,
                       frame_stack=self.frame_stack, max_steps=self.cfg.eval_max_steps, device=self.device)
        self.log_evaluation(res, phase)
        return res.mean_return

    def log_evaluation(self, res: EvalResult, phase: str) -> None:
        """A greedy evaluation's figures in the logs at this update and env step (one line with progress)."""
        self.logger.log(phase, self.updates, self.env_steps, "charts/eval_return", res.mean_return)
        if res.returns and len(res.returns) > 1:
            self.logger.log(phase, self.updates, self.env_steps, "charts/eval_return_ci95", res.ci95_return)
        self.logger.log(phase, self.updates, self.env_steps, "charts/eval_length", res.mean_length)
        self.logger.log(phase, self.updates, self.env_steps, "charts/eval_crash_share", res.crash_share)
        if self.cfg.progress:  # a line per evaluation as it happens, above the progress bar
            tqdm.write(f"evaluation ({phase}, update {self.updates}, env step {self.env_steps}): {res.line()}")
        if res.successes:
            self.logger.log(phase, self.updates, self.env_steps, "charts/eval_success", res.success_rate)

    # ------------------------------------------------------------------ phase 1: demonstrations

    def fit(self, demos: ReplayBuffer, eval_env=None) -> None:
        """Pretrain until ``cfg.pretrain_updates`` updates on the demo buffer (continues a resumed run)."""
        self._check_buffer(demos, "demos")
        self.demos = demos
        cfg = self.cfg
        todo = cfg.pretrain_updates - self.updates
        if todo <= 0:
            return
        bar = tqdm(total=cfg.pretrain_updates, initial=self.updates, desc=f"{cfg.method} pretrain", unit="upd",
                   disable=not cfg.progress, dynamic_ncols=True)
        t0, u0 = time.perf_counter(), self.updates
        while self.updates < cfg.pretrain_updates:
            terms = self.update(self._sample(demos, cfg.batch_size), online=False)
            bar.update(1)
            if self.updates % cfg.log_interval == 0:
                self._log_terms("pretrain", terms)
                sps = (self.updates - u0) / max(time.perf_counter() - t0, 1e-9)
                self.logger.log("pretrain", self.updates, self.env_steps, "charts/updates_per_second", sps)
                bar.set_postfix(loss=f"{terms['loss']:.4g}")
            if eval_env is not None and cfg.eval_interval and self.updates % cfg.eval_interval == 0 \
                    and not self._final_is_this_point():
                bar.set_postfix(eval_return=f"{self._evaluate(eval_env, 'pretrain'):.3g}")
            if cfg.checkpoint_interval and self.updates % cfg.checkpoint_interval == 0:
                self.save_checkpoint()
        if eval_env is not None and cfg.eval_interval and self.updates % cfg.eval_interval != 0 \
                and not self._final_is_this_point():
            self._evaluate(eval_env, "pretrain")  # the curve always has the point where fine-tuning starts
        bar.close()
        self.save_checkpoint()

    def _final_is_this_point(self) -> bool:
        """At the end of pretraining with no fine-tuning to follow, the caller's final evaluation is the curve's
        point after the demonstrations (end_evaluation_follows): the same policy is not evaluated twice."""
        if self.end_evaluation_follows and self.cfg.online_steps == 0 and self.updates >= self.cfg.pretrain_updates:
            self.end_evaluation_skipped = "pretrain"
            return True
        return False

    # ------------------------------------------------------------------ phase 2: environment

    def act(self, state: np.ndarray, explore: bool = True, net: nn.Module | None = None,
            rng: np.random.Generator | None = None) -> tuple[int, float]:
        """(action, behaviour probability mu(a|s)) under the method's exploration policy; ``net`` and
        ``rng`` default to the learner's own (nac_ros/learning/online.py acts with a copy of the network
        and a generator of its own while the updates run in another thread)."""
        net = self.q_net if net is None else net
        rng = self.rng if rng is None else rng
        with torch.no_grad():
            q = net(obs_tensor(state, self.device))[0].double().cpu()
        greedy = int(q.argmax())
        if not explore:
            return greedy, 1.0
        if self.method.exploration == "softmax":
            probs = targets.soft_policy(q, self.cfg.alpha).numpy()
            probs = probs / probs.sum()
            a = int(rng.choice(self.n_actions, p=probs))
            return a, float(probs[a])
        eps = self.cfg.epsilon
        a = int(rng.integers(self.n_actions)) if rng.random() < eps else greedy
        return a, float(eps / self.n_actions + (1.0 - eps) * (a == greedy))

    def act_batch(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`act` for a batch of states (one per vector env), in one forward pass."""
        with torch.no_grad():
            q = self.q_net(obs_tensor(states, self.device, batched=True)).double().cpu()
        actions, probs = np.empty(len(q), dtype=np.int64), np.empty(len(q))
        for i, qi in enumerate(q):
            greedy = int(qi.argmax())
            if self.method.exploration == "softmax":
                p = targets.soft_policy(qi, self.cfg.alpha).numpy()
                p = p / p.sum()
                actions[i] = int(self.rng.choice(self.n_actions, p=p))
                probs[i] = p[actions[i]]
            else:
                eps = self.cfg.epsilon
                actions[i] = int(self.rng.integers(self.n_actions)) if self.rng.random() < eps else greedy
                probs[i] = eps / self.n_actions + (1.0 - eps) * (actions[i] == greedy)
        return actions, probs

    def _learn(self, env_steps: int, demos: ReplayBuffer | None, n_demo: int, bar) -> None:
        """The updates ``env_steps`` new environment steps pay for (``cfg.updates_per_step`` each, the
        fraction carried over), once the replay holds ``learning_starts`` transitions."""
        cfg = self.cfg
        if len(self.replay) < max(cfg.learning_starts, 1):
            return
        self.update_credit += env_steps * cfg.updates_per_step
        while self.update_credit >= 1.0:
            self.update_credit -= 1.0
            n_own = cfg.batch_size - n_demo
            parts = [self._sample(self.replay, n_own)] if n_own > 0 else []
            if n_demo > 0:
                parts.append(self._sample_demo(demos, n_demo))
            batch = parts[0] if len(parts) == 1 else type(parts[0]).cat(parts)
            terms = self.update(batch, online=True)
            if self.updates % cfg.log_interval == 0:
                self._log_terms("online", terms)
                bar.set_postfix(loss=f"{terms['loss']:.4g}")

    def _log_episode(self, ep_return: float, ep_len: int, info: dict, terminated: bool = False) -> None:
        self.episodes += 1
        self.logger.log("online", self.updates, self.env_steps, "charts/episodic_return", ep_return)
        self.logger.log("online", self.updates, self.env_steps, "charts/episodic_length", ep_len)
        # crashes while learning (the coaching study counts them): the episode ended in a true terminal
        self.logger.log("online", self.updates, self.env_steps, "charts/episodic_crash", float(terminated))
        if "success" in info:
            self.logger.log("online", self.updates, self.env_steps, "charts/episodic_success", float(info["success"]))

    def fit_online(self, env: gym.Env | gym.vector.VectorEnv, eval_env=None, demos: ReplayBuffer | None = None) -> None:
        """Act and learn until ``cfg.online_steps`` env steps (continues a resumed run). ``env`` is one
        environment, or a vector of them (:func:`nac_ros.learning.vector.make_vector_env`) stepping in
        parallel processes while the updates run; ``eval_env`` likewise."""
        cfg = self.cfg
        demos = demos if demos is not None else self.demos
        n_demo = int(round(self.demo_fraction * cfg.batch_size))
        if n_demo > 0:
            self._check_buffer(demos, "demos (this method mixes them into finetuning batches)")
        if self.replay is None:
            self.replay = ReplayBuffer(cfg.replay_capacity, self.obs_shape, self.obs_dtype, self.frame_stack)
        if self.env_steps >= cfg.online_steps:
            return
        bar = tqdm(total=cfg.online_steps, initial=self.env_steps, desc=f"{cfg.method} online", unit="step",
                   disable=not cfg.progress, dynamic_ncols=True)
        if isinstance(env, gym.vector.VectorEnv):
            self._fit_online_vector(env, eval_env, demos, n_demo, bar)
        else:
            self._fit_online_single(env, eval_env, demos, n_demo, bar)
        bar.close()
        self.save_checkpoint()

    def _fit_online_single(self, env: gym.Env, eval_env, demos, n_demo: int, bar) -> None:
        cfg = self.cfg
        stacker = FrameStacker(self.frame_stack)
        t0, s0 = time.perf_counter(), self.env_steps
        last_ckpt = self.env_steps
        while self.env_steps < cfg.online_steps:
            obs, _ = env.reset(seed=episode_seed(cfg.seed, self.episodes))
            self.episodes_started = self.episodes + 1
            self.replay.start_episode(obs)
            state = stacker.reset(obs)
            ep_return, ep_len, done = 0.0, 0, False
            while not done and self.env_steps < cfg.online_steps:
                action, mu = self.act(state)
                obs, reward, terminated, truncated, info = env.step(action)
                self.replay.add(action, reward, obs, terminated, truncated, behaviour_prob=mu)
                state = stacker.step(obs)
                self.env_steps += 1
                ep_return += float(reward)
                ep_len += 1
                done = terminated or truncated
                bar.update(1)
                self._learn(1, demos, n_demo, bar)
                self._after_env_steps(self.env_steps - 1, eval_env, t0, s0, bar)
            self._log_episode(ep_return, ep_len, info, bool(terminated) and done)
            if cfg.checkpoint_interval and self.env_steps - last_ckpt >= cfg.checkpoint_interval:
                self.save_checkpoint()
                last_ckpt = self.env_steps

    def _after_env_steps(self, before: int, eval_env, t0: float, s0: int, bar) -> None:
        """SPS logging and greedy evaluations whose interval was crossed going from ``before`` env steps."""
        cfg = self.cfg
        now = self.env_steps
        if now // cfg.log_interval != before // cfg.log_interval:
            sps = (now - s0) / max(time.perf_counter() - t0, 1e-9)
            self.logger.log("online", self.updates, now, "charts/SPS", sps)
        if eval_env is not None and cfg.eval_interval and now // cfg.eval_interval != before // cfg.eval_interval:
            if self.end_evaluation_follows and now >= cfg.online_steps:
                self.end_evaluation_skipped = "online"  # the final evaluation is this point of the curve
                return
            bar.set_postfix(eval_return=f"{self._evaluate(eval_env, 'online'):.3g}")

    # Steps a vector env's running episode gathers before they go into the replay as an open-ended piece
    # (the replay holds one episode stream; an episode goes in when it ends or every this many steps, so
    # its steps wait at most that long to be learned from). A piece's last step bootstraps like a
    # truncation; with stacked frames its first stack repeats its first frame, as at an episode start.
    VECTOR_FLUSH_STEPS = 100

    def _fit_online_vector(self, venv: gym.vector.VectorEnv, eval_env, demos, n_demo: int, bar) -> None:
        """Alg. 1 with ``venv.num_envs`` environments: act on all of them at once, let them step in their
        processes while the updates run, and store each one's episode in the replay when it ends.

        Episode k (in the order episodes start) resets with :func:`episode_seed` (seed, k), as in the
        single-env loop. A resumed run starts fresh episodes: the steps of episodes still running at the
        checkpoint are not in it (fewer than ``VECTOR_FLUSH_STEPS`` per env)."""
        cfg = self.cfg
        n = venv.num_envs
        t0, s0 = time.perf_counter(), self.env_steps
        last_ckpt = self.env_steps

        def new_seeds(mask: np.ndarray) -> list[int | None]:
            seeds: list[int | None] = []
            for m in mask:
                seeds.append(episode_seed(cfg.seed, self.episodes_started) if m else None)
                self.episodes_started += int(m)
            return seeds

        obs, _ = venv.reset(seed=new_seeds(np.ones(n, dtype=bool)))
        run = _RunningEpisodes(self.frame_stack, obs)
        while self.env_steps < cfg.online_steps:
            actions, mus = self.act_batch(run.states)
            venv.step_async(actions)
            self._learn(n, demos, n_demo, bar)  # while the environments step
            obs, rewards, terminated, truncated, infos = venv.step_wait()
            before = self.env_steps
            self.env_steps += n
            bar.update(n)
            done = np.logical_or(terminated, truncated)
            for i in range(n):
                piece = run.record(i, obs[i], int(actions[i]), float(rewards[i]), float(mus[i]))
                if done[i]:
                    self.replay.add_episode(piece["obs"], piece["act"], piece["rew"], bool(terminated[i]),
                                            bool(truncated[i]), piece["mu"])
                    self._log_episode(float(run.returns[i]), int(run.lengths[i]), {}, bool(terminated[i]))
                    continue
                if len(piece["act"]) >= self.VECTOR_FLUSH_STEPS:
                    self.replay.add_episode(piece["obs"], piece["act"], piece["rew"], False, False, piece["mu"])
                    run.pieces[i] = _new_piece(obs[i])
                run.states[i] = run.stackers[i].step(obs[i])
            if done.any():
                reset_obs, _ = venv.reset(seed=new_seeds(done), options={"reset_mask": done})
                for i in np.flatnonzero(done):
                    run.restart(i, reset_obs[i])
            self._after_env_steps(before, eval_env, t0, s0, bar)
            if cfg.checkpoint_interval and self.env_steps - last_ckpt >= cfg.checkpoint_interval:
                self.save_checkpoint()
                last_ckpt = self.env_steps

    def _sample_demo(self, demos: ReplayBuffer, n: int):
        if self.method.sequences:
            return demos.sample_sequences(n, self.cfg.pcl_rollout, self.rng, is_demo=True)
        return demos.sample(n, self.rng, n_step=self.n_step, gamma=self.cfg.gamma, is_demo=True)

    def _check_buffer(self, buf, name: str) -> None:
        if buf is None or len(buf) == 0:
            raise ValueError(f"{name}: need a non-empty ReplayBuffer")
        if tuple(buf.obs_shape) != tuple(self.obs_shape):
            raise ValueError(f"{name}: buffer obs_shape {buf.obs_shape} does not match the env's {self.obs_shape}")
        if buf.frame_stack != self.frame_stack:
            raise ValueError(f"{name}: buffer frame_stack {buf.frame_stack} != the network's {self.frame_stack}")

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.cfg.to_dict(),
            "net_kwargs": self.net_kwargs,
            "q_net": self.q_net.state_dict(),
            "target_net": self.target_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "episodes_started": self.episodes_started,
            "update_credit": self.update_credit,
            "has_replay": self.replay is not None,
            # the replay file this checkpoint goes with, and how many slots it had then (see save_checkpoint)
            "replay_file": None if self.replay is None else replay_file_name(self.env_steps),
            "replay_next_pos": None if self.replay is None else self.replay.next_position,
            "rng": ckpt.rng_state(self.rng),
        }

    def save_checkpoint(self) -> None:
        if self.out_dir is None:
            return
        self.logger.flush()
        state = self.state_dict()
        if self.replay is not None:  # written first, under a name of its own: the old pair stays whole
            # one token in both files ties the pair by content: a replay of another run (or of another
            # checkpoint of this one) is refused on resume, whatever its name and slot count
            state["replay_token"] = secrets.token_hex(16)
            self.replay.save(self.out_dir / state["replay_file"], token=state["replay_token"])
        ckpt.save_checkpoint(self.out_dir / "checkpoint.pt", state)  # the commit point of the pair
        for old in self.out_dir.glob("replay*.npz"):
            if old.name != state["replay_file"]:
                old.unlink()
        save_policy(self.out_dir / "policy.pt", self.q_net, self.net_kwargs, self.cfg)

    @classmethod
    def resume(cls, out_dir: str | Path, observation_space: gym.Space, n_actions: int) -> "Learner":
        """Continue the run in ``out_dir`` from its checkpoint; then call ``fit`` / ``fit_online`` again.

        The CSV rows logged after the checkpoint are dropped (they are redone). Wall-clock figures
        (``wall_time``, SPS, updates/s) and TensorBoard files (the redone points are appended) differ
        from an uninterrupted run; every learned number is identical. Any problem with the checkpoint
        or its replay file is a :class:`~nac_ros.learning.checkpoint.CheckpointError` naming the file.
        """
        out = Path(out_dir)
        path = out / "checkpoint.pt"
        state = ckpt.load_checkpoint(path)
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ckpt.CheckpointError(f"checkpoint {path} has format {state.get('format')}, "
                                       f"expected {CHECKPOINT_FORMAT}")
        try:
            self = cls._from_state(state, out, observation_space, n_actions)
        except ckpt.CheckpointError:
            raise
        except KeyError as exc:
            raise ckpt.CheckpointError(f"checkpoint {path} lacks {exc}") from exc
        except (ValueError, TypeError, RuntimeError) as exc:  # a config, shape or state that does not fit
            raise ckpt.CheckpointError(f"checkpoint {path} cannot be resumed: {ckpt.one_line(exc)}") from exc
        return self

    @classmethod
    def _from_state(cls, state: dict, out: Path, observation_space: gym.Space, n_actions: int) -> "Learner":
        replay = None
        if state["has_replay"]:
            replay_path = replay_file_of(state, out)
            replay = ReplayBuffer.load(replay_path, capacity=state["config"].get("replay_capacity"))
            token = state.get("replay_token")  # None: a run from before the tokens (matched by slot count alone)
            if token is not None and replay.pair_token != token:
                raise ckpt.CheckpointError(f"replay file {replay_path} does not belong to {out / 'checkpoint.pt'}: "
                                           f"it was written with another checkpoint (another run's, or another "
                                           f"step's of this one)")
            expected = state.get("replay_next_pos")
            if expected is not None and replay.next_position != expected:
                raise ckpt.CheckpointError(f"replay file {replay_path} does not belong to {out / 'checkpoint.pt'} "
                                           f"({replay.next_position} slots written, the checkpoint says {expected})")
        truncate_csv(out / "metrics.csv", state["updates"], state["env_steps"])
        self = cls(config_from_dict(state["config"]), observation_space, n_actions, out_dir=out)
        self.q_net.load_state_dict(state["q_net"])
        self.target_net.load_state_dict(state["target_net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates, self.env_steps, self.episodes = state["updates"], state["env_steps"], state["episodes"]
        self.episodes_started = int(state.get("episodes_started", self.episodes))
        self.update_credit = float(state.get("update_credit", 0.0))
        self.replay = replay
        ckpt.set_rng_state(self.rng, state["rng"])
        return self

    def close(self) -> None:
        self.logger.close()


def _new_piece(obs) -> dict[str, list]:
    return {"obs": [obs], "act": [], "rew": [], "mu": []}


class _RunningEpisodes:
    """Each vector env's running episode: the piece not yet in the replay, its frame stack, return, length."""

    def __init__(self, frame_stack: int, obs: np.ndarray):
        n = len(obs)
        self.stackers = [FrameStacker(frame_stack) for _ in range(n)]
        self.pieces = [_new_piece(obs[i]) for i in range(n)]
        self.states = np.stack([self.stackers[i].reset(obs[i]) for i in range(n)])
        self.returns, self.lengths = np.zeros(n), np.zeros(n, dtype=np.int64)

    def record(self, i: int, obs, action: int, reward: float, mu: float) -> dict[str, list]:
        piece = self.pieces[i]
        piece["obs"].append(obs)
        piece["act"].append(action)
        piece["rew"].append(reward)
        piece["mu"].append(mu)
        self.returns[i] += reward
        self.lengths[i] += 1
        return piece

    def restart(self, i: int, reset_obs) -> None:
        self.pieces[i] = _new_piece(reset_obs)
        self.states[i] = self.stackers[i].reset(reset_obs)
        self.returns[i], self.lengths[i] = 0.0, 0
