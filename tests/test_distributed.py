"""Stage one on Dask: same store as one process, on a LocalCluster and on separate loopback processes;
a killed worker loses only its task's episodes; an unreachable scheduler fails fast."""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import REPO_ID, assert_same_store, precompute, sigint_default

from phrvla.dataset import Episode, LeRobotSource
from phrvla.distributed import CRASH_ENV, plan_tasks
from phrvla.errors import PhrvlaError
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
def test_a_refusal_on_a_users_worker_names_the_worker_and_the_same_paths_rule_where_a_path_is_missing(
    tmp_path, split_dataset_root, siglip_dir, loopback_cluster, monkeypatch, capsys
):
    import shutil

    import lerobot.utils.constants as constants

    home = tmp_path / "home"  # this process's lerobot cache, not the workers' (they read their own without --root)
    shutil.copytree(split_dataset_root, home / "phrvla" / "split")
    monkeypatch.setattr(constants, "HF_LEROBOT_HOME", home)
    args = ["--dataset", "phrvla/split", "--encoder", "siglip", "--encoder-path", siglip_dir, *LAYOUT]
    assert precompute(*args, "--out", tmp_path / "s.zarr", "--scheduler", loopback_cluster) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]  # was: as if missing here, where the driver read it
    assert (
        line.startswith("phrvla-precompute: error: on Dask worker tcp://127.0.0.1:")
        and "dataset 'phrvla/split'" in line
    )
    assert line.endswith("--root, --out and --encoder-path must name the same files on every worker as here")
    assert not (tmp_path / "s.zarr").exists()
    # a refusal that is not about paths names the worker, without the rule
    model = tmp_path / "siglip-48"
    shutil.copytree(siglip_dir, model)
    config = json.loads((model / "preprocessor_config.json").read_text())
    (model / "preprocessor_config.json").write_text(json.dumps({**config, "size": {"height": 48, "width": 48}}))
    bad = ["--dataset", "phrvla/split", "--root", split_dataset_root, "--encoder", "siglip", "--encoder-path", model]
    assert precompute(*bad, *LAYOUT, "--out", tmp_path / "b.zarr", "--scheduler", loopback_cluster) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("phrvla-precompute: error: on Dask worker tcp://127.0.0.1:") and "fails on it" in line
    assert "must name the same files" not in line and not (tmp_path / "b.zarr").exists()
    # decode workers on workers that may not start processes: refused before the store (was: every task failed, exit 1)
    good = [
        "--dataset",
        "phrvla/split",
        "--root",
        split_dataset_root,
        "--encoder",
        "siglip",
        "--encoder-path",
        siglip_dir,
    ]
    out = tmp_path / "d.zarr"
    assert precompute(*good, *LAYOUT, "--out", out, "--scheduler", loopback_cluster, "--decode-workers", "2") == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "--decode-workers needs Dask workers that may start processes" in line and not out.exists()


def test_a_worker_reading_another_dataset_than_the_drivers_refuses(tmp_path, split_dataset_root, siglip_dir):
    from phrvla.distributed import _prepare_worker
    from phrvla.precompute import PrecomputeConfig

    cfg = PrecomputeConfig(dataset="phrvla/split", out=tmp_path / "s.zarr", root=split_dataset_root,
                           encoder_path=str(siglip_dir), num_decode_workers=0)  # fmt: skip
    src = LeRobotSource("phrvla/split", split_dataset_root)
    cams = list(src.cameras)
    assert "error" not in _prepare_worker(cfg, cams, [0], src.fingerprint())  # the driver's: the encoder info
    refused = _prepare_worker(cfg, cams, [0], "sha256:another")  # e.g. another revision in the worker's own cache
    assert refused["path"] is False and "is not the one the driver read (its fingerprint differs)" in refused["error"]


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
    assert "error: 2 of the 6 episodes to encode failed" in captured.err  # was "1 episodes": one task of two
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
        (["--workers", str(4 * (os.cpu_count() or 1) + 1)], "is more than 4 x the"),  # a typo: each loads the encoder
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


@pytest.mark.slow
def test_a_refusal_on_the_workers_is_one_line(tmp_path, split_dataset_root, siglip_dir, capfd):
    """An encoder whose processor and model disagree, found by `check_encoder_output` on each worker: the driver's
    one line, no store, and no traceback from the workers (was: distributed's "Compute Failed" log first)."""
    from conftest import copy_tree

    model = copy_tree(siglip_dir, tmp_path / "siglip-48")
    config = json.loads((model / "preprocessor_config.json").read_text())
    (model / "preprocessor_config.json").write_text(json.dumps({**config, "size": {"height": 48, "width": 48}}))
    assert precompute(*_args(split_dataset_root, model, tmp_path / "s.zarr"), *LAYOUT, "--workers", "1") == 2
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Compute Failed" not in err, err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1 and "preprocessed to (3, 48, 48), fails on it" in lines[0], err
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
    p = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=sigint_default,
    )  # fmt: skip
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


