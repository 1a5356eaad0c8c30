"""``softarm calibrate``: fit a digital twin of a rig to an observed Table II.

A thin shell over `softarm.experiments.calibration.calibrate`; see ``docs/calibration.md``.
"""

from __future__ import annotations

import math

import click

from ._options import SEED, engine_error
from .sweep import SCHEDULER_OPTION
from softarm.experiments.calibration import (DEFAULT_BASE, DEFAULT_BUDGET, DEFAULT_DURATION,
                                             DEFAULT_FREE, LOSS_NORMS)

__all__ = ["calibrate"]


@click.command("calibrate")
@click.argument("observed", metavar="[OBSERVED.csv]", required=False,
                type=click.Path(dir_okay=False))
@click.option("--paper", is_flag=True,
              help="Fit the paper's Table II (shipped with softarm) instead of a file.")
@click.option("--out", "out_dir", default="calib-out", show_default=True,
              type=click.Path(file_okay=False), help="Output directory.")
@click.option("--rig", "rig", default=DEFAULT_BASE, show_default=True,
              help="Base rig (start point, and every value not fitted): a preset or a TOML "
                   "file.")
@click.option("--free", "free", default=",".join(DEFAULT_FREE), show_default=True,
              help="Comma-separated free parameters: flat arm keys (mass), table.field "
                   "(regulator.time_constant), a list field as one factor (stiffness) or one "
                   "entry ('stiffness[0]'); NAME=LO:HI gives bounds.")
@click.option("--hold-out", "hold_out", default=None,
              help="fnmatch pattern on the labels ('*-3'): left out of the fit, reported as "
                   "predictions.")
@click.option("--duration", default=DEFAULT_DURATION, show_default=True,
              type=click.FloatRange(min=0.5), help="Simulated seconds per run.")
@click.option("--jobs", default=2, show_default=True, type=click.IntRange(min=1),
              help="Worker processes of the local Dask cluster (1: in this process).")
@click.option("--seed", default=0, show_default=True, type=SEED,
              help="Seeds the optimiser and the runs (as softarm paper --seed).")
@click.option("--budget", default=DEFAULT_BUDGET, show_default=True,
              type=click.IntRange(min=2), help="Maximum number of study evaluations.")
@click.option("--polish/--no-polish", default=False, show_default=True,
              help="Spend a quarter of the budget on a local bounded Nelder-Mead.")
@click.option("--seeds", default=1, show_default=True, type=click.IntRange(1, 100),
              help="Noise realisations per cell in each evaluation; the loss is their mean "
                   "(a verdict only some seeds give is not rewarded). Costs N times as much.")
@click.option("--check-seeds", default=3, show_default=True, type=click.IntRange(0, 100),
              help="After the fit, rerun the best point's cells at N more seeds and report "
                   "which verdicts depend on the seed (0 = no check).")
@click.option("--loss", "loss", default="mean", show_default=True,
              type=click.Choice(LOSS_NORMS),
              help="What the search minimises: the mean of the cells' squared log-ratios "
                   "(and stability penalties), or the worst cell's squared log-ratio plus 1 "
                   "per disagreeing stability verdict (for every cell within a factor of the "
                   "observed).")
