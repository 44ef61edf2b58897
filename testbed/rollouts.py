"""Run one policy in one environment and keep the frames a person would watch, or a
fingerprint of every action it took."""

from __future__ import annotations

import dataclasses
import hashlib

import gymnasium as gym
import numpy as np

from testbed.policies import make_policy


class ActionFingerprint:
    """SHA-256 over every action taken, in order, as float64: two runs that match acted the
    same (an evaluation's ``actions_sha256``; a replay checks itself against it)."""

    def __init__(self):
        self._sha256 = hashlib.sha256()

    def add(self, action) -> None:
        self._sha256.update(np.asarray(action, dtype=np.float64).tobytes())

    def hexdigest(self) -> str:
        return self._sha256.hexdigest()


@dataclasses.dataclass
class Episode:
    frames: list[np.ndarray]
    steps: int
    total_reward: float
    terminated: bool
    final_info: dict
    fps: float


def record_episode(env_id: str, policy: str, steps: int, *, seed: int = 0,
                   render_size=(240, 320), render_quality: str = "high",
                   stop_at_end: bool = True, **env_kwargs) -> Episode:
    """Roll out ``policy`` for up to ``steps`` steps, rendering a frame after every step."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    env = gym.make(env_id, render_mode="rgb_array", render_size=render_size,
                   render_quality=render_quality, max_episode_steps=steps, **env_kwargs)
    try:
        act = make_policy(policy, env, seed)
        observation, info = env.reset(seed=seed)
        frames = [env.render()]
        total, terminated = 0.0, False
        for _ in range(steps):
            observation, reward, terminated, truncated, info = env.step(act(observation))
            total += reward
            frames.append(env.render())
            if stop_at_end and (terminated or truncated):
                break
        return Episode(frames, len(frames) - 1, total, terminated, info,
                       env.metadata["render_fps"])
    finally:
        env.close()
