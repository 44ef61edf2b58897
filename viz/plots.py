"""PNG plots: training curves (loss, KL, NLL) and the expected free energy of every policy at
one decision, as bars of risk, ambiguity and G (the paper's figures 6 and 7)."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from testbed import atomic


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(figure, path) -> pathlib.Path:
    """Write atomically: the PNG appears only when complete."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic.replacing(path, suffix=".png") as temporary:
        figure.savefig(temporary)
    return path


def training_curves(metrics_path, out) -> pathlib.Path:
    """Loss and its two terms (KL, NLL) per logged step of a ``testbed train`` run."""
    rows = [json.loads(line) for line in pathlib.Path(metrics_path).read_text().splitlines()
            if line.strip()]
    if not rows:
        raise ValueError(f"{metrics_path} holds no logged steps yet")
    plt = _pyplot()
    figure, axes = plt.subplots(1, 3, figsize=(11, 3.2), dpi=110)
    steps = [row["step"] for row in rows]
    for axis, key in zip(axes, ("loss", "kl", "nll"), strict=True):
        axis.plot(steps, [row[key] for row in rows])
        axis.set_title({"loss": "free energy (eq. 8)", "kl": "KL", "nll": "NLL"}[key])
        axis.set_xlabel("step")
        axis.grid(alpha=0.3)
    figure.tight_layout()
    try:
        return _save(figure, out)
    finally:
        plt.close(figure)


ROWS_FROM = 13  # leaves from which the bars lie in rows: D=6 with two actions has 64


def policy_bars(plan, labels: list[str], out, title: str = "") -> pathlib.Path:
    """Risk, ambiguity and G of every leaf policy of one decision (figures 6 and 7): side by
    side for a few policies, one row each for a deep tree, the lowest G in bold."""
    from training.plan_report import leaf_summaries

    names, risks, ambiguities = zip(*leaf_summaries(plan, labels), strict=True)
    totals = np.add(risks, ambiguities)
    rows = len(names) >= ROWS_FROM
    plt = _pyplot()
    size = (8, 0.24 * len(names) + 1.6) if rows else (max(5, 0.7 * len(names) + 2), 3.5)
    figure, axis = plt.subplots(figsize=size, dpi=110)
    position = np.arange(len(names))
    draw = axis.barh if rows else axis.bar
    for offset, values, label in ((-0.27, risks, "risk (KL)"),
                                  (0.0, ambiguities, "ambiguity / rho"), (0.27, totals, "G")):
        draw(position + offset, values, 0.27, label=label)
    if rows:
        axis.set_yticks(position, names)
        axis.set_ylim(len(names) - 0.5, -0.5)  # the tree's order, read from the top
        axis.axvline(0, color="black", linewidth=0.5)
        ticks = axis.get_yticklabels()
    else:
        axis.set_xticks(position, names, rotation=45, ha="right")
        axis.axhline(0, color="black", linewidth=0.5)
        ticks = axis.get_xticklabels()
    ticks[int(np.argmin(totals))].set_fontweight("bold")
    axis.set_title(title or "expected free energy per policy", pad=22 if rows else None)
    if rows:  # above the rows, where it hides no bar
        axis.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=3, frameon=False)
    else:
        axis.legend()
    figure.tight_layout()
    try:
        return _save(figure, out)
    finally:
        plt.close(figure)
