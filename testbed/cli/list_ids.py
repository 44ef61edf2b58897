"""``testbed list``: the registered environment ids, without loading MuJoCo or torch."""

from __future__ import annotations

import importlib

from testbed.cli import arguments


def add_parsers(commands) -> None:
    sub = commands.add_parser("list", help="registered environment ids")
    sub.add_argument("--verbose", "-v", action="store_true", help="also print the GL backend")
    sub.set_defaults(run=run)


def run(args) -> None:
    ids = arguments.registered_ids()
    width = max(map(len, ids))
    for env_id, description in ids.items():
        print(f"{env_id:<{width}}  {description}")
    if args.verbose:  # ``testbed info`` loads MuJoCo: only when asked for
        importlib.import_module("testbed.cli.info").run(args)
