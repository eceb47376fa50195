"""Console entry points: phrvla-precompute, -train, -inspect, -pipeline, -eval and -make-metaworld."""

import argparse
from pathlib import Path


def given(value: str) -> str:
    """An argparse type for a name or path: refuses "" (an unset shell variable), which would mean "." or nothing."""
    if not value.strip():
        raise argparse.ArgumentTypeError("is empty (an unset shell variable?)")
    return value


def path(value: str) -> Path:
    """`given`, as a Path (`Path("")` is the working directory)."""
    return Path(given(value))
