"""Tests for train.Replay: episode checks, FIFO eviction, uniform window sampling, checkpointing."""

import io

import pytest
import torch

from train import Replay

A = 3  # action dims of the fake episodes


def episode(ep_id: int, n: int, pixels: bool = False) -> dict:
    """An episode of n rows whose contents encode (ep_id, t), so a sample tells where it came from."""
    t = torch.arange(n)
    if pixels:
        obs = torch.zeros(n, 3, 8, 8, dtype=torch.uint8)
        obs[:, 0] = ep_id                       # channel 0 = episode id
        obs[:, 1] = t.to(torch.uint8)[:, None, None]  # channel 1 = time step (n < 256)
    else:
        obs = torch.stack([torch.full((n,), float(ep_id)), t.float()], -1)  # (n, 2) = (ep_id, t)
    action = (1000 * ep_id + t).float()[:, None].repeat(1, A)
    action[0] = 0.0
    reward = (1000 * ep_id + t).float()
    reward[0] = 0.0
    is_first = torch.zeros(n, dtype=torch.bool)
    is_first[0] = True
    cont = torch.ones(n)
    cont[-1] = 0.0
    return dict(obs=obs, action=action, reward=reward, is_first=is_first, cont=cont)


def window_origin(batch: dict, b: int):
    """(episode id, start t) of window b of a state-obs batch."""
    return int(batch["obs"][b, 0, 0]), int(batch["obs"][b, 0, 1])


# ---- sampling -------------------------------------------------------------------------------

def test_sample_shapes_and_dtypes_state():
    buf = Replay(10_000)
    buf.add_episode(episode(0, 50))
    s = buf.sample(4, 10)
    assert set(s) == {"obs", "action", "reward", "is_first", "cont"}
    assert s["obs"].shape == (4, 10, 2) and s["obs"].dtype == torch.float32
    assert s["action"].shape == (4, 10, A) and s["action"].dtype == torch.float32
    assert s["reward"].shape == (4, 10) and s["reward"].dtype == torch.float32
    assert s["is_first"].shape == (4, 10) and s["is_first"].dtype == torch.bool
    assert s["cont"].shape == (4, 10) and s["cont"].dtype == torch.float32


def test_sample_shapes_and_dtypes_pixels():
    buf = Replay(10_000)
    buf.add_episode(episode(0, 30, pixels=True))
    buf.add_episode(episode(1, 30, pixels=True))
    s = buf.sample(5, 7)
    assert s["obs"].shape == (5, 7, 3, 8, 8) and s["obs"].dtype == torch.uint8  # stays uint8
    # windows are still contiguous slices of one episode
    for b in range(5):
        assert (s["obs"][b, :, 0] == s["obs"][b, 0, 0, 0, 0]).all()
        t = s["obs"][b, :, 1, 0, 0].long()
        assert torch.equal(t, t[0] + torch.arange(7))


def test_windows_are_contiguous_slices_of_one_episode():
    buf = Replay(10_000)
    for i, n in enumerate((12, 40, 25)):
        buf.add_episode(episode(i, n))
    g = torch.Generator().manual_seed(0)
    T = 12
    s = buf.sample(200, T, generator=g)
    for b in range(200):
        ep_id, start = window_origin(s, b)
        assert (s["obs"][b, :, 0] == ep_id).all()                       # one episode
        assert torch.equal(s["obs"][b, :, 1], start + torch.arange(T).float())  # consecutive steps
        ref = episode(ep_id, (12, 40, 25)[ep_id])                       # all keys from the same rows
        for k in ("action", "reward", "cont"):
            assert torch.equal(s[k][b], ref[k][start:start + T])
        assert start + T <= (12, 40, 25)[ep_id]                         # window inside the episode


def test_uniform_over_windows():
    """Episodes of 40 and 100 rows, T = 10: 31 and 91 windows. Each window must be equally likely,
    so episode 0 is drawn 31/122 = 25.4% of the time (not 50%, and not 40/140 = 28.6%)."""
    buf = Replay(10_000)
    buf.add_episode(episode(0, 40))
    buf.add_episode(episode(1, 100))
    buf.add_episode(episode(2, 5))  # shorter than T: must never be drawn
    g = torch.Generator().manual_seed(1)
    N, T = 20_000, 10
    counts = torch.zeros(2, 91)
    for _ in range(N // 500):
        s = buf.sample(500, T, generator=g)
        ep, start = s["obs"][:, 0, 0].long(), s["obs"][:, 0, 1].long()
        assert (ep != 2).all()
        counts.index_put_((ep, start), torch.ones(500), accumulate=True)
    share = counts[0].sum() / N
    assert abs(share - 31 / 122) < 0.015, share  # std of the estimate is 0.003
    assert counts[0, 31:].sum() == 0             # no window of episode 0 starts past t = 30
    # Pearson chi-square over the 122 windows against the uniform expectation (df = 121:
    # mean 121, std 15.6); a sampler that favours one episode or one start scores in the thousands.
    observed = torch.cat([counts[0, :31], counts[1]])
    expected = N / 122
    chi2 = ((observed - expected) ** 2 / expected).sum()
    assert chi2 < 200, chi2


def test_is_first_set_at_window_start_only():
    buf = Replay(10_000)
    buf.add_episode(episode(0, 60))
    s = buf.sample(64, 16, generator=torch.Generator().manual_seed(2))
    assert s["is_first"][:, 0].all()
    assert not s["is_first"][:, 1:].any()
    assert buf.episodes[0]["is_first"].sum() == 1  # the stored episode is not modified


def test_seeded_sampling_is_deterministic():
    def make():
        buf = Replay(10_000)
        for i in range(4):
            buf.add_episode(episode(i, 20 + 10 * i))
        return buf
    a = make().sample(32, 8, generator=torch.Generator().manual_seed(7))
    b = make().sample(32, 8, generator=torch.Generator().manual_seed(7))
    c = make().sample(32, 8, generator=torch.Generator().manual_seed(8))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["obs"], c["obs"])


