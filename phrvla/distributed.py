"""Stage one on a Dask cluster: episodes in shard-aligned tasks, encoded by workers, marked by the driver.

    driver (this process)                            Dask workers (processes, 1 thread each)
      plan: contiguous runs of episodes (tasks)        task: the encoder, loaded once per process;
      start a task only when no running task     ->          the in-process pipeline over the task's
        shares a shard with it                               episodes, rows written to the store
      mark a task's episodes complete            <-          returns the episodes it made durable
        when it returns (only the driver writes meta/)

The layout rules that make this safe are in docs/store-format.md ("Durability and concurrency").
A worker that dies loses only its task's episodes: they stay incomplete, are reported, and a
re-run computes just them.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
import uuid
from collections.abc import Iterator
from concurrent.futures import CancelledError
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, replace
from pathlib import Path

from tqdm import tqdm

from phrvla.dataset import Episode, LeRobotSource
from phrvla.encoders import FrameEncoder, load_encoder
from phrvla.encoders.base import config_sha256, weights_sha256
from phrvla.errors import MissingPathError, PhrvlaError, first_line
from phrvla.leases import TIMEOUT_S, Lease, LeaseWatch, held_lease
from phrvla.precompute import (
    PrecomputeConfig,
    PrecomputeReport,
    _encoder_mismatch,
    check_encoder_output,
    encode_episodes,
    episodes_to_do,
    finish_report,
    mark_with_frames,
    open_or_create_store,
    open_source,
)
from phrvla.store import TargetStore, writing

log = logging.getLogger(__name__)

CRASH_ENV = "PHRVLA_CRASH_EPISODE"  # test hook: a worker kill -9s itself once this episode's rows are durable
TASKS_PER_THREAD = 4  # tasks aimed for per worker thread (smaller tasks balance better, cost more start-ups)


# -- planning -------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    """A contiguous run of episodes, encoded by one Dask task."""

    number: int
    episodes: tuple[Episode, ...]
    shards: tuple[int, int]  # first and last shard (row // shard_rows) its rows fall in

    @property
    def num_frames(self) -> int:
        return sum(e.length for e in self.episodes)

    def shares_shard(self, other: Task) -> bool:
        return self.shards[0] <= other.shards[1] and other.shards[0] <= self.shards[1]

    def describe(self) -> str:
        idx = [e.index for e in self.episodes]
        return f"episode {idx[0]}" if len(idx) == 1 else f"episodes {', '.join(map(str, idx))}"


def plan_tasks(episodes: list[Episode], *, shard_rows: int, task_frames: int) -> list[Task]:
    """Splits episodes into tasks of whole episodes, about `task_frames` frames each.

    Episodes are first grouped so that no two groups have rows in the same shard (an episode
    spanning a shard boundary joins the groups of both shards, and so do two episodes meeting
    inside a shard). A group larger than `task_frames` is cut between episodes into several
    tasks; such tasks share a boundary shard with their neighbours, and `run_distributed` never
    runs two tasks that share a shard at the same time.

    Args:
        episodes: the episodes to encode (any order).
        shard_rows: rows per shard of the store (its resolved layout).
        task_frames: frames per task aimed for.
    """
    groups: list[list[Episode]] = []
    last_shard = -1
    for ep in sorted(episodes, key=lambda e: e.first):
        if groups and ep.first // shard_rows <= last_shard:
            groups[-1].append(ep)
        else:
            groups.append([ep])
        last_shard = ep.last // shard_rows
    tasks: list[Task] = []
    for group in groups:
        run: list[Episode] = []
        for i, ep in enumerate(group):
            run.append(ep)
            if sum(e.length for e in run) >= task_frames or i == len(group) - 1:
                shards = (run[0].first // shard_rows, run[-1].last // shard_rows)
                tasks.append(Task(len(tasks), tuple(run), shards))
                run = []
    return tasks


# -- worker side ----------------------------------------------------------------------------------------------------
_ENCODERS: dict[tuple, FrameEncoder] = {}  # this worker process's loaded encoder, kept between tasks and runs


def _worker_encoder(cfg: PrecomputeConfig, *, recheck: bool = False) -> FrameEncoder:
    """This process's encoder, loaded once; `recheck` (once per run, `_prepare_worker`): loaded again when a local
    checkpoint's weights or configs no longer hash to the loaded ones (replaced at the same path since)."""
    key = (cfg.encoder, cfg.encoder_path, cfg.device)
    encoder = _ENCODERS.get(key)
    if encoder is not None and recheck and _replaced(encoder, cfg.encoder_path):
        encoder = None
    if encoder is None:
        _ENCODERS.clear()  # one encoder per process
        encoder = _ENCODERS[key] = load_encoder(cfg.encoder, cfg.encoder_path, cfg.device)
    return encoder


