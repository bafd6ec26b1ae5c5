"""The paper's experiments (sec. 5) as a grid of cells, each one ``nac-demos`` or ``nac-train`` command.

A *bag* is a demonstration set made by ``nac-demos``; a *cell* is one ``nac-train`` run (method, bag,
reward, seed, budget). An *experiment* groups cells under *conditions* (e.g. 30 % imperfect) and is what
a figure and a table show. Identical cells shared by two experiments (the expert bag's NAC run is both
"baselines" and "imperfect 0 %") run once. The budgets live in one place, :data:`PRESETS`.

The demonstration bags are fixed per preset (seed 0), as in the paper where one set of demonstrations
is used by every method and seed; the cell seed varies the network initialisation, the batches, the
exploration and the evaluation episodes.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

# Which methods each experiment compares (the paper's figures).
DEMO_METHODS = ("nac", "nac_is", "dqfd", "dqn", "soft_q", "bc", "pcl", "pcl_r")  # Fig. 3
SCRATCH_METHODS = ("dqn", "soft_q", "pcl_r")  # Fig. 3: "Q / soft-Q / PCL-R w/o demo"
IMPERFECT_LEVELS = (0.0, 0.3, 0.5, 0.8)  # Fig. 5 left + appendix
SUPERVISED_COMPARISON = ("nac", "dqfd", "bc")  # Fig. 5 and appendix: NAC against the imitation-based methods
WIDE_COMPARISON = ("nac", "dqfd", "bc", "dqn", "soft_q", "pcl")  # Fig. 4 right (human) and Fig. 6 (speed^2)
# d3rlpy's methods as peers (an optional extra; nac-d3rlpy), offline: in the baselines and imperfect
# experiments, on state observations, when d3rlpy is installed (build_grid's ``peers``).
PEER_METHODS = ("d3rlpy_cql", "d3rlpy_bc")
EXPERIMENTS = ("baselines", "imperfect", "amount", "reward", "human", "minecraft", "estimators")
# Studies of our own, run on request (--experiments driving), not part of the paper's grid: hours of cells.
STUDIES = ("driving", "driving_judge", "camera", "coaching")  # coaching: chains of runs (experiments/coaching_study.py)

# The estimator study (docs/LEARNING.md): NAC after the demonstrations with one change each from the paper's
# literal form (eq. 8-11 as written: one-sample V̂, 1-step Q̂, actor scale 1, hard target copies every T,
# alpha 0.1 on the raw reward), beside soft Q (NAC minus its one term) and BC. name -> (method, --set items).
ESTIMATOR_VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "paper": ("nac", ("nac_v_hat=one_sample", "nac_n_step=1", "nac_actor_scale=one", "target_tau=0", "alpha=0.1")),
    "target_soft": ("nac", ("nac_v_hat=target_soft",)),
    "mix_half": ("nac", ("nac_v_hat=mix", "nac_v_hat_mix=0.5")),  # half of each: added after the first study
    "n_step_10": ("nac", ("nac_v_hat=one_sample", "nac_n_step=10")),
    "inv_alpha": ("nac", ("nac_v_hat=one_sample", "nac_actor_scale=inv_alpha")),
    "polyak": ("nac", ("nac_v_hat=one_sample", "target_tau=0.005")),
    "alpha_1": ("nac", ("nac_v_hat=one_sample", "alpha=1.0")),  # = the reward scaled by 1/10 against alpha 0.1
    "importance": ("nac_is", ("nac_v_hat=one_sample",)),
    "soft_q": ("soft_q", ()),
    "bc": ("bc", ()),
}
# The driving study (docs/LEARNING.md, "The driving study"): what the whole run (estimator, demonstrations
# kept while fine-tuning, update ratio, targets, what the state carries) does to NAC after the demonstrations
# and after fine-tuning, one change at a time from the default. Chosen on DRIVING_CHOICE bags and seeds; the
# choice is then judged on DRIVING_JUDGE bags and seeds, which nothing is chosen on. name -> (method, --set items).
DRIVING_VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "default": ("nac", ()),
    "mix": ("nac", ("nac_v_hat=mix",)),
    "demos_25": ("nac", ("demo_fraction_online=0.25",)),  # a DQfD-like share of demonstrations kept
    "demos_50": ("nac", ("demo_fraction_online=0.5",)),  # RLPD's half-and-half (Ball et al. 2023)
    "utd_2": ("nac", ("updates_per_step=2",)),
    "n_step_10": ("nac", ("nac_n_step=10",)),
    "polyak": ("nac", ("target_tau=0.005",)),
    "history_3": ("nac", ("state_history=3",)),  # the last 3 states: joined once the state could carry them
    "bc": ("bc", ()),  # the imitation reference
    # the kept changes together, as the report's verdict printed them once the single changes were in
    # (2026-12-22: mix, demos_25, demos_50, utd_2 and polyak kept; demos_25's share, the better final score)
    "combined": ("nac", ("nac_v_hat=mix", "demo_fraction_online=0.25", "updates_per_step=2", "target_tau=0.005")),
}
DRIVING_CHOICE_SEEDS = (100, 101, 102)  # learner seeds; demonstrations of seed 1 on the default track (0)
DRIVING_JUDGE_SEEDS = (300, 301, 302, 303, 304)  # learner seeds; demonstrations of seed 7 on track 3
# The judgement's methods (+ d3rlpy's CQL where installed): the chosen default, the paper's literal NAC
# whatever the default becomes (the estimator study's `paper` items, no demonstrations in fine-tuning batches
# and one update per step as in Alg. 1, one state vector) and BC.
DRIVING_JUDGE_VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "default": ("nac", ()),
    "paper": ("nac", (*ESTIMATOR_VARIANTS["paper"][1], "demo_fraction_online=0", "updates_per_step=1",
                      "state_history=1")),
    "bc": ("bc", ()),
}
# The judgement and the camera study evaluate at every other of the preset's points (quick: 5000 steps): the
# targets need the return after the demonstrations, at 10 000, 15 000 and 20 000 steps; evaluating changes no
# learning (test_learner.py), and it was over half of a cell's time once policies drove whole episodes.
STUDY_EVAL_EVERY = 2
# The camera study (docs/LEARNING.md, "The camera study"): the pixels preset's encoder and augmentation, on the
# driving study's choice bags read as camera frames. name -> (method, --set items).
CAMERA_VARIANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "nature": ("nac", ("network=cnn",)),  # the paper's Nature CNN: the pixels preset today
    "nature_shift": ("nac", ("network=cnn", "augment=shift")),  # DrQ's random shift (Kostrikov et al. 2020)
    "small": ("nac", ("network=cnn_small",)),
    "small_shift": ("nac", ("network=cnn_small", "augment=shift")),
}
PERSON_TIME_LIMIT = 400  # steps per episode of a person-like recording (a person resets after ~80 s)
PERSON_SHARE = 0.5  # a person-like recording holds half the preset's demonstrations: 1500 steps, ~5 minutes at 5 Hz
ESTIMATOR_LEVELS = (0.0, 0.3, 0.5)  # demonstrations: expert, 30 % and 50 % imperfect
ESTIMATOR_SEED_BASE = 100  # study seeds 100, 101, ... and demonstrations of seed 1: apart from the grid's


@dataclass(frozen=True)
class ReproPreset:
    """Every budget of one reproduction preset."""

    name: str
    obs: str  # "state" (MLP) or "pixels" (Nature CNN on 4 stacked 84x84 frames)
    train_preset: str  # nac-train --preset that supplies the network and optimiser settings
    seeds: int  # cell seeds 0..seeds-1
    pretrain_updates: int  # k: updates on the demonstrations
    online_steps: int  # environment steps of fine-tuning
    eval_interval: int  # updates / environment steps between greedy evaluations (the learning curves)
    eval_episodes: int
    demo_transitions: int  # the demonstration set of every experiment but "amount"
    amounts: tuple[int, int, int]  # "amount": the paper's 10k / 150k / 300k, scaled
    time_limit: int  # steps per episode, in the demonstrations and in the environment
    gridworld_seeds: int  # toy Minecraft: seeds per generated map
    study_seeds: int = 3  # the estimator study: seeds per (variant, demonstrations)
    gridworld_maps: int = 20  # toy Minecraft: generated maps (nac-gridworld --generate N --seed gridworld_map_seed)
    gridworld_map_seed: int = 0
    note: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    # state observations: the whole grid in about an hour on 2 CPU cores
    "quick": ReproPreset("quick", obs="state", train_preset="quick", seeds=5, pretrain_updates=5000,
                         online_steps=20_000, eval_interval=2500, eval_episodes=20, demo_transitions=3000,
                         amounts=(300, 1500, 3000), time_limit=200, gridworld_seeds=3,
                         gridworld_maps=20, note="state observations (MLP), CPU budgets"),
    # the camera: CPU budgets scaled to ~20 CNN updates/s; meant for a subset (--experiments/--conditions)
    "pixels": ReproPreset("pixels", obs="pixels", train_preset="quick", seeds=3, pretrain_updates=3000,
                          online_steps=1000, eval_interval=1000, eval_episodes=3, demo_transitions=3000,
                          amounts=(300, 1500, 3000), time_limit=200, gridworld_seeds=3,
                          gridworld_maps=20, note="84x84 camera (Nature CNN), scaled CPU budgets"),
    # the paper's hyperparameters and data sizes (300k demonstrations, 10k/150k/300k): for GPU machines
    "paper": ReproPreset("paper", obs="pixels", train_preset="paper", seeds=5, pretrain_updates=100_000,
                         online_steps=1_000_000, eval_interval=10_000, eval_episodes=10,
                         demo_transitions=300_000, amounts=(10_000, 150_000, 300_000), time_limit=1000,
                         gridworld_seeds=5, gridworld_maps=50,
                         note="the paper's hyperparameters; days per cell on a CPU"),
}


@dataclass(frozen=True)
class BagSpec:
    """One ``nac-demos`` demonstration set."""

    name: str
    corrupt: float = 0.0  # share of the demonstrator's worst action ("imperfect demonstrations")
    style: str = "expert"  # or "human-like"
    transitions: int = 3000
    time_limit: int = 200
    seed: int = 0
    driver: str = "scripted"  # or "person": the keyboard driver (sim/person.py), in its person_style
    person_style: str = "normal"
    track_seed: int = 0
    cockpit: bool = False  # person: recorded through the browser cockpit (nac-demos --launch-cockpit), in real time

    def command(self, out: Path) -> list[str]:
        who = (["--driver", "person", "--person-style", self.person_style] if self.driver == "person" else
               ["--corrupt", str(self.corrupt), "--style", self.style])
        who += ["--launch-cockpit"] if self.cockpit else []
        track = ["--track-seed", str(self.track_seed)] if self.track_seed else []
        return ["nac-demos", "--out", str(out), *who, *track, "--transitions", str(self.transitions),
                "--time-limit", str(self.time_limit), "--seed", str(self.seed), "--no-progress"]


@dataclass(frozen=True)
class Cell:
    """One ``nac-train`` run."""

    method: str
    bag: str  # BagSpec.name
    seed: int
    obs: str
    reward: str = "bag"  # "bag", or recomputed: "lane" / "speed2"
    from_scratch: bool = False  # no demonstrations: the bag only gives the track
    train_preset: str = "quick"
    pretrain_updates: int = 0
    online_steps: int = 0
    eval_interval: int = 0
    eval_episodes: int = 0
    variant: str = ""  # a named set of config overrides (the estimator study), part of id and label
    overrides: tuple[str, ...] = ()  # nac-train --set FIELD=VALUE items

    @property
    def id(self) -> str:
        reward = "" if self.reward == "bag" else f"-{self.reward}"
        scratch = "-scratch" if self.from_scratch else ""
        variant = f"-{self.variant}" if self.variant and self.variant != self.method else ""
        return f"{self.bag}{reward}-{self.method}{variant}{scratch}-s{self.seed}"

    @property
    def label(self) -> str:
        """The method as the figures name it."""
        if self.method in PEER_METHODS:
            return f"{self.method} (offline)"
        if self.variant:
            return self.method if self.variant == self.method else f"{self.method} [{self.variant}]"
        return f"{self.method} (no demos)" if self.from_scratch else self.method

    def argv(self, root: Path) -> list[str]:
        """The command, for a run folder ``root`` (bags in root/bags, this cell in root/cells/<id>)."""
        return self.command(root / "bags" / self.bag, root / "cells" / self.id)

    def command(self, bag_dir: Path, out: Path) -> list[str]:
        if self.method in PEER_METHODS:  # d3rlpy: offline, after the demonstrations only
            return ["nac-d3rlpy", "--bag", str(bag_dir), "--algo", self.method, "--obs", self.obs, "--preset",
                    self.train_preset, "--seed", str(self.seed), "--pretrain-steps", str(self.pretrain_updates),
                    "--eval-episodes", str(self.eval_episodes), "--out", str(out), "--no-progress"]
        cmd = ["nac-train", "--bag", str(bag_dir), "--algo", self.method, "--obs", self.obs,
               "--reward", self.reward, "--preset", self.train_preset, "--seed", str(self.seed),
               "--online-steps", str(self.online_steps), "--eval-interval", str(self.eval_interval),
               "--eval-episodes", str(self.eval_episodes), "--out", str(out), "--no-progress"]
        cmd += [x for item in self.overrides for x in ("--set", item)]
        return cmd + (["--from-scratch"] if self.from_scratch else ["--pretrain-steps", str(self.pretrain_updates)])


@dataclass(frozen=True)
class GridworldCell:
    """The toy-Minecraft experiment: ``nac-gridworld`` on ``maps`` generated maps (generator seed
    ``map_seed``) x ``seeds`` seeds, tabular NAC and DQfD with one setting, in one run."""

    seeds: int
    maps: int = 20
    map_seed: int = 0
    id: str = "minecraft"

    def argv(self, root: Path) -> list[str]:
        return self.command(root / "cells" / self.id)

    def command(self, out: Path) -> list[str]:
        return ["nac-gridworld", "--generate", str(self.maps), "--seed", str(self.map_seed), "--seeds",
                str(self.seeds), "--jobs", "1", "--out", str(out)]


@dataclass
class Condition:
    """One panel of an experiment's figure: its cells, by method label."""

    name: str
    cells: list[Cell] = field(default_factory=list)


