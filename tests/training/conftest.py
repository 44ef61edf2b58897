"""Synthetic Minari datasets written without MuJoCo: the learner depends on files only."""

import gymnasium as gym
import minari
import numpy as np
import pytest
from minari.data_collector.episode_buffer import EpisodeBuffer
from minari.dataset.minari_storage import MinariStorage


def write_synthetic(directory, lengths, observation_space, observe, seed=0):
    """Episodes of a damped oscillator (position, velocity) observed through ``observe``."""
    rng = np.random.default_rng(seed)
    storage = MinariStorage.new(
        directory, observation_space, gym.spaces.Discrete(2), jpeg_encoding=False
    )
    for steps in lengths:
        position, velocity = rng.uniform(-1, 1), 0.0
        observations, actions = [observe(position, velocity, rng)], []
        for _ in range(steps):
            action = int(rng.integers(2))
            velocity = 0.95 * velocity - 0.1 * position + 0.05 * (2 * action - 1)
            position += 0.1 * velocity
            observations.append(observe(position, velocity, rng))
            actions.append(action)
        storage.update_episodes(
            [
                EpisodeBuffer(
                    observations=np.stack(observations),
                    actions=np.array(actions),
                    rewards=[0.0] * steps,
                    terminations=[False] * steps,
                    truncations=[False] * (steps - 1) + [True],
                )
            ]
        )
    storage.update_metadata(
        {"dataset_id": "testbed/synthetic-v0", "minari_version": minari.__version__}
    )
    return directory


def _image(position, velocity, rng, size=16):
    image = np.zeros((size, size, 3), np.uint8)
    column = int(np.clip((position + 1.5) / 3 * (size - 1), 0, size - 1))
    image[size // 2 - 2 : size // 2 + 2, max(column - 1, 0) : column + 2] = (255, 80, 40)
    return image


@pytest.fixture(scope="session")
def vector_dataset(tmp_path_factory):
    return write_synthetic(
        tmp_path_factory.mktemp("vector"),
        [40] * 12,
        gym.spaces.Box(-10, 10, (1,), np.float32),
        lambda p, v, rng: np.array([p + 0.01 * rng.standard_normal()], np.float32),
    )


@pytest.fixture(scope="session")
def image_dataset(tmp_path_factory):
    return write_synthetic(
        tmp_path_factory.mktemp("image"),
        [12] * 4,
        gym.spaces.Box(0, 255, (16, 16, 3), np.uint8),
        _image,
    )
