"""``testbed evaluate-model``: reconstruction, open-loop prediction error and state probes."""

from __future__ import annotations

import json

from testbed.cli import CommandError, arguments
from training import evaluation, trainer


def add_parsers(commands) -> None:
    sub = commands.add_parser("evaluate-model", help="reconstruction, open-loop error, probes")
    sub.add_argument("run_dir", metavar="RUN", help="run folder, or one snapshot .pt file")
    sub.add_argument("--data", required=True)
    sub.add_argument("--max-episodes", type=arguments.positive)
    sub.add_argument("--horizons", type=arguments.horizon_list, default=(1, 10, 30),
                     metavar="STEPS",
                     help="open-loop horizons, e.g. 1,10,30,90 (a planner imagines K x D steps)")
    sub.add_argument("--json", action="store_true", help="one line")
    sub.set_defaults(run=run)


def run(args) -> None:
    try:
        result = evaluation.evaluate(args.run_dir, args.data, max_episodes=args.max_episodes,
                                     horizons=args.horizons)
    except (trainer.CheckpointError, ValueError) as error:
        raise CommandError(str(error)) from error
    print(json.dumps(result, indent=None if args.json else 1))
