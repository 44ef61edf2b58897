"""Record rollouts into Minari datasets, in parallel, resumable after a kill at any moment.

Each episode runs through the one episode driver (:func:`testbed.episodes.run_episode`) in
a worker, is written as its own shard and published in index order by
:class:`testbed.datasets.DatasetWriter`; see :mod:`testbed.datasets` for the layout.
Episode ``i`` always runs with seeds derived from ``(seed, i)``, so the contents do not
depend on the number of workers.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import errno
import fcntl
import json
import multiprocessing
import os
import pathlib
import shutil
import signal
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer

from testbed import atomic, ray_jobs
from testbed.datasets import (
    DatasetError,
    DatasetWriter,
    EpisodeSummary,
    GenerationRequest,
    base_metadata,
    shard_dir,
    write_shard,
)
from testbed.episodes import Transition, run_episode
from testbed.faults import FAULT_ENV, fault_point  # noqa: F401  (re-exported for tests)
from testbed.policies import make_policy

# ----- one episode, in a worker ---------------------------------------------------------------
_worker_env: dict[str, gym.Env] = {}


def make_env(request: GenerationRequest, spec: gym.envs.registration.EnvSpec | None = None
             ) -> gym.Env:
    """The worker's env for ``request``, made once and reused. A fresh worker process has no
    registry, so the parent passes the id's ``spec``, which names its entry point."""
    key = json.dumps(request.to_json(), sort_keys=True)
    if key not in _worker_env:
        for env in _worker_env.values():
            env.close()
        _worker_env.clear()
        kwargs = dict(request.env_kwargs)
        if request.max_steps is not None:
            kwargs["max_episode_steps"] = request.max_steps
        _worker_env[key] = gym.make(spec or request.env_id, **kwargs)
    return _worker_env[key]


def _info_arrays(infos: list[dict]) -> dict[str, np.ndarray]:
    """Scalar ground truth from ``info`` as one array per key (length T + 1)."""
    keys = [
        k for k, v in infos[0].items() if np.ndim(v) <= 1 and np.asarray(v).dtype.kind in "biuf"
    ]
    return {
        k: np.asarray([np.asarray(info[k]) for info in infos])
        for k in keys
        if all(k in info for info in infos)
    }


def _stack(values: list):
    """Per-step values as one array, or for dict observations (warehouse ``rgbd``) one array
    per key, which is how Minari stores a ``Dict`` space."""
    if isinstance(values[0], dict):
        return {key: _stack([value[key] for value in values]) for key in values[0]}
    return np.stack(values)


def rollout_episode(request: GenerationRequest, index: int,
                    spec: gym.envs.registration.EnvSpec | None = None):
    """Run episode ``index``; return its Minari ``EpisodeBuffer`` and a summary."""
    env = make_env(request, spec)
    seed = request.episode_seed(index)
    policy = make_policy(request.policy, env, seed)
    noise_rng = np.random.default_rng([seed, 1])
    env.action_space.seed(seed)

    held = {"action": None, "steps": 0}  # a random action still being held

    def act(observation):
        action = policy(observation)
        if held["steps"]:
            held["steps"] -= 1
            return held["action"]
        if request.noise and noise_rng.random() < request.noise:
            action = env.action_space.sample()
            held.update(action=action, steps=request.noise_hold - 1)
        return action

    observations, infos, actions, rewards, terminations, truncations = [], [], [], [], [], []

    def keep(step: Transition) -> None:
        observations.append(step.next_observation)
        actions.append(np.asarray(step.action))
        rewards.append(step.reward)
        terminations.append(step.terminated)
        truncations.append(step.truncated)
        infos.append(step.info)
        if step.step == 0:
            fault_point("mid-episode")

    run_episode(env, act, seed=seed, on_step=keep,
                on_reset=lambda observation, info: (observations.append(observation),
                                                    infos.append(info)))
    buffer = EpisodeBuffer(id=0, seed=seed, observations=_stack(observations),
                           actions=np.stack(actions), rewards=rewards, terminations=terminations,
                           truncations=truncations, infos=_info_arrays(infos))
    summary = EpisodeSummary(index, len(rewards), float(sum(rewards)), infos[-1].get("success"))
    return buffer, summary


