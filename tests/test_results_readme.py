"""The generated account of how each committed experiment cell was produced."""

import json
import runpy
import subprocess

script = runpy.run_path("scripts/update_results_readme.py")


def test_cells_are_grouped_by_code_model_and_evaluation_and_protocol_1_is_left_out(tmp_path):
    cells = tmp_path / "cells"
    cells.mkdir()
    commit = {"provenance": {"commit": "abcdef0123"}, "evaluation_protocol": 2}

    def store(agent, seed, minutes, **extra):
        cell = {"task": "mountain-car", "agent": agent, "budget": 100, "seed": seed,
                "wall_seconds": 60 * minutes, **commit, **extra}
        (cells / f"{agent}-100ep-seed{seed}.json").write_text(json.dumps(cell))

    store("active-inference-plus", 0, 20)
    store("active-inference-plus", 1, 30)
    store("active-inference-plus-long", 0, 25,
          model_from="active-inference-plus-100ep-seed0")
    store("active-inference-plus-select", 0, 0,
          model_from="active-inference-plus-100ep-seed0",
          evaluation_from={"cell": "active-inference-plus-long-100ep-seed0", "commit": "x"})
    store("active-inference-plus-select-rho", 0, 10,
          model_from="active-inference-plus-100ep-seed0", horizon_selection={
              "scores": {"K=15 rho=0.1": {}, "K=15 rho=1": {}},
              "scores_from": {"K=15 rho=0.1": {"cell": "active-inference-plus-select-100ep-seed0",
                                               "commit": "x"}}})
    store("active-inference-plus", 2, 40, evaluation_protocol=1)  # waits: left out

    rows = script["runs_table"](tmp_path).splitlines()[2:]
    assert rows == [
        "| `active-inference-plus` | 100 | 0 to 1 | abcdef0 | its own | acted | 20 to 30 "
        "| not committed |",
        "| `active-inference-plus-long` | 100 | 0 | abcdef0 | the `active-inference-plus` "
        "cell's | acted | 25 | not committed |",
        "| `active-inference-plus-select` | 100 | 0 | abcdef0 | the `active-inference-plus` "
        "cell's | copied from the `active-inference-plus-long` cell | 0 | not committed |",
        "| `active-inference-plus-select-rho` | 100 | 0 | abcdef0 | the "
        "`active-inference-plus` cell's | acted; 1 of 2 selection trees copied from the "
        "`active-inference-plus-select` cell | 10 | not committed |",
    ]


def test_an_arms_rows_follow_their_seeds_not_their_commits(tmp_path):
    cells = tmp_path / "cells"
    cells.mkdir()
    for seed, commit in ((0, "ffff000"), (1, "0000fff"), (2, "8888888")):
        cell = {"task": "mountain-car", "agent": "dqn-state", "budget": 100, "seed": seed,
                "wall_seconds": 60, "provenance": {"commit": commit}, "evaluation_protocol": 2}
        (cells / f"dqn-state-100ep-seed{seed}.json").write_text(json.dumps(cell))

    rows = script["runs_table"](tmp_path).splitlines()[2:]
    assert [row.split(" | ")[2:4] for row in rows] == [
        ["0", "ffff000"], ["1", "0000fff"], ["2", "8888888"]]


