"""Strided horizons (`--stride S`): reading only the supervised rows against reading the whole window.

A strided target of frame t needs the absolute rows t, t+S, ..., t+HS. `TargetReader` reads those
rows (`RowReader.read_rows`, each chunk they touch decoded once); until session 15 it read the window
t..t+HS and subsampled it. For each stride this reads the same random samples both ways from one
array in the store's default layout (`StoreLayout`), in interleaved rounds, one thread, and prints the
samples/s of each and their ratio (rows / window: above 1, the row reads are faster).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from phrvla.bench.common import emit, machine


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rows", type=int, default=1024, help="frames N of the test array")
    p.add_argument("--patches", type=int, default=196, help="P (SigLIP-base at 224 px: 196)")
    p.add_argument("--dim", type=int, default=768, help="D (SigLIP-base: 768)")
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--strides", default="1,2,5,10", help="comma-separated strides S")
    p.add_argument("--samples", type=int, default=200, help="random samples per stride, way and round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--work", type=Path, help="scratch directory (default: a temporary one)")


def run(args: argparse.Namespace) -> int:
    import zarr
    from zarr.storage import LocalStore

    from phrvla.bench.layout import _latent_like
    from phrvla.shards import RowReader
    from phrvla.store import StoreLayout

    strides = [int(s) for s in args.strides.split(",")]
    layout = StoreLayout().resolved(num_frames=args.rows, row_bytes=args.patches * args.dim * 2)
    chunk_rows = layout.chunk_rows
    results = []
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        path = Path(tmp) / "a.zarr"
        arr = zarr.create_array(
            store=LocalStore(path), shape=(args.rows, args.patches, args.dim), dtype="float16",
            chunks=(chunk_rows, args.patches, args.dim), shards=(layout.shard_rows, args.patches, args.dim),
            compressors=layout.compressor(), fill_value=np.nan,
        )  # fmt: skip
        arr[:] = _latent_like(args.rows, args.patches, args.dim)
        reader = RowReader(path, required=None)
        rng = np.random.default_rng(0)
        for s in strides:
            span = args.horizon * s
            starts = rng.integers(0, args.rows - span, args.samples)
            ways = {
                "window": lambda t, s=s, span=span: reader.read(t, t + span + 1)[::s],
                "rows": lambda t, s=s, span=span: reader.read_rows(np.arange(t, t + span + 1, s)),
            }
            for t in starts[:3]:  # the same rows both ways
                np.testing.assert_array_equal(ways["window"](int(t)), ways["rows"](int(t)))
            rates = {name: [] for name in ways}
            for _ in range(args.rounds):
                for name, read in ways.items():
                    t0 = time.perf_counter()
                    for t in starts:
                        read(int(t))
                    rates[name].append(args.samples / (time.perf_counter() - t0))
            ratio = statistics.median(r / w for r, w in zip(rates["rows"], rates["window"], strict=True))
            results.append({
                "stride": s, "rows_read": args.horizon + 1, "window_rows": span + 1,
                "window_samples_per_s": round(statistics.median(rates["window"]), 1),
                "rows_samples_per_s": round(statistics.median(rates["rows"]), 1),
                "rows_vs_window": round(ratio, 3),
            })  # fmt: skip
    print(
        f"strided reads of [{args.rows}, {args.patches}, {args.dim}] float16 (chunks of {chunk_rows} rows), "
        f"horizon {args.horizon}, one thread; {machine()}"
    )
    print(" stride  window rows  window/s  rows/s  rows vs window")
    for r in results:
        print(
            f" {r['stride']:6d} {r['window_rows']:12d} {r['window_samples_per_s']:9.1f} "
            f"{r['rows_samples_per_s']:7.1f} {r['rows_vs_window']:15.3f}"
        )
    emit({"bench": "strided", "machine": machine(), "chunk_rows": chunk_rows, "horizon": args.horizon,
          "results": results})  # fmt: skip
    return 0
