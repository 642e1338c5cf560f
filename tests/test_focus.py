"""Tests for focus.py: Eq. 3-5 and the pieces of Algorithm 1 lines 8-16.

Read top to bottom: first the literal references (the paper's sums written as plain Python loops
over indices, with python floats and `math`), then one section per assignment, then the agent
(prompts, imagination, gradient flow, a toy problem it must learn, determinism).

Assignment markers (`pytest -m diversity_loss` etc.): normal_kl, preference_policy, straight_through,
diversity_loss, consistency_loss, imagine, select_best, lambda_return, actor_loss, critic_loss
(rssm_step marks one test here too).
"""

import copy
import dataclasses
import math

import pytest
import torch

import focus
from focus import (Focus, InteractionPolicy, PreferencePolicy, ReturnNorm, actor_loss, consistency_loss, critic_loss,
                   diversity_loss, gumbel_topk, imagination_weights, lambda_return, normal_entropy, normal_kl,
                   per_pair_and_dim, select_best, straight_through_bernoulli, take)
from config import Config
from world_model import RSSM, WorldModel
# the world model's literal references and deterministic sampler, reused for the critic and imagination
from test_world_model import log_softmax_literal, mode_sample, symlog_literal, twohot_literal

OBS_DIM, ACTION_DIM = 5, 3
UNITS = [[0], [1], [2]]  # one control unit per action dimension


# ==============================================================================================
# Literal references: the equations as loops over their indices (python floats and math)
# ==============================================================================================

def kl_normal_py(m1, s1, m2, s2):
    """KL(N(m1, s1^2) || N(m2, s2^2)) for python floats."""
    return math.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5


def diversity_literal(mean, std, u):
    """Eq. 3 with the indicators I(u=1), I(u=0); nested lists [N_c][B][D]; mean over B."""
    N_c, B, D = len(mean), len(mean[0]), len(mean[0][0])
    total = 0.0
    for b in range(B):
        loss_b = 0.0
        for i in range(D):
            inner = 0.0
            for n in range(N_c):
                for k in range(N_c):
                    selected_n = 1.0 if u[n][b][i] == 1 else 0.0
                    unselected_k = 1.0 if u[k][b][i] == 0 else 0.0
                    inner += selected_n * unselected_k * kl_normal_py(
                        mean[n][b][i], std[n][b][i], mean[k][b][i], std[k][b][i])
            loss_b += -inner
        total += loss_b
    return total / B


def consistency_literal(mean, std, u):
    """Eq. 4 with the indicators I(u=0) I(u=0); nested lists [N_c][B][D]; mean over B."""
    N_c, B, D = len(mean), len(mean[0]), len(mean[0][0])
    total = 0.0
    for b in range(B):
        for j in range(D):
            for n in range(N_c):
                for k in range(N_c):
                    unselected_n = 1.0 if u[n][b][j] == 0 else 0.0
                    unselected_k = 1.0 if u[k][b][j] == 0 else 0.0
                    total += unselected_n * unselected_k * kl_normal_py(
                        mean[n][b][j], std[n][b][j], mean[k][b][j], std[k][b][j])
    return total / B


def pairwise_literal_torch(mean, std, u, kind):
    """Eq. 3 or Eq. 4 as scalar torch loops, for autograd: I(u=1) read as u, I(u=0) as 1 - u,
    and the second distribution of every KL detached (sg), as the docstring of diversity_loss says."""
    N_c, B, D = mean.shape
    total = torch.zeros(())
    for b in range(B):
        for i in range(D):
            for n in range(N_c):
                for k in range(N_c):
                    m1, s1 = mean[n, b, i], std[n, b, i]
                    m2, s2 = mean[k, b, i].detach(), std[k, b, i].detach()
                    kl = torch.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5
                    if kind == "div":
                        total = total - u[n, b, i] * (1 - u[k, b, i]) * kl
                    else:
                        total = total + (1 - u[n, b, i]) * (1 - u[k, b, i]) * kl
    return total / B


def lambda_return_literal(reward, value, cont, gamma, lam):
    """R_t = r_t + gamma c_t ((1 - lam) v_{t+1} + lam R_{t+1}), R_H = v_H; lists [H][B], value [H+1][B]."""
    H, B = len(reward), len(reward[0])
    out = [[0.0] * B for _ in range(H)]
    for b in range(B):
        R = value[H][b]
        for t in reversed(range(H)):
            R = reward[t][b] + gamma * cont[t][b] * ((1 - lam) * value[t + 1][b] + lam * R)
            out[t][b] = R
    return out


def monte_carlo_literal(reward, value, cont, gamma):
    """lam = 1 written directly: sum_j (prod_{m<j} gamma c_m) r_j + (prod_m gamma c_m) v_H."""
    H, B = len(reward), len(reward[0])
    out = [[0.0] * B for _ in range(H)]
    for b in range(B):
        for t in range(H):
            G, disc = 0.0, 1.0
            for j in range(t, H):
                G += disc * reward[j][b]
                disc *= gamma * cont[j][b]
            out[t][b] = G + disc * value[H][b]
    return out


def percentile_literal(values, q):
    """The q-quantile of a list, linearly interpolated between the two nearest order statistics
    (torch.quantile's default): position q * (n - 1) in the sorted list."""
    xs = sorted(values)
    pos = q * (len(xs) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (pos - lo) * (xs[hi] - xs[lo])


def actor_loss_literal(ret, S, entropy, weight, div, cst, eta, div_scale, cst_scale, retnorm=False):
    """Eq. 5's actor as we weigh it: mean over (t, n) of w_t * (-R_t / S - eta * H_t), plus the
    weighted first-step L_div and L_cst (divided by S too with retnorm). Lists [H][N] of floats."""
    H, N = len(ret), len(ret[0])
    total = 0.0
    for t in range(H):
        for n in range(N):
            total += weight[t][n] * (-ret[t][n] / S - eta * entropy[t][n])
    return total / (H * N) + (div_scale * div + cst_scale * cst) / (S if retnorm else 1.0)


def critic_loss_literal(logits, target, slow_target, weight, bins, slow_scale):
    """mean over (t, n) of w_t * (CE(twohot(symlog(R_t)), p_t) + slow_scale * CE(twohot(symlog(v_slow_t)), p_t)),
    with CE(y, p) = -sum_k y_k ln p_k. logits [H][N][K], the others [H][N], bins [K]."""
    H, N = len(target), len(target[0])
    total = 0.0
    for t in range(H):
        for n in range(N):
            logp = log_softmax_literal(logits[t][n])
            y = twohot_literal(symlog_literal(target[t][n]), bins)
            y_slow = twohot_literal(symlog_literal(slow_target[t][n]), bins)
            nll = -sum(y[k] * logp[k] for k in range(len(bins)))
            reg = -sum(y_slow[k] * logp[k] for k in range(len(bins)))
            total += weight[t][n] * (nll + slow_scale * reg)
    return total / (H * N)


# ==============================================================================================
# Shared set-up
# ==============================================================================================

def small_cfg(**kw):
    # Algorithm 1 line 14 and Eq. 3 as printed unless a test asks for the tiny preset's departures
    # (--candidate_action resample, --div_std detach): the tests below check the printed equations.
    # L_div and L_cst weighted 1 as Eq. 5 prints it, not by the tiny preset's gate (--div_cst_gate).
    base = dict(deter=32, hidden=32, stoch_groups=4, stoch_classes=4, horizon=5, imag_starts=0,
                n_c=4, batch_size=4, batch_length=8, candidate_action="keep", div_std="grad", div_cst_gate=False)
    base.update(kw)
    return dataclasses.replace(Config(), **base)


def random_batch(B, T, gen):
    obs = torch.randn(B, T, OBS_DIM, generator=gen)
    action = torch.rand(B, T, ACTION_DIM, generator=gen) * 2 - 1
    reward = torch.randn(B, T, generator=gen)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    return dict(obs=obs, action=action, reward=reward, is_first=is_first, cont=torch.ones(B, T))


def make_models(cfg, seed=0, units=UNITS, prior_logits=None):
    """World model + agent built under `seed`, and posterior states [B, T, ...] from one wm.update."""
    torch.manual_seed(seed)
    wm = WorldModel((OBS_DIM,), ACTION_DIM, cfg)
    agent = Focus(wm.rssm.feat_dim, ACTION_DIM, units, cfg, prior_logits)
    post, _ = wm.update(random_batch(cfg.batch_size, cfg.batch_length, torch.Generator().manual_seed(seed)))
    return wm, agent, post


def record_imagination(agent):
    """Wrap agent.imagine so that the first trajectory it returns is kept: -> a dict, "traj" once it ran."""
    seen = {}
    real_imagine = agent.imagine
    agent.imagine = lambda wm_, start, gen=None: seen.setdefault("traj", real_imagine(wm_, start, gen))
    return seen


def toy_action_dynamics(wm, cfg, D):
    """A world model whose next deterministic state is the action itself, h' = [a, 0...] (the latents
    stay as they are), and whose reward is the mean of that action."""
    def imagine_step(state, action, generator=None, sample=None):   # action [N_c, N, D], state [N, ...]
        lead = action.shape[:-1]
        deter = torch.cat([action, torch.zeros(*lead, cfg.deter - D)], -1)
        return {"deter": deter, "stoch": state["stoch"].expand(*lead, -1, -1),
                "logprobs": state["logprobs"].expand(*lead, -1, -1)}
    wm.rssm.imagine_step = imagine_step
    wm.reward.mean = lambda feat: feat[..., :D].mean(-1)


def flat_start(post):
    return {k: v.detach().flatten(0, 1) for k, v in post.items()}   # [B*T, ...]


def random_inputs(seed, N_c=4, B=3, D=5):
    g = torch.Generator().manual_seed(seed)
    mean = torch.rand(N_c, B, D, generator=g) * 2 - 1
    std = torch.rand(N_c, B, D, generator=g) * 0.9 + 0.1
    u = (torch.rand(N_c, B, D, generator=g) < 0.5).float()
    return mean, std, u


def grads_of(fn, mean, std, u):
    m, s, uu = (x.clone().requires_grad_(True) for x in (mean, std, u))
    fn(m, s, uu).backward()
    return m.grad, s.grad, uu.grad


# ==============================================================================================
# The closed-form Normal KL that Eq. 3 and Eq. 4 sum
# ==============================================================================================

@pytest.mark.normal_kl
def test_normal_kl_matches_the_closed_form_literal():
    """Elementwise KL(N(m1, s1^2) || N(m2, s2^2)) equals the closed form, computed with python floats."""
    g = torch.Generator().manual_seed(0)
    m1, m2 = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    s1, s2 = torch.rand(4, 6, generator=g) + 0.1, torch.rand(4, 6, generator=g) + 0.1
    kl = normal_kl(m1, s1, m2, s2)
    assert kl.shape == (4, 6)
    for i in range(4):
        for j in range(6):
            want = kl_normal_py(m1[i, j].item(), s1[i, j].item(), m2[i, j].item(), s2[i, j].item())
            assert kl[i, j].item() == pytest.approx(want, rel=1e-5, abs=1e-6)


@pytest.mark.normal_kl
def test_normal_kl_known_values_and_torch_distributions():
    """KL(N(0, 1) || N(1, 2^2)) = ln 2 + 2/8 - 1/2; zero for equal Normals; equal to torch.distributions."""
    one, zero = torch.ones(()), torch.zeros(())
    assert normal_kl(zero, one, one, 2 * one).item() == pytest.approx(math.log(2) + 2 / 8 - 0.5, rel=1e-6)
    assert normal_kl(0.3 * one, 0.7 * one, 0.3 * one, 0.7 * one).item() == pytest.approx(0.0, abs=1e-7)
    g = torch.Generator().manual_seed(1)
    m1, m2 = torch.randn(50, generator=g), torch.randn(50, generator=g)
    s1, s2 = torch.rand(50, generator=g) + 0.1, torch.rand(50, generator=g) + 0.1
    want = torch.distributions.kl_divergence(torch.distributions.Normal(m1, s1), torch.distributions.Normal(m2, s2))
    torch.testing.assert_close(normal_kl(m1, s1, m2, s2), want)
    assert (normal_kl(m1, s1, m2, s2) > 0).all()


@pytest.mark.normal_kl
def test_normal_kl_broadcasts_and_is_differentiable():
    """The pairwise form of Eq. 3-4: [N_c, 1, D] against [1, N_c, D] gives [N_c, N_c, D], with gradients."""
    g = torch.Generator().manual_seed(2)
    mean = torch.randn(3, 4, generator=g).requires_grad_(True)
    std = (torch.rand(3, 4, generator=g) + 0.2).requires_grad_(True)
    kl = normal_kl(mean[:, None], std[:, None], mean[None], std[None])
    assert kl.shape == (3, 3, 4)
    for n in range(3):
        assert kl[n, n].abs().max().item() < 1e-6
    kl.sum().backward()
    assert mean.grad is not None and std.grad is not None and std.grad.abs().sum() > 0


# ==============================================================================================
# Eq. 3: diversity loss
# ==============================================================================================

@pytest.mark.diversity_loss
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_diversity_loss_matches_literal_triple_sum(seed):
    """diversity_loss with 0/1 prompts is a scalar equal to the literal Eq. 3 sum over dims i and pairs
    (n, k), averaged over the batch, for four random inputs; the value is negative."""
    mean, std, u = random_inputs(seed)
    want = diversity_literal(mean.tolist(), std.tolist(), u.tolist())
    got = diversity_loss(mean, std, u)
    assert got.shape == ()
    assert got.item() == pytest.approx(want, rel=1e-5, abs=1e-5)
    assert want < 0   # a sum of KLs with a minus sign: these random inputs have selected/unselected pairs


@pytest.mark.diversity_loss
def test_diversity_loss_with_sg_moves_what_the_prompts_share_and_without_it_does_not():
    """The actions of the N_c prompts share most of the actor: mean_n = base + offset_n. With Eq. 3's sg on the
    second distribution, L_div's gradient on the shared base is not zero (it moves every prompt's action the same
    way, a drift towards the edge of the box in fasttd3.py); without the sg it is zero, because each KL depends on
    mean_n - mean_k only, and L_div's value is the same either way."""
    mean, std, u = random_inputs(6)

    def without_sg(mean, std, u):   # Eq. 3 with the second distribution not detached
        kl = normal_kl(mean[:, None], std[:, None], mean[None], std[None])
        return -(u[:, None] * (1 - u[None]) * kl).sum((0, 1, 3)).mean()

    grads, values = {}, {}
    for detach, loss_fn in ((True, diversity_loss), (False, without_sg)):
        base = torch.zeros(1, *mean.shape[1:], requires_grad=True)
        loss = loss_fn(base + mean, std, u)
        grads[detach], = torch.autograd.grad(loss, base)
        values[detach] = loss.item()
    assert grads[True].abs().max() > 1e-2
    assert torch.allclose(grads[False], torch.zeros_like(grads[False]), atol=1e-6)
    assert values[True] == pytest.approx(values[False])


@pytest.mark.diversity_loss
def test_diversity_loss_all_selected_or_none_selected_is_zero():
    """L_div = 0 when every candidate selects every dimension (u = 1) or none (u = 0): no
    (selected, unselected) pair."""
    mean, std, _ = random_inputs(5)
    for u in (torch.ones_like(mean), torch.zeros_like(mean)):   # no (selected, unselected) pair anywhere
        assert diversity_loss(mean, std, u).item() == pytest.approx(0.0, abs=1e-7)


@pytest.mark.diversity_loss
@pytest.mark.parametrize("hard", [True, False])
def test_diversity_loss_gradients_match_literal(hard):
    """d L_div / d (mean, std, u) equal autograd of the literal Eq. 3 (I(u=1) read as u, I(u=0) as 1 - u,
    second KL argument detached), for 0/1 u and for soft u in (0, 1), where the values match too."""
    mean, std, u = random_inputs(7)
    if not hard:   # a soft u in (0, 1): the indicator read as u (see diversity_loss)
        u = torch.rand(u.shape, generator=torch.Generator().manual_seed(8))
        want = pairwise_literal_torch(mean, std, u, "div").item()
        assert diversity_loss(mean, std, u).item() == pytest.approx(want, rel=1e-5, abs=1e-6)
    got = grads_of(diversity_loss, mean, std, u)
    ref = grads_of(lambda m, s, uu: pairwise_literal_torch(m, s, uu, "div"), mean, std, u)
    for name, g, r in zip(("mean", "std", "u"), got, ref):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-6, msg=f"d L_div / d {name}")
        assert r.abs().sum() > 0


