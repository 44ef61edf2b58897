"""The expected-free-energy tree search (eq. 10) on a hand-made linear-Gaussian model."""

import math
import types

import pytest
import torch

from training.model import Gaussian
from training.plan_report import explain, rho_sweep, root_G_at
from training.planner import (
    Planner,
    PlannerConfig,
    RiskMetric,
    discrete_policies,
    loop_root_G,
)


class LinearGaussian:
    """s' = s + a_0 - a_1 + N(0, 0.1^2);  o = s + N(0, 0.2^2). Counts transition calls."""

    is_image = False
    config = types.SimpleNamespace(state_size=1)

    def __init__(self):
        self.transition_calls = 0

    def transition(self, state, action):
        self.transition_calls += 1
        return Gaussian(state + action[:, :1] - action[:, 1:2], torch.full_like(state, 0.1))

    def likelihood(self, state):
        return Gaussian(state, torch.full_like(state, 0.2))


PREFERENCE = Gaussian(torch.tensor([2.0]), torch.tensor([1.0]))


def _closed_form_local_g(direction: float, steps: int, rho: float) -> float:
    total = 0.0
    for k in range(1, steps + 1):
        mean, variance = direction * k, 0.01 * k
        risk = 0.5 * (variance + (mean - 2.0) ** 2 - 1.0 - math.log(variance))
        ambiguity = 0.5 * math.log(2 * math.pi * math.e * (variance + 0.04))
        total += risk + ambiguity / rho
    return total


def test_estimate_matches_the_closed_form_within_monte_carlo_error():
    torch.manual_seed(0)
    config = PlannerConfig(horizon=4, depth=1, samples=20_000, rho=0.5)
    plan = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config).plan(
        torch.zeros(20_000, 1)
    )
    for index, direction in enumerate((1.0, -1.0)):
        expected = _closed_form_local_g(direction, 4, 0.5)
        assert float(plan.G[index]) == pytest.approx(expected, rel=0.01)
    assert plan.action_index == 0  # moving towards the preferred state at +2


@pytest.mark.parametrize("metric", [None, RiskMetric(torch.tensor([0.5]), torch.tensor([[2.0]]))])
def test_mixture_moments_estimate_the_same_risk_as_the_samples(metric):
    """Both estimate q(s_k)'s mean and variance; at N=20,000 both meet the closed form."""
    config = PlannerConfig(horizon=4, depth=1, samples=20_000, rho=0.5)
    plans = {}
    for statistics in ("samples", "moments"):
        torch.manual_seed(2)
        plans[statistics] = Planner(
            LinearGaussian(), discrete_policies(2), PREFERENCE,
            PlannerConfig(**{**vars(config), "state_statistics": statistics}),
            metric=metric).plan(torch.zeros(20_000, 1))
    torch.testing.assert_close(plans["moments"].levels[0]["risk"],
                               plans["samples"].levels[0]["risk"], rtol=0.02, atol=0.02)
    if metric is None:
        for index, direction in enumerate((1.0, -1.0)):
            expected = _closed_form_local_g(direction, 4, 0.5)
            assert float(plans["moments"].G[index]) == pytest.approx(expected, rel=0.01)


def test_mixture_moments_are_far_less_noisy_than_two_samples():
    """At N=2 (racing's) the samples' variance is a chi-square draw of one degree of freedom,
    so the risk's log-variance term swamps the distance to the preference; the moments use
    the transition's own variance."""
    spread = {}
    for statistics in ("samples", "moments"):
        config = PlannerConfig(horizon=4, depth=1, samples=2, rho=0.5,
                               state_statistics=statistics)
        risks = []
        for seed in range(200):
            planner = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config,
                              generator=torch.Generator().manual_seed(seed))
            risks.append(float(planner.plan(torch.zeros(2, 1)).levels[0]["risk"][0].sum()))
        spread[statistics] = torch.tensor(risks).std()
    assert spread["moments"] < spread["samples"] / 3


