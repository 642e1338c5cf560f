"""Tests for world_model.py: symlog/two-hot, Eq. 8's KL terms, the RSSM, the heads, the Eq. 8 loss.

Each equation is checked against a slow, literal transcription written with Python loops over
scalars (`math`, Python floats), never against a second vectorised torch version: an instructor
can blank out a function between `# BEGIN ASSIGNMENT` and `# END ASSIGNMENT` and a student must
match the literal reference. Select the assignment tests with `-m symlog_twohot` or `-m kl_losses`.
"""

import dataclasses
import math
import shutil
import time

import pytest
import torch
import torch.nn.functional as F

import envs
import world_model
from config import Config
from world_model import (RSSM, LayerNormGRU, TwoHotHead, WorldModel, kl_losses, symexp, symlog,
                         twohot)


def small_cfg(**overrides):
    """The tiny preset shrunk further, so that every test builds its model in milliseconds."""
    return dataclasses.replace(Config(), deter=32, hidden=32, stoch_groups=4, stoch_classes=4, **overrides)


def random_batch(B, T, obs_shape, action_dim, seed=0):
    """A [B, T] batch in the layout WorldModel.loss expects, from its own generator."""
    g = torch.Generator().manual_seed(seed)
    if len(obs_shape) == 3:
        obs = torch.randint(0, 256, (B, T, *obs_shape), generator=g, dtype=torch.uint8)
    else:
        obs = torch.randn(B, T, *obs_shape, generator=g) * 3
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "obs": obs,                                                          # [B, T, ...]
        "action": torch.rand(B, T, action_dim, generator=g) * 2 - 1,         # [B, T, A]
        "reward": torch.rand(B, T, generator=g) * 2,                         # [B, T]
        "is_first": is_first,                                                # [B, T]
        "cont": torch.ones(B, T),                                            # [B, T]
    }


# =============================================================================================
# Literal references: plain Python over scalars
# =============================================================================================

def symlog_literal(x):
    return math.copysign(math.log1p(abs(x)), x)


def symexp_literal(y):
    return math.copysign(math.expm1(abs(y)), y)


def twohot_literal(x, bins):
    """One scalar x, a list of ascending bins -> list of K weights."""
    K = len(bins)
    w = [0.0] * K
    if x <= bins[0]:
        w[0] = 1.0
    elif x >= bins[-1]:
        w[K - 1] = 1.0
    else:
        for k in range(K - 1):
            if bins[k] <= x < bins[k + 1]:
                w[k] = (bins[k + 1] - x) / (bins[k + 1] - bins[k])
                w[k + 1] = 1.0 - w[k]
                break
    return w


def log_softmax_literal(row):
    """A list of logits -> list of log-probabilities (max-subtracted log-sum-exp)."""
    m = max(row)
    lse = m + math.log(sum(math.exp(v - m) for v in row))
    return [v - lse for v in row]


def unimix_probs_literal(raw, groups, classes, unimix):
    """Raw network outputs (a list of G*K floats) -> [G][K] probabilities: the softmax of each group
    mixed with 1% (unimix) uniform, (1 - unimix) * softmax + unimix / K."""
    out = []
    for g in range(groups):
        soft = [math.exp(v) for v in log_softmax_literal(raw[g * classes:(g + 1) * classes])]
        out.append([(1 - unimix) * p + unimix / classes for p in soft])
    return out


def step_kls_literal(post, prior):
    """post, prior: nested lists [B][T][G][K] of logits -> [B][T] of KL(post || prior) summed over G."""
    out = []
    for b in range(len(post)):
        row = []
        for t in range(len(post[b])):
            kl = 0.0
            for g in range(len(post[b][t])):
                logp = log_softmax_literal(post[b][t][g])
                logq = log_softmax_literal(prior[b][t][g])
                for k in range(len(logp)):
                    kl += math.exp(logp[k]) * (logp[k] - logq[k])
            row.append(kl)
        out.append(row)
    return out


def kl_loss_literal(post, prior, free_nats):
    """Eq. 8 with free bits: mean over (b, t) of max(free_nats, sum_g KL_g)."""
    kls = step_kls_literal(post, prior)
    total, n = 0.0, 0
    for row in kls:
        for kl in row:
            total += max(free_nats, kl)
            n += 1
    return total / n


# =============================================================================================
# 1-2. symlog, symexp, twohot
# =============================================================================================

SCALARS = [0.0, -0.0, 1e-7, -1e-7, 0.3, -0.3, 1.0, -1.0, 2.5, -2.5, 17.0, -17.0, 1e3, -1e3, 1e6, -1e6]


@pytest.mark.symlog_twohot
def test_symlog_matches_literal():
    """symlog(x) = sign(x) ln(1 + |x|) matches the literal in float64 and float32 for x from 0 to +-1e6;
    symlog(0) = 0."""
    got = symlog(torch.tensor(SCALARS, dtype=torch.float64)).tolist()
    for x, y in zip(SCALARS, got):
        assert math.isclose(y, symlog_literal(x), rel_tol=1e-12, abs_tol=1e-300), x
    got32 = symlog(torch.tensor(SCALARS)).tolist()
    for x, y in zip(SCALARS, got32):
        assert math.isclose(y, symlog_literal(x), rel_tol=1e-6, abs_tol=1e-12), x
    assert symlog(torch.tensor(0.0)).item() == 0.0


@pytest.mark.symlog_twohot
def test_symexp_matches_literal():
    """symexp(y) = sign(y) (exp(|y|) - 1) matches the literal in float64; symexp(0) = 0."""
    ys = [0.0, 1e-7, -1e-7, 0.3, -0.3, 1.0, -1.0, 5.0, -5.0, 13.8, -13.8]
    got = symexp(torch.tensor(ys, dtype=torch.float64)).tolist()
    for y, x in zip(ys, got):
        assert math.isclose(x, symexp_literal(y), rel_tol=1e-12, abs_tol=1e-300), y
    assert symexp(torch.tensor(0.0)).item() == 0.0


@pytest.mark.symlog_twohot
def test_symexp_inverts_symlog():
    """symexp(symlog(x)) = x in float64 and float32, for x from 0 to +-1e6."""
    x = torch.tensor(SCALARS, dtype=torch.float64)
    torch.testing.assert_close(symexp(symlog(x)), x, rtol=1e-12, atol=1e-15)
    x32 = torch.tensor(SCALARS)
    torch.testing.assert_close(symexp(symlog(x32)), x32, rtol=1e-5, atol=1e-7)


UNIFORM_BINS = [-2.0, -1.0, 0.0, 1.0, 2.0]
NONUNIFORM_BINS = [-3.0, -1.0, -0.5, 0.0, 0.1, 2.0, 10.0]