@pytest.mark.diversity_loss
def test_diversity_loss_second_kl_argument_carries_no_gradient():
    # N_c = 2, one batch row, one dimension: u_0 = 1, u_1 = 0, so the only pair is (n=0, k=1) and
    # candidate 1 appears only as the second (sg) argument of the KL.
    mean = torch.tensor([[[0.3]], [[-0.4]]], requires_grad=True)   # [2, 1, 1]
    std = torch.tensor([[[0.5]], [[0.8]]], requires_grad=True)
    u = torch.tensor([[[1.0]], [[0.0]]])
    diversity_loss(mean, std, u).backward()
    assert mean.grad[1].item() == 0.0 and std.grad[1].item() == 0.0
    assert mean.grad[0].item() != 0.0 and std.grad[0].item() != 0.0
    # the sign: L_div = -KL(pi_0 || sg pi_1); pushing mean_0 away from mean_1 lowers the loss
    assert mean.grad[0].item() < 0   # mean_0 > mean_1: increasing mean_0 increases the KL


@pytest.mark.diversity_loss
def test_diversity_loss_gradient_reaches_straight_through_u():
    """With u = straight_through_bernoulli(p), L_div back-propagates into p, and d L_div / d p equals the
    literal d L_div / d u at the sampled 0/1 u."""
    mean, std, _ = random_inputs(11)
    p = torch.rand(mean.shape, generator=torch.Generator().manual_seed(12)).requires_grad_(True)
    u = straight_through_bernoulli(p, torch.Generator().manual_seed(13))
    diversity_loss(mean, std, u).backward()
    assert p.grad is not None and p.grad.abs().sum() > 0
    # du/dp is the identity, so dL/dp is the literal dL/du at the sampled (hard) u
    hard = u.detach().round()
    _, _, ref = grads_of(lambda m, s, uu: pairwise_literal_torch(m, s, uu, "div"), mean, std, hard)
    torch.testing.assert_close(p.grad, ref, rtol=1e-4, atol=1e-6)


# ==============================================================================================
# Eq. 4: consistency loss
# ==============================================================================================

@pytest.mark.consistency_loss
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_consistency_loss_matches_literal_triple_sum(seed):
    """consistency_loss with 0/1 prompts is a scalar equal to the literal Eq. 4 sum over dims j and pairs
    (n, k), averaged over the batch, for four random inputs; the value is positive."""
    mean, std, u = random_inputs(seed)
    want = consistency_literal(mean.tolist(), std.tolist(), u.tolist())
    got = consistency_loss(mean, std, u)
    assert got.shape == ()
    assert got.item() == pytest.approx(want, rel=1e-5, abs=1e-5)
    assert want > 0


@pytest.mark.consistency_loss
def test_consistency_loss_n_equals_k_pairs_contribute_zero():
    """L_cst = 0 when every pair is KL(p || p): one candidate with nothing selected, or two identical
    candidates."""
    mean, std, _ = random_inputs(4, N_c=1)
    # one candidate, nothing selected: only n == k pairs, KL(p || p) = 0
    assert consistency_loss(mean, std, torch.zeros_like(mean)).item() == pytest.approx(0.0, abs=1e-6)
    # two identical candidates: every pair is KL(p || p)
    two = lambda x: torch.cat([x, x])
    assert consistency_loss(two(mean), two(std), torch.zeros(2, *mean.shape[1:])).item() == pytest.approx(0.0, abs=1e-6)


@pytest.mark.consistency_loss
def test_consistency_loss_only_dims_unselected_by_both_count():
    """Only dims that both candidates leave unselected count in L_cst: mean / std on the other dims neither
    change the value nor get a gradient, while changing such a dim changes it."""
    mean, std, u = random_inputs(9, N_c=2, B=2, D=4)
    u[:] = 0.0
    u[0, :, 1] = 1.0   # dim 1: selected by candidate 0 -> no pair where both are unselected
    u[:, :, 3] = 1.0   # dim 3: selected by both
    base = consistency_loss(mean, std, u).item()
    mean2, std2 = mean.clone(), std.clone()
    mean2[0, :, [1, 3]], mean2[1, :, [1, 3]] = 0.9, -0.9   # far apart on the dims that do not count
    std2[0, :, [1, 3]], std2[1, :, [1, 3]] = 0.15, 0.7
    assert consistency_loss(mean2, std2, u).item() == pytest.approx(base, rel=1e-6)
    # changing a dimension both leave unselected does change it
    mean3 = mean.clone()
    mean3[0, :, 0] += 0.5
    assert consistency_loss(mean3, std, u).item() != pytest.approx(base, rel=1e-3)
    # and no gradient reaches the dimensions that do not count (up to the rounding of the n == k
    # self-pair KL(p || p) of the candidate that leaves dim 1 unselected)
    m, s = mean.clone().requires_grad_(True), std.clone().requires_grad_(True)
    consistency_loss(m, s, u).backward()
    assert m.grad[:, :, [1, 3]].abs().max() < 1e-6 and s.grad[:, :, [1, 3]].abs().max() < 1e-6
    assert m.grad[:, :, [0, 2]].abs().sum() > 0


@pytest.mark.consistency_loss
@pytest.mark.parametrize("hard", [True, False])
def test_consistency_loss_gradients_match_literal(hard):
    """d L_cst / d (mean, std, u) equal autograd of the literal Eq. 4 (I(u=0) read as 1 - u, second KL
    argument detached), for 0/1 u and for soft u in (0, 1), where the values match too."""
    mean, std, u = random_inputs(17)
    if not hard:
        u = torch.rand(u.shape, generator=torch.Generator().manual_seed(18))
        want = pairwise_literal_torch(mean, std, u, "cst").item()
        assert consistency_loss(mean, std, u).item() == pytest.approx(want, rel=1e-5, abs=1e-6)
    got = grads_of(consistency_loss, mean, std, u)
    ref = grads_of(lambda m, s, uu: pairwise_literal_torch(m, s, uu, "cst"), mean, std, u)
    for name, g, r in zip(("mean", "std", "u"), got, ref):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-6, msg=f"d L_cst / d {name}")
        assert r.abs().sum() > 0


@pytest.mark.consistency_loss
def test_consistency_loss_gradient_reaches_straight_through_u():
    """With u = straight_through_bernoulli(p), L_cst back-propagates into p, and d L_cst / d p equals the
    literal d L_cst / d u at the sampled 0/1 u."""
    mean, std, _ = random_inputs(21)
    p = torch.rand(mean.shape, generator=torch.Generator().manual_seed(22)).requires_grad_(True)
    u = straight_through_bernoulli(p, torch.Generator().manual_seed(23))
    consistency_loss(mean, std, u).backward()
    hard = u.detach().round()
    _, _, ref = grads_of(lambda m, s, uu: pairwise_literal_torch(m, s, uu, "cst"), mean, std, hard)
    assert p.grad.abs().sum() > 0
    torch.testing.assert_close(p.grad, ref, rtol=1e-4, atol=1e-6)


# ==============================================================================================
# lambda-return (the V^lambda of Eq. 5)
# ==============================================================================================