def test_the_distance_risk_is_the_kls_distance_part_alone():
    config = PlannerConfig(horizon=4, depth=1, samples=500, rho=0.5)
    plans = {}
    for risk in ("kl", "distance"):
        planner = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE,
                          PlannerConfig(**{**vars(config), "risk": risk}),
                          generator=torch.Generator().manual_seed(3))
        plans[risk] = planner.plan(torch.zeros(500, 1)).levels[0]
    torch.testing.assert_close(plans["distance"]["risk"], plans["kl"]["risk_distance"])
    assert not torch.allclose(plans["distance"]["risk"], plans["kl"]["risk"])
    torch.testing.assert_close(plans["distance"]["ambiguity"], plans["kl"]["ambiguity"])


def test_risk_splits_into_the_distance_of_the_mean_and_the_spread():
    torch.manual_seed(1)
    config = PlannerConfig(horizon=4, depth=1, samples=20_000, rho=0.5)
    plan = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config).plan(
        torch.zeros(20_000, 1)
    )
    level = plan.levels[0]
    steps = torch.arange(1, 5, dtype=torch.float32)
    for index, direction in enumerate((1.0, -1.0)):
        expected = 0.5 * (direction * steps - 2.0) ** 2
        assert torch.allclose(level["risk_distance"][index], expected, atol=0.02)
    spread = level["risk"] - level["risk_distance"]
    variance = 0.01 * steps  # the preferred std is 1
    assert torch.allclose(spread, (0.5 * (variance - 1 - torch.log(variance))).expand_as(spread),
                          rtol=0.02)
    table = explain(plan, ["up", "down"])
    assert "(distance)" in table.splitlines()[0]
    assert f"{float(level['risk_distance'][1].sum()):.2f}" in table


def test_a_risk_metric_measures_the_risk_in_its_own_coordinates():
    torch.manual_seed(4)
    config = PlannerConfig(horizon=4, depth=1, samples=20_000, rho=0.5)
    doubled = RiskMetric(torch.tensor([0.5]), torch.tensor([[2.0]]))  # z = 2 (s - 0.5)
    plan = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config,
                   metric=doubled).plan(torch.zeros(20_000, 1))
    steps = torch.arange(1, 5, dtype=torch.float32)
    for index, direction in enumerate((1.0, -1.0)):
        mean, variance = 2 * (direction * steps - 0.5), 4 * 0.01 * steps
        target = 2 * (2.0 - 0.5)  # the preferred state mapped the same way; its std stays 1
        expected = 0.5 * (variance + (mean - target) ** 2 - 1 - torch.log(variance))
        torch.testing.assert_close(plan.levels[0]["risk"][index], expected, rtol=0.02, atol=0.02)
    identity = RiskMetric(torch.zeros(1), torch.eye(1))
    torch.manual_seed(5)
    with_identity = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config,
                            metric=identity).plan(torch.zeros(20_000, 1)).G
    torch.manual_seed(5)
    without = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config).plan(
        torch.zeros(20_000, 1)).G
    torch.testing.assert_close(with_identity, without)
    reference = loop_root_G(Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config,
                                    metric=doubled), torch.zeros(20_000, 1))
    torch.testing.assert_close(plan.G, reference, rtol=0.01, atol=0.05)


def test_whitening_gives_the_states_zero_mean_and_identity_covariance():
    torch.manual_seed(6)
    mixing = torch.tensor([[3.0, 0.0, 0.0], [1.0, 0.2, 0.0], [0.5, -1.0, 0.05]])
    states = torch.randn(5000, 3) @ mixing.T + torch.tensor([1.0, -2.0, 0.5])
    metric = RiskMetric.whitening(states)
    whitened = metric(states)
    torch.testing.assert_close(whitened.mean(0), torch.zeros(3), atol=1e-4, rtol=0)
    torch.testing.assert_close(torch.cov(whitened.T), torch.eye(3), atol=1e-3, rtol=0)
    assert RiskMetric.from_json(metric.to_json(), 3).matrix.shape == (3, 3)
    with pytest.raises(ValueError, match="a risk metric for 4 states"):
        RiskMetric.from_json(metric.to_json(), 4)
    with pytest.raises(ValueError, match="the risk metric must be for 1 state dimensions"):
        Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, metric=metric)
    with pytest.raises(ValueError, match="T > S"):
        RiskMetric.whitening(states[:3])
    # a direction flatter than the floor is scaled by 1/sqrt(floor), not blown up
    flat = torch.cat([states[:, :2], torch.full((5000, 1), 0.3)], 1)
    scales = torch.linalg.svdvals(RiskMetric.whitening(flat, floor=0.01).matrix)
    assert float(scales.max()) == pytest.approx(10.0, rel=1e-3)


