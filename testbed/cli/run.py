"""``testbed run``: act by active inference with a trained model, through the one episode
driver, and summarise what it did (with per-episode action digests a replay can check).

The planner's flags are generated from :class:`training.planner.PlannerConfig`'s fields.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import pathlib

import gymnasium as gym
import numpy as np
import torch

from testbed import atomic
from testbed.cli import CommandError, arguments, config_flags
from testbed.episodes import ActionFingerprint, record_demonstration, run_episode
from training import agent as agents
from training import plan_report
from training import planner as planning
from training.devices import check_precision, describe_device
from training.runs import RunFolderError, read_run
from training.trainer import CheckpointError, load_model
from viz.plots import policy_bars
from viz.recording import RunRecorder, camera_view
from viz.video import check_video_path, strip, write_video


def add_parsers(commands) -> None:
    sub = commands.add_parser(
        "run", help="act by active inference with a trained model",
        epilog="example: testbed run testbed/MountainCar-v1 --model runs/mc --from-expert "
               "--episodes 100 --explain")
    sub.add_argument("env_id")
    sub.add_argument("--model", required=True, help="run folder of testbed train")
    sub.add_argument("--checkpoint", metavar="FILE",
                     help="act with this snapshot of the run (RUN/snapshots/step-N.pt) instead "
                          "of RUN/checkpoint.pt; its preference and summary are named after it")
    source = sub.add_mutually_exclusive_group()
    source.add_argument("--preference", help="a preference JSON file")
    source.add_argument("--from-expert", action="store_true",
                        help="build the preference from a demonstration (the default)")
    sub.add_argument("--risk-metric", choices=("latent", "whitened"), default=None,
                     help="measure the risk in the raw latent (the paper's) or in the latent "
                          "whitened over the run's training data (stored with the preference); "
                          "default: latent, or with --preference FILE the file's own")
    sub.add_argument("--preference-kind", choices=("end", "first", "spread"), default="end",
                     help="posterior at the demonstration's end (mountain car), first frame "
                          "(racing), or its spread (warehouse)")
    sub.add_argument("--episodes", type=arguments.positive, default=10)
    config_flags.add_flags(sub, planning.PlannerConfig, prefix="planner")
    sub.add_argument("--first-belief", choices=("filter", "bayes"), default="filter",
                     help="the belief after o_0: the filter's q(s_0 | o_0) (the paper's) or "
                          "Bayes' rule on o_0 with the training episodes' initial states as "
                          "the prior (it keeps what o_0 leaves open, e.g. the start velocity)")
    sub.add_argument("--seed", type=arguments.count, default=0,
                     help="episode i resets with SEED + i, the demonstration with SEED + 10000")
    sub.add_argument("--agent-seed", type=arguments.count, metavar="SEED",
                     help="seeds the agent's own draws (default: --seed); a sample-efficiency "
                          "cell's replay passes the cell's seed, and so acts as the cell did")
    sub.add_argument("--explain", action="store_true",
                     help="print every policy's risk, ambiguity and G at the first decision")
    sub.add_argument("--explain-at", type=arguments.step_list, metavar="STEPS",
                     help="the same table at these steps of episode 0, e.g. 0,40,120")
    sub.add_argument("--out", metavar="DIR",
                     help="folder for the preference, decision plots and run summary "
                          "(default: the model's folder)")
    sub.add_argument("--summary", help="summary JSON (default OUT/run-summary.json)")
    sub.add_argument("--max-steps", type=arguments.positive,
                     help="episode limit (default: the id's own)")
    sub.add_argument("--reset-option", action="append", metavar="KEY=VALUE",
                     help="passed to env.reset(options=...), e.g. position=-0.5 (repeatable)")
    sub.add_argument("--video", help="FILE.mp4 or FILE.gif of episode 0")
    sub.add_argument("--strip", help="FILE.gif or .mp4 of real | reconstructed | imagined "
                                     "(pixel models; all episodes)")
    rerun = sub.add_mutually_exclusive_group()
    rerun.add_argument("--rrd", type=arguments.rrd_path,
                       help="write a Rerun recording here (headless)")
    rerun.add_argument("--spawn", action="store_true", help="stream to a new Rerun viewer")
    rerun.add_argument("--connect",
                       help="stream to a running viewer (rerun+http://HOST:PORT/proxy)")
    sub.add_argument("--plan-every", type=arguments.positive, default=10,
                     help="log the plan panels every this many decisions")
    sub.add_argument("--device", type=arguments.device_name, default="auto",
                     help="where the agent filters and plans: auto (a GPU when torch sees "
                          "one, else the CPU), cpu, cuda or cuda:N; the same seed draws the "
                          "same noise on either, but floating point differs, so replay a "
                          "cell on the device it ran on")
    sub.set_defaults(run=run)


def planner_config(args, device) -> planning.PlannerConfig:
    """The planner's defaults with the flags the user gave, checked (a precision included:
    bf16 on a CPU without bfloat16 kernels is refused here, before any work)."""
    config = planning.PlannerConfig(**config_flags.given(args, planning.PlannerConfig,
                                                          prefix="planner"))
    try:
        config.validate()
        check_precision(config.precision, device)
    except ValueError as error:
        raise CommandError(str(error)) from error
    return config


def run(args) -> dict:
    env_id = arguments.check_env_id(args.env_id)
    device = arguments.device(args.device)
    config = planner_config(args, device)
    try:
        trained = read_run(args.model)
        env_kwargs = trained.env_kwargs()
    except RunFolderError as error:
        raise CommandError(str(error)) from error
    checkpoint = pathlib.Path(args.checkpoint) if args.checkpoint else pathlib.Path(args.model)
    if args.checkpoint and not checkpoint.is_file():
        raise CommandError(f"--checkpoint {checkpoint} is not a file; snapshots of the run are "
                           f"{pathlib.Path(args.model) / 'snapshots'}/step-N.pt "
                           "(testbed train --snapshot-every)")
    # what a snapshot's agent writes is named after it, beside the final model's own files
    suffix = f"-{checkpoint.stem}" if args.checkpoint else ""
    out_dir = pathlib.Path(args.out or args.model)
    if out_dir.exists() and not out_dir.is_dir():
        raise CommandError(f"--out {out_dir} is a file; name a folder for the preference, "
                           "plots and run summary")
    reset_options = arguments.env_kwargs(args.reset_option, "--reset-option") or None
    _check_outputs(args)
    if not args.preference:
        _check_replaceable_preference(out_dir / f"preference{suffix}.json")
    if args.video:
        env_kwargs.update(render_mode="rgb_array", render_size=(240, 320))
    if args.max_steps:
        env_kwargs["max_episode_steps"] = args.max_steps
    env = gym.make(env_id, **env_kwargs)
    if reset_options and hasattr(env.unwrapped, "check_reset_options"):
        try:  # refused now, not at the first episode after the demonstration
            env.unwrapped.check_reset_options(reset_options)
        except ValueError as error:
            raise CommandError(f"--reset-option: {error}") from error
    torch.manual_seed(args.seed)
    try:
        model = load_model(checkpoint, env.observation_space, env.action_space)
    except CheckpointError as error:
        raise CommandError(str(error)) from error
    if args.strip and not model.is_image:
        raise CommandError("--strip shows real | reconstructed | imagined frames, which needs a "
                           "model of pixel observations; this one reads vectors")
    if args.strip and env.spec.max_episode_steps:  # every episode's frames are held until the end
        frame = np.zeros((*env.observation_space.shape[:2], 3), np.uint8)
        arguments.check_video_fits(args.episodes * (env.spec.max_episode_steps + 1),
                                   strip(frame, frame, frame).shape[:2], what="--strip",
                                   lower="--episodes")
    weights_sha256 = _sha256(checkpoint if checkpoint.is_file() else checkpoint / "checkpoint.pt")
    if trained.env_id is not None and trained.env_id != env_id:
        print(f"note: the model was trained on {trained.env_id}; acting in {env_id}")
    if args.first_belief == "bayes" and model.is_image:
        raise CommandError("--first-belief bayes decodes every candidate state along every "
                           "training episode, which is for vector observations; this model "
                           "reads pixels: use --first-belief filter")
    try:
        first_belief_data = (trained.training_data("--first-belief bayes")
                             if args.first_belief == "bayes" else None)
        preference, metric = _preference(args, model, trained, env_id, env_kwargs, out_dir,
                                         suffix, weights_sha256)
    except RunFolderError as error:
        raise CommandError(str(error)) from error
    initial_states = None
    if first_belief_data is not None:
        try:
            initial_states = agents.initial_states_from_dataset(model, first_belief_data)
        except ValueError as error:
            raise CommandError(str(error)) from error
        print(f"first belief: Bayes' rule on o_0 over the {len(initial_states)} initial states "
              f"of {first_belief_data}")
    agent_seed = args.seed if args.agent_seed is None else args.agent_seed
    agent = agents.ActiveInferenceAgent(model, preference, env.action_space, config,
                                        seed=agent_seed, metric=metric,
                                        initial_states=initial_states, device=device)
    labels = getattr(env.unwrapped, "action_labels", None)
    if labels is None or len(labels) != len(agent.env_actions):
        labels = [str(a) if np.ndim(a) == 0 else str(np.asarray(a).tolist())
                  for a in agent.env_actions]
    labels = list(labels)
    recorder = _recorder(args, model, labels)
    if recorder is not None:
        recorder.log_preference(preference)
    results, taken = _act(args, env, agent, config, labels, recorder, out_dir, suffix,
                          reset_options)
    summary = {"env_id": env_id, "model_env_id": trained.env_id, "episodes": args.episodes,
               "success_rate": float(np.mean([r["success"] for r in results])),
               "mean_return": float(np.mean([r["return"] for r in results])),
               "mean_steps": float(np.mean([r["steps"] for r in results])),
               "planner": dataclasses.asdict(config),
               "risk_metric": "latent" if metric is None else "whitened",
               "first_belief": args.first_belief, "seed": args.seed, "agent_seed": agent_seed,
               "device": describe_device(device), "actions_sha256": taken.hexdigest(),
               "results": results}
    out = pathlib.Path(args.summary or out_dir / f"run-summary{suffix}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(out, json.dumps(summary, indent=1))
    print(f"success rate {summary['success_rate']:.2f}, mean return {summary['mean_return']:.1f}, "
          f"mean steps {summary['mean_steps']:.1f} over {args.episodes} episodes; wrote {out}")
    if args.video:
        print(f"wrote {pathlib.Path(args.video).resolve()} (episode 0)")
    if recorder is not None:  # after the summary, so that a failed write loses no results
        recorder.close()
        if args.rrd or args.spawn or args.connect:
            print(f"wrote the Rerun recording {args.rrd}" if args.rrd else "streamed to Rerun")
        if args.strip:
            write_video(recorder.strips, args.strip, env.metadata["render_fps"])
            print(f"wrote {pathlib.Path(args.strip).resolve()} (real | reconstructed | imagined)")
    return summary


def _preference(args, model, trained, env_id: str, env_kwargs: dict, out_dir: pathlib.Path,
                suffix: str, weights_sha256: str):
    """The preferred-state Gaussian and the risk metric: read from ``--preference``, or built
    from a demonstration of the task's scripted expert (and saved for the next run)."""
    if args.preference:
        try:
            preference = agents.load_preference(args.preference, model.state_dim,
                                                weights_sha256)
            metric = agents.load_risk_metric(args.preference, model.risk_size)
        except ValueError as error:
            raise CommandError(str(error)) from error
        if args.risk_metric == "whitened" and metric is None:
            raise CommandError(f"{args.preference} holds no risk metric; build one with "
                               "--from-expert --risk-metric whitened")
        if args.risk_metric == "latent":  # asked for, over the metric the file holds
            metric = None
        return preference, metric
    metric = None
    if args.risk_metric == "whitened":
        data = trained.training_data("--risk-metric whitened")
        metric = agents.whitening_from_dataset(model, data)
        print(f"risk measured in the latent whitened over {data}")
    # the demonstration runs to the id's own limit, whatever --max-steps says of the agent
    demonstration_kwargs = {k: v for k, v in env_kwargs.items()
                            if k not in ("max_episode_steps", "render_mode", "render_size")}
    with contextlib.closing(gym.make(env_id, **demonstration_kwargs)) as demonstrator_env:
        observations, actions, info = record_demonstration(demonstrator_env,
                                                           seed=args.seed + 10_000)
    if args.preference_kind == "end" and not info.get("success", info["terminated"]):
        raise CommandError("the demonstration did not reach the goal, so its end is no "
                           "preference; pass --preference or --preference-kind first|spread")
    preference = agents.preference_from_demonstration(
        model, observations, actions, kind=args.preference_kind)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"preference{suffix}.json"
    agents.save_preference(path, preference, metric, env_id=env_id, model_sha256=weights_sha256,
                           kind=args.preference_kind, demonstration_steps=len(actions))
    print(f"preference from a {len(actions)}-step demonstration: {path}")
    return preference, metric