@dataclass
class Experiment:
    name: str
    question: str  # the paper's question it answers
    conditions: list[Condition] = field(default_factory=list)
    gridworld: GridworldCell | None = None

    @property
    def cells(self) -> list[Cell]:
        return [c for cond in self.conditions for c in cond.cells]


@dataclass
class Grid:
    preset: ReproPreset
    bags: dict[str, BagSpec]
    experiments: list[Experiment]

    @property
    def cells(self) -> list[Cell]:
        """Every distinct cell once, in a stable order."""
        return list(dict.fromkeys(c for e in self.experiments for c in e.cells))

    @property
    def gridworld(self) -> GridworldCell | None:
        return next((e.gridworld for e in self.experiments if e.gridworld is not None), None)


def _percent(p: float) -> str:
    return f"{round(p * 100)}%"


def build_grid(preset: ReproPreset, experiments: tuple[str, ...] = EXPERIMENTS, seeds: list[int] | None = None,
               methods: tuple[str, ...] | None = None, conditions: tuple[str, ...] | None = None,
               peers: bool = False) -> Grid:
    """The cells of ``experiments`` under ``preset``; ``methods`` / ``conditions`` keep only those
    (method names as in the figures, e.g. ``dqn (no demos)`` or ``dqn``; condition names such as ``30%``);
    ``peers`` adds d3rlpy's :data:`PEER_METHODS` to the baselines and imperfect experiments (state only)."""
    unknown = set(experiments) - set(EXPERIMENTS) - set(STUDIES)
    if unknown:
        raise ValueError(f"unknown experiments {sorted(unknown)}; choose from {', '.join(EXPERIMENTS + STUDIES)}")
    n_study_seeds = preset.study_seeds if seeds is None else len(seeds)  # --seeds N: N of them, from 100 on
    build = _Builder(preset, list(range(preset.seeds)) if seeds is None else list(seeds), methods, n_study_seeds,
                     PEER_METHODS if peers and preset.obs == "state" else ())
    out: list[Experiment] = []
    for name in experiments:
        if name in STUDIES:
            e = _driving(name, build, peers)
        elif name == "estimators":
            e = build.estimators()
        else:
            e = build.paper(name)
        if conditions is not None:
            e.conditions = [c for c in e.conditions if c.name in conditions]
        e.conditions = [c for c in e.conditions if c.cells]
        if e.conditions or (e.gridworld is not None and (methods is None and conditions is None)):
            out.append(e)
    used = {c.bag for e in out for c in e.cells}
    return Grid(preset, {k: v for k, v in build.bags.items() if k in used}, out)


