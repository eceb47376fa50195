"""Stage-one throughput: the whole pipeline against the bare encoder and the bare decoder, one run.

pipeline_fps   frames through `run_precompute` (decode + preprocess + encode + Δ + write)
encoder_fps    the same encoder's forward alone on the same frames, decoded and preprocessed beforehand
decode_fps     lerobot's torchcodec decoding alone of the same frames
ratio          pipeline_fps / encoder_fps (target ≥ 0.95 with the SigLIP-base architecture)
vs_decode      pipeline_fps / decode_fps (target ≥ 0.8 with a tiny encoder)
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
from pathlib import Path

import torch

from phrvla import tiny
from phrvla.bench.common import emit, machine, timed

SIZES = {  # SigLIP architectures; weights are random (timing only)
    "tiny": {"image_size": 32, "patch_size": 8, "hidden_size": 32, "num_layers": 2, "num_heads": 2},
    "base": {"image_size": 224, "patch_size": 16, "hidden_size": 768, "num_layers": 12, "num_heads": 12},
}
DEFAULT_FRAMES = {"tiny": 4000, "base": 512}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size", choices=sorted(SIZES), default="tiny", help="encoder architecture (random weights)")
    p.add_argument(
        "--frames",
        type=int,
        help="frames in the synthetic dataset (default: 4000 tiny; 512 base, two shards so writes overlap encoding)",
    )
    p.add_argument("--resolution", type=int, default=128, help="camera frames are RES x RES (default 128)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, help="torch threads for the encoder in both measurements (default: torch's)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved repetitions (medians are reported)")
    p.add_argument("--work", type=Path, help="scratch directory (default: a temporary one)")


def run(args: argparse.Namespace) -> int:
    from phrvla.dataset import LeRobotSource
    from phrvla.encoders import load_encoder
    from phrvla.precompute import PrecomputeConfig, run_precompute

    num_frames = args.frames or DEFAULT_FRAMES[args.size]
    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        tmp = Path(tmp)
        length = 50
        lengths = [length] * (num_frames // length) + ([num_frames % length] if num_frames % length else [])
        spec = tiny.SyntheticSpec(
            episode_lengths=lengths, cameras={"observation.images.cam": (args.resolution, args.resolution)}
        )
        tiny.make_dataset(tmp / "data", repo_id="bench/precompute", spec=spec)
        encoder = load_encoder("siglip", str(tiny.build_siglip(tmp / "siglip", **SIZES[args.size])), args.device)
        src = LeRobotSource("bench/precompute", tmp / "data")

        def decode_all() -> list[torch.Tensor]:  # the pipeline's own decode call, one thread
            return [
                src.decode(ep, "observation.images.cam", s, min(s + 64, ep.length))
                for ep in src.episodes
                for s in range(0, ep.length, 64)
            ]

        decode_all()  # warm the decoder cache and the page cache
        frames = torch.cat(decode_all())  # (N, 3, H, W) uint8
        pixels = torch.cat([encoder.preprocess(frames[i : i + 256]) for i in range(0, len(frames), 256)])
        batches = list(torch.split(pixels, args.batch_size))
        encoder.encode(batches[0])  # warm-up

        def pipeline() -> float:
            shutil.rmtree(tmp / "store.zarr", ignore_errors=True)
            cfg = PrecomputeConfig(
                dataset="bench/precompute",
                root=tmp / "data",
                out=tmp / "store.zarr",
                batch_size=args.batch_size,
                device=args.device,
                progress=False,
            )
            report = run_precompute(cfg, encoder=encoder)
            assert report.frames_encoded == num_frames and not report.failures
            return report.pipeline_seconds

        # interleaved rounds, medians: this machine's speed drifts between runs
        times: dict[str, list[float]] = {"decode": [], "encoder": [], "pipeline": []}
        for _ in range(args.rounds):
            times["decode"].append(timed(decode_all)[0])
            times["encoder"].append(timed(lambda: [encoder.encode(b) for b in batches])[0])
            times["pipeline"].append(pipeline())
        src.close()
        store_bytes = sum(f.stat().st_size for f in (tmp / "store.zarr").rglob("*") if f.is_file())
    decode_s, encode_s, pipeline_s = (statistics.median(times[k]) for k in ("decode", "encoder", "pipeline"))
    pipeline_fps = num_frames / pipeline_s

    result = {
        "bench": "precompute",
        "size": args.size,
        "machine": machine(),
        "device": args.device,
        "frames": num_frames,
        "resolution": args.resolution,
        "batch_size": args.batch_size,
        "encoder_parameters": encoder.info.num_parameters,
        "decode_fps": round(num_frames / decode_s, 1),
        "encoder_fps": round(num_frames / encode_s, 2),
        "pipeline_fps": round(pipeline_fps, 2),
        "ratio": round(pipeline_fps / (num_frames / encode_s), 3),
        "vs_decode": round(pipeline_fps / (num_frames / decode_s), 3),
        "rounds": args.rounds,
        "threads": torch.get_num_threads(),
        "bytes_per_frame": round(store_bytes / num_frames),
    }
    print(
        f"{args.size} SigLIP ({encoder.info.num_parameters:,} params, random weights) on {args.device}, "
        f"{num_frames} frames {args.resolution}x{args.resolution}, batch {args.batch_size}, "
        f"{torch.get_num_threads()} torch threads, median of {args.rounds} interleaved rounds\n"
        f"  decode   {result['decode_fps']:10.1f} frames/s\n"
        f"  encoder  {result['encoder_fps']:10.2f} frames/s\n"
        f"  pipeline {result['pipeline_fps']:10.2f} frames/s   ratio {result['ratio']}   vs decode "
        f"{result['vs_decode']}\n"
        f"  {result['bytes_per_frame']} bytes per frame on disk"
    )
    emit(result)
    return 0
