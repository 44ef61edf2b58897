"""Faults and long runs: kill -9 and resume, corrupted files, a full disk, leaks."""

import gc
import hashlib
import json
import os
import pathlib
import shutil
import subprocess
import sys

import gymnasium as gym
import pytest
import torch

from testbed.faults import FAULT_ENV
from training.trainer import CheckpointError, load_model

TESTBED = [sys.executable, "-m", "testbed.cli"]


def _cli(*argv, fault=None, cwd=None):
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    if fault:
        env[FAULT_ENV] = fault
    return subprocess.run([*TESTBED, *argv], capture_output=True, text=True, env=env,
                          timeout=600, cwd=cwd)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    data = tmp_path_factory.mktemp("faults") / "data"
    result = _cli("generate", "testbed/MountainCar-v1", "--episodes", "4", "--max-steps", "40",
                  "--obs-mode", "state", "--out", str(data))
    assert result.returncode == 0, result.stderr
    return data


def _weights(run):
    space = gym.spaces.Box(-float("inf"), float("inf"), (2,))
    return load_model(run, space, gym.spaces.Discrete(2)).state_dict()


def test_train_killed_mid_run_resumes_to_the_uninterrupted_weights(dataset, tmp_path):
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    common = ["train", "testbed/MountainCar-v1", "--data", str(dataset), "--preset", "debug"]
    assert _cli(*common, "--out", str(straight)).returncode == 0
    crashed = _cli(*common, "--out", str(killed), fault="train-step:30")
    assert crashed.returncode == -9  # SIGKILL after step 30; the checkpoint of step 20 is there
    resumed = _cli(*common, "--out", str(killed), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    a, b = _weights(straight), _weights(killed)
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_dataset_killed_in_its_first_episode_is_refused_by_what_reads_it(tmp_path):
    data = tmp_path / "data"
    crashed = _cli("generate", "testbed/MountainCar-v1", "--episodes", "2", "--max-steps", "20",
                   "--obs-mode", "pixels", "--out", str(data), fault="mid-episode:1")
    assert crashed.returncode == -9
    common = ["testbed/MountainCar-v1", "--data", str(data), "--preset", "debug"]
    for argv in ([], ["--rrd", str(tmp_path / "train.rrd")]):  # the recorder's first sequence
        refused = _cli("train", *common, "--out", str(tmp_path / "run"), *argv)
        assert refused.returncode == 2
        assert f"{data} holds no sequences of length" in refused.stderr
    refused = _cli("dataset", "render", str(data), "--out", str(tmp_path / "x.gif"))
    assert refused.returncode == 2 and "holds no episodes to render" in refused.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "x.gif").exists()


def test_truncated_corrupted_and_foreign_checkpoints_are_refused_and_left_alone(dataset,
                                                                                 tmp_path):
    run = tmp_path / "run"
    assert _cli("train", "testbed/MountainCar-v1", "--data", str(dataset), "--preset", "debug",
                "--out", str(run)).returncode == 0
    checkpoint = run / "checkpoint.pt"
    good = checkpoint.read_bytes()
    cases = {"truncated": good[: len(good) // 2], "corrupted": b"\x00" * 64 + good[64:],
             "not a checkpoint": b"hello", "empty": b""}
    for name, content in cases.items():
        broken = tmp_path / f"{name.replace(' ', '_')}.pt"
        broken.write_bytes(content)
        with pytest.raises(CheckpointError, match=broken.name):
            load_model(broken, gym.spaces.Box(-1, 1, (2,)), gym.spaces.Discrete(2))
        assert broken.read_bytes() == content
    payload = torch.load(checkpoint, weights_only=True)
    payload["format_version"] = 999
    foreign = tmp_path / "future.pt"
    torch.save(payload, foreign)
    future = foreign.read_bytes()
    with pytest.raises(CheckpointError, match=r"future\.pt.*format 999|format 999.*future\.pt"):
        load_model(foreign, gym.spaces.Box(-1, 1, (2,)), gym.spaces.Discrete(2))
    assert foreign.read_bytes() == future
    assert checkpoint.read_bytes() == good


def test_experiment_killed_between_cells_resumes_to_the_same_results(tmp_path):
    # an arm that trains and keeps its model, one that plans with that model, and DQN; the kill
    # after two cells leaves the second budget's model to be trained by the resumed run
    argv = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "1",
            "--agents", "active-inference-plus,active-inference-plus-long,dqn-state"]
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    assert _cli(*argv, "--out", str(straight)).returncode == 0
    assert _cli(*argv, "--out", str(killed), fault="experiment-cell:2").returncode == -9
    assert sorted(p.name for p in (killed / "cells").glob("*.json")) == [
        "active-inference-plus-1ep-seed0.json", "active-inference-plus-long-1ep-seed0.json"]
    assert not list((killed / "cells").glob(".*"))  # no half-written cell
    assert _cli(*argv, "--out", str(killed)).returncode == 0

    def cells(folder):  # a replay line names its own folder's model
        return {p.name: {k: v.replace(str(folder), "OUT") if k == "replay" else v
                         for k, v in json.loads(p.read_text()).items() if k != "wall_seconds"}
                for p in (folder / "cells").glob("*.json")}

    assert cells(killed) == cells(straight)
    assert sorted(p.name for p in (killed / "models").iterdir()) == \
        sorted(p.name for p in (straight / "models").iterdir())


