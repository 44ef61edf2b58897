"""Datasets: Minari-loadable, the same whatever the worker count, and intact after kill -9."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys

import imageio.v3 as iio
import minari
import numpy as np
import pytest

from testbed import datasets, generation
from testbed.cli import main

REQUEST = datasets.GenerationRequest(
    "testbed/MountainCar-v1",
    episodes=6,
    policy="switching",
    seed=3,
    max_steps=25,
    env_kwargs={"obs_mode": "state"},
)


def _contents(directory):
    dataset = minari.MinariDataset(directory)
    return [
        (
            e.observations,
            e.actions,
            e.rewards,
            e.terminations,
            e.truncations,
            {k: v for k, v in sorted(e.infos.items())},
        )
        for e in dataset.iterate_episodes()
    ]


def _assert_same(a, b):
    assert len(a) == len(b)
    for first, second in zip(a, b, strict=True):
        for x, y in zip(first[:5], second[:5], strict=True):
            np.testing.assert_array_equal(x, y)
        assert first[5].keys() == second[5].keys()
        for key in first[5]:
            np.testing.assert_array_equal(first[5][key], second[5][key])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    directory = tmp_path_factory.mktemp("reference") / "data"
    generation.generate(directory, REQUEST)
    return directory


def test_dataset_loads_with_minaris_own_api_and_holds_ground_truth(reference):
    dataset = minari.MinariDataset(reference)
    assert dataset.total_episodes == 6
    episode = next(iter(dataset.iterate_episodes([2])))
    steps = len(episode.actions)
    assert episode.observations.shape == (steps + 1, 2)
    assert set(episode.infos) >= {"position", "velocity", "success"}
    assert episode.infos["position"].shape == (steps + 1,)
    np.testing.assert_allclose(episode.observations[:, 0], episode.infos["position"], atol=1e-6)
    metadata = json.loads((reference / "metadata.json").read_text())
    assert metadata["testbed"]["request"]["policy"] == "switching"
    assert metadata["testbed"]["package_version"]
    assert metadata["testbed"]["renderer"] == "none (no pixel observations)"
    assert dataset.recover_environment().spec.id == "testbed/MountainCar-v1"


def test_one_and_two_workers_give_identical_pixel_datasets(tmp_path):
    request = datasets.GenerationRequest(
        "testbed/MountainCar-v1",
        4,
        "random",
        11,
        12,
        env_kwargs={"obs_mode": "pixels", "image_size": 16},
    )
    generation.generate(tmp_path / "one", request, workers=1)
    generation.generate(tmp_path / "two", request, workers=2)
    one, two = _contents(tmp_path / "one"), _contents(tmp_path / "two")
    assert one[0][0].shape[1:] == (16, 16, 3) and one[0][0].dtype == np.uint8
    _assert_same(one, two)
    renderer = json.loads((tmp_path / "one" / "metadata.json").read_text())["testbed"]["renderer"]
    assert renderer and renderer == json.loads(
        (tmp_path / "two" / "metadata.json").read_text())["testbed"]["renderer"]


@pytest.mark.parametrize("point", datasets.FAULT_POINTS)
def test_kill_9_then_resume_gives_the_uninterrupted_dataset(point, reference, tmp_path):
    directory = tmp_path / "data"
    command = [
        sys.executable,
        "-m",
        "testbed.cli",
        "generate",
        REQUEST.env_id,
        "--episodes",
        "6",
        "--policy",
        "switching",
        "--seed",
        "3",
        "--max-steps",
        "25",
        "--obs-mode",
        "state",
        "--out",
        str(directory),
    ]
    killed = subprocess.run(
        command,
        env={**os.environ, generation.FAULT_ENV: f"{point}:3"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert killed.returncode == -9, killed.stderr
    # What a reader sees after the kill: a loadable prefix, never a half-written episode.
    partial = minari.MinariDataset(directory)
    assert partial.total_episodes < 6
    for episode in partial.iterate_episodes():
        assert episode.truncations[-1] or episode.terminations[-1]
    resumed = subprocess.run(command + ["--resume"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    _assert_same(_contents(directory), _contents(reference))
    assert not (directory / "staging").exists()
    assert not list(directory.glob(".*"))  # nor a temporary the kill left mid-write


def _fake_shard(directory, index):
    """A finished shard as the writer sees one: its folder and metadata."""
    shard = directory / "episodes" / f"{index:06d}"
    shard.mkdir(parents=True)
    (shard / "metadata.json").write_text(json.dumps({"total_steps": 3}))


def test_the_index_is_rebuilt_as_the_prefix_grows_not_after_every_episode(tmp_path,
                                                                           monkeypatch):
    # Rebuilt per episode, a 10,000-episode recording spent most of its time on the index.
    rebuilt = []
    monkeypatch.setattr(datasets.DatasetWriter, "_write_index",
                        lambda writer: rebuilt.append(writer.published))
    request = dataclasses.replace(REQUEST, episodes=2000)
    writer = datasets.DatasetWriter(tmp_path, request, {})
    writer.publish_ready()
    for index in range(request.episodes):
        _fake_shard(tmp_path, index)
        writer.publish_ready()
    assert rebuilt[:10] == list(range(10)) and rebuilt[-1] == 2000
    assert len(rebuilt) < 80  # geometric growth by an eighth; 2,001 rebuilds before
    assert json.loads((tmp_path / "metadata.json").read_text())["total_episodes"] == 2000
    writer.flush()
    assert len(rebuilt) == len(set(rebuilt))  # nothing rebuilt twice for the same prefix


def test_a_slow_recording_rebuilds_the_index_at_least_every_refresh_period(tmp_path,
                                                                          monkeypatch):
    rebuilt = []
    monkeypatch.setattr(datasets.DatasetWriter, "_write_index",
                        lambda writer: rebuilt.append(writer.published))
    monkeypatch.setattr(datasets.DatasetWriter, "REFRESH_SECONDS", 0.0)
    writer = datasets.DatasetWriter(tmp_path, dataclasses.replace(REQUEST, episodes=50), {})
    writer.publish_ready()
    for index in range(50):
        _fake_shard(tmp_path, index)
        writer.publish_ready()
    assert rebuilt == list(range(51))


def test_an_error_mid_recording_leaves_every_finished_episode_in_the_index(tmp_path):
    def stop_at_19(summary, published):
        if published == 19:  # the index would otherwise hold 17: the next rebuild is at 20
            raise RuntimeError("stopped by the test")

    request = dataclasses.replace(REQUEST, episodes=30, max_steps=4)
    with pytest.raises(RuntimeError, match="stopped by the test"):
        generation.generate(tmp_path / "data", request, progress=stop_at_19)
    assert minari.MinariDataset(tmp_path / "data").total_episodes == 19
    generation.generate(tmp_path / "data", request, resume=True)
    assert minari.MinariDataset(tmp_path / "data").total_episodes == 30


def test_existing_folder_is_refused_without_resume_or_overwrite(reference, tmp_path, capsys):
    before = (reference / "metadata.json").read_bytes()
    argv = ["generate", REQUEST.env_id, "--episodes", "6", "--out", str(reference)]
    assert main(argv) == 2
    assert "--resume" in capsys.readouterr().err
    assert (reference / "metadata.json").read_bytes() == before
    with pytest.raises(datasets.DatasetError, match="must repeat the original request"):
        generation.generate(
            reference,
            datasets.GenerationRequest(
                REQUEST.env_id,
                7,
                REQUEST.policy,
                REQUEST.seed,
                REQUEST.max_steps,
                env_kwargs=REQUEST.env_kwargs,
            ),
            resume=True,
        )
    assert (reference / "metadata.json").read_bytes() == before


def test_overwrite_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(datasets.DatasetError, match="not a dataset folder"):
        generation.generate(tmp_path, REQUEST, overwrite=True)
    assert (tmp_path / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"env_id": "testbed/Nope-v0"}, "unknown environment id"),
        ({"policy": "greedy"}, "unknown policy"),
        ({"episodes": 0}, "--episodes must be a positive integer"),
        ({"noise": 2.0}, "--noise is a probability"),
        ({"seed": -1}, "--seed must be a non-negative integer"),
        ({"noise_hold": 0}, "--noise-hold must be a positive number of steps"),
    ],
)
def test_bad_requests_are_refused_before_any_work(change, message, tmp_path):
    fields = {**REQUEST.to_json(), **change}
    with pytest.raises(datasets.DatasetError, match=message):
        generation.generate(tmp_path / "data", datasets.GenerationRequest(**fields))
    assert not (tmp_path / "data").exists()


def test_held_noise_replaces_the_policy_in_runs_of_noise_hold_steps(tmp_path):
    """Excursions: each random action replacing the expert's is held for noise_hold steps."""
    request = datasets.GenerationRequest("testbed/RacingDiscrete-v0", 1, "expert", 0, 60,
                                         noise=1.0, env_kwargs={"obs_mode": "state"},
                                         noise_hold=6)
    generation.generate(tmp_path / "held", request)
    actions = next(datasets.open_dataset(tmp_path / "held").iterate_episodes()).actions
    blocks = np.asarray(actions).reshape(10, 6)
    assert (blocks == blocks[:, :1]).all() and len(set(blocks[:, 0])) > 1
    assert "noise_hold" in datasets.recorded_request(tmp_path / "held")
    # single-step noise records what it recorded before the option (no field in the request)
    assert "noise_hold" not in dataclasses.replace(request, noise_hold=1).to_json()