@dataclass
class _Builder:
    """The bags and cells of one :func:`build_grid` call: each bag once, each cell filtered by ``methods``."""

    preset: ReproPreset
    seeds: list[int]
    methods: tuple[str, ...] | None
    n_study_seeds: int
    peer: tuple[str, ...]
    bags: dict[str, BagSpec] = field(default_factory=dict)

    def add_bag(self, spec: BagSpec) -> str:
        self.bags.setdefault(spec.name, spec)
        return spec.name

    def bag(self, kind: str, n: int, corrupt: float = 0.0, style: str = "expert", seed: int = 0) -> str:
        name = f"{kind}_{n}" if seed == 0 else f"{kind}_{n}_d{seed}"
        return self.add_bag(BagSpec(name, corrupt=corrupt, style=style, transitions=n,
                                    time_limit=self.preset.time_limit, seed=seed))

    def base(self, bag_name: str, reward: str = "bag", online_steps: int | None = None,
             eval_interval: int | None = None) -> Cell:
        p = self.preset
        return Cell("nac", bag_name, 0, p.obs, reward=reward, train_preset=p.train_preset,
                    pretrain_updates=p.pretrain_updates,
                    online_steps=p.online_steps if online_steps is None else online_steps,
                    eval_interval=p.eval_interval if eval_interval is None else eval_interval,
                    eval_episodes=p.eval_episodes)

    def cells(self, bag_name: str, names: tuple[str, ...], scratch: tuple[str, ...] = (),
              reward: str = "bag") -> list[Cell]:
        base = self.base(bag_name, reward)
        out = [replace(base, method=m, seed=s, online_steps=0 if m in PEER_METHODS else base.online_steps)
               for m in names for s in self.seeds]
        out += [replace(base, method=m, seed=s, from_scratch=True, pretrain_updates=0)
                for m in scratch for s in self.seeds]
        return [c for c in out if self.methods is None or c.label in self.methods or c.method in self.methods]

    def paper(self, name: str) -> Experiment:
        """One of the paper's experiments (sec. 5) by name."""
        n, peer, bag, cells = self.preset.demo_transitions, self.peer, self.bag, self.cells
        if name == "baselines":
            return Experiment(name, "(1) Can NAC benefit from both demonstrations and rewards? (paper Fig. 3)",
                              [Condition("expert demonstrations",
                                         cells(bag("expert", n), DEMO_METHODS + peer, SCRATCH_METHODS))])
        if name == "imperfect":
            return Experiment(name, "(2) Is NAC robust to ill-behaved demonstrations? (paper Fig. 5 left, appendix)",
                              [Condition(_percent(p), cells(bag("expert", n) if p == 0 else
                                                            bag(f"p{round(p * 100)}", n, p),
                                                            SUPERVISED_COMPARISON + peer)) for p in IMPERFECT_LEVELS])
        if name == "amount":
            return Experiment(name, "(3) Can NAC learn with a limited amount of demonstrations? (Fig. 5 right, "
                                    "appendix)",
                              [Condition(f"{a} transitions", cells(bag("expert", a), SUPERVISED_COMPARISON))
                               for a in self.preset.amounts])
        if name == "reward":
            return Experiment(name, "Is NAC robust to a less informative reward, speed^2? (paper Fig. 6)",
                              [Condition("speed^2 reward", cells(bag("expert", n), WIDE_COMPARISON, reward="speed2"))])
        if name == "human":
            return Experiment(name, "Diverse human-like demonstrations (paper Fig. 4 right)",
                              [Condition("human-like demonstrations",
                                         cells(bag("human", n, style="human-like"), WIDE_COMPARISON))])
        p = self.preset  # minecraft
        return Experiment(name, "Does NAC leave a sub-optimal demonstrated path? (paper sec. 5.4, on generated maps)",
                          gridworld=GridworldCell(p.gridworld_seeds, p.gridworld_maps, p.gridworld_map_seed))

    def estimators(self) -> Experiment:
        """The estimator study: every :data:`ESTIMATOR_VARIANTS` after the demonstrations, on held-out seeds."""
        n = self.preset.demo_transitions
        study_seeds = [ESTIMATOR_SEED_BASE + i for i in range(self.n_study_seeds)]

        def study(p: float) -> list[Cell]:
            b = self.bag("expert", n, seed=1) if p == 0 else self.bag(f"p{round(p * 100)}", n, p, seed=1)
            base = self.base(b, online_steps=0, eval_interval=0)
            out = [replace(base, method=m, variant=v, overrides=o, seed=s)
                   for v, (m, o) in ESTIMATOR_VARIANTS.items() for s in study_seeds]
            return [c for c in out if self.methods is None or c.label in self.methods or c.variant in self.methods]

        return Experiment("estimators", "Which V̂ and target make NAC learn from demonstrations? (the estimator "
                                        "study, docs/LEARNING.md; after the demonstrations, held-out demonstrations "
                                        "and seeds)",
                          [Condition(_percent(p), study(p)) for p in ESTIMATOR_LEVELS])


