"""The Gymnasium base class every testbed task derives from.

The base owns what is the same for every task: frame skip, seeding, action
validation, observation modes (``pixels`` rendered by a lazily created, reused
observation camera), ``render_mode="rgb_array"`` and closing GL contexts. A task
supplies the physics and the domain: spaces, reset randomisation, reward,
termination and the ground truth that goes in ``info``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import gymnasium as gym
import numpy as np

from testbed.physics import Physics
from testbed.rendering import QUALITIES, CameraRenderer, probe_gl_info

PIXELS = "pixels"


def _image_size(value, name: str) -> tuple[int, int]:
    """Accept ``64`` or ``(height, width)``; reject anything else with the reason."""
    try:
        size = (value, value) if isinstance(value, (int, np.integer)) else tuple(value)
    except TypeError:  # 64.0, None
        size = ()
    if len(size) != 2 or not all(isinstance(s, (int, np.integer)) and 8 <= s <= 4096 for s in size):
        raise ValueError(f"{name} must be an int or (height, width) of ints in [8, 4096], "
                         f"got {value!r}")
    return int(size[0]), int(size[1])


def check_fields(config, *, positive=(), non_negative=(), counts=None) -> None:
    """Refuse a dataclass of settings whose numbers are of the wrong kind or range, naming
    the field: finite numbers > 0 (``positive``) or >= 0, integers >= a least value."""
    kind = type(config).__name__
    for names, low, word in ((positive, 0.0, ">"), (non_negative, 0.0, ">=")):
        for name in names:
            value = getattr(config, name)
            if (isinstance(value, bool) or not isinstance(value, numbers.Real)
                    or not math.isfinite(value) or (value <= low if word == ">" else value < low)):
                raise ValueError(f"{kind}.{name} must be a finite number {word} 0, got {value!r}")
    for name, least in (counts or {}).items():
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < least:
            raise ValueError(f"{kind}.{name} must be an integer >= {least}, got {value!r}")


def settings(kind, value, name: str):
    """``value`` as the settings dataclass ``kind``: itself, None for the defaults, or a dict
    of its fields (as ``--env-kwarg car='{"frame_skip": 2}'`` gives it; lists become tuples)."""
    if value is None:
        return kind()
    if isinstance(value, dict):
        fields = [field.name for field in dataclasses.fields(kind)]
        unknown = sorted(set(value) - set(fields))
        if unknown:
            raise ValueError(f"{name}: {kind.__name__} has no {', '.join(map(str, unknown))}; "
                             f"its fields are {', '.join(fields)}")
        try:
            return kind(**{key: tuple(item) if isinstance(item, list) else item
                           for key, item in value.items()})
        except TypeError as error:  # a field of the wrong type, found by the dataclass's checks
            raise ValueError(f"{name}: {error}") from error
    if not isinstance(value, kind):
        raise ValueError(f"{name} must be a {kind.__name__} or a dict of its fields, got "
                         f"{type(value).__name__}")
    return value


class MujocoEnv(gym.Env):
    """A MuJoCo task as a Gymnasium environment.

    Subclasses set ``observation_modes`` and ``observation_camera`` and implement
    the ``_task_*`` hooks. ``physics`` must be built before ``super().__init__``.
    """

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 50}
    observation_modes: tuple[str, ...] = (PIXELS,)
    observation_camera: str = ""
    render_camera: str = ""
    #: names of the discrete actions, for tables and plots (None for continuous actions)
    action_labels: tuple[str, ...] | None = None
    #: the keys ``reset(options=...)`` accepts; any other is refused (a typo is not ignored)
    reset_options: tuple[str, ...] = ()

    def __init__(self, physics: Physics, *, frame_skip: int, obs_mode: str,
                 render_mode: str | None = None, image_size=64, render_size=(240, 320),
                 render_quality: str = "fast"):
        if obs_mode not in self.observation_modes:
            raise ValueError(f"unknown obs_mode {obs_mode!r}; {type(self).__name__} supports "
                             f"{', '.join(self.observation_modes)}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if render_quality not in QUALITIES:
            raise ValueError(f"render_quality must be one of {QUALITIES}, got {render_quality!r}")
        if not isinstance(frame_skip, (int, np.integer)) or frame_skip < 1:
            raise ValueError(f"frame_skip must be a positive int, got {frame_skip!r}")
        self.physics = physics
        self.frame_skip = int(frame_skip)
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        self.image_size = _image_size(image_size, "image_size")
        self.render_size = _image_size(render_size, "render_size")
        self.render_quality = render_quality
        self._observation_renderer: CameraRenderer | None = None
        self._video_renderer: CameraRenderer | None = None
        self._depth_renderer: CameraRenderer | None = None
        self._ready = False  # no episode until a reset() has finished
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.dt)}
        self.observation_space = (self._pixel_space() if obs_mode == PIXELS
                                  else self._task_observation_space(obs_mode))

    # ----- the task's hooks -------------------------------------------------------
    def _task_observation_space(self, mode: str) -> gym.spaces.Space:
        raise NotImplementedError

    def _task_observation(self, mode: str) -> np.ndarray:
        raise NotImplementedError

    def _task_check_options(self, options: dict[str, Any]) -> None:
        """Refuse bad ``reset`` option values before anything is reset."""

    def _task_reset(self, options: dict[str, Any]) -> None:
        """Randomise the initial state from ``self.np_random``."""
        raise NotImplementedError

    def _task_apply_action(self, action) -> None:
        raise NotImplementedError

    def _task_reward(self) -> tuple[float, bool]:
        """(reward, terminated) after a step."""
        raise NotImplementedError

    def _task_info(self) -> dict[str, Any]:
        """Ground truth for ``info``: the learner never needs it, tests and logs do."""
        raise NotImplementedError

    def _task_before_render(self) -> None:
        """Update what only drawing needs (a camera that follows the car, say)."""

    # ----- Gymnasium API -----------------------------------------------------------
    @property
    def dt(self) -> float:
        return self.physics.timestep * self.frame_skip

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        self.check_reset_options(options)
        super().reset(seed=seed)
        self._ready = False  # until the task's reset has finished
        self.physics.reset()
        self._task_reset(options)
        self.physics.forward()
        self._ready = True
        return self._observation(), self._task_info()

    def check_reset_options(self, options: dict[str, Any]) -> None:
        """Raise ValueError for a key not in ``reset_options`` or a value the task refuses;
        ``reset`` calls it before changing anything, a command line before any work."""
        unknown = sorted(set(options) - set(self.reset_options))
        if unknown:
            accepted = ", ".join(self.reset_options) or "none"
            raise ValueError(f"unknown reset option(s) {', '.join(map(repr, unknown))}; "
                             f"{type(self).__name__} accepts {accepted}")
        self._task_check_options(options)

    def step(self, action):
        if not self._ready:
            raise RuntimeError("no episode to step: call reset() before step() (the first "
                               "time, and again after a reset() that failed)")
        self._check_action(action)
        self._task_apply_action(action)
        self.physics.step(self.frame_skip)
        reward, terminated = self._task_reward()
        return self._observation(), float(reward), bool(terminated), False, self._task_info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._video_renderer is None:
            height, width = self.render_size
            self._video_renderer = CameraRenderer(self.physics.model, height, width,
                                                  self.render_quality, self.render_camera)
        self._task_before_render()
        return self._video_renderer.render(self.physics.data)

    def gl_renderer(self) -> str:
        """The GL vendor, renderer and version that draw this env's pictures (a dataset
        records it beside the pixels)."""
        return str(probe_gl_info())

    def close(self):
        """Close every renderer, even if one refuses (see :meth:`CameraRenderer.close`); the
        first refusal is raised after the others are closed."""
        refusals = []
        for renderer in self.renderers():
            try:
                renderer.close()
            except RuntimeError as error:
                refusals.append(error)
        if refusals:
            raise refusals[0]
        self._observation_renderer = self._video_renderer = self._depth_renderer = None

    # ----- shared machinery ----------------------------------------------------------
    def _pixel_space(self) -> gym.spaces.Box:
        return gym.spaces.Box(0, 255, (*self.image_size, 3), dtype=np.uint8)

    def render_observation(self) -> np.ndarray:
        """The observation camera's frame at ``image_size``, whatever ``obs_mode`` is."""
        if self._observation_renderer is None:
            height, width = self.image_size
            self._observation_renderer = CameraRenderer(self.physics.model, height, width, "fast",
                                                        self.observation_camera)
        self._task_before_render()
        return self._observation_renderer.render(self.physics.data)

    def render_depth(self) -> np.ndarray:
        """The observation camera's depth image at ``image_size``: (H, W) float32 metres."""
        if self._depth_renderer is None:
            height, width = self.image_size
            self._depth_renderer = CameraRenderer(self.physics.model, height, width, "fast",
                                                  self.observation_camera, depth=True)
        self._task_before_render()
        return self._depth_renderer.render(self.physics.data)

    def renderers(self) -> list[CameraRenderer]:
        """The GL renderers made so far (a task re-uploads meshes it rewrites to each)."""
        return [r for r in (self._observation_renderer, self._video_renderer,
                            self._depth_renderer) if r is not None]

    def _observation(self) -> np.ndarray:
        if self.obs_mode == PIXELS:
            return self.render_observation()
        return self._task_observation(self.obs_mode)

    def _check_action(self, action) -> None:
        """Reject actions outside the space before they reach the physics."""
        space = self.action_space
        if isinstance(space, gym.spaces.Discrete):
            ok = (isinstance(action, (int, np.integer)) and not isinstance(action, bool)) or (
                isinstance(action, np.ndarray) and action.shape == ()
                and np.issubdtype(action.dtype, np.integer))
            if not ok or not space.contains(action):
                raise ValueError(f"invalid action {action!r}: expected an integer in "
                                 f"[{space.start}, {space.start + space.n - 1}] for {space}")
            return
        if isinstance(space, gym.spaces.Box):
            try:
                value = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError) as error:
                raise ValueError(f"invalid action {action!r}: expected numbers for {space}") \
                    from error
            if value.shape != space.shape:
                raise ValueError(f"invalid action shape {value.shape}: expected {space.shape} "
                                 f"for {space}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"invalid action {value.tolist()}: NaN or infinite components")
            if np.any(value < space.low) or np.any(value > space.high):
                raise ValueError(f"action {value.tolist()} is outside {space}: each component "
                                 f"must lie in [{space.low.tolist()}, {space.high.tolist()}]")
            return
        if not space.contains(action):
            raise ValueError(f"invalid action {action!r} for {space}")


