"""Rerun recordings of an acting agent: real against reconstructed and imagined, beliefs,
the planner's tree, the preferred observation and the MuJoCo scene in 3D.

Only the command-line layer imports this module; the agent loop gets a
:class:`RunRecorder` as an opaque logger. Everything goes on one ``step`` timeline
(and an ``episode`` one). Entity paths:

- ``real/observation``, ``posterior/observation``, ``imagined/observation``: images, or for
  vector observations one series per dimension (``.../mean/<i>``, ``.../upper/<i>``,
  ``.../lower/<i>`` for plus or minus one sigma);
- ``belief/posterior/{mean,std}/<i>``, ``belief/prior/{mean,std}/<i>``, ``belief/kl``;
- ``plan/G``, ``plan/risk``, ``plan/ambiguity`` (bar charts over the root policies),
  ``plan/G/<policy>`` series, ``plan/chosen``, ``plan/tree`` (graph),
  ``plan/imagined/<policy>`` (the mean decoded observation K steps ahead);
- ``preference/observation``; ``scene/geoms/<name>`` (3D, with poses each step).
"""

from __future__ import annotations

import pathlib
from typing import TYPE_CHECKING

import gymnasium as gym
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

if TYPE_CHECKING:
    import mujoco

from training.model import Gaussian, StateSpaceModel
from training.planner import Plan, model_device
from viz import scene
from viz.video import strip as _strip

JPEG_QUALITY = 85


def _image(tensor: torch.Tensor) -> np.ndarray:
    """(3, H, W) in [0, 1] -> (H, W, 3) uint8."""
    array = tensor.detach().clamp(0, 1).permute(1, 2, 0).numpy()
    return (array * 255 + 0.5).astype(np.uint8)


def blueprint(image_observations: bool, policy_labels=()) -> rrb.Blueprint:
    """Real, reconstructed and imagined side by side; the plan panel; the belief series.
    Each policy's imagined picture gets a view of its own (images logged to one 2D view
    would cover one another)."""
    view = rrb.Spatial2DView if image_observations else rrb.TimeSeriesView
    if image_observations and policy_labels:
        per_policy = rrb.Horizontal(*(rrb.Spatial2DView(origin=f"plan/imagined/{label}",
                                                        name=f"imagined: {label}")
                                      for label in policy_labels))
    elif image_observations:
        per_policy = rrb.Spatial2DView(origin="plan/imagined", name="imagined per policy")
    else:
        per_policy = rrb.TimeSeriesView(origin="plan/G", name="G over time")
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(view(origin="real", name="real"),
                           view(origin="posterior", name="reconstructed"),
                           view(origin="imagined", name="imagined (open loop)"),
                           view(origin="preference", name="preferred"),),
            rrb.Horizontal(rrb.BarChartView(origin="plan/G", name="G per policy"),
                           # G adds each policy's softmax-weighted subtree to these
                           rrb.BarChartView(origin="plan/risk", name="risk, first K steps"),
                           rrb.BarChartView(origin="plan/ambiguity",
                                            name="ambiguity, first K steps"),
                           rrb.GraphView(origin="plan/tree", name="search tree"),
                           per_policy),
            rrb.Horizontal(rrb.TimeSeriesView(origin="belief", name="belief"),
                           rrb.Spatial3DView(origin="scene", name="scene")),
        ),
        collapse_panels=True,
    )


