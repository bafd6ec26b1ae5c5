"""Toy Minecraft (paper sec. 5.1, Fig. 2): a deterministic FrozenLake-style grid world.

Map text, one row per line (blank lines and lines starting with ``#`` are ignored):

  ``S`` start (exactly one)      ``G`` goal (exactly one, reward ``goal_reward``, ends the episode)
  ``.`` or ``F`` grass           ``W`` or ``H`` water (ends the episode, reward 0)
  ``+`` grass on the demonstrator's path (the learner sees it as plain grass)

Actions (``Discrete(4)``): 0 = up, 1 = down, 2 = left, 3 = right. A move off the map leaves the agent
where it is (as in FrozenLake). Observations (``Discrete(rows*cols)``): the cell index
``row * cols + col`` as a Python int. Episodes end with ``terminated`` at the goal or in water and with
``truncated`` after ``max_steps`` steps.

The default map (``sim/maps/minecraft.txt``) has a short optimal path along the bottom edge and a long
sub-optimal one around a lake, marked with ``+``; :class:`PathDemonstrator` walks the marked path (or,
on a map without ``+``, the shortest path). A map whose goal cannot be reached is a ``ValueError``.

:func:`generate_maps` draws more maps of the same kind (``nac-gridworld --generate N --seed K``): a lake
of 1-4 x 3-7 cells inside a one-cell grass ring, start and goal on opposite sides of the ring, the longer
way round demonstrated (``+``), the shorter one on the other side, grass or water margins of 0-2 cells,
flipped and transposed at random; :func:`check_generated` validates each one.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from sim.episode import Episode

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("up", "down", "left", "right")
_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))  # (d_row, d_col) per action index

MAPS_DIR = Path(__file__).resolve().parent / "maps"
DEFAULT_MAP_PATH = MAPS_DIR / "minecraft.txt"

_GRASS, _WATER, _DEMO = set(".F"), set("WH"), "+"
_ALLOWED = _GRASS | _WATER | {_DEMO, "S", "G"}


@dataclass(frozen=True)
class GridMap:
    """A parsed map. Cells are ``(row, col)``; ``index(cell) = row * cols + col``."""

    rows: int
    cols: int
    start: tuple[int, int]
    goal: tuple[int, int]
    water: frozenset[tuple[int, int]]
    demo_path_cells: frozenset[tuple[int, int]]  # cells marked '+'
    text: str

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    def index(self, cell: tuple[int, int]) -> int:
        return cell[0] * self.cols + cell[1]

    def cell(self, index: int) -> tuple[int, int]:
        if not 0 <= int(index) < self.n_cells:
            raise ValueError(f"cell index must be in 0..{self.n_cells - 1}, got {index}")
        return divmod(int(index), self.cols)

    def move(self, cell: tuple[int, int], action: int) -> tuple[int, int]:
        """The cell after ``action`` (staying put at the map's edge)."""
        if not 0 <= int(action) < 4:
            raise ValueError(f"grid-world action must be in 0..3 (up, down, left, right), got {action}")
        dr, dc = _MOVES[int(action)]
        r, c = cell[0] + dr, cell[1] + dc
        return (r, c) if 0 <= r < self.rows and 0 <= c < self.cols else cell


def parse_map(text: str, source: str = "map text") -> GridMap:
    """Parse and validate a map; ``source`` names it in error messages."""
    lines = [ln.strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise ValueError(f"{source}: the map is empty")
    cols = len(lines[0])
    for i, ln in enumerate(lines):
        if len(ln) != cols:
            raise ValueError(f"{source}: row {i} has {len(ln)} cells, row 0 has {cols}; the map must be rectangular")
        bad = set(ln) - _ALLOWED
        if bad:
            raise ValueError(f"{source}: row {i} has unknown cell characters {sorted(bad)}; allowed are S G . F W H +")
    cells = {(r, c): ch for r, ln in enumerate(lines) for c, ch in enumerate(ln)}
    starts = [p for p, ch in cells.items() if ch == "S"]
    goals = [p for p, ch in cells.items() if ch == "G"]
    if len(starts) != 1 or len(goals) != 1:
        raise ValueError(f"{source}: need exactly one start S and one goal G, found {len(starts)} S and {len(goals)} G")
    grid = GridMap(
        rows=len(lines),
        cols=cols,
        start=starts[0],
        goal=goals[0],
        water=frozenset(p for p, ch in cells.items() if ch in _WATER),
        demo_path_cells=frozenset(p for p, ch in cells.items() if ch == _DEMO),
        text="\n".join(lines),
    )
    if shortest_path(grid) is None:
        raise ValueError(f"{source}: there is no path from the start S to the goal G that avoids water")
    if grid.demo_path_cells and shortest_path(grid, grid.demo_path_cells) is None:
        raise ValueError(f"{source}: the '+' cells do not form a path from S to G")
    return grid


def load_map(path: str | Path) -> GridMap:
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"map file {str(p)!r} does not exist")
    return parse_map(p.read_text(), source=f"map file {str(p)!r}")


def default_map() -> GridMap:
    return load_map(DEFAULT_MAP_PATH)


def shortest_path(grid: GridMap, only_cells: frozenset | None = None,
                  start: tuple[int, int] | None = None) -> list[tuple[int, int]] | None:
    """Breadth-first shortest cell path start → goal avoiding water (through ``only_cells`` if given)."""
    src = grid.start if start is None else start
    allowed = None if only_cells is None else set(only_cells) | {src, grid.goal}
    return _bfs(grid, src, {grid.goal}, allowed)


def _bfs(grid: GridMap, src: tuple[int, int], targets: set, allowed: set | None = None) -> list[tuple[int, int]] | None:
    """Shortest water-free cell path from ``src`` to the nearest cell of ``targets``, within ``allowed``
    if given (``[src]`` if ``src`` is a target)."""
    parent: dict = {src: None}
    queue = deque([src])
    while queue:
        cell = queue.popleft()
        if cell in targets:
            path = [cell]
            while parent[path[-1]] is not None:
                path.append(parent[path[-1]])
            return path[::-1]
        for a in range(4):
            nxt = grid.move(cell, a)
            if nxt in parent or nxt in grid.water or (allowed is not None and nxt not in allowed):
                continue
            parent[nxt] = cell
            queue.append(nxt)
    return None


def path_actions(grid: GridMap, path: list[tuple[int, int]]) -> list[int]:
    """The actions that walk ``path`` (consecutive cells must be neighbours)."""
    actions = []
    for here, there in zip(path[:-1], path[1:]):
        matches = [a for a in range(4) if grid.move(here, a) == there and here != there]
        if not matches:
            raise ValueError(f"cells {here} and {there} of the path are not neighbours")
        actions.append(matches[0])
    return actions


class GridWorldEnv(gym.Env):
    """The grid world as a Gymnasium env (see the module docstring for map, actions and episode ends)."""

    metadata = {"render_modes": ["ansi"]}

    def __init__(self, grid: GridMap | str | None = None, goal_reward: float = 1.0, max_steps: int = 50,
                 render_mode: str | None = None):
        if grid is None:
            grid = default_map()
        elif isinstance(grid, str):
            grid = parse_map(grid)
        if not isinstance(grid, GridMap):
            raise ValueError(f"grid must be a GridMap, map text or None, got {type(grid).__name__}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if not np.isfinite(goal_reward):
            raise ValueError(f"goal_reward must be finite, got {goal_reward}")
        if render_mode not in (None, "ansi"):
            raise ValueError(f"render_mode must be None or 'ansi', got {render_mode!r}")
        self.grid = grid
        self.goal_reward = float(goal_reward)
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Discrete(grid.n_cells)
        self.action_space = gym.spaces.Discrete(4)
        self._cell = grid.start
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)  # the world is deterministic; the seed only seeds action_space sampling
        if seed is not None:
            self.action_space.seed(seed)
        self._cell = self.grid.start
        self._steps = 0
        return self.grid.index(self._cell), {"cell": self._cell}

    def step(self, action):
        if not self.action_space.contains(int(action)):
            raise ValueError(f"grid-world action must be in 0..3 (up, down, left, right), got {action}")
        self._cell = self.grid.move(self._cell, int(action))
        self._steps += 1
        at_goal = self._cell == self.grid.goal
        terminated = at_goal or self._cell in self.grid.water
        truncated = not terminated and self._steps >= self.max_steps
        reward = self.goal_reward if at_goal else 0.0
        info = {"cell": self._cell, "success": at_goal}
        return self.grid.index(self._cell), reward, terminated, truncated, info

    def render(self):
        rows = [list(ln) for ln in self.grid.text.splitlines()]
        r, c = self._cell
        rows[r][c] = "A"
        return "\n".join("".join(row) for row in rows)


class PathDemonstrator:
    """Walks the '+'-marked path (the default map's long path), or the shortest path on an unmarked map.

    ``noise`` (an imperfect demonstrator, as in the paper's sec. 5.6) is the probability of a uniformly
    random action instead. From a cell off the path it walks back to the nearest path cell (the goal
    counts as one), so noise never demonstrates a different route. ``action_probs`` is the exact mu.
    """

    def __init__(self, grid: GridMap, noise: float = 0.0):
        if not 0.0 <= noise <= 1.0:
            raise ValueError(f"noise must be in [0, 1], got {noise}")
        self.grid = grid
        self.noise = float(noise)
        self.path = shortest_path(grid, grid.demo_path_cells or None)
        self._action_at = dict(zip((grid.index(p) for p in self.path[:-1]), path_actions(grid, self.path)))

    def _intended(self, obs: int) -> int:
        obs = int(obs)
        if obs not in self._action_at:
            back = _path_to_any(self.grid, self.grid.cell(obs), set(self.path))
            if back is None or len(back) < 2:
                raise ValueError(f"no way back to the demonstrator's path from cell index {obs}")
            self._action_at[obs] = path_actions(self.grid, back)[0]
        return self._action_at[obs]

    def action_probs(self, obs: int) -> np.ndarray:
        probs = np.full(4, self.noise / 4)
        probs[self._intended(obs)] += 1.0 - self.noise
        return probs

    def act(self, obs: int, rng: np.random.Generator | None = None) -> int:
        if self.noise > 0.0:
            if rng is None:
                raise ValueError("a noisy PathDemonstrator needs an rng to act")
            return int(rng.choice(4, p=self.action_probs(obs)))
        return self._intended(obs)


def _path_to_any(grid: GridMap, src: tuple[int, int], targets: set) -> list[tuple[int, int]] | None:
    """Breadth-first shortest water-free path from ``src`` to the nearest other cell in ``targets``."""
    others = set(targets) - {src}
    return _bfs(grid, src, others) if others else None


def record_demonstrations(env: GridWorldEnv, demonstrator: PathDemonstrator, n_episodes: int,
                          seed: int = 0) -> list[Episode]:
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=seed + i)
        observations, actions, rewards, probs = [obs], [], [], []
        while True:
            a = demonstrator.act(obs, rng)
            probs.append(demonstrator.action_probs(obs)[a])
            obs, r, terminated, truncated, _ = env.step(a)
            observations.append(obs)
            actions.append(a)
            rewards.append(r)
            if terminated or truncated:
                break
        episodes.append(Episode(np.asarray(observations, np.int64), np.asarray(actions, np.int64),
                                np.asarray(rewards, np.float32), bool(terminated), bool(truncated),
                                np.asarray(probs, np.float32)))
    return episodes


