"""Tests for planner.py: Eq. 6 and preference-based SMC planning (Algorithm 1 lines 18-34),
and the CEM / MPPI / policy baselines.

Literal reference first; then SMC on a toy model whose prompts earn known advantages (so the
probability of every choice is known in closed form); then CEM and MPPI on a toy reward with a
known best action sequence; then shapes, options and determinism with the real WorldModel + Focus.

Assignment markers: smc_log_weights, smc_planning.
"""

import dataclasses
import math

import pytest
import torch

import planner
from focus import Focus
from planner import CEMPlanner, MPPIPlanner, PolicyPlanner, SMCPlanner, make_planner, smc_log_weights
from config import Config
from world_model import WorldModel


# ==============================================================================================
# Literal reference (python floats)
# ==============================================================================================

def smc_log_weights_literal(rewards, values, gamma):
    """log w_n = log prod_h exp(A_{h,n}), A_{h,n} = r_{h,n} + gamma v_{h+1,n} - v_{h,n}; lists [L][N], [L+1][N]."""
    L, N = len(rewards), len(rewards[0])
    out = []
    for n in range(N):
        w = 1.0                                   # Algorithm 1 line 24: w_n = 1
        for h in range(L):
            A = rewards[h][n] + gamma * values[h + 1][n] - values[h][n]
            w = w * math.exp(A)                   # line 29: w <- w exp(A)
        out.append(math.log(w))
    return out


# ==============================================================================================
# Set-up: fake (duck-typed) models for the toy problems
# ==============================================================================================

class FakeRSSM:
    """The latent state is (last action [D], steps taken [1]) in `deter`; feat = deter."""

    def __init__(self):
        self.actions = []                                         # every action passed to imagine_step

    def feat(self, state):
        return state["deter"]

    def imagine_step(self, state, action, generator=None):
        self.actions.append(action.clone())
        return {"deter": torch.cat([action, state["deter"][..., -1:] + 1.0], -1)}


class FakeReward:
    def __init__(self, fn):
        self.mean = fn


class FakeWM:
    def __init__(self, reward_fn):
        self.rssm = FakeRSSM()
        self.reward = FakeReward(reward_fn)


class FakeAgent:
    """One control unit per action dimension; prompt_fn(N, generator) -> u [N, D];
    policy_fn(feat, u) -> (mean, std); value_fn(feat) -> [N]. Records what the planner passes in."""

    def __init__(self, D, prompt_fn, policy_fn, value_fn):
        self.action_dim = D
        self.prompt_fn, self.policy_fn, self.value_fn = prompt_fn, policy_fn, value_fn
        self.prompt_calls, self.policy_calls = 0, []

    def sample_prompts(self, feat, generator=None):
        self.prompt_calls += 1
        u = self.prompt_fn(feat.shape[0], generator).float()
        return u, u, torch.full_like(u, 0.5)

    def policy(self, feat, u):
        self.policy_calls.append((feat.clone(), None if u is None else u.clone()))
        return self.policy_fn(feat, u)

    def value(self, feat):
        return self.value_fn(feat)


def state0(D):
    return {"deter": torch.zeros(1, D + 1)}                        # s_t: no action yet, step 0


def cfg_with(**kw):
    return dataclasses.replace(Config(), **kw)


# The SMC toy: 2 action dims = 2 control units; a particle's action is its prompt (mean = u, tiny std),
# the state remembers it, the reward and the value are known functions of the state.
D2 = 2
PROMPTS = torch.tensor([[0, 0], [1, 0], [0, 1], [1, 1]] * 2).float()   # N_p = 8, each prompt twice
C = (0.4, 0.2)                                                      # reward weights
GAMMA = 0.9


def toy_reward(feat):
    return C[0] * feat[..., 0] + C[1] * feat[..., 1]


def toy_value(feat):
    return 0.5 * feat[..., 0] - 0.3 * feat[..., 1] + 0.1 * feat[..., 2]


def toy_log_weight(u, L, s0=(0.0, 0.0, 0.0)):
    """The known log-weight of a particle with prompt u (python floats) from s_0 = (a, step):
    s_h = (u, step + h)."""
    r = lambda s: C[0] * s[0] + C[1] * s[1]
    v = lambda s: 0.5 * s[0] - 0.3 * s[1] + 0.1 * s[2]
    states = [s0] + [(u[0], u[1], s0[2] + h) for h in range(1, L + 1)]
    return sum(r(states[h + 1]) + GAMMA * v(states[h + 1]) - v(states[h]) for h in range(L))


