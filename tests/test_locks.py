"""`phrvla.locks`: one holder at a time across processes, and a lock file that never outlives a clean release."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import hold_lock, stop_holder

from phrvla import locks
from phrvla.errors import PhrvlaError


def _held_elsewhere(lock_file: Path) -> bool:
    """What another process's probe sees."""
    code = "import sys\nfrom phrvla.locks import held\nprint(held(sys.argv[1]))"
    out = subprocess.run([sys.executable, "-c", code, str(lock_file)], capture_output=True, text=True, check=True)
    return out.stdout.strip() == "True"


def _taken_elsewhere(lock_file: Path) -> bool:
    """Whether another process finds `lock_file` locked at all, shared locks included (an exclusive probe)."""
    code = (
        "import fcntl, os, sys\nfd = os.open(sys.argv[1], os.O_RDONLY)\n"
        "try:\n    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\nexcept BlockingIOError:\n    print('taken')"
    )
    out = subprocess.run([sys.executable, "-c", code, str(lock_file)], capture_output=True, text=True, check=True)
    return out.stdout.strip() == "taken"


def test_a_second_holder_is_refused_and_the_file_goes_with_the_release(tmp_path):
    lock_file = tmp_path / ".out.lock"
    assert not locks.held(lock_file) and not _held_elsewhere(lock_file)
    with locks.exclusive(lock_file, "busy"):
        assert lock_file.exists() and _held_elsewhere(lock_file)
        with pytest.raises(PhrvlaError, match="^busy$"), locks.exclusive(lock_file, "busy", patience_s=0.2):
            pass  # another open file description: refused, even in the same process
        assert _held_elsewhere(lock_file)  # the refused attempt did not release or unlink it
    assert not lock_file.exists() and not _held_elsewhere(lock_file)


def test_shared_holders_keep_each_other_and_the_file_and_shut_out_an_exclusive_one(tmp_path):
    lock_file = tmp_path / ".out.lock.readers"
    other = hold_lock(lock_file, "shared")  # another reader, with a forked child
    try:
        with locks.shared(lock_file, "busy", patience_s=0.2):  # readers do not wait for each other
            with pytest.raises(PhrvlaError, match="^busy$"), locks.exclusive(lock_file, "busy", patience_s=0.2):
                pass
        assert lock_file.exists()  # the other reader still holds it: the file stays
        with pytest.raises(PhrvlaError, match="^busy$"), locks.exclusive(lock_file, "busy", patience_s=0.2):
            pass  # the conversion that found it was not the last reader let go of nothing of the other's
    finally:
        stop_holder(other)
    with locks.shared(lock_file, "busy"):
        with pytest.raises(PhrvlaError, match="^busy$"), locks.exclusive(lock_file, "busy", patience_s=0.2):
            pass  # a reader in this very process shuts out a writer too
    assert not lock_file.exists()  # the last reader took the file with it
    with locks.exclusive(lock_file, "busy"):
        with pytest.raises(PhrvlaError, match="^busy$"), locks.shared(lock_file, "busy", patience_s=0.2):
            pass
    assert not lock_file.exists()


@pytest.mark.parametrize("kind", ["exclusive", "shared"])
def test_a_file_unlinked_by_its_last_holder_is_not_the_one_locked(tmp_path, monkeypatch, kind):
    lock_file = tmp_path / ".out.lock"
    lock_file.touch()
    stale = os.open(lock_file, os.O_RDWR)  # opened just before the holder unlinked it and let go
    lock_file.unlink()
    real_open, calls = os.open, []

    def open_stale_first(path, flags, mode=0o777):
        calls.append(path)
        return stale if len(calls) == 1 else real_open(path, flags, mode)

    monkeypatch.setattr(locks.os, "open", open_stale_first)
    with getattr(locks, kind)(lock_file, "busy"):
        monkeypatch.undo()
        assert len(calls) == 2  # the stale inode was locked, found unlinked, and let go
        assert lock_file.exists() and _taken_elsewhere(lock_file)  # was: a lock no one else could see
    assert not lock_file.exists()


