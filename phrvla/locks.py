"""Advisory file locks that keep two runs off one output (`flock`; the kernel drops one when its process ends).

A lock lives in its own file, never in the output it guards, so it outlasts the output being created,
replaced or renamed. Its last holder unlinks the file before it lets go (a shared holder finds out it is the
last by taking the lock exclusively, without waiting); a process that opened the old file meanwhile finds
it unlinked once it has the lock, and starts over on the file now at the path. A forked child (a DataLoader
or decode worker) closes its copies of the locks this process holds: a lock goes with the run's own
process, not with the last of its children.
"""

from __future__ import annotations

import errno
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


def beside(path: str | Path, kind: str = "") -> Path:
    """The lock file guarding `path`: the hidden sibling `.NAME.lock` (`.NAME.lock.KIND` for another kind of lock on
    the same output: no output's name makes one kind's file another's), named after `path` with symlinks resolved,
    so two spellings of one output share one lock."""
    path = Path(path)
    path = path.resolve() if path.is_symlink() else path.parent.resolve() / path.name
    return path.parent / f".{path.name}.lock{'.' + kind if kind else ''}"


@contextmanager
def exclusive(lock_file: Path, busy: str, patience_s: float = 1.0, fallback: Path | None = None) -> Iterator[None]:
    """Holds an exclusive lock on `lock_file`, which exists only while it is held (or after a crash, until the
    next run); raises `PhrvlaError(busy)` when another process holds it for longer than `patience_s` (a `held`
    probe lasts an instant).

    Where `lock_file` cannot be created (its directory is not writable), the existing directory `fallback` is
    locked instead, and with no `fallback` the caller goes on unguarded: there is nothing it could write there.
    Where locking itself fails (some network filesystems) a warning says so and the caller goes on unguarded.
    """
    with _locked(lock_file, busy, patience_s, fallback, fcntl.LOCK_EX, None):
        yield


@contextmanager
def shared(lock_file: Path, busy: str, patience_s: float = 1.0, unguarded: str = "") -> Iterator[None]:
    """Holds a shared lock on `lock_file` (any number of processes at once, none while one holds it
    exclusively); otherwise as `exclusive`, with no fallback: where `lock_file` can be neither created nor
    opened, a warning says what goes unguarded (`unguarded`) and the caller goes on."""
    with _locked(lock_file, busy, patience_s, None, fcntl.LOCK_SH, unguarded):
        yield


@contextmanager
def _locked(
    lock_file: Path, busy: str, patience_s: float, fallback: Path | None, mode: int, unguarded: str | None
) -> Iterator[None]:
    fd, owned = _acquire(lock_file, busy, patience_s, fallback, mode, unguarded)
    try:
        if fd is not None:
            _HELD.add(fd)
        yield
    finally:
        if fd is not None and fd in _HELD:  # a forked child unwinding here closed its copy already: leave it
            _HELD.discard(fd)
            try:
                if owned and _last_holder(fd, mode):
                    os.unlink(lock_file)  # still holding it: a run waiting on this file sees it gone and retries
            except OSError:  # e.g. another user's lock file in a sticky directory: it stays, unlocked and harmless
                pass
            finally:
                os.close(fd)  # releases the lock, even if interrupted above


def _last_holder(fd: int, mode: int) -> bool:
    """Whether no other process holds the lock open as `fd` (a shared holder converts to exclusive to find out;
    when that fails its shared lock is gone too, which is what it was about to do)."""
    if mode == fcntl.LOCK_EX:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    return True


def _acquire(
    lock_file: Path, busy: str, patience_s: float, fallback: Path | None, mode: int, unguarded: str | None
) -> tuple[int | None, bool]:
    """(a descriptor holding the lock, whether it is `lock_file`'s); (None, False) when nothing can be locked."""
    deadline = time.monotonic() + patience_s
    while True:
        try:
            fd, owned = _open(lock_file), True
        except OSError as e:
            if fallback is None or not fallback.is_dir():
                if unguarded:
                    log.warning("cannot create the lock %s (%s); %s", lock_file, e.strerror or e, unguarded)
                else:
                    log.debug("no lock: cannot create %s (%s)", lock_file, e)
                return None, False
            fd, owned = os.open(fallback, os.O_RDONLY), False  # a directory: never unlinked, no inode check
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
            if not owned or _names(lock_file, fd):
                return fd, owned
            busy_now = False  # its holder unlinked it as it let go: lock the file at the path now
        except BlockingIOError:
            busy_now = True
        except OSError as e:
            os.close(fd)
            what = unguarded or "make sure no other run writes there meanwhile"
            log.warning("cannot lock %s (%s); %s", lock_file, e, what)
            return None, False
        except BaseException:  # an interrupt between open and return: no descriptor, no lock left behind
            os.close(fd)
            raise
        os.close(fd)
        if busy_now:
            if time.monotonic() > deadline:
                raise PhrvlaError(busy)
            time.sleep(0.05)


def _open(lock_file: Path, tries: int = 3) -> int:
    """A descriptor of `lock_file`, created if missing; read-only where it exists but is another user's (flock
    needs no write access: one user's run still sees another's lock)."""
    for _ in range(tries):
        try:
            return os.open(lock_file, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            if e.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
                raise
            denied = e
        try:
            return os.open(lock_file, os.O_RDONLY)
        except FileNotFoundError:  # its holder let go and unlinked it meanwhile: try to create it again
            continue
        except OSError:
            break
    raise denied  # it cannot be created (or opened): say why it cannot


def _names(lock_file: Path, fd: int) -> bool:
    """Whether `lock_file` still names the file open as `fd`."""
    try:
        a, b = os.stat(lock_file), os.fstat(fd)
    except FileNotFoundError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def held(lock_file: Path, fallback: Path | None = None) -> bool:
    """True while another process holds `lock_file` (or, where there is no `lock_file`, the directory
    `fallback`) exclusively; a probe: a shared lock taken and released at once. False when there is nothing to
    probe or it cannot be locked."""
    for path in (lock_file, fallback):
        if path is None:
            continue
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        except OSError:
            pass
        finally:
            os.close(fd)
    return False


def held_shared(lock_file: Path) -> bool:
    """True while other processes hold `lock_file` shared (and none exclusively); a probe: a shared lock taken,
    converted to exclusive without waiting (refused while another shared holder remains) and released."""
    try:
        fd = os.open(lock_file, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:  # an exclusive holder (or no locking here)
        os.close(fd)
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)
    return False
