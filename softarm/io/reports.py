"""Figures, tables and the HTML report of tracking studies, laid out like the paper's.

- `tracking_figure(runs)`: Figs. 6–10: (a–c) l1, l2, l3 tracking, (d) XY, (e) XYZ; AP red, PDFL
  blue, desired black.
- `boxplot_figure(results)`: Fig. 11: per-sample L2 errors in actuator and task space with the
  paper's data IDs (AP-F-1, PDFL-F-1, …, AP-L5-3); unstable runs are marked, not hidden.
- `study_table(results)`: Table II next to the simulated statistics (`table.md`, `table.csv`).
- `write_study(results, out_dir)`: all of the above plus one self-contained HTML report.

Figures use `matplotlib.figure.Figure` directly (no pyplot global state), so they render in
worker processes and headless CI alike. Their layout is fixed (no constrained layout: it
re-measures every text on each draw) and long traces are decimated to what the figure can show
(`minmax_indices`, which keeps every bin's extremes, so peaks stay visible).
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from softarm._forking import fresh_fonts_after_fork, on_fork
from softarm._version import __version__
from softarm.experiments.metrics import error_series, saturated_text

__all__ = ["tracking_figure", "boxplot_figure", "study_table", "study_rows", "write_study",
           "orderings", "COLORS", "minmax_indices", "FIGURE_DPI", "PLOT_BINS"]

COLORS = {"AP": "tab:red", "PDFL": "tab:blue"}

#: resolution [dots per inch] the PNG figures are saved at
FIGURE_DPI = 110
#: bins of `minmax_indices` per trace: more than the pixel columns of a trace's axes even at
#: 150 dpi (a time axes of the 13 in tracking figure is < 4.3 in = 650 px wide at 150 dpi), so
#: each pixel column still gets its samples' extremes and the drawn envelope is unchanged
PLOT_BINS = 1000


#: titles at a fixed height above their axes: no axes has ticks on top, and an automatic title
#: position measures every tick label of the axes on each draw
_TITLE_Y = 1.0


def minmax_indices(values: np.ndarray, bins: int = PLOT_BINS) -> np.ndarray:
    """Sample indices that keep the shape of long traces: each bin's minimum and maximum.

    The samples are split into ``bins`` runs of consecutive samples; from each run the
    indices of the minimum and maximum of every column are kept (with the first and last
    sample), in time order. A line through the kept samples has the same extremes per bin as
    the full trace, so peaks and spikes stay visible however narrow they are.

    Parameters
    ----------
    values : array_like, shape (N,) or (N, k)
        The trace(s) (k columns decimated together, e.g. X and Y of a path). NaN is ignored
        within a bin (an all-NaN bin keeps its first sample).
    bins : int
        Number of bins (>= 1). With N <= 2 * bins * k all indices are returned.

    Returns
    -------
    numpy.ndarray of int, shape (M,)
        Sorted, unique indices, M <= 2 * bins * k + 2.
    """
    v = np.asarray(values, dtype=float)
    v = v[:, None] if v.ndim == 1 else v
    n, k = v.shape
    bins = max(int(bins), 1)
    if n <= 2 * bins * k:
        return np.arange(n)
    size = -(-n // bins)                       # samples per bin (the last one may be short)
    pad = size * bins - n
    stacked = np.concatenate([v, np.full((pad, k), np.nan)]) if pad else v
    blocks = stacked.reshape(bins, size, k)
    nan = np.isnan(blocks)
    if nan.any():
        filled = ~nan.all(axis=1)              # (bins, k)
        lo = np.where(filled, np.where(nan, np.inf, blocks).argmin(axis=1), 0)
        hi = np.where(filled, np.where(nan, -np.inf, blocks).argmax(axis=1), 0)
    else:
        lo, hi = blocks.argmin(axis=1), blocks.argmax(axis=1)
    # each bin's 2k indices, sorted within the bin: the bins are in time order, so the whole
    # list is sorted, and repeats are neighbours (no hashing, no global sort)
    idx = np.sort(np.concatenate([lo, hi], axis=1), axis=1) + (np.arange(bins) * size)[:, None]
    idx = idx.ravel()
    idx = idx[np.concatenate([[True], idx[1:] != idx[:-1]]) & (idx < n)]
    head = [0] if idx[0] != 0 else []
    tail = [n - 1] if idx[-1] != n - 1 else []
    return np.concatenate([head, idx, tail]).astype(np.intp)


def _color(run) -> str:
    return COLORS.get(run.meta.get("controller", {}).get("name", ""), "tab:green")


def _name(run) -> str:
    return run.meta.get("controller", {}).get("name", run.label)


def tracking_figure(runs: Sequence, title: str | None = None) -> Figure:
    """The paper's tracking figure for one scenario: runs share the reference.

    Parameters
    ----------
    runs : sequence of TrackingResult
        Typically (AP, PDFL) of the same scenario; the reference of the first run that has
        one is drawn. A run without the reference signals (a rig run whose policy wrapper
        did not log ``q_ref``) draws its measured traces alone.
    """
    fig = _tracking_layout(title)
    _tracking_data(fig.axes, runs)
    return fig


def _tracking_layout(title: str | None = None) -> Figure:
    """The tracking figure without data: its five axes, labels, titles and grids."""
    # a fixed layout (constrained layout measures every text again on each draw)
    fig = Figure(figsize=(13, 7.5))
    gs = fig.add_gridspec(2, 6, left=0.045, right=0.99, bottom=0.065, top=0.9 if title else 0.96,
                          wspace=0.75, hspace=0.3)
    axes = [fig.add_subplot(gs[0, 2 * i:2 * i + 2]) for i in range(3)]
    for i, ax in enumerate(axes):
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"$l_{i + 1}$ [mm]")
        ax.set_title(f"({'abc'[i]}) $l_{i + 1}$ tracking", y=_TITLE_Y)
        ax.grid(alpha=0.3)
    ax = fig.add_subplot(gs[1, 0:3])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_title("(d) position tracking in XY plane\n(seen from below: +z, down along gravity, "
                 "points at you)", fontsize=10, y=_TITLE_Y)
    ax.grid(alpha=0.3)
    ax = fig.add_subplot(gs[1, 3:6], projection="3d")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_zlabel("Z [mm], +z down (gravity)")
    ax.set_box_aspect((1, 1, 0.6))
    ax.set_title("(e) position tracking in XYZ", y=_TITLE_Y)
    if title:
        fig.suptitle(title)
    return fig


def _tracking_data(axes, runs: Sequence) -> None:
    """Draw the runs into the axes of `_tracking_layout` (empty of lines) and scale them."""
    # the first run's reference, else the first one that has each (a rig run whose policy
    # wrapper logged no reference has none: its measured traces are drawn without it)
    q_run = next((r for r in runs if "q_ref" in r), None)
    p_run = next((r for r in runs if "p_ref" in r), None)
    # decimated by min/max per bin: the figure cannot show more, and the peaks stay
    for i, ax in enumerate(axes[:3]):
        if q_run is not None:
            q_ref = q_run["q_ref"]
            ri = minmax_indices(q_ref[:, i])
            ax.plot(q_run.t[ri], q_ref[ri, i] * 1e3, color="black", lw=1.6, ls="--",
                    label="desired")
        for run in runs:
            ri = minmax_indices(run.q_meas[:, i])
            ax.plot(run.t[ri], run.q_meas[ri, i] * 1e3, color=_color(run), lw=1.0,
                    label=_name(run) + ("" if run.stable else " (unstable)"))
        ax.relim()
        ax.autoscale_view()
    axes[0].legend(loc="best", fontsize=8)
    ax = axes[3]
    ref_p = None
    if p_run is not None:
        ref_p = p_run["p_ref"][minmax_indices(p_run["p_ref"])] * 1e3
    tips = [run.tip_meas[minmax_indices(run.tip_meas)] * 1e3 for run in runs]
    if ref_p is not None:
        ax.plot(ref_p[:, 0], ref_p[:, 1], color="black", ls="--", lw=1.6, label="desired")
    for run, tip in zip(runs, tips):
        ax.plot(tip[:, 0], tip[:, 1], color=_color(run), lw=0.9, label=_name(run))
    ax.relim()
    ax.autoscale_view()
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax = axes[4]
    # an axes without data rescales to the first line it gets (Axes3D.auto_scale_xyz)
    if ref_p is not None:
        ax.plot(ref_p[:, 0], ref_p[:, 1], ref_p[:, 2], color="black", ls="--", lw=1.6)
    for run, tip in zip(runs, tips):
        ax.plot(tip[:, 0], tip[:, 1], tip[:, 2], color=_color(run), lw=0.9)
    if not ax.zaxis_inverted():
        ax.invert_zaxis()   # the arm hangs: z points down


#: this process's tracking figure, reused from one scenario to the next (`_tracking_again`)
_TRACKING_FIGURE: list = []


def _forget_figures() -> None:
    """In a forked child: no figure or renderer drawn by the parent (see `softarm._forking`)."""
    global _CANVAS
    _TRACKING_FIGURE.clear()
    _CANVAS = None


on_fork(_forget_figures)


def _tracking_again(runs: Sequence) -> Figure:
    """`tracking_figure(runs)` drawn into this process's previous tracking figure.

    The axes keep their tick objects and text layouts from one scenario to the next (a
    third of a figure's CPU time is making them); the lines and legends are replaced and
    the axes rescaled, which draws the pixels a new figure would (tested). Only for
    figures saved at once (the study's): the next call takes the figure back.
    """
    if not _TRACKING_FIGURE:
        _TRACKING_FIGURE.append(_tracking_layout())
    fig = _TRACKING_FIGURE[0]
    for ax in fig.axes:
        for line in list(ax.lines):
            line.remove()
        if ax.get_legend() is not None:
            ax.get_legend().remove()
    _tracking_data(fig.axes, runs)
    return fig


def _metrics_of(results: Sequence, metrics: Sequence | None) -> list:
    """Each run's `TrackingResult.metrics()`, computed here unless the caller has them."""
    if metrics is None:
        return [r.metrics() for r in results]
    if len(metrics) != len(results):
        raise ValueError(f"metrics has {len(metrics)} entries for {len(results)} results")
    return list(metrics)


def boxplot_figure(results: Sequence, transient: float | None = None,
                   metrics: Sequence | None = None) -> Figure:
    """Fig. 11: boxplots of the per-sample L2 error, actuator space and task space [mm].

    `metrics` (optional) are the runs' `TrackingResult.metrics()`, if already computed. A
    run without an error series (no reference logged: `error_series` leaves it out) gets an
    empty box, marked "no reference".
    """
    fig = Figure(figsize=(13, 7))
    fig.subplots_adjust(left=0.06, right=0.99, top=0.93, bottom=0.14, hspace=0.5)
    axes = [fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)]
    labels = [r.label for r in results]
    if transient is None:
        starts = [m["transient_s"] for m in _metrics_of(results, metrics)]
    else:
        starts = [transient] * len(results)
    series = [error_series(r) for r in results]
    for ax, key, name in ((axes[0], "actuator", "actuator space"), (axes[1], "task", "task space")):
        data, colors = [], []
        for r, tr, es in zip(results, starts, series):
            e = es.get(key)
            e = e[r.t >= tr] * 1e3 if e is not None else np.zeros(0)
            data.append(e if e.size else np.array([np.nan]))
            colors.append(_color(r))
        bp = ax.boxplot(data, tick_labels=labels, showfliers=False, patch_artist=True)
        for patch, c in zip(bp["boxes"], colors):
            patch.set_facecolor(c)
            patch.set_alpha(0.35)
        for i, (r, es) in enumerate(zip(results, series)):
            note = "no reference" if key not in es else "" if r.stable else "unstable"
            if note:
                ax.annotate(note, (i + 1, 0.95), xycoords=("data", "axes fraction"),
                            ha="center", va="top", color="black", fontsize=8, rotation=90)
        ax.set_ylabel(f"L2 error, {name} [mm]")
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="x", labelrotation=45)
    axes[1].set_xlabel("[Control Type]-[Free (F) or Loaded (L)][m*100 g payload]-[speed, rad/s]")
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    names = list(dict.fromkeys(_name(r) for r in results))
    handles = [Patch(facecolor=COLORS.get(n, "tab:green"), alpha=0.35, edgecolor="black",
                     label=n) for n in names]
    handles += [Line2D([], [], color="tab:orange", label="median"),
                Patch(facecolor="white", edgecolor="black",
                      label="box: quartiles; whiskers: 1.5 IQR (outliers not drawn)")]
    axes[0].legend(handles=handles, loc="lower left", bbox_to_anchor=(0.0, 1.0), fontsize=8,
                   ncol=len(handles), frameon=False)
    return fig


