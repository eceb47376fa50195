"""Figures of target stores and training runs for `phrvla-inspect --plot/--html` (matplotlib, headless).

Figures are built on `matplotlib.figure.Figure` with the Agg canvas (no pyplot, no display) and
rendered to PNG bytes of a fixed pixel size; `phrvla.report` writes them out. What each figure
shows and what to look for: docs/inspect.md.
"""

from __future__ import annotations

import io
import logging
import textwrap
import warnings
from dataclasses import dataclass

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator

from phrvla.dataset import Episode, LeRobotSource, wrist_like
from phrvla.errors import PhrvlaError
from phrvla.inspect import AGAINST
from phrvla.store import TargetStore

log = logging.getLogger(__name__)

DPI = 100
DELTA_WIDTH, DELTA_TITLE, DELTA_ROW = 900, 60, 220  # pixels: ‖Δ‖-over-time figure, one row per camera
HEAT_CELL_W, HEAT_CELL_H, HEAT_EXTRA_H = 300, 240, 150  # pixels: heat-map grid cell; title + colour bars
OVERVIEW_SIZE = (900, 640)  # pixels: coverage and sizes of a store
TRAINING_SIZE = (1350, 420)  # pixels: L_VLA, L_Align, held-out R² over steps
DEFAULT_NUM_EPISODES = 3  # episodes plotted when --episodes is not given
DEFAULT_NUM_FRAMES = 4  # heat-map rows per episode
QUANTILES = (0.1, 0.9)  # spread across patches drawn as a band
_READ_ROWS = 256  # rows of a patch array read at a time


@dataclass(frozen=True)
class Rendered:
    """A figure rendered to PNG."""

    name: str  # file stem, e.g. "delta_ep000003"
    caption: str  # one line: what the figure shows
    png: bytes


def new_figure(width: int, height: int) -> Figure:
    """A headless figure of exactly `width` x `height` pixels at `DPI`."""
    # half a pixel more: Agg truncates the size in pixels, and (w / DPI) * DPI may come out as w - 1e-12
    return Figure(figsize=((width + 0.5) / DPI, (height + 0.5) / DPI), dpi=DPI, layout="constrained")


def render(fig: Figure, *, name: str, caption: str) -> Rendered:
    """Renders a figure to PNG bytes (its size in pixels is the figure's, no tight cropping)."""
    buf = io.BytesIO()
    with warnings.catch_warnings():  # a task in a script the font lacks (CJK, emoji): boxes, not a warning per glyph
        warnings.filterwarnings("ignore", message=r"Glyph \d+ .* missing from font", category=UserWarning)
        FigureCanvasAgg(fig).print_png(buf)
    return Rendered(name=name, caption=caption, png=buf.getvalue())


def camera_label(key: str) -> str:
    """A camera key without lerobot's "observation.images." prefix."""
    return key.removeprefix("observation.images.")


def camera_order(cameras: list[str]) -> list[str]:
    """Wrist-like cameras first (`wrist_like`: wrist, gripper, hand, eye-in-hand), then the others
    (third-person), each group in store order."""
    return sorted(cameras, key=lambda c: not wrist_like(c))


# -- store figures --------------------------------------------------------------------------------------------------
def patch_delta_norms(store: TargetStore, camera: str, episode: Episode) -> np.ndarray:
    """‖Δ_t‖ of every patch at every valid step of an episode, (T - 1, P) float32.

    Δ_t = s_{t+1} - s_t is `delta_patch[t]`; the episode's last row (always 0) is left out.
    """
    store.array(camera, "delta_patch")  # an unknown camera is refused by name
    stop = episode.last  # rows first..last-1 hold the T - 1 valid deltas
    blocks = []
    for a in range(episode.first, stop, _READ_ROWS):
        d = store.read(camera, "delta_patch", slice(a, min(a + _READ_ROWS, stop)))  # (rows, P, D)
        blocks.append(np.linalg.norm(d.astype(np.float32), axis=-1))  # (rows, P)
    norms = np.concatenate(blocks) if blocks else np.zeros((0, store.attrs["num_patches"]), np.float32)
    return _finite(store, camera, episode, "delta_patch", norms)


def episode_norms(store: TargetStore, episode: Episode) -> dict[str, np.ndarray]:
    """`patch_delta_norms` of every camera, wrist first: read once, drawn by both episode figures."""
    return {cam: patch_delta_norms(store, cam, episode) for cam in camera_order(store.cameras)}


