"""``testbed experiment sample-efficiency``: run figure 8's grid of cells, or ``--report``
what the stored cells say."""

from __future__ import annotations

import json
import pathlib
import sys

from testbed.cli import CommandError, arguments
from testbed.experiments import report, runner, store, wording


def add_parsers(commands) -> None:
    sub = commands.add_parser("experiment", help="the sample-efficiency experiment (figure 8)",
                              epilog="example: testbed experiment sample-efficiency --task "
                                     "mountain-car --preset smoke --seeds 2 --out runs/se")
    sub.add_argument("name", choices=("sample-efficiency",))
    sub.add_argument("--task", choices=("mountain-car", "racing"), required=True)
    sub.add_argument("--preset", choices=("smoke", "paper"), default="smoke")
    sub.add_argument("--seeds", type=arguments.positive,
                     help="seeds of the grid (default: the folder's own, else 10)")
    sub.add_argument("--workers", type=arguments.positive,
                     help="local processes (default 1; not with --ray)")
    sub.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                     help="run the cells on Ray: a cluster address, or a new local instance "
                          "when no address is given (results return to this process, which "
                          "writes them)")
    sub.add_argument("--out", required=True, help="experiment folder (finished cells are kept)")
    sub.add_argument("--agents", type=arguments.agent_list, metavar="ARM[,ARM...]",
                     help="comma-separated subset of the arms, e.g. dqn-state")
    sub.add_argument("--budgets", type=arguments.budgets, metavar="N[,N...]",
                     help="run only these budgets (episodes), e.g. 100")
    sub.add_argument("--only-seeds", type=arguments.seed_list, metavar="S[,S...]",
                     help="run only these of the grid's seeds 0 to --seeds - 1, e.g. 2,3 (to "
                          "retry one, or to spread the seeds over machines)")
    sub.add_argument("--report", action="store_true",
                     help="run nothing: rebuild the tables and figure from the finished cells "
                          "and print every cell's success as a markdown table")
    sub.add_argument("--quiet", action="store_true",
                     help="print only each finished cell, not each cell's phases and its "
                          "evaluation's progress")
    sub.add_argument("--device", type=arguments.device_name, default="auto",
                     help="where the cells train and plan, and racing's CNN DQN learns: auto "
                          "(a GPU when torch sees one), cpu, cuda or cuda:N; MLP DQN stays on "
                          "the CPU. With --ray, cuda gives each such cell one GPU of the "
                          "cluster; under auto, Ray's cells see no GPU")
    sub.set_defaults(run=run)


def run(args) -> None:
    out = pathlib.Path(args.out)
    try:
        _experiment(args, out, args.seeds or store.stored_seeds(out) or 10)
    except ValueError as error:  # bad arguments, or a damaged file in the folder
        raise CommandError(str(error)) from error


def _experiment(args, out: pathlib.Path, seeds: int) -> None:
    """``--report``: rebuild and print the tables; else run the missing cells and print the
    summary."""
    if args.report:
        chosen = [flag for flag, value in (("--agents", args.agents), ("--budgets", args.budgets),
                                           ("--only-seeds", args.only_seeds),
                                           ("--workers", args.workers), ("--ray", args.ray),
                                           ("--device", None if args.device == "auto"
                                            else args.device),
                                           ("--quiet", args.quiet or None))
                  if value is not None]
        if chosen:  # the run's own command with --report added is a natural thing to type
            print(f"note: --report runs nothing and reports every stored cell; "
                  f"{', '.join(chosen)} (which choose what to run) are ignored", file=sys.stderr)
        if not (out / "cells").is_dir():
            raise CommandError(f"{out} holds no experiment (no cells folder); run it first "
                               f"without --report")
        store.check_folder(out, args.task, args.preset)
        results = report.report(out, args.task)
        print(report.markdown_table(results))
        print(report.grid_progress(args.task, args.preset, seeds, results))
        again = report.awaiting_rerun(out)
        for reason in sorted(set(again.values())):
            names = [name for name, why in again.items() if why == reason]
            print(f"{wording.cells(len(names))} left out: {reason}; rerun the experiment's "
                  "command to run them again (an active-inference cell with its kept model "
                  "where kept)")
        outside = report.outside_grid(out, args.task)
        if outside:
            print(f"{wording.cells(len(outside))} left out: outside the {args.task} "
                  f"{args.preset} grid (an arm, budget or seed it no longer has): "
                  f"{', '.join(outside)}")
        failed = report.unretried_failures(out)
        if failed:
            print(f"{wording.cells(len(failed))} failed and not retried yet "
                  f"({', '.join(failed)}); tracebacks in {out / 'failures'}")
        return
    workers = arguments.local_workers(args)
    if args.ray in (None, "local"):  # a cluster's nodes may have GPUs this machine lacks
        arguments.device(args.device)
    try:
        runner.run(args.task, args.preset, seeds, args.out, workers=workers,
                       ray_address=args.ray,
                       agents=args.agents,
                       budgets=args.budgets, only_seeds=args.only_seeds,
                       progress=lambda line: print(line, flush=True),  # a log shows each cell
                       phases=not args.quiet, device=args.device)
    except runner.CellsFailed as error:
        raise CommandError(str(error)) from error
    print(f"wrote {out / 'results.csv'}, {out / 'results.json'} and {out / 'figure.png'}")
    rows = report.summarise(json.loads((out / "results.json").read_text())["cells"])
    width = max((len(row["agent"]) for row in rows), default=0)
    for row in rows:
        print(f"{row['agent']:<{width}} {row['budget']:>6} episodes  success "
              f"{row['success_mean']:.2f} +- {row['success_std']:.2f}  return "
              f"{row['return_mean']:.1f} +- {row['return_std']:.1f}  "
              f"({row['seeds']} seed{'' if row['seeds'] == 1 else 's'})")
