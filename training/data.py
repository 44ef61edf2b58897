"""The sequence loader: random subsequences of a Minari dataset as aligned (a_{t-1}, o_t) pairs.

Minari reads whole episodes, so the first use decodes the dataset once, episode by
episode, into memory-mapped arrays in a cache folder keyed by the dataset's metadata and
its data files (size and modification time); after that a 15-step sample reads 15 frames.
The action before the first observation of an episode is a zero vector, as in the paper
(figure 3). Discrete actions become one-hot vectors.

Optionally, an episode that terminated (reached its goal, not its time limit) continues
for ``absorbing`` more steps in which its last observation repeats under random actions:
the terminal state is absorbing, as an MDP has it. Without this the model never sees what
follows the goal, and imagined trajectories that reach it roll on through states it has
never seen, so a planner summing the risk over its horizon cannot tell arriving from
passing through.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import shutil
import tempfile

import gymnasium as gym
import numpy as np
import torch

from testbed import datasets


def dataset_fingerprint(directory) -> str:
    """A short hash of the dataset's metadata: what it holds, episode and step counts included."""
    path = pathlib.Path(directory) / "metadata.json"
    if not path.is_file():
        raise FileNotFoundError(f"{directory} is not a dataset: no metadata.json")
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def cache_key(directory) -> str:
    """The metadata and every data file's size and modification time, hashed: a dataset
    rewritten with the same metadata (regenerated after a change to a task) gets a new
    cache instead of the frames decoded from the old one."""
    directory = pathlib.Path(directory)
    digest = hashlib.sha256(dataset_fingerprint(directory).encode())
    files = sorted(path for path in directory.rglob("main_data.*")
                   if "staging" not in path.relative_to(directory).parts)
    for path in files:
        stat = path.stat()
        digest.update(f"\0{path.relative_to(directory)}\0{stat.st_size}\0{stat.st_mtime_ns}"
                      .encode())
    return digest.hexdigest()[:16]


def action_vector_size(space: gym.Space) -> int:
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    if isinstance(space, gym.spaces.Box):
        return int(np.prod(space.shape))
    raise TypeError(f"actions of {space} are not supported: use Discrete or Box")


def action_vectors(actions: np.ndarray, space: gym.Space) -> np.ndarray:
    """(T,) or (T, ...) actions as (T, A) float32 vectors."""
    if isinstance(space, gym.spaces.Discrete):
        return np.eye(space.n, dtype=np.float32)[np.asarray(actions, dtype=np.int64) - space.start]
    return np.asarray(actions, dtype=np.float32).reshape(len(actions), -1)


CACHE_VERSION = "v2"  # v2 records which episodes terminated


def default_cache_root() -> pathlib.Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return pathlib.Path(base) / "aif-testbed" / "sequences"


def _build_cache(directory: pathlib.Path, target: pathlib.Path) -> None:
    """Decode every episode once into ``target`` (built in a temporary folder, then renamed)."""
    dataset = datasets.open_dataset(directory)
    observation_space, action_space = dataset.observation_space, dataset.action_space
    lengths = [
        int(m["total_steps"]) + 1
        for m in dataset.storage.get_episode_metadata(range(dataset.total_episodes))
    ]
    frames = int(sum(lengths))
    terminated = []
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = pathlib.Path(tempfile.mkdtemp(prefix=".build-", dir=target.parent))
    try:
        observations = np.lib.format.open_memmap(
            staging / "observations.npy",
            mode="w+",
            dtype=observation_space.dtype,
            shape=(frames, *observation_space.shape),
        )
        previous_actions = np.lib.format.open_memmap(
            staging / "previous_actions.npy",
            mode="w+",
            dtype=np.float32,
            shape=(frames, action_vector_size(action_space)),
        )
        offset = 0
        for episode in dataset.iterate_episodes():
            count = len(episode.actions) + 1
            observations[offset : offset + count] = episode.observations
            previous_actions[offset] = 0.0
            previous_actions[offset + 1 : offset + count] = action_vectors(
                episode.actions, action_space
            )
            offset += count
            terminated.append(bool(len(episode.terminations) and episode.terminations[-1]))
        observations.flush()
        previous_actions.flush()
        del observations, previous_actions
        np.save(staging / "episode_lengths.npy", np.asarray(lengths, dtype=np.int64))
        np.save(staging / "terminated.npy", np.asarray(terminated, dtype=bool))
        (staging / "spaces.json").write_text(
            json.dumps(
                {
                    "observation_shape": list(observation_space.shape),
                    "observation_dtype": str(observation_space.dtype),
                }
            )
        )
        try:
            os.replace(staging, target)
        except OSError:  # another process built the same cache first: use theirs
            if not (target / "episode_lengths.npy").is_file():
                raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)