def lambda_inputs(H=6, B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    reward = torch.randn(H, B, generator=g)
    value = torch.randn(H + 1, B, generator=g)
    cont = torch.rand(H, B, generator=g) * 0.5 + 0.5
    cont[2, 1] = 0.0   # an episode end in the middle of trajectory 1
    cont[4, 0] = 0.0
    return reward, value, cont


@pytest.mark.lambda_return
@pytest.mark.parametrize("lam", [0.95, 0.5, 0.0, 1.0])
def test_lambda_return_matches_literal_recursion(lam):
    """lambda_return [H, B] equals the literal recursion R_t = r_t + gamma c_t ((1 - lam) v_{t+1} + lam
    R_{t+1}), R_H = v_H, for lam = 0.95, 0.5, 0 and 1, with episode ends (c = 0)."""
    reward, value, cont = lambda_inputs()
    gamma = 0.9
    got = lambda_return(reward, value, cont, gamma, lam)
    assert got.shape == reward.shape
    want = torch.tensor(lambda_return_literal(reward.tolist(), value.tolist(), cont.tolist(), gamma, lam))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.lambda_return
def test_lambda_return_lam1_is_discounted_monte_carlo_with_bootstrap():
    """With lam = 1, R_t = sum_{j>=t} (prod_{t<=m<j} gamma c_m) r_j + (prod_{m>=t} gamma c_m) v_H, the
    discounted reward sum bootstrapped with the last value."""
    reward, value, cont = lambda_inputs(seed=1)
    got = lambda_return(reward, value, cont, 0.97, 1.0)
    want = torch.tensor(monte_carlo_literal(reward.tolist(), value.tolist(), cont.tolist(), 0.97))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.lambda_return
def test_lambda_return_lam0_is_one_step_td():
    """With lam = 0, R_t is the one-step TD target r_t + gamma c_t v_{t+1}, for every t and b."""
    reward, value, cont = lambda_inputs(seed=2)
    got = lambda_return(reward, value, cont, 0.8, 0.0)
    H, B = reward.shape
    for t in range(H):
        for b in range(B):
            want = reward[t, b].item() + 0.8 * cont[t, b].item() * value[t + 1, b].item()
            assert got[t, b].item() == pytest.approx(want, rel=1e-5, abs=1e-6)


@pytest.mark.lambda_return
def test_lambda_return_episode_end_cuts_the_future():
    """An episode end c_t = 0 gives R_t = r_t, and the rewards and values after step t get no gradient from
    R_0 (the rewards up to step t do)."""
    reward, value, cont = lambda_inputs(seed=3)
    got = lambda_return(reward, value, cont, 0.9, 0.95)
    assert got[2, 1].item() == pytest.approx(reward[2, 1].item(), abs=1e-6)   # c = 0: R_t = r_t
    # and nothing after step 2 reaches R_0 of trajectory 1
    r = reward.clone().requires_grad_(True)
    v = value.clone().requires_grad_(True)
    lambda_return(r, v, cont, 0.9, 0.95)[0, 1].backward()
    assert r.grad[3:, 1].abs().max() == 0 and v.grad[3:, 1].abs().max() == 0
    assert r.grad[:3, 1].abs().min() > 0


@pytest.mark.lambda_return
def test_lambda_return_is_differentiable_in_reward_and_value():
    # the actor back-propagates V^lambda through the dynamics, so the return must keep the graph
    H, gamma, lam = 4, 0.9, 0.7
    reward = torch.zeros(H, 1, requires_grad=True)
    value = torch.zeros(H + 1, 1, requires_grad=True)
    cont = torch.full((H, 1), 0.8)
    lambda_return(reward, value, cont, gamma, lam)[0, 0].backward()
    assert reward.grad[0, 0].item() == pytest.approx(1.0)
    # dR_0/dv_H = gamma c_{H-1} * prod_{t < H-1} gamma c_t lam
    want = gamma * 0.8 * (gamma * 0.8 * lam) ** (H - 1)
    assert value.grad[H, 0].item() == pytest.approx(want, rel=1e-5)
    assert value.grad[0, 0].item() == 0.0   # v(s_0) is not part of any R_t


# ==============================================================================================
# Eq. 5: the actor loss (with the entropy and the return normalisation) and the critic loss
# ==============================================================================================

@pytest.mark.actor_loss
@pytest.mark.parametrize("retnorm", [False, True])
def test_actor_loss_matches_the_literal_weighted_mean(retnorm):
    """actor_loss = mean_{t,n} w_t (-R_t / S - eta H_t) + (div_scale L_div + cst_scale L_cst) / S',
    S' = S with div_cst_retnorm, else 1, literally."""
    g = torch.Generator().manual_seed(0)
    H, N = 4, 5
    ret, ent = torch.randn(H, N, generator=g) * 10, torch.randn(H, N, generator=g)
    weight = torch.rand(H, N, generator=g)
    div, cst = torch.tensor(-0.7), torch.tensor(0.3)
    got = actor_loss(ret, torch.tensor(3.5), ent, weight, div, cst, eta=0.2, div_scale=0.5, cst_scale=2.0,
                     div_cst_retnorm=retnorm)
    want = actor_loss_literal(ret.tolist(), 3.5, ent.tolist(), weight.tolist(), -0.7, 0.3, 0.2, 0.5, 2.0, retnorm)
    assert got.shape == () and got.item() == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("retnorm", [False, True])
def test_update_actor_loss_recomputed_from_what_it_imagined(retnorm):
    """Focus.update's actor loss, recomputed from the trajectory it imagined (eta = 0):
    mean_{t,n} w_t * -V^lambda_t / S  +  (L_div + L_cst) / (N_c^2 D) / [S], imagine's Eq. 3-4 sums taken per
    prompt pair and dimension (--div_cst_norm mean), the bracket with --div_cst_retnorm."""
    cfg = small_cfg(div_cst_retnorm=retnorm, eta=0.0)
    wm, agent, post = make_models(cfg)
    randomise_heads(wm, agent)
    for _ in range(300):                                    # S far from 1, so that the two forms differ
        agent.retnorm.update(torch.linspace(0.0, 400.0, 101))
    seen = record_imagination(agent)
    metrics = agent.update(wm, post, torch.Generator().manual_seed(0))
    traj = seen["traj"]
    ret = lambda_return(traj["reward"], traj["value"], traj["cont"], cfg.gamma, cfg.lam).detach()
    S = agent.retnorm.scale().item()                                     # the S the update used
    assert S > 2.0
    terms = per_pair_and_dim(traj["div"] + traj["cst"], cfg.n_c, ACTION_DIM).item()
    assert abs(terms) > 1e-3                 # the prompts left pairs to count: the two forms differ by more than the tolerance
    want = (imagination_weights(traj["cont"], cfg.gamma) * -ret / S).mean().item() + terms / (S if retnorm else 1.0)
    assert metrics["actor_loss"] == pytest.approx(want, rel=1e-5, abs=1e-6)


@pytest.mark.actor_loss
def test_actor_loss_gradients_follow_the_return_and_the_entropy():
    """d L / d R_t = -w_t / (S H N) (the return is maximised), d L / d H_t = -eta w_t / (H N)."""
    g = torch.Generator().manual_seed(1)
    H, N, S, eta = 3, 4, 2.0, 0.1
    ret = torch.randn(H, N, generator=g).requires_grad_(True)
    ent = torch.randn(H, N, generator=g).requires_grad_(True)
    weight = torch.rand(H, N, generator=g)
    actor_loss(ret, torch.tensor(S), ent, weight, torch.zeros(()), torch.zeros(()), eta).backward()
    torch.testing.assert_close(ret.grad, -weight / (S * H * N))
    torch.testing.assert_close(ent.grad, -eta * weight / (H * N))


@pytest.mark.actor_loss
def test_normal_entropy_matches_literal():
    """H = sum_i (ln std_i + 1/2 ln(2 pi e)), the entropy of a diagonal Normal, per row."""
    std = torch.rand(6, 4, generator=torch.Generator().manual_seed(2)) + 0.1
    got = normal_entropy(std)
    assert got.shape == (6,)
    for b in range(6):
        want = sum(math.log(s) + 0.5 * math.log(2 * math.pi * math.e) for s in std[b].tolist())
        assert got[b].item() == pytest.approx(want, rel=1e-5)
    want = torch.distributions.Normal(torch.zeros(6, 4), std).entropy().sum(-1)
    torch.testing.assert_close(got, want)


@pytest.mark.actor_loss
def test_return_norm_is_an_ema_of_the_5th_and_95th_percentiles():
    """lo, hi: EMAs (from 0) of the 5th and 95th percentiles of the returns; S = max(1, hi - lo)."""
    norm = ReturnNorm(decay=0.9)
    assert norm.scale().item() == 1.0                                     # hi - lo = 0 at the start
    g = torch.Generator().manual_seed(3)
    lo = hi = 0.0
    for spread in (40.0, 0.5, 60.0):
        ret = torch.randn(7, 9, generator=g) * spread
        norm.update(ret.requires_grad_(True))
        values = ret.flatten().tolist()
        lo = 0.9 * lo + 0.1 * percentile_literal(values, 0.05)
        hi = 0.9 * hi + 0.1 * percentile_literal(values, 0.95)
        assert norm.lo.item() == pytest.approx(lo, rel=1e-4, abs=1e-5)
        assert norm.hi.item() == pytest.approx(hi, rel=1e-4, abs=1e-5)
        assert norm.scale().item() == pytest.approx(max(1.0, hi - lo), rel=1e-4)
        assert not norm.lo.requires_grad and not norm.hi.requires_grad
    small = ReturnNorm(decay=0.0)
    small.update(torch.linspace(0.0, 0.5, 20))
    assert small.scale().item() == 1.0                                    # a spread below 1 is not blown up


@pytest.mark.critic_loss
def test_critic_loss_matches_the_literal_two_hot_cross_entropy():
    """critic_loss = mean_{t,n} w_t (CE(twohot(symlog(R_t)), p_t) + c CE(twohot(symlog(v_slow_t)), p_t)), literally."""
    g = torch.Generator().manual_seed(4)
    H, N, K = 3, 4, 255
    bins = torch.linspace(-20.0, 20.0, K)
    logits = torch.randn(H, N, K, generator=g)
    target = torch.randn(H, N, generator=g) * 30                         # returns well beyond 1
    slow = torch.randn(H, N, generator=g) * 30
    weight = torch.rand(H, N, generator=g)
    got = critic_loss(logits, target, slow, weight, bins, slow_scale=0.7)
    want = critic_loss_literal(logits.tolist(), target.tolist(), slow.tolist(), weight.tolist(), bins.tolist(), 0.7)
    assert got.shape == () and got.item() == pytest.approx(want, rel=1e-5)


@pytest.mark.critic_loss
def test_critic_loss_trains_the_critic_only_and_pulls_it_to_the_return():
    """The targets are constants (sg): no gradient reaches R or v_slow; a gradient step on the logits
    moves the critic's mean value towards R."""
    g = torch.Generator().manual_seed(5)
    bins = torch.linspace(-20.0, 20.0, 255)
    logits = torch.zeros(2, 3, 255, requires_grad=True)                  # value 0 everywhere
    target = torch.full((2, 3), 12.0, requires_grad=True)
    slow = torch.randn(2, 3, generator=g).requires_grad_(True)
    critic_loss(logits, target, slow, torch.ones(2, 3), bins, slow_scale=0.0).backward()
    assert target.grad is None and slow.grad is None
    with torch.no_grad():
        moved = logits - 100.0 * logits.grad
        value = (moved.softmax(-1) * bins).sum(-1)                        # in symlog space
    assert (value > 0.5).all() and (value < symlog_literal(12.0) + 1e-4).all()


@pytest.mark.critic_loss
def test_update_trains_the_critic_on_what_it_imagined():
    """Focus.update's critic loss is the two-hot cross-entropy of the critic before the step against
    sg(V^lambda) and the slow critic, weighted by the imagination weights (checked literally)."""
    cfg = small_cfg(slow_critic_scale=0.5)
    wm, agent, post = make_models(cfg)
    randomise_heads(wm, agent)
    critic_before, slow_before = copy.deepcopy(agent.critic), copy.deepcopy(agent.slow_critic)
    seen = record_imagination(agent)
    metrics = agent.update(wm, post, torch.Generator().manual_seed(0))
    traj = seen["traj"]
    with torch.no_grad():
        feat = traj["feat"][:-1]
        ret = lambda_return(traj["reward"], traj["value"], traj["cont"], cfg.gamma, cfg.lam)
        logits = critic_before.logits(feat)
        slow = slow_before.mean(feat)
        weight = imagination_weights(traj["cont"], cfg.gamma)
    want = critic_loss_literal(logits.tolist(), ret.tolist(), slow.tolist(), weight.tolist(),
                               agent.critic.bins.tolist(), 0.5)
    assert metrics["critic_loss"] == pytest.approx(want, rel=1e-4)


# ==============================================================================================
# select_best (Algorithm 1 line 14) and take
# ==============================================================================================

@pytest.mark.select_best
def test_select_best_picks_argmax_and_is_not_differentiated():
    """select_best of [N_c, B] values is the integer index [B] of each trajectory's highest-value candidate,
    with no autograd graph."""
    values = torch.tensor([[0.1, 5.0, -1.0, 0.2],
                           [0.3, 2.0, -2.0, 0.1],
                           [0.2, 1.0, -0.5, 0.9]], requires_grad=True)   # [N_c=3, B=4]
    best = select_best(values)
    assert best.tolist() == [1, 0, 2, 2]
    assert best.shape == (4,)
    assert not best.dtype.is_floating_point
    assert not best.requires_grad and best.grad_fn is None


def test_take_gathers_candidate_per_trajectory():
    N_c, B, F = 3, 4, 2
    x = (100 * torch.arange(N_c)[:, None, None] + 10 * torch.arange(B)[None, :, None]
         + torch.arange(F)[None, None, :]).float()                          # x[n, b, f] = 100n + 10b + f
    index = torch.tensor([2, 0, 1, 2])
    got = take(x, index)
    assert got.shape == (B, F)
    for b in range(B):
        for f in range(F):
            assert got[b, f].item() == 100 * index[b].item() + 10 * b + f
    # [N_c, B] without trailing dims, and the gradient goes to the chosen entries only
    v = torch.randn(N_c, B, requires_grad=True)
    take(v, index).sum().backward()
    want = torch.zeros(N_c, B)
    want[index, torch.arange(B)] = 1.0
    assert torch.equal(v.grad, want)


@pytest.mark.imagine
def test_imagination_keeps_the_candidate_with_highest_value():
    """imagine evaluates the N_c candidates [N_c, N] once per step and keeps, as s_{t+1} and its value, the
    candidate with the highest v(s^n) (not always candidate 0)."""
    cfg = small_cfg(horizon=3)
    wm, agent, post = make_models(cfg)
    with torch.no_grad():   # a critic whose values differ between states (its output layer starts at 0)
        agent.critic.net[-1].weight.normal_(0.0, 0.3)
    calls = []
    real_value = agent.value

    def recording_value(feat):
        v = real_value(feat)
        calls.append((feat.detach().clone(), v.detach().clone(), v.requires_grad))
        return v
    agent.value = recording_value
    start = flat_start(post)
    traj = agent.imagine(wm, start, torch.Generator().manual_seed(0))
    N = start["deter"].shape[0]
    step_calls = [c for c in calls if not c[2]]     # the [N_c, N, F] candidate evaluations, without gradient
    assert len(step_calls) == cfg.horizon
    # and one call with gradient, on the kept states s_0 .. s_H: the values the return is made of
    (record,) = [c for c in calls if c[2]]
    assert torch.equal(record[0], traj["feat"].detach()) and torch.equal(record[1], traj["value"].detach())
    for t, (feat_c, v_c, _) in enumerate(step_calls):
        assert v_c.shape == (cfg.n_c, N)
        best = v_c.argmax(0)
        torch.testing.assert_close(traj["value"][t + 1].detach(), v_c.max(0).values)
        torch.testing.assert_close(traj["feat"][t + 1].detach(), feat_c[best, torch.arange(N)])
        assert (best != 0).any()   # not just the first candidate


# ==============================================================================================
# Straight-through Bernoulli prompts (Section 3.3), Gumbel top-k (Appendix C.7), prior logits
# ==============================================================================================

@pytest.mark.straight_through
def test_straight_through_bernoulli_values_gradient_and_frequency():
    """u = straight_through_bernoulli(p) has p's shape, values 0 or 1 (up to rounding) and d u / d p = 1, and
    over 20000 draws each entry is 1 with frequency p (within 4 standard errors)."""
    p = torch.tensor([0.05, 0.3, 0.5, 0.7, 0.95])
    M = 20000
    probs = p.repeat(M, 1).requires_grad_(True)                      # [M, 5]
    u = straight_through_bernoulli(probs, torch.Generator().manual_seed(0))
    assert u.shape == probs.shape
    hard = u.detach().round()
    assert torch.all((hard == 0) | (hard == 1))
    assert (u.detach() - hard).abs().max() < 1e-6                    # values are 0/1 up to rounding
    w = torch.randn(M, 5, generator=torch.Generator().manual_seed(1))
    (u * w).sum().backward()
    torch.testing.assert_close(probs.grad, w)                        # d sum(u w) / dp = w
    freq = hard.mean(0)
    se = (p * (1 - p) / M).sqrt()
    assert ((freq - p).abs() < 4 * se + 1e-4).all(), (freq, p)


@pytest.mark.straight_through
def test_straight_through_bernoulli_generator_repeatable():
    """The same generator seed gives the same prompts; another seed gives different ones."""
    probs = torch.full((64, 7), 0.5)
    a = straight_through_bernoulli(probs, torch.Generator().manual_seed(3))
    b = straight_through_bernoulli(probs, torch.Generator().manual_seed(3))
    c = straight_through_bernoulli(probs, torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


@pytest.mark.preference_policy
def test_preference_policy_sample_expands_units_to_action_dims():
    """PreferencePolicy.sample: probs = sigmoid(logits(s)) per unit, 0/1 u_units (both occur), each action dim
    of unit j equal to u_units[j], and a gradient from u into pi_phi1's network."""
    cfg = small_cfg()
    units = [[0, 1], [2], [3, 4, 5]]
    F = 20
    torch.manual_seed(0)
    pref = PreferencePolicy(F, units, 6, cfg)
    feat = torch.randn(200, F, generator=torch.Generator().manual_seed(1))
    u, u_units, probs = pref.sample(feat, torch.Generator().manual_seed(2))
    assert u.shape == (200, 6) and u_units.shape == (200, 3) and probs.shape == (200, 3)
    torch.testing.assert_close(probs, torch.sigmoid(pref.logits(feat)))
    for j, dims in enumerate(units):
        for i in dims:
            assert torch.equal(u[:, i], u_units[:, j])
    hard = u_units.detach().round()
    assert ((hard == 0) | (hard == 1)).all()
    assert 0 < hard.mean() < 1                                        # both values occur
    # gradients pass through u to pi_phi1 (not stopped at u, Section 3.3)
    (u * torch.arange(1.0, 7.0)).sum().backward()
    assert pref.net[0].weight.grad is not None and pref.net[0].weight.grad.abs().sum() > 0


@pytest.mark.preference_policy
def test_gumbel_topk_selects_exactly_k_units(monkeypatch):
    """With prompt_sampler="gumbel_topk", every prompt selects exactly k = ceil(topk_frac * U) units, 0/1 in value
    (up to rounding), for topk_frac = 0.25, 0.1 and 0.5, by Gumbel top-k over pi_phi1's logits."""
    seen = []
    real_topk = focus.gumbel_topk
    monkeypatch.setattr(focus, "gumbel_topk", lambda logits, k, g=None: seen.append(logits) or real_topk(logits, k, g))
    U = 10
    units = [[i] for i in range(U)]
    for frac in (0.25, 0.1, 0.5):
        cfg = small_cfg(prompt_sampler="gumbel_topk", topk_frac=frac)
        torch.manual_seed(0)
        agent = Focus(20, U, units, cfg)
        feat = torch.randn(300, 20, generator=torch.Generator().manual_seed(1))
        u, u_units, probs = agent.sample_prompts(feat, torch.Generator().manual_seed(2))
        k = math.ceil(frac * U)
        counts = u_units.detach().round().sum(-1)
        assert torch.all(counts == k), (frac, counts.unique())
        assert torch.equal(u, u_units)                                 # one unit per dim here
        assert (u_units.detach() - u_units.detach().round()).abs().max() < 1e-6
        torch.testing.assert_close(seen[-1], agent.preference.logits(feat))   # logits, not probabilities


def test_gumbel_topk_with_k1_samples_the_softmax():
    # Gumbel-max: argmax(logits + Gumbel noise) ~ Categorical(softmax(logits))
    logits = torch.tensor([2.0, 0.0, -1.0, 0.5])
    M = 20000
    u = gumbel_topk(logits.expand(M, 4), 1, torch.Generator().manual_seed(0))
    freq = u.detach().round().mean(0)
    p = logits.softmax(-1)
    se = (p * (1 - p) / M).sqrt()
    assert ((freq - p).abs() < 4 * se).all(), (freq, p)


@pytest.mark.preference_policy
def test_prior_logits_shift_selection_frequency():
    """prior_logits add to the unit logits: +4 raises a unit's probability (selected > 90% of the time), -4
    lowers it (< 10%), compared with the same network without priors; a zero prior changes nothing."""
    cfg = small_cfg()
    feat_dim = 20
    feat = torch.randn(4000, feat_dim, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(0)
    agent = Focus(feat_dim, ACTION_DIM, UNITS, cfg, prior_logits=[4.0, -4.0, 0.0])
    torch.manual_seed(0)
    plain = Focus(feat_dim, ACTION_DIM, UNITS, cfg)
    _, u_units, probs = agent.sample_prompts(feat, torch.Generator().manual_seed(2))
    freq = u_units.detach().round().mean(0)
    assert freq[0] > 0.9 and freq[1] < 0.1, freq
    _, _, plain_probs = plain.sample_prompts(feat, torch.Generator().manual_seed(2))
    torch.testing.assert_close(probs[:, 2], plain_probs[:, 2])         # a zero prior changes nothing
    assert (probs[:, 0] > plain_probs[:, 0]).all() and (probs[:, 1] < plain_probs[:, 1]).all()


@pytest.mark.preference_policy
def test_n_prompts_per_state_share_one_distribution_and_one_network_call():
    """sample(feat, n=N_c): N_c prompts per state from one pi_phi1(s), the network run once, and each
    prompt's units selected with the Bernoulli probabilities of its state."""
    cfg = small_cfg()
    units = [[0], [1, 2], [3]]
    torch.manual_seed(0)
    pref = PreferencePolicy(20, units, 4, cfg)
    with torch.no_grad():
        pref.net[-1].weight.mul_(5.0)                                   # probabilities away from 1/2
    calls = []
    pref.net.register_forward_hook(lambda module, inp, out: calls.append(inp[0].shape))
    feat = torch.randn(6, 20, generator=torch.Generator().manual_seed(1))
    N_c, M = 4, 3000
    u, u_units, probs = pref.sample(feat.repeat(M, 1), torch.Generator().manual_seed(2), n=N_c)
    assert calls == [(6 * M, 20)]                                        # once, on the states only
    assert u.shape == (N_c, 6 * M, 4) and u_units.shape == probs.shape == (N_c, 6 * M, 3)
    want = torch.sigmoid(pref.logits(feat))                              # [6, U]
    for n in range(N_c):
        torch.testing.assert_close(probs[n], want.repeat(M, 1))
        torch.testing.assert_close(u[n, :, 1], u_units[n, :, 1])
        torch.testing.assert_close(u[n, :, 2], u_units[n, :, 1])         # unit 1 owns dims 1 and 2
    freq = u_units.detach().round().unflatten(1, (M, 6)).mean((0, 1))    # [6, U] over N_c * M draws
    se = (want * (1 - want) / (N_c * M)).sqrt()
    assert ((freq - want).abs() < 5 * se + 1e-3).all(), (freq, want)
    assert not torch.equal(u_units[0], u_units[1])                       # the N_c prompts are drawn apart


@pytest.mark.preference_policy
@pytest.mark.parametrize("use_prompt", [True, False])
def test_interaction_policy_distribution_matches_literal(use_prompt):
    """pi_phi2(a | s, u): mean = tanh(m), std = 0.9 sigmoid(r + 2) + 0.1 of the network's two halves,
    on concat(s, u); without prompts the network sees s alone."""
    cfg = small_cfg()
    torch.manual_seed(0)
    pi = InteractionPolicy(7, 3, cfg, use_prompt=use_prompt)
    g = torch.Generator().manual_seed(1)
    feat = torch.randn(5, 7, generator=g) * 3
    u = (torch.rand(5, 3, generator=g) < 0.5).float() if use_prompt else None
    mean, std = pi(feat, u)
    assert mean.shape == std.shape == (5, 3)
    with torch.no_grad():
        raw = pi.net(torch.cat([feat, u], -1) if use_prompt else feat).tolist()   # [5, 6]
    for b in range(5):
        for i in range(3):
            m, r = raw[b][i], raw[b][3 + i]
            assert mean[b, i].item() == pytest.approx(math.tanh(m), rel=1e-5, abs=1e-6)
            assert std[b, i].item() == pytest.approx(0.9 / (1 + math.exp(-(r + 2))) + 0.1, rel=1e-5)
    assert ((std >= 0.1) & (std <= 1.0)).all()
    if use_prompt:   # the prompt is an input: another prompt, another distribution
        other, _ = pi(feat, 1 - u)
        assert (other - mean).abs().max() > 1e-4


# ==============================================================================================
# Algorithm 1 lines 8-15, literally: one start state, one candidate at a time
# ==============================================================================================

def binary_prompts(probs, generator=None):
    """A deterministic stand-in for straight_through_bernoulli in imagination ([N_c, N, U] probs):
    candidate n selects unit j when bit j of n is 0 (N_c = 4, U = 2: four different prompts, so that
    Eq. 3 and Eq. 4 both have pairs of different candidates to count), with the same straight-through gradient."""
    n = torch.arange(probs.shape[0])[:, None, None]
    j = torch.arange(probs.shape[-1])[None, None, :]
    hard = ((n >> j) % 2 == 0).to(probs.dtype).expand(probs.shape)
    return hard + (probs - probs.detach())


def imagine_literal(agent, wm, start, units, action_dim):
    """Algorithm 1 lines 9-15 with python loops over start states b, steps t and candidates n, with
    deterministic samples (prompts as binary_prompts, a = the policy's mean, z = the prior's mode).
    Returns per-step lists of the kept feat, value, reward, cont and u."""
    N_c, H = agent.n_c, agent.cfg.horizon
    rows = []
    for b in range(start["deter"].shape[0]):
        state = {k: v[b:b + 1] for k, v in start.items()}                 # [1, ...]
        feats, values, rewards, conts, prompts = [wm.rssm.feat(state)[0]], [agent.value(wm.rssm.feat(state))[0]], [], [], []
        for t in range(H):
            best = None
            for n in range(N_c):
                u = torch.zeros(1, action_dim)
                for j, dims in enumerate(units):
                    if (n >> j) % 2 == 0:
                        u[0, dims] = 1.0
                mean, _ = agent.policy(wm.rssm.feat(state), u)              # a = mean (deterministic)
                nxt = wm.rssm.imagine_step(state, mean)                      # [1, ...]
                v = agent.value(wm.rssm.feat(nxt))[0].item()
                if best is None or v > best[0]:                              # line 14: the highest value
                    best = (v, nxt, u)
            _, state, u = best
            feats.append(wm.rssm.feat(state)[0])
            values.append(agent.value(wm.rssm.feat(state))[0])
            rewards.append(wm.reward.mean(wm.rssm.feat(state))[0])
            conts.append(wm.cont_prob(wm.rssm.feat(state))[0])
            prompts.append(u[0])
        rows.append((feats, values, rewards, conts, prompts))
    stack = lambda i: torch.stack([torch.stack(r[i]) for r in rows], 1)     # [steps, N, ...]
    return {"feat": stack(0), "value": stack(1), "reward": stack(2), "cont": stack(3), "u": stack(4)}


@pytest.mark.imagine
def test_imagine_matches_a_literal_loop_over_starts_and_candidates(monkeypatch):
    """With deterministic samples, imagine's batched rollout (N_c candidates of N starts in one call)
    keeps, step by step, the same states, values, rewards, continues and prompts as a loop over each
    start and each candidate; L_div / L_cst of step 0 are the Eq. 3-4 sums of the N_c first actions
    (Focus.update takes them per prompt pair and dimension)."""
    monkeypatch.setattr(RSSM, "_sample", mode_sample)
    monkeypatch.setattr(focus, "straight_through_bernoulli", binary_prompts)
    monkeypatch.setattr(focus, "sample_action", lambda mean, std, generator=None: mean)
    units = [[0], [1, 2]]
    cfg = small_cfg(horizon=3, n_c=4)
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), ACTION_DIM, cfg)
    agent = Focus(wm.rssm.feat_dim, ACTION_DIM, units, cfg)
    randomise_heads(wm, agent)
    with torch.no_grad():
        agent.interaction.net[-1].weight.mul_(3.0)                          # actions that differ
        post, _ = wm.rssm.observe(wm.embed(torch.randn(2, 4, OBS_DIM, generator=torch.Generator().manual_seed(1))),
                                  torch.rand(2, 4, ACTION_DIM, generator=torch.Generator().manual_seed(2)) * 2 - 1,
                                  torch.tensor([[True, False, False, False]] * 2))
        start = flat_start(post)                                             # N = 8
        traj = agent.imagine(wm, start, torch.Generator().manual_seed(3))
        want = imagine_literal(agent, wm, start, units, ACTION_DIM)
    for key in ("feat", "value", "reward", "cont", "u"):
        torch.testing.assert_close(traj[key], want[key], rtol=1e-5, atol=1e-5, msg=key)
    assert (want["u"][:, :, 0] == 0).any() and (want["u"][:, :, 0] == 1).any()   # not always candidate 0
    first = traj["first"]
    N = start["deter"].shape[0]
    with torch.no_grad():
        for n in range(cfg.n_c):                                             # step 0, candidate by candidate
            u = want["u"].new_zeros(N, ACTION_DIM)
            for j, dims in enumerate(units):
                if (n >> j) % 2 == 0:
                    u[:, dims] = 1.0
            mean, std = agent.policy(wm.rssm.feat(start), u)
            torch.testing.assert_close(first["mean"][n], mean)
            torch.testing.assert_close(first["u"][n], u)
    lists = [x.tolist() for x in (first["mean"], first["std"], first["u"])]
    assert traj["div"].item() == pytest.approx(diversity_literal(*lists), rel=1e-4, abs=1e-6)
    assert traj["cst"].item() == pytest.approx(consistency_literal(*lists), rel=1e-4, abs=1e-6)
    assert traj["div"].item() < -1e-3 and traj["cst"].item() > 1e-3          # pairs of both kinds counted


@pytest.mark.imagine
def test_imagine_without_prompts_and_under_a_generator():
    """With the preference policy off, imagine keeps a candidate axis of 1: u is None, L_div = L_cst = 0,
    the shapes are those of N_c = 4. The rollout depends on the generator only, not on the global RNG."""
    cfg = small_cfg(preference="off")
    wm, agent, post = make_models(cfg)
    start = flat_start(post)
    N, H = start["deter"].shape[0], cfg.horizon
    runs = []
    for scramble in (0, 999):
        torch.manual_seed(scramble)
        runs.append(agent.imagine(wm, start, torch.Generator().manual_seed(4)))
    traj = runs[0]
    assert traj["feat"].shape == (H + 1, N, wm.rssm.feat_dim) and traj["value"].shape == (H + 1, N)
    assert traj["reward"].shape == traj["cont"].shape == (H, N)
    assert traj["u"] is None and traj["div"].item() == 0.0 and traj["cst"].item() == 0.0
    assert traj["first"]["mean"].shape == (1, N, ACTION_DIM)
    for key in ("feat", "value", "reward", "cont"):
        assert torch.equal(runs[0][key], runs[1][key]), key
    other = agent.imagine(wm, start, torch.Generator().manual_seed(5))
    assert not torch.equal(other["feat"], traj["feat"])


def test_resampled_candidate_action_continues_from_a_fresh_action_of_the_chosen_prompt(monkeypatch):
    """--candidate_action resample: line 14 still picks the candidate with the best next-state value, but
    the trajectory goes on from imagine_step(s_t, a') with a' a new sample of pi_phi2(s_t, u_best)."""
    monkeypatch.setattr(RSSM, "_sample", mode_sample)                     # deterministic next states
    drawn = []
    real_sample_action = focus.sample_action
    monkeypatch.setattr(focus, "sample_action",
                        lambda mean, std, generator=None:
                        drawn.append(real_sample_action(mean, std, generator))
                        or drawn[-1])
    cfg = small_cfg(horizon=1, candidate_action="resample")
    wm, agent, post = make_models(cfg)
    randomise_heads(wm, agent)
    start = flat_start(post)
    traj = agent.imagine(wm, start, torch.Generator().manual_seed(0))
    candidates, fresh = drawn                                             # [N_c, N, D], then [N, D]
    N = start["deter"].shape[0]
    assert candidates.shape == (cfg.n_c, N, ACTION_DIM) and fresh.shape == (N, ACTION_DIM)
    with torch.no_grad():
        v_c = agent.value(wm.rssm.feat(wm.rssm.imagine_step(start, candidates.detach())))
        best = v_c.argmax(0)
        want = wm.rssm.feat(wm.rssm.imagine_step(start, fresh.detach()))
        u_best = traj["first"]["u"][best, torch.arange(N)]
    torch.testing.assert_close(traj["feat"][1], want)
    torch.testing.assert_close(traj["value"][1], agent.value(want))
    torch.testing.assert_close(traj["u"][0], u_best)
    assert (fresh - candidates[best, torch.arange(N)]).abs().max() > 1e-3   # a new draw, not the candidate's
    assert traj["feat"][1].requires_grad                                 # the return still reaches the actor


@pytest.mark.parametrize("mode", ["keep", "resample"])
def test_best_of_n_c_selection_biases_the_std_gradient_only_when_the_kept_action_is_kept(mode):
    """Why --candidate_action exists. Toy dynamics s' = [a, 0...], reward = value = mean(a): line 14 keeps
    the candidate with the largest mean(a) = the largest noise eps, so with "keep" the reparameterised
    gradient of the return into the policy's std, mean(d r / d a * eps) = mean(eps_kept) / D, is clearly
    positive, although the return's expectation does not depend on std. With "resample" it is ~0."""
    D = ACTION_DIM
    cfg = small_cfg(horizon=1, n_c=4, candidate_action=mode)
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), D, cfg)
    agent = Focus(wm.rssm.feat_dim, D, UNITS, cfg)
    toy_action_dynamics(wm, cfg, D)
    agent.value = lambda feat: feat[..., :D].mean(-1)
    with torch.no_grad():
        agent.interaction.net[-1].weight.zero_()                        # mean 0, std 0.9 sigmoid(2) + 0.1 everywhere
        agent.interaction.net[-1].bias.zero_()
    N = 1000
    stoch = torch.nn.functional.one_hot(torch.zeros(N, 4, dtype=torch.long), 4).float()
    start = {"deter": torch.zeros(N, cfg.deter), "stoch": stoch, "logprobs": torch.log(0.97 * stoch + 0.01)}
    traj = agent.imagine(wm, start, torch.Generator().manual_seed(1))
    traj["reward"].mean().backward()
    std_grad = agent.interaction.net[-1].bias.grad[D:].mean().item()     # d return / d (std pre-activation)
    dstd = 0.9 * math.exp(-2) / (1 + math.exp(-2)) ** 2                  # d std / d pre-activation at 0
    eps_best = 1.0294                                                   # E[max of 4 standard normals]
    if mode == "keep":   # d r / d std = mean_i(eps_i) / D over the kept candidate; its mean(eps) ~ eps_best / sqrt(D)
        assert std_grad == pytest.approx(dstd * eps_best / math.sqrt(D) / D, rel=0.15)
    else:
        assert abs(std_grad) < 0.15 * dstd * eps_best / math.sqrt(D) / D


