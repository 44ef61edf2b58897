"""The command line: list, info, render and bench, and its errors."""

import json
import re
import shutil
import subprocess
import sys

import imageio.v3 as iio
import pytest

from testbed.cli import main


def test_list_names_every_id_with_a_description(capsys):
    import tasks

    assert main(["list"]) == 0
    output = capsys.readouterr().out
    for env_id, description in tasks.DESCRIPTIONS.items():
        assert env_id in output and description in output


def test_list_does_not_import_torch_or_mujoco():
    code = ("import sys; from testbed.cli import main; main(['list']); "
            "assert 'torch' not in sys.modules and 'mujoco' not in sys.modules, sys.modules.keys()")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr


def test_info_reports_the_gl_renderer(capsys):
    from testbed import gl, rendering

    assert main(["info"]) == 0
    output = capsys.readouterr().out
    info = rendering.probe_gl_info()
    assert info.renderer and info.renderer != "unknown"
    assert f"GL renderer: {info.renderer}" in output
    assert f"MUJOCO_GL={gl.configure().backend} " in output


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_render_writes_a_video_of_the_episode(tmp_path, capsys, suffix):
    out = tmp_path / f"car{suffix}"
    assert main(["render", "testbed/MountainCar-v1", "--policy", "switching", "--steps", "12",
                 "--size", "48x64", "--quality", "fast", "--out", str(out)]) == 0
    frames = iio.imread(out, index=None)
    assert frames.shape[1:3] == (48, 64)
    # the GIF encoder merges identical consecutive frames; MP4 keeps all 13 (reset + 12 steps)
    assert frames.shape[0] == 13 if suffix == ".mp4" else 1 < frames.shape[0] <= 13
    assert str(out) in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "message"), [
    (["render", "testbed/Nope-v0", "--out", "x.gif"], "unknown environment id"),
    (["render", "testbed/MountainCar-v1", "--out", "x.avi"], "must end in .gif or .mp4"),
    (["generate", "testbed/MountainCar-v1", "--episodes", "2", "--out", "d", "--ray",
      "--workers", "2"], "give one of them"),
    (["render", "testbed/MountainCar-v1", "--out", "x.mp4", "--steps", "100000000", "--size",
      "64"], "lower --steps or --size"),  # 2.5 TB of frames, refused before the rollout
])
def test_bad_arguments_give_one_clear_line(tmp_path, capsys, argv, message, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


RENDER = ["render", "testbed/MountainCar-v1", "--out", "x.gif"]
RUN = ["run", "testbed/MountainCar-v1", "--model", "r"]
EVALUATE = ["evaluate-model", "r", "--data", "d"]
TRAIN = ["train", "testbed/MountainCar-v1", "--data", "d", "--out", "r"]


@pytest.mark.parametrize(("argv", "message"), [
    (TRAIN + ["--absorbing", "-2"], "argument --absorbing: expected an integer >= 0"),
    (TRAIN + ["--overshooting", "-3"], "argument --overshooting: expected an integer >= 0"),
    (TRAIN + ["--overshooting-weight", "nan"], "--overshooting-weight: expected a finite number"),
    (TRAIN + ["--clip-grad-norm", "-1"], "--clip-grad-norm: expected a finite number >= 0"),
    (TRAIN + ["--minutes", "-1"], "argument --minutes: expected a finite number > 0"),
    (TRAIN + ["--minutes", "0"], "argument --minutes: expected a finite number > 0"),
    (TRAIN + ["--snapshot-every", "-5"], "argument --snapshot-every: expected an integer >= 0"),
    (["bench", "--memory-resets", "-5"], "argument --memory-resets: expected an integer >= 0"),
    (["bench", "--dataset-episodes", "-1"], "--dataset-episodes: expected an integer >= 0"),
    (["dataset", "render", "d", "--out", "x.gif", "--fps", "0"], "--fps: expected a finite"),
    (RENDER + ["--steps", "0"], "argument --steps: expected a positive integer, got '0'"),
    (RENDER + ["--size", "3x3"], "argument --size: size must be N or HxW with 8..4096 pixels"),
    (RENDER + ["--policy", "greedy"], "argument --policy: invalid choice: 'greedy'"),
    (RUN + ["--explain-at", "5,x"], "argument --explain-at: expected step numbers >= 0"),
    (RUN + ["--explain-at", "-1"], "argument --explain-at: expected step numbers >= 0"),
    (EVALUATE + ["--horizons", "0,10"], "argument --horizons: expected horizons >= 1"),
    (EVALUATE + ["--horizons", "ten"], "argument --horizons: expected horizons >= 1"),
    (["generate", "testbed/MountainCar-v1", "--episodes", "2", "--out", "d", "--seed", "-1"],
     "argument --seed: expected an integer >= 0"),
    (RENDER + ["--seed", "-1"], "argument --seed: expected an integer >= 0"),  # a traceback
    (RUN + ["--agent-seed", "-2"], "argument --agent-seed: expected an integer >= 0"),
])
def test_arguments_are_checked_before_any_work_naming_the_flag_and_what_it_takes(
        argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_bench_json_rows_have_name_unit_median(capsys):
    assert main(["bench", "--steps", "50", "--repeats", "2", "--memory-resets", "20",
                 "--dataset-episodes", "2", "--json"]) == 0
    def refuse(constant):
        raise ValueError(f"{constant} is not JSON")

    printed = capsys.readouterr().out.splitlines()
    rows = [json.loads(line, parse_constant=refuse) for line in printed]
    names = [row["name"] for row in rows]
    assert "gymnasium/MountainCar-v0 state" in names
    speedup = next(row for row in rows if row["name"].endswith("generate, 2 workers over 1"))
    assert speedup["repeats"] == 2 and speedup["min"] <= speedup["median"] <= speedup["max"]
    assert "testbed/MountainCar-v1 pixels 64x64" in names
    assert "testbed/MountainCar-v1 pixels 96x96" in names
    assert "testbed/MountainCar-v1 generate, pixels, 2 worker(s)" in names
    for row in rows:
        assert {"name", "unit", "median"} <= set(row)
        assert row["median"] > 0 or row["unit"] == "MB"
    pixel_row = next(row for row in rows if row["name"] == "testbed/MountainCar-v1 pixels 64x64")
    assert pixel_row["geoms"] > 0 and pixel_row["lights"] >= 1 and pixel_row["renderer"]


def test_generate_train_and_evaluate_a_model_end_to_end(tmp_path, capsys):
    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["generate", "testbed/MountainCar-v1", "--episodes", "6", "--max-steps", "40",
                 "--obs-mode", "state", "--out", str(data)]) == 0
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out", str(run),
                 "--preset", "debug"]) == 0
    assert (run / "checkpoint.pt").is_file() and (run / "metrics.jsonl").is_file()
    capsys.readouterr()
    assert main(["evaluate-model", str(run), "--data", str(data), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["probe_r2"]["ridge"]) == {"position", "velocity"}
    assert result["open_loop_mse"]["1"] is not None
    assert main(["evaluate-model", str(run), "--data", str(data), "--json", "--horizons",
                 "60,1,30"]) == 0
    long = json.loads(capsys.readouterr().out)["open_loop_mse"]
    assert list(long) == ["1", "30", "60"] and long["60"] is None  # 40-step episodes
    assert long["1"] is not None and long["30"] == result["open_loop_mse"]["30"]
    assert set(result["baseline_mse"]["30"]) == {"hold_last_filtered", "constant_velocity"}
    # a dataset of another task, and a second run into the same folder, are refused
    assert main(["train", "testbed/MountainCarContinuous-v1", "--data", str(data), "--out",
                 str(tmp_path / "other"), "--preset", "debug"]) == 2
    assert "was recorded from testbed/MountainCar-v1" in capsys.readouterr().err
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out", str(run),
                 "--preset", "debug"]) == 2
    assert "--resume" in capsys.readouterr().err
    recording = tmp_path / "kept.rrd"
    recording.write_bytes(b"an earlier recording")
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out", str(run),
                 "--preset", "debug", "--rrd", str(recording)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert recording.read_bytes() == b"an earlier recording"
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out", str(run),
                 "--preset", "debug", "--resume", "--rrd", str(recording)]) == 2
    assert "a resumed run records from its checkpoint's step on" in capsys.readouterr().err
    assert recording.read_bytes() == b"an earlier recording"
    resumed = tmp_path / "resumed.rrd"
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out", str(run),
                 "--preset", "debug", "--resume", "--seed", "1", "--rrd", str(resumed)]) == 2
    assert "seed was 0, now 1" in capsys.readouterr().err
    assert not resumed.exists()  # a refused run publishes nothing
    (tmp_path / "not-minari").mkdir()
    (tmp_path / "not-minari" / "metadata.json").write_text("{}")
    assert main(["train", "testbed/MountainCar-v1", "--data", str(tmp_path / "not-minari"),
                 "--out", str(tmp_path / "other"), "--preset", "debug"]) == 2
    assert "not a Minari dataset" in capsys.readouterr().err
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out",
                 str(tmp_path / "held"), "--preset", "debug", "--absorbing", "5"]) == 0
    config = json.loads((tmp_path / "held" / "config.json").read_text())
    assert config["train"]["absorbing"] == 5
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out",
                 str(tmp_path / "cosine"), "--preset", "debug", "--minutes", "1",
                 "--lr-schedule", "cosine"]) == 2
    assert "--lr-schedule cosine anneals over --steps" in capsys.readouterr().err
    assert not (tmp_path / "cosine").exists()
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out",
                 str(tmp_path / "clipped"), "--preset", "debug", "--clip-grad-norm", "5"]) == 0
    assert json.loads((tmp_path / "clipped" / "config.json").read_text())["train"][
        "clip_grad_norm"] == 5


