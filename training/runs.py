"""The run folder's one reader: what ``testbed train`` left in ``RUN/`` (``config.json``
beside ``checkpoint.pt``), for every command that acts or evaluates with a trained model.

``config.json`` holds the model and training configs, the dataset it was trained on and
the environment that dataset was recorded from. Runs carry no version field yet: they are
format 1, and a folder that names another version is refused with what to do.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

from testbed import datasets

RUN_CONFIG = "config.json"
RUN_FORMAT_VERSION = 1


class RunFolderError(ValueError):
    """A path is not a run folder this version reads; the message says why and what to do."""


@dataclasses.dataclass(frozen=True)
class RunFolder:
    path: pathlib.Path
    settings: dict  # config.json

    @property
    def env_id(self) -> str | None:
        """The env id the run's dataset was recorded from, if it says."""
        return self.settings.get("environment", {}).get("env_id")

    @property
    def data(self) -> str | None:
        """The dataset folder the run was trained on (it may be gone since)."""
        return self.settings.get("data")

    def env_kwargs(self) -> dict:
        """The observation settings the model was trained with: from config.json, or, for
        runs trained before it kept them, from the dataset's own request."""
        environment = self.settings.get("environment", {})
        if "env_kwargs" in environment:
            return dict(environment["env_kwargs"])
        try:
            return dict(datasets.recorded_request(self.data).get("env_kwargs", {}))
        except datasets.DatasetError as error:
            raise RunFolderError(f"cannot read the training dataset {self.data} of "
                                 f"{self.path}: {error}") from error

    def training_data(self, option: str) -> str:
        """The training dataset's folder, for ``option``, which reads it."""
        if not self.data or not pathlib.Path(self.data).is_dir():
            raise RunFolderError(f"{option} reads the run's training data, and {self.data!r} "
                                 f"(from {self.path}/{RUN_CONFIG}) is not a dataset folder")
        return self.data


def read_run(path) -> RunFolder:
    """The run folder at ``path``, or a :class:`RunFolderError` that says what is wrong."""
    path = pathlib.Path(path)
    config = path / RUN_CONFIG
    if not config.is_file():
        raise RunFolderError(f"{path} is not a training run (no {RUN_CONFIG}); "
                             "make one with testbed train")
    try:
        settings = json.loads(config.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise RunFolderError(f"{config} is unreadable or corrupted: {error}; train the run "
                             "again (testbed train)") from error
    found = settings.get("format_version", RUN_FORMAT_VERSION) if isinstance(settings, dict) \
        else None
    if found != RUN_FORMAT_VERSION:
        raise RunFolderError(f"{config} is of run format {found!r}; this version reads format "
                             f"{RUN_FORMAT_VERSION}: train the run again (testbed train)")
    return RunFolder(path, settings)
