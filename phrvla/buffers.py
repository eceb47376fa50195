"""Shared-memory target buffers that DataLoader workers refill once the trainer has released them.

Handed over the usual way, every batch's targets cost the workers fresh shared memory (pages the
kernel must allocate and zero) and both processes a file descriptor passed through a socket per
tensor; on a VM that is more than reading SigLIP-base targets from the store (docs/performance.md).
A `BufferPool` is allocated once, in the main process, before the workers start: a few buffers per
worker. A worker writes a batch's targets and mask into one of its buffers and sends only the
buffer's id; the main process unpickles that id into its own view of the buffer (`_InPool`). The
trainer releases the batch after its step (`release`, called by `phrvla.train.train_step`).

The rule that keeps data intact: a buffer is refilled only after the consumer has released the very
batch it last carried. Each batch gets a random 62-bit id; `release` writes it into a shared table,
and the worker reuses the buffer only when the table holds the id it sent. A worker with no free
buffer, or a batch of another shape, gets plain shared memory as torch's collate gives, so a
consumer that never releases still gets correct batches. A pool belongs to one set of workers: the
loader that `pooled_loader` builds keeps its workers for its lifetime (`persistent_workers`) and hands them
the pool through `worker_init_fn`, so workers of different loaders or epochs never share a buffer.
"""

from __future__ import annotations

import logging
import secrets
import weakref

import numpy as np
import torch

from phrvla.errors import PhrvlaError

BUFFER = "phr.buffer"  # batch key: (pool, worker, buffer, id) of the pooled buffer the batch's targets are in

_POOLS: weakref.WeakValueDictionary[int, BufferPool] = weakref.WeakValueDictionary()  # main process: token -> pool
_worker_pool: BufferPool | None = None  # in a worker: the pool its loader handed it


def batch_tensors(specs: list[tuple[tuple[int, ...], torch.dtype]]) -> list[torch.Tensor]:
    """Uninitialised tensors of these (shape, dtype)s, in shared memory inside a DataLoader worker (as
    `default_collate` allocates)."""
    if torch.utils.data.get_worker_info() is None:
        return [torch.empty(shape, dtype=dtype) for shape, dtype in specs]
    return [_shared(shape, dtype) for shape, dtype in specs]


