"""The ``testbed`` command line: one module per command, imported only when it runs.

``testbed list`` therefore starts without torch; inside a command's module, imports are at
the top. Each module offers ``add_parsers(commands)``, which adds its command's parser with
``run`` as its default. The GL backend is chosen here, before a command imports MuJoCo.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from testbed import gl

EXAMPLES = """examples:
  testbed list
  testbed info
  testbed render testbed/MountainCar-v1 --policy expert --steps 200 --out car.gif
  testbed bench --json
  testbed generate testbed/MountainCar-v1 --episodes 100 --policy switching --seed 0 \\
      --workers 2 --out data/mc-switching
  testbed dataset info data/mc-switching
  testbed demo --out runs/demo
"""


class CommandError(Exception):
    """A user error: printed as one line, exit status 2."""


#: command -> (module of testbed.cli, one-line help), in the order ``testbed --help`` lists
COMMANDS = {
    "list": ("list_ids", "registered environment ids"),
    "info": ("info", "GL backend, vendor and renderer"),
    "render": ("render", "render one episode to a GIF or MP4"),
    "bench": ("bench", "steps/s and frames/s on one core"),
    "generate": ("generate", "record rollouts into a Minari dataset (parallel, resumable)"),
    "dataset": ("dataset", "inspect a dataset"),
    "train": ("train", "train the state-space model on a dataset"),
    "evaluate-model": ("evaluate_model", "reconstruction, open-loop error, probes"),
    "run": ("run", "act by active inference with a trained model"),
    "experiment": ("experiment", "the sample-efficiency experiment (figure 8)"),
    "replay": ("replay", "act as a stored experiment cell did and check its action digest"),
    "viz": ("viz", "open a Rerun recording"),
    "demo": ("demo", "the main job: generate, train, prefer, act (mountain car, a few CPU "
                     "minutes)"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser with ``command``'s own arguments (its module imported); every other
    command is listed by name and help only."""
    parser = argparse.ArgumentParser(
        prog="testbed", description="MuJoCo tasks for active inference, rendered off-screen.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    added = set()
    if command in COMMANDS:
        gl.configure()  # the command's module may import MuJoCo: the backend is chosen first
        module = importlib.import_module(f"testbed.cli.{COMMANDS[command][0]}")
        module.add_parsers(commands)
        added = set(commands.choices)
    for name, (_, help_text) in COMMANDS.items():
        if name not in added:
            commands.add_parser(name, help=help_text, add_help=False)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The command ``argv`` names (its first word that is not an option)."""
    return next((word for word in argv if not word.startswith("-")), None)


def parse(argv: list[str]) -> argparse.Namespace:
    """``argv`` parsed; ``args.run(args)`` runs the command."""
    return build_parser(_command_of(argv)).parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else list(argv))
    try:
        args.run(args)
    except CommandError as error:
        command = " ".join(filter(None, (args.command, getattr(args, "dataset_command", None))))
        print(f"testbed {command}: error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (``testbed ... | head``): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no flush error at exit
        return 141  # the shell's status for a SIGPIPE death
    return 0
