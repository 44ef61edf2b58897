"""The sample-efficiency experiment: every cell runs, results are stored, a rerun resumes."""

import contextlib
import csv
import json
import os
import pathlib
import shlex
import subprocess
import sys
import threading

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch

from testbed.cli import main
from testbed.experiments.provenance import simulation_stack


class EndsAfter(gym.Env):
    """Episodes of ``length`` steps that terminate with ``info``; a one-number observation."""
    observation_space, action_space = gym.spaces.Box(-1, 1, (1,)), gym.spaces.Discrete(2)

    def __init__(self, length: int, info: dict | None = None):
        self.length, self.info, self.steps = length, info or {}, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.steps += 1
        return np.zeros(1, np.float32), 0.0, self.steps == self.length, False, dict(self.info)


def test_smoke_experiment_runs_every_cell_and_resumes_only_missing_ones(tmp_path, capsys):
    out = tmp_path / "se"
    argv = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "2", "--workers", "2", "--out", str(out)]
    assert main(argv) == 0
    cells = sorted((out / "cells").glob("*.json"))
    agents = ("active-inference", "active-inference-plus", "active-inference-plus-long",
              "active-inference-plus-select", "active-inference-plus-select-rho", "dqn-state",
              "dqn-stack4")
    assert len(cells) == len(agents) * 2 * 2  # agents x budgets x seeds
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert {(r["agent"], r["budget"]) for r in rows} == {(a, b) for a in agents for b in ("1", "2")}
    assert all(r["seeds"] == "2" for r in rows)
    assert (out / "figure.png").stat().st_size > 1000
    dqn = json.loads((out / "cells" / "dqn-state-2ep-seed1.json").read_text())
    assert dqn["train_steps"] >= 2 and 0 <= dqn["success_rate"] <= 1
    assert [point[:2] for point in dqn["training"]["curve"]][-1] == [2, dqn["train_steps"]]
    aif = out / "cells" / "active-inference-1ep-seed0.json"
    before = json.loads(aif.read_text())
    training = before["training"]  # read from the cell's own training log
    assert training["curve"][-1][0] == training["steps"] > 0
    assert training["lowest_loss"] <= training["final_loss"]
    imagined = before["imagined_demonstration"]  # the demonstration imagined open loop
    assert imagined["steps"] > 0 and 0 < imagined["final_mse"] < np.inf
    kept = out / before["model"]  # the cell's model, kept: it acts again without retraining
    assert sorted(p.name for p in kept.iterdir()) == sorted(
        ("checkpoint.pt", "config.json", "metrics.jsonl", "preference.json"))
    replay = shlex.split(before["replay"])
    assert replay[:2] == ["testbed", "run"] and str(kept) in replay
    planned_on = "cuda" if torch.cuda.is_available() else "cpu"  # --device auto
    assert before["device"]["type"] == planned_on and dqn["device"] == {"type": "cpu"}
    assert replay[replay.index("--device") + 1] == planned_on  # replayed where it ran
    capsys.readouterr()
    with contextlib.chdir(tmp_path):  # the replay writes under runs/replay, not in the kept folder
        assert main(replay[1:]) == 0
    replayed = json.loads(
        (tmp_path / "runs/replay/active-inference-1ep-seed0/run-summary.json").read_text())
    assert replayed["episodes"] == 2 and replayed["agent_seed"] == 0
    assert replayed["device"] == before["device"]
    assert replayed["actions_sha256"] == before["actions_sha256"]  # it acted as the cell did
    assert sorted(p.name for p in kept.iterdir()) == sorted(
        ("checkpoint.pt", "config.json", "metrics.jsonl", "preference.json"))
    aif.unlink()
    capsys.readouterr()
    assert main([*argv[:-4], "--workers", "1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "1 cell to run, 27 already done" in printed
    cell = "active-inference-1ep-seed0: "  # each phase, timed and named by its cell
    phases = [line.split(cell, 1)[1] for line in printed.splitlines()
              if cell in line and not line.startswith("done")]
    assert phases[:2] == ["recording 1 episode of the switching policy",
                          f"training the model for {training['steps']} steps"]
    assert phases[2].startswith("trained in ") and phases[3].startswith("evaluating 2 episodes (K=")
    assert phases[4].startswith("evaluated 1 of 2 episodes, success ")
    after = json.loads(aif.read_text())
    assert {k: v for k, v in after.items() if k != "wall_seconds"} == \
        {k: v for k, v in before.items() if k != "wall_seconds"}


def test_arms_that_plan_with_another_arms_kept_models_do_not_train_again(
        tmp_path, capsys, monkeypatch):
    import shutil

    from testbed.experiments.protocols import PROTOCOLS, Cell
    from testbed.experiments.reuse import kept_source_model
    from testbed.experiments.runner import compute_cell
    from training import trainer

    out = tmp_path / "se"
    base = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "2", "--budgets", "1", "--out", str(out)]
    assert main([*base, "--agents", "active-inference-plus"]) == 0
    source = json.loads((out / "cells" / "active-inference-plus-1ep-seed1.json").read_text())
    shutil.rmtree(out / "models" / "active-inference-plus-1ep-seed0")  # seed 0 must train
    trained = []
    train = trainer.train
    monkeypatch.setattr(trainer, "train", lambda *a, **k: trained.append(a) or train(*a, **k))
    capsys.readouterr()
    assert main([*base, "--agents", "active-inference-plus-long"]) == 0
    done = [line.split()[1].rstrip(":") for line in capsys.readouterr().out.splitlines()
            if line.startswith("done ")]
    assert done == [f"active-inference-plus-long-1ep-seed{seed}" for seed in (1, 0)]
    assert len(trained) == 1  # seed 0's; seed 1's model is kept, so it only plans
    reused = json.loads((out / "cells" / "active-inference-plus-long-1ep-seed1.json").read_text())
    assert reused["model_from"] == "active-inference-plus-1ep-seed1"
    assert reused["model"] == source["model"] and reused["training"] == source["training"]
    assert reused["model_sha256"] == source["model_sha256"]  # the weights it planned with
    replay = shlex.split(reused["replay"])  # the source's model, this arm's planner
    assert replay[replay.index("--K") + 1] == "4" and str(out / source["model"]) in replay
    assert replay[replay.index("--out") + 1] == "runs/replay/active-inference-plus-long-1ep-seed1"
    own = json.loads((out / "cells" / "active-inference-plus-long-1ep-seed0.json").read_text())
    assert "model_from" not in own and (out / own["model"] / "checkpoint.pt").is_file()

    # the select arm finds seed 1's model with the plus arm and seed 0's with the long arm
    capsys.readouterr()
    assert main([*base, "--agents", "active-inference-plus-select"]) == 0
    printed = capsys.readouterr().out
    assert len(trained) == 1
    cell = "active-inference-plus-select-1ep-seed1: "
    said = [line.split(cell, 1)[1] for line in printed.splitlines() if cell in line]
    assert said[:2] == ["planning with the model active-inference-plus-1ep-seed1 kept",
                        "choosing K among 3, 4 on 1 episode apart from the evaluation's"]
    for seed, source in ((1, "active-inference-plus"), (0, "active-inference-plus-long")):
        chose = json.loads(
            (out / "cells" / f"active-inference-plus-select-1ep-seed{seed}.json").read_text())
        assert chose["model_from"] == f"{source}-1ep-seed{seed}"
        selection = chose["horizon_selection"]
        assert selection["seed"] == 2_000_000 and sorted(selection["scores"]) == ["3", "4"]
        best = min((-score["success_rate"], score["mean_steps"], int(horizon))
                   for horizon, score in selection["scores"].items())
        assert selection["horizon"] == best[2]
        replay = shlex.split(chose["replay"])
        assert replay[replay.index("--K") + 1] == str(selection["horizon"])
        if seed == 1:  # the same model and the same K evaluate as the arm with that K did
            same = {3: source, 4: "active-inference-plus-long"}[selection["horizon"]]
            fixed = json.loads((out / "cells" / f"{same}-1ep-seed1.json").read_text())
            compared = ("success_rate", "mean_return", "mean_steps", "actions_sha256")
            assert {k: chose[k] for k in compared} == {k: fixed[k] for k in compared}
            assert chose["evaluation_from"] == {  # so it was not acted again
                "cell": f"{same}-1ep-seed1", "commit": fixed["provenance"]["commit"],
                "stack": simulation_stack(fixed["provenance"])}  # acted with, so replayed with
            cell = Cell("mountain-car", "active-inference-plus-select", 1, 1)
            model = kept_source_model(out, cell, PROTOCOLS["mountain-car", "smoke"])
            known = model["evaluations"][f"K={selection['horizon']} rho=0.1"]
            assert known["cell"] == same + "-1ep-seed1"
            assert known["device"] == fixed["device"]["type"]
            # an evaluation on another device type is not taken (its rounding may differ)
            elsewhere = {h: {**e, "device": "elsewhere"} for h, e in model["evaluations"].items()}
            acted = compute_cell(cell, PROTOCOLS["mountain-car", "smoke"],
                                 {**model, "evaluations": elsewhere})  # acting: the same actions
            assert "evaluation_from" not in acted
            assert {k: acted[k] for k in compared} == {k: fixed[k] for k in compared}
            assert acted["model_sha256"] == fixed["model_sha256"]  # of the bytes it planned with
            # nor one acted with another MuJoCo (4.1.0 and 4.2.0 act otherwise on some starts)
            older = {h: {**e, "stack": {**e["stack"], "mujoco": "4.1.0"}}
                     for h, e in model["evaluations"].items()}
            acted = compute_cell(cell, PROTOCOLS["mountain-car", "smoke"],
                                 {**model, "evaluations": older})
            assert "evaluation_from" not in acted
            smoke = PROTOCOLS["mountain-car", "smoke"]
            assert len(acted["episode_actions_sha256"]) == smoke.evaluation_episodes

    # choosing rho too: at the paper's rho its starts act as the select arm's did
    assert main([*base, "--agents", "active-inference-plus-select-rho"]) == 0
    assert len(trained) == 1
    for seed in (0, 1):
        name = f"1ep-seed{seed}.json"
        chose = json.loads((out / "cells" / f"active-inference-plus-select-rho-{name}").read_text())
        select = json.loads((out / "cells" / f"active-inference-plus-select-{name}").read_text())
        selection = chose["horizon_selection"]
        assert sorted(selection["scores"]) == ["K=3 rho=0.1", "K=3 rho=1", "K=4 rho=0.1",
                                               "K=4 rho=1"]
        for horizon in ("3", "4"):
            assert selection["scores"][f"K={horizon} rho=0.1"] == \
                select["horizon_selection"]["scores"][horizon]
        # the select arm acted those starts: copied, not acted again; rho=1 was acted
        assert selection["scores_from"] == {
            f"K={horizon} rho=0.1": {"cell": f"active-inference-plus-select-1ep-seed{seed}",
                                     "commit": select["provenance"]["commit"],
                                     "stack": simulation_stack(select["provenance"])}
            for horizon in (3, 4)}
        if seed == 1:  # acting them again takes the same actions as the copied scores say
            cell = Cell("mountain-car", "active-inference-plus-select-rho", 1, 1)
            model = kept_source_model(out, cell, PROTOCOLS["mountain-car", "smoke"])
            assert sorted(model["selections"]) == ["K=3 rho=0.1", "K=4 rho=0.1"]
            elsewhere = {t: {**s, "device": "elsewhere"} for t, s in model["selections"].items()}
            acted = compute_cell(cell, PROTOCOLS["mountain-car", "smoke"],
                                 {**model, "selections": elsewhere})["horizon_selection"]
            assert "scores_from" not in acted
            assert acted["scores"] == selection["scores"]
        order = [(3, 0.1), (3, 1.0), (4, 0.1), (4, 1.0)]
        best = min(order, key=lambda tree: (-selection["scores"][f"K={tree[0]} rho={tree[1]:g}"][
            "success_rate"], selection["scores"][f"K={tree[0]} rho={tree[1]:g}"]["mean_steps"],
            order.index(tree)))
        assert (selection["horizon"], selection["rho"]) == best
        replay = shlex.split(chose["replay"])
        assert (int(replay[replay.index("--K") + 1]), float(replay[replay.index("--rho") + 1])) \
            == best
        assert ("evaluation_from" in chose) == (best[1] == 0.1)  # a known tree is not acted again


def test_a_kept_model_that_cannot_be_read_stops_the_run_before_any_cell(tmp_path, capsys):
    out = tmp_path / "se"
    base = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "2", "--budgets", "1", "--out", str(out)]
    assert main([*base, "--agents", "active-inference-plus"]) == 0
    preference = json.loads((out / "models" / "active-inference-plus-1ep-seed0"
                             / "preference.json").read_text())
    assert preference["demonstration_steps"] > 60  # past the smoke cap: to the flag, which
    # its end must reach to be the preferred state
    (out / "models" / "active-inference-plus-1ep-seed1" / "checkpoint.pt").write_bytes(b"torn")
    capsys.readouterr()
    for workers in ("1", "2"):  # a pool left the cells it had submitted running
        assert main([*base, "--agents", "active-inference-plus-long", "--workers", workers]) == 2
        error = capsys.readouterr().err
        assert "active-inference-plus-long-1ep-seed1 would plan with the model kept in" in error
        assert "delete the folder to train it again" in error
        assert not list((out / "cells").glob("active-inference-plus-long-*"))  # none ran


