"""Toy Minecraft grid world: map parsing and errors, dynamics, paths, demonstrator."""
import numpy as np
import pytest

from sim import gridworld as G


def test_default_map_paths():
    g = G.default_map()
    assert (g.rows, g.cols, g.start, g.goal) == (4, 7, (3, 0), (3, 6))
    short = G.shortest_path(g)
    assert len(short) - 1 == 6 and all(r == 3 for r, _ in short)  # straight along the bottom row
    demo = G.PathDemonstrator(g)
    assert len(demo.path) - 1 == 12  # the long way round the lake
    assert G.path_actions(g, demo.path) == [G.UP] * 3 + [G.RIGHT] * 6 + [G.DOWN] * 3


def test_dynamics_edges_water_goal_and_time_limit():
    env = G.GridWorldEnv(max_steps=5)
    obs, info = env.reset(seed=0)
    assert obs == 21 and info["cell"] == (3, 0)
    obs, r, term, trunc, _ = env.step(G.DOWN)  # off the map: stay
    assert (obs, r, term, trunc) == (21, 0.0, False, False)
    obs, r, term, trunc, _ = env.step(G.LEFT)
    assert obs == 21
    env.step(G.RIGHT)  # (3, 1)
    obs, r, term, trunc, info = env.step(G.UP)  # (2, 1) is water
    assert (obs, r, term, trunc, info["success"]) == (15, 0.0, True, False, False)
    env.reset()
    for _ in range(4):
        env.step(G.LEFT)
    *_, term, trunc, _ = env.step(G.LEFT)
    assert (term, trunc) == (False, True)  # 5 steps without an end: truncated, not terminated
    env = G.GridWorldEnv(goal_reward=2.5)
    env.reset()
    for a in [G.RIGHT] * 6:
        obs, r, term, trunc, info = env.step(a)
    assert (obs, r, term, info["success"]) == (27, 2.5, True, True)


def test_demonstrations_walk_the_long_path():
    env = G.GridWorldEnv()
    eps = G.record_demonstrations(env, G.PathDemonstrator(env.grid), 3)
    assert len(eps) == 3
    e = eps[0]
    assert len(e.observations) == len(e.actions) + 1 == 13
    assert e.terminated and not e.truncated
    assert e.rewards.sum() == 1.0 and e.rewards[-1] == 1.0
    np.testing.assert_array_equal(e.behaviour_probs, np.ones(12))
    assert e.observations.tolist() == [21, 14, 7, 0, 1, 2, 3, 4, 5, 6, 13, 20, 27]


def test_unmarked_map_demonstrator_takes_shortest_path_and_custom_map_text():
    env = G.GridWorldEnv("S.W\n..G\n")
    assert env.observation_space.n == 6 and env.action_space.n == 4
    demo = G.PathDemonstrator(env.grid)
    assert len(demo.path) - 1 == 3
    assert G.parse_map("SFH\nFFG").water == frozenset({(0, 2)})  # FrozenLake letters work too


@pytest.mark.parametrize("text,msg", [
    ("S.W\nWWG", "no path"),
    ("S..\n..", "rectangular"),
    ("S.X\n..G", "unknown cell"),
    ("S..\n.SG", "exactly one start"),
    ("S..\n...", "exactly one start S and one goal"),
    ("", "empty"),
    ("S+.\n.WG\n++W", "'\\+' cells do not form a path"),
])
def test_bad_maps_are_clear_errors(text, msg):
    with pytest.raises(ValueError, match=msg):
        G.parse_map(text)


def test_map_file_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        G.load_map(tmp_path / "nope.txt")
    p = tmp_path / "m.txt"
    p.write_text("# comment\nSWG\n")
    with pytest.raises(ValueError, match=r"m\.txt.*no path"):
        G.load_map(p)


def test_bad_actions_and_arguments():
    env = G.GridWorldEnv()
    env.reset()
    with pytest.raises(ValueError, match="action"):
        env.step(4)
    with pytest.raises(ValueError, match="max_steps"):
        G.GridWorldEnv(max_steps=0)