_TABLE_COLUMNS = ["label", "controller", "omega", "payload_kg", "loose", "mean_task_mm",
                  "std_task_mm", "rms_task_mm", "max_task_mm", "mean_actuator_mm",
                  "mean_task_true_mm", "stable", "saturated_ticks", "paper_mean_task_mm",
                  "paper_stable", "status"]


def study_table(results: Sequence, metrics: Sequence | None = None):
    """One row per run: the simulated statistics next to the paper's Table II (pandas).

    ``paper_mean_task_mm`` is the paper's error [mm] (empty where it is not a number) and
    ``paper_stable`` says ``yes`` / ``no`` (``no``: the paper reports the run "unstable"; empty:
    the run is not one of the paper's). The study's own ``mean_task_mm`` / ``stable`` follow
    the observed-table format `softarm.experiments.calibration` reads. The rows are
    `study_rows`'s; `write_study` writes them without pandas.
    """
    import pandas as pd

    return pd.DataFrame(study_rows(results, metrics), columns=_TABLE_COLUMNS)


def study_rows(results: Sequence, metrics: Sequence | None = None) -> list[dict]:
    """The rows of `study_table` as dicts (keys: its columns, in order), without pandas.

    Values are as the metrics give them (a count the run did not log is None); the
    DataFrame of `study_table` holds the same rows, with pandas' types (None as NaN in a
    numeric column).
    """
    from softarm.experiments.table2 import PAPER_TABLE_II

    rows = []
    for r, m in zip(results, _metrics_of(results, metrics)):
        pay = r.meta.get("payload", {})
        rows.append({
            "label": r.label, "controller": _name(r),
            "omega": r.meta.get("path", {}).get("omega", float("nan")),
            "payload_kg": pay.get("mass", 0.0) if pay.get("mode") != "none" else 0.0,
            "loose": pay.get("mode") == "loose",
            **{k: m[k] for k in ("mean_task_mm", "std_task_mm", "rms_task_mm", "max_task_mm",
                                 "mean_actuator_mm", "mean_task_true_mm", "stable",
                                 "saturated_ticks")},
            # the paper's cell: its error (empty where the paper's run went unstable, as in
            # softarm/data/table2.csv) and its own stable flag (yes / no; empty: not a paper run)
            "paper_mean_task_mm": PAPER_TABLE_II.get(r.label),
            "paper_stable": ("" if r.label not in PAPER_TABLE_II
                             else "no" if PAPER_TABLE_II[r.label] is None else "yes"),
            "status": r.message,
        })
    return rows