# ---------------------------------------------------------------- generated maps

GENERATED_NAME = "gen{seed}_{index:03d}.txt"


@dataclass(frozen=True)
class MapSpec:
    """What the generator drew for one map (before its random flips and transposition).

    A lake of ``lake_rows`` x ``lake_cols`` water cells with a one-cell grass ring around it; the start on
    the ring's left column ``start_offset`` rows below the ring's top row, the goal on its right column
    ``goal_offset`` rows below it. Going round the lake over the top and over the bottom are the map's two
    routes; the longer one is marked ``+`` (demonstrated). ``margins`` (top, bottom, left, right) is how many
    rows / columns lie outside the ring on each side and ``margin_fill`` what they are: ``.`` grass (more room
    to wander) or ``W`` water (a step off the ring ends the episode); a side with margin 0 is the map's edge.
    """

    lake_rows: int
    lake_cols: int
    start_offset: int
    goal_offset: int
    margins: tuple[int, int, int, int]
    margin_fill: str
    flip_rows: bool
    flip_cols: bool
    transpose: bool

    @property
    def route_lengths(self) -> tuple[int, int]:
        """(over the top, over the bottom) in steps."""
        across = self.lake_cols + 1
        return (self.start_offset + across + self.goal_offset,
                2 * (self.lake_rows + 1) - self.start_offset - self.goal_offset + across)