def _replaced(encoder: FrameEncoder, path: str | None) -> bool:
    if path is None or not Path(path).is_dir():  # a hub id: its revision is resolved when it is loaded
        return False
    info = encoder.info
    return (weights_sha256(Path(path)), config_sha256(Path(path))) != (info.weights_sha256, info.config_sha256)


def _prepare_worker(cfg: PrecomputeConfig, cameras: list[str], episodes: list[int], fingerprint: str) -> dict:
    """Loads the encoder (kept for the worker's tasks), checks the dataset is readable here and the encoder's output
    on each camera's first frame (`check_encoder_output`); returns the encoder info.

    Opening the dataset once also pays lerobot's first-use imports before any task is timed; it must be the driver's
    (`fingerprint`): without --root each worker reads its own lerobot cache. A refusal is returned as
    {"error": message, "path": whether a path is missing here}, not raised: the worker would log it with a traceback
    before the driver's one line.
    """
    try:
        _check_may_start_processes(cfg)  # here, before the store is made (was: every task failed, exit 1)
        encoder = _worker_encoder(cfg, recheck=True)
        src = LeRobotSource(cfg.dataset, cfg.root)
        if src.fingerprint() != fingerprint:  # e.g. another revision in this worker's cache
            src.close()
            return {
                "error": f"the dataset this worker reads at {src.root} is not the one the driver read (its "
                "fingerprint differs); pass --root with a directory every worker reads the same",
                "path": False,
            }
        try:
            check_encoder_output(encoder, src, cameras, src.episodes_of(episodes))
        finally:
            src.close()
    except MissingPathError as e:
        return {"error": str(e), "path": True}
    except PhrvlaError as e:
        return {"error": str(e), "path": False}
    return encoder.info.to_json()


def _check_may_start_processes(cfg: PrecomputeConfig) -> None:
    if (cfg.num_decode_workers or 0) > 0 and multiprocessing.current_process().daemon:
        raise PhrvlaError(
            "--decode-workers needs Dask workers that may start processes: start them with "
            "DASK_DISTRIBUTED__WORKER__DAEMON=False, or pass --decode-workers 0"
        )


def _collector(durable: list[int], positions: dict[int, int]):
    """`mark` for a task: collects durable positions; with `PHRVLA_CRASH_EPISODE` set, dies like a killed worker."""
    crash = os.environ.get(CRASH_ENV)
    crash_at = positions.get(int(crash)) if crash else None

    def mark(ready: list[int]) -> None:
        durable.extend(ready)
        if crash_at is not None and crash_at in ready:
            os.kill(os.getpid(), signal.SIGKILL)

    return mark


def _run_task(cfg: PrecomputeConfig, indices: list[int], lease: str | None = None) -> dict:
    """One Dask task: encodes the episodes `indices` into `cfg.out`; returns what it made durable.

    Never writes `meta/`: the driver marks the returned positions complete. With a `lease` (a file the driver
    keeps, `phrvla.leases`) it stops between pieces once the lease is gone or stale (`stopped` says why). An error
    is returned with the positions made durable before it (`error`), not raised: those are marked all the same.
    """
    durable: list[int] = []
    watch = LeaseWatch(lease) if lease is not None else None
    result = {"durable": durable, "frames": 0, "failures": [], "error": None, "stopped": None}
    if watch is not None and watch():  # started after its driver stopped: not even the encoder is loaded
        result["stopped"] = watch.why
        return result
    try:
        _check_may_start_processes(cfg)
        encoder = _worker_encoder(cfg)
        src = LeRobotSource(cfg.dataset, cfg.root)
        try:
            store = TargetStore.open(cfg.out, mode="r+")
            why = _encoder_mismatch(store, encoder.info.to_json())
            if why is not None:
                raise PhrvlaError(f"a Dask worker loads another encoder than the store's: the store has {why}")
            positions = {e.index: i for i, e in enumerate(store.episodes())}
            mark = _collector(durable, positions)
            episodes = src.episodes_of(indices)
            result["frames"], result["failures"], _ = encode_episodes(
                src, encoder, store, cfg, episodes, mark=mark, stop=watch
            )
        finally:
            src.close()
    except Exception as e:  # e.g. a full disk, an encoder out of memory: the episodes made durable before it count
        result["error"] = first_line(e) if isinstance(e, PhrvlaError) else f"{type(e).__name__}: {first_line(e)}"
    result["stopped"] = watch.why if watch is not None else None
    return result


