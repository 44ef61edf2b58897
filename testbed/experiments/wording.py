"""Counts and durations in words, for progress lines and reports.
"""

from __future__ import annotations


def episodes_text(count: int) -> str:
    return counted(count, "episode")


def duration_text(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"


def cells(count: int) -> str:
    """``1 cell``, ``2 cells``."""
    return counted(count, "cell")


def counted(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"
