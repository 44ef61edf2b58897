"""Importing testbed first chooses MUJOCO_GL before anything imports mujoco."""

import tasks  # noqa: F401  (registers the ids)
import testbed  # noqa: F401