def _driving(name: str, build: _Builder, peers: bool) -> Experiment:
    """The driving study's choice grid (``driving``), its held-out judgement (``driving_judge``) or the camera
    study (``camera``: the choice bags without the 50 % one, read as camera frames): one condition per bag,
    its cells every variant x seed (docs/LEARNING.md, "The driving study", "The camera study")."""
    judge, camera, preset, methods = name == "driving_judge", name == "camera", build.preset, build.methods
    seed, track = (7, 3) if judge else (1, 0)
    n, limit = preset.demo_transitions, preset.time_limit
    specs = {"expert": BagSpec(f"drv_expert_d{seed}_t{track}", 0.0, transitions=n, time_limit=limit, seed=seed,
                               track_seed=track),
             "50%": BagSpec(f"drv_p50_d{seed}_t{track}", 0.5, transitions=n, time_limit=limit, seed=seed,
                            track_seed=track)}
    for style in ("normal", "careful", "fast") if judge else ("normal",):
        specs[f"person {style}"] = BagSpec(f"drv_person_{style}_d{seed}_t{track}", driver="person", person_style=style,
                                           transitions=round(n * PERSON_SHARE), time_limit=PERSON_TIME_LIMIT, seed=seed,
                                           track_seed=track)
    if judge:  # the headline: a person-like recording made through the cockpit, as a user makes one
        specs["person cockpit"] = BagSpec(f"drv_person_cockpit_d{seed + 1}_t{track}", driver="person", cockpit=True,
                                          transitions=round(n * PERSON_SHARE), time_limit=PERSON_TIME_LIMIT,
                                          seed=seed + 1, track_seed=track)
    if camera:
        del specs["50%"]  # two bags: a pixel cell costs ~3x a state one
    variants = CAMERA_VARIANTS if camera else DRIVING_JUDGE_VARIANTS if judge else DRIVING_VARIANTS
    seeds = DRIVING_JUDGE_SEEDS if judge else DRIVING_CHOICE_SEEDS
    conditions = []
    for label, spec in specs.items():
        base = build.base(build.add_bag(spec))
        base = replace(base, obs="pixels") if camera else base
        base = replace(base, eval_interval=base.eval_interval * STUDY_EVAL_EVERY) if judge or camera else base
        cells = [replace(base, method=m, variant=v, overrides=o, seed=s) for v, (m, o) in variants.items() for s in seeds]
        if judge and peers and preset.obs == "state":
            cells += [replace(base, method="d3rlpy_cql", seed=s, online_steps=0) for s in seeds]
        conditions.append(Condition(label, [c for c in cells if methods is None or c.label in methods
                                            or c.variant in methods]))
    question = ("Judged on bags and seeds nothing was chosen on: does the chosen default drive?" if judge else
                "Which camera encoder and augmentation should the pixels preset have? (after the demonstrations and "
                "after fine-tuning on camera frames; chosen by the rule of docs/LEARNING.md)" if camera else
                "Which whole-run settings make NAC drive what it was shown, after the demonstrations and after "
                "fine-tuning? (one change at a time from the default; chosen by the rule of docs/LEARNING.md)")
    return Experiment(name, question, conditions)