def mean_delta_norms(store: TargetStore, camera: str, episode: Episode) -> np.ndarray:
    """‖Δ_t‖ of the patch-mean latent at every valid step of an episode, (T - 1,) float32."""
    store.array(camera, "delta_mean")  # an unknown camera is refused by name
    d = store.read(camera, "delta_mean", slice(episode.first, episode.last)).astype(np.float32)  # (T - 1, D)
    return _finite(store, camera, episode, "delta_mean", np.linalg.norm(d, axis=-1))


def _finite(store: TargetStore, camera: str, episode: Episode, name: str, norms: np.ndarray) -> np.ndarray:
    """`norms` of `name` rows, refused where not finite: a lost file of a complete episode reads as NaN fill."""
    if not np.isfinite(norms).all():
        raise PhrvlaError(
            f"episode {episode.index}, camera {camera}: {name} holds non-finite values, so it cannot be plotted; "
            f"run phrvla-inspect {store.path} --check to find what is damaged"
        )
    return norms


def task_title(episode: Episode, width: int = 110) -> str:
    """ "episode E: its task text", shortened to `width` characters."""
    task = "; ".join(episode.tasks) or "(no task text)"
    return textwrap.shorten(f"episode {episode.index}: {task}", width=width, placeholder=" ...")


def delta_figure(store: TargetStore, episode: Episode, norms: dict[str, np.ndarray]) -> Figure:
    """‖Δ‖ over an episode's steps, one panel per camera: patch mean, quantile band, max, and ‖Δ mean‖.

    `norms` is `episode_norms(store, episode)`.
    """
    fig = new_figure(DELTA_WIDTH, DELTA_TITLE + DELTA_ROW * len(norms))
    axes = fig.subplots(len(norms), 1, sharex=True, squeeze=False)[:, 0]
    fig.suptitle(task_title(episode))
    for ax, (cam, n) in zip(axes, norms.items(), strict=True):
        t = np.arange(len(n))  # n: (T - 1, P)
        lo, hi = np.quantile(n, QUANTILES, axis=1) if len(n) else (t, t)
        ax.fill_between(t, lo, hi, alpha=0.3, label=f"patches {QUANTILES[0]:.0%}-{QUANTILES[1]:.0%}")
        ax.plot(t, n.mean(axis=1), label="patch mean")
        ax.plot(t, n.max(axis=1, initial=0), ":", lw=1, label="patch max")
        ax.plot(t, mean_delta_norms(store, cam, episode), "--", lw=1, label="‖Δ mean latent‖")
        ax.set_ylabel(f"{camera_label(cam)}\n‖Δ_t‖")
        ax.grid(alpha=0.3)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside lower center", fontsize="small", ncols=4)
    axes[-1].set_xlabel("step t in episode (Δ_t = s_{t+1} - s_t)")
    return fig


def grid_extent(encoder: dict, height: int, width: int) -> tuple[float, float, float, float]:
    """(left, right, bottom, top) pixels of a frame that the encoder's patch grid covers.

    SigLIP resizes the whole frame to its square input, so the grid spans the frame. V-JEPA 2's
    processor resizes the short side to crop * 256/224 and centre-crops `crop`, so the grid spans a
    centred square of side min(H, W) * 224/256.
    """
    if encoder["name"] != "vjepa2":
        return 0.0, float(width), float(height), 0.0
    crop = encoder["image_size"][0]
    side = min(height, width) * crop / int(crop * 256 / 224)
    x0, y0 = (width - side) / 2, (height - side) / 2
    return x0, x0 + side, y0 + side, y0


def heatmap_steps(num_steps: int, num_frames: int) -> list[int]:
    """Up to `num_frames` steps spread evenly over `num_steps` valid deltas."""
    return sorted({int(round(x)) for x in np.linspace(0, num_steps - 1, num_frames)}) if num_steps else []


