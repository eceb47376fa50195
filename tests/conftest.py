"""Shared offline fixtures: synthetic LeRobot datasets and tiny random-weight encoders."""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # no test may reach a hub

from phrvla import tiny  # noqa: E402
from phrvla.cli import inspect as inspect_cli  # noqa: E402
from phrvla.cli import precompute as precompute_cli  # noqa: E402
from phrvla.errors import run_cli  # noqa: E402

REPO_ID = "phrvla/fixture"
WRIST, FRONT = "observation.images.wrist", "observation.images.front"
LENGTHS = [7, 12, 5]  # ragged on purpose


@pytest.fixture(scope="session")
def dataset_root(tmp_path_factory) -> Path:
    """3 episodes (7, 12, 5 frames), two cameras of different sizes, AV1 videos."""
    return make_fixture_dataset(tmp_path_factory.mktemp("data") / "fixture")


@pytest.fixture(scope="session")
def image_dataset_root(tmp_path_factory) -> Path:
    """The fixture's episodes with the wrist camera stored as PNG images in the data files (spread over several
    files), the front camera as video."""
    root = tmp_path_factory.mktemp("data") / "images"
    spec = tiny.SyntheticSpec(episode_lengths=LENGTHS, image_cameras=(WRIST,), data_files_size_in_mb=0.001)
    tiny.make_dataset(root, repo_id=REPO_ID, spec=spec)
    return root


@pytest.fixture(scope="session")
def split_dataset_root(tmp_path_factory) -> Path:
    """6 episodes, one video file per episode (so one file can be corrupted alone), one camera."""
    root = tmp_path_factory.mktemp("data") / "split"
    spec = tiny.SyntheticSpec(
        episode_lengths=[9, 14, 6, 11, 8, 13], cameras={WRIST: (48, 48)}, video_files_size_in_mb=0.001
    )
    tiny.make_dataset(root, repo_id="phrvla/split", spec=spec)
    return root


@pytest.fixture(scope="session")
def vlm_dir(tmp_path_factory) -> Path:
    """A tiny random-weight SmolVLM with tokenizer and processor, saved like a hub checkpoint."""
    return tiny.build_smolvlm(tmp_path_factory.mktemp("models") / "smolvlm")


# debug-sized SmolVLA around `vlm_dir` (chunk of 10 actions, 64 px images, a small future head)
TINY_POLICY = tuple({**tiny.SMOLVLA_DEBUG, "head_width": 16, "head_num_heads": 2, "scheduler_warmup_steps": 2}.items())


@pytest.fixture(scope="session")
def siglip_dir(tmp_path_factory) -> Path:
    return tiny.build_siglip(tmp_path_factory.mktemp("models") / "siglip")


@pytest.fixture(scope="session")
def vjepa2_dir(tmp_path_factory) -> Path:
    return tiny.build_vjepa2(tmp_path_factory.mktemp("models") / "vjepa2")


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def tree_digest(path: Path) -> str:
    """A digest of every file's name and bytes under `path`: equal digests, an untouched tree."""
    h = hashlib.sha256()
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(path)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def sigint_default() -> None:
    """`preexec_fn` of a process a test Ctrl-C's: SIGINT back to its default, so that Python raises KeyboardInterrupt
    there even when the tests run with SIGINT ignored (a CI job started in the background with `&` inherits that,
    and an ignored signal stays ignored across exec: the process would never see the Ctrl-C)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def hold_lock(lock_file: Path, kind: str = "exclusive") -> subprocess.Popen:
    """Another process holding `phrvla.locks.exclusive(lock_file)` (or `.shared`), as a running phrvla CLI holds
    it, with a forked child (`.child`, its pid) that would outlive it if it were killed, as DataLoader workers
    can."""
    code = (
        f"import os, sys, time\nfrom pathlib import Path\nfrom phrvla.locks import {kind}\n"
        f"with {kind}(Path(sys.argv[1]), 'busy'):\n"
        "    child = os.fork()\n    if child == 0:\n        time.sleep(120)\n        os._exit(0)\n"
        "    print(child, flush=True)\n    time.sleep(120)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code, str(lock_file)], stdout=subprocess.PIPE, text=True)
    proc.child = int(proc.stdout.readline())
    return proc


def stop_holder(proc: subprocess.Popen) -> None:
    """Kills a `hold_lock` process and its forked child."""
    for pid in (proc.pid, proc.child):
        os.kill(pid, signal.SIGKILL)
    proc.wait()


def precompute(*args: str) -> int:
    """Runs `phrvla-precompute` in-process, exactly as the console script does."""
    return run_cli("phrvla-precompute", precompute_cli.main, ["--no-progress", *map(str, args)])


def inspect(*args: str) -> int:
    return run_cli("phrvla-inspect", inspect_cli.main, list(map(str, args)))


def make_fixture_dataset(root: Path) -> Path:
    tiny.make_dataset(root, repo_id=REPO_ID, spec=tiny.SyntheticSpec(episode_lengths=LENGTHS))
    return root


def make_fixture_store(out: Path, dataset_root: Path, siglip_dir: Path) -> Path:
    """The fixture store (also the golden store): both cameras, tiny SigLIP, batches crossing episodes."""
    rc = precompute(
        "--dataset", REPO_ID, "--root", dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir,
        "--out", out, "--batch-size", 5, "--chunk-rows", 4, "--shard-rows", 8,
    )  # fmt: skip
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def siglip_store(tmp_path_factory, dataset_root, siglip_dir) -> Path:
    return make_fixture_store(tmp_path_factory.mktemp("stores") / "siglip.zarr", dataset_root, siglip_dir)


def assert_same_store(a_path, b_path) -> None:
    """Two stores hold the same rows, flags, layout (chunks, shards, codecs) and attributes (`created` apart)."""
    import numpy as np
    import zarr

    from phrvla.store import ARRAYS

    a, b = zarr.open_group(a_path, mode="r"), zarr.open_group(b_path, mode="r")
    for name in ("episode_index", "first_index", "last_index", "complete", "delta_valid", "frames_digest"):
        np.testing.assert_array_equal(a["meta"][name][:], b["meta"][name][:])
    for name in ARRAYS:
        np.testing.assert_allclose(a[WRIST][name][:], b[WRIST][name][:], rtol=1e-3, atol=1e-3)
        assert a[WRIST][name].metadata.to_dict() == b[WRIST][name].metadata.to_dict()  # chunks, shards, codecs
    strip = lambda attrs: {k: v for k, v in attrs.items() if k != "created"}  # noqa: E731
    assert strip(dict(a.attrs)) == strip(dict(b.attrs))


def drop_tensors(weights: Path, part: str) -> None:
    """Rewrites a safetensors file without the tensors whose names contain `part` (a checkpoint cut short)."""
    from safetensors.torch import load_file, save_file

    kept = {k: v for k, v in load_file(weights).items() if part not in k}
    save_file(kept, weights, metadata={"format": "pt"})
