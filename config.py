"""The run's configuration: one dataclass whose every field is a CLI flag, the presets, and validation.

    Config        every hyperparameter and budget of a run, with one line of help each
    PRESETS       `tiny` (two CPU cores, minutes; the dataclass defaults) and `paper` (DreamerV3 sizes, GPU)
    parse_args    command line -> Config (preset < flags; --resume/--eval DIR read DIR/config.json)
    validate      every problem of a Config at once, before anything is created
    save_config / load_config   config.json

This file is the floor below train.py: it imports nothing of the project, so that bench.py, the tests
and a reader can use it without the training code. What it cannot know itself (which task names exist)
train.py hands in as `check_task`.
"""

import argparse
import dataclasses
import json
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

# =============================================================================================
# Config and presets
# =============================================================================================
# Defaults are the `tiny` preset: humanoid on two CPU cores in minutes.
# NOTE (not in the paper): its learning rates (1e-3 for the world model, 3e-4 for the actor and critic) and gamma = 0.99
# differ from DreamerV3's (1e-4, 3e-5, 3e-5, 1 - 1/333), which were tuned for 10^4 and more updates;
# the tiny preset makes about 5,900 in 50K frames. With DreamerV3's values the mean imagined return
# (the critic's target) was still 4-5 after 50K frames on walker_stand and cartpole_balance
# (results/run_logs/commit_5d3265c), far below the discounted returns obtained there. gamma = 0.99
# is TD-MPC2's rule for 500-decision episodes: a value that a short run can bootstrap. The actor's 3e-4
# (not 1e-4) was chosen from the walker_stand sweep in results/sweep.md (one seed: 364 against 253 at 30K).
# The world model's 1e-3 (not 3e-4): at 3e-4 a fresh world model fitted on a reacher_easy replay
# still predicts the mean reward on rewarded and unrewarded steps alike after 2,000 updates and has
# not learned where the target is (`python bench.py wmfit RUN`; results/sweep.md), so a 50K run's
# ~3,000 updates at train_ratio 32 end about when its reward model starts to work. With 1e-3 the flat variant is higher
# on every seed of reacher_easy, walker_stand and cartpole_balance (3 seeds each; results/README.md).
# NOTE (not in the paper): train_ratio 64 with imagination from 64 of the B*T = 512 replayed states (the
# previous defaults: 32 with 128). The world model gets twice the updates per frame, the actor-critic the same imagined
# starts per frame (2 x 64 per 16 frames against 1 x 128). Small batches do not halve the cost, though: per
# update FOCUS's actor-critic takes 114-146 ms with 64 starts against 173-205 with 128 (train_ratio 64, side by
# side, results/run_logs), so a FOCUS run's update time grows by about half over train_ratio 32, not by the world
# model's share alone. At 32 the flat variant was below DreamerV3's published 50K returns on cartpole_balance and reacher_easy
# (461 / 481, 260 / 548) and FOCUS was at 0.72 +- 0.08 of it on walker_stand; at 64 with 64 starts (and L_div,
# L_cst divided by S, below; 50K frames, 3 seeds each, results/README.md) flat 485 / 549 / 441 on walker_stand /
# cartpole_balance / reacher_easy, FOCUS 620 / 571 / 470 (398 / 499 / 214 at 32), FOCUS / flat 1.28 / 1.04 / 1.07
# (cheetah_run, not tuned on, 3 seeds: FOCUS 264, flat 225). With 128 starts at 64 the flat
# variant is higher still (549 / 598 / 654) and FOCUS / flat lower (1.10 / 0.92 / 0.65, FOCUS with L_div, L_cst / S).
# What these defaults miss: FOCUS trained without planning scores higher (702 / 661 / 576, 3 seeds each), and a
# FOCUS 50K run alone takes 21.8 min at two threads (24.5 at one), over the 20-minute budget (results/sweep.md).
# Every step budget counts ENVIRONMENT FRAMES (simulator control steps), like the paper's
# "8M frames"; with action_repeat=2 the agent makes half as many decisions.

