"""Rows of the simulator and the data layer: env steps and frames per second, memory growth
over resets, generation against bare rollouts, racing's track resets."""

from __future__ import annotations

import gc
import pathlib
import statistics
import tempfile
import time

import gymnasium as gym
import psutil

from testbed import datasets, generation, rendering
from testbed.bench.rows import missing_row, ratio_row, row, scene_counts
from testbed.episodes import run_episode


def step_rate(env: gym.Env, steps: int, seed: int) -> float:
    """Steps/s of ``steps`` uniformly random actions, episode after episode, through the
    episode driver as every other loop; the clock starts after the first reset."""
    env.action_space.seed(seed)
    actions = iter([env.action_space.sample() for _ in range(steps)])
    clock = []

    def started(observation, info) -> None:
        if not clock:
            clock.append(time.perf_counter())

    done = 0
    while done < steps:
        done += run_episode(env, lambda observation: next(actions), on_reset=started,
                            seed=None if done else seed, max_steps=steps - done).steps
    return steps / (time.perf_counter() - clock[0])


def memory_growth(env_id: str, resets: int, **kwargs) -> float:
    """Resident memory growth, in MB, over ``resets`` resets each followed by one render."""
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
    generation.rollout_episode(request, 0)  # makes the env the episodes share
    frames, start = 0, time.perf_counter()
    for index in range(request.episodes):
        frames += generation.rollout_episode(request, index)[1].steps + 1
    return frames / (time.perf_counter() - start)


def generation_rows(env_id: str, episodes: int, repeats: int) -> list[dict]:
    """Bare rollouts against ``testbed generate`` with 1 and 2 workers, pixel observations."""
    request = datasets.GenerationRequest(env_id, episodes, "switching", 0,
                                         env_kwargs={"obs_mode": "pixels"})
    bare, rates = [], {1: [], 2: []}
    for _ in range(repeats):
        bare.append(_bare_rollout_rate(request))
        for workers in rates:
            with tempfile.TemporaryDirectory() as folder:
                summary = generation.generate(pathlib.Path(folder) / "data", request,
                                              workers=workers)
            rates[workers].append(summary["frames_per_second"])
    renderer = str(rendering.gl_info())
    rows = [row(f"{env_id} rollouts, pixels, not written", "frames/s",
                 bare, renderer=renderer, cpu="one process")]
    for workers, samples in rates.items():
        ratio = statistics.median(samples) / statistics.median(bare)
        rows.append(row(f"{env_id} generate, pixels, {workers} worker(s)", "frames/s", samples,
                         renderer=renderer, cpu=f"{workers} process(es)",
                         ratio_to_bare=round(ratio, 3)))
    rows.append(ratio_row(f"{env_id} generate, 2 workers over 1", rates[2], rates[1],
                           renderer=renderer, cpu="2 processes"))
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
        ours.append(step_rate(env, steps, r))
        if reference is not None:
            theirs.append(step_rate(reference, max(steps // 4, 100), r))
    scene, renderer = scene_counts(env), str(rendering.gl_info())
    env.close()
    rows = [row(f"{env_id} reset with a new track", "ms", reset_ms, **scene, renderer=renderer,
                 cpu=cpu)]
    if reference is None:
        return rows + [missing_row("gymnasium/CarRacing-v3 (not installed)", "steps/s",
                                    missing, cpu=cpu)]
    reference.close()
    rows.append(row("gymnasium/CarRacing-v3 pixels 96x96 (reference)", "steps/s", theirs,
                     renderer="pygame (software)", cpu=cpu))
    rows.append(ratio_row(f"{env_id} pixels 96x96 over CarRacing-v3", ours, theirs, **scene,
                           renderer=renderer, cpu=cpu))
    return rows
