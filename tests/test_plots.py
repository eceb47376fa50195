"""`phrvla-inspect --plot/--html`: figures of a store and of training runs, and what they show."""

from __future__ import annotations

import base64
import io
import json
import re
import struct
from functools import partial
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import torch
import zarr
from conftest import FRONT, LENGTHS, REPO_ID, TINY_POLICY, WRIST, copy_tree, inspect, precompute

from phrvla import tiny
from phrvla.dataset import LeRobotSource
from phrvla.errors import PhrvlaError
from phrvla.inspect import read_metrics
from phrvla.plots import episode_norms, grid_extent, heatmap_figure, training_figure
from phrvla.store import TargetStore
from phrvla.train import TrainConfig, train

GRID = 8  # the fixture encoder's patch grid: 64 px input, 8 px patches
SPEC = tiny.SyntheticSpec(episode_lengths=LENGTHS)  # what conftest's dataset_root was made from
HEAT_SIZE = {n: (2 * 300, n * 240 + 150) for n in (3, 4)}  # (W, H) of a heat-map grid: 2 cameras, n frames


@pytest.fixture(scope="module")
def grid_store(tmp_path_factory, dataset_root) -> Path:
    """The fixture dataset through a tiny SigLIP with an 8 x 8 patch grid (finer than the shared store's 4 x 4)."""
    base = tmp_path_factory.mktemp("plots")
    encoder = tiny.build_siglip(base / "siglip64", image_size=64, patch_size=8)
    out = base / "grid.zarr"
    rc = precompute("--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", encoder,
                    "--out", out, "--batch-size", 8)  # fmt: skip
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory, grid_store, vlm_dir) -> tuple[Path, Path]:
    """A real 3-step PHR run (R² every step) and a synthetic λ = 0 baseline log (no head, no R²)."""
    base = tmp_path_factory.mktemp("runs")
    phr = base / "phr"
    cfg = TrainConfig(targets=grid_store, output_dir=phr, vlm_path=str(vlm_dir), steps=3, batch_size=4,
                      num_workers=0, horizon=3, eval_every=1, policy_overrides=TINY_POLICY, progress=False)  # fmt: skip
    train(cfg)
    baseline = base / "baseline"
    baseline.mkdir()
    lines = [{"step": s, "loss": 2.0 / s, "loss_vla": 2.0 / s, "loss_align": 0.0, "lr": 1e-4} for s in (1, 2, 3)]
    (baseline / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
    return phr, baseline


def png_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk, after checking the signature and that it decodes."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    length, kind, width, height = struct.unpack(">I4sII", data[8:24])
    assert (length, kind) == (13, b"IHDR")
    assert matplotlib.image.imread(io.BytesIO(data)).shape[:2] == (height, width)
    return width, height


def _json(capsys, *args) -> dict:
    assert inspect(*args, "--json") == 0
    return json.loads(capsys.readouterr().out)


def test_store_figures_are_pngs_of_the_expected_size(grid_store, tmp_path, capsys):
    out = tmp_path / "plots"
    s = _json(capsys, grid_store, "--plot", out)
    eps = range(len(LENGTHS))  # default: the first 3 complete episodes, here all
    want = {"store_overview.png": (900, 640)}
    want |= {f"delta_ep{e:06d}.png": (900, 60 + 2 * 220) for e in eps}
    want |= {f"heatmap_ep{e:06d}.png": HEAT_SIZE[4] for e in eps}
    assert sorted(s["plots"]) == sorted(str(out / name) for name in want)
    assert {p.name: png_size(p.read_bytes()) for p in out.iterdir()} == want
    s = _json(capsys, grid_store, "--plot", tmp_path / "one", "--episodes", "2", "--frames", "3")
    assert sorted(Path(p).name for p in s["plots"]) == [
        "delta_ep000002.png",
        "heatmap_ep000002.png",
        "store_overview.png",
    ]
    assert png_size((tmp_path / "one" / "heatmap_ep000002.png").read_bytes()) == HEAT_SIZE[3]


def _moved_patches(camera_index: int, episode: int, t: int, hw: tuple[int, int]) -> set[tuple[int, int]]:
    """Grid cells holding pixels that change between frames t and t+1 (SigLIP resizes the whole frame)."""
    changed = np.zeros(hw, dtype=bool)  # (H, W)
    for step in (t, t + 1):
        r, c = tiny.square_position(SPEC, camera_index, episode, step, hw)
        changed[r : r + SPEC.square, c : c + SPEC.square] ^= True
    rows, cols = np.nonzero(changed)
    return set(zip((rows * GRID // hw[0]).tolist(), (cols * GRID // hw[1]).tolist(), strict=True))


def test_heatmap_brightest_patch_is_where_the_square_moved(grid_store, dataset_root):
    store = TargetStore.open(grid_store)
    src = LeRobotSource(REPO_ID, dataset_root)
    cameras = {WRIST: 0, FRONT: 1}  # camera index in the synthetic spec
    checked = 0
    try:
        for ep in src.episodes:
            fig = heatmap_figure(store, src, ep, episode_norms(store, ep), num_frames=ep.length)  # every valid step
            cells = np.array(fig.axes[: (ep.length - 1) * 2]).reshape(ep.length - 1, 2)  # (steps, cameras)
            assert [ax.get_title() for ax in cells[0]] == ["wrist", "front"]
            for t, row in enumerate(cells):
                for ax, cam in zip(row, cameras, strict=True):
                    frame, heat = (np.asarray(im.get_array()) for im in ax.get_images())
                    hw = src.cameras[cam].height, src.cameras[cam].width
                    assert frame.shape == (*hw, 3) and heat.shape == (GRID, GRID)
                    assert ax.get_images()[1].get_extent() == [0, hw[1], hw[0], 0]
                    assert ax.get_images()[0].get_extent() == [0, hw[1], hw[0], 0]  # the frame under the same grid
                    # (was: imshow's default, -0.5 .. w - 0.5: a half-pixel shift and a blank strip at the edges)
                    brightest = np.unravel_index(int(np.argmax(heat)), heat.shape)
                    assert tuple(map(int, brightest)) in _moved_patches(cameras[cam], ep.index, t, hw), (ep, t, cam)
                    assert heat.max() > 2 * np.median(heat)  # local: one spot, not a uniform change
                    checked += 1
    finally:
        src.close()
    assert checked == 2 * sum(n - 1 for n in LENGTHS)


def test_html_page_embeds_every_figure_and_nothing_external(grid_store, tmp_path, capsys):
    page = tmp_path / "new" / "dir" / "store.html"
    s = _json(capsys, grid_store, "--html", page, "--plot", tmp_path / "plots")
    assert s["html"] == str(page)
    text = page.read_text()
    uris = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    pngs = sorted(p.read_bytes() for p in (tmp_path / "plots").iterdir())
    assert len(uris) == len(pngs) == 7 and sorted(base64.b64decode(u) for u in uris) == pngs
    assert not re.search(r"https?:", text) and not re.search(r'(?:src|href)="(?!data:)', text)
    assert "3/3 episodes, 24/24 frames" in text and "delta_patch" in text  # the summary tables


def test_run_figures_overlay_runs_with_their_curves(runs, tmp_path, capsys):
    phr, baseline = runs
    s = _json(capsys, phr, baseline, "--plot", tmp_path / "plots", "--html", tmp_path / "runs.html")
    assert s["kind"] == "runs" and [r["label"] for r in s["runs"]] == ["phr", "baseline"]
    assert s["runs"][0]["last_step"] == 3 and s["runs"][1]["heldout_r2"] is None
    assert png_size((tmp_path / "plots" / "training_curves.png").read_bytes()) == (1350, 420)
    assert (tmp_path / "runs.html").read_text().count("data:image/png;base64,") == 1
    records = {"phr": read_metrics(phr), "baseline": read_metrics(baseline)}
    vla, align, r2 = training_figure(records).axes[:3]
    assert [ln.get_label() for ln in vla.get_lines()] == ["phr", "baseline"]
    assert list(vla.get_lines()[1].get_ydata()) == [2.0, 1.0, 2.0 / 3]
    assert [ln.get_label() for ln in r2.get_lines()[:2]] == ["phr", "baseline (no held-out R²)"]
    # runs whose R² has other trivial predictors say so (was: one "held-out R²" axis, unlabelled)
    labelled = training_figure(records, {"phr": "mean", "baseline": None}).axes[2]
    assert [ln.get_label() for ln in labelled.get_lines()[:2]] == [
        "phr (against the mean latent)",
        "baseline (no held-out R²)",
    ]
    assert align.get_lines()[1].get_label() == "baseline (λ = 0: no future head)"
    assert list(r2.get_lines()[0].get_ydata()) == [m["heldout_r2"] for m in records["phr"]]
    assert list(align.get_lines()[0].get_ydata()) == [m["loss_align"] for m in records["phr"]]
    assert inspect(phr) == 0 and "training run phr" in capsys.readouterr().out


def test_a_run_summary_names_its_r2_baseline_and_a_shuffled_control(runs, tmp_path, capsys):
    phr, baseline = runs
    s = _json(capsys, phr, baseline)
    assert [(r["r2_against"], r["shuffle_targets"]) for r in s["runs"]] == [("zero", False), (None, None)]
    assert inspect(phr) == 0
    text = capsys.readouterr().out
    assert "(against zero dynamics)" in text and "--shuffle-targets" not in text
    # the same run as an absolute-latent control (was: a control run read like a real one, its R² unlabelled)
    control = copy_tree(phr, tmp_path / "control")
    state = control / "checkpoints" / "last" / "training_state"
    for name, key, value in (("phrvla_policy/config.json", "target_type", "absolute"),
                             ("phrvla_run.json", "shuffle_targets", True)):  # fmt: skip
        (state / name).write_text(json.dumps({**json.loads((state / name).read_text()), key: value}))
    assert inspect(control) == 0
    text = capsys.readouterr().out
    assert "(against the mean latent)" in text
    assert "a control: --shuffle-targets (each sample trained on another sample's targets)" in text


def test_a_resumed_run_keeps_the_last_record_of_a_step(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(
        '{"step": 1, "loss_vla": 3}\n{"step": 2, "loss_vla": 2}\n{"step": 2, "loss_vla": 1}\n'
    )
    assert [(m["step"], m["loss_vla"]) for m in read_metrics(tmp_path)] == [(1, 3), (2, 1)]


def test_a_last_line_cut_short_by_a_crash_is_left_out_with_a_warning(tmp_path, caplog):
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "loss_vla": 3}\n{"step": 2, "loss_vla": 2}\n{"step": 3, "lo')
    with caplog.at_level("WARNING", logger="phrvla"):  # was: refused whole, "is it a phrvla-train log?"
        assert [m["step"] for m in read_metrics(tmp_path)] == [1, 2]
    assert "its last line (3) is cut short (a crash, or the run is writing it now); left out" in caplog.text
    (tmp_path / "metrics.jsonl").write_text('{"step": 1, "lo\n{"step": 2, "loss_vla": 2}')  # cut inside: no crash's
    with pytest.raises(PhrvlaError, match="line 1 is not a JSON object"):
        read_metrics(tmp_path)


def test_incomplete_episodes_are_not_plotted(grid_store, tmp_path, capsys):
    store = copy_tree(grid_store, tmp_path / "partial.zarr")
    zarr.open_group(store / "meta", mode="r+")["complete"][1] = False
    s = _json(capsys, store, "--plot", tmp_path / "p")
    plotted = sorted(Path(p).stem for p in s["plots"])
    assert plotted == ["delta_ep000000", "delta_ep000002", "heatmap_ep000000", "heatmap_ep000002", "store_overview"]
    assert "episodes [1] that are not complete" in _error(capsys, store, "--plot", tmp_path / "p", "--episodes", "1-2")


def _error(capsys, *args) -> str:
    assert inspect(*args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("phrvla-inspect: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_bad_input_is_one_line_and_exit_2(grid_store, dataset_root, runs, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert "neither a phrvla target store" in _error(capsys, tmp_path / "empty", "--plot", tmp_path / "p")
    (tmp_path / "file").write_text("x")
    assert "cannot write plots" in _error(capsys, grid_store, "--plot", tmp_path / "file" / "plots")
    assert "cannot write plots" in _error(capsys, runs[0], "--plot", tmp_path / "file")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.jsonl").write_text("")
    assert "metrics.jsonl is empty" in _error(capsys, tmp_path / "run", "--plot", tmp_path / "p")
    (tmp_path / "run" / "metrics.jsonl").write_text('{"step": 1, "loss_vla": 1.0}\n{"step": 2, "loss_v\n')
    assert "line 2 is not a JSON object" in _error(capsys, tmp_path / "run")
    assert "is not a training run directory" in _error(capsys, runs[0], grid_store, "--plot", tmp_path / "p")
    assert "is a dataset" in _error(capsys, dataset_root, "--plot", tmp_path / "p")
    assert "that the dataset lacks" in _error(capsys, grid_store, "--plot", tmp_path / "p", "--episodes", "7")
    assert "--frames must be positive" in _error(capsys, grid_store, "--plot", tmp_path / "p", "--frames", "0")
    # into a store or a dataset, which --overwrite or a new recording deletes (were: written there, exit 0)
    err = _error(capsys, grid_store, "--plot", grid_store / "plots")
    assert err.endswith(f"--plot {grid_store / 'plots'} is inside target store {grid_store}; choose a path outside it")
    err = _error(capsys, grid_store, "--html", dataset_root / "meta" / "r.html")
    assert f"--html {dataset_root / 'meta' / 'r.html'} is inside dataset {dataset_root};" in err
    assert not (grid_store / "plots").exists() and not (dataset_root / "meta" / "r.html").exists()


@pytest.mark.parametrize("name", ["delta_patch", "delta_mean"])
def test_a_lost_shard_of_what_is_plotted_is_refused_in_one_line(grid_store, tmp_path, name, capsys):
    store = copy_tree(grid_store, tmp_path / "lost.zarr")
    shard = store / WRIST / name / "c" / "0" / "0"
    (shard / "0" if shard.is_dir() else shard).unlink()  # read as NaN fill (was: a traceback, or a curve left out)
    err = _error(capsys, store, "--plot", tmp_path / "p")
    assert err == (
        f"phrvla-inspect: error: episode 0, camera {WRIST}: {name} holds non-finite values, so it cannot be plotted; "
        f"run phrvla-inspect {store} --check to find what is damaged"
    )
    assert list((tmp_path / "p").iterdir()) == []


def test_check_with_plot_keeps_the_checks_problems_when_the_figures_are_refused(grid_store, tmp_path, capsys):
    store = copy_tree(grid_store, tmp_path / "lost.zarr")
    shard = store / WRIST / "delta_patch" / "c" / "0" / "0"
    (shard / "0" if shard.is_dir() else shard).unlink()
    assert inspect(store, "--check", "--plot", tmp_path / "p", "--no-progress") == 1
    out = capsys.readouterr().out  # was: the figures' refusal alone (exit 2), the check's list lost
    problems = [line for line in out.splitlines() if line.startswith("  - ")]
    assert len(problems) >= 2 and "delta_patch" in problems[0], out
    assert problems[-1].startswith("  - no figures written: episode 0, camera") and "non-finite" in problems[-1]
    assert f"check: {len(problems)} problems" in out
    assert list((tmp_path / "p").iterdir()) == []
    (store / "zarr.json").unlink()  # damaged where it opens: the figures' absence is said too (was: no reason)
    assert inspect(store, "--check", "--plot", tmp_path / "p", "--no-progress") == 1
    out = capsys.readouterr().out
    assert f"  - target store {store} is damaged: its root zarr.json is missing" in out
    assert out.rstrip().endswith("  - no figures written: the store cannot be opened") and "check: 2 problems" in out


def test_a_corrupt_shard_of_what_is_plotted_is_refused_in_one_line(grid_store, tmp_path, capsys):
    store = copy_tree(grid_store, tmp_path / "corrupt.zarr")
    shard = store / WRIST / "delta_patch" / "c" / "0" / "0" / "0"
    shard.write_bytes(shard.read_bytes()[:100])
    err = _error(capsys, store, "--plot", tmp_path / "p")  # was: zarr's checksum ValueError, a traceback
    assert err.startswith(
        f"phrvla-inspect: error: target store {store} is damaged: reading {WRIST}/delta_patch failed "
        "(ValueError: Stored and computed checksum do not match); delete the whole store"
    )
    assert list((tmp_path / "p").iterdir()) == []


@pytest.mark.parametrize("name", ["siglip", "vjepa2"])
def test_grid_extent_is_where_the_encoders_processor_puts_its_input(name):
    """A marker pixel of a 48 x 64 frame lands where `grid_extent` maps it in the processed 32 x 32 input."""
    from transformers import SiglipImageProcessorFast, VJEPA2VideoProcessor

    import phrvla.encoders.siglip as siglip
    import phrvla.encoders.vjepa2 as vjepa2

    size, (h, w) = 32, (48, 64)
    if name == "siglip":
        prepare = partial(siglip._preprocess, SiglipImageProcessorFast(size={"height": size, "width": size}))
    else:
        prepare = partial(vjepa2._preprocess, VJEPA2VideoProcessor(crop_size=size))
    left, right, bottom, top = grid_extent({"name": name, "image_size": [size, size]}, h, w)
    for r, c in [(20, 30), (10, 40), (35, 18)]:
        frame = torch.zeros(1, 3, h, w, dtype=torch.uint8)
        frame[0, :, r - 1 : r + 1, c - 1 : c + 1] = 255  # 2 x 2 marker around (r, c)
        pixels = prepare(frame).reshape(-1, 3, size, size)[0, 0]  # (S, S), channel 0
        y, x = np.unravel_index(int(pixels.argmax()), pixels.shape)
        want = ((r - top) / (bottom - top) * size, (c - left) / (right - left) * size)
        assert abs(y + 0.5 - want[0]) <= 1 and abs(x + 0.5 - want[1]) <= 1, (y, x, want)


def test_figures_put_wrist_like_cameras_first_as_the_trainer_picks_them():
    from phrvla.plots import camera_order

    # Meta-World's gripper camera (was: left after the third-person one, which only "wrist" moved)
    assert camera_order(["observation.image", "observation.images.gripper"]) == [
        "observation.images.gripper",
        "observation.image",
    ]
    cams = ["observation.images.top", "observation.images.Eye_in_hand", "observation.images.front", "o.wrist"]
    assert camera_order(cams) == ["observation.images.Eye_in_hand", "o.wrist", "observation.images.top", cams[2]]


def test_a_single_frame_episode_is_said_and_a_task_in_any_script_renders_quietly(grid_store, dataset_root, caplog):
    import warnings

    from phrvla.dataset import Episode
    from phrvla.inspect import summarize_store
    from phrvla.plots import new_figure, render, store_figures

    store, src = TargetStore.open(grid_store), LeRobotSource(REPO_ID, dataset_root)
    single = Episode(src.episodes[0].index, src.episodes[0].first, src.episodes[0].first, ())
    try:
        figures = store_figures(store, src, summarize_store(store), episodes=[single], num_frames=4)
    finally:
        src.close()
    assert [f.name for f in figures] == ["store_overview"]  # was: an empty Δ plot, and silently no heat map
    assert "episode 0 has a single frame, so no Δ: no figures of it" in caplog.text
    fig = new_figure(4, 3)
    fig.suptitle("把方块移到左边 🤖")  # glyphs DejaVu Sans lacks (was: a UserWarning per glyph)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert render(fig, name="t", caption="t").png.startswith(b"\x89PNG")
    assert [str(w.message) for w in caught] == []
