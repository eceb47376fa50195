"""`phrvla-inspect`: summarise a LeRobot dataset or a target store; `--check` validates a store."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from phrvla.errors import PhrvlaError, run_cli


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="phrvla-inspect",
        description="Summarise a LeRobot dataset (directory or repo id) or a phrvla target store.",
    )
    p.add_argument("path", help="target store, dataset directory, or dataset repo id")
    p.add_argument("--check", action="store_true", help="validate a store against its dataset; exit 1 on problems")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--dataset", help="with --check: the dataset's repo id (default: recorded in the store)")
    p.add_argument("--root", help="with --check: the dataset's directory (default: recorded in the store)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from phrvla.inspect import check_store, format_summary, open_any, store_dataset, summarize_dataset, summarize_store
    from phrvla.store import TargetStore

    target = open_any(args.path)
    if isinstance(target, TargetStore):
        summary = summarize_store(target)
    else:
        if args.check:
            raise PhrvlaError(f"--check validates a target store, and {args.path} is a dataset")
        summary = summarize_dataset(target)
    problems = None
    if args.check:
        src = store_dataset(target, args.dataset, args.root)
        try:
            problems = check_store(target, src, progress=not args.json)
        finally:
            src.close()
        summary["check"] = {"ok": not problems, "problems": problems}
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(format_summary(summary))
        if problems is not None:
            print("check: OK" if not problems else f"check: {len(problems)} problems")
            for line in problems:
                print(f"  - {line}")
    return 1 if problems else 0


def entry() -> None:
    sys.exit(run_cli("phrvla-inspect", main, None))


if __name__ == "__main__":
    entry()