def test_an_interrupted_pool_starts_no_new_episodes(tmp_path):
    def interrupt(summary, published):
        raise KeyboardInterrupt

    request = datasets.GenerationRequest("testbed/MountainCar-v1", 40, "random", 0, 100,
                                         env_kwargs={"obs_mode": "pixels", "image_size": 16})
    with pytest.raises(KeyboardInterrupt):
        generation.generate(tmp_path / "data", request, workers=2, progress=interrupt)
    # the episodes running, or handed to a worker, when it came; not the other thirty-odd
    shards = {int(path.name) for path in (tmp_path / "data").glob("episodes/*")}
    assert len(shards) <= 8
    prefix = next(i for i in range(len(shards) + 1) if i not in shards)
    # and those the pool finished while stopping are in the index, as far as they run on
    assert minari.MinariDataset(tmp_path / "data").total_episodes == prefix


def test_a_shard_cut_short_by_a_crash_is_recorded_again_on_resume(reference, tmp_path):
    crashed = tmp_path / "crashed"
    shutil.copytree(reference, crashed)
    (crashed / "episodes" / "000004" / "metadata.json").write_text("")  # lost before its sync
    generation.generate(crashed, REQUEST, resume=True)
    _assert_same(_contents(crashed), _contents(reference))


def test_a_minari_dataset_made_elsewhere_opens(tmp_path):
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_storage import MinariStorage

    env = gym.make("CartPole-v1")
    observations = [env.reset(seed=0)[0]]
    for _ in range(5):
        observations.append(env.step(1)[0])
    buffer = EpisodeBuffer(id=0, seed=0, observations=np.stack(observations),
                           actions=np.ones(5, np.int64), rewards=np.ones(5),
                           terminations=np.zeros(5, bool), truncations=np.zeros(5, bool),
                           infos={})
    # as minari.create_dataset_from_buffers writes it (that needs jax): episodes as groups
    storage = MinariStorage.new(tmp_path / "cartpole", env.observation_space, env.action_space)
    storage.update_episodes([buffer])
    storage.update_metadata({"dataset_id": "cartpole/test-v0",
                             "minari_version": minari.__version__})
    assert datasets.open_dataset(tmp_path / "cartpole").total_episodes == 1  # was "'HardLink'"


