"""Crash injection for the resume tests: `PHRVLA_CRASH_AT=point:n` kill -9s the process at the n-th hit;
`PHRVLA_SLOW_AT=point:seconds` sleeps that long at every hit (a slow encoder on a test's Dask worker).

Points: `decode` (after a decode call), `encode` (after an encoder forward), `write` (between two
arrays of one row write), `mark` (just before episodes are marked complete), `aside` and `replaced`
(an `--overwrite` after moving the old store aside, and after creating the new one). Unset, they
cost two dictionary lookups.
"""

from __future__ import annotations

import os
import signal
import time

_hits: dict[str, int] = {}


def crash_point(name: str) -> None:
    slow = os.environ.get("PHRVLA_SLOW_AT")
    if slow and slow.partition(":")[0] == name:
        time.sleep(float(slow.partition(":")[2]))
    spec = os.environ.get("PHRVLA_CRASH_AT")
    if not spec:
        return
    point, _, count = spec.partition(":")
    if point != name:
        return
    _hits[name] = _hits.get(name, 0) + 1
    if _hits[name] == int(count or 1):
        os.kill(os.getpid(), signal.SIGKILL)
