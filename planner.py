"""Acting in the environment: preference-based SMC planning (Section 3.4, Eq. 6, Algorithm 1 lines 18-34)
and the baselines the paper compares it with.

    smc     FOCUS: N_p prompts u_n ~ pi_phi1(s_t), each kept fixed over the horizon L; actions from
            pi_phi2(s, u_n); prior dynamics; log w_n += r + gamma v(s') - v(s) (Eq. 6); one particle is
            drawn from Categorical(logits = log w) and its first action is executed.
    cem     Fig. 5c: a Gaussian over action sequences, refit to the elites (value bootstrap at the end).
    mppi    TD-MPC2's planner (Fig. 12): policy-seeded + Gaussian samples, elites weighted by
            exp(temperature * (G - G_max)), warm start from the previous plan, one elite drawn.
    policy  no planning (the "w/o planning" ablation): u ~ pi_phi1, a ~ pi_phi2, once.

Every planner takes a batch of B current posterior states (a dict of [B, ...] tensors, from RSSM.obs_step:
B = 1 while collecting, B = the evaluation episodes run side by side) and returns (actions [B, D], info),
one plan per state. All particles / samples of a step live in one batched tensor, and a torch.Generator
(on the model's device) makes a call repeatable.
"""
import math

import torch

from focus import sample_action


def smc_log_weights(rewards, values, gamma):  # Eq. 6
    """log w_n = sum_h A_{h,n} = sum_h [ r_{h,n} + gamma * v(s_{h+1,n}) - v(s_{h,n}) ]

    Eq. 6 multiplies w by exp(A) each step, starting from w = 1; in log space that is a sum.
    rewards: [L, N] for the steps h -> h+1; values: [L+1, N] = v(s_0 .. s_L). Returns [N].
    """
    # BEGIN ASSIGNMENT smc_log_weights
    return (rewards + gamma * values[1:] - values[:-1]).sum(0)
    # END ASSIGNMENT smc_log_weights


def _repeat(state, n):
    """B states [B, ...] -> each n times: [B * n, ...], row b * n + i is copy i of state b."""
    return {k: v[:, None].expand(v.shape[0], n, *v.shape[1:]).reshape(-1, *v.shape[1:]) for k, v in state.items()}


def _rows(state):
    """B states [B, ...] -> B states [1, ...], for the planners that plan one state at a time."""
    return [{k: v[b:b + 1] for k, v in state.items()} for b in range(state["deter"].shape[0])]


