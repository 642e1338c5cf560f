"""The DreamerV3 world model that FOCUS builds on (paper Section 3.1 (i), Appendix A, Eq. 7-8).

    Sequence model:     h_t = f(h_{t-1}, z_{t-1}, a_{t-1})        GRU with LayerNorm      (RSSM.core)
    Encoder:            z_t ~ q(z_t | h_t, x_t)                    posterior               (RSSM.obs_step)
    Dynamics predictor: z^_t ~ p(z^_t | h_t)                       prior                   (RSSM.imagine_step)
    Reward predictor:   r^_t = r(h_t, z_t)                         two-hot head            (WorldModel.reward)
    Continue predictor: c^_t = c(h_t, z_t)                         Bernoulli head          (WorldModel.cont)
    Decoder:            x^_t = g(h_t, z_t)                         MLP or transposed CNN   (WorldModel.decoder)

    Loss (Eq. 8):  L = pred + 0.5 * dyn + 0.1 * rep, with the DreamerV3 scales and 1 nat of free bits.

What comes from DreamerV3 (Hafner et al., 2023/2025) rather than the FOCUS paper: symlog inputs and
targets, two-hot reward regression, 1% "unimix" on every categorical, free bits, the learned initial
state, LayerNorm + SiLU blocks, and the optimiser settings. This file is the bottom floor of the house:
the small helpers that other files need (`mlp`, `symlog`, `twohot`, `TwoHotHead`) live here too.

A latent state is a dict of tensors with the same leading shape [...]:
    deter  [..., D]       h_t, the GRU state
    stoch  [..., G, K]    z_t, G one-hot categoricals of K classes (straight-through samples)
    logprobs [..., G, K]  log-probabilities of z_t's distribution (after unimix)
"""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from config import PIXEL_SIZES   # the image sides the CNNs take (the command line checks them too)


# ----------------------------------------------------------------------------------------------
# Symlog and two-hot (DreamerV3 Section "Robust predictions")
# ----------------------------------------------------------------------------------------------

def symlog(x):
    """symlog(x) = sign(x) * ln(1 + |x|): squashes large magnitudes, keeps small ones ~linear."""
    # BEGIN ASSIGNMENT symlog_twohot
    return torch.sign(x) * torch.log1p(torch.abs(x))
    # END ASSIGNMENT symlog_twohot


def symexp(x):
    """symexp(x) = sign(x) * (exp(|x|) - 1), the inverse of symlog."""
    # BEGIN ASSIGNMENT symlog_twohot
    return torch.sign(x) * torch.expm1(torch.abs(x))
    # END ASSIGNMENT symlog_twohot


def twohot(x, bins):
    """Two-hot encoding of x [...] over ascending bins [K] -> weights [..., K] that sum to 1.

    If bins[k] <= x < bins[k+1], the weight goes to the two neighbours, linearly by distance:
        w_k = (bins[k+1] - x) / (bins[k+1] - bins[k]),   w_{k+1} = 1 - w_k,
    so that sum_k w_k * bins[k] == x. Values outside [bins[0], bins[-1]] are clipped to the ends.
    """
    # BEGIN ASSIGNMENT symlog_twohot
    K = bins.shape[0]
    x = x.clamp(bins[0], bins[-1])
    # index of the right neighbour: the first bin strictly greater than x, kept inside [1, K-1]
    hi = torch.searchsorted(bins, x.contiguous(), right=True).clamp(1, K - 1)  # [...]
    lo = hi - 1
    w_hi = (x - bins[lo]) / (bins[hi] - bins[lo])                              # [...]
    out = torch.zeros(*x.shape, K, dtype=x.dtype, device=x.device)             # [..., K]
    out.scatter_(-1, lo.unsqueeze(-1), (1 - w_hi).unsqueeze(-1))
    out.scatter_add_(-1, hi.unsqueeze(-1), w_hi.unsqueeze(-1))
    return out
    # END ASSIGNMENT symlog_twohot


# ----------------------------------------------------------------------------------------------
# Building blocks: Linear -> LayerNorm -> SiLU everywhere (DreamerV3)
# ----------------------------------------------------------------------------------------------

