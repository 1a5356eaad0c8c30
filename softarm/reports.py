"""Figures, tables and the HTML report of tracking studies, laid out like the paper's.

- `tracking_figure(runs)`: Figs. 6–10: (a–c) l1, l2, l3 tracking, (d) XY, (e) XYZ; AP red, PDFL
  blue, desired black.
- `boxplot_figure(results)`: Fig. 11: per-sample L2 errors in actuator and task space with the
  paper's data IDs (AP-F-1, PDFL-F-1, …, AP-L5-3); unstable runs are marked, not hidden.
- `study_table(results)`: Table II next to the simulated statistics (`table.md`, `table.csv`).
- `write_study(results, out_dir)`: all of the above plus one self-contained HTML report.

Figures use `matplotlib.figure.Figure` directly (no pyplot global state), so they render in
worker processes and headless CI alike.
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from . import __version__
from .metrics import error_series

__all__ = ["tracking_figure", "boxplot_figure", "study_table", "write_study", "orderings",
           "COLORS"]

COLORS = {"AP": "tab:red", "PDFL": "tab:blue"}


def _color(run) -> str:
    return COLORS.get(run.meta.get("controller", {}).get("name", ""), "tab:green")


def _name(run) -> str:
    return run.meta.get("controller", {}).get("name", run.label)


def tracking_figure(runs: Sequence, title: str | None = None) -> Figure:
    """The paper's tracking figure for one scenario: runs share the reference.

    Parameters
    ----------
    runs : sequence of TrackingResult
        Typically (AP, PDFL) of the same scenario; the first run's reference is drawn.
    """
    fig = Figure(figsize=(13, 7.5), layout="constrained")
    gs = fig.add_gridspec(2, 6)
    axes = [fig.add_subplot(gs[0, 2 * i:2 * i + 2]) for i in range(3)]
    ref = runs[0]
    for i, ax in enumerate(axes):
        ax.plot(ref.t, ref.q_ref[:, i] * 1e3, color="black", lw=1.6, ls="--", label="desired")
        for run in runs:
            ax.plot(run.t, run.q_meas[:, i] * 1e3, color=_color(run), lw=1.0,
                    label=_name(run) + ("" if run.stable else " (unstable)"))
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"$l_{i + 1}$ [mm]")
        ax.set_title(f"({'abc'[i]}) $l_{i + 1}$ tracking")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    ax = fig.add_subplot(gs[1, 0:3])
    ax.plot(ref.p_ref[:, 0] * 1e3, ref.p_ref[:, 1] * 1e3, color="black", ls="--", lw=1.6,
            label="desired")
    for run in runs:
        ax.plot(run.tip_meas[:, 0] * 1e3, run.tip_meas[:, 1] * 1e3, color=_color(run), lw=0.9,
                label=_name(run))
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_title("(d) position tracking in XY plane")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax = fig.add_subplot(gs[1, 3:6], projection="3d")
    ax.plot(ref.p_ref[:, 0] * 1e3, ref.p_ref[:, 1] * 1e3, ref.p_ref[:, 2] * 1e3, color="black",
            ls="--", lw=1.6)
    for run in runs:
        ax.plot(run.tip_meas[:, 0] * 1e3, run.tip_meas[:, 1] * 1e3, run.tip_meas[:, 2] * 1e3,
                color=_color(run), lw=0.9)
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_zlabel("Z [mm]")
    ax.invert_zaxis()   # the arm hangs: z points down
    ax.set_box_aspect((1, 1, 0.6))
    ax.set_title("(e) position tracking in XYZ")
    if title:
        fig.suptitle(title)
    return fig


def boxplot_figure(results: Sequence, transient: float | None = None) -> Figure:
    """Fig. 11: boxplots of the per-sample L2 error, actuator space and task space [mm]."""
    fig = Figure(figsize=(13, 7), layout="constrained")
    axes = [fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)]
    labels = [r.label for r in results]
    for ax, key, name in ((axes[0], "actuator", "actuator space"), (axes[1], "task", "task space")):
        data, colors = [], []
        for r in results:
            tr = transient if transient is not None else r.metrics()["transient_s"]
            e = error_series(r)[key][r.t >= tr] * 1e3
            data.append(e if e.size else np.array([np.nan]))
            colors.append(_color(r))
        bp = ax.boxplot(data, tick_labels=labels, showfliers=False, patch_artist=True)
        for patch, c in zip(bp["boxes"], colors):
            patch.set_facecolor(c)
            patch.set_alpha(0.35)
        for i, r in enumerate(results):
            if not r.stable:
                ax.annotate("unstable", (i + 1, 0.95), xycoords=("data", "axes fraction"),
                            ha="center", va="top", color="black", fontsize=8, rotation=90)
        ax.set_ylabel(f"L2 error, {name} [mm]")
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="x", labelrotation=45)
    axes[1].set_xlabel("[Control Type]-[Free (F) or Loaded (L)][m*100 g payload]-[speed, rad/s]")
    return fig


_TABLE_COLUMNS = ["label", "controller", "omega", "payload_kg", "loose", "mean_task_mm",
                  "std_task_mm", "rms_task_mm", "max_task_mm", "mean_actuator_mm",
                  "mean_task_true_mm", "stable", "saturated_ticks", "paper_mean_task_mm",
                  "status"]


def study_table(results: Sequence):
    """One row per run: the simulated statistics next to the paper's Table II (pandas)."""
    import pandas as pd

    from .study import PAPER_TABLE_II

    rows = []
    for r in results:
        m = r.metrics()
        pay = r.meta.get("payload", {})
        rows.append({
            "label": r.label, "controller": _name(r),
            "omega": r.meta.get("path", {}).get("omega", float("nan")),
            "payload_kg": pay.get("mass", 0.0) if pay.get("mode") != "none" else 0.0,
            "loose": pay.get("mode") == "loose",
            **{k: m[k] for k in ("mean_task_mm", "std_task_mm", "rms_task_mm", "max_task_mm",
                                 "mean_actuator_mm", "mean_task_true_mm", "stable",
                                 "saturated_ticks")},
            "paper_mean_task_mm": PAPER_TABLE_II.get(r.label),
            "status": r.message,
        })
    return pd.DataFrame(rows, columns=_TABLE_COLUMNS)


