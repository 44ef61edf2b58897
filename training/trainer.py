"""Train the state-space model by free energy (eq. 8), resumable bit-exactly on CPU.

A run folder holds ``checkpoint.pt`` (model, optimiser and RNG states, configs, dataset
fingerprint and spaces; written to a temporary file and renamed), ``metrics.jsonl`` (one
line per logged step) and ``config.json``. Batches are drawn with a checkpointed torch
generator and the reparameterisation noise from the checkpointed global RNG, so stopping
and resuming gives the same weights as one uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import shutil
import time
from collections.abc import Callable

import gymnasium as gym
import torch

from testbed import atomic, datasets
from testbed.faults import fault_point
from training.data import SequenceDataset, dataset_fingerprint
from training.devices import autocast, check_precision, resolve_device
from training.loss import LossOptions, free_energy
from training.model import ModelConfig, StateSpaceModel, check_observation_space
from training.presets import LR_SCHEDULES, PIXELS, PRECISIONS, PRESETS, VECTOR, WAREHOUSE_PIXELS

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.jsonl"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint cannot be used here; the message says why."""


def _setting(default, help: str, **metadata) -> dataclasses.Field:
    """A field with the help text ``testbed train`` shows for its flag, and what the flag
    accepts (``minimum``, ``strict``: a number at least, or above, that bound)."""
    return dataclasses.field(default=default, metadata={"help": help, **metadata})


@dataclasses.dataclass
class TrainConfig:
    """How a model is trained; the presets (:mod:`training.presets`) override these defaults,
    and ``testbed train``'s flags are generated from these fields."""

    batch_size: int = _setting(32, "sequences per optimiser step", minimum=1)
    sequence_length: int = _setting(100, "steps per training sequence", minimum=1)
    learning_rate: float = _setting(1e-4, "Adam's rate", minimum=0, strict=True)
    steps: int = _setting(10_000, "optimiser steps", minimum=1)
    minutes: float | None = _setting(None, "stop after this many minutes (checkpointed), "
                                           "whatever --steps says", minimum=0, strict=True)
    seed: int = _setting(0, "seeds the networks' initialisation and the batches", minimum=0)
    log_every: int = _setting(50, "steps between metrics.jsonl lines", minimum=1)
    checkpoint_every: int = _setting(500, "steps between checkpoints", minimum=1)
    snapshot_every: int = _setting(0, "keep RUN/snapshots/step-00000N.pt (8 digits) every N "
                                      "steps, for learning curves (0: none)", metavar="N",
                                   minimum=0)
    free_nats: float = _setting(0.0, "KL below this many nats is not penalised (0: eq. 8)",
                                minimum=0)
    kl_weight: float = _setting(1.0, "weight of eq. 8's KL term", minimum=0)
    absorbing: int = _setting(0, "hold each episode that reached its goal at its last "
                                 "observation for STEPS more steps, so the model learns the goal "
                                 "is absorbing (beyond the paper; 0 trains on the data as "
                                 "recorded)", metavar="STEPS", minimum=0)
    overshooting: int = _setting(0, "add to eq. 8 the fit of observations imagined H steps "
                                    "open loop, as the planner imagines them (beyond the paper; "
                                    "0: off)", metavar="H", minimum=0)
    overshooting_weight: float = _setting(1.0, "weight of the --overshooting term against "
                                               "eq. 8", metavar="W", minimum=0)
    lr_schedule: str = _setting("constant", "cosine: anneal the rate to 0 over --steps, so "
                                            "training ends converged rather than wherever the "
                                            "last noisy step left it", choices=LR_SCHEDULES)
    clip_grad_norm: float = _setting(0.0, "rescale each step's gradients to a global norm of at "
                                          "most MAX (beyond the paper; 0: off); metrics.jsonl "
                                          "logs the norm before clipping as grad_norm",
                                     metavar="MAX", minimum=0)
    precision: str = _setting("fp32", "fp32, or bf16: the networks' matrix products and "
                                      "convolutions in bfloat16 under torch.autocast, the "
                                      "densities and losses in float32 (a CPU with AVX-512 "
                                      "BF16 or AMX, or a GPU with bf16)", choices=PRECISIONS)

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Refuse settings no run can use (also after fields were set one by one)."""
        for name in ("batch_size", "sequence_length", "steps", "log_every", "checkpoint_every"):
            _check_int(name, getattr(self, name), 1)
        for name in ("snapshot_every", "absorbing", "overshooting"):
            _check_int(name, getattr(self, name), 0)
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be a finite number > 0, got "
                             f"{self.learning_rate!r}")
        if self.minutes is not None and not (math.isfinite(self.minutes) and self.minutes >= 0):
            raise ValueError(f"minutes must be a finite number >= 0 or None, got "
                             f"{self.minutes!r}")
        for name in ("free_nats", "kl_weight", "overshooting_weight", "clip_grad_norm"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, "
                             f"got {self.precision!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, "
                             f"got {self.lr_schedule!r}")

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def learning_rate_at(self, step: int) -> float:
        """The rate of optimiser step ``step`` (0-based): a function of the step alone, so a
        resumed run follows the schedule exactly."""
        if self.lr_schedule == "cosine":
            return self.learning_rate * 0.5 * (1 + math.cos(math.pi * min(step, self.steps)
                                                           / self.steps))
        return self.learning_rate


def _check_int(name: str, value, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


# ----- presets ------------------------------------------------------------------------------------
def preset(name: str, observation_space: gym.Space,
           env_id: str | None = None) -> tuple[ModelConfig, TrainConfig]:
    """The configs of preset ``name`` (:data:`training.presets.PRESETS`) for a model of
    ``observation_space``: each the dataclass's defaults with the preset's overrides."""
    check_observation_space(observation_space)
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose {', '.join(PRESETS)}")
    model, train = PRESETS[name][preset_kind(name, observation_space, env_id)]
    return ModelConfig(**model), TrainConfig(**train)


def preset_kind(name: str, observation_space: gym.Space, env_id: str | None) -> str:
    """Which row of preset ``name`` fits: ``vector``, ``pixels`` or, where the preset has
    one, the warehouse robot's ``warehouse-pixels``."""
    if len(observation_space.shape) != 3:
        return VECTOR
    if env_id is not None and "Warehouse" in env_id and WAREHOUSE_PIXELS in PRESETS[name]:
        return WAREHOUSE_PIXELS
    return PIXELS


