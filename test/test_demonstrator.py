"""The scripted demonstrator: laps without damage, return falls with p, exact behaviour probabilities."""
import numpy as np
import pytest

from sim import actions as A
from sim.demonstrator import ScriptedExpert, rollout
from sim.env import TrackEnv


@pytest.fixture(scope="module")
def env():
    e = TrackEnv(obs_mode="state", time_limit=100)
    yield e
    e.close()


def test_expert_drives_a_lap_without_damage():
    env = TrackEnv(obs_mode="state", time_limit=130)  # 26 s; a lap takes ~21 s
    stats = rollout(env, ScriptedExpert(p=0.0, seed=0), n_episodes=2, seed=0)
    env.close()
    for st in stats:
        assert st["laps"] >= 1.0, st
        assert st["damage"] == 0 and st["termination_reason"] == "time_limit", st


@pytest.mark.slow
def test_mean_return_falls_strictly_with_p():
    # imperfect experts crash within ~20 steps, so more of their (short) episodes are cheap and
    # keep the standard errors (~2) below the gaps between the means (measured: 111, 18, 7, −1;
    # seeds 100 and 200 order the same way)
    env = TrackEnv(obs_mode="state", time_limit=60)
    means = []
    for p in (0.0, 0.3, 0.5, 0.8):
        stats = rollout(env, ScriptedExpert(p=p, seed=0), n_episodes=8 if p == 0 else 24, seed=0)
        means.append(np.mean([s["return"] for s in stats]))
    env.close()
    assert means[0] > means[1] > means[2] > means[3], means
    assert means[0] > 100  # the p = 0 expert really drives: ~2 m/s of lane-kept speed on average


def test_rollout_is_deterministic(env):
    a = rollout(env, ScriptedExpert(p=0.3, seed=1), n_episodes=2, seed=4)
    b = rollout(env, ScriptedExpert(p=0.3, seed=1), n_episodes=2, seed=4)
    assert a == b


def test_rollout_with_a_callable_policy(env):
    stats = rollout(env, lambda obs: A.action_index(1, 1), n_episodes=1, seed=0)  # never accelerates
    assert stats[0]["termination_reason"] == "stuck" and stats[0]["return"] == pytest.approx(0.0, abs=1e-2)
    with pytest.raises(ValueError, match="n_episodes"):
        rollout(env, lambda obs: 0, n_episodes=0)


class _FixedScores(ScriptedExpert):
    def scores(self, env):
        return np.array([0.0, 1.0, 5.0, 2.0, 9.0, 3.0, -4.0, 0.5, 0.2])  # best 4, worst 6


def test_action_probs_exact():
    ex = _FixedScores(p=0.3, epsilon=0.01)
    probs = ex.action_probs(None)
    expected = np.full(9, 0.01 / 9)
    expected[4] += 0.99 * 0.7
    expected[6] += 0.99 * 0.3
    np.testing.assert_allclose(probs, expected)
    assert probs.sum() == pytest.approx(1.0)


def test_act_samples_from_action_probs():
    ex = _FixedScores(p=0.3, epsilon=0.1, seed=3)
    n = 4000
    counts = np.bincount([ex.act(None) for _ in range(n)], minlength=9) / n
    np.testing.assert_allclose(counts, ex.action_probs(None), atol=0.025)
    a, b = _FixedScores(p=0.3, epsilon=0.1, seed=5), _FixedScores(p=0.3, epsilon=0.1, seed=5)
    mu = a.action_probs(None)
    assert [a.act(None, mu) for _ in range(50)] == [b.act(None) for _ in range(50)]  # precomputed μ: same draws
    with pytest.raises(ValueError, match="distribution"):
        ex.act(None, np.ones(9))


def test_human_like_styles_and_hesitation(env):
    ex = ScriptedExpert(style="human-like", seed=0)
    kinds = set()
    for i in range(8):
        ex.reset(env)
        kinds.add(ex.episode_style["kind"])
        assert 0 < ex.episode_style["hesitation"] < 0.35
    assert kinds == {"conservative", "aggressive"}

    class Hesitant(_FixedScores):
        pass

    h = Hesitant(p=0.0, epsilon=0.0, style="human-like", seed=0)
    h.reset(env)
    h.episode_style["hesitation"] = 0.25
    scores = np.array([9.0, 0, 0, 8.0, 0, 0, 0, 0, -1.0])  # best = left+accelerate; straight+accelerate close
    probs = h.action_probs(None, scores)
    assert probs[0] == pytest.approx(0.75) and probs[3] == pytest.approx(0.25)
    scores[3] = -20.0  # going straight would be much worse: no hesitation
    assert h.action_probs(None, scores)[0] == pytest.approx(1.0)


def test_expert_scores_prefer_accelerating_from_rest(env):
    env.reset(seed=0)
    sc = ScriptedExpert().scores(env)
    assert sc.shape == (9,)
    assert A.decompose(int(np.argmax(sc)))[1] == 0  # accelerate from standstill on the start straight


def test_bad_arguments():
    with pytest.raises(ValueError, match="p "):
        ScriptedExpert(p=1.5)
    with pytest.raises(ValueError, match="style"):
        ScriptedExpert(style="robot")


def test_sim_demo_cli_writes_its_files(tmp_path, capsys):
    import json

    from nac_ros.cli.sim_demo import main

    assert main(["--out", str(tmp_path), "--episodes", "1", "--p", "0", "0.5", "--time-limit", "20",
                 "--frames", "3"]) == 0
    for name in ("camera_frames.png", "track_topdown.png", "returns.json", "sim_demo_config.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    returns = json.loads((tmp_path / "returns.json").read_text())
    assert set(returns) == {"0", "0.5"} and returns["0"][0]["length"] == 20
    config = json.loads((tmp_path / "sim_demo_config.json").read_text())
    assert config["env"]["format"] == "nac_ros.track/1" and config["args"]["p"] == [0.0, 0.5]
    assert "mean" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path), "--p", "1.5"])
