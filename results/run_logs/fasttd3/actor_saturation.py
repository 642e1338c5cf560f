# The actor of a fasttd3.py run at its checkpoint, on 2048 replayed states: prompts, |a|, saturation of the tanh,
# how often each control unit is selected, the hidden activations, and how hard -Q and L_div each pull on the
# actions (their gradients with respect to a).
#   PYTHONPATH=. python results/run_logs/fasttd3/actor_saturation.py RUN_DIR
# A FastTD3 (--preference off) run is read with FastTD3-FOCUS's extra networks fresh, so its prompt lines and the
# L_div gradient there describe an untrained pi_phi1 and are not meaningful; its |a| and activations are.
import sys, json, torch, fasttd3, envs
from pathlib import Path
from focus import diversity_loss, per_pair_and_dim

run = Path(sys.argv[1])
saved = json.loads((run / "config.json").read_text())
cfg = fasttd3.TD3Config(**{k: v for k, v in saved.items() if k in fasttd3.TD3Config.__dataclass_fields__})
focus = cfg.preference == "on"
cfg.preference = "on"   # build the prompt path either way, so that both kinds of run are read the same
e = envs.make_env(cfg.task); obs_dim, D, units, names = e.obs_shape[0], e.action_dim, e.control_units, e.unit_names; e.close()
agent = fasttd3.FastTD3(obs_dim, D, units, cfg)
ck = torch.load(run / "checkpoint.pt", weights_only=True)
if focus:
    agent.load_state_dict(ck["agent"])
else:   # vanilla actor: no prompt inputs; read it into an Actor without them
    agent.actor = fasttd3.Actor(obs_dim, D, cfg.actor_hidden, use_prompt=False)
    agent.load_state_dict(ck["agent"], strict=False)
replay = fasttd3.TransitionReplay(cfg.num_envs, cfg.buffer_size, obs_dim, D)
replay.load_state_dict(ck["replay"])
print(run.name, "frames", ck["counters"]["env_steps"], "preference", "on" if focus else
      "off (its prompt and L_div lines read a fresh, untrained pi_phi1: not meaningful)")
g = torch.Generator().manual_seed(0)
b = replay.sample(2048, g)
x = agent.norm(b["obs"])
with torch.no_grad():
    u, uu, probs = agent.prompts(x, g, n=4)
    a = agent.actor(x, u) if focus else agent.actor(x).expand(4, *b["action"].shape)
    inp = torch.cat([x.expand(4, *x.shape), u], -1) if focus else x
    print("prompt density", round(uu.mean().item(), 3))
    share = uu.float().mean((0, 1))   # per control unit: the fraction of (prompt, state) draws that select it
    print("units by how often selected", ", ".join(f"{names[i]} {share[i]:.2f}" for i in share.argsort(descending=True).tolist()))
    print("|a| mean", round(a.abs().mean().item(), 3), "frac |a|>0.99", round((a.abs() > 0.99).float().mean().item(), 3))
    print("a std over states per dim", [round(v, 4) for v in a[0].std(0).tolist()])
    print("a mean per dim", [round(v, 4) for v in a[0].mean(0).tolist()])
    print("a std over prompts", round(a.std(0).mean().item(), 4))
    h = inp
    for i, m in enumerate(agent.actor.net):
        h = m(h)
        if isinstance(m, torch.nn.ReLU):
            print(f"hidden layer {i // 2 + 1}: mean activation {h.mean().item():.3f}, active {(h > 0).float().mean().item():.3f}")
    print("pre-tanh |mean|", round(h.abs().mean().item(), 3))
    print("obs: normalised |x| mean", round(x.abs().mean().item(), 3), "max", round(x.abs().max().item(), 2))
    print("replay action |a|", round(b["action"].abs().mean().item(), 3), "reward mean", round(b["reward"].mean().item(), 4))
# the pull of each term on the actions, per state: |d(-Q)/da| and |d L_div / da| (times the batch, as both are means)
a = a.detach().requires_grad_(True)
l1, l2 = agent.critic(x, a[0])
q = torch.minimum(agent.critic.value(l1), agent.critic.value(l2))
gq, = torch.autograd.grad(-q.mean(), a)
div = per_pair_and_dim(diversity_loss(a, torch.full_like(a, cfg.std_max), u), 4, D)
gd, = torch.autograd.grad(div, a)
B = x.shape[0]
print("Q", round(q.mean().item(), 2), "L_div", round(div.item(), 5))
print("|d(-Q)/da| per state", round(gq[0].norm(dim=-1).mean().item() * B, 4),
      " |dL_div/da| per state and prompt", round(gd.norm(dim=-1).mean().item() * B, 4))