def test_noisy_demonstrator_mu_and_recovery_to_the_path():
    g = G.default_map()
    demo = G.PathDemonstrator(g, noise=0.4)
    probs = demo.action_probs(21)  # start: intended "up"
    np.testing.assert_allclose(probs, [0.1 + 0.6, 0.1, 0.1, 0.1])
    assert demo.action_probs(22).argmax() == G.LEFT  # off the path (bottom row): back to the start
    eps = G.record_demonstrations(G.GridWorldEnv(g), demo, 20, seed=1)
    for e in eps:
        for s, a, mu in zip(e.observations[:-1], e.actions, e.behaviour_probs):
            assert mu == pytest.approx(demo.action_probs(s)[a])
    again = G.record_demonstrations(G.GridWorldEnv(g), G.PathDemonstrator(g, noise=0.4), 20, seed=1)
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(eps, again))  # seeded
    with pytest.raises(ValueError, match="noise"):
        G.PathDemonstrator(g, noise=1.5)
    with pytest.raises(ValueError, match="rng"):
        demo.act(21)


def test_generated_maps_are_valid_varied_and_reproducible(tmp_path):
    maps = G.generate_maps(30, seed=3)
    assert [m.name for m in maps] == [f"gen3_{i:03d}.txt" for i in range(30)]
    lengths = []
    for m in maps:
        short, demo = G.check_generated(m.grid, m.name)
        assert demo > short >= 4 and (demo - short) % 2 == 0  # grid paths between two cells differ by even steps
        assert G.PathDemonstrator(m.grid).path[1:-1] and set(G.PathDemonstrator(m.grid).path[1:-1]) == \
            set(m.grid.demo_path_cells)
        assert f"shortest route {short} steps, demonstrated route ('+') {demo} steps" in m.text
        lengths.append((short, demo))
    # several lake sizes, detour lengths, margins, orientations (the shortcut on either side of the lake)
    assert len({(m.spec.lake_rows, m.spec.lake_cols) for m in maps}) >= 8
    assert len({d - s for s, d in lengths}) >= 3 and len({d for _, d in lengths}) >= 5
    assert {m.spec.transpose for m in maps} == {True, False} and {m.spec.flip_rows for m in maps} == {True, False}
    assert {m.spec.margin_fill for m in maps} == {".", "W"}
    starts = {m.grid.start[0] < m.grid.goal[0] for m in maps if m.spec.transpose}
    assert starts == {True, False}  # start above and below the goal
    # map i does not depend on how many are drawn; another generator seed draws other maps
    assert [m.text for m in G.generate_maps(5, seed=3)] == [m.text for m in maps[:5]]
    assert [m.text for m in G.generate_maps(5, seed=4)] != [m.text for m in maps[:5]]
    # written in the map format and read back unchanged
    paths = G.write_maps(maps[:3], tmp_path / "maps")
    for p, m in zip(paths, maps):
        assert p.name == m.name and p.read_text().startswith(f"# {m.name}")
        assert G.load_map(p) == m.grid
    with pytest.raises(ValueError, match="number of maps"):
        G.generate_maps(0, 1)
    with pytest.raises(ValueError, match="generator seed"):
        G.generate_maps(2, -1)


def test_a_generated_map_renders_as_its_spec_says():
    spec = G.MapSpec(lake_rows=2, lake_cols=5, start_offset=3, goal_offset=3, margins=(0, 0, 0, 0), margin_fill=".",
                     flip_rows=False, flip_cols=False, transpose=False)
    assert spec.route_lengths == (12, 6)
    assert G.render_map_spec(spec) == G.default_map().text  # the paper's map is one of the family
    moat = G.render_map_spec(G.MapSpec(1, 3, 0, 1, (1, 0, 2, 1), "W", True, True, False))
    # before the flips: the demonstrated route under the lake (7 steps), the short one over it (5); flipped
    # upside down and left to right
    assert moat == "\n".join(["W+++++WW", "WGWWW+WW", "W....SWW", "WWWWWWWW"])
    assert G.check_generated(G.parse_map(moat)) == (5, 7)


@pytest.mark.parametrize("text,msg", [
    ("S.W\n..G", "no '\\+'"),
    ("S++G\n....", "not longer"),
    ("S+++\n...+\n.W++\n.WG.", "shortest route uses"),
])
def test_check_generated_rejects_maps_that_break_its_promises(text, msg):
    with pytest.raises(ValueError, match=msg):
        G.check_generated(G.parse_map(text))


def test_the_example_generated_maps_are_what_the_generator_draws():
    drawn = {m.name: m for m in G.generate_maps(6, seed=1000)}
    for name in ("gen1000_000.txt", "gen1000_005.txt"):  # sim/maps/: the phase diagram's generated maps
        assert (G.MAPS_DIR / name).read_text() == drawn[name].text
        assert G.load_map(G.MAPS_DIR / name) == drawn[name].grid
