"""Rows of the learner: training sequences per second per preset, planner decisions, and
the cost and size of Rerun recordings."""

from __future__ import annotations

import copy
import dataclasses
import functools
import os
import pathlib
import tempfile
import time

import gymnasium as gym
import numpy as np
import torch

from tasks.racing import PAPER_ACTIONS
from testbed import datasets, generation, rendering
from testbed.bench.rows import ratio_row, row, torch_threads
from testbed.episodes import run_episode
from training import trainer
from training.agent import ActiveInferenceAgent
from training.model import Gaussian, ModelConfig, StateSpaceModel
from training.planner import Planner, PlannerConfig, discrete_policies, loop_root_G
from viz.recording import RunRecorder, camera_view


def _keep_rate(rates: list[float], step: int, metrics: dict, model) -> None:
    rates.append(metrics["sequences_per_second"])


def training_rows(env_id: str, repeats: int, presets=("paper", "cpu", "debug"),
                  steps: int = 5) -> list[dict]:
    """Training sequences/s per preset, on small state and pixel datasets of ``env_id``:
    ``repeats`` windows of ``steps`` optimiser steps (one for the paper preset on pixels)
    after a first window, which warms up, is left out. Pixels train in float32 and, where
    the CPU has bfloat16 kernels, in bf16 as well, with the ratio of the two."""
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for mode in ("state", "pixels"):
            data = pathlib.Path(folder) / mode
            generation.generate(data, datasets.GenerationRequest(
                env_id, 4, "switching", 0, env_kwargs={"obs_mode": mode}))
            space = datasets.open_dataset(data).observation_space
            for name in presets:
                rates = {}
                for precision in _precisions(mode):
                    model_config, train_config = trainer.preset(name, space)
                    window = 1 if (name == "paper" and mode == "pixels") else steps
                    train_config = dataclasses.replace(
                        train_config, steps=window * (repeats + 1), log_every=window,
                        # saves only after the last window: a checkpoint is not a training step
                        checkpoint_every=window * (repeats + 1), snapshot_every=0,
                        precision=precision)
                    rates[precision] = []
                    trainer.train(data, pathlib.Path(folder) / f"run-{mode}-{name}-{precision}",
                                  model_config, train_config,
                                  cache_root=pathlib.Path(folder) / "cache",
                                  logger=functools.partial(_keep_rate, rates[precision]))
                    rates[precision] = rates[precision][1:]
                    shown = "" if precision == "fp32" else f", {precision}"
                    rows.append(row(f"{env_id} train {mode}, preset {name} "
                                    f"({train_config.batch_size}x{train_config.sequence_length})"
                                    f"{shown}", "sequences/s", rates[precision], renderer="n/a",
                                    cpu=f"torch threads {torch_threads()}"))
                if "bf16" in rates:
                    rows.append(ratio_row(f"{env_id} train {mode}, preset {name}, bf16/fp32",
                                          rates["bf16"], rates["fp32"], renderer="n/a",
                                          cpu=f"torch threads {torch_threads()}"))
    return rows


def _precisions(mode: str) -> tuple[str, ...]:
    """fp32, and bf16 for pixels where the CPU runs it natively."""
    if mode == "pixels" and torch.ops.mkldnn._is_mkldnn_bf16_supported():
        return ("fp32", "bf16")
    return ("fp32",)


def _decision_ms(plan, repeats: int, decisions: int) -> list[float]:
    samples = []
    plan()  # warm up
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(decisions):
            plan()
        samples.append((time.perf_counter() - start) / decisions * 1e3)
    return samples


class _StepByStep:
    """A model seen without its fused ``sample_rollout``: the planner then samples
    ``transition`` once per imagined step."""
    def __init__(self, model):
        self.model, self.state_dim, self.is_image = model, model.state_dim, model.is_image

    def transition(self, state, action):
        return self.model.transition(state, action)

    def likelihood(self, state):
        return self.model.likelihood(state)