def smc_toy(prompt_fn, **kw):
    wm = FakeWM(toy_reward)
    agent = FakeAgent(D2, prompt_fn, lambda feat, u: (u.clone(), torch.full_like(u, 1e-4)), toy_value)
    cfg = cfg_with(**{"n_p": 8, "plan_horizon": 3, "gamma": GAMMA, **kw})
    return wm, agent, cfg


def fixed_prompts(N, generator=None):
    return PROMPTS[:N]


def softmax_py(xs):
    m = max(xs)
    e = [math.exp(x - m) for x in xs]
    return [x / sum(e) for x in e]


# ==============================================================================================
# Eq. 6: smc_log_weights
# ==============================================================================================

@pytest.mark.smc_log_weights
@pytest.mark.parametrize("L,N,seed", [(5, 7, 0), (1, 3, 1), (8, 2, 2)])
def test_smc_log_weights_matches_literal(L, N, seed):
    """smc_log_weights [N] equals the literal Eq. 6, log prod_h exp(r_{h,n} + gamma v_{h+1,n} - v_{h,n}) from
    w = 1, for several horizons L and particle counts N."""
    g = torch.Generator().manual_seed(seed)
    rewards = torch.randn(L, N, generator=g) * 0.5
    values = torch.randn(L + 1, N, generator=g) * 0.5
    got = smc_log_weights(rewards, values, 0.95)
    assert got.shape == (N,)
    want = smc_log_weights_literal(rewards.tolist(), values.tolist(), 0.95)
    torch.testing.assert_close(got, torch.tensor(want), rtol=1e-5, atol=1e-5)


@pytest.mark.smc_log_weights
def test_smc_log_weights_one_step_is_the_advantage_and_differs_from_discounted_sum():
    """One step gives the advantage r_0 + gamma v_1 - v_0; two steps give the plain sum of the two advantages,
    each with gamma (not gamma^h)."""
    rewards = torch.tensor([[1.0], [2.0]])
    values = torch.tensor([[0.5], [1.0], [3.0]])
    # A_0 = 1 + 0.5 * 1 - 0.5 = 1, A_1 = 2 + 0.5 * 3 - 1 = 2.5 (gamma, not gamma^h, as in Eq. 6)
    assert smc_log_weights(rewards, values, 0.5).item() == pytest.approx(3.5)
    assert smc_log_weights(rewards[:1], values[:2], 0.5).item() == pytest.approx(1.0)


# ==============================================================================================
# SMC on the toy: known advantages, known choice probabilities
# ==============================================================================================

@pytest.mark.smc_planning
def test_smc_toy_log_weights_and_first_action():
    """On the toy model every particle's log-weight is its prompt's known Eq. 6 sum; the returned prompt is
    the chosen particle's, and the action is the first action that particle executed."""
    wm, agent, cfg = smc_toy(fixed_prompts)
    action, info = SMCPlanner(wm, agent, cfg).act(state0(D2), torch.Generator().manual_seed(0))
    want = [toy_log_weight(u, cfg.plan_horizon) for u in PROMPTS.tolist()]
    torch.testing.assert_close(info["log_weights"], torch.tensor([want]), rtol=0, atol=2e-3)
    n = int(info["index"])
    assert torch.equal(info["prompt"][0], PROMPTS[n])
    torch.testing.assert_close(action[0], PROMPTS[n], rtol=0, atol=1e-3)   # the chosen particle's first action
    torch.testing.assert_close(action[0], wm.rssm.actions[0][n])           # ... exactly the one it executed first
    assert action.shape == (1, D2)


