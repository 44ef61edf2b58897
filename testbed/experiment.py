"""``testbed experiment sample-efficiency``: active inference against DQN (paper, figure 8).

Every (agent, budget in episodes, seed) cell is one job, run on a local process pool or
on Ray. A finished cell is written atomically to ``OUT/cells/<cell>.json``, so a killed
experiment resumes where it stopped. ``results.csv``, ``results.json`` (mean and spread
per agent and budget) and ``figure.png`` are rebuilt from the cells at the end.

Part of the command-line layer: it composes tasks, datasets and training.
"""

from __future__ import annotations

import base64
import contextlib
import csv
import dataclasses
import functools
import hashlib
import io
import json
import multiprocessing
import os
import pathlib
import signal
import statistics
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed

import gymnasium as gym
import numpy as np

from testbed import atomic, ray_jobs
from testbed.faults import fault_point
from testbed.rollouts import ActionFingerprint
from training.devices import check_device_name, describe_device, resolve_device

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


def _env_kwargs(agent: str) -> dict:
    if agent == "dqn-state":
        return {"obs_mode": "state"}
    if agent == "dqn-cnn":
        return {"obs_mode": "pixels"}
    return {}


def _make_env(cell: Cell, protocol: Protocol):
    env = gym.make(TASKS[cell.task], **_env_kwargs(cell.agent),
                   **({"max_episode_steps": protocol.max_steps} if protocol.max_steps else {}))
    if cell.agent == "dqn-stack4":  # an MLP on one noisy position has no memory: stack four
        env = gym.wrappers.FlattenObservation(gym.wrappers.FrameStackObservation(env, 4))
    return env


def _silent(line: str) -> None:
    """A phase report that goes nowhere (cells run without ``phases``)."""


EVALUATION_SEED = 1_000_000  # episode i of every evaluation resets with seed EVALUATION_SEED + i
SELECTION_SEED = 2_000_000  # and episode i of choosing a horizon with SELECTION_SEED + i
#: stored in every cell. 2: the agent is reset before every episode. 1 (cells without the
#: field, before 2026-12-18): an active-inference agent carried its belief and last action
#: from the end of one episode into the start of the next (DQN cells were unaffected)
EVALUATION_PROTOCOL = 2
EVALUATION_SCORES = ("success_rate", "mean_return", "mean_steps", "actions_sha256")


def _evaluate(env, act, episodes: int, base_seed: int = EVALUATION_SEED,
              say=_silent, reset=None) -> dict:
    """The shared protocol: ``episodes`` episodes on fixed seeds, deterministic actions;
    ``reset`` (an agent's, if it keeps a belief) runs before each episode's first action.
    ``say`` (a callable, optional) hears how far it is every tenth of the episodes.
    ``actions_sha256`` fingerprints every action taken: a rerun acted the same if it matches."""
    successes, returns, steps = [], [], []
    taken = ActionFingerprint()
    started, every = time.perf_counter(), max(1, episodes // 10)
    for index in range(episodes):
        observation, _ = env.reset(seed=base_seed + index)
        if reset is not None:
            reset()
        total, count = 0.0, 0
        while True:
            action = act(observation)
            taken.add(action)
            observation, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            count += 1
            if terminated or truncated:
                break
        successes.append(bool(info.get("success", terminated)))
        returns.append(total)
        steps.append(count)
        if (index + 1) % every == 0 and index + 1 < episodes:
            say(_evaluation_progress(index + 1, episodes, np.mean(successes),
                                     time.perf_counter() - started))
    return {"success_rate": float(np.mean(successes)), "mean_return": float(np.mean(returns)),
            "mean_steps": float(np.mean(steps)), "actions_sha256": taken.hexdigest()}


def _evaluation_progress(done: int, episodes: int, success: float, seconds: float) -> str:
    each = seconds / done
    return (f"evaluated {done} of {episodes} episodes, success {success:.2f} so far, "
            f"{each:.1f} s an episode, about {_duration(each * (episodes - done))} left")


def _episodes(count: int) -> str:
    return _counted(count, "episode")


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"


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
                        f"{_episodes(every)}, about {_duration(left)} left")

        return Callback()


def run_dqn(cell: Cell, protocol: Protocol, say=_silent, device="cpu") -> dict:
    """Train the arm's DQN for ``budget`` episodes and evaluate it; a CNN learns on
    ``device``, an MLP on the CPU (SB3 runs small MLPs faster there than on a GPU)."""
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import CallbackList, StopTrainingOnMaxEpisodes
    from stable_baselines3.common.logger import Logger

    torch.set_num_threads(1)
    env = _make_env(cell, protocol)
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
    say(f"training {policy} DQN for {_episodes(cell.budget)}")
    started = time.perf_counter()
    model.learn(total_timesteps=cell.budget * limit + 1, callback=CallbackList(callbacks))
    say(f"trained {model.num_timesteps} steps in {_duration(time.perf_counter() - started)}; "
        f"evaluating {protocol.evaluation_episodes} episodes")
    result = _evaluate(env, lambda o: int(model.predict(o, deterministic=True)[0]),
                       protocol.evaluation_episodes, say=say)
    result["train_steps"] = int(model.num_timesteps)
    if cell.agent == "dqn-cnn":
        result["exploration"] = EPISODE_EPSILON
    result["training"] = {"curve": episodes.curve, "curve_columns": [
        "episodes", "steps", "success since the last point",
        "mean episode steps since the last point"]}
    return result


def run_active_inference(cell: Cell, protocol: Protocol, work: pathlib.Path,
                         reused: dict | None = None, say=_silent, device="cpu") -> dict:
    """Record ``budget`` episodes (switching agent, or the demonstrator for racing), train,
    build the preference from a demonstration, act. ``reused``, a kept model trained the same
    way (:func:`kept_source_model`), replaces the recording and training. The model trains
    and the agent plans on ``device``; the preference is built on the CPU."""
    import torch

    import tasks  # noqa: F401  (registers the ids)
    from training import agent as agents
    from training import evaluation, trainer
    from training.planner import PlannerConfig

    torch.set_num_threads(1)
    env = _make_env(cell, protocol)
    arm = protocol.active_inference[cell.agent]
    folder = work / "model"
    if reused:
        say(f"planning with the model {reused['cell']} kept")
        _unpack_model(reused["files"], folder)
    else:
        _train_cell_model(cell, protocol, work, folder, say, device)
    model = trainer.load_model(folder, env.observation_space, env.action_space)
    observations, actions = _demonstration(cell, env)
    if reused:  # the preference and whitening the model's own cell built
        preference = agents.load_preference(folder / PREFERENCE, model.state_dim)
        metric = agents.load_risk_metric(folder / PREFERENCE, model.risk_size)
    else:
        preference, metric = _build_preference(cell, arm, model, observations, actions,
                                               work / "data", folder / PREFERENCE)
    # a fresh agent each time: its draws do not depend on what ran before
    def planning_with(horizon: int, rho: float):
        return agents.ActiveInferenceAgent(
            model, preference, env.action_space,
            PlannerConfig(**{**arm.planner, "horizon": horizon, "rho": rho}), seed=cell.seed,
            metric=metric, device=device)

    def acted_here(known: dict) -> dict:  # another device type's rounding may act otherwise
        return {tree: scores for tree, scores in known.items()
                if scores.get("device", "cpu") == torch.device(device).type}

    selection = (_choose_tree(env, planning_with, arm, say,
                              acted_here((reused or {}).get("selections", {})))
                 if arm.horizons or arm.rhos else None)
    horizon, rho = chosen_tree(selection, arm.planner)
    agent = planning_with(horizon, rho)
    demonstration = evaluation.imagined_episode(model, observations, actions, seed=cell.seed)
    known = acted_here((reused or {}).get("evaluations", {})).get(tree_key(horizon, rho))
    if known:
        say(f"{tree_key(horizon, rho)}: {known['cell']} evaluated this model so (same "
            "preference, starts and agent seed), so its scores are this cell's")
        scores = {**{key: known[key] for key in EVALUATION_SCORES},
                  "evaluation_from": {key: known[key] for key in ("cell", "commit")}}
    else:
        say(f"evaluating {protocol.evaluation_episodes} episodes (K={horizon}, "
            f"D={arm.planner['depth']}, N={arm.planner['samples']}, rho={rho:g})")
        scores = _evaluate(env, agent.act, protocol.evaluation_episodes, say=say,
                           reset=agent.reset)
    result = {**scores,
              "training": training_summary(folder / trainer.METRICS),
              "imagined_demonstration": demonstration,
              **({"horizon_selection": selection} if selection else {})}
    if reused:  # the model is kept once, by its own cell (this one, re-evaluated)
        return {**result, "model_sha256": model_fingerprint(folder),  # what it planned with
                **({"model_from": reused["cell"]} if reused["cell"] != cell.name else {})}
    return {**result, "model_files": _pack_model(folder)}


