"""Each loss's autograd gradient against the paper's formula, on a 2-state, 3-action table."""
import copy
import math

import numpy as np
import pytest
import torch

from nac_ros.learning import config as C
from nac_ros.learning import losses as L
from nac_ros.learning import targets as T
from nac_ros.learning.batch import Batch, SequenceBatch
from nac_ros.learning.nets import TableQ

ALPHA, GAMMA = 0.5, 0.9
Q0 = np.array([[1.0, 0.5, 0.9], [0.2, -0.3, 0.4]])  # online table Q(s, a)
QT = np.array([[0.8, 0.1, 0.6], [0.0, 0.7, -0.2]])  # target table Q'(s, a)


def cfg(**kw):
    return C.gridworld_config(alpha=ALPHA, gamma=GAMMA, **kw)


def tables(q=Q0, qt=QT):
    net, tgt = TableQ(2, 3), TableQ(2, 3)
    with torch.no_grad():
        net.table.copy_(torch.tensor(q, dtype=torch.float32))
        tgt.table.copy_(torch.tensor(qt, dtype=torch.float32))
    return net, tgt


def batch(obs, action, reward, next_obs, terminated, behaviour_prob=None, is_demo=None,
          nstep_return=None, nstep_next_obs=None, nstep_discount=None):
    f = lambda x: torch.tensor(x, dtype=torch.float32)
    i = lambda x: torch.tensor(x, dtype=torch.int64)
    n = len(obs)
    term = f(terminated)
    return Batch(obs=i(obs), action=i(action), reward=f(reward), next_obs=i(next_obs), terminated=term,
                 truncated=torch.zeros(n),
                 behaviour_prob=f(behaviour_prob) if behaviour_prob is not None else torch.full((n,), float("nan")),
                 is_demo=f(is_demo) if is_demo is not None else torch.ones(n),
                 replaced_action=torch.full((n,), -1, dtype=torch.int64),
                 nstep_return=f(nstep_return) if nstep_return is not None else f(reward),
                 nstep_next_obs=i(nstep_next_obs) if nstep_next_obs is not None else i(next_obs),
                 nstep_discount=f(nstep_discount) if nstep_discount is not None else GAMMA * (1 - term))


def grad(loss_fn, b, q=Q0, qt=QT, **kw):
    net, tgt = tables(q, qt)
    terms = loss_fn(b, net, tgt, cfg(**kw))
    terms["loss"].backward()
    return net.table.grad.double().numpy(), {k: float(v.detach()) for k, v in terms.items()}


# numpy reference formulas (independent of nac_ros.learning.targets)
def v_np(q, alpha=ALPHA):
    m = q.max(-1, keepdims=True)
    return (m + alpha * np.log(np.exp((q - m) / alpha).sum(-1, keepdims=True)))[..., 0]


def pi_np(q, alpha=ALPHA):
    return np.exp((q - v_np(q, alpha)[..., None]) / alpha)


def h_np(q, alpha=ALPHA):
    p = pi_np(q, alpha)
    return -(p * np.log(p)).sum(-1)


B2 = dict(obs=[0, 1], action=[1, 2], reward=[0.3, 1.0], next_obs=[1, 0], terminated=[0.0, 1.0])


def q_hat_np(kind="soft"):
    v_next = v_np(QT) if kind == "soft" else QT.max(-1)
    r, s2, term = np.array(B2["reward"]), np.array(B2["next_obs"]), np.array(B2["terminated"])
    return r + GAMMA * (1 - term) * v_next[s2]


def test_soft_value_by_hand():
    q = torch.zeros(1, 3)
    assert T.soft_value(q, 1.0).item() == pytest.approx(math.log(3))
    assert T.soft_policy(q, 1.0)[0].tolist() == pytest.approx([1 / 3] * 3)
    assert T.soft_entropy(q, 1.0).item() == pytest.approx(math.log(3))
    q = torch.tensor([[1.0, 0.0]])  # alpha 0.5: V = 0.5 ln(e^2 + 1)
    assert T.soft_value(q, 0.5).item() == pytest.approx(0.5 * math.log(math.e ** 2 + 1))


def test_targets_terminal_and_truncation():
    net, tgt = tables()
    b = batch(obs=[0, 0], action=[0, 0], reward=[1.0, 1.0], next_obs=[1, 1], terminated=[1.0, 0.0])
    b.truncated = torch.tensor([0.0, 1.0])  # a truncation bootstraps like a non-terminal
    qh = T.q_hat(b, tgt, GAMMA, ALPHA, "soft").numpy()
    assert qh == pytest.approx([1.0, 1.0 + GAMMA * v_np(QT)[1]], rel=1e-6)
    qh = T.q_hat(b, tgt, GAMMA, ALPHA, "hard").numpy()
    assert qh == pytest.approx([1.0, 1.0 + GAMMA * 0.7], rel=1e-6)


