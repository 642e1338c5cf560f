"""The replay buffer of Algorithm 1 (line 1 fills it, line 35 adds each episode, line 4 samples it).

Whole episodes are stored as CPU tensors, the oldest evicted first; training samples B windows of T
consecutive rows, uniformly over the stream of stored episodes (as DreamerV3 does). It is a data
structure with no part in the algorithm's maths, so it lives here rather than in train.py.
"""

import torch

# An episode of T transitions is stored as T+1 rows, one per observation:
#   obs      [T+1, *obs_shape]  float32 (state) or uint8 (pixels; kept as uint8 to save memory)
#   action   [T+1, A] float32   action[t] is the action that LED to obs[t]; zeros at t=0
#   reward   [T+1]    float32   reward[t] was received on arriving at obs[t]; 0 at t=0
#   is_first [T+1]    bool      True only at t=0
#   cont     [T+1]    float32   1.0, or 0.0 when obs[t] is a true terminal (the env's discount)
# This "arriving" convention puts everything the RSSM needs at step t (previous action, new obs)
# in row t, which is how DreamerV3 stores data.

KEYS = ("obs", "action", "reward", "is_first", "cont")


class Replay:
    """Whole episodes as CPU tensors; FIFO over episodes; uniform over all length-T windows of their stream."""

    def __init__(self, capacity: int):
        self.capacity = int(capacity)
        self.episodes: list[dict] = []
        self.steps = 0  # total stored rows over all episodes
        self._ends = None  # cumulative episode lengths (where each episode ends in the stream), cached

    def __len__(self) -> int:
        return self.steps

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def add_episode(self, ep: dict) -> None:
        missing, extra = set(KEYS) - set(ep), set(ep) - set(KEYS)
        if missing or extra:
            raise ValueError(f"episode keys must be {KEYS}; missing {sorted(missing)}, unexpected {sorted(extra)}")
        if not all(isinstance(ep[k], torch.Tensor) for k in KEYS):
            raise ValueError("episode values must be torch tensors")
        n = ep["obs"].shape[0] if ep["obs"].dim() > 0 else 0
        shapes = {k: tuple(ep[k].shape) for k in KEYS}
        if n < 1 or any(s[:1] != (n,) for s in shapes.values()):
            raise ValueError(f"all episode tensors need the same length T+1 >= 1 along dim 0, got {shapes}")
        if ep["action"].dim() != 2 or any(ep[k].dim() != 1 for k in ("reward", "is_first", "cont")):
            raise ValueError(f"expected action [T+1, A] and reward/is_first/cont [T+1], got {shapes}")
        if ep["is_first"].dtype != torch.bool or not ep["is_first"][0] or ep["is_first"][1:].any():
            raise ValueError("is_first must be a bool tensor that is True at t=0 only")
        for k in ("action", "reward", "cont"):
            if not ep[k].is_floating_point():
                raise ValueError(f"episode {k} must be a floating-point tensor, got {ep[k].dtype}")
        if self.episodes:
            first = self.episodes[0]
            for k in ("obs", "action"):
                if ep[k].shape[1:] != first[k].shape[1:] or (k == "obs" and ep[k].dtype != first[k].dtype):
                    raise ValueError(f"episode {k} is {ep[k].dtype}{list(ep[k].shape[1:])} per step, but the "
                                     f"buffer holds {first[k].dtype}{list(first[k].shape[1:])}")
        ep = {k: ep[k].detach().cpu().contiguous() for k in KEYS}
        for k in ("action", "reward", "cont"):
            ep[k] = ep[k].float()
        self.episodes.append(ep)
        self.steps += n
        # FIFO: drop whole oldest episodes while over capacity, but never the one just added
        # (an episode longer than the capacity would otherwise vanish on arrival).
        while self.steps > self.capacity and len(self.episodes) > 1:
            self.steps -= self.episodes.pop(0)["obs"].shape[0]
        self._ends = None

    def sample(self, B: int, T: int, generator: torch.Generator | None = None) -> dict:
        """B windows of T consecutive rows -> dict of [B, T, ...] tensors.

        The stored episodes, oldest first, form one stream of `self.steps` rows, and every window of
        T consecutive rows of that stream is equally likely: a start row is drawn uniformly from
        [0, steps - T]. A window may run past the end of an episode into the next one; the next
        episode's first row carries is_first = True, so the RSSM restarts from its learned initial
        state there, exactly as when acting. This is how DreamerV3's replay samples too, and it is what
        makes short episodes (MyoSuite's pen twirl drops the pen after ~20 steps) and their terminal
        steps (cont = 0) trainable at all: a window confined to one episode never sees an episode
        shorter than T.
        """
        if T < 1 or B < 1:
            raise ValueError(f"sample needs B >= 1 and T >= 1, got B={B}, T={T}")
        if self.steps < T:
            raise ValueError(f"the buffer holds {self.steps} steps ({self.num_episodes} episodes), "
                             f"too few for one window of {T} steps")
        if self._ends is None:
            self._ends = torch.tensor([e["obs"].shape[0] for e in self.episodes], dtype=torch.long).cumsum(0)
        ends = self._ends                                                 # (num_episodes,)
        starts = torch.randint(self.steps - T + 1, (B,), generator=generator)  # (B,) stream row of each window
        windows = []
        for pos in starts.tolist():
            pieces, left = [], T
            e = int(torch.searchsorted(ends, pos, right=True))            # episode holding stream row pos
            t = pos - (int(ends[e - 1]) if e > 0 else 0)                  # its row inside that episode
            while left > 0:                                               # walk on into later episodes
                n = min(self.episodes[e]["obs"].shape[0] - t, left)
                pieces.append((e, t, n))
                left, e, t = left - n, e + 1, 0
            windows.append(pieces)
        out = {k: torch.stack([torch.cat([self.episodes[e][k][t:t + n] for e, t, n in pieces])
                               for pieces in windows])
               for k in KEYS}                                             # each (B, T, ...)
        # A window usually starts mid-episode, but the model has no memory of what came before:
        # marking its first step is_first makes the RSSM start from its learned initial state,
        # exactly as at a true episode start (DreamerV3 does the same).
        out["is_first"][:, 0] = True
        return out

    def state_dict(self) -> dict:
        return {"capacity": self.capacity, "episodes": list(self.episodes)}

    def load_state_dict(self, d: dict) -> None:
        # Start empty, then re-add every episode: add_episode re-checks each one.
        self.capacity, self.episodes, self.steps = int(d["capacity"]), [], 0
        self._ends = None
        for ep in d["episodes"]:
            self.add_episode(ep)
