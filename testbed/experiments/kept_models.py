"""The model files a cell keeps beside its result (checkpoint, config, preference, metrics),
packed for a worker and unpacked again, and the fingerprint that says what two cells planned with.
"""

from __future__ import annotations

import base64
import hashlib
import pathlib

from training.trainer import load_checkpoint


def pack_model(folder: pathlib.Path) -> dict:
    """A model folder's kept files as name -> base64, a form that travels to any worker."""
    return {name: base64.b64encode((folder / name).read_bytes()).decode()
            for name in KEPT_MODEL_FILES}


def unpack_model(files: dict, folder: pathlib.Path) -> None:
    """Write a kept model's files (name -> base64, as :func:`kept_source_model` gives them)."""
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(base64.b64decode(data))


PREFERENCE = "preference.json"


#: what a cell keeps of its model under OUT/models/<cell>: enough for ``testbed run`` to act
#: with it again (the preference holds the whitening), and its training log
KEPT_MODEL_FILES = ("checkpoint.pt", "config.json", PREFERENCE, "metrics.jsonl")


def model_fingerprint(folder: pathlib.Path) -> str:
    """SHA-256 of a kept model's weights (names and bytes, in order) and its preference file:
    what two cells planned with, whatever else the checkpoint records (paths, optimiser)."""
    weights = load_checkpoint(folder / "checkpoint.pt")["model"]
    digest = hashlib.sha256()
    for name in sorted(weights):
        digest.update(name.encode())
        digest.update(weights[name].detach().cpu().contiguous().numpy().tobytes())
    digest.update((folder / PREFERENCE).read_bytes())
    return digest.hexdigest()