# -- tasks that outlive their driver (a cluster of another's: --scheduler) ------------------------------------------
def test_a_tasks_lease_is_renewed_while_held_and_a_gone_or_stale_one_stops_it(tmp_path, monkeypatch, caplog):
    from phrvla import leases

    monkeypatch.setattr(leases, "CHECK_S", 0.0)
    monkeypatch.setattr(leases, "REFRESH_S", 0.05)
    with leases.held_lease(tmp_path / "s.zarr", "abc") as lease:
        path = lease.path
        assert path == tmp_path / ".s.zarr.lock.tasks-abc" and path.is_file()
        watch = leases.LeaseWatch(path, timeout=0.4)
        for _ in range(8):  # 0.8 s in all, twice the timeout: renewed meanwhile, so never stale
            assert not watch()
            time.sleep(0.1)
        lease.give_back()  # Ctrl-C: the tasks stop, the driver waits for them; other runs wait on the left one
        assert watch() and watch.why == "the run that started it stopped"
        time.sleep(0.3)  # six refreshes' time: never made again once given back (was: "deleted from outside")
        assert not path.exists() and lease.left.is_file()
        lease.settled = True  # its tasks have all returned
    assert not path.exists() and not lease.left.exists()  # nothing left for other runs to wait on
    assert watch() and watch.why == "the run that started it stopped"
    with leases.held_lease(tmp_path / "s.zarr", "settled") as lease:
        lease.settled = True  # every task returned
    assert not lease.path.exists() and not (tmp_path / ".s.zarr.lock.tasks-settled-left").exists()
    assert leases.LeaseWatch(lease.path)()  # a task started after its driver stopped stops at once, unchecked before
    with leases.held_lease(tmp_path / "s.zarr", "left") as lease:
        watch = leases.LeaseWatch(lease.path)
        assert not watch()
    # not settled (the scheduler lost: no task's end could be waited for): its tasks see it gone, and other runs wait
    left = tmp_path / ".s.zarr.lock.tasks-left-left"
    assert not lease.path.exists() and left.is_file() and time.time() - left.stat().st_mtime < 5
    assert watch() and watch.why == "the run that started it stopped"
    with leases.held_lease(tmp_path / "s.zarr", "twice") as lease:
        lease.give_back()  # Ctrl-C, then Ctrl-C again before its tasks ended
    assert not lease.path.exists() and lease.left.is_file()  # (was: nothing left, and the lock released)
    assert "deleted from outside" not in caplog.text
    # where no lease can be made beside the store (its parent read-only; the writer lock then guards the store's own
    # directory): none, and a warning, not a traceback
    monkeypatch.setattr(leases, "lease_path", lambda store, token: tmp_path / "read-only" / "lease")
    with caplog.at_level(logging.WARNING, logger="phrvla"), leases.held_lease(tmp_path / "s.zarr", "abc") as none:
        assert none is None
    assert "cannot create the tasks' lease" in caplog.text and "go on writing" in caplog.text
    dead = tmp_path / "dead"  # the lease of a driver killed -9: there, and never renewed
    dead.touch()
    stale = leases.LeaseWatch(dead, timeout=0.3)
    assert not stale()
    time.sleep(0.5)
    assert stale() and f"has not renewed its lease {dead} for 0.3 s" in stale.why


def test_no_run_writes_a_store_while_an_earlier_runs_tasks_may(tmp_path, split_dataset_root, siglip_dir, capsys):
    from phrvla import leases

    out = tmp_path / "s.zarr"
    lease = leases.lease_path(out, "0dead000")  # left by a driver killed a moment ago: its tasks may still write
    lease.touch()
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT) == 2
    err = capsys.readouterr().err
    assert f"error: the Dask tasks of an earlier run on {out} may still be writing it (their lease {lease} was" in err
    assert not out.exists()
    ahead = time.time() + 30  # set by a machine whose clock is ahead: still live
    os.utime(lease, (ahead, ahead))
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT) == 2
    assert "was dated 30 s ahead of this machine's clock" in capsys.readouterr().err
    old = time.time() - 2 * leases.TIMEOUT_S - 5  # older than any task waits for it, with a margin: they stopped
    os.utime(lease, (old, old))
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT, "--episodes", "0") == 0
    assert not lease.exists()  # removed