@SCHEDULER_OPTION
def calibrate(observed, paper, out_dir, *, rig, free, hold_out, duration, jobs, seed, budget,
              polish, seeds, check_seeds, loss, scheduler):
    """Fit bounded rig-mismatch parameters so that the simulated study reproduces OBSERVED.csv.

    OBSERVED.csv has the columns of `softarm paper`'s table.csv: label (AP-L5-3 ...),
    mean_task_mm (empty where unstable) and stable (yes/no), any subset of the 12 runs.
    Writes calibrated.toml (a rig file for --rig), calibration.csv, evaluations.csv (and .parquet),
    convergence.png, calibration.json and report.html.
    """
    from rich.console import Console
    from rich.markup import escape

    from softarm.experiments import calibration as cal
    from softarm.experiments.sweep import EngineError
    from ._options import check_duration as _check_duration, load_rig_option as _load_rig_option
    from ._options import progress as _progress

    if paper == bool(observed):
        raise click.UsageError("give either OBSERVED.csv or --paper (exactly one)")
    _check_duration(duration)
    base = _load_rig_option(rig)
    try:
        obs = cal.paper_observed() if paper else cal.read_observed(observed)
    except cal.ObservedTableError as exc:
        raise click.BadParameter(str(exc), param_hint="OBSERVED.csv") from None
    try:
        params = cal.resolve_free(free, base)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--free") from None
    console = Console()
    if not console.is_terminal:
        console = Console(width=120)   # logs and pipes: keep the tables' columns whole
    console.print(escape(f"fitting {len(params)} parameters to {obs.source}: "
                         + "; ".join(p.describe() for p in params)))
    try:
        with _progress() as bar:
            task = bar.add_task("study evaluations", total=budget)
            res = cal.calibrate(obs, rig=base, free=[p.name if p.bounds_source == "registry"
                                                     else _with_bounds(p) for p in params],
                                hold_out=hold_out, duration=duration, jobs=jobs, seed=seed,
                                budget=budget, polish=polish, scheduler=scheduler,
                                seeds=seeds, check_seeds=check_seeds, loss=loss,
                                progress=lambda done, total: bar.update(task, completed=done))
            bar.update(task, total=len(res.evaluations), completed=len(res.evaluations))
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    except (ImportError, ConnectionError, OSError, TimeoutError, EngineError) as exc:
        raise engine_error(exc, scheduler) from None
    written = res.save(out_dir)
    print_result(res, console)
    console.print(escape(f"wrote {len(written)} files to {out_dir}/ (rig: "
                         f"{written['calibrated.toml']}, report: {written['report.html']}) in "
                         f"{res.settings['wall_s']:.0f} s"))


def _with_bounds(p) -> str:
    return f"{p.name}={p.lower!r}:{p.upper!r}"


def print_result(res, console) -> None:
    """The per-cell comparison (fitted, then held out), the parameters and identifiability."""
    from rich.markup import escape
    from rich.table import Table

    df = res.to_pandas()

    def _mm(v):
        return "unstable" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"

    for title, sub in (("fitted cells", df[df.held_out == "no"]),
                       ("held out: predictions, not fitted", df[df.held_out == "yes"])):
        if not len(sub):
            continue
        t = Table(title=escape(f"{title}: mean task-space L2 error [mm]"))
        for col in ("data ID", "observed [mm]", "simulated [mm]", "sim/obs"):
            t.add_column(escape(col), justify="left" if col == "data ID" else "right")
        for r in sub.itertuples():
            ratio = "" if math.isnan(r.ratio) else f"{r.ratio:.2f}"
            if r.stable_observed != r.stable_simulated:
                ratio = "stability differs"
            t.add_row(r.label, _mm(r.observed_mm), _mm(r.simulated_mm), ratio)
        console.print(t)
    t = Table(title=escape(f"free parameters ({res.settings.get('loss', 'mean')} loss "
                           f"{res.loss:.4g} on {len(res.fitted)} cells"
                           + (f", {res.loss_held_out:.4g} held out" if res.held_out else "")
                           + f", {len(res.evaluations)} evaluations)"))
    for col in ("name", "unit", "start", "bounds", "fitted", "change", "near-best spread",
                "profile -/+", "pinned down"):
        t.add_column(escape(col), justify="left" if col in ("name", "unit") else "right")
    for r in res.parameters().itertuples():
        pinned = {True: "yes", False: "NO", None: "not judged"}[r.pinned_down]
        t.add_row(escape(r.name), escape(r.unit if r.kind == "value" else "factor"),
                  f"{r.start:.4g}", escape(f"[{r.lower:g}, {r.upper:g}]"), f"{r.fitted:.4g}",
                  f"{r.change_pct:+.1f} %", f"{r.near_best_spread:.2f}",
                  f"{r.profile_minus:+.2g} / {r.profile_plus:+.2g}", pinned)
    console.print(t)
    loose = [r.name for r in res.parameters().itertuples() if r.pinned_down is False]
    console.print(escape("near-best spread: 10-90 % range of the near-best evaluations / bounds; "
                         "profile: loss change at -/+ 10 % of the bounds"))
    if loose:
        console.print(escape("not pinned down by these cells (other values fit about as "
                             f"well): {', '.join(loose)}"))
    if res.seed_check:
        console.print(escape(f"seed check: {res.seed_summary()}"),
                      style="bold red" if res.fragile_cells else None)
