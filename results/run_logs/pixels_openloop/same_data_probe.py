"""Throwaway probe (issue 52): is a pixel run held back by its world model or by the data it collected?

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python same_data_probe.py STATE_RUN --obs state|pixels --wm_updates 3000

STATE_RUN is a cartpole_balance run trained from states: its replay holds what a learning agent collected.
With --obs pixels every stored state is rendered into the 32 x 32 image the pixel runs see (the physics set
to the stored cart position, pole angle and velocities), so both world models get the same episodes.
Then, on that replay alone:
  1. a fresh world model (the tiny defaults; 32 x 32, CNN depth 8 with --obs pixels) gets `wm_updates` updates;
  2. its open-loop reward error (k prior steps along the replayed actions) on every 10th episode, held out;
  3. two fresh flat actor-critics (diagnose.py's fit_actor_critic, seeds 0 and 1) train on the frozen model;
  4. each is evaluated on 10 episodes with the policy and with SMC (train.run_eval).
"""
import argparse
import math
import time

import torch

import envs
from config import Config
from diagnose import fit_actor_critic, load_run, posterior_states
from replay import Replay
from train import build, run_eval

p = argparse.ArgumentParser()
p.add_argument("run")
p.add_argument("--obs", choices=["state", "pixels"], required=True)
p.add_argument("--wm_updates", type=int, default=3000)
p.add_argument("--ac_updates", type=int, default=1500)
p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
args = p.parse_args()

_, _, _, source = load_run(args.run)
cfg = Config(task="cartpole_balance", preference="off", n_c=1, eval_episodes=10,
             **({"obs": "pixels", "size": 32, "cnn_depth": 8} if args.obs == "pixels" else {}))
env = envs.make_env(cfg.task, obs=cfg.obs, size=cfg.size)


def rendered(states):
    """[T+1, 5] cartpole states (cart x, cos, sin of the pole angle, their two velocities) -> [T+1, 3, S, S] uint8."""
    physics, frames = env.dmc.physics, []
    for x, c, s, vx, va in states.tolist():
        with physics.reset_context():
            physics.data.qpos[:] = [x, math.atan2(s, c)]
            physics.data.qvel[:] = [vx, va]
        frames.append(envs.supersampled(env.render, cfg.size))
    return torch.stack(frames)


train, held = Replay(10 ** 9), Replay(10 ** 9)
t = time.time()
for i, ep in enumerate(source.episodes):
    if args.obs == "pixels":
        ep = {**ep, "obs": rendered(ep["obs"])}
    (held if i % 10 == 9 else train).add_episode(ep)
print(f"{args.run}: {source.num_episodes} episodes ({train.num_episodes} training, {held.num_episodes} held out), "
      f"obs {args.obs}, rendered in {time.time() - t:.0f} s", flush=True)

torch.manual_seed(0)
wm, _ = build(cfg, env)
g = torch.Generator().manual_seed(0)
held_batch = held.sample(64, 47, torch.Generator().manual_seed(10_000))
t = time.time()
print("| updates | posterior reward MAE | open loop k = 1 | k = 5 | k = 15 |")
print("| --- | --- | --- | --- | --- |")
for i in range(1, args.wm_updates + 1):
    wm.update(train.sample(cfg.batch_size, cfg.batch_length, g))
    if i % 500 == 0 or i == args.wm_updates:
        post = posterior_states(wm, held_batch, torch.Generator().manual_seed(1))
        r, errs = held_batch["reward"], {}
        with torch.no_grad():
            mae = (wm.reward.mean(wm.rssm.feat(post)) - r).abs().mean().item()
            state = {k: v[:, 16] for k, v in post.items()}
            for k in range(1, 16):
                state = wm.rssm.imagine_step(state, held_batch["action"][:, 16 + k], generator=g)
                errs[k] = (wm.reward.mean(wm.rssm.feat(state)) - r[:, 16 + k]).abs().mean().item()
        print(f"| {i} | {mae:.3f} | {errs[1]:.3f} | {errs[5]:.3f} | {errs[15]:.3f} |", flush=True)
print(f"{(time.time() - t) / args.wm_updates * 1000:.0f} ms per world-model update", flush=True)

wm.requires_grad_(False)
full = Replay(10 ** 9)
for ep in train.episodes + held.episodes:
    full.add_episode(ep)
for seed in args.seeds:
    agent, history = fit_actor_critic(cfg, wm, full, env, args.ac_updates, seed)
    last = history[-len(history) // 10:]
    out = {pl: run_eval(Config(**{**cfg.__dict__, "planner": pl, "seed": 0}), wm, agent) for pl in ("policy", "smc")}
    print(f"flat actor-critic seed {seed}, {args.ac_updates} updates: imagined return (last 10%) "
          f"{sum(h['imag_return'] for h in last) / len(last):.1f}, eval policy "
          f"{out['policy']['eval_return_mean']:.1f} +- {out['policy']['eval_return_std']:.1f}, SMC "
          f"{out['smc']['eval_return_mean']:.1f} +- {out['smc']['eval_return_std']:.1f}", flush=True)
env.close()