def _task_config(root, model, out):
    from dataclasses import replace

    from phrvla.cli.precompute import build_parser, config_from_args

    cfg = config_from_args(build_parser().parse_args(list(map(str, [*_args(root, model, out), *LAYOUT]))))
    return replace(cfg, progress=False, num_decode_workers=0)


def test_a_task_that_stops_or_fails_returns_the_episodes_it_made_durable(
    tmp_path, split_dataset_root, siglip_dir, reference, monkeypatch
):
    from phrvla import distributed, leases
    from phrvla.precompute import mark_with_frames
    from phrvla.store import TargetStore as Store

    monkeypatch.setattr(leases, "CHECK_S", 0.0)
    out = tmp_path / "s.zarr"
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT, "--episodes", "0") == 0
    cfg, src = _task_config(split_dataset_root, siglip_dir, out), LeRobotSource("phrvla/split", split_dataset_root)
    lease = leases.lease_path(out, "t")
    lease.touch()
    hits = []

    def give_back_after_four(point: str) -> None:  # the driver stops after the task's 4th piece (of 5 x 2 cameras)
        hits.append(point)
        if point == "decode" and hits.count("decode") == 4:
            lease.unlink()

    monkeypatch.setattr("phrvla.precompute.crash_point", give_back_after_four)
    late = distributed._run_task(cfg, [1, 2, 3, 4, 5], str(tmp_path / "given-back"))  # started after its driver stopped
    assert late["stopped"] == "the run that started it stopped" and late["frames"] == 0 and not late["durable"]
    assert hits == []  # nothing decoded (nor the encoder loaded)
    result = distributed._run_task(cfg, [1, 2, 3, 4, 5], str(lease))
    assert result["stopped"] == "the run that started it stopped" and result["error"] is None
    assert hits.count("decode") == 4  # not one piece more
    assert result["durable"] and 5 not in result["durable"]  # its finished episodes made durable, not the last
    assert result["frames"] < sum(LENGTHS[1:]) * len(Store.open(out).cameras)  # not all of them encoded
    store = Store.open(out, mode="r+")
    mark_with_frames(store, src, sorted(result["durable"]))  # what the driver does with them
    assert check_store(Store.open(out), src) == []  # the episodes left are incomplete, not damaged
    # a task whose write fails (a full disk) returns the episodes made durable before it, and the error
    writes = Store.write_rows

    def full_disk(self, camera, start, rows):
        if start >= 40:  # the rows of episodes 4 and 5
            raise OSError(28, "No space left on device")
        return writes(self, camera, start, rows)

    monkeypatch.setattr(Store, "write_rows", full_disk)
    left = [i for i in range(1, 6) if i not in result["durable"]]
    failed = distributed._run_task(cfg, left, None)
    why = f"writing {out} failed (OSError: [Errno 28] No space left on device); completed episodes are kept"
    assert failed["error"].startswith(why) and failed["stopped"] is None
    assert sorted(failed["durable"]) == [i for i in left if i < 4]  # was: lost with the exception, encoded again
    task = distributed.Task(0, tuple(src.episodes[i] for i in left), (0, 7))
    message = distributed._failure_message(task, failed["error"], set(failed["durable"]))
    assert message.startswith(f"episodes 4, 5 (21 frames): {why}")
    monkeypatch.setattr(Store, "write_rows", writes)
    mark_with_frames(Store.open(out, mode="r+"), src, sorted(failed["durable"]))
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT) == 0
    assert_same_store(out, reference)


