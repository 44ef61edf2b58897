"""``testbed generate``: record a policy's episodes into a Minari dataset, in parallel and
resumable after a kill."""

from __future__ import annotations

import time

from testbed import datasets, generation
from testbed.cli import CommandError, arguments
from testbed.policies import POLICIES
from viz.recording import record_dataset


def add_parsers(commands) -> None:
    sub = commands.add_parser(
        "generate", help="record rollouts into a Minari dataset (parallel, resumable)",
        epilog="example: testbed generate testbed/MountainCar-v1 --episodes 100 "
               "--policy switching --seed 0 --workers 2 --out data/mc")
    sub.add_argument("env_id")
    sub.add_argument("--episodes", type=arguments.positive, required=True)
    sub.add_argument("--max-steps", type=arguments.positive,
                     help="episode limit (default: the id's own)")
    sub.add_argument("--policy", choices=POLICIES, default="switching")
    sub.add_argument("--noise", type=float, default=0.0,
                     help="probability of replacing the policy's action by a random one")
    sub.add_argument("--noise-hold", type=arguments.positive, default=1, metavar="STEPS",
                     help="hold each such random action for STEPS steps: excursions the "
                          "policy recovers from (default 1)")
    sub.add_argument("--seed", type=arguments.count, default=0)
    sub.add_argument("--workers", type=arguments.positive,
                     help="local worker processes (default 1; not with --ray)")
    sub.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS",
                     help="run the episodes on Ray: a cluster address, or a new local instance "
                          "when no address is given (episodes return to this process, which "
                          "writes them)")
    sub.add_argument("--out", required=True, help="dataset folder")
    mode = sub.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="finish an interrupted run")
    mode.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    sub.add_argument("--obs-mode", help="observation mode, e.g. pixels or state")
    sub.add_argument("--env-kwarg", action="append", metavar="KEY=VALUE",
                     help="extra keyword for gymnasium.make, the value read as JSON where it "
                          "parses (image_size=96, layout='{\"aisles\": [3, 3]}'; repeatable)")
    sub.add_argument("--jpeg", action="store_true",
                     help="store images JPEG-encoded (lossy, quality 75) instead of raw")
    sub.add_argument("--rrd", type=arguments.rrd_path,
                     help="also write the dataset's episodes as a Rerun recording here")
    sub.set_defaults(run=run)


def run(args) -> None:
    arguments.check_env_id(args.env_id)
    workers = arguments.local_workers(args)
    kwargs = arguments.env_kwargs(args.env_kwarg)
    if args.obs_mode:
        kwargs["obs_mode"] = args.obs_mode
    request = datasets.GenerationRequest(args.env_id, args.episodes, args.policy, args.seed,
                                         args.max_steps, args.noise, kwargs, args.jpeg,
                                         args.noise_hold)
    bar = arguments.progress_bar(args.episodes, "episodes")
    started, frames = time.perf_counter(), 0

    def progress(episode, published) -> None:
        nonlocal frames
        frames += episode.steps + 1
        bar.update(1)
        bar.set_postfix(frames_per_s=f"{frames / (time.perf_counter() - started):.0f}",
                        published=published)

    try:
        summary = generation.generate(args.out, request, workers=workers, resume=args.resume,
                                      overwrite=args.overwrite, ray_address=args.ray,
                                      progress=progress)
    except datasets.DatasetError as error:
        raise CommandError(str(error)) from error
    finally:
        bar.close()
    print(f"{summary['episodes']} episodes, {summary['steps']} steps in {args.out} "
          f"({summary['frames_per_second']:.0f} frames/s over {summary['new_frames']} new frames)")
    if args.rrd:
        logged = record_dataset(args.out, args.rrd)
        print(f"wrote the Rerun recording {args.rrd} ({logged['episodes']} episodes, "
              f"{logged['frames']} frames)")