class RunRecorder:
    """Logs one ``testbed run`` to an .rrd file, a spawned viewer or a remote one."""

    def __init__(self, model: StateSpaceModel, policy_labels: list[str], *,
                 path: str | pathlib.Path | None = None, spawn: bool = False,
                 connect: str | None = None, plan_every: int = 10,
                 application: str = "aif-testbed", keep_strips: bool = False):
        if plan_every < 1:
            raise ValueError(f"plan_every must be >= 1, got {plan_every}")
        if sum(bool(x) for x in (path, spawn, connect)) > 1:
            raise ValueError("give at most one of path, spawn or connect")
        self.model, self.labels, self.plan_every = model, policy_labels, plan_every
        self.images = bool(getattr(model, "is_image", False))
        if keep_strips and not self.images:
            raise ValueError("real | reconstructed | imagined strips need a pixel model")
        #: (H, 3W, 3) frames of real | reconstructed | imagined, one a step, when kept
        self.strips: list[np.ndarray] | None = [] if keep_strips else None
        self.stream = None
        if path or spawn or connect:
            self.stream = rr.RecordingStream(application, make_default=False)
        self._file = None
        layout = blueprint(self.images, policy_labels)
        if path:
            self._file = _save_beside(self.stream, path, default_blueprint=layout)
        elif spawn:
            self.stream.spawn(default_blueprint=layout)
        elif connect:
            self.stream.connect_grpc(connect, default_blueprint=layout)
        self.step = 0  # the timeline's step of the latest observation logged
        self._stepped = False
        self._imagined: torch.Tensor | None = None
        self._decisions = 0
        self._scene_geoms: list[tuple[int, str]] = []
        self._scene_signatures: dict[str, bytes] = {}  # entity path -> what was last logged
        self._scene_stale = True

    def _log(self, *args, **kwargs) -> None:
        if self.stream is not None:
            self.stream.log(*args, **kwargs)

    def _set_time(self, *args, **kwargs) -> None:
        if self.stream is not None:
            self.stream.set_time(*args, **kwargs)

    # ----- timeline -------------------------------------------------------------------------
    def begin_episode(self, episode: int) -> None:
        self._imagined = None
        self._scene_stale = True
        self._set_time("episode", sequence=episode)

    def _tick(self) -> None:
        self._set_time("step", sequence=self.step)

    # ----- observations and beliefs -------------------------------------------------------------
    def _log_observation(self, path: str, mean: torch.Tensor, std: torch.Tensor | None = None):
        if self.images:
            self._log(path, rr.Image(_image(mean)).compress(jpeg_quality=JPEG_QUALITY))
            return
        for index, value in enumerate(mean.reshape(-1).tolist()):
            self._log(f"{path}/mean/{index}", rr.Scalars(value))
            if std is not None:
                sigma = float(std.reshape(-1)[index])
                self._log(f"{path}/upper/{index}", rr.Scalars(value + sigma))
                self._log(f"{path}/lower/{index}", rr.Scalars(value - sigma))

    def _log_gaussian(self, path: str, distribution: Gaussian) -> None:
        for name, values in (("mean", distribution.mean), ("std", distribution.std)):
            for index, value in enumerate(values.reshape(-1).tolist()):
                self._log(f"{path}/{name}/{index}", rr.Scalars(value))

    @torch.no_grad()
    def log_step(self, observation, agent) -> None:
        """After ``agent.act(observation)``: the observation, its reconstruction from the
        filtered belief, the open-loop imagination and the posterior and prior. It opens a
        step on the timeline: a :meth:`log_scene` after it lands beside this observation."""
        if self._stepped:
            self.step += 1
        self._stepped = True
        self._tick()
        model = self.model
        prepared = model.prepare_observations(torch.as_tensor(np.asarray(observation))[None])[0]
        self._log_observation("real/observation", prepared)
        posterior = agent.last_posterior
        summary = Gaussian(posterior.mean.mean(0), posterior.std.mean(0))
        self._log_gaussian("belief/posterior", summary)
        if agent.last_prior is not None:
            prior = Gaussian(agent.last_prior.mean.mean(0), agent.last_prior.std.mean(0))
            self._log_gaussian("belief/prior", prior)
            kl = torch.distributions.kl_divergence(
                torch.distributions.Normal(summary.mean, summary.std),
                torch.distributions.Normal(prior.mean, prior.std)).sum()
            self._log("belief/kl", rr.Scalars(float(kl)))
        belief = agent.belief.cpu()  # the agent may plan on a GPU; this model is on the CPU
        decoded = model.decode(belief)
        # the spread over the belief's samples, 0 for one sample (not the unbiased NaN)
        self._log_observation("posterior/observation", decoded.mean.mean(0),
                              decoded.mean.std(0, unbiased=False) if not self.images else None)
        if self._imagined is None:
            self._imagined = belief.clone()
        imagined = model.decode(self._imagined)
        self._log_observation("imagined/observation", imagined.mean.mean(0),
                              imagined.mean.std(0, unbiased=False) if not self.images else None)
        if self.strips is not None:
            self.strips.append(_strip(_image(prepared), _image(decoded.mean.mean(0)),
                                      _image(imagined.mean.mean(0))))
        self._imagined = model.transition(
            self._imagined, agent.previous_action.cpu().expand(len(self._imagined), -1)).sample()
        if self._decisions % self.plan_every == 0 and agent.last_plan is not None:
            self.log_plan(agent.last_plan)
        self._decisions += 1

    def log_plan(self, plan: Plan) -> None:
        """One decision: G per root policy, and the risk and ambiguity of its first K steps
        (G adds its softmax-weighted subtree), the tree, imagined outcomes."""
        root = plan.levels[0]
        risk = root["risk"].sum(1).tolist()
        ambiguity = root["ambiguity"].sum(1).tolist()
        self._log("plan/G", rr.BarChart(plan.G.tolist()))
        self._log("plan/risk", rr.BarChart(risk))
        self._log("plan/ambiguity", rr.BarChart(ambiguity))
        for label, value in zip(self.labels, plan.G.tolist(), strict=True):
            self._log(f"plan/G/{label}", rr.Scalars(value))
        self._log("plan/chosen", rr.TextLog(f"policy {self.labels[plan.action_index]}"))
        ids, names, edges = ["root"], ["belief"], []
        count = len(self.labels)
        for depth, level in enumerate(plan.levels):
            for branch, value in enumerate(level["G"].tolist()):
                node = f"d{depth}b{branch}"
                path = [self.labels[(branch // count**k) % count] for k in range(depth, -1, -1)]
                ids.append(node)
                names.append(f"{'-'.join(path)}\nG={value:.1f}")
                edges.append(("root" if depth == 0 else f"d{depth - 1}b{branch // count}", node))
        self._log("plan/tree", rr.GraphNodes(ids, labels=names),
                        rr.GraphEdges(edges, graph_type="directed"))
        if self.images:
            for label, image in zip(self.labels, root["observation_means"][:, -1], strict=True):
                self._log(f"plan/imagined/{label}",
                                rr.Image(_image(image)).compress(jpeg_quality=JPEG_QUALITY))

    @torch.no_grad()
    def log_preference(self, preference: Gaussian) -> None:
        decoded = self.model.decode(preference.mean[None])
        mean = decoded.mean[0]
        if self.images:
            self._log("preference/observation", rr.Image(_image(mean)), static=True)
        else:
            for index, value in enumerate(mean.reshape(-1).tolist()):
                self._log(f"preference/observation/mean/{index}", rr.Scalars(value),
                                static=True)

    # ----- the MuJoCo scene -----------------------------------------------------------------------
    def log_scene(self, model: mujoco.MjModel, data: mujoco.MjData, *,
                  camera: str | None = None, image: np.ndarray | None = None) -> None:
        """Geoms in 3D: poses of the moving ones every call; shapes and world poses at the first
        call of each episode, for the geoms whose model entry changed (tracks and warehouses
        rewrite meshes, ``geom_pos`` and groups at reset). ``camera``: a camera's frustum at
        ``scene/cameras/<name>`` with ``image`` (H, W, 3 uint8), what it saw, inside it."""
        if self.stream is None:
            return
        self._tick()
        if self._scene_stale:
            self._scene_geoms = scene.log_geometry(self.stream, model, self._scene_signatures)
            self._scene_stale = False
        for geom, path in self._scene_geoms:
            if model.geom_bodyid[geom] != 0:
                self._log(path, rr.Transform3D(translation=data.geom_xpos[geom],
                                               mat3x3=data.geom_xmat[geom].reshape(3, 3)))
        if camera:
            scene.log_camera(self._log, model, data, camera, image, self._scene_signatures,
                             JPEG_QUALITY)

    def close(self) -> None:
        if self.stream is not None:
            _finish(self.stream, self._file)


class TrainRecorder:
    """``testbed train --rrd``: the loss terms at every logged step, and every
    ``reconstruct_every`` logged steps the posterior reconstruction of one fixed sequence."""

    def __init__(self, path, sequence: dict, *, reconstruct_every: int = 5,
                 application: str = "aif-testbed train"):
        if reconstruct_every < 1:
            raise ValueError(f"reconstruct_every must be >= 1, got {reconstruct_every}")
        self.stream = rr.RecordingStream(application, make_default=False)
        self._file = _save_beside(self.stream, path)
        self.sequence, self.every, self.calls = sequence, reconstruct_every, 0

    @torch.no_grad()
    def __call__(self, step: int, metrics: dict, model: StateSpaceModel) -> None:
        self.stream.set_time("train_step", sequence=step)
        for key in ("loss", "kl", "nll", "sequences_per_second"):
            self.stream.log(f"train/{key}", rr.Scalars(float(metrics[key])))
        if self.calls % self.every == 0:
            self._reconstruct(model)
        self.calls += 1

    def _reconstruct(self, model: StateSpaceModel) -> None:
        was_training = model.training
        model.eval()
        device = model_device(model)  # the model trains there; the pictures come back here
        observations = self.sequence["observations"][None].to(device)
        # the filter samples: from a generator of its own, so that recording leaves the
        # training's draws (and so the trained model) as they would be without it
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(0)
            rollout = model.observe(observations, self.sequence["actions"][None].to(device))
        means = torch.stack([p.mean for p in rollout["posteriors"]], 1)[0]
        decoded = model.decode(means).mean.cpu()
        targets = rollout["targets"][0].cpu()
        if model.is_image:
            count = min(8, len(targets))
            real = np.concatenate([_image(t) for t in targets[:count]], axis=1)
            recon = np.concatenate([_image(d) for d in decoded[:count]], axis=1)
            self.stream.log("reconstruction/real", rr.Image(real))
            self.stream.log("reconstruction/posterior", rr.Image(recon))
        else:
            error = float(((decoded - targets) ** 2).mean())
            self.stream.log("reconstruction/mse", rr.Scalars(error))
        model.train(was_training)

    def close(self, finished: bool = True) -> None:
        """End the recording; unless ``finished`` (training failed or was stopped) it stays
        NAME.partial.rrd and an earlier NAME.rrd is kept."""
        _finish(self.stream, self._file if finished else None)


def _save_beside(stream: rr.RecordingStream, path, **save) -> tuple[pathlib.Path, pathlib.Path]:
    """Stream the recording to ``NAME.partial.rrd`` beside ``path``; :func:`_finish` renames
    it over ``path``. An earlier recording there is kept until then, and a crashed command
    leaves its partial recording to open. Returns (partial, path)."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f"{path.stem}.partial{path.suffix}")
    stream.save(str(partial), **save)
    return partial, path


def _finish(stream: rr.RecordingStream, file: tuple[pathlib.Path, pathlib.Path] | None) -> None:
    """End the stream; a recording saved by :func:`_save_beside` takes its real name."""
    from testbed import atomic

    stream.flush()
    stream.disconnect()
    if file is not None:
        atomic.publish(*file)


def _log_dataset_observation(stream: rr.RecordingStream, path: str, value) -> None:
    """An image as a JPEG, a depth map as a depth image, a dict per key, else one series a
    dimension."""
    if isinstance(value, dict):
        for key, item in value.items():
            _log_dataset_observation(stream, f"{path}/{key}", item)
        return
    array = np.asarray(value)
    if array.dtype == np.uint8 and array.ndim == 3 and array.shape[-1] == 3:
        stream.log(path, rr.Image(array).compress(jpeg_quality=JPEG_QUALITY))
    elif array.ndim >= 2:
        stream.log(path, rr.DepthImage(array.reshape(array.shape[:2]), meter=1.0))
    else:
        for index, item in enumerate(array.reshape(-1).tolist()):
            stream.log(f"{path}/{index}", rr.Scalars(float(item)))


def _episode_steps(observations, step: int):
    if isinstance(observations, dict):
        return {key: _episode_steps(value, step) for key, value in observations.items()}
    return observations[step]


def record_dataset(directory, path, *, max_episodes: int | None = None,
                   application: str = "aif-testbed dataset") -> dict[str, int]:
    """``testbed generate --rrd``: every stored episode on a ``step`` timeline (global) with
    ``episode`` and ``episode_step``: ``real/observation``, ``action/<i>``, ``reward`` and the
    scalar ground truth the dataset kept from ``info`` (``info/<key>``). Returns counts."""
    from testbed.datasets import open_dataset

    dataset = open_dataset(directory)
    stream = rr.RecordingStream(application, make_default=False)
    space = dataset.observation_space
    parts = space.spaces.values() if isinstance(space, gym.spaces.Dict) else [space]
    images = any(isinstance(part, gym.spaces.Box) and len(part.shape) in (2, 3)
                 for part in parts)  # rgbd: its picture and depth map, in one 2D view
    file = _save_beside(stream, path, default_blueprint=rrb.Blueprint(rrb.Horizontal(
        (rrb.Spatial2DView if images else rrb.TimeSeriesView)(origin="real", name="observation"),
        rrb.TimeSeriesView(origin="action", name="action"),
        rrb.TimeSeriesView(origin="info", name="ground truth")), collapse_panels=True))
    step = episodes = 0
    finished = False
    try:
        for episode in dataset.iterate_episodes():
            if max_episodes is not None and episodes >= max_episodes:
                break
            actions = np.asarray(episode.actions)
            infos = episode.infos or {}
            for t in range(len(episode.rewards) + 1):
                stream.set_time("step", sequence=step)
                stream.set_time("episode", sequence=episodes)
                stream.set_time("episode_step", sequence=t)
                _log_dataset_observation(stream, "real/observation",
                                         _episode_steps(episode.observations, t))
                for key, values in infos.items():
                    if np.ndim(values) == 1:
                        stream.log(f"info/{key}", rr.Scalars(float(values[t])))
                if t < len(episode.rewards):
                    for index, item in enumerate(np.atleast_1d(actions[t]).tolist()):
                        stream.log(f"action/{index}", rr.Scalars(float(item)))
                    stream.log("reward", rr.Scalars(float(episode.rewards[t])))
                step += 1
            episodes += 1
        finished = True
    finally:
        _finish(stream, file if finished else None)
    return {"episodes": episodes, "frames": step}


def camera_view(env: gym.Env, observation) -> dict:
    """``log_scene`` keywords for ``env``'s observation camera and, when the observation is
    that camera's picture (or holds one), the picture."""
    values = observation.values() if isinstance(observation, dict) else [observation]
    arrays = (np.asarray(value) for value in values)
    image = next((a for a in arrays if a.dtype == np.uint8 and a.ndim == 3 and a.shape[-1] == 3),
                 None)
    return {"camera": getattr(env.unwrapped, "observation_camera", None) or None, "image": image}
