"""The GL backend is chosen before mujoco is imported, and a failure says what to install."""

import os
import subprocess
import sys

import pytest

from testbed import gl


def _run(code, **env):
    environment = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "LP_NUM_THREADS",
                                                                   "PYOPENGL_PLATFORM")}
    environment.update(env)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=environment, timeout=120)


def test_backend_is_chosen_before_mujoco_and_llvmpipe_runs_single_threaded():
    result = _run("import testbed, os, sys; assert 'mujoco' not in sys.modules; "
                  "from testbed import rendering; info = rendering.probe_gl_info(); "
                  "print(os.environ['MUJOCO_GL'], os.environ.get('LP_NUM_THREADS'), info.software)")
    assert result.returncode == 0, result.stderr
    backend, threads, software = result.stdout.split()
    assert backend in gl.BACKENDS
    if software == "True":
        assert threads == "0"


def test_mujoco_imported_first_gives_an_error_that_names_the_import_order():
    code = ("import os; os.environ.pop('DISPLAY', None); os.environ.pop('WAYLAND_DISPLAY', None)\n"
            "import mujoco, gymnasium as gym, tasks\n"
            "from testbed.gl import RenderBackendError\n"
            "try:\n    gym.make('testbed/MountainCar-v1', obs_mode='pixels').reset(seed=0)\n"
            "except RenderBackendError as error:\n    print(error)")
    result = _run(code)
    assert result.returncode == 0, result.stderr
    assert "mujoco was imported before the testbed chose MUJOCO_GL" in result.stdout
    assert "set MUJOCO_GL=egl (or osmesa) in the environment" in result.stdout
    assert "apt-get" not in result.stdout  # nothing is missing: the order was wrong


def test_users_backend_and_thread_count_are_honoured():
    result = _run("import tasks, os; "
                  "print(os.environ['MUJOCO_GL'], os.environ['LP_NUM_THREADS'])",
                  MUJOCO_GL="egl", LP_NUM_THREADS="2")
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["egl", "2"]


def test_no_backend_gives_an_error_naming_each_backend_and_the_packages(monkeypatch):
    def broken(reason):
        def probe():
            raise OSError(reason)
        return probe

    monkeypatch.setattr(gl, "_choice", None)
    monkeypatch.setattr(gl, "_PROBES", {"egl": broken("libEGL not found"),
                                        "osmesa": broken("libOSMesa not found")})
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    try:
        choice = gl.configure()
        assert not choice.usable and os.environ["MUJOCO_GL"] == "disable"
        with pytest.raises(gl.RenderBackendError) as error:
            gl.require_rendering()
    finally:
        monkeypatch.setattr(gl, "_choice", None)
    message = str(error.value)
    for text in ("egl: libEGL not found", "osmesa: libOSMesa not found", "libegl-mesa0",
                 "libosmesa6", "apt-get install"):
        assert text in message


def test_a_broken_requested_backend_still_allows_state_observations_and_explains_pixels():
    probe = _run("import ctypes.util; print(ctypes.util.find_library('OSMesa'))")
    if probe.stdout.strip() != "None":
        pytest.skip("OSMesa is installed here; this case needs a machine without it")
    code = ("import gymnasium as gym, tasks\n"
            "env = gym.make('testbed/MountainCar-v1', obs_mode='state'); env.reset(seed=0)\n"
            "env.step(1); print('state ok')\n"
            "from testbed.gl import RenderBackendError\n"
            "try:\n"
            "    gym.make('testbed/MountainCar-v1', obs_mode='pixels').reset(seed=0)\n"
            "except RenderBackendError as error:\n"
            "    print(error)\n")
    result = _run(code, MUJOCO_GL="osmesa")
    assert result.returncode == 0, result.stderr
    assert "state ok" in result.stdout
    assert "MUJOCO_GL=osmesa was requested" in result.stdout
    assert "libosmesa6" in result.stdout


def test_bad_egl_device_id_is_reported():
    result = _run("from testbed import gl; c = gl.configure(); print(c.failures.get('egl', ''))",
                  MUJOCO_EGL_DEVICE_ID="99", MUJOCO_GL="egl")
    assert result.returncode == 0, result.stderr
    assert "MUJOCO_EGL_DEVICE_ID=99" in result.stdout