def test_a_plus_cell_plans_with_the_model_the_long_arm_trained_as_it_would_have(
        tmp_path, monkeypatch):
    from training import trainer

    base = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "1", "--budgets", "1", "--agents"]
    alone, out = tmp_path / "alone", tmp_path / "se"
    assert main([*base, "active-inference-plus", "--out", str(alone)]) == 0  # trains its own
    assert main([*base, "active-inference-plus-long", "--out", str(out)]) == 0  # none kept yet
    trained = []
    train = trainer.train
    monkeypatch.setattr(trainer, "train", lambda *a, **k: trained.append(a) or train(*a, **k))
    assert main([*base, "active-inference-plus", "--out", str(out)]) == 0
    assert trained == []
    name = "active-inference-plus-1ep-seed0.json"
    reused = json.loads((out / "cells" / name).read_text())
    assert reused["model_from"] == "active-inference-plus-long-1ep-seed0"
    assert reused["model"] == "models/active-inference-plus-long-1ep-seed0"
    assert not (out / "models" / "active-inference-plus-1ep-seed0").exists()
    own = json.loads((alone / "cells" / name).read_text())
    compared = ("success_rate", "mean_steps", "actions_sha256", "training")
    assert {k: reused[k] for k in compared} == {k: own[k] for k in compared}


def _keep_model(folder: pathlib.Path, weight: float = 1.0) -> str:
    """A stand-in kept model (its weights and preference) in ``folder``; its fingerprint."""
    from testbed.experiments.kept_models import model_fingerprint
    from training.trainer import FORMAT_VERSION

    folder.mkdir(parents=True, exist_ok=True)
    torch.save({"format_version": FORMAT_VERSION, "model": {"w": torch.full((2,), weight)}},
               folder / "checkpoint.pt")
    (folder / "preference.json").write_text("{}")
    return model_fingerprint(folder)


def test_only_a_stored_protocol_2_evaluation_acted_with_the_same_model_and_tree_is_copied(
        tmp_path):
    from testbed.experiments.protocols import PROTOCOLS, Cell
    from testbed.experiments.reuse import _known_evaluations

    protocol, out = PROTOCOLS["mountain-car", "paper"], tmp_path
    (out / "cells").mkdir()
    folder = out / "models" / "active-inference-plus-100ep-seed3"
    trained_first = _keep_model(folder)
    scores = {"success_rate": 0.5, "mean_return": -150.0, "mean_steps": 150.0,
              "actions_sha256": "ab"}

    def store(agent, seed=3, **fields):
        cell = {"task": "mountain-car", "agent": agent, "budget": 100, "seed": seed, **scores,
                "evaluation_protocol": 2, "model": "models/active-inference-plus-100ep-seed3",
                "provenance": {"commit": "c0ffee"}, **fields}
        (out / "cells" / f"{agent}-100ep-seed{seed}.json").write_text(json.dumps(cell))

    plus = Cell("mountain-car", "active-inference-plus", 100, 3)
    store("active-inference-plus-long")
    store("active-inference-plus-select", horizon_selection={"horizon": 15})
    known = _known_evaluations(out, plus, protocol, folder)
    store("active-inference-plus-select-rho", horizon_selection={"horizon": 20, "rho": 1.0})
    known = _known_evaluations(out, plus, protocol, folder)
    assert {k: v["cell"] for k, v in known.items()} == {
        "K=20 rho=0.1": "active-inference-plus-long-100ep-seed3",
        "K=15 rho=0.1": "active-inference-plus-select-100ep-seed3",
        "K=20 rho=1": "active-inference-plus-select-rho-100ep-seed3"}  # the rho it chose
    assert known["K=15 rho=0.1"]["commit"] == "c0ffee"
    assert known["K=15 rho=0.1"]["actions_sha256"] == "ab"
    (out / "cells" / "active-inference-plus-select-rho-100ep-seed3.json").unlink()
    store("active-inference-plus-long", model_sha256=trained_first)
    assert "K=20 rho=0.1" in _known_evaluations(out, plus, protocol, folder)
    _keep_model(folder, 2.0)  # the folder retrained since: its evaluations are of another model
    assert "K=20 rho=0.1" not in _known_evaluations(out, plus, protocol, folder)
    store("active-inference-plus-long")  # a cell from before fingerprints: taken as it is
    for unusable in ({"evaluation_protocol": 1}, {"model": "models/another"},
                     {"evaluation_from": {"cell": "x", "commit": None}}):
        store("active-inference-plus-select", horizon_selection={"horizon": 15}, **unusable)
        assert list(_known_evaluations(out, plus, protocol, folder)) == ["K=20 rho=0.1"], \
            unusable
    store("active-inference-plus")  # the long cell's own stored evaluation is not another's
    long = Cell("mountain-car", "active-inference-plus-long", 100, 3)
    assert {k: v["cell"] for k, v in _known_evaluations(out, long, protocol, folder).items()} \
        == {"K=15 rho=0.1": "active-inference-plus-100ep-seed3"}
    paper = Cell("mountain-car", "active-inference", 100, 3)  # K=30 D=3: another tree
    assert _known_evaluations(out, paper, protocol, folder) == {}


