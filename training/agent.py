"""The acting agent: filter with the posterior, plan by expected free energy, act, repeat.

It sees observations and the actions it took, never ``info``. Preferred states are
built through the posterior from a demonstration and saved as a small JSON file.
"""

from __future__ import annotations

import copy
import json
import pathlib

import gymnasium as gym
import numpy as np
import torch

from testbed import atomic, datasets
from training.data import action_vectors
from training.devices import forked_rng
from training.model import Gaussian, StateSpaceModel
from training.planner import (
    Plan,
    Planner,
    PlannerConfig,
    RiskMetric,
    discrete_policies,
    model_device,
    standard_normal,
)


def policies_for(action_space: gym.Space) -> tuple[torch.Tensor, list]:
    """Base policies (as model action vectors) and the env actions they stand for."""
    if isinstance(action_space, gym.spaces.Discrete):
        actions = [action_space.start + i for i in range(action_space.n)]
        return discrete_policies(action_space.n), actions
    if isinstance(action_space, gym.spaces.Box) and action_space.shape == (1,):
        actions = [action_space.low.astype(np.float32), action_space.high.astype(np.float32)]
        return torch.tensor(np.stack(actions)), actions
    raise ValueError(f"no base policies for {action_space}: the agent acts on a Discrete space "
                     "(one policy per action) or a Box of one number (its two ends); use the "
                     "task's discrete id, e.g. testbed/RacingDiscrete-v0 or "
                     "testbed/WarehouseDiscrete-v0")


@torch.no_grad()
def posterior_states(model: StateSpaceModel, observations: np.ndarray,
                     actions: np.ndarray) -> torch.Tensor:
    """Posterior means along one episode: ``observations`` (T+1, ...), ``actions`` (T, ...);
    on the CPU, wherever the model is."""
    previous = np.zeros((len(observations), model.action_size), np.float32)
    if len(actions):
        previous[1:] = action_vectors(np.asarray(actions), model.action_space)
    device = model_device(model)
    rollout = model.observe(torch.as_tensor(np.asarray(observations))[None].to(device),
                            torch.as_tensor(previous)[None].to(device))
    return torch.stack([p.mean[0] for p in rollout["posteriors"]]).cpu()


def preference_from_demonstration(model, observations, actions, kind: str = "end",
                                  std: float = 1.0) -> Gaussian:
    """``end``: Normal(posterior at the last frame, std) (mountain car); ``first``: of the first
    frame (racing); ``spread``: mean and std of the posterior along the demonstration."""
    states = posterior_states(model, observations, actions)
    if kind == "end":
        return Gaussian(states[-1], torch.full_like(states[-1], std))
    if kind == "first":
        return Gaussian(states[0], torch.full_like(states[0], std))
    if kind == "spread":
        return Gaussian(states.mean(0), states.std(0).clamp_min(1e-3))
    raise ValueError(f"preference kind must be end, first or spread, got {kind!r}")


@torch.no_grad()
def whitening_from_dataset(model: StateSpaceModel, directory) -> RiskMetric:
    """:meth:`RiskMetric.whitening` of the posterior means over every episode of a dataset
    (the model's training data).

    Directions in which the states vary less than the transition's own noise are floored at
    that noise (its mean variance there): whitening them fully would blow the imagined noise
    up until it, not the distance to the preference, decides the risk."""
    states, noise = [], []
    for episode in datasets.open_dataset(directory).iterate_episodes():
        means = posterior_states(model, episode.observations, episode.actions)
        actions = torch.as_tensor(action_vectors(np.asarray(episode.actions), model.action_space))
        states.append(means)
        noise.append(model.transition(means[:-1], actions).std[:, : model.risk_size].square())
    return RiskMetric.whitening(torch.cat(states)[:, : model.risk_size],
                                floor=float(torch.cat(noise).mean()))