# -- driver side ----------------------------------------------------------------------------------------------------
@contextmanager
def connect(cfg: PrecomputeConfig) -> Iterator:
    """A `distributed.Client` on `cfg.scheduler`, or on a new LocalCluster of `cfg.num_workers` processes."""
    import dask
    from distributed import Client, LocalCluster

    # distributed's own log lines (a lost worker or scheduler, its reconnection attempts, with tracebacks) stay out
    # of the output: the run reports each failure itself, in one line. `silence_logs` quiets the handlers of
    # distributed's logger only; where another library set up the root logger first (lerobot does at import), that
    # logger has none of its own and the scheduler's INFO lines reached the root's
    chatter = [logging.getLogger(n) for n in list(logging.root.manager.loggerDict) if n.split(".")[0] == "distributed"]
    levels = [c.level for c in chatter]  # distributed sets its own for some (distributed.client: warnings)
    for c in chatter:
        c.setLevel(logging.CRITICAL + 1)
    try:
        if cfg.scheduler is not None:
            with _client_of(cfg) as client:
                try:
                    yield client
                except KeyboardInterrupt:
                    logging.getLogger("asyncio").disabled = True  # as below: gathers cut short end in AllExit
                    raise
            return
        settings = {"distributed.worker.daemon": False} if (cfg.num_decode_workers or 0) > 0 else {}
        with dask.config.set(settings):  # held while the cluster lives: a restarted worker reads it again
            with _ignoring_sigint():
                cluster = LocalCluster(
                    n_workers=cfg.num_workers,
                    threads_per_worker=1,
                    processes=True,
                    host="127.0.0.1",  # Dask runs pickled code: listen on loopback only
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                    # a task whose worker died is reported, not retried; no fixed HTTP port (8787 may be taken)
                    scheduler_kwargs={"allowed_failures": 0, "dashboard_address": "127.0.0.1:0"},
                )
            with cluster, Client(cluster, set_as_default=False) as client:
                try:
                    yield client
                except KeyboardInterrupt:
                    # the client's gathers cut short by Ctrl-C end in AllExit, which asyncio would report as "Task
                    # exception was never retrieved" with a traceback for each while the process exits
                    logging.getLogger("asyncio").disabled = True
                    raise
                finally:  # the cluster closes next, after a run, a refusal or Ctrl-C: a worker's heartbeat that
                    _quiet_workers(client)  # finds the scheduler gone first would log a traceback
    finally:
        for c, level in zip(chatter, levels, strict=True):
            c.setLevel(level)


