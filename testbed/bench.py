"""``testbed bench``: steps/s and frames/s on one core, medians over repeats.

Every row renders a fresh frame each step in pixel mode, names the scene's geom and
light counts and the GL renderer, and Gymnasium's own MountainCar-v0 is measured in
the same run as the reference.
"""

from __future__ import annotations

import copy
import functools
import gc
import json
import os
import pathlib
import statistics
import time

import gymnasium as gym

from testbed import rendering


def pin_to_one_core() -> str:
    """Run on a single CPU (llvmpipe is already single-threaded via LP_NUM_THREADS=0)."""
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"cpu{cpu}"
    return "unpinned"


def _rate(env: gym.Env, steps: int, seed: int) -> float:
    env.reset(seed=seed)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def _row(name, unit, samples, **extra) -> dict:
    return {"name": name, "unit": unit, "median": statistics.median(samples),
            "min": min(samples), "max": max(samples), "repeats": len(samples), **extra}


def _ratio_row(name, numerators, denominators, **extra) -> dict:
    """Repeat i's ratio of two measurements' i-th samples (taken side by side where the
    caller interleaves them, so that both saw the same machine), summarised as :func:`_row`
    summarises samples."""
    if len(numerators) != len(denominators):
        raise ValueError(f"a ratio pairs repeats: {len(numerators)} against {len(denominators)}")
    return _row(name, "x", [a / b for a, b in zip(numerators, denominators, strict=True)],
                **extra)


def _missing_row(name, unit, reason: str, **extra) -> dict:
    """A row that could not be measured: the same keys as :func:`_row`, with None values."""
    return {"name": name, "unit": unit, "median": None, "min": None, "max": None,
            "repeats": 0, "renderer": reason, **extra}


def _scene(env) -> dict:
    physics = getattr(env.unwrapped, "physics", None)
    return physics.counts() if physics is not None else {"geoms": 0, "lights": 0}


def memory_growth(env_id: str, resets: int, **kwargs) -> float:
    """Resident memory growth, in MB, over ``resets`` resets each followed by one render."""
    import psutil

    process = psutil.Process()
    env = gym.make(env_id, **kwargs)
    env.reset(seed=0)
    env.unwrapped.render_observation()
    gc.collect()
    before = process.memory_info().rss
    for episode in range(resets):
        env.reset(seed=episode)
        env.unwrapped.render_observation()
    gc.collect()
    env.close()
    return (process.memory_info().rss - before) / 1e6


def _bare_rollout_rate(request) -> float:
    """Frames/s of ``request``'s episodes rolled out as ``generate`` rolls them out (the same
    env, seeds, policy and action noise), nothing written: the reference. The env and its GL
    context are made before the clock starts, as ``generate`` makes them before its own."""
    from testbed import datasets

    datasets.rollout_episode(request, 0)  # makes the env the episodes share
    frames, start = 0, time.perf_counter()
    for index in range(request.episodes):
        frames += datasets.rollout_episode(request, index)[1].steps + 1
    return frames / (time.perf_counter() - start)


def generation_rows(env_id: str, episodes: int, repeats: int) -> list[dict]:
    """Bare rollouts against ``testbed generate`` with 1 and 2 workers, pixel observations."""
    import tempfile

    from testbed import datasets

    request = datasets.GenerationRequest(env_id, episodes, "switching", 0,
                                         env_kwargs={"obs_mode": "pixels"})
    bare, rates = [], {1: [], 2: []}
    for _ in range(repeats):
        bare.append(_bare_rollout_rate(request))
        for workers in rates:
            with tempfile.TemporaryDirectory() as folder:
                summary = datasets.generate(pathlib.Path(folder) / "data", request, workers=workers)
            rates[workers].append(summary["frames_per_second"])
    renderer = str(rendering.gl_info())
    rows = [_row(f"{env_id} rollouts, pixels, not written", "frames/s",
                 bare, renderer=renderer, cpu="one process")]
    for workers, samples in rates.items():
        ratio = statistics.median(samples) / statistics.median(bare)
        rows.append(_row(f"{env_id} generate, pixels, {workers} worker(s)", "frames/s", samples,
                         renderer=renderer, cpu=f"{workers} process(es)",
                         ratio_to_bare=round(ratio, 3)))
    rows.append(_ratio_row(f"{env_id} generate, 2 workers over 1", rates[2], rates[1],
                           renderer=renderer, cpu="2 processes"))
    return rows


