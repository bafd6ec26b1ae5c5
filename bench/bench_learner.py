"""Learner benchmark: Nature-CNN updates/s at batch 32 on 4 stacked 84×84 frames, side by side.

* project: the real update path — a Batch sampled from nac_ros.learning.replay (frame-stacked by index), then
  nac_ros.learning.learner.Learner.update: lr schedule, the method's loss from nac_ros.learning.losses on
  nac_ros.learning.nets.NatureCNNQ, zero_grad, backward, gradient clip (cfg.grad_clip), Adam step.
* bare: a plain torch loop on a local copy of the Nature CNN doing the same forward/backward passes
  on a batch already in memory (no replay, no clip): DQN = online forward on s + target forward on s';
  NAC additionally a target forward on s (the entropy in V̂).
* d3rlpy: DiscreteCQL.update() on the same network (custom encoder factory + d3rlpy's linear head)
  and batch, and a bare loop with DiscreteCQL's passes (two online forwards on s with gradient, double-
  DQN target: online and target forward on s'), if d3rlpy is installed.

Variants run interleaved for --repeats rounds; the medians and their ratios are printed.

    python bench/bench_learner.py                    # 1 torch thread
    python bench/bench_learner.py --threads 2 --updates 20
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import io
import time
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nac_ros.learning.replay import ReplayBuffer

N_ACTIONS, K, SIZE, BATCH = 9, 4, 84, 32
# Network passes of each method's online loss, mirrored by the bare loop: dqn/soft_q/bc (finetuned
# with dqn): online s + target s'; nac/nac_is: + target s (entropy of V̂); dqfd: + target s_{t+n}.
PASSES = {"dqn": "dqn", "soft_q": "dqn", "bc": "dqn", "nac": "nac", "nac_is": "nac", "dqfd": "dqfd"}


class BareNatureCNN(nn.Module):
    """Mnih et al. 2015 Q network, written out locally so the bare loop depends on nothing of ours."""

    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(K, 32, 8, stride=4)
        self.c2 = nn.Conv2d(32, 64, 4, stride=2)
        self.c3 = nn.Conv2d(64, 64, 3, stride=1)
        self.fc = nn.Linear(64 * 7 * 7, 512)
        self.out = nn.Linear(512, N_ACTIONS)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.float() / 255.0
        x = F.relu(self.c3(F.relu(self.c2(F.relu(self.c1(x))))))
        return self.out(F.relu(self.fc(x.flatten(1))))


def filled_replay(rng: np.random.Generator, transitions: int) -> ReplayBuffer:
    buf = ReplayBuffer(transitions + transitions // 100 + 2, (SIZE, SIZE), np.uint8, frame_stack=K)
    for _ in range(max(1, transitions // 100)):
        frames = rng.integers(0, 256, size=(101, SIZE, SIZE), dtype=np.uint8)
        buf.add_episode(frames, rng.integers(0, N_ACTIONS, 100), rng.normal(size=100), True, False)
    return buf


def fixed_batch(rng: np.random.Generator) -> dict[str, torch.Tensor]:
    return {
        "obs": torch.from_numpy(rng.integers(0, 256, size=(BATCH, K, SIZE, SIZE), dtype=np.uint8)),
        "next_obs": torch.from_numpy(rng.integers(0, 256, size=(BATCH, K, SIZE, SIZE), dtype=np.uint8)),
        "action": torch.from_numpy(rng.integers(0, N_ACTIONS, BATCH)),
        "reward": torch.from_numpy(rng.normal(size=BATCH).astype(np.float32)),
        "terminated": torch.zeros(BATCH),
    }


def bare_update(passes: str, lr: float, gamma: float, alpha: float, b: dict) -> Callable[[], None]:
    """A plain torch update with the passes of `passes` in {"dqn", "nac", "dqfd", "cql"}."""
    net = BareNatureCNN()
    target = copy.deepcopy(net)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    s, s2, a, r, done = b["obs"], b["next_obs"], b["action"], b["reward"], b["terminated"]

    def step() -> None:
        q = net(s)
        q_sa = q.gather(1, a[:, None]).squeeze(1)
        with torch.no_grad():
            if passes == "cql":  # double DQN: online argmax on s', target value there
                a2 = net(s2).argmax(1, keepdim=True)
                v2 = target(s2).gather(1, a2).squeeze(1)
            else:
                q2 = target(s2)
                v2 = alpha * torch.logsumexp(q2 / alpha, 1) if passes == "nac" else q2.max(1).values
            y = r + gamma * (1 - done) * v2
        loss = 0.5 * ((q_sa - y) ** 2).mean()
        if passes == "dqfd":  # n-step target: one more target forward (on s_{t+n}; s' stands in)
            with torch.no_grad():
                yn = r + gamma * (1 - done) * target(s2).max(1).values
            margin = torch.full_like(q, 0.8).scatter(1, a[:, None], 0.0)
            loss = loss + 0.5 * ((q_sa - yn) ** 2).mean() + ((q + margin).max(1).values - q_sa).mean()
            loss = loss + 1e-5 * sum((p ** 2).sum() for p in net.parameters())  # DQfD's L2 term, as the loss does
        if passes == "nac":  # target forward on s for the entropy term of V̂
            with torch.no_grad():
                logp = torch.log_softmax(target(s) / alpha, 1)
                ent = -(logp.exp() * logp).sum(1)
            v = alpha * torch.logsumexp(q / alpha, 1)
            loss = loss + 0.5 * ((v - (y + alpha * ent)) ** 2).mean()
        if passes == "cql":  # d3rlpy recomputes Q(s) for the conservative term
            q_again = net(s)
            loss = loss + (torch.logsumexp(q_again, 1) - q_again.gather(1, a[:, None]).squeeze(1)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def project_update(method: str, replay: ReplayBuffer, rng: np.random.Generator) -> tuple[Callable[[], None], str]:
    """The project's update: replay sample → Learner.update (lr schedule, loss, backward, clip, Adam,
    target sync) when nac_ros.learning.learner is importable, else the same steps composed from nac_ros.learning.losses."""
    from nac_ros.learning.config import LearnerConfig
    from nac_ros.learning.losses import method_spec
    from nac_ros.learning.nets import NatureCNNQ

    cfg = LearnerConfig(method=method, progress=False, tensorboard=False)
    spec = method_spec(method)
    n_step = int(getattr(cfg, spec.n_step)) if isinstance(spec.n_step, str) else spec.n_step  # as Learner reads it
    try:
        import gymnasium as gym

        from nac_ros.learning.learner import Learner
    except ImportError:
        Learner = None
    if Learner is not None:
        learner = Learner(cfg, gym.spaces.Box(0, 255, (SIZE, SIZE), np.uint8), N_ACTIONS)
        return (lambda: learner.update(replay.sample(cfg.batch_size, rng, n_step=n_step, gamma=cfg.gamma),
                                       online=True)), "Learner.update"
    net = NatureCNNQ(K, N_ACTIONS, SIZE)
    target = copy.deepcopy(net)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr_start)

    def step() -> None:
        batch = replay.sample(cfg.batch_size, rng, n_step=n_step, gamma=cfg.gamma)
        loss = spec.online_loss(batch, net, target, cfg)["loss"]
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()

    return step, "losses + Adam (nac_ros.learning.learner not importable)"


def fallback_update(replay: ReplayBuffer, rng: np.random.Generator) -> Callable[[], None]:
    """Until nac_ros.learning.losses/nets exist: our replay + a plain DQN loss on the local Nature CNN."""
    net = BareNatureCNN()
    target = copy.deepcopy(net)
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)

    def step() -> None:
        b = replay.sample(BATCH, rng)
        q_sa = net(b.obs).gather(1, b.action[:, None]).squeeze(1)
        with torch.no_grad():
            y = b.reward + 0.99 * (1 - b.terminated) * target(b.next_obs).max(1).values
        loss = 0.5 * ((q_sa - y) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()

    return step


def d3rlpy_update(b: dict) -> Callable[[], None] | str:
    """DiscreteCQL.update on the Nature CNN (encoder = conv stack + 512 fc; d3rlpy adds the 9-way head)."""
    try:
        with contextlib.redirect_stderr(io.StringIO()):  # d3rlpy imports the old `gym`, which prints a banner
            import d3rlpy
        from d3rlpy.dataset import TransitionMiniBatch
        from d3rlpy.models.encoders import EncoderFactory
        from d3rlpy.optimizers import AdamFactory
        from d3rlpy.preprocessing import PixelObservationScaler
    except ImportError:
        return "skipped: d3rlpy not installed"

    class NatureEncoder(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Sequential(nn.Conv2d(K, 32, 8, 4), nn.ReLU(), nn.Conv2d(32, 64, 4, 2), nn.ReLU(),
                                      nn.Conv2d(64, 64, 3, 1), nn.ReLU(), nn.Flatten(),
                                      nn.Linear(64 * 7 * 7, 512), nn.ReLU())

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.conv(x)  # d3rlpy's PixelObservationScaler has already divided by 255

    @dataclasses.dataclass()
    class NatureEncoderFactory(EncoderFactory):
        def create(self, observation_shape):
            return NatureEncoder()

        @staticmethod
        def get_type() -> str:
            return "nature_cnn_bench"

    algo = d3rlpy.algos.DiscreteCQLConfig(
        encoder_factory=NatureEncoderFactory(), observation_scaler=PixelObservationScaler(),
        optim_factory=AdamFactory(clip_grad_norm=10.0), batch_size=BATCH, learning_rate=1e-4, gamma=0.99,
        target_update_interval=10_000, alpha=1.0,
    ).create(device="cpu:0")
    algo.create_impl((K, SIZE, SIZE), N_ACTIONS)
    f32 = lambda t: t.numpy().astype(np.float32)  # d3rlpy's mini-batch holds float32 arrays
    mb = TransitionMiniBatch(
        observations=f32(b["obs"]), actions=f32(b["action"])[:, None], rewards=f32(b["reward"])[:, None],
        next_observations=f32(b["next_obs"]), next_actions=np.zeros((BATCH, 1), np.float32),
        terminals=f32(b["terminated"])[:, None], intervals=np.ones((BATCH, 1), np.float32), transitions=[])
    return lambda: algo.update(mb)


def updates_per_s(step: Callable[[], None], n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (fixed for every variant)")
    p.add_argument("--updates", type=int, default=10, help="timed updates per variant per round")
    p.add_argument("--repeats", type=int, default=5, help="interleaved rounds (median reported)")
    p.add_argument("--methods", default="dqn,nac", help="project losses to time (comma list)")
    p.add_argument("--replay-transitions", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    replay = filled_replay(rng, args.replay_transitions)
    b = fixed_batch(rng)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, batch {BATCH}, "
          f"obs ({K}, {SIZE}, {SIZE}) uint8, {N_ACTIONS} actions")
    variants, pairs = _variants(args, replay, b, rng)
    _time_and_print(variants, pairs, args)


def _variants(args, replay, b, rng) -> tuple[dict[str, Callable[[], None]], list[tuple[str, str]]]:
    """The update steps to time (ours, bare torch, d3rlpy's where installed) and the ratios to print."""
    variants: dict[str, Callable[[], None]] = {}
    pairs: list[tuple[str, str]] = []  # (ours, reference) ratios to print
    try:
        import nac_ros.learning.losses  # noqa: F401  (the core engineer's module)
        import nac_ros.learning.nets  # noqa: F401
        have_losses = True
    except ImportError as e:
        have_losses = False
        print(f"nac_ros.learning.losses / nets not importable ({e}): timing our replay + a plain DQN loss instead")
    for method in args.methods.split(","):
        if method not in PASSES:
            raise SystemExit(f"--methods: {method!r} is not timed here; choose from {sorted(PASSES)} "
                             f"(pcl/pcl_r train on SequenceBatch, a different workload)")
        passes = PASSES[method]
        bare = f"bare torch ({passes} passes)"
        variants.setdefault(bare, bare_update(passes, 1e-4, 0.99, 0.1, b))
        if have_losses:
            variants[f"project {method}"], how = project_update(method, replay, rng)
            print(f"project {method}: replay.sample + {how}")
            pairs.append((f"project {method}", bare))
        elif "project dqn (fallback)" not in variants:
            variants["project dqn (fallback)"] = fallback_update(replay, rng)
            pairs.append(("project dqn (fallback)", "bare torch (dqn passes)"))
    d3 = d3rlpy_update(b)
    if isinstance(d3, str):
        print(f"d3rlpy DiscreteCQL: {d3}")
    else:
        import d3rlpy
        variants[f"d3rlpy {d3rlpy.__version__} DiscreteCQL"] = d3
        variants["bare torch (cql passes)"] = bare_update("cql", 1e-4, 0.99, 0.1, b)
        ref = next(k for k in variants if k.startswith("project"))
        pairs += [(f"d3rlpy {d3rlpy.__version__} DiscreteCQL", "bare torch (cql passes)"),
                  (ref, f"d3rlpy {d3rlpy.__version__} DiscreteCQL")]
    return variants, pairs


def _time_and_print(variants: dict[str, Callable[[], None]], pairs: list[tuple[str, str]], args) -> None:
    """Interleaved rounds of every variant; medians, and the paired ratios per round."""
    for step in variants.values():  # warm-up (allocator, first-call overheads)
        step()
        step()
    runs: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, step in variants.items():
            runs[name].append(updates_per_s(step, args.updates))
    med = {k: float(np.median(v)) for k, v in runs.items()}
    print(f"\nupdates/s (median of {args.repeats} interleaved rounds of {args.updates} updates)")
    for name, v in med.items():
        spread = ", ".join(f"{x:.1f}" for x in runs[name])
        print(f"  {name:34s} {v:7.2f}   [{spread}]")
    # Ratios are paired per round (both sides ran back to back, under the same machine load), then
    # the median over rounds is reported with the range: robust to load drift on a shared machine.
    print("\nratios (median of per-round ratios [min, max])")
    for ours, ref in pairs:
        per_round = np.array(runs[ours]) / np.array(runs[ref])
        target = "  (target >= 0.9)" if ref.startswith("bare") and ours.startswith("project") else ""
        print(f"  {ours} / {ref}: {np.median(per_round):.3f} "
              f"[{per_round.min():.3f}, {per_round.max():.3f}]{target}")
    if any(k.startswith("d3rlpy") for k in variants):
        print("  (DiscreteCQL does 4 network passes per update, 2 with gradient; DQN does 2, 1 with gradient)")

if __name__ == "__main__":
    main()
