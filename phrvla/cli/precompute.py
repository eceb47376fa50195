"""`phrvla-precompute`: write frozen-encoder latents of every LeRobot frame to a target store."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from phrvla.cli import given, path
from phrvla.errors import run_cli


def build_parser() -> argparse.ArgumentParser:
    from phrvla.store import StoreLayout

    d = StoreLayout()
    p = argparse.ArgumentParser(
        allow_abbrev=False,  # a misspelt option (or pipeline key) is refused, never taken for a longer one
        prog="phrvla-precompute",
        description="Run a frozen vision encoder once over every frame of a LeRobot v3.0 dataset and write "
        "patch latents, mean latents and their Δ-dynamics to a Zarr v3 target store (resumable).",
    )
    p.add_argument(
        "--dataset",
        type=given,
        help="LeRobot repo id (with --root: the local dataset's id; default: the --root directory's name)",
    )
    p.add_argument("--root", type=path, help="local dataset directory (default: lerobot's cache, else the hub)")
    p.add_argument("--encoder", required=True, help="registered encoder: siglip or vjepa2")
    p.add_argument(
        "--encoder-path", type=given, help="hub id or local checkpoint directory (default: the encoder's default)"
    )
    p.add_argument(
        "--cameras", help="comma-separated camera keys (default: a resumed store's cameras, else every camera)"
    )
    p.add_argument("--episodes", help="episodes to compute, e.g. '0-9,15,20-' (default: all)")
    p.add_argument("--out", type=path, required=True, help="target store directory, e.g. stores/NAME.zarr")
    p.add_argument("--batch-size", type=int, default=32, help="frames per encoder forward (default: 32)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (bf16 autocast on cuda)")
    p.add_argument(
        "--workers",
        type=int,
        help="run on a local Dask cluster of N worker processes, 1 thread each (default: no Dask, this process)",
    )
    p.add_argument("--scheduler", help="run on an existing Dask cluster: its scheduler address, e.g. tcp://host:8786")
    p.add_argument(
        "--scheduler-timeout",
        type=float,
        default=10.0,
        help="seconds to reach --scheduler before giving up (default: 10)",
    )
    p.add_argument(
        "--decode-workers",
        type=int,
        help="DataLoader decode processes per encoder (default: min(4, cores) without Dask, 0 in Dask workers; "
        "0: decode in-process)",
    )
    p.add_argument(
        "--threads",
        type=int,
        help="torch threads of the encoder on CPU, per Dask worker with --workers (default: torch's)",
    )
    # layout options default to None: a resumed store must have the layout of each one given (`layout_given`)
    p.add_argument("--dtype", help=f"storage dtype, float16 or float32 (default: {d.dtype})")
    p.add_argument(
        "--chunk-rows", type=int, help="frames per chunk (default: about 512 KiB per chunk, at least 2 frames)"
    )
    p.add_argument(
        "--compressor",
        choices=["lz4", "zstd"],
        help=f"Blosc compressor of the latents (default: {d.cname}, fastest to read; zstd: smaller, slower reads)",
    )
    p.add_argument("--shard-rows", type=int, help=f"frames per shard (default: {d.shard_rows})")
    p.add_argument("--overwrite", action="store_true", help="replace a store made with another dataset/encoder/cameras")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def config_from_args(args: argparse.Namespace):
    """The `PrecomputeConfig` of parsed arguments (phrvla-pipeline judges its stores by it too)."""
    from phrvla.precompute import PrecomputeConfig
    from phrvla.store import StoreLayout

    options = {
        "chunk_rows": args.chunk_rows,
        "shard_rows": args.shard_rows,
        "dtype": args.dtype,
        "cname": args.compressor,
    }
    layout = {k: v for k, v in options.items() if v is not None}  # the layout options given
    return PrecomputeConfig(
        dataset=args.dataset or (args.root and args.root.expanduser().resolve().name),  # the directory's own name
        root=args.root,
        encoder=args.encoder,
        encoder_path=args.encoder_path,
        cameras=tuple(c.strip() for c in args.cameras.split(",")) if args.cameras is not None else None,
        episodes=args.episodes,
        out=args.out,
        batch_size=args.batch_size,
        device=args.device,
        overwrite=args.overwrite,
        layout=StoreLayout(**layout),
        layout_given=tuple(layout),
        progress=not args.no_progress,
        num_threads=args.threads,
        num_decode_workers=args.decode_workers,
        num_workers=args.workers,
        scheduler=args.scheduler,
        connect_timeout=args.scheduler_timeout,
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.dataset is None and args.root is None:
        parser.error("pass --dataset REPO_ID (lerobot's cache or the hub) or --root DIR (a local dataset), or both")
    if args.root is None and (Path(args.dataset).expanduser() / "meta" / "info.json").is_file():
        # a dataset directory given as --dataset is its --root; a repo id that is also a path here keeps its name
        repo_like = args.dataset.count("/") == 1 and not args.dataset.startswith(("/", ".", "~"))
        args.root, args.dataset = Path(args.dataset), (args.dataset if repo_like else None)
    from phrvla.precompute import run_precompute

    cfg = config_from_args(args)
    report = run_precompute(cfg)
    print(
        f"phrvla-precompute: {report.store}: {report.episodes_done} episodes written, {report.episodes_skipped} "
        f"already complete, {report.frames_encoded} frames x cameras at {report.fps:.1f} frames/s "
        f"({report.seconds:.1f} s in all)"
    )
    if report.failures:
        for f in report.failures:
            print(f"phrvla-precompute: failed: {f}", file=sys.stderr)
        left = report.episodes_total - report.episodes_skipped - report.episodes_done  # a Dask line names several
        print(
            f"phrvla-precompute: error: {left} of the {left + report.episodes_done} episodes to encode failed and "
            "were left incomplete; fix them and re-run the same command to complete only those",
            file=sys.stderr,
        )
        return 1
    return 0


def entry() -> None:
    sys.exit(run_cli("phrvla-precompute", main, None))


if __name__ == "__main__":
    entry()
