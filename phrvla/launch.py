"""`accelerate launch --cpu --num_processes N phrvla-train ...` as N processes.

accelerate 1.16's CPU launcher starts a single process unless it is given `--mpirun_hostfile`: it
passes the child ACCELERATE_USE_CPU and a MASTER_ADDR, but neither the process count nor a rank.
phrvla-train, started that way, reads N from its launcher's command line and starts N copies of
its own command through `torch.distributed.run` (torchrun: what accelerate's `--multi_gpu` launcher
uses), which accelerate's `Accelerator(cpu=True)` then joins as a multi-CPU (gloo) group.
"""

from __future__ import annotations

import logging
import os
import sys

from phrvla.errors import PhrvlaError, first_line

log = logging.getLogger(__name__)
SIZE_VARS = ("WORLD_SIZE", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MV2_COMM_WORLD_SIZE")  # a rank was given


def _lone_cpu_process() -> bool:
    """Started by accelerate's CPU launcher for several processes, as its only process."""
    env = os.environ
    asked = env.get("ACCELERATE_USE_CPU", "").lower() in ("true", "1") and "MASTER_ADDR" in env
    return asked and not any(k in env for k in SIZE_VARS)


def requested_processes(launcher_argv: list[str]) -> int | None:
    """`--num_processes N` (or `--num-processes`, `=N`) of an `accelerate launch` command line, else None."""
    for i, arg in enumerate(launcher_argv):
        for flag in ("--num_processes", "--num-processes"):
            value = arg[len(flag) + 1 :] if arg.startswith(flag + "=") else None
            if arg == flag and i + 1 < len(launcher_argv):
                value = launcher_argv[i + 1]
            if value is not None:
                return int(value) if value.isdigit() else None
    return None


def _launcher_argv() -> list[str]:
    import psutil  # accelerate's own dependency

    try:
        return psutil.Process(os.getppid()).cmdline()
    except psutil.Error:
        return []


def relaunch_if_needed(module: str, argv: list[str] | None) -> int | None:
    """Starts the N processes `accelerate launch --cpu --num_processes N` asked for; their exit code, or None.

    Args:
        module: the CLI's module (run as `python -m module argv` when `argv` is given).
        argv: the CLI's arguments; None: this process's own command line is repeated.

    Returns:
        None when this process runs the training itself (no launcher, one process, or a rank given).
    """
    if not _lone_cpu_process():
        return None
    n = requested_processes(_launcher_argv())
    if n is None:
        raise PhrvlaError(
            "accelerate launch --cpu started one process without saying how many were asked for; for N processes "
            f"on CPU run `accelerate launch --multi_gpu --num_processes N -m {module} --device cpu ...`"
        )
    if n <= 1:
        return None
    env = os.environ
    log.warning("accelerate launch --cpu starts one process: starting the %d asked for with torch.distributed.run", n)
    cmd = ["--nproc_per_node", str(n), "--nnodes", "1", "--master_addr", env["MASTER_ADDR"]]
    cmd += ["--master_port", env.get("MASTER_PORT", "29500"), "--no-python"]
    own = sys.orig_argv if argv is None else [sys.executable, "-m", module, *argv]
    return torchrun([*cmd, *own])


def torchrun(args: list[str]) -> int:
    """`python -m torch.distributed.run ARGS` in this process; the exit code of the first process that failed.

    The processes print their own one-line errors; torchrun's `ChildFailedError` traceback and its elastic agent's
    log lines would only repeat them, so none is printed. Ctrl-C or SIGTERM (which `accelerate launch` sends this
    process on Ctrl-C, and kills it 5 s later) stops all processes and raises KeyboardInterrupt here: torchrun ends
    them before they say so, and the CLI prints its one line (exit 130). Another signal N gives 128 + N.
    What torchrun changes in this process (signal handlers, OMP_NUM_THREADS and other environment
    variables, the thread's name, its loggers' levels) is put back afterwards.
    """
    import signal
    import threading

    import torch.distributed
    from torch.distributed import run as distrib_run
    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError

    handled = [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT]
    handlers, env, name = {s: signal.getsignal(s) for s in handled}, dict(os.environ), threading.current_thread().name
    elastic = [
        logging.getLogger(k) for k in list(logging.root.manager.loggerDict) if k.startswith("torch.distributed.elastic")
    ]
    levels = [x.level for x in elastic]
    for x in elastic:
        x.setLevel(logging.CRITICAL)
    try:
        distrib_run.run(distrib_run.parse_args(args))
    except ChildFailedError as e:
        code = e.get_first_failure()[1].exitcode  # negative: killed by that signal
        return code if code > 0 else 128 - code if code < 0 else 1
    except SignalException as e:  # torchrun's agent turns the signals it handles into this
        if e.sigval in (signal.SIGINT, signal.SIGTERM):  # on Ctrl-C accelerate's launcher sends SIGTERM at once
            raise KeyboardInterrupt from None
        return 128 + int(e.sigval)
    except torch.distributed.DistError as e:  # e.g. its rendezvous port is taken
        raise PhrvlaError(
            f"torch.distributed.run could not start the processes ({first_line(e)}); if the port is taken, give "
            "accelerate launch another --main_process_port"
        ) from e
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        os.environ.clear()
        os.environ.update(env)
        threading.current_thread().name = name
        for x, level in zip(elastic, levels, strict=True):
            x.setLevel(level)
    return 0
