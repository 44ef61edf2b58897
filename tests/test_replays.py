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


CELLS = ROOT / "results" / "sample-efficiency-mountain-car" / "cells"
#: three cells of different arms whose evaluations ran with the pinned stack (constraints.txt)
WHOLE_REPLAYS = ("active-inference-plus-long-10ep-seed5",
                 "active-inference-plus-select-rho-100ep-seed5",
                 "active-inference-plus-select-10000ep-seed2")


def _copy_cell(name: str, folder: pathlib.Path, **changes) -> pathlib.Path:
    """A committed cell, changed, in a cells folder of its own."""
    stored = json.loads((CELLS / f"{name}.json").read_text())
    path = folder / "cells" / f"{name}.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({**stored, **changes}))
    return path




def test_a_replay_refuses_a_cell_evaluated_with_another_stack_before_any_work(tmp_path, capsys):
    stored = json.loads((CELLS / "active-inference-plus-select-rho-10ep-seed7.json").read_text())
    path = _copy_cell("active-inference-plus-select-rho-10ep-seed7", tmp_path,
                      provenance={**stored["provenance"], "mujoco": "3.9.1"})
    out = tmp_path / "out"
    assert main(["replay", str(path), "--episodes", "1", "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert "mujoco 3.9.1 -> " in error and "pip install mujoco==3.9.1 mujoco-core==3.9.1" in error
    assert not out.exists()


def test_a_copied_evaluation_is_checked_against_the_stack_of_the_cell_it_came_from(capsys):
    # acted under MuJoCo 4.1.0 by the cell it was copied from; this cell was stored under 4.2.0
    path = CELLS / "active-inference-plus-select-rho-100ep-seed0.json"
    assert json.loads(path.read_text())["provenance"]["mujoco"] == "4.2.0"
    assert main(["replay", str(path), "--episodes", "1"]) == 2
    assert "mujoco 4.1.0 -> " in capsys.readouterr().err


def test_a_copied_evaluation_whose_source_is_missing_is_refused_with_a_reason(tmp_path, capsys):
    stored = json.loads((CELLS / "active-inference-plus-select-rho-100ep-seed0.json").read_text())
    path = _copy_cell("active-inference-plus-select-rho-100ep-seed0", tmp_path,
                      evaluation_from={"cell": "gone-seed0", "commit": "abc"})
    assert "stack" not in stored["evaluation_from"]  # an older copy: the source tells
    assert main(["replay", str(path), "--episodes", "1"]) == 2
    assert "copied its evaluation from gone-seed0" in capsys.readouterr().err


def test_a_replay_names_the_first_episode_that_acts_otherwise(tmp_path, capsys):
    name = "active-inference-plus-select-rho-10ep-seed7"
    recorded = [digest for _, digest in DIGESTS["cells"][name]["episodes"][:2]]
    agreeing = _copy_cell(name, tmp_path / "a", episode_actions_sha256=recorded)
    assert main(["replay", str(agreeing), "--episodes", "2", "--out", str(tmp_path / "o")]) == 0
    assert "agree with the cell's, episode by episode" in capsys.readouterr().out
    changed = _copy_cell(name, tmp_path / "b", episode_actions_sha256=[recorded[0], "0" * 64])
    assert main(["replay", str(changed), "--episodes", "2", "--out", str(tmp_path / "o")]) == 2
    assert "episode 1 acted otherwise" in capsys.readouterr().err


@pytest.mark.replay
@pytest.mark.parametrize("cell", WHOLE_REPLAYS)
def test_a_cells_whole_replay_reproduces_its_stored_digest(cell, tmp_path, capsys):
    assert main(["replay", str(CELLS / f"{cell}.json"), "--out", str(tmp_path)]) == 0
    assert "the actions agree with the cell's" in capsys.readouterr().out
