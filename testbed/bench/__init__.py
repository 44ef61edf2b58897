"""``testbed bench``: steps/s and frames/s on one core, medians over repeats.

Every row renders a fresh frame each step in pixel mode, names the scene's geom and
light counts and the GL renderer, and Gymnasium's own MountainCar-v0 is measured in
the same run as the reference. Part of the application layer.
"""

from __future__ import annotations

import os

import gymnasium as gym

import tasks  # noqa: F401  (registers the ids)
from testbed import rendering
from testbed.bench.learning import planner_rows, recording_rows, training_rows
from testbed.bench.rows import format_json, format_table, pin_to_one_core, row, scene_counts
from testbed.bench.simulation import generation_rows, memory_growth, racing_rows, step_rate

__all__ = ["format_json", "format_table", "memory_growth", "run"]


def run(env_ids: list[str], *, steps: int, repeats: int, sizes=(64, 96),
        memory_resets: int = 10_000, dataset_episodes: int = 0,
        training: bool = False, planner: bool = False,
        recording: bool = False) -> list[dict]:
    """Every row asked for: the simulator's always, training, generation, planner and
    recording rows when asked; the simulator's on one pinned core."""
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
        rows.append(row("gymnasium/MountainCar-v0 state", "steps/s",
                        [step_rate(reference, steps, r) for r in range(repeats)],
                        geoms=0, lights=0, renderer="none (no rendering)", cpu=cpu))
        reference.close()
        for env_id in env_ids:
            env = gym.make(env_id, obs_mode="state")
            rows.append(row(f"{env_id} state", "steps/s",
                            [step_rate(env, steps, r) for r in range(repeats)],
                            **scene_counts(env), renderer="none (no rendering)", cpu=cpu))
            env.close()
            for size in sizes:
                env = gym.make(env_id, obs_mode="pixels", image_size=size)
                env.reset(seed=0)  # creates the observation camera outside the timed loop
                samples = [step_rate(env, steps, r) for r in range(repeats)]
                rows.append(row(f"{env_id} pixels {size}x{size}", "frames/s", samples,
                                **scene_counts(env), renderer=str(rendering.gl_info()), cpu=cpu))
                env.close()
            if env_id.startswith("testbed/Racing"):
                rows += racing_rows(env_id, steps, repeats, cpu)
            if memory_resets:
                growth = memory_growth(env_id, memory_resets, obs_mode="state")
                rows.append(row(f"{env_id} memory growth, {memory_resets} resets+renders", "MB",
                                [growth], renderer=str(rendering.gl_info()), cpu=cpu))
    finally:  # the caller keeps its cores (a pinned pytest process slows torch 20-fold)
        if original is not None:
            os.sched_setaffinity(0, original)
    return rows
