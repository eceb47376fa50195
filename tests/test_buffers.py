"""Recycled target buffers: reused only after the consumer released the batch they carried, never earlier."""

from __future__ import annotations

import pickle
import types

import pytest
import torch
from conftest import REPO_ID, WRIST

from phrvla.buffers import BUFFER, BufferPool, for_transport, pooled_loader
from phrvla.errors import PhrvlaError
from phrvla.policy.modeling_phrvla import TARGET, TARGET_MASK
from phrvla.targets import PHRDataset, TargetReader, TargetSpec, collate

SPEC = [((2, 3), torch.float16), ((2,), torch.bool)]


@pytest.fixture
def in_worker(monkeypatch):
    """Makes this process look like DataLoader worker 0."""
    monkeypatch.setattr(torch.utils.data, "get_worker_info", lambda: types.SimpleNamespace(id=0))


def test_a_buffer_is_refilled_only_after_its_last_batch_was_released(in_worker):
    pool = BufferPool(num_workers=1, specs=SPEC, max_buffers=3)
    pool.install(0)
    tag_a, a = pool.take(SPEC)
    tag_b, b = pool.take(SPEC)  # a not released: another buffer
    assert tag_a[1:3] == (0, 0) and tag_b[1:3] == (0, 1) and a[0].data_ptr() != b[0].data_ptr()
    assert a[0].is_shared() and a[0].shape == (2, 3) and a[1].dtype == torch.bool
    pool.release(tag_a)
    tag_c, c = pool.take(SPEC)
    assert tag_c[1:3] == (0, 0) and tag_c[3] != tag_a[3] and c[0].data_ptr() == a[0].data_ptr()  # a's buffer again
    pool.release(tag_a)  # late or repeated: the id a went out with, not c's
    pool.release((tag_b[0], 0, 1, tag_b[3] + 1))  # an id b's buffer never carried
    pool.release((tag_b[0] + 1, 0, 1, tag_b[3]))  # b's id, but another pool's
    tag_d, _ = pool.take(SPEC)
    assert tag_d[1:3] == (0, 2)  # neither buffer 0 (holding c) nor 1 (holding b) was freed by those
    pool.release(tag_b)
    tag_e, e = pool.take([((4, 3), torch.float16), ((4,), torch.bool)])  # another shape: plain shared memory
    tag_f, f = pool.take(SPEC)
    assert tag_e is None and e[0].shape == (4, 3) and e[0].is_shared()
    assert tag_f[1:3] == (0, 1) and f[0].data_ptr() == b[0].data_ptr()
    tag_g, g = pool.take(SPEC)  # all three held: plain shared memory, no tag
    assert tag_g is None and g[0].is_shared() and g[0].data_ptr() not in {a[0].data_ptr(), b[0].data_ptr()}


def test_a_pooled_batch_travels_as_its_buffers_id(in_worker):
    pool = BufferPool(num_workers=1, specs=SPEC, max_buffers=2)
    pool.install(0)
    tag, (t, m) = pool.take(SPEC)
    t.copy_(torch.arange(6.0).view(2, 3))
    m.copy_(torch.tensor([True, False]))
    sent = pickle.dumps(for_transport({TARGET_MASK: m, TARGET: t, BUFFER: tag}))  # any order of the keys
    assert len(sent) < 300  # no tensor data and no storage inside
    got = pickle.loads(sent)  # in the process that made the pool: views of its own buffers
    assert torch.equal(got[TARGET], torch.arange(6.0).view(2, 3).half()) and got[TARGET_MASK].tolist() == [True, False]
    assert got[TARGET].data_ptr() == t.data_ptr() and got[BUFFER] == tag
    other = torch.ones(2, 3, dtype=torch.float16)  # not the buffer: sent as a tensor, whatever its shape
    got = pickle.loads(pickle.dumps(for_transport({TARGET: t, "row": t[0], "other": other, BUFFER: tag})))
    assert torch.equal(got["other"], other) and got["other"].data_ptr() != t.data_ptr()
    assert torch.equal(got["row"], t[0]) and got[TARGET].data_ptr() == t.data_ptr()


def test_a_buffer_whose_read_failed_is_free_again(in_worker, siglip_store, monkeypatch):
    reader = _reader(siglip_store)
    pool = BufferPool(num_workers=1, specs=reader.batch_specs(2), max_buffers=1)
    pool.install(0)

    def broken(*args):
        raise OSError("disk gone")

    with monkeypatch.context() as m:
        m.setattr(reader, "read_into", broken)
        with pytest.raises(OSError):
            reader.read_batch([0, 1])
    batch = reader.read_batch([0, 1])  # the only buffer again, not plain memory
    assert BUFFER in batch and batch[BUFFER][1:3] == (0, 0)


