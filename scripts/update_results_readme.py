"""Copy the mountain-car experiment's committed results into README.md, docs/results.md and
results/README.md.

Run after `testbed experiment sample-efficiency ... --report` has rebuilt `results.md` and
`results.json`: it replaces the per-cell table in results/README.md, the summary between the
`<!-- sample-efficiency summary -->` markers in README.md and docs/results.md, and the
"N of M cells (K arms)" counts (M and K from the paper protocol, ten seeds). Cells that
`--report` leaves out (those to be run again) count neither as cells nor in the hours.
Between the `<!-- not run -->` (and `<!-- racing not run -->`) markers of docs/results.md it
lists the cells not run yet, and between the `<!-- plus family at 10 episodes -->` markers of
results/README.md the plus, long and select arms at 10 episodes seed by seed.
Between the `<!-- runs -->` markers of results/README.md it writes, for each grid (mountain
car and racing), how every stored cell was produced: grouped by arm, budget, the code that
ran it (the last commit that changed the code, marked where the checkout had uncommitted
changes) and where its model and evaluation came from, with the seeds, minutes a
cell and the day the cell was committed (from git: commit new cells before running this, or
they read "not committed"). The prose around them (what each new cell showed) is still
written by hand.
"""

import functools
import json
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

from testbed.experiments.protocols import PROTOCOLS
from testbed.experiments.provenance import SOURCE_FOLDERS
from testbed.experiments.report import seed_ranges
from testbed.experiments.store import superseded

ROOT = Path(__file__).resolve().parent.parent
GRID = ROOT / "results" / "sample-efficiency-mountain-car"
GRIDS = {"mountain car": GRID, "racing": ROOT / "results" / "sample-efficiency-racing"}
PROTOCOL = PROTOCOLS[("mountain-car", "paper")]
SEEDS = 10
GRID_CELLS = len(PROTOCOL.agents) * len(PROTOCOL.budgets) * SEEDS
ARMS = ["no", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten"][
    len(PROTOCOL.agents)] + " arms"
MARKER_START = "<!-- sample-efficiency summary -->"
MARKER_END = "<!-- /sample-efficiency summary -->"
RUNS_START, RUNS_END = "<!-- runs -->", "<!-- /runs -->"
NOT_RUN = {"mountain car": ("<!-- not run -->", "<!-- /not run -->", PROTOCOL),
           "racing": ("<!-- racing not run -->", "<!-- /racing not run -->",
                      PROTOCOLS[("racing", "paper")])}


def cell_table() -> str:
    """The per-cell markdown table `--report` wrote, without a trailing newline."""
    return (GRID / "results.md").read_text().strip()


def current_cells() -> list[dict]:
    """The cells the tables hold, as `--report` wrote them to results.json."""
    return json.loads((GRID / "results.json").read_text())["cells"]


def summary_table() -> str:
    """Mean success +- std over seeds, one row per arm, one column per budget, with wall hours."""
    rows = json.loads((GRID / "results.json").read_text())["summary"]
    summary = {(row["agent"], row["budget"]): row for row in rows}
    hours = defaultdict(float)
    for cell in current_cells():
        hours[cell["agent"]] += cell["wall_seconds"] / 3600
    waiting = defaultdict(int)  # (agent, budget) -> cells to be run again
    for path in (GRID / "cells").glob("*.json"):
        cell = json.loads(path.read_text())
        if superseded(cell):
            waiting[cell["agent"], cell["budget"]] += 1
    header = "| agent | " + " | ".join(f"{b:,} ep" for b in PROTOCOL.budgets) + " | cell hours |"
    lines = [header, "| --- |" + " ---: |" * (len(PROTOCOL.budgets) + 1)]
    for agent in PROTOCOL.agents:
        entries = []
        for budget in PROTOCOL.budgets:
            row, again = summary.get((agent, budget)), waiting[agent, budget]
            later = f"{again} to run again"
            if row is None:
                entries.append(later if again else "not run")
            else:
                mean, std = row["success_mean"], row["success_std"]
                entries.append(f"{mean:.2f} +- {std:.2f} ({row['seeds']}"
                               + (f"; {later})" if again else ")"))
        lines.append(f"| `{agent}` | " + " | ".join(entries) + f" | {hours[agent]:.1f} |")
    return "\n".join(lines)


def committed_on(path: Path) -> str:
    """The day git last committed ``path``, or "not committed" for a new, changed or
    untracked file (or one outside a repository)."""
    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args, "--", path.name], cwd=path.parent,
                              capture_output=True, text=True)
    status = git("status", "--porcelain")
    if status.returncode or status.stdout.strip():
        return "not committed"
    return git("log", "-1", "--format=%cs").stdout.strip() or "not committed"


