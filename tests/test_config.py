"""Tests for train.py's Config, presets and command line (parse_args / validate / save / load)."""

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import config
import train
from config import PRESETS, Config, load_config, parse_prior_logits, save_config
from train import parse_args

REPO = Path(__file__).resolve().parents[1]


def parse_exit(argv, capsys):
    """Parse argv expecting a parser.error; return the stderr message."""
    with pytest.raises(SystemExit) as e:
        parse_args(argv)
    assert e.value.code == 2
    return capsys.readouterr().err


# ---- defaults and presets -------------------------------------------------------------------

def test_defaults_are_tiny_preset():
    assert PRESETS["tiny"] == {}
    assert Config() == Config(**PRESETS["tiny"])
    cfg, args = parse_args([])
    cfg_tiny, _ = parse_args(["--config", "tiny"])
    # logdir is filled in with the date-time, so compare everything else.
    assert dataclasses.replace(cfg, logdir="") == Config()
    assert dataclasses.replace(cfg_tiny, logdir="") == Config()
    assert re.fullmatch(r"runs/humanoid_walk/\d{8}-\d{6}", Path(cfg.logdir).as_posix())
    assert args.resume is None and args.eval is None
    # a few tiny values the brief fixes
    assert (cfg.steps, cfg.prefill, cfg.train_ratio, cfg.deter, cfg.n_c, cfg.n_p) == (20_000, 2_500, 64.0, 128, 4, 64)
    # twice the updates per frame at the old imagination per frame, L_div and L_cst divided by S (NOTE in config.py)
    assert (cfg.imag_starts, cfg.div_cst_retnorm) == (64, True)
    # the tiny preset's rates and discount (NOTE in config.py), not DreamerV3's
    assert (cfg.wm_lr, cfg.actor_lr, cfg.critic_lr, cfg.gamma) == (1e-3, 3e-4, 3e-4, 0.99)
    assert cfg.div_cst_norm == "mean"


def test_tiny_departs_from_line_14_and_eq_3_and_the_paper_preset_keeps_them():
    """The tiny preset resamples the kept candidate's action, detaches L_div's std, divides L_div, L_cst
    by the return scale, gates them until the returns spread and collects with the policy (the NOTEs in config.py);
    the paper preset keeps Algorithm 1 lines 14 and 18, Eq. 3 and Eq. 5 as printed."""
    tiny, _ = parse_args([])
    paper, _ = parse_args(["--config", "paper"])
    assert (tiny.candidate_action, tiny.div_std, tiny.div_cst_retnorm, tiny.collect) == ("resample", "detach", True, "policy")
    assert (paper.candidate_action, paper.div_std, paper.div_cst_retnorm, paper.collect) == ("keep", "grad", False, "planner")
    assert tiny.div_cst_gate and not paper.div_cst_gate


def test_paper_preset():
    cfg, _ = parse_args(["--config", "paper"])
    expected = dict(steps=8_000_000, prefill=5_000, obs="pixels", train_ratio=256.0, batch_size=16,
                    batch_length=64, deter=512, hidden=512, stoch_groups=32, stoch_classes=32, mlp_layers=2,
                    cnn_depth=32, replay_capacity=1_000_000, eval_every=100_000,
                    eval_episodes=10, log_every=10_000)
    assert {k: getattr(cfg, k) for k in expected} == expected
    assert set(PRESETS["paper"]) <= {f.name for f in dataclasses.fields(Config)}
    assert cfg.n_c == Config().n_c  # fields the preset does not name keep the defaults