@pytest.mark.parametrize(("policies", "samples"), [(2, 100), (3, 7)])
def test_one_decision_calls_the_transition_k_times_d_times(policies, samples):
    model = LinearGaussian()
    config = PlannerConfig(horizon=5, depth=3, samples=samples)
    plan = Planner(model, discrete_policies(policies), PREFERENCE, config).plan(
        torch.zeros(samples, 1)
    )
    assert model.transition_calls == 5 * 3
    assert [len(level["G"]) for level in plan.levels] == [policies, policies**2, policies**3]
    assert plan.levels[0]["risk"].shape == (policies, 5)


def test_children_are_weighted_by_softmax_of_minus_gamma_g():
    torch.manual_seed(1)
    config = PlannerConfig(horizon=3, depth=2, samples=50, gamma=0.7)
    plan = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config).plan(
        torch.zeros(50, 1)
    )
    first, second = plan.levels
    children = second["G"].reshape(2, 2)
    weights = torch.softmax(-0.7 * children, dim=1)
    torch.testing.assert_close(first["G"], first["local"] + (weights * children).sum(1))
    torch.testing.assert_close(plan.G, first["G"])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"horizon": 0}, r"horizon \(K\)"),  # named as the paper and testbed run's flags
        ({"depth": 0}, r"depth \(D\)"),
        ({"samples": 0}, r"samples \(N\)"),
        ({"rho": 0.0}, "rho"),
        ({"rho": -1.0}, "rho"),
        ({"selection": "max"}, "selection"),
        ({"state_statistics": "median"}, "state_statistics"),
        ({"risk": "entropy"}, "risk must be"),
    ],
)
def test_invalid_settings_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, PlannerConfig(**change))


def test_a_preference_of_the_wrong_size_is_refused():
    with pytest.raises(ValueError, match="the preference must have 1 state dimensions"):
        Planner(
            LinearGaussian(),
            discrete_policies(2),
            Gaussian(torch.zeros(3), torch.ones(3)),
            PlannerConfig(),
        )


def test_agent_acts_from_observations_alone():
    import gymnasium as gym
    import numpy as np

    from training.agent import ActiveInferenceAgent
    from training.model import StateSpaceModel

    space = gym.spaces.Box(-2, 2, (1,), np.float32)
    model = StateSpaceModel(space, gym.spaces.Discrete(2))
    agent = ActiveInferenceAgent(model, Gaussian(torch.zeros(4), torch.ones(4)),
                                 gym.spaces.Discrete(2), PlannerConfig(horizon=2, depth=2,
                                                                       samples=5))
    actions = {agent.act(np.array([x], np.float32)) for x in np.linspace(-1, 1, 5)}
    assert actions <= {0, 1}
    assert agent.last_plan.G.shape == (2,)
    beliefs = []
    for x in (-1.0, 1.0):  # the belief, and so the plan, follows what was observed
        agent.reset()
        agent.act(np.array([x], np.float32))
        beliefs.append(agent.last_posterior.mean.clone())
    assert not torch.allclose(beliefs[0], beliefs[1])


def test_batched_tree_agrees_with_the_branch_by_branch_reference():
    torch.manual_seed(1)
    config = PlannerConfig(horizon=3, depth=3, samples=20_000, rho=0.5, gamma=0.3)
    planner = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config)
    batched = planner.plan(torch.zeros(20_000, 1)).G
    reference = loop_root_G(planner, torch.zeros(20_000, 1))
    torch.testing.assert_close(batched, reference, rtol=0.01, atol=0.05)


