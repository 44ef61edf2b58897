"""``testbed viz``: open a Rerun recording in the viewer (``--web``: its web viewer)."""

from __future__ import annotations

import pathlib
import shutil
import subprocess
import sys

from testbed.cli import CommandError


def add_parsers(commands) -> None:
    sub = commands.add_parser("viz", help="open a Rerun recording",
                              epilog="example: testbed viz runs/mc/run.rrd --web")
    sub.add_argument("path")
    sub.add_argument("--web", action="store_true",
                     help="serve Rerun's web viewer on 127.0.0.1 (for a server without a screen)")
    sub.set_defaults(run=run)


def run(args) -> None:
    path = pathlib.Path(args.path)
    if not path.is_file():
        raise CommandError(f"{path} is not a file; pass an .rrd written with --rrd")
    with open(path, "rb") as file:
        if file.read(3) != b"RRF":  # the magic of Rerun recording files (RRF2 in 0.2x)
            raise CommandError(f"{path} is not a Rerun recording; pass an .rrd written with "
                               "--rrd (a crashed command leaves NAME.partial.rrd)")
    # the viewer of the rerun-sdk that wrote the file first: .rrd files do not cross versions
    beside = pathlib.Path(sys.executable).parent / "rerun"
    viewer = str(beside) if beside.is_file() else shutil.which("rerun")
    if viewer is None:
        raise CommandError("no Rerun viewer found (none beside this Python, none on PATH); "
                           "pip install rerun-sdk")
    command = [viewer, str(path)] + (["--web-viewer", "--bind", "127.0.0.1"] if args.web else [])
    raise SystemExit(subprocess.call(command))