def test_tiny_pixels_preset_is_the_tiny_preset_from_64_x_64_frames():
    """--config tiny_pixels: the tiny preset with 64 x 64 pixels, CNN depth 8 and half the train ratio, for 100K
    frames (the NOTE at PRESETS); every other field is the tiny preset's, and a flag still overrides it."""
    cfg, _ = parse_args(["--config", "tiny_pixels"])
    assert (cfg.obs, cfg.size, cfg.cnn_depth, cfg.train_ratio, cfg.steps) == ("pixels", 64, 8, 32.0, 100_000)
    changed = {f.name for f in dataclasses.fields(Config) if getattr(cfg, f.name) != getattr(Config(), f.name)}
    assert changed == {"obs", "cnn_depth", "train_ratio", "steps", "logdir"}   # size: 64 is the default
    cfg, _ = parse_args(["--config", "tiny_pixels", "--size", "32", "--logdir", "x"])
    assert (cfg.size, cfg.obs) == (32, "pixels")


def test_paper_preset_is_the_letter_of_the_paper_and_dreamerv3():
    """Every field of the paper preset that the paper (or DreamerV3, where the paper defers to it) gives a
    value for has that value."""
    cfg, _ = parse_args(["--config", "paper"])
    expected = {
        "candidate_action": "keep",    # Algorithm 1 line 14: s_{t+1} is the chosen candidate's next state
        "div_std": "grad",             # Eq. 3: the KL's std is differentiated like its mean
        "div_cst_norm": "sum",         # Eq. 3-4: sums over dims and (n, k) pairs
        "div_cst_retnorm": False,      # Eq. 5: L_div + L_cst - V^lambda, L_div and L_cst not divided by S
        "div_cst_gate": False,         # Eq. 5: L_div, L_cst always on, no gate
        "div_scale": 1.0,              # Eq. 5: L_div weighs 1
        "cst_scale": 1.0,              # Eq. 5: L_cst weighs 1
        "collect": "planner",          # Algorithm 1 line 18: SMC planning acts in the environment
        "imag_starts": 0,              # Algorithm 1 line 8: o_1 ~ B, so every replayed state may start imagination
        "planner": "smc",              # Section 3.4, Algorithm 1 lines 20-32, Eq. 6
        "smc_loglik": False,           # Section 4.5: no policy log-likelihood in the SMC weights
        "preference": "on",            # Eq. 2: the hierarchical policy pi_phi1, pi_phi2
        "prompt_sampler": "bernoulli", # Eq. 2: u ~ d independent Bernoulli distributions
        "wm_lr": 1e-4,                 # DreamerV3: world-model learning rate
        "wm_eps": 1e-8,                # DreamerV3: world-model Adam epsilon
        "wm_clip": 1000.0,             # DreamerV3: world-model gradient-norm clip
        "actor_lr": 3e-5,              # DreamerV3: actor learning rate
        "critic_lr": 3e-5,             # DreamerV3: critic learning rate
        "ac_eps": 1e-5,                # DreamerV3: actor and critic Adam epsilon
        "ac_clip": 100.0,              # DreamerV3: actor and critic gradient-norm clip
        "gamma": 1 - 1 / 333,          # DreamerV3: horizon 333
        "lam": 0.95,                   # DreamerV3: lambda of the lambda-returns
        "eta": 3e-4,                   # DreamerV3: entropy scale (Eq. 5's eta)
        "free_nats": 1.0,              # DreamerV3: free bits
        "pred_scale": 1.0,             # DreamerV3: beta_pred
        "dyn_scale": 0.5,              # DreamerV3: beta_dyn
        "rep_scale": 0.1,              # DreamerV3: beta_rep
        "unimix": 0.01,                # DreamerV3: 1% uniform mixture on the categoricals
        "slow_critic_rate": 0.02,      # DreamerV3: slow critic EMA decay 0.98
        "slow_critic_scale": 1.0,      # DreamerV3: slow critic regulariser weight
        "retnorm_decay": 0.99,         # DreamerV3: return percentile EMA decay
        "action_repeat": 2,            # DreamerV3: DMC action repeat
        "train_ratio": 256.0,          # DreamerV3: 512 replayed steps per policy step = 256 per frame at repeat 2
    }
    assert {k: getattr(cfg, k) for k in expected} == expected