def planner_rows(repeats: int, cpu: str) -> list[dict]:
    """One decision of eq. 10: the paper's mountain-car settings (K=30, D=3, N=100, two
    policies), batched and branch by branch, and a racing decision (K=10, D=2, N=2, three
    policies, decoding 96x96 pixels with the table-A1 decoder). Untrained weights: the cost
    does not depend on them. Part of the command-line layer (imports training lazily)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rows = []
    try:
        with torch.no_grad():
            model = StateSpaceModel(gym.spaces.Box(-np.inf, np.inf, (1,), np.float32),
                                    gym.spaces.Discrete(2), ModelConfig()).eval()
            preference = Gaussian(torch.zeros(4), torch.ones(4))
            planner = Planner(model, discrete_policies(2), preference,
                              PlannerConfig(horizon=30, depth=3, samples=100))
            belief = torch.randn(100, 4)
            stepwise = Planner(_StepByStep(model), discrete_policies(2), preference,
                               planner.config)
            batched, unfused, looped = [], [], []
            for _ in range(repeats):  # interleaved, so that all three see the same machine
                batched += _decision_ms(lambda: planner.plan(belief), 1, 10)
                unfused += _decision_ms(lambda: stepwise.plan(belief), 1, 10)
                looped += _decision_ms(lambda: loop_root_G(planner, belief), 1, 3)
            name = "decision, mountain car K=30 D=3 N=100 P=2"
            rows.append(row(f"{name}, batched", "ms", batched, renderer="n/a", cpu=cpu))
            rows.append(row(f"{name}, unfused rollout", "ms", unfused,
                             renderer="n/a", cpu=cpu))
            rows.append(ratio_row(f"{name}, unfused/fused", unfused, batched,
                                   renderer="n/a", cpu=cpu))
            rows.append(row(f"{name}, branch by branch", "ms", looped, renderer="n/a", cpu=cpu))
            rows.append(ratio_row(f"{name}, loop/batched", looped, batched,
                                   renderer="n/a", cpu=cpu))
            finer = Planner(model, discrete_policies(2), preference,  # the same 90 steps
                            PlannerConfig(horizon=15, depth=6, samples=100))
            rows.append(row("decision, mountain car K=15 D=6 N=100 P=2, batched", "ms",
                             _decision_ms(lambda: finer.plan(belief), repeats, 3),
                             renderer="n/a", cpu=cpu))
            pixels = StateSpaceModel(gym.spaces.Box(0, 255, (96, 96, 3), np.uint8),
                                     gym.spaces.Box(np.array([-1, 0, 0], np.float32),
                                                    np.array([1, 1, 1], np.float32)),
                                     ModelConfig(state_size=16, hidden_size=128,
                                                 hidden_layers=1)).eval()
            planner = Planner(pixels, torch.tensor(PAPER_ACTIONS),
                              Gaussian(torch.zeros(16), torch.ones(16)),
                              PlannerConfig(horizon=10, depth=2, samples=2, rho=1e-4))
            belief = torch.randn(2, 16)
            racing = _decision_ms(lambda: planner.plan(belief), repeats, 2)
            rows.append(row("decision, racing K=10 D=2 N=2 P=3, 240 decodes", "ms", racing,
                            renderer="n/a (table-A1 decoder, 64x64)", cpu=cpu))
            rows += _racing_precision_rows(repeats, cpu)
            rows += _pixel_mountain_car_rows(repeats, cpu)
            if torch.cuda.is_available():
                rows += _gpu_planner_rows(model, pixels, repeats,
                                          functools.partial(planner.plan, belief), cpu)
    finally:
        torch.set_num_threads(threads)
    return rows


def _racing_precision_rows(repeats: int, cpu: str) -> list[dict]:
    """A racing decision with the ``cpu`` preset's model, its decodes in float32 and, where
    the CPU has bfloat16 kernels, in bf16 (``testbed run --precision bf16``), interleaved."""
    space = gym.spaces.Box(0, 255, (96, 96, 3), np.uint8)
    model_config, _ = trainer.preset("cpu", space, "testbed/RacingDiscrete-v0")
    model = StateSpaceModel(space, gym.spaces.Discrete(3), model_config).eval()
    preference = Gaussian(torch.zeros(model.state_dim), torch.ones(model.state_dim))
    belief = torch.randn(2, model.state_dim)
    precisions = ("fp32", "bf16") if torch.ops.mkldnn._is_mkldnn_bf16_supported() else ("fp32",)
    planners = {precision: Planner(model, discrete_policies(3), preference, PlannerConfig(
        horizon=10, depth=2, samples=2, rho=1e-4, precision=precision))
        for precision in precisions}
    samples = {precision: [] for precision in precisions}
    for _ in range(repeats):
        for precision, planner in planners.items():
            samples[precision] += _decision_ms(lambda planner=planner: planner.plan(belief), 1, 3)
    name = "decision, racing K=10 D=2 N=2 P=3, cpu preset"
    rows = [row(f"{name}, {precision}", "ms", values, renderer="n/a (cpu-preset decoder)",
                cpu=cpu) for precision, values in samples.items()]
    if "bf16" in samples:
        rows.append(ratio_row(f"{name}, fp32/bf16", samples["fp32"], samples["bf16"],
                              renderer="n/a", cpu=cpu))
    return rows


def _pixel_mountain_car_rows(repeats: int, cpu: str) -> list[dict]:
    """A mountain-car decision from its 64x64 side view with the ``cpu`` preset's model
    (K=30, D=3, N=10: 4,200 decodes), in bf16 where the CPU has it, decoding every step (eq. 10
    exact) and with ``--ambiguity-stride 5`` (steps 1, 5, 10, ... 30: 1,120 decodes)."""
    space = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    model_config, _ = trainer.preset("cpu", space, "testbed/MountainCar-v1")
    model = StateSpaceModel(space, gym.spaces.Discrete(2), model_config).eval()
    preference = Gaussian(torch.zeros(model.state_dim), torch.ones(model.state_dim))
    belief = torch.randn(10, model.state_dim)
    precision = "bf16" if torch.ops.mkldnn._is_mkldnn_bf16_supported() else "fp32"
    planners = {stride: Planner(model, discrete_policies(2), preference, PlannerConfig(
        horizon=30, depth=3, samples=10, precision=precision, state_statistics="moments",
        ambiguity_stride=stride)) for stride in (1, 5)}
    samples = {stride: [] for stride in planners}
    for _ in range(repeats):
        for stride, planner in planners.items():
            samples[stride] += _decision_ms(lambda planner=planner: planner.plan(belief), 1, 1)
    name = f"decision, mountain car pixels 64x64 K=30 D=3 N=10 P=2, cpu preset, {precision}"
    return [row(f"{name}, stride 1 (exact)", "ms", samples[1], renderer="n/a", cpu=cpu),
            row(f"{name}, stride 5", "ms", samples[5], renderer="n/a", cpu=cpu),
            ratio_row(f"{name}, stride 1/5", samples[1], samples[5], renderer="n/a", cpu=cpu)]


def _gpu_planner_rows(model, pixels, repeats: int, racing_on_cpu, cpu: str) -> list[dict]:
    """The mountain-car (K=15 D=6) and racing decisions planned on the GPU, and the racing
    decision's CPU/GPU ratio (a plan ends by copying its levels to the CPU, so each
    timed decision has finished on the device)."""
    gpu = torch.cuda.get_device_name()
    car = Planner(copy.deepcopy(model).cuda(), discrete_policies(2),
                  Gaussian(torch.zeros(4), torch.ones(4)),
                  PlannerConfig(horizon=15, depth=6, samples=100))
    belief = torch.randn(100, 4)
    rows = [row("decision, mountain car K=15 D=6 N=100 P=2, batched, cuda", "ms",
                 _decision_ms(lambda: car.plan(belief), repeats, 3), renderer="n/a",
                 cpu=cpu, gpu=gpu)]
    racing = Planner(copy.deepcopy(pixels).cuda(), torch.tensor(PAPER_ACTIONS),
                     Gaussian(torch.zeros(16), torch.ones(16)),
                     PlannerConfig(horizon=10, depth=2, samples=2, rho=1e-4))
    belief = torch.randn(2, 16)
    on_cpu, on_gpu = [], []
    for _ in range(repeats):  # interleaved, so that each repeat's ratio saw one machine
        on_cpu += _decision_ms(racing_on_cpu, 1, 2)
        on_gpu += _decision_ms(lambda: racing.plan(belief), 1, 5)
    rows.append(row("decision, racing K=10 D=2 N=2 P=3, 240 decodes, cuda", "ms", on_gpu,
                     renderer="n/a (table-A1 decoder, 64x64)", cpu=cpu, gpu=gpu))
    rows.append(ratio_row("decision, racing, cpu/cuda", on_cpu, on_gpu,
                           renderer="n/a", cpu=cpu, gpu=gpu))
    return rows


def _agent_seconds(env, agent, recorder, steps: int, seed: int) -> float:
    """Wall time of ``steps`` agent steps (act, env step, and logging when ``recorder``),
    episode after episode through the driver; the clock starts after the first reset."""
    clock = []

    def begin(observation, info) -> None:
        agent.reset()
        if not clock:
            if recorder is not None:
                recorder.begin_episode(seed)
            clock.append(time.perf_counter())

    def logged(step, observation, action) -> None:
        if recorder is not None:
            physics = env.unwrapped.physics
            recorder.log_step(observation, agent)
            recorder.log_scene(physics.model, physics.data, **camera_view(env, observation))

    done = 0
    while done < steps:
        done += run_episode(env, agent.act, seed=None if done else seed, on_reset=begin,
                            before_step=logged, max_steps=steps - done).steps
    return time.perf_counter() - clock[0]


def recording_rows(repeats: int, cpu: str, steps: int = 40, pixel_steps: int = 1000) -> list[dict]:
    """What Rerun logging (``testbed run --rrd``, plan panels every 10th decision, the scene)
    costs: a mountain-car run with the paper's planner (K=30, D=3, N=100), with and without the
    recorder, and the size of a ``pixel_steps``-step 64x64 racing recording. Untrained models:
    the cost does not depend on the weights."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rows = []
    try:
        env = gym.make("testbed/MountainCar-v1")
        model = StateSpaceModel(env.observation_space, env.action_space, ModelConfig()).eval()
        agent = ActiveInferenceAgent(model, Gaussian(torch.zeros(4), torch.ones(4)),
                                     env.action_space, PlannerConfig(30, 3, 100))
        plain, logged = [], []
        with tempfile.TemporaryDirectory() as folder:
            for repeat in range(repeats):
                plain.append(_agent_seconds(env, agent, None, steps, repeat) / steps * 1e3)
                recorder = RunRecorder(model, ["0", "1"], path=f"{folder}/{repeat}.rrd")
                logged.append(_agent_seconds(env, agent, recorder, steps, repeat) / steps * 1e3)
                recorder.close()
        env.close()
        name = "run, mountain car K=30 D=3 N=100"
        rows.append(row(f"{name}, no recording", "ms/step", plain, renderer="n/a", cpu=cpu))
        rows.append(row(f"{name}, --rrd", "ms/step", logged, renderer="n/a", cpu=cpu))
        rows.append(row(f"{name}, --rrd overhead", "%",
                         [(b / a - 1) * 100 for a, b in zip(plain, logged, strict=True)],
                         renderer="n/a", cpu=cpu))
        env = gym.make("testbed/RacingDiscrete-v0", obs_mode="pixels", image_size=64)
        model = StateSpaceModel(env.observation_space, env.action_space,
                                ModelConfig(state_size=16, hidden_size=128,
                                            hidden_layers=1)).eval()
        agent = ActiveInferenceAgent(model, Gaussian(torch.zeros(16), torch.ones(16)),
                                     env.action_space, PlannerConfig(1, 1, 2, rho=1e-4))
        with tempfile.TemporaryDirectory() as folder:
            path = f"{folder}/racing.rrd"
            recorder = RunRecorder(model, ["forward", "left", "right"], path=path)
            _agent_seconds(env, agent, recorder, pixel_steps, 0)
            recorder.close()
            size = os.path.getsize(path) / 2**20
        env.close()
        rows.append(row(f"recording, {pixel_steps}-step racing pixel run 64x64", "MB",
                         [size], renderer=str(rendering.gl_info()), cpu=cpu))
    finally:
        torch.set_num_threads(threads)
    return rows
