"""aif-testbed: MuJoCo tasks rendered off-screen for learning state-space models from pixels.

Importing this package configures nothing. The off-screen GL backend is chosen by the first
core module that imports MuJoCo (:mod:`testbed.physics`, :mod:`testbed.rendering`), or by
``import tasks``, just before that import; see :mod:`testbed.gl`.
"""

__version__ = "0.1.0"