def mlp(inp, hidden, layers, out=None):
    """`layers` blocks of Linear -> LayerNorm -> SiLU, then an optional plain Linear to `out`."""
    mods, dim = [], inp
    for _ in range(layers):
        mods += [nn.Linear(dim, hidden, bias=False), nn.LayerNorm(hidden), nn.SiLU()]
        dim = hidden
    if out is not None:
        mods.append(nn.Linear(dim, out))
    return nn.Sequential(*mods)


def linear_of_concat(layer, a, b):
    """layer(concat(a, b)) for an nn.Linear, where a and b may differ in their leading dims.

    Written as W_a a + W_b b (W = [W_a, W_b]) when they differ: then one of them is shared, e.g. a
    state [N, .] by N_c candidate actions [N_c, N, .], and its product is computed once for N rows and
    broadcast, not N_c times. With equal leading dims, one matrix multiply on the concatenation is
    cheaper (the filter loop of the world model). The same numbers either way.
    """
    if a.shape[:-1] == b.shape[:-1]:
        return layer(torch.cat([a, b], -1))
    w_a, w_b = layer.weight.split([a.shape[-1], b.shape[-1]], -1)
    return F.linear(a, w_a, layer.bias) + F.linear(b, w_b)


def softmax_short(x):
    """softmax over the last axis, written out: exp(x - max) / sum exp(x - max).

    The same numbers as x.softmax(-1). It is here for speed: on CPU, torch's softmax kernel is slow
    when the softmax axis is as short as the K = 8 classes of a latent group (one thread, [4, 512, 8, 8]:
    2.7 ms, against 0.66 ms for these four elementwise ops). The max is a constant shift (the result
    does not depend on it), so no gradient is sent through it.
    """
    e = (x - x.amax(-1, keepdim=True).detach()).exp()
    return e / e.sum(-1, keepdim=True)


def gumbel_noise(like, generator=None):
    """-log(-log(U)), U ~ Uniform(0, 1), shaped like `like`: argmax(logits + noise) ~ Categorical(logits)."""
    u = torch.rand(like.shape, generator=generator, device=like.device).clamp_(1e-20, 1.0)
    return -torch.log(-torch.log(u))


class TwoHotHead(nn.Module):
    """A scalar predicted as a categorical over 255 bins evenly spaced in symlog space on [-20, 20].

    The prediction is symexp(sum_k p_k * bins_k); the loss is the cross-entropy against the two-hot
    encoding of symlog(target). Used for the reward (here) and for the critic (focus.py).
    The output layer starts at zero, so that early predictions are 0 rather than random (DreamerV3).
    """

    def __init__(self, inp, hidden, layers, bins=255):
        super().__init__()
        self.net = mlp(inp, hidden, layers, bins)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)
        self.register_buffer("bins", torch.linspace(-20.0, 20.0, bins))

    def logits(self, feat):
        return self.net(feat)                                          # [..., 255]

    def mean(self, feat):
        return self.mean_of_logits(self.logits(feat))                     # [...]

    def mean_of_logits(self, logits):
        """The prediction from logits already computed: symexp(sum_k p_k bins_k), p = softmax(logits)."""
        return symexp(logits.softmax(-1) @ self.bins)

    def loss(self, feat, target):
        """-log p(target) under the two-hot likelihood; target [...] in raw (not symlog) units."""
        logp = self.logits(feat).log_softmax(-1)                       # [..., 255]
        return -(twohot(symlog(target), self.bins) * logp).sum(-1)     # [...]


class ChannelNorm(nn.LayerNorm):
    """LayerNorm over the channels of a [B, C, H, W] feature map."""

    def forward(self, x):
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def cnn_stages(size):
    """Stride-2 stages from size x size down to 4 x 4: log2(size / 4) (4 at 64x64, DreamerV3's)."""
    if size not in PIXEL_SIZES:
        raise ValueError(f"image size {size} is not one of {PIXEL_SIZES}: the CNN halves it down to 4 x 4")
    return int(math.log2(size)) - 2


