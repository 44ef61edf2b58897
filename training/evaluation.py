"""How good is a trained model? Reconstruction, open-loop prediction and state probes.

- posterior reconstruction error: the likelihood mean of each filtered state against
  its observation (mean squared error per element);
- open-loop error at horizons (1, 10 and 30 unless asked; a planner imagining K x D steps
  wants that one too): filter 5 observations, then roll the prior
  forward under the real actions (mean of 10 imagined samples), against baselines that
  need no model (vectors: hold the last filtered value, constant-velocity extrapolation;
  images: copy the last frame, the mean training frame);
- one recorded episode (a demonstration) imagined open loop from its first observation
  under its own actions (:func:`imagined_episode`): a planner finds only the outcomes its
  model imagines, and error on other data need not tell whether it imagines this one;
- probes, where ``info`` holds low-dimensional ground truth: ridge regression and a small
  MLP from posterior means to the true state, fitted on some episodes and scored (R^2 per
  dimension) on held-out ones. The model itself never saw ``info``;
- action effects (discrete actions): the true change of each probed quantity over the
  held-out windows in which one action was held, against the change the model imagines
  under that action (:func:`action_effects`): a planner can only tell its policies apart
  if the model's imagination depends on the action.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from testbed import datasets
from training.data import action_vectors
from training.devices import forked_rng
from training.planner import model_device
from training.trainer import load_model

HORIZONS = (1, 10, 30)
FILTER_STEPS = 5
PROBE_KEYS_EXCLUDED = {"success"}
ACTION_HOLD = 10  # steps an action is held in the windows action_effects compares


def _episode_tensors(model, episode):
    observations = torch.as_tensor(np.asarray(episode.observations))[None]
    previous = np.zeros((len(episode.observations), model.action_size), np.float32)
    previous[1:] = action_vectors(episode.actions, model.action_space)
    return observations, torch.as_tensor(previous)[None]


@torch.no_grad()
def _filter(model, observations, actions):
    rollout = model.observe(observations, actions)
    means = torch.stack([p.mean for p in rollout["posteriors"]], 1)
    return rollout, means


def _r2(predicted: np.ndarray, actual: np.ndarray) -> list[float]:
    residual = ((predicted - actual) ** 2).sum(0)
    total = ((actual - actual.mean(0)) ** 2).sum(0)
    return (1.0 - residual / np.maximum(total, 1e-12)).tolist()


def fit_ridge(train_x, train_y, penalty: float = 1e-3):
    """A ridge regression on standardised features: the fitted ``predict(x)``."""
    mean, scale = train_x.mean(0), train_x.std(0) + 1e-8
    design = np.hstack([(train_x - mean) / scale, np.ones((len(train_x), 1))])
    weights = np.linalg.solve(design.T @ design + penalty * np.eye(design.shape[1]),
                              design.T @ train_y)
    return lambda x: np.hstack([(x - mean) / scale, np.ones((len(x), 1))]) @ weights


def ridge_probe(train_x, train_y, test_x, test_y, penalty: float = 1e-3) -> list[float]:
    return _r2(fit_ridge(train_x, train_y, penalty)(test_x), test_y)


@torch.no_grad()
def action_effects(model, episodes, probe, keys: list[str], hold: int = ACTION_HOLD) -> dict:
    """Does the model know what its actions do? For each discrete action, over the windows
    of ``episodes`` (posterior means (T+1, S), actions (T,), truths (T+1, keys)) in which it
    was held ``hold`` steps: the true mean change of each probed quantity over the window,
    and the change the model imagines (the transition's mean rolled ``hold`` steps from the
    window's first state under that action, read by ``probe``). A model that ignores its
    actions imagines the same change for every action."""
    windows = {}
    for means, actions, truths in episodes:
        actions = np.asarray(actions).reshape(len(actions), -1)
        for start in range(len(actions) - hold + 1):
            if (actions[start:start + hold] == actions[start]).all():
                windows.setdefault(int(actions[start, 0]), []).append(
                    (means[start], truths[start + hold] - truths[start]))
    effects = {}
    for action, found in sorted(windows.items()):
        starts = torch.as_tensor(np.stack([state for state, _ in found]))
        vectors = torch.as_tensor(action_vectors(np.full(len(found), action), model.action_space))
        states = starts.to(model_device(model))
        for _ in range(hold):
            states = model.transition(states, vectors.to(states.device)).mean
        imagined = probe(states.cpu().numpy()) - probe(starts.numpy())
        true = np.stack([change for _, change in found])
        effects[str(action)] = {"windows": len(found), **{
            key: {"true": float(true[:, i].mean()), "imagined": float(imagined[:, i].mean())}
            for i, key in enumerate(keys)}}
    return {"hold": hold, "actions": effects}


def mlp_probe(train_x, train_y, test_x, test_y, steps: int = 2000, seed: int = 0) -> list[float]:
    """A 2x64 MLP fitted with Adam on standardised inputs and targets (seeded)."""
    generator = torch.Generator().manual_seed(seed)
    x_mean, x_scale = train_x.mean(0), train_x.std(0) + 1e-8
    y_mean, y_scale = train_y.mean(0), train_y.std(0) + 1e-8
    inputs = torch.as_tensor((train_x - x_mean) / x_scale, dtype=torch.float32)
    targets = torch.as_tensor((train_y - y_mean) / y_scale, dtype=torch.float32)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = torch.nn.Sequential(torch.nn.Linear(inputs.shape[1], 64), torch.nn.Tanh(),
                                  torch.nn.Linear(64, 64), torch.nn.Tanh(),
                                  torch.nn.Linear(64, targets.shape[1]))
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(steps):
        batch = torch.randint(len(inputs), (min(512, len(inputs)),), generator=generator)
        loss = ((net(inputs[batch]) - targets[batch]) ** 2).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        predicted = net(torch.as_tensor((test_x - x_mean) / x_scale, dtype=torch.float32)).numpy()
    return _r2(predicted * y_scale + y_mean, test_y)


def evaluate(run_dir, data_dir, *, held_out: float = 0.2, samples: int = 10, seed: int = 0,
             max_episodes: int | None = None, horizons: tuple[int, ...] = HORIZONS) -> dict:
    """Every measure above; an open-loop horizon that no held-out episode is long enough for
    (FILTER_STEPS + horizon steps) is None. Draws from ``seed``; the global RNG is kept."""
    with torch.random.fork_rng(devices=[]):  # the model is loaded on the CPU
        torch.manual_seed(seed)
        return _evaluate(run_dir, data_dir, held_out, samples, seed, max_episodes, horizons)


def _evaluate(run_dir, data_dir, held_out, samples, seed, max_episodes, horizons) -> dict:
    horizons = tuple(sorted(set(horizons)))
    if not horizons or horizons[0] < 1:
        raise ValueError(f"open-loop horizons must be integers >= 1, got {list(horizons)}")
    if not 0 < held_out < 1:
        raise ValueError(f"held_out is the fraction of episodes kept from the probes' fit, in "
                         f"(0, 1); got {held_out!r}")

    dataset = datasets.open_dataset(data_dir)
    model = load_model(run_dir, dataset.observation_space, dataset.action_space)
    total = dataset.total_episodes if max_episodes is None else min(max_episodes,
                                                                    dataset.total_episodes)
    if total < 2:
        raise ValueError(f"need at least 2 episodes to hold some out, the dataset has {total}")
    split = min(total - 1, max(1, int(round(total * (1 - held_out)))))  # both parts non-empty
    features = {"train": [], "test": []}
    truths = {"train": [], "test": []}
    reconstruction, open_loop = [], {h: [] for h in horizons}
    baselines = {h: {} for h in horizons}
    probe_keys = None
    frame_sum, frame_count = None, 0
    discrete, held_out_episodes = isinstance(dataset.action_space, gym.spaces.Discrete), []
    for index, episode in enumerate(dataset.iterate_episodes(range(total))):
        part = "train" if index < split else "test"
        observations, actions = _episode_tensors(model, episode)
        rollout, means = _filter(model, observations, actions)
        targets = rollout["targets"][0]
        if part == "train" and model.is_image:
            frame_sum = targets.sum(0) if frame_sum is None else frame_sum + targets.sum(0)
            frame_count += len(targets)
        if episode.infos:
            keys = sorted(k for k, v in episode.infos.items() if k not in PROBE_KEYS_EXCLUDED
                          and np.asarray(v).dtype.kind == "f" and np.ndim(v) == 1)
            probe_keys = probe_keys or keys
            if keys == probe_keys:
                features[part].append(means[0].numpy())
                truths[part].append(np.stack([episode.infos[k] for k in keys], 1))
                if part == "test" and discrete:
                    held_out_episodes.append((means[0].numpy(), episode.actions,
                                              truths[part][-1]))
        if part != "test":
            continue
        with torch.no_grad():
            reconstruction.append(float(((model.decode(means[0]).mean - targets) ** 2).mean()))
            _open_loop(model, observations, targets, actions, samples, open_loop, baselines,
                       frame_sum / max(frame_count, 1) if model.is_image else None, horizons)
    result = {"episodes": {"probe_fit": split, "held_out": total - split},
              "posterior_reconstruction_mse": float(np.mean(reconstruction)),
              "open_loop_mse": {str(h): float(np.mean(v)) if v else None
                                for h, v in open_loop.items()},
              "baseline_mse": {str(h): {k: float(np.mean(v)) for k, v in b.items()}
                               for h, b in baselines.items()}}
    if probe_keys and features["train"] and features["test"]:
        train_x, test_x = np.concatenate(features["train"]), np.concatenate(features["test"])
        train_y, test_y = np.concatenate(truths["train"]), np.concatenate(truths["test"])
        result["probe_r2"] = {
            "ridge": dict(zip(probe_keys, ridge_probe(train_x, train_y, test_x, test_y),
                              strict=True)),
            "mlp": dict(zip(probe_keys, mlp_probe(train_x, train_y, test_x, test_y, seed=seed),
                            strict=True))}
        if held_out_episodes:
            result["action_effects"] = action_effects(
                model, held_out_episodes, fit_ridge(train_x, train_y), probe_keys)
    return result


@torch.no_grad()
def imagined_episode(model, observations, actions, samples: int | None = None,
                     seed: int = 0) -> dict:
    """Imagine a recorded episode (``observations`` (T+1, ...), ``actions`` (T, ...)) open
    loop from its first observation: the squared error of the imagined observations (the
    mean of ``samples`` rollouts; 100 for vectors, 10 for images) against the recorded ones,
    over the episode and at its last step. Draws from ``seed``; the global RNG is kept."""
    samples = samples or (10 if model.is_image else 100)
    device = model_device(model)
    observations = torch.as_tensor(np.asarray(observations)).to(device)
    actions = torch.as_tensor(action_vectors(np.asarray(actions), model.action_space)).to(device)
    if len(observations) != len(actions) + 1 or len(actions) < 1:
        raise ValueError(f"an episode has one observation more than actions, and at least one "
                         f"action; got {len(observations)} and {len(actions)}")
    with forked_rng(device):
        torch.manual_seed(seed)
        first = model.observe(observations[None, :1].expand(samples, 1, *observations.shape[1:]),
                              torch.zeros(samples, 1, model.action_size, device=device))
        imagined = model.imagine(first["states"][:, -1], actions[None].expand(samples, -1, -1))
    truth = model.prepare_observations(observations[1:])
    errors = torch.stack([((model.decode(imagined["states"][:, t]).mean.mean(0) - truth[t]) ** 2)
                          .mean() for t in range(len(actions))])
    return {"steps": len(actions), "mse": float(errors.mean()), "final_mse": float(errors[-1])}


@torch.no_grad()
def _open_loop(model, observations, targets, actions, samples, errors, baselines, mean_frame,
               horizons):
    """Windows of FILTER_STEPS filtered steps, then as many imagined ones as the longest
    horizon the episode is long enough for; longer horizons get nothing from it."""
    length = len(targets)
    fitting = [h for h in horizons if FILTER_STEPS + h <= length]
    if not fitting:
        return
    longest = fitting[-1]
    for start in range(0, length - FILTER_STEPS - longest + 1, longest):
        window_obs = targets[start:start + FILTER_STEPS]
        window_act = actions[0, start:start + FILTER_STEPS]
        raw = observations[0, start:start + FILTER_STEPS]
        filtered = model.observe(raw[None].expand(samples, *raw.shape),
                                 window_act[None].expand(samples, -1, -1))
        state = filtered["states"][:, -1]
        future = actions[0, start + FILTER_STEPS:start + FILTER_STEPS + longest]
        imagined = model.imagine(state, future[None].expand(samples, -1, -1))
        predicted = model.decode(imagined["states"]).mean.mean(0)
        truth = targets[start + FILTER_STEPS:start + FILTER_STEPS + longest]
        last = model.decode(torch.stack([p.mean for p in filtered["posteriors"]], 1)).mean.mean(0)
        for horizon in fitting:
            k = horizon - 1
            errors[horizon].append(float(((predicted[k] - truth[k]) ** 2).mean()))
            if model.is_image:
                candidates = {"copy_last_frame": window_obs[-1], "mean_training_frame": mean_frame}
            else:
                velocity = last[-1] - last[-2]
                candidates = {"hold_last_filtered": last[-1],
                              "constant_velocity": last[-1] + velocity * horizon}
            for name, guess in candidates.items():
                error = float(((guess - truth[k]) ** 2).mean())
                baselines[horizon].setdefault(name, []).append(error)
