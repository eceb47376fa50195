"""Cameras stored as images (PNG in the data files) are read, encoded and guarded like video cameras."""

from __future__ import annotations

import io
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from conftest import FRONT, LENGTHS, REPO_ID, WRIST, copy_tree, inspect, precompute
from test_latents import _frames_via_lerobot_dataset, _siglip_reference

from phrvla import tiny
from phrvla.dataset import LeRobotSource
from phrvla.store import TargetStore


def _args(root, siglip_dir, out):
    return ["--dataset", REPO_ID, "--root", root, "--encoder", "siglip", "--encoder-path", siglip_dir, "--out", out]


def test_image_camera_latents_match_a_direct_forward(tmp_path, image_dataset_root, siglip_dir):
    out = tmp_path / "s.zarr"
    assert precompute(*_args(image_dataset_root, siglip_dir, out), "--batch-size", 5) == 0
    g = zarr.open_group(out, mode="r")
    assert g.attrs["cameras"] == [WRIST, FRONT]  # every camera by default, images and video (was: video only)
    for cam in (WRIST, FRONT):
        ref = _siglip_reference(siglip_dir, _frames_via_lerobot_dataset(image_dataset_root, cam))
        assert g[cam]["patch"].shape == ref.shape == (sum(LENGTHS), 16, 32)
        np.testing.assert_allclose(g[cam]["patch"][:].astype(np.float32), ref, rtol=2e-3, atol=2e-3)
        assert np.abs(ref[1:] - ref[:-1]).max() > 0.05  # the frames differ: a shifted row would fail
    assert inspect(out, "--check") == 0


def test_images_changed_in_place_are_refused_a_copied_dataset_is_not(tmp_path, siglip_dir, capsys):
    spec = tiny.SyntheticSpec(episode_lengths=LENGTHS, cameras={WRIST: (64, 64)}, image_cameras=(WRIST,))
    root = tmp_path / "ds"
    tiny.make_dataset(root, repo_id=REPO_ID, spec=spec)
    out = tmp_path / "s.zarr"
    assert precompute(*_args(root, siglip_dir, out)) == 0
    store = TargetStore.open(out)
    assert store.changed_frames(LeRobotSource(REPO_ID, copy_tree(root, tmp_path / "copy"))) == []

    redone = tmp_path / "redone"  # the same episodes, lengths, tasks and info.json; other images
    tiny.make_dataset(redone, repo_id=REPO_ID, spec=tiny.SyntheticSpec(**{**spec.__dict__, "seed": 1}))
    assert store.changed_frames(LeRobotSource(REPO_ID, redone)) == [0, 1, 2]
    assert inspect(out, "--check", "--root", redone) == 1
    printed = capsys.readouterr().out
    assert "episodes 0, 1, 2 were computed from other frames: their video or image files" in printed
    assert f"or {redone} is another recording than the store's dataset ({REPO_ID} at {root}, still there)" in printed
    shutil.rmtree(root)
    shutil.copytree(redone, root)  # re-recorded in place: the store's own dataset, whose frames changed
    assert inspect(out, "--check") == 1
    printed = capsys.readouterr().out
    assert "episodes 0, 1, 2 were computed from other frames" in printed and "another recording" not in printed


def _rewrite_images(path, rewrite) -> None:
    """Replaces the wrist camera's images in a data file: `rewrite(row, png_bytes)` gives each one's new bytes."""
    table = pq.read_table(path)
    column = table.column(WRIST).to_pylist()
    for row, image in enumerate(column):
        image["bytes"] = rewrite(row, image["bytes"])
    new = pa.array(column, type=table.schema.field(WRIST).type)
    pq.write_table(table.set_column(table.schema.get_field_index(WRIST), WRIST, new), path)


def _png(image) -> bytes:
    out = io.BytesIO()
    image.save(out, format="PNG")
    return out.getvalue()


def test_an_undecodable_image_fails_only_its_episode(tmp_path, image_dataset_root, siglip_dir, capsys):
    root = copy_tree(image_dataset_root, tmp_path / "ds")
    src = LeRobotSource(REPO_ID, root)
    episode = src.episodes[1]
    path = src.frames_file(episode, WRIST)
    assert path.suffix == ".parquet" and path != src.frames_file(src.episodes[0], WRIST)
    _rewrite_images(path, lambda row, png: b"not a png" if row == 2 else png)  # one frame of episode 1
    first = src.frames_file(src.episodes[0], WRIST)
    _rewrite_images(first, lambda row, png: b"not a png" if row == 0 else png)  # and the very first frame
    out = tmp_path / "s.zarr"
    assert precompute(*_args(root, siglip_dir, out), "--cameras", WRIST) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"failed: episode 1, camera {WRIST}, file {path}" in err and "cannot be decoded" in err
    assert f"failed: episode 0, camera {WRIST}, file {first}" in err  # not refused as a whole by the first check
    assert zarr.open_group(out, mode="r")["meta"]["complete"][:].tolist() == [False, False, True]


