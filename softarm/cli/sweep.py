"""``softarm sweep``: a population of closed-loop runs from a declarative spec, on Dask.

A thin shell over `softarm.experiments.sweep.run_sweep`; see ``docs/sweeps.md``.
"""

from __future__ import annotations

import click

from ._options import engine_error

__all__ = ["sweep", "SCHEDULER_OPTION", "engine_error"]


def _check_scheduler(ctx, param, value):
    import re

    if value is None:
        return None
    value = value.strip()
    if not re.match(r"^(tcp|tls|ws|wss)://[^\s/]+:\d+/?$", value):
        raise click.BadParameter(f"expected a Dask scheduler address tcp://HOST:PORT, as "
                                 f"`dask scheduler` prints it (got {value!r})")
    return value


def SCHEDULER_OPTION(fn):
    """``--scheduler tcp://HOST:PORT`` (shared by sweep, robustness and calibrate)."""
    return click.option("--scheduler", default=None, metavar="tcp://HOST:PORT",
                        callback=_check_scheduler,
                        help="Dask scheduler address (tcp://HOST:PORT) of a running cluster "
                             "(see docs/sweeps.md); default: an embedded local cluster.")(fn)


@click.command("sweep")
@click.argument("spec_path", metavar="SPEC.toml", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output folder (runs.parquet, sweep.json, summaries, figures).")
@SCHEDULER_OPTION
@click.option("--workers", default=None, type=click.IntRange(min=1),
              help="Worker processes of the local cluster [default: one per core]; 1 runs "
                   "in this process; ignored with --scheduler.")
@click.option("--resume", is_flag=True,
              help="Keep the runs already in --out (same spec) and run only the others.")
@click.option("--no-figures", is_flag=True, help="Skip the figures.")
def sweep(spec_path, out_dir, scheduler, workers, resume, no_figures):
    """Run the sweep SPEC.toml (grid and random axes over rig fields, gains, payload, speed)
    and write a tidy table (one row per run, Parquet) with a JSON sidecar, summary statistics
    with bootstrap confidence intervals, and figures.

    A diverged run is a row (stable false, why, time_s); the exit status is 0 either way.
    """
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from ._options import progress as _progress
    from softarm.experiments.sweep import EngineError, SweepSpecError, load_spec, run_sweep

    try:
        spec = load_spec(spec_path)
    except SweepSpecError as exc:
        raise click.BadParameter(str(exc), param_hint="SPEC.toml") from None
    console = Console()
    if not console.is_terminal:
        console = Console(width=120)   # logs and pipes: keep the table's columns whole
    console.print(escape(f"{spec.name}: {spec.n_runs} runs of {spec.duration:g} s "
                         f"({', '.join(a.column for a in spec.axes) or 'no axes'})"))
    try:
        with _progress() as bar:
            task = bar.add_task("runs", total=spec.n_runs)
            res = run_sweep(spec, out_dir, scheduler=scheduler, workers=workers, resume=resume,
                            figures=not no_figures,
                            progress=lambda d, t: bar.update(task, completed=d))
    except (FileExistsError, ValueError) as exc:
        raise click.BadParameter(str(exc), param_hint="--out") from None
    except OSError as exc:
        if getattr(exc, "filename", None):      # a file or folder, not the network
            raise click.ClickException(f"{exc.filename}: {exc.strerror or exc}") from None
        raise engine_error(exc, scheduler) from None
    except (ImportError, ConnectionError, TimeoutError, EngineError) as exc:
        raise engine_error(exc, scheduler) from None
    overall = res.summary(n_resamples=1000)["overall"]
    t = Table(title=escape("mean task-space L2 error after the transient [mm], stable runs; "
                           "[95 % bootstrap CI]"))
    for col in ("controller", "runs", "stable", "median [mm]", "mean [mm]"):
        t.add_column(escape(col), justify="left" if col == "controller" else "right")
    for r in overall.itertuples():
        t.add_row(escape(r.controller), str(r.runs),
                  escape(f"{r.stable_fraction:.0%} [{r.stable_fraction_lo:.0%}, "
                         f"{r.stable_fraction_hi:.0%}]"),
                  escape(f"{r.median_task_mm:.2f} [{r.median_task_mm_lo:.2f}, "
                         f"{r.median_task_mm_hi:.2f}]"),
                  escape(f"{r.mean_task_mm:.2f} [{r.mean_task_mm_lo:.2f}, "
                         f"{r.mean_task_mm_hi:.2f}]"))
    console.print(t)
    side = res.sidecar
    eng = side["engine"]
    console.print(escape(
        f"wrote {out_dir}/runs.parquet ({len(res.table)} runs, {side['resumed_runs']} kept from "
        f"before), sweep.json, summary.csv, summary-by-axis.csv and "
        f"{len(side.get('figures', []))} figures; the runs took {side['wall_s']:.1f} s on "
        f"{eng['workers']} worker(s) ({eng['scheduler']})"))