def test_only_selection_scores_acted_on_the_same_starts_with_the_same_model_are_copied(
        tmp_path):
    from testbed.experiments.protocols import PROTOCOLS, Cell
    from testbed.experiments.reuse import _known_selections

    protocol, out = PROTOCOLS["mountain-car", "paper"], tmp_path
    (out / "cells").mkdir()
    folder = out / "models" / "active-inference-plus-10ep-seed4"
    _keep_model(folder)

    def score(success):
        return {"success_rate": success, "mean_return": -100.0, "mean_steps": 100.0,
                "actions_sha256": f"{success}"}

    def store(agent, **selection):
        cell = {"task": "mountain-car", "agent": agent, "budget": 10, "seed": 4,
                **score(1.0), "evaluation_protocol": 2,
                "model": "models/active-inference-plus-10ep-seed4",
                "provenance": {"commit": "c0ffee"},
                "horizon_selection": {"horizon": 15, "episodes": 8, "seed": 2_000_000,
                                      **selection}}
        (out / "cells" / f"{agent}-10ep-seed4.json").write_text(json.dumps(cell))

    select_rho = Cell("mountain-car", "active-inference-plus-select-rho", 10, 4)
    store("active-inference-plus-select", scores={"15": score(0.5), "20": score(0.25)})
    known = _known_selections(out, select_rho, protocol, folder)
    assert {tree: scores["success_rate"] for tree, scores in known.items()} == {
        "K=15 rho=0.1": 0.5, "K=20 rho=0.1": 0.25}  # by K alone: at the select arm's rho
    assert known["K=15 rho=0.1"]["cell"] == "active-inference-plus-select-10ep-seed4"
    assert known["K=15 rho=0.1"]["commit"] == "c0ffee"
    assert known["K=15 rho=0.1"]["device"] == "cpu"
    store("active-inference-plus-select", scores={"15": score(0.5)}, episodes=4)
    assert _known_selections(out, select_rho, protocol, folder) == {}  # other starts
    store("active-inference-plus-select", scores={"15": score(0.5)}, seed=7)
    assert _known_selections(out, select_rho, protocol, folder) == {}
    # the select arm finds select-rho's acted scores, but not those it copied itself
    select = Cell("mountain-car", "active-inference-plus-select", 10, 4)
    store("active-inference-plus-select-rho",
          scores={"K=15 rho=0.1": score(0.5), "K=15 rho=1": score(1.0)},
          scores_from={"K=15 rho=0.1": {"cell": "x", "commit": None}})
    assert list(_known_selections(out, select, protocol, folder)) == ["K=15 rho=1"]
    paper = Cell("mountain-car", "active-inference", 10, 4)  # K=30 D=3: another tree
    assert _known_selections(out, paper, protocol, folder) == {}


def test_arms_sharing_models_must_train_alike():
    import dataclasses

    from testbed.experiments.protocols import PROTOCOLS, Cell
    from testbed.experiments.reuse import source_folder

    protocol = PROTOCOLS["mountain-car", "paper"]
    arms = dict(protocol.active_inference)
    arms["active-inference-plus-long"] = dataclasses.replace(
        arms["active-inference-plus-long"], train_steps=500)
    unlike = dataclasses.replace(protocol, active_inference=arms)
    with pytest.raises(ValueError, match="share models .* but train differently"):
        source_folder(pathlib.Path("/nonexistent"),
                       Cell("mountain-car", "active-inference-plus", 100, 0), unlike)


def test_a_cell_that_chose_rho_acts_and_replays_with_it(tmp_path, capsys, monkeypatch):
    import dataclasses

    from testbed.experiments.protocols import PROTOCOLS, Cell
    from testbed.experiments.runner import compute_cell
    from testbed.experiments.store import store_cell
    from training.agent import ActiveInferenceAgent

    smoke = PROTOCOLS["mountain-car", "smoke"]
    arms = dict(smoke.active_inference)
    name = "active-inference-plus-select-rho"
    arms[name] = dataclasses.replace(arms[name], horizons=(3,), rhos=(2.5,), model_of=None)
    protocol = dataclasses.replace(smoke, active_inference=arms)
    planned, init = [], ActiveInferenceAgent.__init__
    monkeypatch.setattr(ActiveInferenceAgent, "__init__", lambda self, *a, **k: planned.append(
        a[3].rho) or init(self, *a, **k))
    result = compute_cell(Cell("mountain-car", name, 1, 0), protocol)
    assert (result["horizon_selection"]["horizon"], result["horizon_selection"]["rho"]) == (3, 2.5)
    assert planned == [2.5, 2.5]  # the selection's agent, then the evaluation's
    (tmp_path / "se" / "cells").mkdir(parents=True)
    stored = store_cell(result, tmp_path / "se", protocol)
    replay = shlex.split(stored["replay"])
    assert replay[replay.index("--rho") + 1] == "2.5" and replay[replay.index("--K") + 1] == "3"
    capsys.readouterr()
    with contextlib.chdir(tmp_path):
        assert main(replay[1:]) == 0
    replayed = json.loads((tmp_path / f"runs/replay/{name}-1ep-seed0/run-summary.json").read_text())
    assert replayed["actions_sha256"] == stored["actions_sha256"]  # it planned with rho 2.5


def test_an_evaluation_fingerprints_every_action_it_took():
    from testbed.experiments.evaluation import evaluate

    def evaluated(act):
        with contextlib.closing(gym.make("MountainCar-v0", max_episode_steps=30)) as env:
            return evaluate(env, act, episodes=2)

    steps = iter(range(10**6))
    push_right, again = evaluated(lambda _: 2), evaluated(lambda _: 2)
    once_left = evaluated(lambda _: 0 if next(steps) == 45 else 2)  # episode 2, step 16
    assert push_right == again and push_right["mean_steps"] == once_left["mean_steps"] == 30
    assert push_right["mean_return"] == once_left["mean_return"]
    assert push_right["actions_sha256"] != once_left["actions_sha256"]


def test_an_evaluation_resets_the_agent_before_every_episode():
    from testbed.experiments.evaluation import evaluate

    calls = []
    with contextlib.closing(gym.make("MountainCar-v0", max_episode_steps=5)) as env:
        evaluate(env, lambda _: calls.append("act") or 1, episodes=3,
                  reset=lambda: calls.append("reset"))
    assert calls == (["reset"] + ["act"] * 5) * 3


def test_an_active_inference_cell_starts_every_episode_from_a_fresh_belief(monkeypatch):
    from testbed.experiments.protocols import PROTOCOLS, Cell
    from testbed.experiments.runner import compute_cell
    from training.agent import ActiveInferenceAgent

    protocol = PROTOCOLS["mountain-car", "smoke"]
    act, fresh = ActiveInferenceAgent.act, []
    monkeypatch.setattr(ActiveInferenceAgent, "act",
                        lambda self, o: fresh.append(self.belief is None) or act(self, o))
    for agent, episodes in (("active-inference", 2), ("active-inference-plus-select", 2 + 2)):
        fresh.clear()  # the select arm also acts on one selection start for each of two K
        result = compute_cell(Cell("mountain-car", agent, 1, 0), protocol)
        assert result["evaluation_protocol"] == 2
        assert sum(fresh) == episodes and len(fresh) == 60 * episodes  # 60-step episodes


def test_cells_evaluated_before_resets_are_left_out_then_evaluated_again_with_their_models(
        tmp_path, capsys, monkeypatch):
    from training import trainer

    out = tmp_path / "se"
    base = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "1", "--budgets", "1", "--out", str(out)]
    arms = ["--agents", "active-inference,active-inference-plus,active-inference-plus-select,"
            "dqn-state"]
    assert main([*base, *arms]) == 0
    cells = {name: out / "cells" / f"{name}-1ep-seed0.json" for name in (
        "active-inference", "active-inference-plus-select", "dqn-state")}
    before = {name: json.loads(path.read_text()) for name, path in cells.items()}
    for name, result in before.items():  # as stored before the fix: no protocol field
        old = {k: v for k, v in result.items() if k != "evaluation_protocol"}
        path = cells[name]
        path.write_text(json.dumps({**old, "success_rate": 0.5, "mean_steps": 33.0}))
    capsys.readouterr()
    assert main([*base, "--report"]) == 0
    printed = capsys.readouterr().out
    assert "2 cells left out: evaluated before the agent was reset" in printed
    table = printed.split("\n3 of ")[0]
    assert "| active-inference | 1 |" not in table and "| dqn-state | 1 |" in table
    trained = []
    train = trainer.train
    monkeypatch.setattr(trainer, "train", lambda *a, **k: trained.append(a) or train(*a, **k))
    assert main([*base, *arms]) == 0
    printed = capsys.readouterr().out
    assert "2 cells to run (2 evaluated again, their agent reset before every episode this " \
        "time), 2 already done" in printed
    assert trained == []  # both plan with the models they planned with before
    for name in ("active-inference", "active-inference-plus-select"):
        again = json.loads(cells[name].read_text())
        assert again["evaluation_protocol"] == 2
        assert again["evaluated_before_resets"]["success_rate"] == 0.5
        assert again["evaluated_before_resets"]["mean_steps"] == 33.0
        assert again["model"] == before[name]["model"] and again["replay"] == before[name]["replay"]
        assert again.get("model_from") == before[name].get("model_from")
    assert json.loads(cells["dqn-state"].read_text())["success_rate"] == 0.5  # DQN: untouched