@functools.cache
def last_code_change(commit: str, repo: Path) -> str:
    """The last commit up to ``commit`` that changed the code a cell runs (results commits
    change none), or ``commit`` itself where git does not know it."""
    found = subprocess.run(["git", "log", "-1", "--format=%H", commit, "--",
                            *(f":(top){folder}" for folder in SOURCE_FOLDERS)],
                           cwd=repo, capture_output=True, text=True)
    return (found.stdout.strip() if found.returncode == 0 else "") or commit


def code_version(provenance: dict, repo: Path) -> str:
    """The code a cell ran, as a short commit: cells started between two code changes share
    one, however many results commits came between."""
    commit = provenance.get("commit")
    if not commit:
        return "not recorded"
    code = last_code_change(commit, repo)[:7]
    return code + (" + uncommitted changes" if provenance.get("uncommitted_changes") else "")


def arm_of(cell_name: str) -> str:
    """``active-inference-plus-long-100ep-seed3`` -> ``active-inference-plus-long``."""
    return re.sub(r"-\d+ep-seed\d+$", "", cell_name)


def how_produced(cell: dict) -> tuple[str, str]:
    """Where a cell's model, its evaluation and any selection scores it copied came from,
    named by the source cell's arm."""
    model = (f"the `{arm_of(cell['model_from'])}` cell's" if cell.get("model_from")
             else "its own")
    if cell.get("evaluation_from"):
        evaluation = f"copied from the `{arm_of(cell['evaluation_from']['cell'])}` cell"
    elif cell.get("evaluated_before_resets"):
        evaluation = "acted again (protocol 2)"
    else:
        evaluation = "acted"
    selection = cell.get("horizon_selection", {})
    if selection.get("scores_from"):
        arms = sorted({arm_of(origin["cell"]) for origin in selection["scores_from"].values()})
        evaluation += (f"; {len(selection['scores_from'])} of {len(selection['scores'])} "
                       f"selection trees copied from the {', '.join(f'`{a}`' for a in arms)} "
                       "cell")
    return model, evaluation


def runs_table(grid: Path) -> str:
    """One row per (arm, budget, code commit, model source, evaluation source) of stored cells."""
    groups: dict[tuple, list[tuple[int, float, str]]] = defaultdict(list)
    for path in sorted((grid / "cells").glob("*.json")):
        cell = json.loads(path.read_text())
        if superseded(cell):
            continue
        code = code_version(cell.get("provenance", {}), grid)
        order = PROTOCOL.agents.index(cell["agent"]) if cell["agent"] in PROTOCOL.agents else 0
        key = (order, cell["budget"], cell["agent"], code, *how_produced(cell))
        groups[key].append((cell["seed"], cell["wall_seconds"] / 60, committed_on(path)))
    lines = ["| agent | budget | seeds | code | model | evaluation | minutes a cell | committed |",
             "| --- | ---: | --- | --- | --- | --- | ---: | --- |"]
    def first_seed_order(group):  # rows of one arm and budget in the order of their seeds
        (order, budget, *_), cells = group
        return order, budget, min(seed for seed, _, _ in cells)

    for (_, budget, agent, code, model, evaluation), cells in sorted(groups.items(),
                                                                     key=first_seed_order):
        minutes = sorted(m for _, m, _ in cells)
        span = (f"{minutes[0]:.0f}" if round(minutes[0]) == round(minutes[-1])
                else f"{minutes[0]:.0f} to {minutes[-1]:.0f}")
        days = sorted({day for _, _, day in cells})
        lines.append(f"| `{agent}` | {budget:,} | {seed_ranges([s for s, _, _ in cells])} | "
                     f"{code} | {model} | {evaluation} | {span} | {', '.join(days)} |")
    return "\n".join(lines)


def protocol_2_cells(grid: Path) -> dict[tuple[str, int, int], dict]:
    """The grid's stored cells that the tables hold, by (agent, budget, seed)."""
    cells = (json.loads(path.read_text()) for path in (grid / "cells").glob("*.json"))
    return {(cell["agent"], cell["budget"], cell["seed"]): cell for cell in cells
            if not superseded(cell)}


def not_run(grid: Path, protocol=PROTOCOL) -> str:
    """The paper grid's cells with no stored protocol-2 result, one line per budget: each arm
    with the seeds it lacks (``all ten seeds`` when it lacks them all)."""
    stored = protocol_2_cells(grid)
    lines = []
    for budget in protocol.budgets:
        arms = []
        for agent in protocol.agents:
            missing = [s for s in range(SEEDS) if (agent, budget, s) not in stored]
            if missing:
                seeds = ("all ten seeds" if len(missing) == SEEDS else
                         f"seed{'s' if len(missing) > 1 else ''} {seed_ranges(missing)}")
                arms.append(f"`{agent}` {seeds}")
        if arms:
            lines.append(f"- {budget:,} episodes: " + "; ".join(arms))
    return "\n".join(lines) or "- nothing: every cell is stored"