def _keep_rate(rates: list[float], step: int, metrics: dict, model) -> None:
    rates.append(metrics["sequences_per_second"])


def training_rows(env_id: str, repeats: int, presets=("paper", "cpu", "debug"),
                  steps: int = 5) -> list[dict]:
    """Training sequences/s per preset, on small state and pixel datasets of ``env_id``:
    ``repeats`` windows of ``steps`` optimiser steps (one for the paper preset on pixels)
    after a first window, which warms up, is left out.

    Part of the command-line layer: it composes datasets and training, importing the
    latter lazily.
    """
    import tempfile

    import minari

    from testbed import datasets
    from training import trainer

    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for mode in ("state", "pixels"):
            data = pathlib.Path(folder) / mode
            datasets.generate(data, datasets.GenerationRequest(
                env_id, 4, "switching", 0, env_kwargs={"obs_mode": mode}))
            space = minari.MinariDataset(data).observation_space
            for name in presets:
                model_config, train_config = trainer.preset(name, space)
                window = 1 if (name == "paper" and mode == "pixels") else steps
                train_config.steps, train_config.log_every = window * (repeats + 1), window
                # saves only after the last window: a checkpoint is not a training step
                train_config.checkpoint_every = train_config.steps
                train_config.snapshot_every = 0
                rates: list[float] = []
                trainer.train(data, pathlib.Path(folder) / f"run-{mode}-{name}", model_config,
                              train_config, cache_root=pathlib.Path(folder) / "cache",
                              logger=functools.partial(_keep_rate, rates))
                rows.append(_row(f"{env_id} train {mode}, preset {name} "
                                 f"({train_config.batch_size}x{train_config.sequence_length})",
                                 "sequences/s", rates[1:], renderer="n/a",
                                 cpu=f"torch threads {torch_threads()}"))
    return rows