@pytest.mark.parametrize("config", [{}, {"hidden_layers": 3, "hidden_size": 32},
                                    {"recurrent_size": 8}])
def test_the_fused_rollout_is_the_transition_sampled_step_by_step(config):
    import gymnasium as gym
    import numpy as np

    from training.model import ModelConfig, StateSpaceModel

    torch.manual_seed(0)
    model = StateSpaceModel(gym.spaces.Box(-np.inf, np.inf, (1,), np.float32),
                            gym.spaces.Discrete(2), ModelConfig(**config))
    state, action = torch.randn(50, model.state_dim), torch.eye(2)[torch.randint(2, (50,))]
    noise = torch.randn(7, 50, model.state_dim)
    with torch.no_grad():
        fused = model.sample_rollout(state, action, 7, noise)
        expected = []
        for step in range(7):
            prior = model.transition(state, action)
            state = prior.mean + prior.std * noise[step]
            expected.append(state)
    torch.testing.assert_close(fused, torch.stack(expected))


def test_batched_tree_on_a_network_model_agrees_with_the_reference():
    import gymnasium as gym
    import numpy as np

    from training.model import ModelConfig, StateSpaceModel

    torch.manual_seed(3)
    model = StateSpaceModel(gym.spaces.Box(-np.inf, np.inf, (1,), np.float32),
                            gym.spaces.Discrete(2), ModelConfig()).eval()
    preference = Gaussian(torch.full((4,), 0.5), torch.ones(4))
    config = PlannerConfig(horizon=3, depth=2, samples=20_000, rho=0.5)
    planner = Planner(model, discrete_policies(2), preference, config)
    belief = 0.1 * torch.randn(20_000, 4)
    batched = planner.plan(belief).G  # through the fused rollout
    reference = loop_root_G(planner, belief)  # model.transition step by step
    torch.testing.assert_close(batched, reference, rtol=0.01, atol=0.05)


def test_levels_report_the_spread_that_the_ambiguity_is_the_entropy_of():
    torch.manual_seed(2)
    config = PlannerConfig(horizon=4, depth=2, samples=500, rho=0.25)
    plan = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config).plan(
        torch.zeros(500, 1)
    )
    for level in plan.levels:
        # one observation dimension: H = log(2 pi e variance) / 2, and ambiguity is H / rho
        expected = 0.5 * torch.log(2 * math.pi * math.e * level["observation_variance"])
        assert torch.allclose(level["entropy"], expected, atol=1e-4)
        assert torch.allclose(level["ambiguity"], level["entropy"] / 0.25)
    # the belief spreads as it is rolled forward, so later steps are less certain
    variance = plan.levels[0]["observation_variance"]
    assert bool((variance[:, -1] > variance[:, 0]).all())


def test_decoding_a_levels_steps_in_chunks_changes_nothing(monkeypatch):
    import gymnasium as gym
    import numpy as np

    import training.planner as planner_module
    from training.model import ModelConfig, StateSpaceModel

    torch.manual_seed(3)
    model = StateSpaceModel(gym.spaces.Box(0, 255, (16, 16, 3), np.uint8), gym.spaces.Discrete(3),
                            ModelConfig(state_size=4, hidden_size=16, hidden_layers=1,
                                        image_size=16, encoder_channels=(4, 8),
                                        decoder_channels=(8, 4), encoder_hidden=16)).eval()
    preference = Gaussian(torch.zeros(4), torch.ones(4))
    config = PlannerConfig(horizon=4, depth=2, samples=2, rho=1e-4)
    plans = []
    for batch in (10_000, 5):  # all steps at once; fewer images than one step's per call
        monkeypatch.setattr(planner_module, "DECODE_BATCH", batch)
        torch.manual_seed(4)
        plans.append(Planner(model, discrete_policies(3), preference, config).plan(
            torch.zeros(2, 4)))
    assert torch.allclose(plans[0].G, plans[1].G)
    for whole, chunked in zip(plans[0].levels, plans[1].levels, strict=True):
        assert torch.allclose(whole["observation_means"], chunked["observation_means"])
        assert whole["observation_means"].shape[:2] == whole["risk"].shape


def test_explain_averages_the_observation_spread_over_every_leaf_policys_whole_path():
    import re

    torch.manual_seed(2)
    config = PlannerConfig(horizon=3, depth=2, samples=20_000, rho=0.5)
    plan = Planner(LinearGaussian(), discrete_policies(2), PREFERENCE, config).plan(
        torch.zeros(20_000, 1))
    line = next(row for row in explain(plan, ["up", "down"]).splitlines()
                if row.startswith("predicted-observation variance"))
    assert "the 4 policies' 6 steps" in line
    variance, entropy = (float(x) for x in re.findall(r": (-?[0-9.]+)", line))
    # every leaf's path: state variance 0.01 t after t steps, plus the observation noise 0.04
    per_step = 0.04 + 0.01 * torch.arange(1, 7, dtype=torch.float32)
    assert abs(variance - float(per_step.mean())) < 0.002  # 0.075, not the 0.08 of all branches
    expected_entropy = float((0.5 * torch.log(2 * math.pi * math.e * per_step)).mean())
    assert abs(entropy - expected_entropy) < 0.01


@pytest.mark.parametrize("fused", [True, False])
def test_a_seeded_planner_imagines_the_same_whatever_else_draws_from_torch(fused):
    """Its transition and observation noise come from its generator, not torch's global
    one, so a cell's evaluation does not depend on what ran before it in the process."""
    import gymnasium as gym
    import numpy as np

    from training.model import ModelConfig, StateSpaceModel

    torch.manual_seed(0)
    model = StateSpaceModel(gym.spaces.Box(-np.inf, np.inf, (1,), np.float32),
                            gym.spaces.Discrete(3), ModelConfig()).eval()
    if not fused:  # model.transition step by step
        model.sample_rollout = None
    config = PlannerConfig(horizon=3, depth=2, samples=50, rho=0.5)
    belief = torch.randn(50, model.state_dim)

    def plan_after(global_draws: int) -> torch.Tensor:
        planner = Planner(model, discrete_policies(3), Gaussian(torch.zeros(model.state_dim),
                                                                torch.ones(model.state_dim)),
                          config, generator=torch.Generator().manual_seed(7))
        torch.randn(global_draws)
        return planner.plan(belief).G

    first, second = plan_after(1), plan_after(1000)
    assert torch.equal(first, second)
    other = Planner(model, discrete_policies(3), Gaussian(torch.zeros(model.state_dim),
                                                          torch.ones(model.state_dim)),
                    config, generator=torch.Generator().manual_seed(8)).plan(belief).G
    assert not torch.equal(first, other)  # the noise is drawn, not absent


class NoisyUphill(LinearGaussian):
    """Going up nears the preferred state 2 but is seen through noise that grows as e^s, so
    the risk prefers up and, with enough weight on it, the ambiguity prefers down."""

    def likelihood(self, state):
        return Gaussian(state, 0.2 * torch.exp(state))


def _uphill_plan(rho: float, depth: int = 2):
    config = PlannerConfig(horizon=4, depth=depth, samples=2_000, rho=rho)
    return Planner(NoisyUphill(), discrete_policies(2), PREFERENCE, config,
                   generator=torch.Generator().manual_seed(3)).plan(torch.zeros(2_000, 1))


def test_root_G_at_another_rho_is_what_planning_at_that_rho_gives():
    plan = _uphill_plan(0.5)
    assert torch.equal(root_G_at(plan, 0.5), plan.G)
    for rho in (0.05, 5.0):  # the same seed imagines the same trajectories at any rho
        assert torch.allclose(root_G_at(plan, rho), _uphill_plan(rho).G, rtol=1e-5)
    risk_alone = root_G_at(plan, math.inf)
    assert torch.allclose(risk_alone, root_G_at(plan, 1e12), rtol=1e-5)
    assert not torch.allclose(risk_alone, plan.G)