def _shared(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor in new shared memory (torch reserves all of it in /dev/shm at once)."""
    numel = int(np.prod(shape))
    storage = torch.UntypedStorage._new_shared(numel * torch.empty(0, dtype=dtype).element_size())
    return torch.empty(0, dtype=dtype).set_(storage).view(shape)


class BufferPool:
    """Reusable shared-memory buffers for the batches of one DataLoader's workers.

    Args:
        num_workers: the loader's workers.
        specs: (shape, dtype) of each tensor of a batch (the targets', the mask's).
        max_buffers: buffers per worker; a DataLoader keeps 2 batches per worker in flight
            (`prefetch_factor`), so a few more than that let a worker always find a released one.
    """

    def __init__(self, num_workers: int, specs: list[tuple[tuple[int, ...], torch.dtype]], max_buffers: int = 4):
        self.max_buffers = max_buffers
        self.specs = [(tuple(shape), dtype) for shape, dtype in specs]
        # per spec: (workers, buffers, *shape), mapped by the workers (fork, or pickled for spawn) and by this process;
        # all of it reserved in /dev/shm now, so a too small /dev/shm stops here rather than with a SIGBUS later
        nbytes = sum(num_workers * max_buffers * int(np.prod(s)) * torch.empty(0, dtype=d).element_size()
                     for s, d in self.specs)  # fmt: skip
        try:
            self.tensors = [_shared((num_workers, max_buffers, *shape), dtype) for shape, dtype in self.specs]
        except RuntimeError as e:
            raise PhrvlaError(
                f"the loader's target buffers need {nbytes / 1e6:.0f} MB of shared memory (/dev/shm) and could not "
                f"get it ({str(e).splitlines()[0]})"
            ) from e
        self.released = torch.zeros(num_workers, max_buffers, dtype=torch.int64).share_memory_()  # last id released
        self.token = secrets.randbits(62)
        self._sent: list[int] | None = None  # in a worker: the id each of its buffers last went out with
        _POOLS[self.token] = self

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_sent": None}

    def install(self, worker_id: int) -> None:
        """`worker_init_fn` of the pool's loader: this worker writes its batches into the pool."""
        global _worker_pool
        _worker_pool, self._sent = self, [0] * self.max_buffers

    def take(self, specs: list[tuple[tuple[int, ...], torch.dtype]]) -> tuple[tuple | None, list[torch.Tensor]]:
        """In a worker: tensors of the given (shape, dtype)s to write a batch into, and the tag that releases them
        (None: not pooled, plain shared memory)."""
        w = torch.utils.data.get_worker_info().id
        released = self.released[w].numpy()
        same_shape = [(tuple(s), d) for s, d in specs] == self.specs
        free = [i for i in range(self.max_buffers) if released[i] == self._sent[i]] if same_shape else []
        if not free:
            return None, batch_tensors(specs)
        i = free[0]
        self._sent[i] = secrets.randbits(62) + 1  # never 0, the table's initial value
        return (self.token, w, i, self._sent[i]), [t[w, i] for t in self.tensors]

    def give_back(self, tag) -> None:
        """In the worker: the batch tagged `tag` was never sent (its read failed); the buffer is free again."""
        if tag is not None:
            _, w, i, batch_id = tag
            self.released.numpy()[w, i] = batch_id  # this id never reached the main process: no release can race it

    def release(self, tag) -> None:
        """The batch tagged `tag` (its `BUFFER` entry; None: not pooled) is no longer read: its worker may
        refill the buffer. Release a batch only when nothing reads its tensors any more."""
        if tag is None:
            return
        token, w, i, batch_id = (int(x) for x in tag)
        if token == self.token:
            # one aligned 8-byte store, after the step's last read of the batch: x86 keeps it behind those reads;
            # elsewhere the step's many lock operations and syncs since then order it
            self.released.numpy()[w, i] = batch_id


def worker_pool() -> BufferPool | None:
    """The pool of the loader whose worker this is (None in the main process, or for a loader without one)."""
    return _worker_pool if torch.utils.data.get_worker_info() is not None else None


def for_transport(batched: dict) -> dict:
    """A batch's pooled tensors (those that are its buffer) replaced by the buffer's id, which unpickles into the
    main process's own view of it; every other value as it is."""
    tag, pool = batched.get(BUFFER), worker_pool()
    if tag is None or pool is None:
        return batched
    _, w, i, _ = tag
    views = {pool.tensors[n][w, i].data_ptr(): n for n in range(len(pool.tensors))}
    out = dict(batched)
    for k, v in batched.items():
        if isinstance(v, torch.Tensor) and v.data_ptr() in views:
            n = views[v.data_ptr()]
            if v.shape != pool.tensors[n].shape[2:] or v.dtype != pool.tensors[n].dtype:
                continue  # a view into the buffer, not the buffer: sent as it is
            out[k] = _InPool(pool.token, n, w, i)
    return out


class _InPool:
    """Tensor n of a pooled batch on its way to the main process: buffer (w, i) of pool `token`."""

    def __init__(self, token: int, n: int, w: int, i: int):
        self.args = (token, n, w, i)

    def __reduce__(self):
        return _pool_view, self.args


def _pool_view(token: int, n: int, w: int, i: int) -> torch.Tensor:
    pool = _POOLS.get(token)
    if pool is None:  # unpickled in torch's pin-memory thread, a raise would surface as "thread exited": log it too
        message = ("a pooled batch reached a process without its BufferPool (pooled batches go only from a "
                   "loader's workers to the process that made the loader)")  # fmt: skip
        logging.getLogger("phrvla").error(message)
        raise RuntimeError(message)
    return pool.tensors[n][w, i]


def pooled_loader(
    dataset, specs=None, max_buffers: int = 4, **kwargs
) -> tuple[torch.utils.data.DataLoader, BufferPool | None]:
    """A DataLoader whose workers write each batch's targets into a new `BufferPool` (when `specs` are given and
    it has workers), with persistent workers bound to that pool; returns (loader, pool). Without the shared
    memory for the pool, a warning and a plain DataLoader (pool None)."""
    workers = kwargs.get("num_workers", 0)
    if not specs or workers == 0:
        return torch.utils.data.DataLoader(dataset, **kwargs), None
    if kwargs.get("worker_init_fn") is not None:
        raise ValueError("a pooled loader's worker_init_fn is the pool's")
    try:
        pool = BufferPool(workers, specs, max_buffers)
    except PhrvlaError as e:  # the run still works without the pool, as torch's DataLoader sends batches
        logging.getLogger("phrvla").warning(
            "WARNING: %s; targets travel without recycled buffers (slower). More /dev/shm, fewer --num-workers "
            "or a smaller --batch-size bring them back", e
        )  # fmt: skip
        return torch.utils.data.DataLoader(dataset, **kwargs), None
    kwargs.update(persistent_workers=True, worker_init_fn=pool.install)
    return torch.utils.data.DataLoader(dataset, **kwargs), pool
