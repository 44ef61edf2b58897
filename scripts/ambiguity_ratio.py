"""Figures 6 and 7 in numbers: after one observation at x = -0.5, how much more the predicted
observations spread under a model trained on random start velocities than under one trained
from rest (the target set for it: at least 10 times the variance, 1.15 nats more entropy a
step).

For each model and each draw d, by the steps `testbed run ID --model RUN --from-expert
--explain --reset-option position=X --seed d` takes (its draws are its own, so the numbers
differ from the CLI's by draw noise): the preference from the demonstrator, the first
belief (the filter's, or Bayes' rule over the training starts with ``--first-belief bayes``),
one decision with the paper's K=30, D=3, N=100. The figure is the predicted-observation
variance (and entropy) averaged over the leaf policies' whole paths. Writes the rows as JSON.

    python scripts/ambiguity_ratio.py --random RUN_R --zero RUN_Z --first-belief bayes
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

import gymnasium as gym
import numpy as np
import torch

import tasks  # noqa: F401  (registers the ids)
from testbed.episodes import record_demonstration
from training.agent import (
    ActiveInferenceAgent,
    initial_states_from_dataset,
    preference_from_demonstration,
)
from training.plan_report import leaf_path_mean
from training.planner import PlannerConfig
from training.trainer import load_model

VARIANTS = {"random": "testbed/MountainCarRandomVelocity-v1", "zero": "testbed/MountainCar-v1"}


def first_decision_spread(env_id: str, run, first_belief: str, draws: int, position: float,
                          config: PlannerConfig) -> dict:
    """The predicted-observation variance and entropy of the first decision, per draw."""
    env = gym.make(env_id)
    model = load_model(run, env.observation_space, env.action_space)
    initial_states = None
    if first_belief == "bayes":
        data = json.loads((pathlib.Path(run) / "config.json").read_text())["data"]
        initial_states = initial_states_from_dataset(model, data)
    variances, entropies = [], []
    for draw in range(draws):
        observations, actions, _ = record_demonstration(gym.make(env_id),
                                                               seed=10_000 + draw)
        torch.manual_seed(draw)
        preference = preference_from_demonstration(model, observations, actions)
        agent = ActiveInferenceAgent(model, preference, env.action_space, config, seed=draw,
                                     initial_states=initial_states)
        observation, _ = env.reset(seed=draw, options={"position": position})
        agent.act(observation)
        variances.append(leaf_path_mean(agent.last_plan, "observation_variance"))
        entropies.append(leaf_path_mean(agent.last_plan, "entropy"))
    return {"env_id": env_id, "run": str(run), "variance": float(np.mean(variances)),
            "entropy": float(np.mean(entropies)), "variance_per_draw": variances}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--random", required=True, help="run folder of a random-velocity model")
    parser.add_argument("--zero", required=True, help="run folder of a zero-velocity model")
    parser.add_argument("--first-belief", choices=("filter", "bayes"), default="filter")
    parser.add_argument("--draws", type=int, default=5, help="seeds 0 .. draws-1")
    parser.add_argument("--position", type=float, default=-0.5)
    parser.add_argument("--K", type=int, default=30)
    parser.add_argument("--D", type=int, default=3)
    parser.add_argument("--N", type=int, default=100)
    parser.add_argument("--out", help="JSON file (default: printed only)")
    args = parser.parse_args(argv)
    for name in ("random", "zero"):
        if not (pathlib.Path(getattr(args, name)) / "config.json").is_file():
            parser.error(f"--{name} {getattr(args, name)} is not a run folder (no config.json)")
    if args.draws < 1:
        parser.error(f"--draws must be >= 1, got {args.draws}")
    config = PlannerConfig(horizon=args.K, depth=args.D, samples=args.N, rho=0.1)
    config.validate()
    rows = {name: first_decision_spread(VARIANTS[name], getattr(args, name), args.first_belief,
                                        args.draws, args.position, config)
            for name in ("random", "zero")}
    ratio = rows["random"]["variance"] / rows["zero"]["variance"]
    gap = rows["random"]["entropy"] - rows["zero"]["entropy"]
    result = {**rows, "first_belief": args.first_belief, "variance_ratio": ratio,
              "entropy_gap_nats": gap, "meets_target": ratio >= 10 and gap >= 0.5 * math.log(10)}
    for name in ("random", "zero"):
        print(f"{name:>6}: variance {rows[name]['variance']:.4g}, entropy "
              f"{rows[name]['entropy']:.3f} nats a step ({args.draws} draws, {rows[name]['run']})")
    print(f"ratio {ratio:.2f}, entropy gap {gap:.3f} nats (target: 10 and 1.151); first belief: "
          f"{args.first_belief}")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
