"""Diagnostics of the defaults: what a trained run's learner (Eq. 3-5), world model (Eq. 8) and planner (Eq. 6)
do, and why. Each command prints a table and, as its LAST line, one JSON object with its figures.

    python diagnose.py probe runs/a runs/b
                                  # trained runs: the policy's std per imagination step (Algorithm 1 lines 8-15),
                                  # the gradient of each term of Eq. 5's actor loss on that std and on pi_phi1's
                                  # logits at the real states, and the imagined return at a forced std
    python diagnose.py wmfit runs/a --updates 3000 --set wm_lr=1e-3
                                  # a fresh world model (Eq. 8) fitted on run a's replay: how many updates it
                                  # takes to predict the reward (held-out episodes)
    python diagnose.py acfit runs/a --sets flat defaults --seeds 0 1 --updates 1500
                                  # fresh actor-critics (Eq. 5) trained on run a's frozen world model and
                                  # replay, then evaluated: is a run held back by its learner or by its data?
    python diagnose.py planeval runs/a runs/b --planners smc policy --episodes 20
                                  # trained runs' checkpoints acting with each planner on the same episodes:
                                  # what planning (Eq. 6) does at acting time, apart from the data it collected
    python diagnose.py smcrank runs/a --states 100
                                  # SMC's particles executed in the real env: does Eq. 6's log w rank them right?
    python diagnose.py optimism runs/a
                                  # where the reward model (Eq. 7) and the policy's imagination put the reward,
                                  # against the rewarded steps the replay holds (a sparse task's optimism)
    python diagnose.py noreward --task finger_spin --sets focus_tr64_retnorm_s64 focus_tr64_retnorm_s64_no_div_cst
                                  # actor-critic updates where every reward and value is 0 (no reward found
                                  # yet): what L_div (Eq. 3), L_cst (Eq. 4) and the entropy do to the policy
                                  # alone, and what --div_cst_gate does about it

Flag sets (--sets) are `bench.py sweep`'s. In noreward the untrained world model is the point: its
zero-initialised reward and critic heads predict 0. Where results/sweep.md quotes a diagnostic, it names
the command and the commit that ran it.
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
from bench import SWEEP_SETS, build, fake_replay
from config import Config
from planner import make_planner, smc_log_weights
from replay import Replay
from world_model import gumbel_noise


def posterior_states(wm, batch, generator):
    """The filter's posterior states s_t of a replayed [B, T] batch, without gradients: what a world-model
    update hands to the actor-critic update as its start states, for the commands below that only read them."""
    with torch.no_grad():
        post, _ = wm.rssm.observe(wm.embed(batch["obs"]), batch["action"], batch["is_first"], generator=generator)
    return post


# ----------------------------------------------------------------------------------------------
# a trained run, read back (probe, wmfit, acfit)
# ----------------------------------------------------------------------------------------------

def load_run(run):
    """A trained run's (config, world model, agent, replay) from DIR/config.json and DIR/checkpoint.pt, on CPU."""
    from config import load_config
    from train import build as build_run, env_options, load_checkpoint
    cfg = dataclasses.replace(load_config(f"{run}/config.json"), device="cpu")
    env = envs.make_env(cfg.task, **env_options(cfg))   # the run's observations and control units
    wm, agent = build_run(cfg, env)
    env.close()
    replay = Replay(cfg.replay_capacity)
    gens = {"cpu": torch.Generator().manual_seed(0), "model": torch.Generator().manual_seed(0)}
    load_checkpoint(f"{run}/checkpoint.pt", wm, agent, replay, gens)
    return cfg, wm, agent, replay


# ----------------------------------------------------------------------------------------------
# probe: where a trained actor's std comes from (results/sweep.md)
# ----------------------------------------------------------------------------------------------

