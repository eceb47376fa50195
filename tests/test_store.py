"""The store's layout and metadata, read with plain zarr and dask (no phrvla code)."""

from __future__ import annotations

import json
from pathlib import Path

import dask.array as da
import numpy as np
import pytest
import zarr
from conftest import FRONT, LENGTHS, REPO_ID, WRIST, precompute

from phrvla import tiny
from phrvla.dataset import LeRobotSource
from phrvla.errors import PhrvlaError
from phrvla.store import DamagedStoreError, StoreLayout, TargetStore


def test_store_opens_with_plain_zarr_and_dask(siglip_store):
    g = zarr.open_group(siglip_store, mode="r")
    n = sum(LENGTHS)
    assert g.attrs["format"] == "phrvla-targets" and g.attrs["format_version"] == 3
    assert sorted(g.attrs["cameras"]) == sorted([WRIST, FRONT])
    for cam in (WRIST, FRONT):
        assert g[cam]["patch"].shape == g[cam]["delta_patch"].shape == (n, 16, 32)
        assert g[cam]["mean"].shape == g[cam]["delta_mean"].shape == (n, 32)
        assert g[cam]["patch"].dtype == np.float16
        x = da.from_zarr(str(siglip_store), component=f"{cam}/patch")
        np.testing.assert_array_equal(x[3:9].compute(), g[cam]["patch"][3:9])
    np.testing.assert_array_equal(g["meta"]["episode_index"][:], [0, 1, 2])
    np.testing.assert_array_equal(g["meta"]["first_index"][:], np.cumsum([0] + LENGTHS[:-1]))
    np.testing.assert_array_equal(g["meta"]["last_index"][:], np.cumsum(LENGTHS) - 1)
    assert g["meta"]["complete"][:].tolist() == [True, True, True]


def test_compression_chunks_and_shards_are_as_configured(siglip_store):
    meta = json.loads((siglip_store / WRIST / "patch" / "zarr.json").read_text())
    assert meta["chunk_grid"]["configuration"]["chunk_shape"] == [8, 16, 32]  # the shard
    sharding = meta["codecs"][0]
    assert sharding["name"] == "sharding_indexed"
    assert sharding["configuration"]["chunk_shape"] == [4, 16, 32]
    blosc = [c for c in sharding["configuration"]["codecs"] if c["name"] == "blosc"][0]["configuration"]
    assert (blosc["cname"], blosc["shuffle"], blosc["typesize"]) == ("lz4", "shuffle", 2)
    assert meta["fill_value"] == "NaN"


def test_root_attributes_record_dataset_and_encoder(siglip_store, dataset_root, siglip_dir):
    a = zarr.open_group(siglip_store, mode="r").attrs
    src = LeRobotSource(REPO_ID, dataset_root)
    assert a["dataset"]["fingerprint"] == src.fingerprint()
    assert a["dataset"]["repo_id"] == REPO_ID and a["dataset"]["total_frames"] == sum(LENGTHS)
    e = a["encoder"]
    assert e["name"] == "siglip" and e["source"] == "local" and e["resolved_path"] == str(siglip_dir.resolve())
    assert e["weights_sha256"].startswith("sha256:") and len(e["weights_sha256"]) == 71
    assert e["random_init"] is True  # the fixture model is untrained and the store says so
    assert (e["image_size"], e["patch_size"], e["patch_grid"], e["dim"]) == ([32, 32], 8, [4, 4], 32)
    assert a["dtype"] == "float16" and a["phrvla_version"] and a["created"]


