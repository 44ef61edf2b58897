"""Expected free energy by tree search over repeated-action policies (paper eq. 10, figure 4).

From a belief of N state samples, every base policy (one action repeated K steps) is
imagined with the transition model; at each imagined step

- risk is KL(Normal(sample mean, sample variance) || preferred-state Gaussian), in the raw
  latent as the paper has it or, optionally, in a :class:`RiskMetric`'s coordinates,
- ambiguity is (1/rho) times the entropy of Normal(mean, variance) of the sampled
  observations (or, as an option, the likelihood's expected entropy; for images the
  spread of the decoded means with a variance floor of 1e-4).

The recursion goes D levels deep: a branch's G is its own K-step sum plus its children's
G weighted by softmax(-gamma G). All branches of one depth advance together, one batched
transition call per imagined step, so a decision costs K x D transition calls whatever
the numbers of policies and samples (a model's fused ``sample_rollout`` runs those K steps
as plain matrix products).

The tree is imagined on the device the model's parameters are on (a GPU for pixels); the
random draws come from the planner's CPU generator whatever that device, so a seed imagines
the same noise on either, and a :class:`Plan` is returned on the CPU for logs and pictures.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from training.devices import autocast, check_precision
from training.model import Gaussian, kl_divergence

LOG_2PI_E = math.log(2 * math.pi * math.e)
DECODE_BATCH = 2048  # images per decoder call when a level's steps are decoded together


def _option(default, flag: str, help: str, **metadata) -> dataclasses.Field:
    """A field with the flag and help text the command line shows for it."""
    return dataclasses.field(default=default, metadata={"flag": flag, "help": help, **metadata})


@dataclasses.dataclass
class PlannerConfig:
    """The planner's settings; the CLI's flags are generated from these fields (their
    ``metadata``), so a new option is one field here."""

    horizon: int = _option(30, "--K", "K: steps each policy repeats")
    depth: int = _option(3, "--D", "D: levels of the tree")
    samples: int = _option(100, "--N", "N: belief samples per branch")
    rho: float = _option(0.1, "--rho", "rho: trades risk against ambiguity (eq. 10)")
    gamma: float = _option(1.0, "--gamma", "precision of the softmax over policies (the paper "
                                           "gives none)")
    ambiguity: str = _option("sample", "--ambiguity", "entropy of the sampled observations "
                             "(the paper's) or the likelihood's expected entropy",
                             choices=("sample", "expected"))
    selection: str = _option("argmin", "--selection", "the lowest G (the paper's) or a draw "
                             "from softmax(-gamma G)", choices=("argmin", "sample"))
    pixel_variance_floor: float = _option(1e-4, "--pixel-variance-floor",
                                          "floor of the decoded pixels' variance")
    state_variance_floor: float = _option(1e-6, "--state-variance-floor",
                                          "floor of the imagined states' variance")
    state_statistics: str = _option(
        "samples", "--state-statistics", "the imagined states' Gaussian for the risk: the "
        "samples' mean and variance (the paper's), or the moments of the mixture of the "
        "transition's Gaussians they were drawn from (the same in expectation, far less "
        "noisy at a small N)", choices=("samples", "moments"))
    risk: str = _option(
        "kl", "--risk", "the risk of eq. 10: the KL of the imagined states from the preferred "
        "ones (the paper's), or its distance part alone, 0.5 ||(mean - preferred) / std||^2 "
        "(without the spread part, which rewards futures the model is unsure of)",
        choices=("kl", "distance"))
    ambiguity_stride: int = _option(
        1, "--ambiguity-stride", "for the ambiguity decode the first, every this many and the "
        "last imagined step, the steps between interpolated linearly (1: every step, eq. 10 "
        "exact); a pixel model's decodes are most of a decision")
    precision: str = _option("fp32", "--precision", "fp32 (exact), or bf16: the pixel "
                             "decodes of the ambiguity in bfloat16 (the statistics in float32); "
                             "a CPU with AVX-512 BF16 or AMX", choices=("fp32", "bf16"))

    def validate(self) -> None:
        for name, letter in (("horizon", "K"), ("depth", "D"), ("samples", "N")):  # the paper's
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} ({letter}) must be an integer >= 1, got {value!r}")
        if not (self.rho > 0 and math.isfinite(self.rho)):
            raise ValueError(f"rho must be a finite number > 0, got {self.rho!r}")
        if not (self.gamma >= 0 and math.isfinite(self.gamma)):
            raise ValueError(f"gamma must be a finite number >= 0, got {self.gamma!r}")
        if self.ambiguity not in ("sample", "expected"):
            raise ValueError(f"ambiguity must be 'sample' or 'expected', got {self.ambiguity!r}")
        if self.selection not in ("argmin", "sample"):
            raise ValueError(f"selection must be 'argmin' or 'sample', got {self.selection!r}")
        if not isinstance(self.ambiguity_stride, int) or not (
                1 <= self.ambiguity_stride <= self.horizon):
            raise ValueError(f"ambiguity_stride must be an integer in [1, K={self.horizon}], "
                             f"got {self.ambiguity_stride!r}")
        if self.risk not in ("kl", "distance"):
            raise ValueError(f"risk must be 'kl' or 'distance', got {self.risk!r}")
        if self.state_statistics not in ("samples", "moments"):
            raise ValueError("state_statistics must be 'samples' or 'moments', got "
                             f"{self.state_statistics!r}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")


@dataclasses.dataclass
class RiskMetric:
    """The coordinates the risk is measured in: ``z = (s - mean) @ matrix.T``; the preferred
    state is mapped the same way and its std is read in these coordinates.

    Without one the risk is measured in the raw latent, as the paper does. The latent's scale
    is whatever training made it: on mountain car it stretches position about eight times more
    than velocity, so stalling looks close to the flag. :meth:`whitening` measures distances
    in units of the training data's own spread instead."""

    mean: torch.Tensor  # (S,)
    matrix: torch.Tensor  # (S, S)

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        return (states - self.mean) @ self.matrix.T

    @classmethod
    def whitening(cls, states: torch.Tensor, floor: float = 1e-6) -> RiskMetric:
        """Zero mean, identity covariance for ``states`` (T, S), e.g. posterior means over the
        training data (a floor keeps a flat direction finite)."""
        if states.ndim != 2 or len(states) <= states.shape[1]:
            raise ValueError(f"whitening needs (T, S) states with T > S, got {tuple(states.shape)}")
        states = states.double()
        values, vectors = torch.linalg.eigh(torch.cov(states.T))
        matrix = vectors @ torch.diag(values.clamp_min(floor).rsqrt()) @ vectors.T
        return cls(states.mean(0).float(), matrix.float())

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "matrix": self.matrix.tolist()}

    @classmethod
    def from_json(cls, data: dict, state_size: int) -> RiskMetric:
        mean, matrix = torch.tensor(data["mean"]), torch.tensor(data["matrix"])
        if mean.shape != (state_size,) or matrix.shape != (state_size, state_size):
            raise ValueError(f"a risk metric for {state_size} states needs a mean of "
                             f"{state_size} and a {state_size}x{state_size} matrix, got "
                             f"{tuple(mean.shape)} and {tuple(matrix.shape)}")
        return cls(mean, matrix)


