"""Stage one on Dask: same store as one process, on a LocalCluster and on separate loopback processes;
a killed worker loses only its task's episodes; an unreachable scheduler fails fast."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import REPO_ID, assert_same_store, precompute

from phrvla.dataset import Episode, LeRobotSource
from phrvla.distributed import CRASH_ENV, plan_tasks
from phrvla.inspect import check_store
from phrvla.store import TargetStore

LAYOUT = ["--batch-size", "4", "--chunk-rows", "4", "--shard-rows", "8"]
LENGTHS = [9, 14, 6, 11, 8, 13]  # the split fixture: rows 0-8, 9-22, 23-28, 29-39, 40-47, 48-60


def _args(root, model, out) -> list:
    return ["--dataset", "phrvla/split", "--root", root, "--encoder", "siglip", "--encoder-path", model, "--out", out]


def _check(root, out) -> None:
    assert check_store(TargetStore.open(out), LeRobotSource("phrvla/split", root)) == []


def _counts(stdout: str) -> tuple[int, int, int]:
    m = re.search(r"(\d+) episodes written, (\d+) already complete, (\d+) frames x cameras", stdout)
    return int(m.group(1)), int(m.group(2)), int(m.group(3))


@pytest.fixture(scope="module")
def reference(tmp_path_factory, split_dataset_root, siglip_dir):
    out = tmp_path_factory.mktemp("ref") / "single.zarr"
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT) == 0
    return out


@pytest.fixture(scope="module")
def loopback_cluster(tmp_path_factory):
    """`dask scheduler` and two `dask worker` processes on 127.0.0.1, as a user would start them."""
    from distributed import Client

    d = tmp_path_factory.mktemp("dask")
    file = d / "scheduler.json"
    log = open(d / "cluster.log", "w")
    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"}  # a killed task is not retried
    dask = [sys.executable, "-m", "dask"]
    procs = [
        subprocess.Popen(
            [*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", file],
            env=env, stdout=log, stderr=log,
        )
    ]  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not file.exists():
            assert time.monotonic() < deadline and procs[0].poll() is None, (d / "cluster.log").read_text()
            time.sleep(0.2)
        for _ in range(2):
            worker = [*dask, "worker", "--scheduler-file", file, "--host", "127.0.0.1", "--nthreads", "1"]
            procs.append(
                subprocess.Popen([*worker, "--no-dashboard", "--local-directory", d], env=env, stdout=log, stderr=log)
            )
        address = json.loads(file.read_text())["address"]
        with Client(address, timeout=30, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=120)
        yield address
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


def test_tasks_never_split_a_shard_between_groups():
    eps, first = [], 0
    for i, n in enumerate(LENGTHS):
        eps.append(Episode(i, first, first + n - 1, ()))
        first += n
    # one task per group: episodes meeting inside a shard are joined; 40-47 is exactly shard 5
    tasks = plan_tasks(eps, shard_rows=8, task_frames=10**9)
    assert [[e.index for e in t.episodes] for t in tasks] == [[0, 1, 2, 3], [4], [5]]
    assert [t.shards for t in tasks] == [(0, 4), (5, 5), (6, 7)]
    assert not any(a.shares_shard(b) for a in tasks for b in tasks if a is not b)
    # a group larger than task_frames is cut between episodes; the pieces share shards with neighbours
    tasks = plan_tasks(eps, shard_rows=8, task_frames=8)
    assert [[e.index for e in t.episodes] for t in tasks] == [[0], [1], [2, 3], [4], [5]]
    assert [a.number for a in tasks for b in tasks if a.number < b.number and a.shares_shard(b)] == [0, 1]
    assert sorted(e.index for t in tasks for e in t.episodes) == list(range(6))


@pytest.mark.slow
def test_local_cluster_of_two_workers_writes_the_single_process_store(
    tmp_path, split_dataset_root, siglip_dir, reference, capsys, caplog
):
    out = tmp_path / "dask.zarr"
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT, "--workers", "2") == 0
    assert _counts(capsys.readouterr().out) == (6, 0, sum(LENGTHS))
    # the cluster's own chatter stays out of the output, whoever set up the root logger (lerobot does, at import;
    # was: a "Register worker ..." INFO line per event under phrvla-pipeline)
    chatter = [r.getMessage() for r in caplog.records if r.name.startswith("distributed") and r.levelno < 40]
    assert chatter == []
    assert_same_store(out, reference)
    _check(split_dataset_root, out)


@pytest.mark.slow
def test_separate_scheduler_and_workers_write_the_single_process_store(
    tmp_path, split_dataset_root, siglip_dir, reference, loopback_cluster, capsys
):
    out = tmp_path / "dask.zarr"
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT, "--scheduler", loopback_cluster) == 0
    assert _counts(capsys.readouterr().out) == (6, 0, sum(LENGTHS))
    assert_same_store(out, reference)
    _check(split_dataset_root, out)


@pytest.mark.slow
def test_image_cameras_on_separate_workers_give_the_single_process_store(
    tmp_path, image_dataset_root, siglip_dir, loopback_cluster, capsys
):
    args = ["--dataset", REPO_ID, "--root", image_dataset_root, "--encoder", "siglip", "--encoder-path", siglip_dir]
    assert precompute(*args, *LAYOUT, "--out", tmp_path / "single.zarr") == 0
    assert precompute(*args, *LAYOUT, "--out", tmp_path / "dask.zarr", "--scheduler", loopback_cluster) == 0
    assert _counts(capsys.readouterr().out)[0] == 3  # every episode on the workers, none in this process
    assert_same_store(tmp_path / "dask.zarr", tmp_path / "single.zarr")
    assert LeRobotSource(REPO_ID, image_dataset_root).cameras["observation.images.wrist"].stored_as == "image"


@pytest.mark.slow
def test_a_killed_worker_loses_only_its_task(
    tmp_path, split_dataset_root, siglip_dir, reference, loopback_cluster, monkeypatch, capsys
):
    out = tmp_path / "killed.zarr"
    # every LocalCluster worker kill -9s itself once episode 2's rows are written (before its task returns);
    # tasks here: [0] [1] [2, 3] [4] [5] (test above), so episodes 2 and 3 are lost, the other four complete
    monkeypatch.setenv(CRASH_ENV, "2")
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT, "--workers", "2") == 1
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    assert "failed: episodes 2, 3 (17 frames): the Dask worker running them died" in captured.err
    assert "1 episodes failed" in captured.err
    assert _counts(captured.out)[:2] == (4, 0)
    assert TargetStore.open(out).complete().tolist() == [True, True, False, False, True, True]
    monkeypatch.delenv(CRASH_ENV)
    # the re-run (here on the other cluster) encodes exactly the missing 6 + 11 frames
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT, "--scheduler", loopback_cluster) == 0
    assert _counts(capsys.readouterr().out) == (2, 4, 6 + 11)
    assert_same_store(out, reference)
    _check(split_dataset_root, out)


def test_unreachable_scheduler_fails_within_seconds(tmp_path, split_dataset_root, siglip_dir, capsys):
    t = time.monotonic()
    args = _args(split_dataset_root, siglip_dir, tmp_path / "s.zarr")
    assert precompute(*args, "--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "2") == 2
    assert time.monotonic() - t < 15
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("phrvla-precompute: error:")]
    assert len(lines) == 1 and "cannot reach the Dask scheduler at tcp://127.0.0.1:9 within 2 s" in lines[0]
    assert not (tmp_path / "s.zarr").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--workers", "0"], "--workers must be positive"),
        (["--workers", "2", "--scheduler", "tcp://127.0.0.1:9"], "pass only one"),
        (["--decode-workers", "-1"], "--decode-workers must be at least 0"),
        (["--scheduler", "tcp://127.0.0.1:9", "--scheduler-timeout", "nan"], "--scheduler-timeout must be positive"),
        (["--scheduler", "notaurl"], "--scheduler 'notaurl' is not a Dask scheduler address (missing port number"),
        (["--scheduler", "foo://h:1"], "is not a Dask scheduler address (unknown protocol 'foo')"),
    ],
)
def test_bad_cluster_options(tmp_path, split_dataset_root, siglip_dir, extra, message, capsys):
    assert precompute(*_args(split_dataset_root, siglip_dir, tmp_path / "s.zarr"), *extra) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


@pytest.mark.slow
def test_workers_elsewhere_find_a_relative_checkpoint_and_reload_replaced_weights(
    tmp_path, split_dataset_root, reference, loopback_cluster, monkeypatch, capsys
):
    from phrvla import tiny
    from phrvla.encoders.base import weights_sha256

    model = tiny.build_siglip(tmp_path / "models" / "siglip")  # the fixture's encoder (seed 0), at a path of its own
    monkeypatch.chdir(tmp_path)  # the workers run in the directory the test session started in
    run = [*_args(split_dataset_root, "models/siglip", tmp_path / "a.zarr"), *LAYOUT, "--scheduler", loopback_cluster]
    assert precompute(*run) == 0  # was: "encoder path models/siglip does not exist" on the workers
    first = TargetStore.open(tmp_path / "a.zarr").attrs["encoder"]["weights_sha256"]
    assert TargetStore.open(tmp_path / "a.zarr").attrs["encoder"]["checkpoint"] == "models/siglip"  # as given
    assert first == TargetStore.open(reference).attrs["encoder"]["weights_sha256"]
    _check(split_dataset_root, tmp_path / "a.zarr")
    tiny.build_siglip(tmp_path / "seed1", seed=1)
    for f in (tmp_path / "seed1").iterdir():  # the same checkpoint directory, retrained meanwhile
        os.replace(f, model / f.name)
    run[run.index("--out") + 1] = tmp_path / "b.zarr"
    assert precompute(*run) == 0
    capsys.readouterr()
    recorded = TargetStore.open(tmp_path / "b.zarr").attrs["encoder"]["weights_sha256"]
    assert recorded == weights_sha256(model) != first  # was: the workers' cached encoder of the old weights
    a, b = (
        TargetStore.open(tmp_path / name).read("observation.images.wrist", "patch") for name in ("a.zarr", "b.zarr")
    )
    assert not np.array_equal(a, b)  # the new weights' latents, not the cached encoder's


def test_a_scheduler_without_workers_is_one_line(tmp_path, split_dataset_root, siglip_dir, capsys):
    from distributed import LocalCluster

    with LocalCluster(n_workers=0, processes=False, dashboard_address=":0") as cluster:
        args = [*_args(split_dataset_root, siglip_dir, tmp_path / "s.zarr"), "--scheduler", cluster.scheduler_address]
        assert precompute(*args, "--scheduler-timeout", "0.5") == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err  # was: distributed's WorkerStartTimeoutError
    assert "error: no Dask worker joined the scheduler within 3 s (6 x --scheduler-timeout); start workers" in err
    assert not (tmp_path / "s.zarr").exists()


_PAUSING_DRIVER = """
import pathlib, sys, time
import phrvla.distributed as d
tmp = pathlib.Path(sys.argv[1])
def pausing(*args, **kwargs):
    (tmp / "PAUSED").touch()
    while True:  # Ctrl-C arrives here, while the workers run the other tasks
        time.sleep(0.05)