def test_bench_training_rows_are_medians_over_repeats_after_a_warm_up(monkeypatch):
    import statistics

    import torch

    from testbed.bench import learning
    from training import trainer

    windows, saves = [], []
    keep_rate, save = learning._keep_rate, torch.save

    def kept(rates, step, metrics, model):
        windows.append((step, metrics["sequences_per_second"]))
        keep_rate(rates, step, metrics, model)

    monkeypatch.setattr(learning, "_keep_rate", kept)
    monkeypatch.setattr(trainer.torch, "save", lambda *a, **k: (saves.append(len(windows)),
                                                                 save(*a, **k)))
    # 20 steps: the debug preset on pixels would save at step 10, inside the third window
    rows = learning.training_rows("testbed/MountainCar-v1", 3, presets=("debug",), steps=5)
    bf16 = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())  # pixels train in bf16 as well
    assert [row["name"].split(", preset")[0] for row in rows] == [
        "testbed/MountainCar-v1 train state", "testbed/MountainCar-v1 train pixels",
        *(["testbed/MountainCar-v1 train pixels"] * 2 if bf16 else [])]
    runs = 3 if bf16 else 2
    assert [step for step, _ in windows] == [5, 10, 15, 20] * runs  # a warm-up, three repeats
    measured = [row for row in rows if row["unit"] == "sequences/s"]
    for row, first in zip(measured, (0, 4, 8), strict=False):
        timed = [rate for _, rate in windows[first + 1:first + 4]]  # the warm-up left out
        assert row["repeats"] == 3 and row["median"] == statistics.median(timed)
    if bf16:
        assert rows[-1]["name"].endswith("bf16/fp32") and rows[-1]["unit"] == "x"
        fp32, bf = ([rate for _, rate in windows[first + 1:first + 4]] for first in (4, 8))
        assert rows[-1]["median"] == statistics.median(
            a / b for a, b in zip(bf, fp32, strict=True))
    assert set(saves) <= {4, 8, 12}  # checkpoints only after a run's last window, never inside