PLUS = "active-inference-plus"
PLUS_TABLE_START, PLUS_TABLE_END = "<!-- plus family at 10 episodes -->", "<!-- /plus family -->"


def plus_family_table(grid: Path, budget: int) -> str:
    """Seed by seed at ``budget``: the plus, long and select arms' success (and mean steps),
    the K the select arm chose on its eight starts, and how well the shared model trained."""
    def scored(result: dict) -> str:
        return f"{result['success_rate']:.2f} in {result['mean_steps']:.0f}"

    def starts(score: dict, episodes: int) -> str:
        reached = round(score["success_rate"] * episodes)
        return f"{reached} of {episodes}" + (f" in {score['mean_steps']:.0f}" if reached else "")

    lines = ["| seed | plus (K=15) | long (K=20) | select: K chosen, 8 starts at K=15 / K=20 "
             "| select | final loss | imagined-demonstration error |",
             "| --- | ---: | ---: | --- | ---: | ---: | ---: |"]
    stored = protocol_2_cells(grid)
    for seed in range(SEEDS):
        plus, long, select = (stored.get((PLUS + arm, budget, seed))
                              for arm in ("", "-long", "-select"))
        if plus is None:
            continue
        chosen = select_entry = "not run"
        if select:
            selection = select["horizon_selection"]
            chosen = f"{selection['horizon']}: " + " / ".join(
                starts(selection["scores"][k], selection["episodes"])
                for k in sorted(selection["scores"], key=int))
            source = select.get("evaluation_from", {}).get("cell")
            select_entry = f"{select['success_rate']:.2f} " + (
                f"(the {arm_of(source).removeprefix(PLUS).strip('-') or 'plus'} cell's)"
                if source else "(acted)")
        lines.append(f"| {seed} | {scored(plus)} | {scored(long) if long else 'not run'} | "
                     f"{chosen} | {select_entry} | "
                     f"{plus['training']['final_loss']:.0f} | "
                     f"{plus['imagined_demonstration']['final_mse']:.3f} |")
    return "\n".join(lines)


def replace_between(text: str, start: str, end: str, body: str, where: Path) -> str:
    """Replace what lies between two marker lines; refuse if the markers are missing."""
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    if not pattern.search(text):
        sys.exit(f"{where}: markers {start!r} and {end!r} not found; put them around the table")
    return pattern.sub(lambda _: f"{start}\n{body}\n{end}", text)


def main() -> None:
    cells = len(current_cells())
    results_readme = ROOT / "results" / "README.md"
    text = results_readme.read_text()
    table = re.compile(r"^\| agent \| budget.*?(?=\n\n)", re.S | re.M)
    if not table.search(text):
        sys.exit(f"{results_readme}: no table starting with '| agent | budget' to replace")
    text = table.sub(lambda _: cell_table(), text, count=1)
    text = re.sub(r"\d+ of \d+ cells \(\w+ arms\)", f"{cells} of {GRID_CELLS} cells ({ARMS})",
                  text)
    runs = "\n\n".join(f"{name}:\n\n{runs_table(grid)}" for name, grid in GRIDS.items())
    text = replace_between(text, RUNS_START, RUNS_END, runs, results_readme)
    text = replace_between(text, PLUS_TABLE_START, PLUS_TABLE_END, plus_family_table(GRID, 10),
                           results_readme)
    results_readme.write_text(text)

    readme, results_page = ROOT / "README.md", ROOT / "docs" / "results.md"
    text = replace_between(readme.read_text(), MARKER_START, MARKER_END, summary_table(), readme)
    readme.write_text(_cell_count(text, cells))
    text = replace_between(results_page.read_text(), MARKER_START, MARKER_END, summary_table(),
                           results_page)
    for name, (start, end, protocol) in NOT_RUN.items():
        text = replace_between(text, start, end, not_run(GRIDS[name], protocol), results_page)
    results_page.write_text(_cell_count(text, cells))
    print(f"{cells} of {GRID_CELLS} mountain-car cells ({ARMS}); README.md, docs/results.md "
          "and results/README.md updated")


def _cell_count(text: str, cells: int) -> str:
    return re.sub(r"\d+ of \d+ mountain-car cells\s+\(\w+ arms\)",
                  f"{cells} of {GRID_CELLS} mountain-car cells ({ARMS})", text)


if __name__ == "__main__":
    main()
