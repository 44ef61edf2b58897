"""A compiled MuJoCo model with its data, built from PyMJCF, with names resolved once."""

from __future__ import annotations

import math

from testbed import gl

# MuJoCo reads MUJOCO_GL once, when it is first imported: the backend is chosen first.
gl.configure()

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import mjcf  # noqa: E402


class SceneError(ValueError):
    """An MJCF scene could not be parsed or compiled."""


def load_mjcf(path) -> mjcf.RootElement:
    """Parse an MJCF file with PyMJCF, turning parser errors into a :class:`SceneError`."""
    try:
        return mjcf.from_path(str(path))
    except Exception as error:  # PyMJCF raises ValueError, KeyError, lxml errors, ...
        raise SceneError(f"cannot parse MJCF scene {path}: {error}") from error


class Physics:
    """MuJoCo's model and data for one scene; tasks subclass it with named accessors."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.data = mujoco.MjData(model)

    @classmethod
    def from_mjcf(cls, root: mjcf.RootElement):
        xml = root.to_xml_string()
        try:
            model = mujoco.MjModel.from_xml_string(xml, root.get_assets())
        except ValueError as error:
            raise SceneError(f"MuJoCo cannot compile scene {root.model!r}: {error}") from error
        return cls(model)

    def id(self, kind: str, name: str) -> int:
        """The index of a named element; ``kind`` is a mjtObj name such as ``"body"``."""
        obj = getattr(mujoco.mjtObj, f"mjOBJ_{kind.upper()}")
        index = mujoco.mj_name2id(self.model, obj, name)
        if index < 0:
            raise KeyError(f"scene {self.model_name!r} has no {kind} named {name!r}")
        return index

    @property
    def model_name(self) -> str:
        return mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_MODEL, 0) or "model"

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def reset(self) -> None:
        mujoco.mj_resetData(self.model, self.data)

    def forward(self) -> None:
        mujoco.mj_forward(self.model, self.data)

    def step(self, n: int = 1) -> None:
        mujoco.mj_step(self.model, self.data, n)

    def counts(self) -> dict[str, int]:
        """Sizes that decide rendering cost, for benchmark rows."""
        return {"geoms": int(self.model.ngeom), "lights": int(self.model.nlight)}

    def has_external_forces(self) -> bool:
        return bool(np.any(self.data.qfrc_applied) or np.any(self.data.xfrc_applied))


class GroundVehiclePhysics(Physics):
    """A scene whose vehicle rides on a free joint named ``root_joint`` over flat ground."""

    root_joint = ""

    def __init__(self, model: mujoco.MjModel):
        super().__init__(model)
        joint = self.id("joint", self.root_joint)
        self.root_qpos, self.root_dof = model.jnt_qposadr[joint], model.jnt_dofadr[joint]

    def pose(self) -> tuple[float, float, float]:
        """(x, y, yaw) of the vehicle."""
        qpos = self.data.qpos[self.root_qpos:self.root_qpos + 7]
        w, x, y, z = qpos[3:7]
        return float(qpos[0]), float(qpos[1]), math.atan2(2 * (w * z + x * y),
                                                           1 - 2 * (y * y + z * z))

    def planar_velocity(self) -> tuple[float, float, float]:
        """(forward, leftward, yaw rate) in the vehicle's frame, m/s and rad/s."""
        qvel = self.data.qvel[self.root_dof:self.root_dof + 6]
        _, _, yaw = self.pose()
        c, s = math.cos(yaw), math.sin(yaw)
        return (float(c * qvel[0] + s * qvel[1]), float(-s * qvel[0] + c * qvel[1]),
                float(qvel[5]))

    def place(self, x: float, y: float, yaw: float) -> None:
        """Put the vehicle at (x, y) on the ground facing ``yaw``; velocities are untouched."""
        qpos = self.data.qpos
        qpos[self.root_qpos:self.root_qpos + 3] = (x, y, 0.0)
        qpos[self.root_qpos + 3:self.root_qpos + 7] = (math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
