"""The ``testbed`` command line: the one composition root of the project.

Heavy imports (tasks, training, viz, torch) happen inside the command that needs
them, so ``testbed list`` starts fast.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

EXAMPLES = """examples:
  testbed list
  testbed info
  testbed render testbed/MountainCar-v0 --policy expert --steps 200 --out car.gif
  testbed bench --json
  testbed demo --out runs/demo
"""


class CommandError(Exception):
    """A user error: printed as one line, exit status 2."""


def _registered_ids() -> dict[str, str]:
    import tasks

    return tasks.DESCRIPTIONS


def _check_env_id(env_id: str) -> str:
    ids = _registered_ids()
    if env_id not in ids:
        raise CommandError(f"unknown environment id {env_id!r}; known ids: {', '.join(ids)}")
    return env_id


def _size(text: str) -> tuple[int, int]:
    """``64`` or ``240x320`` (height x width)."""
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2 or not all(8 <= p <= 4096 for p in parts):
        raise argparse.ArgumentTypeError(f"size must be N or HxW with 8..4096 pixels, got {text!r}")
    return parts[0], parts[1]


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def cmd_list(args) -> None:
    ids = _registered_ids()
    width = max(map(len, ids))
    for env_id, description in ids.items():
        print(f"{env_id:<{width}}  {description}")
    if args.verbose:
        cmd_info(args)


def cmd_info(args) -> None:
    import mujoco

    import testbed
    from testbed import gl, rendering

    choice = gl.configure()
    print(f"aif-testbed {testbed.__version__}, mujoco {mujoco.__version__}")
    print(f"MUJOCO_GL={choice.backend} ({'set by user' if choice.user_set else 'chosen'})")
    for name, reason in choice.failures.items():
        print(f"  {name} unavailable: {reason}")
    if choice.usable:
        info = rendering.probe_gl_info()
        print(f"GL vendor:   {info.vendor}\nGL renderer: {info.renderer}"
              f"{'  (software rendering)' if info.software else ''}\nGL version:  {info.version}")
    else:
        print(f"rendering unavailable; install: {gl.install_hint()}")


def cmd_render(args) -> None:
    from testbed.rollouts import record_episode
    from viz.video import check_video_path, write_video

    env_id = _check_env_id(args.env_id)
    try:
        out = check_video_path(args.out)
    except ValueError as error:
        raise CommandError(str(error)) from error
    episode = record_episode(env_id, args.policy, args.steps, seed=args.seed,
                             render_size=args.size, render_quality=args.quality)
    write_video(episode.frames, out, episode.fps)
    outcome = "reached the goal" if episode.final_info.get("success") else "did not reach the goal"
    print(f"{env_id}, {args.policy} policy: {episode.steps} steps, "
          f"return {episode.total_reward:.1f}, {outcome}")
    print(f"wrote {out.resolve()}")


def cmd_bench(args) -> None:
    import tasks  # noqa: F401  (registers the ids)
    from testbed import bench

    env_ids = [_check_env_id(e) for e in (args.env or ["testbed/MountainCar-v0"])]
    rows = bench.run(env_ids, steps=args.steps, repeats=args.repeats,
                     memory_resets=args.memory_resets)
    print(bench.format_json(rows) if args.json else bench.format_table(rows))


def cmd_demo(args) -> None:
    """The main job; later issues grow it into generate, train, plan and act."""
    import tasks  # noqa: F401  (registers the ids)
    from testbed.rollouts import record_episode
    from viz.video import write_video

    out = pathlib.Path(args.out)
    episode = record_episode("testbed/MountainCar-v0", "expert", 200, seed=args.seed,
                             render_size=(240, 320), render_quality="high")
    video = write_video(episode.frames, out / "mountain_car_expert.mp4", episode.fps)
    write_video(episode.frames[::2], out / "mountain_car_expert.gif", episode.fps / 2)
    print(f"mountain car, scripted demonstrator: {episode.steps} steps, "
          f"{'reached the flag' if episode.final_info['success'] else 'did not reach the flag'}")
    print(f"wrote {video.resolve()}")
    print(f"wrote {(out / 'mountain_car_expert.gif').resolve()}")


def build_parser() -> argparse.ArgumentParser:
    from testbed.gl import QUALITIES
    from testbed.policies import POLICIES

    parser = argparse.ArgumentParser(
        prog="testbed", description="MuJoCo tasks for active inference, rendered off-screen.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sub = commands.add_parser("list", help="registered environment ids")
    sub.add_argument("--verbose", "-v", action="store_true", help="also print the GL backend")
    sub.set_defaults(run=cmd_list)

    sub = commands.add_parser("info", help="GL backend, vendor and renderer")
    sub.set_defaults(run=cmd_info)

    sub = commands.add_parser("render", help="render one episode to a GIF or MP4",
                              epilog="example: testbed render testbed/MountainCar-v0 "
                                     "--policy expert --steps 200 --out car.mp4")
    sub.add_argument("env_id")
    sub.add_argument("--policy", choices=POLICIES, default="expert")
    sub.add_argument("--steps", type=_positive, default=200)
    sub.add_argument("--out", required=True, help="FILE.gif or FILE.mp4")
    sub.add_argument("--seed", type=int, default=0)
    sub.add_argument("--size", type=_size, default=(240, 320), help="HxW of the video frames")
    sub.add_argument("--quality", choices=QUALITIES, default="high",
                     help="'high' adds shadows and multisampling (default), 'fast' is the "
                          "observation setting")
    sub.set_defaults(run=cmd_render)

    sub = commands.add_parser("bench", help="steps/s and frames/s on one core",
                              epilog="example: testbed bench --repeats 5 --json")
    sub.add_argument("--env", action="append", help="environment id (repeatable)")
    sub.add_argument("--steps", type=_positive, default=2000, help="steps per repeat")
    sub.add_argument("--repeats", type=_positive, default=5)
    sub.add_argument("--memory-resets", type=int, default=10_000,
                     help="resets (each with a render) for the memory row; 0 skips it")
    sub.add_argument("--json", action="store_true", help="one JSON object per row")
    sub.set_defaults(run=cmd_bench)

    sub = commands.add_parser("demo", help="the main job: an expert mountain-car episode on video")
    sub.add_argument("--out", default="runs/demo", help="output folder")
    sub.add_argument("--seed", type=int, default=0)
    sub.set_defaults(run=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.run(args)
    except CommandError as error:
        print(f"testbed {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