def _act(args, env, agent, config, labels, recorder, out_dir: pathlib.Path, suffix: str,
         reset_options) -> tuple[list[dict], ActionFingerprint]:
    """``--episodes`` episodes through the driver; the callbacks fingerprint the actions,
    log to Rerun, explain chosen decisions and film episode 0."""
    explain_steps = set(args.explain_at or ((0,) if args.explain else ()))
    bar = arguments.progress_bar(args.episodes, "episodes")
    results, taken = [], ActionFingerprint()
    for episode in range(args.episodes):
        own = ActionFingerprint()
        frames = [] if args.video and episode == 0 else None

        def begin(observation, info, episode=episode, frames=frames):
            agent.reset()
            if recorder is not None:
                recorder.begin_episode(episode)
            if frames is not None:
                frames.append(env.render())

        def chosen(step, observation, action, episode=episode, own=own):
            taken.add(action)
            own.add(action)
            if recorder is not None:
                recorder.log_step(observation, agent)
                physics = env.unwrapped.physics
                recorder.log_scene(physics.model, physics.data, **camera_view(env, observation))
            if episode == 0 and step in explain_steps:
                bar.clear()
                _explain(agent, config, labels, step, observation, out_dir, suffix)

        def filmed(transition, frames=frames):
            if frames is not None:
                frames.append(env.render())

        outcome = run_episode(env, agent.act, seed=args.seed + episode, options=reset_options,
                              on_reset=begin, before_step=chosen, on_step=filmed)
        if frames is not None:
            write_video(frames, args.video, env.metadata["render_fps"])
        results.append({"episode": episode, "return": outcome.total_reward,
                        "steps": outcome.steps, "success": outcome.success,
                        "final_info": outcome.scalar_info(), "actions_sha256": own.hexdigest()})
        bar.update(1)
        bar.set_postfix(success=f"{np.mean([r['success'] for r in results]):.2f}")
    bar.close()
    return results, taken


