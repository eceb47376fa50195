"""Shared-memory batch buffers that DataLoader workers refill once the trainer has released them.

A DataLoader worker hands each batch to the main process in shared memory. Written into new shared
memory, every batch pays for fresh pages that the kernel must allocate and zero; on a VM that costs
more than reading SigLIP-base targets from the store (docs/performance.md). With a `BufferPool`, a
worker writes a batch's targets into a buffer it filled before, once the consumer has released that
buffer (`release`, which `phrvla.train.train_step` calls after the optimizer step).

The rule that keeps data intact: a buffer is refilled only after the consumer has released the very
batch it last carried. Each batch sent in a pooled buffer gets a random 62-bit id. `release` writes that id
into a small shared table, and the worker reuses the buffer only when the table holds the id it sent.
Workers that have no released buffer of the right shape take a new one (up to `max_buffers`, then plain
shared memory, as torch's `default_collate` does). A consumer that never releases therefore gets correct
batches, only without the saving. A release that comes too late, from an earlier epoch's worker or twice,
can only make a buffer look busy, never free.
"""

from __future__ import annotations

import os
import secrets

import numpy as np
import torch

BUFFER = "phr.buffer"  # batch key: (worker, buffer, id) of the pooled buffers the batch's targets are in


def batch_tensor(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor, in shared memory inside a DataLoader worker (as `default_collate` allocates)."""
    if torch.utils.data.get_worker_info() is None:
        return torch.empty(shape, dtype=dtype)
    numel = int(np.prod(shape))
    storage = torch.empty(0, dtype=dtype)._typed_storage()._new_shared(numel)
    return torch.empty(0, dtype=dtype).new(storage).resize_(shape)


class BufferPool:
    """Reusable shared-memory buffers for the batches of one DataLoader's workers.

    Create it in the main process before the DataLoader starts its workers, and attach it to the
    dataset, which calls `take` in the workers. The consumer calls `release` on each batch's
    `BUFFER` entry once nothing reads the batch any more.

    Args:
        num_workers: the DataLoader's workers (a worker with a higher id gets no pooled buffers).
        max_buffers: pooled buffers per worker; a DataLoader keeps 2 batches per worker in flight
            (`prefetch_factor`), so a few more than that let a worker always find a released one.
    """

    def __init__(self, num_workers: int, max_buffers: int = 6):
        self.num_workers, self.max_buffers = num_workers, max_buffers
        # (worker, buffer) -> id of the last batch released from it; shared with the workers
        self.released = torch.zeros(max(num_workers, 1), max_buffers, dtype=torch.int64).share_memory_()
        self._worker: _WorkerBuffers | None = None  # the buffers of the worker process holding this copy

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_worker": None}  # a worker's buffers stay in that worker

    def take(self, specs: list[tuple[tuple[int, ...], torch.dtype]]) -> tuple[tuple[int, int, int] | None, list]:
        """Tensors of the given (shape, dtype)s for a batch to be written into, and the tag that releases them
        (None: not pooled, fresh memory). Call it in a DataLoader worker; elsewhere the tensors are fresh."""
        info = torch.utils.data.get_worker_info()
        if info is None or info.id >= self.num_workers:
            return None, [batch_tensor(shape, dtype) for shape, dtype in specs]
        if self._worker is None or self._worker.pid != os.getpid():
            self._worker = _WorkerBuffers()
        w, key = self._worker, tuple(specs)
        released = self.released[info.id].numpy()
        free = [i for i, k in enumerate(w.keys) if k == key and released[i] == w.sent[i]]
        if free:
            i = free[0]
        elif len(w.buffers) < self.max_buffers:
            i = len(w.buffers)
            w.buffers.append([batch_tensor(shape, dtype) for shape, dtype in specs])
            w.keys.append(key)
            w.sent.append(0)
        else:
            return None, [batch_tensor(shape, dtype) for shape, dtype in specs]
        w.sent[i] = secrets.randbits(62) + 1  # never 0, the table's initial value
        return (info.id, i, w.sent[i]), w.buffers[i]

    def release(self, tag) -> None:
        """The batch tagged `tag` (its `BUFFER` entry; None: not pooled) is no longer read: its worker may
        refill the buffers. Release a batch only when nothing reads its tensors any more."""
        if tag is not None:
            worker, i, batch_id = (int(x) for x in tag)
            # one aligned 8-byte store, after the step's last read of the batch: x86 keeps it behind those reads;
            # elsewhere the step's many lock operations and syncs since then order it
            self.released.numpy()[worker, i] = batch_id


class _WorkerBuffers:
    """One worker process's pooled buffers: their tensors, (shape, dtype)s and the id each last went out with."""

    def __init__(self):
        self.pid = os.getpid()
        self.buffers: list[list[torch.Tensor]] = []
        self.keys: list[tuple] = []
        self.sent: list[int] = []
