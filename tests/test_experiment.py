"""The sample-efficiency experiment: every cell runs, results are stored, a rerun resumes."""

import csv
import json

from testbed.cli import main


def test_smoke_experiment_runs_every_cell_and_resumes_only_missing_ones(tmp_path, capsys):
    out = tmp_path / "se"
    argv = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "2", "--workers", "2", "--out", str(out)]
    assert main(argv) == 0
    cells = sorted((out / "cells").glob("*.json"))
    assert len(cells) == 3 * 2 * 2  # agents x budgets x seeds
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert {(r["agent"], r["budget"]) for r in rows} == {
        (a, b) for a in ("active-inference", "dqn-state", "dqn-stack4") for b in ("1", "2")}
    assert all(r["seeds"] == "2" for r in rows)
    assert (out / "figure.png").stat().st_size > 1000
    dqn = json.loads((out / "cells" / "dqn-state-2ep-seed1.json").read_text())
    assert dqn["train_steps"] >= 2 and 0 <= dqn["success_rate"] <= 1
    aif = out / "cells" / "active-inference-1ep-seed0.json"
    before = json.loads(aif.read_text())
    aif.unlink()
    capsys.readouterr()
    assert main([*argv[:-4], "--workers", "1", "--out", str(out)]) == 0
    assert "1 cells to run, 11 already done" in capsys.readouterr().out
    after = json.loads(aif.read_text())
    assert {k: v for k, v in after.items() if k != "wall_seconds"} == \
        {k: v for k, v in before.items() if k != "wall_seconds"}


def test_an_experiment_folder_of_another_task_is_refused(tmp_path, capsys):
    out = tmp_path / "se"
    out.mkdir()
    (out / "experiment.json").write_text(json.dumps({"task": "racing", "preset": "smoke"}))
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--seeds", "1",
                 "--out", str(out)]) == 2
    assert "holds a racing smoke experiment" in capsys.readouterr().err
    # cells computed on an older version of the env are not mixed with new ones
    (out / "experiment.json").write_text(json.dumps(
        {"task": "mountain-car", "preset": "smoke", "env_id": "testbed/MountainCar-v0"}))
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--seeds", "1",
                 "--out", str(out)]) == 2
    assert "on testbed/MountainCar-v0, not testbed/MountainCar-v1" in capsys.readouterr().err
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--seeds", "1",
                 "--agents", "dqn-cnn", "--out", str(tmp_path / "other")]) == 2
    assert "unknown agents ['dqn-cnn']" in capsys.readouterr().err


def test_a_dqn_cell_leaves_no_logger_folders_in_the_temp_dir(tmp_path, monkeypatch):
    import tempfile

    from testbed.experiment import PROTOCOLS, Cell, run_dqn

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    result = run_dqn(Cell("mountain-car", "dqn-state", 1, 0), PROTOCOLS[("mountain-car", "smoke")])
    assert 0 <= result["success_rate"] <= 1
    assert not list(tmp_path.glob("SB3-*"))
