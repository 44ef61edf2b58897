"""Reading a :class:`~training.planner.Plan`: quantities summed along every leaf policy's
path, the table ``testbed run --explain`` prints (figures 6 and 7 in numbers), and which
policy the same imagined tree picks at other rhos (the levels keep the entropy before 1/rho,
so re-weighing needs no new imagining).
"""

from __future__ import annotations

import math

import torch

from training.planner import Plan, backed_up


def root_G_at(plan: Plan, rho: float) -> torch.Tensor:
    """The root G that the same imagined tree gives at another rho (``math.inf``: the risk
    alone). The levels keep the entropy before 1/rho, so re-weighing the trade-off needs no
    new imagining; at ``plan.rho`` this is ``plan.G`` (to rounding, for a tree imagined on a
    GPU)."""
    local_sums = [(level["risk"] + (0.0 if math.isinf(rho) else level["entropy"] / rho)).sum(1)
                  for level in plan.levels]
    return backed_up(local_sums, len(plan.G), plan.gamma)[0]


def leaf_totals(plan: Plan, key: str) -> torch.Tensor:
    """A per-step quantity of the levels (``risk``, ``risk_distance``, ``ambiguity``) summed
    along every leaf's path from the root: (leaves,), leaves in the last level's order."""
    depth, count = len(plan.levels), len(plan.G)
    leaves = torch.arange(plan.levels[-1]["G"].shape[0])
    return sum(plan.levels[level][key][leaves // count ** (depth - 1 - level)].sum(-1)
               for level in range(depth))


def leaf_path_mean(plan: Plan, key: str) -> float:
    """A per-step quantity (e.g. ``observation_variance``, ``entropy``) averaged over every
    leaf policy's whole path of D x K steps, then over the leaves."""
    steps = len(plan.levels) * plan.levels[0][key].shape[1]
    return float(leaf_totals(plan, key).mean()) / steps


def leaf_summaries(plan: Plan, labels: list[str]) -> list[tuple[str, float, float]]:
    """(policy path such as ``0-1-1``, summed risk, summed ambiguity) of every leaf."""
    depth, count = len(plan.levels), len(labels)
    risks, ambiguities = leaf_totals(plan, "risk"), leaf_totals(plan, "ambiguity")
    leaves = []
    for leaf in range(len(risks)):
        path = [labels[leaf // count ** (depth - 1 - level) % count] for level in range(depth)]
        leaves.append(("-".join(path), float(risks[leaf]), float(ambiguities[leaf])))
    return leaves


def explain(plan: Plan, labels: list[str]) -> str:
    """The table of every leaf policy's risk, ambiguity and G (figures 6 and 7 in numbers)."""
    width = 6 * len(plan.levels) + 4
    rows = [f"{'policy':<{width}} {'risk':>10} {'(distance)':>10} {'ambiguity':>10} {'G':>10}"]
    distances = leaf_totals(plan, "risk_distance")
    for (name, risk, ambiguity), distance in zip(leaf_summaries(plan, labels), distances,
                                                 strict=True):
        rows.append(f"{name:<{width}} {risk:>10.2f} {float(distance):>10.2f} {ambiguity:>10.2f} "
                    f"{risk + ambiguity:>10.2f}")
    rows.append("(distance): the part of the risk from the imagined mean's distance to the "
                "preferred state; the rest is the imagined spread's")
    steps = len(plan.levels) * plan.levels[0]["observation_variance"].shape[1]
    rows.append(f"predicted-observation variance, mean over the {len(distances)} policies' "
                f"{steps} steps: {leaf_path_mean(plan, 'observation_variance'):.3g} "
                f"(ambiguity per step before 1/rho: {leaf_path_mean(plan, 'entropy'):.3f} nats)")
    rows.append(
        "root G: "
        + ", ".join(f"{label}={float(g):.2f}" for label, g in zip(labels, plan.G, strict=True))
        + f"; chosen: {labels[plan.action_index]}"
    )
    rows.append(rho_sweep(plan, labels))
    return "\n".join(rows)


SWEEP_FACTORS = (0.01, 0.1, 1.0, 10.0, 100.0)


def rho_sweep(plan: Plan, labels: list[str]) -> str:
    """Which first action the lowest root G picks at rhos around the plan's, on these same
    imagined trajectories: it shows whether the risk or the ambiguity decided."""
    choices = []
    for rho in [plan.rho * factor for factor in SWEEP_FACTORS] + [math.inf]:
        given = rho == plan.rho
        label = labels[int(torch.argmin(plan.G if given else root_G_at(plan, rho)))]
        name = "risk alone" if math.isinf(rho) else f"rho={rho:g}"
        choices.append(f"{name}: {label}" + (" (the given rho)" if given else ""))
    return "lowest root G on these trajectories at " + ", ".join(choices)
