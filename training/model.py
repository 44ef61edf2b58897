"""The generative state-space model of the paper (section 2.2, eq. 7, figure 3, table A1).

Three networks, each a diagonal Gaussian with a softplus standard deviation and a floor:

- transition ``p_theta(s_t | s_{t-1}, a_{t-1})`` (the prior),
- posterior ``p_phi(s_t | s_{t-1}, a_{t-1}, o_t)``,
- likelihood ``p_xi(o_t | s_t)``.

Vector observations get MLPs. Images get table A1's convolutional encoder and decoder
(3x3 filters, leaky ReLU, nearest-neighbour upsampling). Table A1 as written doubles an
8x8 base after every decoder convolution, which overshoots 64 or 96 pixels; here images
are resized to ``image_size`` (64 by default, as world-model work usually does), the
encoder's convolutions have stride 2, and the decoder upsamples after its first
``log2(image_size / 8)`` convolutions only (three for 64x64), so it lands exactly on the
image size. Pixels are scaled to [0, 1]; their likelihood has sigma fixed to 1 as in the
paper (``learn_pixel_std=True`` learns one sigma per channel instead).
"""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from training.data import action_vector_size


@dataclasses.dataclass
class ModelConfig:
    """Sizes of the three networks; the presets are :func:`training.trainer.preset`."""

    state_size: int = 4
    hidden_size: int = 20  # MLP width (transition; posterior and likelihood for vectors)
    hidden_layers: int = 2
    min_std: float = 1e-3
    image_size: int = 64
    encoder_channels: tuple[int, ...] = (8, 16, 32, 64, 128)
    decoder_channels: tuple[int, ...] = (128, 64, 32, 16, 8)
    # channels of the decoder's 8x8 base (its first linear layer's output); 0: the first
    # convolution's. Table A1: 16 for car racing, 128 for the warehouse robot
    decoder_base_channels: int = 0
    # table A1's linear layer after the concat, for car racing; 0: none, the head reads the
    # concat (table A1's warehouse robot)
    encoder_hidden: int = 128
    learn_pixel_std: bool = dataclasses.field(default=False, metadata={
        "help": "learn the pixels' sigma (one per channel) instead of the paper's fixed 1, "
                "which weighs a small object (the mountain car is 20 of 4,096 pixels) "
                "lightly against the KL", "metavar": "true|false"})
    # > 0: the transition is an LSTM cell of this many units (the paper's warehouse model).
    # Its memory (h, c) rides in the state vector after the stochastic part, deterministic,
    # so every consumer still sees one Markov state of `StateSpaceModel.state_dim` numbers.
    recurrent_size: int = dataclasses.field(default=0, metadata={
        "help": "an LSTM transition of H units (the paper's warehouse model)", "metavar": "H",
        "minimum": 1})

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> ModelConfig:
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - fields
        if unknown:
            raise ValueError(f"unknown model config keys: {', '.join(sorted(unknown))}")
        values = dict(data)
        for key in ("encoder_channels", "decoder_channels"):
            if key in values:
                values[key] = tuple(values[key])
        return cls(**values)


@dataclasses.dataclass
class Gaussian:
    """A diagonal Gaussian; ``sample`` is reparameterised (eq. 9)."""

    mean: torch.Tensor
    std: torch.Tensor

    def __post_init__(self):
        # under bf16 autocast the networks answer in bfloat16; densities, KL and entropies
        # sum thousands of pixels, so they are computed in float32
        if self.mean.dtype == torch.bfloat16:
            self.mean = self.mean.float()
        if self.std.dtype == torch.bfloat16:
            self.std = self.std.float()

    def sample(self, generator: torch.Generator | None = None) -> torch.Tensor:
        """One reparameterised draw, from ``generator`` if given (else torch's global one); a
        CPU generator draws for a GPU distribution too."""
        device = self.std.device if generator is None else generator.device
        noise = torch.randn(self.std.shape, generator=generator, dtype=self.std.dtype,
                            device=device)
        return self.mean + self.std * noise.to(self.std.device)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """Summed over all but the batch dimension."""
        variance = self.std**2
        log_density = -0.5 * (
            (value - self.mean) ** 2 / variance + torch.log(2 * math.pi * variance)
        )
        return log_density.flatten(1).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (0.5 * torch.log(2 * math.pi * math.e * self.std**2)).flatten(1).sum(-1)


def kl_divergence(q: Gaussian, p: Gaussian) -> torch.Tensor:
    """KL(q || p) of diagonal Gaussians, summed over all but the batch dimension."""
    ratio = (q.std / p.std) ** 2
    kl = 0.5 * (ratio + ((q.mean - p.mean) / p.std) ** 2 - 1.0 - torch.log(ratio))
    return kl.flatten(1).sum(-1)