@pytest.mark.symlog_twohot
@pytest.mark.parametrize("bins, xs", [
    # exactly on every bin, between bins, below bins[0], above bins[-1]
    (UNIFORM_BINS, [-2.0, -1.0, 0.0, 1.0, 2.0, 0.25, -1.5, 1.999, -0.001, -5.0, 7.0, -2.0001, 2.0001]),
    (NONUNIFORM_BINS, [-3.0, -0.5, 0.1, 10.0, -2.0, -0.75, 0.05, 1.0, 9.99, 3.0, -100.0, 100.0]),
])
def test_twohot_matches_literal(bins, xs):
    """twohot(x, bins) [N, K] equals the literal weights (linear between the two neighbouring bins, one-hot at
    or beyond the ends), on uniform and non-uniform bins, in float64 and float32."""
    got = twohot(torch.tensor(xs, dtype=torch.float64), torch.tensor(bins, dtype=torch.float64))
    assert got.shape == (len(xs), len(bins))
    for i, x in enumerate(xs):
        ref = twohot_literal(x, bins)
        for k in range(len(bins)):
            assert math.isclose(got[i, k].item(), ref[k], abs_tol=1e-12), (x, k, got[i].tolist(), ref)
    # float32, as used by the heads
    got32 = twohot(torch.tensor(xs), torch.tensor(bins))
    for i, x in enumerate(xs):
        ref = twohot_literal(x, bins)
        for k in range(len(bins)):
            assert math.isclose(got32[i, k].item(), ref[k], abs_tol=1e-5), (x, k)


@pytest.mark.symlog_twohot
def test_twohot_end_bins_are_one_hot():
    """x at or beyond the first (last) bin puts all its weight on that bin: a one-hot row."""
    bins = torch.tensor(NONUNIFORM_BINS, dtype=torch.float64)
    got = twohot(torch.tensor([-1e9, bins[0].item(), bins[-1].item(), 1e9], dtype=torch.float64), bins)
    assert got[0].tolist() == got[1].tolist() == [1.0] + [0.0] * 6
    assert got[2].tolist() == got[3].tolist() == [0.0] * 6 + [1.0]


@pytest.mark.symlog_twohot
def test_twohot_2d_shape_and_properties():
    """twohot of x [3, 5] gives [3, 5, K] literal weights, nonnegative, at most two nonzero, summing to 1,
    with mean x clipped to the bins; with the 255 head bins their mean is y."""
    bins_list = NONUNIFORM_BINS
    bins = torch.tensor(bins_list, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 5, generator=g, dtype=torch.float64) * 6              # some beyond both ends
    w = twohot(x, bins)
    assert w.shape == (3, 5, len(bins_list))
    for i in range(3):
        for j in range(5):
            xij = x[i, j].item()
            ref = twohot_literal(xij, bins_list)
            row = w[i, j].tolist()
            for k in range(len(bins_list)):
                assert math.isclose(row[k], ref[k], abs_tol=1e-12)
            assert all(v >= 0.0 for v in row)
            assert sum(1 for v in row if v > 0.0) <= 2
            assert math.isclose(sum(row), 1.0, abs_tol=1e-12)
            clipped = min(max(xij, bins_list[0]), bins_list[-1])
            assert math.isclose(sum(r * b for r, b in zip(row, bins_list)), clipped, abs_tol=1e-12)
    # the reward/critic bins: 255, evenly spaced in symlog space on [-20, 20]
    head_bins = TwoHotHead(4, 8, 1).bins
    y = symlog(torch.randn(4, 6, generator=g) * 50)
    w = twohot(y, head_bins)
    assert w.shape == (4, 6, 255)
    torch.testing.assert_close(w.sum(-1), torch.ones(4, 6))
    torch.testing.assert_close((w * head_bins).sum(-1), y, atol=1e-5, rtol=0)


# =============================================================================================
# 3. KL balancing with free bits (Eq. 8)
# =============================================================================================

# Per (b, t) spread of the prior around the posterior: small -> KL below 1 nat, large -> above.
SPREADS = [[0.05, 0.3, 2.0], [0.2, 3.0, 0.5]]


def kl_case(G=3, K=5, seed=0):
    """post, prior log-probabilities [2, 3, G, K] whose per-step KLs straddle the 1-nat clip."""
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(2, 3, G, K, generator=g, dtype=torch.float64)
    spread = torch.tensor(SPREADS, dtype=torch.float64)[:, :, None, None]   # [2, 3, 1, 1]
    prior_raw = raw + spread * torch.randn(2, 3, G, K, generator=g, dtype=torch.float64)
    return raw.log_softmax(-1), prior_raw.log_softmax(-1)


@pytest.mark.kl_losses
@pytest.mark.parametrize("free_nats", [1.0, 0.0, 0.5])
def test_kl_losses_match_literal(free_nats):
    """dyn and rep are scalars equal to the literal mean over (b, t) of max(free_nats, sum_g KL(q || p)), for
    free_nats = 1, 0 and 0.5 (and in float32 with the default free_nats = 1)."""
    post, prior = kl_case()
    dyn, rep = kl_losses(post, prior, free_nats)
    assert dyn.dim() == 0 and rep.dim() == 0
    ref = kl_loss_literal(post.tolist(), prior.tolist(), free_nats)
    assert math.isclose(dyn.item(), ref, rel_tol=1e-9)
    assert math.isclose(rep.item(), ref, rel_tol=1e-9)
    # float32 and the default free_nats=1.0
    if free_nats == 1.0:
        d32, r32 = kl_losses(post.float(), prior.float())
        assert math.isclose(d32.item(), ref, rel_tol=1e-5) and math.isclose(r32.item(), ref, rel_tol=1e-5)


@pytest.mark.kl_losses
def test_kl_free_bits_clip_per_step_after_summing_groups():
    """Free bits clip each step's KL after summing its G groups: dyn differs from clipping each group's KL and
    from clipping the batch mean."""
    post, prior = kl_case()
    kls = step_kls_literal(post.tolist(), prior.tolist())        # [B][T]
    flat = [kl for row in kls for kl in row]
    assert min(flat) < 1.0 < max(flat), flat                     # the case straddles the clip
    dyn, _ = kl_losses(post, prior, 1.0)
    ref = sum(max(1.0, kl) for kl in flat) / len(flat)
    assert math.isclose(dyn.item(), ref, rel_tol=1e-9)

    # Two wrong readings of "free bits" that the per-step clip must differ from:
    per_group = 0.0        # clip each group's KL, then sum over groups
    P, Q = post.tolist(), prior.tolist()
    for b in range(2):
        for t in range(3):
            for g in range(len(P[b][t])):
                logp, logq = log_softmax_literal(P[b][t][g]), log_softmax_literal(Q[b][t][g])
                kl_g = sum(math.exp(lp) * (lp - lq) for lp, lq in zip(logp, logq))
                per_group += max(1.0, kl_g)
    per_group /= len(flat)
    after_mean = max(1.0, sum(flat) / len(flat))                  # clip the batch mean
    assert abs(dyn.item() - per_group) > 0.1, (dyn.item(), per_group)
    assert abs(dyn.item() - after_mean) > 0.1, (dyn.item(), after_mean)