@pytest.mark.parametrize("kind", ["exclusive", "shared"])
def test_another_users_lock_file_is_locked_read_only_and_a_missing_one_is_said(tmp_path, monkeypatch, caplog, kind):
    lock_file = tmp_path / ".out.lock.readers"
    other = hold_lock(lock_file, "exclusive")  # another user's run: its file is not writable for this one
    real_open = os.open

    def not_writable(path, flags, mode=0o777):
        if Path(path) == lock_file and flags & (os.O_RDWR | os.O_WRONLY | os.O_CREAT):
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, mode)

    monkeypatch.setattr(locks.os, "open", not_writable)
    try:  # was: no lock at all (or the fallback directory), and both runs went ahead
        with pytest.raises(PhrvlaError, match="^busy$"), getattr(locks, kind)(lock_file, "busy", patience_s=0.2):
            pass
    finally:
        stop_holder(other)
    monkeypatch.undo()
    lock_file.write_text("")  # left by the killed run; its last holder lets go just as this run is refused it
    released = []

    def released_meanwhile(path, flags, mode=0o777):
        if Path(path) == lock_file and not released:
            released.append(lock_file.unlink())
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, mode)

    monkeypatch.setattr(locks.os, "open", released_meanwhile)
    with getattr(locks, kind)(lock_file, "busy"):  # was: no lock ("cannot create"), though one could be made
        assert released and _taken_elsewhere(lock_file)
    monkeypatch.setattr(locks.os, "open", not_writable)  # now none exists, and none can be made
    with caplog.at_level("WARNING", logger="phrvla.locks"), locks.shared(lock_file, "busy", unguarded="X goes on"):
        pass
    assert f"cannot create the lock {lock_file} (Permission denied); X goes on" in caplog.text


def test_a_filesystem_without_flock_is_said_in_the_callers_words(tmp_path, monkeypatch, caplog):
    lock_file = tmp_path / ".out.lock.readers"

    def no_flock(fd, operation):
        raise OSError(37, "No locks available")  # ENOLCK: some network filesystems

    monkeypatch.setattr(locks.fcntl, "flock", no_flock)
    with caplog.at_level("WARNING", logger="phrvla.locks"):
        with locks.shared(lock_file, "busy", unguarded="a replacement could go unnoticed"):
            pass  # goes on, unguarded
        with locks.exclusive(lock_file, "busy"):
            pass
    lines = caplog.text.splitlines()
    assert f"cannot lock {lock_file} ([Errno 37] No locks available); a replacement could go unnoticed" in lines[0]
    assert lines[1].endswith("; make sure no other run writes there meanwhile")  # was the reader's warning too


def test_a_lock_file_that_cannot_be_made_falls_back_to_the_directory_it_guards(tmp_path, monkeypatch):
    store, lock_file = tmp_path / "s.zarr", tmp_path / ".s.zarr.lock"
    store.mkdir()
    real_open = os.open

    def read_only_parent(path, flags, mode=0o777):
        if Path(path) == lock_file:
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, flags, mode)

    monkeypatch.setattr(locks.os, "open", read_only_parent)
    with locks.exclusive(lock_file, "busy", fallback=store):
        assert not lock_file.exists()
        assert _held_elsewhere(store)  # the store's own directory is what is locked
        with pytest.raises(PhrvlaError, match="^busy$"), locks.exclusive(lock_file, "busy", 0.2, fallback=store):
            pass
    assert store.is_dir() and not _held_elsewhere(store)  # released, and a directory is never unlinked
    with locks.exclusive(lock_file, "busy"):  # no fallback: nothing could be written there, nothing is locked
        assert not _held_elsewhere(store)


def test_an_interrupt_while_locking_leaves_no_lock_held(tmp_path, monkeypatch):
    lock_file = tmp_path / ".out.lock"

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(locks, "_names", interrupted)  # after flock, before the lock is handed over
    with pytest.raises(KeyboardInterrupt), locks.exclusive(lock_file, "busy"):
        pass
    monkeypatch.undo()
    assert not _held_elsewhere(lock_file)  # was: the descriptor left open, the lock held until the process ends
    with locks.exclusive(lock_file, "busy", patience_s=0):
        pass


def test_two_spellings_of_one_store_share_its_writer_lock(tmp_path):
    from phrvla.store import writer_lock

    (tmp_path / "real.zarr").mkdir()
    (tmp_path / "link.zarr").symlink_to("real.zarr")
    (tmp_path / "dir").symlink_to(tmp_path)
    assert writer_lock(tmp_path / "link.zarr") == writer_lock(tmp_path / "real.zarr") == tmp_path / ".real.zarr.lock"
    assert writer_lock(tmp_path / "dir" / "new.zarr") == tmp_path / ".new.zarr.lock"
