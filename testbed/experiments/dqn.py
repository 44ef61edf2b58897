"""The DQN arms' cells (stable-baselines3, an optional extra): train for the budget in
episodes, with epsilon scheduled over episodes where the protocol asks, then evaluate.

stable-baselines3 is imported inside the functions that use it, so that the experiment's
active-inference arms run without the ``baselines`` extra installed.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from testbed.experiments.evaluation import evaluate
from testbed.experiments.protocols import Cell, Protocol, make_env, silent
from testbed.experiments.wording import duration_text, episodes_text

#: how a ``dqn-cnn`` cell explores, stored in it: cells without it (before 2026-12-20) explored
#: by SB3's own schedule (1 to 0.05 over the first 10% of the timestep limit), because DQN
#: sets ``exploration_rate`` from its schedule after every callback
EPISODE_EPSILON = "linear over the budget in episodes, 1 to 0.05"


class _EpsilonOverEpisodes:
    """Linear epsilon from 1 to 0.05 over the training length in episodes (SB3's own
    schedule counts timesteps). It replaces the model's schedule, not its rate: DQN resets
    ``exploration_rate`` from the schedule after every step's callbacks."""
    def __new__(cls, budget: int):
        from stable_baselines3.common.callbacks import BaseCallback

        class Callback(BaseCallback):
            def _on_training_start(self) -> None:
                self.episodes = 0
                self.model.exploration_schedule = self.rate
                self.model.exploration_rate = self.rate(1.0)

            def rate(self, _progress_remaining: float) -> float:
                fraction = min(self.episodes / max(budget, 1), 1.0)
                return 1.0 + fraction * (0.05 - 1.0)

            def _on_step(self) -> bool:
                self.episodes += int(np.sum(self.locals["dones"]))
                return True

        return Callback()


class _TrainingEpisodes:
    """Counts DQN's training episodes: every tenth of the budget it tells ``say`` how far
    training is, and it keeps that tenth's success rate and mean length as the curve a cell
    stores (exploring episodes, so below what the greedy evaluation scores)."""
    def __new__(cls, budget: int, say):
        from stable_baselines3.common.callbacks import BaseCallback

        every = max(1, budget // 10)

        class Callback(BaseCallback):
            def _on_training_start(self) -> None:
                self.curve, self.successes, self.lengths = [], [], []
                self.started = time.perf_counter()

            def _on_step(self) -> bool:
                for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
                    if done:
                        self._episode_ended(info)
                return True

            def _episode_ended(self, info: dict) -> None:
                truncated = info.get("TimeLimit.truncated", False)
                self.successes.append(bool(info.get("success", not truncated)))
                self.lengths.append(int(info["episode"]["l"]))  # SB3's Monitor wraps the env
                episodes = len(self.curve) * every + len(self.successes)
                if len(self.successes) < every and episodes < budget:
                    return
                success, length = float(np.mean(self.successes)), float(np.mean(self.lengths))
                self.curve.append([episodes, int(self.num_timesteps), round(success, 4),
                                   round(length, 1)])
                self.successes, self.lengths = [], []
                if episodes < budget:
                    seconds = time.perf_counter() - self.started
                    left = seconds * (budget - episodes) / episodes
                    say(f"trained {episodes} of {budget} episodes ({self.num_timesteps} steps), "
                        f"success {success:.2f} and {length:.0f} steps an episode over the last "
                        f"{episodes_text(every)}, about {duration_text(left)} left")

        return Callback()


def run_dqn(cell: Cell, protocol: Protocol, say=silent, device="cpu") -> dict:
    """Train the arm's DQN for ``budget`` episodes and evaluate it; a CNN learns on
    ``device``, an MLP on the CPU (SB3 runs small MLPs faster there than on a GPU)."""
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes
    from stable_baselines3.common.logger import Logger

    torch.set_num_threads(1)
    env = make_env(cell, protocol)
    settings = dict(protocol.dqn)
    episodes = _TrainingEpisodes(cell.budget, say)
    callbacks = [StopTrainingOnMaxEpisodes(max_episodes=cell.budget, verbose=0), episodes]
    if cell.agent == "dqn-cnn":
        callbacks.append(_EpsilonOverEpisodes(cell.budget))
        policy = "CnnPolicy"
    else:
        policy, device = "MlpPolicy", "cpu"
    model = DQN(policy, env, seed=cell.seed, verbose=0, device=device, **settings)
    # SB3's default logger makes an empty SB3-<time> folder in the temp dir per learn() call
    model.set_logger(Logger(folder=None, output_formats=[]))
    limit = env.spec.max_episode_steps or 1000
    say(f"training {policy} DQN for {episodes_text(cell.budget)}")
    started = time.perf_counter()
    model.learn(total_timesteps=cell.budget * limit + 1, callback=CallbackList(callbacks))
    say(f"trained {model.num_timesteps} steps in {duration_text(time.perf_counter() - started)}; "
        f"evaluating {protocol.evaluation_episodes} episodes")
    result = evaluate(env, lambda o: int(model.predict(o, deterministic=True)[0]),
                       protocol.evaluation_episodes, say=say)
    result["train_steps"] = int(model.num_timesteps)
    if cell.agent == "dqn-cnn":
        result["exploration"] = EPISODE_EPSILON
    result["training"] = {"curve": episodes.curve, "curve_columns": [
        "episodes", "steps", "success since the last point",
        "mean episode steps since the last point"]}
    return result