@pytest.mark.smc_planning
def test_smc_plans_a_batch_of_states_each_on_its_own():
    """B = 3 states in one call (the evaluation episodes run side by side): row b of the log-weights holds
    the known Eq. 6 sums of the N_p particles that start at state b (and only those: the states differ),
    and row b's action is the first action of row b's drawn particle."""
    wm, agent, cfg = smc_toy(lambda N, g=None: PROMPTS.repeat(N // len(PROMPTS), 1))
    starts = [(0.0, 0.0, 0.0), (1.0, 0.0, 5.0), (0.0, 1.0, 20.0)]            # (last action, step) per state
    state = {"deter": torch.tensor(starts)}
    action, info = SMCPlanner(wm, agent, cfg).act(state, torch.Generator().manual_seed(0))
    assert action.shape == (3, D2) and info["log_weights"].shape == (3, cfg.n_p) and info["ess"].shape == (3,)
    for b, s0 in enumerate(starts):
        want = [toy_log_weight(u, cfg.plan_horizon, s0) for u in PROMPTS.tolist()]
        torch.testing.assert_close(info["log_weights"][b], torch.tensor(want), rtol=0, atol=2e-3)
        n = int(info["index"][b])
        assert torch.equal(info["prompt"][b], PROMPTS[n])
        torch.testing.assert_close(action[b], wm.rssm.actions[0].view(3, cfg.n_p, D2)[b, n])
    # particle n of state b starts at state b
    assert torch.equal(agent.policy_calls[0][0], state["deter"].repeat_interleave(cfg.n_p, 0))


@pytest.mark.smc_planning
def test_smc_prompt_sampled_once_and_fixed_over_the_horizon():
    """SMC draws the N_p prompts once per call and passes the same prompts to pi_phi2 at each of the L steps;
    every particle starts at s_t."""
    wm, agent, cfg = smc_toy(fixed_prompts, plan_horizon=5)
    SMCPlanner(wm, agent, cfg).act(state0(D2), torch.Generator().manual_seed(0))
    assert agent.prompt_calls == 1                                      # line 22: once per step
    assert len(agent.policy_calls) == cfg.plan_horizon                  # line 26: at every h
    for feat, u in agent.policy_calls:
        assert torch.equal(u, PROMPTS)                                  # u_n reused, never resampled
    # every particle starts at s_t (line 23)
    assert torch.equal(agent.policy_calls[0][0], state0(D2)["deter"].expand(8, -1))


@pytest.mark.smc_planning
def test_smc_chooses_particles_with_softmax_probability_fixed_prompts():
    """Over 2000 calls, particle n is chosen with probability softmax(log w)_n of the known toy log-weights
    (within 4 standard errors)."""
    wm, agent, cfg = smc_toy(fixed_prompts)
    plan = SMCPlanner(wm, agent, cfg)
    p = softmax_py([toy_log_weight(u, cfg.plan_horizon) for u in PROMPTS.tolist()])
    M = 2000
    gen = torch.Generator().manual_seed(0)
    counts = [0] * len(p)
    for _ in range(M):
        _, info = plan.act(state0(D2), gen)
        counts[int(info["index"])] += 1
    for n in range(len(p)):
        se = math.sqrt(p[n] * (1 - p[n]) / M)
        assert abs(counts[n] / M - p[n]) < 4 * se, (n, counts[n] / M, p[n])


@pytest.mark.smc_planning
def test_smc_best_prompt_frequency_random_prompts():
    # prompts drawn from Bernoulli(0.5) under the generator; over many draws, the chosen prompt is
    # the best one with probability E[sum of the softmax weights of the particles holding it]
    def bernoulli_prompts(N, generator=None):
        return (torch.rand(N, D2, generator=generator) < 0.5).float()
    wm, agent, cfg = smc_toy(bernoulli_prompts)
    plan = SMCPlanner(wm, agent, cfg)
    L = cfg.plan_horizon
    logw = {tuple(u): toy_log_weight(u, L) for u in ([0., 0.], [1., 0.], [0., 1.], [1., 1.])}
    best = max(logw, key=logw.get)
    M = 2000
    gen = torch.Generator().manual_seed(1)
    hits, expected, var = 0, 0.0, 0.0
    for _ in range(M):
        _, info = plan.act(state0(D2), gen)
        u_all = agent.policy_calls[-1][1].tolist()                       # this call's particles' prompts
        p = softmax_py([logw[tuple(u)] for u in u_all])
        p_best = sum(pn for pn, u in zip(p, u_all) if tuple(u) == best)
        expected += p_best
        var += p_best * (1 - p_best)
        hits += int(tuple(info["prompt"][0].tolist()) == best)
    assert abs(hits - expected) < 4 * math.sqrt(var) + 1, (hits / M, expected / M)
    assert hits / M > 0.35   # far above 0.25, the chance that a particle holds the best prompt


@pytest.mark.smc_planning
def test_smc_loglik_option_adds_policy_log_likelihood():
    """With smc_loglik the log-weights grow by sum_h log N(a_h; mean, std) of pi_phi2 for each particle's
    actions, which are the same as without the option under the same generator."""
    def policy(feat, u):
        return 0.2 * u - 0.1, torch.full_like(u, 0.3)
    logws, records = [], []
    for loglik in (False, True):
        wm = FakeWM(toy_reward)
        agent = FakeAgent(D2, fixed_prompts, policy, toy_value)
        cfg = cfg_with(n_p=8, plan_horizon=3, gamma=GAMMA, smc_loglik=loglik)
        _, info = SMCPlanner(wm, agent, cfg).act(state0(D2), torch.Generator().manual_seed(5))
        logws.append(info["log_weights"])
        records.append((wm.rssm.actions, agent.policy_calls))
    actions, calls = records[1]
    for h in range(3):   # same generator: the same actions with and without the option
        torch.testing.assert_close(actions[h], records[0][0][h])
    extra = []
    for n in range(8):
        total = 0.0
        for h in range(3):
            u = calls[h][1]
            for d in range(D2):
                m, s, a = 0.2 * u[n, d].item() - 0.1, 0.3, actions[h][n, d].item()
                total += -0.5 * ((a - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)
        extra.append(total)
    torch.testing.assert_close(logws[1] - logws[0], torch.tensor([extra]), rtol=1e-4, atol=1e-4)


# ==============================================================================================
# CEM and MPPI on a toy reward with a known best action sequence
# ==============================================================================================

A_STAR = torch.tensor([[0.5, -0.3, 0.2],      # best action at planning step 0
                       [-0.5, 0.3, 0.0],      # ... step 1
                       [0.1, 0.6, -0.7]])     # ... step 2
D3 = 3


def seq_reward(feat):
    """-||a_h - a*_h||^2, with h read from the step counter of the fake state (1 after the first step)."""
    h = (feat[..., D3] - 1).round().long().clamp(0, A_STAR.shape[0] - 1)
    return -((feat[..., :D3] - A_STAR[h]) ** 2).sum(-1)


def seq_toy():
    wm = FakeWM(seq_reward)
    agent = FakeAgent(D3, lambda N, g: (torch.rand(N, D3, generator=g) < 0.5),
                      lambda feat, u: (torch.zeros_like(u), torch.ones_like(u)),
                      lambda feat: torch.zeros(feat.shape[:-1]))
    return wm, agent


def test_rollout_return_literal():
    wm, agent = seq_toy()
    agent.value_fn = lambda feat: feat[..., 0]                          # v(s_L) = first action coordinate
    actions = torch.rand(3, 4, D3, generator=torch.Generator().manual_seed(0)) * 2 - 1   # [L, N, D]
    got = planner.rollout_return(wm, agent, state0(D3), actions, 0.9)
    for n in range(4):
        want = 0.0
        for h in range(3):
            want += 0.9 ** h * -sum((actions[h, n, d].item() - A_STAR[h, d].item()) ** 2 for d in range(D3))
        want += 0.9 ** 3 * actions[2, n, 0].item()
        assert got[n].item() == pytest.approx(want, rel=1e-5, abs=1e-5)


def test_cem_finds_the_best_first_action():
    wm, agent = seq_toy()
    cfg = cfg_with(plan_horizon=3, gamma=0.99)
    action, info = CEMPlanner(wm, agent, cfg).act(state0(D3), torch.Generator().manual_seed(0))
    assert action.shape == (1, D3)
    assert (action[0] - A_STAR[0]).abs().max() < 0.05, action             # not a*_1 or a*_2
    assert info["std"].item() < 0.1


def test_mppi_finds_the_best_first_action_and_warm_starts():
    wm, agent = seq_toy()
    cfg = cfg_with(mppi_horizon=3, gamma=0.99)
    plan = MPPIPlanner(wm, agent, cfg)
    gen = torch.Generator().manual_seed(0)
    action, info = plan.act(state0(D3), gen)
    assert action.shape == (1, D3)
    assert (action[0] - A_STAR[0]).abs().max() < 0.2, action              # one elite, drawn by its weight
    assert plan.prev_means[0].shape == (3, D3)
    assert (plan.prev_means[0][0] - A_STAR[0]).abs().max() < 0.05, plan.prev_means
    action2, _ = plan.act(state0(D3), gen)                              # warm-started from the shifted plan
    assert (action2[0] - A_STAR[0]).abs().max() < 0.2, action2
    plan.reset()
    assert plan.prev_means == {}


# ==============================================================================================
# Shapes, info fields, options and determinism with the real WorldModel + Focus
# ==============================================================================================

OBS_DIM, ACTION_DIM = 5, 3
UNITS = [[0], [1, 2]]


def real_models(**kw):
    cfg = cfg_with(deter=32, hidden=32, stoch_groups=4, stoch_classes=4, horizon=5, imag_starts=0,
                   n_p=16, plan_horizon=3, cem_iters=2, cem_samples=32, cem_elites=4,
                   mppi_iters=2, mppi_samples=32, mppi_policy_samples=8, mppi_elites=4, **kw)
    torch.manual_seed(0)
    wm = WorldModel((OBS_DIM,), ACTION_DIM, cfg)
    agent = Focus(wm.rssm.feat_dim, ACTION_DIM, UNITS, cfg)
    with torch.no_grad():   # reward and critic output layers start at 0: make the weights differ
        wm.reward.net[-1].weight.normal_(0.0, 0.3)
        agent.critic.net[-1].weight.normal_(0.0, 0.3)
        obs = torch.randn(1, OBS_DIM, generator=torch.Generator().manual_seed(1))
        state, _ = wm.rssm.obs_step(wm.rssm.initial(1), torch.zeros(1, ACTION_DIM), wm.embed(obs),
                                    torch.ones(1, dtype=torch.bool), torch.Generator().manual_seed(2))
    return cfg, wm, agent, state


def act_twice(plan, state):
    """Two calls under the same generator seed, the global RNG scrambled in between."""
    out = []
    for scramble in (0, 999):
        plan.reset()
        torch.manual_seed(scramble)
        out.append(plan.act(state, torch.Generator().manual_seed(11)))
    return out


def assert_same(a, b):
    (act1, info1), (act2, info2) = a, b
    assert torch.equal(act1, act2)
    assert info1.keys() == info2.keys()
    for k in info1:
        assert torch.equal(torch.as_tensor(info1[k]), torch.as_tensor(info2[k])), k


@pytest.mark.smc_planning
@pytest.mark.parametrize("options", [{}, {"smc_loglik": True}])
def test_smc_real_models_info_shapes_and_determinism(options):
    """With the real models, for each option set: repeatable under a generator, action [D] in [-1, 1], info
    shapes and ranges (log_weights, index, ess, 0/1 prompt, probs); other seeds, other weights."""
    cfg, wm, agent, state = real_models(**options)
    plan = make_planner(dataclasses.replace(cfg, planner="smc"), wm, agent)
    assert isinstance(plan, SMCPlanner)
    (action, info), again = act_twice(plan, state)
    assert_same((action, info), again)
    assert action.shape == (1, ACTION_DIM)
    assert action.abs().max() <= 1.0 and torch.isfinite(action).all()
    assert info["log_weights"].shape == (1, cfg.n_p) and torch.isfinite(info["log_weights"]).all()
    assert info["index"].shape == (1,) and 0 <= int(info["index"]) < cfg.n_p
    assert info["ess"].shape == (1,) and 1.0 - 1e-4 <= info["ess"].item() <= cfg.n_p + 1e-4
    assert info["prompt"].shape == (1, len(UNITS))
    assert ((info["prompt"].round() == 0) | (info["prompt"].round() == 1)).all()
    assert info["probs"].shape == (1, len(UNITS))
    assert ((info["probs"] > 0) & (info["probs"] < 1)).all()
    # another seed gives another plan (the weights are not all equal, the draw is random)
    others = [plan.act(state, torch.Generator().manual_seed(s))[1]["log_weights"] for s in (12, 13)]
    assert not torch.equal(others[0], others[1])


@pytest.mark.smc_planning
def test_smc_real_models_preference_off():
    """With preference="off", SMC returns an action [D] in [-1, 1] and N_p log-weights, and info has no
    prompt."""
    cfg, wm, agent, state = real_models(preference="off")
    action, info = SMCPlanner(wm, agent, cfg).act(state, torch.Generator().manual_seed(0))
    assert action.shape == (1, ACTION_DIM) and action.abs().max() <= 1.0
    assert "prompt" not in info and info["log_weights"].shape == (1, cfg.n_p)


@pytest.mark.parametrize("name,cls", [("cem", CEMPlanner), ("mppi", MPPIPlanner), ("policy", PolicyPlanner)])
def test_baselines_real_models_shapes_and_determinism(name, cls):
    cfg, wm, agent, state = real_models()
    plan = make_planner(dataclasses.replace(cfg, planner=name), wm, agent)
    assert isinstance(plan, cls)
    (action, info), again = act_twice(plan, state)
    assert_same((action, info), again)
    assert action.shape == (1, ACTION_DIM)
    assert torch.isfinite(action).all() and action.abs().max() <= 1.0
    if name == "policy":
        assert info["prompt"].shape == (1, len(UNITS)) and info["probs"].shape == (1, len(UNITS))
    else:
        assert info["std"].shape == (1,) and info["std"].item() > 0


def test_make_planner_rejects_unknown_name():
    cfg, wm, agent, _ = real_models()
    with pytest.raises(ValueError, match="bogus"):
        make_planner(dataclasses.replace(cfg, planner="bogus"), wm, agent)