def test_nac_gradient_is_the_papers_formula():
    b = batch(**B2)
    g, terms = grad(L.nac_loss, b)
    qh = q_hat_np("soft")
    vh = qh + ALPHA * h_np(QT)[np.array(B2["obs"])]
    expected = np.zeros((2, 3))
    for i, (s, a) in enumerate(zip(B2["obs"], B2["action"])):
        d_q = np.eye(3)[a]  # grad Q(s,a) w.r.t. row s
        d_v = pi_np(Q0)[s]  # grad V_Q(s) = pi_Q(.|s)
        expected[s] += (d_q - d_v) * (Q0[s, a] - qh[i]) / 2  # actor
        expected[s] += d_v * (v_np(Q0)[s] - vh[i]) / 2  # critic
    np.testing.assert_allclose(g, expected, rtol=1e-5, atol=1e-7)
    assert terms["critic_loss"] == pytest.approx(np.mean(0.5 * (v_np(Q0)[[0, 1]] - vh) ** 2), rel=1e-5)


def test_nac_minus_critic_differs_from_soft_q_by_exactly_minus_grad_v():
    b = batch(**B2)
    g_nac, _ = grad(L.nac_loss, b)
    g_soft, _ = grad(L.soft_q_loss, b)
    qh = q_hat_np("soft")
    vh = qh + ALPHA * h_np(QT)[np.array(B2["obs"])]
    critic = np.zeros((2, 3))
    minus_grad_v = np.zeros((2, 3))
    for i, (s, a) in enumerate(zip(B2["obs"], B2["action"])):
        critic[s] += pi_np(Q0)[s] * (v_np(Q0)[s] - vh[i]) / 2
        minus_grad_v[s] += -pi_np(Q0)[s] * (Q0[s, a] - qh[i]) / 2
    np.testing.assert_allclose(g_nac - critic - g_soft, minus_grad_v, rtol=1e-5, atol=1e-7)
    assert np.abs(minus_grad_v).max() > 0.05  # the difference is not vacuous


def test_soft_q_and_dqn_gradients():
    b = batch(**B2)
    for fn, kind in ((L.soft_q_loss, "soft"), (L.dqn_loss, "hard")):
        g, terms = grad(fn, b)
        qh = q_hat_np(kind)
        expected = np.zeros((2, 3))
        for i, (s, a) in enumerate(zip(B2["obs"], B2["action"])):
            expected[s, a] += (Q0[s, a] - qh[i]) / 2
        np.testing.assert_allclose(g, expected, rtol=1e-5, atol=1e-7)
    # by hand, DQN sample 0: Q(0,1)=0.5, target 0.3 + 0.9 * max(0, 0.7, -0.2) = 0.93
    assert q_hat_np("hard")[0] == pytest.approx(0.93)


def test_dqfd_margin_nstep_and_l2_by_hand():
    # state 0, demo action 0: Q = [1.0, 0.5, 0.9]; max_a Q + l = max(1.0, 1.3, 1.7) = 1.7 -> margin loss 0.7
    b = batch(obs=[0], action=[0], reward=[0.0], next_obs=[1], terminated=[0.0],
              nstep_return=[2.0], nstep_next_obs=[1], nstep_discount=[0.0])
    g, terms = grad(L.dqfd_loss, b)
    assert terms["supervised_loss"] == pytest.approx(0.7, rel=1e-6)
    td_target = GAMMA * 0.7  # hard 1-step target: max Q'(1) = 0.7
    assert terms["td_loss"] == pytest.approx(0.5 * (1.0 - td_target) ** 2, rel=1e-5)
    assert terms["nstep_td_loss"] == pytest.approx(0.5 * (1.0 - 2.0) ** 2, rel=1e-5)  # terminal in n: no bootstrap
    assert terms["l2_loss"] == pytest.approx((Q0 ** 2).sum(), rel=1e-5)
    expected = 2e-5 * Q0
    expected[0, 0] += (1.0 - td_target) + (1.0 - 2.0) - 1.0  # TD, n-step, margin (-Q(s,a_E))
    expected[0, 2] += 1.0  # margin: the argmax of Q + l
    np.testing.assert_allclose(g, expected, rtol=1e-5, atol=1e-7)
    # online (non-demo) samples get no margin loss
    b.is_demo = torch.zeros(1)
    _, terms = grad(L.dqfd_loss, b)
    assert terms["supervised_loss"] == 0.0


