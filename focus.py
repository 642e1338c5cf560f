"""FOCUS behaviour learning: the paper's contribution (Sections 3.2-3.3, Eq. 2-5, Algorithm 1 lines 8-16: imagination 8-15, update 16).

    Eq. 2   preference policy   u ~ pi_phi1(s)        d independent Bernoullis, one per control unit
            interaction policy  a ~ pi_phi2(s, u)     a Normal per action dimension
    Eq. 3   L_div: actions on dimensions that a prompt selects should differ from the actions of
            prompts that did not select them
    Eq. 4   L_cst: actions on dimensions that neither prompt selects should agree
    Eq. 5   actor  = L_div + L_cst - V^lambda - eta * H(a | s, sg(u)),   critic = 1/2 (v - sg(V^lambda))^2
            (we train the critic as DreamerV3 does: a two-hot cross-entropy against sg(V^lambda) plus a
            slow-critic regulariser, see Focus.update)

Imagination (Algorithm 1 lines 8-15): from posterior states of a replay batch, H steps; at each step
N_c prompts, N_c actions and N_c next states in one batched call, and the candidate whose next state
has the highest value becomes the trajectory's next state. Eq. 3-4 are computed at the first step only.

Borrowed from DreamerV3: the two-hot critic on symlog returns with a slow EMA regulariser, the
lambda-return, return normalisation by an EMA of the 5th-95th percentile range, backpropagation of
the return through the learned dynamics (continuous actions), and the optimiser settings.
"""
import copy
import math
from typing import NamedTuple

import torch
import torch.nn as nn

from world_model import TwoHotHead, gumbel_noise, linear_of_concat, mlp, symlog, twohot


# ----------------------------------------------------------------------------------------------
# The equations, as pure tensor functions
# ----------------------------------------------------------------------------------------------

def normal_kl(mean1, std1, mean2, std2):
    """Closed-form KL(N(mean1, std1^2) || N(mean2, std2^2)) per dimension (elementwise):

        KL = ln(std2 / std1) + (std1^2 + (mean1 - mean2)^2) / (2 std2^2) - 1/2

    The KL that Eq. 3 and Eq. 4 sum. All four arguments broadcast against each other; the result
    has their broadcast shape. It is 0 when the two Normals are equal and positive otherwise.
    """
    # BEGIN ASSIGNMENT normal_kl
    return torch.log(std2 / std1) + (std1 ** 2 + (mean1 - mean2) ** 2) / (2 * std2 ** 2) - 0.5
    # END ASSIGNMENT normal_kl


def diversity_loss(mean, std, u):  # Eq. 3
    """L_div = sum_i [ - sum_n I(u_n^i = 1) sum_k I(u_k^i = 0) KL[pi(a_n^i | s, u_n) || sg(pi(a_k^i | s, u_k))] ]

    mean, std, u: [N_c, B, D] (candidate n, batch, action dimension i). The second distribution is
    detached (sg). Summed over dimensions and (n, k) pairs, averaged over the batch.

    NOTE (not in the paper): I(u = 1) is read as u and I(u = 0) as 1 - u, so that with a straight-through
    u the gradient reaches the preference policy through the indicators too (Section 3.3: "we do not stop
    the gradient at u_n"; an indicator function itself has no gradient). Reading them as constants was
    measured and changed the return within the noise (results/sweep.md).
    """
    # BEGIN ASSIGNMENT diversity_loss
    # pairwise KL, first argument candidate n, second (detached) candidate k
    kl = normal_kl(mean[:, None], std[:, None], mean[None].detach(), std[None].detach())  # [N_c, N_c, B, D]
    selected_vs_not = u[:, None] * (1 - u[None])                                          # [N_c, N_c, B, D]
    return -(selected_vs_not * kl).sum((0, 1, 3)).mean()
    # END ASSIGNMENT diversity_loss


def consistency_loss(mean, std, u):  # Eq. 4
    """L_cst = sum_j [ sum_n I(u_n^j = 0) sum_k I(u_k^j = 0) KL[p(a_n^j | s, u_n) || sg(p(a_k^j | s, u_k))] ]

    Same shapes and conventions as `diversity_loss`: dimensions that both prompts leave unselected
    should get the same action distribution.
    """
    # BEGIN ASSIGNMENT consistency_loss
    kl = normal_kl(mean[:, None], std[:, None], mean[None].detach(), std[None].detach())  # [N_c, N_c, B, D]
    both_unselected = (1 - u[:, None]) * (1 - u[None])                                    # [N_c, N_c, B, D]
    return (both_unselected * kl).sum((0, 1, 3)).mean()
    # END ASSIGNMENT consistency_loss