def test_flag_overrides_preset_in_any_order():
    for argv in (["--config", "paper", "--deter", "64", "--steps", "1000", "--prefill", "0"],
                 ["--deter", "64", "--steps", "1000", "--prefill", "0", "--config", "paper"]):
        cfg, _ = parse_args(argv)
        assert cfg.deter == 64 and cfg.steps == 1000 and cfg.prefill == 0
        assert cfg.hidden == 512 and cfg.obs == "pixels"  # still the preset's


@pytest.mark.parametrize("text,value", [("true", True), ("True", True), ("1", True), ("yes", True), ("YES", True),
                                        ("false", False), ("FALSE", False), ("0", False), ("no", False)])
def test_bool_flags(text, value):
    cfg, _ = parse_args(["--smc_loglik", text, "--div_cst_gate", text])   # defaults False and True
    assert cfg.smc_loglik is value and cfg.div_cst_gate is value


def test_bad_bool_exits_2(capsys):
    err = parse_exit(["--smc_loglik", "maybe"], capsys)
    assert "--smc_loglik" in err and "maybe" in err


def test_every_field_is_a_flag(tmp_path):
    """Give every Config field a non-default value on the command line; each must land in the Config."""
    strings = dict(task="walker_walk", obs="pixels", units="joint", device="cpu", logdir=str(tmp_path / "x"),
                   preference="off", prompt_sampler="gumbel_topk", prior_logits="right_hip_y=2", planner="mppi",
                   div_cst_norm="sum", candidate_action="keep", div_std="grad", collect="planner")
    argv, want = [], {}
    for f in dataclasses.fields(Config):
        if f.type is bool:
            v = not f.default
            argv += [f"--{f.name}", str(v).lower()]
        elif f.type is int:
            # preference=off requires n_c=1, and pixels a size the CNN takes
            v = 1 if f.name == "n_c" else 32 if f.name == "size" else f.default + 1
            argv += [f"--{f.name}", str(v)]
        elif f.type is float:
            v = f.default / 2
            argv += [f"--{f.name}", repr(v)]
        else:
            v = strings[f.name]
            argv += [f"--{f.name}", v]
        want[f.name] = v
    assert set(want) == {f.name for f in dataclasses.fields(Config)}
    # every one of them differs from its default (but the device: cuda is not there to ask for in the tests)
    assert [f.name for f in dataclasses.fields(Config) if want[f.name] == f.default] == ["device"]
    cfg, _ = parse_args(argv)
    assert dataclasses.asdict(cfg) == want


