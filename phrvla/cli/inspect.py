"""`phrvla-inspect`: summarise a dataset, a target store or training runs; `--check` validates a store.

`--plot DIR` writes PNG figures and `--html FILE` one self-contained page (docs/inspect.md).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from phrvla.errors import PhrvlaError, run_cli

if TYPE_CHECKING:
    from phrvla.plots import Rendered
    from phrvla.report import Table

    Outputs = tuple[dict, list[Rendered], list[Table]]  # summary, figures, HTML tables

log = logging.getLogger("phrvla.inspect")


def build_parser() -> argparse.ArgumentParser:
    from phrvla.plots import DEFAULT_NUM_EPISODES, DEFAULT_NUM_FRAMES

    p = argparse.ArgumentParser(
        allow_abbrev=False,  # a misspelt option (or pipeline key) is refused, never taken for a longer one
        prog="phrvla-inspect",
        description="Summarise a LeRobot dataset (directory or repo id), a phrvla target store, or phrvla-train "
        "output directories (several are overlaid in the figures).",
    )
    p.add_argument("path", nargs="+", help="target store, dataset directory, dataset repo id, or run directories")
    p.add_argument("--check", action="store_true", help="validate a store against its dataset; exit 1 on problems")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--plot", metavar="DIR", help="write PNG figures of a store or of runs to DIR")
    p.add_argument("--html", metavar="FILE", help="write one self-contained HTML page: summary and figures")
    p.add_argument(
        "--episodes",
        help=f"with --plot/--html on a store: episodes to plot, like '0-9,15' (default: the first "
        f"{DEFAULT_NUM_EPISODES} complete ones)",
    )
    p.add_argument(
        "--frames", type=int, default=DEFAULT_NUM_FRAMES, help="heat-map frames per episode (default %(default)s)"
    )
    p.add_argument(
        "--dataset",
        help="with --check/--plot/--html: the dataset's repo id (default: recorded in the store; another one without "
        "--root: where lerobot finds it, its cache)",
    )
    p.add_argument(
        "--root",
        help="the dataset's directory: of a repo id given as PATH, or with --check/--plot/--html of a store's "
        "dataset (default: recorded in the store)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar (--check)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from phrvla.inspect import is_run_dir
    from phrvla.store import DamagedStoreError

    if args.frames <= 0:
        raise PhrvlaError(f"--frames must be positive, got {args.frames}")
    runs = [p for p in args.path if is_run_dir(p)]
    if runs and len(runs) != len(args.path):
        others = [p for p in args.path if p not in runs]
        raise PhrvlaError(f"{others[0]} is not a training run directory; several paths must all be runs (to overlay)")
    if not runs and len(args.path) > 1:
        raise PhrvlaError(f"{args.path[0]} is not a training run directory; only runs (with metrics.jsonl) overlay")
    try:
        summary, figures, tables = _runs(args) if runs else _target(args)
    except DamagedStoreError as e:
        if not args.check:
            raise
        problems = [str(e)] + (["no figures written: the store cannot be opened"] if _wants_figures(args) else [])
        summary = {"kind": "damaged store", "path": args.path[0], "check": {"ok": False, "problems": problems}}
        figures = tables = []
    _write_outputs(args, summary, figures, tables)
    print(json.dumps(summary, indent=1) if args.json else _text(summary))
    return 1 if summary.get("check", {}).get("problems") else 0


def _text(summary: dict) -> str:
    """The summary as text, with the check's verdict and problems when there was one."""
    from phrvla.inspect import format_summary

    lines = [] if summary["kind"] == "damaged store" else [format_summary(summary)]
    if "check" in summary:
        problems = summary["check"]["problems"]
        if problems:
            lines.append(f"check: {len(problems)} problem{'s' * (len(problems) != 1)}")
        else:
            cov = summary["coverage"]
            lines.append(
                f"check: OK ({cov['episodes_complete']} of {cov['episodes_total']} episodes complete; "
                "only complete episodes are checked)"
            )
        lines += [f"  - {line}" for line in problems]
    return "\n".join(lines)


def _wants_figures(args: argparse.Namespace) -> bool:
    return bool(args.plot or args.html)