class ConvEncoder(nn.Module):
    """3 x size x size uint8 image -> embedding: stride-2 stages down to 4 x 4 (64 -> 32 -> 16 -> 8 -> 4 at
    64x64), depth d, 2d, 4d, ... per stage."""

    def __init__(self, depth, size=64):
        super().__init__()
        mods, cin = [], 3
        for i in range(cnn_stages(size)):
            cout = depth * 2 ** i
            mods += [nn.Conv2d(cin, cout, 4, 2, 1, bias=False), ChannelNorm(cout), nn.SiLU()]
            cin = cout
        self.net = nn.Sequential(*mods)
        self.out_dim = cin * 4 * 4

    def forward(self, obs):                                            # [..., 3, size, size] uint8
        lead = obs.shape[:-3]
        x = obs.reshape(-1, *obs.shape[-3:]).float() / 255.0 - 0.5     # [N, 3, size, size] in [-0.5, 0.5]
        return self.net(x).reshape(*lead, self.out_dim)                # [..., C * 4 * 4]


class ConvDecoder(nn.Module):
    """feat -> 3 x size x size image in [0, 1] (mean of a unit-variance Gaussian): the encoder mirrored."""

    def __init__(self, feat_dim, depth, size=64):
        super().__init__()
        stages = cnn_stages(size)
        self.size, self.top = size, depth * 2 ** (stages - 1)          # channels at 4 x 4 (8d at 64x64)
        self.inp = nn.Linear(feat_dim, self.top * 4 * 4)
        mods, cin = [], self.top
        for i in range(stages - 1):
            cout = cin // 2
            mods += [nn.ConvTranspose2d(cin, cout, 4, 2, 1, bias=False), ChannelNorm(cout), nn.SiLU()]
            cin = cout
        mods.append(nn.ConvTranspose2d(cin, 3, 4, 2, 1))               # last stage: no norm
        self.net = nn.Sequential(*mods)

    def forward(self, feat):                                           # [..., F]
        lead = feat.shape[:-1]
        x = self.inp(feat.reshape(-1, feat.shape[-1])).reshape(-1, self.top, 4, 4)
        return (self.net(x) + 0.5).reshape(*lead, 3, self.size, self.size)   # [..., 3, size, size]


# ----------------------------------------------------------------------------------------------
# KL balancing with free bits (Eq. 8, dyn and rep)
# ----------------------------------------------------------------------------------------------

def categorical_kl(logits_p, logits_q):
    """KL(p || q) of G independent categoricals, summed over the groups: [..., G, K] -> [...]."""
    # x - logsumexp(x) is log_softmax(x); on CPU it is 3x faster for a K = 8 axis (see softmax_short)
    logp = logits_p - logits_p.logsumexp(-1, keepdim=True)
    logq = logits_q - logits_q.logsumexp(-1, keepdim=True)
    return (logp.exp() * (logp - logq)).sum(-1).sum(-1)


def kl_losses(post_logits, prior_logits, free_nats=1.0):
    """Eq. 8:  dyn = max(free, KL(sg(q) || p)),  rep = max(free, KL(q || sg(p))), mean over B, T.

    post_logits = q(z_t | h_t, x_t), prior_logits = p(z_t | h_t), both [B, T, G, K] after unimix.
    The KL is summed over the G groups of a step *before* the free-bits clip, then averaged.
    Both have the same value; they differ in where the gradient goes: dyn trains the prior to
    predict the posterior, rep trains the posterior (the representation) to be predictable.

    NOTE (not in the paper): the paper's Eq. 8 prints rep as KL(p || sg(q)), with the arguments
    swapped, and shows neither the free bits nor the 0.5 / 0.1 scales. It also says it uses the
    DreamerV3 objectives unchanged, so we follow DreamerV3: rep = KL(q || sg(p)), clipped at 1 nat.
    """
    # BEGIN ASSIGNMENT kl_losses
    dyn = categorical_kl(post_logits.detach(), prior_logits)           # [B, T]
    rep = categorical_kl(post_logits, prior_logits.detach())           # [B, T]
    dyn = torch.clamp(dyn, min=free_nats).mean()
    rep = torch.clamp(rep, min=free_nats).mean()
    return dyn, rep
    # END ASSIGNMENT kl_losses


# ----------------------------------------------------------------------------------------------
# RSSM: recurrent state-space model with categorical latents
# ----------------------------------------------------------------------------------------------

