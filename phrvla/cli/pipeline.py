"""`phrvla-pipeline CONFIG.toml`: one experiment end to end (record, precompute, train, evaluate, table)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from phrvla.cli import path
from phrvla.errors import run_cli


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        allow_abbrev=False,  # a misspelt option (or pipeline key) is refused, never taken for a longer one
        prog="phrvla-pipeline",
        description="Run one experiment config of pipelines/: steps already done are skipped, so re-running resumes.",
    )
    p.add_argument("config", type=path, help="a pipeline config, e.g. pipelines/demo.toml")
    p.add_argument("--dry-run", action="store_true", help="check the config and print the commands only")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from phrvla.pipeline import load, run

    pipeline = load(args.config)
    about = f"{pipeline.description} " if pipeline.description else ""  # (was: two spaces without one)
    print(f"pipeline {pipeline.name}: {about}(sized for: {pipeline.hardware})")
    results = run(pipeline, dry_run=args.dry_run)
    if results is not None:
        print(results.read_text())
        print(f"pipeline {pipeline.name}: results in {results} and {results.with_suffix('.json')}")
        print(
            f"pipeline {pipeline.name}: figures in {pipeline.output_dir / 'plots'} and "
            f"{pipeline.output_dir / 'store-report.html'}"
        )
    return 0


def entry() -> None:
    sys.exit(run_cli("phrvla-pipeline", main, None))


if __name__ == "__main__":
    entry()