class SequenceDataset(torch.utils.data.Dataset):
    """Every window of ``length`` consecutive steps inside one episode, as a torch Dataset.

    Item ``i`` is a dict of ``observations`` (L, *obs_shape) in the stored dtype,
    ``actions`` (L, A) float32 where ``actions[k]`` is the action taken *before*
    ``observations[k]`` (zero at an episode start), and ``mask`` (L,) bool. An episode
    shorter than L gives one window, padded at the end and masked. With ``absorbing`` > 0
    a terminated episode is ``absorbing`` steps longer (see the module's docstring); those
    steps' random actions are drawn from a generator seeded by the item's index.
    """

    def __init__(self, directory, length: int, *, cache_root=None, episodes=None,
                 absorbing: int = 0):
        if not isinstance(length, int) or length < 1:
            raise ValueError(f"sequence length must be a positive integer, got {length!r}")
        if not isinstance(absorbing, int) or absorbing < 0:
            raise ValueError(f"absorbing must be a number of steps >= 0, got {absorbing!r}")
        self.absorbing = absorbing
        self.directory = pathlib.Path(directory)
        self.length = length
        self.fingerprint = dataset_fingerprint(self.directory)
        dataset = datasets.open_dataset(self.directory)
        self.observation_space = dataset.observation_space
        self.action_space = dataset.action_space
        cache = (pathlib.Path(cache_root or default_cache_root())
                 / f"{cache_key(self.directory)}-{CACHE_VERSION}")
        if not (cache / "episode_lengths.npy").is_file():
            _build_cache(self.directory, cache)
        self.cache = cache
        self.episode_lengths = np.load(cache / "episode_lengths.npy")
        self.episode_offsets = np.concatenate([[0], np.cumsum(self.episode_lengths)[:-1]])
        self.terminated = np.load(cache / "terminated.npy")
        chosen = np.arange(len(self.episode_lengths)) if episodes is None else np.asarray(episodes)
        if len(chosen) and (chosen.min() < 0 or chosen.max() >= len(self.episode_lengths)):
            raise ValueError(f"episode indices must be in [0, {len(self.episode_lengths) - 1}]")
        self.episodes = chosen
        starts, sizes, ends = [], [], []
        for episode in chosen:
            offset, recorded = self.episode_offsets[episode], self.episode_lengths[episode]
            count = recorded + self._extra(episode)  # windows may run into absorbing steps
            if count >= length:
                starts.append(offset + np.arange(count - length + 1))
                sizes.append(np.full(count - length + 1, length))
            else:
                starts.append(np.array([offset]))
                sizes.append(np.array([count]))
            ends.append(np.full(len(starts[-1]), offset + recorded))
        self._starts = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        self._sizes = np.concatenate(sizes) if sizes else np.zeros(0, np.int64)
        self._ends = np.concatenate(ends) if ends else np.zeros(0, np.int64)  # episode's end
        self._observations = None
        self._actions = None

    def _extra(self, episode) -> int:
        return self.absorbing if self.terminated[episode] else 0

    def _arrays(self):
        if self._observations is None:  # opened lazily, so DataLoader workers each map their own
            self._observations = np.load(self.cache / "observations.npy", mmap_mode="r")
            self._actions = np.load(self.cache / "previous_actions.npy", mmap_mode="r")
        return self._observations, self._actions

    def _random_actions(self, count: int, index: int) -> np.ndarray:
        rng = np.random.default_rng(index)
        space = self.action_space
        if isinstance(space, gym.spaces.Discrete):
            return action_vectors(rng.integers(space.start, space.start + space.n, count), space)
        return rng.uniform(space.low, space.high, (count, *space.shape)).astype(
            np.float32).reshape(count, -1)

    def __len__(self) -> int:
        return len(self._starts)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        observations, actions = self._arrays()
        start, size, end = (int(self._starts[index]), int(self._sizes[index]),
                            int(self._ends[index]))
        window_obs = np.zeros((self.length, *observations.shape[1:]), dtype=observations.dtype)
        window_act = np.zeros((self.length, actions.shape[1]), dtype=np.float32)
        recorded = max(0, min(size, end - start))  # 0: the window lies wholly past the end
        window_obs[:recorded] = observations[start : start + recorded]
        window_act[:recorded] = actions[start : start + recorded]
        if recorded < size:  # absorbing steps: the last observation, whatever is done
            window_obs[recorded:size] = observations[end - 1]
            window_act[recorded:size] = self._random_actions(size - recorded, index)
        mask = np.zeros(self.length, dtype=bool)
        mask[:size] = True
        return {
            "observations": torch.from_numpy(window_obs),
            "actions": torch.from_numpy(window_act),
            "mask": torch.from_numpy(mask),
        }