def test_window_of_whole_episode():
    buf = Replay(10_000)
    buf.add_episode(episode(0, 10))
    s = buf.sample(3, 10)
    assert (s["obs"][:, :, 1] == torch.arange(10).float()).all()


# ---- capacity -------------------------------------------------------------------------------

def test_fifo_eviction_of_whole_episodes():
    buf = Replay(100)
    buf.add_episode(episode(0, 40))
    buf.add_episode(episode(1, 40))
    assert len(buf) == 80 and buf.num_episodes == 2
    buf.add_episode(episode(2, 40))  # 120 > 100: the oldest episode goes
    assert len(buf) == 80 and buf.num_episodes == 2
    assert [int(e["obs"][0, 0]) for e in buf.episodes] == [1, 2]
    buf.add_episode(episode(3, 10))  # 90 <= 100: nothing goes
    assert [int(e["obs"][0, 0]) for e in buf.episodes] == [1, 2, 3] and len(buf) == 90
    buf.add_episode(episode(4, 60))  # 150: episodes 1 and 2 go (110 after one, still too many)
    assert [int(e["obs"][0, 0]) for e in buf.episodes] == [3, 4] and len(buf) == 70
    # the evicted episodes are never sampled again
    s = buf.sample(200, 5, generator=torch.Generator().manual_seed(0))
    assert set(s["obs"][:, 0, 0].long().tolist()) <= {3, 4}


def test_newest_episode_is_never_evicted():
    buf = Replay(50)
    buf.add_episode(episode(0, 40))
    buf.add_episode(episode(1, 120))  # longer than the whole capacity
    assert buf.num_episodes == 1 and len(buf) == 120
    assert int(buf.episodes[0]["obs"][0, 0]) == 1
    buf.add_episode(episode(2, 10))   # now the long one is the oldest and goes
    assert [int(e["obs"][0, 0]) for e in buf.episodes] == [2] and len(buf) == 10


# ---- checkpointing --------------------------------------------------------------------------

def test_state_dict_round_trip_gives_identical_samples():
    buf = Replay(500)
    for i in range(5):
        buf.add_episode(episode(i, 30 + 7 * i, pixels=True))
    f = io.BytesIO()
    torch.save(buf.state_dict(), f)
    f.seek(0)
    restored = Replay(1)
    restored.load_state_dict(torch.load(f))
    assert restored.capacity == 500 and len(restored) == len(buf) and restored.num_episodes == buf.num_episodes
    a = buf.sample(16, 9, generator=torch.Generator().manual_seed(3))
    b = restored.sample(16, 9, generator=torch.Generator().manual_seed(3))
    assert all(torch.equal(a[k], b[k]) and a[k].dtype == b[k].dtype for k in a)
    # and it keeps working as a FIFO with the restored capacity
    restored.add_episode(episode(9, 100, pixels=True))
    assert len(restored) <= 500


# ---- errors ---------------------------------------------------------------------------------

def test_bad_episodes_are_rejected():
    buf = Replay(1000)
    ep = episode(0, 10)
    with pytest.raises(ValueError, match="missing"):
        buf.add_episode({k: v for k, v in ep.items() if k != "cont"})
    with pytest.raises(ValueError, match="unexpected"):
        buf.add_episode({**ep, "rewards": ep["reward"]})
    with pytest.raises(ValueError, match="same length"):
        buf.add_episode({**ep, "reward": ep["reward"][:-1]})
    with pytest.raises(ValueError, match="action"):
        buf.add_episode({**ep, "action": ep["action"][:, 0]})
    with pytest.raises(ValueError, match="is_first"):
        buf.add_episode({**ep, "is_first": torch.ones(10, dtype=torch.bool)})
    with pytest.raises(ValueError, match="is_first"):
        buf.add_episode({**ep, "is_first": ep["is_first"].float()})
    with pytest.raises(ValueError, match="tensor"):
        buf.add_episode({**ep, "reward": ep["reward"].tolist()})
    assert len(buf) == 0 and buf.num_episodes == 0  # nothing half-added
    buf.add_episode(ep)
    with pytest.raises(ValueError, match="obs"):
        buf.add_episode(episode(1, 10, pixels=True))  # different obs than the buffer holds
    with pytest.raises(ValueError, match="action"):
        buf.add_episode({**episode(1, 10), "action": torch.zeros(10, A + 1)})
    assert buf.num_episodes == 1


def test_sampling_too_short_or_empty_is_a_clear_error():
    buf = Replay(1000)
    with pytest.raises(ValueError, match="no stored episode"):
        buf.sample(2, 4)
    buf.add_episode(episode(0, 8))
    buf.add_episode(episode(1, 9))
    with pytest.raises(ValueError, match="longest 9"):
        buf.sample(2, 10)
    assert buf.sample(2, 9)["obs"].shape == (2, 9, 2)  # exactly long enough is fine