def per_pair_and_dim(loss, n_c, action_dim):
    """An Eq. 3 or Eq. 4 sum -> its mean per (n, k) prompt pair and action dimension: loss / (N_c^2 D).

    NOTE (not in the paper): Eq. 3-4 sum over N_c^2 prompt pairs and all D action dimensions, so at
    weight 1 they grow with N_c^2 * D (336 terms on humanoid) while the normalised return -V^lambda / S
    stays of order 1: with the literal sums L_div swamped the return on walker_stand and drove the
    policy's entropy down (a smaller std makes every KL larger; results/sweep.md). As a mean, each term
    is a per-dimension KL whatever the task's action size. `--div_cst_norm sum` is Eq. 3-4 as printed
    (the paper preset).
    """
    return loss / (n_c * n_c * action_dim)


def lambda_return(reward, value, cont, gamma, lam):
    """TD(lambda) return of an imagined trajectory (DreamerV3), the V^lambda of Eq. 5.

        R_t = r_t + gamma * c_t * ((1 - lam) * v_{t+1} + lam * R_{t+1}),   R_H = v_H

    reward, cont: [H, B] for the step t -> t+1; value: [H+1, B] = v(s_0 .. s_H). Returns [H, B].
    """
    # BEGIN ASSIGNMENT lambda_return
    H = reward.shape[0]
    R, out = value[H], []
    for t in reversed(range(H)):
        R = reward[t] + gamma * cont[t] * ((1 - lam) * value[t + 1] + lam * R)
        out.append(R)
    return torch.stack(out[::-1])                                      # [H, B]
    # END ASSIGNMENT lambda_return


def imagination_weights(cont, gamma):
    """w_t = prod_{j<t} gamma * c_j: how much imagined step t counts in the actor and critic losses.

    NOTE (not in the paper): Eq. 5 weighs every step t equally. DreamerV3 and dreamerv3-torch weigh
    step t by the discount and by the predicted chance that the imagined episode is still going at t;
    we do the same (the weights are constants: no gradient flows into them). cont [H, N] -> [H, N].
    """
    disc = (gamma * cont).detach()
    return torch.cumprod(torch.cat([torch.ones_like(disc[:1]), disc[:-1]]), 0)


def actor_loss(ret, scale, entropy, weight, div, cst, eta, div_scale=1.0, cst_scale=1.0,
               div_cst_retnorm=False):  # Eq. 5
    """Eq. 5, the actor:  L_div + L_cst - V^lambda - eta * H(a | s, sg(u)), as we weigh and normalise it:

        L = mean_{t, n} w_t * ( -V^lambda_t / S  -  eta * H_t )  +  (div_scale * L_div  +  cst_scale * L_cst) / S'

    with S' = S if div_cst_retnorm else 1.

    ret [H, N]       V^lambda_t (lambda_return), with its graph: the return is back-propagated
                     through the learned dynamics into the actions (and, through u, into pi_phi1)
    scale []         S = max(1, P95 - P5) of the returns (ReturnNorm.scale)
    entropy [H, N]   H_t = H[pi_phi2(a | sg(s_t), sg(u_t))] (Focus.entropy)
    weight [H, N]    w_t = prod_{j<t} gamma c_j (imagination_weights), constants
    div, cst []      L_div (Eq. 3) and L_cst (Eq. 4) of the first imagined step
    div_scale, cst_scale   their weights (floats or 0-dim tensors)
    -> a scalar.

    NOTE (not in the paper): the return is divided by S (DreamerV3's return normalisation), so that
    eta and the L_div / L_cst weights mean the same on every task whatever its reward scale; Eq. 5
    uses V^lambda as it is. Eq. 5 sums over t; we average over t and N (DreamerV3), so the
    first-step L_div / L_cst enter once, each with its weight.

    NOTE (not in the paper): with div_cst_retnorm, L_div and L_cst are divided by S as well. Eq. 5 adds
    them to the raw V^lambda at weight 1; dividing V^lambda alone by S (S grows from 1 to 10-65 over a
    50K run) would raise their weight against the return S-fold. Dividing the whole bracket by S keeps
    Eq. 5's 1 : 1 ratio between L_div, L_cst and V^lambda, whatever the task's reward scale (the tiny
    preset; measured in results/sweep.md).
    """
    # BEGIN ASSIGNMENT actor_loss
    adv = ret / scale
    focus_terms = div_scale * div + cst_scale * cst
    if div_cst_retnorm:
        focus_terms = focus_terms / scale
    return (weight * (-adv - eta * entropy)).mean() + focus_terms
    # END ASSIGNMENT actor_loss