@dataclasses.dataclass
class Plan:
    """Everything one decision computed, for acting, logs, plots and tests.

    ``levels[d]`` describes the P^(d+1) branches of depth d+1, in order (branch b's
    children are b*P .. b*P+P-1): ``risk`` and ``ambiguity`` (branches, K) per step,
    ``risk_distance`` (branches, K) the part of the risk from the distance of the imagined
    mean to the preferred mean (the rest comes from the imagined spread against the preferred),
    ``local`` (branches,) their K-step sum, ``G`` (branches,) including the weighted
    children, ``observation_means`` (branches, K, *obs) for pictures and
    ``observation_variance`` (branches, K), the spread of the predicted observations that the
    ambiguity is the entropy of, averaged over observation dimensions, and ``entropy``
    (branches, K), that entropy before the 1/rho. ``rho`` and ``gamma`` are the weights the
    levels were combined with.
    """

    G: torch.Tensor  # (P,) for the root policies
    action_index: int
    levels: list[dict]
    rho: float
    gamma: float


def _sample_statistics(samples: torch.Tensor, floor: float) -> Gaussian:
    """Mean and (population) variance over dim 1; (B, N, ...) -> (B, ...)."""
    mean = samples.mean(1)
    variance = samples.var(1, unbiased=False) + floor
    return Gaussian(mean, variance.sqrt())


def _image_statistics(samples: torch.Tensor, floor: float) -> Gaussian:
    """:func:`_sample_statistics` of decoded images (B, N, 3, H, W), in two passes of
    elementwise arithmetic: torch's ``var`` over the short sample dimension of such a tensor
    took two thirds of a racing decision. The same values up to float rounding."""
    mean = samples.mean(1)
    variance = (samples - mean[:, None]).square().mean(1) + floor
    return Gaussian(mean, variance.sqrt())


