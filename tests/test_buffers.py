"""Recycled target buffers: reused only after the consumer released the batch they carried, never earlier."""

from __future__ import annotations

import types

import pytest
import torch
from conftest import REPO_ID, WRIST

from phrvla.buffers import BUFFER, BufferPool
from phrvla.policy.modeling_phrvla import TARGET, TARGET_MASK
from phrvla.targets import PHRDataset, TargetReader, TargetSpec, collate

SPEC = [((2, 3), torch.float16), ((2,), torch.bool)]


@pytest.fixture
def in_worker(monkeypatch):
    """Makes this process look like DataLoader worker 0."""
    monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda: types.SimpleNamespace(id=0))


def test_a_buffer_is_refilled_only_after_its_last_batch_was_released(in_worker):
    pool = BufferPool(num_workers=1, max_buffers=3)
    tag_a, a = pool.take(SPEC)
    tag_b, b = pool.take(SPEC)  # a not released: another buffer
    assert tag_a[:2] == (0, 0) and tag_b[:2] == (0, 1) and a[0].data_ptr() != b[0].data_ptr()
    assert a[0].is_shared() and a[0].shape == (2, 3) and a[1].dtype == torch.bool
    pool.release(tag_a)
    tag_c, c = pool.take(SPEC)
    assert tag_c[:2] == (0, 0) and tag_c[2] != tag_a[2] and c[0].data_ptr() == a[0].data_ptr()  # a's buffer again
    pool.release(tag_a)  # late or repeated: the id a went out with, not c's
    pool.release((0, 1, tag_b[2] + 1))  # an id b's buffer never carried
    tag_d, d = pool.take(SPEC)
    assert tag_d[:2] == (0, 2)  # neither buffer 0 (holding c) nor 1 (holding b) was freed by those
    pool.release(tag_b)
    tag_e, _ = pool.take([((4, 3), torch.float16), ((4,), torch.bool)])  # another shape: not b's buffer
    tag_f, f = pool.take(SPEC)
    assert tag_e is None and tag_f[:2] == (0, 1)  # at max_buffers other shapes get unpooled memory
    assert f[0].data_ptr() == b[0].data_ptr()
    tag_g, g = pool.take(SPEC)  # all three held: fresh shared memory, no tag
    assert tag_g is None and g[0].is_shared() and g[0].data_ptr() not in {a[0].data_ptr(), b[0].data_ptr()}


def test_outside_a_worker_nothing_is_pooled():
    tag, (t, m) = BufferPool(num_workers=2).take(SPEC)
    assert tag is None and not t.is_shared() and t.shape == (2, 3)


def _dataset(siglip_store, dataset_root, pool):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=3))
    return PHRDataset(LeRobotDataset(REPO_ID, root=dataset_root), reader, buffers=pool), reader


def _check(batch, reader):
    for b, index in enumerate(batch["index"].tolist()):
        want, want_mask = reader(index)
        assert torch.equal(batch[TARGET][b], want) and torch.equal(batch[TARGET_MASK][b], want_mask)


BATCHES = [[(7 * k + j) % 24 for j in range(4)] for k in range(16)]  # every row, episode ends included


def test_released_buffers_are_reused_by_the_workers_with_the_right_targets(siglip_store, dataset_root):
    pool = BufferPool(num_workers=2, max_buffers=4)
    ds, reader = _dataset(siglip_store, dataset_root, pool)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=BATCHES, num_workers=2, collate_fn=collate)
    ids = {}  # (worker, buffer) -> ids of the batches it carried
    for batch in loader:
        _check(batch, reader)  # a reused buffer holds this batch's targets and masks, nothing stale
        worker, i, batch_id = batch[BUFFER]
        ids.setdefault((worker, i), []).append(batch_id)
        pool.release(batch[BUFFER])
    assert sum(map(len, ids.values())) == len(BATCHES)  # every batch came in a pooled buffer
    assert len(ids) <= 2 * 4 and max(map(len, ids.values())) >= 2  # so the buffers were reused


def test_batches_the_consumer_holds_are_never_overwritten(siglip_store, dataset_root):
    pool = BufferPool(num_workers=2, max_buffers=2)
    ds, reader = _dataset(siglip_store, dataset_root, pool)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=BATCHES, num_workers=2, collate_fn=collate)
    held = list(loader)  # nothing released
    for batch in held:
        _check(batch, reader)
    assert sum(BUFFER in b for b in held) == 2 * 2  # the pooled ones; the rest went to fresh memory


def test_spawned_workers_reuse_released_buffers_over_two_epochs(siglip_store):
    # spawn pickles the pool into each worker (fork copies it); a second epoch's new workers must not take
    # the first epoch's buffers or ids for their own
    from phrvla.bench.train import _as_is, _TargetsOnly

    pool = BufferPool(num_workers=2, max_buffers=4)
    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=3))
    ds = _TargetsOnly(reader, 24, pool)
    loader = torch.utils.data.DataLoader(
        ds, batch_sampler=BATCHES, num_workers=2, collate_fn=_as_is, multiprocessing_context="spawn"
    )
    for _ in range(2):
        ids = {}
        for indices, batch in zip(BATCHES, loader, strict=True):
            for b, index in enumerate(indices):
                want, want_mask = reader(index)
                assert torch.equal(batch[TARGET][b], want) and torch.equal(batch[TARGET_MASK][b], want_mask)
            worker, i, batch_id = batch[BUFFER]
            ids.setdefault((worker, i), []).append(batch_id)
            pool.release(batch[BUFFER])
        assert sum(map(len, ids.values())) == len(BATCHES) and max(map(len, ids.values())) >= 2
