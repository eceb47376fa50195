"""Target-store layout: write rate, random-window read rate and size for chunk/shard/clevel choices.

A trainer reads windows of `window` consecutive rows at random starts from [N, P, D] float16
patch arrays, so the chunk is the unit it must decompress. For every candidate this writes the
same data, then reads the same random windows, and reports the delivered bytes/s relative to a
sequential read of the same files (warm page cache).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from phrvla.bench.common import emit, machine

CANDIDATES = [  # (chunk_rows, shard_rows, clevel)
    (1, 256, 1),
    (2, 256, 1),
    (4, 256, 1),
    (8, 256, 1),
    (16, 256, 1),
    (4, 64, 1),
    (4, 1024, 1),
    (4, 256, 3),
    (4, 256, 5),
]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rows", type=int, default=1024, help="frames N of the test array")
    p.add_argument("--patches", type=int, default=196, help="P (SigLIP-base at 224 px: 196)")
    p.add_argument("--dim", type=int, default=768, help="D (SigLIP-base: 768)")
    p.add_argument("--window", type=int, default=6, help="rows per random read")
    p.add_argument("--reads", type=int, default=400, help="random windows per candidate")
    p.add_argument("--work", type=Path, help="scratch directory (default: a temporary one)")


def _latent_like(rows: int, patches: int, dim: int, seed: int = 0) -> np.ndarray:
    """float16 data shaped like encoder latents: a per-patch mean plus slow drift and noise (not real latents)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0, 1.0, (1, patches, dim)).astype(np.float32)  # static scene content
    drift = np.cumsum(rng.normal(0, 0.05, (rows, 1, dim)), axis=0).astype(np.float32)
    noise = rng.normal(0, 0.3, (rows, patches, dim)).astype(np.float32)
    return (base + drift + noise).astype(np.float16)  # (N, P, D)


def run(args: argparse.Namespace) -> int:
    import zarr
    from zarr.storage import LocalStore

    from phrvla.store import StoreLayout

    data = _latent_like(args.rows, args.patches, args.dim)
    rng = np.random.default_rng(1)
    starts = rng.integers(0, args.rows - args.window, size=args.reads)
    window_bytes = args.window * args.patches * args.dim * 2
    results = []
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        for chunk_rows, shard_rows, clevel in CANDIDATES:
            layout = StoreLayout(chunk_rows=chunk_rows, shard_rows=shard_rows, clevel=clevel)
            path = Path(tmp) / f"c{chunk_rows}-s{shard_rows}-l{clevel}.zarr"
            arr = zarr.create_array(
                store=LocalStore(path),
                shape=data.shape,
                dtype="float16",
                chunks=(chunk_rows, args.patches, args.dim),
                shards=(shard_rows, args.patches, args.dim),
                compressors=layout.compressor(),
                fill_value=np.nan,
            )
            t = time.perf_counter()
            for s in range(0, args.rows, shard_rows):  # whole shards, as the precompute writer does
                arr[s : s + shard_rows] = data[s : s + shard_rows]
            write_s = time.perf_counter() - t
            files = [f for f in path.rglob("*") if f.is_file()]
            disk = sum(f.stat().st_size for f in files)
            for f in files:  # warm the page cache, then time a sequential read of the bytes
                f.read_bytes()
            t = time.perf_counter()
            for f in files:
                f.read_bytes()
            seq_bps = disk / (time.perf_counter() - t)
            reader = zarr.open_array(store=LocalStore(path, read_only=True), mode="r")
            t = time.perf_counter()
            for s in starts:
                reader[s : s + args.window]
            read_s = time.perf_counter() - t
            delivered_bps = args.reads * window_bytes / read_s
            results.append(
                {
                    "chunk_rows": chunk_rows,
                    "shard_rows": shard_rows,
                    "clevel": clevel,
                    "write_MBps": round(data.nbytes / write_s / 1e6, 1),
                    "windows_per_s": round(args.reads / read_s, 1),
                    "read_MBps": round(delivered_bps / 1e6, 1),
                    "vs_sequential": round(delivered_bps / seq_bps, 3),
                    "disk_vs_raw": round(disk / data.nbytes, 3),
                }
            )
    print(
        f"layout of [{args.rows}, {args.patches}, {args.dim}] float16, random {args.window}-row windows, "
        f"one reader thread; {machine()}"
    )
    print(" chunk  shard clevel  write MB/s  windows/s  read MB/s  vs seq  disk/raw")
    for r in results:
        print(
            f" {r['chunk_rows']:5d} {r['shard_rows']:6d} {r['clevel']:6d} {r['write_MBps']:11.1f} "
            f"{r['windows_per_s']:10.1f} {r['read_MBps']:10.1f} {r['vs_sequential']:7.3f} {r['disk_vs_raw']:9.3f}"
        )
    emit({"bench": "layout", "machine": machine(), "window": args.window, "results": results})
    return 0