def test_help_lists_every_field(capsys):
    with pytest.raises(SystemExit) as e:
        parse_args(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for f in dataclasses.fields(Config):
        assert f"--{f.name}" in out
    for f in dataclasses.fields(Config):
        assert f.metadata["help"], f"field {f.name} has no help string"


def test_help_mentions_no_removed_flag(capsys):
    """`python train.py --help` names none of the removed experiment flags, nor the old --prompt or div_std unit."""
    with pytest.raises(SystemExit) as e:
        parse_args(["--help"])
    assert e.value.code == 0
    out = " ".join(capsys.readouterr().out.split())                 # argparse wraps lines: undo it
    assert "--prompt_sampler" in out and "--div_std" in out        # the help was captured
    for name in config.REMOVED:
        assert name not in out, name
    assert not re.search(r"--prompt(?!_sampler)\b", out)            # renamed to --prompt_sampler
    assert "| unit" not in out and "unit (std 1" not in out        # div_std's removed value


# ---- errors ---------------------------------------------------------------------------------

def test_unknown_flag_exits_2(capsys):
    err = parse_exit(["--bogus", "1"], capsys)
    assert "--bogus" in err


@pytest.mark.parametrize("argv,needle", [
    (["--steps", "-1"], "--steps"),
    (["--steps", "abc"], "--steps"),
    (["--gamma", "1.5"], "--gamma"),
    (["--lam", "-0.1"], "--lam"),
    (["--topk_frac", "0"], "--topk_frac"),
    (["--planner", "foo"], "--planner"),
    (["--prompt_sampler", "x"], "--prompt_sampler"),
    (["--div_std", "unit"], "--div_std"),
    (["--obs", "rgb"], "--obs"),
    (["--device", "gpu"], "--device"),
    (["--horizon", "0"], "--horizon"),
    (["--n_p", "0"], "--n_p"),
    (["--train_ratio", "-1"], "--train_ratio"),
    (["--replay_capacity", "10"], "--replay_capacity"),
    (["--prefill", "-5"], "--prefill"),
    (["--prior_logits", "right_hip_y"], "--prior_logits"),
    (["--prior_logits", "right_hip_y=two"], "--prior_logits"),
    (["--prior_logits", "a=1,,b=2"], "--prior_logits"),
    (["--mppi_policy_samples", "512"], "--mppi_policy_samples"),
    (["--mppi_elites", "513"], "--mppi_elites"),
])
def test_bad_value_exits_2_naming_the_field(argv, needle, capsys):
    err = parse_exit(argv, capsys)
    assert needle in err
    assert argv[1] in err  # the offending value is echoed


@pytest.mark.parametrize("argv", [["--prompt", "gumbel_topk"], ["--shared_noise", "true"], ["--smc_temp", "2"]])
def test_a_renamed_or_removed_flag_is_an_error_not_a_prefix(argv, capsys):
    """`--prompt` was renamed `--prompt_sampler`, the others were removed: argparse must not expand a prefix or
    accept them silently, but exit 2 naming the flag."""
    err = parse_exit(argv, capsys)
    assert "unrecognized arguments" in err and argv[0] in err


def test_all_problems_reported_at_once(capsys):
    err = parse_exit(["--steps", "-1", "--gamma", "2", "--planner", "foo"], capsys)
    assert "--steps" in err and "--gamma" in err and "--planner" in err


def test_unknown_task_hints_close_match(capsys):
    err = parse_exit(["--task", "humanoid_wlak"], capsys)
    assert "humanoid_wlak" in err and "did you mean" in err and "humanoid_walk" in err


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message when CUDA is missing")
def test_cuda_without_cuda_exits_2(capsys):
    err = parse_exit(["--device", "cuda"], capsys)
    assert "CUDA is not available" in err


def test_validate_raises_value_error():
    with pytest.raises(ValueError, match="--gamma"):
        config.validate(Config(gamma=0.0), check_task=train.task_error)
    with pytest.raises(ValueError, match="humanoid_wlak"):
        config.validate(Config(task="humanoid_wlak"), check_task=train.task_error)
    config.validate(Config(), check_task=train.task_error)  # the defaults are valid


def test_parse_prior_logits():
    assert parse_prior_logits("") == {}
    assert parse_prior_logits("right_hip_y=2, left_hip_y=-1.5") == {"right_hip_y": 2.0, "left_hip_y": -1.5}
    for bad in ("a", "=1", "a=", "a=1,a=2", "a=nan", "a=1,", "a b=1"):
        with pytest.raises(ValueError):
            parse_prior_logits(bad)


def test_preference_off_forces_one_candidate(capsys):
    cfg, _ = parse_args(["--preference", "off"])
    assert cfg.n_c == 1
    cfg, _ = parse_args(["--preference", "off", "--n_c", "8"])
    assert cfg.n_c == 1
    assert "n_c" in capsys.readouterr().err  # the user is told their flag was overridden
    cfg, _ = parse_args(["--n_c", "8"])
    assert cfg.n_c == 8


# ---- config.json ----------------------------------------------------------------------------

def test_config_json_round_trip(tmp_path):
    cfg, _ = parse_args(["--config", "paper", "--prior_logits", "a=1", "--smc_loglik", "yes"])
    path = tmp_path / "config.json"
    save_config(cfg, path)
    text = path.read_text()
    d = json.loads(text)
    assert list(d) == sorted(d) and text.startswith('{\n  "')  # sorted keys, indent 2
    assert load_config(path) == cfg
    assert type(load_config(path).train_ratio) is float


def test_load_config_rejects_unknown_keys_and_bad_types(tmp_path):
    path = tmp_path / "config.json"
    path.write_text(json.dumps({**dataclasses.asdict(Config()), "warp_drive": 9}))
    with pytest.raises(ValueError, match="warp_drive"):
        load_config(path)
    path.write_text(json.dumps({"steps": "many"}))
    with pytest.raises(ValueError, match="steps"):
        load_config(path)
    path.write_text(json.dumps({"gamma": 1}))  # an int for a float field is fine
    assert load_config(path).gamma == 1.0


def test_load_config_of_a_run_made_before_a_flag_was_removed(tmp_path):
    """A removed experiment flag in an old config.json: at the value whose code stayed (config.REMOVED) the run
    loads as today's defaults; at any other it is a ValueError that names the flag, its value and where to look."""
    path = tmp_path / "config.json"
    for name, kept in config.REMOVED.items():
        assert name not in {f.name for f in dataclasses.fields(Config)}, name
        path.write_text(json.dumps({**dataclasses.asdict(Config(steps=1234)), name: kept}))
        assert load_config(path) == Config(steps=1234)
    path.write_text(json.dumps({**dataclasses.asdict(Config()), "action_clip_grad": "clip"}))
    with pytest.raises(ValueError, match="action_clip_grad='clip'.*removed.*git log -S action_clip_grad"):
        load_config(path)


def test_resume_uses_saved_config_then_flags(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    save_config(Config(deter=256, steps=30_000, logdir="elsewhere"), run / "config.json")
    cfg, args = parse_args(["--resume", str(run), "--steps", "50000"])
    assert args.resume == str(run) and args.eval is None
    assert cfg.deter == 256 and cfg.steps == 50_000 and cfg.logdir == str(run)
    cfg, args = parse_args(["--eval", str(run)])
    assert args.eval == str(run) and cfg.deter == 256
    assert "config.json" in parse_exit(["--resume", str(tmp_path / "nope")], capsys)
    assert "--config" in parse_exit(["--resume", str(run), "--config", "paper"], capsys)
    parse_exit(["--resume", str(run), "--eval", str(run)], capsys)


# ---- the script -----------------------------------------------------------------------------

def test_script_bad_flag_exits_2_and_creates_nothing(tmp_path):
    logdir = tmp_path / "run"
    p = subprocess.run([sys.executable, "train.py", "--steps", "-1", "--logdir", str(logdir)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "--steps" in p.stderr
    assert not logdir.exists()


def test_short_budget_caps_the_preset_prefill(capsys):
    cfg, _ = parse_args(["--steps", "2000"])            # tiny prefill is 2,500 > the whole budget
    assert cfg.prefill == 1000 and "prefill capped at 1000" in capsys.readouterr().err
    cfg, _ = parse_args(["--steps", "2000", "--prefill", "1500"])  # an explicit choice is kept
    assert cfg.prefill == 1500
    with pytest.raises(SystemExit):
        parse_args(["--steps", "2000", "--prefill", "2500"])  # and still checked
    assert parse_args(["--steps", "50000"])[0].prefill == 2500  # long budgets keep the preset's


def test_myo_task_without_myosuite_is_a_config_error(monkeypatch, capsys):
    import envs
    monkeypatch.setattr(envs, "myosuite_available", lambda: False)
    with pytest.raises(SystemExit) as err:
        parse_args(["--task", "myo_pose_hard"])
    assert err.value.code == 2 and "pip install -r requirements-myosuite.txt" in capsys.readouterr().err