def critic_loss(logits, target, slow_target, weight, bins, slow_scale):  # Eq. 5
    """Eq. 5, the critic:  1/2 (v_psi(s_t) - sg(V^lambda_t))^2, in DreamerV3's two-hot form:

        L = mean_{t, n} w_t * ( CE(twohot(symlog(sg(V^lambda_t))), p_t)  +  slow_scale * CE(twohot(symlog(v_slow(s_t))), p_t) )

    where p_t = softmax(logits_t) is the critic's categorical over the K symlog bins, CE(y, p) =
    -sum_k y_k ln p_k, and v_slow the slow EMA copy of the critic. logits [H, N, K], target [H, N]
    (V^lambda; the function stops its gradient itself), slow_target [H, N], weight [H, N], bins [K]
    -> a scalar.

    NOTE (not in the paper): Eq. 5 writes the critic loss as a squared error. We use DreamerV3's
    form: v is a categorical over 255 symlog bins trained by cross-entropy against the two-hot code
    of sg(V^lambda) (robust to the return's scale), plus the same cross-entropy against the slow
    critic's value (weight --slow_critic_scale), which keeps the critic from chasing its own
    bootstrapped targets.
    """
    # BEGIN ASSIGNMENT critic_loss
    logp = logits.log_softmax(-1)                                      # [H, N, K]
    nll = -(twohot(symlog(target.detach()), bins) * logp).sum(-1)      # [H, N]
    reg = -(twohot(symlog(slow_target.detach()), bins) * logp).sum(-1)
    return (weight * (nll + slow_scale * reg)).mean()
    # END ASSIGNMENT critic_loss


def select_best(values):
    """Algorithm 1 line 14: for each trajectory, the candidate whose next state has the highest value.

    values: [N_c, B] -> index [B] into the candidate axis. The choice is not differentiated.
    """
    # BEGIN ASSIGNMENT select_best
    return values.detach().argmax(0)
    # END ASSIGNMENT select_best


def take(x, index):
    """x [N_c, B, ...], index [B] -> x[index[b], b] for every b: [B, ...]."""
    return x[index, torch.arange(x.shape[1], device=x.device)]


def straight_through_bernoulli(probs, generator=None):
    """u ~ Bernoulli(probs) in value, with the gradient of probs: u + p - sg(p) (Section 3.3).

    NOTE (not in the paper): Section 3.3 says the gradient is not stopped at u but not how it passes
    a Bernoulli sample; the straight-through estimator is our choice (the value stays exactly 0 or 1).
    """
    # BEGIN ASSIGNMENT straight_through
    hard = (torch.rand(probs.shape, generator=generator, device=probs.device) < probs).to(probs.dtype)
    return hard + (probs - probs.detach())   # brackets: the value stays exactly 0 or 1
    # END ASSIGNMENT straight_through


def gumbel_topk(logits, k, generator=None):
    """Appendix C.7 ablation: exactly k units, chosen by Gumbel top-k over softmax(logits).

    NOTE (not in the paper): the paper does not say how gradients pass; we use the same
    straight-through trick as the Bernoulli prompt, with the softmax probabilities.
    """
    index = (logits + gumbel_noise(logits, generator)).topk(k, -1).indices   # [..., k]
    hard = torch.zeros_like(logits).scatter_(-1, index, 1.0)
    probs = logits.softmax(-1)
    return hard + (probs - probs.detach())


class ReturnNorm(nn.Module):
    """S = max(1, P95 - P5) of lambda-returns, each percentile tracked by an EMA (DreamerV3)."""

    def __init__(self, decay=0.99):
        super().__init__()
        self.decay = decay
        self.register_buffer("lo", torch.zeros(()))
        self.register_buffer("hi", torch.zeros(()))

    def update(self, ret):
        """lo <- decay * lo + (1 - decay) * P5(ret),  hi <- the same with P95 (percentiles over all of ret,
        linearly interpolated, as torch.quantile; no gradient). Both start at 0."""
        # BEGIN ASSIGNMENT actor_loss
        q = torch.quantile(ret.detach().flatten().float(), torch.tensor([0.05, 0.95], device=ret.device))
        self.lo.mul_(self.decay).add_((1 - self.decay) * q[0])
        self.hi.mul_(self.decay).add_((1 - self.decay) * q[1])
        # END ASSIGNMENT actor_loss

    def spread(self):
        """hi - lo, the EMA estimate of P95 - P5 (0 until the returns differ)."""
        return self.hi - self.lo

    def scale(self):
        """S = max(1, hi - lo): returns that spread less than 1 are not scaled up."""
        # BEGIN ASSIGNMENT actor_loss
        return torch.clamp(self.hi - self.lo, min=1.0)
        # END ASSIGNMENT actor_loss


