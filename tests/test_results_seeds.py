"""Results that chose settings on some seeds and report others: every ``results/*/seeds.json``
keeps its selection and evaluation seed ranges apart, and each agent summary it lists used
only seeds (``seed`` + episode) from the range it is filed under."""

import json
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
MANIFESTS = sorted((ROOT / "results").glob("*/seeds.json"))


def _seeds(ranges) -> set[int]:
    return {seed for low, high in ranges for seed in range(low, high)}


def test_there_is_a_seed_manifest():
    assert MANIFESTS


@pytest.mark.parametrize("manifest", MANIFESTS, ids=lambda path: path.parent.name)
def test_selection_and_evaluation_seeds_are_disjoint_and_each_run_keeps_to_its_own(manifest):
    record = json.loads(manifest.read_text())
    ranges = {kind: _seeds(record[kind]) for kind in ("selection", "evaluation")}
    assert ranges["selection"] and ranges["evaluation"]
    assert not ranges["selection"] & ranges["evaluation"]
    for name, kind in record["files"].items():
        summary = json.loads((manifest.parent / name).read_text())
        used = {summary["seed"] + index for index in range(summary["episodes"])}
        assert used <= ranges[kind], (name, sorted(used - ranges[kind]))
