# The actor of a fasttd3.py run at its checkpoint, on 2048 replayed states: prompts, |a|, saturation of the tanh.
#   PYTHONPATH=. python results/run_logs/fasttd3/actor_saturation.py RUN_DIR
import sys, json, torch, fasttd3
from pathlib import Path
run = Path(sys.argv[1])
cfg = fasttd3.TD3Config(**json.loads((run / "config.json").read_text()))
import envs
e = envs.make_env(cfg.task); obs_dim, D, units = e.obs_shape[0], e.action_dim, e.control_units; e.close()
agent = fasttd3.FastTD3(obs_dim, D, units, cfg)
replay = fasttd3.TransitionReplay(cfg.num_envs, cfg.buffer_size, obs_dim, D)
ck = torch.load(run / "checkpoint.pt", weights_only=True)
agent.load_state_dict(ck["agent"]); replay.load_state_dict(ck["replay"])
print("frames", ck["counters"]["env_steps"])
g = torch.Generator().manual_seed(0)
b = replay.sample(2048, g)
with torch.no_grad():
    x = agent.norm(b["obs"])
    u, uu, probs = agent.prompts(x, g, n=4)
    a = agent.actor(x, u)
    print("prompt density", uu.mean().item(), "probs mean", probs.mean().item())
    print("|a| mean", a.abs().mean().item(), "frac |a|>0.99", (a.abs() > 0.99).float().mean().item())
    print("a std over states per dim", a[0].std(0))
    print("a mean per dim", a[0].mean(0))
    print("a std over prompts", a.std(0).mean().item())
    pre = agent.actor.net(torch.cat([x.expand(4, *x.shape), u], -1))
    print("pre-tanh |mean|", pre.abs().mean().item())
    print("replay action |a|", b["action"].abs().mean().item(), "reward mean", b["reward"].mean().item())
