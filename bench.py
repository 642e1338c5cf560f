"""Benchmarks that print their figures. Never run by the test suite.

    python bench.py planning      # latency per planning call: smc, cem, mppi, policy; horizons 1..16 (Fig. 12)
    python bench.py throughput    # ms (and GFLOP) per world-model / actor-critic update, tiny and paper sizes; env frames/s
    python bench.py learn --tasks cartpole_balance --variants focus dreamer --seeds 0 1 2 --steps 50000
                                  # runs train.py for every (task, variant, seed), then tabulates and plots
    python bench.py targets       # the results' headline table from the committed run logs: returns,
                                  # FOCUS / flat ratios with their standard errors
    python bench.py random --tasks cartpole_balance humanoid_stand
                                  # return of uniform random actions on the evaluation seed (a baseline)
    python bench.py probe runs/a runs/b
                                  # trained runs: the policy's std per imagination step, and the gradient
                                  # of each actor-loss term on the std at the real states
    python bench.py wmfit runs/a --updates 3000 --set wm_lr=1e-3
                                  # a fresh world model fitted on run a's replay: how many updates it takes
                                  # to predict the reward (held-out episodes)
    python bench.py acfit runs/a --sets flat defaults --seeds 0 1 --updates 1500
                                  # fresh actor-critics trained on run a's frozen world model and replay,
                                  # then evaluated: is a run held back by its learner or by its data?
    python bench.py planeval runs/a runs/b --planners smc policy --episodes 20
                                  # trained runs' checkpoints acting with each planner on the same episodes
    python bench.py smcrank runs/a --states 100
                                  # SMC's particles executed in the real env: does log w rank them right?
    python bench.py noreward --task finger_spin --sets focus_tr64_retnorm_s64 focus_tr64_retnorm_s64_no_div_cst
                                  # actor-critic updates where every reward and value is 0 (no reward found
                                  # yet): what the actor's own terms do to the policy's mean, std and prompts

Each command prints a table and, as its LAST line, one JSON object with the headline figures.
The models are untrained (except in probe, wmfit, acfit, planeval and smcrank): the cost of a planning call or an update does not depend on the weights.
In noreward the untrained world model is the point: its zero-initialised reward and critic heads predict 0.
"""
import argparse
import dataclasses
import json
import math
import shlex
import statistics
import sys
import time

import torch

import envs
from focus import Focus
from planner import make_planner, smc_log_weights
from config import PRESETS, Config
from replay import Replay
from train import EVAL_SEED_OFFSET, update
from world_model import WorldModel, gumbel_noise


def build(cfg, obs_shape, action_dim, device="cpu"):
    wm = WorldModel(obs_shape, action_dim, cfg).to(device)
    agent = Focus(wm.rssm.feat_dim, action_dim, [[i] for i in range(action_dim)], cfg).to(device)
    return wm, agent


def posterior_states(wm, batch, generator):
    """The filter's posterior states s_t of a replayed [B, T] batch, without gradients: what a world-model
    update hands to the actor-critic update as its start states, for the commands below that only read them."""
    with torch.no_grad():
        post, _ = wm.rssm.observe(wm.embed(batch["obs"]), batch["action"], batch["is_first"], generator=generator)
    return post


def median_ms(fn, calls, warmup=3):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t))
    return statistics.median(times)


# ----------------------------------------------------------------------------------------------
# planning: the Fig. 12 analogue
# ----------------------------------------------------------------------------------------------

