"""Every bad input gets one line naming the problem, a non-zero exit, and leaves completed work intact."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import zarr
from conftest import FRONT, REPO_ID, WRIST, copy_tree, hold_lock, inspect, precompute, tree_digest

from phrvla import tiny
from phrvla.store import TargetStore, writer_lock


def _error_line(capsys, cli: str = "phrvla-precompute") -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith(f"{cli}: error:")]
    assert len(lines) == 1, err
    return lines[0]


def _base(root, model, out, encoder="siglip"):
    return ["--dataset", REPO_ID, "--root", root, "--encoder", encoder, "--encoder-path", model, "--out", out]


def test_unknown_encoder(tmp_path, dataset_root, siglip_dir, capsys):
    assert precompute(*_base(dataset_root, siglip_dir, tmp_path / "s.zarr", encoder="clip")) == 2
    assert "unknown encoder 'clip'; choose one of: siglip, vjepa2" in _error_line(capsys)
    assert not (tmp_path / "s.zarr").exists()


@pytest.mark.parametrize("path", ["/nonexistent/siglip", "nobody/no-such-model"])
def test_encoder_path_missing(tmp_path, dataset_root, path, capsys):
    assert precompute(*_base(dataset_root, path, tmp_path / "s.zarr")) == 2
    line = _error_line(capsys)
    assert path in line and ("does not exist" in line or "neither a local directory nor reachable" in line)


def test_encoder_path_not_a_vision_model(tmp_path, dataset_root, capsys):
    from transformers import BertConfig, BertModel

    cfg = BertConfig(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32)
    BertModel(cfg).save_pretrained(tmp_path / "bert")
    assert precompute(*_base(dataset_root, tmp_path / "bert", tmp_path / "s.zarr")) == 2
    assert "holds a 'bert' model, not a SigLIP vision model" in _error_line(capsys)


def test_encoder_checkpoint_without_weights(tmp_path, dataset_root, siglip_dir, capsys):
    bare = tmp_path / "bare"
    bare.mkdir()
    for f in siglip_dir.glob("*.json"):
        shutil.copy(f, bare)
    assert precompute(*_base(dataset_root, bare, tmp_path / "s.zarr")) == 2
    assert "holds no weight files" in _error_line(capsys)


def test_encoder_checkpoint_missing_some_weights_is_not_run_randomly(tmp_path, dataset_root, siglip_dir, capsys):
    from safetensors.torch import load_file, save_file

    partial = copy_tree(siglip_dir, tmp_path / "partial")
    weights = load_file(partial / "model.safetensors")
    dropped = sorted(k for k in weights if k.startswith("vision_model.encoder.layers.1."))
    save_file({k: v for k, v in weights.items() if k not in dropped}, partial / "model.safetensors")
    assert precompute(*_base(dataset_root, partial, tmp_path / "s.zarr")) == 2
    assert "refusing to run with randomly initialised weights" in _error_line(capsys)


def test_camera_not_in_dataset(tmp_path, dataset_root, siglip_dir, capsys):
    args = _base(dataset_root, siglip_dir, tmp_path / "s.zarr") + ["--cameras", "observation.images.top"]
    assert precompute(*args) == 2
    line = _error_line(capsys)
    assert "camera 'observation.images.top' is not in the dataset" in line and WRIST in line


def test_dataset_root_missing(tmp_path, siglip_dir, capsys):
    assert precompute(*_base(tmp_path / "nope", siglip_dir, tmp_path / "s.zarr")) == 2
    assert "does not exist" in _error_line(capsys)


def test_dataset_root_not_lerobot(tmp_path, siglip_dir, capsys):
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "x.txt").write_text("hi")
    assert precompute(*_base(tmp_path / "plain", siglip_dir, tmp_path / "s.zarr")) == 2
    assert "is not a LeRobot dataset (no meta/info.json)" in _error_line(capsys)


def test_dataset_of_older_lerobot_version(tmp_path, dataset_root, siglip_dir, capsys):
    old = copy_tree(dataset_root, tmp_path / "old")
    info = json.loads((old / "meta" / "info.json").read_text())
    info["codebase_version"] = "v2.1"
    (old / "meta" / "info.json").write_text(json.dumps(info))
    assert precompute(*_base(old, siglip_dir, tmp_path / "s.zarr")) == 2
    assert "is a LeRobot v2.1 dataset, phrvla reads v3.0" in _error_line(capsys)


@pytest.mark.parametrize("episode", [2, 0])  # 0: the first frame the encoder is tried on (was: a traceback)
def test_truncated_video_fails_only_its_episode(tmp_path, split_dataset_root, siglip_dir, capsys, episode):
    root = copy_tree(split_dataset_root, tmp_path / "split")
    video = root / "videos" / WRIST / "chunk-000" / f"file-00{episode}.mp4"  # that episode alone
    good = video.read_bytes()
    video.write_bytes(good[: len(good) // 3])
    out = tmp_path / "s.zarr"
    args = ["--dataset", "phrvla/split", "--root", root, "--encoder", "siglip", "--encoder-path", siglip_dir]
    if episode == 0:  # left out: the rest runs as if it were whole
        assert precompute(*args, "--out", tmp_path / "rest.zarr", "--episodes", "1-5") == 0
        assert "5 episodes written" in capsys.readouterr().out
    assert precompute(*args, "--out", out) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"failed: episode {episode}, camera {WRIST}, file {video}" in err
    assert "error: 1 of the 6 episodes to encode failed and were left incomplete" in err
    assert zarr.open_group(out, mode="r")["meta"]["complete"][:].tolist() == [i != episode for i in range(6)]
    video.write_bytes(good)  # repaired: the re-run computes that episode only
    assert precompute(*args, "--out", out) == 0
    assert "1 episodes written, 5 already complete" in capsys.readouterr().out
    assert zarr.open_group(out, mode="r")["meta"]["complete"][:].all()


def test_output_is_an_existing_non_store_directory(tmp_path, dataset_root, siglip_dir, capsys):
    out = tmp_path / "results"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    for extra in ([], ["--overwrite"]):
        assert precompute(*_base(dataset_root, siglip_dir, out), *extra) == 2
        assert "exists and is not a phrvla target store" in _error_line(capsys)
    assert (out / "notes.txt").read_text() == "keep me" and len(list(out.iterdir())) == 1


def _edited(model_dir: Path, dest: Path, name: str, **changes) -> Path:
    """A copy of a checkpoint whose processor config `name` has `changes`."""
    copy = copy_tree(model_dir, dest)
    config = json.loads((copy / name).read_text())
    (copy / name).write_text(json.dumps({**config, **changes}))
    return copy


def test_encoder_whose_processor_and_model_disagree_is_refused_before_the_store(
    tmp_path, dataset_root, siglip_dir, vjepa2_dir, capsys
):
    # was: a traceback from the first batch, a store left behind that the fixed checkpoint could not resume
    # (SigLIP); for V-JEPA 2, frames kept at their own aspect gave 6 patch tokens, zarr kept the first 4 of them,
    # and the store was marked complete
    cases = [
        (_edited(siglip_dir, tmp_path / "sg", "preprocessor_config.json", size={"height": 48, "width": 48}),
         "siglip", "preprocessed to (3, 48, 48), fails on it (RuntimeError"),
        (_edited(vjepa2_dir, tmp_path / "vj", "video_preprocessor_config.json", do_center_crop=False),
         "vjepa2", "gives 6 latents of width 32 for it, where its config makes 4 of 32"),
    ]  # fmt: skip
    wide = tiny.SyntheticSpec(episode_lengths=[4, 4], cameras={WRIST: (48, 64)})  # frames wider than high
    tiny.make_dataset(root := tmp_path / "wide", repo_id=REPO_ID, spec=wide)
    for model, encoder, what in cases:
        out = tmp_path / f"{encoder}.zarr"
        assert precompute(*_base(root, model, out, encoder=encoder)) == 2
        line = _error_line(capsys)
        assert f"camera '{WRIST}''s first frame, (48, 64) pixels" in line and what in line, line
        assert "resize and crop frames to the model's 32 x 32" in line
        assert not out.exists()


def test_resume_into_mismatched_store_is_refused_and_leaves_it_intact(
    tmp_path, dataset_root, split_dataset_root, siglip_store, siglip_dir, vjepa2_dir, capsys
):
    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    before = tree_digest(store)
    other_siglip = tiny.build_siglip(tmp_path / "other_siglip", seed=7)
    other_norm = copy_tree(siglip_dir, tmp_path / "other_norm")  # the same weights, frames normalised otherwise
    processor = json.loads((other_norm / "preprocessor_config.json").read_text())
    processor["image_mean"] = [0.0, 0.0, 0.0]
    (other_norm / "preprocessor_config.json").write_text(json.dumps(processor))
    cases = [
        (_base(dataset_root, vjepa2_dir, store, encoder="vjepa2"), "encoder siglip"),
        (_base(dataset_root, other_siglip, store), "weights_sha256"),
        (_base(dataset_root, other_norm, store), "config_sha256"),  # was: resumed, mixing two encoders' latents
        (_base(dataset_root, siglip_dir, store) + ["--cameras", WRIST], "cameras"),
        (["--dataset", "phrvla/split", "--root", split_dataset_root, "--encoder", "siglip",
          "--encoder-path", siglip_dir, "--out", store], "24 frames, 3 episodes), this run reads phrvla/split"),
    ]  # fmt: skip
    for args, what in cases:
        assert precompute(*args) == 2
        line = _error_line(capsys)
        assert "was made with" in line and what in line and "--overwrite" in line
        assert tree_digest(store) == before
    assert precompute(*_base(dataset_root, siglip_dir, store), "--cameras", WRIST, "--overwrite") == 0
    assert zarr.open_group(store, mode="r").attrs["cameras"] == [WRIST]
    older = copy_tree(siglip_store, tmp_path / "older.zarr")  # made before stores recorded config_sha256
    root = json.loads((older / "zarr.json").read_text())
    del root["attributes"]["encoder"]["config_sha256"]
    (older / "zarr.json").write_text(json.dumps(root))
    zarr.open_array(older / "meta" / "complete", mode="r+")[2] = False
    assert precompute(*_base(dataset_root, other_norm, older)) == 0  # resumed: nothing recorded to compare


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--batch-size", "0"], "--batch-size must be positive"),
        (["--episodes", "1-x"], "is not a list like"),
        (["--episodes", "0,7"], "names episodes 7 that the dataset lacks"),
        (["--episodes", "1-999999999"], "names episodes 3-999999999 that the dataset lacks (it has 0..2)"),  # was: GBs
        (["--episodes", "3,4,5,6,7,8,9"], "names episodes 3, 4, 5, 6, 7 and 2 more that"),  # was: [3, 4, 5, 6, 7]
        (["--episodes", "7,5,5"], "names episodes 5, 7 that the dataset lacks"),
        (["--dtype", "int8"], "float16 or float32"),
        (["--shard-rows", "10", "--chunk-rows", "4"], "--shard-rows (10) must be a multiple of --chunk-rows (4)"),
        (["--shard-rows", "0"], "--shard-rows must be positive, got 0"),  # was: "..., got None, 0"
        (["--episodes", "2-0"], "--episodes '2-0': range '2-0' is reversed; write it as '0-2'"),
        (["--episodes", "0,5-"], "--episodes '0,5-': '5-' starts after the last episode, 2"),
        (["--episodes", "1--2"], "--episodes '1--2' is not a list like"),  # was: "reversed; write it as '-2-1'"
        (["--episodes", ""], "--episodes is empty; give a list like"),  # was: every episode, silently
        (["--cameras", f"{WRIST},{WRIST}"], f"--cameras names camera '{WRIST}' twice"),
        (["--cameras", ",,"], "--cameras has an empty camera name"),
        (["--device", "cuda:abc"], "--device must be cpu, cuda or cuda:N, got 'cuda:abc'"),
    ],
)
def test_bad_options(tmp_path, dataset_root, siglip_dir, extra, message, capsys):
    assert precompute(*_base(dataset_root, siglip_dir, tmp_path / "s.zarr"), *extra) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "s.zarr").exists()


@pytest.mark.parametrize("flag", ["--root", "--out", "--encoder-path", "--dataset"])
def test_an_empty_path_or_name_is_refused(tmp_path, dataset_root, siglip_dir, flag, capsys):
    with pytest.raises(SystemExit) as exit_:  # argparse's usage line and one error line (was: the working directory)
        precompute(*_base(dataset_root, siglip_dir, tmp_path / "s.zarr"), flag, "")
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.splitlines()[-1].endswith(
        f"argument {flag}: is empty (an unset shell variable?)"
    )
    assert not (tmp_path / "s.zarr").exists()


def test_episode_lists_take_ranges_open_ends_and_spaces(dataset_root):
    from phrvla.dataset import LeRobotSource

    src = LeRobotSource(REPO_ID, dataset_root)
    for spec, want in [("0-1", [0, 1]), (" 0 - 1 , 2", [0, 1, 2]), ("-1", [0, 1]), ("1-", [1, 2]), ("2,0", [0, 2])]:
        assert [e.index for e in src.select_episodes(spec)] == want, spec
    assert [e.index for e in src.select_episodes("all")] == [0, 1, 2] == [e.index for e in src.select_episodes(None)]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message shown when no GPU is present")
def test_cuda_requested_without_gpu(tmp_path, dataset_root, siglip_dir, capsys):
    assert precompute(*_base(dataset_root, siglip_dir, tmp_path / "s.zarr"), "--device", "cuda") == 2
    assert "no CUDA device is available" in _error_line(capsys)


def test_output_location_not_writable(tmp_path, dataset_root, capsys):
    (tmp_path / "notes.txt").write_text("keep me")
    cases = [
        ("/proc/phrvla-test/s.zarr", "cannot create --out /proc/phrvla-test/s.zarr (No such file or directory)"),
        (tmp_path / "notes.txt" / "s.zarr", f"--out {tmp_path}/notes.txt/s.zarr is under {tmp_path}/notes.txt, a file"),
    ]
    for out, message in cases:  # said before the encoder loads (was: after it, and "File exists" under a file)
        assert precompute(*_base(dataset_root, "/nonexistent/encoder", out)) == 2
        assert message in _error_line(capsys)
    assert (tmp_path / "notes.txt").read_text() == "keep me"


def test_a_decode_worker_that_dies_gives_a_clear_error(tmp_path, dataset_root, siglip_dir, monkeypatch, capsys):
    import os
    import signal

    from phrvla import precompute as pc

    real = pc._Pieces.__getitem__

    def dying(self, i):
        if i == 2:
            os.kill(os.getpid(), signal.SIGKILL)  # runs in the worker process: the worker dies
        return real(self, i)

    monkeypatch.setattr(pc._Pieces, "__getitem__", dying)
    out = tmp_path / "s.zarr"
    args = _base(dataset_root, siglip_dir, out) + ["--decode-workers", "1"]
    assert precompute(*args) == 2
    assert "a decode worker died" in _error_line(capsys)
    monkeypatch.undo()
    assert precompute(*_base(dataset_root, siglip_dir, out)) == 0  # and the run resumes
    assert zarr.open_group(out, mode="r")["meta"]["complete"][:].all()


def test_an_encoder_out_of_memory_is_one_line_and_the_run_resumes(
    tmp_path, dataset_root, siglip_dir, monkeypatch, capsys
):
    from phrvla.dataset import LeRobotSource
    from phrvla.encoders.base import FrameEncoder
    from phrvla.inspect import check_store

    real, calls = FrameEncoder.encode, []

    def exhausted(self, pixels):
        calls.append(len(pixels))
        if len(calls) == 3:  # as CUDA raises it (the CPU allocator's RuntimeError is told apart the same way)
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB. GPU 0 has 1.5 GiB free.")
        return real(self, pixels)

    monkeypatch.setattr(FrameEncoder, "encode", exhausted)
    out = tmp_path / "s.zarr"
    assert precompute(*_base(dataset_root, siglip_dir, out), "--batch-size", "4") == 2  # was: a traceback
    line = _error_line(capsys)
    assert "the encoder ran out of cpu memory on a batch of 4 frames (CUDA out of memory. Tried" in line
    assert "lower --batch-size and re-run to resume" in line
    monkeypatch.undo()
    assert precompute(*_base(dataset_root, siglip_dir, out), "--batch-size", "4") == 0
    assert check_store(TargetStore.open(out), LeRobotSource(REPO_ID, dataset_root)) == []


def test_store_of_a_newer_format_version_is_refused_by_the_clis(
    tmp_path, dataset_root, siglip_store, siglip_dir, capsys
):
    from conftest import inspect

    store = copy_tree(siglip_store, tmp_path / "newer.zarr")
    zarr.open_group(store, mode="r+").attrs["format_version"] = 99
    before = tree_digest(store)
    assert precompute(*_base(dataset_root, siglip_dir, store)) == 2
    assert "has format version 99, newer than this phrvla reads (3); upgrade phrvla" in _error_line(capsys)
    assert inspect(store) == 2
    assert "newer than this phrvla reads" in capsys.readouterr().err
    assert tree_digest(store) == before


def _in_small_filesystem(tmp_path, options: str, args: list) -> subprocess.CompletedProcess:
    """Runs phrvla-precompute with its --out on a fresh tmpfs mounted with `options`, in a private mount namespace."""
    import shlex

    if shutil.which("unshare") is None:
        pytest.fail("these tests need util-linux's unshare (user and mount namespaces) to mount a small tmpfs")
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    cmd = shlex.join([sys.executable, "-m", "phrvla.cli.precompute", "--no-progress", *map(str, args)])
    script = f"mount -t tmpfs -o {options} tmpfs {shlex.quote(str(mnt))} && {cmd}"
    return subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True, text=True, timeout=120)


def test_full_disk_fails_with_one_line_and_keeps_completed_work(tmp_path, dataset_root, siglip_dir):
    # 104 KiB: the empty store fits, the first shards of latents do not
    out = tmp_path / "mnt" / "s.zarr"
    r = _in_small_filesystem(tmp_path, "size=104k", _base(dataset_root, siglip_dir, out) + ["--shard-rows", "8"])
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("phrvla-precompute: error:")]
    assert len(lines) == 1, r.stderr
    assert "No space left on device" in lines[0] and "completed episodes are kept" in lines[0]
    (tmp_path / "smaller").mkdir()  # 48 KiB: not even the empty store fits
    out = tmp_path / "smaller" / "mnt" / "s.zarr"
    r = _in_small_filesystem(tmp_path / "smaller", "size=48k", _base(dataset_root, siglip_dir, out))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr  # was: zarr's OSError traceback
    assert f"error: cannot create the store at {out} (No space left on device); free space or choose" in r.stderr


def test_out_inside_the_dataset_is_refused(tmp_path, dataset_root, siglip_dir, capsys):
    out = Path(dataset_root) / "s.zarr"  # was accepted: a re-recorded dataset would take the store with it
    assert precompute(*_base(dataset_root, siglip_dir, out)) == 2
    err = _error_line(capsys)
    assert f"--out {out} is inside dataset {Path(dataset_root).resolve()}; choose a path outside it" in err
    assert not out.exists()


def test_read_only_output_location(tmp_path, dataset_root, siglip_dir):
    out = tmp_path / "mnt" / "s.zarr"
    r = _in_small_filesystem(tmp_path, "ro,size=1m", _base(dataset_root, siglip_dir, out))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("phrvla-precompute: error:")]
    assert len(lines) == 1 and f"cannot create --out {out} (Read-only file system)" in lines[0], r.stderr


class _Payload:
    """Pickles to a call of os.system: what a malicious pytorch_model.bin carries."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_pickle_checkpoint_code_is_never_run(tmp_path, dataset_root, siglip_dir, capsys):
    from safetensors.torch import load_file

    evil = copy_tree(siglip_dir, tmp_path / "evil")
    weights = load_file(evil / "model.safetensors")
    (evil / "model.safetensors").unlink()
    marker = tmp_path / "code-ran"
    torch.save({**weights, "payload": _Payload(marker)}, evil / "pytorch_model.bin")  # pickle-only checkpoint
    assert precompute(*_base(dataset_root, evil, tmp_path / "s.zarr")) == 2
    assert "cannot load SigLIP vision weights" in _error_line(capsys)
    assert not marker.exists()  # loaded with weights_only: the pickled call was refused, not run
    # the same weights as a plain pickle of tensors load (weights_only accepts them) and give the same store
    torch.save(weights, evil / "pytorch_model.bin")
    assert precompute(*_base(dataset_root, evil, tmp_path / "s.zarr")) == 0


