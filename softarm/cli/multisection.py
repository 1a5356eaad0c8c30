"""N-section commands: ``softarm track --rig two-section`` (dispatched here from ``track``
when the rig has ``[[section]]`` tables) and ``softarm study multisection``."""

from __future__ import annotations

import time
from pathlib import Path

import click

from ._options import (DURATION, DURATION_HELP, LOG_PRECISION_OPTION, SEED, log_precision_check,
                       out_dir_option_check)

__all__ = ["track_multisection", "study", "multisection"]


def _load(rig: str, model: str):
    """(rig, model, model text) for the options, or a usage error naming the option."""
    from softarm.experiments.multisection_study import load_multisection_model
    from softarm.twin.multisection_sim import load_multisection_rig

    try:
        rig_model = load_multisection_rig(rig)
    except (OSError, ValueError) as exc:
        raise click.BadParameter(str(exc), param_hint="--rig") from None
    try:
        arm = load_multisection_model(model, rig_model)
    except (OSError, ValueError) as exc:
        raise click.BadParameter(str(exc), param_hint="--model") from None
    text = model
    if model == "nominal":
        text = ("two-section-nominal" if rig_model.name == "two-section"
                else f"the rig's own sections ({rig_model.name})")
    return rig_model, arm, text


def _summary(results, title: str) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table
    from softarm.experiments.metrics import saturated_text

    table = Table(title=escape(title))
    for col in ("data ID", "task [mm]", "task, true tip [mm]", "actuator [mm]",
                "saturated ticks", "status"):
        table.add_column(col, justify="left" if col in ("data ID", "status") else "right")
    for r in results:
        m = r.metrics()
        table.add_row(escape(r.label), f"{m['mean_task_mm']:.2f}",
                      f"{m['mean_task_true_mm']:.2f}", f"{m['mean_actuator_mm']:.2f}",
                      saturated_text(m["saturated_ticks"]), "ok" if r.stable else escape(r.message))
    Console().print(table)


def _write(scenarios, out_dir, *, rig_model, arm, duration, seed, jobs, log_format,
           settings, title, command, progress=None, log_precision=None):
    from softarm.experiments.multisection_study import run_scenarios, write_outputs
    from softarm.io.outputs import staged_dir

    with staged_dir(out_dir, command) as stage:
        try:
            results = run_scenarios(scenarios, rig=rig_model, model=arm, duration=duration,
                                    seed=seed, jobs=jobs, out_dir=stage,
                                    log_format=log_format, log_precision=log_precision,
                                    progress=progress)
        except ValueError as exc:
            raise click.ClickException(f"cannot simulate on rig {rig_model.name!r}: "
                                       f"{exc}") from None
        written = write_outputs(results, stage, settings=settings, title=title)
        n_runs = sum(1 for _ in (Path(stage) / "runs").iterdir())
    return results, len(written) + n_runs


def track_multisection(*, controller: str, path: str, omega: float, payload_kg: float,
                       loose: bool, duration: float, seed: int, rig: str, model: str,
                       out_dir: str, log_format: str, log_precision: str | None = None) -> None:
    """``softarm track`` on an N-section rig: one run, the outputs of a one-section track
    (run log with 3N columns per quantity, metrics, tracking figure, table, report).

    Exit status 1 when the run diverged (after its outputs are written).
    """
    from softarm.experiments.multisection_study import MSScenario

    out_dir_option_check(out_dir)
    if payload_kg > 0 and not loose:
        raise click.BadParameter("N-section rigs take loose payloads only (drop --rigid)",
                                 param_hint="--rigid")
    rig_model, arm, model_text = _load(rig, model)
    sc = MSScenario(controller.lower(), path, omega, payload_kg)
    settings = {"duration_s": duration, "seed": seed, "rig": rig_model.name,
                "model": model_text, "sections": rig_model.n_sections, "path": path}
    results, n = _write([sc], out_dir, rig_model=rig_model, arm=arm, duration=duration,
                        seed=seed, jobs=1, log_format=log_format,
                        log_precision=log_precision, settings=settings,
                        title=f"{rig_model.n_sections}-section tracking run {sc.label}",
                        command="softarm track")
    _summary(results, "mean L2 error after the transient [mm] (task: FK of the measured "
                      "elongations)")
    click.echo(f"wrote {n} files to {out_dir}/")
    if not results[0].stable:
        raise click.ClickException(f"{results[0].label} diverged: {results[0].message} (the "
                                   f"outputs in {out_dir}/ show the run up to there)")


@click.group()
def study() -> None:
    """Studies beyond the paper's (see `softarm paper` for the paper's own)."""


@study.command()
@click.option("--out", "out_dir", default="multisection-out", show_default=True,
              type=click.Path(file_okay=False), help="Output directory.")
@click.option("--duration", default=20.0, show_default=True, type=DURATION, help=DURATION_HELP)
@click.option("--seed", default=0, show_default=True, type=SEED,
              help="Base seed: run i takes seed + i for its pressure-sensor noise.")
@click.option("--jobs", default=2, show_default=True, type=click.IntRange(min=1),
              help="Worker processes.")
@click.option("--rig", "rig", default="two-section", show_default=True,
              help="Truth plant: an N-section preset (two-section) or rig file ([[section]] "
                   "tables).")
@click.option("--model", "model", default="nominal", show_default=True,
              help="Controllers' model: an N-section preset or rig file (its sections); "
                   "nominal = two-section-nominal for the two-section rig, else the rig's own.")
@click.option("--log-format", "log_format", type=click.Choice(["parquet", "csv"]),
              default="parquet", show_default=True,
              help="Run logs as one Parquet file each, or CSV + JSON sidecar.")
@LOG_PRECISION_OPTION
def multisection(out_dir, duration, seed, jobs, rig, model, log_format, log_precision):
    """AP against PDFL on a two-section arm: figure-eight and circle, 1 and 3 rad/s, free and
    with a loose 0.5 kg payload (16 runs); table, boxplot, tracking figures, HTML report."""
    from softarm.experiments.multisection_study import findings, multisection_scenarios

    log_precision = log_precision_check(log_format, log_precision)
    out_dir_option_check(out_dir)
    rig_model, arm, model_text = _load(rig, model)
    scenarios = multisection_scenarios()
    settings = {"duration_s": duration, "seed": seed, "rig": rig_model.name,
                "model": model_text, "sections": rig_model.n_sections, "jobs": jobs}
    t0 = time.perf_counter()
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn()) as bar:
        task = bar.add_task("simulating, logs and figures", total=len(scenarios))
        results, n = _write(scenarios, out_dir, rig_model=rig_model, arm=arm,
                            duration=duration, seed=seed, jobs=jobs, log_format=log_format,
                            log_precision=log_precision,
                            settings=settings,
                            title=f"AP vs PDFL on the {rig_model.n_sections}-section arm",
                            command="softarm study multisection",
                            progress=lambda r: bar.advance(task))
    _summary(results, "mean L2 error after the transient [mm] (task: FK of the measured "
                      "elongations)")
    for claim, holds, evidence in findings(results):
        click.echo(f"  [{'x' if holds else ' '}] {claim}: {evidence}")
    click.echo(f"wrote {n} files to {out_dir}/ (report: {Path(out_dir) / 'report.html'}) in "
               f"{time.perf_counter() - t0:.1f} s")
