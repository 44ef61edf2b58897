"""``testbed bench``: steps/s, frames/s and the rest, on one core, as a table or JSON."""

from __future__ import annotations

from testbed import bench
from testbed.cli import arguments


def add_parsers(commands) -> None:
    sub = commands.add_parser("bench", help="steps/s and frames/s on one core",
                              epilog="example: testbed bench --repeats 5 --json")
    sub.add_argument("--env", action="append", help="environment id (repeatable)")
    sub.add_argument("--steps", type=arguments.positive, default=2000, help="steps per repeat")
    sub.add_argument("--repeats", type=arguments.positive, default=5)
    sub.add_argument("--memory-resets", type=arguments.count, default=10_000,
                     help="resets (each with a render) for the memory row; 0 skips it")
    sub.add_argument("--dataset-episodes", type=arguments.count, default=60,
                     help="pixel episodes for the generate rows (bare, 1 and 2 workers, each "
                          "--repeats times); 0 skips them")
    sub.add_argument("--training", action="store_true",
                     help="also time training steps per preset (sequences/s)")
    sub.add_argument("--planner", action="store_true",
                     help="also time planner decisions (mountain car and racing settings)")
    sub.add_argument("--recording", action="store_true",
                     help="also time Rerun logging of a run and size a pixel recording")
    sub.add_argument("--json", action="store_true", help="one JSON object per row")
    sub.set_defaults(run=run)


def run(args) -> None:
    env_ids = [arguments.check_env_id(e) for e in (args.env or ["testbed/MountainCar-v1"])]
    rows = bench.run(env_ids, steps=args.steps, repeats=args.repeats,
                     memory_resets=args.memory_resets, dataset_episodes=args.dataset_episodes,
                     training=args.training, planner=args.planner, recording=args.recording)
    print(bench.format_json(rows) if args.json else bench.format_table(rows))