def test_a_training_summary_keeps_the_curve_the_lowest_loss_and_the_gradient_norms(tmp_path):
    from testbed.experiments.active_inference import training_summary

    log = tmp_path / "metrics.jsonl"
    losses = [100.0 - step / 10 for step in range(50, 2001, 50)]  # 40 logged steps
    losses[29] = -500.0  # the lowest, at step 1500
    log.write_text("".join(json.dumps({"step": 50 * (i + 1), "loss": loss, "grad_norm": i})
                           + "\n" for i, loss in enumerate(losses)))
    summary = training_summary(log, points=20)
    assert summary["steps"] == 2000 and summary["final_loss"] == losses[-1]
    assert (summary["lowest_loss"], summary["lowest_loss_step"]) == (-500.0, 1500)
    assert (summary["grad_norm_median"], summary["grad_norm_max"]) == (20, 39)
    assert [point[0] for point in summary["curve"]] == list(range(100, 2001, 100))
    log.write_text("")
    with pytest.raises(ValueError, match="logs no training step"):
        training_summary(log)


def test_the_racing_smoke_experiment_runs_both_arms_on_pixels(tmp_path, capsys):
    out = tmp_path / "racing"
    assert main(["experiment", "sample-efficiency", "--task", "racing", "--preset", "smoke",
                 "--seeds", "1", "--out", str(out)]) == 0
    cells = {p.stem: json.loads(p.read_text()) for p in (out / "cells").glob("*.json")}
    assert sorted(cells) == ["active-inference-1ep-seed0", "dqn-cnn-1ep-seed0"]
    assert cells["dqn-cnn-1ep-seed0"]["train_steps"] == 20  # one 20-step episode, then stopped
    assert cells["active-inference-1ep-seed0"]["training"]["steps"] > 0
    assert all(c["mean_steps"] == 20 and np.isfinite(c["mean_return"]) for c in cells.values())
    manifest = json.loads((out / "experiment.json").read_text())
    assert manifest["env_id"] == "testbed/RacingDiscrete-v0"
    assert (out / "figure.png").stat().st_size > 1000
    # a DQN cell that explored by SB3's timestep schedule is left out, then trained again
    dqn = out / "cells" / "dqn-cnn-1ep-seed0.json"
    old = {key: value for key, value in cells["dqn-cnn-1ep-seed0"].items() if key != "exploration"}
    dqn.write_text(json.dumps({**old, "success_rate": 0.5}))
    assert main(["experiment", "sample-efficiency", "--task", "racing", "--preset", "smoke",
                 "--seeds", "1", "--out", str(out), "--report"]) == 0
    assert "1 cell left out: explored by SB3's timestep schedule" in capsys.readouterr().out
    assert [row["agent"] for row in json.loads((out / "results.json").read_text())["cells"]] \
        == ["active-inference"]
    assert main(["experiment", "sample-efficiency", "--task", "racing", "--preset", "smoke",
                 "--seeds", "1", "--out", str(out), "--agents", "dqn-cnn"]) == 0
    assert "1 cell to run (1 DQN trained again, epsilon falling over its episodes this time), " \
        "1 already done" in capsys.readouterr().out
    again = json.loads(dqn.read_text())
    assert again["exploration"] == cells["dqn-cnn-1ep-seed0"]["exploration"]
    assert again["explored_by_timesteps"]["success_rate"] == 0.5


def test_the_cnn_dqn_explores_linearly_over_its_episodes_not_sb3s_timesteps():
    """Epsilon in episode e of 4 is 1 - 0.95 e / 4, whatever SB3's own schedule says (DQN
    sets its rate from the schedule after every step's callbacks)."""
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList

    from testbed.experiments.dqn import _EpsilonOverEpisodes

    class Rates(BaseCallback):  # the rate each step's action is chosen with
        def _on_training_start(self):
            self.seen, self.episodes = [], 0

        def _on_step(self):
            self.seen.append((self.episodes, self.model.exploration_rate))
            self.episodes += int(np.sum(self.locals["dones"]))
            return True

    rates = Rates()
    model = DQN("MlpPolicy", EndsAfter(10), learning_starts=1000, seed=0, device="cpu")
    model.learn(total_timesteps=40, callback=CallbackList([_EpsilonOverEpisodes(4), rates]))
    by_episode = {}
    for episode, rate in rates.seen[1:]:  # the first step's rate is set before any episode ends
        by_episode.setdefault(episode, set()).add(round(rate, 6))
    assert by_episode == {e: {round(1 - 0.95 * e / 4, 6)} for e in range(4)}


def test_an_experiment_folder_of_another_task_is_refused(tmp_path, capsys):
    out = tmp_path / "se"
    out.mkdir()
    (out / "experiment.json").write_text(json.dumps({"task": "racing", "preset": "smoke"}))
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--seeds", "1",
                 "--out", str(out)]) == 2
    assert "holds a racing smoke experiment" in capsys.readouterr().err
    # cells computed on an older version of the env are not mixed with new ones
    (out / "experiment.json").write_text(json.dumps(
        {"task": "mountain-car", "preset": "smoke", "env_id": "testbed/MountainCar-v0"}))
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--seeds", "1",
                 "--out", str(out)]) == 2
    assert "on testbed/MountainCar-v0, not testbed/MountainCar-v1" in capsys.readouterr().err
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--seeds", "1",
                 "--agents", "dqn-cnn", "--out", str(tmp_path / "other")]) == 2
    assert "unknown agents ['dqn-cnn']" in capsys.readouterr().err


def test_cells_made_under_other_settings_are_refused(tmp_path, capsys):
    from testbed.experiments.protocols import PROTOCOLS, TASKS
    from testbed.experiments.store import settings_record

    out = tmp_path / "se"
    (out / "cells").mkdir(parents=True)
    record = settings_record("mountain-car", PROTOCOLS["mountain-car", "smoke"])
    protocol, training = record["protocol"], record["resolved"]["training"]
    protocol["dqn"]["learning_rate"] = 0.01
    del protocol["active_inference"]["active-inference"]["selection_episodes"]  # an older record
    del training["active-inference"]["model"]
    protocol["active_inference"]["active-inference-plus"]["planner"]["samples"] = 99
    training["active-inference-plus"]["model"]["hidden_size"] = 7  # the preset, edited
    (out / "experiment.json").write_text(json.dumps(
        {"task": "mountain-car", "env_id": TASKS["mountain-car"], "preset": "smoke",
         "seeds": 1, **record}))
    (out / "cells" / "active-inference-1ep-seed0.json").write_text(json.dumps(
        {"agent": "active-inference"}))
    command = ["experiment", "sample-efficiency", "--task", "mountain-car", "--seeds", "1",
               "--out", str(out)]
    # the edited settings belong to agents without cells, the missing one is older than its record
    assert main([*command, "--report"]) == 0
    (out / "cells" / "dqn-state-1ep-seed0.json").write_text(json.dumps({"agent": "dqn-state"}))
    (out / "cells" / "active-inference-plus-1ep-seed0.json").write_text(json.dumps(
        {"agent": "active-inference-plus"}))
    capsys.readouterr()
    before = (out / "experiment.json").read_text()
    for args in (command, [*command, "--report"]):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert ("active-inference-plus: planner.samples: 99 -> 8, "
                "training.model.hidden_size: 7") in err
        assert "dqn-state: learning_rate: 0.01 -> 0.001" in err
        assert "active-inference:" not in err and "delete those agents' cells" in err
    assert (out / "experiment.json").read_text() == before


def test_a_dqn_cell_leaves_no_logger_folders_in_the_temp_dir(tmp_path, monkeypatch):
    import tempfile

    from testbed.experiments.dqn import run_dqn
    from testbed.experiments.protocols import PROTOCOLS, Cell

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    result = run_dqn(Cell("mountain-car", "dqn-state", 1, 0), PROTOCOLS[("mountain-car", "smoke")])
    assert 0 <= result["success_rate"] <= 1
    assert not list(tmp_path.glob("SB3-*"))


def test_dqn_training_reports_each_tenth_of_its_episodes_and_keeps_them_as_a_curve():
    from testbed.experiments.dqn import run_dqn
    from testbed.experiments.protocols import PROTOCOLS, Cell

    heard = []
    result = run_dqn(Cell("mountain-car", "dqn-state", 20, 0), PROTOCOLS[("mountain-car", "smoke")],
                     say=heard.append)
    curve = result["training"]["curve"]
    assert [point[0] for point in curve] == list(range(2, 21, 2))
    assert curve[-1][1] == result["train_steps"]
    assert all(0 <= success <= 1 and 0 < length <= 60 for _, _, success, length in curve)
    progress = [line for line in heard if line.startswith("trained ") and " of 20 " in line]
    assert len(progress) == 9 and progress[0].startswith(
        f"trained 2 of 20 episodes ({curve[0][1]} steps), success ")