def test_bc_gradient_is_softmax_minus_onehot():
    b = batch(obs=[0, 1], action=[0, 2], reward=[0, 0], next_obs=[1, 0], terminated=[0, 0])
    g, terms = grad(L.bc_loss, b)
    sm = np.exp(Q0) / np.exp(Q0).sum(-1, keepdims=True)
    np.testing.assert_allclose(g, (sm - np.eye(3)[[0, 2]]) / 2, rtol=1e-5, atol=1e-7)
    assert terms["bc_loss"] == pytest.approx(-np.log(sm[[0, 1], [0, 2]]).mean(), rel=1e-5)


def test_nac_is_weights_truncated_at_c():
    # pi_Q(1|0) with alpha 0.5 is about 0.17; mu = 1e-3 gives ratio ~170 -> truncated at c = 10
    b = batch(obs=[0, 1], action=[1, 2], reward=[0.3, 1.0], next_obs=[1, 0], terminated=[0.0, 1.0],
              behaviour_prob=[1e-3, 1.0])
    w = T.importance_weight(torch.tensor(Q0, dtype=torch.float32)[[0, 1]], b.action, b.behaviour_prob, ALPHA, 10.0)
    assert w.tolist() == pytest.approx([10.0, pi_np(Q0)[1, 2]], rel=1e-5)
    g_is, terms = grad(L.nac_is_loss, b)
    assert terms["is_weight"] == pytest.approx((10.0 + pi_np(Q0)[1, 2]) / 2, rel=1e-5)
    # per-sample weighting: the IS gradient is the weighted sum of the per-sample NAC gradients
    g0, _ = grad(L.nac_loss, batch(obs=[0], action=[1], reward=[0.3], next_obs=[1], terminated=[0.0]))
    g1, _ = grad(L.nac_loss, batch(obs=[1], action=[2], reward=[1.0], next_obs=[0], terminated=[1.0]))
    np.testing.assert_allclose(g_is, (10.0 * g0 + pi_np(Q0)[1, 2] * g1) / 2, rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="behaviour_prob"):
        grad(L.nac_is_loss, batch(**B2))  # mu unknown (NaN)


def seq_batch(obs, action, reward, mask, terminated):
    return SequenceBatch(obs=torch.tensor(obs), action=torch.tensor(action), reward=torch.tensor(reward),
                         mask=torch.tensor(mask), terminated=torch.tensor(terminated),
                         last_index=torch.tensor(mask).sum(1).long(), is_demo=torch.ones(len(obs)))


def test_pcl_one_step_is_the_soft_bellman_error():
    # d = 1: C = -V(s0) + gamma V'(s1) + r - (Q(s0,a) - V(s0)) = r + gamma V'(s1) - Q(s0, a)
    sb = seq_batch([[0, 1, 1]], [[1, 0]], [[0.3, 0.0]], [[1.0, 0.0]], [0.0])
    _, terms = grad(L.pcl_loss, sb)
    c = 0.3 + GAMMA * v_np(QT)[1] - Q0[0, 1]
    assert terms["pcl_loss"] == pytest.approx(0.5 * c ** 2, rel=1e-5)


def test_pcl_two_steps_terminal_and_pcl_r_gradient():
    # s0 -a1-> s1 -a2-> terminal, rewards 0.3, 1.0: C = -V(0) + (0.3 - Q(0,1) + V(0)) + g (1.0 - Q(1,2) + V(1))
    sb = seq_batch([[0, 1, 0]], [[1, 2]], [[0.3, 1.0]], [[1.0, 1.0]], [1.0])
    g, terms = grad(L.pcl_r_loss, sb)
    v = v_np(Q0)
    c = -v[0] + (0.3 - Q0[0, 1] + v[0]) + GAMMA * (1.0 - Q0[1, 2] + v[1])
    assert terms["pcl_loss"] == pytest.approx(0.5 * c ** 2, rel=1e-5)
    dc = np.zeros((2, 3))
    dc[0, 1] -= 1.0
    dc[1, 2] -= GAMMA
    dc[1] += GAMMA * pi_np(Q0)[1]
    np.testing.assert_allclose(g, c * dc, rtol=1e-5, atol=1e-7)
    # with a target network and no terminal, V(s_d) comes from the target (no gradient through it)
    sb = seq_batch([[0, 1, 0]], [[1, 2]], [[0.3, 1.0]], [[1.0, 1.0]], [0.0])
    _, terms = grad(L.pcl_loss, sb)
    c2 = c + GAMMA ** 2 * v_np(QT)[0]
    assert terms["pcl_loss"] == pytest.approx(0.5 * c2 ** 2, rel=1e-5)