def _prepare_outputs(args: argparse.Namespace) -> None:
    """Fails before any work when an output location cannot be written."""
    from pathlib import Path

    from phrvla.paths import enclosing_data
    from phrvla.report import prepare_dir

    for flag, value in (("--plot", args.plot), ("--html", args.html)):
        inside = enclosing_data(Path(value).expanduser(), itself=True) if value else None
        if inside:  # was: written there, where re-recording the dataset or --overwrite of the store deletes it
            raise PhrvlaError(f"{flag} {value} is inside {inside}; choose a path outside it")
    if args.plot:
        prepare_dir(args.plot, what="plots")
    if args.html:
        prepare_dir(Path(args.html).expanduser().parent, what="the HTML page")


def _runs(args: argparse.Namespace) -> Outputs:
    """Summary and figures of training run directories (the page's summary is their text)."""
    from phrvla.inspect import read_metrics, run_labels, summarize_run

    if args.check:
        raise PhrvlaError("--check validates a target store, not a training run")
    labels = run_labels(args.path)
    records = {label: read_metrics(p) for label, p in zip(labels, args.path, strict=True)}
    summary = {
        "kind": "runs",
        "runs": [summarize_run(p, label, records[label]) for label, p in zip(labels, args.path, strict=True)],
    }
    if not _wants_figures(args):
        return summary, [], []
    from phrvla.plots import run_figures

    _prepare_outputs(args)
    return summary, run_figures(records, {r["label"]: r["r2_against"] for r in summary["runs"]}), []


def _target(args: argparse.Namespace) -> Outputs:
    """Summary (with the check's problems), figures and HTML tables of a target store or a dataset."""
    from phrvla.dataset import store_source
    from phrvla.inspect import check_store, open_any, summarize_dataset, summarize_store
    from phrvla.store import TargetStore

    target = open_any(args.path[0], args.root)  # --root: where a repo id's dataset is
    if not isinstance(target, TargetStore):
        if args.check:
            raise PhrvlaError(f"--check validates a target store, and {args.path[0]} is a dataset")
        if _wants_figures(args):
            raise PhrvlaError(
                f"--plot and --html take a target store or run directories, and {args.path[0]} is a dataset"
            )
        return summarize_dataset(target), [], []
    summary = summarize_store(target)
    if not (args.check or _wants_figures(args)):
        return summary, [], []
    _prepare_outputs(args)
    src = store_source(target.attrs["dataset"], args.dataset, args.root)
    try:
        if args.check:
            problems = check_store(target, src, progress=not (args.json or args.no_progress))
            summary["check"] = {"ok": not problems, "problems": problems}
        figures, tables = _figures_after_check(args, target, src, summary) if _wants_figures(args) else ([], [])
    finally:
        src.close()
    return summary, figures, tables


def _figures_after_check(args: argparse.Namespace, store, src, summary: dict) -> tuple[list[Rendered], list[Table]]:
    """The store's figures; when they are refused after `--check` found problems, the refusal joins the problems
    (which it would otherwise replace) and no figure is written."""
    try:
        return _store_figures(args, store, src, summary)
    except PhrvlaError as e:
        problems = summary.get("check", {}).get("problems")
        if not problems:
            raise
        problems.append(f"no figures written: {e}")
        return [], []


def _store_figures(args: argparse.Namespace, store, src, summary: dict) -> tuple[list[Rendered], list[Table]]:
    from phrvla.plots import select_episodes, store_figures
    from phrvla.report import store_tables

    if store.attrs["dataset"]["fingerprint"] != src.fingerprint():
        raise PhrvlaError(
            f"the dataset at {src.root} is not the one the store was computed from (fingerprint differs); "
            "pass --root and --dataset with the store's dataset"
        )
    episodes = select_episodes(store, src, args.episodes)
    figures = store_figures(store, src, summary, episodes=episodes, num_frames=args.frames)
    return figures, store_tables(summary)


def _write_outputs(args: argparse.Namespace, summary: dict, figures: list[Rendered], tables: list[Table]) -> None:
    from phrvla.report import html_page, save_html, save_pngs

    if args.plot:
        paths = save_pngs(figures, args.plot)
        summary["plots"] = [str(p) for p in paths]
        log.info(f"wrote {len(paths)} figure{'s' if len(paths) != 1 else ''} to {args.plot}")
    if args.html:
        title = "phrvla-inspect: " + ", ".join(args.path)
        path = save_html(html_page(title=title, summary=_text(summary), tables=tables, figures=figures), args.html)
        summary["html"] = str(path)
        log.info(f"wrote {path}")


def entry() -> None:
    sys.exit(run_cli("phrvla-inspect", main, None))


if __name__ == "__main__":
    entry()
