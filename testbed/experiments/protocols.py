"""The experiment as data: the tasks, the arms (active inference and DQN) with their settings,
the protocols (``smoke`` and ``paper``) and the cells of a grid.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym

import tasks  # noqa: F401  (registers the ids make_env makes)

TASKS = {"mountain-car": "testbed/MountainCar-v1", "racing": "testbed/RacingDiscrete-v0"}


@dataclasses.dataclass(frozen=True)
class ActiveInferenceArm:
    """How one active-inference agent is trained and plans: the paper's arm, or one with
    this project's departures (docs/planning.md, "Leaving the valley from rest")."""
    train_preset: str  # the model's training preset
    train_steps: int | None  # optimiser steps (a count, not minutes: cells are reproducible)
    planner: dict  # PlannerConfig fields: K, D, N, rho
    absorbing: int = 0  # TrainConfig.absorbing: steps a terminated episode is held at its end
    overshooting: int = 0  # TrainConfig.overshooting: open-loop horizon of the extra term
    risk_metric: str = "latent"  # or "whitened" over the cell's own training data
    #: an arm that plans differently with another arm's model: trained the same way, or the
    #: model (same budget and seed) that arm, or another planning with its models, kept
    model_of: str | None = None
    #: horizons to choose K among, per model, on ``selection_episodes`` starts apart from the
    #: evaluation's (most successes, then fewest steps, then the shorter); empty: the planner's
    horizons: tuple[int, ...] = ()
    #: ambiguity weights to choose rho among, with each of those horizons, the same way (a
    #: tie goes to the rho listed first); empty: the planner's
    rhos: tuple[float, ...] = ()
    selection_episodes: int = 8


@dataclasses.dataclass(frozen=True)
class Protocol:
    """What one preset runs; every SB3 setting the paper leaves open is stated here."""
    budgets: tuple[int, ...]
    agents: tuple[str, ...]
    evaluation_episodes: int
    max_steps: int | None  # episode cap for training and evaluation (None: the registered one)
    active_inference: dict[str, ActiveInferenceArm]  # agent name -> arm, for those in agents
    dqn: dict  # stable-baselines3 DQN settings


MOUNTAIN_CAR_DQN = {"learning_rate": 1e-3, "gamma": 0.99, "exploration_initial_eps": 0.3,
                    "exploration_final_eps": 0.3, "buffer_size": 100_000, "learning_starts": 1000,
                    "target_update_interval": 500, "train_freq": 4, "batch_size": 64,
                    "policy_kwargs": {"net_arch": [200, 200]}}


RACING_DQN = {"learning_rate": 1e-4, "gamma": 0.99, "buffer_size": 20_000, "learning_starts": 1000,
              "target_update_interval": 1000, "train_freq": 4, "batch_size": 32,
              "optimize_memory_usage": False}


MOUNTAIN_CAR_PLANNER = {"horizon": 30, "depth": 3, "samples": 100, "rho": 0.1}


PLUS_ARM = ActiveInferenceArm("cpu", 10_000, {**MOUNTAIN_CAR_PLANNER, "horizon": 15, "depth": 6},
                              absorbing=50, overshooting=30, risk_metric="whitened")


#: the mountain car's active-inference arms: the paper's; the absorbing goal, observation
#: overshooting and a whitened risk on a finer tree, which leave the valley from rest; the
#: same models planning 120 steps ahead instead of 90, which rescued three failing seeds of six
#: on four starts (results/protocol-1.md, "Why seeds fail"); the same models choosing
#: between the two horizons on their own starts, apart from the evaluation's; and choosing
#: the ambiguity's weight as well, the paper's rho or 1 (no one rho suits every model:
#: docs/experiment.md, "What the grid shows", 10,000 episodes)
MOUNTAIN_CAR_ARMS = {
    "active-inference": ActiveInferenceArm("cpu", 6000, MOUNTAIN_CAR_PLANNER),
    "active-inference-plus": PLUS_ARM,
    "active-inference-plus-long": dataclasses.replace(
        PLUS_ARM, planner={**PLUS_ARM.planner, "horizon": 20}, model_of="active-inference-plus"),
    "active-inference-plus-select": dataclasses.replace(
        PLUS_ARM, horizons=(15, 20), model_of="active-inference-plus"),
    "active-inference-plus-select-rho": dataclasses.replace(
        PLUS_ARM, horizons=(15, 20), rhos=(0.1, 1.0), model_of="active-inference-plus"),
}


