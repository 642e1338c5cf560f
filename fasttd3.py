"""FastTD3 and FastTD3-FOCUS: the paper's model-free variant (Section 4.4, Appendix C.5).

    python fasttd3.py --task walker_walk                       # FastTD3-FOCUS, the two-core preset
    python fasttd3.py --task walker_walk --preference off      # vanilla FastTD3, the same code
    python fasttd3.py --task humanoid_stand --config fasttd3   # FastTD3's published hyperparameters (a GPU)

FastTD3 (Seo et al. 2025) is TD3 made fast: many environments stepped in parallel feed one large batch, the
critic is a pair of C51 distributional critics over a fixed support, the target takes the projected
distribution of the twin with the lower mean (clipped double Q), each environment explores with a noise std
of its own, and observations are normalised by running statistics. The actor is deterministic (tanh).

FastTD3-FOCUS (Appendix C.5) keeps all of that and changes the policy only:

    Eq. 2   u ~ pi_phi1(s)            a 3-layer MLP, one Bernoulli logit per control unit (focus.PreferencePolicy)
            a = pi_phi2(s, u)         FastTD3's actor, with the prompt u as an extra input
    Eq. 3-4 L_div, L_cst              focus.diversity_loss / consistency_loss over N_c prompts of each state
    actor loss = - min(Q1, Q2)(s, pi_phi2(s, u))  +  w (L_div  +  L_cst)        (td3_focus_actor_loss;
                 u: the first of the N_c prompts, as FastTD3's loss takes one action per state;
                 w = 0.1 * min(1, P95 - P5 of Q): a tenth, gated as train.py gates them, NOTEs below)

with no world model and no planning, so the comparison with FastTD3 isolates Eq. 2-4 (Fig. 4, Fig. 16).
The prompt reaches pi_phi1 straight through (focus.straight_through_bernoulli), by the actor's input and by
Eq. 3-4's indicators, as in focus.py.

Left out of FastTD3 (younggyoseo/FastTD3), none of which its HumanoidBench defaults need: n-step returns
(num_steps 1 there; 3 in its DMC example, whose settings did worse here: results/fasttd3.md), bf16 autocast
and torch.compile (speed on a GPU), the cosine learning-rate schedule and reward normalisation. The `fasttd3`
preset is its published HumanoidBench setting; `steps` counts env frames over all environments, where FastTD3's
total_timesteps counts vector steps.

Sections: 1. config and presets; 2. the equations (C51 projection, clipped double-Q target, actor loss);
3. networks; 4. replay and observation normalisation; 5. the learner; 6. the training loop, evaluation,
checkpoints and pictures; 7. the command line.
"""
import argparse
import copy
import dataclasses
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import torch
import torch.nn as nn

from focus import PreferencePolicy, ReturnNorm, consistency_loss, diversity_loss, per_pair_and_dim


# =============================================================================================
# 1. Config and presets
# =============================================================================================

