"""Choose the off-screen OpenGL backend before mujoco or dm_control is imported.

MuJoCo reads ``MUJOCO_GL`` once, when it is first imported, and a broken backend
only shows up later as an opaque error. So the choice is made here, up front:
``MUJOCO_GL`` is honoured when the user set it; otherwise EGL is probed, then
OSMesa (GLFW needs a display and is never chosen). Each probe records why it
failed, and :func:`require_rendering` turns those reasons into an error that
names the Debian packages that fix them. When no backend works, ``MUJOCO_GL`` is
set to ``disable`` so that physics and state observations still work.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import os
import sys

BACKENDS = ("egl", "osmesa")
#: Render settings: "fast" for observation cameras, "high" for videos meant for people.
QUALITIES = ("fast", "high")

DEBIAN_PACKAGES = {
    "egl": ("libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libopengl0"),
    "osmesa": ("libosmesa6", "libgl1-mesa-dri"),
}

_EGL_PLATFORM_DEVICE_EXT = 0x313F
_EGL_EXTENSIONS = 0x3055


class RenderBackendError(RuntimeError):
    """No off-screen OpenGL backend can be started on this machine."""


@dataclasses.dataclass
class BackendChoice:
    """What was chosen, and why every other backend was not."""

    backend: str  # "egl", "osmesa", a user's own MUJOCO_GL value, or "disable"
    user_set: bool
    software: bool | None  # True for llvmpipe/softpipe, None when unknown
    failures: dict[str, str]

    @property
    def usable(self) -> bool:
        return self.backend != "disable"


def _load(name: str) -> ctypes.CDLL:
    path = ctypes.util.find_library(name)
    candidates = [path] if path else []
    candidates += [f"lib{name}.so.1", f"lib{name}.so"]
    errors = []
    for candidate in candidates:
        try:
            return ctypes.CDLL(candidate)
        except OSError as error:
            errors.append(str(error))
    raise OSError(f"lib{name} not found ({'; '.join(errors) or 'no candidates'})")


def _egl_device_id() -> int:
    raw = os.environ.get("MUJOCO_EGL_DEVICE_ID", "0")
    try:
        return int(raw)
    except ValueError as error:
        raise RenderBackendError(
            f"MUJOCO_EGL_DEVICE_ID must be an integer device index, got {raw!r}"
        ) from error


def probe_egl() -> bool:
    """Initialise an EGL device display the way MuJoCo does; return True if it is software.

    Raises OSError with the reason when EGL cannot be initialised.
    """
    egl = _load("EGL")
    egl.eglGetProcAddress.restype = ctypes.c_void_p
    egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]

    def extension(name: str, restype, *argtypes):
        address = egl.eglGetProcAddress(name.encode())
        if not address:
            raise OSError(f"libEGL lacks {name}: the EGL device extensions are missing")
        return ctypes.CFUNCTYPE(restype, *argtypes)(address)

    query_devices = extension(
        "eglQueryDevicesEXT", ctypes.c_uint, ctypes.c_int,
        ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int))
    query_device_string = extension(
        "eglQueryDeviceStringEXT", ctypes.c_char_p, ctypes.c_void_p, ctypes.c_int)
    get_platform_display = extension(
        "eglGetPlatformDisplayEXT", ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p,
        ctypes.c_void_p)

    devices = (ctypes.c_void_p * 16)()
    count = ctypes.c_int(0)
    if not query_devices(16, devices, ctypes.byref(count)) or count.value == 0:
        raise OSError("EGL found no devices: no Mesa EGL vendor library or GPU driver")
    index = _egl_device_id()
    if not 0 <= index < count.value:
        raise OSError(f"MUJOCO_EGL_DEVICE_ID={index} but EGL has {count.value} device(s)")
    device = devices[index]
    extensions = (query_device_string(device, _EGL_EXTENSIONS) or b"").decode()
    software = "EGL_MESA_device_software" in extensions
    if software:
        os.environ.setdefault("LP_NUM_THREADS", "0")

    egl.eglInitialize.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    egl.eglTerminate.argtypes = [ctypes.c_void_p]
    egl.eglGetError.restype = ctypes.c_int
    display = get_platform_display(_EGL_PLATFORM_DEVICE_EXT, device, None)
    if not display:
        raise OSError("eglGetPlatformDisplayEXT returned no display")
    major, minor = ctypes.c_int(), ctypes.c_int()
    if not egl.eglInitialize(display, ctypes.byref(major), ctypes.byref(minor)):
        raise OSError(f"eglInitialize failed (EGL error 0x{egl.eglGetError():04x}); "
                      "the Mesa DRI drivers may be missing")
    egl.eglTerminate(display)
    return software


def probe_osmesa() -> bool:
    """Load libOSMesa; OSMesa always renders in software."""
    _load("OSMesa")
    os.environ.setdefault("LP_NUM_THREADS", "0")
    return True


_PROBES = {"egl": probe_egl, "osmesa": probe_osmesa}
_choice: BackendChoice | None = None


def configure() -> BackendChoice:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) once per process; return the choice."""
    global _choice
    if _choice is not None:
        return _choice
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    failures: dict[str, str] = {}
    if requested:
        software = None
        if requested in _PROBES:
            try:
                software = _PROBES[requested]()
            except OSError as error:
                failures[requested] = str(error)
        if requested in BACKENDS:
            os.environ.setdefault("PYOPENGL_PLATFORM", requested)
        if failures:  # dm_control refuses to import with a broken backend named
            failures[requested] += f" (MUJOCO_GL={requested} was requested)"
            os.environ["MUJOCO_GL"] = "disable"
        _choice = BackendChoice("disable" if failures else requested, True, software, failures)
    else:
        _choice = BackendChoice("disable", False, None, failures)
        for name in BACKENDS:
            try:
                software = _PROBES[name]()
            except OSError as error:
                failures[name] = str(error)
                continue
            _choice = BackendChoice(name, False, software, failures)
            break
        imported = [module for module in ("mujoco", "dm_control") if module in sys.modules]
        if imported:
            failures["order"] = (f"{' and '.join(imported)} was imported before the testbed "
                                 "chose MUJOCO_GL, so the choice could not take effect (import "
                                 "tasks or testbed.physics first)")
        os.environ["MUJOCO_GL"] = _choice.backend
        if _choice.usable:
            os.environ.setdefault("PYOPENGL_PLATFORM", _choice.backend)
    return _choice


def install_hint(backends=BACKENDS) -> str:
    packages = sorted({package for name in backends for package in DEBIAN_PACKAGES[name]})
    command = "apt-get install -y " + " ".join(packages)
    return command if os.geteuid() == 0 else "sudo " + command


def require_rendering() -> BackendChoice:
    """Return the usable backend choice, or raise an error naming what to install."""
    choice = configure()
    if choice.usable:
        return choice
    tried = "\n".join(f"  {name}: {reason}" for name, reason in choice.failures.items())
    raise RenderBackendError(
        "No off-screen OpenGL backend could be started. Tried:\n"
        f"{tried}\n"
        f"Install the system libraries with:\n  {install_hint()}\n"
        "or choose a backend explicitly with MUJOCO_GL=egl|osmesa (GLFW needs a display).")
