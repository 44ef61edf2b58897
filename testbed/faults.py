"""Fault injection for crash-safety tests: ``TESTBED_FAULT="<point>:<n>"`` SIGKILLs the
process the n-th time the named point is reached. Unset, a fault point costs one lookup."""

from __future__ import annotations

import os
import signal

FAULT_ENV = "TESTBED_FAULT"
_fault_counts: dict[str, int] = {}


def fault_point(name: str) -> None:
    """Kill the process here when TESTBED_FAULT asks for it: how crash-safety is tested."""
    request = os.environ.get(FAULT_ENV)
    if not request:
        return
    point, _, count = request.partition(":")
    if point != name:
        return
    _fault_counts[name] = _fault_counts.get(name, 0) + 1
    if _fault_counts[name] >= int(count or 1):
        os.kill(os.getpid(), signal.SIGKILL)
