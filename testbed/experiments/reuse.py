"""Work a cell can reuse from cells already stored: a kept model trained the same way, an
evaluation or a tree selection made with the same model and settings.
"""

from __future__ import annotations

import dataclasses
import pathlib

from testbed.experiments.evaluation import EPISODE_DIGESTS, EVALUATION_SCORES, SELECTION_SEED
from testbed.experiments.kept_models import model_fingerprint, pack_model
from testbed.experiments.protocols import ActiveInferenceArm, Cell, Protocol, chosen_tree, tree_key
from testbed.experiments.provenance import simulation_stack
from testbed.experiments.store import (
    cell_of,
    evaluated_before_resets,
    is_kept,
    model_folder,
    stored_cell,
)


def source_folder(out: pathlib.Path, cell: Cell, protocol: Protocol) -> pathlib.Path | None:
    """The kept model folder that ``cell`` plans with instead of training: the one it planned
    with before, if it is to be evaluated again (:func:`evaluated_before_resets`); else, same
    budget and seed, that of the arm ``cell``'s arm plans with (``model_of``) or of another
    arm planning with that arm's models, which trained its own because none was kept then
    (so a source arm's cell that kept none finds the model such an arm trained the same
    way); or None: no such arm, or none kept yet."""
    stored = stored_cell(out, cell)
    if stored and evaluated_before_resets(stored) and "model" in stored \
            and is_kept(out / stored["model"]):
        return out / stored["model"]
    arm = protocol.active_inference.get(cell.agent)
    if arm is None:
        return None
    source_arm = arm.model_of or cell.agent
    trained_alike = [name for name, other in protocol.active_inference.items()
                     if other.model_of == source_arm and name != cell.agent]
    for name in (source_arm, *trained_alike):
        if not _trains_alike(arm, protocol.active_inference[name]):
            raise ValueError(f"{cell.agent} and {name} share models (model_of) but train "
                             "differently; make their training settings equal")
    for source in ([arm.model_of] if arm.model_of else []) + trained_alike:
        folder = model_folder(out, Cell(cell.task, source, cell.budget, cell.seed))
        if is_kept(folder):
            return folder
    return None


def _trains_alike(arm: ActiveInferenceArm, other: ActiveInferenceArm) -> bool:
    """Whether two arms train the same model: all but how they plan is equal."""
    planning = {"planner": {}, "model_of": None, "horizons": (), "rhos": (),
                "selection_episodes": 0}
    return dataclasses.replace(arm, **planning) == dataclasses.replace(other, **planning)


def kept_source_model(out: pathlib.Path, cell: Cell, protocol: Protocol) -> dict | None:
    """:func:`source_folder`'s cell (``cell``) and files (``files``, name -> base64), which
    travel to any worker, with :func:`_known_evaluations` (``evaluations``) and
    :func:`_known_selections` (``selections``) of it."""
    folder = source_folder(out, cell, protocol)
    if folder is None:
        return None
    return {"cell": folder.name, "files": pack_model(folder),
            "evaluations": _known_evaluations(out, cell, protocol, folder),
            "selections": _known_selections(out, cell, protocol, folder)}


def _planned_alike(out: pathlib.Path, cell: Cell, protocol: Protocol, folder: pathlib.Path):
    """The stored cells of other arms (with their arm) that planned with the model in
    ``folder`` under protocol 2, with a tree that is ``cell``'s arm's but for K and rho: at
    the same K and rho, starts and agent seed they take the same actions as ``cell`` would."""
    arm = protocol.active_inference[cell.agent]
    model, fingerprint = str(folder.relative_to(out)), model_fingerprint(folder)
    for name, other in sorted(protocol.active_inference.items()):
        stored = stored_cell(out, Cell(cell.task, name, cell.budget, cell.seed))
        if (name == cell.agent or stored is None or stored.get("model") != model
                # the folder retrained since (a cell stored before fingerprints lacks one)
                or stored.get("model_sha256", fingerprint) != fingerprint
                or evaluated_before_resets(stored)):
            continue
        free = {"horizon": None, "rho": None}
        if {**other.planner, **free} == {**arm.planner, **free}:
            yield other, stored


def _known_evaluations(out: pathlib.Path, cell: Cell, protocol: Protocol,
                       folder: pathlib.Path) -> dict:
    """:func:`tree_key` of K and rho -> the scores, name (``cell``), commit and device type
    (``device``; another's rounding can tip a close decision) of a stored evaluation that
    planned as ``cell`` would at that K and rho (:func:`_planned_alike`), so the cell need not
    act it again. Evaluations of protocol 1, or themselves copied, do not count."""
    known = {}
    for other, stored in _planned_alike(out, cell, protocol, folder):
        if "evaluation_from" in stored or not all(key in stored for key in EVALUATION_SCORES):
            continue
        horizon, rho = chosen_tree(stored.get("horizon_selection"), other.planner)
        known.setdefault(tree_key(horizon, rho), {
            **_origin(stored), **{key: stored[key] for key in (*EVALUATION_SCORES, EPISODE_DIGESTS)
                                  if key in stored}})
    return known


def _known_selections(out: pathlib.Path, cell: Cell, protocol: Protocol,
                      folder: pathlib.Path) -> dict:
    """As :func:`_known_evaluations`, for the trees another arm's horizon selection acted on
    the same starts (episodes and seed) as ``cell``'s arm would; scores it copied do not
    count."""
    arm, known = protocol.active_inference[cell.agent], {}
    for other, stored in _planned_alike(out, cell, protocol, folder):
        selection = stored.get("horizon_selection") or {}
        if (selection.get("episodes"), selection.get("seed")) != (arm.selection_episodes,
                                                                  SELECTION_SEED):
            continue
        for key, score in selection.get("scores", {}).items():
            # an arm choosing only K names its scores by K alone, at its planner's rho
            tree = key if key.startswith("K=") else tree_key(int(key), other.planner["rho"])
            if key not in selection.get("scores_from", {}):
                known.setdefault(tree, {**_origin(stored), **score})
    return known


def _origin(stored: dict) -> dict:
    """Where copied scores come from: the stored cell's name, commit, device type and the
    simulation stack it acted with (another stack's floating point may act otherwise)."""
    made_by = stored.get("provenance", {})
    return {"cell": cell_of(stored).name, "commit": made_by.get("commit"),
            "device": stored.get("device", {}).get("type", "cpu"),  # before: all on the CPU
            "stack": simulation_stack(made_by)}
