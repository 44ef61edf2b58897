"""The cell store: one JSON file a cell in ``OUT/cells/``, written atomically; the one reader
of stored cells, old formats included (what is superseded and run again), and the folder's
``experiment.json`` settings record.
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import pathlib

import gymnasium as gym

from testbed import atomic
from testbed.experiments.active_inference import cell_training
from testbed.experiments.dqn import EPISODE_EPSILON
from testbed.experiments.evaluation import EVALUATION_PROTOCOL, EVALUATION_SEED, SELECTION_SEED
from testbed.experiments.kept_models import KEPT_MODEL_FILES, model_fingerprint
from testbed.experiments.protocols import PROTOCOLS, TASKS, Cell, Protocol
from testbed.experiments.provenance import replay_command, simulation_stack
from testbed.faults import fault_point


def cell_path(out: pathlib.Path, cell: Cell) -> pathlib.Path:
    return out / "cells" / f"{cell.name}.json"


def cell_of(result: dict) -> Cell:
    return Cell(result["task"], result["agent"], result["budget"], result["seed"])


def model_folder(out: pathlib.Path, cell: Cell) -> pathlib.Path:
    return out / "models" / cell.name


def evaluated_before_resets(result: dict) -> bool:
    """An active-inference cell of evaluation protocol 1, whose agent carried its belief
    from one episode into the next: the tables leave it out and a run evaluates it again."""
    return (result["agent"].startswith("active-inference")
            and result.get("evaluation_protocol", 1) < EVALUATION_PROTOCOL)


def explored_by_timesteps(result: dict) -> bool:
    """A ``dqn-cnn`` cell from before :data:`EPISODE_EPSILON`, whose epsilon fell to 0.05 over
    SB3's first 10% of timesteps: the tables leave it out and a run trains it again."""
    return result["agent"] == "dqn-cnn" and result.get("exploration") != EPISODE_EPSILON


def superseded(result: dict) -> str | None:
    """Why a stored cell is left out of the tables and run again, or None: it was evaluated
    before the agent was reset between episodes, or it explored by SB3's timestep schedule."""
    if evaluated_before_resets(result):
        return "evaluated before the agent was reset between episodes (its belief carried over)"
    if explored_by_timesteps(result):
        return ("explored by SB3's timestep schedule (epsilon 0.05 after 10% of the step limit), "
                "not linearly over its episodes")
    return None


