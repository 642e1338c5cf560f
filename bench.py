"""Benchmarks that print their figures. Never run by the test suite.

    python bench.py planning      # latency per planning call: smc, cem, mppi, policy; horizons 1..16 (Fig. 12)
    python bench.py throughput    # ms (and GFLOP) per world-model / actor-critic update, each preset; env frames/s
    python bench.py learn --tasks cartpole_balance --variants focus dreamer --seeds 0 1 2 --steps 50000
                                  # runs train.py for every (task, variant, seed), then tabulates and plots
    python bench.py sweep --sets defaults flat --tasks walker_stand --seeds 0 1 2 --steps 50000
                                  # runs train.py for every (flag set, task, seed), then tabulates final and AUC returns
    python bench.py targets --rung 100000
                                  # the rung table from the committed run logs (results/run_logs/rung/):
                                  # FOCUS and flat on 10-episode evaluations at 100K (or 50K) frames, FOCUS / flat
    python bench.py targets --rung 100000 --obs pixels
                                  # the same from pixels (results/run_logs/rung_pixels/, runs with --config tiny_pixels)
    python bench.py frontier      # pixel runs: return against wall-clock minutes per setting (pixels_frontier_*.png)
    python bench.py targets       # the 50K table of the sweep sets (3-episode finals), the defaults' cells
    python bench.py random --tasks cartpole_balance humanoid_stand
                                  # return of uniform random actions on the evaluation seeds (a baseline)
    python bench.py fasttd3       # fasttd3.py: ms per critic / actor update and env transitions/s, both presets
    python bench.py render        # ms per rendered frame: image sizes x shadows / reflections / skybox / multisampling

Each command prints a table and, as its LAST line, one JSON object with the headline figures.
The models are untrained: the cost of a planning call or an update does not depend on the weights.
What a trained run's learner, world model and planner do is diagnose.py's (probe, wmfit, acfit, planeval,
smcrank, noreward).
"""
import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path

import torch

import envs
from focus import Focus
from planner import make_planner
from config import PRESETS, Config, load_config
from replay import Replay
from train import eval_seeds, read_metrics, update
from world_model import WorldModel


