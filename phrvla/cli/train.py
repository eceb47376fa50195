"""`phrvla-train`: fine-tune SmolVLA with the PHR future head on a target store (no encoder needed)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from phrvla.cli import given, path
from phrvla.errors import PhrvlaError, run_cli


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        allow_abbrev=False,  # a misspelt option (or pipeline key) is refused, never taken for a longer one
        prog="phrvla-train",
        description="Train SmolVLA with L = L_VLA + lambda * MSE(future head, store targets); export plain SmolVLA.",
    )
    p.add_argument("--targets", type=path, required=True, help="target store written by phrvla-precompute")
    p.add_argument(
        "--dataset",
        help="dataset repo id (default: recorded in the store; another one without --root: where lerobot finds it, "
        "its cache)",
    )
    p.add_argument("--root", type=path, help="dataset directory (default: recorded in the store)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--policy-path", type=given, help="pretrained SmolVLA to start from (hub id or directory)")
    src.add_argument("--vlm-path", type=given, help="SmolVLM to build SmolVLA around (hub id or directory)")
    p.add_argument("--camera", default=None, help="target camera key, or 'multicam' (all store cameras)")
    p.add_argument(
        "--policy-cameras",
        help="comma-separated cameras the policy sees, in the dataset's order (default: all); others can still be "
        "--camera targets",
    )
    p.add_argument("--granularity", default="patch", help="patch or mean (default: patch)")
    p.add_argument("--target", default="dynamics", help="dynamics or absolute (default: dynamics)")
    p.add_argument("--lambda", dest="lambda_align", type=float, default=0.02, help="alignment weight (default 0.02)")
    p.add_argument("--horizon", type=int, default=5, help="supervised future steps H (default 5)")
    p.add_argument("--stride", type=int, default=1, help="frames between supervised steps (default 1)")
    p.add_argument("--steps", type=int, default=100, help="optimisation steps in all (default 100)")
    p.add_argument("--batch-size", type=int, default=8, help="samples per step and process (default 8)")
    p.add_argument("--num-workers", type=int, default=2, help="DataLoader worker processes (default 2)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default: cpu)")
    p.add_argument(
        "--mixed-precision",
        help="bf16 (autocast) or no (default: bf16 on cuda, no on cpu; 'no' for GPUs without bf16)",
    )
    p.add_argument("--output-dir", type=path, default=Path("outputs/train"), help="default: outputs/train")
    p.add_argument("--save-every", type=int, default=0, help="checkpoint every N steps (default: at the end)")
    p.add_argument("--resume", action="store_true", help="continue from OUTPUT_DIR/checkpoints/last")
    p.add_argument("--seed", type=int, default=0, help="decides batches, noise and init (default 0)")
    p.add_argument(
        "--threads",
        type=int,
        help="torch threads of each training process (default: torch's, one per core); on a few CPU cores with "
        "--num-workers W, cores - W keeps the workers' cores free (docs/method.md)",
    )
    p.add_argument(
        "--holdout-episodes", type=int, default=1, help="last episodes kept out for the head's R² (default 1)"
    )
    p.add_argument("--eval-every", type=int, default=0, help="held-out R² every N steps (default: at the end)")
    p.add_argument("--shuffle-targets", action="store_true", help="control: train on other samples' targets")
    p.add_argument(
        "--policy-set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="set a SmolVLA/PHR config field, e.g. chunk_size=10 or resize_imgs_with_padding=[64,64] (JSON values)",
    )
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar (logs and metrics.jsonl only)")
    return p


def parse_overrides(items: Sequence[str]) -> tuple[tuple[str, object], ...]:
    """`FIELD=VALUE` pairs; VALUE is JSON when it parses (lists become tuples), else a string."""
    out = []
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise PhrvlaError(f"--policy-set expects FIELD=VALUE, got '{item}'")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out.append((key.strip(), tuple(value) if isinstance(value, list) else value))
    return tuple(out)


def _check_threads(args: argparse.Namespace) -> None:
    if args.threads is not None and args.threads <= 0:
        raise PhrvlaError(f"--threads must be positive, got {args.threads}")


def config_from_args(args: argparse.Namespace, device: str | None = None):
    """The `TrainConfig` of parsed arguments (its values checked); `device` replaces `--device` (the pipeline checks
    a config planned for a GPU on a machine without one)."""
    _check_threads(args)
    from phrvla.store import TargetStore, is_store
    from phrvla.train import TrainConfig

    cameras = None
    if args.camera is not None and not args.camera.strip():  # e.g. an unset shell variable (was: the default camera)
        raise PhrvlaError("--camera is empty; give a camera key of the store, or multicam (left out: the default)")
    if args.camera == "multicam":
        cameras = tuple(TargetStore.open(args.targets).cameras) if is_store(args.targets) else None
    elif args.camera:
        cameras = (args.camera,)
    return TrainConfig(
        targets=args.targets,
        output_dir=args.output_dir,
        vlm_path=args.vlm_path,
        policy_path=args.policy_path,
        dataset=args.dataset,
        root=args.root,
        cameras=cameras,
        policy_cameras=tuple(c.strip() for c in args.policy_cameras.split(",") if c.strip())
        if args.policy_cameras is not None
        else None,
        granularity=args.granularity,
        target_type=args.target,
        lambda_align=args.lambda_align,
        horizon=args.horizon,
        stride=args.stride,
        steps=args.steps,
        batch_size=args.batch_size,
        num_workers=args.num_workers,
        device=device or args.device,
        mixed_precision=args.mixed_precision,
        seed=args.seed,
        save_every=args.save_every,
        resume=args.resume,
        holdout_episodes=args.holdout_episodes,
        eval_every=args.eval_every,
        shuffle_targets=args.shuffle_targets,
        policy_overrides=parse_overrides(args.policy_set),
        progress=not args.no_progress,
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _check_threads(args)
    from phrvla.launch import relaunch_if_needed

    rc = relaunch_if_needed("phrvla.cli.train", None if argv is None else list(argv))
    if rc is not None:  # `accelerate launch --cpu --num_processes N`: the N processes ran
        return rc
    from phrvla.train import train

    cfg = config_from_args(args)
    import torch
    from accelerate import PartialState

    default_threads = torch.get_num_threads()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        history = train(cfg)
    finally:
        torch.set_num_threads(default_threads)  # main() may run inside another program (the tests)
    if history and PartialState().is_main_process:
        last = history[-1]
        print(
            f"phrvla-train: step {last['step']}: loss {last['loss']:.4f} (vla {last['loss_vla']:.4f}, align "
            f"{last['loss_align']:.4f}); checkpoint {args.output_dir / 'checkpoints' / 'last'}"
        )
        if "heldout_r2" in last:
            print(
                f"phrvla-train: held-out R² of the future head {last['heldout_r2']:.4f} "
                f"(vs zero {last['heldout_r2_vs_zero']:.4f}, vs mean target {last['heldout_r2_vs_mean']:.4f}), over "
                f"{last['heldout_steps']} held-out target steps"
            )
    return 0


INTERRUPTED = (
    "checkpoints already saved are kept; re-run with --resume to continue from the last one (the same command if "
    "none was saved yet)"
)


def entry() -> None:
    sys.exit(run_cli("phrvla-train", main, None, resume_hint=INTERRUPTED))


if __name__ == "__main__":
    entry()