def test_the_rho_sweep_shows_where_the_ambiguity_takes_over_the_choice():
    plan = _uphill_plan(0.5, depth=1)
    line = rho_sweep(plan, ["up", "down"])
    choices = dict(part.split(": ") for part in line.split(" at ", 1)[1].split(", "))
    # over 4 steps the ambiguity of up exceeds that of down by about 11 nats before 1/rho,
    # its risk is lower by 40 (closed form), so down wins for rho below about 0.28
    assert choices["rho=0.005"] == choices["rho=0.05"] == "down"
    assert choices["rho=0.5"] == "up (the given rho)"
    assert choices["rho=5"] == choices["rho=50"] == choices["risk alone"] == "up"
    assert line in explain(plan, ["up", "down"]).splitlines()


def _recorded_beliefs(model, dataset, samples: int) -> list[torch.Tensor]:
    """The filter's belief (``samples`` posterior draws) at every step of every episode: the
    decisions an agent acting along these episodes would plan from."""
    import numpy as np

    from testbed.datasets import open_dataset
    from training.data import action_vectors

    beliefs = []
    torch.manual_seed(0)
    with torch.no_grad():
        for episode in open_dataset(dataset).iterate_episodes():
            observations = torch.as_tensor(episode.observations)[None].expand(samples, -1, -1,
                                                                               -1, -1)
            actions = torch.as_tensor(action_vectors(np.asarray(episode.actions),
                                                     model.action_space))
            previous = torch.cat([torch.zeros(1, model.action_size), actions])[None]
            states = model.observe(observations, previous.expand(samples, -1, -1))["states"]
            beliefs += list(states.transpose(0, 1))  # (T, samples, S)
    return beliefs


def _debug_pixel_model(image_dataset, folder, samples: int):
    """A debug-preset model trained on the 16x16 image dataset, the filter's beliefs along its
    episodes (:func:`_recorded_beliefs`) and a preference at the first one."""
    import gymnasium as gym
    import numpy as np

    from training.trainer import load_model, preset, train

    space = gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)
    model_config, config = preset("debug", space)
    train(image_dataset, folder / "run", model_config, config, cache_root=folder / "cache")
    model = load_model(folder / "run", space, gym.spaces.Discrete(2))
    beliefs = _recorded_beliefs(model, image_dataset, samples=samples)
    return model, beliefs, Gaussian(beliefs[0].mean(0), torch.ones(model.state_dim))


class _ConstantAmbiguity(Planner):
    """A stub that skips the decodes: every branch gets the same ambiguity."""

    def _ambiguity(self, flat_states, branches):
        entropy, means, variance = super()._ambiguity(flat_states[:self.config.samples], 1)
        return (entropy.expand(branches), means.expand(branches, *means.shape[1:]),
                variance.expand(branches))


@pytest.mark.skipif(not torch.ops.mkldnn._is_mkldnn_bf16_supported(),
                    reason="needs a CPU with AVX-512 BF16 or AMX")
def test_bf16_decodes_choose_the_exact_policy_on_a_recorded_run(image_dataset, tmp_path):
    """The bf16 ambiguity picks the policy exact eq. 10 picks on >= 95% of the decisions along
    the recorded episodes, at rho=1e-4 (the ambiguity decides) and rho=1; a planner whose
    ambiguity is a constant does not, so the check can fail."""
    import numpy as np

    model, beliefs, preference = _debug_pixel_model(image_dataset, tmp_path, samples=2)
    agreement = {}
    for rho in (1e-4, 1.0):
        settings = dict(horizon=5, depth=2, samples=2, rho=rho)
        chosen = {}
        for name, kind, precision in (("exact", Planner, "fp32"), ("bf16", Planner, "bf16"),
                                      ("constant", _ConstantAmbiguity, "fp32")):
            planner = kind(model, discrete_policies(2), preference,
                           PlannerConfig(**settings, precision=precision))
            chosen[name] = []
            for index, belief in enumerate(beliefs):
                planner.generator = torch.Generator().manual_seed(index)  # the same noise
                chosen[name].append(planner.plan(belief).action_index)
        agreement[rho] = {name: float(np.mean(np.equal(chosen[name], chosen["exact"])))
                          for name in ("bf16", "constant")}
    assert len(beliefs) >= 40
    assert all(scores["bf16"] >= 0.95 for scores in agreement.values()), agreement
    assert agreement[1e-4]["constant"] < 0.95, agreement