def _rollout(model, states: torch.Tensor, actions: torch.Tensor, steps: int,
             generator: torch.Generator | None = None) -> torch.Tensor:
    """(steps, B, S) transition samples, each action held: only this part is sequential.
    Uses the model's fused ``sample_rollout`` when it has one. The noise comes from
    ``generator`` (the planner's own), so that what a plan imagines does not depend on what
    else in the process drew from torch's global generator."""
    noise = standard_normal((steps, *states.shape), generator, states.device)
    fused = getattr(model, "sample_rollout", None)
    if fused is not None:
        return fused(states, actions, steps, noise)
    trajectory = []
    for index in range(steps):
        prior = model.transition(states, actions)
        states = prior.mean + prior.std * noise[index]
        trajectory.append(states)
    return torch.stack(trajectory)


def standard_normal(shape, generator: torch.Generator | None, device) -> torch.Tensor:
    """A standard-normal draw from ``generator`` (a CPU one), placed on ``device``: a seed
    draws the same numbers whichever device the tree is imagined on."""
    return torch.randn(shape, generator=generator).to(device)


def model_device(model) -> torch.device:
    """Where ``model``'s parameters are (the CPU for a model without any)."""
    parameters = getattr(model, "parameters", None)
    first = next(iter(parameters()), None) if callable(parameters) else None
    return torch.device("cpu") if first is None else first.device


def _per_branch(values: torch.Tensor, branches: int) -> torch.Tensor:
    """(K * branches, ...) in step-major order -> (branches, K, ...)."""
    return values.reshape(-1, branches, *values.shape[1:]).transpose(0, 1)


def _gaussian_entropy(std: torch.Tensor) -> torch.Tensor:
    return (0.5 * LOG_2PI_E + torch.log(std)).flatten(1).sum(-1)


