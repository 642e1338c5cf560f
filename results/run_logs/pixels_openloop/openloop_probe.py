"""Throwaway probe (issue 52): how far ahead does a trained run's world model predict the reward?

    OMP_NUM_THREADS=1 python openloop_probe.py RUN [RUN ...] --episodes 10 [--data DIR]

On the run's last `episodes` replayed episodes (data it trained on late in the run), or with --data on the last
`episodes` of DIR's replay (a run of the same task and observation type: e.g. the frozen random episodes, the
same for a state and a pixel model); 64 windows of 47 steps;
the filter's posterior up to row t0 = 16, then k = 1 .. 30 prior steps along the replayed actions (no new
observation: the dynamics alone, as imagination uses them). Prints the reward MAE after k steps, against the
reward MAE of the posterior at the same rows and against the MAE of predicting each window's mean reward."""
import argparse
import torch
from diagnose import load_run, posterior_states
from replay import Replay

p = argparse.ArgumentParser()
p.add_argument("runs", nargs="+")
p.add_argument("--episodes", type=int, default=10)
p.add_argument("--image", default="", help="pixel models: save real (top) and open-loop decoded (bottom) frames of 3 windows here")
p.add_argument("--data", nargs="*", default=[], help="one replay run per RUN (its obs type): score on its episodes instead")
args = p.parse_args()
K, T0 = 30, 16
ks = [1, 2, 5, 10, 15, 20, 30]
print("| run | obs | posterior | " + " | ".join(f"k = {k}" for k in ks) + " | window mean |")
print("| --- | --- | --- | " + " | ".join("---" for _ in ks) + " | --- |")
for i, run in enumerate(args.runs):
    cfg, wm, _, full = load_run(run)
    if args.data:
        full = load_run(args.data[i])[3]
    late = Replay(10 ** 9)
    for ep in full.episodes[-args.episodes:]:
        late.add_episode(ep)
    batch = late.sample(64, T0 + K + 1, torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    post = posterior_states(wm, batch, g)
    r = batch["reward"]
    with torch.no_grad():
        post_mae = (wm.reward.mean(wm.rssm.feat(post))[:, T0 + 1:] - r[:, T0 + 1:]).abs().mean().item()
        state, errs, frames = {k: v[:, T0] for k, v in post.items()}, {}, {}
        for k in range(1, K + 1):
            state = wm.rssm.imagine_step(state, batch["action"][:, T0 + k], generator=g)
            errs[k] = (wm.reward.mean(wm.rssm.feat(state)) - r[:, T0 + k]).abs().mean().item()
            if args.image and wm.pixels:
                frames[k] = wm.decoder(wm.rssm.feat({kk: v[:3] for kk, v in state.items()}))
    if args.image and wm.pixels:   # rows: real / open-loop decoded, for each of 3 windows; columns k = 1, 2, 5, ...
        import cv2
        tile = lambda x: (x.clamp(0, 1) * 255).to(torch.uint8).permute(1, 2, 0)          # [S, S, 3] RGB
        rows = []
        for w in range(3):
            rows.append(torch.cat([batch["obs"][w, T0 + k].permute(1, 2, 0) for k in ks], 1))
            rows.append(torch.cat([tile(frames[k][w]) for k in ks], 1))
        grid = torch.cat(rows, 0).flip(-1).contiguous()                                # RGB -> BGR
        grid = grid.repeat_interleave(4, 0).repeat_interleave(4, 1)                    # 4x enlarged
        cv2.imwrite(args.image, grid.numpy())
    base = (r[:, T0 + 1:] - r[:, T0 + 1:].mean(1, keepdim=True)).abs().mean().item()
    print(f"| {run}{' on ' + args.data[i] if args.data else ''} | {cfg.obs} | {post_mae:.3f} | " + " | ".join(f"{errs[k]:.3f}" for k in ks) + f" | {base:.3f} |", flush=True)