def bench_planning(args):
    cfg = Config(device=args.device)
    torch.manual_seed(0)
    wm, agent = build(cfg, (67,), 21, args.device)           # humanoid: 67 state dims, 21 action dims
    state = wm.rssm.initial(1)
    gen = torch.Generator(device=args.device).manual_seed(0)

    def latency(planner, **changes):
        c = dataclasses.replace(cfg, planner=planner, **changes)
        p = make_planner(c, wm, agent)
        return median_ms(lambda: p.act(state, gen), args.calls)

    horizons = [1, 2, 4, 8, 16]
    print(f"median ms per planning call, tiny config, humanoid (21 action dims), {args.calls} calls, "
          f"device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"{'horizon':>8} {'smc':>9} {'cem':>9} {'mppi':>9}")
    for L in horizons:
        row = (latency("smc", plan_horizon=L), latency("cem", plan_horizon=L), latency("mppi", mppi_horizon=L))
        print(f"{L:>8} " + " ".join(f"{x:9.2f}" for x in row))
    # at each planner's default horizon: SMC L = plan_horizon, CEM the same, MPPI TD-MPC2's 3
    out = {"smc_ms": latency("smc"), "mppi_ms": latency("mppi"), "cem_ms": latency("cem"),
           "policy_ms": latency("policy")}
    out["mppi_over_smc"] = out["mppi_ms"] / out["smc_ms"]
    print(f"defaults: smc N_p={cfg.n_p} L={cfg.plan_horizon}; cem {cfg.cem_iters}x{cfg.cem_samples} L={cfg.plan_horizon}; "
          f"mppi {cfg.mppi_iters}(+2)x{cfg.mppi_samples} L={cfg.mppi_horizon}")
    print(json.dumps({k: round(v, 3) for k, v in out.items()}))


# ----------------------------------------------------------------------------------------------
# throughput: updates and environment frames
# ----------------------------------------------------------------------------------------------

def fake_replay(obs_shape, action_dim, episodes=2, length=500):
    replay = Replay(10 ** 6)
    for _ in range(episodes):
        obs = (torch.randint(0, 256, (length + 1, *obs_shape), dtype=torch.uint8) if len(obs_shape) == 3
               else torch.randn(length + 1, *obs_shape))
        replay.add_episode({"obs": obs, "action": torch.rand(length + 1, action_dim) * 2 - 1,
                            "reward": torch.rand(length + 1), "is_first": torch.arange(length + 1) == 0,
                            "cont": torch.ones(length + 1)})
    return replay


# The fixed-size case of `bench.py throughput`: it does not move when the presets change, so that
# figures measured at different commits can be compared.
FIXED = dict(deter=128, hidden=128, stoch_groups=8, stoch_classes=8, mlp_layers=1, batch_size=16,
             batch_length=32, imag_starts=0, n_c=4, horizon=15, obs="state")


def gflop_per_update(cfg, device="cpu"):
    """GFLOP of matrix multiplies (forward and backward) in one world-model and one actor-critic update.

    Counted by torch.utils.flop_counter on an eager copy at cfg's size: the work an update has to do,
    whatever the machine and its threads. This count divided by the time per update is the rate the
    update runs at; when that rate stays the same, an update is only faster if it does less of this work.
    """
    from torch.utils.flop_counter import FlopCounterMode
    cfg = dataclasses.replace(cfg, compile=False)   # the same work; no compile time spent on a count
    torch.manual_seed(0)
    wm, agent = build(cfg, (67,), 21, device)
    batch = fake_replay((67,), 21).sample(cfg.batch_size, cfg.batch_length, torch.Generator().manual_seed(0))
    batch = {k: v.to(device) for k, v in batch.items()}
    with FlopCounterMode(display=False) as wm_count:
        post, _ = wm.update(batch)
    with FlopCounterMode(display=False) as ac_count:
        agent.update(wm, post, torch.Generator(device=device).manual_seed(0), replay=batch, rewarded=True)
    return wm_count.get_total_flops() / 1e9, ac_count.get_total_flops() / 1e9


def bench_fixed(args, out):
    """ms per world-model and actor-critic update, FOCUS and flat, their GFLOP, and ms per SMC acting step."""
    print(f"fixed size: deter 128, hidden 128, 8x8 latents, B x T 16 x 32, all 512 starts, H 15, "
          f"humanoid 67 obs / 21 action dims; device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"{'variant':>8} {'N_c':>4} {'ms wm':>8} {'ms ac':>8} {'ms act (smc)':>13} {'GFLOP wm':>9} {'GFLOP ac':>9} "
          f"{'GFLOP/s ac':>11}")
    for variant, changes in (("focus", {}), ("flat", {"preference": "off", "n_c": 1})):
        cfg = Config(**{**FIXED, **changes, "device": args.device, "compile": args.compile})
        torch.manual_seed(0)
        wm, agent = build(cfg, (67,), 21, args.device)
        replay = fake_replay((67,), 21)
        gens = {"cpu": torch.Generator().manual_seed(0), "model": torch.Generator(device=args.device).manual_seed(0)}
        ms = [update(cfg, wm, agent, replay, gens, torch.device(args.device)) for _ in range(args.updates + 1)]
        if args.compile:   # the first update compiles the world-model loss (forward and backward)
            print(f"{variant:>8}: first update (compiles the world-model loss) {ms[0]['ms_wm_update'] / 1000:.1f} s")
            out[f"fixed_{variant}_s_compile"] = round(ms[0]["ms_wm_update"] / 1000, 1)
        ms = ms[1:]
        wm_ms = statistics.median(m["ms_wm_update"] for m in ms)
        ac_ms = statistics.median(m["ms_ac_update"] for m in ms)
        from train import Acting
        acting = Acting(wm, make_planner(cfg, wm, agent), 21, torch.device(args.device))
        obs, gen = torch.randn(67), torch.Generator(device=args.device).manual_seed(0)
        act_ms = median_ms(lambda: acting(obs, gen), 50)
        wm_gflop, ac_gflop = gflop_per_update(cfg, args.device)
        print(f"{variant:>8} {cfg.n_c:>4} {wm_ms:8.1f} {ac_ms:8.1f} {act_ms:13.2f} {wm_gflop:9.2f} {ac_gflop:9.2f} "
              f"{1000 * ac_gflop / ac_ms:11.1f}")
        out.update({f"fixed_{variant}_ms_wm_update": round(wm_ms, 2), f"fixed_{variant}_ms_ac_update": round(ac_ms, 2),
                    f"fixed_{variant}_ms_smc_act": round(act_ms, 3), f"fixed_{variant}_gflop_wm_update": round(wm_gflop, 2),
                    f"fixed_{variant}_gflop_ac_update": round(ac_gflop, 2)})


def bench_throughput(args):
    out = {"compile": args.compile}
    bench_fixed(args, out)
    print(f"device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"{'size':>6} {'obs':>7} {'B x T':>7} {'starts':>7} {'N_c':>4} {'ms wm':>8} {'ms ac':>8} {'updates/s':>10}")
    for name in args.sizes:
        cfg = Config(**{**PRESETS[name], "device": args.device, "compile": args.compile})
        obs_shape = (3, 64, 64) if cfg.obs == "pixels" else (67,)
        torch.manual_seed(0)
        wm, agent = build(cfg, obs_shape, 21, args.device)
        replay = fake_replay(obs_shape, 21)
        gens = {"cpu": torch.Generator().manual_seed(0), "model": torch.Generator(device=args.device).manual_seed(0)}
        calls = args.updates if name == "tiny" else max(2, args.updates // 10)
        ms = [update(cfg, wm, agent, replay, gens, torch.device(args.device)) for _ in range(calls + 1)][1:]
        wm_ms = statistics.median(m["ms_wm_update"] for m in ms)
        ac_ms = statistics.median(m["ms_ac_update"] for m in ms)
        starts = cfg.imag_starts or cfg.batch_size * cfg.batch_length
        print(f"{name:>6} {cfg.obs:>7} {cfg.batch_size:>3}x{cfg.batch_length:<3} {starts:>7} {cfg.n_c:>4} "
              f"{wm_ms:8.1f} {ac_ms:8.1f} {1000 / (wm_ms + ac_ms):10.2f}")
        out[f"{name}_ms_wm_update"], out[f"{name}_ms_ac_update"] = round(wm_ms, 2), round(ac_ms, 2)

    # environment frames per second: random actions, and acting through the SMC planner (tiny)
    env = envs.make_env("humanoid_walk")
    env.reset()
    t, frames, done = time.perf_counter(), 0, False
    while not done:
        _, _, done, _ = env.step(torch.rand(env.action_dim) * 2 - 1)
        frames += env.action_repeat
    out["humanoid_random_fps"] = round(frames / (time.perf_counter() - t), 1)
    cfg = Config(device=args.device)
    wm, agent = build(cfg, (67,), 21, args.device)
    from train import Acting
    acting = Acting(wm, make_planner(cfg, wm, agent), 21, torch.device(args.device))
    gen = torch.Generator(device=args.device).manual_seed(0)
    obs, t, frames = env.reset(), time.perf_counter(), 0
    for _ in range(100):
        obs, _, _, _ = env.step(acting(obs, gen)[0])
        frames += env.action_repeat
    out["humanoid_smc_acting_fps"] = round(frames / (time.perf_counter() - t), 1)
    print(f"humanoid_walk env frames/s: random actions {out['humanoid_random_fps']}, "
          f"acting with SMC (tiny, no updates) {out['humanoid_smc_acting_fps']}")
    print(json.dumps(out))


# ----------------------------------------------------------------------------------------------
# learn: train.py over tasks x variants x seeds, then a results table and curves
# ----------------------------------------------------------------------------------------------

# The variants of the paper's comparisons (Fig. 5a ablations; DreamerV3 run by the same code).
VARIANTS = {
    "focus": [],
    "dreamer": ["--preference", "off"],               # no preference policy: DreamerV3's actor + SMC
    "no_div_cst": ["--div_scale", "0", "--cst_scale", "0"],
    "no_planning": ["--planner", "policy"],
}


# Evaluation settings of the learning runs (flags of `bench.py learn`; the table names them where they differ).
LEARN_DEFAULTS = {"eval_every": 10_000, "eval_episodes": 3}


def run_dir(args, task, variant, seed):
    from pathlib import Path
    return Path(args.runs) / f"{task}-{variant}-s{seed}"


def bench_learn(args):
    from pathlib import Path
    from train import read_metrics
    import plots
    cmds = []
    for task in args.tasks:
        for variant in args.variants:
            for seed in args.seeds:
                d = run_dir(args, task, variant, seed)
                rows = read_metrics(d / "metrics.jsonl")
                done = any(r.get("env_steps", 0) >= args.steps and "eval_return_mean" in r for r in rows)
                if done or args.collect_only:
                    continue
                # an interrupted run continues from its checkpoint; a new one starts
                cmd = ([sys.executable, "train.py", "--resume", str(d), "--steps", str(args.steps)]
                       if (d / "checkpoint.pt").is_file() else
                       [sys.executable, "train.py", "--task", task, "--seed", str(seed), "--steps", str(args.steps),
                        "--logdir", str(d), "--eval_every", str(args.eval_every), "--eval_episodes",
                        str(args.eval_episodes), *VARIANTS[variant]])
                cmds.append((cmd, str(d) + ".log"))
    run_parallel(cmds, args.jobs)

    # ---- collect: final evaluation per run, mean +- std over seeds, one curve per variant ----
    out = Path(args.results)
    out.mkdir(parents=True, exist_ok=True)
    table = ["| task | variant | env frames | eval return (mean +- std over seeds) | seeds | wall time per run | command |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    summary = {}
    for task in args.tasks:
        series, bands = {}, {}
        for variant in args.variants:
            finals, walls, curves, found = [], [], [], []
            for seed in args.seeds:
                rows = [r for r in read_metrics(run_dir(args, task, variant, seed) / "metrics.jsonl")
                        if "eval_return_mean" in r]
                if rows and rows[-1]["env_steps"] >= args.steps:  # finished runs only, not ones still going
                    finals.append(rows[-1]["eval_return_mean"])
                    walls.append(rows[-1]["wall_s"])
                    curves.append({r["env_steps"]: r["eval_return_mean"] for r in rows})
                    found.append(seed)
            if not finals:
                continue
            mean, std = statistics.fmean(finals), statistics.pstdev(finals)
            frames = max(max(c) for c in curves)
            summary[f"{task}/{variant}"] = {"mean": round(mean, 1), "std": round(std, 1), "seeds": len(finals)}
            seeds = " ".join(str(s) for s in found)
            cmd = f"python bench.py learn --tasks {task} --variants {variant} --seeds {seeds} --steps {args.steps}"
            for flag in ("eval_every", "eval_episodes"):  # name them where they differ from the defaults
                if getattr(args, flag) != LEARN_DEFAULTS[flag]:
                    cmd += f" --{flag} {getattr(args, flag)}"
            spread = f"{mean:.1f} +- {std:.1f}" if len(finals) > 1 else f"{mean:.1f} (one seed: no spread)"
            table.append(f"| {task} | {variant} | {frames} | {spread} | {len(finals)} | "
                         f"{sum(walls) / len(walls) / 60:.1f} min | `{cmd}` |")
            xs = sorted(set.intersection(*[set(c) for c in curves]))
            ys = [[c[x] for c in curves] for x in xs]
            m = [statistics.fmean(y) for y in ys]
            s = [statistics.pstdev(y) for y in ys]
            series[variant] = (xs, m)
            bands[variant] = (xs, [a - b for a, b in zip(m, s)], [a + b for a, b in zip(m, s)])
        if series:
            plots.line_plot(series, f"{task}: evaluation return (mean +- std over seeds)", "env frames",
                            "return", out / f"{task}.png", bands=bands)
    (out / "table.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))
    print(json.dumps(summary))


# ----------------------------------------------------------------------------------------------
# sweep: flag sets x tasks x seeds, for choosing the tiny preset's defaults
# ----------------------------------------------------------------------------------------------

# Named flag sets on top of the current defaults. `python bench.py sweep --sets NAME ...` reruns any of
# them; the table in results/sweep.md names the commit and the flags of every row. "defaults" and "flat"
# follow the defaults by design; every other set must keep running what its committed logs ran, so when a
# default moves, each set that relied on the old value names it (tests/test_bench.py checks the logs).
# The tiny preset moved from train_ratio 32, 128 imagination starts and L_div, L_cst not divided by the
# return scale to 64 / 64 / divided (config.py); the sets run before that carry the old three through at_32.
BEFORE_64 = {"--train_ratio": "32", "--imag_starts": "128", "--div_cst_retnorm": "false"}


def _pinned(pins, flags):
    """flags, plus each (flag, value) of pins that they do not name themselves"""
    named = set(flags[0::2])
    return [*flags, *(x for flag, value in pins.items() if flag not in named for x in (flag, value))]


def at_32(*flags):
    """flags, plus the old value of each default in BEFORE_64 that they do not name themselves"""
    return _pinned(BEFORE_64, flags)


# The three values the tiny defaults moved to (bc00ee4), named by the FOCUS sets run at them, so that those sets
# keep measuring what their logs measured if a default moves again (the flat sets name their two by hand:
# --div_cst_retnorm does nothing without L_div and L_cst, and their logged command lines leave it out).
AT_64 = {"--train_ratio": "64", "--div_cst_retnorm": "true", "--imag_starts": "64"}


def at_64(*flags):
    """flags, plus the value of each default in AT_64 that they do not name themselves"""
    return _pinned(AT_64, flags)


SWEEP_SETS = {
    "defaults": [],                                                   # FOCUS
    # FOCUS with Algorithm 1 line 14 and Eq. 3 as printed (the tiny preset's defaults before the std fix)
    "focus_letter": at_32("--candidate_action", "keep", "--div_std", "grad", "--wm_lr", "3e-4"),
    "flat": ["--preference", "off"],                                  # DreamerV3's flat actor
    # The sets below that name --wm_lr 3e-4 were run while it was the tiny default (before the world
    # model's 1e-3); they name it so that a rerun measures the same configuration.
    "flat_wm3e4": at_32("--preference", "off", "--wm_lr", "3e-4"),
    # DreamerV3's 2023 rates and discount (the tiny preset's defaults before the learning issue)
    "flat_dreamerv3_rates": at_32("--preference", "off", "--wm_lr", "1e-4", "--actor_lr", "3e-5", "--critic_lr", "3e-5",
                                  "--gamma", "0.996996996996997"),
    # the walker_stand sweep of results/sweep.md (made while the actor's default was 1e-4)
    "focus_actor1e4": at_32("--actor_lr", "1e-4", "--candidate_action", "keep", "--div_std", "grad", "--wm_lr", "3e-4"),
    "flat_actor1e4": at_32("--preference", "off", "--actor_lr", "1e-4", "--wm_lr", "3e-4"),
    "flat_actor1e4_slowreg01": at_32("--preference", "off", "--actor_lr", "1e-4", "--slow_critic_scale", "0.1", "--wm_lr", "3e-4"),
    "flat_actor1e4_baseline": at_32("--preference", "off", "--actor_lr", "1e-4", "--actor_baseline", "true", "--wm_lr", "3e-4"),
    "flat_actor1e4_old": at_32("--preference", "off", "--actor_lr", "1e-4", "--wm_lr", "3e-4"),   # the same flags at an older commit
    "flat_actor3e4": at_32("--preference", "off", "--actor_lr", "3e-4", "--wm_lr", "3e-4"),
    # FOCUS (actor 3e-4, line 14 and Eq. 3 as printed): independent vs shared latent noise of the N_c candidates
    "focus_shared_noise": at_32("--shared_noise", "true", "--candidate_action", "keep", "--div_std", "grad", "--wm_lr", "3e-4"),
    # FOCUS: line 14 chooses the prompt, the trajectory continues with a fresh action of it (focus.Focus.imagine)
    "focus_resample": at_32("--candidate_action", "resample", "--div_std", "grad", "--wm_lr", "3e-4"),
    # L_div on the means only (its KLs see the std as a constant): L_div raises the std without bound
    "focus_div_std_detach": at_32("--div_std", "detach", "--candidate_action", "keep", "--wm_lr", "3e-4"),
    # (with wm_lr 3e-4: the tiny defaults from commit 5c3d08a until the world model's 1e-3)
    "focus_div_std_detach_resample": at_32("--div_std", "detach", "--candidate_action", "resample", "--wm_lr", "3e-4"),
    # the world model's rate 1e-3 (the tiny default since): at 3e-4 its reward head on reacher_easy
    # predicts the mean reward for the first ~3,000 updates (`bench.py wmfit`), a 50K run's whole budget
    "flat_wm1e3": at_32("--preference", "off", "--wm_lr", "1e-3"),
    "focus_wm1e3": at_32("--wm_lr", "1e-3"),
    # where FOCUS loses to its flat variant (walker_stand, results/sweep.md): the prompt as input without the
    # choice among candidates (one candidate, so no L_div / L_cst either), and the choice without L_div / L_cst
    "focus_nc1": at_32("--n_c", "1"),
    "focus_no_div_cst": at_32("--div_scale", "0", "--cst_scale", "0"),
    # L_div / L_cst without their gradient into the prompts (pi_phi1 learns from the return alone), and
    # with L_div's alone (L_cst is smallest when every unit is selected)
    "focus_div_cst_prompt_grad_none": at_32("--div_cst_prompt_grad", "none"),
    "focus_div_cst_prompt_grad_div": at_32("--div_cst_prompt_grad", "div"),
    # Eq. 3-4's indicators as indicator functions (no gradient): u reaches pi_phi1 as the policy's input only
    "focus_indicator_constant": at_32("--div_cst_indicator", "constant"),
    # pi_phi2 starts as the flat actor: its weights on the prompt u start at zero
    "focus_prompt_zero_init": at_32("--prompt_input_init", "zero"),
    # Fig. 5a's "w/o planning" on the sweep's footing: the same FOCUS, trained and evaluated with the policy alone
    "focus_no_planning": at_32("--planner", "policy"),
    # twice the updates per frame (at 32 the critic's value, and the imagined return it is trained on, stay below
    # the returns obtained; the speed work made room)
    "flat_tr64": at_32("--preference", "off", "--train_ratio", "64"),
    "focus_tr64": at_32("--train_ratio", "64"),
    # Fig. 5a's "w/o planning" at twice the updates: is planning still worth its cost at train_ratio 64?
    "focus_tr64_no_planning": at_32("--planner", "policy", "--train_ratio", "64"),
    # at 64 as well, L_div and L_cst divided by the return scale (walker_stand seed 2 at 64 widened its std as S grew)
    "focus_tr64_retnorm": at_32("--train_ratio", "64", "--div_cst_retnorm", "true"),
    # train_ratio 64 at the time cost of fewer imagination starts: 64 of the B*T = 512 (128 at the previous
    # defaults), so that the imagined starts per env frame stay those of train_ratio 32 while the world model gets
    # twice the updates (the tiny defaults since). FOCUS's actor-critic update (N_c candidates per step) is ~75%
    # of its update time at 64.
    "flat_tr64_s64": ["--preference", "off", "--train_ratio", "64", "--imag_starts", "64"],
    "focus_tr64_retnorm_s64": at_64(),
    # Fig. 5a's "w/o planning" at the same flags: does planning pay at 64 with 64 starts?
    "focus_tr64_retnorm_s64_no_planning": at_64("--planner", "policy"),
    # L_div and L_cst off until the returns spread (finger_spin), and off altogether (bench.py noreward)
    "focus_tr64_retnorm_s64_gate": at_64("--div_cst_gate", "true", "--div_cst_gate_by", "spread"),
    "focus_tr64_retnorm_s64_no_div_cst": at_64("--div_scale", "0", "--cst_scale", "0"),
    # SMC's log-weights divided by the actor's return scale S (--smc_retnorm): is the cost of training with SMC
    # Eq. 6's raw-unit greediness, which grows with the critic's values over a run?
    "focus_tr64_retnorm_s64_smcnorm": at_64("--smc_retnorm", "true"),
    # the control: SMC with an infinite temperature draws its particle uniformly, so the executed action is a sample
    # of the policy, as without planning, while everything else of SMC (its computations, the random numbers it
    # consumes) stays: does training with it cost as with Eq. 6's draw?
    "focus_tr64_retnorm_s64_smc_uniform": at_64("--smc_temp", "1e9"),
    # collecting with the policy, planning at evaluation only (--collect policy): trains bit for bit as the
    # no-planning set of the same seed (evaluations draw from a generator of their own); its evaluations use SMC
    "focus_tr64_retnorm_s64_collect_policy": at_64("--collect", "policy"),
    # the above with L_div and L_cst off until the returns spread (finger_spin seed 0's prefill holds no reward): the
    # tiny defaults since f6d4b07
    "focus_tr64_retnorm_s64_collect_policy_gate": at_64("--collect", "policy", "--div_cst_gate", "true",
                                                        "--div_cst_gate_by", "spread"),
    # the gate opened by the replay's first non-zero reward instead of the returns' spread: on a dense-reward task
    # it is open from the first update (the set without the gate, bit for bit); on a sparse one, shut until then
    "focus_tr64_retnorm_s64_collect_policy_gate_reward": at_64("--collect", "policy", "--div_cst_gate", "true",
                                                               "--div_cst_gate_by", "reward"),
    # the flat variant acting with its policy, as DreamerV3 does (the sets above act through SMC)
    "flat_tr64_s64_no_planning": ["--preference", "off", "--planner", "policy", "--train_ratio", "64", "--imag_starts", "64"],
    # the flat variant collecting with its policy and evaluated through SMC: trains bit for bit as the set above
    "flat_tr64_s64_collect_policy": ["--preference", "off", "--collect", "policy", "--train_ratio", "64", "--imag_starts", "64"],
    # the critic also trained on lambda-returns of the replayed rewards (DreamerV3's later replay value loss, weight
    # 0.3 as there), at the tiny defaults otherwise: does it tie the critic's values to the returns really obtained?
    "focus_repval": ["--repval_scale", "0.3"],
    "flat_repval": ["--preference", "off", "--repval_scale", "0.3"],
    # a further candidate, not run yet
    "flat_all_starts": at_32("--preference", "off", "--imag_starts", "0"),
    # the critic's learning rate at 1e-3 (3e-4 at the defaults): a faster critic alone, at no cost in updates
    "flat_critic1e3": at_32("--preference", "off", "--critic_lr", "1e-3"),
    "focus_critic1e3": at_32("--critic_lr", "1e-3"),
    # L_div's KLs at unit std (bounded; Eq. 3's grow as 1 / std^2 while the policy sharpens)
    "focus_div_std_unit": at_32("--div_std", "unit"),
    # L_div, L_cst divided by the return scale S as the return is (Eq. 5's 1 : 1 weighting against V^lambda)
    "focus_div_cst_retnorm": at_32("--div_cst_retnorm", "true"),
    # the action's clip differentiated as the clipped action (zero gradient beyond the edge), not straight-through
    "focus_clip": at_32("--action_clip_grad", "clip"),
    "flat_clip": at_32("--preference", "off", "--action_clip_grad", "clip"),
}
# Two tiny defaults came after the sets above were run: the policy collects (config.py, --collect) and L_div, L_cst
# are gated until the returns spread (--div_cst_gate). Each set that does not name one of them ran with its planner
# collecting, as Algorithm 1 does, and without the gate, and keeps doing so (the gate does nothing for the flat sets,
# which have no L_div, L_cst).
SWEEP_SETS = {name: flags if name in ("defaults", "flat")
              else _pinned({"--collect": "planner", "--div_cst_gate": "false"}, flags)
              for name, flags in SWEEP_SETS.items()}


# ----------------------------------------------------------------------------------------------
# targets: the results' headline table, recomputed from the committed run logs
# ----------------------------------------------------------------------------------------------

TARGET_TASKS = ("walker_stand", "cartpole_balance", "reacher_easy")
PUBLISHED_50K = {"walker_stand": 369, "cartpole_balance": 481, "reacher_easy": 548}   # DreamerV3, read off its curves
# (label, sweep set) rows: each names what sets it apart, "/ S" = L_div and L_cst divided by the return scale
TARGET_ROWS = [
    ("flat, defaults (collecting with its policy, SMC at evaluation; train_ratio 64, 64 imagination starts)",
     "flat_tr64_s64_collect_policy"),
    ("flat, collecting with SMC (Algorithm 1 line 18; the defaults before the policy collected)", "flat_tr64_s64"),
    ("flat, trained and evaluated with its policy, as DreamerV3 (no planning)", "flat_tr64_s64_no_planning"),
    ("flat, train_ratio 64, 128 starts", "flat_tr64"),
    ("flat, train_ratio 32, 128 starts (the previous defaults)", "flat_wm1e3"),
    ("flat, train_ratio 32, 128 starts, --critic_lr 1e-3", "flat_critic1e3"),
    ("FOCUS, defaults (collecting with the policy, SMC at evaluation; train_ratio 64, 64 starts, / S, L_div and L_cst gated)",
     "focus_tr64_retnorm_s64_collect_policy_gate"),
    ("FOCUS, defaults, the same checkpoints acting with the policy alone (no planning)",
     "focus_tr64_retnorm_s64_collect_policy_gate:policy"),
    ("FOCUS, the defaults without the gate (--div_cst_gate false; the defaults before it)",
     "focus_tr64_retnorm_s64_collect_policy"),
    ("FOCUS, the gate opened by the replay's first non-zero reward instead (--div_cst_gate_by reward; where the "
     "prefill is rewarded, the runs without the gate)", "focus_tr64_retnorm_s64_collect_policy_gate_reward"),
    ("FOCUS, collecting with SMC (Algorithm 1 line 18; the defaults before the policy collected)", "focus_tr64_retnorm_s64"),
    ("FOCUS without the gate, the same checkpoints acting with the policy alone (no planning)",
     "focus_tr64_retnorm_s64_collect_policy:policy"),
    ("FOCUS, trained and evaluated without planning (without the gate)", "focus_tr64_retnorm_s64_no_planning"),
    ("FOCUS, collecting with SMC, --div_cst_gate true", "focus_tr64_retnorm_s64_gate"),
    ("FOCUS, collecting with SMC, SMC's log w / S (--smc_retnorm true)", "focus_tr64_retnorm_s64_smcnorm"),
    ("FOCUS, collecting with SMC drawing uniformly (--smc_temp 1e9)", "focus_tr64_retnorm_s64_smc_uniform"),
    ("FOCUS, train_ratio 64, 128 starts, / S", "focus_tr64_retnorm"),
    ("FOCUS, train_ratio 64, 128 starts", "focus_tr64"),
    ("FOCUS, train_ratio 32, 128 starts (the previous defaults)", "focus_wm1e3"),
    ("FOCUS, the previous defaults trained without planning", "focus_no_planning"),
    ("FOCUS, train_ratio 32, 128 starts, / S", "focus_div_cst_retnorm"),
    ("FOCUS, train_ratio 32, 128 starts, --div_std unit", "focus_div_std_unit"),
]
# (label, numerator set, denominator set, target): FOCUS / flat >= 0.95, with planning / without >= 1
TARGET_RATIOS = [
    ("FOCUS / flat, defaults", "focus_tr64_retnorm_s64_collect_policy_gate", "flat_tr64_s64_collect_policy", 0.95),
    ("FOCUS with planning / without, defaults (the same checkpoints: planning at evaluation only)",
     "focus_tr64_retnorm_s64_collect_policy_gate", "focus_tr64_retnorm_s64_collect_policy_gate:policy", 1.0),
    ("FOCUS / flat, FOCUS without the gate", "focus_tr64_retnorm_s64_collect_policy", "flat_tr64_s64_collect_policy", 0.95),
    ("FOCUS with planning / without, without the gate (the same checkpoints)",
     "focus_tr64_retnorm_s64_collect_policy", "focus_tr64_retnorm_s64_collect_policy:policy", 1.0),
    ("FOCUS with planning, without the gate / trained and evaluated without planning (both without the gate)",
     "focus_tr64_retnorm_s64_collect_policy", "focus_tr64_retnorm_s64_no_planning", 1.0),
    ("FOCUS / flat, both collecting with SMC", "focus_tr64_retnorm_s64", "flat_tr64_s64", 0.95),
    ("FOCUS collecting with SMC / without planning", "focus_tr64_retnorm_s64", "focus_tr64_retnorm_s64_no_planning", 1.0),
    ("FOCUS collecting with SMC's log w / S, / without planning", "focus_tr64_retnorm_s64_smcnorm", "focus_tr64_retnorm_s64_no_planning", 1.0),
    ("FOCUS collecting with SMC drawing uniformly, / without planning", "focus_tr64_retnorm_s64_smc_uniform",
     "focus_tr64_retnorm_s64_no_planning", 1.0),
    ("FOCUS / flat, both collecting with SMC, FOCUS with --div_cst_gate true", "focus_tr64_retnorm_s64_gate", "flat_tr64_s64", 0.95),
    ("FOCUS / flat, train_ratio 64, 128 starts (FOCUS / S)", "focus_tr64_retnorm", "flat_tr64", 0.95),
    ("FOCUS / flat, train_ratio 64, 128 starts", "focus_tr64", "flat_tr64", 0.95),
    ("FOCUS / flat, the previous defaults", "focus_wm1e3", "flat_wm1e3", 0.95),
    ("FOCUS with planning / without, the previous defaults", "focus_wm1e3", "focus_no_planning", 1.0),
]


def final_returns(logs, task, name, steps=50_000):
    """{seed: final return} of the committed runs of one (task, sweep set), in logs/sweep/ (side by side)
    and logs/alone/ (runs timed alone). NAME:policy is the same runs' final checkpoints acting with the policy
    alone on the same episodes (`bench.py planeval`; logs/reacher_eval20/*.policy.eval20.json on reacher_easy,
    logs/planning_eval/eval3-*-policy.json on 3 episodes elsewhere): without planning on the same training.

    The final return is the 20-episode evaluation in logs/reacher_eval20/ where there is one
    (`train.py --eval DIR --eval_episodes 20`), else the run's last evaluation (3 episodes; the few
    walker_stand runs re-evaluated in logs/walker_eval20/ are left on 3, so that a row's seeds share one footing).
    Runs that did not reach `steps` are left out; a seed logged in both folders is an error.
    """
    import re
    from pathlib import Path
    from train import read_metrics
    name, _, acting = name.partition(":")
    out, seen = {}, set()
    files = [f for sub in ("sweep", "alone") for f in Path(logs, sub).glob(f"{task}-{name}-50k-s*.metrics.jsonl")]
    for f in files:
        seed = int(re.search(r"-s(\d+)\.metrics", f.name).group(1))
        if seed in seen:
            raise ValueError(f"{task}-{name} seed {seed} is logged twice (sweep/ and alone/): keep one")
        seen.add(seed)
        summary = run_summary(read_metrics(f), steps)
        if summary is None:
            continue
        if acting == "policy":   # bench.py planeval's policy cell: 20 episodes on reacher_easy, 3 elsewhere
            cells = (Path(logs, "reacher_eval20", f"{task}-{name}-s{seed}.policy.eval20.json"),
                     Path(logs, "planning_eval", f"eval3-{task}-{name}-s{seed}-policy.json"))
            cell = next((c for c in cells if c.exists()), None)
            if cell:
                out[seed] = json.loads(cell.read_text())["eval_return_mean"]
            continue
        eval20 = Path(logs, "reacher_eval20", f"{task}-{name}-s{seed}.eval20.json")
        out[seed] = json.loads(eval20.read_text())["eval_return_mean"] if eval20.exists() else summary["final"]
    return dict(sorted(out.items()))


def ratio_with_error(top, bottom, paired=False):
    """(r, se(r)) for r = mean(top) / mean(bottom) over independent seeds, by the delta method:
    se(r)^2 = (se_top / mean_bottom)^2 + (r * se_bottom / mean_bottom)^2, se = sample std / sqrt(n)
    (the same as r^2 [(se_top / mean_top)^2 + (se_bottom / mean_bottom)^2], without dividing by mean_top).
    paired: top[i] and bottom[i] are one run measured two ways (the same checkpoint acting with and without
    planning), so what they share cancels: se(r) = se(top_i - r * bottom_i) / mean_bottom, the delta method
    for a ratio of paired means.
    With 3 seeds a side this is a rough guide: it says how far apart two means must be to mean anything."""
    se = lambda xs: statistics.stdev(xs) / math.sqrt(len(xs))
    a, b = statistics.fmean(top), statistics.fmean(bottom)
    r = a / b
    if paired:
        return r, se([x - r * y for x, y in zip(top, bottom, strict=True)]) / b
    return r, math.hypot(se(top) / b, r * se(bottom) / b)


def bench_targets(args):
    table = [f"`python bench.py targets --logs {args.logs}`: final returns of the 50K-frame runs in {args.logs}/sweep and alone "
             "(reacher_easy on 20 evaluation episodes where reacher_eval20/ has them), mean +- population std over "
             "seeds (the seeds in brackets); ratios +- their standard error (delta method, sample std; paired, seed by seed, "
             "where both sides are the same runs). Bold: at or "
             "above the row's target (the published return for the flat rows, 0.95 for FOCUS / flat, 1 for planning)."
             + (f" Seeds {', '.join(map(str, args.seeds))} only." if args.seeds is not None else "")
             + " Rows with no run on any of the tasks are left out.", "",
             "| | " + " | ".join(args.tasks) + " |", "|" + " --- |" * (len(args.tasks) + 1),
             "| DreamerV3 published at 50K (the flat target) | "
             + " | ".join(f"about {PUBLISHED_50K[t]}" if t in PUBLISHED_50K else "not quoted" for t in args.tasks) + " |"]
    names = {n for _, n in TARGET_ROWS} | {n for _, top, bottom, _ in TARGET_RATIOS for n in (top, bottom)}
    finals = {(task, n): {seed: x for seed, x in final_returns(args.logs, task, n).items()
                          if args.seeds is None or seed in args.seeds}
              for task in args.tasks for n in names}
    out = {}
    for label, name in TARGET_ROWS:
        if not any(finals[task, name] for task in args.tasks):
            continue                                    # not run on any of the tasks: no row
        cells = []
        for task in args.tasks:
            xs = list(finals[task, name].values())
            cell = f"{mean_std(xs)} ({len(xs)})" if xs else "not run"
            met = xs and name.startswith("flat") and statistics.fmean(xs) >= PUBLISHED_50K.get(task, math.inf)
            cells.append(f"**{cell}**" if met else cell)
            if xs:
                out[f"{task}/{name}"] = {"mean": round(statistics.fmean(xs), 1), "seeds": len(xs)}
        table.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, top, bottom, target in TARGET_RATIOS:
        cells = []
        for task in args.tasks:
            a, b = finals[task, top], finals[task, bottom]
            paired = bottom.partition(":")[0] == top      # NAME / NAME:policy: the same runs, seed by seed
            if paired:
                a, b = ({seed: x[seed] for seed in a.keys() & b.keys()} for x in (a, b))
            if len(a) < 2 or len(b) < 2:
                cells.append("")
                continue
            r, se = ratio_with_error([a[k] for k in sorted(a)], [b[k] for k in sorted(b)], paired)
            cells.append(f"**{r:.2f} +- {se:.2f}**" if r >= target else f"{r:.2f} +- {se:.2f}")
            out[f"{task}/{top}/{bottom}"] = {"ratio": round(r, 3), "se": round(se, 3)}
        table.append(f"| {label} | " + " | ".join(cells) + " |")
    print("\n".join(table))
    print(json.dumps(out))


def run_parallel(cmds, jobs):
    """Run shell-free commands, `jobs` at a time, each with one torch thread when jobs > 1
    (two multi-threaded torch processes on two cores slow each other down many times over)."""
    import os
    import subprocess
    from pathlib import Path
    env = dict(os.environ, **({"OMP_NUM_THREADS": "1"} if jobs > 1 else {}))
    running = []
    for cmd, log in cmds:
        while len([p for p in running if p.poll() is None]) >= jobs:
            time.sleep(2)
        Path(log).parent.mkdir(parents=True, exist_ok=True)
        print("$", " ".join(cmd), ">", log, flush=True)
        running.append(subprocess.Popen(cmd, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT))
    for p in running:
        p.wait()


def run_summary(rows, steps):
    """Final eval return, area under the eval curve (mean over evaluations), wall minutes; None if unfinished."""
    evals = [r for r in rows if "eval_return_mean" in r]
    if not evals or evals[-1]["env_steps"] < steps:
        return None
    return {"final": evals[-1]["eval_return_mean"], "auc": statistics.fmean(r["eval_return_mean"] for r in evals),
            "minutes": evals[-1]["wall_s"] / 60}


def mean_std(xs):
    """'mean +- population std' of a list of returns, one decimal; the mean alone for one value (no spread known)."""
    return f"{statistics.fmean(xs):.1f}" + (f" +- {statistics.pstdev(xs):.1f}" if len(xs) > 1 else "")


def bench_sweep(args):
    import subprocess
    from pathlib import Path
    from train import read_metrics
    runs = Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    cmds = []
    for name in args.sets:
        for task in args.tasks:
            for seed in args.seeds:
                d = runs / f"{task}-{name}-s{seed}"
                if args.collect_only or run_summary(read_metrics(d / "metrics.jsonl"), args.steps):
                    continue
                cmds.append(([sys.executable, "train.py", "--task", task, "--seed", str(seed), "--steps",
                              str(args.steps), "--logdir", str(d), "--eval_every", str(args.eval_every),
                              "--eval_episodes", str(args.eval_episodes), *SWEEP_SETS[name]],
                             str(d) + ".log"))
    run_parallel(cmds, args.jobs)

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    table = [f"Commit {commit}; `python bench.py sweep --sets {' '.join(args.sets)} --tasks {' '.join(args.tasks)} "
             f"--seeds {' '.join(map(str, args.seeds))} --steps {args.steps}`; final = last evaluation "
             f"({args.eval_episodes} episodes), AUC = mean over the evaluations every {args.eval_every} frames; "
             "mean +- std over seeds.", "",
             "| set | flags | task | seeds | final return | AUC return | min per run | AUC per min |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    out = {}
    for name in args.sets:
        for task in args.tasks:
            found = {seed: run_summary(read_metrics(runs / f"{task}-{name}-s{seed}" / "metrics.jsonl"), args.steps)
                     for seed in args.seeds}
            found = {k: v for k, v in found.items() if v}
            if not found:
                continue
            col = lambda key: [v[key] for v in found.values()]
            minutes = statistics.fmean(col("minutes"))
            table.append(f"| {name} | `{' '.join(SWEEP_SETS[name]) or '(defaults)'}` | {task} | "
                         f"{' '.join(map(str, found))} | {mean_std(col('final'))} | {mean_std(col('auc'))} | {minutes:.1f} | "
                         f"{statistics.fmean(col('auc')) / minutes:.1f} |")
            out[f"{task}/{name}"] = {"final": round(statistics.fmean(col("final")), 1),
                                     "auc": round(statistics.fmean(col("auc")), 1), "seeds": len(found)}
    print("\n".join(table))
    if args.table:
        Path(args.table).write_text("\n".join(table) + "\n")
    print(json.dumps(out))


# ----------------------------------------------------------------------------------------------
# random: the random-policy baseline of the results tables
# ----------------------------------------------------------------------------------------------

def bench_random(args):
    """Uniform actions in [-1, 1] for whole episodes, on the env train.py evaluates seed 0 on."""
    out = {}
    for task in args.tasks:
        env = envs.make_env(task, seed=0 + EVAL_SEED_OFFSET, action_repeat=args.action_repeat)
        g = torch.Generator().manual_seed(0)
        returns = []
        for _ in range(args.episodes):
            env.reset()
            done, ret = False, 0.0
            while not done:
                _, reward, done, _ = env.step(torch.rand(env.action_dim, generator=g) * 2 - 1)
                ret += reward
            returns.append(ret)
        env.close()
        out[task] = {"mean": round(statistics.fmean(returns), 1), "std": round(statistics.pstdev(returns), 1),
                     "episodes": args.episodes}
        print(f"{task}: random-policy return {out[task]['mean']} +- {out[task]['std']} over {args.episodes} episodes")
    print(json.dumps(out))


# ----------------------------------------------------------------------------------------------
# probe and wmfit read a trained run
# ----------------------------------------------------------------------------------------------

def load_run(run):
    """A trained run's (config, world model, agent, replay) from DIR/config.json and DIR/checkpoint.pt, on CPU."""
    from config import load_config
    from train import build as build_run, load_checkpoint
    cfg = dataclasses.replace(load_config(f"{run}/config.json"), device="cpu")
    env = envs.make_env(cfg.task)
    wm, agent, _ = build_run(cfg, env)
    env.close()
    replay = Replay(cfg.replay_capacity)
    gens = {"cpu": torch.Generator().manual_seed(0), "model": torch.Generator().manual_seed(0)}
    load_checkpoint(f"{run}/checkpoint.pt", wm, agent, replay, gens)
    return cfg, wm, agent, replay


# ----------------------------------------------------------------------------------------------
# probe: where a trained actor's std comes from (results/sweep.md)
# ----------------------------------------------------------------------------------------------

def bench_probe(args):
    """Load runs' checkpoints, imagine from one replay batch, and print (1) pi_phi2's std at each
    imagination step (step 0 = the real posterior states the agent acts from) and (2) the mean gradient
    of each actor-loss term on the std of step 0 (d loss / d std < 0: gradient descent raises the std)
    and (3), with prompts, on the preference policy's logits at step 0 (< 0: that unit gets selected more),
    and (4) pi_phi1's selection probability at each step and pi_phi2's std at step 0 and a later step
    when every unit is selected and when none is: whether a wide policy is a matter of the prompt or of
    the state, and (5) the share of step 0's samples beyond the action box, the return's pull on std_0 with
    the clip differentiated straight-through and as the clipped action (--action_clip_grad), and the
    imagined return with the std forced to 0.1, 0.3 and 1: whether that pull is the return's own answer."""
    from focus import actor_loss, frozen, imagination_weights, lambda_return
    out = {}
    for run in args.runs:
        cfg, wm, agent, replay = load_run(run)
        g = torch.Generator().manual_seed(args.seed)
        batch = replay.sample(cfg.batch_size, cfg.batch_length, g)
        post = posterior_states(wm, batch, g)
        start = {k: v.flatten(0, 1) for k, v in post.items()}
        stds, last, policy = [], {"feat": None}, agent.policy
        def recording_policy(feat, u):                       # records the std of every imagination step
            mean, std = policy(feat, u)
            if feat is not last["feat"]:                     # a second pass on the same states (sg(u) at step 0) is the same step
                stds.append(std.detach().mean().item())
            last["feat"] = feat
            return mean, std
        S = agent.retnorm.scale()
        returns = lambda t: lambda_return(t["reward"], t["value"], t["cont"], cfg.gamma, cfg.lam)     # [H, N]
        # the actor loss's return term alone (no entropy, no L_div / L_cst)
        return_term = lambda t, ret: actor_loss(ret, S, ret * 0, imagination_weights(t["cont"], cfg.gamma),
                                                t["div"] * 0, t["div"] * 0, 0.0)
        agent.policy = recording_policy
        with frozen(wm, agent.critic):
            traj = agent.imagine(wm, start, g)
            ret = returns(traj)
        agent.policy = policy
        terms = {"return": return_term(traj, ret),
                 "L_div": cfg.div_scale * traj["div"], "L_cst": cfg.cst_scale * traj["cst"]}
        std0 = traj["first"]["std"]
        def pull(loss, x, reached_only):
            """(mean d loss / d x, share of the elements it pushes up, d < 0), over the elements the loss
            reaches (nonzero gradient) when reached_only; (0, 0) when it reaches none."""
            g = torch.autograd.grad(loss, x, retain_graph=True, allow_unused=True)[0] if loss.requires_grad else None
            if g is None:
                return 0.0, 0.0
            counted = g[g != 0] if reached_only else g
            return (0.0, 0.0) if counted.numel() == 0 else (g.mean().item(), (counted < 0).float().mean().item())
        grads = {name: pull(loss, std0, reached_only=True) for name, loss in terms.items()}
        # (3) the same terms' pull on the prompts: the gradient on pi_phi1's output bias, one logit per unit
        # (d loss / d bias < 0: gradient descent selects that unit more often)
        prompt_grads = ({name: pull(loss, agent.preference.net[-1].bias, reached_only=False) for name, loss in terms.items()}
                        if agent.use_prompt else {})
        print(f"{run}: std of pi_phi2 per imagination step (0 = real states): "
              + " ".join(f"{x:.2f}" for x in stds[:cfg.horizon]))
        # what the model predicts along the imagined path, against what the replay holds: an imagined
        # reward far above any replayed one is the model being exploited, not a return the agent can get
        imag_reward = traj["reward"].detach().mean(1)                                   # [H]
        print(f"    imagined reward per step (mean over starts): " + " ".join(f"{x:.3f}" for x in imag_reward.tolist())
              + f"; the batch's replayed reward: mean {batch['reward'].mean().item():.3f}, max {batch['reward'].max().item():.3f}")
        print(f"    critic's value per imagination step: " + " ".join(f"{x:.1f}" for x in traj["value"].detach().mean(1).tolist()))
        for name, (mean_grad, share_up) in grads.items():
            print(f"    {name:7s} mean d loss / d std_0 = {mean_grad:+.2e}   share of the elements it reaches that it pushes up: "
                  f"{share_up:.2f}")
        if prompt_grads:
            density = traj["first"]["u_units"].detach().round().mean().item()
            print(f"    prompt density at step 0: {density:.2f}")
            for name, (mean_grad, share_up) in prompt_grads.items():
                print(f"    {name:7s} mean d loss / d logit of pi_phi1 = {mean_grad:+.2e}   share of units it selects more: "
                      f"{share_up:.2f}")
        out[run] = {"std_by_step": [round(x, 3) for x in stds[:cfg.horizon]],
                    "imag_reward_by_step": [round(x, 4) for x in imag_reward.tolist()],
                    "replay_reward_mean": batch["reward"].mean().item(), "replay_reward_max": batch["reward"].max().item(),
                    **{f"grad_std0_{k}": v[0] for k, v in grads.items()},
                    **{f"grad_logit_{k}": v[0] for k, v in prompt_grads.items()}}
        if agent.use_prompt:   # (4)
            later = min(5, cfg.horizon - 1)
            with torch.no_grad():
                feat = traj["feat"][:-1].detach()                                               # [H, N, F]
                p_select = torch.sigmoid(agent.preference.logits(feat)).mean((1, 2)).tolist()   # [H]
                fixed = {name: [agent.policy(feat[t], feat.new_full((feat.shape[1], agent.action_dim), v))[1].mean().item()
                                for t in (0, later)] for name, v in (("all", 1.0), ("none", 0.0))}
            print("    P(select) of pi_phi1 per imagination step: " + " ".join(f"{x:.2f}" for x in p_select))
            print(f"    std of pi_phi2 with every unit selected: step 0 {fixed['all'][0]:.2f}, step {later} {fixed['all'][1]:.2f}; "
                  f"with none selected: step 0 {fixed['none'][0]:.2f}, step {later} {fixed['none'][1]:.2f}")
            out[run].update({"p_select_by_step": [round(x, 3) for x in p_select],
                             "std_select_all": [round(x, 3) for x in fixed["all"]],
                             "std_select_none": [round(x, 3) for x in fixed["none"]]})
        # (5) the action's clip: the share of step 0's samples beyond [-1, 1], the return's pull on std_0 with
        # the clip differentiated both ways (--action_clip_grad), and what the return itself says: its mean
        # over the rollout with pi_phi2's std forced to a few values (the same draws each time)
        normal = torch.distributions.Normal(traj["first"]["mean"].detach(), std0.detach())
        beyond = (normal.cdf(torch.tensor(-1.0)) + 1 - normal.cdf(torch.tensor(1.0))).mean().item()
        # (one rollout's pull is noisy; the mean over 4 rollouts, the same draws for both modes)
        clip_pull = {}
        for mode in ("straight_through", "clip"):
            agent.cfg, pulls = dataclasses.replace(cfg, action_clip_grad=mode), []
            for k in range(4):
                with frozen(wm, agent.critic):
                    t = agent.imagine(wm, start, torch.Generator().manual_seed(args.seed + k))
                    r = returns(t)
                pulls.append(pull(return_term(t, r), t["first"]["std"], reached_only=False)[0])
            clip_pull[mode] = sum(pulls) / len(pulls)
        agent.cfg = cfg
        forced = {}
        for s in (0.1, 0.3, 1.0):
            def forced_policy(feat, u, s=s):                 # pi_phi2's mean, the std set to s (one pass)
                mean, _ = policy(feat, u)
                return mean, torch.full_like(mean, s)
            agent.policy = forced_policy
            with torch.no_grad():
                forced[s] = returns(agent.imagine(wm, start, torch.Generator().manual_seed(args.seed))).mean().item()
        agent.policy = policy
        print(f"    share of step 0's samples beyond [-1, 1]: {beyond:.2f}; the return's mean d loss / d std_0 with the "
              f"clip straight-through {clip_pull['straight_through']:+.2e}, as the clipped action {clip_pull['clip']:+.2e}")
        print("    imagined return with pi_phi2's std forced to " + ", ".join(f"{s}: {v:.3f}" for s, v in forced.items()))
        out[run].update({"beyond_box_step0": round(beyond, 4), "grad_std0_return_straight_through": clip_pull["straight_through"],
                         "grad_std0_return_clip": clip_pull["clip"], "imag_return_forced_std": forced})
    print(json.dumps(out))


# ----------------------------------------------------------------------------------------------
# wmfit: how fast a fresh world model learns what the reward depends on (results/sweep.md)
# ----------------------------------------------------------------------------------------------

def world_model_report(wm, batch, generator):
    """What a world model knows on a held-out [B, T] batch: the reward it predicts from the posterior
    on steps with the batch's lowest and highest true reward, the open-loop reward error k = 1, 5, 15
    prior steps after a posterior state (replayed actions), and per observation dimension the
    reconstruction RMSE against that dimension's std (symlog space; a ratio near 1 = not represented)."""
    from world_model import symlog
    post = posterior_states(wm, batch, generator)
    with torch.no_grad():
        feat, r = wm.rssm.feat(post), batch["reward"]
        pred = wm.reward.mean(feat)
        low, high = r <= r.min() + 1e-3, r >= r.max() - 1e-3
        t0, errors = batch["obs"].shape[1] // 4, []
        state = {k: v[:, t0] for k, v in post.items()}
        for k in range(1, 16):
            state = wm.rssm.imagine_step(state, batch["action"][:, t0 + k], generator=generator)
            errors.append((wm.reward.mean(wm.rssm.feat(state)) - r[:, t0 + k]).abs().mean().item())
        out = {"reward_mae": (pred - r).abs().mean().item(),
               "pred_at_lowest": pred[low].mean().item(), "lowest": r.min().item(),
               "pred_at_highest": pred[high].mean().item(), "highest": r.max().item(),
               "open_loop_mae": [errors[0], errors[4], errors[14]]}
        if not wm.pixels:
            x = symlog(batch["obs"])
            out["recon_rmse_over_std"] = (((wm.decoder(feat) - x) ** 2).mean((0, 1)).sqrt()
                                          / x.std((0, 1)).clamp_min(1e-6)).tolist()
    return out


def bench_wmfit(args):
    """Train a fresh world model (Eq. 8, flags of the run plus --set) on a trained run's replay, every 10th
    episode held out, and print world_model_report on the held-out episodes as it learns."""
    from world_model import WorldModel
    overrides = {}
    for item in args.set:
        name, _, value = item.partition("=")
        field = {f.name: f for f in dataclasses.fields(Config)}.get(name)
        if field is None or field.type not in (int, float):
            raise SystemExit(f"--set {item!r}: expected NAME=NUMBER for a numeric field of Config")
        overrides[name] = field.type(value)
    cfg, _, _, full = load_run(args.run)
    cfg = dataclasses.replace(cfg, **overrides)
    train, held = Replay(10 ** 9), Replay(10 ** 9)
    for i, ep in enumerate(full.episodes):
        (held if i % 10 == 9 else train).add_episode(ep)
    if held.num_episodes == 0:
        raise SystemExit(f"{args.run}: {full.num_episodes} episodes in its replay, too few to hold every 10th out")
    torch.manual_seed(args.seed)
    first = full.episodes[0]   # the replay's shapes are the env's: no need to build the env again
    wm = WorldModel(tuple(first["obs"].shape[1:]), first["action"].shape[1], cfg)
    g = torch.Generator().manual_seed(args.seed)
    held_batch = held.sample(128, 64, torch.Generator().manual_seed(10_000 + args.seed))
    print(f"{args.run}: fresh world model, {train.num_episodes} training / {held.num_episodes} held-out episodes, "
          f"flags changed: {overrides or 'none'}")
    print("| updates | reward MAE | pred at lowest r | pred at highest r | open-loop MAE k=1/5/15 | "
          "recon RMSE / std per obs dim |")
    print("| --- | --- | --- | --- | --- | --- |")
    rows, t0 = [], time.perf_counter()
    for i in range(1, args.updates + 1):
        wm.update(train.sample(cfg.batch_size, cfg.batch_length, g))
        if i % args.every == 0 or i == args.updates:
            rep = world_model_report(wm, held_batch, torch.Generator().manual_seed(1))
            rows.append({"updates": i, **rep})
            print(f"| {i} | {rep['reward_mae']:.3f} | {rep['pred_at_lowest']:.2f} (r={rep['lowest']:.2f}) | "
                  f"{rep['pred_at_highest']:.2f} (r={rep['highest']:.2f}) | "
                  + "/".join(f"{e:.3f}" for e in rep["open_loop_mae"]) + " | "
                  + " ".join(f"{v:.2f}" for v in rep.get("recon_rmse_over_std", [])) + " |", flush=True)
    print(f"{1000 * (time.perf_counter() - t0) / args.updates:.1f} ms per update with the reports")
    print(json.dumps({"run": args.run, "set": overrides, "rows": rows}))


# ----------------------------------------------------------------------------------------------
# acfit: is a run held back by its learner or by its data? (results/sweep.md)
# ----------------------------------------------------------------------------------------------

def fit_actor_critic(cfg, wm, replay, env, updates, seed, progress=False):
    """A fresh actor and critic (cfg's agent, initialised with `seed`) trained for `updates` steps of
    Eq. 5 in imagination on a frozen world model `wm`, from posterior states of `replay` batches.
    The world model is never updated: every learner sees the same model and the same data.
    -> (agent, list of the per-update metric dicts of Focus.update)."""
    from tqdm import tqdm
    from train import build as build_run
    torch.manual_seed(seed)
    _, agent, _ = build_run(cfg, env)          # the world model built with it is thrown away
    gens = {"cpu": torch.Generator().manual_seed(seed), "model": torch.Generator().manual_seed(seed + 1)}
    history = []
    for _ in tqdm(range(updates), desc=f"acfit seed {seed}", disable=not progress, leave=False):
        batch = replay.sample(cfg.batch_size, cfg.batch_length, gens["cpu"])
        post = posterior_states(wm, batch, gens["model"])
        history.append(agent.update(wm, post, gens["model"], replay=batch, rewarded=replay.rewarded()))
    return agent, history


def bench_acfit(args):
    """For each sweep set and seed, fit_actor_critic on a trained run's world model and replay, then
    evaluate the learned agent in the environment with the policy alone and with SMC. Two learners on
    the same model and data: a difference between them is the learner's; a run whose own learner and a
    fresh flat learner reach the same return on its data was held back by its data (what it collected).
    A set's flags are applied on top of the run's own config.json (which fixes the sizes the world model
    needs), so a set that names no flag keeps the run's flags: on a run trained with --n_c 1, "defaults"
    is a learner with N_c = 1 too (add --extra "--n_c 4" for FOCUS's)."""
    from config import parse_args
    from train import run_eval
    run_cfg, wm, _, replay = load_run(args.run)
    wm.requires_grad_(False)
    print(f"{args.run}: fresh actor-critics, {args.updates} updates each on its frozen world model and "
          f"replay ({replay.num_episodes} episodes), {args.episodes} evaluation episodes")
    print("| set | seed | imagined return (last 10%) | std at real states | prompt density | eval, policy | eval, SMC |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    env = envs.make_env(run_cfg.task)   # sizes and control units for the fresh agents: the run's task for every set
    for name in args.sets:
        for seed in args.seeds:
            cfg, _ = parse_args(["--eval", args.run, *SWEEP_SETS[name], *shlex.split(args.extra),
                                 "--seed", str(seed), "--device", "cpu"])
            agent, history = fit_actor_critic(cfg, wm, replay, env, args.updates, seed, progress=True)
            last = history[-max(1, len(history) // 10):]
            mean = lambda k: statistics.fmean(h[k] for h in last) if k in last[0] else None
            row = {"set": name, "seed": seed, "n_c": agent.n_c, "imag_return": mean("imag_return"),
                   "action_std_start": mean("action_std_start"), "prompt_density": mean("prompt_density")}
            for planner in ("policy", "smc"):
                out = run_eval(dataclasses.replace(cfg, planner=planner, eval_episodes=args.episodes), wm, agent)
                row[f"eval_{planner}"], row[f"eval_{planner}_std"] = out["eval_return_mean"], out["eval_return_std"]
            rows.append(row)
            density = "-" if row["prompt_density"] is None else f"{row['prompt_density']:.2f}"
            print(f"| {name} | {seed} | {row['imag_return']:.1f} | {row['action_std_start']:.2f} | {density} | "
                  f"{row['eval_policy']:.1f} +- {row['eval_policy_std']:.1f} | {row['eval_smc']:.1f} +- {row['eval_smc_std']:.1f} |",
                  flush=True)
    env.close()
    print(json.dumps({"run": args.run, "updates": args.updates, "rows": rows}))


# ----------------------------------------------------------------------------------------------
# planeval: the same checkpoints acting through different planners (results/sweep.md)
# ----------------------------------------------------------------------------------------------

def bench_planeval(args):
    """Evaluate trained runs' checkpoints with each planner of --planners on the same episodes: the
    evaluation env seeds and generator seed of `python train.py --eval DIR`, so each cell is the number
    that command prints with --planner P (and --extra) on CPU. Nothing is written into the runs. This separates
    what planning does at acting time from what it did to the run through the data it collected.
    One JSON file per (run, planner) under --out when given, named eval{N}-{run}-{planner}{--tag}.json."""
    from pathlib import Path
    from config import parse_args
    from train import run_eval
    out_dir = Path(args.out) if args.out else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    print(f"{args.episodes} evaluation episodes per cell{', flags ' + args.extra if args.extra else ''}")
    print("| run | " + " | ".join(args.planners) + " |")
    print("| --- |" + " --- |" * len(args.planners))
    rows = {}
    for run in args.runs:
        flags = lambda p: ["--eval", run, "--planner", p, "--eval_episodes", str(args.episodes), *shlex.split(args.extra),
                           "--device", "cpu"]
        cfgs, cells = {p: parse_args(flags(p))[0] for p in args.planners}, {}
        wm, agent = _load_for_eval(cfgs[args.planners[0]], run)   # once per run: the planner does not change what is built
        for planner, cfg in cfgs.items():
            result = run_eval(cfg, wm, agent)   # train.py --eval's episodes and random numbers
            cells[planner] = result
            if out_dir:
                name = f"eval{cfg.eval_episodes}-{Path(run).name}-{planner}{args.tag}.json"
                (out_dir / name).write_text(json.dumps(result, indent=2) + "\n")
        rows[run] = {p: c["eval_return_mean"] for p, c in cells.items()}
        print(f"| {run} | " + " | ".join(f"{c['eval_return_mean']:.1f} +- {c['eval_return_std']:.1f}"
                                         for c in cells.values()) + " |", flush=True)
    if len(rows) > 1:
        mean = {p: statistics.fmean(r[p] for r in rows.values()) for p in args.planners}
        print(f"| mean of {len(rows)} runs | " + " | ".join(f"{m:.1f}" for m in mean.values()) + " |")
    print(json.dumps({"episodes": args.episodes, "extra": args.extra, "runs": rows}))


# ----------------------------------------------------------------------------------------------
# noreward: what the actor's own terms do before any reward has been seen (results/sweep.md)
# ----------------------------------------------------------------------------------------------

def bench_noreward(args):
    """Actor-critic updates on one batch of posterior states of an untrained world model, whose reward and
    critic heads are zero-initialised (as DreamerV3's): every imagined reward, value and return is 0 (to float
    rounding: the mean of a uniform two-hot over symmetric bins), as in a sparse-reward task before the first
    reward. The actor loss is then L_div + L_cst - eta * H alone (Eq. 5 with V^lambda = 0), and this prints what
    it does to pi_phi2's |mean| (tanh: 1 = saturated) and std at the real states and to the prompts' density,
    every --every updates, for each flag set."""
    from config import parse_args
    env = envs.make_env(args.task)
    obs_shape, action_dim = env.obs_shape, env.action_dim
    env.close()
    print(f"{args.task} sizes (obs {obs_shape}, {action_dim} action dims), untrained world model: reward = value = 0; "
          f"|mean| / std / prompt density of pi_phi2 at the real states, per update")
    cell = lambda t: f"{t['mean_abs']:.2f} / {t['std']:.2f}" + (f" / {t['density']:.2f}" if t["density"] is not None else "")
    rows = {}
    for name in args.sets:
        cfg, _ = parse_args(["--task", args.task, *SWEEP_SETS[name], "--device", "cpu"])
        torch.manual_seed(args.seed)
        wm, agent = build(cfg, obs_shape, action_dim)
        g = torch.Generator().manual_seed(args.seed)
        batch = fake_replay(obs_shape, action_dim).sample(cfg.batch_size, cfg.batch_length, g)
        post = posterior_states(wm, batch, g)
        trace = []
        for i in range(args.updates + 1):
            m = agent.update(wm, post, g, rewarded=False)        # no reward yet, as the heads say
            assert abs(m["imag_return"]) < 1e-4, "the untrained heads should predict 0"
            if i % args.every == 0:
                trace.append({"update": i, "mean_abs": m["action_mean_abs_start"], "std": m["action_std_start"],
                              "density": m.get("prompt_density")})
        rows[name] = trace
        print(f"{name}: " + "   ".join(f"{t['update']}: {cell(t)}" for t in trace), flush=True)
    print(json.dumps({"task": args.task, "updates": args.updates, "sets": rows}))


# ----------------------------------------------------------------------------------------------
# smcrank: do SMC's weights pick the particles that really do better? (results/sweep.md)
# ----------------------------------------------------------------------------------------------

class _Recorder:
    """Stands in for a function and keeps what it returns. For planner.sample_action: SMC samples one
    [N_p, D] action per planning step, so particle n's L actions are calls[h][n] (SMC without
    --smc_resample keeps its particles in place). For the agent's value and the world model's reward
    mean: v(s_0), then per step r_h and v(s_{h+1}), each [N_p] (plus the [1] value at the real state
    that Acting logs). `args` keeps each call's positional arguments (sample_action's mean and std)."""

    def __init__(self, fn):
        self.fn, self.calls, self.args = fn, [], []

    def __call__(self, *args, **kwargs):
        out = self.fn(*args, **kwargs)
        self.calls.append(out)
        self.args.append(args)   # for sample_action: (mean, std, generator) of the call
        return out


def drawn_vs_particles(actions, mean, std, index):
    """Is the particle SMC draws a typical sample of its policy? Of its first action against all N_p
    particles' first actions (actions [N_p, D], clipped to [-1, 1]; mean, std [N_p, D] of pi_phi2 at s_t):
    the drawn one's value minus the particles' mean, for |a| (averaged over D), the share of its dimensions
    at the edge of the box (|a| = 1) and z^2 = ((a - mean) / std)^2 (averaged over D; 1 for an unclipped
    Normal sample). 0, 0, 0 in expectation when the draw does not depend on the action."""
    return tuple((x[index] - x.mean()).item() for x in _action_stats(actions, mean, std))


def _action_stats(a, mean, std):
    """Per particle [N_p]: |a|, the share of dimensions at the edge of the box, z^2 (means over D)."""
    return a.abs().mean(-1), (a.abs() >= 1.0).float().mean(-1), (((a - mean) / std) ** 2).mean(-1)


def _snapshot(env):
    """A DMC env's whole episode state: all of MuJoCo's data (the solver's warm start too, so that the
    episode goes on bit for bit as without the detour), the suite's step counter and its flag "the
    episode ended, reset on the next step", the task's random state, the wrapper's counters."""
    import mujoco
    physics = env.dmc.physics
    data = mujoco.MjData(physics.model.ptr)
    mujoco.mj_copyData(data, physics.model.ptr, physics.data.ptr)
    return (data, env.dmc._step_count, env.dmc._reset_next_step, env.dmc.task.random.get_state(),
            env._frames, env._done, env._obs)


def _restore(env, snap):
    """Put a DMC env back where `_snapshot` found it."""
    import mujoco
    data, env.dmc._step_count, env.dmc._reset_next_step, random_state, env._frames, env._done, env._obs = snap
    env.dmc.task.random.set_state(random_state)
    mujoco.mj_copyData(env.dmc.physics.data.ptr, env.dmc.physics.model.ptr, data)


def _ranks(x):
    """Ranks 0 .. N-1 of x [N], tied values sharing their mean rank: the correlation of two such rank
    vectors is Spearman's (with ties, as reward sums of 0/1 rewards have). NaN when x is constant."""
    less = (x[None, :] < x[:, None]).sum(1)                 # [N]: how many are below x_i
    same = (x[None, :] == x[:, None]).sum(1)                # [N]: how many equal x_i (x_i included)
    return less + (same - 1) / 2


def _rank_corr(x, y):
    """Spearman's rank correlation of x and y [N] (NaN when either is constant)."""
    return torch.corrcoef(torch.stack([_ranks(x), _ranks(y)]))[0, 1].item()


def _median_defined(xs):
    """The median of the values that are not NaN (a rank correlation is undefined where one side is
    constant: every particle's reward sum 0, say) and how many there were."""
    xs = [x for x in xs if not math.isnan(x)]
    return (statistics.median(xs) if xs else float("nan")), len(xs)


def _load_for_eval(cfg, run):
    """The world model and agent of a run's checkpoint, built for `cfg` as `train.py --eval DIR` builds them."""
    from train import load_trained
    env, wm, agent = load_trained(cfg, run)
    env.close()
    return wm, agent


def _real_log_w(env, state, actions, wm, agent, gamma, generator):
    """Eq. 6's log w of each particle from the real env: its L actions [L, N_p, D] executed open-loop from
    the env's current state (restored after each particle and at the end), the real observations filtered
    from the real posterior `state` [1, ...] (one noise draw shared by the particles' posterior samples, so
    that their values differ through what they observed): log w over all L steps and over the first alone;
    None when a rollout reaches the end of the episode before L steps. Also returns the real rewards [L, N_p]."""
    L, N = actions.shape[:2]
    snap, rewards, observations = _snapshot(env), torch.zeros(L, N), []
    try:
        for n in range(N):
            _restore(env, snap)
            seen = []
            for h in range(L):
                obs, reward, done, _ = env.step(actions[h, n])
                rewards[h, n] = reward
                seen.append(obs)
                if done and h < L - 1:
                    return None
            observations.append(torch.stack(seen))
    finally:
        _restore(env, snap)
    with torch.inference_mode():
        s = {k: v.expand(N, *v.shape[1:]) for k, v in state.items()}
        values = [agent.value(wm.rssm.feat(s))]
        seen = torch.stack(observations, 1)                                   # [L, N_p, obs]
        for h in range(L):
            # one Gumbel noise for all particles' posterior samples (common random numbers): their values
            # differ through what they observed, not through the luck of the filter's draws
            noise = gumbel_noise(seen.new_empty(wm.rssm.groups, wm.rssm.classes), generator)
            s, _ = wm.rssm.obs_step(s, actions[h], wm.embed(seen[h]), torch.zeros(N, dtype=torch.bool), generator,
                                    with_prior=False, noise=noise.expand(N, -1, -1))
            values.append(agent.value(wm.rssm.feat(s)))
        values = torch.stack(values)                                          # [L+1, N_p]
    # the first step alone is the one action that is executed, before open-loop actions drift from the
    # states they were sampled for
    return smc_log_weights(rewards, values, gamma), smc_log_weights(rewards[:1], values[:2], gamma), rewards


def bench_smcrank(args):
    """Do SMC's weights pick the particles that really do better? One evaluation episode per run, acted with
    SMC (train.py --eval's env and generator seeds; on CPU). At every --every-th decision, each of the N_p
    particles' L imagined actions is executed open-loop in the real environment from the same state (saved
    and restored, so that the episode goes on bit for bit as without the detour), the real observations are
    filtered through the world model (q(s | o), on a generator of its own), and Eq. 6's log w is computed
    again from the real rewards and the critic's values at those real posterior states.

    Per run: the rank correlation (Spearman) of the imagined and the real log w over the particles; what the
    draw gains in real log w, E_{n ~ softmax(log w)}[real_n] - mean_n real_n, in reward units (0: no better
    than a particle drawn uniformly, which is what the policy alone would act), with its standard error over
    the states; what the best particle would gain (a perfect ranking); the spread of the real log w; how much
    higher the imagined log w are (with --smc_loglik they hold the policy's log-likelihood too); and the
    same for the real first step's advantage r_0 + gamma v(s_1) - v(s_0) alone (the action that is executed,
    before the open-loop actions drift from the states they were sampled for).

    Which part of log w carries the ranking: log w = (sum_h r_h) + (sum_h gamma v(s_{h+1}) - v(s_h)). The
    last three columns rank each part alone, imagined against real (the median over the states where both
    sides vary, their number in brackets): the reward model's sum over the L steps, the critic's part, and
    the imagined first step's own advantage against the real one.

    Is the executed action a typical sample of the policy (the last three columns, over every decision of
    the episode, +- their standard error): the drawn particle's first action minus the mean of all N_p
    first actions, in |a|, in the share of dimensions at the edge of the box and in z^2 under pi_phi2
    (`drawn_vs_particles`; the particles' own means are in the JSON line as all_abs, all_edge, all_z2). A
    draw that picked, say, bolder actions would show here even where the ranking columns say nothing."""
    import planner as planner_module
    from config import parse_args
    from train import Acting, env_options, eval_generator
    print("| run | states | rank corr. (median) | draw's gain | best particle's gain | std of real log w | "
          "imagined - real log w | ESS (median) | first step: rank corr. | first step: draw's gain | first step: std | "
          "rewards alone: rank corr. | critic's part alone: rank corr. | imagined vs real first step: rank corr. | "
          "executed - all particles: abs(a) | the same: share at the edge | the same: z^2 |")
    print("| --- " * 17 + "|")
    rows = {}
    for run in args.runs:
        cfg, _ = parse_args(["--eval", run, "--planner", "smc", *shlex.split(args.extra), "--device", "cpu"])
        if cfg.smc_resample:
            raise SystemExit("smcrank: --smc_resample moves particles between steps; run it without")
        if cfg.n_p < 2:
            raise SystemExit("smcrank: a ranking needs --n_p 2 or more particles")
        wm, agent = _load_for_eval(cfg, run)
        env = envs.make_env(cfg.task, seed=cfg.seed + EVAL_SEED_OFFSET, **env_options(cfg))
        if not hasattr(env, "dmc"):
            raise SystemExit(f"smcrank: DeepMind Control tasks only (it saves and restores their MuJoCo state); got {cfg.task}")
        acting = Acting(wm, make_planner(cfg, wm, agent), env.action_dim, torch.device("cpu"))
        generator, filter_gen = eval_generator(cfg), torch.Generator().manual_seed(1)
        recorder = _Recorder(planner_module.sample_action)
        # the planner's imagined v(s_h) and r_h, per particle (instance attributes shadow the methods)
        agent.value, wm.reward.mean = value_rec, reward_rec = _Recorder(agent.value), _Recorder(wm.reward.mean)
        # in reward units: the planner's log w times the divisor it applied (--smc_temp, --smc_retnorm)
        divisor = lambda: cfg.smc_temp * (agent.retnorm.scale() if cfg.smc_retnorm else 1.0)
        m = {k: [] for k in ("corr", "gain", "best", "std", "optimism", "ess", "corr_first", "gain_first", "std_first",
                             "corr_rewards", "corr_critic", "corr_first_alone", "drawn_abs", "drawn_edge", "drawn_z2",
                             "all_abs", "all_edge", "all_z2")}
        obs, done, t, ret = env.reset(), False, 0, 0.0
        acting.reset()
        planner_module.sample_action = recorder
        try:
            while not done:
                for rec in (recorder, value_rec, reward_rec):
                    rec.calls.clear()
                    rec.args.clear()
                action, info = acting(obs, generator)
                # at every decision: the executed first action against all N_p particles' first actions
                first, (mean, std) = recorder.calls[0], recorder.args[0][:2]
                for key, x in zip(("drawn_abs", "drawn_edge", "drawn_z2"),
                                  drawn_vs_particles(first, mean, std, int(info["index"]))):
                    m[key].append(x)
                for key, x in zip(("all_abs", "all_edge", "all_z2"), _action_stats(first, mean, std)):
                    m[key].append(x.mean().item())   # the particles' own level, for scale
                if t % args.every == 0 and len(m["corr"]) < args.states:
                    # the planner's own parts of log w: v(s_0), then v(s_1) .. v(s_L) [L+1, N_p] and r_0 .. r_{L-1}
                    # [L, N_p] (taken before the real rollouts, which call the critic too)
                    values = torch.stack([v for v in value_rec.calls if v.shape[0] == cfg.n_p])
                    rewards = torch.stack(reward_rec.calls)
                    real_log_w = _real_log_w(env, acting.state, torch.stack(recorder.calls), wm, agent, cfg.gamma, filter_gen)
                    if real_log_w is not None:   # None: a rollout reached the end of the episode within L steps
                        real, real_first, real_rewards = real_log_w
                        imagined = info["log_weights"]
                        w = torch.softmax(imagined, 0)                         # the draw's probabilities
                        imag_sum, real_sum = rewards.sum(0), real_rewards.sum(0)
                        m["corr_rewards"].append(_rank_corr(imag_sum, real_sum))
                        m["corr_critic"].append(_rank_corr(smc_log_weights(rewards, values, cfg.gamma) - imag_sum,
                                                           real - real_sum))
                        m["corr_first_alone"].append(_rank_corr(smc_log_weights(rewards[:1], values[:2], cfg.gamma),
                                                                real_first))
                        m["corr"].append(_rank_corr(imagined, real))
                        m["gain"].append(((w * real).sum() - real.mean()).item())
                        m["best"].append((real.max() - real.mean()).item())
                        m["std"].append(real.std().item())
                        m["optimism"].append((imagined * divisor() - real).mean().item())
                        m["ess"].append(info["ess"].item())
                        m["corr_first"].append(_rank_corr(imagined, real_first))
                        m["gain_first"].append(((w * real_first).sum() - real_first.mean()).item())
                        m["std_first"].append(real_first.std().item())
                obs, reward, done, _ = env.step(action)
                ret, t = ret + reward, t + 1
        finally:
            planner_module.sample_action = recorder.fn
            del agent.value, wm.reward.mean            # the methods again
            env.close()
        if not m["corr"]:
            raise SystemExit(f"smcrank: no state of {run}'s episode had {cfg.plan_horizon} steps left")
        n = len(m["corr"])
        r = rows[run] = {
            "states": n, "rank_corr_median": statistics.median(m["corr"]), "gain_draw": statistics.fmean(m["gain"]),
            "gain_draw_sem": statistics.stdev(m["gain"]) / math.sqrt(n) if n > 1 else float("nan"),
            "gain_best": statistics.fmean(m["best"]), "real_std": statistics.fmean(m["std"]),
            "imagined_minus_real": statistics.fmean(m["optimism"]), "ess_median": statistics.median(m["ess"]),
            "rank_corr_first_median": statistics.median(m["corr_first"]), "gain_draw_first": statistics.fmean(m["gain_first"]),
            "real_first_std": statistics.fmean(m["std_first"]), "episode_return": ret}
        for key in ("corr_rewards", "corr_critic", "corr_first_alone"):
            r[f"rank_{key}_median"], r[f"rank_{key}_states"] = _median_defined(m[key])
        for key in ("drawn_abs", "drawn_edge", "drawn_z2"):   # over all decisions of the episode
            r[key], r[f"{key}_sem"] = statistics.fmean(m[key]), statistics.stdev(m[key]) / math.sqrt(len(m[key]))
        for key in ("all_abs", "all_edge", "all_z2"):
            r[key] = statistics.fmean(m[key])
        drawn = " | ".join(f"{r[key]:+.3f} +- {r[f'{key}_sem']:.3f}" for key in ("drawn_abs", "drawn_edge", "drawn_z2"))
        parts = " | ".join(f"{r[f'rank_{key}_median']:.2f} ({r[f'rank_{key}_states']})"
                           for key in ("corr_rewards", "corr_critic", "corr_first_alone"))
        print(f"| {run} | {n} | {r['rank_corr_median']:.2f} | {r['gain_draw']:.2f} +- {r['gain_draw_sem']:.2f} | "
              f"{r['gain_best']:.2f} | {r['real_std']:.2f} | {r['imagined_minus_real']:.2f} | {r['ess_median']:.1f} | "
              f"{r['rank_corr_first_median']:.2f} | {r['gain_draw_first']:.3f} | {r['real_first_std']:.3f} | {parts} | {drawn} |",
              flush=True)
    print(json.dumps({"every": args.every, "extra": args.extra, "runs": rows}))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("planning", help="planning latency per call (Fig. 12 analogue)")
    p.add_argument("--calls", type=int, default=30)
    p.add_argument("--device", default="cpu")
    p = sub.add_parser("throughput", help="ms per update, env frames per second")
    p.add_argument("--updates", type=int, default=20)
    p.add_argument("--sizes", nargs="+", default=["tiny", "paper"], choices=sorted(PRESETS))
    p.add_argument("--device", default="cpu")
    p.add_argument("--compile", action="store_true", help="with --compile (torch.compile of the world-model loss)")
    p = sub.add_parser("learn", help="learning runs over tasks x variants x seeds, then a results table")
    p.add_argument("--tasks", nargs="+", default=["cartpole_balance"])
    p.add_argument("--variants", nargs="+", default=["focus", "dreamer"], choices=sorted(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--eval_every", type=int, default=LEARN_DEFAULTS["eval_every"])
    p.add_argument("--eval_episodes", type=int, default=LEARN_DEFAULTS["eval_episodes"])
    p.add_argument("--runs", default="runs/learn", help="where the runs go (one folder each)")
    p.add_argument("--results", default="results", help="where the table and curves go")
    p.add_argument("--collect_only", action="store_true", help="only tabulate the runs that exist")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (one torch thread each when > 1)")
    p = sub.add_parser("sweep", help="flag sets x tasks x seeds: final and AUC returns per wall-clock minute")
    p.add_argument("--sets", nargs="+", default=["defaults", "flat"], choices=sorted(SWEEP_SETS))
    p.add_argument("--tasks", nargs="+", default=["walker_stand", "cartpole_balance"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--steps", type=int, default=30_000)
    p.add_argument("--eval_every", type=int, default=10_000)
    p.add_argument("--eval_episodes", type=int, default=3)
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (one torch thread each when > 1)")
    p.add_argument("--runs", default="runs/sweep", help="where the runs go (one folder each)")
    p.add_argument("--table", default="", help="also write the table to this file")
    p.add_argument("--collect_only", action="store_true", help="only tabulate the runs that exist")
    p = sub.add_parser("targets", help="the results' headline table (returns, FOCUS / flat ratios) from committed run logs")
    p.add_argument("--logs", default="results/run_logs", help="folder with sweep/, alone/ and reacher_eval20/")
    p.add_argument("--tasks", nargs="+", default=list(TARGET_TASKS))
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="only these seeds (default: every seed logged)")
    p = sub.add_parser("random", help="random-policy returns on the evaluation seed")
    p.add_argument("--tasks", nargs="+", default=["cartpole_balance"])
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--action_repeat", type=int, default=2)
    p = sub.add_parser("probe", help="a trained run's policy std per imagination step, and which loss term moves it")
    p.add_argument("runs", nargs="+", help="run directories with checkpoint.pt and config.json")
    p.add_argument("--seed", type=int, default=0, help="seed of the replay batch and the imagination")
    p = sub.add_parser("wmfit", help="fit a fresh world model on a run's replay: how fast it learns what the reward needs")
    p.add_argument("run", help="run directory with checkpoint.pt and config.json")
    p.add_argument("--updates", type=int, default=3000)
    p.add_argument("--every", type=int, default=1000, help="report every this many updates")
    p.add_argument("--set", nargs="*", default=[], metavar="NAME=NUMBER", help="config changes, e.g. wm_lr=1e-3")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("acfit", help="fresh actor-critics trained on a run's frozen world model and replay: learner or data?")
    p.add_argument("run", help="run directory with checkpoint.pt and config.json")
    p.add_argument("--sets", nargs="+", default=["flat", "defaults"], choices=sorted(SWEEP_SETS),
                   help="flag sets (bench.py sweep's) applied on top of the run's own config for the fresh agent")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--updates", type=int, default=1500)
    p.add_argument("--episodes", type=int, default=5, help="evaluation episodes per planner")
    p.add_argument("--extra", default="", help='flags added to every set, e.g. --extra "--n_c 4"')
    p = sub.add_parser("planeval", help="trained runs' checkpoints evaluated with several planners on the same episodes")
    p.add_argument("runs", nargs="+", help="run directories with checkpoint.pt and config.json")
    p.add_argument("--planners", nargs="+", default=["smc", "policy"], choices=["smc", "cem", "mppi", "policy"])
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per planner")
    p.add_argument("--extra", default="", help='flags for every evaluation, e.g. --extra "--smc_retnorm true"')
    p.add_argument("--out", default="", help="also write one JSON file per run and planner into this folder")
    p.add_argument("--tag", default="", help="appended to the JSON files' names, e.g. --tag=-retnorm")
    p = sub.add_parser("noreward", help="actor-critic updates with every reward and value 0: what L_div, L_cst, H do alone")
    p.add_argument("--task", default="finger_spin", help="whose observation and action sizes (and control units: one per dim)")
    p.add_argument("--sets", nargs="+", default=["focus_tr64_retnorm_s64", "focus_tr64_retnorm_s64_no_div_cst",
                                                 "focus_tr64_retnorm_s64_gate"],
                   choices=sorted(SWEEP_SETS), help="flag sets (bench.py sweep's)")
    p.add_argument("--updates", type=int, default=400)
    p.add_argument("--every", type=int, default=50, help="print every this many updates")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("smcrank", help="do SMC's weights rank its particles by what they really get? (real rollouts)")
    p.add_argument("runs", nargs="+", help="run directories with checkpoint.pt and config.json")
    p.add_argument("--states", type=int, default=100, help="real states per run (from one evaluation episode)")
    p.add_argument("--every", type=int, default=4, help="one state every this many decisions")
    p.add_argument("--extra", default="", help='flags for the planner, e.g. --extra "--smc_temp 2"')
    args = parser.parse_args(argv)
    {"planning": bench_planning, "throughput": bench_throughput, "learn": bench_learn,
     "random": bench_random, "sweep": bench_sweep, "targets": bench_targets, "probe": bench_probe, "noreward": bench_noreward,
     "wmfit": bench_wmfit, "acfit": bench_acfit, "planeval": bench_planeval,
     "smcrank": bench_smcrank}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
