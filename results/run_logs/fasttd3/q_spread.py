# P5 / P50 / P95 of a fasttd3.py run's clipped double Q at its actor's actions, over 1024 replayed states of its
# checkpoint, and the replay's reward: how far the critic's values spread (what the gate weighs L_div and L_cst by).
#   PYTHONPATH=. python results/run_logs/fasttd3/q_spread.py RUN_DIR
import sys, torch
from pathlib import Path
from load_run import load_run

run = Path(sys.argv[1])
cfg, agent, replay, ck = load_run(run)
g = torch.Generator().manual_seed(0)
b = replay.sample(1024, g)
x = agent.norm(b["obs"])
with torch.no_grad():
    if cfg.preference == "on":
        u, _, _ = agent.prompts(x, g, n=1); a = agent.actor(x, u)[0]
    else:
        a = agent.actor(x)
    l1, l2 = agent.critic(x, a)
    q = torch.minimum(agent.critic.value(l1), agent.critic.value(l2))
p = torch.quantile(q, torch.tensor([0.05, 0.5, 0.95]))
print(run.name, ck["counters"]["env_steps"], "Q P5/P50/P95", [round(v, 3) for v in p.tolist()], "spread", round((p[2]-p[0]).item(), 3), "reward mean", round(b["reward"].mean().item(), 4), "max", round(b["reward"].max().item(), 3))