class frozen:
    """Context manager: parameters of `modules` get no gradient (used while the actor imagines)."""

    def __init__(self, *modules):
        self.params = [p for m in modules for p in m.parameters()]

    def __enter__(self):
        self.old = [p.requires_grad for p in self.params]
        for p in self.params:
            p.requires_grad_(False)

    def __exit__(self, *exc):
        for p, old in zip(self.params, self.old):
            p.requires_grad_(old)


# ----------------------------------------------------------------------------------------------
# The networks: pi_phi1, pi_phi2, v_psi
# ----------------------------------------------------------------------------------------------

class Prompt(NamedTuple):
    """A sampled preference prompt u ~ pi_phi1(s) (Eq. 2), in the three forms its users need."""
    u: torch.Tensor          # [..., D] over action dimensions: the interaction policy's input
    u_units: torch.Tensor    # [..., U] over control units: what was selected (plots, L_div / L_cst metrics)
    probs: torch.Tensor      # [..., U] the Bernoulli probabilities pi_phi1(s)


class PreferencePolicy(nn.Module):
    """pi_phi1(s): one Bernoulli logit per control unit (Eq. 2), plus optional prior logits."""

    def __init__(self, feat_dim, control_units, action_dim, cfg, prior_logits=None):
        super().__init__()
        U = len(control_units)
        self.net = mlp(feat_dim, cfg.hidden, cfg.mlp_layers, U)
        # unit_to_dim[j, i] = 1 if action dimension i belongs to control unit j
        unit_to_dim = torch.zeros(U, action_dim)
        for j, dims in enumerate(control_units):
            unit_to_dim[j, dims] = 1.0
        self.register_buffer("unit_to_dim", unit_to_dim)               # [U, D]
        prior = torch.zeros(U) if prior_logits is None else torch.as_tensor(prior_logits, dtype=torch.float32)
        self.register_buffer("prior_logits", prior)                    # [U]
        self.sampler = cfg.prompt_sampler                              # bernoulli | gumbel_topk
        self.k = math.ceil(cfg.topk_frac * U)

    def logits(self, feat):
        # NOTE (not in the paper): prior knowledge on which units matter (the paper's abstract) enters as
        # a fixed logit added per unit (--prior_logits name=value); zero by default.
        return self.net(feat) + self.prior_logits                      # [..., U]

    def sample(self, feat, generator=None, n=None):  # Eq. 2, first half
        """u ~ pi_phi1(s): one Bernoulli per control unit j, p_j = sigmoid(logit_j(s)), expanded to actions.

            p = sigmoid(self.logits(feat))                  [..., U]
            u_units ~ Bernoulli(p), straight-through        [..., U]   (straight_through_bernoulli)
            u_i = u_units[j] for every action dimension i of unit j:  u = u_units @ unit_to_dim   [..., D]

        feat [N, F] -> Prompt(u [N, D], u_units [N, U], probs [N, U]). With n, n prompts per state:
        [n, N, ...]; the n prompts share one distribution pi_phi1(s), so the network runs once on the N
        states, not n times; logits and probs are expanded to [n, N, U] before sampling. With
        cfg.prompt_sampler == "gumbel_topk", u_units = gumbel_topk(logits, self.k) (the Appendix C.7 ablation)
        instead of the Bernoullis; probs stays sigmoid(logits) in both cases.
        Use straight_through_bernoulli and gumbel_topk for the samples: the tests replace them.
        """
        # BEGIN ASSIGNMENT preference_policy
        logits = self.logits(feat)
        if n is not None:
            logits = logits.expand(n, *logits.shape)                  # [n, N, U]
        probs = torch.sigmoid(logits)
        if self.sampler == "gumbel_topk":
            u_units = gumbel_topk(logits, self.k, generator)
        else:
            u_units = straight_through_bernoulli(probs, generator)
        return Prompt(u_units @ self.unit_to_dim, u_units, probs)     # [..., U] @ [U, D] -> [..., D]
        # END ASSIGNMENT preference_policy


