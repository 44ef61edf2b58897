"""The dataset format: its one writer (shards published into a Minari index) and its one
reader, which checks the format version. :mod:`testbed.generation` records the episodes.

Layout of a dataset folder (it loads with ``minari.MinariDataset(DIR)``)::

    DIR/metadata.json        Minari's metadata plus ours; replaced atomically
    DIR/main_data.hdf5       an index of HDF5 external links, one per published episode;
                             rebuilt in a temporary file and renamed over the old one
    DIR/episodes/000042/     episode 42 as a one-episode Minari storage, written by a worker
                             in DIR/staging/ and renamed here only when complete
    DIR/generation.json      the request, so that --resume can check it continues the same run

Episode ``i`` always runs with seeds derived from ``(seed, i)``, so the contents do not
depend on the number of workers. Episodes are published in index order: a reader sees
episodes ``0..n-1`` and never a half-written one (the index is rebuilt as the prefix grows by
an eighth, see :class:`DatasetWriter`). A kill leaves at most unpublished but complete shards
(reused by ``--resume``) and staging folders (deleted by it).
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import pathlib
import shutil
import tempfile
import time
from typing import Any

import gymnasium as gym
import h5py
import minari
import numpy as np
from minari.dataset.minari_storage import MinariStorage
from minari.serialization import serialize_space

import testbed
from testbed import atomic
from testbed.faults import fault_point
from testbed.policies import POLICIES

DATASET_FORMAT_VERSION = 1  # in metadata.json under "testbed"; datasets without it are read as 1
FAULT_POINTS = ("mid-episode", "episode-write", "index-write", "metadata-write")


class DatasetError(ValueError):
    """A dataset request or folder is not usable; the message says why and what to do."""


@dataclasses.dataclass(frozen=True)
class GenerationRequest:
    """Everything that decides a dataset's contents (the worker count does not)."""

    env_id: str
    episodes: int
    policy: str
    seed: int
    max_steps: int | None = None
    noise: float = 0.0
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    jpeg: bool = False
    #: steps a random action that replaced the policy's (``noise``) is held: excursions the
    #: policy then recovers from (the expert back to the road's centre); 1: single steps
    noise_hold: int = 1

    def validate(self) -> None:
        if self.env_id not in gym.registry:
            known = sorted(k for k in gym.registry if k.startswith("testbed/"))
            raise DatasetError(f"unknown environment id {self.env_id!r}; known: "
                               f"{', '.join(known) or 'none (import tasks to register them)'}")
        if self.policy not in POLICIES:
            raise DatasetError(
                f"unknown policy {self.policy!r}; choose one of {', '.join(POLICIES)}"
            )
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise DatasetError(f"--episodes must be a positive integer, got {self.episodes!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise DatasetError(f"--seed must be a non-negative integer, got {self.seed!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise DatasetError(f"--max-steps must be positive, got {self.max_steps!r}")
        if not 0.0 <= self.noise <= 1.0:
            raise DatasetError(f"--noise is a probability in [0, 1], got {self.noise!r}")
        if not isinstance(self.noise_hold, int) or self.noise_hold < 1:
            raise DatasetError(f"--noise-hold must be a positive number of steps, got "
                               f"{self.noise_hold!r}")

    def episode_seed(self, index: int) -> int:
        return int(np.random.SeedSequence([self.seed, index]).generate_state(1)[0])

    def to_json(self) -> dict:
        """The fields; ``noise_hold`` only when set, so that datasets recorded before it
        existed still match their own request (on resume)."""
        fields = dataclasses.asdict(self)
        if fields["noise_hold"] == 1:
            del fields["noise_hold"]
        return fields


@dataclasses.dataclass(frozen=True)
class EpisodeSummary:
    index: int
    steps: int
    total_reward: float
    success: bool | None


def write_shard(directory: pathlib.Path, index: int, buffer, spaces, jpeg: bool) -> None:
    """Write one episode as its own Minari storage in staging, then rename it into place."""
    _check_free_space(directory, buffer)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=f"{index:06d}-", dir=directory / "staging"))
    try:
        storage = MinariStorage.new(staging / "shard", *spaces, jpeg_encoding=jpeg)
        try:
            storage.update_episodes([buffer])
        except OSError as error:  # HDF5 reports a full disk as a failed driver write
            hint = ("free some space and rerun with --resume"
                    if error.errno == errno.ENOSPC or "No space" in str(error) else
                    "fix the cause and rerun with --resume (finished episodes are kept)")
            raise DatasetError(f"cannot write episode {index} to {directory}: {error}; "
                               f"{hint}") from None
        fault_point("episode-write")
        target = shard_dir(directory, index)
        if not target.exists():  # else a previous run finished it after all: keep that one
            os.replace(staging / "shard", target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _nbytes(value) -> int:
    """The bytes of an array, or of every array in a dict of them (rgbd observations)."""
    if isinstance(value, dict):
        return sum(_nbytes(item) for item in value.values())
    return np.asarray(value).nbytes


def _check_free_space(directory: pathlib.Path, buffer) -> None:
    """Refuse an episode the disk cannot hold (HDF5 can crash on a full disk mid-write)."""
    needed = 2 * sum(_nbytes(part) for part in (
        buffer.observations, buffer.actions, buffer.rewards)) + (1 << 20)
    free = shutil.disk_usage(directory).free
    if free < needed:
        raise DatasetError(f"no space left on the device of {directory}: {free / 1e6:.1f} MB "
                           f"free, the next episode needs about {needed / 1e6:.1f} MB; free "
                           "some space and rerun with --resume (finished episodes are kept)")


def shard_dir(directory: pathlib.Path, index: int) -> pathlib.Path:
    return directory / "episodes" / f"{index:06d}"


# ----- the writer -------------------------------------------------------------------------------
def _shard_steps(shard: pathlib.Path) -> int:
    return int(json.loads((shard / "metadata.json").read_text())["total_steps"])


class DatasetWriter:
    """Publishes finished shards, in index order, into the Minari index and metadata.

    Rebuilding the index costs one link per published episode, so rebuilding it after every
    episode made a 10,000-episode recording quadratic (most of its time went to the index).
    It is rebuilt once the prefix has grown by an eighth since the last rebuild (every
    episode while there are few), at least every ``REFRESH_SECONDS`` so that a slow run shows
    progress, and by :meth:`flush` at the end: linear in all. Between rebuilds a reader sees
    an older prefix, never a half-written episode, and ``--resume`` goes by the shards."""

    REFRESH_SECONDS = 30.0
    GROWTH = 1 / 8

    def __init__(self, directory: pathlib.Path, request: GenerationRequest, base_metadata: dict):
        self.directory = directory
        self.request = request
        self.base_metadata = base_metadata
        self.published = 0  # shards finished in order: what the index holds after a flush
        self.steps = 0
        self.indexed: int | None = None  # what the index on disk holds (None: not yet written)
        self._indexed_at = time.monotonic()

    def publish_ready(self) -> int:
        """Take every complete shard that extends the published prefix, rebuild the index
        when it is due; return how many shards were taken."""
        start = self.published
        while (
            self.published < self.request.episodes
            and shard_dir(self.directory, self.published).is_dir()
        ):
            shard = shard_dir(self.directory, self.published)
            try:
                self.steps += _shard_steps(shard)
            except (OSError, ValueError, KeyError):  # cut short by a crash before its sync:
                shutil.rmtree(shard)  # recorded again (a resume's to-do list is made after)
                break
            self.published += 1
        if self._index_due():
            self.flush()
        return self.published - start

    def flush(self) -> None:
        """Write the index and metadata for everything published, if they lag behind."""
        if self.indexed == self.published:
            return
        os.sync()  # the shards it links reach the disk before the (synced) index does
        self._write_index()
        self._write_metadata()
        self.indexed, self._indexed_at = self.published, time.monotonic()

    def _index_due(self) -> bool:
        if self.indexed is None or self.published == self.request.episodes:
            return True
        if self.published == self.indexed:
            return False
        grown = self.published - self.indexed >= max(1, self.GROWTH * self.indexed)
        return grown or time.monotonic() - self._indexed_at >= self.REFRESH_SECONDS

    def _write_index(self) -> None:
        with atomic.replacing(self.directory / "main_data.hdf5", suffix=".hdf5") as temporary:
            with h5py.File(temporary, "w", track_order=True) as index:
                for episode in range(self.published):
                    relative = shard_dir(self.directory, episode).relative_to(self.directory)
                    index[f"episode_{episode}"] = h5py.ExternalLink(
                        f"{relative.as_posix()}/main_data.hdf5", "/episode_0"
                    )
            fault_point("index-write")

    def _write_metadata(self) -> None:
        metadata = dict(self.base_metadata, total_episodes=self.published, total_steps=self.steps)
        text = json.dumps(metadata, default=str)
        fault_point("metadata-write")
        atomic.write_text(self.directory / "metadata.json", text)


def base_metadata(request: GenerationRequest, env: gym.Env) -> dict:
    """Minari's own metadata keys for the dataset of ``request`` (made in ``env``), plus the
    testbed's."""
    spec = env.spec
    metadata = {
        "dataset_id": f"testbed/{request.env_id.split('/')[-1].rsplit('-v', 1)[0]}-"
        f"{request.policy}-v0",
        "minari_version": minari.__version__,
        "data_format": "hdf5",
        "jpeg_encoding": request.jpeg,
        "observation_space": serialize_space(env.observation_space),
        "action_space": serialize_space(env.action_space),
        "algorithm_name": f"testbed {request.policy} policy",
        "testbed": {
            "format_version": DATASET_FORMAT_VERSION,
            "request": request.to_json(),
            "package_version": testbed.__version__,
            "renderer": _renderer_string(env),
            "jpeg_quality": 75 if request.jpeg else None,
            "env_kwargs": {k: v for k, v in (spec.kwargs if spec else {}).items()},
        },
    }
    if spec is not None:
        try:
            metadata["env_spec"] = spec.to_json()
        except (TypeError, ValueError) as error:  # kwargs JSON cannot hold: no recover_environment
            metadata["testbed"]["env_spec_error"] = str(error)
    return metadata


def _renderer_string(env: gym.Env) -> str:
    """The GL renderer that drew the observations (the env asks a tiny context), if they
    hold a picture: pixels or rgbd, asked for or the env's default."""
    space = env.observation_space
    parts = space.spaces.values() if isinstance(space, gym.spaces.Dict) else [space]
    if not any(isinstance(part, gym.spaces.Box) and part.dtype == np.uint8
               and len(part.shape) == 3 for part in parts):
        return "none (no pixel observations)"
    describe = getattr(env.unwrapped, "gl_renderer", None)
    return describe() if describe is not None else "unknown (the env does not say)"


# ----- reading ----------------------------------------------------------------------------------
def open_dataset(directory):
    """The dataset as ``minari.MinariDataset``, or a clear error if the folder is not one."""
    directory = pathlib.Path(directory)
    metadata = read_metadata(directory)
    for key in ("dataset_id", "minari_version", "total_episodes", "observation_space"):
        if key not in metadata:
            raise DatasetError(f"{directory}/metadata.json lacks {key!r}: not a Minari dataset")
    try:
        dataset = minari.MinariDataset(directory)
        if dataset.total_episodes:
            with h5py.File(directory / "main_data.hdf5", "r") as index:
                missing = [
                    f"episode_{i}"
                    for i in range(dataset.total_episodes)
                    if f"episode_{i}" not in index or not _link_target_exists(directory, index, i)
                ]
            if missing:
                raise DatasetError(
                    f"{directory} index lacks {len(missing)} episode(s), "
                    f"first {missing[0]}: the dataset is truncated"
                )
    except DatasetError:
        raise
    except Exception as error:  # h5py, json and Minari raise many kinds
        raise DatasetError(f"{directory} cannot be read as a Minari dataset: {error}") from error
    return dataset


def _link_target_exists(directory: pathlib.Path, index, episode: int) -> bool:
    """Whether episode ``episode`` of the index can be read: a testbed index links each one
    to its shard's file, which must exist; a plain Minari file holds it as a group."""
    link = index.get(f"episode_{episode}", getlink=True)
    return not isinstance(link, h5py.ExternalLink) or (directory / link.filename).is_file()


def summarize(directory) -> dict:
    """Episodes, steps, bytes, policy, returns and success rate."""
    dataset = open_dataset(directory)
    metadata = read_metadata(directory)
    returns, successes = [], []
    for episode in dataset.iterate_episodes():
        returns.append(float(np.sum(episode.rewards)))
        if episode.infos and "success" in episode.infos:
            successes.append(bool(episode.infos["success"][-1]))
    size = sum(p.stat().st_size for p in pathlib.Path(directory).rglob("*") if p.is_file())
    request = metadata.get("testbed", {}).get("request", {})
    return {
        "episodes": dataset.total_episodes,
        "steps": dataset.total_steps,
        "bytes": size,
        "env_id": request.get("env_id"),
        "policy": request.get("policy"),
        "seed": request.get("seed"),
        "mean_return": float(np.mean(returns)) if returns else None,
        "success_rate": float(np.mean(successes)) if successes else None,
        "renderer": metadata.get("testbed", {}).get("renderer"),
    }


def read_metadata(directory) -> dict:
    """``DIR/metadata.json`` of a dataset, checked to be of the format this version reads, or
    a :class:`DatasetError` that says what is wrong and what to do."""
    path = pathlib.Path(directory) / "metadata.json"
    if not path.is_file():
        raise DatasetError(f"{directory} is not a dataset: no metadata.json "
                           "(make one with testbed generate)")
    try:
        metadata = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path} is unreadable or corrupted: {error}") from error
    if not isinstance(metadata, dict):
        raise DatasetError(f"{path} is corrupted: it holds no JSON object")
    found = metadata.get("testbed", {}).get("format_version", DATASET_FORMAT_VERSION)
    if found != DATASET_FORMAT_VERSION:
        raise DatasetError(f"{directory} is a testbed dataset of format {found!r}; this version "
                           f"reads format {DATASET_FORMAT_VERSION}: regenerate it with "
                           "testbed generate")
    return metadata


def recorded_request(directory) -> dict:
    """The generation request a testbed dataset was recorded with ({} for another Minari
    dataset): its ``env_id``, ``policy``, ``seed``, ``env_kwargs`` and the rest."""
    return dict(read_metadata(directory).get("testbed", {}).get("request", {}))