def test_sample_action_executes_the_clipped_sample_and_passes_its_gradient_straight_through():
    """a = clip(m + s * eps, -1, 1) in value, with the unclipped sample's gradient: d a / d m = 1 and
    d a / d s = eps for every sample, also for the samples beyond the edge (here about 40% of them)."""
    N, m0, s0 = 20_000, 0.9, 0.6
    mean = torch.full((N, 1), m0, requires_grad=True)
    std = torch.full((N, 1), s0, requires_grad=True)
    a = focus.sample_action(mean, std, torch.Generator().manual_seed(0))
    eps = torch.randn(N, 1, generator=torch.Generator().manual_seed(0))    # the same draw
    torch.testing.assert_close(a, (m0 + s0 * eps).clamp(-1, 1))            # the executed action
    assert 0.3 < (m0 + s0 * eps > 1).float().mean() < 0.5                  # many samples beyond the edge
    a.sum().backward()
    torch.testing.assert_close(mean.grad, torch.ones(N, 1))
    torch.testing.assert_close(std.grad, eps)                              # not 0 beyond the edge


@pytest.mark.actor_loss
def test_entropy_is_the_policy_entropy_with_prompts_and_states_detached():
    """Focus.entropy = normal_entropy of pi_phi2(sg(s_t), sg(u_t))'s std at the imagined states: it trains
    pi_phi2 but sends no gradient to pi_phi1 (through u) nor back through the imagined states."""
    cfg = small_cfg()
    wm, agent, post = make_models(cfg)
    traj = agent.imagine(wm, flat_start(post), torch.Generator().manual_seed(0))
    u = traj["u"].clone().requires_grad_(True)                      # stands in for a prompt with a graph
    ent = agent.entropy(dict(traj, u=u))
    H, N = traj["reward"].shape
    assert ent.shape == (H, N)
    with torch.no_grad():
        _, std = agent.policy(traj["feat"][:-1], traj["u"])
    torch.testing.assert_close(ent, normal_entropy(std))
    agent.zero_grad(set_to_none=True)
    wm.zero_grad(set_to_none=True)
    ent.sum().backward()
    assert u.grad is None                                            # sg(u)
    assert all(p.grad is None for p in agent.preference.parameters())
    assert all(p.grad is None for p in wm.parameters())              # sg(s_t): nothing flows into the dynamics
    assert sum(p.grad.abs().sum() for p in agent.interaction.parameters() if p.grad is not None) > 0
    flat = Focus(wm.rssm.feat_dim, ACTION_DIM, UNITS, small_cfg(preference="off"))
    assert flat.entropy(dict(traj, u=None)).shape == (H, N)          # no prompt: u is None


