"""Advisory file locks that keep two runs off one output (`flock`; the kernel drops one when its process ends).

A lock lives in its own file, never in the output it guards, so it outlasts the output being created,
replaced or renamed. The holder unlinks the file before it lets go; a process that opened the old file
meanwhile finds it unlinked once it has the lock, and starts over on the file now at the path. A forked
child (a DataLoader or decode worker) closes its copies of the locks this process holds: a lock goes
with the run's own process, not with the last of its children.
"""

from __future__ import annotations

import fcntl
import logging
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from phrvla.errors import PhrvlaError

log = logging.getLogger("phrvla.locks")
_HELD: set[int] = set()  # descriptors of the locks this process holds


def _drop_in_child() -> None:
    for fd in _HELD:
        try:
            os.close(fd)
        except OSError:
            pass
    _HELD.clear()


os.register_at_fork(after_in_child=_drop_in_child)


@contextmanager
def exclusive(lock_file: Path, busy: str, patience_s: float = 1.0) -> Iterator[None]:
    """Holds an exclusive lock on `lock_file`, which exists only while it is held (or after a crash, until the
    next run); raises `PhrvlaError(busy)` when another process holds it for longer than `patience_s` (a `held`
    probe lasts an instant). Where the file cannot be made or locked (a read-only directory, some network
    filesystems) a warning says so and the caller goes on unguarded."""
    fd = _acquire(lock_file, busy, patience_s)
    if fd is None:
        yield
        return
    _HELD.add(fd)
    try:
        yield
    finally:
        if fd in _HELD:  # a forked child that unwinds here has closed its copy already, and must not unlink
            _HELD.discard(fd)
            try:
                os.unlink(lock_file)  # still holding it: a run waiting on this file sees it gone and retries
            except OSError:
                pass
            os.close(fd)  # releases the lock


def _acquire(lock_file: Path, busy: str, patience_s: float) -> int | None:
    """A descriptor holding the lock of the file now at `lock_file`; None when locking is not possible here."""
    deadline = time.monotonic() + patience_s
    while True:
        try:
            fd = os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            log.warning("cannot create lock file %s (%s); make sure no other run writes there meanwhile", lock_file, e)
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            if time.monotonic() > deadline:
                raise PhrvlaError(busy) from None
            time.sleep(0.05)
            continue
        except OSError as e:
            os.close(fd)
            log.warning("cannot lock %s (%s); make sure no other run writes there meanwhile", lock_file, e)
            return None
        try:
            same = os.stat(lock_file).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:  # its holder unlinked it as it let go: lock the next one
            same = False
        if same:
            return fd
        os.close(fd)


def held(lock_file: Path) -> bool:
    """True while another process holds `lock_file` (a probe: a shared lock taken and released at once; False
    when the file is missing or cannot be locked)."""
    try:
        fd = os.open(lock_file, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)
    return False
