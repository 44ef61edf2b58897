"""``testbed render``: one episode of a policy, filmed to a GIF or MP4."""

from __future__ import annotations

from testbed.cli import CommandError, arguments
from testbed.gl import QUALITIES
from testbed.policies import POLICIES
from testbed.rollouts import record_episode
from viz.video import check_video_path, write_video


def add_parsers(commands) -> None:
    sub = commands.add_parser("render", help="render one episode to a GIF or MP4",
                              epilog="example: testbed render testbed/MountainCar-v1 "
                                     "--policy expert --steps 200 --out car.mp4")
    sub.add_argument("env_id")
    sub.add_argument("--policy", choices=POLICIES, default="expert")
    sub.add_argument("--steps", type=arguments.positive, default=200)
    sub.add_argument("--out", required=True, help="FILE.gif or FILE.mp4")
    sub.add_argument("--seed", type=arguments.count, default=0)
    sub.add_argument("--size", type=arguments.size, default=(240, 320),
                     help="HxW of the video frames")
    sub.add_argument("--quality", choices=QUALITIES, default="high",
                     help="'high' adds shadows and multisampling (default), 'fast' is the "
                          "observation setting")
    sub.set_defaults(run=run)


def run(args) -> None:
    env_id = arguments.check_env_id(args.env_id)
    try:
        out = check_video_path(args.out)
    except ValueError as error:
        raise CommandError(str(error)) from error
    arguments.check_video_fits(args.steps + 1, args.size)
    episode = record_episode(env_id, args.policy, args.steps, seed=args.seed,
                             render_size=args.size, render_quality=args.quality)
    write_video(episode.frames, out, episode.fps)
    outcome = "reached the goal" if episode.final_info.get("success") else "did not reach the goal"
    print(f"{env_id}, {args.policy} policy: {episode.steps} steps, "
          f"return {episode.total_reward:.1f}, {outcome}")
    print(f"wrote {out.resolve()}")
