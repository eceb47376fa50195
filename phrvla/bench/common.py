"""Shared benchmark helpers: machine description and the closing JSON line."""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable

import torch


def machine() -> str:
    """A one-line description of the machine the figures come from."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ""
    return f"{os.cpu_count()} cores ({cpu}){gpu}, torch {torch.__version__}"


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    """Wall seconds of one call, with CUDA synchronised when present."""
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    t = time.perf_counter()
    out = fn()
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    return time.perf_counter() - t, out


def emit(result: dict) -> None:
    """Prints the benchmark's last line: one JSON object."""
    print(json.dumps(result, sort_keys=True))