@torch.no_grad()
def smoothed_initial_states(model, candidates: torch.Tensor, episodes,
                            steps: int = 10) -> torch.Tensor:
    """Each episode's first state as its first ``steps + 1`` observations tell it: the
    candidate (C, S) whose mean rollout under the episode's actions best explains them.

    ``episodes`` yields (observations (T+1, ...) prepared for the model, action vectors
    (T, A)). The amortised filter cannot give this: q(s_0 | o_0) sees one observation, so it
    guesses what o_0 leaves open (mountain car's velocity). Candidates should be states the
    model has visited (posterior means over its data), so that rollouts stay where the
    transition was trained. Returns (E, S).
    """
    if candidates.ndim != 2 or len(candidates) < 1:
        raise ValueError(f"candidates must be (C, state_size), got {tuple(candidates.shape)}")
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    device, chosen = model_device(model), []
    for observations, actions in episodes:
        observations, actions = observations.to(device), actions.to(device)
        horizon = min(steps, len(actions), len(observations) - 1)
        states = candidates.to(device)
        score = model.likelihood(states).log_prob(
            observations[0].expand(len(states), *observations.shape[1:]))
        for t in range(horizon):
            states = model.transition(states, actions[t].expand(len(states), -1)).mean
            score = score + model.likelihood(states).log_prob(
                observations[t + 1].expand(len(states), *observations.shape[1:]))
        chosen.append(candidates[int(torch.argmax(score))])  # where the caller's were
    return torch.stack(chosen)


@torch.no_grad()
def initial_states_from_dataset(model: StateSpaceModel, directory, steps: int = 10,
                                candidates: int = 50_000, seed: int = 0) -> torch.Tensor:
    """:func:`smoothed_initial_states` of every episode of a dataset (the model's training
    data), the candidates a seeded draw of ``candidates`` posterior means over it: samples
    of the initial-state distribution, as the model's latent space holds it. The filter's
    samples behind the means come from a generator seeded with ``seed``, so the states do
    not depend on what the caller drew before."""
    if model.is_image:
        raise ValueError("initial states are found by decoding every candidate state at every "
                         "step of every episode, which is for vector observations; this model "
                         "reads pixels")
    episodes, pool = [], []
    with forked_rng(model_device(model)):
        torch.manual_seed(seed)
        for episode in datasets.open_dataset(directory).iterate_episodes():
            observations = model.prepare_observations(torch.as_tensor(episode.observations))
            actions = torch.as_tensor(action_vectors(np.asarray(episode.actions),
                                                     model.action_space))
            episodes.append((observations, actions))
            pool.append(posterior_states(model, episode.observations, episode.actions))
    if not episodes:
        raise ValueError(f"{directory} holds no episodes to take initial states from")
    pool = torch.cat(pool)
    order = torch.randperm(len(pool), generator=torch.Generator().manual_seed(seed))
    return smoothed_initial_states(model, pool[order[:candidates]], episodes, steps)