def racing_rows(env_id: str, steps: int, repeats: int, cpu: str) -> list[dict]:
    """Resets with a new track, and 96x96 step+render against Gymnasium's CarRacing-v3
    measured in the same process (which renders its 96x96 state every step)."""
    env = gym.make(env_id, obs_mode="pixels", image_size=96)
    env.reset(seed=0)
    reset_ms = []
    for repeat in range(repeats):
        start = time.perf_counter()
        for seed in range(20):
            env.reset(seed=1000 * repeat + seed)
        reset_ms.append((time.perf_counter() - start) / 20 * 1e3)
    try:
        reference = gym.make("CarRacing-v3")
    except gym.error.DependencyNotInstalled as error:
        reference, missing = None, str(error).splitlines()[0]
    ours, theirs = [], []
    for r in range(repeats):  # interleaved, so that each repeat's ratio saw one machine
        ours.append(_rate(env, steps, r))
        if reference is not None:
            theirs.append(_rate(reference, max(steps // 4, 100), r))
    scene, renderer = _scene(env), str(rendering.gl_info())
    env.close()
    rows = [_row(f"{env_id} reset with a new track", "ms", reset_ms, **scene, renderer=renderer,
                 cpu=cpu)]
    if reference is None:
        return rows + [_missing_row("gymnasium/CarRacing-v3 (not installed)", "steps/s",
                                    missing, cpu=cpu)]
    reference.close()
    rows.append(_row("gymnasium/CarRacing-v3 pixels 96x96 (reference)", "steps/s", theirs,
                     renderer="pygame (software)", cpu=cpu))
    rows.append(_ratio_row(f"{env_id} pixels 96x96 over CarRacing-v3", ours, theirs, **scene,
                           renderer=renderer, cpu=cpu))
    return rows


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
    import numpy as np
    import torch

    from tasks.racing import PAPER_ACTIONS
    from training.model import Gaussian, ModelConfig, StateSpaceModel
    from training.planner import Planner, PlannerConfig, discrete_policies, loop_root_G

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
            rows.append(_row(f"{name}, batched", "ms", batched, renderer="n/a", cpu=cpu))
            rows.append(_row(f"{name}, unfused rollout", "ms", unfused,
                             renderer="n/a", cpu=cpu))
            rows.append(_ratio_row(f"{name}, unfused/fused", unfused, batched,
                                   renderer="n/a", cpu=cpu))
            rows.append(_row(f"{name}, branch by branch", "ms", looped, renderer="n/a", cpu=cpu))
            rows.append(_ratio_row(f"{name}, loop/batched", looped, batched,
                                   renderer="n/a", cpu=cpu))
            finer = Planner(model, discrete_policies(2), preference,  # the same 90 steps
                            PlannerConfig(horizon=15, depth=6, samples=100))
            rows.append(_row("decision, mountain car K=15 D=6 N=100 P=2, batched", "ms",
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
            rows.append(_row("decision, racing K=10 D=2 N=2 P=3, 240 decodes", "ms", racing,
                             renderer="n/a (table-A1 decoder, 64x64)", cpu=cpu))
            if torch.cuda.is_available():
                rows += _gpu_planner_rows(model, pixels, repeats,
                                          functools.partial(planner.plan, belief), cpu)
    finally:
        torch.set_num_threads(threads)
    return rows


def _gpu_planner_rows(model, pixels, repeats: int, racing_on_cpu, cpu: str) -> list[dict]:
    """The mountain-car (K=15 D=6) and racing decisions planned on the GPU, and the racing
    decision's CPU/GPU ratio (a plan ends by copying its levels to the CPU, so each
    timed decision has finished on the device)."""
    import torch

    from tasks.racing import PAPER_ACTIONS
    from training.model import Gaussian
    from training.planner import Planner, PlannerConfig, discrete_policies

    gpu = torch.cuda.get_device_name()
    car = Planner(copy.deepcopy(model).cuda(), discrete_policies(2),
                  Gaussian(torch.zeros(4), torch.ones(4)),
                  PlannerConfig(horizon=15, depth=6, samples=100))
    belief = torch.randn(100, 4)
    rows = [_row("decision, mountain car K=15 D=6 N=100 P=2, batched, cuda", "ms",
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
    rows.append(_row("decision, racing K=10 D=2 N=2 P=3, 240 decodes, cuda", "ms", on_gpu,
                     renderer="n/a (table-A1 decoder, 64x64)", cpu=cpu, gpu=gpu))
    rows.append(_ratio_row("decision, racing, cpu/cuda", on_cpu, on_gpu,
                           renderer="n/a", cpu=cpu, gpu=gpu))
    return rows


def _agent_seconds(env, agent, recorder, steps: int, seed: int) -> float:
    """Wall time of ``steps`` agent steps (act, env step, and logging when ``recorder``)."""
    from viz.recording import camera_view

    observation, _ = env.reset(seed=seed)
    agent.reset()
    if recorder is not None:
        recorder.begin_episode(seed)
    physics = env.unwrapped.physics
    start = time.perf_counter()
    for _ in range(steps):
        action = agent.act(observation)
        if recorder is not None:
            recorder.log_step(observation, agent)
            recorder.log_scene(physics.model, physics.data, **camera_view(env, observation))
        observation, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            observation, _ = env.reset()
            agent.reset()
    return time.perf_counter() - start


def recording_rows(repeats: int, cpu: str, steps: int = 40, pixel_steps: int = 1000) -> list[dict]:
    """What Rerun logging (``testbed run --rrd``, plan panels every 10th decision, the scene)
    costs: a mountain-car run with the paper's planner (K=30, D=3, N=100), with and without the
    recorder, and the size of a ``pixel_steps``-step 64x64 racing recording. Untrained models:
    the cost does not depend on the weights."""
    import tempfile

    import torch

    from training.agent import ActiveInferenceAgent
    from training.model import Gaussian, ModelConfig, StateSpaceModel
    from training.planner import PlannerConfig
    from viz.recording import RunRecorder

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
        rows.append(_row(f"{name}, no recording", "ms/step", plain, renderer="n/a", cpu=cpu))
        rows.append(_row(f"{name}, --rrd", "ms/step", logged, renderer="n/a", cpu=cpu))
        rows.append(_row(f"{name}, --rrd overhead", "%",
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
        rows.append(_row(f"recording, {pixel_steps}-step racing pixel run 64x64", "MB",
                         [size], renderer=str(rendering.gl_info()), cpu=cpu))
    finally:
        torch.set_num_threads(threads)
    return rows


def torch_threads() -> int:
    import torch

    return torch.get_num_threads()


def run(env_ids: list[str], *, steps: int, repeats: int, sizes=(64, 96),
        memory_resets: int = 10_000, dataset_episodes: int = 0,
        training: bool = False, planner: bool = False,
        recording: bool = False) -> list[dict]:
    rows = []
    for env_id in env_ids if training else []:
        rows += training_rows(env_id, repeats)
    for env_id in env_ids if dataset_episodes else []:
        rows += generation_rows(env_id, dataset_episodes, repeats=repeats)
    original = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    cpu = pin_to_one_core()
    try:
        if planner:
            rows += planner_rows(repeats, cpu)
        if recording:
            rows += recording_rows(repeats, cpu)
        reference = gym.make("MountainCar-v0")
        rows.append(_row("gymnasium/MountainCar-v0 state", "steps/s",
                         [_rate(reference, steps, r) for r in range(repeats)],
                         geoms=0, lights=0, renderer="none (no rendering)", cpu=cpu))
        reference.close()
        for env_id in env_ids:
            env = gym.make(env_id, obs_mode="state")
            rows.append(_row(f"{env_id} state", "steps/s",
                             [_rate(env, steps, r) for r in range(repeats)], **_scene(env),
                             renderer="none (no rendering)", cpu=cpu))
            env.close()
            for size in sizes:
                env = gym.make(env_id, obs_mode="pixels", image_size=size)
                env.reset(seed=0)  # creates the observation camera outside the timed loop
                samples = [_rate(env, steps, r) for r in range(repeats)]
                rows.append(_row(f"{env_id} pixels {size}x{size}", "frames/s", samples,
                                 **_scene(env), renderer=str(rendering.gl_info()), cpu=cpu))
                env.close()
            if env_id.startswith("testbed/Racing"):
                rows += racing_rows(env_id, steps, repeats, cpu)
            if memory_resets:
                growth = memory_growth(env_id, memory_resets, obs_mode="state")
                rows.append(_row(f"{env_id} memory growth, {memory_resets} resets+renders", "MB",
                                 [growth], renderer=str(rendering.gl_info()), cpu=cpu))
    finally:  # the caller keeps its cores (a pinned pytest process slows torch 20-fold)
        if original is not None:
            os.sched_setaffinity(0, original)
    return rows


def format_table(rows: list[dict]) -> str:
    header = f"{'benchmark':<62} {'median':>10} {'unit':<9} {'geoms':>5} {'lights':>6}  renderer"
    lines = [header, "-" * len(header)]
    for row in rows:
        median = "n/a" if row["median"] is None else f"{row['median']:.1f}"
        lines.append(f"{row['name']:<62} {median:>10} {row['unit']:<9} "
                     f"{row.get('geoms', ''):>5} {row.get('lights', ''):>6}  {row['renderer']}")
    return "\n".join(lines)


def format_json(rows: list[dict]) -> str:
    """One JSON object a row; strict JSON (a NaN is refused, an unmeasured value is null)."""
    return "\n".join(json.dumps(row, default=float, allow_nan=False) for row in rows)


