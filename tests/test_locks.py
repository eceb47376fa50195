"""`phrvla.locks`: one holder at a time across processes, and a lock file that never outlives a clean release."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from phrvla import locks
from phrvla.errors import PhrvlaError


def _held_elsewhere(lock_file: Path) -> bool:
    """What another process's probe sees."""
    code = "import sys\nfrom phrvla.locks import held\nprint(held(sys.argv[1]))"
    out = subprocess.run([sys.executable, "-c", code, str(lock_file)], capture_output=True, text=True, check=True)
    return out.stdout.strip() == "True"


def test_a_second_holder_is_refused_and_the_file_goes_with_the_release(tmp_path):
    lock_file = tmp_path / ".out.lock"
    assert not locks.held(lock_file) and not _held_elsewhere(lock_file)
    with locks.exclusive(lock_file, "busy"):
        assert lock_file.exists() and _held_elsewhere(lock_file)
        with pytest.raises(PhrvlaError, match="^busy$"), locks.exclusive(lock_file, "busy", patience_s=0.2):
            pass  # another open file description: refused, even in the same process
        assert _held_elsewhere(lock_file)  # the refused attempt did not release or unlink it
    assert not lock_file.exists() and not _held_elsewhere(lock_file)


def test_a_file_unlinked_by_its_last_holder_is_not_the_one_locked(tmp_path, monkeypatch):
    lock_file = tmp_path / ".out.lock"
    lock_file.touch()
    stale = os.open(lock_file, os.O_RDWR)  # opened just before the holder unlinked it and let go
    lock_file.unlink()
    real_open, calls = os.open, []

    def open_stale_first(path, flags, mode=0o777):
        calls.append(path)
        return stale if len(calls) == 1 else real_open(path, flags, mode)

    monkeypatch.setattr(locks.os, "open", open_stale_first)
    with locks.exclusive(lock_file, "busy"):
        monkeypatch.undo()
        assert len(calls) == 2  # the stale inode was locked, found unlinked, and let go
        assert lock_file.exists() and _held_elsewhere(lock_file)  # was: a lock no one else could see
    assert not lock_file.exists()