# ==============================================================================================
# The agent: preference off, imagination shapes, gradient flow, learning, determinism
# ==============================================================================================

def test_preference_off_is_a_flat_actor():
    """With preference="off": N_c = 1, no prompts (u is None), L_div = L_cst = 0, the usual shapes and finite
    metrics without pref_freq; the update trains the actor and leaves the preference policy untouched."""
    cfg = small_cfg(preference="off")
    wm, agent, post = make_models(cfg)
    assert agent.n_c == 1
    start = flat_start(post)
    N, F, H = start["deter"].shape[0], wm.rssm.feat_dim, cfg.horizon
    assert agent.sample_prompts(wm.rssm.feat(start)) == (None, None, None)
    traj = agent.imagine(wm, start, torch.Generator().manual_seed(0))
    assert traj["feat"].shape == (H + 1, N, F)
    assert traj["value"].shape == (H + 1, N)
    assert traj["reward"].shape == (H, N) and traj["cont"].shape == (H, N)
    assert traj["u"] is None
    assert traj["div"].item() == 0.0 and traj["cst"].item() == 0.0
    pref_before = copy.deepcopy(agent.preference.state_dict())
    actor_before = copy.deepcopy(agent.interaction.state_dict())
    metrics = agent.update(wm, post, torch.Generator().manual_seed(1))
    assert metrics["L_div"] == 0.0 and metrics["L_cst"] == 0.0
    for key in ("actor_loss", "critic_loss", "imag_return", "policy_entropy"):
        assert math.isfinite(metrics[key])
    assert "pref_freq" not in metrics
    # the (unused) preference policy is not trained; the flat actor is
    assert all(torch.equal(v, agent.preference.state_dict()[k]) for k, v in pref_before.items())
    assert any(not torch.equal(v, agent.interaction.state_dict()[k]) for k, v in actor_before.items())


