"""Training entry point for FOCUS: config + CLI, replay buffer, and Algorithm 1.

Paper: "FOCUS: High-Dimensional Model-Based RL via Focused Control Unit Sampling".
This file implements Algorithm 1 (the outer loop that alternates environment interaction
with world-model and behaviour learning). It is read top to bottom:

    1. Config       one dataclass, every field a CLI flag; presets `tiny` (CPU, minutes) and `paper`.
    2. CLI          parse_args / validate / save_config / load_config.
    3. Replay       whole episodes as tensors, uniform sampling of length-T windows.
    4. Algorithm 1  the training loop, evaluation, logging, checkpoints (further below).

Borrowed from DreamerV3 (Hafner et al., 2023), not from the FOCUS paper:
  - the "train ratio" (replayed time steps trained on per environment step) as the knob that
    sets how many gradient updates happen per collected frame;
  - uniform replay of fixed-length windows, each window starting from the model's initial state;
  - the default hyperparameters of the world model and of the actor-critic.

Usage:
    python train.py --task humanoid_walk --config tiny
    python train.py --config paper --task dog_trot --device cuda
    python train.py --resume runs/humanoid_walk/20250101-120000
"""

import argparse
import dataclasses
import difflib
import json
import math
import pickle
import re
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch


# =============================================================================================
# 1. Config
# =============================================================================================
# Defaults are the `tiny` preset: humanoid on two CPU cores in minutes.
# NOTE (not in the paper): its learning rates (3e-4 world model and critic, 1e-4 actor) and gamma = 0.99
# differ from DreamerV3's (1e-4, 3e-5, 3e-5, 1 - 1/333), which were tuned for 10^4 and more updates;
# the tiny preset makes about 3,000 in 50K frames. With DreamerV3's values the mean imagined return
# (the critic's target) was still 4-5 after 50K frames on walker_stand and cartpole_balance
# (results/run_logs from commit 5d3265c), far below the discounted returns obtained there. gamma = 0.99
# is TD-MPC2's rule for 500-decision episodes: a value that a short run can bootstrap (results/README.md).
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
    logdir: str = field(default="", metadata={"help": "output directory; empty = runs/<task>/<YYYYmmdd-HHMMSS>"})
    steps: int = field(default=20_000, metadata={"help": "total budget in env frames (simulator control steps), prefill included"})
    prefill: int = field(default=2_500, metadata={"help": "env frames of random-action episodes collected before training"})
    train_ratio: float = field(default=32.0, metadata={"help": "replayed time steps trained on per env frame; updates/frame = train_ratio/(batch_size*batch_length)"})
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
    wm_lr: float = field(default=3e-4, metadata={"help": "world-model Adam learning rate (paper preset: DreamerV3's 1e-4)"})
    wm_eps: float = field(default=1e-8, metadata={"help": "world-model Adam epsilon"})
    wm_clip: float = field(default=1000.0, metadata={"help": "world-model gradient-norm clip"})
    free_nats: float = field(default=1.0, metadata={"help": "free bits: KL clipped below at this many nats (Eq. 8)"})
    pred_scale: float = field(default=1.0, metadata={"help": "weight of the prediction loss (Eq. 8)"})
    dyn_scale: float = field(default=0.5, metadata={"help": "weight of the dynamics KL loss (Eq. 8)"})
    rep_scale: float = field(default=0.1, metadata={"help": "weight of the representation KL loss (Eq. 8)"})
    unimix: float = field(default=0.01, metadata={"help": "uniform mixture on every categorical (0.01 in DreamerV3)"})
    # ---- behaviour (Sections 3.2-3.3) ----
    imag_starts: int = field(default=128, metadata={"help": "posterior states of the B*T batch that start imagination (0 = all)"})
    horizon: int = field(default=15, metadata={"help": "H: imagination horizon"})
    gamma: float = field(default=0.99, metadata={"help": "discount factor (paper preset: DreamerV3's 1 - 1/333)"})
    lam: float = field(default=0.95, metadata={"help": "lambda of the lambda-returns"})
    eta: float = field(default=3e-4, metadata={"help": "eta: entropy weight in the actor loss (Eq. 5)"})
    n_c: int = field(default=4, metadata={"help": "N_c: candidate prompts/actions per imagination step (forced to 1 with preference=off)"})
    div_scale: float = field(default=1.0, metadata={"help": "weight of the diversity loss L_div (Eq. 3)"})
    cst_scale: float = field(default=1.0, metadata={"help": "weight of the consistency loss L_cst (Eq. 4)"})
    div_cst_norm: str = field(default="mean", metadata={"help": "L_div, L_cst: mean (per prompt pair and action dim) | sum (Eq. 3-4 literally)"})
    actor_baseline: bool = field(default=False, metadata={"help": "subtract v(s_t) / S from the normalised return in the actor loss (DreamerV3)"})
    actor_lr: float = field(default=1e-4, metadata={"help": "actor (preference + interaction policy) Adam learning rate (paper preset: 3e-5)"})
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
    n_p: int = field(default=64, metadata={"help": "N_p: SMC particles (one fixed prompt each)"})
    plan_horizon: int = field(default=8, metadata={"help": "L: SMC and CEM planning horizon"})
    smc_temp: float = field(default=1.0, metadata={"help": "SMC: particles are drawn from softmax(log w / (smc_temp * scale)); 1 = Eq. 6"})
    smc_retnorm: bool = field(default=False, metadata={"help": "SMC: scale = the actor's return scale S (else 1, Eq. 6 as printed)"})
    smc_loglik: bool = field(default=False, metadata={"help": "add the policy log-likelihood to the SMC weights"})
    smc_resample: bool = field(default=False, metadata={"help": "resample SMC particles at every planning step"})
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
        # DreamerV3's rates and discount (tuned for 10^4-10^6 updates; the tiny preset makes ~3,000)
        wm_lr=1e-4, actor_lr=3e-5, critic_lr=3e-5, gamma=1 - 1 / 333,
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
# 2. CLI: parse, validate, save, load
# =============================================================================================

