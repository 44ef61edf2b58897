"""The warehouse protocol (the paper's section 3.3): active inference at several horizons
against the random agent and the demonstrator, on the same layouts.

For each horizon H and each rho the agent plans with K=H, D=1 (the paper's "H = 10, 25 or
55" with three base policies; the paper gives no rho for this task), its preference the
spread of posterior states along a demonstration down an aisle centre. Every episode is
pushed once (the robot turned in place) so the recovery shows. Reported per agent, means
over episodes: |offset from the aisle centre| while in an aisle, the fraction of steps in an
aisle, the fraction of steps touching a rack, a box or a wall, the robot's contacts at the
last step, and |offset| in the 10 steps after the push and 40 to 50 steps after it. Writes
the rows as JSON.

    python scripts/evaluate_warehouse.py RUN --horizons 10,25,55 --samples 2 --rho 1e-4,1e3,1e6
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import gymnasium as gym
import numpy as np
import torch

import tasks  # noqa: F401  (registers the ids)
from testbed.episodes import record_demonstration, run_episode
from training.agent import ActiveInferenceAgent, preference_from_demonstration
from training.planner import PlannerConfig
from training.trainer import load_model


def _mean(values) -> float:
    """Mean of the finite values; NaN when there are none (no step in an aisle)."""
    values = np.asarray(values, dtype=float)
    return float(values[np.isfinite(values)].mean()) if np.isfinite(values).any() else float("nan")


def push_episode(env, act, seed: int, steps: int, push_at: int, push_yaw: float) -> dict:
    offsets, touching = [], []

    def push(step, observation, action) -> None:
        if step == push_at:  # the next observation shows it
            env.unwrapped.push(displacement=(0.0, 0.0, push_yaw))

    def measure(step) -> None:
        offsets.append(abs(step.info["aisle_offset"]) if step.info["aisle"] >= 0 else np.nan)
        touching.append(step.info["collisions"] > 0)

    info = run_episode(env, act, seed=seed, max_steps=steps, before_step=push,
                       on_step=measure).final_info
    offsets = np.array(offsets)
    return {"mean_offset": _mean(offsets), "in_aisle": float(np.isfinite(offsets).mean()),
            "steps_in_contact": float(np.mean(touching)),
            "contacts_at_last_step": int(info["collisions"]),
            "offset_after_push_0_10": _mean(offsets[push_at:push_at + 10]),
            "offset_after_push_40_50": _mean(offsets[push_at + 40:push_at + 50])}


def summarise(name: str, rows: list[dict]) -> dict:
    """Means over episodes; null (strict JSON) where no episode had a step to average."""
    means = {key: _mean([row[key] for row in rows]) for key in rows[0]}
    return {"agent": name, **{key: None if np.isnan(value) else value
                              for key, value in means.items()}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="run folder of a warehouse pixel model (testbed train)")
    parser.add_argument("--horizons", default="10,25,55")
    parser.add_argument("--samples", type=int, default=2, help="N, belief samples")
    parser.add_argument("--rho", default="1e-4", help="one or more, comma-separated")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--push-at", type=int, default=50)
    parser.add_argument("--push-yaw", type=float, default=0.7, help="radians")
    parser.add_argument("--seed", type=int, default=7000, help="layout seed of episode 0")
    parser.add_argument("--out", help="JSON file (default RUN/warehouse-eval.json)")
    args = parser.parse_args(argv)
    try:  # before any work: the planner would refuse a setting only at its first agent
        horizons = [int(h) for h in args.horizons.split(",")]
        rhos = [float(rho) for rho in args.rho.split(",")]
        for horizon in horizons:
            for rho in rhos:
                PlannerConfig(horizon=horizon, depth=1, samples=args.samples, rho=rho).validate()
    except ValueError as error:
        parser.error(f"--horizons takes integers >= 1 and --rho numbers > 0, comma-separated: "
                     f"{error}")
    torch.manual_seed(0)
    env = gym.make("testbed/WarehouseDiscrete-v0", obs_mode="pixels",
                   max_episode_steps=args.steps + 1)
    model = load_model(args.run, env.observation_space, env.action_space)
    observations, actions, _ = record_demonstration(env, seed=10_000)
    preference = preference_from_demonstration(model, observations, actions, kind="spread")
    seeds = [args.seed + e for e in range(args.episodes)]
    episode = dict(steps=args.steps, push_at=args.push_at, push_yaw=args.push_yaw)
    rng = np.random.default_rng(0)
    results = [
        summarise("random", [push_episode(env, lambda _: int(rng.integers(3)), s, **episode)
                             for s in seeds]),
        summarise("demonstrator", [push_episode(env, lambda _: tasks.expert_action(env), s,
                                               **episode) for s in seeds]),
    ]
    for rho in rhos:
        for horizon in horizons:
            config = PlannerConfig(horizon=horizon, depth=1, samples=args.samples, rho=rho)
            agent = ActiveInferenceAgent(model, preference, env.action_space, config, seed=0)
            rows = []
            for seed in seeds:
                agent.reset()
                rows.append(push_episode(env, agent.act, seed, **episode))
            results.append(summarise(f"active inference H={horizon} D=1 N={args.samples} "
                                     f"rho={rho:g}", rows))
    for row in results:
        print(json.dumps(row, allow_nan=False))
    out = pathlib.Path(args.out or pathlib.Path(args.run) / "warehouse-eval.json")
    out.write_text(json.dumps(results, indent=1, allow_nan=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
