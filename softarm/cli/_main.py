"""The ``softarm`` command line (click)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from softarm._version import __version__
from softarm.cli._options import (DURATION, DURATION_HELP, OMEGA, PAYLOAD, SEED, SPREAD,
                                  engine_error, out_dir_option_check)
from softarm.cli._options import load_rig_option as _load_rig_option, progress as _progress
from softarm.cli.sweep import SCHEDULER_OPTION


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="softarm")
@click.pass_context
def main(ctx: click.Context) -> None:
    """softarm: dynamic control of pneumatic soft robotic arms."""
    from softarm._forking import release_collector

    # the start-up hold of the garbage collector (softarm.cli.run) ends here, after the
    # command line's imports, unless the command ends it itself once its own start-up is
    # over (at the latest when it returns or fails). A first-ever run compiles, making cyclic
    # garbage: the hold ends at once then.
    from softarm._prewarm import closed_loop_cached

    if ctx.invoked_subcommand in _RELEASE_THEMSELVES and closed_loop_cached():
        ctx.call_on_close(release_collector)
    else:
        release_collector()


#: commands that end the garbage collector's start-up hold themselves (`softarm._forking`):
#: `paper` once the study has loaded what its workers inherit, before forking them
#: (`softarm.experiments.study.run_study_outputs`), if its kernels are cached
_RELEASE_THEMSELVES = frozenset({"paper"})


@main.command()
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object only.")
@click.option("--quick", is_flag=True, help="Fewer repeats (for smoke tests).")
@click.option("--only", multiple=True, help="Run only these benchmark groups.")
def bench(as_json: bool, quick: bool, only: tuple[str, ...]) -> None:
    """Speed figures: medians, in µs per call or simulated seconds per wall second."""
    from softarm import bench as b

    unknown = set(only) - set(b.BENCHMARKS)
    if unknown:
        raise click.BadParameter(f"unknown benchmark(s) {sorted(unknown)}; "
                                 f"known: {sorted(b.BENCHMARKS)}", param_hint="--only")
    if as_json:
        figures = b.run(only or None, quick=quick)
        click.echo(json.dumps(figures))
        return
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console()
    figures = b.run(only or None, quick=quick,
                    progress=lambda name: console.print(f"[dim]running {escape(name)} …[/dim]"))
    table = Table(title=f"softarm {__version__} benchmarks")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("unit / meaning")
    for key, value in figures.items():
        if isinstance(value, float):
            text = f"{value:.4g}"
        elif isinstance(value, (list, tuple)) and all(isinstance(v, float) for v in value):
            text = "–".join(f"{v:.4g}" for v in value)       # a range: smallest–largest
        else:
            text = str(value)
        table.add_row(escape(key), escape(text), escape(b.UNITS.get(key, "")))
    console.print(table)


def _log_format_option(f):
    """``--log-format parquet|csv`` and ``--log-precision float32|float64`` of the commands
    that write run logs (docs/log-format.md)."""
    from softarm.cli._options import LOG_PRECISION_OPTION

    f = LOG_PRECISION_OPTION(f)
    return click.option("--log-format", "log_format", type=click.Choice(["parquet", "csv"]),
                        default="parquet", show_default=True,
                        help="Run logs as one Parquet file each, or CSV + JSON sidecar.")(f)


def _simulation_error(exc: Exception, rig: str) -> click.ClickException:
    """A simulation refused to start (no static equilibrium, ...): say so, naming the rig."""
    return click.ClickException(f"cannot simulate on rig {rig!r}: {exc}")


@main.command()
@click.option("--out", "out_dir", default="paper-out", show_default=True,
              type=click.Path(file_okay=False), help="Output directory.")
@click.option("--duration", default=20.0, show_default=True, type=DURATION, help=DURATION_HELP)
@click.option("--seed", default=0, show_default=True, type=SEED, help="Base random seed.")
@click.option("--jobs", default=2, show_default=True, type=click.IntRange(min=1),
              help="Worker processes.")
@click.option("--rig", "rig", default="paper-rig", show_default=True,
              help="Truth plant: a preset (paper-rig = the calibrated twin, paper-rig-idealised, nominal) or a TOML file.")
@_log_format_option
def paper(out_dir, duration, seed, jobs, rig, log_format, log_precision):
    """Reproduce the paper's study: 12 runs, figures, boxplot, Table II, HTML report."""
    import time

    from softarm._prewarm import compile_in_parallel
    from softarm.cli._options import log_precision_check
    from softarm.io.reports import orderings
    from softarm.experiments.study import write_paper

    log_precision = log_precision_check(log_format, log_precision)
    out_dir_option_check(out_dir)
    with compile_in_parallel():    # a first-ever run compiles on two cores
        rig_model = _load_rig_option(rig)
    t0 = time.perf_counter()
    with _progress() as bar:
        # each job simulates one scenario and writes its logs and figure
        task = bar.add_task("simulating, logs and figures", total=12)
        try:
            results, written, outs = write_paper(out_dir, duration=duration, seed=seed,
                                                 jobs=jobs, rig=rig_model,
                                                 log_format=log_format,
                                                 log_precision=log_precision,
                                                 progress=lambda r: bar.advance(task))
        except ValueError as exc:
            raise _simulation_error(exc, rig) from None
    metrics = outs.metrics
    _print_summary(results, metrics)
    for claim, holds, evidence in orderings(results, metrics):
        click.echo(f"  [{'x' if holds else ' '}] {claim}: {evidence}")
    click.echo(f"wrote {len(written)} files to {out_dir}/ (report: "
               f"{Path(out_dir) / written['report.html'].name}) "
               f"in {time.perf_counter() - t0:.1f} s")