def draw_map_spec(rng: np.random.Generator) -> MapSpec:
    """One random :class:`MapSpec`: lakes of 1-4 x 3-7 cells, start and goal anywhere on the ring's left /
    right column except where both routes have the same length, margins of 0-2 cells on each side."""
    while True:
        rows, cols = int(rng.integers(1, 5)), int(rng.integers(3, 8))
        s, g = int(rng.integers(0, rows + 2)), int(rng.integers(0, rows + 2))
        if s + g != rows + 1:  # otherwise both routes are equally long
            break
    margins = tuple(int(m) for m in rng.choice(3, size=4, p=(0.5, 0.3, 0.2)))
    fill = str(rng.choice([".", "W"]))
    flips = rng.random(3) < 0.5
    return MapSpec(rows, cols, s, g, margins, fill, bool(flips[0]), bool(flips[1]), bool(flips[2]))


def render_map_spec(spec: MapSpec) -> str:
    """The map text of ``spec`` (one row per line, no comments)."""
    top, bottom, left, right = spec.margins
    ring_rows, ring_cols = spec.lake_rows + 2, spec.lake_cols + 2
    n_rows, n_cols = top + ring_rows + bottom, left + ring_cols + right
    cells = np.full((n_rows, n_cols), spec.margin_fill)
    r0, c0 = top, left  # the ring's top-left cell
    cells[r0:r0 + ring_rows, c0:c0 + ring_cols] = "."
    cells[r0 + 1:r0 + ring_rows - 1, c0 + 1:c0 + ring_cols - 1] = "W"
    start, goal = (r0 + spec.start_offset, c0), (r0 + spec.goal_offset, c0 + ring_cols - 1)
    over_top, over_bottom = spec.route_lengths
    demo_row = r0 if over_top > over_bottom else r0 + ring_rows - 1  # the longer route's corridor
    rs, rg = sorted((start[0], demo_row)), sorted((goal[0], demo_row))
    cells[rs[0]:rs[1] + 1, start[1]] = "+"
    cells[rg[0]:rg[1] + 1, goal[1]] = "+"
    cells[demo_row, start[1]:goal[1] + 1] = "+"
    cells[start], cells[goal] = "S", "G"
    if spec.flip_rows:
        cells = cells[::-1]
    if spec.flip_cols:
        cells = cells[:, ::-1]
    if spec.transpose:
        cells = cells.T
    return "\n".join("".join(row) for row in cells)


