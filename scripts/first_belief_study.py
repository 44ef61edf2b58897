"""How well three first beliefs start a kept mountain-car model on the evaluation's starts.

Usage: python scripts/first_belief_study.py EXPERIMENT_DIR CELL [--starts 20] [--work DIR]
(EXPERIMENT_DIR: a mountain-car `testbed experiment sample-efficiency` folder)

For each start (reset seeds 1,000,000 + i, the evaluation's) the car swings left for 30 steps
and then pushes right until the flag (120 steps at most); the model imagines the same actions
open loop from each first belief:
- ``filter``: q(s_0 | o_0) from the zero state and action (evaluation protocol 2);
- ``bayes``: Bayes' rule on o_0 over the initial states of the cell's training data
  (``testbed run --first-belief bayes``);
- ``carried``: the belief a successful demonstration ended with, updated by o_0 (what
  evaluation protocol 1 started every episode but the first from).
Prints, per belief, the RMSE of the imagined position (the decoded mean over N=100 samples)
against the real one over steps 1-30 and 31-120, the share of starts whose imagined swing
reaches the flag, and the median highest imagined position. The cell's dataset is recorded
again (its fingerprint is checked against the model's) under --work.
"""

import argparse
import json
import pathlib
import shutil
import tempfile

import numpy as np
import torch

SWING = [0] * 30 + [1] * 90  # left, then right: the way out of the valley
SAMPLES = 100


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("experiment", type=pathlib.Path)
    parser.add_argument("cell", help="e.g. active-inference-plus-long-100ep-seed1")
    parser.add_argument("--starts", type=int, default=20)
    parser.add_argument("--work", type=pathlib.Path, help="where the dataset is recorded again")
    args = parser.parse_args(argv)
    path = args.experiment / "cells" / f"{args.cell}.json"
    if not path.is_file():
        parser.error(f"{path} is no stored cell of a mountain-car experiment")
    stored = json.loads(path.read_text())
    if "model" not in stored:
        parser.error(f"{args.cell} kept no model (only active-inference cells keep one)")
    experiment = json.loads((args.experiment / "experiment.json").read_text())
    env_id, max_steps = experiment["env_id"], experiment["protocol"]["max_steps"]
    work = args.work or pathlib.Path(tempfile.mkdtemp(prefix="first-belief-"))
    model = args.experiment / stored["model"]
    data = record_dataset(stored, env_id, max_steps, model, work)
    for name, row in compare(model, data, env_id, max_steps, args.starts).items():
        print(f"{name:8s} rmse steps 1-30 {row[0]:.3f}  31-120 {row[1]:.3f}  "
              f"imagined swing reaches the flag {row[2]:.2f}  "
              f"median highest imagined position {row[3]:.2f}")
    if not args.work:
        shutil.rmtree(work)
    return 0


def record_dataset(stored: dict, env_id: str, max_steps: int | None, model: pathlib.Path,
                   work: pathlib.Path) -> pathlib.Path:
    """The cell's training data recorded again under ``work/data`` (same seed, same data)."""
    import tasks  # noqa: F401  (registers the ids)
    from testbed import datasets, generation
    from training.data import dataset_fingerprint

    data = work / "data"
    if not data.exists():
        generation.generate(data, datasets.GenerationRequest(
            env_id, stored["budget"], "switching", stored["seed"], max_steps=max_steps),
            workers=1)
    expected = json.loads((model / "config.json").read_text())["dataset_fingerprint"]
    if dataset_fingerprint(data) != expected:
        raise SystemExit(f"{data} is not the data {model} trained on (fingerprint "
                         f"{dataset_fingerprint(data)}, not {expected})")
    return data


@torch.no_grad()
def compare(model_dir: pathlib.Path, data: pathlib.Path, env_id: str, max_steps: int | None,
            starts: int) -> dict:
    """Per first belief: the two RMSEs, the share of imagined swings reaching the flag and the
    median highest imagined position."""
    import gymnasium as gym

    import tasks  # noqa: F401  (registers the ids)
    from testbed.episodes import record_demonstration, run_episode
    from training import agent as agents
    from training import trainer
    from training.data import action_vectors

    torch.manual_seed(0)
    env = gym.make(env_id, **({"max_episode_steps": max_steps} if max_steps else {}))
    model = trainer.load_model(model_dir, env.observation_space, env.action_space).eval()
    initial_states = agents.initial_states_from_dataset(model, data)

    def vectors(actions):
        return torch.as_tensor(action_vectors(np.asarray(actions), model.action_space))

    observations, actions, _ = record_demonstration(env, seed=10_001)
    observations = torch.as_tensor(np.asarray(observations))
    previous = torch.cat([torch.zeros(1, model.action_size), vectors(actions)])[:len(observations)]
    demonstration = model.observe(observations[None].expand(SAMPLES, *observations.shape),
                                  previous[None].expand(SAMPLES, -1, -1))
    carried = demonstration["states"][:, -1]
    last_action = vectors(actions[-1:]).expand(SAMPLES, -1)
    rows = {"filter": [], "bayes": [], "carried": []}
    for start in range(starts):
        swing, positions, first_observation = iter(SWING), [], []
        run_episode(env, lambda observation, swing=swing: next(swing), seed=1_000_000 + start,
                    max_steps=len(SWING), on_reset=lambda observation, info, kept=first_observation:
                    kept.append(observation),
                    on_step=lambda step, kept=positions: kept.append(step.info["position"]))
        positions, observation = np.array(positions), first_observation[0]
        first = model.prepare_observations(torch.as_tensor(observation[None])).expand(SAMPLES, -1)
        fresh = model.posterior(torch.zeros(SAMPLES, model.state_dim),
                                torch.zeros(SAMPLES, model.action_size), first)
        bayes, _ = agents.bayes_first_belief(model, initial_states, first[:1], fresh.std)
        beliefs = {"filter": fresh.sample(),
                   "bayes": bayes.sample(),
                   "carried": model.posterior(carried, last_action, first).sample()}
        swing = vectors(SWING[:len(positions)])[None].expand(SAMPLES, -1, -1)
        for name, belief in beliefs.items():
            imagined = model.decode(model.imagine(belief, swing)["states"]).mean.mean(0)[:, 0]
            error = imagined.numpy() - positions
            rows[name].append([np.sqrt(np.mean(error[:30] ** 2)), np.sqrt(np.mean(error[30:] ** 2)),
                               float(imagined.max() >= tasks.mountain_car.GOAL_POSITION),
                               float(imagined.max())])
    return {name: [*np.mean(np.array(row)[:, :3], 0), np.median(np.array(row)[:, 3])]
            for name, row in rows.items()}


if __name__ == "__main__":
    raise SystemExit(main())