def probe(args):
    """Load runs' checkpoints, imagine from one replay batch, and print (1) pi_phi2's std at each
    imagination step (step 0 = the real posterior states the agent acts from) and (2) the mean gradient
    of each actor-loss term, weighed as Focus.update weighs it (the gate included), on the std of step 0
    (d loss / d std < 0: gradient descent raises the std)
    and (3), with prompts, on the preference policy's logits at step 0 (< 0: that unit gets selected more),
    and (4) pi_phi1's selection probability at each step and pi_phi2's std at step 0 and a later step
    when every unit is selected and when none is: whether a wide policy is a matter of the prompt or of
    the state, and (5) the share of step 0's samples beyond the action box and the imagined return with
    the std forced to 0.1, 0.3 and 1: whether the return's pull on the std is the return's own answer."""
    from focus import actor_loss, frozen, imagination_weights, lambda_return, per_pair_and_dim
    out = {}
    for run in args.runs:
        cfg, wm, agent, replay = load_run(run)
        g = torch.Generator().manual_seed(args.seed)
        batch = replay.sample(cfg.batch_size, cfg.batch_length, g)
        post = posterior_states(wm, batch, g)
        start = {k: v.flatten(0, 1) for k, v in post.items()}
        stds, policy = [], agent.policy
        def recording_policy(feat, u):                       # records the std of each imagination step (one call a step)
            mean, std = policy(feat, u)
            stds.append(std.detach().mean().item())
            return mean, std
        S = agent.retnorm.scale()
        returns = lambda t: lambda_return(t["reward"], t["value"], t["cont"], cfg.gamma, cfg.lam)     # [H, N]
        agent.policy = recording_policy
        with frozen(wm, agent.critic):
            traj = agent.imagine(wm, start, g)
            ret = returns(traj)
        agent.policy = policy
        # each term of Eq. 5's actor loss alone (the others 0, no entropy), weighed as Focus.update weighs it:
        # L_div and L_cst per prompt pair and dimension (--div_cst_norm mean), times the gate, over S
        gate = agent.retnorm.spread().clamp(0.0, 1.0).item() if cfg.div_cst_gate else 1.0
        per = (lambda x: per_pair_and_dim(x, agent.n_c, agent.action_dim)) if cfg.div_cst_norm == "mean" else (lambda x: x)
        term = lambda ret, div, cst: actor_loss(ret, S, 0.0, imagination_weights(traj["cont"], cfg.gamma), per(div), per(cst),
                                                0.0, cfg.div_scale * gate, cfg.cst_scale * gate, cfg.div_cst_retnorm)
        zero, no_ret = traj["div"] * 0, torch.zeros_like(ret)
        terms = {"return": term(ret, zero, zero), "L_div": term(no_ret, traj["div"], zero),
                 "L_cst": term(no_ret, zero, traj["cst"])}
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
              + " ".join(f"{x:.2f}" for x in stds) + f"; the gate on L_div, L_cst: {gate:.2f}")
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
        out[run] = {"std_by_step": [round(x, 3) for x in stds], "div_cst_gate": gate,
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
        # (5) the share of step 0's samples beyond [-1, 1] (clipped there, the return's gradient on them passes
        # straight through), and what the return itself says: its mean over the rollout with pi_phi2's std
        # forced to a few values (the same draws each time)
        normal = torch.distributions.Normal(traj["first"]["mean"].detach(), std0.detach())
        beyond = (normal.cdf(torch.tensor(-1.0)) + 1 - normal.cdf(torch.tensor(1.0))).mean().item()
        forced = {}
        for s in (0.1, 0.3, 1.0):
            def forced_policy(feat, u, s=s):                 # pi_phi2's mean, the std set to s (one pass)
                mean, _ = policy(feat, u)
                return mean, torch.full_like(mean, s)
            agent.policy = forced_policy
            with torch.no_grad():
                forced[s] = returns(agent.imagine(wm, start, torch.Generator().manual_seed(args.seed))).mean().item()
        agent.policy = policy
        print(f"    share of step 0's samples beyond [-1, 1]: {beyond:.2f}; imagined return with pi_phi2's std forced to "
              + ", ".join(f"{s}: {v:.3f}" for s, v in forced.items()))
        out[run].update({"beyond_box_step0": round(beyond, 4), "imag_return_forced_std": forced})
    print(json.dumps(out))


# ----------------------------------------------------------------------------------------------
# wmfit: how fast a fresh world model learns what the reward depends on (results/sweep.md)
# ----------------------------------------------------------------------------------------------

def open_loop_rewards(wm, post, batch, generator, steps=15):
    """The reward the prior predicts k = 1 .. steps steps after the posterior state of row t0 = T // 4 of a
    replayed [B, T] batch, along the replayed actions (the dynamics alone, no new observation):
    -> (t0, [reward [B] after 1 step, ..., after `steps` steps]). Without gradients."""
    t0, rewards = batch["action"].shape[1] // 4, []
    state = {k: v[:, t0] for k, v in post.items()}
    with torch.no_grad():
        for k in range(1, steps + 1):
            state = wm.rssm.imagine_step(state, batch["action"][:, t0 + k], generator=generator)
            rewards.append(wm.reward.mean(wm.rssm.feat(state)))
    return t0, rewards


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
        t0, predicted = open_loop_rewards(wm, post, batch, generator)
        errors = [(p - r[:, t0 + k]).abs().mean().item() for k, p in enumerate(predicted, 1)]
        out = {"reward_mae": (pred - r).abs().mean().item(),
               "pred_at_lowest": pred[low].mean().item(), "lowest": r.min().item(),
               "pred_at_highest": pred[high].mean().item(), "highest": r.max().item(),
               "open_loop_mae": [errors[0], errors[4], errors[14]]}
        if not wm.pixels:
            x = symlog(batch["obs"])
            out["recon_rmse_over_std"] = (((wm.decoder(feat) - x) ** 2).mean((0, 1)).sqrt()
                                          / x.std((0, 1)).clamp_min(1e-6)).tolist()
    return out


def wmfit(args):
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
    _, agent = build_run(cfg, env)          # the world model built with it is thrown away
    gens = {"cpu": torch.Generator().manual_seed(seed), "model": torch.Generator().manual_seed(seed + 1)}
    history = []
    for _ in tqdm(range(updates), desc=f"acfit seed {seed}", disable=not progress, leave=False):
        batch = replay.sample(cfg.batch_size, cfg.batch_length, gens["cpu"])
        post = posterior_states(wm, batch, gens["model"])
        history.append(agent.update(wm, post, gens["model"]))
    return agent, history


def acfit(args):
    """For each sweep set and seed, fit_actor_critic on a trained run's world model and replay, then
    evaluate the learned agent in the environment with the policy alone and with SMC. Two learners on
    the same model and data: a difference between them is the learner's; a run whose own learner and a
    fresh flat learner reach the same return on its data was held back by its data (what it collected).
    A set's flags are applied on top of the run's own config.json (which fixes the sizes the world model
    needs), so a set that names no flag keeps the run's flags: on a run trained with --n_c 1, "defaults"
    is a learner with N_c = 1 too (add --extra "--n_c 4" for FOCUS's)."""
    from config import parse_args
    from train import env_options, run_eval
    run_cfg, wm, _, replay = load_run(args.run)
    wm.requires_grad_(False)
    print(f"{args.run}: fresh actor-critics, {args.updates} updates each on its frozen world model and "
          f"replay ({replay.num_episodes} episodes), {args.episodes} evaluation episodes")
    print("| set | seed | imagined return (last 10%) | std at real states | prompt density | eval, policy | eval, SMC |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    rows = []
    env = envs.make_env(run_cfg.task, **env_options(run_cfg))   # sizes and control units for the fresh agents: the run's for every set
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

def planeval(args):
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

def noreward(args):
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
            m = agent.update(wm, post, g)
            assert abs(m["imag_return"]) < 1e-4, "the untrained heads should predict 0"
            if i % args.every == 0:
                trace.append({"update": i, "mean_abs": m["action_mean_abs_start"], "std": m["action_std_start"],
                              "density": m.get("prompt_density")})
        rows[name] = trace
        print(f"{name}: " + "   ".join(f"{t['update']}: {cell(t)}" for t in trace), flush=True)
    print(json.dumps({"task": args.task, "updates": args.updates, "sets": rows}))


# ----------------------------------------------------------------------------------------------
# optimism: what the world model promises against what the replay holds (sparse rewards)
# ----------------------------------------------------------------------------------------------

def optimism(args):
    """On a trained run's replay, where its reward model (Eq. 7) and its imagination (Algorithm 1 lines 8-15) put
    the reward: the share of steps that are rewarded (reward > --hit) in the data and in the last --recent
    episodes (what the policy really gets), the reward predicted at the posterior states of rewarded and
    unrewarded steps, the same along the replayed actions 1, 5 and 15 prior steps after a posterior state
    (the dynamics alone), and the reward the policy's own imagination collects from those states."""
    cfg, wm, agent, replay = load_run(args.run)
    g = torch.Generator().manual_seed(args.seed)
    recent = replay.episodes[-args.recent:]
    rows = {"replay_hit_rate": statistics.fmean((ep["reward"][1:] > args.hit).float().mean().item() for ep in replay.episodes),
            "recent_hit_rate": statistics.fmean((ep["reward"][1:] > args.hit).float().mean().item() for ep in recent),
            "recent_reward_per_step": statistics.fmean(ep["reward"][1:].mean().item() for ep in recent)}
    T = max(cfg.batch_length, 24)                           # long enough for 15 prior steps after row T // 4
    batch = replay.sample(args.batch, T, g)                                      # [B, T, ...]
    post = posterior_states(wm, batch, g)
    with torch.no_grad():
        r, pred = batch["reward"], wm.reward.mean(wm.rssm.feat(post))            # [B, T] each
        hit = r > args.hit
        split = lambda p, h: {"at_hits": p[h].mean().item() if h.any() else None,
                              "at_misses": p[~h].mean().item() if (~h).any() else None,
                              "misses_predicted_hits": (p[~h] > args.hit).float().mean().item() if (~h).any() else None}
        rows["posterior"] = split(pred, hit)
        # the prior along the replayed actions: k steps after the posterior state of row t0
        t0, predicted = open_loop_rewards(wm, post, batch, g)
        open_loop = {k: split(predicted[k - 1], hit[:, t0 + k]) for k in (1, 5, 15)}
        rows["open_loop"] = open_loop
        # the policy's own imagination from the same posterior states (as Focus.update starts it)
        start = {k: v.flatten(0, 1) for k, v in post.items()}
        traj = agent.imagine(wm, start, g)
        rows["imagined_reward_per_step"] = traj["reward"].mean().item()
        rows["imagined_hit_rate"] = (traj["reward"] > args.hit).float().mean().item()
        rows["value_at_starts"] = traj["value"][0].mean().item()
    fmt = lambda x: "-" if x is None else f"{x:.3f}"
    print(f"{args.run}: rewarded steps {rows['replay_hit_rate']:.3f} of the replay, {rows['recent_hit_rate']:.3f} "
          f"of its last {len(recent)} episodes ({rows['recent_reward_per_step']:.3f} reward per step)")
    print("| where | predicted at rewarded steps | at unrewarded | unrewarded predicted above --hit |")
    print("| --- | --- | --- | --- |")
    for name, d in [("posterior", rows["posterior"])] + [(f"prior, {k} steps on", d) for k, d in open_loop.items()]:
        print(f"| {name} | {fmt(d['at_hits'])} | {fmt(d['at_misses'])} | {fmt(d['misses_predicted_hits'])} |")
    print(f"the policy's imagination: {rows['imagined_reward_per_step']:.3f} reward per step, "
          f"{rows['imagined_hit_rate']:.3f} of its steps above --hit; v at the starts {rows['value_at_starts']:.2f}")
    print(json.dumps({"run": args.run, **rows}))


# ----------------------------------------------------------------------------------------------
# smcrank: do SMC's weights pick the particles that really do better? (results/sweep.md)
# ----------------------------------------------------------------------------------------------

class _Recorder:
    """Stands in for a function and keeps what it returns. For planner.sample_action: SMC samples one
    [N_p, D] action per planning step, so particle n's L actions are calls[h][n] (SMC keeps its
    particles in place: no resampling between steps). For the agent's value and the world model's reward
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


def smcrank(args):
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
    from train import Acting, env_options, eval_generator, eval_seeds
    print("| run | states | rank corr. (median) | draw's gain | best particle's gain | std of real log w | "
          "imagined - real log w | ESS (median) | first step: rank corr. | first step: draw's gain | first step: std | "
          "rewards alone: rank corr. | critic's part alone: rank corr. | imagined vs real first step: rank corr. | "
          "executed - all particles: abs(a) | the same: share at the edge | the same: z^2 |")
    print("| --- " * 17 + "|")
    rows = {}
    for run in args.runs:
        cfg, _ = parse_args(["--eval", run, "--planner", "smc", *shlex.split(args.extra), "--device", "cpu"])
        if cfg.n_p < 2:
            raise SystemExit("smcrank: a ranking needs --n_p 2 or more particles")
        wm, agent = _load_for_eval(cfg, run)
        env = envs.make_env(cfg.task, seed=eval_seeds(cfg.seed, 1)[0], **env_options(cfg))
        if not hasattr(env, "dmc"):
            raise SystemExit(f"smcrank: DeepMind Control tasks only (it saves and restores their MuJoCo state); got {cfg.task}")
        acting = Acting(wm, make_planner(cfg, wm, agent), env.action_dim, torch.device("cpu"))
        generator, filter_gen = eval_generator(cfg), torch.Generator().manual_seed(1)
        recorder = _Recorder(planner_module.sample_action)
        # the planner's imagined v(s_h) and r_h, per particle (instance attributes shadow the methods)
        agent.value, wm.reward.mean = value_rec, reward_rec = _Recorder(agent.value), _Recorder(wm.reward.mean)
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
                action, info = acting(obs[None], generator)            # one episode: the batch's row 0
                action, info = action[0], {k: v[0] for k, v in info.items()}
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
                        m["optimism"].append((imagined - real).mean().item())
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
    p.add_argument("--extra", default="", help='flags for every evaluation, e.g. --extra "--n_p 256"')
    p.add_argument("--out", default="", help="also write one JSON file per run and planner into this folder")
    p.add_argument("--tag", default="", help="appended to the JSON files' names, e.g. --tag=-np256")
    p = sub.add_parser("noreward", help="actor-critic updates with every reward and value 0: what L_div, L_cst, H do alone")
    p.add_argument("--task", default="finger_spin", help="whose observation and action sizes (and control units: one per dim)")
    p.add_argument("--sets", nargs="+", default=["focus_tr64_retnorm_s64", "focus_tr64_retnorm_s64_no_div_cst",
                                                 "focus_tr64_retnorm_s64_gate"],
                   choices=sorted(SWEEP_SETS), help="flag sets (bench.py sweep's)")
    p.add_argument("--updates", type=int, default=400)
    p.add_argument("--every", type=int, default=50, help="print every this many updates")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("optimism", help="where the reward model and the policy's imagination put the reward, against the replay")
    p.add_argument("run", help="run directory with checkpoint.pt and config.json")
    p.add_argument("--hit", type=float, default=0.5, help="a step is rewarded when its reward is above this")
    p.add_argument("--recent", type=int, default=10, help="the last this many replayed episodes: what the policy gets")
    p.add_argument("--batch", type=int, default=64, help="replay windows to read")
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("smcrank", help="do SMC's weights rank its particles by what they really get? (real rollouts)")
    p.add_argument("runs", nargs="+", help="run directories with checkpoint.pt and config.json")
    p.add_argument("--states", type=int, default=100, help="real states per run (from one evaluation episode)")
    p.add_argument("--every", type=int, default=4, help="one state every this many decisions")
    p.add_argument("--extra", default="", help='flags for the planner, e.g. --extra "--smc_loglik true"')
    args = parser.parse_args(argv)
    {"probe": probe, "wmfit": wmfit, "acfit": acfit, "planeval": planeval, "noreward": noreward,
     "smcrank": smcrank, "optimism": optimism}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