def test_too_little_shared_memory_for_the_pool_warns_and_trains_without_it(monkeypatch, caplog, siglip_store):
    import phrvla.buffers

    def no_shm(*args):
        raise RuntimeError("unable to allocate shared memory(shm) for file </torch_1_2>: No space left on device (28)")

    monkeypatch.setattr(phrvla.buffers, "_shared", no_shm)
    with pytest.raises(PhrvlaError, match=r"need 2 MB of shared memory \(/dev/shm\) and could not get it \(unable"):
        BufferPool(num_workers=2, specs=[((1000, 250), torch.float16)], max_buffers=2)  # 2 x 2 x 500 kB
    reader = _reader(siglip_store)
    with caplog.at_level("WARNING", logger="phrvla"):
        loader, pool = pooled_loader(reader, reader.batch_specs(4), num_workers=2, batch_size=4)
    assert pool is None and loader.num_workers == 2 and loader.worker_init_fn is None
    assert "targets travel without recycled buffers" in caplog.text and "No space left on device" in caplog.text


def _reader(siglip_store):
    return TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=3))


def _check(batch, reader):
    for b, index in enumerate(batch["index"].tolist()):
        want, want_mask = reader(index)
        assert torch.equal(batch[TARGET][b], want) and torch.equal(batch[TARGET_MASK][b], want_mask)


BATCHES = [[(7 * k + j) % 24 for j in range(4)] for k in range(16)]  # every row, episode ends included


def _phr_loader(siglip_store, dataset_root, max_buffers, **kw):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    reader = _reader(siglip_store)
    ds = PHRDataset(LeRobotDataset(REPO_ID, root=dataset_root), reader)
    loader, pool = pooled_loader(
        ds, reader.batch_specs(4), max_buffers, batch_sampler=BATCHES, num_workers=2, collate_fn=collate, **kw
    )
    return loader, pool, reader


def test_released_buffers_are_reused_by_the_workers_with_the_right_targets(siglip_store, dataset_root):
    loader, pool, reader = _phr_loader(siglip_store, dataset_root, max_buffers=3)
    ids = {}  # (worker, buffer) -> ids of the batches it carried
    for batch in loader:
        _check(batch, reader)  # a reused buffer holds this batch's targets and masks, nothing stale
        _, worker, i, batch_id = batch[BUFFER]
        assert batch[TARGET].data_ptr() == pool.tensors[0][worker, i].data_ptr()  # the pool's own memory
        ids.setdefault((worker, i), []).append(batch_id)
        pool.release(batch[BUFFER])
    assert sum(map(len, ids.values())) == len(BATCHES)  # every batch came in a pooled buffer
    assert len(ids) <= 2 * 3 and max(map(len, ids.values())) >= 2  # so the buffers were reused


def test_batches_the_consumer_holds_are_never_overwritten(siglip_store, dataset_root):
    loader, pool, reader = _phr_loader(siglip_store, dataset_root, max_buffers=2)
    held = list(loader)  # nothing released
    for batch in held:
        _check(batch, reader)
    assert sum(BUFFER in b for b in held) == 2 * 2  # the pooled ones; the rest went to plain shared memory


def test_spawned_workers_reuse_released_buffers_over_two_epochs(siglip_store):
    # spawn pickles the pool into each worker (fork copies it); the persistent workers keep it across epochs
    from phrvla.bench.train import _TargetsOnly

    reader = _reader(siglip_store)
    loader, pool = pooled_loader(
        _TargetsOnly(reader, 24), reader.batch_specs(4), 3, batch_sampler=BATCHES, num_workers=2,
        collate_fn=collate, multiprocessing_context="spawn",
    )  # fmt: skip
    for _ in range(2):
        ids = {}
        for indices, batch in zip(BATCHES, loader, strict=True):
            for b, index in enumerate(indices):
                want, want_mask = reader(index)
                assert torch.equal(batch[TARGET][b], want) and torch.equal(batch[TARGET_MASK][b], want_mask)
            _, worker, i, batch_id = batch[BUFFER]
            ids.setdefault((worker, i), []).append(batch_id)
            pool.release(batch[BUFFER])
        assert sum(map(len, ids.values())) == len(BATCHES) and max(map(len, ids.values())) >= 2


def test_without_workers_or_targets_nothing_is_pooled(siglip_store):
    reader = _reader(siglip_store)
    loader, pool = pooled_loader(reader, reader.batch_specs(4), num_workers=0)
    assert pool is None and not loader.persistent_workers
    batch = reader.read_batch([0, 1])  # in this process: plain memory, no tag
    assert BUFFER not in batch and not batch[TARGET].is_shared()
    with pytest.raises(ValueError, match="worker_init_fn is the pool's"):
        pooled_loader(reader, reader.batch_specs(4), num_workers=2, worker_init_fn=print)
