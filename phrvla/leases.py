"""The lease of a distributed run's tasks on its store: Dask workers outlive a driver that stops.

The driver of a run on an existing cluster (`--scheduler`) keeps a lease file beside the store, touched every
`REFRESH_S` seconds while it runs. Each task checks the file before it starts and between batches of frames, and
stops writing when it is gone, or when its modification time has not changed for `TIMEOUT_S` seconds of the
worker's own clock (the driver was killed, or its machine lost). The driver removes the lease once its tasks have
ended. A driver that stops early (Ctrl-C, its scheduler lost) renames the lease to `...-left`, which its tasks see
as gone, and removes that too once it has seen them end. A run that takes the store's writer lock while another
run's lease, or a left one, is younger than `2 x TIMEOUT_S` by this machine's clock is refused
(`check_no_live_tasks`).
"""

from __future__ import annotations

import glob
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
TIMEOUT_S = 120.0  # a task stops once its lease has not changed for this long (its own clock)
CHECK_S = 0.5  # how often a task looks at the lease (an open and a stat: cheap next to a batch of frames)
_KIND = "tasks-"
LEFT = "-left"  # the suffix of a lease given back while its tasks may still run


def lease_path(store: str | Path, token: str) -> Path:
    """The lease file of run `token` on the store at `store`: the hidden sibling `.NAME.lock.tasks-TOKEN`."""
    return beside(store, _KIND + token)


class Lease:
    """A driver's lease (`held_lease`): `give_back` when the run stops early; set `settled` once no task of the run
    can still be running."""

    def __init__(self, path: Path):
        self.path, self.left = path, path.with_name(path.name + LEFT)
        self.settled = self.given_back = False
        self.turn = threading.Lock()  # the refresh thread never touches the file while it is given back or removed

    def give_back(self) -> None:
        """The tasks stop at their next check: the lease becomes `...-left` with a fresh time, which other runs wait
        on until the run that gave it back has seen its tasks end (`settled`) or it has aged (`check_no_live_tasks`)."""
        with self.turn:
            self._leave()

    def _leave(self) -> None:
        self.given_back = True
        if _quietly(os.replace, self.path, self.left):
            _quietly(os.utime, self.left)


@contextmanager
def held_lease(store: str | Path, token: str) -> Iterator[Lease | None]:
    """Creates the run's lease and touches it every `REFRESH_S` s from a thread; on the way out removes it where the
    run's tasks have all ended (`settled`), and otherwise leaves it as `...-left` with a fresh time (`give_back`), for
    other runs to wait on. Where it cannot be created (a read-only directory above the store, whose own directory
    the writer lock then guards), yields None after a warning: the tasks run without one, as before session 17."""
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
    lease, done = Lease(path), threading.Event()

    def refresh() -> None:
        while not done.wait(REFRESH_S):
            with lease.turn:
                if done.is_set() or lease.given_back:
                    return
                try:
                    os.utime(path)
                except FileNotFoundError:  # deleted from outside: made again for the tasks to come
                    log.warning("the tasks' lease %s was deleted from outside; made again", path)
                    _quietly(path.touch)
                except OSError:  # e.g. a network filesystem's passing ESTALE: the next refresh tries again
                    pass

    thread = threading.Thread(target=refresh, name="phrvla-lease", daemon=True)
    thread.start()
    try:
        yield lease
    finally:
        done.set()
        with lease.turn:
            if lease.settled:
                _quietly(path.unlink, missing_ok=True)
                _quietly(lease.left.unlink, missing_ok=True)
            elif not lease.given_back:  # its tasks may still run (the scheduler lost): they see it gone, runs wait
                lease._leave()
        thread.join(timeout=REFRESH_S)


def _quietly(fn, *args, **kwargs) -> bool:
    try:
        fn(*args, **kwargs)
        return True
    except OSError:
        return False


class LeaseWatch:
    """A task's view of its driver's lease: call it before starting and between batches; True means stop writing now
    (`why` says why)."""

    def __init__(self, path: str | Path, timeout: float = TIMEOUT_S):
        self.path, self.timeout = str(path), timeout
        self.why: str | None = None
        self._seen: int | None = None
        self._since = time.monotonic()
        self._checked = float("-inf")  # the first call looks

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
    """Refuses to write the store while another run's tasks may still write it: a lease (or a left one) touched less
    than `2 x TIMEOUT_S` ago by this machine's clock, twice the tasks' own timeout for the piece a task finishes
    after it and for clocks that differ; removes older ones (their tasks have stopped)."""
    store = Path(store)
    probe = lease_path(store, "")
    for path in sorted(probe.parent.glob(glob.escape(probe.name) + "*")):
        try:
            age = time.time() - path.stat().st_mtime
        except OSError:
            continue  # removed meanwhile
        if age > 2 * TIMEOUT_S:
            if not _quietly(path.unlink, missing_ok=True):
                log.warning("cannot remove the stale lease %s of an earlier run; its tasks have stopped", path)
            continue
        when = f"touched {age:.0f} s ago" if age >= 0 else f"dated {-age:.0f} s ahead of this machine's clock"
        raise PhrvlaError(
            f"the Dask tasks of an earlier run on {store} may still be writing it (their lease {path} was {when}; "
            f"they stop within {TIMEOUT_S:g} s of its last renewal); wait {2 * TIMEOUT_S - age:.0f} s, or delete it "
            "once those workers are idle"
        )