def test_row_groups_that_straddle_episodes_are_read_by_frame_index(tmp_path):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    spec = tiny.SyntheticSpec(episode_lengths=LENGTHS, cameras={WRIST: (64, 64)}, image_cameras=(WRIST,))
    root = tmp_path / "ds"
    tiny.make_dataset(root, repo_id=REPO_ID, spec=spec)
    path = root / "data" / "chunk-000" / "file-000.parquet"  # every episode, one row group each
    table = pq.read_table(path)
    pq.write_table(table, path, row_group_size=5)  # as a whole-file conversion may write them
    assert pq.ParquetFile(path).metadata.num_row_groups == 5  # groups of 5 frames across episodes
    items = torch.stack([x[WRIST] for x in LeRobotDataset(REPO_ID, root=root)])  # (N, 3, H, W) in [0, 1]
    src = LeRobotSource(REPO_ID, root)
    for ep in src.episodes:
        for start, stop in [(0, ep.length), (2, ep.length - 1)]:
            frames = src.decode(ep, WRIST, start, stop)
            assert torch.equal(frames.float() / 255, items[ep.first + start : ep.first + stop])
    src.close()


def test_images_are_turned_by_their_exif_orientation_as_lerobot_items_are(tmp_path, image_dataset_root):
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from PIL import Image

    root = copy_tree(image_dataset_root, tmp_path / "ds")
    src = LeRobotSource(REPO_ID, root)
    path = src.frames_file(src.episodes[0], WRIST)

    def rotated(row, png):  # a camera that records its mounting in EXIF (orientation 6: turn 90 degrees)
        image, exif = Image.open(io.BytesIO(png)), Image.Exif()
        exif[Image.ExifTags.Base.Orientation] = 6
        out = io.BytesIO()
        image.save(out, format="PNG", exif=exif)
        return out.getvalue()

    stored = src.decode(src.episodes[0], WRIST, 3, 4)[0]  # (3, H, W) as recorded
    _rewrite_images(path, rotated)
    item = LeRobotDataset(REPO_ID, root=root)[3][WRIST]  # lerobot's item: turned
    frame = LeRobotSource(REPO_ID, root).decode(src.episodes[0], WRIST, 3, 4)[0]
    assert torch.equal(frame.float() / 255, item)  # was: the frame as stored, not turned
    assert torch.equal(frame, torch.rot90(stored, -1, dims=(1, 2)))  # a quarter turn clockwise


def test_sixteen_bit_images_are_refused_before_anything_is_computed(tmp_path, image_dataset_root, siglip_dir, capsys):
    from PIL import Image

    root = copy_tree(image_dataset_root, tmp_path / "ds")
    src = LeRobotSource(REPO_ID, root)
    depth = _png(Image.new("I;16", (64, 64), 1000))  # a depth camera's frame, in millimetres
    for path in {src.frames_file(e, WRIST) for e in src.episodes}:
        _rewrite_images(path, lambda row, png: depth)
    out = tmp_path / "s.zarr"
    assert precompute(*_args(root, siglip_dir, out)) == 2
    err = capsys.readouterr().err
    assert "are I;16 (16-bit or float, e.g. depth), and the encoders take 8-bit RGB; leave this camera out" in err
    assert not out.exists()  # was: every frame clipped to 0 or 255, and encoded
    assert precompute(*_args(root, siglip_dir, out), "--cameras", FRONT) == 0


def test_a_store_resumed_without_cameras_keeps_its_own(tmp_path, image_dataset_root, siglip_dir):
    out = tmp_path / "s.zarr"  # made from the video camera alone (as the default was before image cameras)
    assert precompute(*_args(image_dataset_root, siglip_dir, out), "--cameras", FRONT, "--episodes", "0") == 0
    assert precompute(*_args(image_dataset_root, siglip_dir, out)) == 0  # was: refused, "this run asks for" both
    store = TargetStore.open(out)
    assert store.cameras == [FRONT] and store.complete().all()


def test_close_closes_the_data_files_a_later_decode_opened(image_dataset_root):
    src = LeRobotSource(REPO_ID, image_dataset_root)
    src.decode(src.episodes[0], WRIST, 0, 1)
    src.close()
    src.decode(src.episodes[1], WRIST, 0, 1)  # opened again after the close
    assert len(src._local.data_files) == 1
    src.close()
    assert not src._local.data_files  # was: left open, the thread's cache no longer registered