def test_a_folder_another_generate_is_writing_is_refused(reference, tmp_path):
    import fcntl

    busy = tmp_path / "busy"
    shutil.copytree(reference, busy)
    before = _contents(busy)
    held = os.open(busy, os.O_RDONLY)  # as the other run holds it
    try:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        for flags in ({"resume": True}, {"overwrite": True}):
            with pytest.raises(datasets.DatasetError, match="another testbed generate is writing"):
                generation.generate(busy, REQUEST, **flags)
    finally:
        os.close(held)
    _assert_same(_contents(busy), before)
    assert generation.generate(busy, REQUEST, resume=True)["new_frames"] == 0  # free again


def test_the_free_space_check_counts_every_part_of_a_dict_observation(tmp_path, monkeypatch):
    import types

    pictures = np.zeros((100, 64, 64, 3), np.uint8)  # 1.2 MB each part
    buffer = types.SimpleNamespace(observations={"pixels": pictures, "depth": pictures},
                                   actions=np.zeros(99), rewards=np.zeros(99))
    monkeypatch.setattr(datasets.shutil, "disk_usage",
                        lambda path: types.SimpleNamespace(free=5_000_000))
    with pytest.raises(datasets.DatasetError, match="no space left"):
        datasets._check_free_space(tmp_path, buffer)
    buffer.observations = {"pixels": pictures[:10]}
    datasets._check_free_space(tmp_path, buffer)


