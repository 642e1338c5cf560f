"""Golden numbers: the tiny defaults must compute exactly what they computed when these were recorded.

A change that must not move the numbers (a refactor, a knob removed, a rename) proves it here instead of
with 50K-frame re-runs. Recorded by

    python tests/test_golden.py          # writes this machine's record into tests/golden.json

on the commit that each record names. Three things are checked, each to the bit:
  - two seeded updates (world model, then actor-critic: train.update) of FOCUS at the tiny defaults, and
    two of its flat variant (--preference off): every logged loss and gradient norm, and a checksum of
    every parameter and optimiser moment afterwards;
  - the metrics.jsonl rows of a short seeded run of train.py at the tiny defaults (prefill, updates, SMC
    evaluations), every key but the timings.

Bits are only defined for one set of CPU kernels, so golden.json holds one record per kernel set that
torch picks (torch.backends.cpu.get_cpu_capability(): AVX2, AVX512, ...) and per CPU vendor. A tolerance
is no substitute: on AVX512 the first update differs from AVX2's in the 7th digit, and 800 frames of RL
(actions, episodes, evaluations) carry that to 6% in a return. MKL picks its matrix kernels by the
processor too: ATEN_CPU_CAPABILITY=avx2 on an AVX512 machine does not give AVX2's bits, and an AMD EPYC
with AVX512 differs from the AVX512 record made on another machine in the 7th digit of the first update, at
the commit that record names.
So a record's key is "KERNELS VENDOR" (e.g. "AVX512 AuthenticAMD"); the records made before vendors were
told apart carry the kernel set alone and serve any vendor that has no record of its own. On a machine
with no record for its kernel set the tests skip and say so. To add one, record in a worktree of the
commit that the other records name, as they were recorded:

    git worktree add /tmp/golden <commit> && cp tests/test_golden.py /tmp/golden/tests/
    cd /tmp/golden && python tests/test_golden.py    # adds this machine's record to its tests/golden.json

then copy that record into this golden.json. Re-record every kernel set only on purpose, when a change is
meant to move the numbers, and say so in the commit.
"""
import json
import platform
import subprocess
import sys
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))
GOLDEN = HERE / "golden.json"

import config  # noqa: E402
import train  # noqa: E402
from replay import Replay  # noqa: E402

# metrics.jsonl keys that measure time or how the machine ran it, not computation
TIMINGS = {"wall_s", "fps", "fps_run", "updates_per_s", "ms_wm_update", "ms_ac_update", "threads"}
# the short run: the tiny preset's networks and losses, small budgets and short episodes
# (recorded when one evaluation episode was the default: --eval_episodes 1 keeps that evaluation)
RUN = ["--task", "cartpole_balance", "--steps", "800", "--prefill", "400", "--episode_frames", "200",
       "--eval_every", "400", "--log_every", "200", "--seed", "3", "--eval_episodes", "1"]


class FakeEnv:
    """Sizes of walker (24 observations, 6 actions), for building the models without a simulator."""
    obs_shape, action_dim = (24,), 6
    control_units = [[i] for i in range(6)]
    unit_names = [f"unit{i}" for i in range(6)]


def synthetic_replay(seed):
    """Three 100-step episodes of seeded random observations, actions and rewards."""
    g = torch.Generator().manual_seed(seed)
    replay = Replay(10_000)
    for _ in range(3):
        n = 101
        replay.add_episode({
            "obs": torch.randn(n, 24, generator=g),
            "action": torch.rand(n, 6, generator=g) * 2 - 1,
            "reward": torch.rand(n, generator=g),
            "is_first": torch.arange(n) == 0,
            "cont": torch.ones(n)})
    return replay


def checksum(module_or_opt):
    """(sum, sum of squares) of every tensor of a module's parameters or an optimiser's state."""
    if isinstance(module_or_opt, torch.optim.Optimizer):
        tensors = [v for s in module_or_opt.state.values() for v in s.values() if torch.is_tensor(v) and v.dim() > 0]
    else:
        tensors = list(module_or_opt.parameters())
    total = sum(t.detach().double().sum() for t in tensors)
    squares = sum((t.detach().double() ** 2).sum() for t in tensors)
    return [float(total), float(squares)]