def _explain(agent, config, labels, step: int, observation, out_dir: pathlib.Path,
             suffix: str) -> None:
    """Every policy's risk, ambiguity and G at this decision, printed and drawn."""
    name = "first decision" if step == 0 else f"decision at step {step}"
    seen = ("" if np.ndim(observation) > 1 else
            f", observation {np.round(np.asarray(observation, float), 3)}")
    settings = f"K={config.horizon}, D={config.depth}, N={config.samples}, rho={config.rho}"
    print(f"{name} ({settings}){seen}:")
    if step == 0 and agent.effective_starts is not None:
        print(f"first belief: {config.samples} draws from the initial states, effectively "
              f"{agent.effective_starts:.1f} of them")
    print(plan_report.explain(agent.last_plan, labels))
    stem = "first-decision" if step == 0 else f"decision-step{step}"
    bars = policy_bars(agent.last_plan, labels, out_dir / f"{stem}-rho{config.rho:g}{suffix}.png",
                       f"{name}, K={config.horizon} D={config.depth} N={config.samples} "
                       f"rho={config.rho:g}")
    print(f"wrote {bars}")


def _check_outputs(args) -> None:
    """Refuse bad output paths of ``testbed run`` before the episodes, not after them."""
    for flag, path in (("--video", args.video), ("--strip", args.strip)):
        if path:
            try:
                check_video_path(path)
            except ValueError as error:
                raise CommandError(f"{flag}: {error}") from error
    if args.summary:
        try:
            atomic.check_writable_file(args.summary)
        except ValueError as error:
            raise CommandError(f"--summary: {error}") from error


def _check_replaceable_preference(path: pathlib.Path) -> None:
    """``--from-expert`` replaces only a preference it wrote (those record the checkpoint's
    sha256): not the one an experiment kept with its model, nor one written by hand."""
    if not path.exists():
        return
    try:
        own = "model_sha256" in json.loads(path.read_text())
    except (OSError, ValueError, TypeError):
        own = False
    if not own:
        raise CommandError(
            f"{path} holds a preference testbed run did not build (an experiment's kept "
            f"preference, or one written by hand), which --from-expert would replace; act with "
            f"it: --preference {path}, or build a new one elsewhere: --out DIR")


def _sha256(path: pathlib.Path) -> str:
    with open(path, "rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()


def _recorder(args, model, labels):
    """A logger for ``--rrd``, ``--spawn``, ``--connect`` or ``--strip``; None without them."""
    if not (args.rrd or args.spawn or args.connect or args.strip):
        return None
    try:
        return RunRecorder(model, labels, path=args.rrd, spawn=args.spawn, connect=args.connect,
                           plan_every=args.plan_every, keep_strips=bool(args.strip),
                           application=f"aif-testbed run {args.env_id.replace('/', '-')}")
    except ValueError as error:
        raise CommandError(str(error)) from error
