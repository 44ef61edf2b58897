"""The free-energy loss (paper eq. 8), and the observation overshooting this project adds
to it (off by default): what ``testbed train`` minimises."""

from __future__ import annotations

import dataclasses
import math

import torch

from training.model import StateSpaceModel, kl_divergence


@dataclasses.dataclass
class LossOptions:
    """Beyond the paper, all off by default: free nats (KL below this many nats is not
    penalised), a KL weight (beta) and observation overshooting (see :func:`free_energy`)."""

    free_nats: float = 0.0
    kl_weight: float = 1.0
    overshooting: int = 0  # open-loop horizon H of the multi-step prediction term (0: off)
    overshooting_weight: float = 1.0
    overshooting_stride: int = 5  # an open-loop rollout starts every this many steps


def free_energy(
    model: StateSpaceModel,
    observations: torch.Tensor,
    actions: torch.Tensor,
    mask: torch.Tensor | None = None,
    options: LossOptions | None = None,
) -> dict:
    """Eq. 8: sum over t of KL(posterior || prior) - log p(o_t | s_t), one sample, batch mean.

    Returns ``loss`` and its two terms, ``kl`` and ``nll``, each per sequence (batch mean).
    """
    options = options or LossOptions()
    rollout = model.observe(observations, actions)
    batch, steps = observations.shape[:2]
    mask = torch.ones(batch, steps, device=observations.device) if mask is None else mask.float()
    kls, nlls = [], []
    for t in range(steps):
        kl = kl_divergence(rollout["posteriors"][t], rollout["priors"][t])
        if options.free_nats:
            kl = torch.clamp(kl, min=options.free_nats)
        kls.append(kl)
        nlls.append(-model.likelihood(rollout["states"][:, t]).log_prob(rollout["targets"][:, t]))
    kl = (torch.stack(kls, 1) * mask).sum(1).mean()
    nll = (torch.stack(nlls, 1) * mask).sum(1).mean()
    losses = {"loss": options.kl_weight * kl + nll, "kl": kl, "nll": nll}
    if options.overshooting:
        overshooting = open_loop_nll(model, rollout, actions, mask, options.overshooting,
                                     options.overshooting_stride)
        losses["loss"] = losses["loss"] + options.overshooting_weight * overshooting
        losses["overshooting"] = overshooting
    return losses


def open_loop_nll(model, rollout, actions, mask, horizon: int, stride: int) -> torch.Tensor:
    """Observation overshooting: the error of observations imagined h = 1..H steps open loop
    from the filtered s_t by the transition alone (as the planner imagines them), per
    sequence, on the scale of eq. 8's likelihood term (summed over start steps t, averaged
    over h).

    Eq. 8 trains the transition one step at a time; the planner rolls it 30 to 90 steps, and
    the errors that compound there are what this term sees. Each horizon's predictions are
    scored as a Gaussian whose variance is their own mean squared error (its maximum
    likelihood value), so the term is half the log of that error per observation dimension:
    scale-free, it cannot swamp eq. 8 as the one-step likelihood sharpens."""
    states, targets = rollout["states"], rollout["targets"]
    batch, steps = states.shape[:2]
    starts = torch.arange(0, steps - 1, stride, device=states.device)
    state = states[:, starts].flatten(0, 1)
    total = states.new_zeros(())
    for h in range(1, horizon + 1):
        index = starts + h
        inside = index < steps
        index = index.clamp(max=steps - 1)
        weight = (mask[:, index] * inside).flatten(0, 1)
        if not weight.any():
            break
        state = model.transition(state, actions[:, index].flatten(0, 1)).sample()
        error = (model.likelihood(state).mean - targets[:, index].flatten(0, 1)) ** 2
        error = error.flatten(1)
        squared = (error * weight[:, None]).sum(0) / weight.sum()  # per observation dimension
        nll = 0.5 * (torch.log(2 * math.pi * squared + 1e-12) + 1).sum()
        total = total + nll * weight.sum() * stride / batch
    return total / horizon