def _csv_cell(v) -> str:
    """A table.csv cell: blank for a missing value (None, NaN), a float's shortest round-trip
    repr, anything else its text (True/False, counts, labels)."""
    if v is None or (isinstance(v, (float, np.floating)) and v != v):
        return ""
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return str(v)


def _csv_text(rows: Sequence[Mapping], columns: Sequence[str]) -> str:
    """The rows as CSV text (a header of `columns`, cells by `_csv_cell`, quoted where the
    standard csv module needs to): what ``pandas.read_csv`` reads back as `study_table`."""
    import csv

    buf = io.StringIO(newline="")
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    writer.writerows([_csv_cell(row[c]) for c in columns] for row in rows)
    return buf.getvalue()


def _paper_text(label: str) -> str:
    """The paper's Table II entry for a data ID: a number, 'unstable', or '' (not in the paper)."""
    from softarm.experiments.table2 import PAPER_TABLE_II

    if label not in PAPER_TABLE_II:
        return ""
    value = PAPER_TABLE_II[label]
    return "unstable" if value is None else f"{value:.2f}"


def _saturated_cell(v) -> str:
    """A table's saturated-ticks cell: the count, or "n/a (not logged)" for a run without the
    signal (None, or NaN once pandas has put it in a numeric column)."""
    missing = v is None or (isinstance(v, float) and v != v)
    return saturated_text(None if missing else int(v))


def _markdown(rows: Sequence[Mapping]) -> str:
    """table.md's table of `study_rows`."""
    cols = ["label", "mean_task_mm", "paper_mean_task_mm", "std_task_mm", "rms_task_mm",
            "max_task_mm", "mean_actuator_mm", "saturated_ticks", "stable"]
    head = ("| data ID | mean task [mm] | paper Table II [mm] | std [mm] | RMS [mm] | max [mm] | "
            "mean actuator [mm] | saturated ticks | stable |")
    lines = [head, "|" + "---|" * len(cols)]
    for row in rows:
        ptxt = _paper_text(row["label"])
        vals = [row["label"], f"{row['mean_task_mm']:.2f}", ptxt, f"{row['std_task_mm']:.2f}",
                f"{row['rms_task_mm']:.2f}", f"{row['max_task_mm']:.2f}",
                f"{row['mean_actuator_mm']:.2f}", _saturated_cell(row["saturated_ticks"]),
                "yes" if row["stable"] else "**no**"]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def orderings(results: Sequence, metrics: Sequence | None = None) -> list[tuple[str, bool, str]]:
    """The paper's qualitative findings, checked on the results: (claim, holds, evidence)."""
    by = {r.label: m for r, m in zip(results, _metrics_of(results, metrics))}

    def mean(label):
        m = by.get(label)
        return m["mean_task_mm"] if m and m["stable"] else float("inf")

    out = []
    # only the findings these runs can check (a single `track` run compares nothing)
    pairs = [(a, a.replace("AP-", "PDFL-")) for a in by if a.startswith("AP-")]
    ok = [mean(a) < mean(p) for a, p in pairs if p in by]
    ev = ", ".join(f"{a}: {mean(a):.2f} vs {mean(p):.2f}" for a, p in pairs if p in by)
    if ok:
        out.append(("AP better than PDFL in every scenario", all(ok), ev))
    for ctrl in ("AP", "PDFL"):
        grows = []
        ev = []
        for pay in ("F", "L2", "L5"):
            a, b = f"{ctrl}-{pay}-1", f"{ctrl}-{pay}-3"
            if a in by and b in by:
                grows.append(mean(b) > mean(a))
                ev.append(f"{pay}: {mean(a):.2f} -> {mean(b):.2f}")
        if grows:
            out.append((f"{ctrl} error grows with speed (1 -> 3 rad/s)", all(grows), ", ".join(ev)))
    stable_ap = [r.stable for r in results if r.label.startswith("AP-")]
    if len(stable_ap) > 1:
        out.append(("AP stable in every scenario", all(stable_ap),
                    ", ".join(r.label for r in results
                              if r.label.startswith("AP-") and not r.stable) or "all stable"))
    if "AP-F-1" in by and "AP-L5-1" in by:
        f, l5 = mean("AP-F-1"), mean("AP-L5-1")
        out.append(("AP robust to payload (L5 within 2x of free, as the paper's 8.51 vs 6.81)",
                    l5 < 2 * f, f"AP-F-1 {f:.2f}, AP-L2-1 {mean('AP-L2-1'):.2f}, AP-L5-1 {l5:.2f}"))
    if "PDFL-L5-3" in by:
        r = next(r for r in results if r.label == "PDFL-L5-3")
        out.append(("PDFL-L5-3 goes unstable (as on the paper's rig)", not r.stable, r.message))
    return out