d.mark_with_frames = pausing
from phrvla.cli.precompute import entry
sys.argv = ["phrvla-precompute", *sys.argv[2:]]
entry()
"""


@pytest.mark.slow
def test_ctrl_c_on_a_local_cluster_is_one_line_and_the_run_resumes(tmp_path, split_dataset_root, siglip_dir, reference):
    import signal

    out = tmp_path / "dask.zarr"
    args = [*_args(split_dataset_root, siglip_dir, out), *LAYOUT, "--workers", "2", "--no-progress"]
    cmd = [sys.executable, "-c", _PAUSING_DRIVER, str(tmp_path), *map(str, args)]
    # Ctrl-C in a terminal signals the whole process group: the driver and every Dask process it started
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 240
    while not (tmp_path / "PAUSED").exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert (tmp_path / "PAUSED").exists(), p.communicate()[1][-2000:]
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    # (multiprocessing's resource tracker may add its "leaked semaphore" warning after it, as it exits)
    assert any(line.startswith("phrvla-precompute: interrupted; completed work is kept") for line in err.splitlines())
    assert "Traceback" not in err and "AllExit" not in err, err[-3000:]  # was: each worker's, and asyncio's
    assert precompute(*args) == 0  # the next run completes the store
    assert_same_store(out, reference)


def _distributed_log_level() -> int:
    import logging

    return logging.getLogger("distributed").getEffectiveLevel()


def test_an_interrupted_clusters_workers_are_silenced_before_it_closes():
    """A worker whose heartbeat finds the scheduler gone logs an error with a traceback (seen once in CI, after the
    one-line "interrupted"); on Ctrl-C the driver silences every worker first (`_quiet_workers`)."""
    import logging

    from distributed import Client, LocalCluster

    from phrvla.distributed import _quiet_workers

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        with Client(cluster, set_as_default=False) as client:
            assert all(v <= logging.ERROR for v in client.run(_distributed_log_level).values())  # errors shown
            _quiet_workers(client)
            levels = client.run(_distributed_log_level)
    assert len(levels) == 1 and all(v > logging.CRITICAL for v in levels.values())