# ----- checkpoints --------------------------------------------------------------------------------
def _space_signature(dataset) -> dict:
    """What a checkpoint's spaces must match: of a SequenceDataset or a MinariDataset."""
    return {
        "observation_shape": list(dataset.observation_space.shape),
        "observation_dtype": str(dataset.observation_space.dtype),
        "action_space": repr(dataset.action_space),
    }


def save_checkpoint(path: pathlib.Path, payload: dict) -> None:
    """Write to a temporary file beside ``path``, then rename: a kill leaves the old one."""
    with atomic.replacing(path) as temporary:
        torch.save(payload, temporary)


def load_checkpoint(path) -> dict:
    """Load tensors and plain data only (``weights_only=True``): no code from the file runs."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # pickle, zip and torch errors for truncated or foreign files
        raise CheckpointError(f"{path} is not a readable checkpoint: {error}") from error
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        found = payload.get("format_version") if isinstance(payload, dict) else None
        raise CheckpointError(
            f"{path} has checkpoint format {found!r}; this version reads {FORMAT_VERSION}"
        )
    return payload


def model_from_checkpoint(
    payload: dict, observation_space: gym.Space, action_space: gym.Space
) -> StateSpaceModel:
    model = StateSpaceModel(
        observation_space, action_space, ModelConfig.from_json(json.loads(payload["model_config"]))
    )
    model.load_state_dict(payload["model"])
    return model


def load_model(run, observation_space: gym.Space, action_space: gym.Space) -> StateSpaceModel:
    """The trained model of a run folder (or one checkpoint file), checked against the spaces
    it will be used with."""
    run = pathlib.Path(run)
    payload = load_checkpoint(run / CHECKPOINT if run.is_dir() else run)
    signature = json.loads(payload["spaces"])
    if signature["observation_shape"] != list(observation_space.shape):
        raise CheckpointError(
            f"checkpoint was trained on observations of shape "
            f"{signature['observation_shape']}, not {list(observation_space.shape)}"
        )
    if signature["action_space"] != repr(action_space):
        raise CheckpointError(
            f"checkpoint was trained with actions {signature['action_space']}, not {action_space!r}"
        )
    return model_from_checkpoint(payload, observation_space, action_space).eval()


# ----- the loop --------------------------------------------------------------------------
def _batch(dataset: SequenceDataset, indices: torch.Tensor, device) -> dict[str, torch.Tensor]:
    items = [dataset[int(i)] for i in indices]
    return {key: torch.stack([item[key] for item in items]).to(device) for key in items[0]}


def dataset_environment(data_dir) -> dict:
    """The env id and kwargs the dataset was recorded with (empty if it does not say), kept
    in the run's config.json so that the model can act after its dataset is gone."""
    try:
        request = datasets.recorded_request(data_dir)
        return {"env_id": request["env_id"], "env_kwargs": dict(request.get("env_kwargs", {}))}
    except (datasets.DatasetError, KeyError, TypeError):
        return {}


