"""The estimator study's variants of NAC (docs/LEARNING.md): each one's gradient against its formula in
numpy on the 2-state, 3-action table of test_losses.py, Polyak targets, n-step sampling, and the
``--set`` overrides that select them."""
from pathlib import Path

import numpy as np
import pytest
import torch

from nac_ros.experiments.grid import ESTIMATOR_SEED_BASE, ESTIMATOR_VARIANTS, PRESETS, build_grid
from nac_ros.learning import config as C
from nac_ros.learning import losses as L
from nac_ros.learning.learner import Learner
from nac_ros.learning.replay import ReplayBuffer
from test_losses import ALPHA, B2, GAMMA, Q0, QT, batch, grad, h_np, pi_np, q_hat_np, v_np


def nac_reference(qh, vh, actor_scale=1.0):
    """d loss / d table for NAC with targets Q̂ = qh and V̂ = vh (mean over the batch of 2)."""
    expected = np.zeros((2, 3))
    for i, (s, a) in enumerate(zip(B2["obs"], B2["action"])):
        d_q, d_v = np.eye(3)[a], pi_np(Q0)[s]
        expected[s] += actor_scale * (d_q - d_v) * (Q0[s, a] - qh[i]) / 2
        expected[s] += d_v * (v_np(Q0)[s] - vh[i]) / 2
    return expected


def test_target_soft_v_hat_is_the_target_networks_soft_value():
    g, terms = grad(L.nac_loss, batch(**B2), nac_v_hat="target_soft")
    vh = v_np(QT)[np.array(B2["obs"])]  # E_{pi_Q'}[Q'(s, .)] + alpha H(pi_Q') = V_Q'(s)
    np.testing.assert_allclose(g, nac_reference(q_hat_np("soft"), vh), rtol=1e-5, atol=1e-7)
    # and it is not the one-sample target: the two gradients differ
    g_one, _ = grad(L.nac_loss, batch(**B2), nac_v_hat="one_sample")
    assert np.abs(g - g_one).max() > 0.01


@pytest.mark.parametrize("w", [0.0, 0.25, 1.0])
def test_mix_v_hat_weighs_the_two_targets(w):
    g, _ = grad(L.nac_loss, batch(**B2), nac_v_hat="mix", nac_v_hat_mix=w)
    qh = q_hat_np("soft")
    one = qh + ALPHA * h_np(QT)[np.array(B2["obs"])]
    soft = v_np(QT)[np.array(B2["obs"])]
    np.testing.assert_allclose(g, nac_reference(qh, (1 - w) * one + w * soft), rtol=1e-5, atol=1e-7)


def test_expectation_identity_behind_target_soft():
    q = QT
    assert (pi_np(q) * q).sum(-1) + ALPHA * h_np(q) == pytest.approx(v_np(q), rel=1e-9)


def test_inverse_alpha_scales_the_actor_term_only():
    g, terms = grad(L.nac_loss, batch(**B2), nac_actor_scale="inv_alpha")
    qh = q_hat_np("soft")
    vh = qh + ALPHA * h_np(QT)[np.array(B2["obs"])]
    np.testing.assert_allclose(g, nac_reference(qh, vh, actor_scale=1 / ALPHA), rtol=1e-5, atol=1e-7)
    _, one = grad(L.nac_loss, batch(**B2))
    assert terms["actor_loss"] == pytest.approx(one["actor_loss"] / ALPHA, rel=1e-6)
    assert terms["critic_loss"] == pytest.approx(one["critic_loss"], rel=1e-6)


def test_n_step_q_hat_and_the_v_hat_built_on_it():
    nret, nnext, ndisc = [0.3 + GAMMA * 0.5, 1.0], [0, 1], [GAMMA ** 2, 0.0]
    b = batch(**B2, nstep_return=nret, nstep_next_obs=nnext, nstep_discount=ndisc)
    g, terms = grad(L.nac_loss, b, nac_n_step=2)
    qh = np.array(nret) + np.array(ndisc) * v_np(QT)[np.array(nnext)]
    vh = qh + ALPHA * h_np(QT)[np.array(B2["obs"])]
    np.testing.assert_allclose(g, nac_reference(qh, vh), rtol=1e-5, atol=1e-7)
    assert abs(qh[0] - q_hat_np("soft")[0]) > 0.1  # not the 1-step target