def test_store_attributes_are_plain_json(siglip_store):
    meta = json.loads((siglip_store / "zarr.json").read_text())  # plain JSON: nothing is unpickled on open
    assert meta["attributes"]["format"] == "phrvla-targets"
    assert json.loads(json.dumps(meta["attributes"])) == dict(zarr.open_group(siglip_store, mode="r").attrs)
    for f in siglip_store.rglob("zarr.json"):
        json.loads(f.read_text())
    assert not [f for f in siglip_store.rglob("*") if f.suffix in (".pkl", ".pickle", ".pt", ".bin")]


def test_empty_dataset(tmp_path, siglip_dir, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {"observation.images.wrist": {"dtype": "video", "shape": (32, 32, 3), "names": ["h", "w", "c"]}}
    LeRobotDataset.create(repo_id="phrvla/empty", fps=10, features=features, root=tmp_path / "empty")  # no episode
    args = ["--dataset", "phrvla/empty", "--root", tmp_path / "empty", "--encoder", "siglip"]
    assert precompute(*args, "--encoder-path", siglip_dir, "--out", tmp_path / "s.zarr") == 2
    assert "has no episodes; record or convert some first" in _error_line(capsys)
    assert not (tmp_path / "s.zarr").exists()


def test_overwrite_keeps_the_old_store_until_the_new_one_exists(
    tmp_path, dataset_root, siglip_store, siglip_dir, monkeypatch, capsys
):
    from phrvla.store import TargetStore

    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    before = tree_digest(store)
    args = _base(dataset_root, siglip_dir, store) + ["--overwrite"]
    # a bad camera list is refused before anything is deleted (it used to delete the store, then crash)
    assert precompute(*args, "--cameras", f"{WRIST},{WRIST}") == 2
    assert "names camera" in _error_line(capsys)
    assert tree_digest(store) == before

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(TargetStore, "create", interrupted)  # an interrupt while the new store is created
    assert precompute(*args, "--cameras", WRIST) == 130
    assert "interrupted; completed work is kept" in capsys.readouterr().err
    assert tree_digest(store) == before and [p.name for p in tmp_path.iterdir()] == ["s.zarr"]
    monkeypatch.undo()
    again = copy_tree(store, tmp_path / "again.zarr")
    assert precompute(*args, "--cameras", WRIST) == 0
    assert zarr.open_group(store, mode="r").attrs["cameras"] == [WRIST]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.zarr", "s.zarr"]  # the old one, moved aside, is gone

    import phrvla.precompute

    real_rmtree = shutil.rmtree

    def undeletable(path, **kw):  # the replaced store: e.g. a reader holds its files open on a network filesystem
        if ".replaced-" in str(path):
            raise OSError("Device or resource busy")
        real_rmtree(path, **kw)

    monkeypatch.setattr(phrvla.precompute.shutil, "rmtree", undeletable)
    assert precompute(*_base(dataset_root, siglip_dir, again), "--overwrite", "--cameras", WRIST) == 0
    err = capsys.readouterr().err
    aside = [p for p in tmp_path.iterdir() if p.name.startswith(".again.zarr.replaced-")]
    assert len(aside) == 1 and f"could not delete the replaced store at {aside[0]}" in err and "Traceback" not in err
    assert zarr.open_group(again, mode="r").attrs["cameras"] == [WRIST]  # the new store is in place


def _cut_root_metadata(store: Path) -> None:
    text = (store / "zarr.json").read_text()
    (store / "zarr.json").write_text(text[: len(text) // 2])


def _drop_attr(table: str, key: str):
    def drop(store: Path) -> None:
        root = json.loads((store / "zarr.json").read_text())
        del root["attributes"][table][key]
        (store / "zarr.json").write_text(json.dumps(root))

    return drop


def _reshape_mean(store: Path) -> None:
    meta = json.loads((store / WRIST / "mean" / "zarr.json").read_text())
    meta["shape"][0] -= 1
    (store / WRIST / "mean" / "zarr.json").write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "damage, message",
    [
        (
            lambda store: shutil.rmtree(store / WRIST / "delta_mean"),
            f"is incomplete: missing '{WRIST}/delta_mean'; recreate",
        ),
        (_cut_root_metadata, "is damaged: its root zarr.json cannot be read (JSONDecodeError"),
        (_reshape_mean, f"is damaged: {WRIST}/mean has shape (23, 32), expected (24, 32); delete the whole store"),
        # cut before its format: was "exists and is not a phrvla target store" (never deleted, even with --overwrite)
        (lambda store: (store / "zarr.json").write_text(""), "is damaged: its root zarr.json is empty"),
        (lambda store: (store / "zarr.json").unlink(), "is damaged: its root zarr.json is missing"),
        # were: a resume with any weights (nothing to compare them with), and a KeyError even with --overwrite
        (_drop_attr("encoder", "weights_sha256"), "is damaged: its root attributes lack encoder.weights_sha256"),
        (_drop_attr("dataset", "fingerprint"), "is damaged: its root attributes lack dataset.fingerprint"),
    ],
    ids=[
        "array-lost",
        "root-metadata-cut",
        "array-shape-changed",
        "root-metadata-empty",
        "root-metadata-lost",
        "weights-hash-lost",
        "fingerprint-lost",
    ],  # fmt: skip
)
def test_overwrite_replaces_a_store_that_cannot_be_opened(
    tmp_path, dataset_root, siglip_store, siglip_dir, capsys, damage, message
):
    from phrvla.dataset import LeRobotSource
    from phrvla.inspect import check_store

    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    damage(store)
    args = _base(dataset_root, siglip_dir, store)
    assert precompute(*args) == 2
    line = _error_line(capsys)
    assert f"target store {store} {message}" in line
    assert "--overwrite" in line  # what the next line runs
    assert inspect(store, "--check") == 1  # a problem listed (was: exit 2 for the last two)
    assert message in capsys.readouterr().out
    assert precompute(*args, "--overwrite") == 0  # what the message says (was: the same error again, but the first)
    assert check_store(TargetStore.open(store), LeRobotSource(REPO_ID, dataset_root)) == []


def test_a_store_created_by_a_concurrent_run_is_resumed(
    tmp_path, dataset_root, siglip_store, siglip_dir, monkeypatch, capsys
):
    import phrvla.store

    out = tmp_path / "s.zarr"
    real = phrvla.store.os.rename

    def other_run_first(src, dst):  # the other run renames its new store into place just before this one
        if Path(dst) == out and not out.exists():
            shutil.copytree(siglip_store, out)
        real(src, dst)

    monkeypatch.setattr(phrvla.store.os, "rename", other_run_first)
    args = _base(dataset_root, siglip_dir, out) + ["--batch-size", "5", "--chunk-rows", "4", "--shard-rows", "8"]
    assert precompute(*args) == 0
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err and "0 episodes written, 3 already complete" in cap.out


def test_a_store_another_run_is_writing_to_is_refused_and_left_intact(
    tmp_path, dataset_root, siglip_store, siglip_dir, capsys
):
    store = copy_tree(siglip_store, tmp_path / "s.zarr")
    flags = zarr.open_array(store / "meta" / "complete", mode="r+")
    flags[1] = False  # episode 1 left to do, as in a store being written
    before = tree_digest(store)
    other = hold_lock(writer_lock(store))  # as a running phrvla-precompute holds it, decode workers forked
    try:
        base = _base(dataset_root, siglip_dir, store) + ["--batch-size", "5"]
        # resuming into it, replacing it, and on a Dask cluster (refused before one is started)
        for extra in ([], ["--overwrite", "--dtype", "float32"], ["--workers", "1"]):
            assert precompute(*base, *extra) == 2  # was: both runs wrote episode 1's shards
            line = _error_line(capsys)
            assert f"another phrvla-precompute is writing to {store} now; let it finish" in line, extra
            assert tree_digest(store) == before
        assert inspect(store) == 0
        assert "(a phrvla-precompute is writing to it now)" in capsys.readouterr().out
    finally:
        other.kill()
        other.wait()
    try:
        os.kill(other.child, 0)  # its child still runs
        assert precompute(*base) == 0  # the lock went with its process (killed), not with the child
    finally:
        os.kill(other.child, signal.SIGKILL)
    assert "1 episodes written, 2 already complete" in capsys.readouterr().out
    assert inspect(store) == 0 and "writing to it now" not in capsys.readouterr().out


def test_resume_with_another_explicit_layout_is_refused(tmp_path, dataset_root, siglip_store, siglip_dir, capsys):
    store = copy_tree(siglip_store, tmp_path / "s.zarr")  # made with --chunk-rows 4 --shard-rows 8, lz4
    before = tree_digest(store)
    for extra, why in [
        (["--compressor", "zstd"], "cname lz4, this run asks for zstd (drop --compressor to resume into it)"),
        (["--shard-rows", "16"], "shard_rows 8, this run asks for 16 (drop --shard-rows"),
        (["--chunk-rows", "2"], "chunk_rows 4, this run asks for 2 (drop --chunk-rows"),
    ]:
        assert precompute(*_base(dataset_root, siglip_dir, store), *extra) == 2
        line = _error_line(capsys)
        assert f"was made with {why}" in line and "--overwrite" in line
        assert tree_digest(store) == before
    for extra in ([], ["--compressor", "lz4", "--shard-rows", "8", "--chunk-rows", "4"]):  # unset or equal: resumed
        assert precompute(*_base(dataset_root, siglip_dir, store), *extra) == 0
        assert "3 already complete" in capsys.readouterr().out


def test_malformed_dataset_info_json(tmp_path, dataset_root, siglip_dir, capsys):
    from conftest import inspect

    bad = copy_tree(dataset_root, tmp_path / "bad")
    (bad / "meta" / "info.json").write_text('{"codebase_version": "v3.0",')
    assert precompute(*_base(bad, siglip_dir, tmp_path / "s.zarr")) == 2
    assert f"cannot read {bad}/meta/info.json (JSONDecodeError: " in _error_line(capsys)
    assert inspect(bad) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "phrvla-inspect: error: cannot read" in err


def test_missing_metadata_files_and_a_bad_fps_are_named_not_blamed_on_the_hub(tmp_path, dataset_root, capsys):
    from conftest import inspect

    for part in ("tasks.parquet", "episodes"):  # was: "... Cannot reach https://huggingface.co ... HF_HUB_OFFLINE"
        bad = copy_tree(dataset_root, tmp_path / part)
        if part == "episodes":
            shutil.rmtree(bad / "meta" / "episodes")
            (bad / "meta" / "episodes").mkdir()  # the folder, without its parquet files
        else:
            (bad / "meta" / part).unlink()
        assert inspect(bad) == 2
        want = "tasks.parquet" if part == "tasks.parquet" else "episodes/*/*.parquet"
        assert f"dataset {bad} is incomplete: no meta/{want}; restore it" in _error_line(capsys, "phrvla-inspect")
    bad = copy_tree(dataset_root, tmp_path / "fps")
    info = json.loads((bad / "meta" / "info.json").read_text())
    for fps in ("ten", 10.5, 0.1):  # were: int('ten') traceback; 10 and 0 recorded
        (bad / "meta" / "info.json").write_text(json.dumps({**info, "fps": fps}))
        assert inspect(bad) == 2
        want = f"meta/info.json: fps must be a positive whole number, as LeRobot records it, got {fps!r}"
        assert want in _error_line(capsys, "phrvla-inspect")


def test_episode_indices_that_are_not_their_positions_are_refused(tmp_path, dataset_root, siglip_dir, capsys):
    import pyarrow.parquet as pq

    bad = copy_tree(dataset_root, tmp_path / "gap")
    (table_file,) = (bad / "meta" / "episodes").rglob("*.parquet")
    table = pq.read_table(table_file)
    indices = table.column("episode_index").to_pylist()
    indices[-1] = len(indices) + 2  # e.g. episodes deleted by hand: lerobot would look it up by position
    column = table.schema.get_field_index("episode_index")
    pq.write_table(table.set_column(column, "episode_index", [indices]), table_file)
    assert precompute(*_base(bad, siglip_dir, tmp_path / "s.zarr")) == 2  # was: a store, then a traceback in training
    line = _error_line(capsys)
    assert f"lists episode {len(indices) + 2} in row {len(indices) - 1} of its episode table" in line
    assert f"needs episodes 0..{len(indices) - 1} in order" in line
    assert not (tmp_path / "s.zarr").exists()


def test_a_data_file_cut_short_is_named_in_one_line(tmp_path, dataset_root, siglip_dir, capsys):
    bad = copy_tree(dataset_root, tmp_path / "cut")
    (data,) = (bad / "data").rglob("*.parquet")
    os.truncate(data, 100)
    assert precompute(*_base(bad, siglip_dir, tmp_path / "s.zarr")) == 2  # was: pyarrow's traceback
    assert f"dataset {bad} is damaged: {data.relative_to(bad)} cannot be read (" in _error_line(capsys)
    assert inspect(bad) == 2
    assert f"phrvla-inspect: error: dataset {bad} is damaged" in capsys.readouterr().err


def test_an_encoder_giving_nan_is_told_apart_from_a_dtype_overflow(
    tmp_path, dataset_root, siglip_dir, monkeypatch, capsys
):
    from phrvla.encoders.siglip import SiglipEncoder

    real = SiglipEncoder.forward
    monkeypatch.setattr(SiglipEncoder, "forward", lambda self, pixels: real(self, pixels) * float("nan"))
    out = tmp_path / "s.zarr"
    assert precompute(*_base(dataset_root, siglip_dir, out), "--dtype", "float32") == 2
    line = _error_line(capsys)
    assert "the encoder's latents are not finite (NaN or inf) even in float32; check the encoder" in line
    assert "re-run with --dtype float32" not in line  # was the advice, though the store already was float32
    assert not TargetStore.open(out).complete().any()


def test_an_out_that_is_a_link_writes_the_store_it_points_to(tmp_path, dataset_root, siglip_dir, capsys):
    from phrvla.dataset import LeRobotSource
    from phrvla.inspect import check_store

    big = tmp_path / "big"
    big.mkdir()
    link = tmp_path / "s.zarr"
    link.symlink_to(big / "s.zarr")  # the store is to live on another disk; it does not exist yet
    assert precompute(*_base(dataset_root, siglip_dir, link)) == 0  # was: a NotADirectoryError traceback
    assert link.is_symlink() and (big / "s.zarr" / "zarr.json").is_file()
    assert precompute(*_base(dataset_root, siglip_dir, link), "--dtype", "float32", "--overwrite") == 0
    err = capsys.readouterr().err
    assert "could not delete the replaced store" not in err  # was: the link renamed and the store left behind
    assert link.is_symlink() and sorted(p.name for p in tmp_path.iterdir()) == ["big", "s.zarr"]
    assert sorted(p.name for p in big.iterdir()) == ["s.zarr"]  # no hidden old store left beside it
    assert TargetStore.open(link).attrs["dtype"] == "float32"
    assert check_store(TargetStore.open(link), LeRobotSource(REPO_ID, dataset_root)) == []
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "e.zarr").symlink_to(empty)  # a link to an empty directory
    assert precompute(*_base(dataset_root, siglip_dir, tmp_path / "e.zarr")) == 0  # was: NotADirectoryError
    assert (empty / "zarr.json").is_file()


def test_a_shared_video_cut_short_and_restored_resumes_its_store(tmp_path, dataset_root, siglip_dir, capsys):
    root = copy_tree(dataset_root, tmp_path / "data")
    (video,) = (root / "videos" / FRONT).rglob("*.mp4")  # every episode of the camera in one file
    good = video.read_bytes()
    video.write_bytes(good[: len(good) * 6 // 10])  # its header intact: the first episode still decodes
    out = tmp_path / "s.zarr"
    assert precompute(*_base(root, siglip_dir, out)) == 1
    done = TargetStore.open(out).complete()
    assert done.any() and not done.all()
    video.write_bytes(good)  # restored
    assert precompute(*_base(root, siglip_dir, out)) == 0  # was: "made with other frames of episodes 0"
    assert TargetStore.open(out).complete().all()
    capsys.readouterr()
    video.unlink()  # gone (e.g. not downloaded yet): which frames it held cannot be told, so nothing is refused
    from phrvla.dataset import LeRobotSource

    assert TargetStore.open(out).changed_frames(LeRobotSource(REPO_ID, root)) == []  # was: every episode "changed"


def test_recovery_of_a_killed_overwrite_touches_only_its_own_store(tmp_path, siglip_store, caplog):
    from phrvla.precompute import _recover_killed_replacement

    other = copy_tree(siglip_store, tmp_path / ".run1.zarr.replaced-0000abcd")  # another store's, run1.zarr
    creating = tmp_path / ".run1.zarr.creating-0000abcd"
    creating.mkdir()
    _recover_killed_replacement(tmp_path / "run[1].zarr")  # was: a glob pattern that matched run1.zarr's
    assert other.is_dir() and creating.is_dir() and not (tmp_path / "run[1].zarr").exists()
    first = copy_tree(siglip_store, tmp_path / ".s.zarr.replaced-00000001")  # two killed replacements of s.zarr
    second = copy_tree(siglip_store, tmp_path / ".s.zarr.replaced-00000002")
    with caplog.at_level("WARNING", logger="phrvla.precompute"):
        _recover_killed_replacement(tmp_path / "s.zarr")
    assert first.is_dir() and second.is_dir() and not (tmp_path / "s.zarr").exists()  # was: one moved back, by name
    assert f"still at {first}" in caplog.text and f"still at {second}" in caplog.text


def test_check_of_a_store_whose_camera_became_images_is_one_report(tmp_path, dataset_root, siglip_store, capsys):
    images = copy_tree(dataset_root, tmp_path / "images")
    info = json.loads((images / "meta" / "info.json").read_text())
    info["features"][FRONT]["dtype"] = "image"
    (images / "meta" / "info.json").write_text(json.dumps(info))
    assert inspect(siglip_store, "--check", "--root", images) == 1  # was: a KeyError traceback
    out = capsys.readouterr()
    assert "Traceback" not in out.err and "dataset fingerprint differs" in out.out


def test_a_camera_declared_images_without_their_column_is_refused_before_the_store(
    tmp_path, dataset_root, siglip_dir, capsys
):
    images = copy_tree(dataset_root, tmp_path / "images")
    info = json.loads((images / "meta" / "info.json").read_text())
    info["features"][FRONT]["dtype"] = "image"  # a video camera edited: its frames are in no data column
    (images / "meta" / "info.json").write_text(json.dumps(info))
    out = tmp_path / "s.zarr"
    assert precompute(*_base(images, siglip_dir, out)) == 2  # was: every episode failed (IndexError), exit 1
    line = _error_line(capsys)
    assert f"meta/info.json declares camera '{FRONT}' as images in the data files, but data/chunk-000/" in line
    assert "has no such column; fix its dtype in meta/info.json" in line and not out.exists()  # no empty store


def test_a_selection_whose_episodes_all_lack_a_file_is_refused_before_the_store(
    tmp_path, split_dataset_root, siglip_dir, capsys
):
    root = copy_tree(split_dataset_root, tmp_path / "split")
    videos = sorted((root / "videos" / WRIST).rglob("*.mp4"))  # one per episode
    for video in videos[:2]:
        video.unlink()  # e.g. not downloaded (yet)
    args = ["--dataset", "phrvla/split", "--root", root, "--encoder", "siglip", "--encoder-path", siglip_dir]
    out = tmp_path / "s.zarr"
    assert precompute(*args, "--out", out, "--episodes", "0-1") == 2  # was: an empty store, both episodes failed
    line = _error_line(capsys)
    assert (
        f"dataset {root} is incomplete: {videos[0].relative_to(root)} (and 1 more) is missing, so none of the 2" in line
    )
    assert not out.exists()
    assert precompute(*args, "--out", out, "--episodes", "0-2") == 1  # one whole episode: written, the others fail
    assert zarr.open_group(out, mode="r")["meta"]["complete"][:].tolist() == [False, False, True, False, False, False]


def test_an_open_start_episode_range_is_said_to_start_at_0(dataset_root, caplog):
    from phrvla.dataset import LeRobotSource

    with caplog.at_level("WARNING", logger="phrvla.dataset"):
        chosen = LeRobotSource(REPO_ID, dataset_root).select_episodes("-1")
    assert [e.index for e in chosen] == [0, 1]  # as documented, not Python's last episode (2)
    assert "--episodes '-1' is the range 0-1 (for the last episode, give its number)" in caplog.text


def test_the_videos_of_a_camera_left_out_are_not_needed(tmp_path, dataset_root, siglip_dir, capsys):
    data = copy_tree(dataset_root, tmp_path / "data")
    shutil.rmtree(data / "videos" / FRONT)  # e.g. a download of the wrist videos alone
    out = tmp_path / "s.zarr"
    assert precompute(*_base(data, siglip_dir, out), "--cameras", WRIST) == 0  # was refused by the check of files
    assert zarr.open_group(out, mode="r")["meta"]["complete"][:].all()
