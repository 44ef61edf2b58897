"""What produced a cell: package versions, the source commit and the machine; and the replay
line, written from the cell's whole planner config, that acts as the cell did.
"""

from __future__ import annotations

import contextlib
import functools
import os
import pathlib
import platform
import subprocess

import gymnasium as gym
import mujoco
import numpy
import torch

import testbed
from testbed.cli import config_flags
from testbed.experiments.evaluation import EVALUATION_SEED
from testbed.experiments.kept_models import PREFERENCE
from testbed.experiments.protocols import TASKS, Cell, Protocol
from training.planner import PlannerConfig

SOURCE_FOLDERS = ("testbed", "tasks", "training", "viz", "assets", "pyproject.toml")


#: the packages whose floating point a cell's actions depend on (constraints.txt pins them):
#: MuJoCo 4.1.0 and 4.2.0, for one, act differently on some mountain-car starts
SIMULATION_STACK = ("mujoco", "torch", "numpy", "gymnasium")


def simulation_stack(versions: dict | None = None) -> dict:
    """The :data:`SIMULATION_STACK` versions in ``versions`` (a cell's provenance; those
    installed when None). A provenance from before numpy was recorded leaves it out."""
    versions = provenance() if versions is None else versions
    return {name: versions[name] for name in SIMULATION_STACK if name in versions}


def stack_differences(recorded: dict, installed: dict | None = None) -> list[str]:
    """``name recorded -> installed`` for each package of the stack whose installed version
    differs from the one ``recorded`` (a :func:`simulation_stack`)."""
    installed = simulation_stack() if installed is None else installed
    return [f"{name} {version} -> {installed.get(name)}" for name, version in recorded.items()
            if installed.get(name) != version]


@functools.cache
def provenance() -> dict:
    """What produced a cell: package versions, the source commit (when run from a git
    checkout, and whether it had uncommitted changes) and the machine."""
    versions = {"aif_testbed": testbed.__version__, "mujoco": mujoco.__version__,
                "torch": torch.__version__, "numpy": numpy.__version__,
                "gymnasium": gym.__version__, "python": platform.python_version()}
    with contextlib.suppress(ImportError):
        import stable_baselines3

        versions["stable_baselines3"] = stable_baselines3.__version__
    return {**versions, **checkout_state(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}"}


CHECKOUT = pathlib.Path(__file__).resolve().parents[2]  # where the imported code lives


def checkout_state(source: pathlib.Path = CHECKOUT) -> dict:
    """The ``source`` checkout's HEAD and whether its code has uncommitted changes (both None
    for an installed package)."""
    try:
        commit = subprocess.run(["git", "-C", str(source), "rev-parse", "HEAD"],
                                capture_output=True, text=True, check=True).stdout.strip()
        dirty = bool(subprocess.run(  # in the code only: results change as cells finish
            ["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no", "--",
             *SOURCE_FOLDERS], capture_output=True, text=True, check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = None, None
    return {"commit": commit, "uncommitted_changes": dirty}


def cell_provenance() -> dict:
    """:func:`provenance`, the code this process imported, and where the checkout stands now
    if it has moved on since: a cell reads its scenes (MJCF) from disk when it starts, and a
    long experiment's workers outlive commits."""
    made_by = provenance()
    now = checkout_state()
    if any(made_by[key] != value for key, value in now.items()):
        return {**made_by, "checkout_at_cell_start": now}
    return made_by


def replay_command(cell: Cell, protocol: Protocol, model: pathlib.Path,
                   horizon: int | None = None, device: str = "cpu",
                   rho: float | None = None) -> str:
    """The ``testbed run`` line that acts with a cell's kept model as the cell's evaluation
    did: its planner (with ``horizon`` and ``rho``, those the cell chose, if it chose), preference,
    episode seeds, agent seed and device type (floating point differs between devices), so
    it takes the same actions (``actions_sha256``). What it writes goes to
    ``runs/replay/<cell>``, not beside the kept model."""
    planner = {**protocol.active_inference[cell.agent].planner,
               **({"horizon": horizon} if horizon else {}), **({"rho": rho} if rho else {})}
    tree = " ".join(config_flags.as_flags(PlannerConfig(**planner)))  # every field, not a few
    limit = f" --max-steps {protocol.max_steps}" if protocol.max_steps else ""
    with contextlib.suppress(ValueError):  # a folder under the working one reads shorter
        model = model.relative_to(pathlib.Path.cwd())
    return (f"testbed run {TASKS[cell.task]} --model {model} --preference {model / PREFERENCE} "
            f"{tree} --episodes {protocol.evaluation_episodes} --seed {EVALUATION_SEED} "
            f"--agent-seed {cell.seed}{limit} --device {device} "
            f"--out runs/replay/{cell.name}")
