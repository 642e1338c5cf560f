"""train.py end to end on a real DMC task: outputs, resume, interruption, --eval, ablations, bad input.

The runs are tiny (small networks, 100-frame episodes, a few hundred frames) so that the file takes
about a minute on two cores; they exercise exactly the code path of the real `--config tiny` run.
"""
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pytest
import torch

import train
from config import load_config
from replay import Replay

REPO = Path(__file__).resolve().parents[1]

# Small everything: the loop, not the learning, is under test here.
SMALL = ["--task", "cartpole_balance", "--deter", "32", "--hidden", "32", "--stoch_groups", "4",
         "--stoch_classes", "4", "--batch_size", "4", "--batch_length", "8", "--imag_starts", "16",
         "--horizon", "4", "--n_p", "16", "--plan_horizon", "3", "--episode_frames", "100",
         "--train_ratio", "16", "--log_every", "100", "--eval_every", "200", "--cnn_depth", "4",
         "--cem_samples", "32", "--cem_elites", "8", "--cem_iters", "2", "--mppi_samples", "32",
         "--mppi_policy_samples", "4", "--mppi_elites", "8", "--mppi_iters", "2", "--eval_episodes", "2"]


def run(tmp_path, *extra, name="run"):
    logdir = tmp_path / name
    train.main(SMALL + ["--logdir", str(logdir), *extra])
    return logdir