def test_cells_between_two_code_changes_share_a_row_and_uncommitted_code_is_marked(tmp_path):
    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t",
                               "-c", "user.email=t@t", *args], check=True,
                              capture_output=True, text=True).stdout.strip()

    (tmp_path / "testbed").mkdir()
    (tmp_path / "testbed" / "code.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "code")
    code = git("rev-parse", "HEAD")
    grid = tmp_path / "results" / "grid"  # below the checkout's top, as the real grids are
    cells = grid / "cells"
    cells.mkdir(parents=True)

    def store(seed, commit, uncommitted=False):
        cell = {"task": "mountain-car", "agent": "dqn-state", "budget": 100, "seed": seed,
                "wall_seconds": 60, "evaluation_protocol": 2,
                "provenance": {"commit": commit, "uncommitted_changes": uncommitted}}
        (cells / f"dqn-state-100ep-seed{seed}.json").write_text(json.dumps(cell))
        git("add", ".")
        git("commit", "-q", "-m", f"results: seed {seed}")
        return git("rev-parse", "HEAD")

    after_results = store(0, code)
    store(1, after_results)  # ran after a results commit: the same code
    store(2, after_results, uncommitted=True)
    rows = script["runs_table"](grid).splitlines()[2:]
    assert [row.split(" | ")[2:4] for row in rows] == [
        ["0 to 1", code[:7]], ["2", f"{code[:7]} + uncommitted changes"]]


def test_not_run_lists_each_budgets_missing_seeds_and_counts_protocol_1_cells_as_missing(tmp_path):
    cells = tmp_path / "cells"
    cells.mkdir()
    protocol = script["PROTOCOL"]
    first, second = protocol.agents[:2]
    for agent in protocol.agents:
        for budget in protocol.budgets:
            for seed in range(10):
                if (agent, budget) == (first, 10) and seed in (3, 7, 8):
                    continue
                if (agent, budget) == (second, 10):
                    continue
                cell = {"agent": agent, "budget": budget, "seed": seed,
                        "evaluation_protocol": 1 if (agent, budget, seed) == (first, 100, 5)
                        else 2}
                (cells / f"{agent}-{budget}ep-seed{seed}.json").write_text(json.dumps(cell))

    assert script["not_run"](tmp_path).splitlines() == [
        f"- 10 episodes: `{first}` seeds 3, 7 to 8; `{second}` all ten seeds",
        f"- 100 episodes: `{first}` seed 5",
    ]


def test_not_run_says_so_when_the_grid_is_whole(tmp_path):
    (tmp_path / "cells").mkdir()
    protocol = script["PROTOCOL"]
    for agent in protocol.agents:
        for budget in protocol.budgets:
            for seed in range(10):
                cell = {"agent": agent, "budget": budget, "seed": seed, "evaluation_protocol": 2}
                (tmp_path / "cells" / f"{agent}-{budget}ep-seed{seed}.json").write_text(
                    json.dumps(cell))
    assert script["not_run"](tmp_path) == "- nothing: every cell is stored"


def test_the_plus_family_table_reads_each_seeds_three_arms_and_skips_seeds_without_a_plus_cell(
        tmp_path):
    cells = tmp_path / "cells"
    cells.mkdir()
    model = {"training": {"final_loss": -300.4}, "imagined_demonstration": {"final_mse": 0.0512}}

    def store(agent, seed, success, steps, **extra):
        cell = {"agent": agent, "budget": 10, "seed": seed, "success_rate": success,
                "mean_steps": steps, "evaluation_protocol": 2, **model, **extra}
        (cells / f"{agent}-10ep-seed{seed}.json").write_text(json.dumps(cell))

    store("active-inference-plus", 0, 0.22, 171.2)
    store("active-inference-plus-long", 0, 1.0, 91.0)
    selection = {"horizon": 20, "episodes": 8,
                 "scores": {"20": {"success_rate": 1.0, "mean_steps": 88.0},
                            "15": {"success_rate": 0.0, "mean_steps": 200.0}}}
    store("active-inference-plus-select", 0, 1.0, 91.0, horizon_selection=selection,
          evaluation_from={"cell": "active-inference-plus-long-10ep-seed0"})
    store("active-inference-plus", 1, 0.99, 120.0)
    store("active-inference-plus-long", 2, 1.0, 90.0)  # no plus cell for seed 2: no row

    rows = script["plus_family_table"](tmp_path, 10).splitlines()[2:]
    assert rows == [
        "| 0 | 0.22 in 171 | 1.00 in 91 | 20: 0 of 8 / 8 of 8 in 88 | 1.00 (the long cell's) "
        "| -300 | 0.051 |",
        "| 1 | 0.99 in 120 | not run | not run | not run | -300 | 0.051 |",
    ]