@dataclass
class Config:
    # ---- run ----
    task: str = field(default="humanoid_walk", metadata={"help": "DMC task as domain_task, e.g. humanoid_walk, dog_trot"})
    obs: str = field(default="state", metadata={"help": "observation type: state (vector) | pixels (3xHxW uint8)"})
    action_repeat: int = field(default=2, metadata={"help": "env frames per agent decision (the action is repeated)"})
    size: int = field(default=64, metadata={"help": "pixel observation height = width (obs=pixels)"})
    units: str = field(default="action", metadata={"help": "control-unit grouping: action (one unit per action dim) | joint"})
    seed: int = field(default=0, metadata={"help": "random seed for torch and the environment"})
    device: str = field(default="cpu", metadata={"help": "torch device: cpu | cuda | cuda:N"})
    compile: bool = field(default=False, metadata={"help": "torch.compile the world-model loss (needs a C++ compiler on CPU; minutes to compile once)"})
    logdir: str = field(default="", metadata={"help": "output directory; empty = runs/<task>/<YYYYmmdd-HHMMSS>"})
    steps: int = field(default=20_000, metadata={"help": "total budget in env frames (simulator control steps), prefill included"})
    prefill: int = field(default=2_500, metadata={"help": "env frames of random-action episodes collected before training"})
    train_ratio: float = field(default=64.0, metadata={"help": "replayed time steps trained on per env frame; updates/frame = train_ratio/(batch_size*batch_length)"})
    eval_every: int = field(default=10_000, metadata={"help": "evaluate every this many env frames"})
    eval_episodes: int = field(default=1, metadata={"help": "episodes per evaluation (0 = no evaluation)"})
    log_every: int = field(default=1_000, metadata={"help": "write a metrics.jsonl line every this many env frames"})
    checkpoint_every_s: float = field(default=300.0, metadata={"help": "write checkpoint.pt every this many seconds of wall time"})
    episode_frames: int = field(default=0, metadata={"help": "truncate episodes after this many env frames (0 = the task's limit: 1000 in DMC, 50-200 in MyoSuite)"})
    replay_capacity: int = field(default=1_000_000, metadata={"help": "replay size in stored steps; oldest whole episodes are evicted (FIFO)"})
    # ---- world model (DreamerV3, Appendix A) ----
    batch_size: int = field(default=16, metadata={"help": "B: replay windows per world-model update"})
    batch_length: int = field(default=32, metadata={"help": "T: time steps per replay window"})
    deter: int = field(default=128, metadata={"help": "size of the deterministic GRU state h"})
    hidden: int = field(default=128, metadata={"help": "width of every MLP hidden layer"})
    stoch_groups: int = field(default=8, metadata={"help": "G: categorical groups of the stochastic state z"})
    stoch_classes: int = field(default=8, metadata={"help": "K: classes per categorical group"})
    mlp_layers: int = field(default=1, metadata={"help": "hidden layers of the MLPs (encoder, decoder, heads, actor, critic)"})
    cnn_depth: int = field(default=16, metadata={"help": "channels of the first CNN stage (doubled per stage; obs=pixels)"})
    wm_lr: float = field(default=1e-3, metadata={"help": "world-model Adam learning rate (paper preset: DreamerV3's 1e-4)"})
    wm_eps: float = field(default=1e-8, metadata={"help": "world-model Adam epsilon"})
    wm_clip: float = field(default=1000.0, metadata={"help": "world-model gradient-norm clip"})
    free_nats: float = field(default=1.0, metadata={"help": "free bits: KL clipped below at this many nats (Eq. 8)"})
    pred_scale: float = field(default=1.0, metadata={"help": "weight of the prediction loss (Eq. 8)"})
    dyn_scale: float = field(default=0.5, metadata={"help": "weight of the dynamics KL loss (Eq. 8)"})
    rep_scale: float = field(default=0.1, metadata={"help": "weight of the representation KL loss (Eq. 8)"})
    unimix: float = field(default=0.01, metadata={"help": "uniform mixture on every categorical (0.01 in DreamerV3)"})
    # ---- behaviour (Sections 3.2-3.3) ----
    imag_starts: int = field(default=64, metadata={"help": "posterior states of the B*T batch that start imagination (0 = all)"})
    horizon: int = field(default=15, metadata={"help": "H: imagination horizon"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor (paper preset: DreamerV3's 1 - 1/333)"})
    lam: float = field(default=0.95, metadata={"help": "lambda of the lambda-returns"})
    eta: float = field(default=3e-4, metadata={"help": "eta: entropy weight in the actor loss (Eq. 5)"})
    n_c: int = field(default=4, metadata={"help": "N_c: candidate prompts/actions per imagination step (forced to 1 with preference=off)"})
    div_scale: float = field(default=1.0, metadata={"help": "weight of the diversity loss L_div (Eq. 3)"})
    cst_scale: float = field(default=1.0, metadata={"help": "weight of the consistency loss L_cst (Eq. 4)"})
    # NOTE (not in the paper): the two defaults below depart from Algorithm 1 line 14 and from Eq. 3 as
    # printed (the paper preset keeps both as printed). Together, not one alone, they bring the
    # interaction policy's std at the real states it acts from down to the flat actor's level
    # (walker_stand, 50K frames, seeds 0 / 1 / 2, `bench.py probe`: 0.21 / 0.40 / 0.22 against
    # 0.91 / 0.86 / 0.43 with the letter; flat 0.19 / 0.65 / 0.16), and
    # FOCUS's return up on every seed: 352.7 +- 19.7 against 312.3 +- 47.4 (3 seeds; results/sweep.md).
    candidate_action: str = field(default="resample", metadata={"help": "imagination, after line 14: keep the chosen candidate's action and next state (Algorithm 1) | resample a fresh action for its prompt"})
    # NOTE (not in the paper): the paper does not say how the action's clip to [-1, 1] is differentiated.
    # "straight_through" passes the return's gradient through the clip as if the sample were not clipped;
    # "clip" differentiates the clipped action the world model and the environment see (zero gradient for a
    # sample beyond the edge). With straight-through, a sample beyond the edge whose return wants the action
    # pushed further out sends d R / d std = (d R / d a) eps > 0 although the executed action cannot move:
    # the std is pushed up, more samples leave the box, and the push grows (on 12K-frame reacher_easy runs FOCUS's
    # std climbs back to 0.8-1.0; `bench.py probe`, results/sweep.md, "The action's clip and FOCUS's wide std").
    action_clip_grad: str = field(default="straight_through", metadata={"help": "imagination: the gradient of the action's clip to [-1, 1]: straight_through (as if unclipped) | clip (the clipped action's own: zero beyond the edge)"})
    shared_noise: bool = field(default=False, metadata={"help": "imagination: the N_c candidates of a step share the latent's sampling noise (common random numbers)"})
    # NOTE (not in the paper): "unit" measures L_div's KLs at std 1, KL = (m_n - m_k)^2 / 2 (at most 2 per pair
    # and dimension): Eq. 3's KL weighs a difference of means by 1 / std^2, which grows ~54x as the policy
    # sharpens while the return term stays normalised. On one walker_stand run's frozen model and data
    # (`bench.py acfit`, 2 seeds) a fresh FOCUS learner reaches 441 with it, 296 with "detach", 458 flat;
    # trained with it (50K, 3 seeds each, results/sweep.md) walker_stand 492.3 +- 29.9 against 398.4 +- 41.0,
    # but cartpole_balance 461.0 +- 35.4 against 498.5 +- 25.8 and reacher_easy 134.0 +- 19.4 against
    # 214.1 +- 14.3 (20 episodes; every seed below every seed of "detach"): not a gain across tasks, so the
    # tiny default stays "detach".
    div_std: str = field(default="detach", metadata={"help": "the std in L_div's KLs: grad (Eq. 3 literally) | detach (L_div moves the means only) | unit (std 1: KL = (m_n - m_k)^2 / 2, bounded)"})
    # Section 3.3 lets L_div and L_cst train pi_phi1 through u (the default, "both"). Measured on walker_stand
    # (50K, 3 seeds, results/sweep.md): their pull on pi_phi1's logits is 50-70x the return's and drives every
    # prompt towards "select all" (density 0.96-0.98); with "none" the prompts stay sparse (0.26-0.34) and the
    # std at the real states falls to the flat actor's, but the return changes within the noise and on
    # reacher_easy the prompts can collapse the other way (density 0.01). So the default stays Section 3.3.
    div_cst_prompt_grad: str = field(default="both", metadata={"help": "which of L_div, L_cst send a gradient into the prompts u (pi_phi1): both (Section 3.3) | div | none"})
    # NOTE (not in the paper): the paper does not say how pi_phi2 is initialised. With "zero", the weights
    # that read u in pi_phi2's first layer start at zero, so that the interaction policy starts as the
    # flat actor (the same action whatever the prompt) and u's influence grows only where a loss asks for
    # it; with "torch" (PyTorch's default init) every prompt shifts the first layer's pre-activations by a
    # random amount of the size of the latent's one-hot part (both are 0/1 inputs with weights of one scale).
    # Measured on walker_stand (50K, 3 seeds, results/sweep.md): 450.2 +- 127.4 against 398.4 +- 41.0, one seed
    # far above (+187, the others -57 and +26), the prompts as dense (0.94-0.97) and the std as wide as at
    # the defaults: not a change of mechanism, so the default stays "torch".
    prompt_input_init: str = field(default="torch", metadata={"help": "pi_phi2's weights on the prompt u at initialisation: torch (PyTorch's default) | zero"})
    # Eq. 3-4 weigh each KL by indicators I(u = 1), I(u = 0). "st" reads them as u and 1 - u with the
    # straight-through gradient, so that L_div / L_cst also move pi_phi1 by changing which pairs count
    # (L_cst is smallest when every unit is selected). "constant" reads them as indicator functions, whose
    # gradient is zero: u then reaches pi_phi1 as pi_phi2's input alone ("we do not stop the gradient at u_n").
    # Measured on walker_stand (50K, 3 seeds, results/sweep.md): with "constant" the prompts are less dense
    # (0.55-0.83 against 0.96-0.98) but the return is the same within the noise (405.3 +- 59.3 against
    # 398.4 +- 41.0), so the default stays "st".
    div_cst_indicator: str = field(default="st", metadata={"help": "Eq. 3-4's indicators I(u=1), I(u=0): st (u with its straight-through gradient) | constant (sg(u): an indicator function has no gradient)"})
    div_cst_norm: str = field(default="mean", metadata={"help": "L_div, L_cst: mean (per prompt pair and action dim) | sum (Eq. 3-4 literally)"})
    # NOTE (not in the paper): Eq. 5 adds L_div and L_cst to the raw V^lambda at weight 1; the return term is
    # divided by S (DreamerV3), which raises their weight against it S-fold (S grows from 1 to 10-65 over a
    # 50K run). The tiny default divides them by S as well, keeping Eq. 5's ratio; False is Eq. 5 beside
    # DreamerV3's normalised return. On two runs' frozen models and data (`bench.py acfit`, one seed each) a
    # fresh FOCUS learner with it reaches what the flat one does (walker_stand 454.5 / 479.6 with the policy /
    # SMC, without it 200.9 / 330.6; reacher_easy 572.4 / 660.4, without it 382.8 / 539.4). Trained with it
    # (50K, 3 seeds each, results/sweep.md): at train_ratio 32 walker_stand 520.4 +- 122.6 against 398.4 +- 41.0,
    # cartpole_balance 483.2 +- 77.1 against 498.5 +- 25.8, but reacher_easy 116.5 +- 56.7 against 214.1 +- 14.3
    # and cheetah_run (one seed) 98.6 against 199.6; at 64 with 128 starts 606.4 / 551.6 / 426.2 against 336.8 /
    # 523.3 / 488.4 without it (walker_stand's spread 181 -> 104). At the tiny defaults (64 with 64 starts) with
    # it: 575.9 / 602.8 / 362.9 (5 seeds each); not measured there without it.
    div_cst_retnorm: bool = field(default=True, metadata={"help": "divide L_div, L_cst by the return scale S too, as the return (Eq. 5 weighs them 1:1 against V^lambda); false = Eq. 5 beside the normalised return"})
    # NOTE (not in the paper): before the first reward every imagined return is 0 or nearly (their P95 - P5 spread
    # 3e-7 to 3e-3 on finger_spin's seeds 0-1), so Eq. 5's actor loss is L_div + L_cst - eta * H alone, and L_div
    # (a KL against the detached other prompt's policy, maximised through weights that all prompts share) drives
    # pi_phi2's tanh mean to the edge of the action box: |mean| 0.27 ->
    # 0.96 in 100 updates of an untrained world model at finger_spin's sizes, 0.26 without L_div and L_cst
    # (`python bench.py noreward`). Saturated, the policy pushes one corner of the box at every state and its
    # tanh passes almost no gradient: on finger_spin (sparse reward, not tuned on) FOCUS seed 0's random prefill
    # held no reward, |mean| was 0.99 from 8K frames on, none of its 50 training episodes earned a reward and it
    # scored 0 at 50K (the flat variant 355.3; results/sweep.md). So the tiny preset weighs L_div and L_cst by
    # min(1, P95 - P5) of the returns (ReturnNorm's EMAs): 0 while no return differs from another, 1 (Eq. 5's
    # weight) once they spread by at least 1. At the tiny defaults (50K frames, SMC at evaluation), with / without
    # it on the same seeds: finger_spin seed 0 352.0 / 0.0, seed 1 261.3 / 259.7 (its prefill is rewarded), and
    # seeds 5, 6, 11, whose prefill holds no reward either, 285.0 / 196.0, 365.0 / 0.0, 306.7 / 0.0 (flat 355.3 and
    # 250.3 on seeds 0 and 5). Where rewards come early it is fully open within the first few hundred updates
    # (walker_stand: from update 312 of 5,937), yet walker_stand is lower with it: 536.2 / 623.1 (8 seeds; lower on 6,
    # by -86.9 +- 44.4 paired, p = 0.09 by a paired t-test; if real, it comes from those first updates; FOCUS / flat
    # 1.00 with it); cartpole_balance 625.9 / 596.7 (3), reacher_easy 589.2 / 626.9 (5, 20 episodes), cheetah_run
    # seed 0 213.6 / 151.0 (results/README.md, results/sweep.md).
    # (Collecting with SMC, the footing before, it was lower on walker_stand's 3 of 3 seeds, 451.5 against 575.9,
    # and higher on finger_spin's, 340.3 against 229.3: results/sweep.md.) False (the paper preset) is Eq. 5 as printed.
    div_cst_gate: bool = field(default=True, metadata={"help": "weigh L_div, L_cst by min(1, P95 - P5) of the returns: off until the returns spread (before the first reward they are all 0 or nearly)"})
    # NOTE (not in the paper): what opens the gate. "spread" (above) reads the imagined returns, and so ramps over the
    # first few hundred updates even where every replayed step is rewarded (walker_stand: 0.12-0.17 at update 62).
    # "reward" is 0 while no replayed step has a non-zero reward and 1 from the first one on: where the prefill is
    # rewarded (every seed run of walker_stand, cartpole_balance, reacher_easy, cheetah_run) it is open from the first
    # update, and the run is the run without the gate bit for bit (run_logs/gate_reward_dense_check/). It fails where
    # the gate is needed: on finger_spin's seeds whose prefill holds no reward, the first rewarded episode opens it
    # while the imagined returns are still 0.001-0.005, L_div acts alone, and |tanh mean| goes from 0.2-0.4 to 0.92-0.95
    # within 1,000 frames, as with no gate; seeds 0 / 5 / 6 scored 339.0 / 213.0 / 0.0 with it. The spread gate waits
    # until the model predicts the rewards: 352.0 / 285.0 / 365.0 (and seed 11 306.7), without a gate 0.0 / 196.0 / 0.0
    # (0.0) (results/sweep.md). So "spread" stays the default.
    div_cst_gate_by: str = field(default="spread", metadata={"help": "what opens --div_cst_gate: spread = min(1, P95 - P5) of the returns | reward = 1 once a replayed step has a non-zero reward, 0 before"})
    repval_scale: float = field(default=0.0, metadata={"help": "weight of a second critic loss on the replayed states against lambda-returns of the replayed rewards (DreamerV3's later replay value loss, 0.3 there); 0 = Eq. 5, imagination only"})
    actor_baseline: bool = field(default=False, metadata={"help": "subtract v(s_t) / S from the normalised return in the actor loss (DreamerV3)"})
    actor_lr: float = field(default=3e-4, metadata={"help": "actor (preference + interaction policy) Adam learning rate (paper preset: 3e-5)"})
    critic_lr: float = field(default=3e-4, metadata={"help": "critic Adam learning rate (paper preset: 3e-5)"})
    ac_eps: float = field(default=1e-5, metadata={"help": "actor and critic Adam epsilon"})
    ac_clip: float = field(default=100.0, metadata={"help": "actor and critic gradient-norm clip"})
    slow_critic_rate: float = field(default=0.02, metadata={"help": "EMA rate of the slow critic copy"})
    slow_critic_scale: float = field(default=1.0, metadata={"help": "weight of the slow-critic regulariser"})
    retnorm_decay: float = field(default=0.99, metadata={"help": "EMA decay of the return percentiles P5, P95"})
    preference: str = field(default="on", metadata={"help": "on: FOCUS hierarchical policy | off: flat DreamerV3 actor"})
    prompt: str = field(default="bernoulli", metadata={"help": "prompt sampler: bernoulli | gumbel_topk (Appendix C.7)"})
    topk_frac: float = field(default=0.1, metadata={"help": "fraction of control units selected by gumbel_topk"})
    prior_logits: str = field(default="", metadata={"help": "prior added to preference logits per unit name, e.g. right_hip_y=2,left_hip_y=2"})
    # ---- planner (Section 3.4) ----
    planner: str = field(default="smc", metadata={"help": "action selection: smc (Eq. 6) | cem | mppi | policy (no planning)"})
    # NOTE (not in the paper): Algorithm 1 collects its data with the planner (line 18). The tiny preset collects
    # with pi_phi1, pi_phi2 alone, as DreamerV3 collects, and plans in its evaluations only (they act with
    # --planner); --collect planner is Algorithm 1, the paper preset's. Such a run trains bit for bit as one with
    # --planner policy (a test). Why, measured at the tiny defaults collecting with SMC (results/sweep.md): FOCUS
    # ended lower than without planning on reacher_easy (nine runs each on 20 episodes, 410.2 +- 216.9 against
    # 593.8 +- 107.6; paired by seed -84.6 +- 90.1 over four) and on walker_stand (4 of 5 seeds by the final,
    # 575.9 +- 84.2 against 705.2 +- 150.5), while at evaluation SMC is level with the policy (+1.1 +- 6.8 over
    # eight checkpoints): its weights rank its particles close to chance, so collecting with it bought nothing and
    # took a fifth of a run's time. Collecting with the policy (3 seeds, "Collecting with the policy"): FOCUS on
    # reacher_easy 547.3 +- 115.3 with SMC at evaluation (543.6 with the policy on the same checkpoints) against
    # 362.9 +- 176.5 collecting with SMC (5 seeds), and 1.13 +- 0.39 of its flat variant (0.64 +- 0.19 before);
    # walker_stand 586.9 (3 seeds; 575.9 before), 0.88 +- 0.35 of its flat variant (2 seeds): not resolved there.
    collect: str = field(default="policy", metadata={"help": "who acts in the environment while training: policy (pi_phi1, pi_phi2 alone, as DreamerV3 collects; evaluations use --planner) | planner (--planner, Algorithm 1 line 18; the paper preset)"})
    n_p: int = field(default=64, metadata={"help": "N_p: SMC particles (one fixed prompt each)"})
    plan_horizon: int = field(default=8, metadata={"help": "L: SMC and CEM planning horizon"})
    smc_temp: float = field(default=1.0, metadata={"help": "SMC: particles are drawn from softmax(log w / (smc_temp * scale)); 1 = Eq. 6"})
    smc_retnorm: bool = field(default=False, metadata={"help": "SMC: scale = the actor's return scale S (else 1, Eq. 6 as printed)"})
    smc_loglik: bool = field(default=False, metadata={"help": "add the policy log-likelihood to the SMC weights"})
    smc_resample: bool = field(default=False, metadata={"help": "resample SMC particles at every planning step"})
    smc_shared_noise: bool = field(default=False, metadata={"help": "SMC: the N_p particles share the latent's sampling noise at each step (common random numbers)"})
    cem_iters: int = field(default=6, metadata={"help": "CEM refit iterations"})
    cem_samples: int = field(default=512, metadata={"help": "CEM action sequences per iteration"})
    cem_elites: int = field(default=64, metadata={"help": "CEM elites used to refit the Gaussian"})
    mppi_iters: int = field(default=6, metadata={"help": "MPPI iterations (TD-MPC2 default 6)"})
    mppi_samples: int = field(default=512, metadata={"help": "MPPI Gaussian action sequences per iteration"})
    mppi_policy_samples: int = field(default=24, metadata={"help": "MPPI action sequences from the policy"})
    mppi_elites: int = field(default=64, metadata={"help": "MPPI elites"})
    mppi_temperature: float = field(default=0.5, metadata={"help": "MPPI softmax temperature over elite values"})
    mppi_horizon: int = field(default=3, metadata={"help": "MPPI planning horizon (TD-MPC2 default 3)"})


# Presets are overrides of the dataclass defaults above.
PRESETS = {
    "tiny": {},
    # `paper` = DreamerV3 "small"-ish DMC model sizes (deter 512, hidden 512, 32x32 latents,
    # 2-layer MLPs, CNN depth 32) and the paper's budget on Humanoid (8M frames, 10 eval episodes).
    "paper": dict(
        steps=8_000_000, prefill=5_000, obs="pixels",
        # DreamerV3's rates and discount (tuned for 10^4-10^6 updates; the tiny preset makes ~5,900 in 50K frames)
        wm_lr=1e-4, actor_lr=3e-5, critic_lr=3e-5, gamma=1 - 1 / 333,
        # Algorithm 1 line 14, Eq. 3 and Eq. 5 as printed (the tiny preset's departures are measured at its size only)
        candidate_action="keep", div_std="grad", div_cst_retnorm=False, div_cst_gate=False,
        collect="planner",   # Algorithm 1 line 18: the planner acts while training too
        # DreamerV3 trains on 512 replayed steps per policy step; with action_repeat=2
        # a policy step is 2 frames, so 256 replayed steps per frame.
        train_ratio=256.0,
        batch_size=16, batch_length=64,
        deter=512, hidden=512, stoch_groups=32, stoch_classes=32, mlp_layers=2, cnn_depth=32,
        imag_starts=0, replay_capacity=1_000_000,
        eval_every=100_000, eval_episodes=10, log_every=10_000,
    ),
}


# =============================================================================================
# CLI: parse, validate, save, load
# =============================================================================================

CHOICES = {
    "obs": ("state", "pixels"),
    "units": ("action", "joint"),
    "preference": ("on", "off"),
    "prompt": ("bernoulli", "gumbel_topk"),
    "planner": ("smc", "cem", "mppi", "policy"),
    "collect": ("planner", "policy"),
    "div_cst_gate_by": ("spread", "reward"),
    "div_cst_norm": ("mean", "sum"),
    "div_cst_prompt_grad": ("both", "div", "none"),
    "prompt_input_init": ("torch", "zero"),
    "div_cst_indicator": ("st", "constant"),
    "div_std": ("grad", "detach", "unit"),
    "candidate_action": ("keep", "resample"),
    "action_clip_grad": ("straight_through", "clip"),
}


def parse_bool(s: str) -> bool:
    """'true/false/1/0/yes/no' (any case) -> bool; argparse turns the error into exit code 2."""
    table = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
    if s.lower() not in table:
        raise argparse.ArgumentTypeError(f"expected true/false/1/0/yes/no, got {s!r}")
    return table[s.lower()]


def parse_prior_logits(s: str) -> dict[str, float]:
    """'right_hip_y=2,left_hip_y=-1.5' -> {'right_hip_y': 2.0, 'left_hip_y': -1.5}; '' -> {}.

    Names are checked against the environment's control units later, when the env exists.
    """
    out = {}
    if not s.strip():
        return out
    for item in s.split(","):
        name, sep, value = item.partition("=")
        name, value = name.strip(), value.strip()
        if not sep or not name or not re.fullmatch(r"[A-Za-z0-9_.:-]+", name):
            raise ValueError(f"bad prior_logits item {item!r}: expected name=float, e.g. right_hip_y=2")
        try:
            x = float(value)
        except ValueError:
            raise ValueError(f"bad prior_logits value in {item!r}: {value!r} is not a number") from None
        if x != x or abs(x) == float("inf"):
            raise ValueError(f"bad prior_logits value in {item!r}: must be finite")
        if name in out:
            raise ValueError(f"prior_logits names {name!r} twice")
        out[name] = x
    return out


def validate(cfg: Config, check_task=None) -> None:
    """Raise ValueError listing EVERY problem of `cfg`, so that a run fails before creating anything.

    check_task(name) -> an error message, or None for a known task (train.task_error asks envs.py).
    """
    c, errors = cfg, []

    def need(ok: bool, msg: str):
        if not ok:
            errors.append(msg)

    for name, options in CHOICES.items():
        need(getattr(c, name) in options, f"--{name} must be one of {'|'.join(options)} (got {getattr(c, name)!r})")

    # Device: cpu, cuda or cuda:N, and CUDA must actually be there.
    if not re.fullmatch(r"cpu|cuda(:\d+)?", c.device):
        errors.append(f"--device must be cpu, cuda or cuda:N (got {c.device!r})")
    elif c.device.startswith("cuda"):
        if not torch.cuda.is_available():
            errors.append(f"--device {c.device}: CUDA is not available on this machine (use --device cpu)")
        elif ":" in c.device and int(c.device.split(":")[1]) >= torch.cuda.device_count():
            errors.append(f"--device {c.device}: only {torch.cuda.device_count()} CUDA device(s) here")

    # Sizes and counts that must be >= 1 (or >= 0).
    for name in ("steps", "action_repeat", "size", "eval_every", "log_every", "batch_size", "batch_length",
                 "deter", "hidden", "stoch_groups", "stoch_classes", "mlp_layers", "cnn_depth", "horizon",
                 "n_c", "n_p", "plan_horizon", "cem_iters", "cem_samples", "cem_elites", "mppi_iters",
                 "mppi_samples", "mppi_elites", "mppi_horizon"):
        need(getattr(c, name) >= 1, f"--{name} must be >= 1 (got {getattr(c, name)})")
    for name in ("prefill", "eval_episodes", "episode_frames", "imag_starts", "mppi_policy_samples", "train_ratio", "free_nats",
                 "pred_scale", "dyn_scale", "rep_scale", "eta", "div_scale", "cst_scale", "slow_critic_scale", "repval_scale"):
        need(getattr(c, name) >= 0, f"--{name} must be >= 0 (got {getattr(c, name)})")
    for name in ("checkpoint_every_s", "smc_temp", "wm_lr", "wm_eps", "wm_clip", "actor_lr", "critic_lr", "ac_eps", "ac_clip",
                 "mppi_temperature"):
        need(getattr(c, name) > 0, f"--{name} must be > 0 (got {getattr(c, name)})")

    # Ranges and relations between fields.
    need(0 < c.gamma <= 1, f"--gamma must be in (0, 1] (got {c.gamma})")
    need(0 <= c.lam <= 1, f"--lam must be in [0, 1] (got {c.lam})")
    need(0 < c.topk_frac <= 1, f"--topk_frac must be in (0, 1] (got {c.topk_frac})")
    need(0 <= c.unimix < 1, f"--unimix must be in [0, 1) (got {c.unimix})")
    need(0 < c.slow_critic_rate <= 1, f"--slow_critic_rate must be in (0, 1] (got {c.slow_critic_rate})")
    need(0 <= c.retnorm_decay < 1, f"--retnorm_decay must be in [0, 1) (got {c.retnorm_decay})")
    need(c.prefill <= c.steps, f"--prefill ({c.prefill}) must be <= --steps ({c.steps}): prefill is part of the budget")
    need(c.replay_capacity >= c.batch_length,
         f"--replay_capacity ({c.replay_capacity}) must be >= --batch_length ({c.batch_length})")
    need(c.imag_starts <= c.batch_size * c.batch_length,
         f"--imag_starts ({c.imag_starts}) must be <= batch_size*batch_length ({c.batch_size * c.batch_length}), or 0 = all")
    need(c.cem_elites <= c.cem_samples, f"--cem_elites ({c.cem_elites}) must be <= --cem_samples ({c.cem_samples})")
    # MPPI's mppi_samples include the mppi_policy_samples seeded by the policy (TD-MPC2: 512 of which 24)
    need(c.mppi_policy_samples < c.mppi_samples,
         f"--mppi_policy_samples ({c.mppi_policy_samples}) must be < --mppi_samples ({c.mppi_samples}), which include them")
    need(c.mppi_elites <= c.mppi_samples, f"--mppi_elites ({c.mppi_elites}) must be <= --mppi_samples ({c.mppi_samples})")
    try:
        parse_prior_logits(c.prior_logits)
    except ValueError as e:
        errors.append(f"--prior_logits {c.prior_logits!r}: {e}")

    # Task: config.py knows no task names; the caller's check_task(name) -> error message or None does.
    if check_task is not None:
        problem = check_task(c.task)
        if problem:
            errors.append(problem)

    if errors:
        raise ValueError("invalid config:\n  " + "\n  ".join(errors))


def default_logdir(task: str) -> str:
    return str(Path("runs") / task / time.strftime("%Y%m%d-%H%M%S"))


def parse_args(argv=None, check_task=None) -> tuple[Config, argparse.Namespace]:
    """Command line -> (Config, namespace with .resume and .eval).

    Precedence: dataclass defaults < preset (--config) < explicit flags.
    With --resume DIR or --eval DIR the saved DIR/config.json takes the place of the preset,
    so a run continues (or is evaluated) with the sizes it was trained with.
    Any problem is reported through parser.error (exit code 2) before anything is created.
    """
    parser = argparse.ArgumentParser(description="FOCUS on the DeepMind Control Suite (Algorithm 1).")
    parser.add_argument("--config", choices=sorted(PRESETS), default=None, help="preset (default: tiny)")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--resume", metavar="DIR", default=None, help="continue the run in DIR from its checkpoint.pt")
    mode.add_argument("--eval", metavar="DIR", default=None, help="only evaluate the checkpoint in DIR")
    for f in dataclasses.fields(Config):
        kind = {bool: parse_bool, int: int, float: float, str: str}[f.type]
        # default=None marks "not given", so that an explicit flag can override the preset.
        parser.add_argument(f"--{f.name}", type=kind, default=None, metavar=f.type.__name__.upper(),
                            help=f"{f.metadata['help']} (tiny: {f.default!r})".replace("%", "%%"))
    args = parser.parse_args(argv)

    explicit = {f.name: getattr(args, f.name) for f in dataclasses.fields(Config) if getattr(args, f.name) is not None}
    run_dir = args.resume or args.eval
    if run_dir is not None:
        if args.config is not None:
            parser.error("--config cannot be combined with --resume/--eval: the run's config.json is used")
        path = Path(run_dir) / "config.json"
        if not path.is_file():
            parser.error(f"{path} does not exist: is {run_dir!r} a run directory?")
        try:
            base = dataclasses.asdict(load_config(path))
        except ValueError as e:
            parser.error(str(e))
        base["logdir"] = str(run_dir)  # the run keeps writing into its own directory
    else:
        base = dataclasses.asdict(Config(**PRESETS[args.config or "tiny"]))
    cfg = Config(**{**base, **explicit})
    # A short budget (e.g. `--steps 2000` for a smoke run) would be nothing but the preset's 2,500
    # random prefill frames: unless --prefill is given, prefill is capped at half the budget.
    if run_dir is None and "prefill" not in explicit and cfg.prefill > cfg.steps // 2:
        print(f"note: --steps {cfg.steps} is short: prefill capped at {cfg.steps // 2} frames "
              f"(half the budget; pass --prefill to choose)", file=sys.stderr)
        cfg = dataclasses.replace(cfg, prefill=cfg.steps // 2)

    try:
        validate(cfg, check_task)
    except ValueError as e:
        parser.error(str(e))

    # With --preference off the actor is DreamerV3's flat actor: there are no prompts to
    # choose between, so there is exactly one candidate per imagination step.
    if cfg.preference == "off" and cfg.n_c != 1:
        if "n_c" in explicit:
            print(f"note: --preference off uses n_c=1 (ignoring --n_c {cfg.n_c})", file=sys.stderr)
        cfg = dataclasses.replace(cfg, n_c=1)
    if not cfg.logdir:
        cfg = dataclasses.replace(cfg, logdir=default_logdir(cfg.task))
    return cfg, args


def save_config(cfg: Config, path) -> None:
    Path(path).write_text(json.dumps(dataclasses.asdict(cfg), indent=2, sort_keys=True) + "\n")


def load_config(path) -> Config:
    """config.json -> Config. Unknown keys or wrong types raise ValueError; missing keys keep defaults."""
    d = json.loads(Path(path).read_text())
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a JSON object")
    types = {f.name: f.type for f in dataclasses.fields(Config)}
    unknown = sorted(set(d) - set(types))
    if unknown:
        raise ValueError(f"{path}: unknown config keys {unknown}")
    for k, v in d.items():
        if types[k] is float and type(v) is int:
            d[k] = float(v)  # JSON writes 2.0 as 2.0, but a hand-edited file may say 2
        elif type(d[k]) is not types[k]:
            raise ValueError(f"{path}: {k} should be {types[k].__name__}, got {v!r}")
    return Config(**d)
