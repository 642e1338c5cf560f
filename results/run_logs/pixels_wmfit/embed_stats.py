"""Throwaway (issue 52): how much of a fresh encoder's embedding e_t varies across replayed steps."""
import sys, torch
from diagnose import load_run
from world_model import WorldModel
cfg, _, _, full = load_run(sys.argv[1])
torch.manual_seed(0)
first = full.episodes[0]
wm = WorldModel(tuple(first["obs"].shape[1:]), first["action"].shape[1], cfg)
b = full.sample(64, 64, torch.Generator().manual_seed(0))
with torch.no_grad():
    e = wm.embed(b["obs"]).flatten(0, 1)          # [N, E]
rms = e.pow(2).mean().sqrt().item()
sd = e.std(0)                                    # per-dim std across steps
print(f"{sys.argv[1]}: E = {e.shape[1]}, rms |e| = {rms:.3f}, per-dim std across steps: mean {sd.mean():.4f}, "
      f"median {sd.median():.4f}, max {sd.max():.4f}; mean std / rms = {sd.mean().item() / rms:.4f}")