@pytest.fixture
def slow_cluster(tmp_path):
    """A `dask scheduler` and one `dask worker` whose encoder forward takes two seconds (`PHRVLA_SLOW_AT`)."""
    file, log = tmp_path / "scheduler.json", open(tmp_path / "cluster.log", "w")
    env = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"}
    dask = [sys.executable, "-m", "dask"]
    scheduler = [*dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file", file]
    procs = [subprocess.Popen(scheduler, env=env, stdout=log, stderr=log)]
    try:
        deadline = time.monotonic() + 60
        while not file.exists():
            assert time.monotonic() < deadline and procs[0].poll() is None, (tmp_path / "cluster.log").read_text()
            time.sleep(0.2)
        worker = [*dask, "worker", "--scheduler-file", file, "--host", "127.0.0.1", "--nthreads", "1", "--no-dashboard"]
        worker_env = {**env, "PHRVLA_SLOW_AT": "encode:2.0"}
        procs.append(subprocess.Popen([*worker, "--local-directory", tmp_path], env=worker_env, stdout=log, stderr=log))
        yield json.loads(file.read_text())["address"], procs[0]
    finally:
        for p in reversed(procs):
            p.kill()
            p.wait(timeout=20)
        log.close()


def _start_driver(args, log):
    return subprocess.Popen(
        [sys.executable, "-m", "phrvla.cli.precompute", *map(str, args)],
        stdout=log, stderr=subprocess.STDOUT, text=True, start_new_session=True, preexec_fn=sigint_default,
    )  # fmt: skip


def _rows_written(out) -> str | None:
    from conftest import tree_digest

    rows = out / "observation.images.wrist"
    return tree_digest(rows) if rows.is_dir() else None


def _when_encoding(out, p, timeout=240) -> None:
    """Returns a second after a task of the driver's has written rows: a task is then in the middle of a forward
    (a write comes after every second forward of 4 frames, a task is 16 frames; one finished starts the next)."""
    before, deadline = _rows_written(out), time.monotonic() + timeout
    while _rows_written(out) == before:
        assert p.poll() is None and time.monotonic() < deadline
        time.sleep(0.1)
    time.sleep(1.0)


@pytest.mark.slow
def test_ctrl_c_or_a_lost_scheduler_leaves_no_task_writing_the_store(
    tmp_path, split_dataset_root, siglip_dir, reference, slow_cluster
):
    from conftest import tree_digest

    address, scheduler = slow_cluster
    out = tmp_path / "s.zarr"
    args = [*_args(split_dataset_root, siglip_dir, out), *LAYOUT, "--no-progress", "--scheduler", address]
    for cut in ("ctrl-c", "scheduler killed"):
        with open(tmp_path / f"{cut}.log", "w+") as log:
            p = _start_driver(args, log)
            _when_encoding(out, p)
            if cut == "ctrl-c":
                os.killpg(p.pid, signal.SIGINT)  # the driver's group: the cluster's workers are not in it
            else:
                scheduler.kill()
            p.wait(timeout=120)
            log.seek(0)
            printed = log.read()
        if cut != "ctrl-c":  # no scheduler to wait on: the task stops after the forward it runs (2 s) and its writes
            time.sleep(4)
        after = tree_digest(out)
        time.sleep(6)  # three more forwards and a write of the slow worker, had its task gone on
        assert tree_digest(out) == after, printed[-3000:]  # was: the tasks went on writing after the driver left
        assert "Traceback" not in printed and "AllExit" not in printed, printed[-3000:]
        if cut == "ctrl-c":
            assert p.returncode == 130, printed[-3000:]
            assert "stopping 1 running Dask tasks: each finishes the batch it encodes" in printed
            assert "phrvla-precompute: interrupted; completed work is kept" in printed
        else:
            assert p.returncode == 2, printed[-3000:]
            assert f"phrvla-precompute: error: lost the Dask scheduler at {address}" in printed, printed[-3000:]
        assert check_store(TargetStore.open(out), LeRobotSource("phrvla/split", split_dataset_root)) == []
    # the driver that lost its scheduler could not wait for its task: it left its lease, which a run waits for
    (left,) = tmp_path.glob(".s.zarr.lock.tasks-*-left")
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT) == 2
    old = time.time() - 1000
    os.utime(left, (old, old))
    assert precompute(*_args(split_dataset_root, siglip_dir, out), *LAYOUT) == 0  # resumed here, in-process
    assert not left.exists()
    assert_same_store(out, reference)


def test_a_worker_that_dies_while_loading_the_encoder_is_said_in_one_short_line():
    from distributed.scheduler import KilledWorker

    from phrvla.distributed import _worker_infos

    class Dying:  # a client whose only worker is killed while it prepares (e.g. out of memory)
        def scheduler_info(self):
            return {"workers": {"tcp://127.0.0.1:1": {}}}

        def submit(self, *args, **kwargs):
            return None

        def gather(self, futures):
            raise KilledWorker("_prepare_worker-1", "tcp://127.0.0.1:1", 0)

    with pytest.raises(PhrvlaError) as refused:  # was: distributed's paragraph with its link, on one line
        _worker_infos(Dying(), None, [], [], remote=False, fingerprint="sha256:x")
    assert str(refused.value) == (
        "a Dask worker died while it loaded the encoder (out of memory?); re-run the same command, with fewer "
        "--workers if it happens again"
    )
