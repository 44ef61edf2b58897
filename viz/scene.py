"""The MuJoCo scene in Rerun: geoms as 3D shapes, cameras as frustums with what they saw.

MuJoCo is imported inside the functions that read a model (they are handed one, so it is
loaded and its GL backend chosen by then): importing :mod:`viz` loads no simulator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import rerun as rr

if TYPE_CHECKING:
    import mujoco

#: a geom's rgba until it is given one; only then does MuJoCo draw its material's colour
DEFAULT_GEOM_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


def geom_colour(model: mujoco.MjModel, geom: int) -> np.ndarray:
    """The colour MuJoCo draws: the geom's own rgba, or its material's while it has none."""
    material = model.geom_matid[geom]
    rgba = model.geom_rgba[geom]
    if material >= 0 and np.array_equal(rgba, DEFAULT_GEOM_RGBA):
        rgba = model.mat_rgba[material]
    return (np.clip(rgba, 0, 1) * 255).astype(np.uint8)


def _geom_signature(model: mujoco.MjModel, geom: int) -> bytes:
    """Everything that decides how a geom is drawn, as bytes to compare between resets."""
    import mujoco

    parts = [model.geom_type[geom], model.geom_size[geom], model.geom_pos[geom],
             model.geom_quat[geom], geom_colour(model, geom), model.geom_matid[geom],
             model.geom_group[geom]]
    if model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_MESH:
        mesh = model.geom_dataid[geom]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        parts += [mesh, model.mesh_vert[start:start + count]]
    return b"".join(np.asarray(part).tobytes() for part in parts)


def _geom_shape(model: mujoco.MjModel, geom: int):
    """The Rerun archetype of one geom in its own frame, or None for kinds not drawn."""
    import mujoco

    kinds = mujoco.mjtGeom
    size, colour, kind = model.geom_size[geom], geom_colour(model, geom), model.geom_type[geom]
    if kind == kinds.mjGEOM_BOX:
        return rr.Boxes3D(half_sizes=[size], colors=[colour], fill_mode="solid")
    if kind == kinds.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[colour], fill_mode="solid")
    if kind in (kinds.mjGEOM_CYLINDER, kinds.mjGEOM_CAPSULE):
        return rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[colour],
                              fill_mode="solid")
    if kind == kinds.mjGEOM_PLANE:
        extent = size[:2] if size[0] > 0 else (20.0, 20.0)
        return rr.Boxes3D(half_sizes=[[extent[0], extent[1], 0.001]], colors=[colour],
                          fill_mode="solid")
    if kind == kinds.mjGEOM_MESH:
        mesh = model.geom_dataid[geom]
        start, count = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
        first, faces = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
        return rr.Mesh3D(vertex_positions=model.mesh_vert[start:start + count],
                         triangle_indices=model.mesh_face[first:first + faces],
                         albedo_factor=colour)
    return None


def log_geometry(stream: rr.RecordingStream, model: mujoco.MjModel,
                  signatures: dict[str, bytes]) -> list[tuple[int, str]]:
    """Log, at the current time, the shape (and for world geoms the pose) of every drawn geom
    whose signature changed since the last call, and clear the ones no longer drawn.
    ``signatures`` is updated in place; returns (geom id, entity path) of the drawn geoms."""
    import mujoco

    drawn = []
    for geom in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom) or f"geom{geom}"
        path = f"scene/geoms/{name.replace('/', '_')}"
        hidden = model.geom_group[geom] >= 3 or geom_colour(model, geom)[3] == 0  # as drawn
        shape = None if hidden else _geom_shape(model, geom)
        if shape is None:
            if signatures.pop(path, None) is not None:
                stream.log(path, rr.Clear(recursive=False))
            continue
        drawn.append((geom, path))
        signature = _geom_signature(model, geom)
        if signatures.get(path) == signature:
            continue
        signatures[path] = signature
        stream.log(path, shape)
        if model.geom_bodyid[geom] == 0:  # world geoms move only when the task rewrites them
            quat = model.geom_quat[geom]
            stream.log(path, rr.Transform3D(translation=model.geom_pos[geom],
                                            quaternion=rr.Quaternion(xyzw=[*quat[1:], quat[0]])))
    return drawn


def log_camera(log, model: mujoco.MjModel, data: mujoco.MjData, name: str,
               image: np.ndarray | None, signatures: dict[str, bytes],
               jpeg_quality: int) -> None:
    """A camera's pose, frustum (once) and ``image`` at ``scene/cameras/<name>``, through
    ``log(path, archetype)``; ``signatures`` remembers which frustums were logged."""
    import mujoco

    index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if index < 0:
        raise ValueError(f"the model has no camera {name!r}")
    path = f"scene/cameras/{name.replace('/', '_')}"
    log(path, rr.Transform3D(translation=data.cam_xpos[index],
                                   mat3x3=data.cam_xmat[index].reshape(3, 3)))
    if model.cam_projection[index] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
        return  # an orthographic view has no frustum
    height, width = image.shape[:2] if image is not None else (480, 640)
    if path not in signatures:  # MuJoCo cameras look along -z, y up
        signatures[path] = b"pinhole"
        focal = float(height / 2 / np.tan(np.deg2rad(model.cam_fovy[index]) / 2))
        log(path, rr.Pinhole(focal_length=focal, resolution=[width, height],
                                   camera_xyz=rr.ViewCoordinates.RUB,
                                   image_plane_distance=0.3))
    if image is not None:
        log(path, rr.Image(image).compress(jpeg_quality=jpeg_quality))