MOUNTAIN_CAR_SMOKE_ARMS = {
    name: dataclasses.replace(arm, train_preset="debug", train_steps=None,
                              planner={"horizon": 4 if arm.model_of else 3, "depth": 2,
                                       "samples": 8, "rho": 0.1},
                              absorbing=min(arm.absorbing, 5),
                              overshooting=min(arm.overshooting, 3),
                              horizons=(3, 4) if arm.horizons else (), selection_episodes=1)
    for name, arm in MOUNTAIN_CAR_ARMS.items()}


RACING_ARMS = {"active-inference": ActiveInferenceArm(
    "cpu", 3000, {"horizon": 10, "depth": 2, "samples": 2, "rho": 1e-4})}


PROTOCOLS = {
    ("mountain-car", "paper"): Protocol(
        (10, 100, 1000, 10000), (*MOUNTAIN_CAR_ARMS, "dqn-state", "dqn-stack4"), 100, None,
        MOUNTAIN_CAR_ARMS, MOUNTAIN_CAR_DQN),
    ("mountain-car", "smoke"): Protocol(
        (1, 2), (*MOUNTAIN_CAR_SMOKE_ARMS, "dqn-state", "dqn-stack4"), 2, 60,
        MOUNTAIN_CAR_SMOKE_ARMS, {**MOUNTAIN_CAR_DQN, "learning_starts": 20, "buffer_size": 1000}),
    ("racing", "paper"): Protocol(
        (10, 100, 1000), ("active-inference", "dqn-cnn"), 100, None, RACING_ARMS, RACING_DQN),
    ("racing", "smoke"): Protocol(
        (1,), ("active-inference", "dqn-cnn"), 1, 20,
        {"active-inference": dataclasses.replace(
            RACING_ARMS["active-inference"], train_preset="debug", train_steps=None,
            planner={"horizon": 2, "depth": 1, "samples": 2, "rho": 1e-4})},
        {**RACING_DQN, "learning_starts": 5, "buffer_size": 200}),
}


@dataclasses.dataclass(frozen=True)
class Cell:
    task: str
    agent: str
    budget: int
    seed: int

    @property
    def name(self) -> str:
        return f"{self.agent}-{self.budget}ep-seed{self.seed}"


def env_kwargs(agent: str) -> dict:
    if agent == "dqn-state":
        return {"obs_mode": "state"}
    if agent == "dqn-cnn":
        return {"obs_mode": "pixels"}
    return {}


def make_env(cell: Cell, protocol: Protocol):
    env = gym.make(TASKS[cell.task], **env_kwargs(cell.agent),
                   **({"max_episode_steps": protocol.max_steps} if protocol.max_steps else {}))
    if cell.agent == "dqn-stack4":  # an MLP on one noisy position has no memory: stack four
        env = gym.wrappers.FlattenObservation(gym.wrappers.FrameStackObservation(env, 4))
    return env


def silent(line: str) -> None:
    """A phase report that goes nowhere (cells run without ``phases``)."""


def tree_key(horizon: int, rho: float) -> str:
    """How a planner the arms share but for K and rho is named, in logs and in the
    evaluations a kept model has (:func:`_known_evaluations`)."""
    return f"K={horizon} rho={rho:g}"


def chosen_tree(selection: dict | None, planner: dict) -> tuple[int, float]:
    """The K and rho a cell planned its evaluation with: those its selection (a stored
    ``horizon_selection``) chose, the planner's where it chose none."""
    selection = selection or {}
    return (selection.get("horizon", planner["horizon"]), selection.get("rho", planner["rho"]))


def cells_for(task: str, protocol: Protocol, seeds: int) -> list[Cell]:
    return [Cell(task, agent, budget, seed) for agent in protocol.agents
            for budget in protocol.budgets for seed in range(seeds)]