def test_an_unmeasured_bench_row_is_strict_json_and_shown_as_such():
    from testbed.bench import rows

    row = rows.missing_row("gymnasium/CarRacing-v3 (not installed)", "steps/s",
                           "box2d is not installed", cpu="cpu 0")
    measured = rows.row("x", "steps/s", [1.0, 2.0], renderer="none", cpu="cpu 0")
    assert set(row) == set(measured)
    assert json.loads(rows.format_json([row]))["median"] is None
    assert "n/a" in rows.format_table([row, measured]).splitlines()[2]


def test_bench_gives_the_process_its_cores_back():
    import os

    before = os.sched_getaffinity(0)
    assert main(["bench", "--steps", "10", "--repeats", "1", "--memory-resets", "0",
                 "--dataset-episodes", "0", "--json"]) == 0
    assert os.sched_getaffinity(0) == before


def test_run_acts_by_active_inference_and_explains_the_first_decision(tmp_path, capsys):
    _, run = _debug_run(tmp_path, "state", 4, 30)
    capsys.readouterr()
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "3", "--D", "2", "--N", "8", "--explain", "--reset-option",
                 "position=-0.5"]) == 0
    output = capsys.readouterr().out
    assert "root G:" in output and "left-right" in output and "success rate" in output
    assert "predicted-observation variance" in output
    assert "rho=0.1: " in output and "(the given rho), rho=1: " in output
    assert "risk alone: " in output
    summary = json.loads((run / "run-summary.json").read_text())
    assert summary["episodes"] == 1 and summary["results"][0]["steps"] > 0
    final = summary["results"][0]["final_info"]  # the last step's scalar ground truth
    assert -1.2 <= final["position"] <= 0.6 and "velocity" in final
    assert (run / "preference.json").is_file()
    assert (run / "training.png").stat().st_size > 1000  # written by train
    assert (run / "first-decision-rho0.1.png").stat().st_size > 1000  # by --explain
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "2", "--D", "1", "--N", "4", "--max-steps", "3", "--ambiguity",
                 "expected", "--selection", "sample", "--summary", str(tmp_path / "e.json")]) == 0
    planner = json.loads((tmp_path / "e.json").read_text())["planner"]
    assert planner["ambiguity"] == "expected" and planner["selection"] == "sample"
    # --max-steps caps the agent's episodes, not the demonstration behind the preference
    assert json.loads((run / "preference.json").read_text())["demonstration_steps"] > 3
    capsys.readouterr()
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "2", "--D", "1", "--N", "4", "--max-steps", "5", "--explain-at",
                 "3,1"]) == 0
    output = capsys.readouterr().out
    assert "decision at step 1 " in output and "decision at step 3 " in output
    assert "first decision" not in output and output.count("root G:") == 2
    assert (run / "decision-step3-rho0.1.png").stat().st_size > 1000
    plain = tmp_path / "plain-preference.json"
    plain.write_text((run / "preference.json").read_text())
    assert "risk_metric" not in json.loads(plain.read_text())
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "2", "--D", "1", "--N", "4", "--max-steps", "3",
                 "--risk-metric", "whitened"]) == 0
    assert "whitened over" in capsys.readouterr().out
    stored = json.loads((run / "preference.json").read_text())["risk_metric"]
    assert len(stored["mean"]) == 4 and len(stored["matrix"]) == 4
    assert json.loads((run / "run-summary.json").read_text())["risk_metric"] == "whitened"
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--preference",
                 str(run / "preference.json"), "--episodes", "1", "--K", "2", "--D", "1",
                 "--N", "4", "--max-steps", "2"]) == 0
    assert json.loads((run / "run-summary.json").read_text())["risk_metric"] == "whitened"
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--preference",
                 str(run / "preference.json"), "--risk-metric", "latent", "--episodes", "1",
                 "--K", "2", "--D", "1", "--N", "4", "--max-steps", "2"]) == 0
    assert json.loads((run / "run-summary.json").read_text())["risk_metric"] == "latent"
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--preference",
                 str(plain), "--risk-metric", "whitened"]) == 2
    assert "holds no risk metric" in capsys.readouterr().err
    elsewhere = tmp_path / "elsewhere"  # --out: the run's own writes go there, the model's
    before = sorted(p.name for p in run.iterdir())  # folder is left as it was
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "2", "--D", "1", "--N", "4", "--max-steps", "3", "--explain",
                 "--out", str(elsewhere)]) == 0
    assert sorted(p.name for p in run.iterdir()) == before
    assert sorted(p.name for p in elsewhere.iterdir()) == [
        "first-decision-rho0.1.png", "preference.json", "run-summary.json"]
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--out",
                 str(elsewhere / "preference.json")]) == 2
    assert "is a file" in capsys.readouterr().err
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--strip",
                 str(tmp_path / "s.gif")]) == 2
    assert "needs a model of pixel observations" in capsys.readouterr().err
    preference = (run / "preference.json").read_bytes()
    for flag, path, message in (("--strip", "s.txt", "--strip: video file must end in"),
                                ("--video", "v.txt", "--video: video file must end in"),
                                ("--summary", str(tmp_path), "is a folder"),
                                ("--summary", str(plain / "x.json"), "is a file, not a folder"),
                                ("--strip", str(plain / "s.gif"), "is a file, not a folder"),
                                ("--video", str(plain / "v.mp4"), "is a file, not a folder")):
        assert main(["run", "testbed/MountainCar-v1", "--model", str(run), flag, path]) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse's refusal, before the model is loaded
        main(["run", "testbed/MountainCar-v1", "--model", str(run), "--rrd",
              str(plain / "x.rrd")])
    assert f"its parent {plain} is a file, not a folder" in capsys.readouterr().err
    assert (run / "preference.json").read_bytes() == preference  # refused before any work
    with pytest.raises(SystemExit):
        main(["run", "testbed/MountainCar-v1", "--model", str(run), "--rrd", "x.rrd", "--spawn"])
    assert "not allowed with argument" in capsys.readouterr().err
    foreign = json.loads(preference)
    assert len(foreign["model_sha256"]) == 64
    foreign["model_sha256"] = "0" * 64
    (tmp_path / "foreign.json").write_text(json.dumps(foreign))
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--preference",
                 str(tmp_path / "foreign.json")]) == 2
    assert "was built for another model" in capsys.readouterr().err
    assert main(["run", "testbed/MountainCarRandomVelocity-v1", "--model", str(run),
                 "--preference", str(run / "preference.json"), "--episodes", "1", "--K", "2",
                 "--D", "1", "--N", "4", "--max-steps", "2", "--summary",
                 str(tmp_path / "transfer.json")]) == 0
    assert "note: the model was trained on testbed/MountainCar-v1" in capsys.readouterr().out
    assert json.loads((tmp_path / "transfer.json").read_text())["model_env_id"] == (
        "testbed/MountainCar-v1")
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--rho", "0"]) == 2
    assert "rho must be" in capsys.readouterr().err
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--reset-option",
                 "position"]) == 2
    assert "--reset-option expects key=value" in capsys.readouterr().err
    for option, message in (("positon=0.3", "unknown reset option(s) 'positon'"),
                            ("position=9", "position must be a number in [-1.2, 0.45)")):
        assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--reset-option",
                     option, "--summary", str(tmp_path / "refused.json")]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "refused.json").exists()
    kept = json.loads(preference)  # as an experiment keeps one beside its model: no sha256
    del kept["model_sha256"]
    (run / "preference.json").write_text(json.dumps(kept))
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1"]) == 2
    assert "testbed run did not build" in capsys.readouterr().err
    assert json.loads((run / "preference.json").read_text()) == kept