@dataclass
class TD3Config:
    task: str = field(default="walker_walk", metadata={"help": "DMC task as domain_task"})
    seed: int = field(default=0, metadata={"help": "random seed"})
    device: str = field(default="cpu", metadata={"help": "cpu | cuda | cuda:N"})
    logdir: str = field(default="", metadata={"help": "output directory; empty = runs/fasttd3/<task>/<YYYYmmdd-HHMMSS>"})
    preference: str = field(default="on", metadata={"help": "on: FastTD3-FOCUS | off: vanilla FastTD3"})
    steps: int = field(default=500_000, metadata={"help": "total env frames over all environments"})
    action_repeat: int = field(default=2, metadata={"help": "env frames per decision"})
    num_envs: int = field(default=16, metadata={"help": "environments stepped side by side"})
    batch_size: int = field(default=1024, metadata={"help": "transitions per update"})
    buffer_size: int = field(default=10_000, metadata={"help": "replay capacity per environment, in transitions"})
    learning_starts: int = field(default=10, metadata={"help": "vector steps collected before the first update"})
    num_updates: int = field(default=2, metadata={"help": "critic updates per vector step"})
    policy_frequency: int = field(default=2, metadata={"help": "an actor update every this many critic updates"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor"})
    tau: float = field(default=0.1, metadata={"help": "target critic EMA rate"})
    critic_lr: float = field(default=3e-4, metadata={"help": "AdamW learning rate of the critics"})
    actor_lr: float = field(default=3e-4, metadata={"help": "AdamW learning rate of pi_phi2 and pi_phi1"})
    weight_decay: float = field(default=0.1, metadata={"help": "AdamW weight decay"})
    std_min: float = field(default=0.001, metadata={"help": "exploration noise std, lower end of each env's draw"})
    std_max: float = field(default=0.4, metadata={"help": "exploration noise std, upper end of each env's draw"})
    policy_noise: float = field(default=0.001, metadata={"help": "target policy smoothing noise std"})
    noise_clip: float = field(default=0.5, metadata={"help": "target policy smoothing noise clip"})
    num_atoms: int = field(default=101, metadata={"help": "atoms of the C51 critics"})
    v_min: float = field(default=-250.0, metadata={"help": "lowest atom of the critics' support"})
    v_max: float = field(default=250.0, metadata={"help": "highest atom of the critics' support"})
    critic_hidden: int = field(default=256, metadata={"help": "critic widths: this, half, a quarter (FastTD3: 1024)"})
    actor_hidden: int = field(default=128, metadata={"help": "actor widths: this, half, a quarter (FastTD3: 512)"})
    pref_hidden: int = field(default=128, metadata={"help": "width of pi_phi1's two hidden layers"})
    n_c: int = field(default=4, metadata={"help": "N_c: prompts per state in L_div, L_cst (1 with --preference off)"})
    # NOTE (not in the paper): Appendix C.5 adds L_div and L_cst to FastTD3's policy loss and gives no weight; we
    # weigh them by a tenth. Through Eq. 3's sg, L_div moves every prompt's action the same way at every update
    # (tests/test_focus.py shows it), while -Q's pull on the actions is weak early in a run. At weight 1 that drift
    # saturated the actor's tanh on walker_walk before the critic could hold it: one fixed action on three of six
    # joints, stuck below 60 at 350K frames. At a tenth no seed of 3 stuck, and their mean was level with FastTD3's
    # within the seeds' spread. Not a cure where the reward stays near 0: on humanoid_stand a tenth still won
    # against -Q and went to the corners, hence the gate on Q (FastTD3.update_actor, a NOTE there).
    div_scale: float = field(default=0.1, metadata={"help": "weight of L_div (Eq. 3)"})
    cst_scale: float = field(default=0.1, metadata={"help": "weight of L_cst (Eq. 4)"})
    eval_every: int = field(default=50_000, metadata={"help": "evaluate every this many env frames"})
    eval_episodes: int = field(default=10, metadata={"help": "evaluation episodes, side by side (0 = none)"})
    log_every: int = field(default=10_000, metadata={"help": "a metrics.jsonl line every this many env frames"})
    checkpoint_every_s: float = field(default=300.0, metadata={"help": "checkpoint every this many seconds"})
    episode_frames: int = field(default=0, metadata={"help": "truncate episodes at this many frames (0 = the task's)"})


# `cpu` (the dataclass defaults): two CPU cores, sized by return per wall-clock minute (results/fasttd3.md).
# `fasttd3`: FastTD3's published HumanoidBench hyperparameters (younggyoseo/FastTD3, hyperparams.py).
PRESETS = {
    "cpu": {},
    "fasttd3": dict(num_envs=128, batch_size=32_768, buffer_size=1024 * 50, action_repeat=1,
                    critic_hidden=1024, actor_hidden=512, pref_hidden=512, eval_every=100_000),
}
CHOICES = {"preference": ("on", "off")}
# what a run's networks, replay and environments are built with: a --resume cannot change them
RUN_SHAPE = {"task", "preference", "num_envs", "buffer_size", "critic_hidden", "actor_hidden", "pref_hidden",
             "num_atoms", "v_min", "v_max", "action_repeat", "n_c", "seed"}


# =============================================================================================
# 2. The equations
# =============================================================================================

def c51_projection(probs, reward, discount, support):
    """The distributional Bellman target of C51, projected back onto the fixed support.

    Atom z_j of the next state's distribution moves to T z_j = r + discount * z_j (discount = gamma times
    0 at a true terminal, 1 otherwise), clipped to [z_0, z_{K-1}], and its probability p_j is split between
    the two atoms around it in proportion to closeness:

        b_j = (T z_j - z_0) / dz,   l = floor(b_j),   m_l += p_j (1 - (b_j - l)),   m_{l+1} += p_j (b_j - l)

    (all of p_j to m_l when b_j lands on an atom). probs [B, K], reward [B], discount [B], support [K] -> m [B, K].

    NOTE (not FastTD3's code): when b_j lands exactly on an inner atom, FastTD3's projection moves l down and u
    up by one and so gives p_j to each of the two neighbours (twice its mass, the mean kept); here p_j stays on
    the atom, as in C51's algorithm. It matters only where T z_j hits an atom exactly (e.g. a terminal's reward).
    """
    # BEGIN ASSIGNMENT c51_projection
    K = support.shape[0]
    dz = (support[-1] - support[0]) / (K - 1)
    tz = (reward[:, None] + discount[:, None] * support[None]).clamp(support[0], support[-1])   # [B, K]
    b = (tz - support[0]) / dz
    lower = b.floor().clamp(0, K - 1)
    upper_w = b - lower                                            # the share that goes one atom up
    upper = (lower + 1).clamp(max=K - 1)
    m = torch.zeros_like(probs)
    m.scatter_add_(1, lower.long(), probs * (1 - upper_w))
    m.scatter_add_(1, upper.long(), probs * upper_w)
    return m
    # END ASSIGNMENT c51_projection


def clipped_double_q_target(m1, m2, support):
    """Clipped double Q (TD3) in distributional form: per transition, the projected target distribution of
    the twin whose mean sum_j m_j z_j is lower. m1, m2 [B, K] -> [B, K]; both critics learn this one."""
    # BEGIN ASSIGNMENT c51_projection
    lower_first = (m1 * support).sum(-1) < (m2 * support).sum(-1)   # [B]
    return torch.where(lower_first[:, None], m1, m2)
    # END ASSIGNMENT c51_projection


def td3_focus_actor_loss(q, div, cst, div_scale=1.0, cst_scale=1.0):
    """The actor loss of FastTD3-FOCUS: FastTD3's policy loss plus Eq. 3-4 (Appendix C.5).

        L = mean_b [ - Q(s_b, pi_phi2(s_b, u_b)) ]  +  div_scale * L_div  +  cst_scale * L_cst

    q [B]        min(Q1, Q2) at the actor's action for one prompt of each state
    div, cst []  L_div, L_cst of the N_c prompts, per prompt pair and action dimension (per_pair_and_dim)

    Vanilla FastTD3 passes div = cst = 0: its loss is FastTD3's own. (Dividing -Q by the return scale S, as
    FOCUS's actor divides the return, made L_div ten times stronger against it on walker_walk, and the actor's
    tanh saturated within 170K frames: results/fasttd3.md.)
    """
    # BEGIN ASSIGNMENT td3_focus_actor_loss
    return -q.mean() + div_scale * div + cst_scale * cst
    # END ASSIGNMENT td3_focus_actor_loss


# =============================================================================================
# 3. Networks
# =============================================================================================

def relu_mlp(inp, widths, out):
    """FastTD3's MLPs: Linear -> ReLU for each width, then a plain Linear to `out`."""
    mods, dim = [], inp
    for w in widths:
        mods += [nn.Linear(dim, w), nn.ReLU()]
        dim = w
    return nn.Sequential(*mods, nn.Linear(dim, out))


class Actor(nn.Module):
    """pi_phi2(s, u): FastTD3's deterministic actor (widths h, h/2, h/4, tanh output), with the prompt u
    concatenated to the observation when the preference policy is on."""

    def __init__(self, obs_dim, action_dim, hidden, use_prompt):
        super().__init__()
        self.use_prompt = use_prompt
        self.net = relu_mlp(obs_dim + (action_dim if use_prompt else 0), [hidden, hidden // 2, hidden // 4], action_dim)
        nn.init.normal_(self.net[-1].weight, 0.0, 0.01)   # FastTD3: a small output layer, actions near 0 at first
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, obs, u=None):
        """obs [..., F], u [..., D] (None with the preference policy off; the leading dims broadcast) -> a [..., D]."""
        if self.use_prompt:
            obs = obs.expand(*u.shape[:-1], obs.shape[-1])
            obs = torch.cat([obs, u], -1)
        return torch.tanh(self.net(obs))


class TwinCritic(nn.Module):
    """Two C51 critics Q_1, Q_2 (widths h, h/2, h/4, then num_atoms logits) over one fixed support."""

    def __init__(self, obs_dim, action_dim, cfg):
        super().__init__()
        widths = [cfg.critic_hidden, cfg.critic_hidden // 2, cfg.critic_hidden // 4]
        self.q1 = relu_mlp(obs_dim + action_dim, widths, cfg.num_atoms)
        self.q2 = relu_mlp(obs_dim + action_dim, widths, cfg.num_atoms)
        self.register_buffer("support", torch.linspace(cfg.v_min, cfg.v_max, cfg.num_atoms))

    def forward(self, obs, action):
        """-> the two critics' logits [..., K]; obs broadcasts against action's leading dims."""
        x = torch.cat([obs.expand(*action.shape[:-1], obs.shape[-1]), action], -1)
        return self.q1(x), self.q2(x)

    def value(self, logits):
        return (logits.softmax(-1) * self.support).sum(-1)


# =============================================================================================
# 4. Replay and observation normalisation
# =============================================================================================

class TransitionReplay:
    """The last `capacity` transitions of each of N environments, as flat tensors (FIFO per env)."""

    def __init__(self, n_envs, capacity, obs_dim, action_dim):
        self.n, self.capacity, self.pos, self.full = n_envs, capacity, 0, False
        self.data = {"obs": torch.zeros(n_envs, capacity, obs_dim), "action": torch.zeros(n_envs, capacity, action_dim),
                     "reward": torch.zeros(n_envs, capacity), "discount": torch.zeros(n_envs, capacity),
                     "next_obs": torch.zeros(n_envs, capacity, obs_dim)}

    def __len__(self):
        return self.n * (self.capacity if self.full else self.pos)

    def add(self, **rows):
        """One vector step: each value [N, ...]."""
        for k, v in rows.items():
            self.data[k][:, self.pos] = v
        self.pos = (self.pos + 1) % self.capacity
        self.full = self.full or self.pos == 0

    def sample(self, batch, generator):
        """batch transitions, each from a uniform env and step (FastTD3 takes batch / N from every env: the same
        in expectation)."""
        filled = self.capacity if self.full else self.pos
        env = torch.randint(self.n, (batch,), generator=generator)
        t = torch.randint(filled, (batch,), generator=generator)
        return {k: v[env, t] for k, v in self.data.items()}

    def state_dict(self):
        return {"data": self.data, "pos": self.pos, "full": self.full}

    def load_state_dict(self, d):
        self.data, self.pos, self.full = d["data"], d["pos"], d["full"]


class ObsNorm(nn.Module):
    """Running mean and variance of every observation the agent acted on (batched Welford);
    x -> (x - mean) / (std + 0.01), FastTD3's epsilon (a near-constant sensor stays near 0, not huge).

    NOTE (not in the paper): FastTD3 also updates the statistics with every replayed batch it normalises; we
    update them with the observations of the environments only, and normalise a batch's obs and next obs
    with the same statistics."""

    def __init__(self, dim):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros(()))

    def update(self, x):
        n, mean, var = x.shape[0], x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        self.var.copy_((self.var * self.count + var * n + delta ** 2 * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x):
        return (x - self.mean) / (self.var.sqrt() + 0.01)


# =============================================================================================
# 5. The learner
# =============================================================================================

class FastTD3(nn.Module):
    """FastTD3, with pi_phi1 and Eq. 3-4 when cfg.preference == "on" (FastTD3-FOCUS)."""

    def __init__(self, obs_dim, action_dim, control_units, cfg):
        super().__init__()
        self.cfg, self.action_dim, self.focus = cfg, action_dim, cfg.preference == "on"
        self.norm = ObsNorm(obs_dim)
        self.actor = Actor(obs_dim, action_dim, cfg.actor_hidden, self.focus)
        self.critic = TwinCritic(obs_dim, action_dim, cfg)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        actor_params = list(self.actor.parameters())
        if self.focus:   # Appendix C.5: a 3-layer MLP (two hidden layers) of Bernoulli logits
            pref_cfg = SimpleNamespace(hidden=cfg.pref_hidden, mlp_layers=2, prompt_sampler="bernoulli", topk_frac=0.1)
            self.preference = PreferencePolicy(obs_dim, control_units, action_dim, pref_cfg)
            actor_params += list(self.preference.parameters())
            self.qnorm = ReturnNorm()   # EMAs of P5 and P95 of Q at the actor's actions, for the gate
        self.actor_opt = torch.optim.AdamW(actor_params, lr=cfg.actor_lr, weight_decay=cfg.weight_decay)
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), lr=cfg.critic_lr, weight_decay=cfg.weight_decay)

    def prompts(self, obs, generator=None, n=None):
        """(u [.., D], u_units, probs) ~ pi_phi1(s) (straight-through), or Nones with the preference policy off."""
        if not self.focus:
            return None, None, None
        return self.preference.sample(obs, generator, n)

    @torch.no_grad()
    def act(self, obs, noise_std=None, generator=None):
        """Raw observations [N, F] -> (actions [N, D], info). noise_std [N, 1]: FastTD3's exploration, a
        Gaussian of each env's own std added to the action; None acts without noise (evaluation)."""
        x = self.norm(obs)
        u, u_units, probs = self.prompts(x, generator)
        a = self.actor(x, u)
        if noise_std is not None:
            a = a + noise_std * torch.randn(a.shape, generator=generator, device=a.device)
        return a.clamp(-1, 1), ({} if u is None else {"prompt": u_units, "probs": probs})

    def update_critic(self, batch, generator=None):
        """One distributional TD step of both critics against the clipped double-Q target."""
        cfg = self.cfg
        obs, next_obs = self.norm(batch["obs"]), self.norm(batch["next_obs"])
        with torch.no_grad():
            u, _, _ = self.prompts(next_obs, generator)
            noise = (cfg.policy_noise * torch.randn(batch["action"].shape, generator=generator,
                                                    device=obs.device)).clamp(-cfg.noise_clip, cfg.noise_clip)
            next_action = (self.actor(next_obs, u) + noise).clamp(-1, 1)       # target policy smoothing
            l1, l2 = self.target(next_obs, next_action)
            support, discount = self.target.support, cfg.gamma * batch["discount"]
            m1 = c51_projection(l1.softmax(-1), batch["reward"], discount, support)
            m2 = c51_projection(l2.softmax(-1), batch["reward"], discount, support)
            target = clipped_double_q_target(m1, m2, support)                  # [B, K]
        q1, q2 = self.critic(obs, batch["action"])
        loss = -(target * q1.log_softmax(-1)).sum(-1).mean() - (target * q2.log_softmax(-1)).sum(-1).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        with torch.no_grad():   # the target critics follow by an EMA of rate tau
            for p, t in zip(self.critic.parameters(), self.target.parameters()):
                t.lerp_(p, cfg.tau)
        return {"critic_loss": loss.item(), "q_target": (target * support).sum(-1).mean().item()}

    def update_actor(self, batch, generator=None):
        """FastTD3's policy step; for FastTD3-FOCUS with Eq. 3-4 over N_c prompts per state added."""
        cfg = self.cfg
        obs = self.norm(batch["obs"])
        n_c = cfg.n_c if self.focus else 1
        u, u_units, probs = self.prompts(obs, generator, n=n_c)                  # u [N_c, B, D]
        action = self.actor(obs, u)                                             # [N_c, B, D] (FastTD3: [B, D])
        # NOTE (not in the paper): FastTD3's policy loss takes one action per state, a = pi_phi2(s, u) for one
        # u ~ pi_phi1(s); we take the first of the N_c prompts for it. The other N_c - 1 actions enter L_div and
        # L_cst only, as in focus.py, where the return follows the one kept candidate. Evaluating the critics at
        # all N_c actions made the actor update 4x FastTD3's (results/fasttd3.md).
        for p in self.critic.parameters():
            p.requires_grad_(False)
        l1, l2 = self.critic(obs, action[0] if self.focus else action)
        for p in self.critic.parameters():
            p.requires_grad_(True)
        q = torch.minimum(self.critic.value(l1), self.critic.value(l2))   # [B] clipped double Q
        metrics = {}
        if self.focus:
            # NOTE (not in the paper): Eq. 3-4 compare Normals, and FastTD3's actor is deterministic. We read
            # pi_phi2(. | s, u) as the Normal it explores with, of one std for every prompt (std_max, the widest
            # noise an env draws): each KL is then (mean_n - mean_k)^2 / (2 std_max^2), on the means only, as
            # focus.py's L_div with --div_std detach.
            std = torch.full_like(action, cfg.std_max)
            div = per_pair_and_dim(diversity_loss(action, std, u),
                                   n_c, self.action_dim)                                   # Eq. 3
            cst = per_pair_and_dim(consistency_loss(action, std, u), n_c, self.action_dim)   # Eq. 4
            metrics.update(L_div=div.item(), L_cst=cst.item(), prompt_density=u_units.mean().item())
            # NOTE (not in the paper): L_div and L_cst are weighed by gate = min(1, P95 - P5 of Q), train.py's
            # gate on the spread of the returns: train.py's actor loss -V / max(1, S) + min(1, S) (L_div + L_cst)
            # / max(1, S), times max(1, S), is -V + gate (L_div + L_cst). While the critic's values hardly differ
            # (humanoid_stand, whose reward is near 0 while it lies on the floor) -Q barely pulls on the actions,
            # and without the gate L_div alone drove the actor into the corners of the action box, where its tanh
            # passes no gradient. On walker_walk the gate is 1 from about 50K frames on (results/fasttd3.md).
            self.qnorm.update(q)
            gate = self.qnorm.spread().clamp(0.0, 1.0).item()
            metrics["div_gate"] = gate
        else:
            div = cst = torch.zeros((), device=obs.device)
            gate = 1.0
        loss = td3_focus_actor_loss(q, div, cst, cfg.div_scale * gate, cfg.cst_scale * gate)
        self.actor_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_opt.step()
        return {**metrics, "actor_loss": loss.item(), "q_actor": q.mean().item()}


# =============================================================================================
# 6. The training loop, evaluation, checkpoints and pictures
# =============================================================================================

class GreedyActing:
    """train.evaluate's acting interface for FastTD3: its actor without exploration noise (with prompts drawn
    from pi_phi1 for FastTD3-FOCUS); nothing to keep between decisions."""

    def __init__(self, agent, device):
        self.agent, self.device = agent, device

    def reset(self):
        pass

    def __call__(self, obs, generator):
        action, info = self.agent.act(obs.to(self.device), None, generator)
        return action.cpu(), info


def evaluate(agent, cfg, generator, record=False):
    """cfg.eval_episodes episodes side by side (train.evaluate) on the evaluation seeds train.py uses.
    -> (returns, trace of the first episode's prompts and frames)."""
    import envs
    from train import eval_seeds
    from train import evaluate as evaluate_side_by_side
    env = envs.make_vec_env(cfg.task, eval_seeds(cfg.seed, cfg.eval_episodes), action_repeat=cfg.action_repeat,
                            max_frames=cfg.episode_frames)
    try:
        return evaluate_side_by_side(env, GreedyActing(agent, cfg.device), generator, record=record)
    finally:
        env.close()


def save_checkpoint(path, agent, replay, counters, noise_std, generators):
    """Everything a --resume needs, as tensors, numbers and dicts only (loads with weights_only=True)."""
    from train import write_atomic
    write_atomic(path, {"agent": agent.state_dict(), "actor_opt": agent.actor_opt.state_dict(),
                        "critic_opt": agent.critic_opt.state_dict(), "replay": replay.state_dict(),
                        "counters": dict(counters), "noise_std": noise_std,
                        "generators": {k: g.get_state() for k, g in generators.items()}})


def load_checkpoint(path, agent, replay, generators):
    """Restore what save_checkpoint wrote, in place; returns (counters, noise_std). Errors as train.py's."""
    from train import read_safely

    def restore(ckpt):
        agent.load_state_dict(ckpt["agent"])
        agent.actor_opt.load_state_dict(ckpt["actor_opt"])
        agent.critic_opt.load_state_dict(ckpt["critic_opt"])
        replay.load_state_dict(ckpt["replay"])
        for k, g in generators.items():
            g.set_state(ckpt["generators"][k])
        return ckpt["counters"], ckpt["noise_std"]
    return read_safely(path, restore)


def make_plots(logdir, unit_names, trace=None):
    """plots/learning_curve.png, plots/losses.png; from an evaluation trace the preference pictures (Fig. 7, 15, 8
    analogues) and videos/eval.mp4 with the selected units beside each frame (train.py's pictures)."""
    import plots
    from train import plot_learning_curve, plot_trace, read_metrics
    rows = read_metrics(Path(logdir) / "metrics.jsonl")
    curve = lambda key: ([r["env_steps"] for r in rows if key in r], [r[key] for r in rows if key in r])
    plot_learning_curve(rows, "actor", Path(logdir) / "plots" / "learning_curve.png")
    plots.line_plot({k: curve(k) for k in ("critic_loss", "L_div", "L_cst", "prompt_density")},
                    "Losses", "env frames", "", Path(logdir) / "plots" / "losses.png")
    if trace:
        plot_trace(logdir, unit_names, trace)


def train(cfg, resume=False):
    import envs
    from tqdm import tqdm
    from train import eval_generator, read_metrics
    logdir, device = Path(cfg.logdir), torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    probe = envs.make_env(cfg.task, action_repeat=cfg.action_repeat)       # sizes and control units
    obs_dim, D, units, unit_names = probe.obs_shape[0], probe.action_dim, probe.control_units, probe.unit_names
    probe.close()
    agent = FastTD3(obs_dim, D, units, cfg).to(device)
    replay = TransitionReplay(cfg.num_envs, cfg.buffer_size, obs_dim, D)
    generators = {"cpu": torch.Generator().manual_seed(cfg.seed), "model": torch.Generator(device=device).manual_seed(cfg.seed + 1)}
    counters = {"env_steps": 0, "vector_steps": 0, "updates": 0, "episodes": 0, "wall_s": 0.0,
                "next_log": 0, "next_eval": cfg.eval_every}
    # each env explores with a noise std of its own, drawn again whenever its episode ends (FastTD3)
    draw_std = lambda n: cfg.std_min + (cfg.std_max - cfg.std_min) * torch.rand(n, 1, generator=generators["cpu"])
    noise_std = draw_std(cfg.num_envs)
    if resume:
        counters, noise_std = load_checkpoint(logdir / "checkpoint.pt", agent, replay, generators)
        # lines written after the checkpoint describe frames that will now be collected again
        rows = [r for r in read_metrics(logdir / "metrics.jsonl") if r["env_steps"] <= counters["env_steps"]]
        (logdir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        print(f"resumed {logdir} at {counters['env_steps']} env frames (fresh episodes)")
    # env i is seeded by (seed, episodes so far, i): a resumed run goes on with fresh, reproducible episodes
    env = envs.make_vec_env(cfg.task, [cfg.seed * 100_003 + counters["episodes"] + i for i in range(cfg.num_envs)],
                            autoreset=True, action_repeat=cfg.action_repeat, max_frames=cfg.episode_frames)
    logdir.mkdir(parents=True, exist_ok=True)
    (logdir / "config.json").write_text(json.dumps(dataclasses.asdict(cfg), indent=2, sort_keys=True) + "\n")
    log = open(logdir / "metrics.jsonl", "a")
    start = time.time() - counters["wall_s"]
    recent, returns, ep_ret = [], [], torch.zeros(cfg.num_envs, dtype=torch.float64)
    bar = tqdm(total=cfg.steps, initial=counters["env_steps"], unit="frame", dynamic_ncols=True,
               desc=f"{cfg.task} {'FastTD3-FOCUS' if agent.focus else 'FastTD3'}")

    def write(extra=None):
        row = {"env_steps": counters["env_steps"], "updates": counters["updates"], "wall_s": time.time() - start,
               "episodes": counters["episodes"], "threads": torch.get_num_threads(),   # 1 beside another run
               **{k: statistics.fmean(r[k] for r in recent if k in r) for k in {k for r in recent for k in r}}}
        if returns:
            row["episode_return"] = statistics.fmean(returns)
        row.update(extra or {})
        log.write(json.dumps(row) + "\n")
        log.flush()
        recent.clear(), returns.clear()

    def checkpoint():
        counters["wall_s"] = time.time() - start
        save_checkpoint(logdir / "checkpoint.pt", agent, replay, counters, noise_std, generators)

    last_ckpt, obs = time.time(), env.reset()
    try:
        while counters["env_steps"] < cfg.steps:
            agent.norm.update(obs.to(device))
            # FastTD3 acts with its policy from the first step: its small output layer starts the actions near 0,
            # so the noise explores. (The clipped action is what the env executes, and what the replay keeps, so the
            # critics learn Q of the executed action; FastTD3 keeps the unclipped actor output plus noise.)
            action, _ = agent.act(obs.to(device), noise_std.to(device), generators["model"])
            action = action.cpu()
            next_obs, reward, done, infos = env.step(action)
            # the transition's next observation is the last one of an episode that just ended, not the reset's
            true_next = torch.stack([info.get("final_obs", o) for info, o in zip(infos, next_obs)])
            discount = torch.tensor([info["discount"] for info in infos])  # 0 at a true terminal, 1 at a time limit
            replay.add(obs=obs, action=action, reward=reward.float(), discount=discount, next_obs=true_next)
            ep_ret += reward
            for i in torch.nonzero(done).flatten().tolist():
                returns.append(ep_ret[i].item())
                ep_ret[i], counters["episodes"] = 0.0, counters["episodes"] + 1
            noise_std = torch.where(done[:, None], draw_std(cfg.num_envs), noise_std)
            obs = next_obs
            counters["vector_steps"] += 1
            counters["env_steps"] += cfg.num_envs * cfg.action_repeat
            bar.update(cfg.num_envs * cfg.action_repeat)

            if counters["vector_steps"] > cfg.learning_starts:
                for i in range(cfg.num_updates):
                    batch = {k: v.to(device) for k, v in replay.sample(cfg.batch_size, generators["cpu"]).items()}
                    m = agent.update_critic(batch, generators["model"])
                    counters["updates"] += 1
                    if counters["updates"] % cfg.policy_frequency == 0:
                        m.update(agent.update_actor(batch, generators["model"]))
                    if not all(math.isfinite(v) for v in m.values()):
                        raise FloatingPointError(f"a loss became non-finite at {counters['env_steps']} frames: {m}")
                    recent.append(m)
            # the next line and evaluation at the next multiple of their interval (a vector step may span several)
            if counters["env_steps"] >= counters["next_log"]:
                write()
                counters["next_log"] = (counters["env_steps"] // cfg.log_every + 1) * cfg.log_every
            if cfg.eval_episodes and counters["env_steps"] >= counters["next_eval"] and counters["env_steps"] < cfg.steps:
                rets, _ = evaluate(agent, cfg, eval_generator(cfg))
                write({"eval_return_mean": statistics.fmean(rets), "eval_return_std": statistics.pstdev(rets),
                       "eval_returns": rets})
                bar.write(f"[{counters['env_steps']} frames] eval return {statistics.fmean(rets):.1f}")
                counters["next_eval"] = (counters["env_steps"] // cfg.eval_every + 1) * cfg.eval_every
            if time.time() - last_ckpt > cfg.checkpoint_every_s:
                checkpoint()
                last_ckpt = time.time()
        result = None
        if cfg.eval_episodes:
            rets, trace = evaluate(agent, cfg, eval_generator(cfg), record=True)
            result = {"eval_return_mean": statistics.fmean(rets), "eval_return_std": statistics.pstdev(rets),
                      "eval_returns": rets}
            write(result)
        checkpoint()
        make_plots(logdir, unit_names, trace if cfg.eval_episodes else None)
        bar.close()
        print(f"done: {counters['env_steps']} frames, {counters['updates']} updates in {time.time() - start:.0f} s"
              + (f"; eval return {result['eval_return_mean']:.1f}" if result else "") + f"; outputs in {logdir}")
        return result
    except KeyboardInterrupt:
        # the learner as it is now (perhaps between the updates of one vector step); --resume starts fresh episodes
        checkpoint()
        bar.close()
        print(f"interrupted at {counters['env_steps']} frames: checkpoint saved; continue with "
              f"python fasttd3.py --resume {logdir}", file=sys.stderr)
        raise SystemExit(130)
    finally:
        log.close()
        env.close()


# =============================================================================================
# 7. The command line
# =============================================================================================

def parse_args(argv=None):
    from config import parse_bool
    from train import task_error
    parser = argparse.ArgumentParser(description="FastTD3 and FastTD3-FOCUS on DeepMind Control.", allow_abbrev=False)
    parser.add_argument("--config", choices=sorted(PRESETS), default=None, help="preset (default: cpu)")
    parser.add_argument("--resume", metavar="DIR", default=None, help="continue the run in DIR from its checkpoint.pt")
    for f in dataclasses.fields(TD3Config):
        kind = {bool: parse_bool, int: int, float: float, str: str}[f.type]
        parser.add_argument(f"--{f.name}", type=kind, default=None, metavar=f.type.__name__.upper(),
                            help=f"{f.metadata['help']} (cpu: {f.default!r})".replace("%", "%%"))
    args = parser.parse_args(argv)
    explicit = {f.name: getattr(args, f.name) for f in dataclasses.fields(TD3Config) if getattr(args, f.name) is not None}
    if args.resume:
        path = Path(args.resume) / "config.json"
        if args.config or not path.is_file():
            parser.error(f"--resume needs a run directory with config.json, and no --config (got {args.resume!r})")
        base = {**json.loads(path.read_text()), "logdir": args.resume}
        unknown = set(base) - {f.name for f in dataclasses.fields(TD3Config)}
        if unknown:
            parser.error(f"{path}: unknown keys {sorted(unknown)}: not a run of this fasttd3.py (an older "
                         f"version's, whose options are gone, or another program's)")
        fixed = sorted(k for k in explicit if k in RUN_SHAPE and explicit[k] != base[k])
        if fixed:
            parser.error(f"--resume keeps the run's {', '.join('--' + k for k in fixed)}: its networks, replay and "
                         "environments were built with them")
    else:
        base = dataclasses.asdict(TD3Config(**PRESETS[args.config or "cpu"]))
    cfg = TD3Config(**{**base, **explicit})
    errors = [msg for msg in [task_error(cfg.task)] if msg]
    for name, options in CHOICES.items():
        if getattr(cfg, name) not in options:
            errors.append(f"--{name} must be one of {'|'.join(options)} (got {getattr(cfg, name)!r})")
    for name in ("steps", "action_repeat", "num_envs", "batch_size", "buffer_size", "num_updates", "policy_frequency",
                 "num_atoms", "critic_hidden", "actor_hidden", "pref_hidden", "n_c", "eval_every", "log_every"):
        if getattr(cfg, name) < 1:
            errors.append(f"--{name} must be >= 1 (got {getattr(cfg, name)})")
    for name in ("learning_starts", "eval_episodes", "episode_frames", "div_scale", "cst_scale", "weight_decay",
                 "policy_noise", "noise_clip"):
        if getattr(cfg, name) < 0:
            errors.append(f"--{name} must be >= 0 (got {getattr(cfg, name)})")
    if not 0 < cfg.gamma <= 1 or not 0 < cfg.tau <= 1:
        errors.append(f"--gamma and --tau must be in (0, 1] (got {cfg.gamma}, {cfg.tau})")
    if not 0 <= cfg.std_min <= cfg.std_max:
        errors.append(f"need 0 <= --std_min <= --std_max (got {cfg.std_min}, {cfg.std_max})")
    if not cfg.v_min < cfg.v_max:
        errors.append(f"need --v_min < --v_max (got {cfg.v_min}, {cfg.v_max})")
    if cfg.num_atoms < 2:
        errors.append(f"--num_atoms must be >= 2 (got {cfg.num_atoms})")
    if not (cfg.device == "cpu" or (cfg.device.startswith("cuda") and torch.cuda.is_available())):
        errors.append(f"--device {cfg.device}: use cpu, or cuda on a machine that has it")
    if errors:
        parser.error("; ".join(errors))
    if not cfg.logdir:
        cfg = dataclasses.replace(cfg, logdir=str(Path("runs") / "fasttd3" / cfg.task / time.strftime("%Y%m%d-%H%M%S")))
    return cfg, args


def main(argv=None):
    cfg, args = parse_args(argv)
    try:
        return train(cfg, resume=args.resume is not None)
    except (FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)


if __name__ == "__main__":
    main()