def train(
    data_dir,
    run_dir,
    model_config: ModelConfig,
    train_config: TrainConfig,
    *,
    resume: bool = False,
    cache_root=None,
    device: str | None = None,
    logger: Callable[[int, dict, StateSpaceModel], None] | None = None,
    progress: bool = False,
) -> dict:
    """Train (or continue) a model on the dataset in ``data_dir``; return the last metrics.

    ``logger(step, metrics, model)`` is called at every logged step (``log_every``);
    ``device`` is a :mod:`training.devices` name (default ``auto``)."""
    train_config.validate()
    device = resolve_device(device)
    check_precision(train_config.precision, device)
    run_dir = pathlib.Path(run_dir)
    checkpoint_path = run_dir / CHECKPOINT
    if checkpoint_path.exists() and not resume:
        raise CheckpointError(
            f"{run_dir} already holds a run; pass --resume to continue it or choose another --out"
        )
    payload = None
    if resume and checkpoint_path.exists():  # checked before the dataset is decoded
        payload = load_checkpoint(checkpoint_path)
        signature = json.dumps(_space_signature(datasets.open_dataset(data_dir)), sort_keys=True)
        if payload["spaces"] != signature:
            raise CheckpointError(
                f"{checkpoint_path} was trained on other spaces: {payload['spaces']} vs {signature}"
            )
        _check_resumable(payload, dataset_fingerprint(data_dir), model_config, train_config)
    dataset = SequenceDataset(data_dir, train_config.sequence_length, cache_root=cache_root,
                              absorbing=train_config.absorbing)
    if len(dataset) == 0:
        raise ValueError(f"{data_dir} holds no sequences of length {train_config.sequence_length}")
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(train_config.seed)
    model = StateSpaceModel(dataset.observation_space, dataset.action_space, model_config)
    model.to(device)
    optimiser = torch.optim.Adam(
        [p for p in model.parameters() if p.requires_grad], lr=train_config.learning_rate
    )
    sampler = torch.Generator().manual_seed(train_config.seed)
    step = 0
    signature = json.dumps(_space_signature(dataset), sort_keys=True)
    if payload is not None:
        model.load_state_dict(payload["model"])
        optimiser.load_state_dict(payload["optimiser"])
        sampler.set_state(payload["sampler_rng"])
        torch.set_rng_state(payload["torch_rng"])
        if "cuda_rng" in payload and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(payload["cuda_rng"])
        step = int(payload["step"])
    # what an attempt killed after its last checkpoint (or before its first) logged or kept
    # beyond ``step`` is dropped: this run logs and keeps it again
    _truncate_metrics(run_dir / METRICS, step)
    _drop_snapshots_after(run_dir / "snapshots", step)
    atomic.write_text(
        run_dir / "config.json",
        json.dumps(
            {
                "model": model_config.to_json(),
                "train": train_config.to_json(),
                "data": str(pathlib.Path(data_dir).resolve()),
                "dataset_fingerprint": dataset.fingerprint,
                "environment": dataset_environment(data_dir),
            },
            indent=1,
        )
    )
    options = LossOptions(train_config.free_nats, train_config.kl_weight,
                          train_config.overshooting, train_config.overshooting_weight)

    def checkpoint() -> None:
        save_checkpoint(
            checkpoint_path,
            {
                "format_version": FORMAT_VERSION,
                "step": step,
                "model": model.state_dict(),
                "optimiser": optimiser.state_dict(),
                "sampler_rng": sampler.get_state(),
                "torch_rng": torch.get_rng_state(),
                # the reparameterisation noise of a GPU run comes from the CUDA generators
                **({"cuda_rng": torch.cuda.get_rng_state_all()}
                   if torch.device(device).type == "cuda" else {}),
                "model_config": _as_json(model_config),
                "train_config": json.dumps(train_config.to_json(), sort_keys=True),
                "dataset_fingerprint": dataset.fingerprint,
                "spaces": signature,
            },
        )

    if (train_config.snapshot_every and step and step % train_config.snapshot_every == 0
            and not _snapshot_path(run_dir, step).exists()):
        _snapshot(checkpoint_path, run_dir, step)  # killed between the checkpoint and its copy
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=train_config.steps, initial=step, unit="step", dynamic_ncols=True,
                   disable=None)  # off when stderr is not a terminal
    started = time.perf_counter()
    deadline = started + 60 * train_config.minutes if train_config.minutes else None
    window_start, window_steps, last = time.perf_counter(), 0, {}
    model.train()
    while step < train_config.steps and (deadline is None or time.perf_counter() < deadline):
        indices = torch.randint(len(dataset), (train_config.batch_size,), generator=sampler)
        batch = _batch(dataset, indices, device)
        for group in optimiser.param_groups:
            group["lr"] = train_config.learning_rate_at(step)
        with autocast(train_config.precision, device):
            losses = free_energy(model, batch["observations"], batch["actions"], batch["mask"],
                                 options)
        optimiser.zero_grad(set_to_none=True)
        losses["loss"].backward()
        # the norm before any clipping, for the log; a bound of inf scales by exactly 1
        grad_norm = torch.nn.utils.clip_grad_norm_(
            model.parameters(), train_config.clip_grad_norm or math.inf)
        optimiser.step()
        step += 1
        window_steps += 1
        if step % train_config.log_every == 0 or step == train_config.steps:
            elapsed = time.perf_counter() - window_start
            last = {
                "step": step,
                "loss": losses["loss"].item(),
                "kl": losses["kl"].item(),
                "nll": losses["nll"].item(),
                **({"overshooting": losses["overshooting"].item()} if "overshooting" in losses
                   else {}),
                "learning_rate": optimiser.param_groups[0]["lr"],
                "grad_norm": grad_norm.item(),
                "sequences_per_second": window_steps * train_config.batch_size / elapsed,
                "seconds": time.perf_counter() - started,
            }
            with open(run_dir / METRICS, "a") as file:
                file.write(json.dumps(last) + "\n")
            if logger:
                logger(step, last, model)
            if bar:
                bar.set_postfix(
                    loss=f"{last['loss']:.2f}",
                    kl=f"{last['kl']:.2f}",
                    nll=f"{last['nll']:.2f}",
                    seq_s=f"{last['sequences_per_second']:.0f}",
                )
            window_start, window_steps = time.perf_counter(), 0
        if bar:
            bar.update(1)
        fault_point("train-step")
        if step % train_config.checkpoint_every == 0:
            checkpoint()
        if train_config.snapshot_every and step % train_config.snapshot_every == 0:
            checkpoint()
            _snapshot(checkpoint_path, run_dir, step)
    checkpoint()
    if bar:
        bar.close()
    return {"step": step, **last}


