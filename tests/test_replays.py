"""Committed experiment cells act as they did before the restructuring (commit 5291ff0):
their replay lines, run now, take the actions recorded at the commit before it (4e9690d),
episode by episode. Two episodes of each in every run; all 100 with ``pytest -m replay``."""

import json
import pathlib
import shlex

import pytest
import torch

from testbed.cli import main

ROOT = pathlib.Path(__file__).resolve().parent.parent
DIGESTS = json.loads((ROOT / "tests" / "fixtures" / "replay-digests.json").read_text())


def _replay(cell: str, episodes: int, folder: pathlib.Path) -> dict:
    """The cell's replay line with ``episodes`` episodes, on one torch thread as recorded."""
    argv = shlex.split(DIGESTS["cells"][cell]["replay"])[1:]
    argv[argv.index("--episodes") + 1] = str(episodes)
    argv[argv.index("--out") + 1] = str(folder / "out")
    threads = torch.get_num_threads()
    torch.set_num_threads(DIGESTS["torch_threads"])
    try:
        assert main([*argv, "--summary", str(folder / "summary.json")]) == 0
    finally:
        torch.set_num_threads(threads)
    return json.loads((folder / "summary.json").read_text())


def _episodes(summary: dict) -> list[list]:
    return [[result["steps"], result["actions_sha256"]] for result in summary["results"]]


@pytest.fixture(autouse=True)
def _from_the_checkout(monkeypatch):
    monkeypatch.chdir(ROOT)  # the replay lines name the models relative to the checkout


@pytest.mark.parametrize("cell", sorted(DIGESTS["cells"]))
def test_the_first_two_episodes_of_a_cells_replay_act_as_before(cell, tmp_path):
    summary = _replay(cell, 2, tmp_path)
    assert _episodes(summary) == DIGESTS["cells"][cell]["episodes"][:2]


@pytest.mark.replay
@pytest.mark.parametrize("cell", sorted(DIGESTS["cells"]))
def test_a_cells_whole_replay_acts_as_before(cell, tmp_path):
    summary = _replay(cell, len(DIGESTS["cells"][cell]["episodes"]), tmp_path)
    assert _episodes(summary) == DIGESTS["cells"][cell]["episodes"]
    assert summary["actions_sha256"] == DIGESTS["cells"][cell]["actions_sha256"]
