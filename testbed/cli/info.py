"""``testbed info``: the GL backend chosen, and the vendor and renderer that draw."""

from __future__ import annotations

import mujoco

import testbed
from testbed import gl, rendering


def add_parsers(commands) -> None:
    sub = commands.add_parser("info", help="GL backend, vendor and renderer")
    sub.set_defaults(run=run)


def run(args) -> None:
    choice = gl.configure()
    print(f"aif-testbed {testbed.__version__}, mujoco {mujoco.__version__}")
    print(f"MUJOCO_GL={choice.backend} ({'set by user' if choice.user_set else 'chosen'})")
    for name, reason in choice.failures.items():
        print(f"  {name} unavailable: {reason}")
    if choice.usable:
        found = rendering.probe_gl_info()
        print(f"GL vendor:   {found.vendor}\nGL renderer: {found.renderer}"
              f"{'  (software rendering)' if found.software else ''}\nGL version:  {found.version}")
    else:
        print(f"rendering unavailable; install: {gl.install_hint()}")