class LayerNormGRU(nn.Module):
    """GRU cell with LayerNorm on the gates, as in DreamerV3 (update gate biased towards keeping h)."""

    def __init__(self, inp, deter):
        super().__init__()
        self.linear = nn.Linear(inp + deter, 3 * deter, bias=False)
        self.norm = nn.LayerNorm(3 * deter)

    def forward(self, x, h):
        # N_c imagined candidates may share one h (x [N_c, N, .], h [N, .]): see linear_of_concat
        gates = linear_of_concat(self.linear, x, h)                       # [..., 3 * deter]
        reset, cand, update = self.norm(gates).chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1)     # -1: start by mostly keeping the old state
        return torch.lerp(h, cand, update)      # update * cand + (1 - update) * h, in one op


def straight_through(onehot, logits):
    """A one-hot sample [..., K] whose gradient is that of the probabilities exp(logits)."""
    probs = logits.exp()
    return onehot.detach() + (probs - probs.detach())   # brackets: the value stays exactly one-hot


class RSSM(nn.Module):
    def __init__(self, embed_dim, action_dim, deter, hidden, groups, classes, unimix=0.01):
        super().__init__()
        self.deter, self.groups, self.classes, self.unimix = deter, groups, classes, unimix
        self.img_in = mlp(groups * classes + action_dim, hidden, 1)     # (z_{t-1}, a_{t-1}) -> GRU input
        self.core = LayerNormGRU(hidden, deter)                        # h_t = f(h_{t-1}, z_{t-1}, a_{t-1})
        self.prior_net = mlp(deter, hidden, 1, groups * classes)       # p(z_t | h_t)
        self.post_net = mlp(deter + embed_dim, hidden, 1, groups * classes)  # q(z_t | h_t, x_t)
        self.h0 = nn.Parameter(torch.zeros(deter))                     # learned initial state (tanh below)

    @property
    def feat_dim(self):
        return self.deter + self.groups * self.classes

    def feat(self, state):
        """s_t = concat(h_t, flatten(z_t)) -- the paper's latent state s_t."""
        return torch.cat([state["deter"], state["stoch"].flatten(-2)], -1)  # [..., D + G*K]

    def _dist(self, raw):
        """Raw network output [..., G*K] -> log-probs [..., G, K] with 1% uniform mixed in (unimix)."""
        probs = softmax_short(raw.unflatten(-1, (self.groups, self.classes)))
        probs = (1 - self.unimix) * probs + self.unimix / self.classes
        return torch.log(probs)

    def _sample(self, logits, generator=None, noise=None):
        """Straight-through one-hot sample: value one-hot, gradient of the probabilities.

        noise: Gumbel noise to use (broadcast against logits); drawn here when None."""
        # Gumbel-max draws exactly from Categorical(logits) and accepts a torch.Generator.
        noise = gumbel_noise(logits, generator) if noise is None else noise
        index = (logits + noise).argmax(-1)
        return straight_through(F.one_hot(index, self.classes).to(logits.dtype), logits)

    def posterior_noise(self, B, T, like, generator=None):
        """The Gumbel noise of all T posterior samples of a [B, T] filter, [T, B, G, K], in one draw.

        The same numbers as T draws of [B, G, K] in the loop (a generator gives the same stream either
        way), in fewer, larger ops. `like`: any tensor on the device (and of the dtype) to draw on."""
        return gumbel_noise(like.new_empty(T, B, self.groups, self.classes), generator)

    def initial(self, batch):
        """The learned initial state for `batch` sequences: h_0 = tanh(w), z_0 = mode of p(z | h_0)."""
        deter = torch.tanh(self.h0).expand(batch, self.deter)
        logits = self._dist(self.prior_net(deter))
        stoch = F.one_hot(logits.argmax(-1), self.classes).to(deter.dtype)
        return {"deter": deter, "stoch": stoch, "logprobs": logits}

    def _reset(self, state, prev_action, is_first):
        """Where is_first [B] is set, start from the initial state and a zero previous action."""
        # The check skips the work on the steps where no sequence starts (most of them). Under
        # torch.compile (--compile) it is left out: a branch on a tensor's value would split the
        # compiled graph at every step, and torch.where gives the same numbers either way.
        if not torch.compiler.is_compiling() and not is_first.any():
            return state, prev_action
        init = self.initial(is_first.shape[0])
        pick = lambda new, old: torch.where(is_first.view(-1, *[1] * (old.dim() - 1)), new, old)
        state = {k: pick(init[k], v) for k, v in state.items()}
        return state, pick(torch.zeros_like(prev_action), prev_action)

    def _deter_step(self, state, action):
        """The sequence model alone: h_t = f(h_{t-1}, z_{t-1}, a_{t-1}).

        action may carry extra leading dims ([N_c, N, A] for a state [N, ...]): the state is then
        shared by all N_c actions, and h_t comes out [N_c, N, D].

            x_t = img_in(concat(flatten(z_{t-1}), a_{t-1}))     [..., hidden]
            h_t = core(x_t, h_{t-1})                            [..., D]   (LayerNormGRU)

        linear_of_concat(layer, a, b) gives a first layer of a concatenation whose parts broadcast
        (z [N, .] against a [N_c, N, .]) without repeating z; expanding z first gives the same numbers.
        """
        # BEGIN ASSIGNMENT rssm_step
        # a state may be shared by N_c actions (z [N, .], a [N_c, N, .]): see linear_of_concat
        x = self.img_in[1:](linear_of_concat(self.img_in[0], state["stoch"].flatten(-2), action))
        return self.core(x, state["deter"])
        # END ASSIGNMENT rssm_step

    def imagine_step(self, state, action, generator=None, sample=None):
        """Prior step: h_t = f(h_{t-1}, z_{t-1}, a_{t-1}), z_t ~ p(z_t | h_t). Shapes [N, ...];
        with action [N_c, N, A], N_c next states of each state: [N_c, N, ...].

        sample: a one-hot z_t already drawn for these inputs (by an earlier call without gradient,
        focus.Focus.imagine): it is used instead of a new draw, with this call's straight-through
        gradient, straight_through(sample, logprobs); nothing is drawn from the generator.

            h_t = self._deter_step(state, action)
            logprobs = self._dist(prior_net(h_t))              [..., G, K]   (p(z_t | h_t), unimix)
            z_t = self._sample(logprobs, generator)            [..., G, K]
        -> {"deter": h_t, "stoch": z_t, "logprobs": logprobs}
        """
        # BEGIN ASSIGNMENT rssm_step
        deter = self._deter_step(state, action)
        logits = self._dist(self.prior_net(deter))
        if sample is not None:
            return {"deter": deter, "stoch": straight_through(sample, logits), "logprobs": logits}
        return {"deter": deter, "stoch": self._sample(logits, generator), "logprobs": logits}
        # END ASSIGNMENT rssm_step

    def obs_step(self, state, prev_action, embed, is_first, generator=None, with_prior=True, noise=None):
        """One online step: (s_{t-1}, a_{t-1}, x_t) -> (posterior s_t, prior of s_t). Shapes [B, ...].

        The prior is returned as {deter, logprobs} only: the loss needs its distribution, not a sample
        (None with with_prior=False: `observe` computes the priors of all steps at once).
        noise: the posterior sample's Gumbel noise [B, G, K], drawn here from `generator` when None.

            where is_first: s_{t-1} = the initial state, a_{t-1} = 0      (self._reset)
            h_t = self._deter_step(s_{t-1}, a_{t-1})
            prior:      {"deter": h_t, "logprobs": self._dist(prior_net(h_t))}
            posterior:  logprobs = self._dist(post_net(concat(h_t, e_t))),  z_t = self._sample(logprobs, generator, noise)
                        {"deter": h_t, "stoch": z_t, "logprobs": logprobs}
        """
        # BEGIN ASSIGNMENT rssm_step
        state, prev_action = self._reset(state, prev_action, is_first)
        deter = self._deter_step(state, prev_action)
        prior = {"deter": deter, "logprobs": self._dist(self.prior_net(deter))} if with_prior else None
        logits = self._dist(self.post_net(torch.cat([deter, embed], -1)))
        post = {"deter": deter, "stoch": self._sample(logits, generator, noise), "logprobs": logits}
        return post, prior
        # END ASSIGNMENT rssm_step

    def observe(self, embed, action, is_first, state=None, generator=None, noise=None):
        """Filter a [B, T] sequence. action[:, t] is a_{t-1}, the action that led to x_t.

        noise: the Gumbel noise of the T posterior samples [T, B, G, K] (posterior_noise), drawn
        here from `generator` when None. Returns (posterior, prior) dicts of [B, T, ...] tensors.
        """
        B, T = embed.shape[:2]
        state = self.initial(B) if state is None else state
        noise = self.posterior_noise(B, T, embed, generator) if noise is None else noise
        posts = []
        for t in range(T):
            state, _ = self.obs_step(state, action[:, t], embed[:, t], is_first[:, t], generator, with_prior=False,
                                     noise=noise[t])
            posts.append(state)
        post = {k: torch.stack([s[k] for s in posts], 1) for k in posts[0]}    # [B, T, ...]
        # The prior p(z_t | h_t) depends on h_t alone, so it needs no loop: one batched call on all
        # B*T deterministic states is the same computation as T calls inside the loop, only faster.
        prior = {"deter": post["deter"], "logprobs": self._dist(self.prior_net(post["deter"]))}
        return post, prior