def build(cfg, obs_shape, action_dim, device="cpu"):
    wm = WorldModel(obs_shape, action_dim, cfg).to(device)
    agent = Focus(wm.rssm.feat_dim, action_dim, [[i] for i in range(action_dim)], cfg).to(device)
    return wm, agent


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
        agent.update(wm, post, torch.Generator(device=device).manual_seed(0))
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
        obs, gen = torch.randn(1, 67), torch.Generator(device=args.device).manual_seed(0)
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
    print(f"{'preset':>11} {'obs':>7} {'B x T':>7} {'starts':>7} {'N_c':>4} {'ms wm':>8} {'ms ac':>8} {'updates/s':>10}")
    for name in args.sizes:
        cfg = Config(**{**PRESETS[name], "device": args.device, "compile": args.compile})
        obs_shape = (3, cfg.size, cfg.size) if cfg.obs == "pixels" else (67,)
        torch.manual_seed(0)
        wm, agent = build(cfg, obs_shape, 21, args.device)
        replay = fake_replay(obs_shape, 21)
        gens = {"cpu": torch.Generator().manual_seed(0), "model": torch.Generator(device=args.device).manual_seed(0)}
        calls = args.updates if name != "paper" else max(2, args.updates // 10)
        ms = [update(cfg, wm, agent, replay, gens, torch.device(args.device)) for _ in range(calls + 1)][1:]
        wm_ms = statistics.median(m["ms_wm_update"] for m in ms)
        ac_ms = statistics.median(m["ms_ac_update"] for m in ms)
        starts = cfg.imag_starts or cfg.batch_size * cfg.batch_length
        print(f"{name:>11} {cfg.obs:>7} {cfg.batch_size:>3}x{cfg.batch_length:<3} {starts:>7} {cfg.n_c:>4} "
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
        obs, _, _, _ = env.step(acting(obs[None], gen)[0][0])
        frames += env.action_repeat
    out["humanoid_smc_acting_fps"] = round(frames / (time.perf_counter() - t), 1)
    print(f"humanoid_walk env frames/s: random actions {out['humanoid_random_fps']}, "
          f"acting with SMC (tiny, no updates) {out['humanoid_smc_acting_fps']}")
    print(json.dumps(out))


# ----------------------------------------------------------------------------------------------
# render: ms per frame for each image size and scene option (pixel observations, videos)
# ----------------------------------------------------------------------------------------------

RENDER_SETTINGS = {   # name -> (render_flag_overrides, offscreen multisamples: 4 is MuJoCo's default, the DMC models')
    "default": ({}, 4),
    "no shadow": ({"shadow": False}, 4),
    "no reflection": ({"reflection": False}, 4),
    "no skybox": ({"skybox": False}, 4),
    "all three off": (envs.RENDER_FLAGS, 4),
    "all three off, no multisampling (envs.py)": (envs.RENDER_FLAGS, envs.RENDER_OFFSAMPLES),
}


def bench_render(args):
    """Median ms per frame of physics.render (dm_control's, which keeps its renderer between calls) and of a
    mujoco.Renderer made once and reused, per size and scene setting, after a warm-up; one image of each setting
    at 64x64 (upscaled 4x, nearest) in --images. Then the pixel observation (envs.supersampled) per size, with an image
    of it and of the plain render at each size."""
    import cv2
    out, images = {}, Path(args.images)
    images.mkdir(parents=True, exist_ok=True)
    print(f"{args.task}: ms per frame (median of {args.frames}), torch threads {torch.get_num_threads()}")
    print(f"{'setting':>36} " + " ".join(f"{s:>7}" for s in args.sizes) + f" {'Renderer 64':>12}")
    for name, (flags, samples) in RENDER_SETTINGS.items():
        env = envs.make_env(args.task, seed=0)
        env.reset()
        for _ in range(20):
            env.step(torch.zeros(env.action_dim))
        physics = env.dmc.physics
        physics.model.vis.quality.offsamples = samples   # before this env's first image
        cells = []
        for size in args.sizes:
            render = lambda: physics.render(size, size, camera_id=env.camera, render_flag_overrides=flags)
            cells.append(median_ms(render, args.frames))
            out[f"{name}/{size}"] = round(cells[-1], 2)
        renderer = envs.scene_renderer(physics.model.ptr, 64, flags, samples)   # mujoco's own, reused
        def draw():
            renderer.update_scene(physics.data.ptr, camera=env.camera)
            return renderer.render()
        cells.append(median_ms(draw, args.frames))
        out[f"{name}/Renderer64"] = round(cells[-1], 2)
        image = physics.render(64, 64, camera_id=env.camera, render_flag_overrides=flags)
        slug = name.split(" (")[0].replace(" ", "_").replace(",", "")
        cv2.imwrite(str(images / f"{args.task}_{slug}.png"),
                    cv2.cvtColor(cv2.resize(image, (256, 256), interpolation=cv2.INTER_NEAREST), cv2.COLOR_RGB2BGR))
        renderer.close()
        env.close()
        print(f"{name:>36} " + " ".join(f"{c:7.1f}" for c in cells[:-1]) + f" {cells[-1]:12.1f}")
    # the pixel observation: the envs.py setting at twice the side, 2 x 2 means (envs.supersampled); an image of it
    # and of the plain render beside it at each size, to see what the supersampling keeps
    env = envs.make_env(args.task, seed=0)
    env.reset()
    for _ in range(20):
        env.step(torch.zeros(env.action_dim))
    save = lambda image, name: cv2.imwrite(str(images / f"{args.task}_{name}.png"), cv2.cvtColor(
        cv2.resize(image.numpy(), (256, 256), interpolation=cv2.INTER_NEAREST), cv2.COLOR_RGB2BGR))
    cells = []
    for size in args.sizes:
        cells.append(median_ms(lambda: envs.supersampled(env.render, size), args.frames))
        out[f"observation/{size}"] = round(cells[-1], 2)
        save(env.render(size), f"{size}_plain")
        save(envs.supersampled(env.render, size).permute(1, 2, 0), f"{size}_supersampled")
    env.close()
    print(f"{'observation (2x side, 2x2 means)':>36} " + " ".join(f"{c:7.1f}" for c in cells))
    print(json.dumps(out))


# ----------------------------------------------------------------------------------------------
# fasttd3: ms per update and env transitions per second of fasttd3.py's presets
# ----------------------------------------------------------------------------------------------

def bench_fasttd3(args):
    """For each preset and both variants: ms per critic update and per actor update on a batch of the preset's
    size (random data, untrained nets: the cost does not depend on the weights), and the env transitions per
    second of stepping the preset's environments with random actions, in this process and one per process."""
    import dataclasses as dc
    import fasttd3
    out = {}
    env = envs.make_env(args.task)
    obs_dim, D, units = env.obs_shape[0], env.action_dim, env.control_units
    env.close()
    print(f"{args.task}: {obs_dim} observations, {D} actions; device {args.device}, torch threads {torch.get_num_threads()}")
    print(f"{'preset':>8} {'variant':>14} {'envs':>5} {'batch':>6} {'ms critic':>10} {'ms actor':>9} {'ms / vector step':>17}")
    for preset in args.presets:
        for pref in ("off", "on"):
            cfg = dc.replace(fasttd3.TD3Config(**fasttd3.PRESETS[preset]), preference=pref, device=args.device)
            torch.manual_seed(0)
            agent = fasttd3.FastTD3(obs_dim, D, units, cfg).to(args.device)
            B, g = cfg.batch_size, torch.Generator(device=args.device).manual_seed(0)
            batch = {"obs": torch.randn(B, obs_dim, device=args.device), "next_obs": torch.randn(B, obs_dim, device=args.device),
                     "action": torch.rand(B, D, device=args.device) * 2 - 1, "reward": torch.rand(B, device=args.device),
                     "discount": torch.ones(B, device=args.device)}
            sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
            critic = median_ms(lambda: (agent.update_critic(batch, g), sync()), args.updates)
            actor = median_ms(lambda: (agent.update_actor(batch, g), sync()), args.updates)
            name = "FastTD3-FOCUS" if pref == "on" else "FastTD3"
            step = cfg.num_updates * critic + cfg.num_updates / cfg.policy_frequency * actor
            print(f"{preset:>8} {name:>14} {cfg.num_envs:>5} {B:>6} {critic:10.2f} {actor:9.2f} {step:17.1f}")
            out[f"{preset}_{pref}_ms_critic"], out[f"{preset}_{pref}_ms_actor"] = round(critic, 2), round(actor, 2)
    for preset in args.presets:
        n = fasttd3.TD3Config(**fasttd3.PRESETS[preset]).num_envs
        vec = envs.make_vec_env(args.task, list(range(n)), autoreset=True)
        vec.reset()
        t, steps = time.perf_counter(), max(1, args.env_transitions // n)
        for _ in range(steps):
            vec.step(torch.rand(n, D) * 2 - 1)
        out[f"{preset}_env_transitions_per_s"] = round(steps * n / (time.perf_counter() - t), 1)
        vec.close()
        # the same envs split over two worker processes (one per core), stepped through pipes
        import multiprocessing as mp
        ctx = mp.get_context("fork")
        pipes, workers = [], []
        for half in (list(range(0, n, 2)), list(range(1, n, 2))):
            here, there = ctx.Pipe()
            w = ctx.Process(target=_env_worker, args=(there, args.task, half), daemon=True)
            w.start()
            pipes.append((here, len(half)))
            workers.append(w)
        for pipe, _ in pipes:
            pipe.recv()                                   # each worker's first observations
        t = time.perf_counter()
        for _ in range(steps):
            for pipe, k in pipes:
                pipe.send(torch.rand(k, D) * 2 - 1)
            torch.cat([pipe.recv()[0] for pipe, _ in pipes])
        out[f"{preset}_env_transitions_per_s_2proc"] = round(steps * n / (time.perf_counter() - t), 1)
        for (pipe, _), w in zip(pipes, workers):
            pipe.send(None)
            w.join()
        print(f"{preset}: {n} envs, random actions: {out[f'{preset}_env_transitions_per_s']} transitions/s in this "
              f"process, {out[f'{preset}_env_transitions_per_s_2proc']} in two worker processes "
              f"(action repeat 2: twice as many frames)")
    print(json.dumps(out))


def _env_worker(conn, task, seeds):
    """A worker process of bench_fasttd3: steps a VecEnv of `seeds` for every batch of actions it receives."""
    vec = envs.make_vec_env(task, seeds, autoreset=True)
    conn.send(vec.reset())
    while (actions := conn.recv()) is not None:
        conn.send(vec.step(actions))
    vec.close()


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
    return Path(args.runs) / f"{task}-{variant}-s{seed}"


def bench_learn(args):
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


# The three values the tiny defaults moved to, named by the FOCUS sets run at them, so that those sets
# keep measuring what their logs measured if a default moves again (the flat sets name their two by hand:
# --div_cst_retnorm does nothing without L_div and L_cst, and their logged command lines leave it out).
AT_64 = {"--train_ratio": "64", "--div_cst_retnorm": "true", "--imag_starts": "64"}


def at_64(*flags):
    """flags, plus the value of each default in AT_64 that they do not name themselves"""
    return _pinned(AT_64, flags)


# The sets whose runs results/ reports. The experiments whose flags are gone (measured, not taken) are in
# results/sweep.md with the commit that ran them: `git checkout` that commit to rerun one.
SWEEP_SETS = {
    "defaults": [],                                                   # FOCUS
    "flat": ["--preference", "off"],                                  # DreamerV3's flat actor
    # The sets below that name --wm_lr 3e-4 were run while it was the tiny default (before the world
    # model's 1e-3); they name it so that a rerun measures the same configuration.
    "flat_wm3e4": at_32("--preference", "off", "--wm_lr", "3e-4"),
    # the walker_stand sweep of results/sweep.md (made while the actor's default was 1e-4)
    "focus_actor1e4": at_32("--actor_lr", "1e-4", "--candidate_action", "keep", "--div_std", "grad", "--wm_lr", "3e-4"),
    "flat_actor1e4": at_32("--preference", "off", "--actor_lr", "1e-4", "--wm_lr", "3e-4"),
    "flat_actor1e4_slowreg01": at_32("--preference", "off", "--actor_lr", "1e-4", "--slow_critic_scale", "0.1", "--wm_lr", "3e-4"),
    "flat_actor1e4_old": at_32("--preference", "off", "--actor_lr", "1e-4", "--wm_lr", "3e-4"),   # the same flags at an older commit
    "flat_actor3e4": at_32("--preference", "off", "--actor_lr", "3e-4", "--wm_lr", "3e-4"),
    # FOCUS: line 14 chooses the prompt, the trajectory continues with a fresh action of it (focus.Focus.imagine)
    "focus_resample": at_32("--candidate_action", "resample", "--div_std", "grad", "--wm_lr", "3e-4"),
    # L_div on the means only (its KLs see the std as a constant): L_div raises the std without bound
    "focus_div_std_detach": at_32("--div_std", "detach", "--candidate_action", "keep", "--wm_lr", "3e-4"),
    # (with wm_lr 3e-4: the tiny defaults of the time until the world model's 1e-3)
    "focus_div_std_detach_resample": at_32("--div_std", "detach", "--candidate_action", "resample", "--wm_lr", "3e-4"),
    # the world model's rate 1e-3 (the tiny default since): at 3e-4 its reward head on reacher_easy
    # predicts the mean reward for the first ~3,000 updates (`diagnose.py wmfit`), a 50K run's whole budget
    "flat_wm1e3": at_32("--preference", "off", "--wm_lr", "1e-3"),
    "focus_wm1e3": at_32("--wm_lr", "1e-3"),
    # where FOCUS loses to its flat variant (walker_stand, results/sweep.md): the prompt as input without the
    # choice among candidates (one candidate, so no L_div / L_cst either), and the choice without L_div / L_cst
    "focus_nc1": at_32("--n_c", "1"),
    "focus_no_div_cst": at_32("--div_scale", "0", "--cst_scale", "0"),
    # Fig. 5a's "w/o planning" on the sweep's footing: the same FOCUS, trained and evaluated with the policy alone
    "focus_no_planning": at_32("--planner", "policy"),
    # twice the updates per frame (at 32 the critic's value, and the imagined return it is trained on, stay below
    # the returns obtained; the speed work made room)
    "flat_tr64": at_32("--preference", "off", "--train_ratio", "64"),
    "focus_tr64": at_32("--train_ratio", "64"),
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
    # L_div and L_cst off until the returns spread (finger_spin), and off altogether (diagnose.py noreward)
    "focus_tr64_retnorm_s64_gate": at_64("--div_cst_gate", "true"),
    "focus_tr64_retnorm_s64_no_div_cst": at_64("--div_scale", "0", "--cst_scale", "0"),
    # collecting with the policy, planning at evaluation only (--collect policy): trains bit for bit as the
    # no-planning set of the same seed (evaluations draw from a generator of their own); its evaluations use SMC
    "focus_tr64_retnorm_s64_collect_policy": at_64("--collect", "policy"),
    # the above with L_div and L_cst off until the returns spread (finger_spin seed 0's prefill holds no reward):
    # the tiny defaults (FOCUS_DEFAULTS below)
    "focus_tr64_retnorm_s64_collect_policy_gate": at_64("--collect", "policy", "--div_cst_gate", "true"),
    # the flat variant acting with its policy, as DreamerV3 does (the sets above act through SMC)
    "flat_tr64_s64_no_planning": ["--preference", "off", "--planner", "policy", "--train_ratio", "64", "--imag_starts", "64"],
    # the flat variant collecting with its policy and evaluated through SMC: trains bit for bit as the set above;
    # the flat variant at the tiny defaults (FLAT_DEFAULTS below)
    "flat_tr64_s64_collect_policy": ["--preference", "off", "--collect", "policy", "--train_ratio", "64", "--imag_starts", "64"],
    # the critic's learning rate at 1e-3 (3e-4 at the defaults): a faster critic alone, at no cost in updates
    "flat_critic1e3": at_32("--preference", "off", "--critic_lr", "1e-3"),
    # L_div, L_cst divided by the return scale S as the return is (Eq. 5's 1 : 1 weighting against V^lambda)
    "focus_div_cst_retnorm": at_32("--div_cst_retnorm", "true"),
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
# The sweep sets whose runs are FOCUS and its flat variant at the tiny defaults (tests/test_bench.py checks that they
# resolve to the defaults): `bench.py targets` reports their cells as <task>/defaults and <task>/flat_defaults too.
FOCUS_DEFAULTS, FLAT_DEFAULTS = "focus_tr64_retnorm_s64_collect_policy_gate", "flat_tr64_s64_collect_policy"
# (label, sweep set) rows: each names what sets it apart, "/ S" = L_div and L_cst divided by the return scale;
# NAME:policy = the runs of NAME, their final checkpoints acting with the policy alone (final_returns)
TARGET_ROWS = [
    ("flat, defaults (collecting with its policy, SMC at evaluation; train_ratio 64, 64 imagination starts)",
     FLAT_DEFAULTS),
    ("flat, collecting with SMC (Algorithm 1 line 18; the defaults before the policy collected)", "flat_tr64_s64"),
    ("flat, trained and evaluated with its policy, as DreamerV3 (no planning)", "flat_tr64_s64_no_planning"),
    ("flat, train_ratio 64, 128 starts", "flat_tr64"),
    ("flat, train_ratio 32, 128 starts (the previous defaults)", "flat_wm1e3"),
    ("flat, train_ratio 32, 128 starts, --critic_lr 1e-3", "flat_critic1e3"),
    ("FOCUS, defaults (collecting with the policy, SMC at evaluation; train_ratio 64, 64 starts, / S, L_div and L_cst gated)",
     FOCUS_DEFAULTS),
    ("FOCUS, defaults, the same checkpoints acting with the policy alone (no planning)", f"{FOCUS_DEFAULTS}:policy"),
    ("FOCUS, the defaults without the gate (--div_cst_gate false; the defaults before it)",
     "focus_tr64_retnorm_s64_collect_policy"),
    ("FOCUS, collecting with SMC (Algorithm 1 line 18; the defaults before the policy collected)", "focus_tr64_retnorm_s64"),
    ("FOCUS without the gate, the same checkpoints acting with the policy alone (no planning)",
     "focus_tr64_retnorm_s64_collect_policy:policy"),
    ("FOCUS, trained and evaluated without planning (without the gate)", "focus_tr64_retnorm_s64_no_planning"),
    ("FOCUS, collecting with SMC, --div_cst_gate true", "focus_tr64_retnorm_s64_gate"),
    ("FOCUS, train_ratio 64, 128 starts, / S", "focus_tr64_retnorm"),
    ("FOCUS, train_ratio 64, 128 starts", "focus_tr64"),
    ("FOCUS, train_ratio 32, 128 starts (the previous defaults)", "focus_wm1e3"),
    ("FOCUS, the previous defaults trained without planning", "focus_no_planning"),
    ("FOCUS, train_ratio 32, 128 starts, / S", "focus_div_cst_retnorm"),
]
# (label, numerator set, denominator set, target): FOCUS / flat >= 0.95, with planning / without >= 1
TARGET_RATIOS = [
    ("FOCUS / flat, defaults", FOCUS_DEFAULTS, FLAT_DEFAULTS, 0.95),
    ("FOCUS with planning / without, defaults (the same checkpoints: planning at evaluation only)",
     FOCUS_DEFAULTS, f"{FOCUS_DEFAULTS}:policy", 1.0),
    ("FOCUS / flat, FOCUS without the gate", "focus_tr64_retnorm_s64_collect_policy", FLAT_DEFAULTS, 0.95),
    ("FOCUS with planning / without, without the gate (the same checkpoints)",
     "focus_tr64_retnorm_s64_collect_policy", "focus_tr64_retnorm_s64_collect_policy:policy", 1.0),
    ("FOCUS with planning, without the gate / trained and evaluated without planning (both without the gate)",
     "focus_tr64_retnorm_s64_collect_policy", "focus_tr64_retnorm_s64_no_planning", 1.0),
    ("FOCUS / flat, both collecting with SMC", "focus_tr64_retnorm_s64", "flat_tr64_s64", 0.95),
    ("FOCUS collecting with SMC / without planning", "focus_tr64_retnorm_s64", "focus_tr64_retnorm_s64_no_planning", 1.0),
    ("FOCUS / flat, both collecting with SMC, FOCUS with --div_cst_gate true", "focus_tr64_retnorm_s64_gate", "flat_tr64_s64", 0.95),
    ("FOCUS / flat, train_ratio 64, 128 starts (FOCUS / S)", "focus_tr64_retnorm", "flat_tr64", 0.95),
    ("FOCUS / flat, train_ratio 64, 128 starts", "focus_tr64", "flat_tr64", 0.95),
    ("FOCUS / flat, the previous defaults", "focus_wm1e3", "flat_wm1e3", 0.95),
    ("FOCUS with planning / without, the previous defaults", "focus_wm1e3", "focus_no_planning", 1.0),
]


def final_returns(logs, task, name, steps=50_000):
    """{seed: final return} of the committed runs of one (task, sweep set), in logs/sweep/ (side by side)
    and logs/alone/ (runs timed alone). NAME:policy is the same runs' final checkpoints acting with the policy
    alone on the same episodes (`diagnose.py planeval`; logs/reacher_eval20/*.policy.eval20.json on reacher_easy,
    logs/planning_eval/eval3-*-policy.json on 3 episodes elsewhere): without planning on the same training.

    The final return is the 20-episode evaluation in logs/reacher_eval20/ where there is one
    (`train.py --eval DIR --eval_episodes 20`), else the run's last evaluation (3 episodes; the few
    walker_stand runs re-evaluated in logs/walker_eval20/ are left on 3, so that a row's seeds share one footing).
    Runs that did not reach `steps` are left out; a seed logged in both folders is an error.
    """
    import re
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
        if acting == "policy":   # diagnose.py planeval's policy cell: 20 episodes on reacher_easy, 3 elsewhere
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
    if args.rung:
        return bench_rung(args)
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
    # the defaults' cells once more, under names that stay when the defaults move to other sets: mean and seeds
    for key, name in (("defaults", FOCUS_DEFAULTS), ("flat_defaults", FLAT_DEFAULTS)):
        for task in args.tasks:
            if finals[task, name]:
                out[f"{task}/{key}"] = {"mean": round(statistics.fmean(finals[task, name].values()), 1),
                                        "seeds": list(finals[task, name])}
    print("\n".join(table))
    print(json.dumps(out))


# The rungs: FOCUS and its flat variant at the tiny defaults, on 10-episode evaluations, from the run logs in
# results/run_logs/rung/ (TASK-focus-sSEED.* and TASK-flat-sSEED.*, made by `python train.py --task TASK --steps
# 100000 --seed SEED [--preference off]`), or from pixels in rung_pixels/ (the same names, made with
# --config tiny_pixels). A run's evaluation at N frames is its rung-N cell: a 100K run's evaluation at 50K is the
# 50K run of the same seed (evaluations draw nothing from what training draws).
RUNG_TASKS = {"state": ("walker_stand", "cartpole_balance", "reacher_easy", "ball_in_cup_catch", "cheetah_run",
                        "finger_spin"),
              "pixels": ("cartpole_balance", "walker_stand", "ball_in_cup_catch")}
FASTTD3_TASKS = ("walker_walk", "humanoid_stand")
# Published returns as quoted in the issues: DreamerV3 from proprio and from 64 x 64 images (danijar/dreamerv3
# scores/, the vision file's 10 seeds), DrQ-v2 from 84 x 84 images (facebookresearch/drqv2 curves/).
PUBLISHED = {"state": {50_000: {"DreamerV3": {"walker_stand": 369, "cartpole_balance": 481, "reacher_easy": 548,
                                              "ball_in_cup_catch": 523}},
                       100_000: {"DreamerV3": {"walker_stand": 767, "cartpole_balance": 840, "reacher_easy": 693,
                                               "ball_in_cup_catch": 730}}},
             "pixels": {100_000: {"DreamerV3": {"cartpole_balance": 949, "walker_stand": 909, "ball_in_cup_catch": 884},
                                  "DrQ-v2": {"cartpole_balance": 987, "walker_stand": 324, "ball_in_cup_catch": 359}}}}
# What a cell must reach to be bold: from proprio the flat variant DreamerV3's published return; from pixels both
# variants issue 52's targets (the published vision returns are the goal beyond them).
PIXEL_TARGETS = {100_000: {"cartpole_balance": 800, "walker_stand": 600, "ball_in_cup_catch": 500}}
MIN_EVAL_EPISODES = 10
# fasttd3.py's runs (fasttd3_rung/, TASK-focus-sS for FastTD3-FOCUS, TASK-flat-sS for FastTD3 with --preference
# off): issue 53's target for FastTD3 on walker_walk, and the published returns it quotes on humanoid_stand
# (TD-MPC2's results/ CSVs; SAC as TD-MPC2 reports it), with 1M frames read from the same CSVs (mean of 3 seeds).
FASTTD3_TARGETS = {"walker_walk": 500}
FASTTD3_PUBLISHED = {100_000: {"TD-MPC2": {"humanoid_stand": 6}},
                     500_000: {"TD-MPC2": {"humanoid_stand": 422}, "SAC": {"humanoid_stand": 5}},
                     1_000_000: {"TD-MPC2": {"humanoid_stand": 664}, "SAC": {"humanoid_stand": 6}}}


def rung_cells(folder, task, variant, steps):
    """{seed: (return, minutes, alone)} of the rung: each run's evaluation at `steps` frames if it has at least
    MIN_EVAL_EPISODES episodes, with the run's wall-clock minutes up to the end of that evaluation and whether it
    ran alone (more than one torch thread in its log; runs side by side have one each, older logs no entry)."""
    import re
    out = {}
    for f in sorted(Path(folder).glob(f"{task}-{variant}-s*.metrics.jsonl")):
        seed = int(re.search(r"-s(\d+)\.metrics", f.name).group(1))
        row = next((r for r in read_metrics(f) if r.get("env_steps") == steps and "eval_returns" in r), None)
        if row is not None and len(row["eval_returns"]) >= MIN_EVAL_EPISODES:
            out[seed] = (row["eval_return_mean"], row["wall_s"] / 60, row.get("threads", 1) > 1)
    return dict(sorted(out.items()))


def bench_rung(args):
    """`bench.py targets --rung N [--obs pixels | --fasttd3]`: the rung-N table of FOCUS and flat (or of
    FastTD3-FOCUS and FastTD3), with the random policy and the published returns."""
    random_file = Path(args.logs, "rung", "random.json")   # `bench.py random --tasks ... --episodes 10` > it
    random = json.loads(random_file.read_text().splitlines()[-1]) if random_file.exists() else {}
    published = PUBLISHED[args.obs].get(args.rung, {})
    labels = ("FOCUS", "flat (DreamerV3, same code)")
    if args.fasttd3:
        folder, targets, bold_variants = Path(args.logs, "fasttd3_rung"), FASTTD3_TARGETS, ("flat",)
        published, labels = FASTTD3_PUBLISHED.get(args.rung, {}), ("FastTD3-FOCUS", "FastTD3 (the same code)")
        bold = ("FastTD3 at or above the target (" + ", ".join(f"{t} {x}" for t, x in targets.items()) +
                "), FastTD3-FOCUS / FastTD3 at or above 0.95")
    elif args.obs == "pixels":
        folder, targets, bold_variants = Path(args.logs, "rung_pixels"), PIXEL_TARGETS.get(args.rung, {}), ("focus", "flat")
        bold = ("FOCUS and flat at or above the targets (" + ", ".join(f"{t} {x}" for t, x in targets.items()) +
                "), " if targets else "") + "FOCUS / flat at or above 0.95"
    else:
        folder, targets, bold_variants = Path(args.logs, "rung"), published.get("DreamerV3", {}), ("flat",)
        bold = "flat at or above DreamerV3's published return, FOCUS / flat at or above 0.95"
    head = [f"{name} published" for name in published]
    command = " --fasttd3" if args.fasttd3 else " --obs pixels" if args.obs == "pixels" else ""
    ratio = " / ".join(label.split(" (")[0] for label in labels)       # FOCUS / flat
    table = [f"`python bench.py targets --rung {args.rung}{command}" +
             f"`: the evaluation return at {args.rung} env frames, each run's on {MIN_EVAL_EPISODES} episodes, mean "
             f"+- population std over seeds (the seeds in brackets); {ratio} +- its standard error (delta "
             f"method). Bold: {bold}. Minutes: wall clock per run up to that evaluation, the mean of the runs that went "
             "two side by side at one thread each; a run alone on the machine (two threads) is given apart.", "",
             f"| task | {labels[0]} | {labels[1]} | {ratio} | random policy | " + "".join(h + " | " for h in head) +
             f"minutes per run ({ratio}) |",
             "| --- " * (6 + len(head)) + "|"]
    out = {}
    for task in args.tasks:
        cells = {v: rung_cells(folder, task, v, args.rung) for v in ("focus", "flat")}
        if not any(cells.values()):
            continue
        row, minutes = [task], []
        for v in ("focus", "flat"):
            xs = [x for x, _, _ in cells[v].values()]
            cell = f"{mean_std(xs)} ({', '.join(map(str, cells[v]))})" if xs else "not run"
            is_bold = v in bold_variants and xs and statistics.fmean(xs) >= targets.get(task, math.inf)
            row.append(f"**{cell}**" if is_bold else cell)
            beside = [m for _, m, alone in cells[v].values() if not alone]
            alone = {seed: m for seed, (_, m, lone) in cells[v].items() if lone}
            minutes.append(", ".join(([f"{statistics.fmean(beside):.0f}"] if beside else []) +
                                     [f"{m:.0f} alone (s{seed})" for seed, m in alone.items()]) or "-")
            if xs:
                out[f"{task}/{v}"] = {"mean": round(statistics.fmean(xs), 1), "seeds": list(cells[v]),
                                      "minutes": round(statistics.fmean(beside), 1) if beside else None}
                if alone:
                    out[f"{task}/{v}"]["minutes_alone"] = {seed: round(m, 1) for seed, m in alone.items()}
        a, b = ([x for x, _, _ in cells[v].values()] for v in ("focus", "flat"))
        if len(a) >= 2 and len(b) >= 2:
            r, se = ratio_with_error(a, b)
            row.append(f"**{r:.2f} +- {se:.2f}**" if r >= 0.95 else f"{r:.2f} +- {se:.2f}")
            out[f"{task}/focus/flat"] = {"ratio": round(r, 3), "se": round(se, 3)}
        else:
            row.append("")
        rnd = random.get(task)
        row.append(f"{rnd['mean']} +- {rnd['std']}" if rnd else "not measured")
        row += [f"about {scores[task]}" if task in scores else "not quoted" for scores in published.values()]
        row.append(" / ".join(minutes))
        table.append("| " + " | ".join(row) + " |")
    preset = "tiny_pixels" if args.obs == "pixels" else "tiny"
    made_with = [] if args.fasttd3 else sorted({flags for task in args.tasks for v in ("focus", "flat")
                                                for flags in run_flags(folder, task, v, preset)})
    if made_with and made_with != [""]:
        table += ["", f"Made with `--config {preset}` and: " + "; ".join(f or "nothing else" for f in made_with) +
                  " (the flags in the runs' config.json that differ from the preset)."]
    print("\n".join(table))
    print(json.dumps(out))


# A rung run's own flags (which task, seed, variant, budget, where) are its file name: not part of "made with".
PER_RUN = {"task", "seed", "preference", "n_c", "steps", "logdir", "device", "obs", "compile", "checkpoint_every_s"}


def run_flags(folder, task, variant, preset="tiny"):
    """The flags, beyond the preset's, of each TASK-VARIANT-sS run in `folder` that has a config.json beside its
    metrics: e.g. "--size 32 --train_ratio 64.0" for a 32 x 32 pixel trial against tiny_pixels. Runs of one table
    may differ here, so a table that mixes settings says so."""
    default = dataclasses.asdict(Config(**PRESETS[preset]))
    out = set()
    for f in sorted(Path(folder).glob(f"{task}-{variant}-s*.config.json")):
        cfg = dataclasses.asdict(load_config(f))
        out.add(" ".join(f"--{k} {cfg[k]}" for k in sorted(cfg) if k not in PER_RUN and cfg[k] != default[k]))
    return out


# ----------------------------------------------------------------------------------------------
# frontier: return against wall-clock minutes, one curve per setting (issue 52's choice of the pixel preset)
# ----------------------------------------------------------------------------------------------

def frontier_points(folders, task):
    """{(setting, seed): [(minutes, frames, return), ...]} of every pixel run of `task` in `folders` (NAME.metrics.jsonl
    with NAME.config.json beside it), from its evaluations on at least MIN_EVAL_EPISODES episodes. A setting is the
    variant, image side, CNN depth and train ratio; a run whose config no longer loads (a removed experiment flag at
    a value whose code is gone) is left out, and so is a second copy of a (setting, seed)."""
    out = {}
    for folder in folders:
        for f in sorted(Path(folder).glob(f"{task}-*.config.json")):
            try:
                cfg = load_config(f)
            except ValueError:
                continue
            if cfg.obs != "pixels":
                continue
            variant = "FOCUS" if cfg.preference == "on" else "flat"
            key = (f"{variant} {cfg.size}px d{cfg.cnn_depth} tr{cfg.train_ratio:g}", cfg.seed)
            rows = read_metrics(f.with_name(f.name.replace(".config.json", ".metrics.jsonl")))
            points = [(r["wall_s"] / 60, r["env_steps"], r["eval_return_mean"]) for r in rows
                      if len(r.get("eval_returns", ())) >= MIN_EVAL_EPISODES]
            if points and key not in out:
                out[key] = points
    return dict(sorted(out.items()))


def bench_frontier(args):
    """`bench.py frontier`: every evaluation of the pixel runs as (minutes, return), a table and one plot per task."""
    import plots
    out = {}
    for task in args.tasks:
        runs = frontier_points(args.logs, task)
        if not runs:
            continue
        print(f"\n{task}: evaluation return (on at least {MIN_EVAL_EPISODES} episodes) and the wall-clock minutes up to "
              "it, as each run logged them (alone or beside other runs: a run's minutes are its machine's load too)\n")
        print("| setting | seed | " + " | ".join(f"{k}K frames" for k in (25, 50, 75, 100)) + " |")
        print("| --- | --- | --- | --- | --- | --- |")
        for (setting, seed), points in runs.items():
            at = {frames: f"{ret:.1f} ({minutes:.0f} min)" for minutes, frames, ret in points}
            print(f"| {setting} | {seed} | " + " | ".join(at.get(k * 1000, "-") for k in (25, 50, 75, 100)) + " |")
            out[f"{task}/{setting}/s{seed}"] = [[round(m, 1), f, round(r, 1)] for m, f, r in points]
        series = {f"{setting} s{seed}": ([m for m, _, _ in p], [r for _, _, r in p]) for (setting, seed), p in runs.items()}
        path = Path(args.out) / f"pixels_frontier_{task}.png"
        plots.line_plot(series, f"{task} from pixels: return against minutes", "wall-clock minutes", "return", path)
        print(f"\nwrote {path}")
    print(json.dumps(out))


def run_parallel(cmds, jobs):
    """Run shell-free commands, `jobs` at a time, each with one torch thread when jobs > 1
    (two multi-threaded torch processes on two cores slow each other down many times over)."""
    import os
    import subprocess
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
    """Uniform actions in [-1, 1] for whole episodes, on the envs train.py evaluates seed 0 on."""
    out = {}
    for task in args.tasks:
        g = torch.Generator().manual_seed(0)
        returns = []
        for seed in eval_seeds(0, args.episodes):
            env = envs.make_env(task, seed=seed, action_repeat=args.action_repeat)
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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("planning", help="planning latency per call (Fig. 12 analogue)")
    p.add_argument("--calls", type=int, default=30)
    p.add_argument("--device", default="cpu")
    p = sub.add_parser("throughput", help="ms per update, env frames per second")
    p.add_argument("--updates", type=int, default=20)
    p.add_argument("--sizes", nargs="+", default=["tiny", "tiny_pixels", "paper"], choices=sorted(PRESETS))
    p.add_argument("--device", default="cpu")
    p.add_argument("--compile", action="store_true", help="with --compile (torch.compile of the world-model loss)")
    p = sub.add_parser("render", help="ms per rendered frame for each image size and scene option")
    p.add_argument("--task", default="walker_walk")
    p.add_argument("--sizes", nargs="+", type=int, default=[32, 48, 64, 84])
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--images", default="results/render", help="where the one image of each setting goes")
    p = sub.add_parser("fasttd3", help="fasttd3.py: ms per update and env transitions per second of its presets")
    p.add_argument("--task", default="walker_walk")
    p.add_argument("--presets", nargs="+", default=["cpu", "fasttd3"])
    p.add_argument("--updates", type=int, default=10)
    p.add_argument("--env_transitions", type=int, default=2000)
    p.add_argument("--device", default="cpu")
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
    p.add_argument("--logs", default="results/run_logs", help="folder with sweep/, alone/, reacher_eval20/ and rung/")
    p.add_argument("--tasks", nargs="+", default=None, help=f"default: {' '.join(TARGET_TASKS)}; with --rung: "
                   f"{' '.join(RUNG_TASKS['state'])}, and with --obs pixels {' '.join(RUNG_TASKS['pixels'])}")
    p.add_argument("--rung", type=int, default=0, help="the rung table at this many env frames (50000, 100000) from "
                   "rung/, 10-episode evaluations; 0 = the 50K table of the sweep sets (3-episode finals)")
    p.add_argument("--obs", default="state", choices=["state", "pixels"],
                   help="with --rung: the runs from proprio (rung/) or from pixels (rung_pixels/)")
    p.add_argument("--seeds", nargs="+", type=int, default=None, help="only these seeds (default: every seed logged)")
    p.add_argument("--fasttd3", action="store_true", help="with --rung: fasttd3.py's runs (fasttd3_rung/): "
                   "FastTD3-FOCUS and FastTD3 at N env frames")
    p = sub.add_parser("frontier", help="pixel runs: evaluation return against wall-clock minutes, per setting")
    p.add_argument("--logs", nargs="+", default=["results/run_logs/pixels_trial", "results/run_logs/rung_pixels"])
    p.add_argument("--tasks", nargs="+", default=list(RUNG_TASKS["pixels"]))
    p.add_argument("--out", default="results", help="where pixels_frontier_TASK.png goes")
    p = sub.add_parser("random", help="random-policy returns on the evaluation seed")
    p.add_argument("--tasks", nargs="+", default=["cartpole_balance"])
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--action_repeat", type=int, default=2)
    args = parser.parse_args(argv)
    if args.command == "targets" and args.fasttd3 and (not args.rung or args.obs != "state"):
        parser.error("--fasttd3 needs --rung N (the env frames of the evaluation to tabulate) and no --obs pixels")
    if args.command == "targets" and args.tasks is None:
        args.tasks = list(FASTTD3_TASKS if args.fasttd3 else RUNG_TASKS[args.obs] if args.rung else TARGET_TASKS)
    {"planning": bench_planning, "throughput": bench_throughput, "learn": bench_learn,
     "random": bench_random, "sweep": bench_sweep, "targets": bench_targets,
     "fasttd3": bench_fasttd3, "render": bench_render, "frontier": bench_frontier}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