def _normal_log_prob(a, mean, std):
    return (-0.5 * ((a - mean) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)


def _draw(logits, generator):
    """One index per row from Categorical(logits) [B, N] -> [B], repeatable under a generator."""
    return torch.multinomial(torch.softmax(logits, -1), 1, generator=generator).squeeze(-1)


# ----------------------------------------------------------------------------------------------
# FOCUS: preference-based sequential Monte Carlo planning
# ----------------------------------------------------------------------------------------------

class SMCPlanner:
    def __init__(self, wm, agent, cfg):
        self.wm, self.agent, self.cfg = wm, agent, cfg

    def reset(self):
        pass   # SMC keeps nothing between steps: no online refitting (Section 3.4)

    @torch.no_grad()
    def act(self, state, generator=None):
        """Algorithm 1, lines 22-32, for B states at once: state (the posteriors s_t, [B, ...]) ->
        (actions [B, D], info). For each state b on its own:

            line 22-24   N_p particles at s_t, each with its prompt u_n ~ pi_phi1(s_t) (fixed over the
                         horizon) and log w_n = 0 (w_n = 1)
            line 25-29   for h = 0 .. L-1:  a_n ~ pi_phi2(s_n, u_n) (sample_action),
                         s_n' ~ p(s' | s_n, a_n) (imagine_step), log w_n += r^(s_n') + gamma v(s_n') - v(s_n)
                         (smc_log_weights on that one step), then s_n <- s_n'
            line 31-32   n ~ Categorical(logits = log w), the action = particle n's first action

        The B * N_p particles are one batch: row b * N_p + n is particle n of state b (_repeat).
        Option (Section 4.5): cfg.smc_loglik adds log pi_phi2(a | s, u) to log w at each step. The
        solution defines `log_w` [B, N_p], `n` [B] (the drawn particles), `u_units` and `probs`
        ([B * N_p, U]; None without prompts): the info below reads them. All randomness from `generator`.
        """
        wm, agent, cfg = self.wm, self.agent, self.cfg
        N_p, L, B = cfg.n_p, cfg.plan_horizon, state["deter"].shape[0]
        # BEGIN ASSIGNMENT smc_planning
        s = _repeat(state, N_p)                                     # line 23: the particles start at s_t
        feat = wm.rssm.feat(s)                                      # [B * N_p, F]
        u, u_units, probs = agent.sample_prompts(feat, generator)   # line 22: u_n, fixed over the horizon
        value = agent.value(feat)                                   # v(s_t) [B * N_p]
        log_w = torch.zeros(B * N_p, device=feat.device)            # line 24: w_n = 1
        first_action = None
        for h in range(L):                                          # line 25
            mean, std = agent.policy(feat, u)                       # line 26: a ~ pi_phi2(s, u_n)
            a = sample_action(mean, std, generator)                 # [B * N_p, D]
            if first_action is None:
                first_action = a
            s = wm.rssm.imagine_step(s, a, generator)               # line 27: s' ~ p(s' | s, a)
            feat = wm.rssm.feat(s)
            reward, next_value = wm.reward.mean(feat), agent.value(feat)
            # lines 28-29: log w += A = r + gamma v(s') - v(s): Eq. 6 over a horizon of one step
            step_rewards = reward[None]                              # [1, B * N_p]: r_h
            step_values = torch.stack([value, next_value])           # [2, B * N_p]: v(s_h), v(s_{h+1})
            log_w = log_w + smc_log_weights(step_rewards, step_values, cfg.gamma)
            if cfg.smc_loglik:   # option: the control-as-inference term the paper leaves out (Sec. 4.5)
                log_w = log_w + _normal_log_prob(a, mean, std)
            value = next_value
        log_w = log_w.view(B, N_p)
        n = _draw(log_w, generator)                                 # line 31: tau_n ~ Categorical(w), per state
        action = first_action.view(B, N_p, -1)[torch.arange(B, device=n.device), n]  # line 32: its first action [B, D]
        # END ASSIGNMENT smc_planning
        w = torch.softmax(log_w, -1)
        info = {"log_weights": log_w, "index": n, "ess": 1.0 / (w ** 2).sum(-1)}
        if u_units is not None:
            info["prompt"] = u_units.view(B, N_p, -1)[torch.arange(B, device=n.device), n]   # chosen prompts over control units [B, U]
            info["probs"] = probs.view(B, N_p, -1)[:, 0]                    # pi_phi1(s_t) Bernoulli probabilities [B, U]
        return action, info


class PolicyPlanner:
    """No planning: one prompt, one action (the "FOCUS w/o planning" ablation)."""

    def __init__(self, wm, agent, cfg):
        self.wm, self.agent = wm, agent

    def reset(self):
        pass

    @torch.no_grad()
    def act(self, state, generator=None):
        feat = self.wm.rssm.feat(state)                            # [B, F]
        u, u_units, probs = self.agent.sample_prompts(feat, generator)
        mean, std = self.agent.policy(feat, u)
        action = sample_action(mean, std, generator)               # [B, D]
        info = {} if u_units is None else {"prompt": u_units, "probs": probs}
        return action, info


# ----------------------------------------------------------------------------------------------
# Baselines that search over action sequences: CEM and TD-MPC2's MPPI
# ----------------------------------------------------------------------------------------------

def rollout_return(wm, agent, state, actions, gamma, generator=None):
    """G = sum_h gamma^h r_h + gamma^L v(s_L) for action sequences actions [L, N, D] from one state -> [N]."""
    L, N = actions.shape[:2]
    s = _repeat(state, N)
    G = torch.zeros(N, device=actions.device)
    for h in range(L):
        s = wm.rssm.imagine_step(s, actions[h], generator)
        G = G + gamma ** h * wm.reward.mean(wm.rssm.feat(s))
    return G + gamma ** L * agent.value(wm.rssm.feat(s))


class CEMPlanner:
    """Cross-entropy method: sample sequences from N(mean, std), refit to the top `cem_elites`.

    NOTE (not in the paper): Fig. 5c names CEM without its details. Ours is the textbook CEM over action
    sequences, as a pure search baseline: it uses neither policy (no prompts, no policy samples), starts
    every decision from N(0, 1) (no warm start), scores a sequence by its imagined return with the critic's
    value at the end (rollout_return), floors the std at 0.05 so that the search cannot collapse to one
    sequence, and executes the refit mean's first action (not a sample).
    """

    def __init__(self, wm, agent, cfg):
        self.wm, self.agent, self.cfg = wm, agent, cfg

    def reset(self):
        pass

    @torch.no_grad()
    def act(self, state, generator=None):
        """B states [B, ...] -> (actions [B, D], info), one search per state (one after another)."""
        plans = [self.plan(row, generator) for row in _rows(state)]
        return torch.stack([a for a, _ in plans]), {"std": torch.stack([info["std"] for _, info in plans])}

    def plan(self, state, generator=None):
        """One state [1, ...] -> (action [D], info)."""
        cfg, dev = self.cfg, state["deter"].device
        L, D = cfg.plan_horizon, self.agent.action_dim
        mean, std = torch.zeros(L, D, device=dev), torch.ones(L, D, device=dev)
        for _ in range(cfg.cem_iters):
            eps = torch.randn(L, cfg.cem_samples, D, generator=generator, device=dev)
            actions = (mean[:, None] + std[:, None] * eps).clamp(-1, 1)            # [L, N, D]
            G = rollout_return(self.wm, self.agent, state, actions, cfg.gamma, generator)
            elites = actions[:, G.topk(cfg.cem_elites).indices]                    # [L, E, D]
            mean, std = elites.mean(1), elites.std(1).clamp(min=0.05)
        return mean[0], {"std": std[0].mean()}


class MPPIPlanner:
    """MPPI as in TD-MPC2: horizon 3, 6 iterations (+2 for >= 20 action dims), 512 samples of which
    24 follow the policy, 64 elites, temperature 0.5, std in [0.05, 2], warm start, one elite drawn."""

    def __init__(self, wm, agent, cfg):
        self.wm, self.agent, self.cfg = wm, agent, cfg
        self.prev_means = {}

    def reset(self):
        self.prev_means = {}   # new episodes: no plan to warm-start from

    @torch.no_grad()
    def act(self, state, generator=None):
        """B states [B, ...] -> (actions [B, D], info), one search per state (one after another), each
        warm-started from the last plan of its own row (its own episode)."""
        plans = [self.plan(row, b, generator) for b, row in enumerate(_rows(state))]
        return torch.stack([a for a, _ in plans]), {"std": torch.stack([info["std"] for _, info in plans])}

    def plan(self, state, row=0, generator=None):
        """One state [1, ...] of episode `row` -> (action [D], info)."""
        cfg, wm, agent, dev = self.cfg, self.wm, self.agent, state["deter"].device
        L, D = cfg.mppi_horizon, agent.action_dim
        iters = cfg.mppi_iters + (2 if D >= 20 else 0)
        P, N = cfg.mppi_policy_samples, cfg.mppi_samples
        # policy-seeded trajectories: roll the (hierarchical) policy through the model
        pi_actions = torch.empty(L, P, D, device=dev)
        s = _repeat(state, P)
        for h in range(L):
            feat = wm.rssm.feat(s)
            u, _, _ = agent.sample_prompts(feat, generator)
            pi_actions[h] = sample_action(*agent.policy(feat, u), generator).clamp(-1, 1)
            s = wm.rssm.imagine_step(s, pi_actions[h], generator)
        mean = torch.zeros(L, D, device=dev)
        if row in self.prev_means:                                                 # warm start, shifted
            mean[:-1] = self.prev_means[row][1:]
        std = torch.full((L, D), 2.0, device=dev)
        actions = torch.empty(L, N, D, device=dev)
        actions[:, :P] = pi_actions
        for _ in range(iters):
            eps = torch.randn(L, N - P, D, generator=generator, device=dev)
            actions[:, P:] = (mean[:, None] + std[:, None] * eps).clamp(-1, 1)
            G = rollout_return(wm, agent, state, actions, cfg.gamma, generator)   # [N]
            top = G.topk(cfg.mppi_elites)
            elites, score = actions[:, top.indices], torch.exp(cfg.mppi_temperature * (top.values - top.values.max()))
            score = score / score.sum()                                            # [E]
            mean = (score[None, :, None] * elites).sum(1)                          # [L, D]
            std = ((score[None, :, None] * (elites - mean[:, None]) ** 2).sum(1)).sqrt().clamp(0.05, 2.0)
        self.prev_means[row] = mean
        # NOTE (not in the paper): TD-MPC2 adds std[0] * noise to this action while training; we return the
        # drawn elite's first action as it is, for collection and evaluation alike.
        pick = torch.multinomial(score, 1, generator=generator).squeeze(0)        # one elite, by its weight
        return elites[0, pick], {"std": std[0].mean()}


def make_planner(cfg, wm, agent):
    if cfg.planner == "smc":
        return SMCPlanner(wm, agent, cfg)
    if cfg.planner == "cem":
        return CEMPlanner(wm, agent, cfg)
    if cfg.planner == "mppi":
        return MPPIPlanner(wm, agent, cfg)
    if cfg.planner == "policy":
        return PolicyPlanner(wm, agent, cfg)
    raise ValueError(f"unknown planner {cfg.planner!r}: choose smc, cem, mppi or policy")