# ----------------------------------------------------------------------------------------------
# The world model: encoder, RSSM, decoder, reward and continue heads, Eq. 8 loss
# ----------------------------------------------------------------------------------------------

class WorldModel(nn.Module):
    def __init__(self, obs_shape, action_dim, cfg):
        super().__init__()
        self.pixels = len(obs_shape) == 3
        if self.pixels:
            self.encoder = ConvEncoder(cfg.cnn_depth, obs_shape[-1])
            embed_dim = self.encoder.out_dim
        else:   # state vector: MLP on symlog(obs)
            self.encoder = mlp(obs_shape[0], cfg.hidden, cfg.mlp_layers)
            embed_dim = cfg.hidden
        self.rssm = RSSM(embed_dim, action_dim, cfg.deter, cfg.hidden,
                         cfg.stoch_groups, cfg.stoch_classes, cfg.unimix)
        F_ = self.rssm.feat_dim
        self.decoder = (ConvDecoder(F_, cfg.cnn_depth, obs_shape[-1]) if self.pixels
                        else mlp(F_, cfg.hidden, cfg.mlp_layers, obs_shape[0]))
        # NOTE (not in the paper): Eq. 7 lists a reward and a continue predictor; we give each its own
        # MLP, as DreamerV3 does (the paper does not say whether they share layers).
        self.reward = TwoHotHead(F_, cfg.hidden, cfg.mlp_layers)       # r(h_t, z_t)
        self.cont = mlp(F_, cfg.hidden, cfg.mlp_layers, 1)             # c(h_t, z_t), Bernoulli logit
        self.cfg = cfg
        # fused=True: one kernel for all parameters instead of a few per tensor (the same Adam; on CPU,
        # 0.45 ms against 1.4 ms per step for the tiny world model's 0.3M parameters)
        self.opt = torch.optim.Adam(self.parameters(), lr=cfg.wm_lr, eps=cfg.wm_eps, fused=True)

    def embed(self, obs):
        return self.encoder(obs if self.pixels else symlog(obs))

    def cont_prob(self, feat):
        return torch.sigmoid(self.cont(feat).squeeze(-1))

    def loss(self, batch):  # Eq. 8
        """Eq. 8 on a [B, T] batch -> (loss, posterior states [B, T, ...], metrics dict of floats).

        The equation itself is in `terms`; this draws the filter's random numbers and reads the metrics.
        The Gumbel noise is drawn here, outside `terms`, so that `terms` is a pure function of its
        tensors, which torch.compile can turn into one graph (--compile; a torch.Generator inside a
        compiled function would split it). The same numbers as drawing it inside the filter.
        """
        B, T = batch["reward"].shape
        noise = self.rssm.posterior_noise(B, T, batch["reward"])
        out = self._terms_fn()(batch["obs"], batch["action"], batch["reward"], batch["cont"], batch["is_first"], noise)
        with torch.no_grad():
            post, prior = out["post"], out["prior"]
            metrics = {
                "wm_loss": out["loss"].item(), "wm_pred": out["pred"].item(), "wm_dyn": out["dyn"].item(),
                "wm_rep": out["rep"].item(),
                "wm_kl": categorical_kl(post["logprobs"], prior["logprobs"]).mean().item(),
                "wm_recon": out["recon"].mean().item(), "wm_reward_nll": out["rew"].mean().item(),
                "wm_cont_nll": out["con"].mean().item(),
                "wm_reward_mae": (self.reward.mean(out["feat"]) - batch["reward"]).abs().mean().item(),
            }
        return out["loss"], post, metrics

    def _terms_fn(self):
        """`terms`, or with --compile its torch.compile'd form (made on the first call, then reused).

        Why it is faster: the filter's 32 steps are ~40 small operations each (GRU, LayerNorm, SiLU,
        softmax over 8 classes, unimix, sampling) whose cost on a CPU is mostly per-operation
        overhead; compiled, each step's elementwise chain becomes a few fused loops, forward and
        backward. The shapes are fixed in training (dynamic=False): one compile per batch shape.
        """
        if not self.cfg.compile:
            return self.terms
        if getattr(self, "_compiled_terms", None) is None:   # a plain attribute: not in the state_dict
            self._compiled_terms = torch.compile(self.terms, dynamic=False)
        return self._compiled_terms

    def terms(self, obs, action, reward, cont, is_first, noise):
        """Eq. 8's terms on a [B, T] batch (noise: the filter's Gumbel noise, RSSM.posterior_noise):

            recon_t = sum_i (g(s_t)_i - symlog(x_t)_i)^2            state vectors (DreamerV3 symlog-MSE)
                    = sum_{c,h,w} (g(s_t) - x_t / 255)^2            images (unit-variance Gaussian)
            rew_t   = -ln p(r_t | s_t)                              self.reward.loss (two-hot)
            con_t   = -ln p(c_t | s_t)                              Bernoulli with logit self.cont(s_t)
            pred    = mean_{b, t} (recon_t + rew_t + con_t)
            dyn, rep = kl_losses(posterior log-probs, prior log-probs, free_nats)
            loss    = pred_scale * pred + dyn_scale * dyn + rep_scale * rep     (1, 0.5, 0.1)

        The solution defines recon, rew, con ([B, T] each), pred, dyn, rep and loss: the returned
        dict reads them.
        """
        post, prior = self.rssm.observe(self.embed(obs), action, is_first, noise=noise)
        feat = self.rssm.feat(post)                                    # [B, T, F]

        # BEGIN ASSIGNMENT world_model_loss
        # L_pred = -ln p(x_t | s_t) - ln p(r_t | s_t) - ln p(c_t | s_t), each summed over its dims
        if self.pixels:   # unit-variance Gaussian on [0, 1] pixels == squared error (up to a constant)
            recon = ((self.decoder(feat) - obs.float() / 255.0) ** 2).sum((-3, -2, -1))
        else:             # DreamerV3 symlog-MSE on state vectors
            recon = ((self.decoder(feat) - symlog(obs)) ** 2).sum(-1)  # [B, T]
        rew = self.reward.loss(feat, reward)                            # [B, T]
        con = F.binary_cross_entropy_with_logits(self.cont(feat).squeeze(-1), cont, reduction="none")
        # NOTE (not in the paper): Eq. 8 sums over t; we average over B and T (DreamerV3), so the
        # learning rate does not depend on the batch shape.
        pred = (recon + rew + con).mean()

        dyn, rep = kl_losses(post["logprobs"], prior["logprobs"], self.cfg.free_nats)
        loss = self.cfg.pred_scale * pred + self.cfg.dyn_scale * dyn + self.cfg.rep_scale * rep
        # END ASSIGNMENT world_model_loss

        return {"loss": loss, "pred": pred, "dyn": dyn, "rep": rep, "recon": recon, "rew": rew, "con": con,
                "post": post, "prior": prior, "feat": feat}

    def update(self, batch):
        """One Adam step on Eq. 8 (lr --wm_lr, eps --wm_eps, global-norm clip --wm_clip; DreamerV3: 1e-4, 1e-8, 1000)."""
        loss, post, metrics = self.loss(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        metrics["wm_grad_norm"] = nn.utils.clip_grad_norm_(self.parameters(), self.cfg.wm_clip).item()
        self.opt.step()
        return {k: v.detach() for k, v in post.items()}, metrics