def test_the_plus_arm_trains_with_its_departures_and_plans_in_the_whitened_latent(monkeypatch,
                                                                                  tmp_path):
    from testbed.experiments import (
        active_inference,
        protocols,
    )
    from training import agent as agents
    from training import trainer

    seen = {}
    train = trainer.train

    def spy_train(data, run, model_config, train_config, **kwargs):
        seen["train"] = train_config
        return train(data, run, model_config, train_config, **kwargs)

    built = agents.ActiveInferenceAgent

    def spy_agent(*args, **kwargs):
        seen.setdefault("metrics", []).append(kwargs.get("metric"))
        return built(*args, **kwargs)

    monkeypatch.setattr(trainer, "train", spy_train)
    monkeypatch.setattr(agents, "ActiveInferenceAgent", spy_agent)
    protocol = protocols.PROTOCOLS[("mountain-car", "smoke")]
    arm = protocol.active_inference["active-inference-plus"]
    cell = protocols.Cell("mountain-car", "active-inference-plus", 1, 0)
    result = active_inference.run_active_inference(cell, protocol, tmp_path)
    trained = seen["train"]
    assert (trained.absorbing, trained.overshooting) == (arm.absorbing, arm.overshooting)
    assert arm.absorbing > 0 and arm.overshooting > 0
    assert seen["metrics"][0] is not None  # the whitened latent, not the raw one
    assert 0 <= result["success_rate"] <= 1


def test_unknown_agents_or_budgets_are_refused_before_the_folder_is_made(tmp_path, capsys):
    out = tmp_path / "se"
    base = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "1", "--out", str(out)]
    assert main([*base, "--budgets", "1,5"]) == 2
    assert "unknown budgets [5]; mountain-car smoke has [1, 2]" in capsys.readouterr().err
    assert main([*base, "--agents", "dqn-cnn"]) == 2
    assert main([*base, "--only-seeds", "0,1"]) == 2
    assert "unknown seeds [1]; --seeds 1 has seeds 0 (raise" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(SystemExit):
        main([*base, "--only-seeds", "-1"])
    assert "expected seeds >= 0 separated by commas" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*base, "--budgets", "ten"])
    assert "expected comma-separated episode counts" in capsys.readouterr().err


def test_budgets_select_the_cells_that_run(tmp_path, capsys):
    out = tmp_path / "se"
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
                 "--seeds", "1", "--agents", "dqn-state", "--budgets", "2", "--out",
                 str(out)]) == 0
    assert [p.name for p in (out / "cells").glob("*.json")] == ["dqn-state-2ep-seed0.json"]
    summary = [line for line in capsys.readouterr().out.splitlines() if "episodes  success" in line]
    assert len(summary) == 1 and summary[0].endswith("(1 seed)")
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
                 "--seeds", "3", "--only-seeds", "2", "--agents", "dqn-state", "--budgets", "2",
                 "--out", str(out)]) == 0  # seed 1 is left for another run
    assert sorted(p.name for p in (out / "cells").glob("*.json")) == [
        "dqn-state-2ep-seed0.json", "dqn-state-2ep-seed2.json"]


def test_pool_workers_print_each_cells_phases_unless_quiet(tmp_path, capfd):
    argv = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "2", "--agents", "dqn-state", "--budgets", "1", "--workers", "2"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    printed = capfd.readouterr().out  # the workers write to the inherited stdout
    for seed in (0, 1):
        cell = f"dqn-state-1ep-seed{seed}: "
        lines = [line.split(cell, 1)[1] for line in printed.splitlines() if cell in line]
        assert lines[0] == "training MlpPolicy DQN for 1 episode"
        assert lines[1].startswith("trained ") and lines[1].endswith("evaluating 2 episodes")
        assert lines[2].startswith("evaluated 1 of 2 episodes, success ")
    assert main([*argv, "--quiet", "--out", str(tmp_path / "b")]) == 0
    printed = capfd.readouterr().out
    assert "training MlpPolicy" not in printed and "done dqn-state-1ep-seed1" in printed


def test_cells_that_use_cuda_run_in_spawned_workers_and_forked_ones_otherwise(tmp_path,
                                                                            monkeypatch, capsys):
    from testbed.experiments import (
        runner,
    )

    def inherited(*args, **kwargs):  # what a forked worker runs; a spawned one imports afresh
        raise RuntimeError("forked")

    monkeypatch.setattr(runner, "run_dqn", inherited)
    argv = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "2", "--agents", "dqn-state", "--budgets", "1", "--workers", "2"]
    assert main([*argv, "--device", "cpu", "--out", str(tmp_path / "a")]) == 2
    assert "RuntimeError: forked" in capsys.readouterr().out
    # as if this machine had a GPU: the workers are spawned, and resolve auto to the CPU
    monkeypatch.setattr(runner, "resolve_device", lambda name: torch.device("cuda"))
    monkeypatch.setattr("testbed.cli.arguments.device", lambda name: torch.device("cuda"))
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert len(list((tmp_path / "b" / "cells").glob("*.json"))) == 2


def test_on_ray_a_gpu_is_asked_for_only_by_cells_that_compute_on_it(tmp_path, monkeypatch):
    from testbed import ray_jobs
    from testbed.experiments import protocols, runner

    asked = {}

    def submitted(address, function, jobs, on_error=None, worker_output=False, gpus=None):
        asked.update({job[0].agent: (job[4], gpus(job)) for job in jobs})
        yield from ()

    monkeypatch.setattr(ray_jobs, "as_completed", submitted)
    protocol = protocols.PROTOCOLS["mountain-car", "smoke"]
    cells = [protocols.Cell("mountain-car", agent, 1, 0)
             for agent in ("active-inference", "dqn-state")]
    for device, expected in (("cuda:1", {"active-inference": ("cuda", 1),  # the task's one GPU
                                         "dqn-state": ("cpu", 0)}),
                             ("auto", {"active-inference": ("auto", 0),
                                       "dqn-state": ("auto", 0)})):
        with runner._results(cells, protocol, 1, "local", tmp_path, device=device) as done:
            assert list(done) == []
        assert asked == expected


@pytest.mark.xdist_group("ray")  # one local Ray instance at a time on a machine
def test_cells_on_a_local_ray_instance_match_local_ones_and_are_written_here(tmp_path,
                                                                               monkeypatch):
    pytest.importorskip("ray")
    from testbed.experiments import (
        runner,
        store,
    )

    argv = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "1", "--agents", "dqn-state,active-inference", "--budgets", "1"]
    assert main([*argv, "--out", str(tmp_path / "local")]) == 0
    stored = []
    store = store.store_cell
    monkeypatch.setattr(runner, "store_cell",
                        lambda r, out, protocol: stored.append(r) or store(r, out, protocol))
    assert main([*argv, "--ray", "--out", str(tmp_path / "ray")]) == 0
    assert sorted(r["agent"] for r in stored) == ["active-inference", "dqn-state"]  # by the driver
    for name in ("dqn-state-1ep-seed0.json", "active-inference-1ep-seed0.json"):
        local, ray = (json.loads((tmp_path / where / "cells" / name).read_text())
                      for where in ("local", "ray"))
        local.pop("wall_seconds"), ray.pop("wall_seconds")
        if "model" in ray:  # each names its own folder, where the driver wrote the model
            assert (tmp_path / "ray" / ray["model"] / "checkpoint.pt").is_file()
            assert ray.pop("replay").replace("/ray/", "/local/") == local.pop("replay")
        assert ray == local


