"""Writing `phrvla-inspect` outputs: PNG files, and one self-contained HTML page (figures as data URIs)."""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass
from pathlib import Path

from phrvla.errors import PhrvlaError
from phrvla.plots import Rendered


@dataclass(frozen=True)
class Table:
    """A titled table of the HTML page."""

    title: str
    header: tuple[str, ...]
    rows: list[tuple]


def prepare_dir(directory: str | Path, *, what: str) -> Path:
    """Creates `directory` if needed; a `PhrvlaError` when it cannot be created or written."""
    d = Path(directory).expanduser()
    try:
        d.mkdir(parents=True, exist_ok=True)
        probe = d / ".phrvla-write-test"
        probe.touch()
        probe.unlink()
    except OSError as e:
        raise PhrvlaError(f"cannot write {what} to {d} ({e.strerror or e}); choose a writable directory") from e
    return d


def _write(path: Path, data: bytes) -> None:
    try:
        path.write_bytes(data)
    except OSError as e:
        raise PhrvlaError(f"cannot write {path} ({e.strerror or e})") from e


def save_pngs(figures: list[Rendered], directory: str | Path) -> list[Path]:
    """Writes each figure as DIRECTORY/NAME.png; returns the paths."""
    d = prepare_dir(directory, what="plots")
    paths = [d / f"{f.name}.png" for f in figures]
    for f, p in zip(figures, paths, strict=True):
        _write(p, f.png)
    return paths


def store_tables(summary: dict) -> list[Table]:
    """The arrays of a `summarize_store` summary: shape, chunks, bytes and compression per camera."""
    header = ("camera", "array", "shape", "chunks", "MB on disk", "MB raw", "compression")
    rows = [
        (
            cam,
            name,
            tuple(v["shape"]),
            tuple(v["chunks"]),
            f"{v['bytes_on_disk'] / 1e6:.3f}",
            f"{v['bytes_raw'] / 1e6:.3f}",
            f"{v['compression_ratio']}x",
        )
        for cam, group in summary["cameras"].items()
        for name, v in group.items()
    ]
    return [Table("arrays", header, rows)]


_STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; }
pre { background: #f6f6f6; padding: 0.8em; overflow-x: auto; }
table { border-collapse: collapse; margin-bottom: 1.5em; }
td, th { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: left; font-size: 0.9em; }
figure { margin: 0 0 2em 0; }
img { max-width: 100%; border: 1px solid #eee; }
"""


def _table_html(t: Table) -> str:
    """A table as HTML, every cell escaped."""
    cells = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>\n" for row in t.rows)
    head = "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in t.header) + "</tr>\n"
    return f"<h2>{html.escape(t.title)}</h2>\n<table>\n{head}{cells}</table>\n"


def html_page(*, title: str, summary: str, tables: list[Table], figures: list[Rendered]) -> str:
    """One HTML page, readable offline: inline style, the text summary, tables, PNGs as base64 data URIs."""
    figs = "".join(
        f'<figure><img alt="{html.escape(f.name)}" src="data:image/png;base64,{base64.b64encode(f.png).decode()}">'
        f"<figcaption>{html.escape(f.caption)}</figcaption></figure>\n"
        for f in figures
    )
    return (
        f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{html.escape(title)}</title>\n'
        f"<style>{_STYLE}</style>\n</head>\n<body>\n<h1>{html.escape(title)}</h1>\n"
        f"<h2>summary</h2>\n<pre>{html.escape(summary)}</pre>\n"
        + "".join(_table_html(t) for t in tables)
        + f"<h2>figures</h2>\n{figs}</body>\n</html>\n"
    )


def save_html(page: str, path: str | Path) -> Path:
    """Writes the page to PATH (its directory is created if needed)."""
    p = Path(path).expanduser()
    prepare_dir(p.parent, what="the HTML page")
    _write(p, page.encode())
    return p
