"""A run killed with SIGKILL at any stage resumes to the store an uninterrupted run writes."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import zarr
from conftest import assert_same_store, tree_digest

from phrvla.dataset import LeRobotSource
from phrvla.inspect import check_store
from phrvla.store import ARRAYS, TargetStore

CAM = "observation.images.wrist"


def _run(root, model, out, crash_at: str | None = None, *extra: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PHRVLA_CRASH_AT"}
    if crash_at:
        env["PHRVLA_CRASH_AT"] = crash_at
    cmd = [
        sys.executable, "-m", "phrvla.cli.precompute", "--no-progress", "--dataset", "phrvla/split",
        "--root", str(root), "--encoder", "siglip", "--encoder-path", str(model), "--out", str(out),
        "--batch-size", "4", "--chunk-rows", "4", "--shard-rows", "8", *extra,
    ]  # fmt: skip
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def reference_store(tmp_path_factory, split_dataset_root, siglip_dir):
    out = tmp_path_factory.mktemp("ref") / "ref.zarr"
    r = _run(split_dataset_root, siglip_dir, out)
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.slow
# each point is hit a deterministic number of times; how many episodes one mark call covers depends
# on the writer thread's timing, so only the first mark is a fixed moment
@pytest.mark.parametrize("crash_at", ["decode:5", "encode:6", "write:3", "write:7", "mark:1"])
def test_kill_and_resume_equals_uninterrupted(tmp_path, split_dataset_root, siglip_dir, reference_store, crash_at):
    out = tmp_path / "killed.zarr"
    r = _run(split_dataset_root, siglip_dir, out, crash_at)
    assert r.returncode == -signal.SIGKILL, (r.returncode, r.stderr)
    # what was marked complete before the kill is intact and correct
    killed = TargetStore.open(out)
    done = killed.complete()
    assert not done.all()
    if crash_at == "mark:1":
        assert not done.any()  # killed while marking the first episodes: none is marked
    ref = zarr.open_group(reference_store, mode="r")
    for ep, ok in zip(killed.episodes(), done, strict=True):
        if ok:
            rows = slice(ep.first, ep.last + 1)
            for name in ARRAYS:
                np.testing.assert_allclose(killed.array(CAM, name)[rows], ref[CAM][name][rows], atol=1e-3)
    num_done_before = int(done.sum())

    r = _run(split_dataset_root, siglip_dir, out)
    assert r.returncode == 0, r.stderr
    skipped = int(re.search(r"(\d+) already complete", r.stdout).group(1))
    written = int(re.search(r"(\d+) episodes written", r.stdout).group(1))
    assert skipped == num_done_before and written == 6 - num_done_before  # completed ones are not re-encoded
    assert_same_store(out, reference_store)
    src = LeRobotSource("phrvla/split", split_dataset_root)
    assert check_store(TargetStore.open(out), src) == []


# a precompute that pauses as it starts marking episodes complete the second time (the first episodes are
# marked, more are durable but not yet marked), until the file GO exists (having written PAUSED)
_PAUSING_RUN = """
import pathlib, sys, time
import phrvla.store as st
crash_point, hits, tmp = st.crash_point, [0], pathlib.Path(sys.argv[1])
def pausing(name):
    if name == "mark":
        hits[0] += 1
        if hits[0] == 2:
            (tmp / "PAUSED").touch()
            while not (tmp / "GO").exists():
                time.sleep(0.05)
    crash_point(name)
st.crash_point = pausing
from phrvla.cli.precompute import entry
sys.argv = ["phrvla-precompute", *sys.argv[2:]]
entry()
"""


def test_readers_during_a_run_see_only_complete_episodes(tmp_path, split_dataset_root, siglip_dir, reference_store):
    """A trainer's DataLoader workers read a store that a precompute in another process is still writing."""
    import time

    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from phrvla.errors import PhrvlaError
    from phrvla.targets import PHRDataset, TargetReader, TargetSpec

    out = tmp_path / "live.zarr"
    cmd = [
        sys.executable, "-c", _PAUSING_RUN, str(tmp_path), "--no-progress", "--dataset", "phrvla/split",
        "--root", str(split_dataset_root), "--encoder", "siglip", "--encoder-path", str(siglip_dir), "--out", str(out),
        "--batch-size", "4", "--chunk-rows", "4", "--shard-rows", "8", "--decode-workers", "0",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "PAUSED").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        store = TargetStore.open(out)
        done = store.complete()
        episodes = store.episodes()
        complete = [e.index for e, ok in zip(episodes, done, strict=True) if ok]
        incomplete = [e for e, ok in zip(episodes, done, strict=True) if not ok]
        assert 0 < len(complete) < 6  # the first marked episodes; the next are durable, not yet marked
        rows = [r for e in episodes if e.index in complete for r in range(e.first, e.last + 1)]
        assert np.flatnonzero(store.filled_rows()).tolist() == rows
        # the rows a reader may use are exactly those of the complete episodes, and they are final
        spec = TargetSpec(cameras=(CAM,), horizon=2)
        live, ref = TargetReader(out, spec), TargetReader(reference_store, spec)
        loader = torch.utils.data.DataLoader(rows, batch_size=None, num_workers=2, collate_fn=live)
        for row, (target, mask) in zip(rows, loader, strict=True):
            want, want_mask = ref(row)
            torch.testing.assert_close(target, want, atol=1e-3, rtol=1e-3)
            assert torch.equal(mask, want_mask)
        # a trainer's dataset over an episode still being computed is refused; over complete ones it works
        with pytest.raises(PhrvlaError, match=rf"episodes \[{incomplete[0].index}.*are not complete"):
            PHRDataset(LeRobotDataset("phrvla/split", root=split_dataset_root), live)
        ds = PHRDataset(LeRobotDataset("phrvla/split", root=split_dataset_root, episodes=complete), live)
        assert len(ds) == len(rows)
    finally:
        (tmp_path / "GO").touch()
        stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert "6 episodes written" in stdout
    assert_same_store(out, reference_store)


@pytest.mark.parametrize("crash_at", ["aside", "replaced"])
def test_an_overwrite_killed_midway_loses_neither_store(
    tmp_path, split_dataset_root, siglip_dir, reference_store, crash_at
):
    out = tmp_path / "s.zarr"
    shutil.copytree(reference_store, out)
    before = tree_digest(out)
    overwrite = ("--overwrite", "--dtype", "float32")
    r = _run(split_dataset_root, siglip_dir, out, crash_at, *overwrite)
    assert r.returncode == -signal.SIGKILL, r.stderr
    if crash_at == "aside":  # killed before the new store existed; the user thinks better of replacing it
        (tmp_path / ".s.zarr.creating-0badf00d").mkdir()  # as a creation killed before its rename leaves it
        r = _run(split_dataset_root, siglip_dir, out)
        assert r.returncode == 0 and "the old store is back" in r.stderr, r.stderr  # was: hidden, a new one made
        assert "0 episodes written, 6 already complete" in r.stdout
        assert tree_digest(out) == before and not [
            *tmp_path.glob(".s.zarr.replaced-*"),
            *tmp_path.glob(".s.zarr.creat*"),
        ]
    else:  # killed after the new (float32, empty) store existed: the command run again resumes it
        r = _run(split_dataset_root, siglip_dir, out, None, *overwrite)
        (aside,) = tmp_path.glob(".s.zarr.replaced-*")
        assert r.returncode == 0 and f"a store it had moved aside is still at {aside}" in r.stderr, r.stderr
        assert tree_digest(aside) == before and TargetStore.open(out).complete().all()