def _grad(out, inp):
    (g,) = torch.autograd.grad(out, inp, retain_graph=True, allow_unused=True)
    return torch.zeros_like(inp) if g is None else g


@pytest.mark.kl_losses
def test_kl_losses_gradients_go_where_eq8_says():
    """Without the clip, dyn = KL(sg(q) || p) sends gradient to the prior only and rep = KL(q || sg(p)) to the
    posterior only."""
    post, prior = kl_case()
    post = post.float().requires_grad_()
    prior = prior.float().requires_grad_()
    dyn, rep = kl_losses(post, prior, 0.0)   # no clip: every step carries gradient
    # dyn = KL(sg(q) || p): trains the prior only
    assert _grad(dyn, post).abs().max().item() == 0.0
    assert _grad(dyn, prior).abs().max().item() > 1e-4
    # rep = KL(q || sg(p)): trains the posterior only
    assert _grad(rep, prior).abs().max().item() == 0.0
    assert _grad(rep, post).abs().max().item() > 1e-4


@pytest.mark.kl_losses
def test_kl_steps_below_free_nats_get_no_gradient():
    """Steps whose KL is below free_nats give dyn and rep no gradient, steps above do; with every step below,
    both losses equal free_nats and train nothing."""
    post, prior = kl_case()
    kls = step_kls_literal(post.tolist(), prior.tolist())
    post = post.float().requires_grad_()
    prior = prior.float().requires_grad_()
    dyn, rep = kl_losses(post, prior, 1.0)
    g_dyn, g_rep = _grad(dyn, prior), _grad(rep, post)       # [B, T, G, K]
    for b in range(2):
        for t in range(3):
            if kls[b][t] < 1.0:
                assert g_dyn[b, t].abs().max().item() == 0.0, (b, t, kls[b][t])
                assert g_rep[b, t].abs().max().item() == 0.0, (b, t, kls[b][t])
            else:
                assert g_dyn[b, t].abs().max().item() > 1e-5, (b, t, kls[b][t])
                assert g_rep[b, t].abs().max().item() > 1e-5, (b, t, kls[b][t])
    # all steps below the clip: the loss is the constant free_nats and nothing is trained
    close_prior = (post.detach() + 1e-3).requires_grad_()
    dyn, rep = kl_losses(post, close_prior, 1.0)
    assert dyn.item() == rep.item() == 1.0
    assert _grad(dyn, close_prior).abs().max().item() == 0.0
    assert _grad(rep, post).abs().max().item() == 0.0


# =============================================================================================
# 4-5. Straight-through categorical samples and unimix
# =============================================================================================

def small_rssm(groups=3, classes=5, unimix=0.01, seed=0):
    torch.manual_seed(seed)
    return RSSM(embed_dim=8, action_dim=2, deter=16, hidden=16, groups=groups, classes=classes, unimix=unimix)


def test_straight_through_sample_values_are_exactly_one_hot():
    rssm = small_rssm()
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(500, 15, generator=g, requires_grad=True)
    sample = rssm._sample(rssm._dist(raw), generator=g).detach()          # [500, 3, 5]
    assert sample.shape == (500, 3, 5)
    assert ((sample == 0) | (sample == 1)).all(), \
        f"{int(((sample != 0) & (sample != 1)).sum())} entries are neither 0 nor 1 " \
        f"(max deviation {(sample - sample.round()).abs().max().item():.3g})"
    assert (sample.sum(-1) == 1).all()


def test_straight_through_sample_is_one_hot_up_to_rounding_and_has_gradient():
    rssm = small_rssm()
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(64, 15, generator=g, requires_grad=True)
    sample = rssm._sample(rssm._dist(raw), generator=g)                   # [64, 3, 5]
    hard = sample.detach().round()
    assert ((hard == 0) | (hard == 1)).all() and (hard.sum(-1) == 1).all()
    torch.testing.assert_close(sample.detach(), hard, atol=1e-6, rtol=0)
    w = torch.randn(64, 3, 5, generator=g)
    (grad,) = torch.autograd.grad((sample * w).sum(), raw)
    assert torch.isfinite(grad).all() and grad.abs().max().item() > 1e-4


def test_straight_through_sample_repeatable_with_generator():
    rssm = small_rssm()
    logits = rssm._dist(torch.randn(32, 15))
    a = rssm._sample(logits, generator=torch.Generator().manual_seed(7))
    b = rssm._sample(logits, generator=torch.Generator().manual_seed(7))
    c = rssm._sample(logits, generator=torch.Generator().manual_seed(8))
    assert torch.equal(a, b)
    assert not torch.equal(a.argmax(-1), c.argmax(-1))


def test_straight_through_sample_frequencies_match_probabilities():
    rssm = small_rssm()
    raw = torch.tensor([[2.0, 0.0, -1.0, 0.5, 1.0] * 3])                  # [1, 15]
    raw[0, 5:10] = torch.tensor([0.0, 0.0, 0.0, 0.0, 3.0])
    logits = rssm._dist(raw)[0]                                           # [3, 5]
    N = 20000
    sample = rssm._sample(logits.expand(N, 3, 5), generator=torch.Generator().manual_seed(0)).detach()
    freq = sample.round().mean(0)                                         # [3, 5]
    for gi in range(3):
        for k in range(5):
            p = math.exp(logits[gi, k].item())
            assert abs(freq[gi, k].item() - p) < 0.015, (gi, k, freq[gi, k].item(), p)


@pytest.mark.parametrize("unimix", [0.01, 0.1])
def test_unimix_floor_and_normalisation(unimix):
    G, K = 3, 5
    rssm = small_rssm(G, K, unimix)
    g = torch.Generator().manual_seed(0)
    raw = 100 * torch.randn(64, G * K, generator=g)                       # extreme: softmax saturates
    logp = rssm._dist(raw)                                                # [64, G, K]
    assert logp.shape == (64, G, K) and torch.isfinite(logp).all()
    p = logp.exp()
    assert p.min().item() >= unimix / K - 1e-7
    torch.testing.assert_close(p.sum(-1), torch.ones(64, G), atol=1e-5, rtol=0)
    # literal: (1 - unimix) * softmax(raw_g) + unimix / K, on a few rows
    for n in range(4):
        ref = unimix_probs_literal(raw[n].tolist(), G, K, unimix)
        for gi in range(G):
            for k in range(K):
                assert math.isclose(p[n, gi, k].item(), ref[gi][k], rel_tol=1e-4, abs_tol=1e-7)


