"""The run's configuration: one dataclass whose every field is a CLI flag, the presets, and validation.

    Config        every hyperparameter and budget of a run, with one line of help each
    PRESETS       `tiny` (two CPU cores, minutes; the dataclass defaults), `tiny_pixels` (the same from 64 x 64
                  images, 88-102 minutes per 100K frames beside another run, 75 alone) and `paper`
                  (DreamerV3 sizes, GPU)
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
# The dataclass defaults are the `tiny` preset: humanoid on two CPU cores in minutes. Its departures from
# the paper and DreamerV3 are marked NOTE (not in the paper) at their fields; the measurements behind each
# are in results/sweep.md (in the order they were run, each with its command and commit) and the headline
# table in results/README.md. Every step budget counts ENVIRONMENT FRAMES (simulator control steps), like
# the paper's "8M frames"; with action_repeat=2 the agent makes half as many decisions.

@dataclass
class Config:
    # ---- run ----
    task: str = field(default="humanoid_walk", metadata={"help": "DMC task as domain_task, e.g. humanoid_walk, dog_trot"})
    obs: str = field(default="state", metadata={"help": "observation type: state (vector) | pixels (3xHxW uint8)"})
    action_repeat: int = field(default=2, metadata={"help": "env frames per agent decision (the action is repeated)"})
    size: int = field(default=64, metadata={"help": "pixel observation height = width (obs=pixels)"})
    units: str = field(default="action", metadata={"help": "control-unit grouping: action (one unit per action dim) | joint (footnote 1)"})
    seed: int = field(default=0, metadata={"help": "random seed for torch and the environment"})
    device: str = field(default="cpu", metadata={"help": "torch device: cpu | cuda | cuda:N"})
    compile: bool = field(default=False, metadata={"help": "torch.compile the world-model loss (needs a C++ compiler on CPU; minutes to compile once)"})
    logdir: str = field(default="", metadata={"help": "output directory; empty = runs/<task>/<YYYYmmdd-HHMMSS>"})
    steps: int = field(default=20_000, metadata={"help": "total budget in env frames (simulator control steps), prefill included"})
    prefill: int = field(default=2_500, metadata={"help": "env frames of random-action episodes collected before training"})
    # NOTE (not in the paper): train_ratio 64 with imagination from 64 of the B*T = 512 replayed states: the world
    # model gets two updates per 16 frames, the actor-critic as many imagined starts per frame as at 32 with 128.
    # At 32 the flat variant stayed below DreamerV3's published 50K returns on two of the three tuned tasks and
    # FOCUS below the flat variant; at 64 with 64 starts the flat variant is above them on walker_stand and
    # cartpole_balance and FOCUS level with it on all three (results/sweep.md, results/README.md).
    train_ratio: float = field(default=64.0, metadata={"help": "replayed time steps trained on per env frame; updates/frame = train_ratio/(batch_size*batch_length)"})
    # 25K: the rungs (50K, 100K) are evaluation points, and the 20K-frame main job has its final one only
    eval_every: int = field(default=25_000, metadata={"help": "evaluate every this many env frames (and at the end)"})
    # 10 episodes side by side (one batched plan per decision) cost about 4x one episode on two cores
    eval_episodes: int = field(default=10, metadata={"help": "episodes per evaluation, run side by side (0 = no evaluation)"})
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
    # NOTE (not in the paper): the tiny preset's learning rates (1e-3 world model, 3e-4 actor and critic) and
    # gamma 0.99 depart from DreamerV3's (1e-4, 3e-5, 3e-5, 1 - 1/333), which were tuned for 10^4 and more
    # updates; a tiny 50K run makes about 5,900. With DreamerV3's the imagined returns (the critic's targets) were
    # still far below the returns obtained after 50K frames; gamma 0.99 is TD-MPC2's rule for 500-decision episodes
    # (results/sweep.md).
    wm_lr: float = field(default=1e-3, metadata={"help": "world-model Adam learning rate (paper preset: DreamerV3's 1e-4)"})
    wm_eps: float = field(default=1e-8, metadata={"help": "world-model Adam epsilon (DreamerV3)"})
    wm_clip: float = field(default=1000.0, metadata={"help": "world-model gradient-norm clip (DreamerV3)"})
    free_nats: float = field(default=1.0, metadata={"help": "free bits: KL clipped below at this many nats (DreamerV3's, in Eq. 8's KLs)"})
    pred_scale: float = field(default=1.0, metadata={"help": "weight of the prediction loss (DreamerV3's beta_pred; Eq. 8 weighs 1)"})
    dyn_scale: float = field(default=0.5, metadata={"help": "weight of the dynamics KL loss (DreamerV3's beta_dyn; Eq. 8 weighs 1)"})
    rep_scale: float = field(default=0.1, metadata={"help": "weight of the representation KL loss (DreamerV3's beta_rep; Eq. 8 weighs 1)"})
    unimix: float = field(default=0.01, metadata={"help": "uniform mixture on every categorical (0.01 in DreamerV3)"})
    # ---- behaviour (Sections 3.2-3.3) ----
    imag_starts: int = field(default=64, metadata={"help": "posterior states of the B*T batch that start imagination (0 = all)"})
    # NOTE (not in the paper): H counts imagined steps, as DreamerV3's imagination horizon does: states s_0 .. s_H,
    # and the losses average over the H steps t = 0 .. H-1. Algorithm 1 line 9 and Eq. 5 count states s_1 .. s_H
    # (H - 1 steps), so --horizon 15 is the paper's H = 16 (the paper gives no value; 15 steps is DreamerV3's).
    horizon: int = field(default=15, metadata={"help": "H: imagined steps per trajectory"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor (paper preset: DreamerV3's 1 - 1/333)"})
    lam: float = field(default=0.95, metadata={"help": "lambda of the lambda-returns"})
    eta: float = field(default=3e-4, metadata={"help": "eta: entropy weight in the actor loss (Eq. 5)"})
    n_c: int = field(default=4, metadata={"help": "N_c: candidate prompts/actions per imagination step (forced to 1 with preference=off)"})
    div_scale: float = field(default=1.0, metadata={"help": "weight of the diversity loss L_div (Eq. 3; 0 with cst_scale 0: w/o L_div, L_cst)"})
    cst_scale: float = field(default=1.0, metadata={"help": "weight of the consistency loss L_cst (Eq. 4)"})
    # NOTE (not in the paper): the tiny preset's departures from Algorithm 1 line 14 and Eq. 3-5, one line of
    # why each; the code's NOTE at each says more, results/sweep.md has the measurements. Together
    # "resample" and "detach" brought FOCUS's std at the real states down to the flat actor's and its return up.
    candidate_action: str = field(default="resample", metadata={"help": "imagination, after line 14: keep the chosen candidate's action and next state (Algorithm 1) | resample a fresh action for its prompt"})
    div_std: str = field(default="detach", metadata={"help": "the std in L_div's KLs: grad (Eq. 3 literally) | detach (L_div moves the means only)"})
    # the literal sums grow with N_c^2 * D and swamped the normalised return
    div_cst_norm: str = field(default="mean", metadata={"help": "L_div, L_cst: mean (per prompt pair and action dim) | sum (Eq. 3-4 literally)"})
    # the return is divided by S (DreamerV3); dividing L_div, L_cst by S too keeps Eq. 5's 1 : 1 weighting
    div_cst_retnorm: bool = field(default=True, metadata={"help": "divide L_div, L_cst by the return scale S too, as the return (Eq. 5 weighs them 1:1 against V^lambda); false = Eq. 5 beside the normalised return"})
    # before the first reward L_div alone saturates the policy's tanh mean; the gate keeps it off until then
    div_cst_gate: bool = field(default=True, metadata={"help": "weigh L_div, L_cst by min(1, P95 - P5) of the returns: off until the returns spread (before the first reward they are all 0 or nearly)"})
    actor_lr: float = field(default=3e-4, metadata={"help": "Adam learning rate of the actor: pi_phi1 and pi_phi2 (paper preset: DreamerV3's 3e-5)"})
    critic_lr: float = field(default=3e-4, metadata={"help": "critic Adam learning rate (paper preset: DreamerV3's 3e-5)"})
    ac_eps: float = field(default=1e-5, metadata={"help": "actor and critic Adam epsilon (DreamerV3)"})
    ac_clip: float = field(default=100.0, metadata={"help": "actor and critic gradient-norm clip (DreamerV3)"})
    slow_critic_rate: float = field(default=0.02, metadata={"help": "EMA rate of the slow critic copy (DreamerV3)"})
    slow_critic_scale: float = field(default=1.0, metadata={"help": "weight of the slow-critic regulariser (DreamerV3)"})
    retnorm_decay: float = field(default=0.99, metadata={"help": "EMA decay of the return percentiles P5, P95 (DreamerV3)"})
    preference: str = field(default="on", metadata={"help": "on: FOCUS hierarchical policy | off: flat DreamerV3 actor (the same code, N_c = 1)"})
    prompt_sampler: str = field(default="bernoulli", metadata={"help": "how prompts u are drawn from pi_phi1's logits: bernoulli (Eq. 2) | gumbel_topk (Appendix C.7)"})
    topk_frac: float = field(default=0.1, metadata={"help": "fraction of control units selected by gumbel_topk"})
    prior_logits: str = field(default="", metadata={"help": "prior added to preference logits per unit name, e.g. right_hip_y=2,left_hip_y=2"})
    # ---- planner (Section 3.4) ----
    planner: str = field(default="smc", metadata={"help": "action selection: smc (Eq. 6) | cem | mppi | policy (no planning)"})
    # NOTE (not in the paper): Algorithm 1 collects its data with the planner (line 18). The tiny preset collects
    # with pi_phi1, pi_phi2 alone, as DreamerV3 does, and plans in its evaluations: at this size SMC collecting
    # cost return and a fifth of a run's time, while at evaluation it scored level with the policy on the same
    # checkpoints (results/sweep.md). Such a run trains bit for bit as one with --planner policy (a test).
    collect: str = field(default="policy", metadata={"help": "who acts in the environment while training: policy (pi_phi1, pi_phi2 alone, as DreamerV3 collects; evaluations use --planner) | planner (--planner, Algorithm 1 line 18; the paper preset)"})
    n_p: int = field(default=64, metadata={"help": "N_p: SMC particles (one fixed prompt each)"})
    plan_horizon: int = field(default=8, metadata={"help": "L: SMC and CEM planning horizon"})
    smc_loglik: bool = field(default=False, metadata={"help": "add the policy log-likelihood to the SMC weights (Section 4.5: the paper leaves it out)"})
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
    # `tiny_pixels`: the tiny preset from the paper's 64 x 64 RGB frames, 100K frames in 88-102 minutes beside another
    # run on two cores (75 minutes alone at two threads).
    # NOTE (not in the paper): a CNN of depth 8 (DreamerV3 32) and train_ratio 32, half the proprio one. At 32 x 32
    # cartpole's pole is a pixel wide and the model's prior lost it within 5 imagined steps; at 64 x 64 it follows it
    # for 15-20. The pixel model learns per update, not per frame (the same return after ~6,000 updates at either
    # train ratio), so the ratio is what the minutes allow: at 64 a 100K run would spend over 2 h in updates, and
    # depth 16 would double each one (results/pixels.md).
    "tiny_pixels": dict(obs="pixels", size=64, cnn_depth=8, train_ratio=32.0, steps=100_000),
    # `paper`: the letter of the paper wherever it has one, DreamerV3's values where it defers to DreamerV3
    # ("small"-ish DMC sizes: deter 512, hidden 512, 32x32 latents, 2-layer MLPs, CNN depth 32), and the paper's
    # budget on Humanoid (8M frames from pixels, 10 eval episodes). tests/test_config.py checks these fields.
    "paper": dict(
        steps=8_000_000, prefill=5_000, obs="pixels",
        # DreamerV3's rates and discount
        wm_lr=1e-4, actor_lr=3e-5, critic_lr=3e-5, gamma=1 - 1 / 333,
        # Algorithm 1 line 14, Eq. 3-4 and Eq. 5 as printed
        candidate_action="keep", div_std="grad", div_cst_norm="sum", div_cst_retnorm=False, div_cst_gate=False,
        collect="planner",   # Algorithm 1 line 18: the planner acts while training too
        imag_starts=0,       # imagination from every replayed state (DreamerV3; line 8 draws o_1 from the buffer)
        # DreamerV3 trains on 512 replayed steps per policy step; with action_repeat=2
        # a policy step is 2 frames, so 256 replayed steps per frame.
        train_ratio=256.0,
        batch_size=16, batch_length=64,
        deter=512, hidden=512, stoch_groups=32, stoch_classes=32, mlp_layers=2, cnn_depth=32,
        replay_capacity=1_000_000,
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
    "prompt_sampler": ("bernoulli", "gumbel_topk"),
    "planner": ("smc", "cem", "mppi", "policy"),
    "collect": ("planner", "policy"),
    "div_cst_norm": ("mean", "sum"),
    "div_std": ("grad", "detach"),
    "candidate_action": ("keep", "resample"),
}


# The experiment flags that were measured and not taken (results/sweep.md), each with the value whose code stayed:
# a run made before a removal loads if it ran that code, and says which flag it needs if it did not.
REMOVED = {"shared_noise": False, "div_cst_prompt_grad": "both", "prompt_input_init": "torch",
           "div_cst_indicator": "st", "div_cst_gate_by": "spread", "repval_scale": 0.0, "actor_baseline": False,
           "smc_temp": 1.0, "smc_retnorm": False, "smc_shared_noise": False, "smc_resample": False,
           "action_clip_grad": "straight_through", "frame_mean": "half"}

# image sides the CNNs take (world_model.cnn_stages): halved stage by stage down to 4 x 4
PIXEL_SIZES = (16, 32, 64, 128)

# what a run's networks are built for: --resume cannot change them
RUN_SHAPE = ("task", "obs", "size", "units", "preference", "deter", "hidden", "stoch_groups", "stoch_classes",
             "mlp_layers", "cnn_depth")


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
                 "pred_scale", "dyn_scale", "rep_scale", "eta", "div_scale", "cst_scale", "slow_critic_scale"):
        need(getattr(c, name) >= 0, f"--{name} must be >= 0 (got {getattr(c, name)})")
    for name in ("checkpoint_every_s", "wm_lr", "wm_eps", "wm_clip", "actor_lr", "critic_lr", "ac_eps", "ac_clip",
                 "mppi_temperature"):
        need(getattr(c, name) > 0, f"--{name} must be > 0 (got {getattr(c, name)})")

    # Ranges and relations between fields.
    need(c.obs != "pixels" or c.size in PIXEL_SIZES,
         f"--size must be one of {', '.join(map(str, PIXEL_SIZES))} with --obs pixels: the CNN halves the image down "
         f"to 4 x 4 (got {c.size})")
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
    # allow_abbrev=False: a flag is named in full, so that a renamed or removed flag is an error, not a prefix
    parser = argparse.ArgumentParser(description="FOCUS on the DeepMind Control Suite (Algorithm 1).", allow_abbrev=False)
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
        changed = sorted(k for k in RUN_SHAPE if k in explicit and explicit[k] != base[k])
        if changed and args.resume:   # (--eval may build other learners on the run's world model: diagnose.py)
            parser.error(f"--resume keeps the run's {', '.join('--' + k + ' ' + str(base[k]) for k in changed)}: "
                         f"its networks were built for them (got {', '.join(str(explicit[k]) for k in changed)})")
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
    """config.json -> Config. Unknown keys or wrong types raise ValueError; missing keys keep defaults; a removed
    flag (REMOVED) is dropped at the value whose code stayed and raises ValueError at any other."""
    d = json.loads(Path(path).read_text())
    if not isinstance(d, dict):
        raise ValueError(f"{path}: expected a JSON object")
    for k in [k for k in d if k in REMOVED]:
        if d[k] != REMOVED[k]:
            raise ValueError(f"{path}: this run used {k}={d[k]!r}, an experiment that was removed since "
                             f"(results/sweep.md); `git log -S {k}` finds the commits that still have it")
        del d[k]                                     # the code it ran is today's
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