def two_updates(argv):
    """Two train.update calls at the config that `argv` parses to: metrics of each, checksums after."""
    torch.manual_seed(0)
    cfg, _ = config.parse_args(argv)
    wm, agent = train.build(cfg, FakeEnv())[:2]   # (before issue 50 it returned the planner too)
    replay = synthetic_replay(1)
    generators = {"cpu": torch.Generator().manual_seed(2), "model": torch.Generator().manual_seed(3)}
    out = {"updates": []}
    for _ in range(2):
        m = train.update(cfg, wm, agent, replay, generators, torch.device("cpu"))
        out["updates"].append({k: v for k, v in m.items() if k not in TIMINGS})
    out["checksums"] = {"wm": checksum(wm), "agent": checksum(agent), "wm_opt": checksum(wm.opt),
                        "actor_opt": checksum(agent.actor_opt), "critic_opt": checksum(agent.critic_opt)}
    return out


def short_run(logdir):
    """The metrics.jsonl rows of `python train.py RUN`, in a fresh process on one thread, timings left out."""
    code = ("import sys, torch; torch.set_num_threads(1); sys.argv = ['train.py'] + sys.argv[1:]; "
            "import train; train.stop_like_ctrl_c(); train.main()")
    subprocess.run([sys.executable, "-c", code, *RUN, "--logdir", str(logdir)], cwd=REPO, check=True,
                   capture_output=True)
    rows = [json.loads(line) for line in (Path(logdir) / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in rows]


def record(tmp):
    torch.set_num_threads(1)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                            text=True).stdout.strip()
    return {"commit": commit, "torch": torch.__version__,
            "focus_updates": two_updates([]), "flat_updates": two_updates(["--preference", "off"]),
            "run": short_run(Path(tmp) / "run")}


def assert_same(got, want, where="golden"):
    """Every number the same to the bit, every key and list length the same."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), \
            f"{where}: keys differ: extra {sorted(set(got) - set(want))}, missing {sorted(set(want) - set(got))}"
        for k in want:
            assert_same(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{where}: length {len(got)} != {len(want)}"
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same(g, w, f"{where}[{i}]")
    elif isinstance(want, float) and not isinstance(want, bool):
        assert got == want, f"{where}: {got!r} != {want!r} (recorded)"
    else:
        assert got == want, f"{where}: {got!r} != {want!r} (recorded)"


def machine():
    """This machine's record key: torch's CPU kernel set and the CPU's vendor, e.g. "AVX512 AuthenticAMD"."""
    kernels, vendor = torch.backends.cpu.get_cpu_capability(), platform.processor() or "unknown"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():    # Linux: platform.processor() is often empty there
        vendor = next((line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                       if line.startswith("vendor_id")), vendor)
    return f"{kernels} {vendor}"


def golden():
    """This machine's record: its kernel set and vendor's, else its kernel set's (recorded before vendors
    were told apart); the test skips where there is neither."""
    records, key = json.loads(GOLDEN.read_text()), machine()
    kernels = key.split()[0]
    if key not in records and kernels not in records:
        pytest.skip(f"golden.json has no record for {key} (it has {', '.join(records)}); "
                    f"the module docstring says how to add one")
    return records.get(key, records.get(kernels))


def test_two_focus_updates_at_the_tiny_defaults_are_unchanged():
    want = golden()["focus_updates"]    # (first: it skips where there is no record)
    assert_same(two_updates([]), want, "focus_updates")


def test_two_flat_updates_at_the_tiny_defaults_are_unchanged():
    want = golden()["flat_updates"]
    assert_same(two_updates(["--preference", "off"]), want, "flat_updates")


def test_a_short_run_at_the_tiny_defaults_logs_the_same_rows(tmp_path):
    want = golden()["run"]
    assert_same(short_run(tmp_path / "run"), want, "run")


if __name__ == "__main__":
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        data = record(tmp)
    key = machine()
    records = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    records[key] = data
    GOLDEN.write_text(json.dumps(records, indent=1) + "\n")
    print(f"wrote the {key} record of {GOLDEN}: commit {data['commit']}, {len(data['run'])} run rows")