def save_preference(path, preference: Gaussian, metric: RiskMetric | None = None,
                    **provenance) -> None:
    """Atomically; ``metric``, if given, is stored with it (the std is read in its
    coordinates)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = {} if metric is None else {"risk_metric": metric.to_json()}
    text = json.dumps({"mean": preference.mean.tolist(), "std": preference.std.tolist(),
                       **extra, **provenance}, indent=1)
    atomic.write_text(path, text)


def load_preference(path, state_size: int, model_sha256: str | None = None) -> Gaussian:
    """The preference in ``path``; with ``model_sha256``, refused if the file names another
    model (a preference is a point in one model's latent, meaningless in another's)."""
    try:
        data = json.loads(pathlib.Path(path).read_text())
        mean, std = torch.tensor(data["mean"]), torch.tensor(data["std"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path} is not a preference file: {error}") from error
    built_for = data.get("model_sha256")
    if model_sha256 is not None and built_for is not None and built_for != model_sha256:
        raise ValueError(f"{path} was built for another model (checkpoint sha256 "
                         f"{built_for[:12]}..., this one {model_sha256[:12]}...); build one for "
                         "this model with --from-expert")
    if mean.shape != (state_size,) or std.shape != (state_size,) or bool((std <= 0).any()):
        raise ValueError(f"{path} holds a preference of {tuple(mean.shape)} states; the model "
                         f"has {state_size} (and every std must be > 0)")
    return Gaussian(mean, std)


def load_risk_metric(path, state_size: int) -> RiskMetric | None:
    """The risk metric stored with a preference file, or None (the raw latent)."""
    data = json.loads(pathlib.Path(path).read_text())
    if "risk_metric" not in data:
        return None
    try:
        return RiskMetric.from_json(data["risk_metric"], state_size)
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{path} holds a bad risk metric: {error}; rebuild it with "
                         "--from-expert (an LSTM model's metric covered its memory too before "
                         "2026-12-20)") from error


def bayes_first_belief(model: StateSpaceModel, initial_states: torch.Tensor,
                       prepared: torch.Tensor, std: torch.Tensor,
                       generator: torch.Generator | None = None) -> tuple[Gaussian, float]:
    """Bayes' rule on o_0 (``prepared``, one prepared observation) with ``initial_states``
    (E, S) as the prior: len(std) states drawn in proportion to the likelihood of o_0, each
    widened by the filter's ``std`` (a kernel of the empirical prior). Also returns how many
    initial states the belief effectively rests on, 1 / sum(w^2)."""
    log_weights = model.likelihood(initial_states).log_prob(
        prepared.expand(len(initial_states), *prepared.shape[1:]))
    weights = torch.softmax(log_weights, 0).cpu()  # the draw comes from a CPU generator
    index = torch.multinomial(weights, len(std), replacement=True, generator=generator)
    return (Gaussian(initial_states[index.to(initial_states.device)], std),
            float(1 / weights.square().sum()))


def _on_cpu(gaussian: Gaussian) -> Gaussian:
    return Gaussian(gaussian.mean.cpu(), gaussian.std.cpu())


class ActiveInferenceAgent:
    """Keeps a belief of N samples; each step updates it with the posterior and replans."""

    def __init__(self, model: StateSpaceModel, preference: Gaussian, action_space: gym.Space,
                 config: PlannerConfig | None = None, seed: int = 0,
                 metric: RiskMetric | None = None, initial_states: torch.Tensor | None = None,
                 device: str | torch.device | None = None):
        """``initial_states`` (E, S), e.g. :func:`initial_states_from_dataset`: the first
        belief is Bayes' rule on o_0 with them as the prior (resampled by the likelihood of
        o_0), not the filter's q(s_0 | o_0); later steps filter as usual.

        ``device`` (default: where the model is) is where the agent filters and plans; a
        model elsewhere is copied there, so the caller's stays where it was. Every draw comes
        from the agent's seeded CPU generator, on any device; the filter's last step
        (``last_posterior``, ``last_prior``) and ``last_plan`` are kept on the CPU."""
        if initial_states is not None and (initial_states.ndim != 2
                                           or initial_states.shape[1] != model.state_dim):
            raise ValueError(f"initial_states must be (E, {model.state_dim}), got "
                             f"{tuple(initial_states.shape)}")
        self.device = torch.device(device) if device is not None else model_device(model)
        if self.device.type == "cuda" and self.device.index is None:  # as parameters name it
            self.device = torch.device("cuda", torch.cuda.current_device())
        if model_device(model) != self.device:
            model = copy.deepcopy(model).to(self.device)
        self.initial_states = None if initial_states is None else initial_states.to(self.device)
        self.model = model.eval()
        self.config = config or PlannerConfig()
        self.policy_vectors, self.env_actions = policies_for(action_space)
        self.policy_vectors = self.policy_vectors.to(self.device)
        self.generator = torch.Generator().manual_seed(seed)
        self.planner = Planner(model, self.policy_vectors, preference, self.config,
                               generator=self.generator, metric=metric)
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        self.belief = None
        self.previous_action = torch.zeros(1, self.model.action_size, device=self.device)
        self.last_plan: Plan | None = None
        self.last_posterior: Gaussian | None = None  # for loggers: the filter's last step
        self.last_prior: Gaussian | None = None
        self.effective_starts: float | None = None  # set by a Bayes first belief

    @torch.no_grad()
    def act(self, observation):
        """The env action for ``observation``, which followed the agent's previous action."""
        samples = self.config.samples
        first = self.belief is None
        if first:
            self.belief = torch.zeros(samples, self.model.state_dim, device=self.device)
        prepared = self.model.prepare_observations(
            torch.as_tensor(np.asarray(observation))[None].to(self.device))
        actions = self.previous_action.expand(samples, -1)
        prior = None if first else self.model.transition(self.belief, actions)
        posterior = self.model.posterior(self.belief, actions,
                                         prepared.expand(samples, *prepared.shape[1:]))
        if first and self.initial_states is not None:
            posterior, self.effective_starts = bayes_first_belief(
                self.model, self.initial_states, prepared, posterior.std, self.generator)
        self.last_prior = None if prior is None else _on_cpu(prior)
        self.last_posterior = _on_cpu(posterior)
        noise = standard_normal(posterior.std.shape, self.generator, self.device)
        self.belief = posterior.mean + posterior.std * noise
        self.last_plan = self.planner.plan(self.belief)
        choice = self.last_plan.action_index
        self.previous_action = self.policy_vectors[choice][None]
        return self.env_actions[choice]