class Planner:
    """Eq. 10 over a model with ``transition``, ``likelihood`` and ``is_image``."""

    def __init__(
        self,
        model,
        policies: torch.Tensor,
        preference: Gaussian,
        config: PlannerConfig | None = None,
        generator: torch.Generator | None = None,
        metric: RiskMetric | None = None,
    ):
        self.config = config = config or PlannerConfig()
        config.validate()
        check_precision(config.precision, model_device(model))
        if policies.ndim != 2 or len(policies) < 1:
            raise ValueError(
                f"policies must be a (P, action_size) tensor, got {tuple(policies.shape)}"
            )
        state_size = (
            getattr(model, "state_dim", None)
            or getattr(getattr(model, "config", None), "state_size", None)
            or preference.mean.shape[-1]
        )
        if preference.mean.shape != (state_size,) or preference.std.shape != (state_size,):
            raise ValueError(
                f"the preference must have {state_size} state dimensions, got mean "
                f"{tuple(preference.mean.shape)} and std {tuple(preference.std.shape)}"
            )
        #: the leading state coordinates the risk is measured on (all, but for an LSTM model)
        self.risk_size = risk_size = getattr(model, "risk_size", state_size)
        if metric is not None and (metric.mean.shape != (risk_size,)
                                   or metric.matrix.shape != (risk_size, risk_size)):
            raise ValueError(f"the risk metric must be for {risk_size} state dimensions, got "
                             f"a mean of {tuple(metric.mean.shape)} and a matrix of "
                             f"{tuple(metric.matrix.shape)}")
        self.model = model
        self.device = device = model_device(model)
        self.policies = policies.float().to(device)
        self.preference = preference = Gaussian(preference.mean.to(device),
                                                preference.std.to(device))
        self.generator = generator
        self.metric = metric = None if metric is None else RiskMetric(metric.mean.to(device),
                                                                      metric.matrix.to(device))
        #: the preference where the risk is measured (the metric's coordinates, if any)
        wanted = Gaussian(preference.mean[:risk_size], preference.std[:risk_size])
        self.risk_preference = wanted if metric is None else Gaussian(
            metric(wanted.mean[None])[0], wanted.std)

    def risk_states(self, states: torch.Tensor) -> torch.Tensor:
        """States in the coordinates the risk is measured in."""
        states = states[..., : self.risk_size]
        return states if self.metric is None else self.metric(states)

    @torch.no_grad()
    def plan(self, belief: torch.Tensor) -> Plan:
        """``belief`` (N, S) samples of the current state, on any device."""
        config, model = self.config, self.model
        policies = self.policies
        count = len(policies)
        if belief.ndim != 2:
            raise ValueError(f"belief must be (N, state_size) samples, got {tuple(belief.shape)}")
        belief = belief.to(self.device)
        if len(belief) != config.samples:
            index = torch.randint(len(belief), (config.samples,), generator=self.generator)
            belief = belief[index.to(self.device)]
        states = belief[None]  # (branches, N, S)
        levels = []
        for _ in range(config.depth):
            states = states.repeat_interleave(count, 0)  # each branch gets P children
            actions = policies.repeat(len(states) // count, 1)  # (branches, A)
            branches = len(states)
            flat_actions = actions.repeat_interleave(config.samples, 0)
            flat = states.reshape(branches * config.samples, -1)
            trajectory = _rollout(model, flat, flat_actions, config.horizon,
                                  self.generator)  # (K, B * N, S)
            states = trajectory[-1].reshape(branches, config.samples, -1)
            # risk and ambiguity of all K steps at once: (K * branches, N, ...) -> (branches, K)
            steps = trajectory.reshape(config.horizon * branches, config.samples, -1)
            if config.state_statistics == "moments":
                state_stats = self._mixture_statistics(flat, trajectory, flat_actions)
            else:
                state_stats = _sample_statistics(self.risk_states(steps),
                                                 config.state_variance_floor)
            preference = Gaussian(self.risk_preference.mean.expand_as(state_stats.mean),
                                  self.risk_preference.std.expand_as(state_stats.std))
            risk = kl_divergence(state_stats, preference)
            # the part of the KL from the mean's distance to the preference; the rest is spread
            distance = 0.5 * (((state_stats.mean - preference.mean) / preference.std) ** 2).sum(-1)
            if config.risk == "distance":
                risk = distance
            entropy, means, variance = self._ambiguity_in_chunks(steps, branches)
            risk, entropy = _per_branch(risk, branches), _per_branch(entropy, branches)
            distance = _per_branch(distance, branches)
            ambiguity = entropy / config.rho
            levels.append(
                {
                    "risk": risk,
                    "risk_distance": distance,
                    "ambiguity": ambiguity,
                    "local": (risk + ambiguity).sum(1),
                    "observation_means": _per_branch(means, branches),
                    "observation_variance": _per_branch(variance, branches),
                    "entropy": entropy,
                    "actions": actions,
                }
            )
        for level, G in zip(levels, backed_up([level["local"] for level in levels], count,
                                               config.gamma), strict=True):
            level["G"] = G
        levels = [{key: value.cpu() for key, value in level.items()} for level in levels]
        root = levels[0]["G"]
        if config.selection == "argmin":
            choice = int(torch.argmin(root))
        else:
            probabilities = torch.softmax(-config.gamma * root, 0)
            choice = int(torch.multinomial(probabilities, 1, generator=self.generator))
        return Plan(root, choice, levels, config.rho, config.gamma)

    def _mixture_statistics(self, start: torch.Tensor, trajectory: torch.Tensor,
                            actions: torch.Tensor) -> Gaussian:
        """Each step's imagined state as the mixture, over the N samples before it, of the
        transition's Gaussians: its mean and (diagonal) variance, E[std^2] + Var[mean], in the
        risk's coordinates; (K * branches, R). The samples' own statistics estimate the same
        moments, with the noise of N draws on top (at N=2 it dwarfs the preference's pull)."""
        horizon, flat_size, _ = trajectory.shape
        previous = torch.cat([start[None], trajectory[:-1]]).flatten(0, 1)
        prior = self.model.transition(previous, actions.repeat(horizon, 1))
        means = prior.mean[..., : self.risk_size]
        noise = prior.std[..., : self.risk_size].square()
        if self.metric is not None:  # z = (s - m) M^T: the noise's diagonal is (M*M) var
            means, noise = self.metric(means), noise @ self.metric.matrix.square().T
        shape = (horizon * (flat_size // self.config.samples), self.config.samples, -1)
        means, noise = means.reshape(shape), noise.reshape(shape)
        variance = (noise.mean(1) + means.var(1, unbiased=False)
                    + self.config.state_variance_floor)
        return Gaussian(means.mean(1), variance.sqrt())

    def _ambiguity_in_chunks(self, steps: torch.Tensor, branches: int):
        """:meth:`_ambiguity` of (K * branches, N, S) states, a few steps per call for images so
        that one decoder batch stays near ``DECODE_BATCH`` images. With an ``ambiguity_stride``
        of s, only the first step, steps s, 2s, ... and the last are decoded, the values of the
        steps between linear between theirs."""
        horizon, stride = self.config.horizon, self.config.ambiguity_stride
        decoded = sorted({0, *range(stride - 1, horizon, stride), horizon - 1})
        if len(decoded) < horizon:
            steps = steps.reshape(horizon, branches, *steps.shape[1:])[decoded].flatten(0, 1)
        per_step = branches * self.config.samples
        chunk = len(decoded)
        if getattr(self.model, "is_image", False):
            chunk = max(1, DECODE_BATCH // per_step)
        parts = [self._ambiguity(part.flatten(0, 1), len(part))
                 for part in steps.split(chunk * branches)]
        values = tuple(torch.cat(values) for values in zip(*parts, strict=True))
        if len(decoded) == horizon:
            return values
        # the steps between two decoded ones: linear between their values
        position = torch.arange(horizon, dtype=torch.float32)
        known = torch.tensor(decoded, dtype=torch.float32)
        right = torch.searchsorted(known, position).clamp(1, len(decoded) - 1)
        weight = ((position - known[right - 1]) / (known[right] - known[right - 1]))
        interpolated = []
        for value in values:
            value = value.reshape(len(decoded), branches, *value.shape[1:])
            shape = (horizon,) + (1,) * (value.ndim - 1)
            w = weight.to(value.device).reshape(shape)
            interpolated.append(((1 - w) * value[right - 1] + w * value[right]).flatten(0, 1))
        return tuple(interpolated)

    def _ambiguity(self, flat_states: torch.Tensor, branches: int):
        """Per-branch ambiguity (before 1/rho), the mean predicted observation and the
        predicted observations' variance (mean over dimensions)."""
        config, model = self.config, self.model
        with autocast(config.precision, self.device):  # the statistics below in float32
            likelihood = model.likelihood(flat_states)
        shape = (branches, config.samples, *likelihood.mean.shape[1:])
        means = likelihood.mean.reshape(shape)
        if config.ambiguity == "expected":
            entropy = _gaussian_entropy(likelihood.std).reshape(branches, config.samples)
            variance = (likelihood.std**2).reshape(branches, config.samples, -1).mean((1, 2))
            return entropy.mean(1), means.mean(1), variance
        if getattr(model, "is_image", False):
            spread = _image_statistics(means, config.pixel_variance_floor)
        else:
            noise = standard_normal(likelihood.std.shape, self.generator, self.device)
            observed = (likelihood.mean + likelihood.std * noise).reshape(shape)
            spread = _sample_statistics(observed, 1e-12)
        variance = (spread.std**2).flatten(1).mean(1)
        return _gaussian_entropy(spread.std), means.mean(1), variance


def backed_up(local_sums: list[torch.Tensor], count: int, gamma: float) -> list[torch.Tensor]:
    """Every level's G from its branches' own K-step sums, bottom-up: a branch adds its
    ``count`` children's G weighted by softmax(-gamma G)."""
    totals, below = [], None
    for local in reversed(local_sums):
        total = local.clone()
        if below is not None:
            children = below.reshape(-1, count)
            total = total + (torch.softmax(-gamma * children, dim=1) * children).sum(1)
        totals.append(total)
        below = total
    return totals[::-1]


@torch.no_grad()
def loop_root_G(planner: Planner, belief: torch.Tensor) -> torch.Tensor:
    """Eq. 10 the obvious way, recursing branch by branch: the reference that tests and
    ``testbed bench --planner`` compare the batched :meth:`Planner.plan` against."""
    config, model, preference = planner.config, planner.model, planner.risk_preference

    def branch_values(states: torch.Tensor, depth: int) -> torch.Tensor:
        values = []
        for policy in planner.policies:
            flat, local = states, torch.zeros(())
            actions = policy.expand(len(states), -1)
            for _ in range(config.horizon):
                flat = model.transition(flat, actions).sample(planner.generator)
                stats = _sample_statistics(planner.risk_states(flat)[None],
                                           config.state_variance_floor)
                local = local + kl_divergence(stats, Gaussian(preference.mean[None],
                                                              preference.std[None]))[0]
                ambiguity, _, _ = planner._ambiguity(flat, 1)
                local = local + ambiguity[0] / config.rho
            if depth + 1 < config.depth:
                children = branch_values(flat, depth + 1)
                local = local + (torch.softmax(-config.gamma * children, 0) * children).sum()
            values.append(local)
        return torch.stack(values)

    return branch_values(belief, 0)


def discrete_policies(action_size: int) -> torch.Tensor:
    """One base policy per discrete action, as the one-hot actions the model was trained on."""
    return torch.eye(action_size)