def _paper_text(label: str) -> str:
    """The paper's Table II entry for a data ID: a number, 'unstable', or '' (not in the paper)."""
    from .study import PAPER_TABLE_II

    if label not in PAPER_TABLE_II:
        return ""
    value = PAPER_TABLE_II[label]
    return "unstable" if value is None else f"{value:.2f}"


def _markdown(df) -> str:
    cols = ["label", "mean_task_mm", "paper_mean_task_mm", "std_task_mm", "rms_task_mm",
            "max_task_mm", "mean_actuator_mm", "saturated_ticks", "stable"]
    head = ("| data ID | mean task [mm] | paper Table II [mm] | std [mm] | RMS [mm] | max [mm] | "
            "mean actuator [mm] | saturated ticks | stable |")
    lines = [head, "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        ptxt = _paper_text(row["label"])
        vals = [row["label"], f"{row['mean_task_mm']:.2f}", ptxt, f"{row['std_task_mm']:.2f}",
                f"{row['rms_task_mm']:.2f}", f"{row['max_task_mm']:.2f}",
                f"{row['mean_actuator_mm']:.2f}", str(row["saturated_ticks"]),
                "yes" if row["stable"] else "**no**"]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def orderings(results: Sequence) -> list[tuple[str, bool, str]]:
    """The paper's qualitative findings, checked on the results: (claim, holds, evidence)."""
    by = {r.label: r.metrics() for r in results}

    def mean(label):
        m = by.get(label)
        return m["mean_task_mm"] if m and m["stable"] else float("inf")

    out = []
    pairs = [(a, a.replace("AP-", "PDFL-")) for a in by if a.startswith("AP-")]
    ok = [mean(a) < mean(p) for a, p in pairs if p in by]
    ev = ", ".join(f"{a}: {mean(a):.2f} vs {mean(p):.2f}" for a, p in pairs if p in by)
    out.append(("AP better than PDFL in every scenario", all(ok) and bool(ok), ev))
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
    out.append(("AP stable in every scenario", all(stable_ap) and bool(stable_ap),
                ", ".join(r.label for r in results if r.label.startswith("AP-") and not r.stable)
                or "all stable"))
    if "AP-F-1" in by and "AP-L5-1" in by:
        f, l5 = mean("AP-F-1"), mean("AP-L5-1")
        out.append(("AP robust to payload (L5 within 2x of free, as the paper's 8.51 vs 6.81)",
                    l5 < 2 * f, f"AP-F-1 {f:.2f}, AP-L2-1 {mean('AP-L2-1'):.2f}, AP-L5-1 {l5:.2f}"))
    if "PDFL-L5-3" in by:
        r = next(r for r in results if r.label == "PDFL-L5-3")
        out.append(("PDFL-L5-3 goes unstable (as on the paper's rig)", not r.stable, r.message))
    return out


def _png(fig: Figure, path: Path) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    data = buf.getvalue()
    path.write_bytes(data)
    return base64.b64encode(data).decode("ascii")


def _scenario_groups(results):
    groups: dict[str, list] = {}
    for r in results:
        key = r.label.split("-", 1)[1]
        groups.setdefault(key, []).append(r)
    return groups


def _save_run(args):
    r, d = args
    r.save(d)
    return r.label


def _scenario_png(args):
    key, runs, out = args
    omega = runs[0].meta.get("path", {}).get("omega", 0)
    pay = runs[0].meta.get("payload", {})
    if pay.get("mode") == "none":
        what = "no load"
    else:
        how = "loosely attached" if pay.get("mode") == "loose" else "rigid"
        what = f"{pay.get('mass', 0) * 1e3:.0f} g {how} payload"
    title = f"Trajectory tracking, ω = {omega:g} rad/s, {what} (AP red, PDFL blue, desired black)"
    path = Path(out) / f"fig-{key}.png"
    return key, title, _png(tracking_figure(runs, title=title), path)


def _boxplot_png(args):
    results, out = args
    return _png(boxplot_figure(results), Path(out) / "boxplot.png")


def write_study(results: Sequence, out_dir, *, settings: dict | None = None,
                jobs: int = 1, save_runs: bool = True) -> dict:
    """Write figures, table and report for a study; returns the paths written.

    Files: ``fig-<scenario>.png`` per scenario (AP red, PDFL blue, desired black),
    ``boxplot.png``, ``table.md``, ``table.csv``, ``runs/<label>.csv|.json`` (per-run logs in
    the experiment-log format, if `save_runs`), ``report.html`` (self-contained) and
    ``study.json`` (settings and metrics). With ``jobs > 1`` the files are rendered in forked
    worker processes (figures and CSV formatting dominate the wall time).
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    groups = list(_scenario_groups(results).items())
    fig_tasks = [(key, runs, out) for key, runs in groups]
    run_tasks = []
    if save_runs:
        (out / "runs").mkdir(exist_ok=True)
        run_tasks = [(r, out / "runs") for r in results]
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("fork")) as pool:
            box_f = pool.submit(_boxplot_png, (results, out))
            figs = list(pool.map(_scenario_png, fig_tasks))
            list(pool.map(_save_run, run_tasks))
            box = box_f.result()
    else:
        figs = [_scenario_png(t) for t in fig_tasks]
        box = _boxplot_png((results, out))
        for t in run_tasks:
            _save_run(t)
    images = [(title, b64) for _, title, b64 in figs]
    for key, _, _ in figs:
        written[f"fig-{key}"] = out / f"fig-{key}.png"
    written["boxplot"] = out / "boxplot.png"
    df = study_table(results)
    df.to_csv(out / "table.csv", index=False)
    md = _markdown(df)
    (out / "table.md").write_text(
        "# Mean task-space L2 error: simulation vs the paper's Table II\n\n" + md)
    written["table.md"] = out / "table.md"
    written["table.csv"] = out / "table.csv"
    checks = orderings(results)
    study = {"softarm_version": __version__, "settings": settings or {},
             "runs": {r.label: r.metrics() for r in results},
             "orderings": [{"claim": c, "holds": h, "evidence": e} for c, h, e in checks]}
    (out / "study.json").write_text(json.dumps(study, indent=2, default=str))
    written["study.json"] = out / "study.json"
    written["report.html"] = _html(results, images, box, df, checks, settings or {},
                                   out / "report.html")
    return written


def _html(results, images, box, df, checks, settings, path: Path) -> Path:
    first = results[0]
    esc = html.escape
    rows = "".join(
        "<tr>" + "".join(f"<td>{esc(str(v))}</td>" for v in (
            r["label"], f"{r['mean_task_mm']:.2f}",
            _paper_text(r["label"]),
            f"{r['std_task_mm']:.2f}", f"{r['rms_task_mm']:.2f}", f"{r['max_task_mm']:.2f}",
            f"{r['mean_actuator_mm']:.2f}", r["saturated_ticks"],
            "yes" if r["stable"] else "NO")) + "</tr>"
        for _, r in df.iterrows())
    check_rows = "".join(
        f"<tr><td>{esc(c)}</td><td class={'ok' if h else 'no'}>{'reproduced' if h else 'not reproduced'}"
        f"</td><td>{esc(e)}</td></tr>" for c, h, e in checks)
    figs = "".join(f"<h3>{esc(t)}</h3><img src='data:image/png;base64,{b}'>" for t, b in images)
    unstable = [r for r in results if not r.stable]
    unstable_html = "".join(f"<li><b>{esc(r.label)}</b>: {esc(r.message)}</li>" for r in unstable) \
        or "<li>none</li>"
    controllers = {}
    for r in results:   # one entry per distinct controller set-up (gains + model)
        c = r.meta.get("controller", {})
        key = json.dumps(c, sort_keys=True, default=str)
        controllers.setdefault(key, {"runs": [], **c})["runs"].append(r.label)
    params = json.dumps({"settings": settings, "rig (truth plant)": first.meta.get("rig"),
                         "controllers": list(controllers.values())},
                        indent=2, default=str)
    omegas = sorted({r.meta.get("path", {}).get("omega") for r in results} - {None})
    loads = sorted({(r.meta.get("payload", {}).get("mass", 0.0)
                     if r.meta.get("payload", {}).get("mode") != "none" else 0.0,
                     r.meta.get("payload", {}).get("mode", "none")) for r in results})
    load_txt = ", ".join("no load" if m == "none" or kg == 0 else
                         f"{kg * 1e3:.0f} g {'loosely attached' if m == 'loose' else 'rigid'}"
                         for kg, m in loads)
    ctrl_txt = " and ".join(sorted({_name(r) for r in results}))
    doc = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>softarm: the paper's tracking study</title>
<style>body{{font-family:sans-serif;max-width:1400px;margin:2em auto;color:#222}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
td:first-child{{text-align:left}}.ok{{color:#060}}.no{{color:#a00}}img{{max-width:100%}}
pre{{background:#f6f6f6;padding:1em;overflow:auto;max-height:40em}}</style></head><body>
<h1>Dynamic control of a soft robotic arm: the experimental study, simulated</h1>
<p>softarm {esc(__version__)} — circle tracking (X = 0.05 sin ωt, Y = 0.05 cos ωt, Z = 0.19 m) at
ω = {esc(", ".join(f"{w:g}" for w in omegas))} rad/s ({esc(load_txt)}); {esc(ctrl_txt)}
(AP red, PDFL blue). The controllers use their own (nominal or identified) model; the plant is
the simulated rig. All parameters are listed at the end.
Errors are per-sample L2 norms after the transient of {first.metrics()['transient_s']:.1f} s;
task-space errors use the forward kinematics of the encoder-measured elongations, as the paper
does.</p>
<h2>Table II: mean task-space L2 error</h2>
<table><tr><th>data ID</th><th>mean task [mm]</th><th>paper [mm]</th><th>std</th><th>RMS</th>
<th>max</th><th>mean actuator [mm]</th><th>saturated ticks</th><th>stable</th></tr>{rows}</table>
<h2>The paper's findings, checked</h2>
<table><tr><th>claim</th><th>simulation</th><th>evidence (mean task error, mm)</th></tr>{check_rows}</table>
<h2>Unstable runs</h2><ul>{unstable_html}</ul>
<h2>Boxplot (Fig. 11)</h2><img src='data:image/png;base64,{box}'>
<h2>Tracking figures</h2>{figs}
<h2>Parameters used</h2><pre>{esc(params)}</pre>
</body></html>"""
    path.write_text(doc)
    return path
