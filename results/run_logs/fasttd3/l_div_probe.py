# From a FastTD3-FOCUS checkpoint, with its critics frozen: K actor updates (AdamW, the run's rate) on one loss,
# and where the actor goes: the fraction of saturated actions (|a| > 0.99), the smallest std of an action dimension
# over 2048 replayed states (0: one fixed action whatever the state), the mean action, and the critic's Q there.
#   PYTHONPATH=. python results/run_logs/fasttd3/l_div_probe.py RUN_DIR LOSS K
# LOSS: q (-Q alone), full (-Q + L_div + L_cst), div (L_div + L_cst), div_nosg (the same, Eq. 3 without its sg)
import sys, torch
from pathlib import Path
from focus import diversity_loss, consistency_loss, normal_kl, per_pair_and_dim
from load_run import load_run

run, mode, K = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3])
torch.manual_seed(0)
cfg, agent, replay, _ = load_run(run)
D = agent.action_dim
agent.critic.requires_grad_(False)


def diversity_without_sg(mean, std, u):   # focus.diversity_loss with the second distribution not detached
    kl = normal_kl(mean[:, None], std[:, None], mean[None], std[None])
    return -(u[:, None] * (1 - u[None]) * kl).sum((0, 1, 3)).mean()


def q_of(x, a):
    l1, l2 = agent.critic(x, a)
    return torch.minimum(agent.critic.value(l1), agent.critic.value(l2))


def report(k):
    with torch.no_grad():
        g = torch.Generator().manual_seed(0)
        x = agent.norm(replay.sample(2048, g)["obs"])
        u, _, _ = agent.prompts(x, g, n=cfg.n_c)
        a = agent.actor(x, u)
        print(f"{mode:9s} {k:4d} updates: saturated {(a.abs() > 0.99).float().mean():.3f}, "
              f"smallest std over states {a[0].std(0).min():.4f}, mean a {[round(v, 2) for v in a[0].mean(0).tolist()]}, "
              f"Q {q_of(x, a[0]).mean():.2f}")


g = torch.Generator().manual_seed(1)
report(0)
for k in range(1, K + 1):
    x = agent.norm(replay.sample(cfg.batch_size, g)["obs"])
    u, _, _ = agent.prompts(x, g, n=cfg.n_c)
    a = agent.actor(x, u)
    std = torch.full_like(a, cfg.std_max)
    div = per_pair_and_dim((diversity_loss if mode != "div_nosg" else diversity_without_sg)(a, std, u), cfg.n_c, D)
    cst = per_pair_and_dim(consistency_loss(a, std, u), cfg.n_c, D)
    q = q_of(x, a[0]).mean()
    loss = {"q": -q, "full": -q + div + cst, "div": div + cst, "div_nosg": div + cst}[mode]
    agent.actor_opt.zero_grad(set_to_none=True)
    loss.backward()
    agent.actor_opt.step()
    if k % (K // 4) == 0:
        report(k)