#: zlib level of the PNG figures: 3 encodes in half the time of the default 6, for files
#: 1 % larger (a 1430 x 825 tracking figure: 33 vs 60 ms, measured)
PNG_COMPRESS_LEVEL = 3


_CANVAS = None


def _shared_renderer_canvas():
    """An Agg canvas class that draws with one renderer per (size, dpi) in this process.

    matplotlib keys its text-metrics and mathtext-parse caches on the renderer, and a new
    canvas makes a new renderer: with one renderer per figure size every tick label, title
    and ``$l_1$`` of the study's figures is laid out once per process instead of once per
    figure. ``draw`` clears the renderer's buffer first, so the pixels are those of a fresh
    renderer (tested against ``savefig``).
    """
    global _CANVAS
    if _CANVAS is None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg, RendererAgg

        renderers: dict = {}

        class SharedRendererCanvas(FigureCanvasAgg):
            def get_renderer(self):
                w, h = self.get_width_height(physical=True)
                key = (w, h, self.figure.dpi)
                if key not in renderers:
                    if len(renderers) >= 4:          # a few sizes at most: keep memory bounded
                        renderers.pop(next(iter(renderers)))
                    renderers[key] = RendererAgg(w, h, self.figure.dpi)
                self.renderer = renderers[key]
                return self.renderer

        _CANVAS = SharedRendererCanvas
    return _CANVAS


def png_bytes(fig: Figure, dpi: float = FIGURE_DPI, *, palette: bool = False) -> bytes:
    """The figure as PNG bytes: what ``fig.savefig(..., format="png", dpi=dpi)`` draws.

    Written as RGB when every pixel is opaque (the figures here have an opaque background;
    the alpha channel then carries nothing), at `PNG_COMPRESS_LEVEL`: the encoding is a
    fifth of a figure's CPU time with matplotlib's RGBA at level 6.

    With `palette` (and an opaque figure) the image is stored with a 256-colour palette
    (`_palette_image`): a third of the bytes, encoded faster than RGB, the colours within
    a few levels of the rendered ones (only anti-aliased edge pixels differ at all).
    """
    from matplotlib import __version__ as mpl_version
    from PIL import Image, PngImagePlugin

    old = fig.dpi
    try:
        fig.dpi = dpi
        canvas = _shared_renderer_canvas()(fig)
        canvas.draw()
        rgba = np.asarray(canvas.buffer_rgba())
        img = Image.fromarray(rgba)
        if rgba[..., 3].min() == 255:
            img = img.convert("RGB")
            if palette:
                img = _palette_image(img)
    finally:
        fig.dpi = old
    info = PngImagePlugin.PngInfo()
    info.add_text("Software", f"Matplotlib version{mpl_version}, https://matplotlib.org/")
    buf = io.BytesIO()
    img.save(buf, format="png", compress_level=PNG_COMPRESS_LEVEL, pnginfo=info,
             dpi=(dpi, dpi))
    return buf.getvalue()


def _palette_image(img):
    """An RGB image as a 256-colour palette image (Pillow's fast octree, no dithering).

    A figure's few flat colours and the commonest anti-aliasing shades get entries of their
    own; the octree averages each bucket, so the entries next to pure white and black (the
    background, text and axes) are set back to exactly those. Measured on `softarm paper`'s
    tracking figures: 85 % of the pixels exact, the mean error 0.7 and the largest 36 of 255
    levels (a few anti-aliased edge pixels), at a third of the RGB file's size.
    """
    from PIL import Image

    q = img.quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
    pal = np.asarray(q.getpalette(), np.int16).reshape(-1, 3)
    for ref in (255, 0):
        pal[np.abs(pal - ref).max(axis=1) <= 3] = ref
    q.putpalette(pal.astype(np.uint8).ravel().tolist())
    return q


def write_png(fig: Figure, path) -> bytes:
    """Write the figure to `path` as the study's figures are stored: a 256-colour PNG at
    `FIGURE_DPI` (`png_bytes` with ``palette=True``, a third of matplotlib's RGBA bytes).
    Returns the bytes written."""
    data = png_bytes(fig, palette=True)
    Path(path).write_bytes(data)
    return data


def _png(fig: Figure, path: Path) -> str:
    return base64.b64encode(write_png(fig, path)).decode("ascii")


def _scenario_groups(results):
    groups: dict[str, list] = {}
    for r in results:
        key = r.label.split("-", 1)[1]
        groups.setdefault(key, []).append(r)
    return groups


def _save_run(args):
    r, d, *fmt = args
    # a result's own default format unless one is asked for (a rig run's log is its own CSV)
    fmt, precision = (list(fmt) + [None, None])[:2]
    if fmt is not None:
        r.save(d, log_format=fmt, **({} if precision is None else {"log_precision": precision}))
    else:
        r.save(d)
    return r.label


def _scenario_title(runs) -> str:
    omega = runs[0].meta.get("path", {}).get("omega", 0)
    pay = runs[0].meta.get("payload", {})
    if pay.get("mode", "none") == "none" or not pay.get("mass"):
        what = "no load"
    else:
        how = "loosely attached" if pay.get("mode") == "loose" else "rigid"
        what = f"{pay.get('mass', 0) * 1e3:.0f} g {how} payload"
    return f"Trajectory tracking, ω = {omega:g} rad/s, {what}"


def _scenario_png(args):
    # the title goes in the report's heading, not into the image (no duplicated titles)
    key, runs, out = args
    path = Path(out) / f"fig-{key}.png"
    return key, _scenario_title(runs), _png(_tracking_again(runs), path)


def _boxplot_png(args):
    results, out, *metrics = args
    return _png(boxplot_figure(results, metrics=metrics[0] if metrics else None),
                Path(out) / "boxplot.png")


