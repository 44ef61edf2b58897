"""``testbed demo``: the paper's mountain-car pipeline end to end in a few CPU minutes.

Generate switching-agent data, train the model, build the preference from a demonstration,
act by expected free energy, report the success rate, write a video: three other commands
run in turn, as the user would type them.
"""

from __future__ import annotations

import json
import pathlib
import shutil

from testbed import cli
from testbed.cli import CommandError, arguments

#: what ``testbed demo`` writes in its folder, and all that ``--overwrite`` may replace
DEMO_OUTPUTS = ("data", "model", "agent.mp4", "agent.rrd", "run-summary.json")

#: ``testbed demo --variant``: the paper's two mountain cars (figures 6 and 7).
DEMO_VARIANTS = {"random-velocity": "testbed/MountainCarRandomVelocity-v1",
                 "zero-velocity": "testbed/MountainCar-v1"}


def add_parsers(commands) -> None:
    sub = commands.add_parser("demo", help="the main job: generate, train, prefer, act (mountain "
                                           "car, a few CPU minutes)")
    sub.add_argument("--out", default="runs/demo", help="output folder")
    sub.add_argument("--overwrite", action="store_true", help="replace what --out holds")
    sub.add_argument("--seed", type=arguments.count, default=0)
    sub.add_argument("--variant", choices=sorted(DEMO_VARIANTS), default="random-velocity",
                     help="start velocity: random in [-3, 3] (solved, with some models) or zero "
                          "(the demo's short training does not leave the valley from rest; "
                          "the full protocol it prints does)")
    sub.add_argument("--steps", type=arguments.positive, default=4500,
                     help="training steps (a count, not minutes, so a seed gives one model; "
                          "4,500 take about 6 minutes on 2 cores)")
    sub.add_argument("--data-episodes", type=arguments.positive, default=100)
    sub.add_argument("--episodes", type=arguments.positive, default=10, help="agent episodes")
    sub.set_defaults(run=run)


def run(args) -> None:
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file; name a folder for the demo")
    present = {entry.name for entry in out.iterdir()} if out.exists() else set()
    if present and not args.overwrite:
        raise CommandError(f"{out} is not empty; pass --overwrite or another --out")
    # --overwrite replaces a demo's files, and what a stopped demo left, nothing else
    foreign = sorted(name for name in present - set(DEMO_OUTPUTS) - {"agent.partial.rrd"}
                     if not name.startswith("."))  # an interrupted atomic write's temporary
    if foreign:
        raise CommandError(f"refusing to overwrite {out}: it holds {', '.join(foreign)}, which "
                           f"a demo does not write (a demo folder holds {', '.join(DEMO_OUTPUTS)})")
    env_id = DEMO_VARIANTS[args.variant]
    data, run_dir = out / "data", out / "model"
    if run_dir.exists():
        shutil.rmtree(run_dir)  # --overwrite was given
    steps = [
        ["generate", env_id, "--episodes", str(args.data_episodes), "--policy", "switching",
         "--seed", str(args.seed), "--workers", "2", "--out", str(data), "--overwrite"],
        ["train", env_id, "--data", str(data), "--out", str(run_dir), "--preset", "cpu",
         "--steps", str(args.steps), "--seed", str(args.seed)],
        ["run", env_id, "--model", str(run_dir), "--from-expert", "--episodes",
         str(args.episodes), "--seed", str(args.seed), "--video", str(out / "agent.mp4"),
         "--rrd", str(out / "agent.rrd"), "--summary", str(out / "run-summary.json")],
    ]
    for argv in steps:
        print("$ testbed " + " ".join(argv), flush=True)
        parsed = cli.parse(argv)
        parsed.run(parsed)
    summary = json.loads((out / "run-summary.json").read_text())
    print(f"demo: success rate {summary['success_rate']:.2f} over {summary['episodes']} "
          f"episodes of {env_id} (the paper's target is 0.9; docs/planning.md)")
    # the longer training that met the 90% target (docs/planning.md, "Leaving the valley from rest")
    planner = " --risk-metric whitened --K 15 --D 6" if args.variant == "zero-velocity" else ""
    print(f"full protocol: testbed generate {env_id} --episodes 100 --policy switching --out "
          f"data/mc && testbed train {env_id} --data data/mc --out runs/mc --preset cpu "
          f"--steps 10000 --absorbing 50 --overshooting 30 && testbed run {env_id} --model "
          f"runs/mc --from-expert --episodes 100{planner} --explain")
