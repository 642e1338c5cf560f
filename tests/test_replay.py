"""Tests for replay.Replay: episode checks, FIFO eviction, uniform window sampling, checkpointing."""

import io

import pytest
import torch

from replay import Replay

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


def stream(lengths):
    """The rows of episodes 0, 1, ... of these lengths, one after another: (ep_id, t) per stream row."""
    return [(i, t) for i, n in enumerate(lengths) for t in range(n)]


def test_windows_are_contiguous_slices_of_the_episode_stream():
    lengths = (12, 40, 5, 25)
    buf = Replay(10_000)
    for i, n in enumerate(lengths):
        buf.add_episode(episode(i, n))
    rows = stream(lengths)
    g = torch.Generator().manual_seed(0)
    T = 12
    s = buf.sample(300, T, generator=g)
    crossed = 0
    for b in range(300):
        pos = rows.index(window_origin(s, b))                  # stream row the window starts at
        assert pos + T <= len(rows)                             # the window fits in the stream
        expect = rows[pos:pos + T]
        got = [(int(e), int(t)) for e, t in s["obs"][b].tolist()]
        assert got == expect                                    # consecutive rows, in storage order
        for k in ("action", "reward", "cont"):                  # all keys from the same rows
            ref = torch.stack([episode(e, lengths[e])[k][t] for e, t in expect])
            assert torch.equal(s[k][b], ref)
        # is_first: the window's first row, and the first row of every episode it runs into
        assert s["is_first"][b].tolist() == [j == 0 or t == 0 for j, (_, t) in enumerate(expect)]
        crossed += len({e for e, _ in expect}) > 1
    assert crossed > 50  # windows that run into the next episode are drawn, not avoided


def test_short_episodes_and_their_terminals_are_sampled():
    """An episode shorter than T (a dropped pen after a few steps) still reaches the model."""
    buf = Replay(10_000)
    buf.add_episode(episode(0, 30))
    buf.add_episode(episode(1, 4))      # shorter than T, ends with cont = 0
    buf.add_episode(episode(2, 30))
    s = buf.sample(400, 16, generator=torch.Generator().manual_seed(3))
    seen = s["obs"][..., 0] == 1                                  # (B, T) rows of the short episode
    assert seen.any(dim=1).sum() > 50
    assert (s["cont"][seen & (s["obs"][..., 1] == 3)] == 0).all()  # its terminal row, cont = 0


def test_uniform_over_windows():
    """Episodes of 40, 100 and 5 rows form a stream of 145 rows; T = 10 gives 136 windows, each
    equally likely, so a window starts in episode 0 with probability 40/136 (not 1/3)."""
    buf = Replay(10_000)
    for i, n in enumerate((40, 100, 5)):
        buf.add_episode(episode(i, n))
    rows = stream((40, 100, 5))
    g = torch.Generator().manual_seed(1)
    N, T = 20_000, 10
    counts = torch.zeros(len(rows) - T + 1)
    index = {row: i for i, row in enumerate(rows)}
    for _ in range(N // 500):
        s = buf.sample(500, T, generator=g)
        starts = torch.tensor([index[window_origin(s, b)] for b in range(500)])
        counts.index_put_((starts,), torch.ones(500), accumulate=True)
    share = counts[:40].sum() / N
    assert abs(share - 40 / 136) < 0.015, share  # std of the estimate is 0.003
    # Pearson chi-square over the 136 windows against the uniform expectation (df = 135:
    # mean 135, std 16.4); a sampler that favours one episode or one start scores in the thousands.
    expected = N / 136
    chi2 = ((counts - expected) ** 2 / expected).sum()
    assert chi2 < 220, chi2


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
    with pytest.raises(ValueError, match="holds 0 steps"):
        buf.sample(2, 4)
    buf.add_episode(episode(0, 8))
    buf.add_episode(episode(1, 9))
    with pytest.raises(ValueError, match="holds 17 steps"):
        buf.sample(2, 18)
    assert buf.sample(2, 17)["obs"].shape == (2, 17, 2)  # exactly long enough is fine
