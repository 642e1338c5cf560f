"""bench.py learn and sweep --collect_only: the results tables are computed from finished runs only."""

import json
import statistics

import bench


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