def _debug_run(tmp_path, mode: str, episodes: int, steps: int):
    """A dataset and a ``debug`` model of mountain car in ``mode``: (data, run)."""
    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["generate", "testbed/MountainCar-v1", "--episodes", str(episodes),
                 "--max-steps", str(steps), "--obs-mode", mode, "--out", str(data)]) == 0
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out", str(run),
                 "--preset", "debug"]) == 0
    return data, run


def test_run_writes_a_rerun_recording_with_every_panel(tmp_path, capsys, monkeypatch):
    from collections import Counter

    from rerun.chunk import RrdReader

    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    _, run = _debug_run(tmp_path, "state", 4, 30)
    rrd = tmp_path / "run.rrd"
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "3", "--D", "2", "--N", "8", "--rrd", str(rrd), "--plan-every", "5"]) == 0
    rows, timeline = Counter(), {}
    for chunk in RrdReader(rrd).stream():
        rows[chunk.entity_path] += chunk.num_rows
        if "step" in chunk.timeline_names:
            timeline.setdefault(chunk.entity_path, []).extend(
                chunk.to_record_batch().column("step").to_pylist())
    steps = json.loads((run / "run-summary.json").read_text())["results"][0]["steps"]
    assert rows["/real/observation/mean/0"] == steps
    # the scene an observation was seen in sits at its step, not the next one
    assert sorted(timeline["/real/observation/mean/0"]) == list(range(steps))
    assert sorted(set(timeline["/scene/geoms/car_chassis"])) == list(range(steps))
    assert rows["/posterior/observation/mean/0"] == steps
    assert rows["/imagined/observation/upper/0"] == steps
    assert rows["/belief/posterior/mean/0"] == steps and rows["/belief/kl"] == steps - 1
    decisions = -(-steps // 5)
    assert rows["/plan/G"] == decisions and rows["/plan/tree"] == decisions
    assert rows["/preference/observation/mean/0"] == 1
    assert any(path.startswith("/scene/geoms/car_chassis") for path in rows)

    import torch

    from viz.recording import RunRecorder

    bands, log_observation = [], RunRecorder._log_observation

    def recorded(recorder, path, mean, std=None):
        if std is not None:
            bands.append(std)
        return log_observation(recorder, path, mean, std)

    monkeypatch.setattr(RunRecorder, "_log_observation", recorded)
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "3", "--D", "1", "--N", "1", "--max-steps", "4",
                 "--rrd", str(tmp_path / "one.rrd")]) == 0
    assert bands and all(torch.isfinite(band).all() for band in bands)  # one sample: no NaN band