def _mount_tmpfs(path: pathlib.Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0 or not shutil.which("mount"):
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_disk_gives_a_clear_error_and_keeps_the_earlier_dataset(tmp_path):
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "3m"):
        pytest.skip("needs root and tmpfs to make a small disk")
    try:
        small = disk / "small"
        assert _cli("generate", "testbed/MountainCar-v1", "--episodes", "2", "--max-steps", "20",
                    "--obs-mode", "state", "--out", str(small)).returncode == 0
        digest = {p: hashlib.sha256(p.read_bytes()).hexdigest()
                  for p in small.rglob("*") if p.is_file()}
        full = _cli("generate", "testbed/MountainCar-v1", "--episodes", "40", "--obs-mode",
                    "pixels", "--out", str(disk / "big"))
        assert full.returncode != 0
        assert "no space left" in full.stderr.lower() and full.returncode == 2
        assert "Traceback" not in full.stderr
        assert {p: hashlib.sha256(p.read_bytes()).hexdigest()
                for p in small.rglob("*") if p.is_file()} == digest
        info = _cli("dataset", "info", str(small))
        assert info.returncode == 0 and info.stdout.split()[:2] == ["episodes", "2"]
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_making_and_closing_environments_leaks_no_file_handles():
    def open_fds():
        return len(os.listdir("/proc/self/fd"))

    def cycle():
        for env_id in ("testbed/MountainCar-v1", "testbed/Racing-v0", "testbed/Warehouse-v0"):
            env = gym.make(env_id, obs_mode="pixels", render_mode="rgb_array",
                           render_size=(32, 32))
            env.reset(seed=0)
            env.step(env.action_space.sample())
            env.render()
            env.close()
        gc.collect()

    cycle()  # the first contexts load the GL libraries
    before = open_fds()
    for _ in range(10):
        cycle()
    assert open_fds() <= before + 2


@pytest.mark.slow
@pytest.mark.parametrize("env_id", ["testbed/MountainCar-v1", "testbed/Racing-v0",
                                    "testbed/Warehouse-v0"])
def test_ten_thousand_resets_and_renders_stay_within_20_mb(env_id):
    from testbed.bench import memory_growth

    assert memory_growth(env_id, 10_000, obs_mode="state") < 20.0


def test_same_seed_same_bytes_in_separate_processes():
    code = ("import hashlib, numpy as np, gymnasium as gym, tasks\n"
            "for env_id in sorted(tasks.DESCRIPTIONS):\n"
            "    env = gym.make(env_id, obs_mode='pixels', image_size=32)\n"
            "    env.action_space.seed(3)\n"
            "    digest = hashlib.sha256(env.reset(seed=3)[0].tobytes())\n"
            "    for _ in range(15):\n"
            "        digest.update(env.step(env.action_space.sample())[0].tobytes())\n"
            "    print(env_id, digest.hexdigest())\n")
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           timeout=300) for _ in range(2)]
    assert all(r.returncode == 0 for r in runs), runs[0].stderr
    assert runs[0].stdout == runs[1].stdout and len(runs[0].stdout.splitlines()) >= 8


@pytest.mark.timing
def test_a_long_agent_run_does_not_slow_down():
    import time

    from training.agent import ActiveInferenceAgent
    from training.model import Gaussian, ModelConfig, StateSpaceModel

    env = gym.make("testbed/MountainCar-v1")
    model = StateSpaceModel(env.observation_space, env.action_space, ModelConfig())
    agent = ActiveInferenceAgent(model, Gaussian(torch.zeros(4), torch.ones(4)),
                                 env.action_space)
    observation, _ = env.reset(seed=0)
    timings = []
    for _ in range(2000):
        start = time.perf_counter()
        action = agent.act(observation)
        timings.append(time.perf_counter() - start)
        observation, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            observation, _ = env.reset()
            agent.reset()
    first, last = sorted(timings[:200])[100], sorted(timings[-200:])[100]
    assert last < 1.5 * first


def test_a_run_killed_before_its_first_checkpoint_starts_its_log_afresh(dataset, tmp_path):
    """No checkpoint: the rerun starts at step 0, so the log of the killed attempt goes."""
    run = tmp_path / "run"
    common = ["train", "testbed/MountainCar-v1", "--data", str(dataset), "--preset", "debug",
              "--out", str(run)]
    assert _cli(*common, fault="train-step:15").returncode == -9  # logged step 10, no checkpoint
    assert not (run / "checkpoint.pt").exists() and (run / "metrics.jsonl").read_text()
    assert _cli(*common).returncode == 0
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [10, 20, 30, 40, 50]


def test_a_snapshot_lost_to_a_kill_is_written_on_resume(dataset, tmp_path):
    run = tmp_path / "run"
    common = ["train", "testbed/MountainCar-v1", "--data", str(dataset), "--preset", "debug",
              "--out", str(run), "--snapshot-every", "20"]
    assert _cli(*common, fault="train-step:30").returncode == -9
    (run / "snapshots" / "step-00000020.pt").unlink()  # as a kill between checkpoint and copy
    assert _cli(*common, "--resume").returncode == 0
    assert sorted(p.name for p in (run / "snapshots").iterdir()) == [
        "step-00000020.pt", "step-00000040.pt"]