@pytest.mark.imagine
def test_imagination_shapes_with_four_candidates():
    """imagine with N_c = 4: trajectory and step-0 [N_c, N, ...] shapes, detached 0/1 chosen prompts,
    s_0 = the start state, L_div <= 0 <= L_cst, and states and rewards that keep the actor's graph."""
    cfg = small_cfg(n_c=4)
    wm, agent, post = make_models(cfg)
    start = flat_start(post)
    N, F, H, D = start["deter"].shape[0], wm.rssm.feat_dim, cfg.horizon, ACTION_DIM
    traj = agent.imagine(wm, start, torch.Generator().manual_seed(0))
    assert traj["feat"].shape == (H + 1, N, F)
    assert traj["value"].shape == (H + 1, N)
    assert traj["reward"].shape == (H, N)
    assert traj["cont"].shape == (H, N)
    assert traj["u"].shape == (H, N, D)
    assert not traj["u"].requires_grad                                 # chosen prompts are detached
    hard = traj["u"].round()
    assert ((hard == 0) | (hard == 1)).all() and (traj["u"] - hard).abs().max() < 1e-6
    torch.testing.assert_close(traj["feat"][0], wm.rssm.feat(start))  # starts at the posterior state
    first = traj["first"]
    for key in ("mean", "std", "u"):
        assert first[key].shape == (cfg.n_c, N, D)
    assert first["u_units"].shape == first["probs"].shape == (cfg.n_c, N, len(UNITS))
    assert traj["div"].shape == () and traj["cst"].shape == ()
    assert traj["div"].item() <= 0 <= traj["cst"].item()
    # the returns are back-propagated through the dynamics: the trajectory keeps the actor's graph
    assert traj["feat"][1:].requires_grad and traj["reward"].requires_grad


def test_imag_starts_subset():
    cfg = small_cfg(imag_starts=10)
    wm, agent, post = make_models(cfg)
    seen = []
    real_imagine = agent.imagine
    agent.imagine = lambda wm_, start, gen=None: seen.append(start["deter"].shape[0]) or real_imagine(wm_, start, gen)
    agent.update(wm, post, torch.Generator().manual_seed(0))
    assert seen == [10]


def capture_grads_at_actor_step(agent, wm):
    """Wrap actor_opt.step: record every gradient at the moment of the actor step."""
    snap = {}
    real_step = agent.actor_opt.step

    def step(*args, **kwargs):
        clone = lambda ps: [None if p.grad is None else p.grad.clone() for p in ps]
        snap["actor"] = clone(agent.interaction.parameters())
        snap["pref"] = clone(agent.preference.parameters())
        snap["critic"] = clone(agent.critic.parameters())
        snap["wm"] = clone(wm.parameters())
        return real_step(*args, **kwargs)
    agent.actor_opt.step = step
    return snap


def randomise_heads(wm, agent):
    """Reward and critic output layers start at zero; make them depend on the state."""
    with torch.no_grad():
        wm.reward.net[-1].weight.normal_(0.0, 0.1)
        agent.critic.net[-1].weight.normal_(0.0, 0.1)


def test_update_gradient_flow():
    cfg = small_cfg()
    wm, agent, post = make_models(cfg)
    randomise_heads(wm, agent)
    wm.zero_grad(set_to_none=True)
    before = {name: copy.deepcopy(m.state_dict()) for name, m in
              (("wm", wm), ("actor", agent.interaction), ("pref", agent.preference),
               ("critic", agent.critic), ("slow", agent.slow_critic))}
    snap = capture_grads_at_actor_step(agent, wm)
    metrics = agent.update(wm, post, torch.Generator().manual_seed(0))
    assert all(math.isfinite(v) for v in metrics.values() if isinstance(v, float))

    changed = lambda name, m: any(not torch.equal(v, m.state_dict()[k]) for k, v in before[name].items())
    # the actor step leaves the world model bit-identical, and writes no gradient into it
    assert all(torch.equal(v, wm.state_dict()[k]) for k, v in before["wm"].items())
    assert all(p.grad is None for p in wm.parameters())
    assert all(g is None for g in snap["wm"])
    # the actor loss reaches phi2 and phi1 (through u), not the critic
    assert all(g is not None for g in snap["actor"]) and sum(g.abs().sum() for g in snap["actor"]) > 0
    assert all(g is not None for g in snap["pref"]) and sum(g.abs().sum() for g in snap["pref"]) > 0
    assert all(g is None for g in snap["critic"])
    assert changed("actor", agent.interaction) and changed("pref", agent.preference)
    # the critic is trained; its target is sg(V^lambda): the critic loss adds nothing to the actor's gradients
    assert changed("critic", agent.critic) and changed("slow", agent.slow_critic)
    for g_then, p in zip(snap["actor"] + snap["pref"], list(agent.interaction.parameters()) + list(agent.preference.parameters())):
        assert torch.equal(g_then, p.grad)
    # frozen() gives back requires_grad
    assert all(p.requires_grad for p in wm.parameters()) and all(p.requires_grad for p in agent.critic.parameters())
    assert not any(p.requires_grad for p in agent.slow_critic.parameters())


def test_return_alone_reaches_the_preference_policy():
    # without L_div, L_cst and entropy, phi1 still gets a gradient: V^lambda reaches it through the
    # straight-through u that conditions pi_phi2 (Section 3.3: "we do not stop the gradient at u_n")
    cfg = small_cfg(div_scale=0.0, cst_scale=0.0, eta=0.0)
    wm, agent, post = make_models(cfg)
    randomise_heads(wm, agent)
    snap = capture_grads_at_actor_step(agent, wm)
    agent.update(wm, post, torch.Generator().manual_seed(0))
    assert sum(g.abs().sum() for g in snap["pref"] if g is not None) > 1e-6


def test_entropy_term_does_not_reach_phi1_through_u():
    # H(a_t | s_t, sg(u_t)): with H = 1 the only state of the entropy term is the (detached) start
    # state, and with zero reward/critic output layers and no L_div / L_cst, phi1 can only get a
    # gradient from the entropy through u_0 -- which must be stopped.
    cfg = small_cfg(horizon=1, div_scale=0.0, cst_scale=0.0, eta=1.0)
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), ACTION_DIM, cfg)
    agent = Focus(wm.rssm.feat_dim, ACTION_DIM, UNITS, cfg)
    batch = random_batch(cfg.batch_size, cfg.batch_length, torch.Generator().manual_seed(0))
    with torch.no_grad():
        post, _ = wm.rssm.observe(wm.embed(batch["obs"]), batch["action"], batch["is_first"])
    snap = capture_grads_at_actor_step(agent, wm)
    agent.update(wm, post, torch.Generator().manual_seed(0))
    assert sum(g.abs().sum() for g in snap["actor"]) > 1e-3            # the entropy does train phi2
    assert sum(g.abs().sum() for g in snap["pref"] if g is not None) < 1e-6