def test_bench_rows_for_racing_and_the_planner(capsys):
    assert main(["bench", "--env", "testbed/Racing-v0", "--steps", "50", "--repeats", "1",
                 "--memory-resets", "0", "--dataset-episodes", "0", "--planner", "--json"]) == 0
    rows = {row["name"]: row for row in map(json.loads, capsys.readouterr().out.splitlines())}
    assert rows["testbed/Racing-v0 reset with a new track"]["unit"] == "ms"
    reference = rows["gymnasium/CarRacing-v3 pixels 96x96 (reference)"]["median"]
    ratio = rows["testbed/Racing-v0 pixels 96x96 over CarRacing-v3"]["median"]
    assert reference > 0 and ratio > 0
    batched = rows["decision, mountain car K=30 D=3 N=100 P=2, batched"]["median"]
    looped = rows["decision, mountain car K=30 D=3 N=100 P=2, branch by branch"]["median"]
    assert rows["decision, mountain car K=30 D=3 N=100 P=2, loop/batched"]["median"] == \
        pytest.approx(looped / batched)
    unfused = rows["decision, mountain car K=30 D=3 N=100 P=2, unfused rollout"]
    assert rows["decision, mountain car K=30 D=3 N=100 P=2, unfused/fused"][
        "median"] == pytest.approx(unfused["median"] / batched)
    assert rows["decision, racing K=10 D=2 N=2 P=3, 240 decodes"]["median"] > 0
    pixel_car = next(name for name in rows if name.startswith(
        "decision, mountain car pixels 64x64") and name.endswith("stride 1/5"))
    exact, strided = (rows[pixel_car.replace("stride 1/5", kind)]["median"]
                      for kind in ("stride 1 (exact)", "stride 5"))
    assert rows[pixel_car]["median"] == pytest.approx(exact / strided)


def test_demo_runs_the_whole_pipeline(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "20", "--data-episodes", "4",
                 "--episodes", "1"]) == 0
    printed = capsys.readouterr().out
    assert "$ testbed generate" in printed and "$ testbed train" in printed
    assert "--steps 20 --seed 0" in printed  # a step count: the same seed gives the same model
    assert "--steps 10000 --absorbing 50 --overshooting 30" in printed.split("full protocol:")[1]
    assert "demo: success rate" in printed and "full protocol:" in printed
    assert "$ testbed generate testbed/MountainCarRandomVelocity-v1" in printed  # the default
    summary = json.loads((out / "run-summary.json").read_text())
    assert summary["episodes"] == 1
    frames = iio.imread(out / "agent.mp4")
    assert len(frames) == summary["results"][0]["steps"] + 1
    assert (out / "agent.rrd").stat().st_size > 0 and (out / "model" / "preference.json").is_file()
    assert main(["demo", "--out", str(out)]) == 2  # an existing demo is not overwritten
    assert "--overwrite" in capsys.readouterr().err
    from testbed import cli
    from testbed.cli import demo

    assert sorted(p.name for p in out.iterdir()) == sorted(demo.DEMO_OUTPUTS)
    mine = tmp_path / "mine"  # --overwrite replaces a demo, not a folder of other things
    (mine / "model").mkdir(parents=True)
    (mine / "notes.txt").write_text("mine")
    assert main(["demo", "--out", str(mine), "--overwrite"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err and (mine / "model").is_dir()
    assert main(["demo", "--out", str(mine / "notes.txt")]) == 2
    assert "is a file" in capsys.readouterr().err
    (out / "agent.partial.rrd").write_bytes(b"a stopped demo's recording")
    (out / ".agent.mp4.x1.mp4").write_bytes(b"a killed video write")
    args = cli.parse(["demo", "--out", str(out), "--overwrite"])

    class Started(Exception):
        pass

    def first_step(argv):
        raise Started

    monkeypatch.setattr(cli, "parse", first_step)  # stop where the demo's steps begin
    with pytest.raises(Started):  # what a stopped demo left does not block --overwrite
        demo.run(args)


def test_run_writes_real_reconstructed_imagined_strips_for_a_pixel_model(tmp_path, capsys):
    data, run = _debug_run(tmp_path, "pixels", 3, 20)
    strip = tmp_path / "strip.gif"
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "2", "--D", "1", "--N", "2", "--strip", str(strip)]) == 0
    frames = iio.imread(strip)
    steps = json.loads((run / "run-summary.json").read_text())["results"][0]["steps"]
    size = json.loads((run / "config.json").read_text())["model"]["image_size"]
    assert frames.shape[:3] == (steps, size, 3 * size + 4)
    before = (run / "run-summary.json").read_bytes()  # every episode's strips are held in memory
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "10000000",
                 "--strip", str(tmp_path / "big.gif")]) == 2
    error = capsys.readouterr().err
    assert "--strip: up to" in error and "lower --episodes" in error
    assert (run / "run-summary.json").read_bytes() == before  # refused before any episode
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--first-belief",
                 "bayes"]) == 2
    assert "for vector observations; this model reads pixels" in capsys.readouterr().err
    environment = json.loads((run / "config.json").read_text())["environment"]
    assert environment == {"env_id": "testbed/MountainCar-v1", "env_kwargs": {"obs_mode": "pixels"}}
    shutil.rmtree(data)  # the run keeps its observation settings: it acts on pixels without it
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "2", "--D", "1", "--N", "2", "--max-steps", "5"]) == 0


