"""Behaviour policies for rollouts: uniform random, the paper's switching agent, the expert.

Each is a callable ``policy(observation) -> action`` bound to one environment and
seeded, so the same seed gives the same actions.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

POLICIES = ("random", "switching", "expert")
SWITCH_PROBABILITY = 0.1  # the paper's random agent (section 3.1)

Policy = Callable[[object], object]


def expert_policy(env: gym.Env) -> Policy:
    """The task's scripted demonstrator (it reads the simulator's state, not the observation)."""
    unwrapped = env.unwrapped
    if not hasattr(unwrapped, "expert_action"):
        raise ValueError(f"{env.spec.id if env.spec else unwrapped} has no scripted "
                         "demonstrator (expert_action)")
    return lambda observation: unwrapped.expert_action()


def make_policy(name: str, env: gym.Env, seed: int | None = None, *,
                switch_probability: float = SWITCH_PROBABILITY) -> Policy:
    """A policy for ``env``; ``switching`` keeps its action and redraws it with probability p."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")
    space = env.action_space
    rng = np.random.default_rng(seed)
    space.seed(int(rng.integers(2**31)))
    if name == "random":
        return lambda observation: space.sample()
    if name == "expert":
        return expert_policy(env)
    if not 0.0 <= switch_probability <= 1.0:
        raise ValueError(f"switch_probability must be in [0, 1], got {switch_probability}")
    current = [space.sample()]

    def switching(observation):
        if rng.random() < switch_probability:
            current[0] = space.sample()
        return current[0]

    return switching