def heatmap_figure(
    store: TargetStore, src: LeRobotSource, episode: Episode, norms: dict[str, np.ndarray], *, num_frames: int
) -> Figure | None:
    """Frames of an episode (rows) per camera (columns, wrist first) under their per-patch ‖Δ_t‖.

    `norms` is `episode_norms(store, episode)`. The heat map is on the encoder's patch grid (store
    attrs); each camera column shares one colour scale, and its brightest patch per frame is
    outlined. Frames are decoded by `LeRobotSource.decode`, as precompute does. None when the
    episode has a single frame.
    """
    enc = store.attrs["encoder"]
    rows, cols = enc["patch_grid"]
    cameras = list(norms)
    steps = heatmap_steps(episode.length - 1, num_frames)
    if not steps:
        return None
    fig = new_figure(HEAT_CELL_W * len(cameras), HEAT_CELL_H * len(steps) + HEAT_EXTRA_H)
    axes = fig.subplots(len(steps), len(cameras), squeeze=False)
    fig.suptitle(task_title(episode, width=40 * len(cameras)))
    for j, cam in enumerate(cameras):
        vmax = float(norms[cam][steps].max()) or 1.0
        for i, t in enumerate(steps):
            ax = axes[i, j]
            frame = src.decode(episode, cam, t, t + 1)[0].permute(1, 2, 0).numpy()  # (H, W, 3) uint8
            h, w = frame.shape[:2]
            heat = norms[cam][t].reshape(rows, cols)  # (rows, cols), row-major grid order
            left, right, bottom, top = extent = grid_extent(enc, h, w)
            ax.imshow(frame, extent=(0, w, h, 0))  # pixel x spans [x, x + 1], as the patch grid does
            alpha = 0.15 + 0.6 * heat / vmax  # (rows, cols): the frame shows through where little changes
            im = ax.imshow(heat, extent=extent, cmap="inferno", alpha=alpha, vmin=0, vmax=vmax, interpolation="nearest")
            r, c = np.unravel_index(int(heat.argmax()), heat.shape)
            cw, ch = (right - left) / cols, (bottom - top) / rows
            ax.add_patch(Rectangle((left + c * cw, top + r * ch), cw, ch, fill=False, ec="cyan", lw=1.5))
            ax.set(xlim=(0, w), ylim=(h, 0), xticks=[], yticks=[])
            if i == 0:
                ax.set_title(camera_label(cam))
            if j == 0:
                ax.set_ylabel(f"t = {t}")
        fig.colorbar(im, ax=axes[:, j], location="bottom", shrink=0.8, label="‖Δ_t‖ per patch")
    return fig


def overview_figure(summary: dict, complete: np.ndarray) -> Figure:
    """Coverage (complete episodes, per camera) and bytes on disk vs raw per array, from `summarize_store`."""
    cameras = camera_order(list(summary["cameras"]))
    fig = new_figure(*OVERVIEW_SIZE)
    top, bottom = fig.subplots(2, 1, height_ratios=(1, 3))
    cov = summary["coverage"]
    strip = np.tile(complete.astype(float), (len(cameras), 1))  # (C, E): every camera's rows of an episode
    top.imshow(strip, aspect="auto", cmap="RdYlGn", vmin=0, vmax=1, interpolation="nearest")
    top.set_yticks(range(len(cameras)), [camera_label(c) for c in cameras])
    top.set_xlabel("episode (position in the store)")
    top.xaxis.set_major_locator(MaxNLocator(integer=True))
    top.set_title(
        f"coverage: {cov['episodes_complete']}/{cov['episodes_total']} episodes complete (green), "
        f"{cov['frames_filled']}/{cov['frames_total']} frames, every camera"
    )
    labels = [f"{camera_label(c)}/{name}" for c in cameras for name in summary["cameras"][c]]
    arrays = [v for c in cameras for v in summary["cameras"][c].values()]
    y = np.arange(len(arrays))
    disk = np.array([v["bytes_on_disk"] for v in arrays]) / 1e6
    raw = np.array([v["bytes_raw"] for v in arrays]) / 1e6
    bottom.barh(y - 0.2, raw, height=0.4, label="raw (filled rows)")
    bottom.barh(y + 0.2, disk, height=0.4, label="on disk")
    for yi, d, v in zip(y, disk, arrays, strict=True):
        bottom.annotate(f" {v['compression_ratio']}x", (d, yi + 0.2), va="center", fontsize="small")
    bottom.set_yticks(y, labels)
    bottom.invert_yaxis()
    bottom.set_xlabel("MB")
    bottom.legend(loc="lower right")
    bottom.set_title(
        f"sizes: targets {summary['bytes_targets_on_disk'] / 1e6:.2f} MB on disk, "
        f"{summary['bytes_raw'] / 1e6:.2f} MB raw, compression {summary['compression_ratio']}x ({summary['dtype']})"
    )
    return fig


