"""Film one policy in one environment: the frames a person would watch."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np

from testbed.episodes import run_episode
from testbed.policies import make_policy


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
        frames = []
        outcome = run_episode(env, act, seed=seed, max_steps=steps, stop_at_end=stop_at_end,
                              on_reset=lambda observation, info: frames.append(env.render()),
                              on_step=lambda step: frames.append(env.render()))
        return Episode(frames, len(frames) - 1, outcome.total_reward, outcome.terminated,
                       outcome.final_info, env.metadata["render_fps"])
    finally:
        env.close()
