"""Stage one on Dask: frames/s with 1 and 2 LocalCluster workers (1 process, 1 thread each) and their ratio.

fps_1, fps_2   frames through `run_distributed` on 1 and 2 workers, encoder already loaded on every
               worker (a warm-up run loads it), from the first task submitted to the last returned
single_fps     the in-process pipeline with the same resources as one worker (1 torch thread,
               decoding in-process): what Dask costs on top of it
ratio          fps_2 / fps_1 (target >= 1.7 on a 2-core machine with an encoder that dominates)
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
from dataclasses import replace
from pathlib import Path

from phrvla import tiny
from phrvla.bench.common import emit, machine

# a SigLIP architecture that makes encoding dominate decoding on CPU (random weights, timing only)
ENCODER = {"image_size": 128, "patch_size": 16, "hidden_size": 384, "num_layers": 8, "num_heads": 6}
CAM = "observation.images.cam"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=640, help="frames in the synthetic dataset (default 640)")
    p.add_argument("--episode-length", type=int, default=40, help="frames per episode (default 40)")
    p.add_argument("--resolution", type=int, default=96, help="camera frames are RES x RES (default 96)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--rounds", type=int, default=2, help="timed runs per worker count (the median is reported)")
    p.add_argument("--work", type=Path, help="scratch directory (default: a temporary one)")


def run(args: argparse.Namespace) -> int:
    from phrvla.distributed import connect, run_distributed
    from phrvla.precompute import PrecomputeConfig, run_precompute
    from phrvla.store import StoreLayout

    n, length = args.frames, args.episode_length
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        tmp = Path(tmp)
        lengths = [length] * (n // length) + ([n % length] if n % length else [])
        spec = tiny.SyntheticSpec(episode_lengths=lengths, cameras={CAM: (args.resolution, args.resolution)})
        tiny.make_dataset(tmp / "data", repo_id="bench/scale", spec=spec)
        model = tiny.build_siglip(tmp / "siglip", **ENCODER)
        base = PrecomputeConfig(
            dataset="bench/scale",
            root=tmp / "data",
            out=tmp / "store.zarr",
            encoder="siglip",
            encoder_path=str(model),
            batch_size=args.batch_size,
            num_threads=1,
            num_decode_workers=0,
            progress=False,
            layout=StoreLayout(shard_rows=64),
        )

        def timed_run(fn, cfg: PrecomputeConfig) -> float:
            shutil.rmtree(cfg.out, ignore_errors=True)
            report = fn(cfg)
            assert report.frames_encoded == n and not report.failures, report
            return n / report.pipeline_seconds

        fps: dict[str, list[float]] = {}
        for workers in (1, 2):
            cfg = replace(base, num_workers=workers)
            with connect(cfg) as client:
                warm = replace(cfg, out=tmp / "warm.zarr", episodes="0-1")
                run_distributed(warm, client=client)  # loads the encoder and the decoders on every worker
                fps[f"{workers}"] = [
                    timed_run(lambda c: run_distributed(c, client=client), cfg) for _ in range(args.rounds)
                ]
        run_precompute(replace(base, out=tmp / "warm1.zarr", episodes="0-1"))
        fps["single"] = [timed_run(run_precompute, base)]
        info = _num_parameters(model)
    fps_1, fps_2, single = (statistics.median(fps[k]) for k in ("1", "2", "single"))
    result = {
        "bench": "scale",
        "machine": machine(),
        "frames": n,
        "episode_length": length,
        "resolution": args.resolution,
        "batch_size": args.batch_size,
        "encoder_parameters": info,
        "fps_1": round(fps_1, 2),
        "fps_2": round(fps_2, 2),
        "ratio": round(fps_2 / fps_1, 3),
        "single_fps": round(single, 2),
        "dask_1_vs_single": round(fps_1 / single, 3),
        "rounds": args.rounds,
        "runs_fps": {k: [round(v, 2) for v in vs] for k, vs in fps.items()},
    }
    print(
        f"SigLIP {ENCODER} ({info:,} params, random weights) on CPU, {n} frames {args.resolution}x"
        f"{args.resolution}, episodes of {length}, batch {args.batch_size}, 1 torch thread per worker, "
        f"median of {args.rounds} runs\n"
        f"  1 worker   {result['fps_1']:8.2f} frames/s\n"
        f"  2 workers  {result['fps_2']:8.2f} frames/s   ratio {result['ratio']}\n"
        f"  in-process {result['single_fps']:8.2f} frames/s (1 thread, no Dask; Dask 1 worker / this "
        f"{result['dask_1_vs_single']})"
    )
    emit(result)
    return 0


def _num_parameters(model: Path) -> int:
    """Parameter count of the benchmark's encoder."""
    from phrvla.encoders import load_encoder

    return load_encoder("siglip", str(model), "cpu").info.num_parameters