def check_observation_space(space: gym.Space) -> None:
    """The model reads one Box: a vector, or an (H, W, 3) uint8 image."""
    if not isinstance(space, gym.spaces.Box):
        hint = (" (the paper drops the depth: record with --obs-mode pixels)"
                if isinstance(space, gym.spaces.Dict) else "")
        raise TypeError(f"the model takes Box observations (vectors or HxWx3 images), "
                        f"got {space}{hint}")


class GaussianHead(nn.Module):
    """A linear layer to (mean, softplus std + floor)."""

    def __init__(self, inputs: int, outputs: int, min_std: float):
        super().__init__()
        self.linear = nn.Linear(inputs, 2 * outputs)
        self.min_std = min_std

    def forward(self, features: torch.Tensor) -> Gaussian:
        mean, raw_std = self.linear(features).chunk(2, dim=-1)
        return Gaussian(mean, F.softplus(raw_std) + self.min_std)


def mlp(inputs: int, hidden: int, layers: int) -> nn.Sequential:
    modules: list[nn.Module] = []
    for _ in range(layers):
        modules += [nn.Linear(inputs, hidden), nn.LeakyReLU()]
        inputs = hidden
    return nn.Sequential(*modules)


def mlp_width(inputs: int, config: ModelConfig) -> int:
    """What :func:`mlp` of ``config``'s hidden layers puts out: its inputs when it has none
    (a head read straight from them, as the warehouse LSTM's)."""
    return config.hidden_size if config.hidden_layers else inputs


class ConvEncoder(nn.Module):
    """Table A1's posterior convolutions: 3x3, stride 2, leaky ReLU; flattened features."""

    def __init__(self, channels: tuple[int, ...], image_size: int):
        super().__init__()
        layers: list[nn.Module] = []
        previous = 3
        for width in channels:
            layers += [nn.Conv2d(previous, width, 3, stride=2, padding=1), nn.LeakyReLU()]
            previous = width
        self.net = nn.Sequential(*layers)
        side = image_size
        for _ in channels:
            side = (side + 1) // 2
        self.features = previous * side * side

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        # channels-last: oneDNN's 3x3 convolutions run about 3 times faster in it on a CPU
        return self.net(images.contiguous(memory_format=torch.channels_last)).flatten(1)


class ConvDecoder(nn.Module):
    """Table A1's likelihood: linear to an 8x8 base, 3x3 convolutions with upsampling."""

    def __init__(self, state_size: int, channels: tuple[int, ...], image_size: int,
                 base_channels: int = 0):
        super().__init__()
        doublings = math.log2(image_size / 8)
        if doublings != int(doublings) or doublings < 0:
            raise ValueError(f"image_size must be 8 times a power of two, got {image_size}")
        self.doublings = int(doublings)
        if self.doublings > len(channels):
            raise ValueError(f"{len(channels)} decoder convolutions cannot reach {image_size}px")
        self.base_channels = base_channels or channels[0]
        self.linear = nn.Linear(state_size, self.base_channels * 8 * 8)
        self.convs = nn.ModuleList()
        previous = self.base_channels
        for width in channels:
            self.convs.append(nn.Conv2d(previous, width, 3, padding=1))
            previous = width
        self.output = nn.Conv2d(previous, 3, 3, padding=1)

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        x = F.leaky_relu(self.linear(states)).view(-1, self.base_channels, 8, 8)
        # channels-last inside (2.5 to 3 times faster convolutions on a CPU, the same sums up
        # to rounding); the image leaves in the usual layout, for the reductions after it
        x = x.contiguous(memory_format=torch.channels_last)
        for index, conv in enumerate(self.convs):
            x = F.leaky_relu(conv(x))
            if index < self.doublings:
                x = F.interpolate(x, scale_factor=2, mode="nearest")
        return self.output(x).contiguous()