# =============================================================================================
# 6-7. RSSM: episode starts, shapes, GRU
# =============================================================================================

def mode_sample(self, logits, generator=None, noise=None):
    """A deterministic stand-in for RSSM._sample: the mode, with the same straight-through gradient."""
    onehot = F.one_hot(logits.argmax(-1), self.classes).to(logits.dtype)
    probs = logits.exp()
    return onehot + (probs - probs.detach())


def _observe_inputs(B=2, T=10, embed_dim=8, action_dim=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    embed = torch.randn(B, T, embed_dim, generator=g)
    action = torch.rand(B, T, action_dim, generator=g) * 2 - 1             # non-zero everywhere
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    return embed, action, is_first


@pytest.mark.rssm_step
def test_is_first_mid_sequence_restarts_at_that_step():
    """t=5 is a fresh start for row 0: its deter, prior and posterior logits at t=5 do not depend on
    anything before t=5 (the previous action is zeroed), whatever was sampled before."""
    rssm = small_rssm().eval()
    embed, action, is_first = _observe_inputs()
    is_first[0, 5] = True                                                 # row 0 only
    with torch.no_grad():
        torch.manual_seed(1)
        post, prior = rssm.observe(embed, action, is_first)
        torch.manual_seed(2)
        fresh_post, fresh_prior = rssm.observe(embed[:, 5:], action[:, 5:], is_first[:, :5].clone())
    for key in ("deter", "logprobs"):
        torch.testing.assert_close(post[key][0, 5], fresh_post[key][0, 0], atol=1e-6, rtol=0)
        torch.testing.assert_close(prior[key][0, 5], fresh_prior[key][0, 0], atol=1e-6, rtol=0)
    # row 1 was not reset at t=5: its state carries the history
    assert (post["deter"][1, 5] - fresh_post["deter"][1, 0]).abs().max().item() > 1e-3


@pytest.mark.rssm_step
def test_is_first_mid_sequence_matches_fresh_sequence_with_deterministic_samples(monkeypatch):
    """With mode samples, a row reset by is_first at t=5 has from t=5 on the posteriors and priors of a fresh
    sequence started there; the row not reset keeps its history, and the steps before t=5 are unchanged."""
    monkeypatch.setattr(RSSM, "_sample", mode_sample)
    rssm = small_rssm().eval()
    embed, action, is_first = _observe_inputs()
    is_first[0, 5] = True
    with torch.no_grad():
        post, prior = rssm.observe(embed, action, is_first)
        fresh_post, fresh_prior = rssm.observe(embed[:, 5:], action[:, 5:], is_first[:, :5].clone())
    for key in ("deter", "stoch", "logprobs"):
        torch.testing.assert_close(post[key][0, 5:], fresh_post[key][0], atol=1e-5, rtol=0)
    for key in ("deter", "logprobs"):   # the prior of obs_step is a distribution, not a sample
        torch.testing.assert_close(prior[key][0, 5:], fresh_prior[key][0], atol=1e-5, rtol=0)
    assert (post["deter"][1, 5:] - fresh_post["deter"][1]).abs().max().item() > 1e-3
    # and before t=5 the reset changes nothing
    with torch.no_grad():
        is_first[0, 5] = False
        plain_post, _ = rssm.observe(embed, action, is_first)
    torch.testing.assert_close(post["deter"][:, :5], plain_post["deter"][:, :5], atol=0, rtol=0)


@pytest.mark.rssm_step
def test_action_at_episode_start_is_ignored():
    """action[:, t] is a_{t-1}; where is_first[:, t] there is no previous action: it is zeroed."""
    rssm = small_rssm().eval()
    embed, action, is_first = _observe_inputs()
    is_first[:, 5] = True
    other = action.clone()
    other[:, 0] = torch.tensor([0.9, -0.7])
    other[:, 5] = torch.tensor([-0.8, 0.6])
    with torch.no_grad():
        torch.manual_seed(3)
        post, prior = rssm.observe(embed, action, is_first)
        torch.manual_seed(3)
        post2, prior2 = rssm.observe(embed, other, is_first)
        torch.manual_seed(3)
        post3, _ = rssm.observe(embed, torch.zeros_like(action), is_first)
    for key in ("deter", "stoch", "logprobs"):
        assert torch.equal(post[key], post2[key]), key
    for key in ("deter", "logprobs"):
        assert torch.equal(prior[key], prior2[key]), key
    # ...while the other actions do matter
    assert (post["deter"][:, 1] - post3["deter"][:, 1]).abs().max().item() > 1e-4


@pytest.mark.rssm_step
def test_rssm_shapes():
    """RSSM shapes: feat_dim = D + G K, one initial state (tanh(h0), one-hot z) for every row, [B, (T,) ...]
    states from imagine_step and observe; the prior has no stoch and the same deter as the posterior."""
    D, G, K, A, E = 16, 3, 5, 2, 8
    rssm = small_rssm(G, K)
    assert rssm.feat_dim == D + G * K
    init = rssm.initial(4)
    assert init["deter"].shape == (4, D)
    assert init["stoch"].shape == init["logprobs"].shape == (4, G, K)
    assert torch.equal(init["deter"][0], init["deter"][3])
    torch.testing.assert_close(init["deter"][0], torch.tanh(rssm.h0))
    assert ((init["stoch"] == 0) | (init["stoch"] == 1)).all() and (init["stoch"].sum(-1) == 1).all()
    assert rssm.feat(init).shape == (4, D + G * K)
    step = rssm.imagine_step(init, torch.zeros(4, A))
    assert step["deter"].shape == (4, D) and step["stoch"].shape == step["logprobs"].shape == (4, G, K)
    embed, action, is_first = _observe_inputs(B=3, T=6, embed_dim=E, action_dim=A)
    post, prior = rssm.observe(embed, action, is_first)
    for states in (post, prior):
        assert states["deter"].shape == (3, 6, D) and states["logprobs"].shape == (3, 6, G, K)
    assert post["stoch"].shape == (3, 6, G, K) and "stoch" not in prior   # the prior is not sampled
    assert rssm.feat(post).shape == (3, 6, D + G * K)
    # the posterior shares h_t with the prior (one GRU step per time step)
    assert torch.equal(post["deter"], prior["deter"])


@pytest.mark.rssm_step
def test_observe_batched_prior_equals_the_prior_of_each_obs_step():
    # observe() computes p(z_t | h_t) for all steps after the loop; a step-by-step obs_step loop
    # under the same generator must give the same posteriors and priors
    rssm = small_rssm(3, 5)
    embed, action, is_first = _observe_inputs(B=3, T=6, embed_dim=8, action_dim=2)
    post, prior = rssm.observe(embed, action, is_first, generator=torch.Generator().manual_seed(0))
    g, state = torch.Generator().manual_seed(0), rssm.initial(3)
    for t in range(6):
        state, step_prior = rssm.obs_step(state, action[:, t], embed[:, t], is_first[:, t], g)
        for k in ("deter", "stoch", "logprobs"):
            torch.testing.assert_close(post[k][:, t], state[k])
        torch.testing.assert_close(prior["logprobs"][:, t], step_prior["logprobs"])


def test_layernorm_gru_shape_and_update_bias():
    gru = LayerNormGRU(inp=6, deter=10)
    x, h = torch.randn(4, 6), torch.rand(4, 10) * 2 - 1
    assert gru(x, h).shape == (4, 10)
    # With zero weights every gate pre-activation is LayerNorm(0) = 0: reset = 1/2, candidate
    # tanh(0) = 0, update = sigmoid(0 - 1); the new state keeps (1 - sigmoid(-1)) of h.
    with torch.no_grad():
        gru.linear.weight.zero_()
    out = gru(x, h)
    keep = 1 - 1 / (1 + math.exp(1.0))
    for i in range(4):
        for j in range(10):
            assert math.isclose(out[i, j].item(), keep * h[i, j].item(), rel_tol=1e-5, abs_tol=1e-7)


@pytest.mark.rssm_step
def test_rssm_step_matches_the_networks_called_row_by_row():
    """Eq. 7, one row at a time: h_t = GRU(img_in([z_{t-1}, a_{t-1}]), h_{t-1}); the prior's and the
    posterior's log-probabilities are the unimix softmax of prior_net(h_t) and post_net([h_t, e_t]);
    rows with is_first start from the initial state with a zero action."""
    rssm = small_rssm(3, 5)
    g = torch.Generator().manual_seed(0)
    B = 4
    state = rssm.imagine_step(rssm.initial(B), torch.rand(B, 2, generator=g) * 2 - 1, g)   # a non-initial state
    action, embed = torch.rand(B, 2, generator=g) * 2 - 1, torch.randn(B, 8, generator=g)
    is_first = torch.tensor([False, True, False, True])
    with torch.no_grad():
        img = rssm.imagine_step(state, action, torch.Generator().manual_seed(1))
        post, prior = rssm.obs_step(state, action, embed, is_first, torch.Generator().manual_seed(1))
        init = rssm.initial(1)
        for b in range(B):
            for out, fresh in ((img, False), (post, bool(is_first[b]))):
                z = (init if fresh else state)["stoch"][0 if fresh else b].flatten()
                h_prev = (init if fresh else state)["deter"][0 if fresh else b]
                a = torch.zeros(2) if fresh else action[b]
                x = rssm.img_in(torch.cat([z, a])[None])
                h = rssm.core(x, h_prev[None])[0]
                torch.testing.assert_close(out["deter"][b], h, rtol=1e-5, atol=1e-6)
                raw = (rssm.post_net(torch.cat([h, embed[b]])[None]) if out is post else rssm.prior_net(h[None]))[0]
                want = torch.tensor(unimix_probs_literal(raw.tolist(), 3, 5, rssm.unimix)).log()
                torch.testing.assert_close(out["logprobs"][b], want, rtol=1e-5, atol=1e-5)
            want_prior = torch.tensor(unimix_probs_literal(rssm.prior_net(post["deter"][b][None])[0].tolist(),
                                                           3, 5, rssm.unimix)).log()
            torch.testing.assert_close(prior["logprobs"][b], want_prior, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(prior["deter"], post["deter"])


@pytest.mark.rssm_step
def test_rssm_step_samples_each_latent_from_its_own_distribution():
    """z_t is one-hot per group, drawn with the probabilities of its logprobs (prior and posterior
    alike), and carries the straight-through gradient to the network that made the distribution."""
    rssm = small_rssm(2, 4)
    M = 6000
    state = {k: v.expand(M, *v.shape[1:]) for k, v in rssm.initial(1).items()}
    action = torch.full((M, 2), 0.3)
    embed = torch.randn(1, 8, generator=torch.Generator().manual_seed(0)).expand(M, 8)
    img = rssm.imagine_step(state, action, torch.Generator().manual_seed(1))
    post, _ = rssm.obs_step(state, action, embed, torch.zeros(M, dtype=torch.bool), torch.Generator().manual_seed(2))
    for out in (img, post):
        z = out["stoch"].detach()
        assert ((z.round() == 0) | (z.round() == 1)).all() and (z.round().sum(-1) == 1).all()
        p = out["logprobs"][0].detach().exp()                               # [G, K], the same for every row
        freq = z.round().mean(0)
        se = (p * (1 - p) / M).sqrt()
        assert ((freq - p).abs() < 5 * se + 1e-3).all(), (freq, p)
    rssm.zero_grad()
    (img["stoch"] * torch.arange(4.0)).sum().backward()
    assert rssm.prior_net[-1].weight.grad.abs().sum() > 0                  # straight-through into p(z | h)


# =============================================================================================
# 8. TwoHotHead
# =============================================================================================

def test_twohot_head_zero_init_predicts_zero():
    head = TwoHotHead(inp=6, hidden=8, layers=1)
    assert head.bins.shape == (255,)
    assert head.bins[0].item() == -20.0 and head.bins[-1].item() == 20.0
    feat = torch.randn(5, 7, 6)
    assert head.mean(feat).shape == (5, 7)
    assert head.mean(feat).abs().max().item() < 1e-5
    # uniform over 255 bins at init
    torch.testing.assert_close(head.loss(feat, torch.zeros(5, 7)), torch.full((5, 7), math.log(255)))


def test_twohot_head_loss_matches_literal():
    torch.manual_seed(0)
    head = TwoHotHead(inp=6, hidden=8, layers=1)
    with torch.no_grad():                                  # leave the zero init: a non-uniform output
        head.net[-1].weight.normal_(0, 1.0)
        head.net[-1].bias.normal_(0, 1.0)
    feat = torch.randn(6, 6)
    targets = torch.tensor([0.0, 1.0, -3.5, 250.0, 1e9, -7e-3])  # 1e9 beyond the bins: clipped
    loss = head.loss(feat, targets)
    logits = head.logits(feat).tolist()
    bins = head.bins.tolist()
    for i, y in enumerate(targets.tolist()):
        w = twohot_literal(symlog_literal(y), bins)
        logp = log_softmax_literal(logits[i])
        ref = -sum(w[k] * logp[k] for k in range(len(bins)))
        assert math.isclose(loss[i].item(), ref, rel_tol=1e-4, abs_tol=1e-4), (y, loss[i].item(), ref)
    # mean: symexp of the expected bin
    probs = [math.exp(v) for v in log_softmax_literal(logits[0])]
    ref_mean = symexp_literal(sum(p * b for p, b in zip(probs, bins)))
    assert math.isclose(head.mean(feat)[0].item(), ref_mean, rel_tol=1e-4, abs_tol=1e-4)


# =============================================================================================
# 9. WorldModel.loss on state observations (Eq. 8)
# =============================================================================================

METRIC_KEYS = {"wm_loss", "wm_pred", "wm_dyn", "wm_rep", "wm_kl", "wm_recon", "wm_reward_nll", "wm_cont_nll"}


@pytest.mark.world_model_loss
def test_world_model_loss_structure_and_eq8_sum(monkeypatch):
    """WorldModel.loss = pred_scale L_pred + dyn_scale L_dyn + rep_scale L_rep with its metrics and shapes,
    the encoder on symlog(obs), and each term (recon, reward, continue, free-bits KL) recomputed literally."""
    cfg = small_cfg(pred_scale=2.0, dyn_scale=0.3, rep_scale=0.7)  # unequal, so a mix-up shows
    torch.manual_seed(0)
    wm = WorldModel((5,), 2, cfg)
    batch = random_batch(3, 6, (5,), 2)
    batch["cont"][1, 3] = 0.0
    loss, post, m = wm.loss(batch)
    assert loss.dim() == 0 and torch.isfinite(loss) and loss.requires_grad
    assert METRIC_KEYS <= set(m)
    assert all(isinstance(m[k], float) and math.isfinite(m[k]) for k in METRIC_KEYS)
    assert post["deter"].shape == (3, 6, 32)
    assert post["stoch"].shape == post["logprobs"].shape == (3, 6, 4, 4)
    assert math.isclose(loss.item(), 2.0 * m["wm_pred"] + 0.3 * m["wm_dyn"] + 0.7 * m["wm_rep"], rel_tol=1e-5)
    assert math.isclose(m["wm_loss"], loss.item(), rel_tol=1e-6)
    assert math.isclose(m["wm_pred"], m["wm_recon"] + m["wm_reward_nll"] + m["wm_cont_nll"], rel_tol=1e-5)
    assert math.isclose(m["wm_dyn"], m["wm_rep"], rel_tol=1e-6) and m["wm_dyn"] >= cfg.free_nats

    # the state encoder sees symlog(obs), as in DreamerV3
    with torch.no_grad():
        squashed = torch.tensor([[[symlog_literal(v) for v in step] for step in seq]
                                 for seq in batch["obs"].tolist()])
        torch.testing.assert_close(wm.embed(batch["obs"]), wm.encoder(squashed), atol=1e-6, rtol=1e-6)

    # the prediction terms, literally, from the posterior the loss returned
    with torch.no_grad():
        feat = wm.rssm.feat(post)
        dec = wm.decoder(feat).tolist()                      # [B, T, 5]
        cont_logit = wm.cont(feat).squeeze(-1).tolist()      # [B, T]
        reward_logits = wm.reward.logits(feat).tolist()      # [B, T, 255]
    bins = wm.reward.bins.tolist()
    recon = rew = con = 0.0
    for b in range(3):
        for t in range(6):
            recon += sum((dec[b][t][i] - symlog_literal(batch["obs"][b, t, i].item())) ** 2 for i in range(5))
            w = twohot_literal(symlog_literal(batch["reward"][b, t].item()), bins)
            logp = log_softmax_literal(reward_logits[b][t])
            rew += -sum(wk * lk for wk, lk in zip(w, logp))
            c, x = batch["cont"][b, t].item(), cont_logit[b][t]
            sig = 1 / (1 + math.exp(-x))
            con += -(c * math.log(sig) + (1 - c) * math.log(1 - sig))
    assert math.isclose(m["wm_recon"], recon / 18, rel_tol=1e-4)
    assert math.isclose(m["wm_reward_nll"], rew / 18, rel_tol=1e-4)
    assert math.isclose(m["wm_cont_nll"], con / 18, rel_tol=1e-4)
    # dyn and rep: free-bits KL between the posterior the loss returned and the prior p(z_t | h_t) of its h_t
    with torch.no_grad():
        prior = wm.rssm._dist(wm.rssm.prior_net(post["deter"]))
    kl = kl_loss_literal(post["logprobs"].tolist(), prior.tolist(), cfg.free_nats)
    assert math.isclose(m["wm_dyn"], kl, rel_tol=1e-4) and math.isclose(m["wm_rep"], kl, rel_tol=1e-4)
    want = 2.0 * (recon + rew + con) / 18 + 0.3 * kl + 0.7 * kl
    assert math.isclose(loss.item(), want, rel_tol=1e-4)

    # dyn and rep have the same value, so which is which shows only in what kl_losses is given and how
    # its two results are weighted: a stand-in returns dyn = 1, rep = 10
    seen = []

    def spy(post_logits, prior_logits, free_nats=1.0):
        seen.append((post_logits.detach(), prior_logits.detach(), free_nats))
        return torch.tensor(1.0), torch.tensor(10.0)
    monkeypatch.setattr(world_model, "kl_losses", spy)
    torch.manual_seed(0)
    loss2, post2, m2 = wm.loss(batch)
    (q, p, free), = seen
    torch.testing.assert_close(q, post2["logprobs"])                        # posterior first,
    torch.testing.assert_close(p, wm.rssm._dist(wm.rssm.prior_net(post2["deter"])).detach())   # prior second
    assert free == cfg.free_nats
    assert math.isclose(loss2.item(), 2.0 * m2["wm_pred"] + 0.3 * 1.0 + 0.7 * 10.0, rel_tol=1e-5)


def test_world_model_update_returns_detached_posterior_and_changes_params():
    torch.manual_seed(0)
    wm = WorldModel((5,), 2, small_cfg())
    before = [p.detach().clone() for p in wm.parameters()]
    post, m = wm.update(random_batch(3, 6, (5,), 2))
    assert METRIC_KEYS <= set(m) and math.isfinite(m["wm_grad_norm"])
    assert all(not v.requires_grad for v in post.values())
    assert any(not torch.equal(a, p) for a, p in zip(before, wm.parameters()))


# =============================================================================================
# 10. Learning on real data: random-action episodes of DMC cartpole_balance
# =============================================================================================

def record_episodes(task, n_episodes, seed=0):
    """Random-action episodes as dicts of [T+1, ...] tensors in the replay layout:
    action[t] led to obs[t] (zero at t=0), reward[t] arrived with obs[t] (0 at t=0)."""
    env = envs.make_env(task, seed=seed)
    g = torch.Generator().manual_seed(seed)
    episodes = []
    for _ in range(n_episodes):
        obs, actions, rewards = [env.reset()], [torch.zeros(env.action_dim)], [0.0]
        done = False
        while not done:
            a = torch.rand(env.action_dim, generator=g) * 2 - 1
            o, r, done, _ = env.step(a)
            obs.append(o)
            actions.append(a)
            rewards.append(r)
        T1 = len(obs)
        is_first = torch.zeros(T1, dtype=torch.bool)
        is_first[0] = True
        episodes.append({"obs": torch.stack(obs), "action": torch.stack(actions),
                         "reward": torch.tensor(rewards), "is_first": is_first, "cont": torch.ones(T1)})
    env.close()
    return episodes


def sample_windows(episodes, B, T, g):
    """B uniform length-T windows; each window starts from the model's initial state (is_first[:, 0])."""
    rows = {k: [] for k in episodes[0]}
    for _ in range(B):
        ep = episodes[int(torch.randint(len(episodes), (1,), generator=g))]
        start = int(torch.randint(ep["reward"].shape[0] - T + 1, (1,), generator=g))
        for k in rows:
            rows[k].append(ep[k][start:start + T])
    batch = {k: torch.stack(v) for k, v in rows.items()}                    # [B, T, ...]
    batch["is_first"] = batch["is_first"].clone()
    batch["is_first"][:, 0] = True
    return batch


def test_world_model_learns_cartpole_from_random_episodes():
    t0 = time.perf_counter()
    episodes = record_episodes("cartpole_balance", 2, seed=0)              # 2 x 501 steps
    assert episodes[0]["obs"].shape == (501, 5) and episodes[0]["action"].shape == (501, 1)
    assert episodes[0]["reward"].max().item() > 0.5 and episodes[0]["reward"].min().item() < 0.5

    # wm_lr 3e-4 instead of DreamerV3's 1e-4: the same trend in a third of the updates, to keep the test fast.
    cfg = dataclasses.replace(Config(), deter=64, hidden=64, stoch_groups=4, stoch_classes=8, wm_lr=3e-4)
    torch.manual_seed(0)
    wm = WorldModel((5,), 1, cfg)
    g = torch.Generator().manual_seed(0)
    history = []
    for _ in range(300):
        _, m = wm.update(sample_windows(episodes, 8, 16, g))
        history.append(m)
    first = history[0]
    last = {k: sum(h[k] for h in history[-20:]) / 20 for k in ("wm_recon", "wm_reward_nll")}
    elapsed = time.perf_counter() - t0
    print(f"\ncartpole learning: {elapsed:.1f}s; recon {first['wm_recon']:.3f} -> {last['wm_recon']:.3f}, "
          f"reward nll {first['wm_reward_nll']:.3f} -> {last['wm_reward_nll']:.3f}")
    assert all(math.isfinite(h["wm_loss"]) for h in history)
    assert last["wm_recon"] <= 0.5 * first["wm_recon"], (first["wm_recon"], last["wm_recon"])
    assert last["wm_reward_nll"] <= 0.5 * first["wm_reward_nll"], (first["wm_reward_nll"], last["wm_reward_nll"])


# =============================================================================================
# 11. Pixels
# =============================================================================================

@pytest.mark.world_model_loss
def test_world_model_pixels_loss_and_gradients():
    """On 64x64 uint8 pixels the loss is finite, encoder and decoder get finite nonzero gradients, and
    wm_recon is the squared error against obs / 255, summed over pixels and averaged over (b, t)."""
    cfg = small_cfg(cnn_depth=8)
    torch.manual_seed(0)
    wm = WorldModel((3, 64, 64), 2, cfg)
    assert wm.pixels
    batch = random_batch(2, 8, (3, 64, 64), 2)
    assert batch["obs"].dtype == torch.uint8
    loss, post, m = wm.loss(batch)
    assert torch.isfinite(loss) and METRIC_KEYS <= set(m)
    loss.backward()
    for name, p in wm.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name
    for module in (wm.encoder, wm.decoder):
        grads = [p.grad for p in module.parameters()]
        assert all(gr is not None for gr in grads)
        assert sum(gr.abs().sum().item() for gr in grads) > 0
    # the first encoder conv and the last decoder conv both train
    assert wm.encoder.net[0].weight.grad.abs().max().item() > 0
    assert wm.decoder.net[-1].weight.grad.abs().max().item() > 0
    with torch.no_grad():
        feat = wm.rssm.feat(post)
        out = wm.decoder(feat)
    assert out.shape == (2, 8, 3, 64, 64)
    recon = ((out - batch["obs"].float() / 255.0) ** 2).sum((-3, -2, -1)).mean().item()
    assert math.isclose(m["wm_recon"], recon, rel_tol=1e-4)


@pytest.mark.parametrize("size", [16, 32, 128])
def test_world_model_pixels_at_every_size_the_cnn_takes(size):
    """16, 32 and 128 pixels (64 above): the CNNs halve the image down to 4 x 4 in log2(size / 4) stages,
    the decoder gives back size x size, and the loss trains the encoder; any other size is a clear error."""
    cfg = small_cfg(cnn_depth=4)
    torch.manual_seed(0)
    wm = WorldModel((3, size, size), 2, cfg)
    assert len([m for m in wm.encoder.net if isinstance(m, torch.nn.Conv2d)]) == world_model.cnn_stages(size) == int(math.log2(size)) - 2
    batch = random_batch(1, 2, (3, size, size), 2)
    loss, post, _ = wm.loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and wm.encoder.net[0].weight.grad.abs().max() > 0
    with torch.no_grad():
        assert wm.decoder(wm.rssm.feat(post)).shape == (1, 2, 3, size, size)
    for bad in (7, 48, 256):
        with pytest.raises(ValueError, match="not one of"):
            WorldModel((3, bad, bad), 2, cfg)


# =============================================================================================
# 12. Determinism
# =============================================================================================

def test_world_model_deterministic_under_seed():
    cfg = small_cfg()
    batch = random_batch(3, 6, (5,), 2)

    def build_and_eval(build_seed, loss_seed):
        torch.manual_seed(build_seed)
        wm = WorldModel((5,), 2, cfg)
        torch.manual_seed(loss_seed)
        loss, _, _ = wm.loss(batch)
        torch.manual_seed(loss_seed)
        _, m = wm.update(batch)
        torch.manual_seed(loss_seed)
        _, m2 = wm.update(batch)
        return loss.item(), m["wm_loss"], m2["wm_loss"]

    a, b = build_and_eval(0, 1), build_and_eval(0, 1)
    assert a == b
    assert a[0] == a[1]          # update's loss is loss() on the same parameters and RNG
    assert a[2] != a[1]          # and the step changed the parameters
    assert build_and_eval(5, 1)[0] != a[0]   # the build seed matters


@pytest.mark.world_model_loss
def test_two_updates_give_the_losses_of_commit_55544c0():
    """The speed work (priors batched after the filter loop, the GRU's W_h h split) changes no number:
    two seeded updates give the losses that commit 55544c0 gave (recorded there), to float tolerance."""
    cfg = small_cfg(wm_lr=1e-4)
    torch.manual_seed(0)
    wm = WorldModel((5,), 3, cfg)
    g = torch.Generator().manual_seed(0)
    B, T = 4, 8
    batch = dict(obs=torch.randn(B, T, 5, generator=g), action=torch.rand(B, T, 3, generator=g) * 2 - 1,
                 reward=torch.randn(B, T, generator=g), is_first=torch.zeros(B, T, dtype=torch.bool),
                 cont=torch.ones(B, T))
    batch["is_first"][:, 0] = True
    batch["is_first"][1, 3] = True
    recorded = [dict(wm_loss=9.378705978393555, wm_recon=2.536409378051758, wm_reward_nll=5.541263580322266,
                     wm_kl=0.42507150769233704),
                dict(wm_loss=9.367294311523438, wm_recon=2.5351927280426025, wm_reward_nll=5.539680480957031,
                     wm_kl=0.36452752351760864)]
    for want in recorded:
        _, m = wm.update(batch)
        for k, v in want.items():
            assert m[k] == pytest.approx(v, rel=1e-5), k


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                    reason="torch.compile on CPU needs a C++ compiler")
def test_compiled_world_model_loss_gives_the_eager_numbers():
    """--compile (torch.compile of WorldModel.terms) changes no number: two seeded updates of a compiled
    and an eager copy of one model give the same losses and gradient norms, to float tolerance (the
    compiler may reorder sums). A sequence restarts mid-batch, so the compiled filter's reset (torch.where
    at every step, no branch on is_first) is exercised too."""
    B, T = 3, 5    # short: the compiler unrolls the filter loop, and its time grows with T
    g = torch.Generator().manual_seed(0)
    batch = dict(obs=torch.randn(B, T, 5, generator=g), action=torch.rand(B, T, 3, generator=g) * 2 - 1,
                 reward=torch.randn(B, T, generator=g), is_first=torch.zeros(B, T, dtype=torch.bool),
                 cont=torch.ones(B, T))
    batch["is_first"][:, 0] = True
    batch["is_first"][1, 3] = True
    runs = {}
    for compile_ in (False, True):
        torch.manual_seed(0)
        wm = WorldModel((5,), 3, small_cfg(compile=compile_))
        torch.manual_seed(1)
        runs[compile_] = [wm.update(batch)[1] for _ in range(2)]
    for eager, compiled in zip(runs[False], runs[True]):
        for k in ("wm_loss", "wm_recon", "wm_reward_nll", "wm_kl", "wm_grad_norm"):
            assert compiled[k] == pytest.approx(eager[k], rel=1e-4), k
    assert runs[True][0]["wm_loss"] != runs[True][1]["wm_loss"]      # the first step changed the model


@pytest.mark.rssm_step
def test_imagine_step_on_a_given_sample_repeats_a_candidate_with_its_gradient():
    """imagine_step(state, a, sample=z) with z drawn by an earlier call (here under no_grad, on N_c
    candidates) gives the kept candidate's next state again, draws nothing, and passes the gradients
    (into the action, the state and the networks) that taking it from the N_c with gradient passes."""
    rssm = small_rssm(3, 5)
    N, N_c = 6, 4
    g = torch.Generator().manual_seed(0)
    h = torch.randn(N, 16, generator=g, requires_grad=True)
    state = {"deter": h, "stoch": F.one_hot(torch.randint(0, 5, (N, 3), generator=g), 5).float()}
    action = (torch.rand(N_c, N, 2, generator=g) * 2 - 1).requires_grad_()
    keep = torch.randint(0, N_c, (N,), generator=g)
    rows = torch.arange(N)
    weights = torch.randn(16 + 15, generator=g)
    score = lambda s: (torch.cat([s["deter"], s["stoch"].flatten(-2)], -1) * weights).sum()

    all_c = rssm.imagine_step(state, action, torch.Generator().manual_seed(1))     # with gradient on all N_c
    kept = {k: v[keep, rows] for k, v in all_c.items()}
    want = torch.autograd.grad(score(kept), [action, h, rssm.core.linear.weight])
    with torch.no_grad():
        drawn = rssm.imagine_step(state, action, torch.Generator().manual_seed(1))
    gen = torch.Generator().manual_seed(7)
    again = rssm.imagine_step(state, action[keep, rows], gen, sample=drawn["stoch"][keep, rows])
    assert torch.equal(gen.get_state(), torch.Generator().manual_seed(7).get_state())   # nothing drawn
    for k in ("deter", "stoch", "logprobs"):
        torch.testing.assert_close(again[k], kept[k])
    got = torch.autograd.grad(score(again), [action, h, rssm.core.linear.weight])
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b)
    assert want[0].abs().sum() > 0 and want[2].abs().sum() > 0


def test_softmax_short_and_logsumexp_kl_equal_torch_softmax_with_gradients():
    """The written-out softmax over the K latent classes (world_model.softmax_short) and the
    logsumexp form of log_softmax in categorical_kl give torch's numbers and gradients."""
    x = torch.randn(4, 7, 8, 8, generator=torch.Generator().manual_seed(0), requires_grad=True)
    w = torch.randn(4, 7, 8, 8, generator=torch.Generator().manual_seed(1))
    got, want = world_model.softmax_short(x), x.softmax(-1)
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(torch.autograd.grad((got * w).sum(), x)[0], torch.autograd.grad((want * w).sum(), x)[0])
    y = torch.randn(4, 7, 8, 8, generator=torch.Generator().manual_seed(2))
    logp, logq = x.log_softmax(-1), y.log_softmax(-1)
    kl_literal = (logp.exp() * (logp - logq)).sum((-2, -1))
    torch.testing.assert_close(world_model.categorical_kl(x, y), kl_literal)