def _snapshot_path(run_dir: pathlib.Path, step: int) -> pathlib.Path:
    return run_dir / "snapshots" / f"step-{step:08d}.pt"


def _snapshot(checkpoint_path: pathlib.Path, run_dir: pathlib.Path, step: int) -> None:
    (run_dir / "snapshots").mkdir(exist_ok=True)
    with atomic.replacing(_snapshot_path(run_dir, step)) as temporary:
        shutil.copyfile(checkpoint_path, temporary)


def _drop_snapshots_after(folder: pathlib.Path, step: int) -> None:
    for path in folder.glob("step-*.pt"):
        if path.stem[len("step-"):].isdigit() and int(path.stem[len("step-"):]) > step:
            path.unlink()


def _truncate_metrics(path: pathlib.Path, step: int) -> None:
    """Drop lines logged after the checkpoint (or, from step 0, every line): the run logs
    them again."""
    if not path.exists():
        return
    kept = [
        line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step
    ]
    atomic.write_text(path, "".join(line + "\n" for line in kept))


def _as_json(config: ModelConfig) -> str:
    return json.dumps(config.to_json(), sort_keys=True)


#: settings a resumed run may change: how long it runs and what it logs, not what it learns
RESUMABLE_SETTINGS = ("steps", "minutes", "log_every", "checkpoint_every", "snapshot_every")


def _check_resumable(payload: dict, fingerprint: str, model_config: ModelConfig,
                     train_config: TrainConfig) -> None:
    """Refuse to resume a checkpoint on another dataset, model or training settings."""
    if payload["dataset_fingerprint"] != fingerprint:
        raise CheckpointError(
            f"the checkpoint was trained on dataset {payload['dataset_fingerprint']}, "
            f"not {fingerprint}"
        )
    # read through ModelConfig, so fields added since the run was saved take their defaults
    saved_model = ModelConfig.from_json(json.loads(payload["model_config"]))
    if _as_json(saved_model) != _as_json(model_config):
        raise CheckpointError(
            "--resume must use the model configuration of the run "
            f"(saved: {payload['model_config']})"
        )
    _check_resumed_settings(json.loads(payload["train_config"]), train_config)


def _check_resumed_settings(saved: dict, train_config: TrainConfig) -> None:
    """Refuse a resume whose training settings differ from the run's, bar its length and
    logging: anything else would give weights no uninterrupted run gives. A setting added
    since the run was saved is compared with its default, which the run had."""
    current = train_config.to_json()
    saved = {**TrainConfig().to_json(), **saved}
    fixed = set(current) - set(RESUMABLE_SETTINGS)
    if train_config.lr_schedule == "cosine":
        fixed.add("steps")  # the schedule anneals over ``steps``: a new length changes each rate
    changed = sorted(k for k in fixed if saved.get(k) != current.get(k))
    if changed:
        raise CheckpointError(
            "--resume must repeat the run's training settings; "
            + ", ".join(f"{k} was {saved.get(k)!r}, now {current.get(k)!r}" for k in changed)
        )