def tree_key(horizon: int, rho: float) -> str:
    """How a planner the arms share but for K and rho is named, in logs and in the
    evaluations a kept model has (:func:`_known_evaluations`)."""
    return f"K={horizon} rho={rho:g}"


def chosen_tree(selection: dict | None, planner: dict) -> tuple[int, float]:
    """The K and rho a cell planned its evaluation with: those its selection (a stored
    ``horizon_selection``) chose, the planner's where it chose none."""
    selection = selection or {}
    return (selection.get("horizon", planner["horizon"]), selection.get("rho", planner["rho"]))


def _choose_tree(env, planning_with, arm: ActiveInferenceArm, say=_silent,
                 known: dict | None = None) -> dict:
    """Each K of ``arm.horizons`` with each rho of ``arm.rhos`` (the planner's, where the arm
    lists none) acting on ``arm.selection_episodes`` starts of their own (seeds from
    SELECTION_SEED, apart from the evaluation's); the chosen tree has the most successes,
    then the fewest steps, then the shorter horizon, then the rho listed first. A tree in
    ``known`` (:func:`_known_selections`) is not acted again: its scores are copied and their
    origin kept under ``scores_from``. Returns the scores (by K alone for an arm that chooses
    only K, as such cells were first stored) and the choice (with ``rho`` for an arm that
    chooses it)."""
    horizons, rhos = arm.horizons or (arm.planner["horizon"],), arm.rhos or (arm.planner["rho"],)
    trees = [(horizon, rho) for horizon in horizons for rho in rhos]
    known = known or {}

    def named(tree):  # by K alone where the arm chooses only K
        return tree_key(*tree) if arm.rhos else f"K={tree[0]}"

    say(f"choosing K among {', '.join(map(str, horizons))}"
        + (f" and rho among {', '.join(f'{rho:g}' for rho in rhos)}" if arm.rhos else "")
        + f" on {_episodes(arm.selection_episodes)} apart from the evaluation's")
    scores, copied = {}, {}
    for tree in trees:
        if tree_key(*tree) in known:
            origin = known[tree_key(*tree)]
            scores[tree] = {key: origin[key] for key in EVALUATION_SCORES}
            copied[tree] = {key: origin[key] for key in ("cell", "commit")}
            say(f"{named(tree)}: {origin['cell']} acted these starts with this model so")
            continue
        agent = planning_with(*tree)
        scores[tree] = _evaluate(env, agent.act, arm.selection_episodes,
                                 base_seed=SELECTION_SEED, reset=agent.reset)
    chosen = min(trees, key=lambda tree: (-scores[tree]["success_rate"],
                                          scores[tree]["mean_steps"], tree[0],
                                          rhos.index(tree[1])))
    say("; ".join(f"{named(tree)}: success {score['success_rate']:.2f} in "
                  f"{score['mean_steps']:.0f} steps" for tree, score in scores.items())
        + f"; planning with {named(chosen)}")

    def stored_name(tree):
        return tree_key(*tree) if arm.rhos else str(tree[0])

    return {"horizon": chosen[0], **({"rho": chosen[1]} if arm.rhos else {}),
            "episodes": arm.selection_episodes, "seed": SELECTION_SEED,
            "scores": {stored_name(tree): score for tree, score in scores.items()},
            **({"scores_from": {stored_name(tree): origin for tree, origin in copied.items()}}
               if copied else {})}


def _pack_model(folder: pathlib.Path) -> dict:
    """A model folder's kept files as name -> base64, a form that travels to any worker."""
    return {name: base64.b64encode((folder / name).read_bytes()).decode()
            for name in KEPT_MODEL_FILES}


def _unpack_model(files: dict, folder: pathlib.Path) -> None:
    """Write a kept model's files (name -> base64, as :func:`kept_source_model` gives them)."""
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(base64.b64decode(data))


def _train_cell_model(cell: Cell, protocol: Protocol, work: pathlib.Path,
                      folder: pathlib.Path, say, device="cpu") -> None:
    """Record the cell's ``budget`` episodes under ``work/data`` and train its arm's model
    into ``folder``."""
    import minari

    from testbed import datasets
    from training import trainer

    arm = protocol.active_inference[cell.agent]
    data = work / "data"
    policy = "expert" if cell.task == "racing" else "switching"
    say(f"recording {_episodes(cell.budget)} of the {policy} policy")
    datasets.generate(data, datasets.GenerationRequest(
        TASKS[cell.task], cell.budget, policy, cell.seed, max_steps=protocol.max_steps),
        workers=1)
    space = minari.MinariDataset(data).observation_space
    model_config, train_config = cell_training(arm, space)
    train_config.seed = cell.seed
    say(f"training the model for {train_config.steps} steps")
    started = time.perf_counter()
    trainer.train(data, folder, model_config, train_config, cache_root=work / "cache",
                  device=device)
    say(f"trained in {_duration(time.perf_counter() - started)}")


def _demonstration(cell: Cell, env) -> tuple[np.ndarray, np.ndarray]:
    """The scripted demonstration of the cell's seed that its preference comes from: for
    racing (a preference of its first frame) in the cell's env; otherwise to the id's own step
    limit, not the protocol's cap, and it must reach the goal its end is taken as."""
    import tasks

    seed = cell.seed + 10_000
    if cell.task == "racing":
        return tasks.record_demonstration(env, seed=seed)[:2]
    uncapped = gym.make(TASKS[cell.task], **_env_kwargs(cell.agent))
    try:
        observations, actions, info = tasks.record_demonstration(uncapped, seed=seed)
    finally:
        uncapped.close()
    if not info.get("success"):
        raise RuntimeError(f"the demonstration of {cell.name} (seed {seed}) ended after "
                           f"{len(actions)} steps short of the goal; its end is no preference")
    return observations, actions


