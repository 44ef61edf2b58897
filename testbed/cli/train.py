"""``testbed train``: fit the state-space model (eq. 8) to a dataset, resumably.

A preset (:mod:`training.presets`) gives the configs; the flags, generated from the
:class:`~training.trainer.TrainConfig` fields, override only what the user gave.
"""

from __future__ import annotations

import dataclasses
import pathlib

from testbed import datasets
from testbed.cli import CommandError, arguments, config_flags
from training import trainer
from training.data import SequenceDataset
from training.devices import check_precision
from training.model import ModelConfig
from training.presets import PRESETS
from viz.plots import training_curves
from viz.recording import TrainRecorder


def add_parsers(commands) -> None:
    sub = commands.add_parser("train", help="train the state-space model on a dataset",
                              epilog="example: testbed train testbed/MountainCar-v1 "
                                     "--data data/mc --out runs/mc --preset paper --minutes 10")
    sub.add_argument("env_id")
    sub.add_argument("--data", required=True, help="dataset folder (testbed generate)")
    sub.add_argument("--out", required=True, help="run folder")
    sub.add_argument("--preset", choices=tuple(PRESETS), default="paper")
    config_flags.add_flags(sub, trainer.TrainConfig, prefix="train", defaults="the preset's")
    config_flags.add_flags(sub, ModelConfig, prefix="model",
                           names=("recurrent_size", "learn_pixel_std"), defaults="the preset's")
    sub.add_argument("--rrd", type=arguments.rrd_path,
                     help="record losses and periodic reconstructions for Rerun")
    sub.add_argument("--resume", action="store_true", help="continue the run in --out")
    sub.add_argument("--device", type=arguments.device_name, default="auto",
                     help="auto (a GPU when torch sees one, else the CPU), cpu, cuda or cuda:N")
    sub.set_defaults(run=run)


def configs(args, space, env_id: str) -> tuple[ModelConfig, trainer.TrainConfig]:
    """The preset's configs with the flags the user gave; ``--minutes`` alone trains until
    the time is up."""
    try:
        model_config, train_config = trainer.preset(args.preset, space, env_id)
    except TypeError as error:
        raise CommandError(f"{args.data}: {error}") from error
    train = config_flags.given(args, trainer.TrainConfig, prefix="train")
    if train.get("lr_schedule") == "cosine" and "steps" not in train:
        raise CommandError("--lr-schedule cosine anneals over --steps: give --steps "
                           "(a run stopped by --minutes alone would not decay)")
    if train.get("minutes") is not None and "steps" not in train:
        train["steps"] = 10**9
    try:
        return (dataclasses.replace(model_config,
                                    **config_flags.given(args, ModelConfig, prefix="model")),
                dataclasses.replace(train_config, **train))
    except ValueError as error:
        raise CommandError(str(error)) from error


def run(args) -> None:
    env_id = arguments.check_env_id(args.env_id)
    device = arguments.device(args.device)
    try:
        recorded = datasets.recorded_request(args.data).get("env_id")
        if recorded is not None and recorded != env_id:
            raise CommandError(f"{args.data} was recorded from {recorded}, not {env_id}")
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
    model_config, train_config = configs(args, space, env_id)
    try:  # before the recording starts
        check_precision(train_config.precision, device)
    except ValueError as error:
        raise CommandError(str(error)) from error
    recorder = None
    if args.rrd:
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
    metrics = pathlib.Path(args.out) / "metrics.jsonl"
    if metrics.is_file() and metrics.read_text().strip():
        print(f"wrote {training_curves(metrics, pathlib.Path(args.out) / 'training.png')}")
