"""Command-line flags generated from a config dataclass, so that the dataclass stays the one
home of every default.

Each field becomes a flag (``--learning-rate``, or the name in the field's ``metadata["flag"]``,
such as the paper's ``--K``), typed by its annotation, with its ``metadata["help"]``. A flag the
user did not give is absent from the parsed arguments (``argparse.SUPPRESS``), so it can never
reset what a preset set; :func:`as_flags` writes a whole config back as flags, for replay lines.
"""

from __future__ import annotations

import argparse
import dataclasses
import typing

from testbed.cli import arguments


def _boolean(text: str) -> bool:
    """``true``/``false`` (any case, or 1/0, yes/no), as :func:`as_flags` writes them back."""
    value = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}.get(
        text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return value


_TYPES = {int: int, float: float, str: str, bool: _boolean}


def _flag(field: dataclasses.Field) -> str:
    return field.metadata.get("flag", "--" + field.name.replace("_", "-"))


def _parser_of(field: dataclasses.Field, hint) -> typing.Callable[[str], typing.Any]:
    """The argparse type of a field: by its annotation, bounded by ``metadata["minimum"]``
    (``strict``: above it), so that a bad value is refused naming the flag, before any work."""
    kinds = [kind for kind in typing.get_args(hint) or (hint,) if kind is not type(None)]
    if len(kinds) != 1 or kinds[0] not in _TYPES:
        raise TypeError(f"{field.name}: a field of type {hint} cannot be a flag")
    kind, low = kinds[0], field.metadata.get("minimum")
    if low is None:
        return _TYPES[kind]
    strict = field.metadata.get("strict", False)
    if kind is float:
        return arguments.finite(low, above=strict)
    return arguments.at_least(low + 1 if strict else low)


def _fields(config_class, names):
    fields = {field.name: field for field in dataclasses.fields(config_class)}
    unknown = set(names or ()) - set(fields)
    if unknown:
        raise ValueError(f"{config_class.__name__} has no field {', '.join(sorted(unknown))}")
    return [fields[name] for name in names] if names else list(fields.values())


def add_flags(parser: argparse.ArgumentParser, config_class, *, prefix: str,
              names: typing.Sequence[str] | None = None, defaults: str = "") -> None:
    """A flag for each field of ``config_class`` (or the ``names`` among them), stored as
    ``PREFIX_FIELD``. ``defaults`` says where an absent flag's value comes from."""
    hints = typing.get_type_hints(config_class)
    for field in _fields(config_class, names):
        default = field.default if field.default is not dataclasses.MISSING else None
        help_text = field.metadata.get("help", field.name.replace("_", " "))
        parser.add_argument(
            _flag(field), dest=f"{prefix}_{field.name}", type=_parser_of(field, hints[field.name]),
            choices=field.metadata.get("choices"), default=argparse.SUPPRESS,
            metavar=field.metadata.get("metavar", _flag(field).lstrip("-").upper()),
            help=f"{help_text} (default: {defaults or default})")


def given(args: argparse.Namespace, config_class, *, prefix: str) -> dict:
    """The fields of ``config_class`` the user gave flags for, by name."""
    return {field.name: getattr(args, f"{prefix}_{field.name}")
            for field in dataclasses.fields(config_class)
            if hasattr(args, f"{prefix}_{field.name}")}


def as_flags(config, names: typing.Sequence[str] | None = None) -> list[str]:
    """``config`` (a dataclass instance) as the flags that rebuild it: every field, or the
    ``names`` among them."""
    flags = []
    for field in _fields(type(config), names):
        value = getattr(config, field.name)
        if value is not None:
            flags += [_flag(field), str(value)]
    return flags