def _train_on_demos(method, updates=300, lr=0.5, init=0.0):
    """Demos: state 0 -(action 1, r 0)-> state 1 -(action 2, r 1)-> terminal. Other actions never seen."""
    net, _ = tables(np.full((2, 3), init), np.zeros((2, 3)))
    tgt = copy.deepcopy(net)
    c = C.gridworld_config(method=method, alpha=0.1, gamma=0.9)
    b = batch(obs=[0, 1], action=[1, 2], reward=[0.0, 1.0], next_obs=[1, 1], terminated=[0.0, 1.0])
    opt = torch.optim.SGD(net.parameters(), lr=lr)
    for i in range(updates):
        opt.zero_grad()
        L.method_spec(method).pretrain_loss(b, net, tgt, c)["loss"].backward()
        opt.step()
        if i % 10 == 0:
            tgt.load_state_dict(net.state_dict())
    return net.table.detach().numpy()


def test_normalisation_effect_nac_lowers_unseen_actions_dqn_does_not():
    q_nac = _train_on_demos("nac")
    q_dqn = _train_on_demos("dqn")
    seen = {0: 1, 1: 2}
    for s, a in seen.items():
        unseen = [u for u in range(3) if u != a]
        assert (q_nac[s, unseen] < q_nac[s, a] - 0.8).all(), q_nac
        assert (q_dqn[s, unseen] == 0.0).all(), q_dqn  # DQN never touches them
    assert q_dqn[1, 2] == pytest.approx(1.0, abs=1e-3) and q_dqn[0, 1] == pytest.approx(0.9, abs=1e-3)
    # NAC: the demonstrated action holds (almost) all of pi_Q, and its Q is the soft Bellman target
    pi = pi_np(q_nac, 0.1)
    assert pi[0, 1] > 0.99 and pi[1, 2] > 0.99, pi
    assert q_nac[1, 2] == pytest.approx(1.0, abs=1e-2) and q_nac[0, 1] == pytest.approx(0.9, abs=1e-2)


def test_nac_from_an_overestimated_table_reaches_the_uniform_fixed_point():
    # documented limitation (docs/LEARNING.md): started above the true values, NAC lowers every action
    # of a demo state together and stops at a uniform row at the soft target (-log pi(a) = H(pi) holds)
    q = _train_on_demos("nac", updates=600, init=2.0)
    np.testing.assert_allclose(q[1], [1.0, 1.0, 1.0], atol=2e-3)
    np.testing.assert_allclose(q[0], [0.9 + 0.9 * 0.1 * math.log(3)] * 3, atol=2e-3)


def test_the_takeover_margin_puts_the_replaced_action_below_the_persons():
    """takeover_replaced=lower: max(0, Q(s, a_replaced) + margin - Q(s, a_person)) on takeover steps only;
    trained on it (with NAC), Q(s, a_replaced) ends at least the margin below Q(s, a_person)."""
    q = torch.tensor([[1.0, 2.0, 0.0], [0.0, 0.0, 0.0]], requires_grad=True)
    q_sa = q[:, 0]
    loss = L.takeover_margin_loss(q, q_sa, torch.tensor([1, -1]), 0.8)
    assert loss.item() == pytest.approx((2.0 + 0.8 - 1.0) / 2)  # the second step replaced nothing
    assert L.takeover_margin_loss(q, q_sa, torch.tensor([2, -1]), 0.8).item() == 0.0  # already 1.0 below
    b = batch([0, 1], [0, 0], [0.0, 0.0], [1, 1], [1, 1])
    b.replaced_action = torch.tensor([1, -1])
    q_net, target = tables()
    c = cfg(takeover_replaced="lower", takeover_margin=0.8)
    opt = torch.optim.SGD(q_net.parameters(), lr=0.5)
    for _ in range(200):
        terms = L.nac_loss(b, q_net, target, c)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    qs = q_net(torch.tensor([0])).detach()[0]
    assert "takeover_loss" in terms and qs[1] <= qs[0] - 0.8 + 1e-3
    assert "takeover_loss" not in L.nac_loss(b, q_net, target, cfg())  # the default leaves it alone
    with pytest.raises(ValueError, match="takeover_replaced"):
        cfg(takeover_replaced="pvp")


def test_method_table_matches_config():
    assert set(L.METHODS) == set(C.METHODS)
    with pytest.raises(ValueError, match="unknown method"):
        L.method_spec("sarsa")
    with pytest.raises(ValueError, match="LearnerConfig.alpha"):
        C.LearnerConfig(alpha=0.0)
