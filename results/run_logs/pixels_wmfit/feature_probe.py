"""Throwaway probe (issue 52): during a fresh world-model fit on a run's replay (as diagnose.py wmfit), is
the reward in the posterior features before the reward head uses it?

    OMP_NUM_THREADS=1 python feature_probe.py RUN --updates 1000 --every 125

Every `every` updates: the reward head's held-out MAE, and the held-out MAE of a ridge regression (closed form,
fitted on 64 training windows of 64 steps) from the features feat = (h, z) to the reward, from h alone,
from z alone, and from the encoder's embedding e_t alone. Every 10th episode held out, as in wmfit."""
import argparse
import dataclasses
import torch
import world_model
from config import Config
from diagnose import load_run, posterior_states
from replay import Replay
from world_model import WorldModel, categorical_kl

p = argparse.ArgumentParser()
p.add_argument("run")
p.add_argument("--updates", type=int, default=1000)
p.add_argument("--every", type=int, default=125)
p.add_argument("--centre", choices=["none", "embed", "image"], default="none",
               help="embed: subtract the batch's mean embedding from e_t; image: subtract the batch's mean frame from the encoder's input")
p.add_argument("--set", nargs="*", default=[], help="NAME=NUMBER config overrides")
args = p.parse_args()
_embed = world_model.WorldModel.embed
if args.centre == "embed":
    world_model.WorldModel.embed = lambda self, obs: (lambda e: e - e.flatten(0, -2).mean(0).detach())(_embed(self, obs))
elif args.centre == "image":
    def _centred(self, obs):
        x = obs.float() / 255.0
        x = x - x.flatten(0, -4).mean(0)                    # the batch's mean frame, per pixel
        net = self.encoder.net
        return net(x.reshape(-1, *x.shape[-3:])).reshape(*obs.shape[:-3], self.encoder.out_dim)
    world_model.WorldModel.embed = _centred
print("centre:", args.centre)
cfg, _, _, full = load_run(args.run)
types = {f.name: f.type for f in dataclasses.fields(Config)}
cfg = dataclasses.replace(cfg, **{k: types[k](v) for k, v in (s.split("=") for s in args.set)})
print("overrides:", args.set or "none")
train, held = Replay(10 ** 9), Replay(10 ** 9)
for i, ep in enumerate(full.episodes):
    (held if i % 10 == 9 else train).add_episode(ep)
torch.manual_seed(0)
first = full.episodes[0]
wm = WorldModel(tuple(first["obs"].shape[1:]), first["action"].shape[1], cfg)
g = torch.Generator().manual_seed(0)
fit_batch = train.sample(64, 64, torch.Generator().manual_seed(5_000))
held_batch = held.sample(128, 64, torch.Generator().manual_seed(10_000))


def parts(batch):
    with torch.no_grad():
        post = posterior_states(wm, batch, torch.Generator().manual_seed(1))
        feat = wm.rssm.feat(post)
        embed = wm.embed(batch["obs"])
        return {"feat": feat.flatten(0, 1), "h": post["deter"].flatten(0, 1),
                "z": post["stoch"].flatten(-2).flatten(0, 1), "embed": embed.flatten(0, 1),
                "head": wm.reward.mean(feat).flatten(),
                "kl": categorical_kl(post["logprobs"], wm.rssm._dist(wm.rssm.prior_net(post["deter"]))).mean().item()}


def ridge_mae(x_fit, y_fit, x_held, y_held, lam=1e-2):
    mu, sd = x_fit.mean(0), x_fit.std(0).clamp_min(1e-6)
    a = torch.cat([(x_fit - mu) / sd, torch.ones(len(x_fit), 1)], 1).double()
    b = torch.cat([(x_held - mu) / sd, torch.ones(len(x_held), 1)], 1).double()
    w = torch.linalg.solve(a.T @ a + lam * len(a) * torch.eye(a.shape[1], dtype=a.dtype), a.T @ y_fit.double())
    return (b @ w - y_held.double()).abs().mean().item()


print("| updates | reward head | ridge on (h, z) | on h | on z | on e_t | KL(post || prior), nats |")
print("| --- | --- | --- | --- | --- | --- | --- |")
for i in range(0, args.updates + 1):
    if i:
        wm.update(train.sample(cfg.batch_size, cfg.batch_length, g))
    if i % args.every == 0:
        f, h = parts(fit_batch), parts(held_batch)
        yf, yh = fit_batch["reward"].flatten(), held_batch["reward"].flatten()
        row = [(h["head"] - yh).abs().mean().item()] + [ridge_mae(f[k], yf, h[k], yh) for k in ("feat", "h", "z", "embed")] + [h["kl"]]
        print(f"| {i} | " + " | ".join(f"{v:.3f}" for v in row) + " |", flush=True)