class InteractionPolicy(nn.Module):
    """pi_phi2(s, u): mean = tanh(.), std = 0.9 * sigmoid(. + 2) + 0.1, one Normal per dimension."""

    def __init__(self, feat_dim, action_dim, cfg, use_prompt=True):
        super().__init__()
        self.use_prompt = use_prompt
        self.net = mlp(feat_dim + (action_dim if use_prompt else 0), cfg.hidden, cfg.mlp_layers, 2 * action_dim)

    def forward(self, feat, u=None):  # Eq. 2, second half
        """pi_phi2(a | s, u): a diagonal Normal over the D action dimensions, conditioned on the prompt.

            x = concat(s, u)  (s alone when the preference policy is off, u is then None)
            m, r = split(self.net(x))                       [..., D] each
            mean = tanh(m),   std = 0.9 * sigmoid(r + 2) + 0.1

        feat [..., F], u [..., D] -> (mean [..., D], std [..., D]); the leading dims of feat and u broadcast
        (feat [N, F] with u [N_c, N, D] gives [N_c, N, D]; world_model.linear_of_concat does that for
        the first layer, or expand feat before the concatenation: the same numbers).

        NOTE (not in the paper): the paper does not give the Normal's parameterisation; we use
        DreamerV3's: mean = tanh(.), std = 0.9 * sigmoid(. + 2) + 0.1 (in [0.1, 1], ~0.9 at start).
        """
        # BEGIN ASSIGNMENT preference_policy
        if self.use_prompt:
            # the N_c prompts of a step may share one state (feat [N, F], u [N_c, N, D]): linear_of_concat
            x = self.net[1:](linear_of_concat(self.net[0], feat, u))
        else:
            x = self.net(feat)
        mean, std = x.chunk(2, -1)
        return torch.tanh(mean), (1.0 - 0.1) * torch.sigmoid(std + 2.0) + 0.1
        # END ASSIGNMENT preference_policy


def sample_action(mean, std, generator=None):
    """Reparameterised Normal sample (rsample), clipped to [-1, 1] as the environment does.

        a = clip(mean + std * eps, -1, 1),   eps ~ N(0, 1)

    NOTE (not in the paper): the clip passes the gradient as if the sample were not clipped (straight through);
    the value is the clipped action that the world model and the environment see. The clipped action's own
    gradient (zero for a sample beyond the edge) was measured on ball_in_cup_catch and reacher_easy and not
    taken: over five seeds it did not raise FOCUS on ball_in_cup_catch, and one seed failed with it where the
    defaults learned (results/sweep.md).
    """
    a = mean + std * torch.randn(mean.shape, generator=generator, device=mean.device)
    return a + (a.clamp(-1.0, 1.0) - a).detach()


def normal_entropy(std):
    """Entropy of a diagonal Normal, summed over the action dimensions: [..., D] -> [...].

        H = sum_i ( ln std_i + 1/2 ln(2 pi e) )     (it does not depend on the mean)
    """
    # BEGIN ASSIGNMENT actor_loss
    return (torch.log(std) + 0.5 * math.log(2 * math.pi * math.e)).sum(-1)
    # END ASSIGNMENT actor_loss


# ----------------------------------------------------------------------------------------------
# The agent: imagination (Algorithm 1 lines 8-15) and the update (line 16, Eq. 5)
# ----------------------------------------------------------------------------------------------