def _client_of(cfg: PrecomputeConfig):
    """A `distributed.Client` on `cfg.scheduler`, or one line saying why there is none."""
    from distributed import Client

    _check_address(cfg.scheduler)
    try:
        return Client(cfg.scheduler, timeout=cfg.connect_timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        msg = first_line(e) or type(e).__name__
        raise PhrvlaError(
            f"cannot reach the Dask scheduler at {cfg.scheduler} within {cfg.connect_timeout:g} s ({msg}); "
            "check the address, or use --workers N for a local cluster"
        ) from e


def _silence_distributed() -> None:
    """Run in each worker: its `distributed` logs reach nothing from here on."""
    logging.getLogger("distributed").setLevel(logging.CRITICAL + 1)


def _quiet_workers(client) -> None:
    """Before a local cluster closes (after a run, a refusal or Ctrl-C): its workers log nothing more. A worker whose
    heartbeat finds the scheduler already gone logs an error with a traceback (seen in CI after the one-line
    "interrupted" in session 15, and after a refusal in session 18), which is teardown chatter, not news. Best
    effort: a cluster that cannot be reached stays as is."""
    try:
        client.run(_silence_distributed)
    except BaseException:  # a second Ctrl-C included: the run is stopping either way
        pass


@contextmanager
def _ignoring_sigint() -> Iterator[None]:
    """SIGINT ignored in this process while inside, and so in the processes started meanwhile (an ignored signal stays
    ignored across exec, and Python leaves it so; a blocked one would not survive multiprocessing's spawn): Ctrl-C
    reaches the whole process group, and each of the cluster's worker processes would print its own traceback; the
    driver alone handles it, closing the cluster. Not covered: a worker its nanny restarts later (after it died),
    and a Ctrl-C pressed while the cluster starts, which is ignored (press it again)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _check_address(address: str) -> None:
    """Refuses a --scheduler that is no Dask address before a `Client` is made (a failed one hangs at exit)."""
    from distributed.comm import registry
    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        scheme, location = parse_address(address, strict=False)
        if scheme not in registry.backends:
            raise ValueError(f"unknown protocol '{scheme}'")
        if scheme != "inproc":
            parse_host_port(location)
    except ValueError as e:
        raise PhrvlaError(
            f"--scheduler '{address}' is not a Dask scheduler address ({e}); pass one like tcp://HOST:8786"
        ) from None


def _num_threads(client) -> int:
    return sum(w["nthreads"] for w in client.scheduler_info().get("workers", {}).values())  # {}: a closed client


def _failure_message(task: Task, error: BaseException | str, durable: set[int] = frozenset()) -> str:
    """`task`'s episodes not made durable (positions `durable`, by episode order), and why."""
    from distributed.scheduler import KilledWorker

    if isinstance(error, KilledWorker):
        why = "the Dask worker running them died (killed, out of memory or crashed)"
    elif isinstance(error, str):
        why = error
    else:
        why = f"{type(error).__name__}: {first_line(error)}"
    left = Task(task.number, tuple(e for e in task.episodes if e.index not in durable), task.shards)
    return f"{left.describe()} ({left.num_frames} frames): {why}"


def _worker_infos(
    client, cfg: PrecomputeConfig, cameras: list[str], episodes: list[int], remote: bool, fingerprint: str
) -> dict:
    """Prepares every worker (`_prepare_worker`); returns the encoder info, refusing workers that disagree on it.
    `remote`: the workers are a cluster of the user's (`--scheduler`), maybe on other machines; `fingerprint`: the
    driver's dataset's, which each worker's must equal."""
    workers = list(client.scheduler_info()["workers"])
    if not workers:
        wait = cfg.connect_timeout * 6
        try:
            client.wait_for_workers(1, timeout=wait)
        except TimeoutError as e:  # distributed's WorkerStartTimeoutError
            raise PhrvlaError(
                f"no Dask worker joined the scheduler within {wait:g} s (6 x --scheduler-timeout); start workers "
                "(`dask worker ADDRESS`) or raise --scheduler-timeout"
            ) from e
        workers = list(client.scheduler_info()["workers"])
    futures = [
        client.submit(
            _prepare_worker, cfg, cameras, episodes, fingerprint, workers=[w], allow_other_workers=False, pure=False
        )
        for w in workers
    ]
    try:
        infos = client.gather(futures)
    except PhrvlaError:
        raise
    except Exception as e:
        if type(e).__name__ == "KilledWorker":  # distributed's; its message is a paragraph with a link
            raise PhrvlaError(
                "a Dask worker died while it loaded the encoder (out of memory?); re-run the same command, with fewer "
                "--workers if it happens again"
            ) from e
        raise PhrvlaError(f"preparing the Dask workers failed ({type(e).__name__}: {first_line(e)[:200]})") from e
    refused = next(((w, info) for w, info in zip(workers, infos, strict=True) if "error" in info), None)
    if refused is not None:
        w, info = refused
        if not remote:
            raise PhrvlaError(info["error"])
        same = (
            "; --root, --out and --encoder-path must name the same files on every worker as here"
            if info["path"]
            else ""
        )
        raise PhrvlaError(f"on Dask worker {w}: {info['error']}{same}")  # was: as if on this machine
    for w, info in zip(workers[1:], infos[1:], strict=True):
        for key, what in (("weights_sha256", "weights"), ("config_sha256", "model or preprocessing configs")):
            if info[key] != infos[0][key]:
                raise PhrvlaError(
                    f"Dask workers {workers[0]} and {w} load different {what} for {cfg.encoder_path or cfg.encoder} "
                    f"({infos[0][key][:19]} vs {info[key][:19]}); give every worker the same checkpoint"
                )
    return infos[0]


class _LostScheduler(PhrvlaError):
    """The client lost its scheduler: no task's end can be waited for."""


class _Driver:
    """Submits one run's tasks to a Dask client (at most one per worker thread, never two on one shard, longest
    first) and collects each as it finishes: its durable episodes marked complete, its failures kept."""

    def __init__(self, client, cfg: PrecomputeConfig, task_cfg: PrecomputeConfig, store: TargetStore, src, cameras,
                 todo: list[Episode]):  # fmt: skip
        from distributed import as_completed

        self.client, self.cfg, self.task_cfg, self.store, self.src = client, cfg, task_cfg, store, src
        self.num_todo = len(todo)
        threads = max(1, _num_threads(client))
        frames = sum(e.length for e in todo)
        tasks = plan_tasks(
            todo,
            shard_rows=store.layout.shard_rows,
            task_frames=max(store.layout.shard_rows, -(-frames // (TASKS_PER_THREAD * threads))),
        )
        self.pending = sorted(tasks, key=lambda t: -t.num_frames)  # longest first: the last to finish is short
        self.running: dict = {}  # future -> Task
        self.submitting = False  # between a submit and its tracking: a task may run that nothing waits for
        self.failures: list[str] = []
        self.encoded = self.num_done = 0
        self.token = uuid.uuid4().hex[:8]
        self.finished = as_completed(loop=client.loop)
        self.order = [e.index for e in store.episodes()]  # store position -> episode index
        self.num_cameras = len(cameras)
        self.bar = tqdm(
            total=frames * self.num_cameras, unit="frame", disable=not cfg.progress, dynamic_ncols=True,
            desc=f"precompute ({threads} workers)",
        )  # fmt: skip

    def run(self, lease: Lease | None) -> None:
        """Every task submitted and collected; on Ctrl-C or an error, the tasks of a cluster that outlives this run
        are stopped first (`stop`)."""
        try:
            self.start_ready(lease)
            for fut in self.finished:
                self.collect(fut)
                self.start_ready(lease)
        except BaseException as e:  # Ctrl-C, a lost scheduler, an error marking episodes
            # (a lost scheduler's tasks, the one it cancelled included, may still run: the lease is left)
            if lease is not None and not isinstance(e, _LostScheduler) and not self.submitting:
                if not self.running:
                    lease.settled = True
                elif isinstance(e, KeyboardInterrupt) or self.client.status == "running":
                    self.stop(lease, isinstance(e, KeyboardInterrupt))
            raise
        if lease is not None:
            lease.settled = True  # every task returned

    def stop(self, lease: Lease, interrupted: bool) -> None:
        """On a cluster that outlives this run, when it stops early (Ctrl-C, an error): gives back the lease, so that
        each running task stops after the batch it encodes and its writes in flight, and waits for them (their
        finished episodes are marked), so that no task writes the store once its lock is released; then the lease is
        `settled`. A second Ctrl-C, or the scheduler lost meanwhile, leaves them to stop on their own (the lease is
        left)."""
        lease.give_back()
        again = " (Ctrl-C again to leave them to stop on their own)" if interrupted else ""
        log.warning(
            "stopping %d running Dask tasks: each finishes the batch it encodes and its writes%s",
            len(self.running),
            again,
        )
        try:
            for fut in self.finished:
                try:
                    self.collect(fut, stopping=True)
                except _LostScheduler as e:
                    log.warning("%s", e)
                    return
                except Exception as e:  # e.g. marking its episodes failed: the others are still waited for
                    log.warning(
                        "%s", first_line(e) if isinstance(e, PhrvlaError) else f"{type(e).__name__}: {first_line(e)}"
                    )
            lease.settled = True
        except KeyboardInterrupt:
            log.warning(
                "left %d Dask tasks to stop on their own (they do within seconds); wait until those workers are idle "
                "before re-running",
                len(self.running),
            )

    def start_ready(self, lease: Lease | None) -> None:
        """Submits pending tasks while worker threads are free, skipping any that shares a shard with a running one."""
        slots = max(1, _num_threads(self.client)) - len(self.running)
        for task in list(self.pending):
            if slots <= 0:
                break
            if any(task.shares_shard(r) for r in self.running.values()):
                continue  # never two writers on one shard
            indices = [e.index for e in task.episodes]
            where = str(lease.path) if lease is not None else None
            self.submitting = True
            key = f"phrvla-task-{task.number}-{self.token}"
            fut = self.client.submit(_run_task, self.task_cfg, indices, where, key=key)
            self.running[fut] = task
            self.finished.add(fut)
            self.submitting = False
            self.pending.remove(task)
            slots -= 1

    def collect(self, fut, stopping: bool = False) -> None:
        """A returned task: its durable episodes marked complete, its failures kept (warned about unless
        `stopping`); a lost scheduler raises `_LostScheduler`."""
        task, status = self.running.pop(fut), fut.status

        def fail(message: str) -> None:
            self.failures.append(message)
            log.warning("%s%s", message, "" if stopping else "; going on with the other tasks")

        def lost() -> _LostScheduler:
            scheduler = self.cfg.scheduler
            return _LostScheduler(
                f"lost the Dask scheduler{' at ' + scheduler if scheduler else ''} (the task of {task.describe()} "
                f"was {status}); completed episodes are kept: start it and its workers again, then re-run the same "
                f"command to resume (within {2 * TIMEOUT_S:g} s it is refused while the tasks it left may still write, "
                "unless you delete their lease once those workers are gone)"
            )

        if status == "finished":
            try:
                result = fut.result()  # fetched from its worker now
            except (CancelledError, OSError) as e:  # the scheduler dropped meanwhile
                raise lost() from e
            if result["durable"]:
                mark_with_frames(self.store, self.src, sorted(result["durable"]))
            self.num_done += len(result["durable"])
            self.encoded += result["frames"]
            self.failures.extend(result["failures"])
            why = result["error"] or (None if stopping else result["stopped"])
            made = {self.order[p] for p in result["durable"]}
            if why is not None and any(e.index not in made for e in task.episodes):  # a stop asked for: none
                fail(_failure_message(task, why, made))
        elif status == "error":
            fail(_failure_message(task, fut.exception()))
        elif status == "cancelled" or self.client.status != "running":  # its tasks stop: the lease is left
            raise lost()
        else:  # "lost": the worker holding its result died after it finished (its rows may be written)
            fail(_failure_message(task, "the Dask worker holding its result died before it was collected"))
        self.bar.update(task.num_frames * self.num_cameras)
        self.bar.set_postfix(episodes=f"{self.num_done}/{self.num_todo}", refresh=False)
        fut.release()


def _absolute_if_local(path: str | None) -> str | None:
    """A checkpoint directory that exists here, absolute (workers may run elsewhere); a hub id as it is."""
    if path is not None and Path(path).expanduser().exists():
        return str(Path(path).expanduser().resolve())
    return path


def run_distributed(cfg: PrecomputeConfig, *, client=None) -> PrecomputeReport:
    """Runs stage one on Dask; same store, resumption and refusals as the single-process run.

    Args:
        cfg: the run's configuration, with `num_workers` or `scheduler` set (or `client` given).
        client: an already connected `distributed.Client` (benchmarks reuse a cluster); None
            connects as `cfg` says.
    """
    t0 = time.perf_counter()
    src, cameras, episodes = open_source(cfg)
    task_cfg = replace(
        cfg,
        out=Path(cfg.out).resolve(),  # workers may run in another directory
        root=Path(cfg.root).expanduser().resolve() if cfg.root is not None else None,
        encoder_path=_absolute_if_local(cfg.encoder_path),
        progress=False,
        num_workers=None,
        scheduler=None,
        num_decode_workers=cfg.num_decode_workers or 0,  # a worker decodes in-process unless told otherwise
    )
    try:
        with writing(cfg.out), nullcontext(client) if client is not None else connect(cfg) as client:
            remote = cfg.scheduler is not None
            info = _worker_infos(client, task_cfg, cameras, [e.index for e in episodes[:3]], remote, src.fingerprint())
            if cfg.encoder_path is not None:  # recorded as given, as a single-process run records it
                info = {**info, "checkpoint": cfg.encoder_path}
            store = open_or_create_store(cfg, src, cameras, info)
            todo = episodes_to_do(store, episodes)
            driver = _Driver(client, cfg, task_cfg, store, src, cameras, todo)
            # the workers of a cluster of its own stop with this process; those of another cluster outlive it, so
            # their tasks hold a lease on the store that this run keeps and gives back (`phrvla.leases`)
            held = held_lease(cfg.out, driver.token) if cfg.scheduler is not None else nullcontext(None)
            t1 = time.perf_counter()
            try:
                with held as lease:
                    driver.run(lease)
            finally:
                driver.bar.close()
            pipeline_seconds = time.perf_counter() - t1
    finally:
        src.close()
    return finish_report(cfg, episodes, todo, (driver.encoded, driver.failures, driver.num_done), t0, pipeline_seconds)
