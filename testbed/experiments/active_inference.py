"""The active-inference arms' cells: record the budget's episodes, train the arm's model, build
the preference from a demonstration, choose the tree (K and rho) on selection starts, evaluate.
"""

from __future__ import annotations

import json
import pathlib
import time

import gymnasium as gym
import numpy as np
import torch

import tasks  # noqa: F401  (registers the ids)
from testbed import datasets, generation
from testbed.episodes import record_demonstration
from testbed.experiments.evaluation import (
    EPISODE_DIGESTS,
    EVALUATION_SCORES,
    SELECTION_SEED,
    evaluate,
)
from testbed.experiments.kept_models import PREFERENCE, model_fingerprint, pack_model, unpack_model
from testbed.experiments.protocols import (
    TASKS,
    ActiveInferenceArm,
    Cell,
    Protocol,
    chosen_tree,
    env_kwargs,
    make_env,
    silent,
    tree_key,
)
from testbed.experiments.provenance import stack_differences
from testbed.experiments.wording import duration_text, episodes_text
from training import agent as agents
from training import evaluation, trainer
from training.planner import PlannerConfig


def run_active_inference(cell: Cell, protocol: Protocol, work: pathlib.Path,
                         reused: dict | None = None, say=silent, device="cpu") -> dict:
    """Record ``budget`` episodes (switching agent, or the demonstrator for racing), train,
    build the preference from a demonstration, act. ``reused``, a kept model trained the same
    way (:func:`kept_source_model`), replaces the recording and training. The model trains
    and the agent plans on ``device``; the preference is built on the CPU."""
    torch.set_num_threads(1)
    env = make_env(cell, protocol)
    arm = protocol.active_inference[cell.agent]
    folder = work / "model"
    if reused:
        say(f"planning with the model {reused['cell']} kept")
        unpack_model(reused["files"], folder)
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

    def acted_here(known: dict) -> dict:
        """Scores acted on this device type with this simulation stack: another's rounding
        may act otherwise (MuJoCo 4.1.0 and 4.2.0 do, on some starts)."""
        return {tree: scores for tree, scores in known.items()
                if scores.get("device", "cpu") == torch.device(device).type
                and not stack_differences(scores.get("stack", {}))}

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
        scores = {**{key: known[key] for key in (*EVALUATION_SCORES, EPISODE_DIGESTS)
                     if key in known},
                  "evaluation_from": {key: known[key] for key in ("cell", "commit", "stack")}}
    else:
        say(f"evaluating {protocol.evaluation_episodes} episodes (K={horizon}, "
            f"D={arm.planner['depth']}, N={arm.planner['samples']}, rho={rho:g})")
        scores = evaluate(env, agent.act, protocol.evaluation_episodes, say=say,
                           reset=agent.reset)
    result = {**scores,
              "training": training_summary(folder / trainer.METRICS),
              "imagined_demonstration": demonstration,
              **({"horizon_selection": selection} if selection else {})}
    if reused:  # the model is kept once, by its own cell (this one, re-evaluated)
        return {**result, "model_sha256": model_fingerprint(folder),  # what it planned with
                **({"model_from": reused["cell"]} if reused["cell"] != cell.name else {})}
    return {**result, "model_files": pack_model(folder)}


def _choose_tree(env, planning_with, arm: ActiveInferenceArm, say=silent,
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
        + f" on {episodes_text(arm.selection_episodes)} apart from the evaluation's")
    scores, copied = {}, {}
    for tree in trees:
        if tree_key(*tree) in known:
            origin = known[tree_key(*tree)]
            scores[tree] = {key: origin[key] for key in (*EVALUATION_SCORES, EPISODE_DIGESTS)
                            if key in origin}
            copied[tree] = {key: origin[key] for key in ("cell", "commit", "stack")}
            say(f"{named(tree)}: {origin['cell']} acted these starts with this model so")
            continue
        agent = planning_with(*tree)
        scores[tree] = evaluate(env, agent.act, arm.selection_episodes,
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


def _train_cell_model(cell: Cell, protocol: Protocol, work: pathlib.Path,
                      folder: pathlib.Path, say, device="cpu") -> None:
    """Record the cell's ``budget`` episodes under ``work/data`` and train its arm's model
    into ``folder``."""
    arm = protocol.active_inference[cell.agent]
    data = work / "data"
    policy = "expert" if cell.task == "racing" else "switching"
    say(f"recording {episodes_text(cell.budget)} of the {policy} policy")
    generation.generate(data, datasets.GenerationRequest(
        TASKS[cell.task], cell.budget, policy, cell.seed, max_steps=protocol.max_steps),
        workers=1)
    space = datasets.open_dataset(data).observation_space
    model_config, train_config = cell_training(arm, space)
    train_config.seed = cell.seed
    say(f"training the model for {train_config.steps} steps")
    started = time.perf_counter()
    trainer.train(data, folder, model_config, train_config, cache_root=work / "cache",
                  device=device)
    say(f"trained in {duration_text(time.perf_counter() - started)}")


def _demonstration(cell: Cell, env) -> tuple[np.ndarray, np.ndarray]:
    """The scripted demonstration of the cell's seed that its preference comes from: for
    racing (a preference of its first frame) in the cell's env; otherwise to the id's own step
    limit, not the protocol's cap, and it must reach the goal its end is taken as."""
    seed = cell.seed + 10_000
    if cell.task == "racing":
        return record_demonstration(env, seed=seed)[:2]
    uncapped = gym.make(TASKS[cell.task], **env_kwargs(cell.agent))
    try:
        observations, actions, info = record_demonstration(uncapped, seed=seed)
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
    kind = "first" if cell.task == "racing" else "end"
    preference = agents.preference_from_demonstration(model, observations, actions, kind=kind)
    metric = (agents.whitening_from_dataset(model, data) if arm.risk_metric == "whitened"
              else None)
    agents.save_preference(path, preference, metric, env_id=TASKS[cell.task], kind=kind,
                           demonstration_steps=len(actions))
    return preference, metric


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


def cell_training(arm: ActiveInferenceArm, space):
    """The model and training configuration an arm's cells train with (seed aside)."""
    model_config, train_config = trainer.preset(arm.train_preset, space)
    if arm.train_steps:
        train_config.steps = arm.train_steps
    train_config.absorbing, train_config.overshooting = arm.absorbing, arm.overshooting
    return model_config, train_config