def test_bad_environment_arguments_are_refused_before_an_overwrite_deletes_anything(
        reference, tmp_path):
    kept = tmp_path / "kept"
    shutil.copytree(reference, kept)
    before = sorted(p.relative_to(kept) for p in kept.rglob("*"))
    for kwargs in ({"obs_mode": "lidar"}, {"bogus": 1}):
        request = dataclasses.replace(REQUEST, env_kwargs=kwargs)
        with pytest.raises(datasets.DatasetError, match="cannot make testbed/MountainCar-v1"):
            generation.generate(kept, request, overwrite=True)
        with pytest.raises(datasets.DatasetError, match="cannot make"):
            generation.generate(tmp_path / "fresh", request)
    assert sorted(p.relative_to(kept) for p in kept.rglob("*")) == before
    assert not (tmp_path / "fresh").exists()  # no generation.json holding the bad request


def test_a_file_named_as_the_output_folder_is_refused(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(datasets.DatasetError, match="is a file"):
        generation.generate(blocker, REQUEST, overwrite=True)
    assert blocker.read_text() == "x"


def test_unwritable_folder_gives_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(datasets.DatasetError, match="cannot write to"):
        generation.generate(blocker / "data", REQUEST)


def test_corrupted_and_truncated_datasets_are_reported(reference, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(reference, broken)
    (broken / "metadata.json").write_text("{not json")
    assert main(["dataset", "info", str(broken)]) == 2
    error = capsys.readouterr().err
    assert "corrupted" in error and error.startswith("testbed dataset info: error:")
    truncated = tmp_path / "truncated"
    shutil.copytree(reference, truncated)
    shutil.rmtree(truncated / "episodes" / "000004")
    with pytest.raises(datasets.DatasetError, match="cannot be read|truncated"):
        datasets.summarize(truncated)
    future = tmp_path / "future"
    shutil.copytree(reference, future)
    metadata = json.loads((future / "metadata.json").read_text())
    metadata["testbed"]["format_version"] = 99
    (future / "metadata.json").write_text(json.dumps(metadata))
    assert main(["dataset", "info", str(future)]) == 2
    assert "of format 99; this version reads format 1" in capsys.readouterr().err


def test_dataset_info_and_render(reference, tmp_path, capsys):
    assert main(["dataset", "info", str(reference), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    steps = sum(len(e.actions) for e in minari.MinariDataset(str(reference)).iterate_episodes())
    assert summary["episodes"] == 6 and summary["steps"] == steps
    assert summary["policy"] == "switching"
    assert main(["dataset", "render", str(reference), "--out", str(tmp_path / "x.gif")]) == 2
    assert "no image observations" in capsys.readouterr().err


@pytest.mark.xdist_group("ray")  # one local Ray instance at a time on a machine
def test_ray_on_a_local_instance_gives_the_same_dataset(reference, tmp_path):
    pytest.importorskip("ray")
    directory = tmp_path / "ray"
    generation.generate(directory, REQUEST, ray_address="local")
    _assert_same(_contents(directory), _contents(reference))


def test_a_relative_output_folder_works(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["generate", "testbed/MountainCar-v1", "--episodes", "2", "--max-steps", "10",
                 "--obs-mode", "state", "--out", "data/relative"]) == 0
    assert datasets.summarize("data/relative")["episodes"] == 2


def test_dict_observations_are_stored_per_key_and_the_model_refuses_them(tmp_path, capsys):
    # the warehouse's rgbd mode is a Dict space; Minari stores it as one array per key
    request = datasets.GenerationRequest("testbed/WarehouseDiscrete-v0", 1, "expert", 0,
                                         max_steps=6, env_kwargs={"obs_mode": "rgbd"})
    generation.generate(tmp_path / "data", request)
    episode = next(datasets.open_dataset(tmp_path / "data").iterate_episodes())
    assert episode.observations["pixels"].shape == (7, 64, 64, 3)
    assert episode.observations["depth"].shape == (7, 64, 64)
    assert float(episode.observations["depth"].min()) > 0
    metadata = json.loads((tmp_path / "data" / "metadata.json").read_text())
    assert not metadata["testbed"]["renderer"].startswith("none")  # its pictures were drawn
    assert main(["train", "testbed/WarehouseDiscrete-v0", "--data", str(tmp_path / "data"),
                 "--out", str(tmp_path / "run"), "--preset", "debug"]) == 2
    assert "--obs-mode pixels" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    # its colour pictures are rendered, as a pixels dataset's are
    assert main(["dataset", "render", str(tmp_path / "data"), "--out",
                 str(tmp_path / "x.gif")]) == 0
    assert "(7 frames)" in capsys.readouterr().out
    assert iio.imread(tmp_path / "x.gif").shape == (7, 64, 64, 3)
