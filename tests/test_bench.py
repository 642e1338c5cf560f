"""bench.py learn and sweep --collect_only: the results tables are computed from finished runs only; the
random baseline is reproducible; bench.py throughput: its FLOP count of an update; bench.py sweep's flag sets
parse and still run what their committed logs ran; bench.py targets: the headline table and the defaults' cells
from run logs. diagnose.py (the parts that need no trained run; tests/test_train_bench.py has the rest): wmfit's
report and its refusal of a bad --set; smcrank: the detour into the real env leaves the episode as it was, the
recorded actions, values and rewards are SMC's, and its ranks give tied values their mean rank; noreward:
returns all 0, and what L_div does to the mean then."""

import dataclasses
import json
import math
import statistics
from pathlib import Path

import pytest

import bench
import config
import diagnose


def fake_run(root, name, evals, wall=600.0):
    """A run folder whose metrics.jsonl holds one evaluation row per (env_steps, return)."""
    d = root / name
    d.mkdir(parents=True)
    rows = [{"env_steps": s, "wall_s": wall * s / max(evals)[0], "eval_return_mean": r} for s, r in evals]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_collect_uses_finished_runs_only(tmp_path, capsys):
    runs, out = tmp_path / "runs", tmp_path / "results"
    fake_run(runs, "reacher_easy-focus-s0", [(10_000, 5.0), (20_000, 100.0)])
    fake_run(runs, "reacher_easy-focus-s1", [(10_000, 7.0), (20_000, 300.0)])
    fake_run(runs, "reacher_easy-focus-s2", [(10_000, 999.0)])          # still running: left out
    fake_run(runs, "reacher_easy-dreamer-s0", [(10_000, 1.0), (20_000, 50.0)])
    bench.main(["learn", "--collect_only", "--runs", str(runs), "--results", str(out), "--tasks", "reacher_easy",
                "--variants", "focus", "dreamer", "--seeds", "0", "1", "2", "--steps", "20000", "--eval_episodes", "1"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["reacher_easy/focus"] == {"mean": 200.0, "std": round(statistics.pstdev([100.0, 300.0]), 1),
                                             "seeds": 2}
    assert summary["reacher_easy/dreamer"] == {"mean": 50.0, "std": 0.0, "seeds": 1}
    table = (out / "table.md").read_text()
    focus_row = next(line for line in table.splitlines() if "| focus |" in line)
    assert "200.0 +- 100.0" in focus_row and "| 2 |" in focus_row
    # the command names the seeds that were found and the non-default evaluation setting
    assert "--seeds 0 1 --steps 20000 --eval_episodes 1`" in focus_row
    assert "one seed: no spread" in next(line for line in table.splitlines() if "| dreamer |" in line)
    assert (out / "reacher_easy.png").stat().st_size > 1000


def test_random_baseline_is_reproducible(capsys):
    argv = ["random", "--tasks", "reacher_easy", "--episodes", "2"]
    bench.main(argv)
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    bench.main(argv)
    second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first == second and first["reacher_easy"]["episodes"] == 2
    assert 0.0 <= first["reacher_easy"]["mean"] <= 1000.0  # DMC returns lie in [0, 1000]


def test_sweep_table_final_auc_and_minutes_from_finished_runs(tmp_path, capsys):
    runs, table = tmp_path / "sweep", tmp_path / "sweep.md"
    fake_run(runs, "walker_stand-flat-s0", [(10_000, 100.0), (20_000, 200.0), (30_000, 300.0)], wall=600.0)
    fake_run(runs, "walker_stand-flat-s1", [(10_000, 50.0), (20_000, 150.0), (30_000, 100.0)], wall=1200.0)
    fake_run(runs, "walker_stand-defaults-s0", [(10_000, 80.0)])            # unfinished: left out
    bench.main(["sweep", "--collect_only", "--runs", str(runs), "--table", str(table), "--sets", "flat",
                "defaults", "--tasks", "walker_stand", "--seeds", "0", "1", "--steps", "30000"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary == {"walker_stand/flat": {"final": 200.0, "auc": 150.0, "seeds": 2}}
    row = next(line for line in table.read_text().splitlines() if line.startswith("| flat |"))
    # final 300 and 100, AUC (mean of the evaluations) 200 and 100, 10 and 20 minutes
    assert "| 200.0 +- 100.0 | 150.0 +- 50.0 | 15.0 | 10.0 |" in row
    assert "`--preference off`" in row and "| 0 1 |" in row


def test_world_model_report_measures_what_it_names():
    """diagnose.py wmfit's report, on a world model whose reward head predicts a constant c and whose
    decoder predicts 0: each column must then be a number we can write down."""
    import torch
    from config import Config
    from world_model import WorldModel, symlog
    cfg = Config(deter=16, hidden=16, stoch_groups=2, stoch_classes=3)
    wm = WorldModel((3,), 2, cfg)
    g = torch.Generator().manual_seed(0)
    B, T = 4, 40
    obs = torch.randn(B, T, 3, generator=g) * torch.tensor([0.1, 1.0, 5.0])
    reward = (torch.rand(B, T, generator=g) < 0.3).float() * 2
    batch = {"obs": obs, "action": torch.rand(B, T, 2, generator=g), "reward": reward,
             "is_first": torch.zeros(B, T, dtype=torch.bool), "cont": torch.ones(B, T)}
    c = 0.5
    wm.reward.mean = lambda feat: torch.full(feat.shape[:-1], c)
    with torch.no_grad():   # a decoder that predicts 0 for every dimension
        wm.decoder[-1].weight.zero_()
        wm.decoder[-1].bias.zero_()
    rep = diagnose.world_model_report(wm, batch, torch.Generator().manual_seed(1))
    assert math.isclose(rep["reward_mae"], (reward - c).abs().mean().item(), rel_tol=1e-5)
    assert rep["pred_at_lowest"] == c and rep["pred_at_highest"] == c
    assert (rep["lowest"], rep["highest"]) == (0.0, 2.0)
    t0 = T // 4   # open loop from the posterior at t0, errors k = 1, 5 and 15 steps later
    expected = [(reward[:, t0 + k] - c).abs().mean().item() for k in (1, 5, 15)]
    assert all(math.isclose(a, b, rel_tol=1e-5) for a, b in zip(rep["open_loop_mae"], expected))
    x = symlog(obs)
    ratio = (x ** 2).mean((0, 1)).sqrt() / x.std((0, 1))
    assert all(math.isclose(a, b, rel_tol=1e-5) for a, b in zip(rep["recon_rmse_over_std"], ratio.tolist()))


def test_wmfit_refuses_a_bad_set(tmp_path):
    with pytest.raises(SystemExit, match="NAME=NUMBER"):
        diagnose.main(["wmfit", str(tmp_path), "--set", "no_such_flag=1"])


def test_update_flop_count_sees_every_candidate():
    """bench.py throughput's GFLOP columns: the world model's count does not depend on the actor,
    and the actor-critic's grows with N_c (line 12's candidates are counted, under no_grad too)."""
    from config import Config
    small = dict(bench.FIXED, deter=16, hidden=16, stoch_groups=2, stoch_classes=3, batch_size=2,
                 batch_length=8, horizon=3)
    counts = {n_c: bench.gflop_per_update(Config(**{**small, "n_c": n_c, "preference": "on" if n_c > 1 else "off"}))
              for n_c in (1, 2, 4)}
    assert counts[1][0] == counts[2][0] == counts[4][0] > 0
    assert 0 < counts[1][1] < counts[2][1] < counts[4][1]


def test_every_sweep_set_is_a_valid_command_line():
    """A typo in a flag set would only show as a crash minutes into a sweep: each set must parse, and
    each of its flags must reach the config (a set that names a flag twice or a value that does not
    stick would silently measure something else)."""
    for name, flags in bench.SWEEP_SETS.items():
        cfg, _ = config.parse_args(["--task", "walker_stand", *flags])
        named = flags[0::2]
        assert len(set(named)) == len(named), name
        for flag, value in zip(flags[0::2], flags[1::2]):
            field = flag.removeprefix("--")
            parsed, _ = config.parse_args(["--task", "walker_stand", flag, value])
            assert getattr(cfg, field) == getattr(parsed, field), (name, flag)


def test_at_32_pins_the_old_defaults_a_set_does_not_name():
    """The sets run before the tiny defaults moved to train_ratio 64 / 64 starts / L_div, L_cst over S keep
    the old value of each of the three that they do not name, and keep their own where they name one."""
    assert bench.at_32("--train_ratio", "64") == ["--train_ratio", "64", "--imag_starts", "128",
                                                  "--div_cst_retnorm", "false"]
    old, _ = config.parse_args(["--task", "walker_stand", *bench.SWEEP_SETS["focus_wm1e3"]])
    new, _ = config.parse_args(["--task", "walker_stand", *bench.SWEEP_SETS["defaults"]])
    assert (old.train_ratio, old.imag_starts, old.div_cst_retnorm) == (32.0, 128, False)
    assert (new.train_ratio, new.imag_starts, new.div_cst_retnorm) == (64.0, 64, True)


def test_at_64_pins_the_current_defaults_a_set_does_not_name():
    """The FOCUS sets run at the current defaults name those three values through at_64, which keeps a set's
    own value where it names one; today they are the defaults, so these sets resolve to the defaults plus
    their own flags."""
    assert bench.at_64("--imag_starts", "128", "--planner", "policy") == [
        "--imag_starts", "128", "--planner", "policy", "--train_ratio", "64", "--div_cst_retnorm", "true"]
    defaults, _ = config.parse_args(["--task", "walker_stand"])
    for name, flags in bench.SWEEP_SETS.items():
        if name.startswith("focus_tr64_retnorm_s64"):
            cfg, _ = config.parse_args(["--task", "walker_stand", *flags])
            assert (cfg.train_ratio, cfg.imag_starts, cfg.div_cst_retnorm) == (
                defaults.train_ratio, defaults.imag_starts, defaults.div_cst_retnorm), name


def fake_log(logs, sub, task, name, seed, final, steps=50_000):
    """A committed run log as bench.py targets reads it: logs/SUB/TASK-NAME-50k-sSEED.metrics.jsonl, two
    evaluations, the last at `steps` frames with return `final`."""
    d = logs / sub
    d.mkdir(parents=True, exist_ok=True)
    rows = [{"env_steps": 10_000, "wall_s": 60.0, "eval_return_mean": 1.0},
            {"env_steps": steps, "wall_s": 600.0, "eval_return_mean": final}]
    (d / f"{task}-{name}-50k-s{seed}.metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_targets_table_from_committed_logs(tmp_path, capsys):
    """bench.py targets: finals from logs/sweep and logs/alone, a 20-episode evaluation replacing the run's
    own final where there is one, unfinished runs left out, ratios with their delta-method standard error."""
    logs = tmp_path / "logs"
    log = lambda *args, **kwargs: fake_log(logs, *args, **kwargs)
    for seed, final in enumerate([300.0, 400.0, 500.0]):
        log("sweep", "walker_stand", "flat_tr64", seed, final)
    log("sweep", "walker_stand", "focus_tr64", 0, 200.0)
    log("alone", "walker_stand", "focus_tr64", 1, 400.0)
    log("sweep", "walker_stand", "focus_tr64", 2, 999.0, steps=30_000)          # unfinished: left out
    log("sweep", "reacher_easy", "flat_tr64", 0, 10.0)
    (logs / "reacher_eval20").mkdir()
    (logs / "reacher_eval20" / "reacher_easy-flat_tr64-s0.eval20.json").write_text(json.dumps({"eval_return_mean": 70.0}))
    bench.main(["targets", "--logs", str(logs)])
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["walker_stand/flat_tr64"] == {"mean": 400.0, "seeds": 3}
    assert summary["walker_stand/focus_tr64"] == {"mean": 300.0, "seeds": 2}
    assert summary["reacher_easy/flat_tr64"] == {"mean": 70.0, "seeds": 1}
    # the ratio and its error written out: se = sample std / sqrt(n); se_r = r sqrt(sum (se / mean)^2)
    top, bottom = [200.0, 400.0], [300.0, 400.0, 500.0]
    r = (sum(top) / 2) / (sum(bottom) / 3)
    se_top = math.sqrt(((200 - 300) ** 2 + (400 - 300) ** 2) / 1) / math.sqrt(2)
    se_bottom = math.sqrt(((300 - 400) ** 2 + 0 + (500 - 400) ** 2) / 2) / math.sqrt(3)
    se_r = r * math.sqrt((se_top / 300) ** 2 + (se_bottom / 400) ** 2)
    assert summary["walker_stand/focus_tr64/flat_tr64"] == {"ratio": round(r, 3), "se": round(se_r, 3)}
    row = next(line for line in lines if line.startswith("| FOCUS / flat, train_ratio 64, 128 starts |"))
    assert row == f"| FOCUS / flat, train_ratio 64, 128 starts | {r:.2f} +- {se_r:.2f} |  |  |"   # one seed of reacher: no ratio
    # a return of 0 on top is a ratio of 0 with an error, not a division by zero
    r0, se0 = bench.ratio_with_error([0.0, 0.0], [300.0, 500.0])
    assert r0 == 0.0 and se0 == 0.0
    row = next(line for line in lines if line.startswith("| flat, train_ratio 64, 128 starts |"))
    # bold where the flat variant reaches DreamerV3's published 50K return (369 walker_stand, 548 reacher_easy)
    assert row == "| flat, train_ratio 64, 128 starts | **400.0 +- 81.6 (3)** | not run | 70.0 (1) |"
    # a row with no run on any task is left out
    assert not any(line.startswith("| FOCUS, train_ratio 32, 128 starts, / S |") for line in lines)
    # --seeds: only those seeds' runs (seed 2 of focus_tr64 is unfinished and stays out)
    bench.main(["targets", "--logs", str(logs), "--tasks", "walker_stand", "--seeds", "0", "2"])
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["walker_stand/flat_tr64"] == {"mean": 400.0, "seeds": 2}
    assert summary["walker_stand/focus_tr64"] == {"mean": 200.0, "seeds": 1}
    assert "Seeds 0, 2 only." in lines[0]


def rung_log(logs, task, variant, seed, evals, episodes=10, folder="rung", threads=None):
    """A run log in logs/FOLDER/: one evaluation row per {frames: (return, wall_s)}, each with `episodes` returns
    (and the torch threads it ran with, if given: older logs have no entry)."""
    d = logs / folder
    d.mkdir(parents=True, exist_ok=True)
    rows = [{"env_steps": 1_000, "wall_s": 5.0, "episode_return": 3.0}]
    rows += [{"env_steps": f, "wall_s": w, "eval_return_mean": x, "eval_returns": [x] * episodes}
             for f, (x, w) in evals.items()]
    for row in rows if threads else []:
        row["threads"] = threads
    (d / f"{task}-{variant}-s{seed}.metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_targets_rung_table_reads_each_runs_evaluation_at_the_rung(tmp_path, capsys):
    """bench.py targets --rung N: every run's evaluation at N frames (a 100K run's at 50K too) on >= 10 episodes,
    FOCUS and flat, mean +- std over seeds, the ratio with its error, minutes per run to that evaluation, the
    random policy from rung/random.json and DreamerV3's published return; evaluations on fewer episodes and
    runs that did not reach N are left out."""
    logs = tmp_path / "logs"
    rung_log(logs, "walker_stand", "focus", 0, {50_000: (500.0, 1200.0), 100_000: (800.0, 2400.0)})
    rung_log(logs, "walker_stand", "focus", 1, {50_000: (300.0, 1800.0), 100_000: (700.0, 3600.0)})
    rung_log(logs, "walker_stand", "flat", 0, {50_000: (400.0, 1200.0), 100_000: (750.0, 2400.0)})
    rung_log(logs, "walker_stand", "flat", 1, {50_000: (400.0, 1200.0), 100_000: (790.0, 2400.0)})
    rung_log(logs, "walker_stand", "flat", 2, {50_000: (999.0, 1200.0)}, episodes=3)     # 3 episodes: left out
    rung_log(logs, "ball_in_cup_catch", "focus", 0, {50_000: (900.0, 1500.0)})            # a 50K run: not at 100K
    (logs / "rung" / "random.json").write_text("walker_stand: ...\n" + json.dumps({"walker_stand": {"mean": 130.9, "std": 15.5}}))
    bench.main(["targets", "--logs", str(logs), "--rung", "100000"])
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["walker_stand/focus"] == {"mean": 750.0, "seeds": [0, 1], "minutes": 50.0}
    assert summary["walker_stand/flat"] == {"mean": 770.0, "seeds": [0, 1], "minutes": 40.0}
    r, se = bench.ratio_with_error([800.0, 700.0], [750.0, 790.0])
    assert summary["walker_stand/focus/flat"] == {"ratio": round(r, 3), "se": round(se, 3)}
    assert not any(k.startswith("ball_in_cup_catch") for k in summary)
    row = next(line for line in lines if line.startswith("| walker_stand |"))
    # bold: flat at or above DreamerV3's 767 at 100K, FOCUS / flat at or above 0.95
    assert row == (f"| walker_stand | 750.0 +- 50.0 (0, 1) | **770.0 +- 20.0 (0, 1)** | **{r:.2f} +- {se:.2f}** | "
                   "130.9 +- 15.5 | about 767 | 50 / 40 |")
    bench.main(["targets", "--logs", str(logs), "--rung", "50000"])
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["walker_stand/flat"]["seeds"] == [0, 1] and summary["walker_stand/focus"]["mean"] == 400.0
    assert summary["ball_in_cup_catch/focus"] == {"mean": 900.0, "seeds": [0], "minutes": 25.0}
    row = next(line for line in lines if line.startswith("| ball_in_cup_catch |"))
    assert row == "| ball_in_cup_catch | 900.0 (0) | not run |  | not measured | about 523 | 25 / - |"


def test_targets_rung_table_gives_the_minutes_of_a_run_alone_apart(tmp_path, capsys):
    """A run with two torch threads in its log ran alone on the machine: its minutes are not averaged with the
    runs side by side (one thread each) but given apart, with its seed."""
    logs = tmp_path / "logs"
    rung_log(logs, "walker_stand", "focus", 0, {100_000: (950.0, 2520.0)}, threads=2)
    rung_log(logs, "walker_stand", "focus", 1, {100_000: (900.0, 3000.0)}, threads=1)
    rung_log(logs, "walker_stand", "focus", 2, {100_000: (800.0, 2400.0)})
    rung_log(logs, "walker_stand", "flat", 0, {100_000: (850.0, 1800.0)}, threads=2)
    bench.main(["targets", "--logs", str(logs), "--rung", "100000"])
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["walker_stand/focus"] == {"mean": 883.3, "seeds": [0, 1, 2], "minutes": 45.0,
                                             "minutes_alone": {"0": 42.0}}
    assert summary["walker_stand/flat"] == {"mean": 850.0, "seeds": [0], "minutes": None, "minutes_alone": {"0": 30.0}}
    row = next(line for line in lines if line.startswith("| walker_stand |"))
    assert row.endswith("| 45, 42 alone (s0) / 30 alone (s0) |")


def test_targets_reports_the_defaults_cells_with_their_seeds(tmp_path, capsys):
    """bench.py targets' JSON line: <task>/defaults and <task>/flat_defaults are the cells of FOCUS and its flat
    variant at the defaults (the runs of FOCUS_DEFAULTS and FLAT_DEFAULTS), each its mean final return and the
    seeds that made it: unfinished runs left out, 20-episode finals where there are some, --seeds obeyed, and
    no key for a task without such runs."""
    logs = tmp_path / "logs"
    fake_log(logs, "sweep", "walker_stand", bench.FOCUS_DEFAULTS, 0, 500.0)
    fake_log(logs, "alone", "walker_stand", bench.FOCUS_DEFAULTS, 2, 600.0)
    fake_log(logs, "sweep", "walker_stand", bench.FOCUS_DEFAULTS, 1, 999.0, steps=30_000)   # unfinished: left out
    fake_log(logs, "sweep", "walker_stand", bench.FLAT_DEFAULTS, 0, 400.0)
    fake_log(logs, "sweep", "walker_stand", bench.FLAT_DEFAULTS, 1, 450.0)
    fake_log(logs, "sweep", "walker_stand", "focus_tr64_retnorm_s64_collect_policy", 0, 10.0)   # not the defaults
    fake_log(logs, "sweep", "reacher_easy", bench.FOCUS_DEFAULTS, 3, 10.0)
    (logs / "reacher_eval20").mkdir()
    (logs / "reacher_eval20" / f"reacher_easy-{bench.FOCUS_DEFAULTS}-s3.eval20.json").write_text(
        json.dumps({"eval_return_mean": 700.0}))
    bench.main(["targets", "--logs", str(logs)])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["walker_stand/defaults"] == {"mean": 550.0, "seeds": [0, 2]}
    assert summary["walker_stand/flat_defaults"] == {"mean": 425.0, "seeds": [0, 1]}
    assert summary["reacher_easy/defaults"] == {"mean": 700.0, "seeds": [3]}
    assert "reacher_easy/flat_defaults" not in summary and "cartpole_balance/defaults" not in summary
    assert summary[f"walker_stand/{bench.FOCUS_DEFAULTS}"] == {"mean": 550.0, "seeds": 2}   # the row's own cell
    bench.main(["targets", "--logs", str(logs), "--tasks", "walker_stand", "--seeds", "2"])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["walker_stand/defaults"] == {"mean": 600.0, "seeds": [2]}
    assert "walker_stand/flat_defaults" not in summary


def test_the_defaults_sets_run_the_defaults():
    """<task>/defaults and <task>/flat_defaults name what they report only while FOCUS_DEFAULTS resolves to the
    tiny defaults and FLAT_DEFAULTS to the flat variant at them; and each set a targets row or ratio reads is a
    sweep set, so that `bench.py sweep --sets NAME` reruns it."""
    # (a fixed --logdir: the default one is named by the clock's second, which may tick between two calls)
    resolve = lambda flags: dataclasses.asdict(config.parse_args(["--task", "walker_stand", "--logdir", "d", *flags])[0])
    assert resolve(bench.SWEEP_SETS[bench.FOCUS_DEFAULTS]) == resolve([])
    # the flat sets run before the gate name it off as their logs ran; it weighs L_div, L_cst, which they have not
    no_gate = lambda cfg: {k: v for k, v in cfg.items() if k != "div_cst_gate"}
    assert no_gate(resolve(bench.SWEEP_SETS[bench.FLAT_DEFAULTS])) == no_gate(resolve(["--preference", "off"]))
    read = {n for _, n in bench.TARGET_ROWS} | {n for _, top, bottom, _ in bench.TARGET_RATIOS for n in (top, bottom)}
    assert {n.partition(":")[0] for n in read} <= set(bench.SWEEP_SETS)


def test_targets_reads_the_same_checkpoints_acting_with_the_policy(tmp_path):
    """NAME:policy in a targets row: the runs of NAME, each final checkpoint acting with the policy alone (bench.py
    planeval's JSON: 20 episodes on reacher_easy, 3 elsewhere); a run without such an evaluation is left out."""
    logs = tmp_path / "logs"
    (logs / "sweep").mkdir(parents=True)
    for task in ("reacher_easy", "walker_stand"):
        for seed in (0, 1):
            rows = [{"env_steps": 50_000, "wall_s": 600.0, "eval_return_mean": 100.0 + seed}]
            (logs / "sweep" / f"{task}-flat_tr64-50k-s{seed}.metrics.jsonl").write_text(json.dumps(rows[0]) + "\n")
    (logs / "reacher_eval20").mkdir()
    (logs / "reacher_eval20" / "reacher_easy-flat_tr64-s0.eval20.json").write_text(json.dumps({"eval_return_mean": 70.0}))
    (logs / "reacher_eval20" / "reacher_easy-flat_tr64-s0.policy.eval20.json").write_text(json.dumps({"eval_return_mean": 55.0}))
    (logs / "planning_eval").mkdir()
    (logs / "planning_eval" / "eval3-walker_stand-flat_tr64-s1-policy.json").write_text(json.dumps({"eval_return_mean": 9.0}))
    assert bench.final_returns(logs, "reacher_easy", "flat_tr64") == {0: 70.0, 1: 101.0}
    assert bench.final_returns(logs, "reacher_easy", "flat_tr64:policy") == {0: 55.0}
    assert bench.final_returns(logs, "walker_stand", "flat_tr64:policy") == {1: 9.0}


def test_a_ratio_of_the_same_runs_measured_two_ways_has_the_paired_error():
    """SMC / policy on the same checkpoints: the delta method on the paired differences top_i - r bottom_i,
    written out; smaller than treating the two sides as independent seeds when the runs' spread is shared."""
    top, bottom = [413.5, 695.0, 533.4], [380.0, 715.3, 535.4]
    r = sum(top) / sum(bottom)
    d = [x - r * y for x, y in zip(top, bottom)]
    d_mean = sum(d) / 3
    se = math.sqrt(sum((x - d_mean) ** 2 for x in d) / 2) / math.sqrt(3) / (sum(bottom) / 3)
    r_p, se_p = bench.ratio_with_error(top, bottom, paired=True)
    assert r_p == pytest.approx(r) and se_p == pytest.approx(se)
    assert se_p < bench.ratio_with_error(top, bottom)[1] / 3
    with pytest.raises(ValueError):     # pairs: one value each side per run
        bench.ratio_with_error(top, bottom[:2], paired=True)


def test_targets_refuses_a_seed_logged_twice(tmp_path):
    for sub in ("sweep", "alone"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "walker_stand-flat_tr64-50k-s0.metrics.jsonl").write_text(
            json.dumps({"env_steps": 50_000, "wall_s": 1.0, "eval_return_mean": 1.0}) + "\n")
    with pytest.raises(ValueError, match="logged twice"):
        bench.final_returns(tmp_path, "walker_stand", "flat_tr64")
    # also when one of the two never finished (it would otherwise be skipped before the check)
    (tmp_path / "sweep" / "walker_stand-flat_tr64-50k-s0.metrics.jsonl").write_text(
        json.dumps({"env_steps": 30_000, "wall_s": 1.0, "eval_return_mean": 1.0}) + "\n")
    with pytest.raises(ValueError, match="logged twice"):
        bench.final_returns(tmp_path, "walker_stand", "flat_tr64")


def test_every_sweep_set_still_runs_what_its_committed_logs_ran():
    """A sweep set names only the flags it changes; the rest come from the defaults of the day. If a default
    that sets the training budget or the objective changes, every set that relied on it must name the old
    value, or `bench.py sweep --sets NAME` stops reproducing the logs that results/ reports for NAME. For each
    committed 50K run config of a set that still exists, the set resolved today must give the logged value of
    these fields (a field missing from an old log predates its flag, whose "off" value is the code of then), and
    each flag that was removed must be logged at the value whose code stayed (or not at all).
    "defaults" and "flat" are the two sets that follow the defaults by design; results/ names their commit."""
    before_the_flag = {"div_cst_retnorm": False, "div_std": "grad", "candidate_action": "keep", "collect": "planner",
                       "div_cst_gate": False}
    fields = ("train_ratio", "imag_starts", "div_cst_retnorm", "div_std", "candidate_action", "wm_lr", "actor_lr",
              "critic_lr", "gamma", "horizon", "preference", "planner", "collect", "n_c", "div_cst_gate")
    # the knobs that were measured and not taken, at the value whose code stayed: a set's logs ran that code
    removed = config.REMOVED
    logs = Path(__file__).resolve().parent.parent / "results" / "run_logs"
    checked = 0
    for path in sorted([*(logs / "sweep").glob("*-50k-s*.config.json"), *(logs / "alone").glob("*-50k-s*.config.json")]):
        task, name = path.name.split("-")[:2]
        if name not in bench.SWEEP_SETS or name in ("defaults", "flat"):
            continue
        logged = json.loads(path.read_text())
        cfg, _ = config.parse_args(["--task", task, *bench.SWEEP_SETS[name]])
        for field in fields:
            want = logged.get(field, before_the_flag.get(field))
            assert want is not None, (path.name, field)
            if field in ("n_c", "div_cst_retnorm", "div_cst_gate") and cfg.preference == "off":
                continue                        # N_c is 1 and there are no L_div, L_cst with the flat actor
            assert getattr(cfg, field) == want, (path.name, field, getattr(cfg, field), want)
        for field, kept in removed.items():
            if field == "div_cst_gate_by" and not logged.get("div_cst_gate"):
                continue                        # what would open a gate that is off
            assert logged.get(field, kept) == kept, (path.name, field, logged[field])
        checked += 1
    assert checked >= 100, checked             # the logs are there: a wrong path must not pass


def test_smcrank_detour_restores_the_episode_bit_for_bit():
    """smcrank's snapshot / restore: after a detour of other actions, the same action from the restored
    state gives the same observation, reward and time-limit count as it did before the detour."""
    import envs
    import torch
    env = envs.make_env("walker_stand", seed=3)
    env.reset()
    for _ in range(5):
        env.step(torch.full((env.action_dim,), 0.3))
    snap = diagnose._snapshot(env)
    action = torch.linspace(-1, 1, env.action_dim)
    first = [env.step(action)[:2] for _ in range(3)]
    diagnose._restore(env, snap)
    for _ in range(4):
        env.step(-action)                                   # the detour
    diagnose._restore(env, snap)
    again = [env.step(action)[:2] for _ in range(3)]
    for (o1, r1), (o2, r2) in zip(first, again):
        assert torch.equal(o1, o2) and r1 == r2
    assert env._frames == 16 and env.dmc._step_count == 16
    env.close()


def test_smcrank_detour_past_the_time_limit_is_undone():
    """A detour that runs into the episode's time limit (dm_control then resets on its next step) is undone
    too: from the restored state the episode goes on and ends where it would have."""
    import envs
    import torch
    env = envs.make_env("cartpole_balance", seed=0, max_frames=0)
    env.reset()
    zero = torch.zeros(env.action_dim)
    for _ in range(496):                                   # 992 of the 1000 control steps
        env.step(zero)
    snap = diagnose._snapshot(env)
    steps = 0
    while not env.step(zero)[2]:                           # the detour: to the limit
        steps += 1
    assert steps == 3 and env.dmc._reset_next_step
    diagnose._restore(env, snap)
    outcomes = [env.step(zero) for _ in range(4)]          # no reset in between: the same episode ends
    assert [o[2] for o in outcomes] == [False, False, False, True]
    assert all(o[1] is not None for o in outcomes) and env._frames == 1000
    env.close()


def test_smcrank_records_every_particles_actions():
    """The recorder stands in for planner.sample_action: SMC calls it once per planning step with all N_p
    particles, and the action it returns is the first recorded action of the particle it names."""
    import envs
    import planner
    import torch
    from train import build
    cfg = config.Config(task="cartpole_balance", n_p=6, plan_horizon=3)   # the tiny preset, fewer particles
    env = envs.make_env(cfg.task)
    torch.manual_seed(0)
    wm, agent = build(cfg, env)
    env.close()
    recorder = diagnose._Recorder(planner.sample_action)
    planner.sample_action = recorder
    try:
        state = wm.rssm.initial(1)
        action, info = planner.SMCPlanner(wm, agent, cfg).act(state, torch.Generator().manual_seed(0))
    finally:
        planner.sample_action = recorder.fn
    assert len(recorder.calls) == 3 and all(a.shape == (6, env.action_dim) for a in recorder.calls)
    assert torch.equal(action[0], recorder.calls[0][info["index"][0]])


def test_smcrank_records_the_values_and_rewards_that_make_smcs_log_weights():
    """Recorders on the critic's value and the reward model's mean see v(s_0), then r_h and v(s_{h+1}) per
    step, [N_p] each: Eq. 6 on what they recorded gives the planner's own log w, so smcrank's split of
    log w into the reward sum and the critic's part is a split of the weights SMC drew from."""
    import envs
    import planner
    import torch
    from train import build
    cfg = config.Config(task="cartpole_balance", n_p=6, plan_horizon=3)
    env = envs.make_env(cfg.task)
    torch.manual_seed(0)
    wm, agent = build(cfg, env)
    env.close()
    agent.value, wm.reward.mean = values, rewards = diagnose._Recorder(agent.value), diagnose._Recorder(wm.reward.mean)
    _, info = planner.SMCPlanner(wm, agent, cfg).act(wm.rssm.initial(1), torch.Generator().manual_seed(0))
    assert len(values.calls) == 4 and len(rewards.calls) == 3
    assert all(v.shape == (6,) for v in values.calls + rewards.calls)
    got = planner.smc_log_weights(torch.stack(rewards.calls), torch.stack(values.calls), cfg.gamma)
    torch.testing.assert_close(got, info["log_weights"][0], rtol=0, atol=1e-5)
    del agent.value, wm.reward.mean
    assert not isinstance(agent.value, diagnose._Recorder)


def test_smcrank_ranks_give_ties_their_mean_rank():
    """Spearman's correlation with ties: reward sums of 0/1 rewards tie often, and a tie broken by position
    would make up an order that is not there."""
    import torch
    assert diagnose._ranks(torch.tensor([3.0, 1.0, 2.0])).tolist() == [2.0, 0.0, 1.0]
    assert diagnose._ranks(torch.tensor([0.0, 2.0, 0.0, 1.0, 0.0])).tolist() == [1.0, 4.0, 1.0, 3.0, 1.0]
    x = torch.randn(50)
    assert torch.equal(diagnose._ranks(x), x.argsort().argsort().float())   # no ties: the plain ranks
    ties = torch.tensor([0.0, 0.0, 1.0, 1.0])
    rho = torch.corrcoef(torch.stack([diagnose._ranks(ties), diagnose._ranks(torch.tensor([0.0, 0.0, 1.0, 1.0]))]))[0, 1]
    assert rho.item() == pytest.approx(1.0)
    assert math.isnan(diagnose._median_defined([float("nan")])[0]) and diagnose._median_defined([float("nan"), 0.5]) == (0.5, 1)


def test_smcrank_compares_the_executed_action_with_all_particles():
    """drawn_vs_particles, against the numbers written out by hand: particle 2 of three (|a| 1, 1; at the
    edge in both dimensions; z^2 = 1 under a unit Normal) against the three particles' means."""
    import torch
    actions = torch.tensor([[0.5, -1.0], [0.2, 0.3], [1.0, 1.0]])
    mean, std = torch.zeros(3, 2), torch.ones(3, 2)
    d_abs, d_edge, d_z2 = diagnose.drawn_vs_particles(actions, mean, std, 2)
    assert d_abs == pytest.approx(1.0 - (0.75 + 0.25 + 1.0) / 3)
    assert d_edge == pytest.approx(1.0 - (0.5 + 0.0 + 1.0) / 3)
    assert d_z2 == pytest.approx(1.0 - ((0.25 + 1.0) / 2 + (0.04 + 0.09) / 2 + 1.0) / 3)
    # a draw that ignores the actions is level in expectation: the mean over every index is exactly 0
    x = torch.randn(64, 6).clamp(-1, 1)
    m, s = torch.randn(64, 6), torch.rand(64, 6) + 0.1
    per_index = torch.tensor([diagnose.drawn_vs_particles(x, m, s, i) for i in range(64)])
    assert per_index.mean(0).abs().max().item() < 1e-5


def test_noreward_runs_with_every_return_zero_and_sees_l_div_move_the_mean(capsys):
    """diagnose.py noreward: on an untrained world model every imagined return is 0 (it asserts so), so what
    moves pi_phi2 is L_div, L_cst and the entropy alone. Measured on finger_spin's sizes (results/sweep.md):
    with L_div, L_cst the |tanh mean| at the real states climbs towards the edge of the box; without them it
    stays where it started."""
    diagnose.main(["noreward", "--task", "finger_spin", "--updates", "30", "--every", "30",
                "--sets", "focus_tr64_retnorm_s64", "focus_tr64_retnorm_s64_no_div_cst"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    focus, plain = out["sets"]["focus_tr64_retnorm_s64"], out["sets"]["focus_tr64_retnorm_s64_no_div_cst"]
    assert [t["update"] for t in focus] == [0, 30] and focus[0] == plain[0]   # the same start
    for t in focus + plain:
        assert 0.0 <= t["mean_abs"] <= 1.0 and 0.1 <= t["std"] <= 1.0 and 0.0 <= t["density"] <= 1.0
    grew = lambda trace: trace[-1]["mean_abs"] - trace[0]["mean_abs"]
    assert grew(focus) > 0.1 and abs(grew(plain)) < 0.05, (focus, plain)


def test_targets_rung_table_from_pixels_reads_rung_pixels_and_bolds_both_variants_at_the_targets(tmp_path, capsys):
    """bench.py targets --rung 100000 --obs pixels: the runs of rung_pixels/ only (not the proprio ones of
    rung/), the random policy of rung/random.json, DreamerV3's vision and DrQ-v2's returns as two columns, and
    bold for FOCUS and for flat at or above the pixel targets."""
    logs = tmp_path / "logs"
    rung_log(logs, "walker_stand", "focus", 0, {100_000: (650.0, 3000.0)}, folder="rung_pixels")
    rung_log(logs, "walker_stand", "focus", 1, {100_000: (550.0, 3000.0)}, folder="rung_pixels")
    rung_log(logs, "walker_stand", "flat", 0, {100_000: (500.0, 2400.0)}, folder="rung_pixels")
    rung_log(logs, "walker_stand", "flat", 1, {100_000: (600.0, 2400.0)}, folder="rung_pixels")
    rung_log(logs, "cartpole_balance", "flat", 0, {100_000: (900.0, 2400.0)})            # proprio: not read
    (logs / "rung" / "random.json").write_text(json.dumps({"walker_stand": {"mean": 138.9, "std": 10.0}}))
    bench.main(["targets", "--logs", str(logs), "--rung", "100000", "--obs", "pixels"])
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["walker_stand/focus"] == {"mean": 600.0, "seeds": [0, 1], "minutes": 50.0}
    assert summary["walker_stand/flat"] == {"mean": 550.0, "seeds": [0, 1], "minutes": 40.0}
    assert not any(k.startswith("cartpole_balance") for k in summary)
    assert "| DreamerV3 published | DrQ-v2 published |" in next(line for line in lines if line.startswith("| task |"))
    r, se = bench.ratio_with_error([650.0, 550.0], [500.0, 600.0])
    row = next(line for line in lines if line.startswith("| walker_stand |"))
    # FOCUS's 600 reaches walker_stand's target of 600, flat's 550 does not
    assert row == (f"| walker_stand | **600.0 +- 50.0 (0, 1)** | 550.0 +- 50.0 (0, 1) | **{r:.2f} +- {se:.2f}** | "
                   "138.9 +- 10.0 | about 909 | about 324 | 50 / 40 |")


def test_targets_rung_table_of_fasttd3_reads_fasttd3_rung_with_its_labels_target_and_references(tmp_path, capsys):
    """bench.py targets --rung N --fasttd3: fasttd3.py's runs of fasttd3_rung/ (TASK-focus-sS: FastTD3-FOCUS,
    TASK-flat-sS: FastTD3), FastTD3 bold at issue 53's walker_walk target, TD-MPC2 and SAC on humanoid_stand at
    500K; without --rung it is a usage error."""
    logs = tmp_path / "logs"
    for seed, (focus, flat) in enumerate([(480.0, 520.0), (500.0, 540.0)]):
        rung_log(logs, "walker_walk", "focus", seed, {500_000: (focus, 1800.0)}, folder="fasttd3_rung")
        rung_log(logs, "walker_walk", "flat", seed, {500_000: (flat, 1200.0)}, folder="fasttd3_rung")
    rung_log(logs, "humanoid_stand", "flat", 0, {500_000: (8.0, 4000.0)}, folder="fasttd3_rung")
    rung_log(logs, "walker_walk", "flat", 5, {500_000: (10.0, 1200.0)})                   # train.py's rung: not read
    bench.main(["targets", "--logs", str(logs), "--rung", "500000", "--fasttd3"])
    lines = capsys.readouterr().out.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["walker_walk/flat"] == {"mean": 530.0, "seeds": [0, 1], "minutes": 20.0}
    assert summary["walker_walk/focus"]["mean"] == 490.0 and summary["humanoid_stand/flat"]["mean"] == 8.0
    header = next(line for line in lines if line.startswith("| task |"))
    assert header.startswith("| task | FastTD3-FOCUS | FastTD3 (the same code) | FastTD3-FOCUS / FastTD3 |")
    assert "| TD-MPC2 published | SAC published |" in header
    r, se = bench.ratio_with_error([480.0, 500.0], [520.0, 540.0])
    row = next(line for line in lines if line.startswith("| walker_walk |"))
    assert row == (f"| walker_walk | 490.0 +- 10.0 (0, 1) | **530.0 +- 10.0 (0, 1)** | {r:.2f} +- {se:.2f} | "
                   "not measured | not quoted | not quoted | 30 / 20 |")
    row = next(line for line in lines if line.startswith("| humanoid_stand |"))
    assert "| not run | 8.0 (0) |" in row and "| about 422 | about 5 |" in row
    # a rung nothing was published at: no reference columns, and the header has as many cells as the rule under it
    rung_log(logs, "humanoid_stand", "flat", 1, {1_500_000: (7.0, 4000.0)}, folder="fasttd3_rung")
    bench.main(["targets", "--logs", str(logs), "--rung", "1500000", "--fasttd3"])
    lines = capsys.readouterr().out.strip().splitlines()
    header, rule = next((line, after) for line, after in zip(lines, lines[1:]) if line.startswith("| task |"))
    assert "published" not in header and header.count("|") == rule.count("|")
    with pytest.raises(SystemExit):
        bench.main(["targets", "--logs", str(logs), "--fasttd3"])


def test_targets_rung_table_says_which_flags_beyond_the_preset_made_its_runs(tmp_path, capsys):
    """bench.py targets --rung N: the flags in the runs' config.json that differ from the preset (tiny_pixels from
    pixels: a 32 x 32 trial's --size 32 --train_ratio 64.0), leaving out what the file name says (task, seed,
    variant); a removed experiment flag at the value whose code stayed is not a difference; no line when every
    run is at the preset."""
    logs = tmp_path / "logs"
    for variant, seed in (("focus", 0), ("flat", 1)):
        rung_log(logs, "walker_stand", variant, seed, {50_000: (400.0, 3000.0)}, folder="rung_pixels")
        cfg = config.Config(task="walker_stand", obs="pixels", size=32, cnn_depth=8, seed=seed,
                            preference="on" if variant == "focus" else "off", steps=50_000, logdir=f"runs/x{seed}")
        d = dataclasses.asdict(cfg) | {"frame_mean": config.REMOVED["frame_mean"]}
        (logs / "rung_pixels" / f"walker_stand-{variant}-s{seed}.config.json").write_text(json.dumps(d))
    bench.main(["targets", "--logs", str(logs), "--rung", "50000", "--obs", "pixels"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line for line in lines if line.startswith("Made with")] == [
        "Made with `--config tiny_pixels` and: --size 32 --train_ratio 64.0 (the flags in the runs' config.json "
        "that differ from the preset)."]
    rung_log(logs, "walker_stand", "focus", 0, {50_000: (400.0, 3000.0)})               # no config.json
    bench.main(["targets", "--logs", str(logs), "--rung", "50000"])
    assert not any(line.startswith("Made with") for line in capsys.readouterr().out.splitlines())


def test_frontier_reads_each_pixel_runs_evaluations_as_minutes_and_return_per_setting(tmp_path, capsys):
    """bench.py frontier: every pixel run with a config.json beside its metrics, named by variant, image side, CNN
    depth and train ratio; its evaluations on >= 10 episodes as (minutes, frames, return); a state run, a run
    without a config and a second copy of a (setting, seed) in another folder are left out; one plot per task."""
    logs = tmp_path / "logs"
    runs = {"trial/cartpole_balance-a": dict(size=32, train_ratio=64.0), "trial/cartpole_balance-b": dict(obs="state"),
            "rung/cartpole_balance-focus-s0": {},                       # the preset
            "rung/cartpole_balance-c": dict(size=32, train_ratio=64.0)}  # the first run again
    for i, (name, changes) in enumerate(runs.items()):
        folder, stem = name.split("/")
        rung_log(logs, "x", "y", 0, {25_000: (400.0 + i, 600.0), 50_000: (500.0 + i, 1500.0)}, folder=folder)
        (logs / folder / "x-y-s0.metrics.jsonl").rename(logs / folder / f"{stem}.metrics.jsonl")
        cfg = config.Config(**{**config.PRESETS["tiny_pixels"], "task": "cartpole_balance", **changes})
        (logs / folder / f"{stem}.config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    rung_log(logs, "cartpole_balance", "flat", 0, {25_000: (300.0, 600.0)}, folder="trial")       # no config.json
    rung_log(logs, "cartpole_balance", "d", 0, {25_000: (300.0, 600.0)}, episodes=3, folder="rung")  # 3 episodes
    (logs / "rung" / "cartpole_balance-d-s0.config.json").write_text(json.dumps(dataclasses.asdict(
        config.Config(**config.PRESETS["tiny_pixels"], task="cartpole_balance", preference="off", n_c=1))))
    bench.main(["frontier", "--logs", str(logs / "trial"), str(logs / "rung"), "--out", str(tmp_path)])
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary == {"cartpole_balance/FOCUS 32px d8 tr64/s0": [[10.0, 25_000, 400.0], [25.0, 50_000, 500.0]],
                       "cartpole_balance/FOCUS 64px d8 tr32/s0": [[10.0, 25_000, 402.0], [25.0, 50_000, 502.0]]}
    assert (tmp_path / "pixels_frontier_cartpole_balance.png").is_file()
    assert not (tmp_path / "pixels_frontier_walker_stand.png").exists()