def write_study(results: Sequence, out_dir, *, settings: dict | None = None,
                jobs: int = 1, save_runs: bool = True, log_format: str | None = None,
                log_precision: str | None = None, figures: Sequence | None = None,
                viewer_groups: Mapping | None = None, metrics: Sequence | None = None) -> dict:
    """Write figures, table and report for a study; returns the paths written.

    Files: ``fig-<scenario>.png`` per scenario (AP red, PDFL blue, desired black),
    ``boxplot.png``, ``table.md``, ``table.csv``, ``runs/<label>.parquet`` or
    ``runs/<label>.csv|.json`` (per-run logs in the experiment-log format, if `save_runs`),
    ``report.html`` (self-contained) and ``study.json`` (settings and metrics). With
    ``jobs > 1`` the files are rendered in forked worker processes.

    Parameters
    ----------
    log_format : {"parquet", "csv"}, optional
        Format of the run logs; default: each result's own (`TrackingResult.save`: Parquet).
    log_precision : {"float32", "float64"}, optional
        Precision of the run logs' float columns (with `log_format`;
        `softarm.io.logs.study_log_precision`): default float32 for Parquet, float64 for CSV.
    figures : sequence of (key, title, base64 PNG), optional
        Tracking figures already written to ``out_dir`` (by `softarm.experiments.study.run_study_outputs`,
        in the simulation workers); then they are not rendered again.
    viewer_groups : mapping of key to dict, optional
        The replay data of those scenarios (`viewer_group`), likewise computed already.
    metrics : sequence of dict, optional
        The runs' `TrackingResult.metrics()`, if computed already (else computed once here).
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    metrics = _metrics_of(results, metrics)
    groups = list(_scenario_groups(results).items())
    done = {f[0]: f for f in figures or ()}
    fig_tasks = [(key, runs, out) for key, runs in groups if key not in done]
    run_tasks = []
    if save_runs:
        (out / "runs").mkdir(exist_ok=True)
        run_tasks = [(r, out / "runs", log_format, log_precision) for r in results]
    if jobs > 1 and (fig_tasks or run_tasks):
        fresh_fonts_after_fork()
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("fork")) as pool:
            box_f = pool.submit(_boxplot_png, (results, out, metrics))
            figs = list(pool.map(_scenario_png, fig_tasks))
            list(pool.map(_save_run, run_tasks))
            box = box_f.result()
    else:
        figs = [_scenario_png(t) for t in fig_tasks]
        box = _boxplot_png((results, out, metrics))
        for t in run_tasks:
            _save_run(t)
    figs = [done[key] if key in done else next(f for f in figs if f[0] == key)
            for key, _ in groups]
    for key, _, _ in figs:
        written[f"fig-{key}"] = out / f"fig-{key}.png"
    written["boxplot"] = out / "boxplot.png"
    # the rows of study_table, written without importing pandas
    rows = study_rows(results, metrics)
    with open(out / "table.csv", "w", encoding="utf-8", newline="") as fh:
        fh.write(_csv_text(rows, _TABLE_COLUMNS))
    md = _markdown(rows)
    (out / "table.md").write_text(
        "# Mean task-space L2 error: simulation vs the paper's Table II\n\n" + md)
    written["table.md"] = out / "table.md"
    written["table.csv"] = out / "table.csv"
    checks = orderings(results, metrics)
    study = {"softarm_version": __version__, "settings": settings or {},
             "runs": {r.label: m for r, m in zip(results, metrics)},
             "orderings": [{"claim": c, "holds": h, "evidence": e} for c, h, e in checks]}
    (out / "study.json").write_text(json.dumps(study, indent=2, default=str))
    written["study.json"] = out / "study.json"
    written["report.html"] = _html(results, figs, box, rows, checks, settings or {},
                                   out / "report.html", viewer_groups)
    return written


# --------------------------------------------------------------------------- the 3-D viewer
#: backbone points per pose in the viewer (disks every other point: xi = 0, 1/4, ..., 1)
VIEWER_NXI = 9
#: most frames of one scenario's replay, and the highest frame rate [1/s]
VIEWER_MAX_FRAMES = 480
VIEWER_FPS = 30.0


def _int16_b64(x: np.ndarray, unit: float) -> str:
    """The replay encoding of ``x`` (shape (n, ...), n frames) in steps of `unit`, base64.

    Values are rounded to int16 multiples of `unit` (clipped to +-32767, NaN as 0), then
    delta-coded along the frames (frame 0 as is, each next frame minus the one before, per
    value), zigzag-mapped to non-negative integers and written as LEB128 varints (7 bits a
    byte, high bit = more follows). Consecutive frames are close, so most values take one
    byte instead of two; lossless for the int16 values (`_replay_decode`, ``viewer.js``).
    """
    x = np.asarray(x, float)
    if x.ndim and x.shape[0] == 0:
        return ""                  # no frames (reshape(0, -1) cannot infer the row length)
    v = np.clip(np.round(np.nan_to_num(x / unit)), -32767, 32767).astype(np.int32)
    v = v.reshape(v.shape[0], -1) if v.ndim else v.reshape(1, 1)
    d = np.diff(v, axis=0, prepend=np.zeros((1, v.shape[1]), np.int32)).ravel()
    z = ((d << 1) ^ (d >> 31)).astype(np.uint32)   # zigzag: 0, -1, 1, -2 -> 0, 1, 2, 3
    more1, more2 = z >= 1 << 7, z >= 1 << 14       # |delta| < 2**16: at most 3 bytes
    b = np.stack([(z & 0x7F) | (more1 << 7), ((z >> 7) & 0x7F) | (more2 << 7), z >> 14],
                 axis=1).astype(np.uint8)
    keep = np.stack([np.ones_like(more1), more1, more2], axis=1)
    return base64.b64encode(b[keep].tobytes()).decode("ascii")


def _replay_decode(b64: str, unit: float, n: int) -> np.ndarray:
    """Inverse of `_int16_b64`: the values (float, in the unit of ``unit``'s scale: value *
    unit), shape (n, m) for n frames (as ``viewer.js`` decodes them; (0, 0) for the ""
    of zero frames)."""
    raw = np.frombuffer(base64.b64decode(b64), np.uint8).astype(np.int64)
    if raw.size == 0:
        if n:
            raise ValueError(f"replay data is empty but should hold {n} frames")
        return np.zeros((0, 0))
    ends = np.flatnonzero(raw < 0x80)             # the last byte of each varint
    starts = np.r_[0, ends[:-1] + 1]
    z = np.zeros(ends.size, np.int64)
    for k in range(3):
        at = starts + k
        ok = at <= ends
        z[ok] |= (raw[at[ok]] & 0x7F) << (7 * k)
    d = (z >> 1) ^ -(z & 1)
    return np.cumsum(d.reshape(n, -1), axis=0).astype(float) * unit


def viewer_data(results: Sequence, *, max_frames: int = VIEWER_MAX_FRAMES,
                fps: float = VIEWER_FPS) -> dict:
    """The replay data of the report's 3-D viewer: one group per scenario (AP and PDFL side
    by side), poses precomputed with softarm's forward kinematics.

    Each group's frames are ``step = max(1 / fps, duration / max_frames)`` seconds apart.
    Per run and frame: ``VIEWER_NXI`` backbone points with the three actuator points around
    each (``pts``, (n, nxi, 4, 3)), the desired tip (``des``, (n, 3)), the payload's
    attachment point and position (``pay``, (n, 2, 3)), all in 0.1 mm steps; the task and
    actuator errors (``err``, (n, 2)) in 0.01 mm steps; int16 values, delta-coded along
    the frames as varints, base64 strings (`_int16_b64`, ``viewer.js``).
    """
    groups = []
    for key, runs in _scenario_groups(results).items():
        g = viewer_group(key, runs, max_frames=max_frames, fps=fps)
        if g is not None:
            groups.append(g)
    return {"nxi": VIEWER_NXI, "disks": list(range(0, VIEWER_NXI, (VIEWER_NXI - 1) // 4)),
            "groups": groups}


def viewer_group(key: str, runs: Sequence, *, max_frames: int = VIEWER_MAX_FRAMES,
                 fps: float = VIEWER_FPS) -> dict | None:
    """One scenario's group of `viewer_data` (None when no run has samples)."""
    import matplotlib.colors

    from .animate import Scene, arm_geometry, frame_indices

    runs = [r for r in runs if np.asarray(r.t).size > 0]
    if not runs:
        return None
    span = max(float(r.t[-1] - r.t[0]) for r in runs)
    step = max(1.0 / fps, span / max(1, max_frames - 1))
    specs = []
    for r in runs:
        scene = Scene.from_result(r)
        idx, _ = frame_indices(scene.t, fps=1.0 / step)
        geo = arm_geometry(scene.arm, scene.q[idx], n_backbone=VIEWER_NXI, n_disks=5)
        pts = np.concatenate([geo["backbone"][:, :, None],
                              geo["actuators"].transpose(0, 2, 1, 3)], axis=2)
        spec = {"label": r.label, "controller": scene.controller,
                "color": matplotlib.colors.to_hex(_color(r)), "n": int(idx.size),
                "pts": _int16_b64(pts, 1e-4),
                "actuator_radius_mm": scene.arm.actuator_radius * 1e3,
                "disk_radius_mm": float(np.linalg.norm(geo["disks"][0, 0, 0]
                                                       - geo["backbone"][0, 0])) * 1e3,
                "payload_kg": scene.payload.mass if scene.payload is not None else 0.0,
                "stable": bool(r.stable), "message": str(r.message),
                "des": None, "err": None, "pay": None}
        des = scene.desired()
        if des is not None:
            err = scene.errors()
            spec["des"] = _int16_b64(des[idx], 1e-4)
            spec["err"] = _int16_b64(np.stack([err["task"][idx], err["actuator"][idx]],
                                              axis=1), 1e-5)
        if scene.payload is not None:
            attach, ppos, _ = scene.payload_positions(geo["tip_frame"])
            if scene.payload_pos is not None and np.all(np.isfinite(scene.payload_pos)):
                ppos = scene.payload_pos[idx]
            spec["pay"] = _int16_b64(np.stack([attach, ppos], axis=1), 1e-4)
        specs.append(spec)
    return {"key": key, "title": _scenario_title(runs), "step": step, "runs": specs}