CHOICES = {
    "obs": ("state", "pixels"),
    "units": ("action", "joint"),
    "preference": ("on", "off"),
    "prompt": ("bernoulli", "gumbel_topk"),
    "planner": ("smc", "cem", "mppi", "policy"),
    "div_cst_norm": ("mean", "sum"),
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


def validate(cfg: Config) -> None:
    """Raise ValueError listing EVERY problem of `cfg`, so that a run fails before creating anything."""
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

    # Task: ask envs.py, imported only here so that the CLI of this file loads fast.
    import envs
    tasks = list(envs.list_tasks())
    if c.task not in tasks:
        close = difflib.get_close_matches(c.task, tasks, n=3)
        hint = f" did you mean {' or '.join(close)}?" if close else ""
        errors.append(f"--task {c.task!r} is not a DMC or MyoSuite task.{hint} valid tasks: {', '.join(sorted(tasks))}")
    elif c.task in envs.MYO_TASKS and not envs.myosuite_available():
        errors.append(f"--task {c.task} is a MyoSuite task, and myosuite is not installed: {envs.MYO_INSTALL}")

    if errors:
        raise ValueError("invalid config:\n  " + "\n  ".join(errors))


def default_logdir(task: str) -> str:
    return str(Path("runs") / task / time.strftime("%Y%m%d-%H%M%S"))


def parse_args(argv=None) -> tuple[Config, argparse.Namespace]:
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
        validate(cfg)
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


# =============================================================================================
# 3. Replay buffer
# =============================================================================================
# An episode of T transitions is stored as T+1 rows, one per observation:
#   obs      [T+1, *obs_shape]  float32 (state) or uint8 (pixels; kept as uint8 to save memory)
#   action   [T+1, A] float32   action[t] is the action that LED to obs[t]; zeros at t=0
#   reward   [T+1]    float32   reward[t] was received on arriving at obs[t]; 0 at t=0
#   is_first [T+1]    bool      True only at t=0
#   cont     [T+1]    float32   1.0, or 0.0 when obs[t] is a true terminal (the env's discount)
# This "arriving" convention puts everything the RSSM needs at step t (previous action, new obs)
# in row t, which is how DreamerV3 stores data.

KEYS = ("obs", "action", "reward", "is_first", "cont")


class Replay:
    """Whole episodes as CPU tensors; FIFO over episodes; uniform over all length-T windows of their stream."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.episodes: list[dict] = []
        self.steps = 0  # total stored rows over all episodes
        self._ends = None  # cumulative episode lengths (where each episode ends in the stream), cached

    def __len__(self) -> int:
        return self.steps

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def add_episode(self, ep: dict) -> None:
        missing, extra = set(KEYS) - set(ep), set(ep) - set(KEYS)
        if missing or extra:
            raise ValueError(f"episode keys must be {KEYS}; missing {sorted(missing)}, unexpected {sorted(extra)}")
        if not all(isinstance(ep[k], torch.Tensor) for k in KEYS):
            raise ValueError("episode values must be torch tensors")
        n = ep["obs"].shape[0] if ep["obs"].dim() > 0 else 0
        shapes = {k: tuple(ep[k].shape) for k in KEYS}
        if n < 1 or any(s[:1] != (n,) for s in shapes.values()):
            raise ValueError(f"all episode tensors need the same length T+1 >= 1 along dim 0, got {shapes}")
        if ep["action"].dim() != 2 or any(ep[k].dim() != 1 for k in ("reward", "is_first", "cont")):
            raise ValueError(f"expected action [T+1, A] and reward/is_first/cont [T+1], got {shapes}")
        if ep["is_first"].dtype != torch.bool or not ep["is_first"][0] or ep["is_first"][1:].any():
            raise ValueError("is_first must be a bool tensor that is True at t=0 only")
        for k in ("action", "reward", "cont"):
            if not ep[k].is_floating_point():
                raise ValueError(f"episode {k} must be a floating-point tensor, got {ep[k].dtype}")
        if self.episodes:
            first = self.episodes[0]
            for k in ("obs", "action"):
                if ep[k].shape[1:] != first[k].shape[1:] or (k == "obs" and ep[k].dtype != first[k].dtype):
                    raise ValueError(f"episode {k} is {ep[k].dtype}{list(ep[k].shape[1:])} per step, but the "
                                     f"buffer holds {first[k].dtype}{list(first[k].shape[1:])}")
        ep = {k: ep[k].detach().cpu().contiguous() for k in KEYS}
        for k in ("action", "reward", "cont"):
            ep[k] = ep[k].float()
        self.episodes.append(ep)
        self.steps += n
        # FIFO: drop whole oldest episodes while over capacity, but never the one just added
        # (an episode longer than the capacity would otherwise vanish on arrival).
        while self.steps > self.capacity and len(self.episodes) > 1:
            self.steps -= self.episodes.pop(0)["obs"].shape[0]
        self._ends = None

    def sample(self, B: int, T: int, generator: torch.Generator | None = None) -> dict:
        """B windows of T consecutive rows -> dict of [B, T, ...] tensors.

        The stored episodes, oldest first, form one stream of `self.steps` rows, and every window of
        T consecutive rows of that stream is equally likely: a start row is drawn uniformly from
        [0, steps - T]. A window may run past the end of an episode into the next one; the next
        episode's first row carries is_first = True, so the RSSM restarts from its learned initial
        state there, exactly as when acting. This is how DreamerV3's replay samples too, and it is what
        makes short episodes (MyoSuite's pen twirl drops the pen after ~20 steps) and their terminal
        steps (cont = 0) trainable at all: a window confined to one episode never sees an episode
        shorter than T.
        """
        if T < 1 or B < 1:
            raise ValueError(f"sample needs B >= 1 and T >= 1, got B={B}, T={T}")
        if self.steps < T:
            raise ValueError(f"the buffer holds {self.steps} steps ({self.num_episodes} episodes), "
                             f"too few for one window of {T} steps")
        if self._ends is None:
            self._ends = torch.tensor([e["obs"].shape[0] for e in self.episodes], dtype=torch.long).cumsum(0)
        ends = self._ends                                                 # (num_episodes,)
        starts = torch.randint(self.steps - T + 1, (B,), generator=generator)  # (B,) stream row of each window
        windows = []
        for pos in starts.tolist():
            pieces, left = [], T
            e = int(torch.searchsorted(ends, pos, right=True))            # episode holding stream row pos
            t = pos - (int(ends[e - 1]) if e > 0 else 0)                  # its row inside that episode
            while left > 0:                                               # walk on into later episodes
                n = min(self.episodes[e]["obs"].shape[0] - t, left)
                pieces.append((e, t, n))
                left, e, t = left - n, e + 1, 0
            windows.append(pieces)
        out = {k: torch.stack([torch.cat([self.episodes[e][k][t:t + n] for e, t, n in pieces])
                               for pieces in windows])
               for k in KEYS}                                             # each (B, T, ...)
        # A window usually starts mid-episode, but the model has no memory of what came before:
        # marking its first step is_first makes the RSSM start from its learned initial state,
        # exactly as at a true episode start (DreamerV3 does the same).
        out["is_first"][:, 0] = True
        return out

    def state_dict(self) -> dict:
        return {"capacity": self.capacity, "episodes": list(self.episodes)}

    def load_state_dict(self, d: dict) -> None:
        # Start empty, then re-add every episode: add_episode re-checks each one.
        self.capacity, self.episodes, self.steps, self._ends = int(d["capacity"]), [], 0, None
        for ep in d["episodes"]:
            self.add_episode(ep)


# =============================================================================================
# 4. Acting in the environment (Algorithm 1, lines 19-35)
# =============================================================================================

class Acting:
    """Keeps the online posterior s_t ~ q(o_t) (line 21) and asks the planner for a_t (lines 22-32)."""

    def __init__(self, wm, planner, action_dim, device):
        self.wm, self.planner, self.action_dim, self.device = wm, planner, action_dim, device
        self.reset()

    def reset(self):
        self.state, self.prev_action = None, torch.zeros(1, self.action_dim, device=self.device)
        self.planner.reset()

    @torch.no_grad()
    def __call__(self, obs, generator):
        is_first = torch.tensor([self.state is None], device=self.device)
        state = self.wm.rssm.initial(1) if self.state is None else self.state
        embed = self.wm.embed(obs[None].to(self.device))                         # [1, E]
        self.state, _ = self.wm.rssm.obs_step(state, self.prev_action, embed, is_first, generator)
        action, info = self.planner.act(self.state, generator)                   # [A]
        # diagnostics: the critic's value at the real state, for the value-calibration plot
        info["value"] = self.planner.agent.value(self.wm.rssm.feat(self.state))[0].item()
        self.prev_action = action[None]
        return action.cpu(), info


class EpisodeRecorder:
    """Collects one episode in the replay format (section 3: row t holds what arrives with o_t)."""

    def __init__(self, obs, action_dim):
        self.rows = {"obs": [obs], "action": [torch.zeros(action_dim)], "reward": [0.0],
                     "is_first": [True], "cont": [1.0]}
        self.ret = 0.0
        self.values = []   # v(s_t) at the real states the agent acted from (none for random actions)

    def add(self, obs, action, reward, discount, value=None):
        for k, v in zip(("obs", "action", "reward", "is_first", "cont"), (obs, action, reward, False, discount)):
            self.rows[k].append(v)
        self.ret += reward
        if value is not None:
            self.values.append(value)

    def calibration(self, gamma, first=100):
        """Value calibration: the critic's mean v(s_t) over the episode's first `first` decisions,
        and the mean discounted return G_t = sum_k gamma^k r_{t+k+1} actually obtained from them.

        A critic that has learned the task's value makes the two agree. The sum stops at the
        episode's end: from decision 100 of a 500-decision DMC episode the missing tail weighs
        gamma^400 (2 % at gamma = 0.99). Returns None when the episode was not acted by the agent.
        """
        rewards, cont = self.rows["reward"], self.rows["cont"]
        n = min(first, len(self.values))
        if n == 0:
            return None
        G, returns = 0.0, [0.0] * len(rewards)
        for t in reversed(range(len(rewards) - 1)):          # G_t from the rewards that arrive after o_t
            G = rewards[t + 1] + gamma * cont[t + 1] * G
            returns[t] = G
        return {"calib_value": statistics.fmean(self.values[:n]), "calib_return": statistics.fmean(returns[:n])}

    def episode(self):
        r = self.rows
        return {"obs": torch.stack(r["obs"]), "action": torch.stack(r["action"]).float(),
                "reward": torch.tensor(r["reward"], dtype=torch.float32),
                "is_first": torch.tensor(r["is_first"]), "cont": torch.tensor(r["cont"], dtype=torch.float32)}


def evaluate(env, acting, episodes, generator, record=False, video_size=64):
    """Run `episodes` full episodes with the planner (Algorithm 1 uses it for evaluation too).

    With record=True, the first episode also keeps the preference probabilities and the chosen
    prompt at every step (for Fig. 7, 8, 15 analogues) and the rendered frames (for the video).
    trace["success"] holds, for tasks whose info reports success (MyoSuite), 1.0 or 0.0 per episode:
    whether the task called its goal solved at the episode's last step.
    """
    returns, trace = [], {"probs": [], "prompt": [], "frames": [], "success": []}
    for i in range(episodes):
        obs, done, ret = env.reset(), False, 0.0
        acting.reset()
        while not done:
            action, info = acting(obs, generator)
            if record and i == 0:
                if "probs" in info:
                    trace["probs"].append(info["probs"].cpu())
                    trace["prompt"].append(info["prompt"].cpu())
                trace["frames"].append(env.render(video_size))
            obs, reward, done, env_info = env.step(action)
            ret += reward
        returns.append(ret)
        if "success" in env_info:  # MyoSuite: did the task report its goal solved at the last step?
            trace["success"].append(env_info["success"])
    return returns, trace


# =============================================================================================
# 5. Checkpoints, metrics and pictures
# =============================================================================================

class NonFiniteLoss(RuntimeError):
    """A loss or metric became NaN/inf: the run stops, keeping the last checkpoint as it is."""


def save_checkpoint(path, wm, agent, replay, counters, generators):
    """Everything needed to continue the run, written atomically (temp file + rename)."""
    ckpt = {
        "wm": wm.state_dict(), "wm_opt": wm.opt.state_dict(),
        "agent": agent.state_dict(), "actor_opt": agent.actor_opt.state_dict(),
        "critic_opt": agent.critic_opt.state_dict(), "replay": replay.state_dict(),
        "counters": dict(counters), "torch_rng": torch.get_rng_state(),
        "generators": {k: g.get_state() for k, g in generators.items()},
    }
    if torch.cuda.is_available():
        ckpt["cuda_rng"] = torch.cuda.get_rng_state_all()
    tmp = Path(str(path) + ".tmp")
    torch.save(ckpt, tmp)
    tmp.replace(path)   # atomic on POSIX: a crash leaves either the old or the new file, never half


def load_checkpoint(path, wm, agent, replay, generators):
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}: the run stopped before its first checkpoint")
    try:
        # onto the CPU first: the replay stays there, and load_state_dict copies the weights (and the
        # optimisers their state) onto the device of the parameters
        # weights_only=True: the file may hold tensors, numbers, strings, lists and dicts only. A
        # checkpoint is code otherwise (pickle can call anything on load), and checkpoints get shared.
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
        wm.load_state_dict(ckpt["wm"])
        wm.opt.load_state_dict(ckpt["wm_opt"])
        agent.load_state_dict(ckpt["agent"])
        agent.actor_opt.load_state_dict(ckpt["actor_opt"])
        agent.critic_opt.load_state_dict(ckpt["critic_opt"])
        replay.load_state_dict(ckpt["replay"])
        torch.set_rng_state(ckpt["torch_rng"])
        for k, g in generators.items():
            g.set_state(ckpt["generators"][k])
        if "cuda_rng" in ckpt and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ckpt["cuda_rng"])
        return ckpt["counters"]
    except pickle.UnpicklingError as e:   # what weights_only refuses: a pickled callable or class
        raise RuntimeError(f"checkpoint {path} cannot be loaded: it holds objects other than tensors, numbers, "
                           f"strings, lists and dicts, and loading those could run code; refused "
                           f"({str(e).splitlines()[0]})") from None
    except Exception as e:   # truncated file, wrong sizes, another project's file ...
        raise RuntimeError(f"checkpoint {path} cannot be loaded ({type(e).__name__}: {e})") from None


def read_metrics(path):
    """metrics.jsonl -> list of dicts (a torn last line, from a crash mid-write, is skipped)."""
    rows = []
    if Path(path).is_file():
        for line in Path(path).read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return rows


def make_plots(logdir, unit_names, trace=None):
    """plots/learning_curve.png, plots/losses.png and, from an evaluation trace, the preference
    pictures (Fig. 7, 8, 15 analogues) and videos/eval.mp4 (Fig. 13 analogue)."""
    import plots
    logdir = Path(logdir)
    rows = read_metrics(logdir / "metrics.jsonl")
    curve = lambda key: ([r["env_steps"] for r in rows if key in r], [r[key] for r in rows if key in r])
    plots.line_plot({"train episode": curve("episode_return"), "eval (planner)": curve("eval_return_mean")},
                    "Episode return", "env frames", "return", logdir / "plots" / "learning_curve.png")
    plots.line_plot({k: curve(k) for k in ("wm_recon", "wm_reward_nll", "wm_kl", "wm_loss")},
                    "World-model losses", "env frames", "loss", logdir / "plots" / "losses.png")
    # Is the critic learning? Its value at the real states the agent acted from, against the
    # discounted return those states actually led to (EpisodeRecorder.calibration), and the imagined
    # lambda-return it is trained on.
    plots.line_plot({"critic v(s_t) at real states": curve("calib_value"),
                     "discounted return obtained from s_t": curve("calib_return"),
                     "imagined lambda-return (critic target)": curve("imag_return"),
                     "return scale S": curve("return_scale")},
                    "Value calibration (first 100 decisions of each training episode)", "env frames",
                    "value", logdir / "plots" / "value_calibration.png")
    plots.line_plot({"action std of pi_phi2": curve("action_std"), "prompt density": curve("prompt_density")},
                    "Policy: action std and share of control units selected", "env frames", "",
                    logdir / "plots" / "policy.png")
    if trace and trace["prompt"]:
        prompt = torch.stack(trace["prompt"])                                   # [T, U] chosen prompts
        probs = torch.stack(trace["probs"])                                     # [T, U] pi_phi1(s_t)
        freq = prompt.mean(0)                                                   # [U] selection frequency
        top = freq.topk(min(8, len(unit_names))).indices.tolist()
        plots.bar_plot([unit_names[i] for i in top], [freq[i].item() for i in top],
                       "Most frequently selected control units (Fig. 7)", logdir / "plots" / "preferences_top8.png")
        plots.bar_plot(unit_names, freq.tolist(), "Selection frequency of every control unit (Fig. 15)",
                       logdir / "plots" / "preferences_all.png", highlight=set(top))
        plots.heatmap(probs[:100], unit_names, "Bernoulli probabilities over the first 100 steps (Fig. 8)",
                      "step", logdir / "plots" / "preferences_time.png")
    if trace and trace["frames"]:
        selected = trace["prompt"] or [None] * len(trace["frames"])
        frames = [plots.prompt_panel(f, unit_names, s.tolist(), height=256) if s is not None else f
                  for f, s in zip(trace["frames"], selected)]
        plots.write_video(frames, logdir / "videos" / "eval.mp4")


# =============================================================================================
# 6. Algorithm 1: the training loop
# =============================================================================================

def env_options(cfg):
    """The make_env arguments that come from the config (everything but task and seed)."""
    return dict(obs=cfg.obs, action_repeat=cfg.action_repeat, size=cfg.size, units=cfg.units,
                max_frames=cfg.episode_frames)


def build(cfg, env):
    """World model, FOCUS agent and planner for `env`, on cfg.device."""
    from focus import Focus
    from planner import make_planner
    from world_model import WorldModel
    device = torch.device(cfg.device)
    prior = parse_prior_logits(cfg.prior_logits)
    unknown = sorted(set(prior) - set(env.unit_names))
    if unknown:
        raise ValueError(f"--prior_logits names {unknown} are not control units of {cfg.task}; "
                         f"valid names: {', '.join(env.unit_names)}")
    prior_logits = [prior.get(name, 0.0) for name in env.unit_names]
    wm = WorldModel(env.obs_shape, env.action_dim, cfg).to(device)
    agent = Focus(wm.rssm.feat_dim, env.action_dim, env.control_units, cfg, prior_logits).to(device)
    # (the optimisers were created with the modules; .to() moves parameters in place, so they still match)
    return wm, agent, make_planner(cfg, wm, agent)


def update(cfg, wm, agent, replay, generators, device):
    """Algorithm 1 lines 3-16, once: a world-model step (Eq. 8) then an actor-critic step (Eq. 5)."""
    batch = replay.sample(cfg.batch_size, cfg.batch_length, generators["cpu"])
    batch = {k: v.to(device) for k, v in batch.items()}
    t0 = time.perf_counter()
    post, metrics = wm.update(batch)                                   # lines 5-6
    t1 = time.perf_counter()
    metrics.update(agent.update(wm, post, generators["model"]))        # lines 8-16
    t2 = time.perf_counter()
    for k, v in metrics.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise NonFiniteLoss(f"{k} became {v}")
    metrics["ms_wm_update"], metrics["ms_ac_update"] = 1000 * (t1 - t0), 1000 * (t2 - t1)
    return metrics


def mean_metrics(history):
    """Average a list of metric dicts; list-valued metrics (per-unit frequencies) elementwise."""
    out = {}
    for k in history[0]:
        vals = [h[k] for h in history if k in h]
        out[k] = ([sum(x) / len(vals) for x in zip(*vals)] if isinstance(vals[0], list) else sum(vals) / len(vals))
    return out


def train(cfg, resume=False):
    import envs
    from tqdm import tqdm
    logdir = Path(cfg.logdir)
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    generators = {"cpu": torch.Generator().manual_seed(cfg.seed),                  # replay, random actions
                  "model": torch.Generator(device=device).manual_seed(cfg.seed + 1)}  # latents, prompts, actions
    env_kwargs = env_options(cfg)
    probe = envs.make_env(cfg.task, seed=cfg.seed, **env_kwargs)   # sizes and unit names for build()
    try:
        wm, agent, planner = build(cfg, probe)
    except ValueError as e:      # e.g. --prior_logits names that are not control units of this task
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    replay = Replay(cfg.replay_capacity)
    counters = {"env_steps": 0, "episodes": 0, "updates": 0, "updates_due": 0.0, "wall_s": 0.0,
                "next_log": 0, "next_eval": cfg.eval_every}
    if resume:
        try:
            counters = load_checkpoint(logdir / "checkpoint.pt", wm, agent, replay, generators)
        except (FileNotFoundError, RuntimeError) as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2)
        # lines written after the checkpoint describe frames that will now be collected again
        rows = [r for r in read_metrics(logdir / "metrics.jsonl") if r["env_steps"] <= counters["env_steps"]]
        (logdir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        print(f"resumed {logdir} at {counters['env_steps']} env frames, {counters['updates']} updates")
    logdir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, logdir / "config.json")

    # NOTE (not in the paper): the training env is seeded by (seed, episodes so far), so a resumed run
    # continues with fresh, reproducible episodes (a simulator state cannot be saved mid-episode).
    env = envs.make_env(cfg.task, seed=cfg.seed * 100_003 + counters["episodes"], **env_kwargs)
    acting = Acting(wm, planner, env.action_dim, device)
    metrics_file = open(logdir / "metrics.jsonl", "a")
    history, episode_returns, latest = [], [], None   # metrics since the last log line; the newest update
    calibration = []                                  # value calibration of the episodes since then
    safe = dict(counters)            # counters as of the last finished episode (what a checkpoint keeps)
    session_start, start_steps = time.time(), counters["env_steps"]
    start_wall = session_start - counters["wall_s"]     # wall_s counts over resumes
    last_ckpt, last_log = time.time(), (time.time(), counters["env_steps"])
    bar = tqdm(total=cfg.steps, initial=counters["env_steps"], unit="frame", dynamic_ncols=True,
               desc=f"{cfg.task} {cfg.planner}")

    def checkpoint():
        safe["wall_s"] = time.time() - start_wall
        save_checkpoint(logdir / "checkpoint.pt", wm, agent, replay, safe, generators)

    def log(extra=None):
        """One metrics.jsonl line: counters, speed, the mean of every metric since the last line."""
        nonlocal last_log
        now = time.time()
        row = {"step": counters["updates"], "env_steps": counters["env_steps"], "wall_s": now - start_wall,
               "fps": (counters["env_steps"] - last_log[1]) / max(now - last_log[0], 1e-9),
               "fps_run": (counters["env_steps"] - start_steps) / max(now - session_start, 1e-9),
               "episodes": counters["episodes"], "replay_steps": len(replay)}
        if history:
            row.update(mean_metrics(history))
            row["updates_per_s"] = len(history) / max(now - last_log[0], 1e-9)
        if episode_returns:
            row["episode_return"] = sum(episode_returns) / len(episode_returns)
        if calibration:
            row.update(mean_metrics(calibration))
        row.update(extra or {})
        metrics_file.write(json.dumps(row) + "\n")
        metrics_file.flush()
        history.clear(), episode_returns.clear(), calibration.clear()
        counters["next_log"] = counters["env_steps"] + cfg.log_every
        last_log = (now, counters["env_steps"])

    try:
        # prefill (line 1) is made of whole random episodes: the planner takes over at the first
        # episode that starts after `prefill` frames
        obs = env.reset()
        rec, use_planner = EpisodeRecorder(obs, env.action_dim), counters["env_steps"] >= cfg.prefill
        while counters["env_steps"] < cfg.steps:
            # ---- lines 20-33: act (random actions during prefill, line 1) ----
            value = None
            if use_planner:
                action, act_info = acting(obs, generators["model"])
                value = act_info["value"]
            else:
                action = torch.rand(env.action_dim, generator=generators["cpu"]) * 2 - 1
            obs, reward, done, info = env.step(action)
            rec.add(obs, action, reward, info["discount"], value)
            counters["env_steps"] += cfg.action_repeat
            bar.update(cfg.action_repeat)

            # ---- lines 3-17: train_ratio replayed steps per env frame ----
            # (windows may cross episodes, but the buffer must hold at least one window of T rows)
            if counters["env_steps"] > cfg.prefill and len(replay) >= cfg.batch_length:
                counters["updates_due"] += cfg.action_repeat * cfg.train_ratio / (cfg.batch_size * cfg.batch_length)
                while counters["updates_due"] >= 1:
                    latest = update(cfg, wm, agent, replay, generators, device)
                    history.append(latest)
                    counters["updates"] += 1
                    counters["updates_due"] -= 1
            if counters["env_steps"] >= counters["next_log"]:
                log()

            # ---- line 35: the finished episode goes into the replay buffer ----
            if done:
                replay.add_episode(rec.episode())
                counters["episodes"] += 1
                episode_returns.append(rec.ret)
                calib = rec.calibration(cfg.gamma)
                if calib:
                    calibration.append(calib)
                bar.set_postfix(ret=f"{rec.ret:.1f}", **({"wm": f"{latest['wm_loss']:.2f}",
                                "actor": f"{latest['actor_loss']:.2f}"} if latest else {}))
                obs = env.reset()
                rec, use_planner = EpisodeRecorder(obs, env.action_dim), counters["env_steps"] >= cfg.prefill
                acting.reset()
                if cfg.eval_episodes and counters["next_eval"] <= counters["env_steps"] < cfg.steps:
                    result = run_eval(cfg, wm, agent, generators["model"])
                    while counters["next_eval"] <= counters["env_steps"]:
                        counters["next_eval"] += cfg.eval_every
                    bar.write(f"[{counters['env_steps']} frames] eval return {result['eval_return_mean']:.1f}")
                    log(result)
                safe = dict(counters)
                if time.time() - last_ckpt > cfg.checkpoint_every_s:
                    checkpoint()
                    last_ckpt = time.time()
        # ---- the end: final evaluation with pictures, final checkpoint ----
        bar.close()
        safe = dict(counters)
        final = run_eval(cfg, wm, agent, generators["model"], record=True)
        trace = final.pop("trace")
        log(final)
        checkpoint()
        metrics_file.close()
        make_plots(logdir, probe.unit_names, trace)
        print(f"done: {counters['env_steps']} env frames, {counters['updates']} updates, "
              f"{time.time() - start_wall:.0f} s; eval return {final['eval_return_mean']:.1f}; outputs in {logdir}")
        return final
    except KeyboardInterrupt:
        bar.close()
        checkpoint()   # counters of the last finished episode: the unfinished one is collected again
        print(f"\ninterrupted: checkpoint written to {logdir / 'checkpoint.pt'} at {safe['env_steps']} env frames; "
              f"continue with: python train.py --resume {logdir}", file=sys.stderr)
        raise SystemExit(130)
    except NonFiniteLoss as e:
        bar.close()
        kept = logdir / "checkpoint.pt"
        where = f"the last good checkpoint {kept} is kept" if kept.is_file() else "no checkpoint had been written yet"
        print(f"\nstopping: {e} at {counters['env_steps']} env frames (update {counters['updates']}); {where}",
              file=sys.stderr)
        raise SystemExit(1)


# Evaluation episodes run on their own env, seeded apart from the training env's (seed * 100_003 + episode).
EVAL_SEED_OFFSET = 10_000


def run_eval(cfg, wm, agent, generator, record=False):
    """Evaluation episodes with the planner, on their own env (same seed every time: comparable)."""
    import envs
    from planner import make_planner
    env = envs.make_env(cfg.task, seed=cfg.seed + EVAL_SEED_OFFSET, **env_options(cfg))
    acting = Acting(wm, make_planner(cfg, wm, agent), env.action_dim, torch.device(cfg.device))
    try:
        returns, trace = evaluate(env, acting, max(cfg.eval_episodes, 1), generator, record=record)
    finally:
        env.close()  # frees the simulator and its rendering contexts
    out = {"eval_return_mean": statistics.fmean(returns), "eval_return_std": statistics.pstdev(returns),
           "eval_returns": returns}
    successes = trace.pop("success")
    if successes:  # tasks that report success (MyoSuite): the share of episodes that ended solved
        out["eval_success_rate"] = statistics.fmean(successes)
    if record:
        out["trace"] = trace
    return out


def eval_saved_run(cfg, run_dir):
    """`python train.py --eval DIR`: evaluate DIR's checkpoint, redraw its plots, write eval.json."""
    import envs
    env = envs.make_env(cfg.task, seed=cfg.seed, **env_options(cfg))
    wm, agent, _ = build(cfg, env)
    try:
        load_checkpoint(Path(run_dir) / "checkpoint.pt", wm, agent, Replay(cfg.replay_capacity),
                        {"cpu": torch.Generator(), "model": torch.Generator(device=cfg.device)})
    except (FileNotFoundError, RuntimeError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    generator = torch.Generator(device=cfg.device).manual_seed(cfg.seed + 2)
    result = run_eval(cfg, wm, agent, generator, record=True)
    make_plots(run_dir, env.unit_names, result.pop("trace"))
    (Path(run_dir) / "eval.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"eval return {result['eval_return_mean']:.1f} +- {result['eval_return_std']:.1f} "
          f"over {len(result['eval_returns'])} episodes; plots and video in {run_dir}")
    return result


def main(argv=None):
    cfg, args = parse_args(argv)
    if args.eval:
        return eval_saved_run(cfg, args.eval)
    if args.resume and not (Path(args.resume) / "checkpoint.pt").is_file():
        print(f"error: no checkpoint.pt in {args.resume}: nothing to resume", file=sys.stderr)
        raise SystemExit(2)
    return train(cfg, resume=bool(args.resume))


if __name__ == "__main__":
    main()
