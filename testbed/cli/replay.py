"""``testbed replay CELL``: act as a stored experiment cell's evaluation did, and check it.

A cell's ``replay`` line is a ``testbed run`` that takes the actions its evaluation took,
given the simulation stack it acted with (MuJoCo's floating point changes between versions).
This command checks that stack before any work, runs the line and compares the actions'
digest (all episodes) or each episode's (a prefix of them, where the cell stored them).
"""

from __future__ import annotations

import json
import pathlib
import shlex

from testbed.cli import CommandError, arguments, main
from testbed.experiments import store
from testbed.experiments.provenance import stack_differences


def add_parsers(commands) -> None:
    sub = commands.add_parser(
        "replay", help="act as a stored experiment cell did and check its action digest")
    sub.add_argument("cell", metavar="CELL", help="a stored cell, OUT/cells/<cell>.json")
    sub.add_argument("--episodes", type=arguments.positive,
                     help="replay the first EPISODES only (default: all the cell evaluated); "
                          "checked episode by episode where the cell stored their digests")
    sub.add_argument("--any-stack", action="store_true",
                     help="replay even with another simulation stack than the cell's "
                          "(its actions may then differ)")
    sub.add_argument("--out", help="folder for what the run writes (default: the line's)")
    sub.set_defaults(run=run)


def run(args) -> None:
    path = pathlib.Path(args.cell)
    try:
        stored = store.read_stored(path)
    except (OSError, ValueError) as error:
        raise CommandError(str(error)) from error
    line, recorded = stored.get("replay"), stored.get("actions_sha256")
    if not line or not recorded:
        raise CommandError(f"{path} holds no replay line and action digest: only "
                           "active-inference cells with a kept model can be replayed")
    try:
        stack = store.evaluation_stack(path, stored)
    except (OSError, ValueError) as error:
        raise CommandError(str(error)) from error
    differences = stack_differences(stack)
    if differences and not args.any_stack:
        raise CommandError(
            f"{path.name} was evaluated with another simulation stack ({'; '.join(differences)}"
            f"), whose floating point may act otherwise; install the cell's in a separate "
            f"environment (pip install {_pins(stack)}) or pass --any-stack")
    argv = shlex.split(line)[1:]
    if "--out" not in argv:  # cells before 2026-12-16 wrote beside the kept model
        argv += ["--out", f"runs/replay/{path.stem}"]
    model = pathlib.Path(argv[argv.index("--model") + 1])
    if not model.is_dir():
        raise CommandError(f"the replay line's model {model} is not a folder here: run "
                           "testbed replay from the folder its paths are relative to (the "
                           "checkout that holds the results)")
    episodes = int(argv[argv.index("--episodes") + 1])
    if args.episodes and args.episodes > episodes:
        raise CommandError(f"the cell evaluated {episodes} episodes; --episodes must be at "
                           f"most that, got {args.episodes}")
    episodes = args.episodes or episodes
    argv[argv.index("--episodes") + 1] = str(episodes)
    if args.out:
        argv[argv.index("--out") + 1] = args.out
    commit = stored.get("evaluation_from", {}).get("commit") or stored.get(
        "provenance", {}).get("commit")
    print(f"replaying {episodes} episodes of {path.stem} (evaluated at commit "
          f"{(commit or 'unknown')[:12]}, {', '.join(f'{k} {v}' for k, v in stack.items())})")
    summary_path = pathlib.Path(argv[argv.index("--out") + 1]) / "summary.json"
    if main([*argv, "--summary", str(summary_path)]) != 0:
        raise CommandError(f"the replay line of {path.name} failed (above)")
    print(_verdict(stored, json.loads(summary_path.read_text()), episodes, commit))


def _pins(stack: dict) -> str:
    """The pip requirements that install ``stack`` where it differs from what is installed
    (mujoco-core at mujoco's version, as mujoco requires)."""
    differing = {name: version for name, version in stack.items()
                 if stack_differences({name: version})}
    if "mujoco" in differing:
        differing["mujoco-core"] = differing["mujoco"]
    return " ".join(f"{name}=={version.split('+')[0]}" for name, version in differing.items())


def _verdict(stored: dict, summary: dict, episodes: int, commit: str | None) -> str:
    """Agreement, or a CommandError naming the first episode that acted otherwise."""
    replayed = [result["actions_sha256"] for result in summary["results"]]
    per_episode = stored.get("episode_actions_sha256")
    if per_episode:
        for index, (want, got) in enumerate(zip(per_episode, replayed, strict=False)):
            if want != got:
                raise CommandError(
                    f"episode {index} acted otherwise: recorded {want[:12]}, replayed "
                    f"{got[:12]}; the stack matches, so the code changed since commit "
                    f"{(commit or 'unknown')[:12]} (re-evaluate the cell)")
    whole = episodes == _evaluated(stored)
    if whole and summary["actions_sha256"] != stored["actions_sha256"]:
        raise CommandError(
            f"the actions differ: recorded {stored['actions_sha256'][:12]}, replayed "
            f"{summary['actions_sha256'][:12]} (success {summary['success_rate']:.2f} against "
            f"{stored['success_rate']:.2f}); the stack matches, so the code changed since "
            f"commit {(commit or 'unknown')[:12]} (re-evaluate the cell)")
    if whole:
        return (f"the actions agree with the cell's ({stored['actions_sha256'][:12]}), success "
                f"{summary['success_rate']:.2f}")
    if per_episode:
        return f"the {episodes} episodes' actions agree with the cell's, episode by episode"
    return (f"replayed {episodes} episodes; this cell stored one digest for all its episodes, "
            "so only a whole replay can be checked against it")


def _evaluated(stored: dict) -> int:
    argv = shlex.split(stored["replay"])
    return int(argv[argv.index("--episodes") + 1])
