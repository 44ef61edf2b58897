"""Render the environments' docstrings (Gymnasium's sections) into docs/environments.md.

    python scripts/environment_docs.py          # rewrite the page
    python scripts/environment_docs.py --check  # exit 1 if the page is out of date
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import pathlib
import re
import sys

import gymnasium as gym

import tasks

PAGE = pathlib.Path(__file__).resolve().parent.parent / "docs" / "environments.md"


def _markdown(text: str) -> str:
    """reStructuredText's inline code and cross references as Markdown's inline code."""
    text = re.sub(r":(?:class|data|mod|attr|meth|func):`~?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


def page() -> str:
    """The page: one section per environment class, its ids, then its docstring."""
    classes: dict[str, list[str]] = {}
    for env_id in tasks.DESCRIPTIONS:
        classes.setdefault(gym.spec(env_id).entry_point, []).append(env_id)
    parts = ["# The environments", "",
             "[Back to the README](../README.md). Generated from the environments' docstrings "
             "by `python scripts/environment_docs.py`; edit those, not this page.", ""]
    for entry_point, ids in classes.items():
        module, name = entry_point.split(":")
        cls = getattr(importlib.import_module(module), name)
        doc = _markdown(inspect.cleandoc(cls.__doc__))
        summary, _, body = doc.partition("\n\n")
        parts += [f"## {name}", "", summary, ""]
        parts += [f"- `{env_id}`: {tasks.DESCRIPTIONS[env_id]}" for env_id in ids] + [""]
        parts += [line.replace("## ", "### ", 1) if line.startswith("## ") else line
                  for line in body.splitlines()] + [""]
    return "\n".join(parts).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only say whether it is current")
    args = parser.parse_args(argv)
    text = page()
    if args.check:
        current = PAGE.is_file() and PAGE.read_text() == text
        state = "current" if current else "out of date: run scripts/environment_docs.py"
        print(f"{PAGE} is {state}")
        return 0 if current else 1
    PAGE.write_text(text)
    print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
