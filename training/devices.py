"""Where torch runs, as ``--device`` names it: ``auto`` (a GPU when torch sees one, else the
CPU), ``cpu``, ``cuda`` or ``cuda:N``.

Names are checked without importing torch (the CLI checks them before any work); torch is
imported only to see whether a named GPU is there.
"""

from __future__ import annotations

import re

DEVICE_NAMES = "auto, cpu, cuda or cuda:N"
_NAME = re.compile(r"auto|cpu|cuda(:\d+)?")


def check_device_name(name: str) -> str:
    """``name`` if it is one of :data:`DEVICE_NAMES`, else a ValueError saying so."""
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"device must be {DEVICE_NAMES}, got {name!r}")
    return name


def resolve_device(name=None):
    """The ``torch.device`` for ``name`` (a name, a ``torch.device``, or None for ``auto``); a
    GPU that torch does not see is refused with what it does see."""
    import torch

    name = check_device_name("auto" if name is None else str(name))
    # device_count asks NVML where it can: unlike torch.cuda.is_available() it leaves this
    # process free to fork workers that use CUDA themselves
    count = torch.cuda.device_count()
    if name == "auto":
        return torch.device("cuda" if count else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if count == 0:
            build = (f"built for CUDA {torch.version.cuda}" if torch.version.cuda
                     else "a CPU-only build")
            raise ValueError(f"device {name}: torch {torch.__version__} ({build}) sees no CUDA "
                             f"device on this machine; use cpu or auto")
        if device.index is not None and device.index >= count:
            raise ValueError(f"device {name}: torch sees {count} CUDA device"
                             f"{'' if count == 1 else 's'} (cuda:0 to cuda:{count - 1})")
    return device


def describe_device(device) -> dict:
    """What a result records of where it ran: the type, and a GPU's model."""
    import torch

    device = torch.device(device)
    if device.type != "cuda":
        return {"type": device.type}
    return {"type": "cuda", "name": torch.cuda.get_device_name(device)}


def forked_rng(device):
    """``torch.random.fork_rng`` over the CPU's generator and, for a GPU, that device's:
    draws seeded inside (``torch.manual_seed`` reseeds the GPUs too) leave the caller's
    streams as they were."""
    import torch

    device = torch.device(device)
    return torch.random.fork_rng(devices=[device] if device.type == "cuda" else [])


def check_precision(precision: str, device) -> None:
    """Refuse, before any work, a training precision ``device`` cannot run fast: bf16 needs
    a CPU with AVX-512 BF16 or AMX (oneDNN's bf16 kernels), or a GPU with bf16 support."""
    import torch

    if precision == "fp32":
        return
    if precision != "bf16":
        raise ValueError(f"precision must be fp32 or bf16, got {precision!r}")
    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_bf16_supported():
            raise ValueError(f"precision bf16: {torch.cuda.get_device_name(device)} has no "
                             "bfloat16 support; use --precision fp32")
    elif not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        raise ValueError(f"precision bf16: this CPU ({torch.backends.cpu.get_cpu_capability()}) "
                         "has no AVX-512 BF16 or AMX, so bfloat16 would be emulated and slower "
                         "than float32; use --precision fp32")


def autocast(precision: str, device):
    """The context the forward pass runs in: ``torch.autocast`` to bfloat16 for bf16 (matrix
    products and convolutions; the densities stay float32, see ``Gaussian``), else none."""
    import contextlib

    import torch

    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