def test_run_starts_from_the_bayes_first_belief_over_the_training_starts(tmp_path, capsys):
    _, run = _debug_run(tmp_path, "state", 4, 30)
    capsys.readouterr()
    base = ["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1", "--K", "2",
            "--D", "1", "--N", "8", "--max-steps", "2", "--first-belief", "bayes"]
    assert main([*base, "--explain"]) == 0
    output = capsys.readouterr().out
    assert "over the 4 initial states of" in output
    assert "first belief: 8 draws from the initial states, effectively" in output  # the agent's
    assert json.loads((run / "run-summary.json").read_text())["first_belief"] == "bayes"


def test_train_records_losses_and_reconstructions_for_rerun(tmp_path, monkeypatch):
    from collections import Counter

    from rerun.chunk import RrdReader

    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    data = tmp_path / "data"
    assert main(["generate", "testbed/MountainCar-v1", "--episodes", "3", "--max-steps", "20",
                 "--obs-mode", "pixels", "--out", str(data)]) == 0
    rrd = tmp_path / "train.rrd"
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out",
                 str(tmp_path / "run"), "--preset", "debug", "--rrd", str(rrd)]) == 0
    rows = Counter()
    for chunk in RrdReader(rrd).stream():
        rows[chunk.entity_path] += chunk.num_rows
    logged = len((tmp_path / "run" / "metrics.jsonl").read_text().splitlines())
    assert rows["/train/loss"] == rows["/train/kl"] == logged
    assert rows["/reconstruction/real"] == rows["/reconstruction/posterior"] == -(-logged // 5)
    # the reconstructions draw from their own generator: the same seed trains the same model
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out",
                 str(tmp_path / "plain"), "--preset", "debug"]) == 0
    losses = [[json.loads(line)["loss"] for line in (tmp_path / run / "metrics.jsonl")
               .read_text().splitlines()] for run in ("run", "plain")]
    assert losses[0] == losses[1]


def test_train_learns_the_pixel_sigma_when_asked(tmp_path, capsys):
    data = tmp_path / "data"
    assert main(["generate", "testbed/MountainCar-v1", "--episodes", "2", "--max-steps", "20",
                 "--obs-mode", "pixels", "--out", str(data)]) == 0
    train = ["train", "testbed/MountainCar-v1", "--data", str(data), "--preset", "debug",
             "--steps", "5"]
    with pytest.raises(SystemExit):
        main([*train, "--out", str(tmp_path / "bad"), "--learn-pixel-std", "maybe"])
    assert "expected true or false, got 'maybe'" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    assert main([*train, "--out", str(tmp_path / "run"), "--learn-pixel-std", "true"]) == 0
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["model"]["learn_pixel_std"] is True
    from training.trainer import load_checkpoint

    payload = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    weights = next(value for value in payload.values()
                   if isinstance(value, dict) and "pixel_log_std" in value)
    assert float(weights["pixel_log_std"].abs().max()) > 0  # it moved from the paper's 1


def test_the_warehouse_protocol_script_compares_agents_on_the_same_layouts(tmp_path, capsys):
    import runpy

    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["generate", "testbed/WarehouseDiscrete-v0", "--episodes", "2", "--max-steps",
                 "12", "--policy", "expert", "--obs-mode", "pixels", "--out", str(data)]) == 0
    assert main(["train", "testbed/WarehouseDiscrete-v0", "--data", str(data), "--out", str(run),
                 "--preset", "debug"]) == 0
    script = runpy.run_path("scripts/evaluate_warehouse.py")
    episodes, push_episode = [], script["push_episode"]

    def recorded(env, act, seed, **kwargs):  # the layout each agent drove
        row = push_episode(env, act, seed, **kwargs)
        layout = env.unwrapped.layout
        episodes.append((seed, layout.aisles, layout.aisle_y.tolist()))
        return row

    script["main"].__globals__["push_episode"] = recorded  # run_path returns a copy of them
    assert script["main"]([str(run), "--horizons", "2,3", "--episodes", "2", "--steps", "8",
                           "--push-at", "4"]) == 0
    rows = json.loads((run / "warehouse-eval.json").read_text(),
                      parse_constant=lambda name: pytest.fail(f"{name} is not strict JSON"))
    assert all(row["offset_after_push_40_50"] is None for row in rows)  # 8 steps: no such window
    assert [row["agent"].split(" H=")[0] for row in rows] == [
        "random", "demonstrator", "active inference", "active inference"]
    assert len(episodes) == 8 and episodes[0] != episodes[1]  # two layouts...
    assert episodes == episodes[:2] * 4  # ...the same two for every agent
    assert rows[1]["steps_in_contact"] == 0 and rows[1]["contacts_at_last_step"] == 0
    assert all(0 <= row["in_aisle"] <= 1 and 0 <= row["steps_in_contact"] <= 1
               and row["contacts_at_last_step"] >= 0 for row in rows)
    # several rhos in one run: the rows of a run at each alone, the baselines once
    short = [str(run), "--horizons", "2", "--episodes", "1", "--steps", "6", "--push-at", "3"]
    single = {}
    for rho in ("1e-4", "1e6"):
        assert script["main"]([*short, "--rho", rho, "--out", str(tmp_path / f"{rho}.json")]) == 0
        single[rho] = json.loads((tmp_path / f"{rho}.json").read_text())
    assert script["main"]([*short, "--rho", "1e-4,1e6", "--out", str(tmp_path / "both.json")]) == 0
    both = json.loads((tmp_path / "both.json").read_text())
    assert both == single["1e-4"] + single["1e6"][2:]
    assert [row["agent"].split(" rho=")[1] for row in both[2:]] == ["0.0001", "1e+06"]
    with pytest.raises(SystemExit):
        script["main"]([*short, "--rho", "1e-4,0"])  # refused before any work


