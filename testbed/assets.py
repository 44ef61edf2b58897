"""The one path resolver for the MJCF scenes shipped with the package."""

from __future__ import annotations

import pathlib

_PACKAGE_DIR = pathlib.Path(__file__).resolve().parent
# A wheel carries the scenes inside the package; a source checkout keeps them beside it.
_CANDIDATES = (_PACKAGE_DIR / "assets", _PACKAGE_DIR.parent / "assets")


def assets_dir() -> pathlib.Path:
    for candidate in _CANDIDATES:
        if (candidate / "common").is_dir():
            return candidate
    raise FileNotFoundError(
        "testbed's MJCF assets are missing: looked in "
        + ", ".join(str(c) for c in _CANDIDATES)
        + ". Reinstall the package (pip install aif-testbed).")


def asset_path(relative: str) -> pathlib.Path:
    """The absolute path of a file under ``assets/``, checked to exist."""
    path = assets_dir() / relative
    if not path.is_file():
        available = sorted(str(p.relative_to(assets_dir())) for p in assets_dir().rglob("*.xml"))
        raise FileNotFoundError(f"no asset {relative!r}; available: {', '.join(available)}")
    return path