def record_episode(request: GenerationRequest, index: int, directory: pathlib.Path,
                   spec: gym.envs.registration.EnvSpec | None = None) -> EpisodeSummary:
    """Run episode ``index`` and publish it as ``directory/episodes/<index>`` atomically."""
    buffer, summary = rollout_episode(request, index, spec)
    env = make_env(request, spec)
    write_shard(directory, index, buffer, (env.observation_space, env.action_space), request.jpeg)
    return summary


def prepare(
    directory: pathlib.Path, request: GenerationRequest, *, resume: bool, overwrite: bool
) -> None:
    """Check the folder before any work; refuse to touch data the user did not hand over."""
    if resume and overwrite:
        raise DatasetError("--resume and --overwrite exclude each other")
    record = directory / "generation.json"
    if directory.exists() and not directory.is_dir():
        raise DatasetError(f"{directory} is a file; --out names the dataset's folder")
    if directory.exists() and any(directory.iterdir()):
        if resume:
            if not record.is_file():
                raise DatasetError(
                    f"{directory} is not a testbed dataset (no generation.json); cannot resume it"
                )
            previous = json.loads(record.read_text())
            if previous != request.to_json():
                changed = sorted(
                    k
                    for k in set(previous) | set(request.to_json())
                    if previous.get(k) != request.to_json().get(k)
                )
                raise DatasetError(
                    f"--resume must repeat the original request; {', '.join(changed)} "
                    f"differ from {record}"
                )
            for name in ("main_data.hdf5", "metadata.json"):  # left by a kill mid-write
                atomic.remove_leftovers(directory / name)
        elif overwrite:
            if not (record.is_file() or (directory / "metadata.json").is_file()):
                raise DatasetError(f"refusing to overwrite {directory}: it is not a dataset folder")
            for entry in directory.iterdir():  # the folder stays: generate holds its lock
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
        else:
            raise DatasetError(
                f"{directory} already exists; pass --resume to continue it or "
                "--overwrite to replace it"
            )
    try:  # the request first: a folder holding anything can be resumed or overwritten
        directory.mkdir(parents=True, exist_ok=True)
        if not record.is_file():
            atomic.write_text(record, json.dumps(request.to_json(), indent=1))
        (directory / "episodes").mkdir(exist_ok=True)
        shutil.rmtree(directory / "staging", ignore_errors=True)
        (directory / "staging").mkdir()
    except OSError as error:
        raise DatasetError(f"cannot write to {directory}: {error.strerror}") from error


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_job(args) -> EpisodeSummary:
    request, index, directory, spec = args
    return record_episode(request, index, directory, spec)


def _record_episodes(request: GenerationRequest, todo: list[int], directory: pathlib.Path,
                     workers: int, ray_address: str | None,
                     finished: Callable[[EpisodeSummary], None]) -> None:
    """Record the episodes ``todo`` as shards under ``directory`` in this process, on a local
    pool or on Ray, calling ``finished`` as each is written."""
    spec = gym.spec(request.env_id)  # a fresh worker has no registry: it makes the env from this
    if ray_address is not None:
        env = make_env(request)
        spaces = (env.observation_space, env.action_space)
        jobs = [(request, index, spec) for index in todo]
        try:
            with contextlib.closing(
                    ray_jobs.as_completed(ray_address, rollout_episode, jobs)) as returned:
                for buffer, summary in returned:
                    write_shard(directory, summary.index, buffer, spaces, request.jpeg)
                    finished(summary)
        except ray_jobs.RayUnavailable as error:
            raise DatasetError(str(error)) from error
    elif workers == 1:
        for index in todo:
            finished(record_episode(request, index, directory))
    else:
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context,
                                                    initializer=_worker_init) as pool:
            jobs = [pool.submit(_run_job, (request, i, directory, spec)) for i in todo]
            try:
                for job in concurrent.futures.as_completed(jobs):
                    finished(job.result())
            except BaseException:  # Ctrl-C or a failed episode: no new episodes start
                pool.shutdown(wait=False, cancel_futures=True)
                raise


