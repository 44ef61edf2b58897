"""Tables and the figure, rebuilt from the stored cells: summaries per arm and budget,
markdown, CSV, JSON and figure 8's plot, and what is left to run.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import os
import pathlib
import statistics
from collections.abc import Iterator

import matplotlib
import matplotlib.pyplot as plt
import matplotlib.ticker
import numpy as np

from testbed import atomic
from testbed.experiments.protocols import PROTOCOLS, cells_for
from testbed.experiments.store import cell_of, read_stored, superseded


def grid_progress(task: str, preset: str, seeds: int, results: list[dict]) -> str:
    """How much of the grid the finished cells are: ``69 of 160 cells (4 arms x 4 budgets x
    10 seeds)``."""
    protocol = PROTOCOLS[task, preset]
    grid = {c.name for c in cells_for(task, protocol, seeds)}
    done = sum(cell_of(r).name in grid for r in results)
    return (f"{done} of {len(grid)} cells ({len(protocol.agents)} arms x "
            f"{len(protocol.budgets)} budgets x {seeds} seeds)")


def awaiting_rerun(out: pathlib.Path) -> dict[str, str]:
    """The stored cells left out of the tables until a run does them again, with why
    (:func:`superseded`)."""
    reasons = {p.stem: superseded(read_stored(p))
               for p in sorted((pathlib.Path(out) / "cells").glob("*.json"))}
    return {name: reason for name, reason in reasons.items() if reason}


def unretried_failures(out: pathlib.Path) -> list[str]:
    """The cells whose last try failed and that no later run has stored (their tracebacks
    are in ``out/failures``): missing, or stored only as the result a rerun was to replace."""
    def stored_since(name: str) -> bool:
        path = pathlib.Path(out) / "cells" / f"{name}.json"
        return path.is_file() and not superseded(read_stored(path))

    return sorted(p.stem for p in (pathlib.Path(out) / "failures").glob("*.txt")
                  if not stored_since(p.stem))


def outside_grid(out: pathlib.Path, task: str) -> list[str]:
    """The stored cells of an arm, budget or seed the folder's grid (its preset, as
    experiment.json records it, and seed count) does not have: an arm removed or renamed,
    a budget dropped. The tables leave them out."""
    manifest_path = pathlib.Path(out) / "experiment.json"
    manifest = read_stored(manifest_path) if manifest_path.is_file() else {}
    protocol = PROTOCOLS.get((task, manifest.get("preset")))
    if protocol is None:
        return []
    grid = {c.name for c in cells_for(task, protocol, manifest.get("seeds") or 0)}
    return sorted(path.stem for path in (pathlib.Path(out) / "cells").glob("*.json")
                  if path.stem not in grid)


def report(out: pathlib.Path, task: str) -> list[dict]:
    """Rebuild the tables and the figure from the finished cells (after each one), those to
    be run again (:func:`superseded`) or outside the grid (:func:`outside_grid`) left out;
    returns them."""
    with _one_report_at_a_time(out):
        left_out = set(outside_grid(out, task))
        stored = [read_stored(p) for p in sorted((out / "cells").glob("*.json"))
                  if p.stem not in left_out]
        results = [result for result in stored if not superseded(result)]
        write_tables(results, out)
        write_figure(results, out / "figure.png", task)
    return results


@contextlib.contextmanager
def _one_report_at_a_time(out: pathlib.Path) -> Iterator[None]:
    """Holds an exclusive lock on ``out/cells`` (released when the process dies): of two runs
    sharing ``out`` whose cells finish together, the one that writes the tables last has
    read every cell, the other's as well."""
    folder = os.open(out / "cells", os.O_RDONLY)
    try:
        fcntl.flock(folder, fcntl.LOCK_EX)
        yield
    finally:
        os.close(folder)


def summarise(results: list[dict]) -> list[dict]:
    """Mean and spread over seeds per (agent, budget)."""
    groups: dict[tuple, list[dict]] = {}
    for result in results:
        groups.setdefault((result["agent"], result["budget"]), []).append(result)
    rows = []
    for (agent, budget), cell_results in sorted(groups.items()):
        success = [r["success_rate"] for r in cell_results]
        returns = [r["mean_return"] for r in cell_results]
        rows.append({"agent": agent, "budget": budget, "seeds": len(cell_results),
                     "success_mean": statistics.mean(success),
                     "success_std": statistics.pstdev(success),
                     "return_mean": statistics.mean(returns),
                     "return_std": statistics.pstdev(returns)})
    return rows


def seed_ranges(seeds: list[int]) -> str:
    """``0 to 4, 7`` for [0, 1, 2, 3, 4, 7]."""
    runs: list[list[int]] = []
    for seed in sorted(seeds):
        if runs and seed == runs[-1][-1] + 1:
            runs[-1].append(seed)
        else:
            runs.append([seed])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]} to {r[-1]}" for r in runs)


