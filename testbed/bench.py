"""``testbed bench``: steps/s and frames/s on one core, medians over repeats.

Every row renders a fresh frame each step in pixel mode, names the scene's geom and
light counts and the GL renderer, and Gymnasium's own MountainCar-v0 is measured in
the same run as the reference.
"""

from __future__ import annotations

import gc
import json
import os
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


def run(env_ids: list[str], *, steps: int, repeats: int, sizes=(64, 96),
        memory_resets: int = 10_000) -> list[dict]:
    cpu = pin_to_one_core()
    rows = []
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
        if memory_resets:
            growth = memory_growth(env_id, memory_resets, obs_mode="state")
            rows.append(_row(f"{env_id} memory growth, {memory_resets} resets+renders", "MB",
                             [growth], renderer=str(rendering.gl_info()), cpu=cpu))
    return rows


def format_table(rows: list[dict]) -> str:
    header = f"{'benchmark':<58} {'median':>10} {'unit':<9} {'geoms':>5} {'lights':>6}  renderer"
    lines = [header, "-" * len(header)]
    for row in rows:
        lines.append(f"{row['name']:<58} {row['median']:>10.1f} {row['unit']:<9} "
                     f"{row.get('geoms', ''):>5} {row.get('lights', ''):>6}  {row['renderer']}")
    return "\n".join(lines)


def format_json(rows: list[dict]) -> str:
    return "\n".join(json.dumps(row, default=float) for row in rows)