def test_decoding_a_third_of_the_steps_agrees_with_eq_10_as_eq_10_agrees_with_itself(
        image_dataset, tmp_path):
    """--ambiguity-stride 5 (steps 1, 5 and 10 of K=10 decoded, the rest interpolated) picks
    the policy exact eq. 10 picks at least as often as exact eq. 10 with other Monte Carlo
    noise does, at rho=1e-4 (the ambiguity decides) and rho=1. That is the bar an
    approximation that decodes other samples can meet: here exact eq. 10 agrees with itself on
    about half the decisions (N=4), so the issue's 95% is out of any such method's reach. The
    constant-ambiguity stub falls below the bar at rho=1e-4."""
    import numpy as np

    model, beliefs, preference = _debug_pixel_model(image_dataset, tmp_path, samples=4)
    agreement = {}
    for rho in (1e-4, 1.0):
        settings = dict(horizon=10, depth=2, samples=4, rho=rho)
        chosen = {}
        for name, kind, stride, noise in (("exact", Planner, 1, 0),
                                          ("exact, other noise", Planner, 1, 10_000),
                                          ("stride", Planner, 5, 0),
                                          ("constant", _ConstantAmbiguity, 1, 0)):
            planner = kind(model, discrete_policies(2), preference,
                           PlannerConfig(**settings, ambiguity_stride=stride))
            chosen[name] = []
            for index, belief in enumerate(beliefs):
                planner.generator = torch.Generator().manual_seed(index + noise)
                chosen[name].append(planner.plan(belief).action_index)
        agreement[rho] = {name: float(np.mean(np.equal(chosen[name], chosen["exact"])))
                          for name in ("exact, other noise", "stride", "constant")}
    assert all(scores["stride"] >= scores["exact, other noise"]
               for scores in agreement.values()), agreement
    assert agreement[1e-4]["constant"] < agreement[1e-4]["exact, other noise"], agreement


def test_a_stride_decodes_only_its_steps_and_spreads_their_entropy(monkeypatch):
    """K=6, stride 4: steps 1, 4 and 6 decoded; the entropy of steps 2, 3 and 5 is linear
    between theirs."""
    class Widening(LinearGaussian):  # the observation noise grows away from 0
        def likelihood(self, state):
            return Gaussian(state, 0.2 + state.abs())

    decoded = []
    settings = dict(horizon=6, depth=1, samples=3, ambiguity="expected")  # no draws
    planner = Planner(Widening(), discrete_policies(2), PREFERENCE,
                      PlannerConfig(**settings, ambiguity_stride=4))
    exact = Planner(Widening(), discrete_policies(2), PREFERENCE, PlannerConfig(**settings))
    original = Planner._ambiguity

    def counting(self, flat_states, branches):
        decoded.append(branches)
        return original(self, flat_states, branches)

    monkeypatch.setattr(Planner, "_ambiguity", counting)
    planner.generator, exact.generator = (torch.Generator().manual_seed(0) for _ in range(2))
    strided = planner.plan(torch.zeros(3, 1)).levels[0]["entropy"]
    full = exact.plan(torch.zeros(3, 1)).levels[0]["entropy"]
    assert decoded[0] == 3 * 2  # three steps of two branches, in one chunk
    expected = full.clone()
    expected[:, 1] = (2 * full[:, 0] + full[:, 3]) / 3
    expected[:, 2] = (full[:, 0] + 2 * full[:, 3]) / 3
    expected[:, 4] = (full[:, 3] + full[:, 5]) / 2
    torch.testing.assert_close(strided, expected)