def test_a_dataset_given_by_root_alone_is_named_after_its_directory(tmp_path, dataset_root, siglip_dir, capsys):
    out = tmp_path / "s.zarr"
    assert precompute("--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir, "--out", out) == 0
    recorded = zarr.open_group(out, mode="r").attrs["dataset"]
    assert recorded["repo_id"] == dataset_root.name and recorded["root"] == str(dataset_root.resolve())
    assert recorded["fingerprint"] == LeRobotSource(REPO_ID, dataset_root).fingerprint()  # the same dataset

    out = tmp_path / "d.zarr"  # the directory as --dataset: the same (was: looked for on the hub)
    assert precompute("--dataset", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir, "--out", out) == 0
    assert zarr.open_group(out, mode="r").attrs["dataset"] == recorded
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:  # neither: argparse's usage line and one error line
        precompute("--encoder", "siglip", "--encoder-path", siglip_dir, "--out", tmp_path / "t.zarr")
    assert exit_.value.code == 2 and "pass --dataset REPO_ID" in capsys.readouterr().err
    assert not (tmp_path / "t.zarr").exists()


def test_a_dataset_smolvla_cannot_train_on_is_computed_with_a_warning(tmp_path, dataset_root, siglip_dir, capsys):
    import shutil

    root = Path(shutil.copytree(dataset_root, tmp_path / "ds"))
    info = json.loads((root / "meta" / "info.json").read_text())
    info["features"]["observation.joints"] = info["features"].pop("observation.state")  # another name for it
    (root / "meta" / "info.json").write_text(json.dumps(info))
    args = ["--root", root, "--encoder", "siglip", "--encoder-path", siglip_dir, "--episodes", "0"]
    assert precompute(*args, "--out", tmp_path / "s.zarr") == 0
    assert "the dataset has no 'observation.state' feature, which SmolVLA needs" in capsys.readouterr().err


def test_weights_hash_changes_with_the_weights(tmp_path, siglip_dir):
    from phrvla import tiny
    from phrvla.encoders.base import weights_sha256

    other = tiny.build_siglip(tmp_path / "other", seed=1)
    assert weights_sha256(other) != weights_sha256(siglip_dir)
    assert weights_sha256(tiny.build_siglip(tmp_path / "same", seed=0)) == weights_sha256(siglip_dir)


def test_episodes_not_computed_are_nan_and_incomplete(tmp_path, dataset_root, siglip_dir):
    out = tmp_path / "partial.zarr"
    rc = precompute(
        "--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir,
        "--out", out, "--episodes", "0,2", "--chunk-rows", 4, "--shard-rows", 8,
    )  # fmt: skip
    assert rc == 0
    g = zarr.open_group(out, mode="r")
    assert g["meta"]["complete"][:].tolist() == [True, False, True]
    p = g[WRIST]["patch"][:]
    first, last = LENGTHS[0], LENGTHS[0] + LENGTHS[1] - 1
    assert np.isnan(p[first : last + 1]).all()
    assert np.isfinite(p[:first]).all() and np.isfinite(p[last + 1 :]).all()
    store = TargetStore.open(out)
    assert store.filled_rows().sum() == LENGTHS[0] + LENGTHS[2]
    # a later run fills in the missing episode only
    rc = precompute(
        "--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir,
        "--out", out, "--chunk-rows", 4, "--shard-rows", 8,
    )  # fmt: skip
    assert rc == 0
    assert zarr.open_group(out, mode="r")["meta"]["complete"][:].tolist() == [True, True, True]
    np.testing.assert_array_equal(zarr.open_group(out, mode="r")[WRIST]["patch"][:first], p[:first])


def test_read_only_store_refuses_writes(siglip_store):
    store = TargetStore.open(siglip_store, mode="r")
    with pytest.raises(PhrvlaError, match="read-only"):
        store.mark_complete([0])


def test_newer_format_version_is_refused(tmp_path, siglip_store):
    import shutil

    copy = tmp_path / "newer.zarr"
    shutil.copytree(siglip_store, copy)
    g = zarr.open_group(copy, mode="r+")
    g.attrs["format_version"] = 99
    with pytest.raises(PhrvlaError, match="newer than this phrvla reads"):
        TargetStore.open(copy)


def test_root_attributes_without_dataset_or_encoder_are_damage(tmp_path, siglip_store):
    import shutil

    copy = tmp_path / "bare.zarr"
    shutil.copytree(siglip_store, copy)
    g = zarr.open_group(copy, mode="r+")
    del g.attrs["dataset"], g.attrs["encoder"]
    with pytest.raises(
        DamagedStoreError, match=f"^target store {copy} is damaged: its root attributes lack dataset, encoder;"
    ):
        TargetStore.open(copy)


def test_layout_rejects_bad_values():
    with pytest.raises(PhrvlaError, match=r"--shard-rows \(8\) must be a multiple of --chunk-rows \(3\)"):
        StoreLayout(chunk_rows=3, shard_rows=8)
    with pytest.raises(PhrvlaError, match=r"^--dtype \(the storage dtype\) must be float16 or float32"):
        StoreLayout(dtype="bfloat16")


def _unit_attrs(num_patches: int, dim: int) -> dict:
    """Root attributes of a store made here by hand: a stand-in dataset identity and a synthetic encoder."""
    from phrvla.store import ROOT_TABLES

    return {"dataset": dict.fromkeys(ROOT_TABLES["dataset"], 0), "encoder": tiny.synthetic_encoder(num_patches, dim)}


@pytest.mark.parametrize(("cname", "clevel"), [("lz4", 5), ("zstd", 3)])
def test_compressor_choice_reaches_the_arrays_and_the_layout_attribute(tmp_path, cname, clevel):
    from phrvla.dataset import Episode

    eps = [Episode(0, 0, 9, ())]
    store = TargetStore.create(
        tmp_path / "s.zarr", attrs=_unit_attrs(4, 8), episodes=eps, num_frames=10, cameras=["cam"],
        num_patches=4, dim=8, layout=StoreLayout(cname=cname),
    )  # fmt: skip
    for name in ("patch", "mean"):
        meta = json.loads((tmp_path / "s.zarr" / "cam" / name / "zarr.json").read_text())
        codecs = meta["codecs"][0]["configuration"]["codecs"] if name == "patch" else meta["codecs"]
        blosc = [c for c in codecs if c["name"] == "blosc"][0]["configuration"]
        assert (blosc["cname"], blosc["clevel"]) == (cname, clevel)
    assert (store.layout.cname, store.layout.clevel) == (cname, clevel)
    with pytest.raises(PhrvlaError, match="--compressor must be one of"):
        StoreLayout(cname="gzip")


def test_a_new_store_writes_its_completion_flags(tmp_path, dataset_root):
    from phrvla.inspect import check_store

    src = LeRobotSource(REPO_ID, dataset_root)
    store = TargetStore.create(
        tmp_path / "new.zarr", attrs={**_unit_attrs(4, 8), "dataset": src.identity()}, episodes=src.episodes,
        num_frames=src.total_frames, cameras=[WRIST], num_patches=4, dim=8, layout=StoreLayout(),
    )  # fmt: skip
    assert (store.path / "meta" / "complete" / "c" / "0").is_file()  # all False, yet written: a lost one is damage
    assert check_store(store, src) == []


def test_a_camera_named_like_the_stores_own_group_is_refused_before_anything_is_written(tmp_path):
    from phrvla.dataset import Episode

    with pytest.raises(PhrvlaError, match="a camera named 'meta' cannot be stored: the store keeps its episode table"):
        TargetStore.create(
            tmp_path / "s.zarr",
            attrs=_unit_attrs(4, 8),
            episodes=[Episode(0, 0, 9, ())],
            num_frames=10,
            cameras=["observation.images.wrist", "meta"],
            num_patches=4,
            dim=8,
            layout=StoreLayout(),
        )  # fmt: skip  (was: zarr's ContainsGroupError traceback)
    assert list(tmp_path.iterdir()) == []


def test_an_episode_is_marked_complete_only_after_its_rows_reach_the_disk(
    tmp_path, dataset_root, siglip_dir, monkeypatch
):
    import os

    events, real_fsync, real_setitem = [], os.fsync, zarr.Array.__setitem__

    def fsync(fd):
        events.append(("fsync", Path(os.readlink(f"/proc/self/fd/{fd}"))))
        return real_fsync(fd)

    def setitem(array, key, value):
        if array.path == "meta/complete":
            events.append(("flags", set(np.flatnonzero(value).tolist())))
        return real_setitem(array, key, value)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(zarr.Array, "__setitem__", setitem)
    out = tmp_path / "s.zarr"
    args = ["--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir]
    assert precompute(*args, "--out", out, "--chunk-rows", "4", "--shard-rows", "8") == 0
    monkeypatch.undo()
    store = TargetStore.open(out)

    def shards(episode) -> set[Path]:  # the shard files holding the episode's rows, in every array
        return {
            out / cam / name / "c" / str(k) / "0" / ("0" if name.endswith("patch") else "")
            for cam in store.cameras
            for name in ("patch", "mean", "delta_patch", "delta_mean")
            for k in range(episode.first // 8, episode.last // 8 + 1)
        }

    synced, done = set(), set()
    for kind, what in events:
        if kind == "fsync":
            synced.add(what)
            continue
        for position in what - done:  # was: flags written with the rows still in the page cache only
            assert shards(store.episodes()[position]) <= synced, position
        done |= what
    assert done == {0, 1, 2}
    flags = out / "meta" / "complete" / "c" / "0"
    last = max(i for i, (kind, _) in enumerate(events) if kind == "flags")
    after = [what for _, what in events[last + 1 :]]
    assert flags in after and flags.parent in after  # then the flags, and the directory of the rename
