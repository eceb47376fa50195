"""Targets read for a frame equal the store's rows for that frame's horizon, masked at episode ends."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import zarr
from conftest import FRONT, REPO_ID, WRIST, precompute

from phrvla.errors import PhrvlaError
from phrvla.policy.modeling_phrvla import TARGET, TARGET_MASK
from phrvla.targets import PHRDataset, TargetReader, TargetSpec, control_pairing

# fixture episodes: rows 0-6, 7-18, 19-23


def _rows(store, cam, name):
    return zarr.open_group(store, mode="r")[cam][name][:].astype(np.float32)


def test_dynamics_stride_one_is_the_stored_deltas_and_stops_at_the_episode_end(siglip_store):
    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=3))
    target, mask = reader(5)  # episode 0 ends at row 6: only step 1 (6 - 5) is inside
    assert target.shape == (3, 16, 32) and mask.tolist() == [True, False, False]
    patch = _rows(siglip_store, WRIST, "patch")
    np.testing.assert_array_equal(target[0].numpy(), _rows(siglip_store, WRIST, "delta_patch")[5])
    np.testing.assert_allclose(target[0].numpy(), patch[6] - patch[5], atol=2e-3)  # s[t+1] - s[t]
    assert torch.all(target[1:] == 0)  # never the next episode's rows
    target, mask = reader(8)
    assert mask.all()
    np.testing.assert_allclose(target.numpy(), patch[9:12] - patch[8:11], atol=2e-3)


def test_dynamics_with_a_stride_differences_horizon_frames(siglip_store):
    reader = TargetReader(siglip_store, TargetSpec(cameras=(FRONT,), horizon=3, stride=2))
    target, mask = reader(13)  # offsets 2, 4, 6 -> rows 15, 17, 19; episode 1 ends at 18
    patch = _rows(siglip_store, FRONT, "patch")
    assert mask.tolist() == [True, True, False]
    np.testing.assert_array_equal(target[0].numpy(), patch[15] - patch[13])
    np.testing.assert_array_equal(target[1].numpy(), patch[17] - patch[15])
    assert torch.all(target[2] == 0)


def test_absolute_patches_with_a_stride_are_the_horizon_frames_latents(siglip_store):
    patch = _rows(siglip_store, FRONT, "patch")
    strided = TargetReader(siglip_store, TargetSpec(cameras=(FRONT,), target_type="absolute", horizon=3, stride=2))
    target, mask = strided(13)  # offsets 2, 4, 6 -> rows 15, 17, 19; episode 1 ends at 18
    assert mask.tolist() == [True, True, False]
    np.testing.assert_array_equal(target[:2].numpy(), patch[[15, 17]])
    assert torch.all(target[2] == 0)
    target, mask = TargetReader(siglip_store, TargetSpec(cameras=(FRONT,), target_type="absolute", horizon=3))(15)
    assert mask.all()
    np.testing.assert_array_equal(target.numpy(), patch[16:19])  # s[t+1], s[t+2], s[t+3]


def test_absolute_mean_multicam_concatenates_cameras(siglip_store):
    reader = TargetReader(
        siglip_store, TargetSpec(cameras=(WRIST, FRONT), granularity="mean", target_type="absolute", horizon=3)
    )
    assert reader.shape == (3, 2, 32)
    target, mask = reader(20)  # rows 21, 22, 23; episode 2 ends at 23
    assert mask.all()
    np.testing.assert_array_equal(target[:, 0].numpy(), _rows(siglip_store, WRIST, "mean")[21:24])
    np.testing.assert_array_equal(target[:, 1].numpy(), _rows(siglip_store, FRONT, "mean")[21:24])
    _, mask = reader(23)  # the last frame of the dataset: nothing ahead
    assert not mask.any()


def test_bytes_per_sample(siglip_store, tmp_path, dataset_root, siglip_dir):
    dyn = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=5))
    assert dyn.bytes_per_sample() == 5 * 16 * 32 * 2  # five stored delta rows of float16
    both = TargetReader(siglip_store, TargetSpec(cameras=(WRIST, FRONT), target_type="absolute", horizon=5))
    assert both.bytes_per_sample() == 5 * 32 * 32 * 2  # rows t+1..t+5 of two cameras' patches (was: t too)
    strided = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=3, stride=3))
    assert strided.bytes_per_sample() == 4 * 16 * 32 * 2  # rows t, t+3, t+6, t+9 (was: the window t..t+9)
    read = []
    real = strided.arrays[WRIST].read_rows
    strided.arrays[WRIST].read_rows = lambda rows: read.append(list(rows)) or real(rows)
    strided(7)  # episode 1 (rows 7-18) holds every step
    assert read == [[7, 10, 13, 16]]  # what the reader really reads
    absolute = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), target_type="absolute", horizon=3, stride=3))
    assert absolute.bytes_per_sample() == 3 * 16 * 32 * 2  # rows t+3, t+6, t+9
    wide = tmp_path / "f32.zarr"
    args = ["--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir]
    assert precompute(*args, "--out", wide, "--dtype", "float32", "--episodes", "0") == 0
    dyn32 = TargetReader(wide, TargetSpec(cameras=(WRIST,), horizon=5))
    assert dyn32.bytes_per_sample() == 5 * 16 * 32 * 4  # was: counted as float16, half the bytes read


def test_dataset_join_adds_the_targets_of_each_sample(siglip_store, dataset_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=2))
    ds = PHRDataset(LeRobotDataset(REPO_ID, root=dataset_root, delta_timestamps={"action": [0.0, 0.1, 0.2]}), reader)
    loader = torch.utils.data.DataLoader(
        ds, batch_size=4, num_workers=2, shuffle=True, generator=torch.Generator().manual_seed(0)
    )
    batch = next(iter(loader))
    assert batch[TARGET].shape == (4, 2, 16, 32) and batch[TARGET_MASK].shape == (4, 2)
    for b, index in enumerate(batch["index"].tolist()):
        want, want_mask = reader(index)
        assert torch.equal(batch[TARGET][b], want) and torch.equal(batch[TARGET_MASK][b], want_mask)
    assert batch["action"].shape == (4, 3, 4)


def test_the_shuffle_control_is_a_permutation_fixed_by_its_seed():
    rows = np.arange(200) + 50
    paired = control_pairing(rows, seed=4).numpy()
    assert sorted(paired) == list(rows)  # every row's targets used once
    assert np.array_equal(control_pairing(rows, seed=4).numpy(), paired)  # the same pairing on every process
    assert not np.array_equal(control_pairing(rows, seed=5).numpy(), paired)
    assert np.mean(paired == rows) < 0.05  # shuffled (a uniform permutation keeps about 1 in place)


def test_shuffled_dataset_reads_the_paired_rows_targets(siglip_store, dataset_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=2))
    ds = PHRDataset(LeRobotDataset(REPO_ID, root=dataset_root), reader, shuffle_seed=1)
    assert sorted(ds.target_rows.tolist()) == list(range(24))  # the fixture's rows, each once
    for i in (0, 8, 20):
        item, (want, want_mask) = ds[i], reader(int(ds.target_rows[i]))
        assert torch.equal(item[TARGET], want) and torch.equal(item[TARGET_MASK], want_mask)


def test_reader_and_dataset_refuse_what_the_store_lacks(tmp_path, siglip_store, dataset_root, siglip_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with pytest.raises(PhrvlaError, match="camera 'observation.images.top' is not in target store"):
        TargetReader(siglip_store, TargetSpec(cameras=("observation.images.top",)))
    with pytest.raises(PhrvlaError, match="--granularity must be one of"):
        TargetSpec(cameras=(WRIST,), granularity="pixel")
    partial = tmp_path / "partial.zarr"
    args = ["--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir]
    assert precompute(*args, "--out", partial, "--episodes", "0") == 0
    reader = TargetReader(partial, TargetSpec(cameras=(WRIST,)))
    with pytest.raises(PhrvlaError, match=r"episodes \[1, 2\] are not complete"):
        PHRDataset(LeRobotDataset(REPO_ID, root=dataset_root), reader)
    PHRDataset(LeRobotDataset(REPO_ID, root=dataset_root, episodes=[0]), reader)  # the complete one is fine


def test_patch_dynamics_multicam_puts_each_camera_in_its_token_block(siglip_store):
    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST, FRONT), horizon=2))
    target, mask = reader(8)  # rows 8, 9 of the stored deltas, both inside episode 1
    assert target.shape == (2, 32, 32) and mask.all()
    np.testing.assert_array_equal(target[:, :16].numpy(), _rows(siglip_store, WRIST, "delta_patch")[8:10])
    np.testing.assert_array_equal(target[:, 16:].numpy(), _rows(siglip_store, FRONT, "delta_patch")[8:10])


def test_batched_targets_equal_per_sample_reads_with_any_collate(siglip_store, dataset_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from phrvla.targets import collate

    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST, FRONT), horizon=4))
    ds = PHRDataset(LeRobotDataset(REPO_ID, root=dataset_root), reader, shuffle_seed=3)
    indices = [5, 17, 0, 23, 8]  # near episode ends too: masked steps must be zero, not stale memory
    batches = [
        next(iter(torch.utils.data.DataLoader(ds, batch_sampler=[indices], num_workers=w, collate_fn=fn)))
        for w, fn in ((0, collate), (2, collate), (0, None))  # None: torch's default_collate
    ]
    for batch in batches:
        assert batch[TARGET].shape == (5, 4, 32, 32) and batch[TARGET].dtype == torch.float16
        for b, i in enumerate(indices):
            want, want_mask = reader(int(ds.target_rows[i]))  # shuffled: another sample's targets
            assert torch.equal(batch[TARGET][b], want) and torch.equal(batch[TARGET_MASK][b], want_mask)
        assert batch["index"].tolist() == indices
    assert not batches[0][TARGET_MASK].all() and batches[0][TARGET].abs().sum() > 0


def test_read_batch_equals_per_sample_reads_for_computed_targets(siglip_store):
    # stride 2 computes float32 differences; the batch must hold the same values and masks as single reads
    reader = TargetReader(siglip_store, TargetSpec(cameras=(WRIST,), horizon=3, stride=2))
    indices = [0, 4, 18, 22]  # 4 and 22 run past their episodes' ends
    batch = reader.read_batch(indices)
    target, mask = batch[TARGET], batch[TARGET_MASK]
    assert target.shape == (4, 3, 16, 32) and target.dtype == torch.float32
    for b, i in enumerate(indices):
        want, want_mask = reader(i)
        assert torch.equal(target[b], want) and torch.equal(mask[b], want_mask)
    assert mask[0].all() and not mask[1].all() and mask[1, 0]
