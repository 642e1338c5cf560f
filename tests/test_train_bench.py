"""diagnose.py's diagnostics on a finished training run (acfit, planeval, smcrank, probe).

They share test_train.py's small end-to-end run (its `finished_run` fixture).
"""
import json
import math
import shutil

import pytest
import torch

import diagnose
import train
from test_train import finished_run  # noqa: F401  (a fixture)


@pytest.mark.end_to_end
def test_acfit_trains_fresh_learners_on_the_runs_frozen_world_model(finished_run, capsys):
    """diagnose.py acfit: a fresh actor-critic learns in imagination on a trained run's world model and
    replay and never changes that world model; the same seed gives the same learner; the command
    evaluates each learner with the policy and with SMC and reports prompts only where there are any."""
    import envs
    cfg, wm, _, replay = diagnose.load_run(finished_run)
    before = {k: v.clone() for k, v in wm.state_dict().items()}
    env = envs.make_env(cfg.task)
    agent, history = diagnose.fit_actor_critic(cfg, wm, replay, env, 3, seed=0)
    _, history_again = diagnose.fit_actor_critic(cfg, wm, replay, env, 3, seed=0)
    torch.manual_seed(0)
    _, untrained = train.build(cfg, env)   # the initialisation fit_actor_critic starts from
    env.close()
    assert all(torch.equal(before[k], v) for k, v in wm.state_dict().items()), "the world model moved"
    assert [h["actor_loss"] for h in history] == [h["actor_loss"] for h in history_again]
    assert any(not torch.equal(p, q) for p, q in zip(agent.interaction.parameters(), untrained.interaction.parameters()))
    assert any(not torch.equal(p, q) for p, q in zip(agent.critic.parameters(), untrained.critic.parameters()))

    diagnose.main(["acfit", str(finished_run), "--sets", "flat", "defaults", "--seeds", "0", "--updates", "2",
                "--episodes", "1", "--extra", "--n_c 2"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    flat, focus = out["rows"]
    assert (flat["set"], focus["set"]) == ("flat", "defaults")
    assert (flat["n_c"], focus["n_c"]) == (1, 2)   # --extra reaches every set; the flat actor keeps N_c = 1
    assert flat["prompt_density"] is None and 0.0 <= focus["prompt_density"] <= 1.0
    for row in out["rows"]:
        assert math.isfinite(row["eval_policy"]) and math.isfinite(row["eval_smc"]) and math.isfinite(row["imag_return"])


@pytest.mark.end_to_end
def test_planeval_gives_what_train_eval_gives_and_leaves_the_run_alone(finished_run, tmp_path, capsys):
    """diagnose.py planeval: each cell is the number `train.py --eval DIR --planner P` prints for the same
    checkpoint (the same episodes and seed), its JSON file holds that evaluation's returns, and nothing in
    the run's folder is written."""
    copy = tmp_path / "copy"                       # train.py --eval writes plots and eval.json: into a copy
    shutil.copytree(finished_run, copy)
    files = lambda d: {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in d.rglob("*")}
    before = files(finished_run)
    short = ["--eval_episodes", "1", "--episode_frames", "100"]
    diagnose.main(["planeval", str(finished_run), "--planners", "smc", "policy", "--episodes", "1",
                "--extra", "--episode_frames 100", "--out", str(tmp_path / "out"), "--tag=-short"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert files(finished_run) == before
    for planner in ("smc", "policy"):
        expected = train.main(["--eval", str(copy), "--planner", planner, *short])
        assert out["runs"][str(finished_run)][planner] == expected["eval_return_mean"]
        saved = json.loads((tmp_path / "out" / f"eval1-{finished_run.name}-{planner}-short.json").read_text())
        assert saved["eval_returns"] == expected["eval_returns"]


@pytest.mark.end_to_end
def test_smcrank_acts_the_episode_train_eval_acts(finished_run, tmp_path, capsys):
    """diagnose.py smcrank: its detours into the real env leave the episode as `train.py --eval` acts it
    (the same return to the last bit), and it reports a rank correlation and gains for every state it used."""
    copy = tmp_path / "copy"
    shutil.copytree(finished_run, copy)
    diagnose.main(["smcrank", str(finished_run), "--states", "5", "--every", "3", "--extra", "--episode_frames 100"])
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["runs"][str(finished_run)]
    expected = train.main(["--eval", str(copy), "--eval_episodes", "1", "--episode_frames", "100"])
    assert row["episode_return"] == expected["eval_returns"][0]
    assert row["states"] == 5
    assert all(math.isfinite(v) for v in row.values())


@pytest.mark.end_to_end
def test_probe_reports_which_terms_pull_on_the_std_and_the_prompts(finished_run, tmp_path, capsys):
    """diagnose.py probe on a trained FOCUS run: each actor-loss term's gradient on pi_phi2's std and on pi_phi1's
    logits at the real states. L_div and L_cst pull on the prompts; the same checkpoint read with their weights at 0
    (--div_scale 0 --cst_scale 0 in its config) gives them exactly no pull, and the return's pull is the same
    number both times (the same rollout: the weights enter the loss only)."""
    other = tmp_path / "no_div_cst"
    shutil.copytree(finished_run, other)
    cfg = json.loads((other / "config.json").read_text())
    assert cfg["div_scale"] == cfg["cst_scale"] == 1.0
    cfg["div_scale"] = cfg["cst_scale"] = 0.0
    (other / "config.json").write_text(json.dumps(cfg))
    diagnose.main(["probe", str(finished_run), str(other)])
    text = capsys.readouterr().out
    assert "mean d loss / d logit of pi_phi1" in text
    out = json.loads(text.strip().splitlines()[-1])
    both, none = out[str(finished_run)], out[str(other)]
    assert both["grad_logit_L_div"] != 0 and both["grad_logit_L_cst"] != 0
    assert none["grad_logit_L_div"] == 0 and none["grad_logit_L_cst"] == 0
    assert none["grad_std0_L_div"] == 0 and none["grad_std0_L_cst"] == 0
    assert both["grad_logit_return"] == pytest.approx(none["grad_logit_return"], rel=1e-5)
    assert both["grad_std0_return"] == pytest.approx(none["grad_std0_return"], rel=1e-5) and both["grad_std0_return"] != 0
    # one std per imagination step: the policy is called once a step
    assert both["std_by_step"] == none["std_by_step"] and len(both["std_by_step"]) == cfg["horizon"]
    assert both["p_select_by_step"] == none["p_select_by_step"] and len(both["p_select_by_step"]) == cfg["horizon"]
    assert len(both["std_select_all"]) == len(both["std_select_none"]) == 2
    assert "P(select) of pi_phi1 per imagination step" in text
    # (5) samples beyond the action box, and the imagined return at a forced std
    assert 0.0 < both["beyond_box_step0"] < 1.0
    assert set(both["imag_return_forced_std"]) == {"0.1", "0.3", "1.0"}
    # the imagined reward per step against the replayed one (model exploitation shows as the first far above the second)
    assert len(both["imag_reward_by_step"]) == cfg["horizon"] and both["imag_reward_by_step"] == none["imag_reward_by_step"]
    assert both["replay_reward_max"] >= both["replay_reward_mean"]
    assert "imagined reward per step" in text and "critic's value per imagination step" in text


@pytest.mark.end_to_end
def test_optimism_reads_the_replay_and_the_reward_model_of_the_run(finished_run, capsys):
    """diagnose.py optimism: the rewarded share of the replay is that of the checkpoint's episodes; the reward the
    model predicts at rewarded and unrewarded posterior states, along the replayed actions and in the policy's own
    imagination are means of its reward head (finite, within its support); the same seed gives the same report."""
    _, _, _, replay = diagnose.load_run(finished_run)
    rates = [(ep["reward"][1:] > 0.5).float().mean().item() for ep in replay.episodes]
    reports = []
    for _ in range(2):
        diagnose.main(["optimism", str(finished_run), "--batch", "4", "--recent", "2"])
        text = capsys.readouterr().out
        reports.append(json.loads(text.strip().splitlines()[-1]))
    out = reports[0]
    assert reports[0] == reports[1]
    assert out["replay_hit_rate"] == pytest.approx(sum(rates) / len(rates))
    assert out["recent_hit_rate"] == pytest.approx(sum(rates[-2:]) / 2)
    assert sorted(out["open_loop"]) == ["1", "15", "5"]
    for d in [out["posterior"], *out["open_loop"].values()]:
        for v in d.values():
            assert v is None or (math.isfinite(v) and -20 <= v <= 20)
    assert 0.0 <= out["imagined_hit_rate"] <= 1.0 and math.isfinite(out["imagined_reward_per_step"])
    assert "| posterior |" in text and "the policy's imagination" in text


@pytest.mark.end_to_end
def test_diagnostics_load_a_pixel_run_with_its_own_observations(tmp_path, capsys):
    """diagnose.py builds a run's world model for the run's observations (pixels at its --size here, not the
    task's state vector), so its checkpoint loads, and wmfit fits a fresh pixel world model on its replay (ten
    random episodes of 100 decisions: wmfit holds the tenth out and reports on windows of 64 steps)."""
    from test_train import run
    d = run(tmp_path, "--obs", "pixels", "--size", "16", "--steps", "2000", "--prefill", "2000",
            "--episode_frames", "200", "--eval_every", "100000", "--eval_episodes", "1")
    cfg, wm, _, replay = diagnose.load_run(d)
    assert wm.pixels and replay.episodes[0]["obs"].shape[1:] == (3, 16, 16)
    diagnose.main(["wmfit", str(d), "--updates", "2", "--every", "1"])
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rows"]
    assert [r["updates"] for r in rows] == [1, 2] and all(math.isfinite(r["reward_mae"]) for r in rows)