def test_report_prints_every_cell_and_the_grid_progress_and_runs_nothing(tmp_path, capsys):
    from testbed.experiments.report import seed_ranges

    assert seed_ranges([7, 0, 1, 2, 9, 10]) == "0 to 2, 7, 9 to 10"
    out = tmp_path / "se"
    base = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--out", str(out)]
    assert main([*base, "--report"]) == 2
    assert "holds no experiment" in capsys.readouterr().err
    assert main([*base, "--seeds", "1", "--agents", "dqn-state", "--budgets", "2"]) == 0
    cell = json.loads((out / "cells" / "dqn-state-2ep-seed0.json").read_text())
    (out / "results.md").unlink()
    capsys.readouterr()
    assert main([*base, "--seeds", "3", "--report"]) == 0
    printed = capsys.readouterr().out
    row = f"| dqn-state | 2 | 0 | {cell['success_rate']:.2f} | {cell['success_rate']:.3f} |"
    assert row in printed and "1 of 42 cells (7 arms x 2 budgets x 3 seeds)" in printed
    assert row in (out / "results.md").read_text()  # rebuilt, and no cell was run
    assert [p.name for p in (out / "cells").glob("*.json")] == ["dqn-state-2ep-seed0.json"]
    reader_gone = subprocess.Popen(  # as ``testbed ... --report | head -0``
        [sys.executable, "-m", "testbed.cli", *base, "--seeds", "3", "--report"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reader_gone.stdout.close()
    _, errors = reader_gone.communicate(timeout=120)
    assert (reader_gone.returncode, errors) == (141, "")
    assert main([*base[:-3], "paper", "--out", str(out), "--report"]) == 2
    assert "use --task mountain-car --preset smoke" in capsys.readouterr().err
    assert main([*base, "--seeds", "3", "--agents", "dqn-state", "--budgets", "2",
                 "--only-seeds", "2"]) == 0  # one more cell, of a 3-seed grid
    assert main([*base, "--seeds", "1", "--agents", "dqn-state", "--budgets", "2"]) == 0
    assert json.loads((out / "experiment.json").read_text())["seeds"] == 3  # kept, not cut
    capsys.readouterr()
    assert main([*base, "--report"]) == 0  # the folder's own seed count, not a default of 10
    assert "2 of 42 cells (7 arms x 2 budgets x 3 seeds)" in capsys.readouterr().out
    for extra in (["--agents", "dqn-state"], ["--budgets", "2"], ["--only-seeds", "0"],
                  ["--workers", "2"], ["--ray"], ["--device", "cpu"], ["--quiet"]):
        assert main([*base, "--report", *extra]) == 0  # said, not silently dropped
        captured = capsys.readouterr()
        assert f"stored cell; {extra[0]} (which choose what to run) are ignored" in captured.err
        assert "2 of 42 cells" in captured.out
    assert main([*base, "--ray", "--workers", "2"]) == 2
    assert "give one of them" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # an empty shell variable, not every arm
        main([*base, "--agents", ""])
    assert "--agents: expected comma-separated arm names" in capsys.readouterr().err
    for name, change in (("dqn-gone-2ep-seed0", {"agent": "dqn-gone"}),  # an arm removed
                         ("dqn-state-5ep-seed0", {"budget": 5})):  # a budget dropped
        (out / "cells" / f"{name}.json").write_text(json.dumps({**cell, **change}))
    assert main([*base, "--report"]) == 0
    printed = capsys.readouterr().out
    assert ("2 cells left out: outside the mountain-car smoke grid (an arm, budget or seed it no "
            "longer has): dqn-gone-2ep-seed0, dqn-state-5ep-seed0") in printed
    assert "2 of 42 cells" in printed and "dqn-gone" not in (out / "results.md").read_text()
    assert len(json.loads((out / "results.json").read_text())["cells"]) == 2


def test_a_failing_cell_is_reported_and_the_others_are_stored(tmp_path, monkeypatch, capsys):
    from testbed.experiments import dqn, protocols, runner

    run_dqn = dqn.run_dqn

    def broken_for_seed_0(cell, protocol, say=protocols.silent, device="cpu"):
        if cell.seed == 0:
            raise RuntimeError("replay buffer exploded")
        return run_dqn(cell, protocol, say, device)

    monkeypatch.setattr(runner, "run_dqn", broken_for_seed_0)
    out = tmp_path / "se"
    argv = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "2", "--agents", "dqn-state", "--budgets", "1", "--out", str(out),
            "--device", "cpu"]  # CPU cells: the pool's workers are forked, so patched too
    assert main([*argv, "--workers", "2"]) == 2
    captured = capsys.readouterr()
    assert "FAILED dqn-state-1ep-seed0: RuntimeError: replay buffer exploded" in captured.out
    assert "1 of 2 cells failed (dqn-state-1ep-seed0); the others are stored" in captured.err
    assert [p.name for p in (out / "cells").glob("*.json")] == ["dqn-state-1ep-seed1.json"]
    failure = out / "failures" / "dqn-state-1ep-seed0.txt"
    assert "Traceback" in failure.read_text() and "broken_for_seed_0" in failure.read_text()
    report = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
              "--seeds", "2", "--out", str(out), "--report"]
    assert main(report) == 0
    assert "1 cell failed and not retried yet (dqn-state-1ep-seed0)" in capsys.readouterr().out
    monkeypatch.setattr(runner, "run_dqn", run_dqn)
    assert main(argv) == 0
    assert "1 cell to run" in capsys.readouterr().out
    assert not failure.exists()  # the retry succeeded
    assert main(report) == 0
    assert "failed" not in capsys.readouterr().out


def test_a_cell_records_what_produced_it():
    import subprocess

    import torch

    from testbed.experiments.protocols import PROTOCOLS, Cell
    from testbed.experiments.runner import compute_cell

    cell = Cell("mountain-car", "dqn-state", 1, 0)
    provenance = compute_cell(cell, PROTOCOLS["mountain-car", "smoke"])["provenance"]
    assert provenance["torch"] == torch.__version__ and "stable_baselines3" in provenance
    checkout = subprocess.run(["git", "-C", str(pathlib.Path(__file__).parent), "rev-parse",
                               "HEAD"], capture_output=True, text=True)
    if checkout.returncode == 0:  # run from a git checkout, as CI is
        assert provenance["commit"] == checkout.stdout.strip()
        assert isinstance(provenance["uncommitted_changes"], bool)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_on_a_local_ray_instance_is_refused_on_a_machine_without_it(tmp_path, capsys):
    out = tmp_path / "se"
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--seeds", "1",
                 "--agents", "active-inference", "--budgets", "1", "--ray", "--device", "cuda",
                 "--out", str(out)]) == 2  # not left pending for a GPU no node has
    assert "--device cuda: torch" in capsys.readouterr().err
    assert not out.exists()


def test_a_failed_rerun_of_a_superseded_cell_is_reported_as_failed(tmp_path):
    from testbed.experiments.dqn import EPISODE_EPSILON
    from testbed.experiments.report import unretried_failures

    (tmp_path / "cells").mkdir()
    (tmp_path / "failures").mkdir()
    cell = {"task": "racing", "agent": "dqn-cnn", "budget": 10, "seed": 0}
    (tmp_path / "cells" / "dqn-cnn-10ep-seed0.json").write_text(json.dumps(cell))  # old schedule
    (tmp_path / "failures" / "dqn-cnn-10ep-seed0.txt").write_text("Traceback ...")
    assert unretried_failures(tmp_path) == ["dqn-cnn-10ep-seed0"]
    (tmp_path / "cells" / "dqn-cnn-10ep-seed0.json").write_text(json.dumps(
        {**cell, "exploration": EPISODE_EPSILON}))  # stored by a later run after all
    assert unretried_failures(tmp_path) == []


def test_uncommitted_changes_are_those_of_the_code_not_of_results(tmp_path):
    import subprocess

    from testbed.experiments.provenance import checkout_state

    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    (tmp_path / "testbed").mkdir()
    (tmp_path / "results").mkdir()
    (tmp_path / "testbed" / "code.py").write_text("x = 1\n")
    (tmp_path / "results" / "cell.json").write_text("{}")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "first")
    clean = checkout_state(tmp_path)
    assert len(clean["commit"]) == 40 and clean["uncommitted_changes"] is False
    (tmp_path / "results" / "cell.json").write_text('{"success_rate": 1}')  # a finished cell
    (tmp_path / "testbed" / "new.py").write_text("")  # untracked: not what ran
    assert checkout_state(tmp_path)["uncommitted_changes"] is False
    (tmp_path / "testbed" / "code.py").write_text("x = 2\n")
    assert checkout_state(tmp_path) == {"commit": clean["commit"], "uncommitted_changes": True}
    assert checkout_state(tmp_path / "nowhere") == {"commit": None, "uncommitted_changes": None}


def test_a_cell_says_where_the_checkout_stood_when_it_moved_on_after_the_code_was_imported(
        monkeypatch):
    from testbed.experiments import (
        provenance,
    )

    states = iter([{"commit": "a" * 40, "uncommitted_changes": False}] * 2
                  + [{"commit": "b" * 40, "uncommitted_changes": True}])
    monkeypatch.setattr(provenance, "checkout_state", lambda: next(states))
    provenance.provenance.cache_clear()
    try:
        assert "checkout_at_cell_start" not in provenance.cell_provenance()
        moved_on = provenance.cell_provenance()
    finally:
        provenance.provenance.cache_clear()
    assert moved_on["commit"] == "a" * 40 and moved_on["uncommitted_changes"] is False
    assert moved_on["checkout_at_cell_start"] == {"commit": "b" * 40,
                                                  "uncommitted_changes": True}