def read_stored(path: pathlib.Path) -> dict:
    """A stored cell or manifest. One that is not a JSON object was damaged after it was
    written (writes are atomic): refused, named, with what to do, before any cell runs."""
    try:
        stored = json.loads(pathlib.Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        problem = str(error)
    else:
        if isinstance(stored, dict):
            return stored
        problem = f"a JSON {type(stored).__name__}"
    raise ValueError(f"{path} is damaged ({problem}), not a JSON object as the experiment "
                     "wrote it; restore it (git checkout, a backup) or delete it so that the "
                     "next run computes it again")


def stored_cell(out: pathlib.Path, cell: Cell) -> dict | None:
    path = cell_path(out, cell)
    return read_stored(path) if path.is_file() else None


def evaluation_stack(path: pathlib.Path, stored: dict) -> dict:
    """The simulation stack a stored cell's evaluation acted with: its own provenance's, or,
    for an evaluation copied from another cell, that cell's (recorded with the copy since
    2026-12-25; before, read from the source cell beside it)."""
    copied = stored.get("evaluation_from")
    if not copied:
        return simulation_stack(stored.get("provenance", {}))
    if "stack" in copied:
        return copied["stack"]
    source = pathlib.Path(path).parent / f"{copied['cell']}.json"
    if not source.is_file():
        raise ValueError(f"{path} copied its evaluation from {copied['cell']}, which is not "
                         f"beside it ({source}), so the stack it acted with is unknown")
    return simulation_stack(read_stored(source).get("provenance", {}))


def is_done(out: pathlib.Path, cell: Cell) -> bool:
    stored = stored_cell(out, cell)
    return stored is not None and not superseded(stored)


def is_kept(folder: pathlib.Path) -> bool:
    return all((folder / name).is_file() for name in KEPT_MODEL_FILES)


def store_cell(result: dict, out: pathlib.Path, protocol: Protocol | None = None) -> dict:
    """Write a cell's result atomically under ``out/cells`` (an active-inference cell's model
    first, under ``out/models``, so that a stored cell always has it); returns it. A cell
    evaluated again keeps the scores it replaces (``evaluated_before_resets``), a DQN cell
    trained again those of its timestep schedule (``explored_by_timesteps``)."""
    cell = cell_of(result)
    path = cell_path(out, cell)
    kept = result.pop("model_files", None)
    selection = result.get("horizon_selection", {})
    folder = None
    if "model_from" in result:  # another cell's kept model, planning this cell's way
        folder = out / "models" / result["model_from"]
    elif kept:
        folder = model_folder(out, cell)
        folder.mkdir(parents=True, exist_ok=True)
        for name, data in kept.items():
            atomic.write_bytes(folder / name, base64.b64decode(data))
    elif is_kept(model_folder(out, cell)):  # its own kept model, evaluated again
        folder = model_folder(out, cell)
    replaced = stored_cell(out, cell)
    for why in (evaluated_before_resets, explored_by_timesteps):
        if replaced and why(replaced):  # the superseded scores, under the reason's name
            result[why.__name__] = {
                key: replaced[key] for key in ("success_rate", "mean_return", "mean_steps",
                                               "horizon_selection", "wall_seconds")
                if key in replaced} | {"commit": replaced.get("provenance", {}).get("commit")}
    if folder is not None:
        result["model"] = str(folder.relative_to(out))
        # a cell planning with a kept model says which bytes it had, even if they changed since
        result["model_sha256"] = result.get("model_sha256") or model_fingerprint(folder)
        if protocol is not None:
            # cells before the device was recorded all planned on the CPU
            device = result.get("device", {}).get("type", "cpu")
            result["replay"] = replay_command(cell, protocol, folder, selection.get("horizon"),
                                              device, selection.get("rho"))
    atomic.write_text(path, json.dumps(result, indent=1))
    (out / "failures" / f"{path.stem}.txt").unlink(missing_ok=True)  # an earlier try's
    fault_point("experiment-cell")
    return result


def stored_seeds(out) -> int | None:
    """The seed count of the experiment in ``out`` (its experiment.json), or None."""
    manifest_path = pathlib.Path(out) / "experiment.json"
    if not manifest_path.is_file():
        return None
    seeds = read_stored(manifest_path).get("seeds")
    return seeds if isinstance(seeds, int) and seeds > 0 else None


def check_folder(out: pathlib.Path, task: str, preset: str) -> None:
    """Refuse a folder that holds another task's or preset's experiment, one on another env
    version, or cells made under settings the preset no longer has (their cells would not be
    comparable). A folder with no manifest passes."""
    manifest_path = pathlib.Path(out) / "experiment.json"
    if not manifest_path.is_file():
        return
    previous = read_stored(manifest_path)
    expected = {"task": task, "env_id": TASKS[task], "preset": preset}
    if {k: previous.get(k) for k in expected} != expected:
        raise ValueError(f"{out} holds a {previous.get('task')} {previous.get('preset')} "
                         f"experiment on {previous.get('env_id', 'an older env version')}, "
                         f"not {expected['env_id']} ({task} {preset} was asked); use "
                         f"--task {previous.get('task')} --preset {previous.get('preset')} or "
                         f"another --out")
    changed = changed_settings(previous, settings_record(task, PROTOCOLS[task, preset]),
                               stored_agents(pathlib.Path(out)))
    if changed:
        lines = "; ".join(f"{agent}: {', '.join(diffs)}" for agent, diffs in changed.items())
        raise ValueError(f"{out} holds cells made under other {task} {preset} settings than "
                         f"the code's ({lines}); delete those agents' cells (and their models) "
                         f"to compute them under the new settings, or use another --out")


def stored_agents(out: pathlib.Path) -> set[str]:
    """The agents with a stored cell in ``out``."""
    return {read_stored(path).get("agent") for path in (out / "cells").glob("*.json")}


def settings_record(task: str, protocol: Protocol) -> dict:
    """The settings a folder's cells are made under, as its manifest records them: the
    protocol, and what its names resolve to (each active-inference arm's model and training
    configuration, from its preset and overrides; the episode seeds of evaluation and
    selection), so that an edit to a preset is caught as well as an edit to the protocol."""
    with contextlib.closing(gym.make(TASKS[task])) as env:
        space = env.observation_space
    training = {}
    for name, arm in protocol.active_inference.items():
        model_config, train_config = cell_training(arm, space)
        training[name] = {"model": dataclasses.asdict(model_config),
                          "train": {k: v for k, v in dataclasses.asdict(train_config).items()
                                    if k != "seed"}}  # the cell's own
    resolved = {"training": training,
                "episode_seeds": {"evaluation": EVALUATION_SEED, "selection": SELECTION_SEED}}
    return json.loads(json.dumps({"protocol": dataclasses.asdict(protocol),
                                  "resolved": resolved}))  # tuples as lists, as stored


def agent_settings(record: dict, agent: str) -> dict:
    """The settings of a record (:func:`settings_record`, or a manifest) that ``agent``'s
    cells depend on."""
    protocol, resolved = record.get("protocol") or {}, record.get("resolved") or {}
    shared = {k: protocol.get(k) for k in ("evaluation_episodes", "max_steps")}
    if "episode_seeds" in resolved:
        shared["episode_seeds"] = resolved["episode_seeds"]
    arms = protocol.get("active_inference") or {}
    if agent not in arms:
        return {**shared, **(protocol.get("dqn") or {})}
    training = resolved.get("training", {}).get(agent)
    return {**shared, **arms[agent], **({"training": training} if training else {})}


def changed_settings(stored: dict, now: dict, agents) -> dict[str, list[str]]:
    """Agent -> ``"setting: stored -> now"`` for each setting of ``agents`` (those of the
    protocol ``now`` records) that ``stored`` holds with another value. A setting the stored
    record lacks is older than the record of it and passes (adding one keeps its old value
    as default)."""
    changed = {}
    known = (now.get("protocol") or {}).get("agents") or []
    for agent in sorted(a for a in agents if a in known):
        before, after = _flat(agent_settings(stored, agent)), _flat(agent_settings(now, agent))
        diffs = [f"{key}: {before[key]} -> {after.get(key)}" for key in sorted(before)
                 if key in after and before[key] != after[key]
                 or key not in after and before[key] is not None]
        if diffs:
            changed[agent] = diffs
    return changed


def _flat(settings: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat
