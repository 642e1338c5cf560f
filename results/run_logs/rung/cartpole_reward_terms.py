# Where cartpole_balance's reward goes in a trained run's evaluation episodes: dm_control's four reward terms per step,
# for the planner (SMC) and the policy alone, on the first 2 evaluation seeds. A record of what was run:
#   PYTHONPATH=. OMP_NUM_THREADS=1 python results/run_logs/rung/cartpole_reward_terms.py runs/rung100/cartpole_balance-flat-s1
import sys, torch, statistics
import train, envs
from planner import make_planner
from dm_control.utils import rewards
run = sys.argv[1]
cfg, _ = train.parse_args(["--eval", run])
env, wm, agent = train.load_trained(cfg, run)
env.close()
for planner_name in ("smc", "policy"):
    import dataclasses
    c = dataclasses.replace(cfg, planner=planner_name)
    comps = {"upright": [], "centered": [], "small_control": [], "small_velocity": [], "reward": [], "|a|": [], "cart": []}
    for ep in range(2):
        e = envs.make_env(cfg.task, seed=cfg.seed + 10_000 * (ep + 1))
        acting = train.Acting(wm, make_planner(c, wm, agent), e.action_dim, torch.device("cpu"), n=1)
        g = torch.Generator().manual_seed(0)
        obs, done = e.reset(), False
        while not done:
            a, _ = acting(obs[None], g)
            obs, r, done, _ = e.step(a[0])
            ph = e.dmc.physics
            comps["upright"].append((float(ph.pole_angle_cosine().squeeze()) + 1) / 2)
            comps["centered"].append((1 + float(rewards.tolerance(ph.cart_position(), margin=2))) / 2)
            comps["small_control"].append((4 + rewards.tolerance(float(a[0, 0]), margin=1, value_at_margin=0, sigmoid='quadratic')) / 5)
            comps["small_velocity"].append((1 + float(rewards.tolerance(ph.angular_vel(), margin=5).min())) / 2)
            comps["reward"].append(r / 2)
            comps["|a|"].append(abs(float(a[0, 0])))
            comps["cart"].append(float(ph.cart_position()))
        e.close()
    print(planner_name, {k: round(statistics.fmean(float(x) for x in v), 3) for k, v in comps.items()},
          "return per episode", round(2 * sum(comps["reward"]) / 2, 1))
    up, cart = comps["upright"][:500], comps["cart"][:500]
    print(" upright per 50 steps:", [round(statistics.fmean(up[i:i+50]), 2) for i in range(0, 500, 50)])
    print(" cart per 50 steps:", [round(statistics.fmean(cart[i:i+50]), 2) for i in range(0, 500, 50)])
    print(" reward per 50 steps:", [round(statistics.fmean(comps['reward'][i:i+50]), 2) for i in range(0, 500, 50)])
