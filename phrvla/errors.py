"""User-facing errors and the CLI wrapper that turns them into one-line messages."""

from __future__ import annotations

import logging
import os
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager


class PhrvlaError(Exception):
    """An error caused by the user's input; its message says what is wrong and what to do."""


class MissingPathError(PhrvlaError):
    """A dataset or checkpoint path that is not there (on a Dask worker: where the driver's paths differ)."""


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever `sys.stderr` is at the time of each record (works under pytest capture)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def check_device(device: str) -> None:
    """`--device` as phrvla-precompute and phrvla-train take it: cpu, cuda or cuda:N."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?", device):
        raise PhrvlaError(f"--device must be cpu, cuda or cuda:N, got '{device}'")


def check_device_present(device: str) -> None:
    """`check_device`, and a CUDA device (of that index) this machine has: what a run is about to use now."""
    import torch

    check_device(device)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise PhrvlaError(f"--device {device} was given but no CUDA device is available; use --device cpu")
    gpus = torch.cuda.device_count() if device.startswith("cuda:") else 0
    if gpus and torch.device(device).index >= gpus:
        raise PhrvlaError(f"--device {device}: this machine has {gpus} GPU(s), cuda:0 to cuda:{gpus - 1}")


def listed(items: Sequence, limit: int = 5) -> str:
    """`items` for a one-line message: "0, 1, 2", or the first `limit` and "and N more"."""
    more = f" and {len(items) - limit} more" if len(items) > limit else ""
    return ", ".join(map(str, items[:limit])) + more


def spans(indices: Sequence[int]) -> str:
    """Sorted integers as ranges, in --episodes' own syntax: [0, 1, 2, 5, 7, 8] -> "0-2,5,7-8"; "none" when empty."""
    parts: list[list[int]] = []
    for i in sorted(indices):
        if parts and i == parts[-1][1] + 1:
            parts[-1][1] = i
        else:
            parts.append([i, i])
    return ",".join(f"{a}" if a == b else f"{a}-{b}" for a, b in parts) or "none"


def first_line(error: BaseException) -> str:
    """The first line of an exception's message ("" when it has none), for one-line errors that name a cause."""
    text = str(error).strip()
    return text.splitlines()[0] if text else ""


def out_of_memory(error: BaseException) -> bool:
    """A failed torch allocation: CUDA's `OutOfMemoryError`, or the CPU allocator's RuntimeError."""
    import torch

    return isinstance(error, torch.OutOfMemoryError) or (
        isinstance(error, RuntimeError) and "can't allocate memory" in str(error)
    )


@contextmanager
def naming_out_of_memory(message: Callable[[str], str]) -> Iterator[None]:
    """A failed torch allocation inside becomes a `PhrvlaError` of `message(cause)`, the cause being the first line
    of torch's message (at most 120 characters); any other error passes through."""
    try:
        yield
    except RuntimeError as e:
        if not out_of_memory(e):
            raise
        raise PhrvlaError(message(first_line(e)[:120])) from e


def _message(e: PhrvlaError) -> str:
    """The error's line; for one raised in a DataLoader worker, the original line, not torch's re-raise text
    ("Caught PhrvlaError in DataLoader worker process 0. Original Traceback ...", which ends with it)."""
    text = str(e)
    if "\nOriginal Traceback (most recent call last):" in text:
        last = text.rstrip().splitlines()[-1]  # "phrvla.store.DamagedStoreError: target store ..."
        text = last.split(": ", 1)[1] if ": " in last else last
    return text


RESUME_HINT = "completed work is kept, re-run the same command to resume"


def run_cli(
    prog: str, main: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None, resume_hint: str = RESUME_HINT
) -> int:
    """Runs a CLI main function; a `PhrvlaError` becomes one line on stderr and exit code 2.

    Args:
        prog: program name used as the message prefix.
        main: the CLI body; returns the exit code.
        argv: command-line arguments (None means `sys.argv[1:]`).
        resume_hint: what an interrupted run keeps and how to continue it (after "interrupted; ").

    Returns:
        The process exit code.
    """
    logger = logging.getLogger("phrvla")
    logger.setLevel(logging.INFO)
    for h in [h for h in logger.handlers if isinstance(h, _StderrHandler)]:
        logger.removeHandler(h)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter(f"{prog}: %(message)s"))
    logger.addHandler(handler)
    logger.propagate = False  # lerobot configures the root logger too: print each line once
    try:
        rc = main(argv)
        sys.stdout.flush()  # output still buffered for a pipe goes now, where a stopped reader is handled below
        return rc
    except PhrvlaError as e:
        print(f"{prog}: error: {_message(e)}", file=sys.stderr)
        if argv is None:  # the process exits next: stay one line
            # zarr writes in flight when the error struck (a full disk) fail too; asyncio would report each
            # at exit as "Future exception was never retrieved" with a traceback
            logging.getLogger("asyncio").disabled = True
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; {resume_hint}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout went away (`phrvla-inspect ... | head`): stop quietly, as cat does
        if not _stdout_broken():
            raise  # another pipe (a worker's, a socket): not ours to hide
        if argv is None:  # Python's flush at exit would raise it again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what the shell reports for a writer its pipe stopped


def _stdout_broken() -> bool:
    """True when stdout is a pipe (or socket) whose reader is gone: poll reports an error on its write end."""
    import select

    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & (select.POLLERR | select.POLLHUP) for _, events in poll.poll(0))
    except (OSError, ValueError, AttributeError):  # no file descriptor (captured), or closed
        return False
