"""`phrvla-eval`: closed-loop Meta-World evaluation of an exported SmolVLA checkpoint."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from phrvla.cli import path
from phrvla.errors import run_cli
from phrvla.metaworld import add_task_arguments


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        allow_abbrev=False,  # a misspelt option (or pipeline key) is refused, never taken for a longer one
        prog="phrvla-eval",
        description="Run an exported SmolVLA in lerobot's Meta-World environment and write the success table "
        "(per task, per difficulty tier, average) as results.md and results.json.",
    )
    p.add_argument("--policy-path", type=path, required=True, help="OUTPUT_DIR/checkpoints/last/pretrained_model")
    add_task_arguments(p)
    p.add_argument("--episodes", type=int, default=10, help="episodes per task (default 10)")
    p.add_argument("--seed", type=int, default=1000, help="episode i is reset with seed + i (default 1000)")
    p.add_argument(
        "--image-size", type=int, help="render size (default: the size the policy was trained on; lerobot-eval: 480)"
    )
    p.add_argument("--max-steps", type=int, default=500, help="steps per episode (default 500, Meta-World's limit)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch-size", type=int, default=1, help="environments stepped together (default 1)")
    p.add_argument("--out", type=path, required=True, help="results directory")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from phrvla.metaworld.env import resolve_tasks
    from phrvla.metaworld.evaluate import EvalConfig, evaluate

    cfg = EvalConfig(
        policy_path=args.policy_path,
        out=args.out,
        tasks=resolve_tasks(args.tasks, args.tier),
        num_episodes=args.episodes,
        seed=args.seed,
        image_size=args.image_size,
        max_steps=args.max_steps,
        device=args.device,
        batch_size=args.batch_size,
        progress=not args.no_progress,
    )
    results = evaluate(cfg)
    avg = results["average"]
    print(
        f"phrvla-eval: average success {100 * avg['success_rate']:.1f}% over {avg['num_tasks']} tasks, "
        f"{avg['num_episodes']} episodes ({results['settings']['seconds']:.0f} s); "
        f"{cfg.out / 'results.md'}, {cfg.out / 'results.json'}"
    )
    return 0


def entry() -> None:
    # results are written once every task has run: an interrupt writes none (an earlier run's stay in --out)
    hint = "no results were written (what --out held before is unchanged); re-run the same command to evaluate"
    sys.exit(run_cli("phrvla-eval", main, None, hint))


if __name__ == "__main__":
    entry()
