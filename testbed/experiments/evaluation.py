"""The evaluation protocol every arm is scored by: fixed episode seeds, deterministic
actions, the agent reset before each episode, every action fingerprinted.

It runs through the one episode driver, as ``testbed run`` does, so a cell's replay line
takes the same actions by construction.
"""

from __future__ import annotations

import time

import numpy as np

from testbed.episodes import ActionFingerprint, run_episode
from testbed.experiments.protocols import silent
from testbed.experiments.wording import duration_text

EVALUATION_SEED = 1_000_000  # episode i of every evaluation resets with seed EVALUATION_SEED + i
SELECTION_SEED = 2_000_000  # and episode i of choosing a horizon with SELECTION_SEED + i
#: stored in every cell. 2: the agent is reset before every episode. 1 (cells without the
#: field, before 2026-12-18): an active-inference agent carried its belief and last action
#: from the end of one episode into the start of the next (DQN cells were unaffected)
EVALUATION_PROTOCOL = 2
EVALUATION_SCORES = ("success_rate", "mean_return", "mean_steps", "actions_sha256")
#: stored beside them since 2026-12-25 (older cells have none)
EPISODE_DIGESTS = "episode_actions_sha256"


def evaluate(env, act, episodes: int, base_seed: int = EVALUATION_SEED,
             say=silent, reset=None) -> dict:
    """The shared protocol: ``episodes`` episodes on fixed seeds, deterministic actions;
    ``reset`` (an agent's, if it keeps a belief) runs before each episode's first action.
    ``say`` (a callable, optional) hears how far it is every tenth of the episodes.
    ``actions_sha256`` fingerprints every action taken: a rerun acted the same if it matches;
    ``episode_actions_sha256`` each episode's, so that a replay finds the first that differs."""
    successes, returns, steps, digests = [], [], [], []
    taken = ActionFingerprint()
    started, every = time.perf_counter(), max(1, episodes // 10)
    for index in range(episodes):
        own = ActionFingerprint()
        outcome = run_episode(
            env, act, seed=base_seed + index,
            on_reset=None if reset is None else lambda observation, info: reset(),
            before_step=lambda step, observation, action, own=own: (taken.add(action),
                                                                    own.add(action)))
        digests.append(own.hexdigest())
        successes.append(outcome.success)
        returns.append(outcome.total_reward)
        steps.append(outcome.steps)
        if (index + 1) % every == 0 and index + 1 < episodes:
            say(_evaluation_progress(index + 1, episodes, np.mean(successes),
                                     time.perf_counter() - started))
    return {"success_rate": float(np.mean(successes)), "mean_return": float(np.mean(returns)),
            "mean_steps": float(np.mean(steps)), "actions_sha256": taken.hexdigest(),
            "episode_actions_sha256": digests}


def _evaluation_progress(done: int, episodes: int, success: float, seconds: float) -> str:
    each = seconds / done
    return (f"evaluated {done} of {episodes} episodes, success {success:.2f} so far, "
            f"{each:.1f} s an episode, about {duration_text(each * (episodes - done))} left")