def generate(
    directory,
    request: GenerationRequest,
    *,
    workers: int = 1,
    resume: bool = False,
    overwrite: bool = False,
    ray_address: str | None = None,
    progress: Callable[[EpisodeSummary, int], None] | None = None,
) -> dict:
    """Generate (or finish) the dataset; return a summary. ``progress(summary, published)``."""
    directory = pathlib.Path(directory).resolve()  # Minari doubles relative storage paths
    request.validate()
    if not isinstance(workers, int) or workers < 1:
        raise DatasetError(f"--workers must be a positive integer, got {workers!r}")
    try:  # bad kwargs fail before prepare()
        metadata = base_metadata(request, make_env(request))
    except (TypeError, ValueError, gym.error.Error) as error:
        raise DatasetError(
            f"cannot make {request.env_id} with {request.env_kwargs or 'no keyword arguments'}: "
            f"{error}"
        ) from error
    created = not directory.exists()
    if created:  # empty, so prepare() takes it as new; made here so that it can be locked
        try:
            directory.mkdir(parents=True)
        except OSError as error:
            raise DatasetError(f"cannot write to {directory}: {error.strerror}") from error
    if not directory.is_dir():
        raise DatasetError(f"{directory} is a file; --out names the dataset's folder")
    try:
        with _writing(directory):  # before prepare() resumes, clears or starts anything
            prepare(directory, request, resume=resume, overwrite=overwrite)
            return _generate_into(directory, request, metadata, workers, ray_address, progress)
    except BaseException:
        if created:  # refused before any work: no empty folder left behind
            with contextlib.suppress(OSError):
                directory.rmdir()
        raise


@contextlib.contextmanager
def _writing(directory: pathlib.Path):
    """Hold the dataset folder for one ``generate`` at a time (an advisory lock, dropped
    when the process ends, however it ends)."""
    descriptor = os.open(directory, os.O_RDONLY)
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetError(f"another testbed generate is writing {directory}; let it finish "
                               "(or stop it), then --resume") from None
        except OSError as error:  # a filesystem without locks (some NFS): run unguarded
            if error.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.EINVAL):
                raise
        yield
    finally:
        os.close(descriptor)


def _generate_into(directory: pathlib.Path, request: GenerationRequest, metadata: dict,
                   workers: int, ray_address: str | None, progress) -> dict:
    writer = DatasetWriter(directory, request, metadata)
    writer.publish_ready()  # what a previous run finished is visible at once
    todo = [i for i in range(request.episodes) if not shard_dir(directory, i).is_dir()]
    start = time.perf_counter()
    frames = 0

    def finished(summary: EpisodeSummary) -> None:
        nonlocal frames
        frames += summary.steps + 1
        writer.publish_ready()
        if progress:
            progress(summary, writer.published)

    try:
        _record_episodes(request, todo, directory, workers, ray_address, finished)
    finally:  # an error or Ctrl-C mid-run still leaves what finished in the index, including
        with contextlib.suppress(Exception):  # the episodes a pool finished while stopping
            writer.publish_ready()
            writer.flush()
    if writer.published != request.episodes:
        raise DatasetError(f"only {writer.published} of {request.episodes} episodes were published")
    shutil.rmtree(directory / "staging", ignore_errors=True)
    elapsed = time.perf_counter() - start
    return {
        "episodes": writer.published,
        "steps": writer.steps,
        "new_frames": frames,
        "seconds": elapsed,
        "frames_per_second": frames / elapsed if elapsed else 0.0,
    }