def check_generated(grid: GridMap, source: str = "generated map") -> tuple[int, int]:
    """A generated map's promises (``ValueError`` if one fails): a ``+`` route that the demonstrator walks,
    strictly longer than the shortest route, and a shortest route that uses no ``+`` cell (two separate
    routes, as in the paper's Fig. 2). Returns (shortest, demonstrated) lengths in steps."""
    if not grid.demo_path_cells:
        raise ValueError(f"{source}: no '+' (demonstrated) route")
    short, demo = shortest_path(grid), PathDemonstrator(grid).path
    if set(demo[1:-1]) != set(grid.demo_path_cells):
        raise ValueError(f"{source}: the demonstrator does not walk every '+' cell")
    if len(demo) <= len(short):
        raise ValueError(f"{source}: the demonstrated route ({len(demo) - 1} steps) is not longer than the "
                         f"shortest one ({len(short) - 1})")
    if set(short) & grid.demo_path_cells:
        raise ValueError(f"{source}: the shortest route uses '+' cells")
    return len(short) - 1, len(demo) - 1


@dataclass(frozen=True)
class GeneratedMap:
    name: str  # file name, e.g. gen0_003.txt
    text: str  # the map file's text: a comment saying how it was made, then the map
    grid: GridMap
    spec: MapSpec


def generate_maps(n: int, seed: int) -> list[GeneratedMap]:
    """``n`` validated maps: map ``i`` of generator seed ``seed`` is drawn from ``default_rng([seed, i])``,
    so it is the same whatever ``n`` is. Each text starts with a comment naming the map and its two routes."""
    if n < 1:
        raise ValueError(f"the number of maps must be >= 1, got {n}")
    if seed < 0:
        raise ValueError(f"the generator seed must be >= 0, got {seed}")
    out = []
    for i in range(n):
        spec = draw_map_spec(np.random.default_rng([seed, i]))
        name = GENERATED_NAME.format(seed=seed, index=i)
        grid = parse_map(render_map_spec(spec), source=name)
        short, demo = check_generated(grid, name)
        text = (f"# {name}: map {i} of nac-gridworld --generate N --seed {seed}\n"
                f"# lake {spec.lake_rows}x{spec.lake_cols}; shortest route {short} steps, "
                f"demonstrated route ('+') {demo} steps\n{grid.text}\n")
        out.append(GeneratedMap(name, text, grid, spec))
    return out


def write_maps(maps: list[GeneratedMap], out_dir: str | Path) -> list[Path]:
    """Write generated maps as map files (the format :func:`load_map` reads); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for m in maps:
        path = out / m.name
        path.write_text(m.text)
        paths.append(path)
    return paths