# --------------------------------------------------------------------------- the HTML page
_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em 2.5em; color: #222; max-width: 1500px;
       text-align: left; line-height: 1.45; }
p, ul, figcaption, .note { max-width: 62em; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.5em 0 1em 0; }
td, th { border: 1px solid #bbb; padding: 3px 8px; text-align: right; vertical-align: top; }
th { background: #f3f3f3; } td:first-child, th:first-child { text-align: left; }
td.text, th.text { text-align: left; }
.ok { color: #060; } .no { color: #a00; }
figure { margin: 0.5em 0 1.5em 0; } figure img { max-width: 100%; }
figcaption { font-size: 0.92em; color: #333; }
.params { display: flex; flex-wrap: wrap; gap: 2em; align-items: flex-start; }
"""

_FIG_CAPTION = (
    "<b>What to look for:</b> (a–c) how closely each controller's elongation l<sub>i</sub> "
    "(AP red, PDFL blue) follows the dashed desired one once the 2 s start-up ramp is over — "
    "a lag or a smaller amplitude is tracking error; (d) the tip's circle against the desired "
    "one, seen from below (+z points down along gravity, toward you); (e) the same in 3-D with "
    "+z down, where a payload shows as a lower, tilted circle. The numbers are in the table "
    "above; the replay above the figure shows the arm itself.")
_BOX_CAPTION = (
    "<b>What to look for:</b> per run, the spread of the per-sample L2 error after the "
    "transient, in actuator space (top) and task space (bottom); compare each AP box (red) "
    "with the PDFL box of the same scenario next to it, and the 1 rad/s runs with the 3 rad/s "
    "ones. Runs marked 'unstable' diverged; their boxes cover only the samples before that.")


def _fmt_value(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return ", ".join(_fmt_value(x) for x in v)
    if isinstance(v, dict):
        return "; ".join(f"{k} = {_fmt_value(x)}" for k, x in v.items())
    return str(v)


def _numeric(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _table(header: Sequence[str], rows: Sequence[Sequence], caption: str = "") -> str:
    esc = html.escape
    first = rows[0] if rows else []
    head = "".join(f"<th{'' if j < len(first) and _numeric(first[j]) or not j else ' class=text'}>"
                   f"{esc(h)}</th>" for j, h in enumerate(header))
    body = "".join("<tr>" + "".join(
        f"<td{'' if _numeric(v) or not j else ' class=text'}>{esc(_fmt_value(v))}</td>"
        for j, v in enumerate(row)) + "</tr>" for row in rows)
    cap = f"<caption style='text-align:left;font-weight:bold'>{esc(caption)}</caption>" \
        if caption else ""
    return f"<table>{cap}<tr>{head}</tr>{body}</table>"


def _parameter_tables(results, settings: dict) -> str:
    """Settings, the arm (rig vs the controllers' models), the rig's other parts and the
    controllers, as HTML tables."""
    from softarm.model.parameters import Arm

    first = results[0]
    out = []
    if settings:
        out.append(_table(("setting", "value"), sorted(settings.items()), "Settings"))
    rig = dict(first.meta.get("rig") or {})
    if "arm" not in rig and isinstance(rig.get("rig_model"), dict):   # a rig run
        rig = {**{k: v for k, v in rig.items() if k != "rig_model"}, **rig["rig_model"]}
    models: dict[str, dict] = {}
    for r in results:
        c = r.meta.get("controller", {})
        m = c.get("model") if isinstance(c, dict) else None
        if isinstance(m, dict):
            key = json.dumps(m, sort_keys=True, default=str)
            models.setdefault(key, {"model": m, "who": []})["who"].append(_name(r))
    cols = [("rig (truth plant)", rig.get("arm") or {})]
    cols += [(f"model of {', '.join(dict.fromkeys(v['who']))}", v["model"])
             for v in models.values()]
    cols = [(h, d) for h, d in cols if d]
    if cols:
        units = Arm._UNITS
        names = list(dict.fromkeys(k for _, d in cols for k in d))
        rows = [[n, units.get(n, "")] + [d.get(n, "") for _, d in cols] for n in names]
        out.append(_table(["arm parameter", "unit"] + [h for h, _ in cols], rows,
                          "Arm: the simulated rig and the controllers' model"))
    parts = [(sect, k, v) for sect, d in rig.items() if isinstance(d, dict) and sect != "arm"
             for k, v in d.items()]
    if parts:
        out.append(_table(("component", "parameter", "value"), parts,
                          f"Rig {rig.get('name', '')}: pressure chain, sensors, limits"))
    ctrl: dict[str, dict] = {}
    for r in results:
        c = r.meta.get("controller", {})
        c = c if isinstance(c, dict) else {"name": str(c)}
        key = json.dumps({k: v for k, v in c.items() if k != "model"}, sort_keys=True,
                         default=str)
        ctrl.setdefault(key, {"c": c, "runs": []})["runs"].append(r.label)
    rows = [[v["c"].get("name", ""), v["c"].get("class", ""), v["c"].get("gains", ""),
             v["c"].get("p_range", ""), v["runs"]] for v in ctrl.values()]
    out.append(_table(("controller", "class", "gains", "pressure range [Pa]", "runs"), rows,
                      "Controllers"))
    return "<div class=params>" + "".join(out) + "</div>"


def twin_provenance() -> dict | None:
    """What the shipped ``paper-rig`` twin is: its calibration and the held-out experiment.

    Reads ``softarm/data/paper-rig-{fit,holdout}.{json,csv}`` (the ``calibration.json`` and
    ``calibration.csv`` of the two runs of ``softarm calibrate`` that docs/calibration.md
    lists); None if they are not shipped.
    """
    import csv
    from importlib import resources

    out = {}
    data = resources.files("softarm").joinpath("data")
    for key in ("fit", "holdout"):
        try:
            meta = json.loads(data.joinpath(f"paper-rig-{key}.json").read_text())
            rows = list(csv.DictReader(data.joinpath(f"paper-rig-{key}.csv").read_text()
                                       .splitlines()))
        except (FileNotFoundError, OSError, ValueError):
            return None
        out[key] = {"meta": meta, "cells": rows}
    return out


def _twin_cells(rows, esc) -> str:
    def cell(r):
        sim = "unstable" if r["stable_simulated"] != "yes" else f"{float(r['simulated_mm']):.2f}"
        obs = "unstable" if r["stable_observed"] != "yes" else f"{float(r['observed_mm']):.2f}"
        if r["stable_simulated"] == "yes" and r["stable_observed"] == "yes":
            ratio = f"{float(r['simulated_mm']) / float(r['observed_mm']):.2f}"
        else:
            ratio = "both unstable" if r["stable_simulated"] == r["stable_observed"] else "stability differs"
        return (f"<tr><td>{esc(r['label'])}</td><td>{obs}</td><td>{sim}</td><td>{ratio}</td>"
                f"<td class=text>{'predicted (held out)' if r['held_out'] == 'yes' else 'fitted'}</td></tr>")
    return ("<table><tr><th>data ID</th><th>paper [mm]</th><th>twin [mm]</th><th>twin / paper</th>"
            "<th class=text>cell</th></tr>" + "".join(cell(r) for r in rows) + "</table>")


def _twin_section(results) -> str:
    """The report's account of the digital twin, when the runs used the shipped one."""
    from softarm.twin.plant import RigModel

    # the shipped twin, value for value (a renamed copy or an older "paper-rig" is not it)
    twin = RigModel.preset("paper-rig").to_dict()
    if not results or any(r.meta.get("rig") != twin for r in results):
        return ""
    prov = twin_provenance()
    if prov is None:
        return ""
    esc = html.escape
    fit, hold = prov["fit"], prov["holdout"]
    pars = "".join(
        f"<tr><td>{esc(p['name'])}</td><td>{_fmt_value(p['start'])}</td>"
        f"<td>{_fmt_value(fit['meta']['best'][p['name']])}</td>"
        f"<td>[{_fmt_value(p['lower'])}, {_fmt_value(p['upper'])}]</td>"
        f"<td class=text>{'yes' if i.get('pinned') else 'no'}</td>"
        f"<td class=text>{esc(p['source'])}</td></tr>"
        for p, i in zip(fit["meta"]["spec"]["free"], fit["meta"]["identifiability"]))
    hpars = ", ".join(f"{esc(k)} = {_fmt_value(v)}" for k, v in hold["meta"]["best"].items())
    return f"""<h2>The rig: a digital twin, fitted to Table II</h2>
<p>The default rig <code>paper-rig</code> is a <b>fit</b>, not a measurement: the values below
were calibrated by <code>softarm calibrate</code> (differential evolution over the same 12 closed
loops this report runs) so that the simulated study reproduces the paper's Table II; everything
else is the idealised rig <code>paper-rig-idealised</code> plus datasheet-class regulator
effects. A fitted value absorbs whatever else the model lacks. Base rig
<code>{esc(str(fit['meta']['spec'].get('base_rig')))}</code>, seed
{esc(str(fit['meta']['settings'].get('seed')))}, {fit['meta']['settings'].get('duration_s')} s runs,
budget {fit['meta']['settings'].get('budget')} evaluations, loss {fit['meta']['loss']:.3g}.</p>
<table><tr><th>free parameter</th><th>start</th><th>fitted</th><th>bounds</th>
<th class=text>pinned down</th><th class=text>source of the bounds</th></tr>{pars}</table>
<p>Fitted cells (all 12 were used in the fit):</p>
{_twin_cells(fit['cells'], esc)}
<h3>Held out: fitted on the 1 rad/s cells alone, predicting the 3 rad/s cells</h3>
<p>The same calibration with <code>--hold-out '*-3'</code> (fitted values: {hpars}). Its
3 rad/s rows are predictions of cells it never saw:</p>
{_twin_cells(hold['cells'], esc)}"""


def _html(results, figs, box, table, checks, settings, path: Path,
          viewer_groups: Mapping | None = None) -> Path:
    # table: the rows of `study_rows`
    from softarm.viewer import asset

    first = results[0]
    esc = html.escape
    rows = "".join(
        "<tr>" + "".join(f"<td>{esc(str(v))}</td>" for v in (
            r["label"], f"{r['mean_task_mm']:.2f}",
            _paper_text(r["label"]),
            f"{r['std_task_mm']:.2f}", f"{r['rms_task_mm']:.2f}", f"{r['max_task_mm']:.2f}",
            f"{r['mean_actuator_mm']:.2f}", _saturated_cell(r["saturated_ticks"]),
            "yes" if r["stable"] else "NO")) + "</tr>"
        for r in table)
    check_rows = "".join(
        f"<tr><td>{esc(c)}</td><td class='text {'ok' if h else 'no'}'>{'reproduced' if h else 'not reproduced'}"
        f"</td><td class=text>{esc(e)}</td></tr>" for c, h, e in checks)
    names = sorted({_name(r) for r in results})
    # name only the controllers these runs hold
    colours = ", ".join(f"{n} {COLORS[n].removeprefix('tab:')}" for n in names if n in COLORS)
    fig_caption = _FIG_CAPTION.replace("(AP red, PDFL blue)", f"({colours})" if colours else "")
    if viewer_groups is None:
        data = viewer_data(results)
    else:
        data = {"nxi": VIEWER_NXI, "disks": list(range(0, VIEWER_NXI, (VIEWER_NXI - 1) // 4)),
                "groups": [g for g in viewer_groups.values() if g is not None]}
    index = {g["key"]: i for i, g in enumerate(data["groups"])}
    sections = []
    for key, title, b64 in figs:
        viewer = (f"<div class='softarm-viewer' data-group='{index[key]}'></div>"
                  if key in index else "")
        sections.append(
            f"<h3 id='scenario-{esc(key)}'>{esc(title)}</h3>{viewer}"
            f"<figure><img alt='tracking figure {esc(key)}' src='data:image/png;base64,{b64}'>"
            f"<figcaption>{fig_caption}</figcaption></figure>")
    unstable = [r for r in results if not r.stable]
    unstable_html = "".join(f"<li><b>{esc(r.label)}</b>: {esc(r.message)}</li>" for r in unstable) \
        or "<li>none</li>"
    omegas = sorted({r.meta.get("path", {}).get("omega") for r in results} - {None})
    loads = sorted({(r.meta.get("payload", {}).get("mass", 0.0)
                     if r.meta.get("payload", {}).get("mode") != "none" else 0.0,
                     r.meta.get("payload", {}).get("mode", "none")) for r in results})
    load_txt = ", ".join("no load" if m == "none" or kg == 0 else
                         f"{kg * 1e3:.0f} g {'loosely attached' if m == 'loose' else 'rigid'}"
                         for kg, m in loads)
    ctrl_txt = " and ".join(names)
    if len(results) > 1:
        box_html = (f"<h2>Boxplot (Fig. 11)</h2>\n<figure><img alt=\"boxplot of the L2 errors\" "
                    f"src='data:image/png;base64,{box}'>\n"
                    f"<figcaption>{_BOX_CAPTION}</figcaption></figure>")
    else:  # one box is no comparison: the run's statistics are in the table above
        box_html = ""
    if not checks:
        checks_html = ("<p>These runs hold no pair the paper's findings compare (AP against "
                       "PDFL in one scenario, or one controller at both speeds).</p>")
    else:
        checks_html = ("<table><tr><th>claim</th><th class=text>simulation</th><th class=text>"
                       f"evidence (mean task error, mm)</th></tr>{check_rows}</table>")
    payload_json = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>softarm: the paper's tracking study</title>
<link rel="icon" href="data:,">
<style>{_CSS}{asset("viewer.css")}</style></head><body>
<h1>Dynamic control of a soft robotic arm: the experimental study, simulated</h1>
<p>softarm {esc(__version__)} — circle tracking (X = 0.05 sin ωt, Y = 0.05 cos ωt, Z = 0.19 m) at
ω = {esc(", ".join(f"{w:g}" for w in omegas))} rad/s ({esc(load_txt)}); {esc(ctrl_txt)}
({esc(colours)}). The controllers use their own (nominal or identified) model; the plant is
the simulated rig. All parameters are listed at the end.
Errors are per-sample L2 norms after the transient of {first.metrics()['transient_s']:.1f} s;
task-space errors use the forward kinematics of the encoder-measured elongations, as the paper
does. The base frame has +z pointing down along gravity: the arm hangs from its base.</p>
<h2>Table II: mean task-space L2 error</h2>
<table><tr><th>data ID</th><th>mean task [mm]</th><th>paper [mm]</th><th>std</th><th>RMS</th>
<th>max</th><th>mean actuator [mm]</th><th>saturated ticks</th><th>stable</th></tr>{rows}</table>
<h2>The paper's findings, checked</h2>
{checks_html}
<h2>Unstable runs</h2><ul>{unstable_html}</ul>
{box_html}
<h2>The runs: 3-D replay and tracking figures</h2>
<p>For each scenario, a replay of the arm as the log recorded it (backbone black, actuators
orange/green/purple, disks grey, payload brown on its string, tip trail in the controller's
colour, desired path dashed, the desired tip ×), the runs side by side on one time slider,
then the paper's tracking figure.</p>
{"".join(sections)}
{_twin_section(results)}
<h2>Parameters used</h2>
{_parameter_tables(results, settings)}
<script type="application/json" id="softarm-viewer-data">{payload_json}</script>
<script>{asset("viewer.js")}</script>
</body></html>"""
    path.write_text(doc, encoding="utf-8")
    return path
