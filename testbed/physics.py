"""A compiled MuJoCo model with its data, built from PyMJCF, with names resolved once."""

from __future__ import annotations

import mujoco
import numpy as np
from dm_control import mjcf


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