def test_the_warehouse_protocol_counts_every_step_in_contact_not_only_the_last():
    import runpy

    class Pushable:  # run_episode pushes the robot once
        def push(self, displacement):
            pass

    class Scripted:  # contacts 0, 2, 0, 1 over four steps
        unwrapped = Pushable()

        def __init__(self):
            self.contacts = iter([0, 2, 0, 1])

        def reset(self, seed, options=None):
            return None, {}

        def step(self, action):
            info = {"aisle": 0, "aisle_offset": 0.1, "collisions": next(self.contacts)}
            return None, 0.0, False, False, info

    push_episode = runpy.run_path("scripts/evaluate_warehouse.py")["push_episode"]
    row = push_episode(Scripted(), lambda _: 0, seed=0, steps=4, push_at=1, push_yaw=0.7)
    assert row["steps_in_contact"] == 0.5 and row["contacts_at_last_step"] == 1


def test_the_ambiguity_script_compares_the_two_variants_first_decisions(tmp_path, capsys):
    import runpy

    runs = {}
    for name, env_id in (("random", "testbed/MountainCarRandomVelocity-v1"),
                         ("zero", "testbed/MountainCar-v1")):
        data, runs[name] = tmp_path / f"data-{name}", tmp_path / f"run-{name}"
        assert main(["generate", env_id, "--episodes", "3", "--max-steps", "20", "--out",
                     str(data)]) == 0
        assert main(["train", env_id, "--data", str(data), "--out", str(runs[name]),
                     "--preset", "debug"]) == 0
    script = runpy.run_path("scripts/ambiguity_ratio.py")
    out = tmp_path / "ratio.json"
    argv = ["--random", str(runs["random"]), "--zero", str(runs["zero"]), "--draws", "2",
            "--K", "3", "--D", "2", "--N", "8", "--out", str(out)]
    assert script["main"]([*argv, "--first-belief", "bayes"]) == 0
    result = json.loads(out.read_text())
    assert result["first_belief"] == "bayes" and len(result["zero"]["variance_per_draw"]) == 2
    assert result["random"]["variance"] != result["zero"]["variance"]  # two models
    assert result["variance_ratio"] == pytest.approx(
        result["random"]["variance"] / result["zero"]["variance"])
    assert "ratio" in capsys.readouterr().out
    assert script["main"](argv) == 0
    assert json.loads(out.read_text())["random"]["variance"] != result["random"]["variance"]
    with pytest.raises(SystemExit):
        script["main"](["--random", str(tmp_path), "--zero", str(runs["zero"])])
    assert "is not a run folder" in capsys.readouterr().err


def test_the_first_belief_script_compares_three_starts_of_a_kept_cell_model(tmp_path, capsys):
    import runpy

    out = tmp_path / "se"
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
                 "--seeds", "1", "--agents", "active-inference-plus,dqn-state", "--budgets", "1",
                 "--quiet", "--out", str(out)]) == 0
    capsys.readouterr()
    script = runpy.run_path("scripts/first_belief_study.py")
    cell = "active-inference-plus-1ep-seed0"
    assert script["main"]([str(out), cell, "--starts", "2", "--work", str(tmp_path / "w")]) == 0
    rows = {line.split()[0]: [float(number) for number in re.findall(r"-?\d+\.\d+", line)]
            for line in capsys.readouterr().out.splitlines()}
    assert sorted(rows) == ["bayes", "carried", "filter"]
    for rmse_early, rmse_late, reaches, highest in rows.values():
        assert rmse_early > 0 and rmse_late > 0 and 0 <= reaches <= 1 and highest > -1.3
    assert rows["filter"] != rows["carried"]
    other = tmp_path / "other"  # a dataset of another seed where the cell's should be
    assert main(["generate", "testbed/MountainCar-v1", "--episodes", "1", "--max-steps", "60",
                 "--seed", "5", "--out", str(other / "data")]) == 0
    with pytest.raises(SystemExit, match="is not the data"):
        script["main"]([str(out), cell, "--work", str(other)])
    with pytest.raises(SystemExit):
        script["main"]([str(out), "dqn-state-1ep-seed0"])
    assert "kept no model" in capsys.readouterr().err


