"""What the user typed, checked before any work: argument types, and the checks every
command shares (a known env id, a device torch sees, a video that fits in memory)."""

from __future__ import annotations

import argparse
import json
import math

import psutil
from tqdm import tqdm

import tasks
from testbed import atomic
from testbed.cli import CommandError
from training.devices import check_device_name, resolve_device


def registered_ids() -> dict[str, str]:
    return tasks.DESCRIPTIONS


def check_env_id(env_id: str) -> str:
    ids = registered_ids()
    if env_id not in ids:
        raise CommandError(f"unknown environment id {env_id!r}; known ids: {', '.join(ids)}")
    return env_id


def size(text: str) -> tuple[int, int]:
    """``64`` or ``240x320`` (height x width)."""
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or not all(8 <= p <= 4096 for p in parts):
        raise argparse.ArgumentTypeError(f"size must be N or HxW with 8..4096 pixels, got {text!r}")
    return parts[0], parts[1]


def rrd_path(value: str) -> str:
    if not value.endswith(".rrd"):
        raise argparse.ArgumentTypeError(f"a Rerun recording file must end in .rrd, got {value!r}")
    try:  # checked before the work whose recording it is
        atomic.check_writable_file(value)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from error
    return value


def device_name(text: str) -> str:
    try:
        return check_device_name(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from error


def device(name: str):
    """The torch device ``--device`` names, or a CommandError before any work if torch
    does not see it."""
    try:
        return resolve_device(name)
    except ValueError as error:
        raise CommandError(f"--{error}") from error


def positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def count(text: str) -> int:
    """An integer >= 0 (0 usually switches the feature off)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def at_least(low: int):
    """A parser of integers >= ``low``: :func:`positive` for 1, :func:`count` for 0."""
    if low == 1:
        return positive
    if low == 0:
        return count

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = low - 1
        if value < low:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {text!r}")
        return value

    return parse


def finite(low: float, *, above: bool):
    """A parser of finite floats > ``low`` (``above``) or >= ``low``; nan and inf refused."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or (value <= low if above else value < low):
            raise argparse.ArgumentTypeError(
                f"expected a finite number {'>' if above else '>='} {low:g}, got {text!r}")
        return value

    return parse


positive_float = finite(0, above=True)  # minutes, frames per second
weight = finite(0, above=False)  # weights and bounds where 0 means off


def counts_from_zero(what: str, example: str):
    """A parser of ``0,40,120`` -> (0, 40, 120), sorted and unique, for ``what``."""

    def parse(text: str) -> tuple[int, ...]:
        try:
            values = tuple(sorted({int(part) for part in text.split(",")}))
        except ValueError:
            values = ()
        if not values or values[0] < 0:
            raise argparse.ArgumentTypeError(
                f"expected {what} >= 0 separated by commas, such as {example}; got {text!r}")
        return values

    return parse


step_list = counts_from_zero("step numbers", "0,40,120")  # of episode 0, for --explain-at
seed_list = counts_from_zero("seeds", "2,3")  # of an experiment's grid, for --only-seeds


def horizon_list(text: str) -> tuple[int, ...]:
    """``1,10,90`` -> (1, 10, 90): the open-loop horizons of ``evaluate-model``."""
    try:
        steps = step_list(text)
    except argparse.ArgumentTypeError:
        steps = (0,)
    if steps[0] < 1:
        raise argparse.ArgumentTypeError(
            f"expected horizons >= 1 separated by commas, such as 1,10,30,90; got {text!r}")
    return steps


def check_video_fits(frames: int, size: tuple[int, int], what: str = "the video",
                      lower: str = "--steps or --size") -> None:
    """Refuse, before the rollout, a video whose frames would not fit in memory: they are
    kept, then stacked once more for the encoder."""
    needed = 2 * frames * size[0] * size[1] * 3
    available = psutil.virtual_memory().available
    if needed > available:
        raise CommandError(f"{what}: up to {frames} frames of {size[0]}x{size[1]} need about "
                           f"{needed / 2**30:.1f} GiB to encode and {available / 2**30:.1f} GiB "
                           f"is free; lower {lower}")


def env_kwargs(pairs: list[str] | None, flag: str = "--env-kwarg") -> dict:
    """``key=value`` pairs, values parsed as JSON when they can be (``image_size=96``)."""
    kwargs = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise CommandError(f"{flag} expects key=value, got {pair!r}")
        try:
            kwargs[key] = json.loads(value)
        except json.JSONDecodeError:
            kwargs[key] = value
    return kwargs


def local_workers(args) -> int:
    """``--workers``, refused beside ``--ray`` (where the cluster, not a count, decides)."""
    if args.ray is not None and args.workers is not None:
        raise CommandError("--workers counts local processes and --ray runs the jobs on a Ray "
                           "cluster instead; give one of them")
    return args.workers or 1


def progress_bar(total: int, unit: str):
    return tqdm(total=total, unit=unit.rstrip("s"), dynamic_ncols=True,
                disable=None)  # disabled when stderr is not a terminal


def budgets(text: str) -> list[int]:
    try:
        budgets = [int(b) for b in text.split(",")]
    except ValueError:
        budgets = []
    if not budgets or min(budgets) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated episode counts, e.g. 10,100; "
                                         f"got {text!r}")
    return budgets


def agent_list(text: str) -> list[str]:
    agents = [name.strip() for name in text.split(",")]
    if not all(agents):  # an empty shell variable must not mean every arm
        raise argparse.ArgumentTypeError(f"expected comma-separated arm names, e.g. "
                                         f"dqn-state,dqn-stack4; got {text!r}")
    return agents