def test_learner_samples_n_step_fields_for_nac_and_polyak_averages_the_target():
    cfg = C.gridworld_config(method="nac", nac_n_step=4, target_tau=0.1, batch_size=8, lr_start=0.5, lr_end=0.5)
    import gymnasium as gym

    lrn = Learner(cfg, gym.spaces.Discrete(5), 2)
    assert lrn.n_step == 4
    buf = ReplayBuffer(100, (), np.int64, 1)
    buf.start_episode(0)
    for t in range(6):
        buf.add(t % 2, 1.0, (t + 1) % 5, t == 5, False)
    b = lrn._sample(buf, 8)
    positive = b.nstep_discount[b.nstep_discount > 0]
    assert positive.numel() and float(positive.min()) == pytest.approx(cfg.gamma ** 4)  # four steps, not one
    assert float(b.nstep_return.max()) > 1.0  # sums several rewards of 1
    before_target = lrn.target_net.table.detach().clone()
    lrn.update(b, online=False)
    online = lrn.q_net.table.detach()
    np.testing.assert_allclose(lrn.target_net.table.detach().numpy(),
                               (0.9 * before_target + 0.1 * online).numpy(), rtol=1e-6, atol=1e-7)


def test_hard_target_copies_only_every_period():
    cfg = C.gridworld_config(method="nac", target_update_interval=3, batch_size=4)
    import gymnasium as gym

    lrn = Learner(cfg, gym.spaces.Discrete(3), 2)
    buf = ReplayBuffer(50, (), np.int64, 1)
    buf.start_episode(0)
    for t in range(5):
        buf.add(1, 1.0, (t + 1) % 3, False, False)
    start = lrn.target_net.table.detach().clone()
    for _ in range(2):
        lrn.update(lrn._sample(buf, 4), online=False)
    assert torch.equal(lrn.target_net.table, start)
    lrn.update(lrn._sample(buf, 4), online=False)
    assert torch.equal(lrn.target_net.table, lrn.q_net.table)


def test_parse_overrides_types_and_errors():
    got = C.parse_overrides(["alpha=1", "nac_v_hat=target_soft", "mlp_hidden=[64,64]", "eval_max_steps=null",
                             "progress=false", "nac_n_step=5"])
    assert got == {"alpha": 1.0, "nac_v_hat": "target_soft", "mlp_hidden": (64, 64), "eval_max_steps": None,
                   "progress": False, "nac_n_step": 5}
    for bad, words in (("alpha=x", "alpha must be float"), ("nosuch=1", "no field 'nosuch'"),
                       ("nac_n_step=1.5", "nac_n_step must be int"), ("alpha", "FIELD=VALUE")):
        with pytest.raises(ValueError, match=words):
            C.parse_overrides([bad])
    with pytest.raises(ValueError, match="nac_v_hat"):
        C.LearnerConfig(nac_v_hat="nonsense")
    with pytest.raises(ValueError, match="target_tau"):
        C.LearnerConfig(target_tau=2.0)


def test_estimator_study_cells_are_held_out_from_the_grid():
    grid = build_grid(PRESETS["quick"], ("estimators", "imperfect"))
    study = next(e for e in grid.experiments if e.name == "estimators")
    other = next(e for e in grid.experiments if e.name == "imperfect")
    assert {c.seed for c in study.cells} == {ESTIMATOR_SEED_BASE + i for i in range(PRESETS["quick"].study_seeds)}
    assert not {c.bag for c in study.cells} & {c.bag for c in other.cells}  # other demonstrations
    assert all(grid.bags[c.bag].seed == 1 for c in study.cells)
    assert {c.variant for c in study.cells} == set(ESTIMATOR_VARIANTS)
    cell = next(c for c in study.cells if c.variant == "n_step_10")
    argv = cell.argv(Path("/tmp/x"))
    assert argv[argv.index("--set") + 1] == "nac_v_hat=one_sample" and "nac_n_step=10" in argv
    assert "--online-steps" in argv and argv[argv.index("--online-steps") + 1] == "0"
    assert len({c.id for c in study.cells}) == len(study.cells)