def test_run_acts_with_a_snapshot_and_names_its_files_after_it(tmp_path, capsys):
    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["generate", "testbed/MountainCar-v1", "--episodes", "3", "--max-steps", "20",
                 "--out", str(data)]) == 0
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out", str(run),
                 "--preset", "debug", "--steps", "20", "--snapshot-every", "10"]) == 0
    snapshot = run / "snapshots" / "step-00000010.pt"
    base = ["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1", "--K", "2",
            "--D", "1", "--N", "4", "--max-steps", "3"]
    assert main([*base, "--checkpoint", str(run / "snapshots" / "step-7.pt")]) == 2
    assert "snapshots of the run are" in capsys.readouterr().err
    assert main([*base, "--checkpoint", str(snapshot)]) == 0
    assert (run / "run-summary-step-00000010.json").is_file()
    assert not (run / "preference.json").exists()  # the final model's files are left alone
    from_snapshot = json.loads((run / "preference-step-00000010.json").read_text())
    assert main(base) == 0
    final = json.loads((run / "preference.json").read_text())
    assert final["mean"] != from_snapshot["mean"]  # each model's own latent


@pytest.mark.parametrize("command", [
    ["run", "testbed/MountainCar-v1", "--model", "MISSING"],
    ["train", "testbed/MountainCar-v1", "--data", "MISSING", "--out", "OUT"],
    ["experiment", "sample-efficiency", "--task", "mountain-car", "--out", "OUT"],
])
def test_a_device_is_checked_before_any_work(command, tmp_path, capsys):
    import torch

    command = [str(tmp_path / part) if part in ("MISSING", "OUT") else part for part in command]
    with pytest.raises(SystemExit):
        main([*command, "--device", "gpu"])
    assert "device must be auto, cpu, cuda or cuda:N, got 'gpu'" in capsys.readouterr().err
    if torch.cuda.is_available():
        return
    assert main([*command, "--device", "cuda"]) == 2  # refused before the missing model or data
    assert "--device cuda: torch" in capsys.readouterr().err
    assert not (tmp_path / "OUT").exists()


def test_viz_refuses_a_file_that_is_not_a_recording(tmp_path, capsys):
    notes = tmp_path / "notes.rrd"
    notes.write_text("not a recording")
    assert main(["viz", str(notes)]) == 2
    assert "is not a Rerun recording" in capsys.readouterr().err


def test_viz_opens_the_viewer_of_this_pythons_rerun_sdk_first(tmp_path, capsys, monkeypatch):
    import subprocess

    recording = tmp_path / "run.rrd"
    recording.write_bytes(b"RRF2 and the rest")
    sdk, elsewhere = tmp_path / "venv" / "bin", tmp_path / "usr" / "bin"
    for folder in (sdk, elsewhere):
        folder.mkdir(parents=True)
        (folder / "rerun").write_text("#!/bin/sh\n")
        (folder / "rerun").chmod(0o755)
    opened = []
    monkeypatch.setattr(subprocess, "call", lambda command: opened.append(command) or 0)
    monkeypatch.setenv("PATH", str(elsewhere))
    monkeypatch.setattr(sys, "executable", str(sdk / "python"))
    with pytest.raises(SystemExit):
        main(["viz", str(recording), "--web"])
    assert opened == [[str(sdk / "rerun"), str(recording), "--web-viewer", "--bind", "127.0.0.1"]]
    (sdk / "rerun").unlink()
    with pytest.raises(SystemExit):
        main(["viz", str(recording)])
    assert opened[-1] == [str(elsewhere / "rerun"), str(recording)]
    monkeypatch.setenv("PATH", str(tmp_path))
    assert main(["viz", str(recording)]) == 2
    assert "no Rerun viewer found" in capsys.readouterr().err


def test_every_example_in_the_help_is_a_command_that_parses():
    import shlex

    from testbed import cli

    lines = cli.EXAMPLES.splitlines()[1:]
    assert all(line.startswith("  testbed ") or line.startswith("      ") for line in lines)
    assert not any("  " in line.strip() for line in lines)  # a continuation joined the lines
    commands = " ".join(line.strip() for line in lines).replace(" \\ ", " ").split("testbed ")
    for command in filter(None, (c.strip() for c in commands)):
        assert "\\" not in command
        cli.parse(shlex.split(command))  # exits on a flag that does not exist


def test_a_precision_the_cpu_lacks_is_refused_by_train_and_run_before_any_work(
        tmp_path, capsys, monkeypatch):
    import torch

    data, run = _debug_run(tmp_path, "pixels", 2, 12)
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)
    assert main(["run", "testbed/MountainCar-v1", "--model", str(run), "--episodes", "1",
                 "--K", "2", "--D", "1", "--N", "2", "--precision", "bf16",
                 "--out", str(tmp_path / "acted")]) == 2
    assert "no AVX-512 BF16 or AMX" in capsys.readouterr().err
    assert not (tmp_path / "acted").exists()
    assert main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out",
                 str(tmp_path / "again"), "--preset", "debug", "--precision", "bf16",
                 "--rrd", str(tmp_path / "train.rrd")]) == 2
    assert "use --precision fp32" in capsys.readouterr().err
    assert not (tmp_path / "again").exists() and not list(tmp_path.glob("train*.rrd"))
    with pytest.raises(SystemExit) as exited:  # argparse's own refusal of a value
        main(["train", "testbed/MountainCar-v1", "--data", str(data), "--out",
              str(tmp_path / "again"), "--precision", "fp16"])
    assert exited.value.code == 2
    assert "argument --precision: invalid choice: 'fp16'" in capsys.readouterr().err
