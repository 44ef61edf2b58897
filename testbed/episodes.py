"""The one episode loop: recording, acting, evaluating, demonstrating and benchmarking all
run their episodes through :func:`run_episode`, and add what they need through callbacks.

Two commands that should act alike (``testbed run`` and an experiment's evaluation, say)
then do by construction: they share this loop, not two copies of it kept alike by hand.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from testbed.policies import expert_policy


@dataclasses.dataclass
class Transition:
    """One step: the action chosen from ``observation`` and what the environment answered."""

    step: int  # from 0 within the episode
    observation: Any
    action: Any
    reward: float
    next_observation: Any
    terminated: bool
    truncated: bool
    info: dict


@dataclasses.dataclass
class EpisodeOutcome:
    steps: int
    total_reward: float
    terminated: bool
    truncated: bool
    final_info: dict

    @property
    def success(self) -> bool:
        """The task's own ``info["success"]`` where it gives one, else termination."""
        return bool(self.final_info.get("success", self.terminated))

    def scalar_info(self) -> dict[str, float]:
        """The final ``info``'s numeric scalars, as floats (for JSON summaries)."""
        return {key: float(value) for key, value in self.final_info.items()
                if np.ndim(value) == 0 and np.asarray(value).dtype.kind in "biuf"}


def run_episode(env: gym.Env, act: Callable[[Any], Any], *, seed: int | None = None,
                options: dict | None = None, max_steps: int | None = None,
                on_reset: Callable[[Any, dict], None] | None = None,
                before_step: Callable[[int, Any, Any], None] | None = None,
                on_step: Callable[[Transition], None] | None = None,
                stop_at_end: bool = True) -> EpisodeOutcome:
    """Reset ``env`` and step it with ``act(observation)`` until the episode ends.

    ``on_reset(observation, info)`` runs after the reset (an agent's own reset goes here);
    ``before_step(step, observation, action)`` between choosing an action and taking it (an
    explainer or logger that reads the agent's plan); ``on_step(transition)`` after each
    step. ``max_steps`` stops the loop early; ``stop_at_end=False`` steps on past the end
    (to film what follows), which needs ``max_steps``."""
    if not stop_at_end and max_steps is None:
        raise ValueError("stop_at_end=False steps past the episode's end: give max_steps")
    observation, info = env.reset(seed=seed, options=options)
    if on_reset is not None:
        on_reset(observation, info)
    total, steps, terminated, truncated = 0.0, 0, False, False
    while max_steps is None or steps < max_steps:
        action = act(observation)
        if before_step is not None:
            before_step(steps, observation, action)
        next_observation, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        if on_step is not None:
            on_step(Transition(steps, observation, action, float(reward), next_observation,
                               bool(terminated), bool(truncated), info))
        observation = next_observation
        steps += 1
        if stop_at_end and (terminated or truncated):
            break
    return EpisodeOutcome(steps, total, bool(terminated), bool(truncated), info)


class ActionFingerprint:
    """SHA-256 over every action taken, in order, as float64: two runs that match acted the
    same (an evaluation's ``actions_sha256``; a replay checks itself against it)."""

    def __init__(self):
        self._sha256 = hashlib.sha256()

    def add(self, action) -> None:
        self._sha256.update(np.asarray(action, dtype=np.float64).tobytes())

    def hexdigest(self) -> str:
        return self._sha256.hexdigest()


def record_demonstration(env: gym.Env, seed: int):
    """One episode of the scripted demonstrator from ``env.reset(seed=seed)``.

    Returns (observations (T+1, ...), actions (T, ...), the last ``info`` with
    ``terminated`` added)."""
    observations, actions = [], []
    outcome = run_episode(
        env, expert_policy(env), seed=seed,
        on_reset=lambda observation, info: observations.append(observation),
        on_step=lambda step: (observations.append(step.next_observation),
                              actions.append(step.action)))
    return (np.stack(observations), np.stack(actions),
            {**outcome.final_info, "terminated": outcome.terminated})
