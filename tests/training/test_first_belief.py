"""The first belief by Bayes' rule on o_0 over the training episodes' initial states."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from training.agent import ActiveInferenceAgent, smoothed_initial_states
from training.model import Gaussian, StateSpaceModel
from training.planner import PlannerConfig


class ConstantVelocity:
    """s = (x, v): x' = x + v + a, v' = v; o = x + N(0, 0.01^2). Only x is observed."""

    def transition(self, state, action):
        position = state[:, 0] + state[:, 1] + action[:, 0]
        return Gaussian(torch.stack([position, state[:, 1]], -1), torch.full_like(state, 0.01))

    def likelihood(self, state):
        return Gaussian(state[:, :1], torch.full_like(state[:, :1], 0.01))


def _episode(position, velocity, steps):
    """Observations and actions, ``actions[t]`` taken after ``observations[t]``; the pushes
    differ from step to step, so reading them one step off would miss the velocity."""
    actions = torch.tensor([[0.03 * (-1) ** t * (t % 3)] for t in range(steps)])
    observations = [[position]]
    for t in range(steps):
        observations.append([observations[-1][0] + velocity + float(actions[t, 0])])
    return torch.tensor(observations), actions


def test_the_smoothed_initial_state_recovers_the_velocity_that_o0_leaves_open():
    grid = torch.cartesian_prod(torch.linspace(-1, 1, 81), torch.linspace(-0.1, 0.1, 21))
    starts = [(-0.5, 0.05), (-0.5, -0.08), (0.25, 0.0), (0.6, 0.03)]
    episodes = [_episode(x, v, 12) for x, v in starts]
    found = smoothed_initial_states(ConstantVelocity(), grid, episodes, steps=10)
    torch.testing.assert_close(found, torch.tensor(starts), atol=1e-6, rtol=0)
    # from o_0 alone the velocity is anyone's guess: the two starts at -0.5 look the same
    blind = smoothed_initial_states(ConstantVelocity(), grid, episodes, steps=0)
    assert torch.equal(blind[0], blind[1])


def test_short_episodes_use_what_they_have_and_bad_candidates_are_refused():
    candidates = torch.tensor([[0.0, 0.0], [0.0, 0.1]])
    found = smoothed_initial_states(ConstantVelocity(), candidates, [_episode(0.0, 0.1, 2)],
                                    steps=10)
    assert torch.equal(found, candidates[1:])
    with pytest.raises(ValueError, match="candidates must be"):
        smoothed_initial_states(ConstantVelocity(), torch.zeros(3), [], steps=1)


def _agent(initial_states):
    torch.manual_seed(0)
    space = gym.spaces.Box(-2, 2, (1,), np.float32)
    model = StateSpaceModel(space, gym.spaces.Discrete(2))
    model.likelihood = ConstantVelocity().likelihood  # decodes the first latent dimension
    return ActiveInferenceAgent(model, Gaussian(torch.zeros(4), torch.ones(4)),
                                gym.spaces.Discrete(2),
                                PlannerConfig(horizon=2, depth=1, samples=200),
                                initial_states=initial_states)


def test_the_bayes_first_belief_keeps_the_spread_that_o0_does_not_resolve():
    generator = torch.Generator().manual_seed(0)
    spread = torch.rand(60, 3, generator=generator) * 2 - 1
    near = torch.cat([torch.zeros(60, 1), spread], 1)  # decode to 0.0, differ elsewhere
    far = torch.cat([torch.ones(60, 1), spread], 1)  # decode to 1.0
    agent = _agent(torch.cat([near, far]))
    agent.act(np.array([0.0], np.float32))
    centres = agent.last_posterior.mean
    assert torch.all(centres[:, 0] == 0)  # only states that explain o_0
    assert 50 < agent.effective_starts <= 60
    filter_std = agent.model.posterior(*agent.model.initial_state(1),
                                       torch.zeros(1, 1)).std
    torch.testing.assert_close(agent.last_posterior.std, filter_std.expand(200, -1))
    assert bool((centres[:, 1:].std(0) > 0.4).all())  # with all their unresolved spread
    agent.act(np.array([0.01], np.float32))  # later steps filter as usual
    filtered = agent.last_posterior.mean
    assert not torch.equal(filtered[:, 0], torch.zeros(200))
    # the filter's own first belief: one Gaussian for every sample, no spread in its centres
    plain = _agent(None)
    plain.act(np.array([0.0], np.float32))
    assert float(plain.last_posterior.mean.std(0).max()) == 0.0


def test_initial_states_of_the_wrong_size_are_refused():
    with pytest.raises(ValueError, match=r"initial_states must be \(E, 4\)"):
        _agent(torch.zeros(5, 3))
