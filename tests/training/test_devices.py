"""Where the model trains and the agent plans (``--device``). The CPU cases run everywhere;
the CUDA ones run where torch sees a GPU (a lent device machine), and are skipped in CI."""

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

from training.devices import check_device_name, describe_device, resolve_device
from training.model import Gaussian, ModelConfig, StateSpaceModel
from training.planner import Planner, PlannerConfig, discrete_policies

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.mark.parametrize("name", ["auto", "cpu", "cuda", "cuda:0", "cuda:12"])
def test_device_names_are_accepted(name):
    assert check_device_name(name) == name


@pytest.mark.parametrize("name", ["gpu", "CPU", "cuda:", "cuda:x", "mps", "", None])
def test_other_device_names_are_refused_with_the_names_that_are_accepted(name):
    with pytest.raises(ValueError, match="device must be auto, cpu, cuda or cuda:N"):
        check_device_name(name)


def test_auto_is_the_gpu_when_torch_sees_one_else_the_cpu():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected == resolve_device(None).type
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert describe_device("cpu") == {"type": "cpu"}


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_a_gpu_torch_does_not_see_is_refused():
    with pytest.raises(ValueError, match=r"device cuda:1: torch .* sees no CUDA device on this "
                                         r"machine; use cpu or auto"):
        resolve_device("cuda:1")


def _car_model(seed: int = 0) -> StateSpaceModel:
    torch.manual_seed(seed)
    return StateSpaceModel(gym.spaces.Box(-np.inf, np.inf, (1,), np.float32),
                           gym.spaces.Discrete(2), ModelConfig()).eval()


@needs_cuda
def test_a_plan_on_the_gpu_is_the_cpu_plan_and_comes_back_on_the_cpu():
    model = _car_model()
    preference = Gaussian(torch.full((4,), 0.5), torch.ones(4))
    config = PlannerConfig(horizon=5, depth=3, samples=200, rho=0.5)
    belief = 0.1 * torch.randn(200, 4)
    plans = []
    for placed in (model, copy.deepcopy(model).cuda()):
        planner = Planner(placed, discrete_policies(2), preference, config,
                          generator=torch.Generator().manual_seed(7))
        plans.append(planner.plan(belief))
    on_cpu, on_gpu = plans
    torch.testing.assert_close(on_gpu.G, on_cpu.G, rtol=1e-4, atol=1e-3)
    assert on_gpu.action_index == on_cpu.action_index
    assert all(value.device.type == "cpu" for level in on_gpu.levels for value in level.values())


@needs_cuda
def test_an_agent_on_the_gpu_acts_as_on_the_cpu_and_leaves_the_callers_model_where_it_was():
    from training.agent import ActiveInferenceAgent

    model = _car_model(1)
    space = gym.spaces.Discrete(2)
    agents = [ActiveInferenceAgent(model, Gaussian(torch.zeros(4), torch.ones(4)), space,
                                   PlannerConfig(horizon=4, depth=2, samples=50), seed=3,
                                   device=device) for device in ("cpu", "cuda")]
    assert next(model.parameters()).device.type == "cpu"
    assert next(agents[1].model.parameters()).device.type == "cuda"
    for observation in np.linspace(-1.0, 0.4, 6, dtype=np.float32):
        acted = [agent.act(np.array([observation])) for agent in agents]
        torch.testing.assert_close(agents[1].last_plan.G, agents[0].last_plan.G,
                                   rtol=1e-3, atol=1e-2)
        assert acted[0] == acted[1]
        assert agents[1].last_posterior.mean.device.type == "cpu"
        assert agents[1].last_plan.G.device.type == "cpu"


@needs_cuda
def test_a_pixel_agent_plans_on_the_gpu_and_its_run_is_recorded(tmp_path):
    pytest.importorskip("mujoco")  # scripts/gpu_check.sh may run without the simulator
    pytest.importorskip("rerun")
    import tasks  # noqa: F401  (registers the ids)
    from training.agent import ActiveInferenceAgent
    from viz.recording import RunRecorder

    env = gym.make("testbed/RacingDiscrete-v0", obs_mode="pixels", image_size=64)
    torch.manual_seed(0)
    model = StateSpaceModel(env.observation_space, env.action_space,
                            ModelConfig(state_size=16, hidden_size=128, hidden_layers=1)).eval()
    agent = ActiveInferenceAgent(model, Gaussian(torch.zeros(16), torch.ones(16)),
                                 env.action_space, PlannerConfig(3, 2, 2, rho=1e-4),
                                 device="cuda")
    recorder = RunRecorder(model, ["forward", "left", "right"], path=str(tmp_path / "run.rrd"))
    observation, _ = env.reset(seed=0)
    recorder.begin_episode(0)
    for _ in range(5):
        action = agent.act(observation)
        recorder.log_step(observation, agent)
        observation, *_ = env.step(action)
    recorder.close()
    env.close()
    assert agent.belief.device.type == "cuda"
    assert (tmp_path / "run.rrd").stat().st_size > 0


@needs_cuda
def test_the_preference_helpers_and_the_reference_planner_take_a_model_on_the_gpu():
    from training.agent import posterior_states, smoothed_initial_states
    from training.evaluation import imagined_episode
    from training.planner import loop_root_G

    rng = np.random.default_rng(0)
    observations = rng.uniform(-1, 0.5, (12, 1)).astype(np.float32)
    actions = rng.integers(2, size=11)
    model = _car_model()
    on_gpu = copy.deepcopy(model).cuda()
    states = posterior_states(on_gpu, observations, actions)
    assert states.device.type == "cpu" and states.shape == (12, 4)  # the noise is the GPU's
    episode = (torch.as_tensor(observations), torch.nn.functional.one_hot(
        torch.as_tensor(actions), 2).float())
    assert smoothed_initial_states(on_gpu, states, [episode], 5).device.type == "cpu"
    assert imagined_episode(on_gpu, observations, actions, samples=4)["steps"] == 11
    planner = Planner(on_gpu, discrete_policies(2), Gaussian(torch.zeros(4), torch.ones(4)),
                      PlannerConfig(horizon=2, depth=1, samples=8, rho=0.5),
                      generator=torch.Generator().manual_seed(0))
    assert loop_root_G(planner, torch.zeros(8, 4)).shape == (2,)
