"""Throwaway probe (issue 52): does a pixel run's world model see the ball in the cup?

    OMP_NUM_THREADS=1 python results/run_logs/rung_pixels/ball_probe.py RUN --image OUT.png   (from the repo root)

From the run's replay: a rewarded step from each of the last 4 caught episodes and a step from each of the last 4
missed ones (no reward in the whole episode), each after 32 steps of the filter's posterior. Saves the real frames
(top) and the decoder's image of the posterior state (bottom), and prints the reward the head predicts at each."""
import argparse
import sys
import torch
sys.path.insert(0, ".")
from diagnose import load_run, posterior_states

p = argparse.ArgumentParser()
p.add_argument("run")
p.add_argument("--image", required=True)
args = p.parse_args()
_, wm, _, replay = load_run(args.run)
T = 33
caught = [ep for ep in replay.episodes if ep["reward"].sum() > 100]
missed = [ep for ep in replay.episodes if ep["reward"].sum() == 0]
picks = []   # (episode, step index of the window's last row)
for ep in caught[-4:]:
    hits = (ep["reward"] > 0.5).nonzero().flatten()
    picks.append((ep, max(T - 1, int(hits[len(hits) // 2]))))   # inside the catch
for ep in missed[-4:]:
    picks.append((ep, len(ep["reward"]) // 2))                  # the middle of a miss
batch = {k: torch.stack([ep[k][i - T + 1:i + 1] for ep, i in picks]) for k in ("obs", "action", "is_first", "reward")}
batch["is_first"][:, 0] = True   # each window starts the filter afresh (torch.stack made a copy)
post = posterior_states(wm, batch, torch.Generator().manual_seed(0))
with torch.no_grad():
    last = {k: v[:, -1] for k, v in post.items()}
    feat = wm.rssm.feat(last)
    pred = wm.reward.mean(feat)
    decoded = wm.decoder(feat)
for (ep, i), r, rhat in zip(picks, batch["reward"][:, -1], pred):
    print(f"step {i}: reward {r.item():.2f}, predicted {rhat.item():.3f}")
import cv2
tile = lambda x: (x.clamp(0, 1) * 255).to(torch.uint8).permute(1, 2, 0)
grid = torch.cat([torch.cat([batch["obs"][j, -1].permute(1, 2, 0) for j in range(len(picks))], 1),
                  torch.cat([tile(decoded[j]) for j in range(len(picks))], 1)], 0).flip(-1).contiguous()
cv2.imwrite(args.image, grid.repeat_interleave(4, 0).repeat_interleave(4, 1).numpy())
