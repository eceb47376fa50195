"""The lease of a distributed run's tasks on its store: Dask workers outlive a driver that stops.

The driver of a run on an existing cluster (`--scheduler`) keeps a lease file beside the store, touched every
`REFRESH_S` seconds while it runs, and removes it when it stops. Each task checks the file between pieces of
frames and stops writing when it is gone, or when its modification time has not changed for `TIMEOUT_S`
seconds of the worker's own clock (the driver was killed, or its machine lost). A run that takes the store's
writer lock while another run's lease is fresh is refused (`check_no_live_tasks`): their tasks may still write.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from phrvla.errors import PhrvlaError
from phrvla.locks import beside

log = logging.getLogger(__name__)
REFRESH_S = 5.0  # how often the driver touches its lease
TIMEOUT_S = 120.0  # a lease not touched for this long is the lease of a driver that is gone
CHECK_S = 0.5  # how often a task looks at the lease (an open and a stat: cheap next to a batch of frames)
_KIND = "tasks-"


def lease_path(store: str | Path, token: str) -> Path:
    """The lease file of run `token` on the store at `store`: the hidden sibling `.NAME.lock.tasks-TOKEN`."""
    return beside(store, _KIND + token)


@contextmanager
def held_lease(store: str | Path, token: str) -> Iterator[Path | None]:
    """Creates the run's lease, touches it every `REFRESH_S` s from a thread, removes it on the way out. Where it
    cannot be created (a read-only directory above the store, whose own directory the writer lock then guards),
    yields None after a warning: the tasks run without one, as before session 17."""
    path = lease_path(store, token)
    try:
        path.touch()
    except OSError as e:
        log.warning(
            "cannot create the tasks' lease %s (%s): after a Ctrl-C or a crash of this run, its Dask tasks go on "
            "writing %s until they end; wait for those workers to be idle before re-running",
            path, type(e).__name__, store,
        )  # fmt: skip
        yield None
        return
    done = threading.Event()

    def refresh() -> None:
        while not done.wait(REFRESH_S):
            try:
                os.utime(path)
            except OSError:  # removed from outside: the tasks stop, and say why
                return

    thread = threading.Thread(target=refresh, name="phrvla-lease", daemon=True)
    thread.start()
    try:
        yield path
    finally:
        done.set()
        path.unlink(missing_ok=True)


class LeaseWatch:
    """A task's view of its driver's lease: call it between pieces; True means stop writing now (`why` says why)."""

    def __init__(self, path: str | Path, timeout: float = TIMEOUT_S):
        self.path, self.timeout = str(path), timeout
        self.why: str | None = None
        self._seen: int | None = None
        self._since = self._checked = time.monotonic()

    def __call__(self) -> bool:
        now = time.monotonic()
        if self.why is not None or now - self._checked < CHECK_S:
            return self.why is not None
        self._checked = now
        try:
            with open(self.path, "rb") as f:  # an open revalidates cached attributes (NFS's close-to-open)
                mtime = os.fstat(f.fileno()).st_mtime_ns
        except FileNotFoundError:
            self.why = "the run that started it stopped"
            return True
        except OSError:  # unreadable for a moment (a network filesystem): judged by its age alone
            mtime = self._seen
        if mtime != self._seen:
            self._seen, self._since = mtime, now
        elif now - self._since > self.timeout:
            self.why = f"the run that started it has not renewed its lease {self.path} for {self.timeout:g} s"
            return True
        return False


def check_no_live_tasks(store: str | Path) -> None:
    """Refuses to write the store while another run's tasks may still write it (a lease renewed less than
    `TIMEOUT_S` s ago); removes leases older than that (their tasks have stopped)."""
    store = Path(store)
    probe = lease_path(store, "")
    for path in sorted(probe.parent.glob(probe.name + "*")):
        try:
            age = time.time() - path.stat().st_mtime
        except OSError:
            continue  # removed meanwhile
        if age > TIMEOUT_S:
            path.unlink(missing_ok=True)
            continue
        raise PhrvlaError(
            f"the Dask tasks of an earlier run on {store} may still be writing it (their lease {path} was renewed "
            f"{age:.0f} s ago; they stop once it is {TIMEOUT_S:g} s old); wait, or delete it once those workers "
            "are idle"
        )