def _print_summary(results, metrics=None):
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from softarm.io.reports import _paper_text
    from softarm.experiments.metrics import saturated_text

    table = Table(title=escape("mean task-space L2 error after the transient [mm]"))
    for col in ("data ID", "simulated", "paper", "actuator", "saturated ticks", "status"):
        table.add_column(col, justify="right" if col not in ("data ID", "status") else "left")
    for r, m in zip(results, metrics or [r.metrics() for r in results]):
        table.add_row(escape(r.label), f"{m['mean_task_mm']:.2f}", escape(_paper_text(r.label)),
                      f"{m['mean_actuator_mm']:.2f}", saturated_text(m["saturated_ticks"]),
                      "ok" if r.stable else escape(str(r.message)))
    Console().print(table)


@main.command()
@click.option("--controller", type=click.Choice(["ap", "pdfl"], case_sensitive=False),
              default="ap", show_default=True)
@click.option("--omega", default=1.0, show_default=True, type=OMEGA,
              help="Circle speed [rad/s] (> 0, at most 50).")
@click.option("--payload", "payload_kg", default=0.0, show_default=True,
              type=PAYLOAD, help="Payload mass [kg] (0 .. 2).")
@click.option("--loose/--rigid", default=True, show_default=True,
              help="Loosely attached (swinging) or rigid payload.")
@click.option("--duration", default=20.0, show_default=True, type=DURATION, help=DURATION_HELP)
@click.option("--seed", default=0, show_default=True, type=SEED, help="Random seed.")
@click.option("--rig", "rig", default="paper-rig", show_default=True,
              help="Truth plant: preset or TOML file (values over paper-rig).")
@click.option("--model", "model", default="nominal", show_default=True,
              help="Controllers' model: a preset, or an Arm TOML file (flat Arm keys, e.g. an "
                   "identified.toml; missing keys from the nominal preset).")
@click.option("--out", "out_dir", default="track-out", show_default=True,
              type=click.Path(file_okay=False))
@click.option("--path", "path", type=click.Choice(["circle", "figure8"]), default="circle",
              show_default=True, help="Tip path; figure8 (3-D) needs an N-section rig.")
@_log_format_option
def track(controller, omega, payload_kg, loose, duration, seed, rig, model, out_dir,
          path, log_format, log_precision):
    """Run one tracking scenario of the study with the same outputs as `softarm paper`.

    A rig with [[section]] tables (or the two-section preset) runs the N-section closed loop.
    The exit status is 1 when the run diverged (after its outputs are written).
    """
    from softarm._prewarm import compile_in_parallel
    from softarm.api import load_model, track as run_track
    from softarm.cli._options import log_precision_check
    from softarm.io.outputs import staged_dir

    log_precision = log_precision_check(log_format, log_precision)

    from softarm.experiments.multisection_study import is_multisection_rig
    if is_multisection_rig(rig):
        from softarm.cli.multisection import track_multisection
        return track_multisection(controller=controller, path=path, omega=omega,
                                  payload_kg=payload_kg, loose=loose, duration=duration,
                                  seed=seed, rig=rig, model=model, out_dir=out_dir,
                                  log_format=log_format, log_precision=log_precision)
    if path != "circle":
        raise click.BadParameter("the one-section study tracks the circle; figure8 needs an "
                                 "N-section rig (e.g. --rig two-section)", param_hint="--path")
    out_dir_option_check(out_dir)
    # a first-ever run (empty numba cache) compiles on two cores; nothing otherwise
    with compile_in_parallel(controller.lower(), "none" if payload_kg <= 0 else
                             "loose" if loose else "rigid"):
        _load_rig_option(rig)
        try:
            arm = load_model(model)
        except (OSError, ValueError) as exc:
            raise click.BadParameter(str(exc), param_hint="--model") from None
    try:
        res = run_track(controller, omega=omega, payload_kg=payload_kg, loose=loose,
                        duration=duration, seed=seed, rig=rig, model=arm)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    res.settings["model"] = model
    with staged_dir(out_dir, "softarm track") as stage:
        written = res.save(stage, log_format=log_format, log_precision=log_precision)
    results = res.runs
    _print_summary(results)
    click.echo(f"wrote {len(written)} files to {out_dir}/")
    if not results[0].stable:
        raise click.ClickException(f"{results[0].label} diverged: {results[0].message} (the "
                                   f"outputs in {out_dir}/ show the run up to there)")


