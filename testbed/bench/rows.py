"""A benchmark row (median, min, max over repeats) and the table and JSON it is printed as."""

from __future__ import annotations

import json
import os
import statistics

import torch


def pin_to_one_core() -> str:
    """Run on a single CPU (llvmpipe is already single-threaded via LP_NUM_THREADS=0)."""
    if hasattr(os, "sched_setaffinity"):
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"cpu{cpu}"
    return "unpinned"


def row(name, unit, samples, **extra) -> dict:
    return {"name": name, "unit": unit, "median": statistics.median(samples),
            "min": min(samples), "max": max(samples), "repeats": len(samples), **extra}


def ratio_row(name, numerators, denominators, **extra) -> dict:
    """Repeat i's ratio of two measurements' i-th samples (taken side by side where the
    caller interleaves them, so that both saw the same machine), summarised as :func:`row`
    summarises samples."""
    if len(numerators) != len(denominators):
        raise ValueError(f"a ratio pairs repeats: {len(numerators)} against {len(denominators)}")
    return row(name, "x", [a / b for a, b in zip(numerators, denominators, strict=True)],
                **extra)


def missing_row(name, unit, reason: str, **extra) -> dict:
    """A row that could not be measured: the same keys as :func:`row`, with None values."""
    return {"name": name, "unit": unit, "median": None, "min": None, "max": None,
            "repeats": 0, "renderer": reason, **extra}


def scene_counts(env) -> dict:
    physics = getattr(env.unwrapped, "physics", None)
    return physics.counts() if physics is not None else {"geoms": 0, "lights": 0}


def torch_threads() -> int:

    return torch.get_num_threads()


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