@pytest.mark.parametrize("workers, whom", [(1, "driver"), (2, "driver"), (2, "group")])
def test_a_terminated_experiment_leaves_no_process_no_work_folder_and_no_result(
        tmp_path, workers, whom):
    """SIGTERM to the driver alone (``kill PID``) or to its process group (a scheduler)."""
    import contextlib
    import os
    import pathlib
    import signal
    import subprocess
    import sys
    import time

    script = """
import os, pathlib, sys, time
from testbed.experiments import runner
def slow_cell(cell, protocol, work, reused=None, say=None, device="cpu"):
    (work / "data").write_bytes(b"x" * 1000)
    os.write(1, f"{os.getpid()} {work}\\n".encode())  # one write: the workers share the pipe
    time.sleep(120)
runner.run_active_inference = slow_cell  # forked pool workers inherit it
runner.run("mountain-car", "smoke", 2, sys.argv[1], workers=int(sys.argv[2]),
           agents=["active-inference"], budgets=[1], device="cpu")  # forked, so patched
"""
    out = tmp_path / "se"
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    errors = open(tmp_path / "stderr", "w")
    process = subprocess.Popen([sys.executable, "-c", script, str(out), str(workers)],
                               stdout=subprocess.PIPE, stderr=errors, text=True,
                               start_new_session=True, env={**os.environ, "TMPDIR": str(scratch)})
    def alive(pid):
        try:
            return "State:\tZ" not in pathlib.Path(f"/proc/{pid}/status").read_text()
        except FileNotFoundError:
            return False

    try:
        process.stdout.readline()  # "2 cells to run, ..."
        running = [process.stdout.readline().split() for _ in range(workers)]
        assert all(len(r) == 2 for r in running), (running, (tmp_path / "stderr").read_text())
        pids, works = [int(pid) for pid, _ in running], [work for _, work in running]
        assert all(os.path.isdir(work) and work.startswith(str(scratch)) for work in works)
        if whom == "group":
            os.killpg(process.pid, signal.SIGTERM)
        else:
            process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 128 + signal.SIGTERM
        deadline = time.monotonic() + 30
        while any(map(alive, pids)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(map(alive, pids))
    finally:
        with contextlib.suppress(ProcessLookupError):  # whatever a failure left running
            os.killpg(process.pid, signal.SIGKILL)
    assert list(scratch.iterdir()) == []  # every work folder removed
    assert list((out / "cells").iterdir()) == []


def test_the_figure_shows_the_seeds_spread_of_an_arm_run_at_one_budget(tmp_path):
    from testbed.experiments.report import write_figure

    def cells(rates):
        return [{"agent": "active-inference-plus-long", "budget": 100, "seed": seed,
                 "success_rate": rate, "mean_return": -100.0} for seed, rate in enumerate(rates)]

    write_figure(cells([0.5, 0.5]), tmp_path / "flat.png", "mountain-car")
    write_figure(cells([0.2, 0.8]), tmp_path / "spread.png", "mountain-car")  # same mean
    flat, spread = (iio.imread(tmp_path / name) for name in ("flat.png", "spread.png"))
    assert flat.shape == spread.shape and (flat != spread).any()


def test_the_figure_sets_arms_with_equal_scores_side_by_side(tmp_path, monkeypatch):
    import matplotlib.figure

    from testbed.experiments.report import write_figure

    points = []
    save = matplotlib.figure.Figure.savefig

    def recording_savefig(figure, *args, **kwargs):
        points.extend(tuple(line.get_xdata()) for line in figure.axes[0].lines
                      if line.get_marker() == "o")
        return save(figure, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", recording_savefig)
    cells = [{"agent": agent, "budget": budget, "seed": 0, "success_rate": 0.5,
              "mean_return": -100.0}
             for agent in ("dqn-state", "dqn-stack4") for budget in (10, 100)]
    write_figure(cells, tmp_path / "figure.png", "mountain-car")
    assert len(points) == 2 and points[0] != points[1]  # one series an arm, not overlaid
    for first, second in zip(*points, strict=True):
        assert first != second and abs(first / second - 1) < 0.2  # beside, near its budget


def test_the_figure_breaks_an_arms_line_at_a_budget_it_has_not_run(tmp_path, monkeypatch):
    import matplotlib.figure

    from testbed.experiments.report import write_figure

    drawn = {}
    save = matplotlib.figure.Figure.savefig

    def recording_savefig(figure, *args, **kwargs):
        axis = figure.axes[0]
        drawn.update({container.get_label(): container.lines[0].get_ydata()
                      for container in axis.containers})
        return save(figure, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", recording_savefig)
    cells = [{"agent": agent, "budget": budget, "seed": 0, "success_rate": 0.5,
              "mean_return": -100.0}
             for agent, budgets in (("dqn-state", (10, 100, 1000)), ("dqn-stack4", (10, 1000)))
             for budget in budgets]
    write_figure(cells, tmp_path / "figure.png", "mountain-car")
    assert list(drawn["dqn-state"]) == [0.5, 0.5, 0.5]
    gapped = drawn["dqn-stack4"]  # no point at 100, so no line from 10 to 1,000
    assert gapped[0] == gapped[2] == 0.5 and np.isnan(gapped[1])


def _recorded_labels(monkeypatch) -> list:
    """Filled, as each figure is saved, with its labels' rendered boxes, each beside the
    box of the axes."""
    import matplotlib.figure

    placed = []
    save = matplotlib.figure.Figure.savefig

    def recording_savefig(figure, *args, **kwargs):
        renderer = figure.canvas.get_renderer()
        axis = figure.axes[0]
        placed.extend((text.get_window_extent(renderer), axis.get_window_extent(renderer))
                      for text in axis.texts)
        return save(figure, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", recording_savefig)
    return placed


def test_the_figure_stacks_seed_labels_of_nearly_equal_points(tmp_path, monkeypatch):
    from testbed.experiments.report import write_figure

    placed = _recorded_labels(monkeypatch)
    full = [{"agent": "dqn-state", "budget": budget, "seed": seed, "success_rate": 0.0,
             "mean_return": -200.0} for seed in range(3) for budget in (10, 10000)]
    for first, second in ((0.75, 0.74), (0.77, 0.74), (0.74, 0.77), (0.795, 0.798)):
        # the second and third overlapped; the last touched (the 10,000-episode labels)
        placed.clear()
        partial = [{"agent": agent, "budget": 10, "seed": 0, "success_rate": rate,
                    "mean_return": -150.0}
                   for agent, rate in (("active-inference", first), ("dqn-stack4", second))]
        write_figure(full + partial, tmp_path / "figure.png", "mountain-car")
        boxes = [label.padded(2) for label, _ in placed]  # a gap between, not just apart
        assert len(boxes) == 2 and not boxes[0].overlaps(boxes[1]), (first, second)


def test_the_figure_keeps_a_seed_label_at_the_largest_budget_inside_the_axes(tmp_path,
                                                                          monkeypatch):
    from testbed.experiments.report import write_figure

    placed = _recorded_labels(monkeypatch)
    cells = [{"agent": agent, "budget": budget, "seed": seed, "success_rate": 0.75,
              "mean_return": -100.0}
             for agent in ("active-inference", "dqn-state") for budget in (10, 10000)
             for seed in range(3)]
    partial = [cell for cell in cells  # dqn-state, the rightmost arm, at 10,000: two seeds
               if not (cell["agent"] == "dqn-state" and cell["budget"] == 10000
                       and cell["seed"] == 2)]
    write_figure(partial, tmp_path / "figure.png", "mountain-car")
    assert len(placed) == 1
    label, axes = placed[0]
    assert axes.x0 <= label.x0 and label.x1 <= axes.x1, (label, axes)


def test_the_figure_labels_the_budgets_run_in_plain_numbers(tmp_path, monkeypatch):
    import matplotlib.figure

    from testbed.experiments.report import write_figure

    labels = []
    save = matplotlib.figure.Figure.savefig

    def recording_savefig(figure, *args, **kwargs):
        axis = figure.axes[0]
        labels.append(([t.get_text() for t in axis.get_xticklabels()],
                       len(axis.xaxis.get_minorticklocs())))
        return save(figure, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", recording_savefig)
    cells = [{"agent": "dqn-state", "budget": budget, "seed": 0, "success_rate": 0.5,
              "mean_return": -100.0} for budget in (2, 10, 1000, 10000)]
    write_figure(cells, tmp_path / "figure.png", "mountain-car")
    assert labels == [(["2", "10", "1,000", "10,000"], 0)]  # not 2x10^0 and 10^3


def test_the_figure_of_no_finished_cells_says_so(tmp_path, monkeypatch):
    import warnings

    import matplotlib.figure

    from testbed.experiments.report import write_figure

    drawn = []
    save = matplotlib.figure.Figure.savefig

    def recording_savefig(figure, *args, **kwargs):
        axis = figure.axes[0]
        drawn.append((axis.get_title(), [text.get_text() for text in axis.texts]))
        return save(figure, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", recording_savefig)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # not matplotlib's "no artists with labels" warning
        write_figure([], tmp_path / "figure.png", "mountain-car")
    assert (tmp_path / "figure.png").is_file()
    assert drawn == [("sample efficiency, mountain-car", ["no finished cells yet"])]


def test_a_report_waits_for_one_that_another_run_is_writing(tmp_path):
    import fcntl

    from testbed.experiments.report import report

    (tmp_path / "cells").mkdir()
    cell = {"task": "mountain-car", "agent": "dqn-state", "budget": 10, "seed": 0,
            "success_rate": 0.5, "mean_return": -150.0, "mean_steps": 150.0,
            "wall_seconds": 60.0}
    (tmp_path / "cells" / "dqn-state-10ep-seed0.json").write_text(json.dumps(cell))
    other_run = os.open(tmp_path / "cells", os.O_RDONLY)
    fcntl.flock(other_run, fcntl.LOCK_EX)  # as a run sharing the folder does while it reports
    reporting = threading.Thread(target=report, args=(tmp_path, "mountain-car"), daemon=True)
    reporting.start()
    try:
        reporting.join(1.0)
        assert reporting.is_alive() and not (tmp_path / "results.csv").exists()
    finally:  # a failed check must not leave the report waiting
        os.close(other_run)
    reporting.join(60)
    assert not reporting.is_alive() and "dqn-state" in (tmp_path / "results.csv").read_text()


def test_a_damaged_cell_or_manifest_is_named_and_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "se"
    base = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "1", "--out", str(out)]
    run = [*base, "--agents", "dqn-state", "--budgets", "1", "--device", "cpu"]
    assert main(run) == 0
    cell = out / "cells" / "dqn-state-1ep-seed0.json"
    whole = cell.read_text()
    cell.write_text(whole[: len(whole) // 2])  # as a disk fault or a bad merge would leave it
    damaged = cell.read_text()
    capsys.readouterr()
    for argv in ([*base, "--agents", "dqn-state", "--budgets", "2"], [*base, "--report"]):
        assert main(argv) == 2
        error = capsys.readouterr().err
        assert f"{cell} is damaged" in error and "delete it so that the next run" in error
        assert cell.read_text() == damaged  # not overwritten
        assert not (out / "cells" / "dqn-state-2ep-seed0.json").exists()  # nothing ran
    cell.write_text(whole)
    manifest = out / "experiment.json"
    manifest.write_text("[]")
    assert main([*base, "--report"]) == 2
    assert f"{manifest} is damaged (a JSON list)" in capsys.readouterr().err
    assert main(run[:6] + run[8:]) == 2  # no --seeds: the manifest is read for its seed count
    assert manifest.read_text() == "[]"


def test_the_summary_is_the_mean_and_population_spread_over_seeds(tmp_path):
    from testbed.experiments.report import report

    (tmp_path / "cells").mkdir()
    for seed, (rate, total) in enumerate([(0.0, -200.0), (0.5, -150.0), (1.0, -100.0)]):
        cell = {"task": "mountain-car", "agent": "dqn-state", "budget": 10, "seed": seed,
                "success_rate": rate, "mean_return": total, "mean_steps": 150.0}
        (tmp_path / "cells" / f"dqn-state-10ep-seed{seed}.json").write_text(json.dumps(cell))
    report(tmp_path, "mountain-car")
    [row] = json.loads((tmp_path / "results.json").read_text())["summary"]
    spread = np.std([0.0, 0.5, 1.0])  # over the seeds run, not an estimate of a wider population
    assert row == {"agent": "dqn-state", "budget": 10, "seeds": 3, "success_mean": 0.5,
                   "success_std": pytest.approx(spread), "return_mean": -150.0,
                   "return_std": pytest.approx(100 * spread)}
    [written] = csv.DictReader(open(tmp_path / "results.csv"))
    assert float(written["success_std"]) == pytest.approx(spread)
    assert float(written["return_mean"]) == -150.0
    assert "| dqn-state | 10 | 0 to 2 | 0.00 0.50 1.00 | 0.500 | -150.0 |" in (
        tmp_path / "results.md").read_text()


def test_an_episode_succeeds_by_its_info_else_by_terminating():
    from testbed.experiments.evaluation import evaluate

    def success(info, limit=None):
        env = EndsAfter(3, info)
        env = gym.wrappers.TimeLimit(env, limit) if limit else env
        return evaluate(env, lambda _: 0, episodes=2)["success_rate"]

    assert success({"success": False}) == 0.0  # racing's crash off the playfield terminates
    assert success({"success": True}) == 1.0
    assert success({}) == 1.0  # mountain car's flag: terminated is the goal
    assert success({}, limit=2) == 0.0  # timed out first
    assert success({"success": True}, limit=2) == 1.0  # info decides, as it says


@pytest.mark.parametrize("failing_write", [1, 5])  # a model file, or the cell's JSON itself
def test_a_cell_interrupted_while_stored_leaves_the_stored_one_as_it_was(tmp_path, monkeypatch,
                                                                         failing_write):
    import base64
    import io

    from testbed import atomic
    from testbed.experiments.kept_models import KEPT_MODEL_FILES
    from testbed.experiments.store import store_cell
    from training.trainer import FORMAT_VERSION

    (tmp_path / "cells").mkdir()
    path = tmp_path / "cells" / "active-inference-10ep-seed0.json"
    result = {"task": "mountain-car", "agent": "active-inference", "budget": 10, "seed": 0,
              "success_rate": 0.0, "mean_return": -200.0, "mean_steps": 200.0,
              "evaluation_protocol": 2}
    before = json.dumps(result)
    path.write_text(before)
    files = {name: name.encode() for name in KEPT_MODEL_FILES}
    checkpoint = io.BytesIO()  # one the cell's fingerprint can read
    torch.save({"format_version": FORMAT_VERSION, "model": {"w": torch.zeros(2)}}, checkpoint)
    files["checkpoint.pt"] = checkpoint.getvalue()
    result |= {"success_rate": 1.0, "model_files": {
        name: base64.b64encode(data).decode() for name, data in files.items()}}
    publish, writes = atomic.publish, []

    def fails_on_one_write(temporary, target):
        writes.append(pathlib.Path(target).name)
        if len(writes) == failing_write:
            raise OSError("disk full")
        publish(temporary, target)

    monkeypatch.setattr(atomic, "publish", fails_on_one_write)
    with pytest.raises(OSError, match="disk full"):
        store_cell(result, tmp_path)
    assert writes[-1] == (KEPT_MODEL_FILES[0] if failing_write == 1 else path.name)
    assert path.read_text() == before
    assert [p.name for p in (tmp_path / "cells").iterdir()] == [path.name]  # no temporary left


def test_a_pool_worker_killed_mid_cell_fails_its_cells_and_a_rerun_does_only_those(
        tmp_path, monkeypatch, capsys):
    import signal

    from testbed.experiments import (
        dqn,
        protocols,
        runner,
        wording,
    )

    run_dqn = dqn.run_dqn

    def killed_on_seed_0(cell, protocol, say=protocols.silent, device="cpu"):
        if cell.seed == 0:
            os.kill(os.getpid(), signal.SIGKILL)  # as the OOM killer would
        return run_dqn(cell, protocol, say, device)

    monkeypatch.setattr(runner, "run_dqn", killed_on_seed_0)
    out = tmp_path / "se"
    argv = ["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
            "--seeds", "2", "--agents", "dqn-state", "--budgets", "1", "--out", str(out),
            "--device", "cpu", "--workers", "2"]  # forked workers: patched too
    assert main(argv) == 2
    assert "dqn-state-1ep-seed0" in capsys.readouterr().err
    failure = out / "failures" / "dqn-state-1ep-seed0.txt"
    assert "BrokenProcessPool" in failure.read_text()
    names = ("dqn-state-1ep-seed0", "dqn-state-1ep-seed1")
    stored = {name for name in names if (out / "cells" / f"{name}.json").is_file()}
    failed = {name for name in names if (out / "failures" / f"{name}.txt").is_file()}
    assert "dqn-state-1ep-seed0" not in stored and stored | failed == set(names)
    monkeypatch.setattr(runner, "run_dqn", run_dqn)
    assert main(argv) == 0
    assert f"{wording.cells(len(failed))} to run, {len(stored)} already done" in (
        capsys.readouterr().out)
    assert not list((out / "failures").glob("*.txt"))
    assert all((out / "cells" / f"{name}.json").is_file() for name in names)


def test_ray_asked_for_where_it_is_not_installed_is_refused_before_any_cell(
        tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # ``import ray`` raises ImportError
    out = tmp_path / "se"
    assert main(["experiment", "sample-efficiency", "--task", "mountain-car", "--preset", "smoke",
                 "--seeds", "1", "--agents", "dqn-state", "--budgets", "1", "--ray",
                 "--out", str(out)]) == 2
    assert "--ray needs Ray: pip install" in capsys.readouterr().err
    assert not list((out / "cells").glob("*"))


def test_the_racing_figure_plots_mean_returns_and_mountain_car_success(tmp_path, monkeypatch):
    import matplotlib.figure

    from testbed.experiments.report import write_figure

    drawn = []
    save = matplotlib.figure.Figure.savefig

    def recording_savefig(figure, *args, **kwargs):
        axis = figure.axes[0]
        drawn.append((axis.get_ylabel(), axis.get_ylim(),
                      sorted(float(y) for line in axis.lines for y in line.get_ydata())))
        return save(figure, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", recording_savefig)
    cells = [{"agent": "dqn-cnn", "budget": 10, "seed": seed, "success_rate": 0.0,
              "mean_return": value} for seed, value in enumerate([-150.0, 50.0])]
    write_figure(cells, tmp_path / "racing.png", "racing")
    write_figure(cells, tmp_path / "mountain-car.png", "mountain-car")
    (return_label, return_range, returns), (success_label, success_range, rates) = drawn
    assert return_label == "mean return" and -50.0 in returns  # the mean over the two seeds
    assert return_range[0] <= -150 and return_range[1] >= 50  # the spread over seeds shows
    assert success_label == "success rate" and rates == [0.0] * len(rates)
    assert success_range == (-0.05, 1.05)