class StateSpaceModel(nn.Module):
    """Transition, posterior and likelihood, shaped from the observation and action spaces."""

    def __init__(
        self,
        observation_space: gym.spaces.Box,
        action_space: gym.Space,
        config: ModelConfig | None = None,
    ):
        super().__init__()
        self.config = config = config or ModelConfig()
        check_observation_space(observation_space)
        self.observation_shape = tuple(observation_space.shape)
        self.is_image = (
            len(self.observation_shape) == 3
            and self.observation_shape[-1] == 3
            and observation_space.dtype == np.uint8
        )
        if not self.is_image and len(self.observation_shape) != 1:
            raise TypeError(
                "observations must be vectors or (H, W, 3) uint8 images, got shape "
                f"{self.observation_shape}"
            )
        self.action_size = action_vector_size(action_space)
        self.action_space = action_space
        size = config.state_size
        recurrent = config.recurrent_size
        if recurrent < 0:
            raise ValueError(f"recurrent_size must be >= 0, got {recurrent}")
        #: length of the state vector: the stochastic part, then an LSTM's (h, c) if any
        self.state_dim = size + 2 * recurrent
        #: the leading coordinates the planner's risk and preference are about: the paper's
        #: stochastic state (an LSTM's memory spreads only by the noise floor; in a KL its
        #: 2H dimensions would outweigh the state's)
        self.risk_size = size
        inputs = recurrent or size + self.action_size  # the LSTM's output, or (s, a)
        if recurrent:
            self.transition_cell = nn.LSTMCell(size + self.action_size, recurrent)
        self.transition_net = mlp(inputs, config.hidden_size, config.hidden_layers)
        self.transition_head = GaussianHead(mlp_width(inputs, config), size, config.min_std)
        size = self.state_dim  # what the posterior and likelihood read
        if self.is_image:
            self.encoder = ConvEncoder(config.encoder_channels, config.image_size)
            concat = self.encoder.features + size + self.action_size
            if config.encoder_hidden < 0:
                raise ValueError(f"encoder_hidden must be >= 0, got {config.encoder_hidden}")
            self.posterior_net = nn.Sequential(
                nn.Linear(concat, config.encoder_hidden), nn.LeakyReLU(),
            ) if config.encoder_hidden else nn.Identity()
            self.posterior_head = GaussianHead(config.encoder_hidden or concat,
                                               config.state_size, config.min_std)
            self.decoder = ConvDecoder(size, config.decoder_channels, config.image_size,
                                       config.decoder_base_channels)
            self.pixel_log_std = nn.Parameter(
                torch.zeros(3, 1, 1), requires_grad=config.learn_pixel_std
            )
        else:
            observation_size = self.observation_shape[0]
            inputs = size + self.action_size + observation_size
            self.posterior_net = mlp(inputs, config.hidden_size, config.hidden_layers)
            self.posterior_head = GaussianHead(mlp_width(inputs, config), config.state_size,
                                               config.min_std)
            self.likelihood_net = mlp(size, config.hidden_size, config.hidden_layers)
            self.likelihood_head = GaussianHead(
                mlp_width(size, config), observation_size, config.min_std
            )

    # ----- the three distributions --------------------------------------------------------------
    def prepare_observations(self, observations: torch.Tensor) -> torch.Tensor:
        """Raw observations (B, *obs_shape) to the model's inputs (images: B, 3, S, S in [0, 1])."""
        if tuple(observations.shape[1:]) != self.observation_shape:
            raise ValueError(
                f"observations of shape {tuple(observations.shape[1:])} do not match "
                f"the model's {self.observation_shape}"
            )
        if not self.is_image:
            return observations.float()
        images = observations.permute(0, 3, 1, 2).float() / 255.0
        if images.shape[-1] != self.config.image_size or images.shape[-2] != self.config.image_size:
            images = F.interpolate(images, size=(self.config.image_size,) * 2, mode="area")
        return images

    def _memory(self, state: torch.Tensor, action: torch.Tensor):
        """The LSTM step: (h', c') from the stochastic part and (h, c) of ``state``."""
        size, recurrent = self.config.state_size, self.config.recurrent_size
        stochastic, h, c = state.split([size, recurrent, recurrent], -1)
        return self.transition_cell(torch.cat([stochastic, action], -1), (h, c))

    def _with_memory(self, stochastic: Gaussian, memory) -> Gaussian:
        """Append the deterministic (h', c') to a Gaussian over the stochastic part."""
        deterministic = torch.cat(memory, -1)
        floor = torch.full_like(deterministic, self.config.min_std)
        return Gaussian(torch.cat([stochastic.mean, deterministic], -1),
                        torch.cat([stochastic.std, floor], -1))

    def transition(self, state: torch.Tensor, action: torch.Tensor) -> Gaussian:
        if not self.config.recurrent_size:
            return self.transition_head(self.transition_net(torch.cat([state, action], -1)))
        memory = self._memory(state, action)
        return self._with_memory(self.transition_head(self.transition_net(memory[0])), memory)

    def sample_rollout(self, state: torch.Tensor, action: torch.Tensor, steps: int,
                       noise: torch.Tensor | None = None) -> torch.Tensor:
        """``steps`` samples of the transition from ``state`` (B, S), one ``action`` (B, A)
        held throughout: (steps, B, S), as ``steps`` calls of :meth:`transition` then
        ``sample`` would give. The planner's inner loop: the action's share of the first
        layer is computed once and the layers run as plain matrix products, so each step
        costs a few kernels, not a tree of module calls. ``noise`` (steps, B, S) defaults to
        one standard-normal draw."""
        if noise is None:
            noise = torch.randn(steps, *state.shape, dtype=state.dtype, device=state.device)
        layers = [m for m in self.transition_net if isinstance(m, nn.Linear)]
        if self.config.recurrent_size or not layers:  # the LSTM keeps its own step
            samples = []
            for index in range(steps):
                prior = self.transition(state, action)
                state = prior.mean + prior.std * noise[index]
                samples.append(state)
            return torch.stack(samples)
        slope = next(m for m in self.transition_net if isinstance(m, nn.LeakyReLU)).negative_slope
        first, size = layers[0], state.shape[-1]
        state_weight = first.weight[:, :size].t()
        action_bias = F.linear(action, first.weight[:, size:], first.bias)  # (B, hidden)
        hidden = [(m.weight.t(), m.bias) for m in layers[1:]]
        head = self.transition_head
        mean_weight, std_weight = head.linear.weight.t().chunk(2, dim=1)
        mean_bias, std_bias = head.linear.bias.chunk(2)
        mean_weight, std_weight = mean_weight.contiguous(), std_weight.contiguous()
        samples = torch.empty_like(noise)
        for index in range(steps):
            features = F.leaky_relu(torch.addmm(action_bias, state, state_weight), slope)
            for weight, bias in hidden:
                features = F.leaky_relu(torch.addmm(bias, features, weight), slope)
            std = F.softplus(torch.addmm(std_bias, features, std_weight)) + head.min_std
            state = torch.addcmul(torch.addmm(mean_bias, features, mean_weight), std,
                                  noise[index], out=samples[index])
        return samples

    def posterior(
        self, state: torch.Tensor, action: torch.Tensor, observation: torch.Tensor
    ) -> Gaussian:
        """``observation`` as returned by :meth:`prepare_observations`."""
        if self.is_image:
            features = torch.cat([self.encoder(observation), state, action], -1)
        else:
            features = torch.cat([state, action, observation], -1)
        stochastic = self.posterior_head(self.posterior_net(features))
        if not self.config.recurrent_size:
            return stochastic
        return self._with_memory(stochastic, self._memory(state, action))

    def likelihood(self, state: torch.Tensor) -> Gaussian:
        if self.is_image:
            mean = self.decoder(state)
            return Gaussian(mean, torch.exp(self.pixel_log_std).expand_as(mean))
        return self.likelihood_head(self.likelihood_net(state))

    def initial_state(self, batch: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
        """The zero state and zero action that precede o_0 (figure 3)."""
        return (
            torch.zeros(batch, self.state_dim, device=device),
            torch.zeros(batch, self.action_size, device=device),
        )

    # ----- sequences ------------------------------------------------------------------------------
    def observe(self, observations: torch.Tensor, actions: torch.Tensor, state=None):
        """Filter with the posterior. ``observations`` (B, T, *obs), ``actions`` (B, T, A)
        where ``actions[:, t]`` precedes ``observations[:, t]``.

        Returns a dict of per-step posteriors, priors and samples (each stacked over T).
        """
        batch, steps = observations.shape[:2]
        if actions.shape[:2] != (batch, steps) or actions.shape[-1] != self.action_size:
            raise ValueError(
                f"actions must be ({batch}, {steps}, {self.action_size}), "
                f"got {tuple(actions.shape)}"
            )
        state = self.initial_state(batch, observations.device)[0] if state is None else state
        prepared = self.prepare_observations(observations.flatten(0, 1)).unflatten(
            0, (batch, steps)
        )
        posteriors, priors, samples = [], [], []
        for t in range(steps):
            prior = self.transition(state, actions[:, t])
            posterior = self.posterior(state, actions[:, t], prepared[:, t])
            state = posterior.sample()
            priors.append(prior)
            posteriors.append(posterior)
            samples.append(state)
        return {
            "posteriors": posteriors,
            "priors": priors,
            "states": torch.stack(samples, 1),
            "targets": prepared,
        }

    def imagine(self, state: torch.Tensor, actions: torch.Tensor) -> dict:
        """Roll the transition forward from ``state`` (B, S) under ``actions`` (B, K, A)."""
        means, stds, samples = [], [], []
        for t in range(actions.shape[1]):
            prior = self.transition(state, actions[:, t])
            state = prior.sample()
            means.append(prior.mean)
            stds.append(prior.std)
            samples.append(state)
        return {
            "states": torch.stack(samples, 1),
            "means": torch.stack(means, 1),
            "stds": torch.stack(stds, 1),
        }

    def decode(self, states: torch.Tensor) -> Gaussian:
        """Likelihood of any (..., S) batch of states; mean and std keep the leading shape."""
        lead = states.shape[:-1]
        distribution = self.likelihood(states.reshape(-1, states.shape[-1]))
        return Gaussian(
            distribution.mean.reshape(*lead, *distribution.mean.shape[1:]),
            distribution.std.reshape(*lead, *distribution.std.shape[1:]),
        )