@main.command()
@click.option("--omega", default=3.0, show_default=True, type=OMEGA,
              help="Circle speed [rad/s] (> 0, at most 50).")
@click.option("--payload", "payload_kg", default=0.5, show_default=True,
              type=PAYLOAD, help="Payload mass [kg] (0 .. 2).")
@click.option("--loose/--rigid", default=True, show_default=True)
@click.option("--samples", default=20, show_default=True, type=click.IntRange(min=1),
              help="Rigs drawn around the base rig.")
@click.option("--spread", default=0.1, show_default=True, type=SPREAD,
              help="Relative half-width of the uniform parameter factors (0 .. 0.9).")
@click.option("--duration", default=10.0, show_default=True, type=DURATION, help=DURATION_HELP)
@click.option("--seed", default=0, show_default=True, type=SEED, help="Random seed.")
@click.option("--jobs", default=2, show_default=True, type=click.IntRange(min=1),
              help="Worker processes of the local Dask cluster (1: in this process).")
@click.option("--rig", "rig", default="paper-rig", show_default=True)
@click.option("--out", "out_dir", default="robustness-out", show_default=True,
              type=click.Path(file_okay=False))
@SCHEDULER_OPTION
def robustness(omega, payload_kg, loose, samples, spread, duration, seed, jobs, rig, out_dir,
               scheduler):
    """Monte-Carlo robustness: AP and PDFL on many rigs drawn around a preset."""
    from softarm.api import run_robustness
    from softarm.io.outputs import staged_dir
    from softarm.experiments.sweep import EngineError

    out_dir_option_check(out_dir)
    _load_rig_option(rig)
    with _progress() as bar:
        task = bar.add_task("simulating", total=2 * samples)
        try:
            res = run_robustness(omega=omega, payload_kg=payload_kg, loose=loose,
                                 samples=samples, spread=spread, rig=rig,
                                 duration=duration, seed=seed, jobs=jobs, scheduler=scheduler,
                                 progress=lambda: bar.advance(task))
        except ValueError as exc:
            raise click.ClickException(str(exc)) from None
        except (ImportError, ConnectionError, OSError, TimeoutError, EngineError) as exc:
            raise engine_error(exc, scheduler) from None
    with staged_dir(out_dir, "softarm robustness") as stage:
        res.save(stage)
    _print_robustness(res.summary())
    click.echo(f"wrote {out_dir}/robustness.csv, robustness.parquet, robustness-summary.csv, "
               "robustness.json, robustness.png")


def _print_robustness(summary) -> None:
    """The robustness summary as a console table (one row per controller)."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    cols = [("samples", "rigs", "{:.0f}"), ("stable_runs", "stable", "{:.0f}"),
            ("unstable_fraction", "unstable", "{:.0%}"),
            ("median_task_mm_stable", "median", "{:.2f}"),
            ("p90_task_mm_stable", "p90", "{:.2f}"), ("max_task_mm_stable", "max", "{:.2f}"),
            ("saturated_ticks_median_stable", "sat. ticks", "{:.0f}")]
    table = Table(title=escape("mean task-space L2 error [mm] on the rigs where the controller "
                               "stayed stable (sat. ticks: median saturated ticks)"))
    table.add_column("controller")
    for _, head, _ in cols:
        table.add_column(escape(head), justify="right")
    for name, row in summary.iterrows():
        cells = []
        for key, _, fmt in cols:
            v = row.get(key)
            cells.append("-" if v is None or v != v else fmt.format(v))
        table.add_row(escape(str(name)), *cells)
    Console().print(table)


def _register_commands() -> None:
    # commands that live in their own modules (softarm/cli/)
    from softarm.cli.animate import animate
    from softarm.cli.calibrate import calibrate
    from softarm.cli.excite import excite
    from softarm.cli.identify import identify
    from softarm.cli.multisection import study
    from softarm.cli.rig import rig, run
    from softarm.cli.sweep import sweep
    from softarm.cli.validate import validate_kinematics

    for cmd in (calibrate, excite, identify, validate_kinematics, rig, run, animate, sweep,
                study):
        main.add_command(cmd)


_register_commands()

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
