"""Output locations checked before any work: writable, and not inside a dataset or a target store; local paths
told from hub ids."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from phrvla.errors import PhrvlaError


def writable_dir(path: str | Path, flag: str, *, create: bool = True) -> Path:
    """Creates the directory `path` (and its parents) unless it exists; one line when it cannot be written.
    `create=False` only checks that it could be (a directory can be made in its nearest existing ancestor), and
    leaves nothing behind.

    Called before the work whose results go there, so a run never finishes only to fail at writing them.
    """
    path = Path(path)
    dangling = next((p for p in (path, *path.parents) if p.is_symlink() and not p.exists()), None)
    if dangling is not None:  # was: taken for a directory to make, and refused (or a traceback) once the work was done
        raise PhrvlaError(
            f"{flag} {path}: {dangling} is a link to {os.readlink(dangling)}, which does not exist; create that "
            "directory, or choose another path"
        )
    ancestor = next(p for p in (path, *path.parents) if p.exists() or p == Path(p.anchor or "."))
    if ancestor.exists() and not ancestor.is_dir():
        where = "is a file" if ancestor == path else f"is under {ancestor}, a file"
        raise PhrvlaError(f"{flag} {path} {where}; choose a directory")
    try:
        if create:
            path.mkdir(parents=True, exist_ok=True)
            os.rmdir(tempfile.mkdtemp(prefix=".phrvla-probe-", dir=path))  # writable (a read-only mount: not)
        else:  # a uniquely named probe where `path` would be made: processes checking one path never collide
            os.rmdir(tempfile.mkdtemp(prefix=".phrvla-probe-", dir=ancestor))
    except OSError as e:
        raise PhrvlaError(f"cannot create {flag} {path} ({e.strerror}); choose a writable directory") from e
    return path


def enclosing_data(path: str | Path, *, itself: bool = False) -> str | None:
    """'target store S' or 'dataset D' when `path` lies inside one (or is one, with `itself`), where replacing or
    re-recording it would delete what is written there; else None."""
    from phrvla.store import is_store

    resolved = Path(path).resolve()
    for p in (resolved, *resolved.parents) if itself else resolved.parents:
        if (p / "meta" / "info.json").is_file():
            return f"dataset {p}"
        if is_store(p):
            return f"target store {p}"
    return None


def looks_local(name: str) -> bool:
    """A name that is no hub id (`org/name`), so a path: absolute, relative (./, ../), under ~, or deeper."""
    return name.count("/") != 1 or name.startswith((".", "/", "~"))


def missing_path(name: str) -> bool:
    """`name` is no existing file or directory (`~` expanded) and no hub id either: refused before any hub
    look-up."""
    return not Path(name).expanduser().exists() and looks_local(name)