def select_episodes(store: TargetStore, src: LeRobotSource, spec: str | None) -> list[Episode]:
    """Episodes to plot: those named by `spec` (all must be complete), else the first few complete ones."""
    complete = {e.index for e, ok in zip(store.episodes(), store.complete(), strict=True) if ok}
    if spec is None:
        return [e for e in src.episodes if e.index in complete][:DEFAULT_NUM_EPISODES]
    chosen = src.select_episodes(spec)
    missing = [e.index for e in chosen if e.index not in complete]
    if missing:
        raise PhrvlaError(f"--episodes names episodes {missing[:5]} that are not complete in the store")
    return chosen


def store_figures(
    store: TargetStore, src: LeRobotSource, summary: dict, *, episodes: list[Episode], num_frames: int
) -> list[Rendered]:
    """The overview, then per episode its ‖Δ‖-over-time figure and its heat-map grid."""
    out = [
        render(
            overview_figure(summary, store.complete()),
            name="store_overview",
            caption="coverage and sizes of the store",
        )
    ]
    for ep in episodes:
        if ep.length < 2:
            log.warning("episode %d has a single frame, so no Δ: no figures of it", ep.index)
            continue
        norms = episode_norms(store, ep)
        out.append(
            render(
                delta_figure(store, ep, norms),
                name=f"delta_ep{ep.index:06d}",
                caption=f"episode {ep.index}: ‖Δ‖ over time per camera",
            )
        )
        fig = heatmap_figure(store, src, ep, norms, num_frames=num_frames)
        if fig is not None:
            out.append(
                render(fig, name=f"heatmap_ep{ep.index:06d}", caption=f"episode {ep.index}: per-patch ‖Δ‖ over frames")
            )
    return out


# -- training figures -----------------------------------------------------------------------------------------------
TRAINING_PANELS = (("loss_vla", "L_VLA"), ("loss_align", "L_Align"), ("heldout_r2", "held-out R²"))
_MISSING = {"loss_align": "λ = 0: no future head", "heldout_r2": "no held-out R²"}  # legend note of an empty line


def series(records: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of a metric where it is logged and finite."""
    pts = [(r["step"], r[key]) for r in records if isinstance(r.get(key), int | float) and np.isfinite(r[key])]
    steps, values = zip(*pts, strict=True) if pts else ((), ())
    return np.array(steps, dtype=float), np.array(values, dtype=float)


def training_figure(runs: dict[str, list[dict]], against: dict[str, str | None] | None = None) -> Figure:
    """L_VLA, L_Align and held-out R² over steps, one line per run (label: its directory name).

    A run whose L_Align is 0 throughout (λ = 0: no future head), or that logs no R², is left out of
    that panel and says so in the legend. `against`: label -> the trivial predictor its R² is
    measured against ("zero" or "mean", `summarize_run`'s `r2_against`), named in the R² legend.
    Loss axes are logarithmic when the values are positive and span more than a decade.
    """
    against = against or {}
    fig = new_figure(*TRAINING_SIZE)
    axes = fig.subplots(1, len(TRAINING_PANELS))
    colors = {label: f"C{i}" for i, label in enumerate(runs)}
    for ax, (key, title) in zip(axes, TRAINING_PANELS, strict=True):
        plotted = []
        for label, records in runs.items():
            x, y = series(records, key)
            if key in _MISSING and not np.any(y):
                ax.plot([], [], color=colors[label], label=f"{label} ({_MISSING[key]})")
                continue
            shown = f"{label} ({AGAINST[against[label]]})" if key == "heldout_r2" and against.get(label) else label
            ax.plot(x, y, color=colors[label], marker="o" if len(x) < 30 else None, ms=3, label=shown)
            plotted.append(y)
        values = np.concatenate(plotted) if plotted else np.zeros(0)
        if key.startswith("loss") and len(values) and values.min() > 0 and values.max() > 10 * values.min():
            ax.set_yscale("log")
        if key == "heldout_r2":
            ax.axhline(0, color="grey", lw=0.8, ls="--")  # the trivial predictor
        ax.set(title=title, xlabel="step")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
    return fig


def run_figures(runs: dict[str, list[dict]], against: dict[str, str | None] | None = None) -> list[Rendered]:
    """The training-curves figure of runs (label -> `read_metrics` records; `against`: `training_figure`'s)."""
    figure = training_figure(runs, against)
    return [render(figure, name="training_curves", caption=f"training curves: {', '.join(runs)}")]
