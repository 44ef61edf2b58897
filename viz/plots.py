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


def policy_bars(plan, labels: list[str], out, title: str = "") -> pathlib.Path:
    """Risk, ambiguity and G of every leaf policy of one decision (figures 6 and 7)."""
    from training.planner import leaf_summaries

    names, risks, ambiguities = zip(*leaf_summaries(plan, labels), strict=True)
    plt = _pyplot()
    figure, axis = plt.subplots(figsize=(max(5, 0.7 * len(names) + 2), 3.5), dpi=110)
    x = np.arange(len(names))
    axis.bar(x - 0.27, risks, 0.27, label="risk (KL)")
    axis.bar(x, ambiguities, 0.27, label="ambiguity / rho")
    axis.bar(x + 0.27, np.add(risks, ambiguities), 0.27, label="G")
    axis.set_xticks(x, names, rotation=45, ha="right")
    axis.axhline(0, color="black", linewidth=0.5)
    axis.set_title(title or "expected free energy per policy")
    axis.legend()
    figure.tight_layout()
    try:
        return _save(figure, out)
    finally:
        plt.close(figure)
