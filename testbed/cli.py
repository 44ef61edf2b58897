"""The ``testbed`` command line: the one composition root of the project.

Heavy imports (tasks, training, viz, torch) happen inside the command that needs
them, so ``testbed list`` starts fast.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

from testbed import atomic

EXAMPLES = """examples:
  testbed list
  testbed info
  testbed render testbed/MountainCar-v1 --policy expert --steps 200 --out car.gif
  testbed bench --json
  testbed generate testbed/MountainCar-v1 --episodes 100 --policy switching --seed 0 \\
      --workers 2 --out data/mc-switching
  testbed dataset info data/mc-switching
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


def _rrd_path(value: str) -> str:
    if not value.endswith(".rrd"):
        raise argparse.ArgumentTypeError(f"a Rerun recording file must end in .rrd, got {value!r}")
    try:  # checked before the work whose recording it is
        atomic.check_writable_file(value)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from error
    return value


def _device_name(text: str) -> str:
    from training.devices import check_device_name

    try:
        return check_device_name(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from error


def _device(name: str):
    """The torch device ``--device`` names, or a CommandError before any work if torch
    does not see it."""
    from training.devices import resolve_device

    try:
        return resolve_device(name)
    except ValueError as error:
        raise CommandError(f"--{error}") from error


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _count(text: str) -> int:
    """An integer >= 0 (0 usually switches the feature off)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def _finite(low: float, *, above: bool):
    """A parser of finite floats > ``low`` (``above``) or >= ``low``; nan and inf refused."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or (value <= low if above else value < low):
            raise argparse.ArgumentTypeError(
                f"expected a finite number {'>' if above else '>='} {low:g}, got {text!r}")
        return value

    return parse


_positive_float = _finite(0, above=True)  # minutes, frames per second
_weight = _finite(0, above=False)  # weights and bounds where 0 means off


def _counts_from_zero(what: str, example: str):
    """A parser of ``0,40,120`` -> (0, 40, 120), sorted and unique, for ``what``."""

    def parse(text: str) -> tuple[int, ...]:
        try:
            values = tuple(sorted({int(part) for part in text.split(",")}))
        except ValueError:
            values = ()
        if not values or values[0] < 0:
            raise argparse.ArgumentTypeError(
                f"expected {what} >= 0 separated by commas, such as {example}; got {text!r}")
        return values

    return parse


_step_list = _counts_from_zero("step numbers", "0,40,120")  # of episode 0, for --explain-at
_seed_list = _counts_from_zero("seeds", "2,3")  # of an experiment's grid, for --only-seeds


def _horizon_list(text: str) -> tuple[int, ...]:
    """``1,10,90`` -> (1, 10, 90): the open-loop horizons of ``evaluate-model``."""
    try:
        steps = _step_list(text)
    except argparse.ArgumentTypeError:
        steps = (0,)
    if steps[0] < 1:
        raise argparse.ArgumentTypeError(
            f"expected horizons >= 1 separated by commas, such as 1,10,30,90; got {text!r}")
    return steps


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
    _check_video_fits(args.steps + 1, args.size)
    episode = record_episode(env_id, args.policy, args.steps, seed=args.seed,
                             render_size=args.size, render_quality=args.quality)
    write_video(episode.frames, out, episode.fps)
    outcome = "reached the goal" if episode.final_info.get("success") else "did not reach the goal"
    print(f"{env_id}, {args.policy} policy: {episode.steps} steps, "
          f"return {episode.total_reward:.1f}, {outcome}")
    print(f"wrote {out.resolve()}")


def _check_video_fits(frames: int, size: tuple[int, int], what: str = "the video",
                      lower: str = "--steps or --size") -> None:
    """Refuse, before the rollout, a video whose frames would not fit in memory: they are
    kept, then stacked once more for the encoder."""
    import psutil

    needed = 2 * frames * size[0] * size[1] * 3
    available = psutil.virtual_memory().available
    if needed > available:
        raise CommandError(f"{what}: up to {frames} frames of {size[0]}x{size[1]} need about "
                           f"{needed / 2**30:.1f} GiB to encode and {available / 2**30:.1f} GiB "
                           f"is free; lower {lower}")


def cmd_bench(args) -> None:
    import tasks  # noqa: F401  (registers the ids)
    from testbed import bench

    env_ids = [_check_env_id(e) for e in (args.env or ["testbed/MountainCar-v1"])]
    rows = bench.run(env_ids, steps=args.steps, repeats=args.repeats,
                     memory_resets=args.memory_resets, dataset_episodes=args.dataset_episodes,
                     training=args.training, planner=args.planner, recording=args.recording)
    print(bench.format_json(rows) if args.json else bench.format_table(rows))


def _env_kwargs(pairs: list[str] | None, flag: str = "--env-kwarg") -> dict:
    """``key=value`` pairs, values parsed as JSON when they can be (``image_size=96``)."""
    kwargs = {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise CommandError(f"{flag} expects key=value, got {pair!r}")
        try:
            kwargs[key] = json.loads(value)
        except json.JSONDecodeError:
            kwargs[key] = value
    return kwargs


def _local_workers(args) -> int:
    """``--workers``, refused beside ``--ray`` (where the cluster, not a count, decides)."""
    if args.ray is not None and args.workers is not None:
        raise CommandError("--workers counts local processes and --ray runs the jobs on a Ray "
                           "cluster instead; give one of them")
    return args.workers or 1


def cmd_generate(args) -> None:
    import tasks  # noqa: F401  (registers the ids)
    from testbed import datasets

    _check_env_id(args.env_id)
    workers = _local_workers(args)
    kwargs = _env_kwargs(args.env_kwarg)
    if args.obs_mode:
        kwargs["obs_mode"] = args.obs_mode
    request = datasets.GenerationRequest(args.env_id, args.episodes, args.policy, args.seed,
                                         args.max_steps, args.noise, kwargs, args.jpeg)
    bar = _progress_bar(args.episodes, "episodes")
    started, frames = time.perf_counter(), 0

    def progress(episode, published) -> None:
        nonlocal frames
        frames += episode.steps + 1
        bar.update(1)
        bar.set_postfix(frames_per_s=f"{frames / (time.perf_counter() - started):.0f}",
                        published=published)

    try:
        summary = datasets.generate(args.out, request, workers=workers, resume=args.resume,
                                    overwrite=args.overwrite, ray_address=args.ray,
                                    progress=progress)
    except datasets.DatasetError as error:
        raise CommandError(str(error)) from error
    finally:
        bar.close()
    print(f"{summary['episodes']} episodes, {summary['steps']} steps in {args.out} "
          f"({summary['frames_per_second']:.0f} frames/s over {summary['new_frames']} new frames)")
    if args.rrd:
        from viz.recording import record_dataset

        logged = record_dataset(args.out, args.rrd)
        print(f"wrote the Rerun recording {args.rrd} ({logged['episodes']} episodes, "
              f"{logged['frames']} frames)")


def _progress_bar(total: int, unit: str):
    from tqdm import tqdm

    return tqdm(total=total, unit=unit.rstrip("s"), dynamic_ncols=True,
                disable=None)  # disabled when stderr is not a terminal


def cmd_dataset_info(args) -> None:
    from testbed import datasets

    try:
        summary = datasets.summarize(args.directory)
    except datasets.DatasetError as error:
        raise CommandError(str(error)) from error
    if args.json:
        print(json.dumps(summary))
        return
    for key, value in summary.items():
        print(f"{key:<13} {value:.3f}" if isinstance(value, float) else f"{key:<13} {value}")


def cmd_dataset_render(args) -> None:
    from testbed import datasets
    from viz.video import check_video_path, write_video

    try:
        out = check_video_path(args.out)
        dataset = datasets.open_dataset(args.directory)
    except (ValueError, datasets.DatasetError) as error:
        raise CommandError(str(error)) from error
    if not dataset.total_episodes:
        raise CommandError(f"{args.directory} holds no episodes to render (a generate stopped "
                           "in its first episode?); generate it again or --resume it")
    if not 0 <= args.episode < dataset.total_episodes:
        raise CommandError(f"--episode must be in [0, {dataset.total_episodes - 1}], "
                           f"got {args.episode}")
    episode = next(iter(dataset.iterate_episodes([args.episode])))
    frames = episode.observations
    if isinstance(frames, dict):  # rgbd: the colour picture beside the depth map
        frames = frames.get("pixels")
    if not (isinstance(frames, np.ndarray) and frames.ndim == 4 and frames.shape[-1] == 3):
        raise CommandError("this dataset has no image observations to render; generate it with "
                           "--obs-mode pixels (or rgbd)")
    write_video(list(frames), out, args.fps)
    print(f"wrote {out.resolve()} ({len(frames)} frames)")


def _dataset_env_id(directory) -> str | None:
    path = pathlib.Path(directory) / "metadata.json"
    if not path.is_file():
        raise CommandError(f"{directory} is not a dataset: no metadata.json "
                           "(make one with testbed generate)")
    try:
        return json.loads(path.read_text()).get("testbed", {}).get("request", {}).get("env_id")
    except json.JSONDecodeError as error:
        raise CommandError(f"{path} is corrupted: {error}") from error


def cmd_train(args) -> None:
    import tasks  # noqa: F401  (registers the ids)
    from training import trainer

    env_id = _check_env_id(args.env_id)
    device = _device(args.device)
    recorded = _dataset_env_id(args.data)
    if recorded is not None and recorded != env_id:
        raise CommandError(f"{args.data} was recorded from {recorded}, not {env_id}")
    from testbed import datasets

    try:
        space = datasets.open_dataset(args.data).observation_space
    except datasets.DatasetError as error:
        raise CommandError(str(error)) from error
    if (pathlib.Path(args.out) / trainer.CHECKPOINT).exists() and not args.resume:
        raise CommandError(f"{args.out} already holds a run; pass --resume to continue it or "
                           "choose another --out")  # before --rrd truncates a recording
    if args.resume and args.rrd and pathlib.Path(args.rrd).exists():
        raise CommandError(f"--rrd {args.rrd} exists (the recording of the run before it "
                           "stopped?); a resumed run records from its checkpoint's step on and "
                           "would replace it: give --rrd another name")
    try:
        model_config, train_config = trainer.preset(args.preset, space, env_id)
    except TypeError as error:
        raise CommandError(f"{args.data}: {error}") from error
    if args.steps:
        train_config.steps = args.steps
    if args.minutes:
        train_config.minutes = args.minutes
        if not args.steps:
            train_config.steps = 10**9
    train_config.seed = args.seed
    for name in ("learning_rate", "batch_size", "sequence_length"):
        if getattr(args, name) is not None:
            setattr(train_config, name, getattr(args, name))
    train_config.snapshot_every = args.snapshot_every
    train_config.absorbing = args.absorbing
    if args.lr_schedule == "cosine" and not args.steps:
        raise CommandError("--lr-schedule cosine anneals over --steps: give --steps "
                           "(a run stopped by --minutes alone would not decay)")
    train_config.lr_schedule = args.lr_schedule
    train_config.overshooting = args.overshooting
    train_config.overshooting_weight = args.overshooting_weight
    train_config.clip_grad_norm = args.clip_grad_norm
    if args.recurrent_size is not None:
        model_config.recurrent_size = args.recurrent_size
    recorder = None
    if args.rrd:
        from training.data import SequenceDataset
        from viz.recording import TrainRecorder

        sequences = SequenceDataset(args.data, train_config.sequence_length)
        if not len(sequences):
            raise CommandError(f"{args.data} holds no sequences of length "
                               f"{train_config.sequence_length}")  # the trainer's words
        recorder = TrainRecorder(args.rrd, sequences[0])
    finished = False
    try:
        result = trainer.train(args.data, args.out, model_config, train_config,
                               resume=args.resume, progress=True, logger=recorder,
                               device=device)
        finished = True
    except (trainer.CheckpointError, ValueError) as error:
        raise CommandError(str(error)) from error
    finally:
        if recorder is not None:
            recorder.close(finished)
    print(f"trained {result['step']} steps: loss {result.get('loss', float('nan')):.3f} "
          f"(KL {result.get('kl', float('nan')):.3f}, NLL {result.get('nll', float('nan')):.3f}); "
          f"run in {pathlib.Path(args.out).resolve()}")
    from viz.plots import training_curves

    metrics = pathlib.Path(args.out) / "metrics.jsonl"
    if metrics.is_file() and metrics.read_text().strip():
        print(f"wrote {training_curves(metrics, pathlib.Path(args.out) / 'training.png')}")


def cmd_evaluate_model(args) -> None:
    from training import evaluation, trainer

    try:
        result = evaluation.evaluate(args.run_dir, args.data, max_episodes=args.max_episodes,
                                     horizons=args.horizons)
    except (trainer.CheckpointError, ValueError) as error:
        raise CommandError(str(error)) from error
    print(json.dumps(result, indent=None if args.json else 1))


def _run_settings(run_dir) -> dict:
    """The run's config.json: its model, training, data and environment."""
    config = pathlib.Path(run_dir) / "config.json"
    if not config.is_file():
        raise CommandError(f"{run_dir} is not a training run (no config.json); "
                           "make one with testbed train")
    return json.loads(config.read_text())


def _run_env_kwargs(run_dir) -> dict:
    """The observation settings the model was trained with: from the run's config.json, or,
    for runs trained before it kept them, from its dataset's metadata."""
    settings = _run_settings(run_dir)
    if "env_kwargs" in settings.get("environment", {}):
        return dict(settings["environment"]["env_kwargs"])
    data = pathlib.Path(settings["data"])
    try:
        request = json.loads((data / "metadata.json").read_text())["testbed"]["request"]
    except (OSError, KeyError, json.JSONDecodeError) as error:
        raise CommandError(f"cannot read the training dataset {data} of {run_dir}: "
                           f"{error}") from error
    return dict(request.get("env_kwargs", {}))


def cmd_run(args) -> None:
    import gymnasium as gym
    import torch

    import tasks
    from testbed.rollouts import ActionFingerprint
    from training import agent as agents
    from training import planner as planning
    from training.devices import describe_device
    from training.trainer import CheckpointError, load_model

    env_id = _check_env_id(args.env_id)
    device = _device(args.device)
    config = planning.PlannerConfig(horizon=args.K, depth=args.D, samples=args.N, rho=args.rho,
                                    gamma=args.gamma, ambiguity=args.ambiguity,
                                    selection=args.selection)
    try:
        config.validate()
    except ValueError as error:
        raise CommandError(str(error)) from error
    env_kwargs = _run_env_kwargs(args.model)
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
    reset_options = _env_kwargs(args.reset_option, "--reset-option") or None
    _check_run_outputs(args)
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
    state_size = model.state_dim
    if args.strip and not model.is_image:
        raise CommandError("--strip shows real | reconstructed | imagined frames, which needs a "
                           "model of pixel observations; this one reads vectors")
    if args.strip and env.spec.max_episode_steps:  # every episode's frames are held until the end
        from viz.video import strip

        frame = np.zeros((*env.observation_space.shape[:2], 3), np.uint8)
        _check_video_fits(args.episodes * (env.spec.max_episode_steps + 1),
                          strip(frame, frame, frame).shape[:2], what="--strip",
                          lower="--episodes")
    weights_sha256 = _sha256(checkpoint if checkpoint.is_file() else checkpoint / "checkpoint.pt")
    trained_on = _run_env_id(args.model)
    if trained_on is not None and trained_on != env_id:
        print(f"note: the model was trained on {trained_on}; acting in {env_id}")
    if args.first_belief == "bayes":
        if model.is_image:
            raise CommandError("--first-belief bayes decodes every candidate state along every "
                               "training episode, which is for vector observations; this model "
                               "reads pixels: use --first-belief filter")
        first_belief_data = _training_data(args.model, "--first-belief bayes")
    metric = None
    if args.preference:
        try:
            preference = agents.load_preference(args.preference, state_size, weights_sha256)
            metric = agents.load_risk_metric(args.preference, model.risk_size)
        except ValueError as error:
            raise CommandError(str(error)) from error
        if args.risk_metric == "whitened" and metric is None:
            raise CommandError(f"{args.preference} holds no risk metric; build one with "
                               "--from-expert --risk-metric whitened")
        if args.risk_metric == "latent":  # asked for, over the metric the file holds
            metric = None
    else:
        if args.risk_metric == "whitened":
            metric = _whitening_for(model, args.model)
        # the demonstration runs to the id's own limit, whatever --max-steps says of the agent
        demonstration_kwargs = {k: v for k, v in env_kwargs.items()
                                if k not in ("max_episode_steps", "render_mode", "render_size")}
        with contextlib.closing(gym.make(env_id, **demonstration_kwargs)) as demonstrator_env:
            observations, actions, info = tasks.record_demonstration(
                demonstrator_env, seed=args.seed + 10_000)
        if args.preference_kind == "end" and not info.get("success", info["terminated"]):
            raise CommandError("the demonstration did not reach the goal, so its end is no "
                               "preference; pass --preference or --preference-kind first|spread")
        preference = agents.preference_from_demonstration(
            model, observations, actions, kind=args.preference_kind)
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / f"preference{suffix}.json"
        agents.save_preference(path, preference, metric, env_id=env_id,
                               model_sha256=weights_sha256,
                               kind=args.preference_kind, demonstration_steps=len(actions))
        print(f"preference from a {len(actions)}-step demonstration: {path}")
    initial_states = None
    if args.first_belief == "bayes":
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
        from viz.recording import camera_view

        recorder.log_preference(preference)
    explain_steps = set(args.explain_at or ((0,) if args.explain else ()))
    bar = _progress_bar(args.episodes, "episodes")
    results, taken = [], ActionFingerprint()
    for episode in range(args.episodes):
        observation, _ = env.reset(seed=args.seed + episode, options=reset_options)
        agent.reset()
        if recorder is not None:
            recorder.begin_episode(episode)
        total, steps = 0.0, 0
        frames = [env.render()] if args.video and episode == 0 else None
        while True:
            action = agent.act(observation)
            taken.add(action)
            if recorder is not None:
                recorder.log_step(observation, agent)
                physics = env.unwrapped.physics
                recorder.log_scene(physics.model, physics.data,
                                   **camera_view(env, observation))
            if episode == 0 and steps in explain_steps:
                bar.clear()
                name = "first decision" if steps == 0 else f"decision at step {steps}"
                seen = ("" if np.ndim(observation) > 1 else
                        f", observation {np.round(np.asarray(observation, float), 3)}")
                print(f"{name} (K={args.K}, D={args.D}, N={args.N}, rho={args.rho}){seen}:")
                if steps == 0 and agent.effective_starts is not None:
                    print(f"first belief: {args.N} draws from the initial states, effectively "
                          f"{agent.effective_starts:.1f} of them")
                print(planning.explain(agent.last_plan, labels))
                from viz.plots import policy_bars

                stem = "first-decision" if steps == 0 else f"decision-step{steps}"
                bars = policy_bars(agent.last_plan, labels,
                                   out_dir / f"{stem}-rho{args.rho:g}{suffix}.png",
                                   f"{name}, K={args.K} D={args.D} N={args.N} "
                                   f"rho={args.rho:g}")
                print(f"wrote {bars}")
            observation, reward, terminated, truncated, info = env.step(action)
            if frames is not None:
                frames.append(env.render())
            total += float(reward)
            steps += 1
            if terminated or truncated:
                break
        if frames is not None:
            from viz.video import write_video

            write_video(frames, args.video, env.metadata["render_fps"])
        results.append({"episode": episode, "return": total, "steps": steps,
                        "success": bool(info.get("success", terminated)),
                        "final_info": {key: float(value) for key, value in info.items()
                                       if np.ndim(value) == 0
                                       and np.asarray(value).dtype.kind in "biuf"}})
        bar.update(1)
        bar.set_postfix(success=f"{np.mean([r['success'] for r in results]):.2f}")
    bar.close()
    summary = {"env_id": env_id, "model_env_id": trained_on, "episodes": args.episodes,
               "success_rate": float(np.mean([r["success"] for r in results])),
               "mean_return": float(np.mean([r["return"] for r in results])),
               "mean_steps": float(np.mean([r["steps"] for r in results])),
               "planner": dataclasses_asdict(config),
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
            from viz.video import write_video

            write_video(recorder.strips, args.strip, env.metadata["render_fps"])
            print(f"wrote {pathlib.Path(args.strip).resolve()} (real | reconstructed | imagined)")
    return summary


def _check_run_outputs(args) -> None:
    """Refuse bad output paths of ``testbed run`` before the episodes, not after them."""
    from viz.video import check_video_path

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
    import hashlib

    with open(path, "rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()


def _run_env_id(run) -> str | None:
    """The env id the run's dataset was recorded from (its config.json), if it says."""
    return _run_settings(run).get("environment", {}).get("env_id")


def _training_data(run, option: str) -> str:
    """The dataset folder the run was trained on (``RUN/config.json`` names it), for
    ``option``, which reads it."""
    data = _run_settings(run).get("data")
    if not data or not pathlib.Path(data).is_dir():
        raise CommandError(f"{option} reads the run's training data, and "
                           f"{data!r} (from {run}/config.json) is not a dataset folder")
    return data


def _whitening_for(model, run):
    """The whitening of the run's own training data."""
    from training import agent as agents

    data = _training_data(run, "--risk-metric whitened")
    metric = agents.whitening_from_dataset(model, data)
    print(f"risk measured in the latent whitened over {data}")
    return metric


def _recorder(args, model, labels):
    """A logger for ``--rrd``, ``--spawn``, ``--connect`` or ``--strip``; None without them."""
    if not (args.rrd or args.spawn or args.connect or args.strip):
        return None
    from viz.recording import RunRecorder

    try:
        return RunRecorder(model, labels, path=args.rrd, spawn=args.spawn, connect=args.connect,
                           plan_every=args.plan_every, keep_strips=bool(args.strip),
                           application=f"aif-testbed run {args.env_id.replace('/', '-')}")
    except ValueError as error:
        raise CommandError(str(error)) from error


def _budgets(text: str) -> list[int]:
    try:
        budgets = [int(b) for b in text.split(",")]
    except ValueError:
        budgets = []
    if not budgets or min(budgets) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated episode counts, e.g. 10,100; "
                                         f"got {text!r}")
    return budgets


def _agent_list(text: str) -> list[str]:
    agents = [name.strip() for name in text.split(",")]
    if not all(agents):  # an empty shell variable must not mean every arm
        raise argparse.ArgumentTypeError(f"expected comma-separated arm names, e.g. "
                                         f"dqn-state,dqn-stack4; got {text!r}")
    return agents


def cmd_experiment(args) -> None:
    import tasks  # noqa: F401  (registers the ids)
    from testbed import experiment

    out = pathlib.Path(args.out)
    try:
        _experiment(args, out, args.seeds or experiment.stored_seeds(out) or 10)
    except ValueError as error:  # bad arguments, or a damaged file in the folder
        raise CommandError(str(error)) from error


def _experiment(args, out: pathlib.Path, seeds: int) -> None:
    """``--report``: rebuild and print the tables; else run the missing cells and print the
    summary."""
    from testbed import experiment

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
        experiment.check_folder(out, args.task, args.preset)
        results = experiment.report(out, args.task)
        print(experiment.markdown_table(results))
        print(experiment.grid_progress(args.task, args.preset, seeds, results))
        again = experiment.awaiting_rerun(out)
        for reason in sorted(set(again.values())):
            names = [name for name, why in again.items() if why == reason]
            print(f"{experiment.cells(len(names))} left out: {reason}; rerun the experiment's "
                  "command to run them again (an active-inference cell with its kept model "
                  "where kept)")
        outside = experiment.outside_grid(out, args.task)
        if outside:
            print(f"{experiment.cells(len(outside))} left out: outside the {args.task} "
                  f"{args.preset} grid (an arm, budget or seed it no longer has): "
                  f"{', '.join(outside)}")
        failed = experiment.unretried_failures(out)
        if failed:
            print(f"{experiment.cells(len(failed))} failed and not retried yet "
                  f"({', '.join(failed)}); tracebacks in {out / 'failures'}")
        return
    workers = _local_workers(args)
    if args.ray in (None, "local"):  # a cluster's nodes may have GPUs this machine lacks
        _device(args.device)
    try:
        experiment.run(args.task, args.preset, seeds, args.out, workers=workers,
                       ray_address=args.ray,
                       agents=args.agents,
                       budgets=args.budgets, only_seeds=args.only_seeds,
                       progress=lambda line: print(line, flush=True),  # a log shows each cell
                       phases=not args.quiet, device=args.device)
    except experiment.CellsFailed as error:
        raise CommandError(str(error)) from error
    print(f"wrote {out / 'results.csv'}, {out / 'results.json'} and {out / 'figure.png'}")
    rows = experiment.summarise(json.loads((out / "results.json").read_text())["cells"])
    width = max((len(row["agent"]) for row in rows), default=0)
    for row in rows:
        print(f"{row['agent']:<{width}} {row['budget']:>6} episodes  success "
              f"{row['success_mean']:.2f} +- {row['success_std']:.2f}  return "
              f"{row['return_mean']:.1f} +- {row['return_std']:.1f}  "
              f"({row['seeds']} seed{'' if row['seeds'] == 1 else 's'})")


def cmd_viz(args) -> None:
    """Open a recording in Rerun's viewer (``--web``: its web viewer on loopback)."""
    import shutil
    import subprocess
    import sys

    path = pathlib.Path(args.path)
    if not path.is_file():
        raise CommandError(f"{path} is not a file; pass an .rrd written with --rrd")
    with open(path, "rb") as file:
        if file.read(3) != b"RRF":  # the magic of Rerun recording files (RRF2 in 0.2x)
            raise CommandError(f"{path} is not a Rerun recording; pass an .rrd written with "
                               "--rrd (a crashed command leaves NAME.partial.rrd)")
    # the viewer of the rerun-sdk that wrote the file first: .rrd files do not cross versions
    beside = pathlib.Path(sys.executable).parent / "rerun"
    viewer = str(beside) if beside.is_file() else shutil.which("rerun")
    if viewer is None:
        raise CommandError("no Rerun viewer found (none beside this Python, none on PATH); "
                           "pip install rerun-sdk")
    command = [viewer, str(path)] + (["--web-viewer", "--bind", "127.0.0.1"] if args.web else [])
    raise SystemExit(subprocess.call(command))


def dataclasses_asdict(value) -> dict:
    import dataclasses

    return dataclasses.asdict(value)


def cmd_demo(args) -> None:
    """The main job: the paper's mountain-car pipeline end to end in a few CPU minutes.

    Generate switching-agent data, train the model, build the preference from a
    demonstration, act by expected free energy, report the success rate, write a video.
    """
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
    data, run = out / "data", out / "model"
    if run.exists():
        import shutil

        shutil.rmtree(run)  # --overwrite was given
    steps = [
        ["generate", env_id, "--episodes", str(args.data_episodes), "--policy", "switching",
         "--seed", str(args.seed), "--workers", "2", "--out", str(data), "--overwrite"],
        ["train", env_id, "--data", str(data), "--out", str(run), "--preset", "cpu",
         "--steps", str(args.steps), "--seed", str(args.seed)],
        ["run", env_id, "--model", str(run), "--from-expert", "--episodes", str(args.episodes),
         "--seed", str(args.seed), "--video", str(out / "agent.mp4"), "--rrd",
         str(out / "agent.rrd"), "--summary", str(out / "run-summary.json")],
    ]
    for argv in steps:
        print("$ testbed " + " ".join(argv), flush=True)
        parsed = build_parser().parse_args(argv)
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


#: what ``testbed demo`` writes in its folder, and all that ``--overwrite`` may replace
DEMO_OUTPUTS = ("data", "model", "agent.mp4", "agent.rrd", "run-summary.json")

#: ``testbed demo --variant``: the paper's two mountain cars (figures 6 and 7).
DEMO_VARIANTS = {"random-velocity": "testbed/MountainCarRandomVelocity-v1",
                 "zero-velocity": "testbed/MountainCar-v1"}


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
                              epilog="example: testbed render testbed/MountainCar-v1 "
                                     "--policy expert --steps 200 --out car.mp4")
    sub.add_argument("env_id")
    sub.add_argument("--policy", choices=POLICIES, default="expert")
    sub.add_argument("--steps", type=_positive, default=200)
    sub.add_argument("--out", required=True, help="FILE.gif or FILE.mp4")
    sub.add_argument("--seed", type=_count, default=0)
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
    sub.add_argument("--memory-resets", type=_count, default=10_000,
                     help="resets (each with a render) for the memory row; 0 skips it")
    sub.add_argument("--dataset-episodes", type=_count, default=60,
                     help="pixel episodes for the generate rows (bare, 1 and 2 workers, each "
                          "--repeats times); 0 skips them")
    sub.add_argument("--training", action="store_true",
                     help="also time training steps per preset (sequences/s)")
    sub.add_argument("--planner", action="store_true",
                     help="also time planner decisions (mountain car and racing settings)")
    sub.add_argument("--recording", action="store_true",
                     help="also time Rerun logging of a run and size a pixel recording")
    sub.add_argument("--json", action="store_true", help="one JSON object per row")
    sub.set_defaults(run=cmd_bench)

    sub = commands.add_parser(
        "generate", help="record rollouts into a Minari dataset (parallel, resumable)",
        epilog="example: testbed generate testbed/MountainCar-v1 --episodes 100 "
               "--policy switching --seed 0 --workers 2 --out data/mc")
    sub.add_argument("env_id")
    sub.add_argument("--episodes", type=_positive, required=True)
    sub.add_argument("--max-steps", type=_positive, help="episode limit (default: the id's own)")
    sub.add_argument("--policy", choices=POLICIES, default="switching")
    sub.add_argument("--noise", type=float, default=0.0,
                     help="probability of replacing the policy's action by a random one")
    sub.add_argument("--seed", type=_count, default=0)
    sub.add_argument("--workers", type=_positive,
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
    sub.add_argument("--rrd", type=_rrd_path,
                     help="also write the dataset's episodes as a Rerun recording here")
    sub.set_defaults(run=cmd_generate)

    dataset = commands.add_parser("dataset", help="inspect a dataset").add_subparsers(
        dest="dataset_command", required=True, metavar="ACTION")
    sub = dataset.add_parser("info", help="episodes, steps, bytes, policy, returns, success")
    sub.add_argument("directory")
    sub.add_argument("--json", action="store_true")
    sub.set_defaults(run=cmd_dataset_info)
    sub = dataset.add_parser("render", help="an episode's image observations to GIF/MP4")
    sub.add_argument("directory")
    sub.add_argument("--episode", type=int, default=0)
    sub.add_argument("--out", required=True)
    sub.add_argument("--fps", type=_positive_float, default=30.0)
    sub.set_defaults(run=cmd_dataset_render)

    from training import LR_SCHEDULES, PRESETS

    sub = commands.add_parser("train", help="train the state-space model on a dataset",
                              epilog="example: testbed train testbed/MountainCar-v1 "
                                     "--data data/mc --out runs/mc --preset paper --minutes 10")
    sub.add_argument("env_id")
    sub.add_argument("--data", required=True, help="dataset folder (testbed generate)")
    sub.add_argument("--out", required=True, help="run folder")
    sub.add_argument("--preset", choices=PRESETS, default="paper")
    sub.add_argument("--steps", type=_positive, help="optimiser steps (default: the preset's)")
    sub.add_argument("--minutes", type=_positive_float, help="stop after this many minutes")
    sub.add_argument("--seed", type=_count, default=0)
    sub.add_argument("--learning-rate", type=_finite(0.0, above=True),
                     help="override the preset's Adam rate")
    sub.add_argument("--batch-size", type=_positive, help="override the preset's batch")
    sub.add_argument("--sequence-length", type=_positive, help="override the preset's length")
    sub.add_argument("--rrd", type=_rrd_path,
                     help="record losses and periodic reconstructions for Rerun")
    sub.add_argument("--recurrent-size", type=_positive, metavar="H",
                     help="an LSTM transition of H units (the paper's warehouse model)")
    sub.add_argument("--absorbing", type=_count, default=0, metavar="STEPS",
                     help="hold each episode that reached its goal at its last observation "
                          "for STEPS more steps, so the model learns the goal is absorbing "
                          "(beyond the paper; 0, the default, trains on the data as recorded)")
    sub.add_argument("--overshooting", type=_count, default=0, metavar="H",
                     help="add to eq. 8 the fit of observations imagined H steps open loop, "
                          "as the planner imagines them (beyond the paper; 0: off)")
    sub.add_argument("--overshooting-weight", type=_weight, default=1.0, metavar="W",
                     help="weight of the --overshooting term against eq. 8 (default 1)")
    sub.add_argument("--lr-schedule", choices=LR_SCHEDULES, default="constant",
                     help="cosine: anneal the rate to 0 over --steps, so training ends "
                          "converged rather than wherever the last noisy step left it")
    sub.add_argument("--clip-grad-norm", type=_weight, default=0.0, metavar="MAX",
                     help="rescale each step's gradients to a global norm of at most MAX "
                          "(beyond the paper; 0, the default: off). metrics.jsonl logs the "
                          "norm before clipping as grad_norm")
    sub.add_argument("--resume", action="store_true", help="continue the run in --out")
    sub.add_argument("--snapshot-every", type=_count, default=0, metavar="N",
                     help="keep RUN/snapshots/step-00000N.pt (8 digits) every N steps, for "
                          "learning curves (0, the default: none)")
    sub.add_argument("--device", type=_device_name, default="auto",
                     help="auto (a GPU when torch sees one, else the CPU), cpu, cuda or cuda:N")
    sub.set_defaults(run=cmd_train)

    sub = commands.add_parser("evaluate-model", help="reconstruction, open-loop error, probes")
    sub.add_argument("run_dir", metavar="RUN", help="run folder, or one snapshot .pt file")
    sub.add_argument("--data", required=True)
    sub.add_argument("--max-episodes", type=_positive)
    sub.add_argument("--horizons", type=_horizon_list, default=(1, 10, 30), metavar="STEPS",
                     help="open-loop horizons, e.g. 1,10,30,90 (a planner imagines K x D steps)")
    sub.add_argument("--json", action="store_true", help="one line")
    sub.set_defaults(run=cmd_evaluate_model)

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
    sub.add_argument("--episodes", type=_positive, default=10)
    sub.add_argument("--K", type=int, default=30, help="steps each policy repeats")
    sub.add_argument("--D", type=int, default=3, help="tree depth")
    sub.add_argument("--N", type=int, default=100, help="belief samples")
    sub.add_argument("--rho", type=float, default=0.1)
    sub.add_argument("--gamma", type=float, default=1.0)
    sub.add_argument("--ambiguity", choices=("sample", "expected"), default="sample",
                     help="entropy of the sampled observations (the paper's) or the "
                          "likelihood's expected entropy")
    sub.add_argument("--selection", choices=("argmin", "sample"), default="argmin",
                     help="the lowest G (the paper's) or a draw from softmax(-gamma G)")
    sub.add_argument("--first-belief", choices=("filter", "bayes"), default="filter",
                     help="the belief after o_0: the filter's q(s_0 | o_0) (the paper's) or "
                          "Bayes' rule on o_0 with the training episodes' initial states as "
                          "the prior (it keeps what o_0 leaves open, e.g. the start velocity)")
    sub.add_argument("--seed", type=_count, default=0,
                     help="episode i resets with SEED + i, the demonstration with SEED + 10000")
    sub.add_argument("--agent-seed", type=_count, metavar="SEED",
                     help="seeds the agent's own draws (default: --seed); a sample-efficiency "
                          "cell's replay passes the cell's seed, and so acts as the cell did")
    sub.add_argument("--explain", action="store_true",
                     help="print every policy's risk, ambiguity and G at the first decision")
    sub.add_argument("--explain-at", type=_step_list, metavar="STEPS",
                     help="the same table at these steps of episode 0, e.g. 0,40,120")
    sub.add_argument("--out", metavar="DIR",
                     help="folder for the preference, decision plots and run summary "
                          "(default: the model's folder)")
    sub.add_argument("--summary", help="summary JSON (default OUT/run-summary.json)")
    sub.add_argument("--max-steps", type=_positive, help="episode limit (default: the id's own)")
    sub.add_argument("--reset-option", action="append", metavar="KEY=VALUE",
                     help="passed to env.reset(options=...), e.g. position=-0.5 (repeatable)")
    sub.add_argument("--video", help="FILE.mp4 or FILE.gif of episode 0")
    sub.add_argument("--strip", help="FILE.gif or .mp4 of real | reconstructed | imagined "
                                     "(pixel models; all episodes)")
    rerun = sub.add_mutually_exclusive_group()
    rerun.add_argument("--rrd", type=_rrd_path, help="write a Rerun recording here (headless)")
    rerun.add_argument("--spawn", action="store_true", help="stream to a new Rerun viewer")
    rerun.add_argument("--connect",
                       help="stream to a running viewer (rerun+http://HOST:PORT/proxy)")
    sub.add_argument("--plan-every", type=_positive, default=10,
                     help="log the plan panels every this many decisions")
    sub.add_argument("--device", type=_device_name, default="auto",
                     help="where the agent filters and plans: auto (a GPU when torch sees "
                          "one, else the CPU), cpu, cuda or cuda:N; the same seed draws the "
                          "same noise on either, but floating point differs, so replay a "
                          "cell on the device it ran on")
    sub.set_defaults(run=cmd_run)

    sub = commands.add_parser("experiment", help="the sample-efficiency experiment (figure 8)",
                              epilog="example: testbed experiment sample-efficiency --task "
                                     "mountain-car --preset smoke --seeds 2 --out runs/se")
    sub.add_argument("name", choices=("sample-efficiency",))
    sub.add_argument("--task", choices=("mountain-car", "racing"), required=True)
    sub.add_argument("--preset", choices=("smoke", "paper"), default="smoke")
    sub.add_argument("--seeds", type=_positive,
                     help="seeds of the grid (default: the folder's own, else 10)")
    sub.add_argument("--workers", type=_positive,
                     help="local processes (default 1; not with --ray)")
    sub.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                     help="run the cells on Ray: a cluster address, or a new local instance "
                          "when no address is given (results return to this process, which "
                          "writes them)")
    sub.add_argument("--out", required=True, help="experiment folder (finished cells are kept)")
    sub.add_argument("--agents", type=_agent_list, metavar="ARM[,ARM...]",
                     help="comma-separated subset of the arms, e.g. dqn-state")
    sub.add_argument("--budgets", type=_budgets, metavar="N[,N...]",
                     help="run only these budgets (episodes), e.g. 100")
    sub.add_argument("--only-seeds", type=_seed_list, metavar="S[,S...]",
                     help="run only these of the grid's seeds 0 to --seeds - 1, e.g. 2,3 (to "
                          "retry one, or to spread the seeds over machines)")
    sub.add_argument("--report", action="store_true",
                     help="run nothing: rebuild the tables and figure from the finished cells "
                          "and print every cell's success as a markdown table")
    sub.add_argument("--quiet", action="store_true",
                     help="print only each finished cell, not each cell's phases and its "
                          "evaluation's progress")
    sub.add_argument("--device", type=_device_name, default="auto",
                     help="where the cells train and plan, and racing's CNN DQN learns: auto "
                          "(a GPU when torch sees one), cpu, cuda or cuda:N; MLP DQN stays on "
                          "the CPU. With --ray, cuda gives each such cell one GPU of the "
                          "cluster; under auto, Ray's cells see no GPU")
    sub.set_defaults(run=cmd_experiment)

    sub = commands.add_parser("viz", help="open a Rerun recording",
                              epilog="example: testbed viz runs/mc/run.rrd --web")
    sub.add_argument("path")
    sub.add_argument("--web", action="store_true",
                     help="serve Rerun's web viewer on 127.0.0.1 (for a server without a screen)")
    sub.set_defaults(run=cmd_viz)

    sub = commands.add_parser("demo", help="the main job: generate, train, prefer, act (mountain "
                                           "car, a few CPU minutes)")
    sub.add_argument("--out", default="runs/demo", help="output folder")
    sub.add_argument("--overwrite", action="store_true", help="replace what --out holds")
    sub.add_argument("--seed", type=_count, default=0)
    sub.add_argument("--variant", choices=sorted(DEMO_VARIANTS), default="random-velocity",
                     help="start velocity: random in [-3, 3] (solved, with some models) or zero "
                          "(the demo's short training does not leave the valley from rest; "
                          "the full protocol it prints does)")
    sub.add_argument("--steps", type=_positive, default=4500,
                     help="training steps (a count, not minutes, so a seed gives one model; "
                          "4,500 take about 6 minutes on 2 cores)")
    sub.add_argument("--data-episodes", type=_positive, default=100)
    sub.add_argument("--episodes", type=_positive, default=10, help="agent episodes")
    sub.set_defaults(run=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.run(args)
    except CommandError as error:
        command = " ".join(filter(None, (args.command, getattr(args, "dataset_command", None))))
        print(f"testbed {command}: error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (``testbed ... | head``): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no flush error at exit
        return 141  # the shell's status for a SIGPIPE death
    return 0


if __name__ == "__main__":
    sys.exit(main())