def test_learns_a_toy_latent_problem():
    """A world model whose next deterministic state is the action itself and whose reward is the
    mean of that action: the optimum is a = +1 on every dimension, and the imagined reward must
    rise from ~0 towards 1. NOTE: actor_lr = critic_lr = 1e-3 (30x the default) to learn in ~100
    updates; div_scale = cst_scale = 0, since in this toy the diversity term works against the
    optimum (it wants selected dims to differ from unselected ones) and would pull the return down."""
    D = ACTION_DIM
    cfg = small_cfg(actor_lr=1e-3, critic_lr=1e-3, div_scale=0.0, cst_scale=0.0)
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), D, cfg)
    agent = Focus(wm.rssm.feat_dim, D, UNITS, cfg)
    toy_action_dynamics(wm, cfg, D)
    wm.cont_prob = lambda feat: torch.ones(feat.shape[:-1])

    g = torch.Generator().manual_seed(1)
    B, T = 2, 8
    stoch = torch.nn.functional.one_hot(torch.randint(0, 4, (B, T, 4), generator=g), 4).float()
    deter = torch.zeros(B, T, cfg.deter)
    deter[..., :D] = torch.rand(B, T, D, generator=g) * 2 - 1
    post = {"deter": deter, "stoch": stoch, "logprobs": torch.log(0.97 * stoch + 0.01)}

    gen = torch.Generator().manual_seed(2)
    rewards = [agent.update(wm, post, gen)["imag_reward"] for _ in range(100)]
    first, last = rewards[0], sum(rewards[-10:]) / 10
    assert abs(first) < 0.3, first
    assert last > first + 0.4 and last > 0.6, (first, last)
    with torch.no_grad():   # the learned interaction policy pushes every dim towards +1, whatever u
        feat = wm.rssm.feat(flat_start(post))
        for u in (torch.zeros(feat.shape[0], D), torch.ones(feat.shape[0], D)):
            mean, _ = agent.policy(feat, u)
            assert (mean.mean(0) > 0.5).all(), mean.mean(0)


def test_update_is_deterministic_under_a_generator():
    """Three updates under the same generator seed give identical metrics and weights whatever the global RNG;
    another generator seed gives another update."""
    cfg = small_cfg(imag_starts=12)
    runs = []
    for scramble in (0, 12345):
        wm, agent, post = make_models(cfg, seed=0)
        gen = torch.Generator().manual_seed(7)
        torch.manual_seed(scramble)   # the global RNG must play no part
        runs.append(([agent.update(wm, post, gen) for _ in range(3)], agent.state_dict()))
    (m1, s1), (m2, s2) = runs
    assert m1 == m2
    assert all(torch.equal(v, s2[k]) for k, v in s1.items())
    # and a different generator seed gives a different update
    wm, agent, post = make_models(cfg, seed=0)
    assert agent.update(wm, post, torch.Generator().manual_seed(8)) != m1[0]


# ==============================================================================================
# Fixes of the learning issue: sg(s) as policy input, L_div / L_cst per pair and dimension
# ==============================================================================================

@pytest.mark.imagine
def test_policy_inputs_are_detached_in_imagination():
    # DreamerV3's actor(sg(s)): the imagined states carry the graph of the dynamics (the return is
    # back-propagated through them), but neither policy sees that graph through its input.
    cfg = small_cfg()
    wm, agent, post = make_models(cfg)
    seen = []
    real_policy, real_prompts = agent.policy, agent.sample_prompts
    agent.policy = lambda feat, u: seen.append(("policy", feat.requires_grad)) or real_policy(feat, u)
    agent.sample_prompts = lambda feat, g=None, n=None: seen.append(("prompt", feat.requires_grad)) or real_prompts(feat, g, n)
    traj = agent.imagine(wm, flat_start(post), torch.Generator().manual_seed(0))
    assert traj["feat"][1:].requires_grad                               # the states do carry a graph
    assert len(seen) == 2 * cfg.horizon
    assert not any(grad for _, grad in seen), seen


@pytest.mark.imagine
def test_return_reaches_earlier_actions_through_the_dynamics_only():
    # s_2 = f(s_1, a_1), a_1 = pi(s_1), s_1 = f(s_0, a_0). With sg(s_1) as the policy's input, the
    # actor's gradient of s_2 has no term d pi / d s_1 * d s_1 / d theta: it is the same gradient
    # as with s_1 detached by hand before the policy call (without the fix, the two differ).
    cfg = small_cfg(horizon=2, n_c=1, preference="off")
    wm, agent, post = make_models(cfg)
    start = flat_start(post)
    grads = []
    for cut in (False, True):
        real_policy = agent.policy

        def policy(feat, u, real_policy=real_policy, cut=cut):
            return real_policy(feat.detach() if cut else feat, u)
        agent.policy = policy
        agent.interaction.zero_grad(set_to_none=True)
        traj = agent.imagine(wm, start, torch.Generator().manual_seed(0))
        traj["feat"][2].sum().backward()
        grads.append([p.grad.clone() for p in agent.interaction.parameters()])
        agent.policy = real_policy
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


def test_per_pair_and_dim_is_the_sum_divided_and_does_not_grow_with_action_dim():
    g = torch.Generator().manual_seed(0)
    N_c, B = 4, 3
    means, stds = torch.rand(N_c, B, 1, generator=g) * 2 - 1, torch.rand(N_c, B, 1, generator=g) + 0.1
    us = (torch.rand(N_c, B, 1, generator=g) < 0.5).float()
    us[0], us[1] = 1.0, 0.0                                             # both kinds of pairs occur
    per = {}
    for D in (1, 6, 21):
        mean, std, u = means.expand(N_c, B, D), stds.expand(N_c, B, D), us.expand(N_c, B, D)
        div, cst = diversity_loss(mean, std, u), consistency_loss(mean, std, u)
        per[D] = (per_pair_and_dim(div, N_c, D), per_pair_and_dim(cst, N_c, D), div, cst)
        torch.testing.assert_close(per[D][0], div / (N_c * N_c * D))
    for D in (6, 21):
        torch.testing.assert_close(per[D][0], per[1][0])                # the mean does not grow with D
        torch.testing.assert_close(per[D][1], per[1][1])
        torch.testing.assert_close(per[D][2], D * per[1][2])            # the literal sum does
    assert per[1][0] < 0 < per[1][1]


def test_mean_normalised_terms_are_bounded_by_the_largest_per_dimension_kl():
    # every KL term is bounded, since mean = tanh(.) in [-1, 1] and std in [0.1, 1]; the normalised
    # losses are means of such terms times indicators in [0, 1]
    g = torch.Generator().manual_seed(1)
    N_c, B, D = 4, 64, 21
    mean = torch.rand(N_c, B, D, generator=g) * 2 - 1
    std = torch.rand(N_c, B, D, generator=g) * 0.9 + 0.1
    u = (torch.rand(N_c, B, D, generator=g) < 0.5).float()
    kl_max = math.log(1 / 0.1) + (1 + 4) / (2 * 0.1 ** 2) - 0.5
    div = per_pair_and_dim(diversity_loss(mean, std, u), N_c, D)
    cst = per_pair_and_dim(consistency_loss(mean, std, u), N_c, D)
    assert -kl_max <= div.item() <= 0 <= cst.item() <= kl_max


@pytest.mark.parametrize("norm", ["mean", "sum"])
def test_update_uses_the_chosen_div_cst_normalisation(norm):
    """imagine's L_div and L_cst are the Eq. 3-4 sums of its step-0 (mean, std, u) whatever div_cst_norm;
    Focus.update logs them divided by N_c^2 D with div_cst_norm="mean", as they are with "sum" (and weighs them
    so: test_update_actor_loss_recomputed_from_what_it_imagined)."""
    cfg = small_cfg(div_cst_norm=norm)
    wm, agent, post = make_models(cfg)
    seen = record_imagination(agent)
    metrics = agent.update(wm, post, torch.Generator().manual_seed(0))
    traj = seen["traj"]
    f = traj["first"]
    torch.testing.assert_close(traj["div"], diversity_loss(f["mean"], f["std"], f["u"]))
    torch.testing.assert_close(traj["cst"], consistency_loss(f["mean"], f["std"], f["u"]))
    scale = cfg.n_c * cfg.n_c * ACTION_DIM if norm == "mean" else 1
    assert metrics["L_div"] == pytest.approx(traj["div"].item() / scale, rel=1e-6)
    assert metrics["L_cst"] == pytest.approx(traj["cst"].item() / scale, rel=1e-6)
    assert metrics["L_div"] < 0 < metrics["L_cst"]


def test_imagination_weights_are_the_discounted_survival_probabilities():
    g = torch.Generator().manual_seed(0)
    H, N, gamma = 6, 5, 0.9
    cont = torch.rand(H, N, generator=g).requires_grad_(True)
    w = imagination_weights(cont, gamma)
    for t in range(H):
        for n in range(N):
            want = 1.0
            for j in range(t):
                want *= gamma * cont[j, n].item()
            assert w[t, n].item() == pytest.approx(want, rel=1e-5)
    assert not w.requires_grad                                            # constants in the losses


@pytest.mark.rssm_step
def test_imagining_n_c_actions_from_one_shared_state_equals_repeating_the_state():
    # imagine_step(state [N], action [N_c, N]) broadcasts the shared state (W_h h computed once in the
    # GRU); it must give what the same step gives on the state repeated N_c times, sample for sample
    cfg = small_cfg()
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), ACTION_DIM, cfg)
    batch = random_batch(cfg.batch_size, cfg.batch_length, torch.Generator().manual_seed(0))
    with torch.no_grad():   # posterior states from the filter alone (no world-model loss needed)
        post, _ = wm.rssm.observe(wm.embed(batch["obs"]), batch["action"], batch["is_first"])
    state = flat_start(post)
    N, N_c = state["deter"].shape[0], 4
    action = torch.rand(N_c, N, ACTION_DIM, generator=torch.Generator().manual_seed(1)) * 2 - 1
    shared = wm.rssm.imagine_step(state, action, torch.Generator().manual_seed(2))
    rep = {k: v.expand(N_c, *v.shape).flatten(0, 1) for k, v in state.items()}
    flat = wm.rssm.imagine_step(rep, action.flatten(0, 1), torch.Generator().manual_seed(2))
    for k in ("deter", "stoch", "logprobs"):
        assert shared[k].shape == (N_c, *state[k].shape)
        torch.testing.assert_close(shared[k], flat[k].unflatten(0, (N_c, N)), rtol=1e-5, atol=1e-5)


def test_first_update_imagines_what_commit_55544c0_imagined():
    """The speed work in imagination (pi_phi1 run once for its N_c prompts, the shared state broadcast
    against N_c actions) changes no number: the forward quantities of one seeded update equal those
    recorded with commit 55544c0 (the learning fixes since then change gradients and loss weights,
    not these), with the literal Eq. 3-4 sums."""
    cfg = small_cfg(wm_lr=1e-4, gamma=0.99, div_cst_norm="sum")
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), ACTION_DIM, cfg)
    agent = Focus(wm.rssm.feat_dim, ACTION_DIM, UNITS, cfg)
    batch = random_batch(4, 8, torch.Generator().manual_seed(0))
    with torch.no_grad():
        wm.reward.net[-1].weight.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(3))
        agent.critic.net[-1].weight.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(4))
    post, _ = wm.update(batch)
    m = agent.update(wm, post, torch.Generator().manual_seed(5))
    recorded = dict(imag_return=0.3345763683319092, imag_reward=0.16192501783370972, L_div=-0.16235843300819397,
                    L_cst=0.06421881169080734, policy_entropy=3.9924533367156982, value_error=0.23647823929786682)
    for k, v in recorded.items():
        assert m[k] == pytest.approx(v, rel=1e-5), k