def _build_preference(cell: Cell, arm: ActiveInferenceArm, model, observations, actions,
                      data: pathlib.Path, path: pathlib.Path):
    """The arm's preference from the demonstration (its first state for racing, its end
    otherwise) and risk metric, saved at ``path`` beside the model; returns both."""
    from training import agent as agents

    kind = "first" if cell.task == "racing" else "end"
    preference = agents.preference_from_demonstration(model, observations, actions, kind=kind)
    metric = (agents.whitening_from_dataset(model, data) if arm.risk_metric == "whitened"
              else None)
    agents.save_preference(path, preference, metric, env_id=TASKS[cell.task], kind=kind,
                           demonstration_steps=len(actions))
    return preference, metric


PREFERENCE = "preference.json"
#: what a cell keeps of its model under OUT/models/<cell>: enough for ``testbed run`` to act
#: with it again (the preference holds the whitening), and its training log
KEPT_MODEL_FILES = ("checkpoint.pt", "config.json", PREFERENCE, "metrics.jsonl")


def training_summary(metrics_path: pathlib.Path, points: int = 20) -> dict:
    """How a cell's model trained, from the trainer's metrics log, so that a failing seed
    can be read without training it again: the loss and gradient norm at ``points`` logged
    steps evenly spread (the last included), the lowest loss and where it was."""
    logged = [json.loads(line) for line in pathlib.Path(metrics_path).read_text().splitlines()]
    if not logged:
        raise ValueError(f"{metrics_path} logs no training step")
    every = max(1, len(logged) // points)
    curve = logged[len(logged) - 1::-every][::-1]  # counted back from the last step
    lowest = min(logged, key=lambda m: m["loss"])
    norms = sorted(m["grad_norm"] for m in logged)
    return {"steps": logged[-1]["step"], "final_loss": logged[-1]["loss"],
            "lowest_loss": lowest["loss"], "lowest_loss_step": lowest["step"],
            "grad_norm_median": norms[len(norms) // 2], "grad_norm_max": norms[-1],
            "curve": [[m["step"], round(m["loss"], 3), round(m["grad_norm"], 3)]
                      for m in curve]}


@contextlib.contextmanager
def _sigterm_unwinds():
    """Turn SIGTERM (``kill``, a scheduler stopping the job) into ``SystemExit`` while a cell
    runs, so its work folder (a racing dataset of 1,000 episodes is ~12 GB) is removed."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread may set handlers; a thread's cell relies on its caller
        return

    def unwind(signum, frame):
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut the cleanup
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, unwind)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


SOURCE_FOLDERS = ("testbed", "tasks", "training", "viz", "assets", "pyproject.toml")


@functools.cache
def provenance() -> dict:
    """What produced a cell: package versions, the source commit (when run from a git
    checkout, and whether it had uncommitted changes) and the machine."""
    import platform

    import mujoco
    import torch

    import testbed

    versions = {"aif_testbed": testbed.__version__, "mujoco": mujoco.__version__,
                "torch": torch.__version__, "gymnasium": gym.__version__,
                "python": platform.python_version()}
    with contextlib.suppress(ImportError):
        import stable_baselines3

        versions["stable_baselines3"] = stable_baselines3.__version__
    return {**versions, **_checkout_state(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}"}


CHECKOUT = pathlib.Path(__file__).resolve().parent.parent  # where the imported code lives


def _checkout_state(source: pathlib.Path = CHECKOUT) -> dict:
    """The ``source`` checkout's HEAD and whether its code has uncommitted changes (both None
    for an installed package)."""
    import subprocess

    try:
        commit = subprocess.run(["git", "-C", str(source), "rev-parse", "HEAD"],
                                capture_output=True, text=True, check=True).stdout.strip()
        dirty = bool(subprocess.run(  # in the code only: results change as cells finish
            ["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no", "--",
             *SOURCE_FOLDERS], capture_output=True, text=True, check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = None, None
    return {"commit": commit, "uncommitted_changes": dirty}


def cell_provenance() -> dict:
    """:func:`provenance`, the code this process imported, and where the checkout stands now
    if it has moved on since: a cell reads its scenes (MJCF) from disk when it starts, and a
    long experiment's workers outlive commits."""
    made_by = provenance()
    now = _checkout_state()
    if any(made_by[key] != value for key, value in now.items()):
        return {**made_by, "checkout_at_cell_start": now}
    return made_by


def compute_cell(cell: Cell, protocol: Protocol, reused: dict | None = None,
                 phases: bool = False, device: str = "auto") -> dict:
    """Run one cell (with ``reused``, :func:`kept_source_model`'s files); returns its result
    (the cell's fields, its scores, where it ran, its wall time). ``phases``: print each
    phase and the evaluation's progress, timed and named by the cell (a log of hour-long
    cells shows where each one is, from a pool or Ray worker as well). ``device``, a
    :mod:`training.devices` name, is resolved where the cell runs."""
    started, made_by = time.perf_counter(), cell_provenance()
    say = functools.partial(_print_phase, cell) if phases else _silent
    device = resolve_device(device)
    with _sigterm_unwinds():
        if cell.agent in protocol.active_inference:
            with tempfile.TemporaryDirectory(prefix="aif-cell-") as work:
                result = run_active_inference(cell, protocol, pathlib.Path(work), reused, say,
                                              device)
        else:
            result = run_dqn(cell, protocol, say, device)
    ran_on = describe_device(device if _uses_device(cell, protocol) else "cpu")
    return {**dataclasses.asdict(cell), **result, "evaluation_protocol": EVALUATION_PROTOCOL,
            "device": ran_on, "wall_seconds": round(time.perf_counter() - started, 1),
            "provenance": made_by}


def _uses_device(cell: Cell, protocol: Protocol) -> bool:
    """Whether the cell computes on ``--device``: an active-inference cell or a CNN DQN (an
    MLP DQN learns on the CPU)."""
    return cell.agent in protocol.active_inference or cell.agent == "dqn-cnn"


def _print_phase(cell: Cell, text: str) -> None:
    """One whole line in one write: workers share the stdout, and ``print`` writes the line
    and its newline apart, so another worker's line could land between them."""
    sys.stdout.write(f"{time.strftime('%H:%M:%S')} {cell.name}: {text}\n")
    sys.stdout.flush()


def _cell_path(out: pathlib.Path, cell: Cell) -> pathlib.Path:
    return out / "cells" / f"{cell.name}.json"


def _cell_of(result: dict) -> Cell:
    return Cell(result["task"], result["agent"], result["budget"], result["seed"])


def _model_folder(out: pathlib.Path, cell: Cell) -> pathlib.Path:
    return out / "models" / cell.name


def evaluated_before_resets(result: dict) -> bool:
    """An active-inference cell of evaluation protocol 1, whose agent carried its belief
    from one episode into the next: the tables leave it out and a run evaluates it again."""
    return (result["agent"].startswith("active-inference")
            and result.get("evaluation_protocol", 1) < EVALUATION_PROTOCOL)


def explored_by_timesteps(result: dict) -> bool:
    """A ``dqn-cnn`` cell from before :data:`EPISODE_EPSILON`, whose epsilon fell to 0.05 over
    SB3's first 10% of timesteps: the tables leave it out and a run trains it again."""
    return result["agent"] == "dqn-cnn" and result.get("exploration") != EPISODE_EPSILON


def superseded(result: dict) -> str | None:
    """Why a stored cell is left out of the tables and run again, or None: it was evaluated
    before the agent was reset between episodes, or it explored by SB3's timestep schedule."""
    if evaluated_before_resets(result):
        return "evaluated before the agent was reset between episodes (its belief carried over)"
    if explored_by_timesteps(result):
        return ("explored by SB3's timestep schedule (epsilon 0.05 after 10% of the step limit), "
                "not linearly over its episodes")
    return None


def read_stored(path: pathlib.Path) -> dict:
    """A stored cell or manifest. One that is not a JSON object was damaged after it was
    written (writes are atomic): refused, named, with what to do, before any cell runs."""
    try:
        stored = json.loads(pathlib.Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        problem = str(error)
    else:
        if isinstance(stored, dict):
            return stored
        problem = f"a JSON {type(stored).__name__}"
    raise ValueError(f"{path} is damaged ({problem}), not a JSON object as the experiment "
                     "wrote it; restore it (git checkout, a backup) or delete it so that the "
                     "next run computes it again")


def _stored(out: pathlib.Path, cell: Cell) -> dict | None:
    path = _cell_path(out, cell)
    return read_stored(path) if path.is_file() else None


def _is_done(out: pathlib.Path, cell: Cell) -> bool:
    stored = _stored(out, cell)
    return stored is not None and not superseded(stored)


def _is_kept(folder: pathlib.Path) -> bool:
    return all((folder / name).is_file() for name in KEPT_MODEL_FILES)


def _source_folder(out: pathlib.Path, cell: Cell, protocol: Protocol) -> pathlib.Path | None:
    """The kept model folder that ``cell`` plans with instead of training: the one it planned
    with before, if it is to be evaluated again (:func:`evaluated_before_resets`); else, same
    budget and seed, that of the arm ``cell``'s arm plans with (``model_of``) or of another
    arm planning with that arm's models, which trained its own because none was kept then
    (so a source arm's cell that kept none finds the model such an arm trained the same
    way); or None: no such arm, or none kept yet."""
    stored = _stored(out, cell)
    if stored and evaluated_before_resets(stored) and "model" in stored \
            and _is_kept(out / stored["model"]):
        return out / stored["model"]
    arm = protocol.active_inference.get(cell.agent)
    if arm is None:
        return None
    source_arm = arm.model_of or cell.agent
    trained_alike = [name for name, other in protocol.active_inference.items()
                     if other.model_of == source_arm and name != cell.agent]
    for name in (source_arm, *trained_alike):
        if not _trains_alike(arm, protocol.active_inference[name]):
            raise ValueError(f"{cell.agent} and {name} share models (model_of) but train "
                             "differently; make their training settings equal")
    for source in ([arm.model_of] if arm.model_of else []) + trained_alike:
        folder = _model_folder(out, Cell(cell.task, source, cell.budget, cell.seed))
        if _is_kept(folder):
            return folder
    return None


def _trains_alike(arm: ActiveInferenceArm, other: ActiveInferenceArm) -> bool:
    """Whether two arms train the same model: all but how they plan is equal."""
    planning = {"planner": {}, "model_of": None, "horizons": (), "rhos": (),
                "selection_episodes": 0}
    return dataclasses.replace(arm, **planning) == dataclasses.replace(other, **planning)


def kept_source_model(out: pathlib.Path, cell: Cell, protocol: Protocol) -> dict | None:
    """:func:`_source_folder`'s cell (``cell``) and files (``files``, name -> base64), which
    travel to any worker, with :func:`_known_evaluations` (``evaluations``) and
    :func:`_known_selections` (``selections``) of it."""
    folder = _source_folder(out, cell, protocol)
    if folder is None:
        return None
    return {"cell": folder.name, "files": _pack_model(folder),
            "evaluations": _known_evaluations(out, cell, protocol, folder),
            "selections": _known_selections(out, cell, protocol, folder)}


def model_fingerprint(folder: pathlib.Path) -> str:
    """SHA-256 of a kept model's weights (names and bytes, in order) and its preference file:
    what two cells planned with, whatever else the checkpoint records (paths, optimiser)."""
    from training.trainer import load_checkpoint

    weights = load_checkpoint(folder / "checkpoint.pt")["model"]
    digest = hashlib.sha256()
    for name in sorted(weights):
        digest.update(name.encode())
        digest.update(weights[name].detach().cpu().contiguous().numpy().tobytes())
    digest.update((folder / PREFERENCE).read_bytes())
    return digest.hexdigest()


def _planned_alike(out: pathlib.Path, cell: Cell, protocol: Protocol, folder: pathlib.Path):
    """The stored cells of other arms (with their arm) that planned with the model in
    ``folder`` under protocol 2, with a tree that is ``cell``'s arm's but for K and rho: at
    the same K and rho, starts and agent seed they take the same actions as ``cell`` would."""
    arm = protocol.active_inference[cell.agent]
    model, fingerprint = str(folder.relative_to(out)), model_fingerprint(folder)
    for name, other in sorted(protocol.active_inference.items()):
        stored = _stored(out, Cell(cell.task, name, cell.budget, cell.seed))
        if (name == cell.agent or stored is None or stored.get("model") != model
                # the folder retrained since (a cell stored before fingerprints lacks one)
                or stored.get("model_sha256", fingerprint) != fingerprint
                or evaluated_before_resets(stored)):
            continue
        free = {"horizon": None, "rho": None}
        if {**other.planner, **free} == {**arm.planner, **free}:
            yield other, stored


def _known_evaluations(out: pathlib.Path, cell: Cell, protocol: Protocol,
                       folder: pathlib.Path) -> dict:
    """:func:`tree_key` of K and rho -> the scores, name (``cell``), commit and device type
    (``device``; another's rounding can tip a close decision) of a stored evaluation that
    planned as ``cell`` would at that K and rho (:func:`_planned_alike`), so the cell need not
    act it again. Evaluations of protocol 1, or themselves copied, do not count."""
    known = {}
    for other, stored in _planned_alike(out, cell, protocol, folder):
        if "evaluation_from" in stored or not all(key in stored for key in EVALUATION_SCORES):
            continue
        horizon, rho = chosen_tree(stored.get("horizon_selection"), other.planner)
        known.setdefault(tree_key(horizon, rho), {
            **_origin(stored), **{key: stored[key] for key in EVALUATION_SCORES}})
    return known


def _known_selections(out: pathlib.Path, cell: Cell, protocol: Protocol,
                      folder: pathlib.Path) -> dict:
    """As :func:`_known_evaluations`, for the trees another arm's horizon selection acted on
    the same starts (episodes and seed) as ``cell``'s arm would; scores it copied do not
    count."""
    arm, known = protocol.active_inference[cell.agent], {}
    for other, stored in _planned_alike(out, cell, protocol, folder):
        selection = stored.get("horizon_selection") or {}
        if (selection.get("episodes"), selection.get("seed")) != (arm.selection_episodes,
                                                                  SELECTION_SEED):
            continue
        for key, score in selection.get("scores", {}).items():
            # an arm choosing only K names its scores by K alone, at its planner's rho
            tree = key if key.startswith("K=") else tree_key(int(key), other.planner["rho"])
            if key not in selection.get("scores_from", {}):
                known.setdefault(tree, {**_origin(stored), **score})
    return known


def _origin(stored: dict) -> dict:
    """Where copied scores come from: the stored cell's name, commit and device type."""
    return {"cell": _cell_of(stored).name, "commit": stored.get("provenance", {}).get("commit"),
            "device": stored.get("device", {}).get("type", "cpu")}  # before: all on the CPU


def replay_command(cell: Cell, protocol: Protocol, model: pathlib.Path,
                   horizon: int | None = None, device: str = "cpu",
                   rho: float | None = None) -> str:
    """The ``testbed run`` line that acts with a cell's kept model as the cell's evaluation
    did: its planner (with ``horizon`` and ``rho``, those the cell chose, if it chose), preference,
    episode seeds, agent seed and device type (floating point differs between devices), so
    it takes the same actions (``actions_sha256``). What it writes goes to
    ``runs/replay/<cell>``, not beside the kept model."""
    planner = {**protocol.active_inference[cell.agent].planner,
               **({"horizon": horizon} if horizon else {}), **({"rho": rho} if rho else {})}
    flags = {"K": "horizon", "D": "depth", "N": "samples", "rho": "rho"}
    tree = " ".join(f"--{flag} {planner[field]}" for flag, field in flags.items())
    limit = f" --max-steps {protocol.max_steps}" if protocol.max_steps else ""
    with contextlib.suppress(ValueError):  # a folder under the working one reads shorter
        model = model.relative_to(pathlib.Path.cwd())
    return (f"testbed run {TASKS[cell.task]} --model {model} --preference {model / PREFERENCE} "
            f"{tree} --episodes {protocol.evaluation_episodes} --seed {EVALUATION_SEED} "
            f"--agent-seed {cell.seed}{limit} --device {device} "
            f"--out runs/replay/{cell.name}")


def store_cell(result: dict, out: pathlib.Path, protocol: Protocol | None = None) -> dict:
    """Write a cell's result atomically under ``out/cells`` (an active-inference cell's model
    first, under ``out/models``, so that a stored cell always has it); returns it. A cell
    evaluated again keeps the scores it replaces (``evaluated_before_resets``), a DQN cell
    trained again those of its timestep schedule (``explored_by_timesteps``)."""
    cell = _cell_of(result)
    path = _cell_path(out, cell)
    kept = result.pop("model_files", None)
    selection = result.get("horizon_selection", {})
    folder = None
    if "model_from" in result:  # another cell's kept model, planning this cell's way
        folder = out / "models" / result["model_from"]
    elif kept:
        folder = _model_folder(out, cell)
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in kept.items():
            atomic.write_bytes(folder / name, base64.b64decode(data))
    elif _is_kept(_model_folder(out, cell)):  # its own kept model, evaluated again
        folder = _model_folder(out, cell)
    replaced = _stored(out, cell)
    for why in (evaluated_before_resets, explored_by_timesteps):
        if replaced and why(replaced):  # the superseded scores, under the reason's name
            result[why.__name__] = {
                key: replaced[key] for key in ("success_rate", "mean_return", "mean_steps",
                                               "horizon_selection", "wall_seconds")
                if key in replaced} | {"commit": replaced.get("provenance", {}).get("commit")}
    if folder is not None:
        result["model"] = str(folder.relative_to(out))
        # a cell planning with a kept model says which bytes it had, even if they changed since
        result["model_sha256"] = result.get("model_sha256") or model_fingerprint(folder)
        if protocol is not None:
            # cells before the device was recorded all planned on the CPU
            device = result.get("device", {}).get("type", "cpu")
            result["replay"] = replay_command(cell, protocol, folder, selection.get("horizon"),
                                              device, selection.get("rho"))
    atomic.write_text(path, json.dumps(result, indent=1))
    (out / "failures" / f"{path.stem}.txt").unlink(missing_ok=True)  # an earlier try's
    fault_point("experiment-cell")
    return result


def run_cell(cell: Cell, protocol: Protocol, out: pathlib.Path) -> dict:
    """Run one cell and store its result atomically; returns the result."""
    return store_cell(compute_cell(cell, protocol, kept_source_model(out, cell, protocol)),
                      out, protocol)


class CellsFailed(RuntimeError):
    """Some cells raised; the others were stored. Each traceback is in ``OUT/failures``."""


def _cell_job(cell, protocol, reused=None, phases=False, device="auto"):  # for the pool and Ray
    """The cell's result, or ``{"failed": traceback}``: one failing cell must not take down
    the cells running beside it on the pool or the cluster."""
    import tasks  # noqa: F401  (registers the ids in the worker)

    try:
        return compute_cell(cell, protocol, reused, phases, device)
    except Exception:
        return _failed(cell, traceback.format_exc())


def _failed(cell: Cell, reason: str) -> dict:
    return {**dataclasses.asdict(cell), "failed": reason}


def _worker_cell_job(cell, protocol, reused=None, phases=False, device="auto"):
    """:func:`_cell_job` in a pool or Ray worker, which exits once SIGTERM has unwound its
    cell (a pool worker would otherwise report the exit and go on to the next cell)."""
    try:
        return _cell_job(cell, protocol, reused, phases, device)
    except SystemExit as stop:
        os._exit(stop.code if isinstance(stop.code, int) else 1)


@contextlib.contextmanager
def _pool_results(todo: list[Cell], protocol: Protocol, workers: int, out: pathlib.Path,
                  phases: bool, device: str) -> Iterator[Iterator[dict]]:
    """The cells' results from a local process pool, as they finish. If the caller stops
    early (SIGTERM, an error), the workers are terminated, each unwinding its own cell.
    Workers are forked, or spawned where the cells use CUDA (a forked child cannot use CUDA
    once its parent has)."""
    sys.stdout.flush()  # forked workers would write a copy of what is still buffered
    sys.stderr.flush()
    start = "spawn" if resolve_device(device).type == "cuda" else "fork"
    jobs = [(c, kept_source_model(out, c, protocol)) for c in todo]  # before any worker starts
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(start))

    def results(futures):
        for future in as_completed(futures):
            try:
                yield future.result()
            except Exception:  # a worker that died (OOM killer, a crash) breaks the pool
                yield _failed(futures[future], traceback.format_exc())

    try:
        yield results({pool.submit(_worker_cell_job, c, protocol, reused, phases, device): c
                       for c, reused in jobs})
    except BaseException:
        processes = list((pool._processes or {}).values())  # shutdown() forgets them
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            process.terminate()
        for process in processes:
            process.join(timeout=60)
        raise
    pool.shutdown()


@contextlib.contextmanager
def _results(todo: list[Cell], protocol: Protocol, workers: int, ray_address: str | None,
             out: pathlib.Path, phases: bool = False,
             device: str = "auto") -> Iterator[Iterator[dict]]:
    """Every cell's result (or failure), from Ray, a process pool or this process. A cell
    whose arm plans with another arm's model gets that model if it is kept by then: when the
    cell is submitted (pool, Ray) or starts (this process). On Ray, ``cuda`` (or ``cuda:N``)
    gives each cell that computes on the device one GPU of the cluster, which the task sees
    as ``cuda``; Ray hides the GPUs from the other tasks, so they, and every cell under
    ``auto``, run on CPUs."""
    if ray_address is not None:  # results come back here, so nodes share no filesystem
        def on_gpu(cell):
            return device.startswith("cuda") and _uses_device(cell, protocol)

        jobs = [(c, protocol, kept_source_model(out, c, protocol), phases,
                 "cuda" if on_gpu(c) else "cpu" if device.startswith("cuda") else device)
                for c in todo]
        with contextlib.closing(ray_jobs.as_completed(
                ray_address, _worker_cell_job, jobs,
                on_error=lambda job, error: _failed(job[0], repr(error)),
                worker_output=phases, gpus=lambda job: 1 if on_gpu(job[0]) else 0)) as results:
            yield results
    elif workers > 1:
        with _pool_results(todo, protocol, workers, out, phases, device) as results:
            yield results
    else:
        yield (_cell_job(c, protocol, kept_source_model(out, c, protocol), phases, device)
               for c in todo)


def cells_for(task: str, protocol: Protocol, seeds: int) -> list[Cell]:
    return [Cell(task, agent, budget, seed) for agent in protocol.agents
            for budget in protocol.budgets for seed in range(seeds)]


def stored_seeds(out) -> int | None:
    """The seed count of the experiment in ``out`` (its experiment.json), or None."""
    manifest_path = pathlib.Path(out) / "experiment.json"
    if not manifest_path.is_file():
        return None
    seeds = read_stored(manifest_path).get("seeds")
    return seeds if isinstance(seeds, int) and seeds > 0 else None


def check_folder(out: pathlib.Path, task: str, preset: str) -> None:
    """Refuse a folder that holds another task's or preset's experiment, one on another env
    version, or cells made under settings the preset no longer has (their cells would not be
    comparable). A folder with no manifest passes."""
    manifest_path = pathlib.Path(out) / "experiment.json"
    if not manifest_path.is_file():
        return
    previous = read_stored(manifest_path)
    expected = {"task": task, "env_id": TASKS[task], "preset": preset}
    if {k: previous.get(k) for k in expected} != expected:
        raise ValueError(f"{out} holds a {previous.get('task')} {previous.get('preset')} "
                         f"experiment on {previous.get('env_id', 'an older env version')}, "
                         f"not {expected['env_id']} ({task} {preset} was asked); use "
                         f"--task {previous.get('task')} --preset {previous.get('preset')} or "
                         f"another --out")
    changed = changed_settings(previous, settings_record(task, PROTOCOLS[task, preset]),
                               stored_agents(pathlib.Path(out)))
    if changed:
        lines = "; ".join(f"{agent}: {', '.join(diffs)}" for agent, diffs in changed.items())
        raise ValueError(f"{out} holds cells made under other {task} {preset} settings than "
                         f"the code's ({lines}); delete those agents' cells (and their models) "
                         f"to compute them under the new settings, or use another --out")


def stored_agents(out: pathlib.Path) -> set[str]:
    """The agents with a stored cell in ``out``."""
    return {read_stored(path).get("agent") for path in (out / "cells").glob("*.json")}


def settings_record(task: str, protocol: Protocol) -> dict:
    """The settings a folder's cells are made under, as its manifest records them: the
    protocol, and what its names resolve to (each active-inference arm's model and training
    configuration, from its preset and overrides; the episode seeds of evaluation and
    selection), so that an edit to a preset is caught as well as an edit to the protocol."""
    import tasks  # noqa: F401  (registers the ids, for a caller that has not)

    with contextlib.closing(gym.make(TASKS[task])) as env:
        space = env.observation_space
    training = {}
    for name, arm in protocol.active_inference.items():
        model_config, train_config = cell_training(arm, space)
        training[name] = {"model": dataclasses.asdict(model_config),
                          "train": {k: v for k, v in dataclasses.asdict(train_config).items()
                                    if k != "seed"}}  # the cell's own
    resolved = {"training": training,
                "episode_seeds": {"evaluation": EVALUATION_SEED, "selection": SELECTION_SEED}}
    return json.loads(json.dumps({"protocol": dataclasses.asdict(protocol),
                                  "resolved": resolved}))  # tuples as lists, as stored


def cell_training(arm: ActiveInferenceArm, space):
    """The model and training configuration an arm's cells train with (seed aside)."""
    from training import trainer

    model_config, train_config = trainer.preset(arm.train_preset, space)
    if arm.train_steps:
        train_config.steps = arm.train_steps
    train_config.absorbing, train_config.overshooting = arm.absorbing, arm.overshooting
    return model_config, train_config


def agent_settings(record: dict, agent: str) -> dict:
    """The settings of a record (:func:`settings_record`, or a manifest) that ``agent``'s
    cells depend on."""
    protocol, resolved = record.get("protocol") or {}, record.get("resolved") or {}
    shared = {k: protocol.get(k) for k in ("evaluation_episodes", "max_steps")}
    if "episode_seeds" in resolved:
        shared["episode_seeds"] = resolved["episode_seeds"]
    arms = protocol.get("active_inference") or {}
    if agent not in arms:
        return {**shared, **(protocol.get("dqn") or {})}
    training = resolved.get("training", {}).get(agent)
    return {**shared, **arms[agent], **({"training": training} if training else {})}


def changed_settings(stored: dict, now: dict, agents) -> dict[str, list[str]]:
    """Agent -> ``"setting: stored -> now"`` for each setting of ``agents`` (those of the
    protocol ``now`` records) that ``stored`` holds with another value. A setting the stored
    record lacks is older than the record of it and passes (adding one keeps its old value
    as default)."""
    changed = {}
    known = (now.get("protocol") or {}).get("agents") or []
    for agent in sorted(a for a in agents if a in known):
        before, after = _flat(agent_settings(stored, agent)), _flat(agent_settings(now, agent))
        diffs = [f"{key}: {before[key]} -> {after.get(key)}" for key in sorted(before)
                 if key in after and before[key] != after[key]
                 or key not in after and before[key] is not None]
        if diffs:
            changed[agent] = diffs
    return changed


def _flat(settings: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def run(task: str, preset: str, seeds: int, out, workers: int = 1, ray_address=None,
        progress=print, agents: list[str] | None = None, budgets: list[int] | None = None,
        only_seeds: list[int] | None = None, phases: bool = False,
        device: str = "auto") -> list[dict]:
    """Run every missing cell (of ``agents``, ``budgets`` and ``only_seeds`` only, if given),
    then write the tables and the figure; returns all results. Two runs may share ``out``:
    cells are written atomically, the tables by one run at a time. ``phases``: each cell
    prints its phases (see :func:`compute_cell`). ``device`` (:mod:`training.devices`) is
    checked here, before any cell, unless the cells run on a Ray cluster (whose nodes may
    have GPUs this machine lacks; a local instance has this machine's)."""
    if (task, preset) not in PROTOCOLS:
        raise ValueError(f"no protocol for task {task!r} and preset {preset!r}; tasks are "
                         f"{sorted(TASKS)} and presets smoke, paper")
    protocol = PROTOCOLS[task, preset]
    unknown = set(agents or ()) - set(protocol.agents)
    if unknown:
        raise ValueError(f"unknown agents {sorted(unknown)}; {task} has {list(protocol.agents)}")
    unknown_budgets = set(budgets or ()) - set(protocol.budgets)
    if unknown_budgets:
        raise ValueError(f"unknown budgets {sorted(unknown_budgets)}; {task} {preset} has "
                         f"{list(protocol.budgets)}")
    unknown_seeds = set(only_seeds or ()) - set(range(seeds))
    if unknown_seeds:
        raise ValueError(f"unknown seeds {sorted(unknown_seeds)}; --seeds {seeds} has seeds "
                         f"{seed_ranges(range(seeds))} (raise --seeds for more)")
    check_device_name(device)
    if ray_address in (None, "local"):  # a local instance has this machine's devices
        resolve_device(device)
    out = pathlib.Path(out).resolve()  # Minari mishandles relative dataset paths
    (out / "cells").mkdir(parents=True, exist_ok=True)
    check_folder(out, task, preset)
    for path in sorted((out / "cells").glob("*.json")):
        read_stored(path)  # a damaged cell stops the run now, not at the first report
    # a run of fewer seeds is part of the grid: the folder keeps the largest it has held
    manifest = {"task": task, "env_id": TASKS[task], "preset": preset,
                "seeds": max(seeds, stored_seeds(out) or 0),
                **settings_record(task, protocol)}
    manifest_path = out / "experiment.json"
    atomic.write_text(manifest_path, json.dumps(manifest, indent=1))
    todo = [c for c in cells_for(task, protocol, seeds)
            if not _is_done(out, c)
            and (not agents or c.agent in agents) and (not budgets or c.budget in budgets)
            and (not only_seeds or c.seed in only_seeds)]
    # small budgets first (a partial grid is a whole low-budget column), and in a budget the
    # cells that only evaluate a kept model
    todo.sort(key=lambda c: (c.budget, _source_folder(out, c, protocol) is None, c.seed, c.agent))
    for cell in todo:  # a kept model that cannot be read stops the run now, not mid-grid
        folder = _source_folder(out, cell, protocol)
        if folder is not None:
            try:
                model_fingerprint(folder)
            except Exception as error:  # torch, zip and the checkpoint checks raise many kinds
                raise ValueError(f"{cell.name} would plan with the model kept in {folder}, which "
                                 f"cannot be read ({error}); restore it, or delete the folder to "
                                 "train it again") from error
    done = sum(_is_done(out, c) for c in cells_for(task, protocol, seeds))
    again = [_stored(out, c) for c in todo if _cell_path(out, c).is_file()]
    evaluated = sum(map(evaluated_before_resets, again))
    explored = sum(map(explored_by_timesteps, again))
    again_reasons = ([f"{evaluated} evaluated again, their agent reset before every episode "
                      f"this time"] if evaluated else []) \
        + ([f"{explored} DQN trained again, epsilon falling over its episodes this time"]
           if explored else [])
    progress(f"{cells(len(todo))} to run"
             + (f" ({'; '.join(again_reasons)})" if again_reasons else "")
             + f", {done} already done in {out / 'cells'}")
    failures = []
    try:
        with _sigterm_unwinds(), _results(todo, protocol, workers, ray_address, out,
                                          phases, device) as finished:
            for result in finished:
                name = _cell_of(result).name
                if "failed" in result:
                    failures.append(name)
                    (out / "failures").mkdir(exist_ok=True)
                    atomic.write_text(out / "failures" / f"{name}.txt", result["failed"])
                    progress(f"FAILED {name}: {result['failed'].strip().splitlines()[-1]}")
                    continue
                store_cell(result, out, protocol)
                progress(f"done {name}: success {result['success_rate']:.2f}")
                report(out, task)
    except ray_jobs.RayUnavailable as error:
        raise ValueError(str(error)) from error
    results = report(out, task)
    if failures:
        raise CellsFailed(f"{len(failures)} of {len(todo)} cells failed ({', '.join(failures)}); "
                          f"the others are stored. Tracebacks: {out / 'failures'}; rerun the "
                          f"same command to retry only the missing cells")
    return results


def cells(count: int) -> str:
    """``1 cell``, ``2 cells``."""
    return _counted(count, "cell")


def _counted(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"


def grid_progress(task: str, preset: str, seeds: int, results: list[dict]) -> str:
    """How much of the grid the finished cells are: ``69 of 160 cells (4 arms x 4 budgets x
    10 seeds)``."""
    protocol = PROTOCOLS[task, preset]
    grid = {c.name for c in cells_for(task, protocol, seeds)}
    done = sum(_cell_of(r).name in grid for r in results)
    return (f"{done} of {len(grid)} cells ({len(protocol.agents)} arms x "
            f"{len(protocol.budgets)} budgets x {seeds} seeds)")


def awaiting_rerun(out: pathlib.Path) -> dict[str, str]:
    """The stored cells left out of the tables until a run does them again, with why
    (:func:`superseded`)."""
    reasons = {p.stem: superseded(read_stored(p))
               for p in sorted((pathlib.Path(out) / "cells").glob("*.json"))}
    return {name: reason for name, reason in reasons.items() if reason}


def unretried_failures(out: pathlib.Path) -> list[str]:
    """The cells whose last try failed and that no later run has stored (their tracebacks
    are in ``out/failures``): missing, or stored only as the result a rerun was to replace."""
    def stored_since(name: str) -> bool:
        path = pathlib.Path(out) / "cells" / f"{name}.json"
        return path.is_file() and not superseded(read_stored(path))

    return sorted(p.stem for p in (pathlib.Path(out) / "failures").glob("*.txt")
                  if not stored_since(p.stem))


def outside_grid(out: pathlib.Path, task: str) -> list[str]:
    """The stored cells of an arm, budget or seed the folder's grid (its preset, as
    experiment.json records it, and seed count) does not have: an arm removed or renamed,
    a budget dropped. The tables leave them out."""
    manifest_path = pathlib.Path(out) / "experiment.json"
    manifest = read_stored(manifest_path) if manifest_path.is_file() else {}
    protocol = PROTOCOLS.get((task, manifest.get("preset")))
    if protocol is None:
        return []
    grid = {c.name for c in cells_for(task, protocol, manifest.get("seeds") or 0)}
    return sorted(path.stem for path in (pathlib.Path(out) / "cells").glob("*.json")
                  if path.stem not in grid)


def report(out: pathlib.Path, task: str) -> list[dict]:
    """Rebuild the tables and the figure from the finished cells (after each one), those to
    be run again (:func:`superseded`) or outside the grid (:func:`outside_grid`) left out;
    returns them."""
    with _one_report_at_a_time(out):
        left_out = set(outside_grid(out, task))
        stored = [read_stored(p) for p in sorted((out / "cells").glob("*.json"))
                  if p.stem not in left_out]
        results = [result for result in stored if not superseded(result)]
        write_tables(results, out)
        write_figure(results, out / "figure.png", task)
    return results


@contextlib.contextmanager
def _one_report_at_a_time(out: pathlib.Path) -> Iterator[None]:
    """Holds an exclusive lock on ``out/cells`` (released when the process dies): of two runs
    sharing ``out`` whose cells finish together, the one that writes the tables last has
    read every cell, the other's as well."""
    import fcntl

    folder = os.open(out / "cells", os.O_RDONLY)
    try:
        fcntl.flock(folder, fcntl.LOCK_EX)
        yield
    finally:
        os.close(folder)


def summarise(results: list[dict]) -> list[dict]:
    """Mean and spread over seeds per (agent, budget)."""
    groups: dict[tuple, list[dict]] = {}
    for result in results:
        groups.setdefault((result["agent"], result["budget"]), []).append(result)
    rows = []
    for (agent, budget), cell_results in sorted(groups.items()):
        success = [r["success_rate"] for r in cell_results]
        returns = [r["mean_return"] for r in cell_results]
        rows.append({"agent": agent, "budget": budget, "seeds": len(cell_results),
                     "success_mean": statistics.mean(success),
                     "success_std": statistics.pstdev(success),
                     "return_mean": statistics.mean(returns),
                     "return_std": statistics.pstdev(returns)})
    return rows


def seed_ranges(seeds: list[int]) -> str:
    """``0 to 4, 7`` for [0, 1, 2, 3, 4, 7]."""
    runs: list[list[int]] = []
    for seed in sorted(seeds):
        if runs and seed == runs[-1][-1] + 1:
            runs[-1].append(seed)
        else:
            runs.append([seed])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]} to {r[-1]}" for r in runs)


def markdown_table(results: list[dict]) -> str:
    """Every (agent, budget) that has cells: the seeds run, each seed's success rate, the
    means (the table of ``results/README.md``)."""
    groups: dict[tuple, dict[int, dict]] = {}
    for result in results:
        groups.setdefault((result["budget"], result["agent"]), {})[result["seed"]] = result
    lines = ["| agent | budget (episodes) | seeds run | success rate per seed | mean success "
             "| mean return |", "| --- | ---: | --- | --- | ---: | ---: |"]
    for (budget, agent), by_seed in sorted(groups.items()):
        cells = [by_seed[seed] for seed in sorted(by_seed)]
        per_seed = " ".join(f"{c['success_rate']:.2f}" for c in cells)
        lines.append(f"| {agent} | {budget:,} | {seed_ranges(list(by_seed))} | {per_seed} | "
                     f"{statistics.mean(c['success_rate'] for c in cells):.3f} | "
                     f"{statistics.mean(c['mean_return'] for c in cells):.1f} |")
    return "\n".join(lines)


def write_tables(results: list[dict], out: pathlib.Path) -> None:
    rows = summarise(results)
    table = io.StringIO()
    writer = csv.DictWriter(table, fieldnames=list(rows[0]) if rows else ["agent"])
    writer.writeheader()
    writer.writerows(rows)
    atomic.write_text(out / "results.csv", table.getvalue())
    atomic.write_text(out / "results.json",
                      json.dumps({"summary": rows, "cells": results}, indent=1))
    atomic.write_text(out / "results.md", markdown_table(results) + "\n")


def write_figure(results: list[dict], path: pathlib.Path, task: str) -> None:
    """Success rate (mountain car) or return (racing) against episodes, log axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    key = "success" if task == "mountain-car" else "return"
    figure, axis = plt.subplots(figsize=(7.5, 4), dpi=120)
    rows = summarise(results)
    most_seeds = max((r["seeds"] for r in rows), default=0)
    labels_at = {}  # budget -> values of the labels there: a label near one is stacked beside it
    means = [r[f"{key}_mean"] for r in rows]
    span = 1.0 if key == "success" or not means else max(float(np.ptp(means)), 1.0)
    near = 0.06 * span  # labels closer than this on the value axis would overlap
    agents = sorted({r["agent"] for r in rows})
    all_budgets = sorted({r["budget"] for r in rows})
    last_budget = max(all_budgets, default=0)
    for position, agent in enumerate(agents):
        mine = {r["budget"]: r for r in rows if r["agent"] == agent}
        # arms side by side at each budget (a few percent apart on the log axis), so that
        # equal scores and overlapping spreads stay readable as separate bars
        dodge = 10 ** (0.025 * (position - (len(agents) - 1) / 2))
        budgets = np.array(all_budgets) * dodge
        # a budget the arm has not run is NaN: its line breaks there rather than bridging it
        mean = np.array([mine[b][f"{key}_mean"] if b in mine else np.nan for b in all_budgets])
        spread = np.array([mine[b][f"{key}_std"] if b in mine else np.nan for b in all_budgets])
        low, high = mean - spread, mean + spread
        if key == "success":  # a rate's spread stops at 0 and 1, where seeds split 0 / 1
            low, high = np.clip(low, 0, 1), np.clip(high, 0, 1)
        bars = axis.errorbar(budgets, mean, yerr=[mean - low, high - mean], marker="o",
                             capsize=3, elinewidth=1, label=agent)
        colour = bars.lines[0].get_color()
        for budget, x, value in zip(all_budgets, budgets, mean, strict=True):
            row = mine.get(budget)
            if row is None or row["seeds"] >= most_seeds:  # a partial point says so
                continue
            labelled = labels_at.setdefault(budget, [])
            close = [other for other in labelled if abs(value - other) < near]
            labelled.append(value)
            # stacked a line apart from the first close label's point (not from its own,
            # which may lie a little below), upwards or, near the top, downwards
            anchor, stacked = (close[0] if close else value), len(close)
            rise = (-12 - 12 * stacked if key == "success" and anchor > 0.8
                    else 4 + 12 * stacked)  # 12 points a line: 8-point text and a gap
            # left of a point at the largest budget, or it runs out of the axes
            leftwards = budget == last_budget
            axis.annotate(f"{row['seeds']} seed{'s' * (row['seeds'] > 1)}",
                          (x, anchor), textcoords="offset points",
                          xytext=(-5 if leftwards else 5, rise),
                          ha="right" if leftwards else "left", fontsize=8, color=colour,
                          # over the lines that cross it, readable
                          bbox=dict(boxstyle="square,pad=0.1", facecolor="white",
                                    edgecolor="none", alpha=0.8))
    axis.set_xscale("log")
    axis.set_xticks(all_budgets, [f"{budget:,}" for budget in all_budgets])  # not 2x10^0
    axis.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    if key == "success":
        axis.set_ylim(-0.05, 1.05)
    axis.set_xlabel("training episodes")
    axis.set_ylabel("success rate" if key == "success" else "mean return")
    subtitle = f": mean \u00b1 std over {most_seeds} seeds unless marked" if rows else ""
    axis.set_title(f"sample efficiency, {task}{subtitle}", fontsize=10)
    if rows:  # beside the axes, not over them: with six arms no corner is free of points
        axis.legend(loc="upper left", bbox_to_anchor=(1.02, 1), fontsize=8, frameon=False)
    else:  # every cell failed or waits to be run again: say so, not an empty frame
        axis.text(0.5, 0.5, "no finished cells yet", transform=axis.transAxes, ha="center",
                  va="center", color="grey")
    figure.tight_layout()
    with atomic.replacing(path, suffix=".png") as temporary:
        figure.savefig(temporary, bbox_inches="tight")
    plt.close(figure)