class Focus(nn.Module):
    """The hierarchical actor (pi_phi1 `preference`, pi_phi2 `interaction`) and the critic v_psi, with
    their optimisers: imagination (Algorithm 1 lines 8-15) and the update (line 16, Eq. 5)."""

    def __init__(self, feat_dim, action_dim, control_units, cfg, prior_logits=None):
        super().__init__()
        self.cfg = cfg
        self.action_dim = action_dim
        self.use_prompt = cfg.preference == "on"
        # NOTE (not in the paper): with the preference policy off this is DreamerV3's actor: no prompt, N_c = 1.
        self.n_c = cfg.n_c if self.use_prompt else 1
        self.preference = PreferencePolicy(feat_dim, control_units, action_dim, cfg, prior_logits)   # pi_phi1
        self.interaction = InteractionPolicy(feat_dim, action_dim, cfg, self.use_prompt)             # pi_phi2
        self.critic = TwoHotHead(feat_dim, cfg.hidden, cfg.mlp_layers)                               # v_psi
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.retnorm = ReturnNorm(cfg.retnorm_decay)
        # NOTE (not in the paper): Eq. 5 is one actor loss over (phi1, phi2); we minimise it with one Adam over
        # both policies' parameters (--actor_lr), and the critic's loss with another (--critic_lr).
        # fused=True: one kernel for all parameters instead of a few per tensor (the same Adam)
        actor_params = list(self.interaction.parameters()) + (list(self.preference.parameters()) if self.use_prompt else [])
        self.actor_opt = torch.optim.Adam(actor_params, lr=cfg.actor_lr, eps=cfg.ac_eps, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=cfg.ac_eps, fused=True)

    # -- the pieces the planner uses too ---------------------------------------------------------
    def sample_prompts(self, feat, generator=None, n=None):
        """u ~ pi_phi1(s), Eq. 2 (a Prompt of Nones when the preference policy is off); n prompts per state if n is given."""
        if not self.use_prompt:
            return Prompt(None, None, None)
        return self.preference.sample(feat, generator, n)

    def policy(self, feat, u):
        """(mean, std) of pi_phi2(a | s, u), Eq. 2."""
        return self.interaction(feat, u)

    def value(self, feat):
        return self.critic.mean(feat)

    # -- Algorithm 1, lines 8-15 -----------------------------------------------------------------
    def imagine(self, wm, start, generator=None):  # Algorithm 1, lines 8-15
        """Roll out H steps from start states [N, ...] with N_c candidates per step.

        For t = 0 .. H-1, from the current states s_t [N] (the policies see sg(s_t)):
            line 10   N_c prompts per state         u^n ~ pi_phi1(sg(s_t))        self.sample_prompts(.., n=N_c)
            line 11   one action per prompt         a^n ~ pi_phi2(sg(s_t), u^n)   self.policy, sample_action
            line 13   at t = 0 only: L_div (Eq. 3), L_cst (Eq. 4) of the N_c (mean, std, u), as sums
            line 12   one next state per action     s^n ~ p(s' | s_t, a^n)        wm.rssm.imagine_step
            line 14   keep the best candidate       n* = argmax_n v(s^n)           self.value, select_best, take
                      "keep" (Algorithm 1): s_{t+1} = s^{n*}; "resample" (tiny): s_{t+1} from a fresh action
                      of pi_phi2(sg(s_t), u^{n*})  (cfg.candidate_action, a NOTE below)
        then v, r^, c^ of the kept states s_0 .. s_H, and the kept prompts sg(u^{n*}).
        Random numbers, all from `generator`, in this order at every step: prompts, actions, next states
        (with "resample" then the fresh action and its next state). Line 14's choice passes no gradient, so the
        N_c next states are drawn under no_grad; "keep" then takes the kept step again with gradient on its drawn
        z (imagine_step(.., sample=z)): the same numbers and gradients, with a backward pass over N rows, not
        N_c * N. Use the helpers named above for the samples: the tests replace them. With the preference
        policy off, N_c = 1 (the candidate axis kept, of size 1), u is None and L_div = L_cst = 0.

        Returns a dict: feat [H+1, N, F] (s_0 = the start states), value [H+1, N], reward / cont [H, N],
        u [H, N, D] (detached; None without prompts), div / cst [], first (mean / std / u / u_units / probs of
        step 0, [N_c, N, ...]) and action_std [] (pi_phi2's mean std; detached).
        """
        # BEGIN ASSIGNMENT imagine
        H, N_c = self.cfg.horizon, self.n_c
        state = start
        feats, prompts, stds = [wm.rssm.feat(state)], [], []
        zero = torch.zeros((), device=start["deter"].device)
        div = cst = zero
        for t in range(H):
            # NOTE (not in the paper): both policies see sg(s_t), as in DreamerV3 and dreamerv3-torch. The
            # return still reaches a_t through the dynamics s_{t+1} = f(s_t, a_t); what is cut is the path
            # s_t -> pi(s_t) -> a_t, which would let the actor move earlier actions to reshape its own input.
            s_t = feats[-1].detach()                                    # sg(s_t) [N, F]
            u, u_units, probs = self.sample_prompts(s_t, generator, n=N_c)   # line 10: u [N_c, N, D]
            # line 11: [N_c, N, D]; s_t [N, F] is shared by the N_c prompts (broadcast inside the policy)
            mean, std = (x.expand(N_c, *x.shape[-2:]) for x in self.policy(s_t, u))
            action = sample_action(mean, std, generator)   # [N_c, N, D]
            if t == 0:
                first = {"mean": mean, "std": std, "u": u, "u_units": u_units, "probs": probs}
                if u is not None and N_c > 1:                           # line 13, first step only
                    # NOTE (not in the paper): with --div_std detach L_div moves the means only. Maximising
                    # KL[pi_n || sg(pi_k)] over std_n has no bounded optimum (once a selected dimension's std
                    # is above the other's, L_div pushes it further up), and with Eq. 3 as printed the std at
                    # the real states stayed well above the flat actor's (results/sweep.md).
                    div = diversity_loss(mean, std.detach() if self.cfg.div_std == "detach" else std, u)  # Eq. 3
                    cst = consistency_loss(mean, std, u)                                                  # Eq. 4
            stds.append(std.detach().mean())
            if N_c == 1:   # one candidate (the flat variant): line 12 once, nothing to choose
                best = torch.zeros(s_t.shape[0], dtype=torch.long, device=s_t.device)
                state = wm.rssm.imagine_step(state, action[0], generator)                   # [N, ...]
            else:
                with torch.no_grad():   # line 12: N_c next states from one batched prior step, line 14: the best
                    nxt = wm.rssm.imagine_step(state, action, generator)                    # [N_c, N, ...]
                    best = select_best(self.value(wm.rssm.feat(nxt)))                       # [N]
                if self.cfg.candidate_action == "resample":
                    # NOTE (not in the paper): line 14 keeps the candidate whose sampled action led to the best
                    # next state, so the kept action's noise eps is the noise the selection favoured, and the
                    # reparameterised d V / d std = (d V / d a) eps is biased upwards (a toy in
                    # tests/test_focus.py). Here line 14 chooses the prompt, and the trajectory goes on with a
                    # fresh action of that prompt's policy (with --div_std detach it brought the std at the
                    # real states down to the flat actor's: results/sweep.md).
                    action = sample_action(take(mean, best), take(std, best), generator)
                    state = wm.rssm.imagine_step(state, action, generator)                  # [N, ...]
                else:   # Algorithm 1: the kept candidate's step, again with gradient, on its drawn z
                    state = wm.rssm.imagine_step(state, take(action, best), sample=take(nxt["stoch"], best))
            feats.append(wm.rssm.feat(state))
            prompts.append(None if u is None else take(u, best).detach())
        # line 14's record of v(s_{t+1}), r^(s_{t+1}), c^(s_{t+1}), all H steps at once (nothing in the loop reads
        # them). NOTE (not in the paper): rewards are predicted for the kept candidates only; line 12 predicts
        # them for all N_c, but the others' are never used.
        feat = torch.stack(feats)                                                     # [H+1, N, F]
        return {"feat": feat, "value": self.value(feat), "reward": wm.reward.mean(feat[1:]),
                "cont": wm.cont_prob(feat[1:]), "u": None if prompts[0] is None else torch.stack(prompts),
                "div": div, "cst": cst, "first": first, "action_std": torch.stack(stds).mean()}
        # END ASSIGNMENT imagine

    # -- Algorithm 1, line 16: Eq. 5 ---------------------------------------------------------------
    def entropy(self, traj):
        """Eq. 5's H(a_t | s_t, sg(u_t)) at the imagined states: [H, N].

            (mean, std) = pi_phi2(sg(s_t), sg(u_t)) for s_t = traj["feat"][:-1] [H, N, F], u_t = traj["u"] [H, N, D]
            H_t = normal_entropy(std)

        A second pass of the interaction policy with the chosen prompts detached (sg(u): the entropy
        bonus trains pi_phi2, never pi_phi1), and u = None when the preference policy is off.

        NOTE (not in the paper): the states are detached too (as DreamerV3 does), so the entropy bonus
        shapes the policy at each state and does not push on earlier actions or prompts.
        """
        # BEGIN ASSIGNMENT actor_loss
        u = None if traj["u"] is None else traj["u"].detach()                  # sg(u_t) [H, N, D]
        _, std = self.policy(traj["feat"][:-1].detach(), u)                    # [H, N, D]
        return normal_entropy(std)                                             # [H, N]
        # END ASSIGNMENT actor_loss

    def update(self, wm, post, generator=None):
        """One actor and one critic step (Eq. 5) on imagined trajectories from posterior states `post` [B, T, ...]."""
        cfg = self.cfg
        # NOTE (not in the paper): Algorithm 1 line 8 draws a fresh observation o_1 from the buffer; we start
        # from posterior states of the world-model batch just trained on (DreamerV3), which saves a second
        # pass of the encoder and the filter; the tiny preset takes a random --imag_starts of its B*T states.
        start = {k: v.detach().flatten(0, 1) for k, v in post.items()}  # [B*T, ...]
        if 0 < cfg.imag_starts < start["deter"].shape[0]:
            idx = torch.randperm(start["deter"].shape[0], generator=generator, device=start["deter"].device)
            start = {k: v[idx[:cfg.imag_starts]] for k, v in start.items()}

        # ---- actor: L_div + L_cst - V^lambda / S - eta * H(a | s, sg(u)) --------------------------
        with frozen(wm, self.critic):   # world model and critic are not trained by the actor loss
            traj = self.imagine(wm, start, generator)
            ret = lambda_return(traj["reward"], traj["value"], traj["cont"], cfg.gamma, cfg.lam)  # [H, N]
            entropy = self.entropy(traj)                                       # [H, N]
        weight = imagination_weights(traj["cont"], cfg.gamma)                  # [H, N]
        self.retnorm.update(ret)
        S = self.retnorm.scale()
        # The weight of L_div and L_cst, all in one place. Eq. 5 adds their sums at weight 1 to V^lambda; here:
        #   / (N_c^2 D)               --div_cst_norm mean: a mean per prompt pair and dimension (per_pair_and_dim)
        #   * div_scale, cst_scale    the ablation's weights (1, as Eq. 5)
        #   * gate = min(1, P95 - P5) --div_cst_gate (NOTE below); 1 without it
        #   / S                       --div_cst_retnorm: on the return's scale (actor_loss)
        div, cst = traj["div"], traj["cst"]                                    # Eq. 3, Eq. 4 as sums
        if cfg.div_cst_norm == "mean":
            div, cst = per_pair_and_dim(div, self.n_c, self.action_dim), per_pair_and_dim(cst, self.n_c, self.action_dim)
        # NOTE (not in the paper): before the first reward every imagined return is 0 or nearly, so Eq. 5's actor
        # loss is L_div + L_cst - eta * H alone, and L_div drives pi_phi2's tanh mean to the edge of the action
        # box, where it passes no gradient (without the gate FOCUS scored 0 on finger_spin seeds whose prefill
        # held no reward; `python diagnose.py noreward`, results/sweep.md). The gate opens as the returns spread.
        gate = self.retnorm.spread().clamp(0.0, 1.0) if cfg.div_cst_gate else 1.0
        loss_actor = actor_loss(ret, S, entropy, weight, div, cst, cfg.eta, cfg.div_scale * gate,
                                cfg.cst_scale * gate, div_cst_retnorm=cfg.div_cst_retnorm)
        self.actor_opt.zero_grad(set_to_none=True)
        loss_actor.backward()
        actor_params = [p for g in self.actor_opt.param_groups for p in g["params"]]
        actor_grad = nn.utils.clip_grad_norm_(actor_params, cfg.ac_clip)
        self.actor_opt.step()

        # ---- critic: two-hot cross-entropy against sg(V^lambda) + slow-critic regulariser ---------
        feat = traj["feat"][:-1].detach()                                      # [H, N, F]
        with torch.no_grad():
            slow_target = self.slow_critic.mean(feat)                          # [H, N]
        loss_critic = critic_loss(self.critic.logits(feat), ret, slow_target, weight, self.critic.bins,
                                  cfg.slow_critic_scale)
        self.critic_opt.zero_grad(set_to_none=True)
        loss_critic.backward()
        critic_grad = nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.ac_clip)
        self.critic_opt.step()
        with torch.no_grad():   # slow critic <- EMA of the critic
            for p_slow, p in zip(self.slow_critic.parameters(), self.critic.parameters()):
                p_slow.lerp_(p, cfg.slow_critic_rate)
        losses = {"actor_loss": loss_actor, "critic_loss": loss_critic, "L_div": div, "L_cst": cst,
                  "actor_grad_norm": actor_grad, "critic_grad_norm": critic_grad, "return_scale": S}
        if cfg.div_cst_gate:   # the weight the gate gave L_div and L_cst (1: open, as Eq. 5)
            losses["div_cst_gate"] = gate
        return self.metrics(traj, ret, entropy, losses)

    def metrics(self, traj, ret, entropy, losses):
        """The update's numbers for metrics.jsonl (floats; per-unit lists for the prompts)."""
        first = traj["first"]
        out = {k: v.item() if torch.is_tensor(v) else float(v) for k, v in losses.items()}
        out.update({
            "policy_entropy": entropy.mean().item(), "imag_return": ret.mean().item(),
            "imag_reward": traj["reward"].mean().item(), "imag_value": traj["value"].mean().item(),
            "value_error": (traj["value"][:-1] - ret).abs().mean().item(),
            "action_std": traj["action_std"].item(),
            # the std at the real states imagination starts from (the std the agent acts with), and how far
            # its mean sits towards the edge of the action box (tanh: |mean| -> 1 is saturated)
            "action_std_start": first["std"].detach().mean().item(),
            "action_mean_abs_start": first["mean"].detach().abs().mean().item()})
        if self.use_prompt:
            freq = first["u_units"].detach().round().mean((0, 1))              # [U] selection frequency
            out["prompt_density"] = freq.mean().item()
            out["pref_freq"] = freq.tolist()
            out["pref_prob"] = first["probs"].detach().mean((0, 1)).tolist()
        return out