# Two seeded world-model + actor-critic updates per configuration, recorded at commit 580524c (before the
# speed work of the throughput issue): every optimisation since must give these numbers to float tolerance.
RECORDED_AT_580524C = {
    "focus": [
        dict(actor_loss=-0.12151127308607101, critic_loss=4.25573205947876, actor_grad_norm=0.1043630838394165,
                     critic_grad_norm=1.6234530210494995, imag_return=0.33001402020454407,
                     L_div=-0.0033824669662863016, L_cst=0.0013378920266404748, action_std=0.9159809350967407,
                     return_scale=1.0, value_error=0.23554006218910217, policy_entropy=3.992668867111206,
                     wm_loss=9.538331031799316, wm_grad_norm=6.524103164672852),
        dict(actor_loss=-0.1519150584936142, critic_loss=4.387712001800537, actor_grad_norm=0.10656704753637314,
                     critic_grad_norm=1.6374847888946533, imag_return=0.38221392035484314,
                     L_div=-0.002425179583951831, L_cst=0.0009869333589449525, action_std=0.9168318510055542,
                     return_scale=1.0, value_error=0.2261473834514618, policy_entropy=3.9964988231658936,
                     wm_loss=9.909122467041016, wm_grad_norm=6.516278266906738),
    ],
    "flat": [
        dict(actor_loss=-0.11327794939279556, critic_loss=4.474365711212158, actor_grad_norm=0.07047387212514877,
                     critic_grad_norm=1.5565968751907349, imag_return=0.3008170425891876, L_div=0.0, L_cst=0.0,
                     action_std=0.8750622868537903, return_scale=1.0, value_error=0.3299793004989624,
                     policy_entropy=3.8537967205047607, wm_loss=9.321267127990723, wm_grad_norm=6.5507121086120605),
        dict(actor_loss=-0.138864666223526, critic_loss=4.404282569885254, actor_grad_norm=0.05014050006866455,
                     critic_grad_norm=1.4255424737930298, imag_return=0.3402751088142395, L_div=0.0, L_cst=0.0,
                     action_std=0.8788694143295288, return_scale=1.0, value_error=0.2970349192619324,
                     policy_entropy=3.8671398162841797, wm_loss=9.396827697753906, wm_grad_norm=6.339858055114746),
    ],
    "resample": [
        dict(actor_loss=-0.10233816504478455, critic_loss=4.157750606536865, actor_grad_norm=0.09181337803602219,
                     critic_grad_norm=1.5045822858810425, imag_return=0.20600152015686035,
                     L_div=-0.0033824669662863016, L_cst=0.0013378920266404748, action_std=0.9180633425712585,
                     return_scale=1.0, value_error=0.32662245631217957, policy_entropy=4.000302791595459,
                     wm_loss=9.538331031799316, wm_grad_norm=6.524103164672852),
        dict(actor_loss=-0.11565463244915009, critic_loss=4.251152992248535, actor_grad_norm=0.08622298389673233,
                     critic_grad_norm=1.4792747497558594, imag_return=0.2495156228542328,
                     L_div=-0.0035067901480942965, L_cst=0.0016340073198080063, action_std=0.9185398817062378,
                     return_scale=1.0, value_error=0.3558475971221924, policy_entropy=4.002386569976807,
                     wm_loss=9.909122467041016, wm_grad_norm=6.516278266906738),
    ],
    "gumbel_topk": [
        dict(actor_loss=-0.12297240644693375, critic_loss=4.270921230316162, actor_grad_norm=0.1157633364200592,
                     critic_grad_norm=1.596230149269104, imag_return=0.3401198089122772,
                     L_div=-0.003360192524269223, L_cst=0.005057892762124538, action_std=0.9157611727714539,
                     return_scale=1.0, value_error=0.23989352583885193, policy_entropy=3.991682529449463,
                     wm_loss=9.538331031799316, wm_grad_norm=6.524103164672852),
        dict(actor_loss=-0.1584388166666031, critic_loss=4.387702941894531, actor_grad_norm=0.0977771207690239,
                     critic_grad_norm=1.6335320472717285, imag_return=0.40076667070388794,
                     L_div=-0.002401941455900669, L_cst=0.0030478218104690313, action_std=0.9164636731147766,
                     return_scale=1.0, value_error=0.23636174201965332, policy_entropy=3.993708848953247,
                     wm_loss=9.909122467041016, wm_grad_norm=6.516278266906738),
    ],
}


@pytest.mark.parametrize("case", sorted(RECORDED_AT_580524C))
def test_two_updates_give_the_numbers_of_commit_580524c(case):
    """The speed work on the actor-critic update (no-grad candidate selection, fast small softmax, the
    shared state's half of the first layers computed once) changes no number: two seeded updates of the
    world model and the agent give the losses and gradient norms that commit 580524c gave, for FOCUS, the
    flat variant, and the resample and Gumbel top-k paths."""
    changes = {"focus": {}, "flat": {"preference": "off"}, "resample": {"candidate_action": "resample"},
               "gumbel_topk": {"prompt_sampler": "gumbel_topk"}}[case]
    cfg = small_cfg(wm_lr=3e-4, **changes)   # the world model's rate at 580524c (the tiny default then)
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), ACTION_DIM, cfg)
    agent = Focus(wm.rssm.feat_dim, ACTION_DIM, UNITS, cfg)
    with torch.no_grad():   # non-zero reward and value heads, so that every path carries numbers
        wm.reward.net[-1].weight.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(3))
        agent.critic.net[-1].weight.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(5)
    for i, want in enumerate(RECORDED_AT_580524C[case]):
        post, m = wm.update(random_batch(4, 8, torch.Generator().manual_seed(i)))
        m.update(agent.update(wm, post, g))
        for k, v in want.items():
            assert m[k] == pytest.approx(v, rel=1e-4, abs=1e-7), (i, k)


@pytest.mark.parametrize("div_std", ["grad", "detach"])
def test_div_std_detach_leaves_l_div_a_gradient_into_the_means_only(div_std):
    """--div_std detach: L_div of step 0 sends no gradient into the policy's std at step 0 (Eq. 3's
    KLs see the std as a constant) but still into the means and, through u, the preference policy;
    the value of L_div (the Eq. 3 sum) is unchanged. With grad (Eq. 3 as printed) it reaches the std too."""
    cfg = small_cfg(div_std=div_std)
    wm, agent, post = make_models(cfg)
    randomise_heads(wm, agent)
    traj = agent.imagine(wm, flat_start(post), torch.Generator().manual_seed(0))
    first = traj["first"]
    g_mean, g_std, g_probs = torch.autograd.grad(traj["div"], [first["mean"], first["std"], first["probs"]],
                                                 allow_unused=True, retain_graph=True)
    assert g_mean.abs().sum() > 0 and g_probs.abs().sum() > 0
    assert (g_std is None or g_std.abs().sum() == 0) == (div_std == "detach")
    torch.testing.assert_close(traj["div"], diversity_loss(first["mean"], first["std"], first["u"]))


def test_l_div_and_l_cst_reach_both_policies_through_the_indicators_and_the_policy_input():
    """Section 3.3, "we do not stop the gradient at u_n": L_div and L_cst of step 0 each send a gradient into
    the interaction policy and, through the straight-through u, into pi_phi1's probabilities, along both of
    u's paths: the indicators I(u = 1) = u, I(u = 0) = 1 - u, and u as pi_phi2's input. The gradient into
    the probabilities is autograd of Eq. 3-4 with that u, not of Eq. 3-4 with the indicators held constant."""
    cfg = small_cfg()
    wm, agent, post = make_models(cfg)
    randomise_heads(wm, agent)
    traj = agent.imagine(wm, flat_start(post), torch.Generator().manual_seed(0))
    first = traj["first"]
    interaction = list(agent.interaction.parameters())
    for term, loss in (("div", diversity_loss), ("cst", consistency_loss)):
        got, *g_pi = torch.autograd.grad(traj[term], [first["probs"], *interaction], allow_unused=True, retain_graph=True)
        assert sum(g.abs().sum() for g in g_pi if g is not None) > 0, term
        # the literal constructions: indicators with and without their straight-through gradient
        (through_input,) = torch.autograd.grad(loss(first["mean"], first["std"], first["u"].detach()),
                                               first["probs"], retain_graph=True)
        (through_both,) = torch.autograd.grad(loss(first["mean"], first["std"], first["u"]),
                                              first["probs"], retain_graph=True)
        assert through_input.abs().sum() > 0                           # the policy's input carries a pull
        assert not torch.allclose(through_input, through_both)         # and the indicators another
        torch.testing.assert_close(got, through_both)
        torch.testing.assert_close(traj[term], loss(first["mean"], first["std"], first["u"]))


def one_gated_update(spread=None, **flags):
    """One Focus.update of a fresh agent under small_cfg(**flags) -> (metrics, its parameters after the step),
    imagined in an untrained world model (zero-initialised heads: every return 0).
    spread: set ReturnNorm's EMAs to returns that have spread by that much, as a run would have them."""
    cfg = small_cfg(**flags)
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), ACTION_DIM, cfg)
    agent = Focus(wm.rssm.feat_dim, ACTION_DIM, UNITS, cfg)
    if spread is not None:
        agent.retnorm.lo.fill_(-spread / 2)
        agent.retnorm.hi.fill_(spread / 2)
    batch = random_batch(cfg.batch_size, cfg.batch_length, torch.Generator().manual_seed(0))
    with torch.no_grad():
        post, _ = wm.rssm.observe(wm.embed(batch["obs"]), batch["action"], batch["is_first"])
    m = agent.update(wm, post, torch.Generator().manual_seed(0))
    return m, [p.detach().clone() for p in agent.parameters()]


def test_div_cst_gate_is_zero_while_the_returns_do_not_spread_and_one_once_they_do():
    """--div_cst_gate weighs L_div, L_cst by min(1, P95 - P5) of the returns (ReturnNorm's EMAs): with every
    return 0 (an untrained world model's zero-initialised heads; 0 to about 1e-7, so the gate is about 1e-9)
    one update equals the update with div_scale = cst_scale = 0 to float rounding, where without the gate L_div
    moves the policy; with a spread of 1 or more it equals the update without the gate, bit for bit."""
    gated, p_gated = one_gated_update(div_cst_gate=True)
    off, p_off = one_gated_update(div_scale=0.0, cst_scale=0.0)
    plain, p_plain = one_gated_update(div_cst_gate=False)
    assert abs(gated["imag_return"]) < 1e-4 and gated["L_div"] != 0.0   # returns 0, L_div itself is not
    gap = lambda ps, qs: max((a - b).abs().max().item() for a, b in zip(ps, qs))
    assert gap(p_gated, p_off) < 1e-7 < 1e-5 < gap(p_gated, p_plain)   # without the gate L_div moves the policy
    spread_gated, p_sg = one_gated_update(spread=2.0, div_cst_gate=True)
    spread_plain, p_sp = one_gated_update(spread=2.0, div_cst_gate=False)
    assert all(torch.equal(a, b) for a, b in zip(p_sg, p_sp)) and spread_gated["actor_loss"] == spread_plain["actor_loss"]
    # the metric says what the gate gave: about 0 with every return 0, 1 once they spread (absent without the gate)
    assert gated["div_cst_gate"] < 1e-6 and spread_gated["div_cst_gate"] == 1.0 and "div_cst_gate" not in plain