def markdown_table(results: list[dict]) -> str:
    """Every (agent, budget) that has cells: the seeds run, each seed's success rate, the
    means (the table of ``results/README.md``)."""
    groups: dict[tuple, dict[int, dict]] = {}
    for result in results:
        groups.setdefault((result["budget"], result["agent"]), {})[result["seed"]] = result
    lines = ["| agent | budget (episodes) | seeds run | success rate per seed | mean success "
             "| mean return |", "| --- | ---: | --- | --- | ---: | ---: |"]
    for (budget, agent), by_seed in sorted(groups.items()):
        cells = [by_seed[seed] for seed in sorted(by_seed)]
        per_seed = " ".join(f"{c['success_rate']:.2f}" for c in cells)
        lines.append(f"| {agent} | {budget:,} | {seed_ranges(list(by_seed))} | {per_seed} | "
                     f"{statistics.mean(c['success_rate'] for c in cells):.3f} | "
                     f"{statistics.mean(c['mean_return'] for c in cells):.1f} |")
    return "\n".join(lines)


def write_tables(results: list[dict], out: pathlib.Path) -> None:
    rows = summarise(results)
    table = io.StringIO()
    writer = csv.DictWriter(table, fieldnames=list(rows[0]) if rows else ["agent"])
    writer.writeheader()
    writer.writerows(rows)
    atomic.write_text(out / "results.csv", table.getvalue())
    atomic.write_text(out / "results.json",
                      json.dumps({"summary": rows, "cells": results}, indent=1))
    atomic.write_text(out / "results.md", markdown_table(results) + "\n")


def write_figure(results: list[dict], path: pathlib.Path, task: str) -> None:
    """Success rate (mountain car) or return (racing) against episodes, log axis."""
    matplotlib.use("Agg")

    key = "success" if task == "mountain-car" else "return"
    figure, axis = plt.subplots(figsize=(7.5, 4), dpi=120)
    rows = summarise(results)
    most_seeds = max((r["seeds"] for r in rows), default=0)
    labels_at = {}  # budget -> values of the labels there: a label near one is stacked beside it
    means = [r[f"{key}_mean"] for r in rows]
    span = 1.0 if key == "success" or not means else max(float(np.ptp(means)), 1.0)
    near = 0.06 * span  # labels closer than this on the value axis would overlap
    agents = sorted({r["agent"] for r in rows})
    all_budgets = sorted({r["budget"] for r in rows})
    last_budget = max(all_budgets, default=0)
    for position, agent in enumerate(agents):
        mine = {r["budget"]: r for r in rows if r["agent"] == agent}
        # arms side by side at each budget (a few percent apart on the log axis), so that
        # equal scores and overlapping spreads stay readable as separate bars
        dodge = 10 ** (0.025 * (position - (len(agents) - 1) / 2))
        budgets = np.array(all_budgets) * dodge
        # a budget the arm has not run is NaN: its line breaks there rather than bridging it
        mean = np.array([mine[b][f"{key}_mean"] if b in mine else np.nan for b in all_budgets])
        spread = np.array([mine[b][f"{key}_std"] if b in mine else np.nan for b in all_budgets])
        low, high = mean - spread, mean + spread
        if key == "success":  # a rate's spread stops at 0 and 1, where seeds split 0 / 1
            low, high = np.clip(low, 0, 1), np.clip(high, 0, 1)
        bars = axis.errorbar(budgets, mean, yerr=[mean - low, high - mean], marker="o",
                             capsize=3, elinewidth=1, label=agent)
        colour = bars.lines[0].get_color()
        for budget, x, value in zip(all_budgets, budgets, mean, strict=True):
            row = mine.get(budget)
            if row is None or row["seeds"] >= most_seeds:  # a partial point says so
                continue
            labelled = labels_at.setdefault(budget, [])
            close = [other for other in labelled if abs(value - other) < near]
            labelled.append(value)
            # stacked a line apart from the first close label's point (not from its own,
            # which may lie a little below), upwards or, near the top, downwards
            anchor, stacked = (close[0] if close else value), len(close)
            rise = (-12 - 12 * stacked if key == "success" and anchor > 0.8
                    else 4 + 12 * stacked)  # 12 points a line: 8-point text and a gap
            # left of a point at the largest budget, or it runs out of the axes
            leftwards = budget == last_budget
            axis.annotate(f"{row['seeds']} seed{'s' * (row['seeds'] > 1)}",
                          (x, anchor), textcoords="offset points",
                          xytext=(-5 if leftwards else 5, rise),
                          ha="right" if leftwards else "left", fontsize=8, color=colour,
                          # over the lines that cross it, readable
                          bbox=dict(boxstyle="square,pad=0.1", facecolor="white",
                                    edgecolor="none", alpha=0.8))
    axis.set_xscale("log")
    axis.set_xticks(all_budgets, [f"{budget:,}" for budget in all_budgets])  # not 2x10^0
    axis.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    if key == "success":
        axis.set_ylim(-0.05, 1.05)
    axis.set_xlabel("training episodes")
    axis.set_ylabel("success rate" if key == "success" else "mean return")
    subtitle = f": mean \u00b1 std over {most_seeds} seeds unless marked" if rows else ""
    axis.set_title(f"sample efficiency, {task}{subtitle}", fontsize=10)
    if rows:  # beside the axes, not over them: with six arms no corner is free of points
        axis.legend(loc="upper left", bbox_to_anchor=(1.02, 1), fontsize=8, frameon=False)
    else:  # every cell failed or waits to be run again: say so, not an empty frame
        axis.text(0.5, 0.5, "no finished cells yet", transform=axis.transAxes, ha="center",
                  va="center", color="grey")
    figure.tight_layout()
    with atomic.replacing(path, suffix=".png") as temporary:
        figure.savefig(temporary, bbox_inches="tight")
    plt.close(figure)