def metrics(logdir):
    return [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """One complete run (400 frames, prefill 200) shared by the tests that only read its outputs."""
    return run(tmp_path_factory.mktemp("finished"), "--steps", "400", "--prefill", "200")


@pytest.mark.end_to_end
def test_run_writes_every_output(finished_run):
    """A whole run at the defaults (world model, imagination, actor and critic, the policy collecting, SMC
    evaluating) writes its config, metrics with every loss, value calibration, checkpoint, plots and
    evaluation video."""
    d = finished_run
    cfg = load_config(d / "config.json")
    assert cfg.steps == 400 and cfg.task == "cartpole_balance" and cfg.logdir == str(d)
    rows = metrics(d)
    assert rows[-1]["env_steps"] == 400
    trained = [r for r in rows if "wm_loss" in r]
    assert trained, "no update was logged"
    for key in ("step", "env_steps", "wall_s", "fps", "wm_loss", "wm_recon", "actor_loss", "critic_loss",
                "L_div", "L_cst", "prompt_density", "ms_wm_update", "ms_ac_update", "updates_per_s",
                "action_std", "imag_value", "return_scale", "imag_return", "action_std_start", "action_mean_abs_start"):
        assert key in trained[-1], key
    # |tanh mean| of the policy at the real states, and its std in DreamerV3's [0.1, 1]
    assert all(0.0 <= r["action_mean_abs_start"] <= 1.0 and 0.1 <= r["action_std_start"] <= 1.0 for r in trained)
    # value calibration from the episodes the agent acted in (not the random prefill)
    acted = [r for r in rows if "calib_value" in r]
    assert acted and all(math.isfinite(r["calib_value"]) and r["calib_return"] >= 0 for r in acted)
    # the policy collects (--collect policy): no SMC in training, so no effective sample size is logged
    # (test_each_ablation_flag_runs checks it with SMC collecting)
    assert cfg.collect == "policy" and not any("smc_ess" in r for r in rows)
    evals = [r for r in rows if "eval_return_mean" in r]
    assert evals and all("eval_return_std" in r and len(r["eval_returns"]) == cfg.eval_episodes for r in evals)
    # SMC evaluates, and each evaluation logs its effective sample size: the median over its decisions,
    # between 1 (one particle takes all the weight) and N_p (a uniform draw)
    assert all(1.0 <= r["eval_smc_ess"] <= cfg.n_p for r in evals)
    # an episode that ends on a logging frame is in that frame's line, not in a second line at the
    # same frame count (which drew a vertical step in the plots)
    for key in ("episode_return", "calib_value"):
        frames = [r["env_steps"] for r in rows if key in r]
        assert len(frames) == len(set(frames)), (key, frames)
    # the periodic lines sit on a grid of log_every frames (after the first, at the first step), whatever
    # evaluation lines come between them
    periodic = [r["env_steps"] for r in rows if "eval_return_mean" not in r][1:]
    assert periodic and all(f % cfg.log_every == 0 for f in periodic), periodic
    assert (d / "checkpoint.pt").is_file() and not (d / "checkpoint.pt.tmp").exists()
    for name in ("learning_curve", "losses", "value_calibration", "policy", "preferences_top8",
                 "preferences_all", "preferences_time"):
        img = cv2.imread(str(d / "plots" / f"{name}.png"))
        assert img is not None and img.shape[0] >= 50 and img.shape[1] >= 200, name
        assert (img < 250).mean() > 0.01, f"{name}.png is blank"
    assert cv2.imread(str(d / "plots" / "learning_curve.png")).shape[:2] == (400, 640)
    video = cv2.VideoCapture(str(d / "videos" / "eval.mp4"))
    n, (ok, frame) = int(video.get(cv2.CAP_PROP_FRAME_COUNT)), video.read()
    assert ok and n == 50 and frame.shape[0] == 256 and frame.shape[1] > 256   # frame + prompt panel


def test_evaluation_runs_its_episodes_side_by_side_one_env_each():
    """evaluate() runs one episode on each env of a VecEnv, all at once, asking for one batch of actions per
    decision: each return is what its env gives alone for the same actions, also where the episodes end at
    different times (the ended ones drop out). The evaluation envs are seeded apart, the same every time."""
    import envs

    class ZeroActing:   # stands in for Acting: the zero action for every row, and a record of the batch sizes
        batches = []

        def reset(self):
            pass

        def __call__(self, obs, generator):
            self.batches.append(obs.shape[0])
            return torch.zeros(obs.shape[0], 1), {}

    seeds, frames = train.eval_seeds(0, 3), (20, 40, 60)
    assert seeds == [10_000, 20_000, 30_000] and train.eval_seeds(1, 2) == [10_001, 20_001]
    vec = envs.VecEnv([envs.make_env("cartpole_balance", seed=s, max_frames=m) for s, m in zip(seeds, frames)])
    acting = ZeroActing()
    returns, trace = train.evaluate(vec, acting, None)
    assert set(acting.batches) == {3} and len(acting.batches) == 30     # the longest episode's 60 / 2 decisions
    for seed, m, ret in zip(seeds, frames, returns):
        env, total, done = envs.make_env("cartpole_balance", seed=seed, max_frames=m), 0.0, False
        env.reset()
        while not done:
            _, reward, done, _ = env.step(torch.zeros(1))
            total += reward
        assert ret == total
    assert len(set(returns)) == 3


def test_updates_follow_train_ratio(finished_run):
    # 200 trained frames x train_ratio 16 / (B*T = 32) = 100 updates
    assert metrics(finished_run)[-1]["step"] == 100


@pytest.fixture(scope="module")
def policy_run(tmp_path_factory):
    """The finished run's settings with the policy alone acting (no planning), for the tests that compare with it
    bit for bit. On one thread, as the tests' runs (conftest's one_thread is set up after a module's fixtures):
    two threads sum in another order, to other last bits."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run(tmp_path_factory.mktemp("policy"), "--steps", "400", "--prefill", "200", "--planner", "policy")
    finally:
        torch.set_num_threads(before)


def test_the_learner_draws_the_same_random_numbers_with_and_without_planning(tmp_path, policy_run):
    """Acting has a generator of its own (a NOTE in train.py): SMC's many draws per decision leave the learner's
    stream where the policy alone leaves it, so that a with / without pair imagines with the same random numbers."""
    d = run(tmp_path, "--steps", "400", "--prefill", "200", "--planner", "smc", "--collect", "planner", name="smc")
    smc = torch.load(d / "checkpoint.pt", weights_only=False)
    policy = torch.load(policy_run / "checkpoint.pt", weights_only=False)
    assert smc["counters"]["updates"] == policy["counters"]["updates"] > 0
    assert torch.equal(smc["generators"]["model"], policy["generators"]["model"])   # imagination
    assert torch.equal(smc["torch_rng"], policy["torch_rng"])                       # the world model's latents
    assert torch.equal(smc["generators"]["cpu"], policy["generators"]["cpu"])       # replay windows
    assert not torch.equal(smc["generators"]["act"], policy["generators"]["act"])   # what the planners drew


def test_collecting_with_the_policy_trains_as_without_planning_and_evaluates_with_the_planner(tmp_path, policy_run):
    """--collect policy: pi_phi1, pi_phi2 act while training, SMC at evaluation. Evaluations draw from a fresh
    generator of their own, so the run trains bit for bit as one with --planner policy, also when it is evaluated
    more often (eval_generator's NOTE); only its evaluations, made with SMC, differ."""
    d = run(tmp_path, "--steps", "400", "--prefill", "200", "--collect", "policy", "--eval_every", "100", name="collect")
    ckpts, rows = {}, {}
    for name, path in (("collect", d), ("policy", policy_run)):
        ckpts[name], rows[name] = torch.load(path / "checkpoint.pt", weights_only=False), metrics(path)
    a, b = ckpts["collect"], ckpts["policy"]
    assert a["counters"]["updates"] == b["counters"]["updates"] > 0
    for part in ("wm", "agent"):
        assert a[part].keys() == b[part].keys()
        assert all(torch.equal(a[part][k], b[part][k]) for k in a[part]), part
    episodes = lambda c: c["replay"]["episodes"]                        # the same data collected
    assert len(episodes(a)) == len(episodes(b)) and all(
        torch.equal(x[k], y[k]) for x, y in zip(episodes(a), episodes(b)) for k in x)
    for k in ("cpu", "model", "act"):
        assert torch.equal(a["generators"][k], b["generators"][k]), k
    assert torch.equal(a["torch_rng"], b["torch_rng"])
    # no SMC while collecting; SMC at evaluation: other returns than the policy's, on the same weights
    assert not any("smc_ess" in r for r in rows["collect"])
    assert all("eval_smc_ess" in r for r in rows["collect"] if "eval_returns" in r)
    assert not any("eval_smc_ess" in r for r in rows["policy"])
    evals = lambda name: [r["eval_returns"] for r in rows[name] if "eval_returns" in r]
    assert len(evals("collect")) > len(evals("policy")) >= 2
    assert evals("collect")[-1] != evals("policy")[-1]


def test_a_checkpoint_without_one_of_its_generators_is_refused(finished_run, tmp_path):
    """A checkpoint holds the state of every random-number generator of the run (replay, learner, acting):
    one that lacks any of them cannot continue the run as it was and is refused with a clear error."""
    import envs
    cfg = load_config(finished_run / "config.json")
    env = envs.make_env(cfg.task, seed=0, **train.env_options(cfg))
    wm, agent = train.build(cfg, env)
    env.close()
    ckpt = torch.load(finished_run / "checkpoint.pt", weights_only=False)
    assert sorted(ckpt["generators"]) == ["act", "cpu", "model"]
    gens = {"cpu": torch.Generator(), "model": torch.Generator(), "act": torch.Generator()}
    train.load_checkpoint(finished_run / "checkpoint.pt", wm, agent, Replay(cfg.replay_capacity), gens)
    assert all(torch.equal(gens[k].get_state(), ckpt["generators"][k]) for k in gens)
    for missing in ("act", "model"):
        bad = dict(ckpt, generators={k: v for k, v in ckpt["generators"].items() if k != missing})
        torch.save(bad, tmp_path / f"{missing}.pt")
        with pytest.raises(RuntimeError, match="cannot be loaded"):
            train.load_checkpoint(tmp_path / f"{missing}.pt", wm, agent, Replay(cfg.replay_capacity), dict(gens))


def test_planner_stats_is_the_median_effective_sample_size_of_the_episode():
    rec = train.EpisodeRecorder(torch.zeros(3), 2)
    for ess in (64.0, 2.0, 5.0, 9.0):
        rec.add(torch.zeros(3), torch.zeros(2), 0.0, 1.0, 0.0, ess)
    assert rec.planner_stats() == {"smc_ess": 7.0}
    # decisions without an SMC draw (the policy, CEM, MPPI; random prefill actions) report nothing
    rec = train.EpisodeRecorder(torch.zeros(3), 2)
    rec.add(torch.zeros(3), torch.zeros(2), 0.0, 1.0, 0.0)
    assert rec.planner_stats() is None


@pytest.mark.end_to_end
def test_eval_of_a_saved_run(finished_run, capsys):
    """`train.py --eval RUN` loads the checkpoint of a finished run, evaluates it and writes eval.json."""
    os.remove(finished_run / "videos" / "eval.mp4")
    result = train.main(["--eval", str(finished_run)])
    assert set(result) >= {"eval_return_mean", "eval_return_std", "eval_returns"}
    assert json.loads((finished_run / "eval.json").read_text())["eval_return_mean"] == result["eval_return_mean"]
    # the same random numbers as the run's own final evaluation (eval_generator), on the same weights and episodes
    assert result["eval_returns"] == [r for r in metrics(finished_run) if "eval_returns" in r][-1]["eval_returns"]
    assert (finished_run / "videos" / "eval.mp4").is_file()
    assert "eval return" in capsys.readouterr().out


def test_resume_continues_with_the_replay_intact(tmp_path):
    d = run(tmp_path, "--steps", "300", "--prefill", "200")
    before = torch.load(d / "checkpoint.pt", weights_only=False)
    assert before["counters"]["env_steps"] == 300 and len(before["replay"]["episodes"]) == 3
    train.main(["--resume", str(d), "--steps", "500"])
    after = torch.load(d / "checkpoint.pt", weights_only=False)
    assert after["counters"]["env_steps"] == 500
    assert after["counters"]["updates"] == before["counters"]["updates"] + 100   # 200 frames x 16 / 32
    assert len(after["replay"]["episodes"]) == 5
    for old, new in zip(before["replay"]["episodes"], after["replay"]["episodes"]):
        assert all(torch.equal(old[k], new[k]) for k in old)              # the old episodes are kept as they were
    steps = [r["env_steps"] for r in metrics(d)]
    assert steps == sorted(steps) and steps[-1] == 500
    assert load_config(d / "config.json").steps == 500


def test_corrupt_checkpoint_is_a_clear_error(finished_run, tmp_path, capsys):
    import shutil
    d = tmp_path / "corrupt"
    shutil.copytree(finished_run, d)
    (d / "checkpoint.pt").write_bytes(b"not a checkpoint")
    for argv in (["--resume", str(d)], ["--eval", str(d)]):
        with pytest.raises(SystemExit) as exit_info:
            train.main(argv)
        assert exit_info.value.code == 2
        assert "cannot be loaded" in capsys.readouterr().err


class _RunsCode:
    """Unpickling this calls os.system: what a malicious checkpoint would do."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_checkpoint_with_a_pickled_callable_is_refused(finished_run, tmp_path, capsys):
    import shutil
    d = tmp_path / "evil"
    shutil.copytree(finished_run, d)
    marker = tmp_path / "code_ran"
    ckpt = torch.load(d / "checkpoint.pt", weights_only=True)
    ckpt["counters"]["payload"] = _RunsCode(marker)
    torch.save(ckpt, d / "checkpoint.pt")
    for argv in (["--resume", str(d)], ["--eval", str(d)]):
        with pytest.raises(SystemExit) as exit_info:
            train.main(argv)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert "refused" in err and "could run code" in err
    assert not marker.exists(), "loading the checkpoint ran its code"
    assert len(metrics(d)) == len(metrics(finished_run))              # nothing ran, nothing was written


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_sigint_or_sigterm_leaves_a_loadable_checkpoint(tmp_path, signum):
    # Ctrl-C and a plain `kill` (SIGTERM) both stop a run with a checkpoint (train.stop_like_ctrl_c)
    d = tmp_path / "interrupted"
    # output goes to a file, not a pipe: a full pipe would block the child on a busy machine
    log = open(tmp_path / "stderr.txt", "w+")
    # SIGINT ignored in the child, as in a run started in the background (`nohup python train.py ... &`):
    # train.py must still stop on it
    # --log_every 10: the first logged update, which the loop below waits for, comes after 10 updates, not 100
    proc = subprocess.Popen([sys.executable, "train.py", *SMALL, "--logdir", str(d), "--steps", "100000",
                             "--prefill", "200", "--eval_every", "100000", "--log_every", "10"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=log, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.time() + 300
        while time.time() < deadline:     # wait until training has started: a logged update
            if (d / "metrics.jsonl").is_file() and "wm_loss" in (d / "metrics.jsonl").read_text():
                break
            time.sleep(0.2)
        proc.send_signal(signum)
        proc.wait(timeout=300)
    finally:
        proc.kill()
    log.seek(0)
    err = log.read()
    assert proc.returncode == 130, err
    assert "--resume" in err
    cfg = load_config(d / "config.json")
    import envs
    env = envs.make_env(cfg.task, **train.env_options(cfg))
    wm, agent = train.build(cfg, env)
    replay = Replay(cfg.replay_capacity)
    counters = train.load_checkpoint(d / "checkpoint.pt", wm, agent, replay,
                                     {"cpu": torch.Generator(), "model": torch.Generator()})
    # the checkpoint holds whole episodes only, and the counters match them
    assert replay.num_episodes == counters["episodes"] >= 2
    assert counters["env_steps"] == counters["episodes"] * 100


def test_non_finite_loss_stops_and_keeps_the_checkpoint(tmp_path, monkeypatch, capsys):
    import world_model
    real_loss, calls = world_model.WorldModel.loss, [0]

    def loss_that_breaks(self, batch):
        loss, post, m = real_loss(self, batch)
        calls[0] += 1
        if calls[0] > 60:
            loss, m["wm_loss"] = loss * float("nan"), float("nan")
        return loss, post, m
    monkeypatch.setattr(world_model.WorldModel, "loss", loss_that_breaks)
    logdir = tmp_path / "nan"
    with pytest.raises(SystemExit) as exit_info:
        train.main(SMALL + ["--logdir", str(logdir), "--steps", "1000", "--prefill", "200",
                            "--checkpoint_every_s", "0.001", "--eval_every", "100000"])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert "wm_loss became nan" in err and "last good checkpoint" in err
    ckpt = torch.load(logdir / "checkpoint.pt", weights_only=False)
    # 60 good updates at 0.5 per frame end inside the 2nd trained episode: the kept one is from before
    assert ckpt["counters"]["env_steps"] == 300
    assert all(torch.isfinite(v).all() for v in ckpt["wm"].values() if v.is_floating_point())


@pytest.mark.parametrize("flags", [
    ["--collect", "planner"], ["--collect", "planner", "--planner", "cem"], ["--collect", "planner", "--planner", "mppi"],
    ["--planner", "policy"], ["--preference", "off"],
    ["--div_scale", "0", "--cst_scale", "0"], ["--prompt_sampler", "gumbel_topk", "--topk_frac", "0.1"],
    ["--prior_logits", "slide=2"], ["--obs", "pixels", "--size", "32"],
    ["--collect", "planner", "--smc_loglik", "true"],
    # Algorithm 1 line 14 and Eq. 3-5 as printed (the paper preset's choices at the small sizes)
    ["--candidate_action", "keep", "--div_std", "grad", "--div_cst_norm", "sum", "--div_cst_retnorm", "false",
     "--div_cst_gate", "false"],
], ids=lambda f: " ".join(f))
def test_each_ablation_flag_runs(tmp_path, flags):
    d = run(tmp_path, "--steps", "200", "--prefill", "100", "--eval_every", "100000", *flags)
    assert metrics(d)[-1]["env_steps"] == 200
    assert any("wm_loss" in r for r in metrics(d))
    # only SMC draws among weighted particles, and it logs their effective sample size with the episodes it
    # collected: the other planners, and SMC acting in evaluations only (--collect policy, the default), log none
    value = lambda flag, default: flags[flags.index(flag) + 1] if flag in flags else default
    smc = value("--planner", "smc") == "smc"
    assert any("smc_ess" in r for r in metrics(d)) == (smc and value("--collect", "policy") == "planner")
    # in evaluations, SMC logs it whoever collected
    assert any("eval_smc_ess" in r for r in metrics(d)) == smc


def test_joint_units_on_humanoid(tmp_path):
    d = run(tmp_path, "--task", "humanoid_walk", "--units", "joint", "--steps", "200", "--prefill", "100",
            "--eval_every", "100000", "--episode_frames", "50")
    freq = [r["pref_freq"] for r in metrics(d) if "pref_freq" in r][-1]
    assert len(freq) == 11        # humanoid's 21 actuators form 11 joints


def test_episodes_shorter_than_batch_length(tmp_path):
    """11-row episodes, 16-step windows: training waits for 16 stored rows, then samples across episodes."""
    d = run(tmp_path, "--episode_frames", "20", "--batch_length", "16", "--prefill", "0", "--steps", "100",
            "--eval_every", "100000")
    assert any("wm_loss" in r for r in metrics(d))


@pytest.mark.skipif(not __import__("envs").myosuite_available(), reason="myosuite is not installed")
def test_myosuite_task_trains_and_reports_success(tmp_path):
    """Pen twirl: 39 muscles and short episodes that end when the pen drops (true terminals)."""
    d = run(tmp_path, "--task", "myo_pen_twirl_hard", "--action_repeat", "1", "--episode_frames", "0",
            "--steps", "300", "--prefill", "150", "--eval_every", "100000", "--eval_episodes", "2")
    rows = metrics(d)
    assert any("wm_loss" in r for r in rows)
    assert len([r for r in rows if "pref_freq" in r][-1]["pref_freq"]) == 39  # one unit per muscle
    final = rows[-1]
    assert final["env_steps"] == 300 and final["eval_success_rate"] in (0.0, 0.5, 1.0)
    assert (d / "videos" / "eval.mp4").is_file()


@pytest.mark.parametrize("flags, message", [
    (["--bogus", "1"], "unrecognized arguments"),
    (["--steps", "-5"], "--steps"),
    (["--planner", "foo"], "--planner"),
    (["--task", "humanoid_wlak"], "humanoid_walk"),
    (["--prior_logits", "no_such_joint=1"], "no_such_joint"),
    (["--resume", "/nonexistent/run"], "config.json"),
    (["--obs", "pixels", "--size", "7"], "--size must be one of 16, 32, 64, 128"),
    (["--obs", "pixels", "--size", "48"], "--size must be one of"),
])
def test_bad_input_exits_2_before_creating_anything(tmp_path, flags, message):
    logdir = tmp_path / "never"
    proc = subprocess.run([sys.executable, "train.py", "--logdir", str(logdir), *flags],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert not logdir.exists()


def test_resuming_or_evaluating_a_run_with_other_network_shapes_is_a_clear_error(finished_run, capsys):
    """A run trained from states cannot be resumed from pixels (nor with other sizes): exit 2 with a message that
    names the run's setting, before anything is loaded. Evaluated from pixels, its checkpoint does not fit: exit 2."""
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(finished_run), "--obs", "pixels"])
    assert e.value.code == 2 and "keeps the run's --obs state" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        train.main(["--eval", str(finished_run), "--obs", "pixels"])
    assert e.value.code == 2 and "cannot be loaded" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        train.main(["--resume", str(finished_run), "--deter", "64"])
    assert e.value.code == 2 and "--deter 32" in capsys.readouterr().err


def test_value_calibration_is_the_discounted_return_from_each_acted_state():
    """EpisodeRecorder.calibration against a literal double loop: G_t = sum_k gamma^k r_{t+1+k}."""
    g = torch.Generator().manual_seed(0)
    rec = train.EpisodeRecorder(torch.zeros(3), 2)
    T, gamma, rewards, values = 12, 0.9, [], []
    for t in range(T):
        r, v = torch.rand((), generator=g).item(), torch.randn((), generator=g).item()
        rec.add(torch.zeros(3), torch.zeros(2), r, 0.0 if t == T - 1 else 1.0, v)
        rewards.append(r)
        values.append(v)
    out = rec.calibration(gamma, first=5)
    want = [sum(gamma ** k * rewards[t + k] for k in range(T - t)) for t in range(5)]
    assert out["calib_return"] == pytest.approx(sum(want) / 5)
    assert out["calib_value"] == pytest.approx(sum(values[:5]) / 5)
    # an episode of random actions (no values) has no calibration
    assert train.EpisodeRecorder(torch.zeros(3), 2).calibration(gamma) is None
