"""`phrvla-make-metaworld`: record a LeRobot v3.0 dataset from Meta-World's scripted experts."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from phrvla.cli import given, path
from phrvla.errors import run_cli
from phrvla.metaworld import add_task_arguments


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        allow_abbrev=False,  # a misspelt option (or pipeline key) is refused, never taken for a longer one
        prog="phrvla-make-metaworld",
        description="Record Meta-World demonstrations (corner2 + gripperPOV cameras, agent_pos, 4-dim actions) "
        "from the scripted expert policies into a LeRobot v3.0 dataset; only successful ones by default.",
    )
    add_task_arguments(p)
    p.add_argument("--episodes-per-task", type=int, default=10, help="attempts per task (default 10)")
    p.add_argument("--seed", type=int, default=0, help="attempt k of a task is reset with seed + k (default 0)")
    p.add_argument("--image-size", type=int, default=128, help="render size of both cameras (default 128)")
    p.add_argument("--max-steps", type=int, default=500, help="steps per attempt before it fails (default 500)")
    p.add_argument("--out", type=path, required=True, help="dataset directory to create")
    p.add_argument("--repo-id", type=given, required=True, help="the dataset's repo id, e.g. local/metaworld-easy")
    p.add_argument("--keep-failed", action="store_true", help="keep unsuccessful attempts too")
    p.add_argument("--no-progress", action="store_true")
    return p


def settings(args: argparse.Namespace) -> dict:
    """The `RecordConfig` fields the options set that decide what is recorded (not where, nor the progress bar);
    the pipeline compares them with a finished recording's. No mujoco import."""
    from phrvla.metaworld import resolve_tasks

    return {
        "repo_id": args.repo_id, "tasks": resolve_tasks(args.tasks, args.tier),
        "num_episodes_per_task": args.episodes_per_task, "seed": args.seed, "image_size": args.image_size,
        "max_steps": args.max_steps, "keep_failed": args.keep_failed,
    }  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from phrvla.metaworld.record import SIDECAR, RecordConfig, record

    cfg = RecordConfig(out=args.out, progress=not args.no_progress, **settings(args))
    report = record(cfg)
    if len(cfg.tasks) > 1:
        kept = {t: sum(a.task == t and a.episode_index is not None for a in report.attempts) for t in cfg.tasks}
        print("phrvla-make-metaworld: kept per task: " + ", ".join(f"{t} {n}" for t, n in kept.items()))
        none = [t for t, n in kept.items() if n == 0]
        if none:  # was: said only in the counts, and a pipeline trained and evaluated as if they were there
            print(
                f"phrvla-make-metaworld: WARNING: no demonstration of {', '.join(none)} was kept, so the dataset "
                "lacks them; raise --max-steps or --episodes-per-task, or pass --keep-failed",
                file=sys.stderr,
            )
    print(
        f"phrvla-make-metaworld: {report.num_kept} episodes kept, {report.num_dropped} dropped "
        f"({len(cfg.tasks)} tasks, {report.num_steps} steps in {report.seconds:.0f} s, "
        f"{report.num_steps / report.seconds:.1f} steps/s); dataset {cfg.out}, attempts in {cfg.out / SIDECAR}"
    )
    return 0


def entry() -> None:
    # what an interrupt leaves: the next run records from the start, after removing the partial recording
    hint = "nothing is kept: the next run removes the partial recording (OUT.recording) and records from the start"
    sys.exit(run_cli("phrvla-make-metaworld", main, None, hint))


if __name__ == "__main__":
    entry()
