"""Off-screen rendering: one reused ``mujoco.Renderer`` per camera image size and quality.

``fast`` is for observation cameras: no shadow map, no multisampling, no planar
reflections, and an offscreen buffer exactly the size of the image. ``high`` is
for videos meant for people: shadows, 4x multisampling and reflections.
"""

from __future__ import annotations

import dataclasses
import threading

from testbed import gl

# MuJoCo reads MUJOCO_GL once, when it is first imported: the backend is chosen first.
gl.configure()

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

QUALITIES = gl.QUALITIES


@dataclasses.dataclass(frozen=True)
class GLInfo:
    backend: str
    vendor: str
    renderer: str
    version: str

    @property
    def software(self) -> bool:
        return any(name in self.renderer.lower() for name in ("llvmpipe", "softpipe", "swrast"))

    def __str__(self) -> str:
        return f"{self.renderer} ({self.vendor}, OpenGL {self.version}, MUJOCO_GL={self.backend})"


_gl_info: GLInfo | None = None


def _read_gl_info() -> GLInfo:
    """Query the current context's strings; called right after a context is made current."""
    from OpenGL import GL

    def text(name) -> str:
        value = GL.glGetString(name)
        return value.decode() if value else "unknown"

    return GLInfo(gl.configure().backend, text(GL.GL_VENDOR), text(GL.GL_RENDERER),
                  text(GL.GL_VERSION))


def gl_info() -> GLInfo | None:
    """The GL vendor and renderer of the first context this process made, if any."""
    return _gl_info


def probe_gl_info() -> GLInfo:
    """Start a tiny context just to read the GL strings (for ``testbed info``)."""
    global _gl_info
    if _gl_info is None:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        CameraRenderer(model, 8, 8, "fast").close()
    return _gl_info


class CameraRenderer:
    """Draws one camera of one model at one size; created once, reused every frame."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, quality: str = "fast",
                 camera: str | int = -1, depth: bool = False):
        if quality not in QUALITIES:
            raise ValueError(f"render quality must be one of {QUALITIES}, got {quality!r}")
        if height < 1 or width < 1:
            raise ValueError(f"image size must be positive, got {height}x{width}")
        gl.require_rendering()
        global _gl_info
        self.height, self.width, self.quality = height, width, quality
        self._model = model
        self._thread = threading.get_ident()
        self._current_thread = threading.get_ident  # still callable during interpreter teardown
        saved = (model.vis.global_.offwidth, model.vis.global_.offheight,
                 model.vis.quality.shadowsize, model.vis.quality.offsamples)
        fast = quality == "fast"
        model.vis.global_.offwidth, model.vis.global_.offheight = width, height
        model.vis.quality.shadowsize = 0 if fast else 2048
        model.vis.quality.offsamples = 0 if fast else 4
        try:
            self._renderer = mujoco.Renderer(model, height, width, max_geom=model.ngeom + 64)
        except Exception as error:
            late = gl.configure().failures.get("order")
            if late:  # mujoco read MUJOCO_GL (unset: GLFW, which needs a display) at import
                raise gl.RenderBackendError(
                    f"could not create a {width}x{height} off-screen GL context: {error}\n"
                    f"{late}, and mujoco took its own default backend; set MUJOCO_GL=egl (or "
                    "osmesa) in the environment, or import testbed or tasks before mujoco"
                ) from error
            raise gl.RenderBackendError(
                f"could not create a {width}x{height} off-screen GL context with "
                f"MUJOCO_GL={gl.configure().backend}: {error}\n"
                f"If system libraries are missing: {gl.install_hint()}") from error
        finally:
            (model.vis.global_.offwidth, model.vis.global_.offheight,
             model.vis.quality.shadowsize, model.vis.quality.offsamples) = saved
        if _gl_info is None:
            _gl_info = _read_gl_info()
        self.depth = depth
        if depth:  # frames are then (H, W) float32 distances from the camera, in metres
            self._renderer.enable_depth_rendering()
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = not fast
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = not fast
        self._camera = camera

    def render(self, data: mujoco.MjData, out: np.ndarray | None = None) -> np.ndarray:
        """A new (H, W, 3) uint8 frame of ``data`` (or written into ``out``)."""
        if self._renderer is None:
            raise RuntimeError("render() called after close()")
        self._renderer.update_scene(data, camera=self._camera)
        if self.depth:
            return self._renderer.render().astype(np.float32)
        if out is None:
            out = np.empty((self.height, self.width, 3), dtype=np.uint8)
        return self._renderer.render(out=out)

    def upload_mesh(self, mesh_id: int) -> None:
        """Send a mesh whose vertices changed in the model to this renderer's GPU copy."""
        if self._renderer is None:
            raise RuntimeError("upload_mesh() called after close()")
        self._renderer._gl_context.make_current()
        mujoco.mjr_uploadMesh(self._model, self._renderer._mjr_context, mesh_id)

    def close(self) -> None:
        """Free the GL context; safe to call twice. From another thread than the creating one
        it raises, touching no GL: the context can be made current only where it was made."""
        renderer = getattr(self, "_renderer", None)
        if renderer is not None and self._current_thread() != self._thread:
            raise RuntimeError(f"a renderer made in thread {self._thread} was closed from thread "
                               f"{self._current_thread()}; close it (or its env) in the thread "
                               "that made it")
        self._renderer = None
        if renderer is not None:
            renderer.close()

    def __del__(self):
        if hasattr(self, "_thread") and self._current_thread() == self._thread:
            self.close()
