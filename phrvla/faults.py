"""Crash injection for the resume tests: `PHRVLA_CRASH_AT=point:n` kill -9s the process at the n-th hit.

Points: `decode` (after a decode call), `encode` (after an encoder forward), `write` (between two
arrays of one row write), `mark` (just before episodes are marked complete), `aside` and `replaced`
(an `--overwrite` after moving the old store aside, and after creating the new one). Unset, it
costs one dictionary lookup.
"""

from __future__ import annotations

import os
import signal

_hits: dict[str, int] = {}


def crash_point(name: str) -> None:
    spec = os.environ.get("PHRVLA_CRASH_AT")
    if not spec:
        return
    point, _, count = spec.partition(":")
    if point != name:
        return
    _hits[name] = _hits.get(name, 0) + 1
    if _hits[name] == int(count or 1):
        os.kill(os.getpid(), signal.SIGKILL)
