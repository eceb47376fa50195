"""Stage-one throughput: the whole pipeline against the bare encoder and the bare decoder, one run.

pipeline_fps          frames through `run_precompute` (decode + preprocess + encode + Δ + write)
encoder_fps           the same encoder's forward alone on the same frames, decoded and preprocessed beforehand
lerobot_decode_fps    lerobot's `decode_video_frames_torchcodec` alone (what a `LeRobotDataset` item runs); with
                      --images, the item's own image decode (its `hf_dataset` rows: PIL, then ToTensor)
decode_fps            phrvla's own decode alone (`LeRobotSource.decode`: the same frames as uint8, ~2x faster)
ratio                 pipeline_fps / encoder_fps (target ≥ 0.95 with the SigLIP-base architecture)
vs_lerobot_decode     pipeline_fps / lerobot_decode_fps (target ≥ 0.8 with a tiny encoder)
vs_decode             pipeline_fps / decode_fps (the stricter figure: against phrvla's faster decode)

Both decodes run in one Python thread of this process with torch's threads, over the same pieces.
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
DEFAULT_FRAMES = {"tiny": 8000, "base": 512}
# pipeline settings per size: a tiny encoder costs less than decoding, so one decode worker and one torch
# thread share the two cores without oversubscribing them, and larger batches amortise per-call costs
DEFAULT_SETTINGS = {
    "tiny": {"batch_size": 128, "threads": 1, "decode_workers": 1},
    "base": {"batch_size": 32, "threads": None, "decode_workers": None},
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--size", choices=sorted(SIZES), default="tiny", help="encoder architecture (random weights)")
    p.add_argument(
        "--frames",
        type=int,
        help="frames in the synthetic dataset (default: 8000 tiny; 512 base, two shards so writes overlap encoding)",
    )
    p.add_argument("--resolution", type=int, default=128, help="camera frames are RES x RES (default 128)")
    p.add_argument("--batch-size", type=int, help="encoder batch (default: 128 tiny, 32 base)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument(
        "--threads", type=int, help="torch threads for the encoder in both measurements (default: 1 tiny, torch's base)"
    )
    p.add_argument(
        "--decode-workers", type=int, help="the pipeline's decode processes (default: 1 tiny, the pipeline's own base)"
    )
    p.add_argument("--images", action="store_true", help="store the camera as PNG images in the data files, not video")
    p.add_argument("--rounds", type=int, default=3, help="interleaved repetitions (medians are reported)")
    p.add_argument("--work", type=Path, help="scratch directory (default: a temporary one)")


def run(args: argparse.Namespace) -> int:
    from phrvla.dataset import TOLERANCE_S as TOL
    from phrvla.dataset import LeRobotSource
    from phrvla.encoders import load_encoder
    from phrvla.precompute import PrecomputeConfig, run_precompute

    num_frames = args.frames or DEFAULT_FRAMES[args.size]
    for key, value in DEFAULT_SETTINGS[args.size].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        tmp = Path(tmp)
        length = 50
        lengths = [length] * (num_frames // length) + ([num_frames % length] if num_frames % length else [])
        cam = "observation.images.cam"
        spec = tiny.SyntheticSpec(
            episode_lengths=lengths,
            cameras={cam: (args.resolution, args.resolution)},
            image_cameras=(cam,) if args.images else (),
        )
        tiny.make_dataset(tmp / "data", repo_id="bench/precompute", spec=spec)
        encoder = load_encoder("siglip", str(tiny.build_siglip(tmp / "siglip", **SIZES[args.size])), args.device)
        src = LeRobotSource("bench/precompute", tmp / "data")

        n = PrecomputeConfig.piece_frames  # the pipeline's own decode calls: its default pieces
        pieces = [(ep, s, min(s + n, ep.length)) for ep in src.episodes for s in range(0, ep.length, n)]
        if args.images:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            rows = LeRobotDataset("bench/precompute", root=tmp / "data").hf_dataset

        def decode_all() -> list[torch.Tensor]:  # the pipeline's own decode call, one thread
            return [src.decode(ep, cam, s, e) for ep, s, e in pieces]

        def lerobot_decode_all() -> list[torch.Tensor]:  # what a LeRobotDataset item runs, same frames
            from lerobot.datasets.video_utils import decode_video_frames_torchcodec

            if args.images:  # (3, H, W) float per frame, as an item carries it
                return [torch.stack(rows[ep.first + s : ep.first + e][cam]) for ep, s, e in pieces]

            cache = src._decoder_cache()
            return [
                decode_video_frames_torchcodec(
                    src.video_path(ep, cam), src.timestamps(ep, cam, s, e), TOL, decoder_cache=cache
                )
                for ep, s, e in pieces
            ]

        decode_all()  # warm the decoder cache and the page cache
        assert torch.equal(lerobot_decode_all()[0], decode_all()[0].float() / 255)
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
                num_decode_workers=args.decode_workers,
                num_threads=args.threads,
                progress=False,
            )
            report = run_precompute(cfg, encoder=encoder)
            assert report.frames_encoded == num_frames and not report.failures
            return report.pipeline_seconds

        # interleaved rounds, medians: this machine's speed drifts between runs
        times: dict[str, list[float]] = {"lerobot_decode": [], "decode": [], "encoder": [], "pipeline": []}
        for _ in range(args.rounds):
            times["lerobot_decode"].append(timed(lerobot_decode_all)[0])
            times["decode"].append(timed(decode_all)[0])
            times["encoder"].append(timed(lambda: [encoder.encode(b) for b in batches])[0])
            times["pipeline"].append(pipeline())
        src.close()
        store_bytes = sum(f.stat().st_size for f in (tmp / "store.zarr").rglob("*") if f.is_file())
    lerobot_s, decode_s, encode_s, pipeline_s = (
        statistics.median(times[k]) for k in ("lerobot_decode", "decode", "encoder", "pipeline")
    )
    pipeline_fps = num_frames / pipeline_s

    result = {
        "bench": "precompute",
        "size": args.size,
        "machine": machine(),
        "device": args.device,
        "frames": num_frames,
        "resolution": args.resolution,
        "stored_as": "image" if args.images else "video",
        "batch_size": args.batch_size,
        "decode_workers": args.decode_workers,
        "encoder_parameters": encoder.info.num_parameters,
        "lerobot_decode_fps": round(num_frames / lerobot_s, 1),
        "decode_fps": round(num_frames / decode_s, 1),
        "encoder_fps": round(num_frames / encode_s, 2),
        "pipeline_fps": round(pipeline_fps, 2),
        "ratio": round(pipeline_fps / (num_frames / encode_s), 3),
        "vs_lerobot_decode": round(pipeline_fps / (num_frames / lerobot_s), 3),
        "vs_decode": round(pipeline_fps / (num_frames / decode_s), 3),
        "rounds": args.rounds,
        "threads": torch.get_num_threads(),
        "bytes_per_frame": round(store_bytes / num_frames),
    }
    workers = "the default" if args.decode_workers is None else args.decode_workers
    print(
        f"{args.size} SigLIP ({encoder.info.num_parameters:,} params, random weights) on {args.device}, "
        f"{num_frames} frames {args.resolution}x{args.resolution} ({result['stored_as']}), batch {args.batch_size}, "
        f"{torch.get_num_threads()} torch threads, {workers} decode workers, "
        f"median of {args.rounds} interleaved rounds\n"
        f"  lerobot decode {result['lerobot_decode_fps']:10.1f} frames/s\n"
        f"  phrvla decode  {result['decode_fps']:10.1f} frames/s\n"
        f"  encoder        {result['encoder_fps']:10.2f} frames/s\n"
        f"  pipeline       {result['pipeline_fps']:10.2f} frames/s   ratio {result['ratio']}   vs lerobot decode "
        f"{result['vs_lerobot_decode']}   vs phrvla decode {result['vs_decode']}\n"
        f"  {result['bytes_per_frame']} bytes per frame on disk"
    )
    emit(result)
    return 0
