"""Stored latents equal a direct forward of the encoder on independently decoded frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import zarr
from conftest import FRONT, LENGTHS, REPO_ID, WRIST, precompute


def _frames_via_lerobot_dataset(root, camera: str) -> torch.Tensor:
    """Every frame of a camera, decoded through LeRobotDataset.__getitem__ (not phrvla's decoder)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=root)
    frames = [ds[i][camera] for i in range(len(ds))]  # each (3, H, W) float in [0, 1]
    return (torch.stack(frames) * 255).round().to(torch.uint8)  # (N, 3, H, W)


def _siglip_reference(model_dir, frames: torch.Tensor) -> np.ndarray:
    from transformers import AutoImageProcessor, SiglipVisionModel

    proc = AutoImageProcessor.from_pretrained(model_dir, use_fast=True)
    model = SiglipVisionModel.from_pretrained(model_dir).eval()
    with torch.no_grad():
        px = proc(images=list(frames), return_tensors="pt")["pixel_values"]
        return model(pixel_values=px).last_hidden_state.numpy()  # (N, P, D), one batch, no phrvla code


def _vjepa2_reference(model_dir, frames: torch.Tensor) -> np.ndarray:
    from transformers import AutoVideoProcessor, VJEPA2Model

    proc = AutoVideoProcessor.from_pretrained(model_dir)
    model = VJEPA2Model.from_pretrained(model_dir).eval()
    clips = [torch.stack([f, f]) for f in frames]  # each frame as an explicit 2-frame still clip
    with torch.no_grad():
        px = proc(videos=clips, return_tensors="pt")["pixel_values_videos"]
        return model(pixel_values_videos=px, skip_predictor=True).last_hidden_state.numpy()


def _episode_ends() -> list[int]:
    return list(np.cumsum(LENGTHS) - 1)


def test_siglip_store_matches_direct_forward(siglip_store, dataset_root, siglip_dir):
    g = zarr.open_group(siglip_store, mode="r")
    for cam in (WRIST, FRONT):
        ref = _siglip_reference(siglip_dir, _frames_via_lerobot_dataset(dataset_root, cam))
        patch = g[cam]["patch"][:].astype(np.float32)
        assert patch.shape == ref.shape == (sum(LENGTHS), 16, 32)
        np.testing.assert_allclose(patch, ref, rtol=2e-3, atol=2e-3)  # float16 storage
        np.testing.assert_allclose(g[cam]["mean"][:], ref.mean(axis=1), rtol=2e-3, atol=2e-3)
        # the frames differ, so a row shift or a repeated frame would fail the comparison above
        assert np.abs(ref[1:] - ref[:-1]).max() > 0.05


def test_deltas_are_next_minus_current_and_zero_at_episode_ends(siglip_store, dataset_root, siglip_dir):
    g = zarr.open_group(siglip_store, mode="r")
    ends = _episode_ends()
    ref = _siglip_reference(siglip_dir, _frames_via_lerobot_dataset(dataset_root, WRIST))  # (N, P, D) float32
    want = np.zeros_like(ref)
    want[:-1] = ref[1:] - ref[:-1]
    want[ends] = 0.0  # never across an episode boundary
    dp = g[WRIST]["delta_patch"][:].astype(np.float32)
    np.testing.assert_allclose(dp, want, rtol=2e-3, atol=2e-3)
    assert np.all(dp[ends] == 0)
    dm = g[WRIST]["delta_mean"][:].astype(np.float32)
    want_mean = np.zeros_like(ref.mean(1))
    want_mean[:-1] = ref.mean(1)[1:] - ref.mean(1)[:-1]
    want_mean[ends] = 0.0
    np.testing.assert_allclose(dm, want_mean, rtol=2e-3, atol=2e-3)
    valid = g["meta"]["delta_valid"][:]
    assert valid.dtype == bool and list(np.flatnonzero(~valid)) == ends


@pytest.mark.slow
def test_vjepa2_store_matches_direct_forward(tmp_path, dataset_root, vjepa2_dir):
    out = tmp_path / "vjepa2.zarr"
    rc = precompute(
        "--dataset", REPO_ID, "--root", dataset_root, "--encoder", "vjepa2", "--encoder-path", vjepa2_dir,
        "--cameras", WRIST, "--out", out, "--batch-size", 7,
    )  # fmt: skip
    assert rc == 0
    g = zarr.open_group(out, mode="r")
    assert g.attrs["cameras"] == [WRIST]
    ref = _vjepa2_reference(vjepa2_dir, _frames_via_lerobot_dataset(dataset_root, WRIST))
    assert ref.shape == (sum(LENGTHS), 4, 32)  # (32/16)^2 patches of one tubelet
    np.testing.assert_allclose(g[WRIST]["patch"][:].astype(np.float32), ref, rtol=2e-3, atol=2e-3)
    enc = g.attrs["encoder"]
    assert enc["name"] == "vjepa2" and enc["patch_grid"] == [2, 2] and enc["random_init"] is True


@pytest.mark.slow
def test_vjepa2_at_its_processors_crop_size(tmp_path, dataset_root, vjepa2_dir):
    """A video processor that crops frames to another size than the model config's crop_size (V-JEPA 2's rotary
    position embeddings take any size): the store's grid is the processor's (was: the config's, and zarr kept the
    first 4 of the 9 patch tokens)."""
    import json

    from conftest import copy_tree

    model = copy_tree(vjepa2_dir, tmp_path / "vjepa2-48")
    config = json.loads((model / "video_preprocessor_config.json").read_text())
    config.update(crop_size={"height": 48, "width": 48}, size={"shortest_edge": 54})
    (model / "video_preprocessor_config.json").write_text(json.dumps(config))
    out = tmp_path / "vjepa2.zarr"
    rc = precompute(
        "--dataset", REPO_ID, "--root", dataset_root, "--encoder", "vjepa2", "--encoder-path", model,
        "--cameras", WRIST, "--out", out,
    )  # fmt: skip
    assert rc == 0
    g = zarr.open_group(out, mode="r")
    ref = _vjepa2_reference(model, _frames_via_lerobot_dataset(dataset_root, WRIST))
    assert ref.shape == (sum(LENGTHS), 9, 32)  # (48/16)^2
    np.testing.assert_allclose(g[WRIST]["patch"][:].astype(np.float32), ref, rtol=2e-3, atol=2e-3)
    np.testing.assert_allclose(g[WRIST]["mean"][:], ref.mean(axis=1), rtol=2e-3, atol=2e-3)
    assert g.attrs["encoder"]["patch_grid"] == [3, 3] and g.attrs["encoder"]["image_size"] == [48, 48]


def test_batch_size_does_not_change_the_store(tmp_path, dataset_root, siglip_dir, siglip_store):
    out = tmp_path / "b64.zarr"
    rc = precompute(
        "--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir,
        "--out", out, "--batch-size", 64,
    )  # fmt: skip
    assert rc == 0
    a, b = zarr.open_group(siglip_store, mode="r"), zarr.open_group(out, mode="r")
    for cam in (WRIST, FRONT):
        for name in ("patch", "mean", "delta_patch", "delta_mean"):
            np.testing.assert_allclose(a[cam][name][:], b[cam][name][:], rtol=1e-3, atol=1e-3)


def test_decode_workers_give_the_same_store_as_in_process_decoding(tmp_path, siglip_dir):
    """Many episodes in one video file, read by two forked workers: each must use its own decoder."""
    from phrvla import tiny
    from phrvla.precompute import PrecomputeConfig, run_precompute

    spec = tiny.SyntheticSpec(episode_lengths=[9] * 12, cameras={WRIST: (48, 48)})
    tiny.make_dataset(tmp_path / "data", repo_id="phrvla/many", spec=spec)
    stores = {}
    for workers in (0, 2):
        cfg = PrecomputeConfig(
            dataset="phrvla/many",
            root=tmp_path / "data",
            encoder_path=str(siglip_dir),
            out=tmp_path / f"w{workers}.zarr",
            num_decode_workers=workers,
            piece_frames=4,
            progress=False,
        )
        report = run_precompute(cfg)
        assert report.failures == [] and report.episodes_done == 12
        stores[workers] = zarr.open_group(cfg.out, mode="r")[WRIST]["patch"][:]
    np.testing.assert_allclose(stores[2], stores[0], rtol=1e-3, atol=1e-3)


def test_forked_workers_do_not_share_the_parents_open_videos(tmp_path):
    """The parent has decoded (its decoders are open) before the DataLoader forks its workers."""
    from phrvla import tiny
    from phrvla.dataset import LeRobotSource
    from phrvla.precompute import _Pieces

    spec = tiny.SyntheticSpec(episode_lengths=[20] * 40, cameras={WRIST: (128, 128)})
    tiny.make_dataset(tmp_path / "data", repo_id="phrvla/many", spec=spec)
    src = LeRobotSource("phrvla/many", tmp_path / "data")
    pieces = _Pieces(src, src.episodes, [WRIST], 10, preprocess=lambda frames: frames)
    expected = [pieces[i]["pixels"] for i in range(len(pieces))]  # opens the decoders in the parent
    loader = torch.utils.data.DataLoader(pieces, batch_size=None, num_workers=2)
    got = [item["pixels"] for item in loader]
    assert all(g is not None and torch.equal(g, e) for g, e in zip(got, expected, strict=True))


def test_rows_that_overflow_the_storage_dtype_are_refused():
    from phrvla.precompute import _segment_rows

    s = torch.zeros(3, 2, 4)  # (T, P, D)
    s[0, 0, 0], s[1, 0, 0] = -40000.0, 40000.0  # each fits float16 (max 65504), their difference does not
    assert _segment_rows(s, "float16") is None
    rows = _segment_rows(s, "float32")
    assert rows is not None and rows["delta_patch"][0, 0, 0] == 80000.0
    s[1, 0, 0] = float("nan")
    assert _segment_rows(s, "float16") is None
    ok = _segment_rows(torch.full((3, 2, 4), 30000.0), "float16")  # below half the range: the fast path
    assert ok is not None and ok["patch"].dtype == np.float16 and (ok["delta_patch"] == 0).all()


def test_siglip_preprocessing_equals_its_processor_exactly(siglip_dir):
    from transformers import AutoImageProcessor

    from phrvla.encoders import load_encoder

    encoder = load_encoder("siglip", str(siglip_dir), "cpu")
    proc = AutoImageProcessor.from_pretrained(siglip_dir, use_fast=True)
    frames = torch.randint(0, 256, (5, 3, 40, 24), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    expected = proc(images=list(frames), return_tensors="pt")["pixel_values"]  # the processor's own path
    assert torch.equal(encoder.preprocess(frames), expected)
