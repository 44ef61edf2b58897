"""aif-testbed's simulation core: GL backend, scene loading, rendering, Gymnasium base.

Importing this package chooses the off-screen GL backend (see :mod:`testbed.gl`)
before anything imports mujoco or dm_control.
"""

from testbed import gl as _gl

_gl.configure()

__version__ = "0.1.0"
