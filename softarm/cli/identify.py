"""``softarm identify``: fit the arm's dynamic parameters to experiment logs (paper §V-B)."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["identify"]


def _default_out(first: str) -> Path:
    from softarm.io.logs import log_stem

    p = Path(first)
    return p.parent / f"{log_stem(p)}-identification"


def _check_exists(path: str) -> None:
    from softarm.io.logs import find_log

    if find_log(path) is None:
        raise click.ClickException(f"log file {path} does not exist")


@click.command("identify")
@click.argument("logs", nargs=-1, required=True, metavar="LOG [LOG2 ...]")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Output folder [default: LOG-identification next to the first log].")
@click.option("--shared/--per-actuator", default=True, show_default=True,
              help="One stiffness and damping for all actuators, or one per actuator.")
@click.option("--no-hysteresis", is_flag=True,
              help="Leave Bouc–Wen hysteresis out (alpha = 0).")
@click.option("--piston-area", is_flag=True,
              help="Also estimate the effective piston area (poorly separable from m, K, D).")
@click.option("--regulator-lag", is_flag=True,
              help="Also estimate the regulator time constant (input p_cmd only).")
@click.option("--dead-time", is_flag=True,
              help="Also estimate the regulator dead time (input p_cmd only).")
@click.option("--input", "input_", type=click.Choice(["p_cmd", "p_meas"]), default="p_cmd",
              show_default=True,
              help="Drive the model with the commanded pressures (through the regulator "
                   "model) or the measured ones.")
@click.option("--initial-state", type=click.Choice(["equilibrium", "logged"]),
              default="equilibrium", show_default=True,
              help="Start at rest at static equilibrium under the first pressure, or at the "
                   "logged elongations.")
@click.option("--rig", "rig_spec", default=None,
              help="Rig preset or TOML file for the parameters not identified and the "
                   "regulator model [default: the log's metadata, else the paper's arm with "
                   "the paper-rig pressure chain].")
@click.option("--no-figures", is_flag=True, help="Do not render the PNG figures.")
def identify(logs, out, shared, no_hysteresis, piston_area, regulator_lag, dead_time, input_,
             initial_state, rig_spec, no_figures):
    """Identify mass, stiffness, damping (and Bouc–Wen hysteresis) from experiment logs.

    Simulation-error least squares: the model is driven by each log's pressures and its
    elongations are fitted to the logged ones, all logs jointly. Each LOG is an experiment
    log, CSV (with its JSON sidecar) or Parquet (docs/log-format.md).
    """
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
    from rich.markup import escape
    from rich.table import Table

    from softarm.experiments.identification import POOR_FIT_NRMSE
    from softarm.experiments.identification import identify as run_identification
    from softarm.io.logs import LogFormatError

    for path in logs:
        _check_exists(path)
    if input_ == "p_meas" and (regulator_lag or dead_time):
        raise click.ClickException("--regulator-lag and --dead-time need --input p_cmd: with "
                                   "p_meas the regulator is bypassed")
    base = None
    if rig_spec is not None:
        from softarm.twin.plant import load_rig
        try:
            base = load_rig(rig_spec)
        except (ValueError, OSError) as exc:
            raise click.ClickException(f"--rig {rig_spec}: {exc}") from None
    console = Console()
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task("reading logs and compiling …", total=None)

        def progress(info):
            # (the description is markup too, but holds only numbers and fixed words)
            stage = "standard errors" if info["stage"] == "covariance" else "fitting"
            bar.update(task, description=f"{stage}: {info['nfev']} evaluations, "
                                         f"{info['njev']} Jacobians, cost {info['cost']:.6g}")

        try:
            res = run_identification(
                list(logs), shared=shared, hysteresis=not no_hysteresis,
                piston_area=piston_area, regulator_lag=regulator_lag, dead_time=dead_time,
                input=input_, base=base, initial_state=initial_state, progress=progress)
        except (LogFormatError, ValueError, FileNotFoundError) as exc:
            raise click.ClickException(str(exc)) from None
    directory = Path(out) if out is not None else _default_out(logs[0])
    files = res.save(directory, figures=not no_figures)

    # (scipy's raw termination message stays in fit.json; the title says only whether it converged)
    state = "converged" if res.diagnostics.get("success") else "did NOT converge"
    table = Table(title=escape(f"identified parameters ({len(res.experiments)} log(s), input "
                               f"{input_}; {state})"))
    for col, just in (("parameter", "left"), ("estimate", "right"), ("± std. error", "right"),
                      ("(iid)", "right"), ("unit", "left"), ("initial", "right")):
        table.add_column(col, justify=just)
    for _, row in res.estimates.iterrows():
        table.add_row(escape(str(row["parameter"]) + (" [at bound]" if row["at_bound"] else "")),
                      f"{row['estimate']:.6g}", f"{row['std_error']:.3g}",
                      f"{row['std_error_iid']:.3g}", escape(str(row["unit"])),
                      f"{row['initial']:.6g}")
    console.print(table)
    fit = Table(title="fit quality (measured vs simulated elongation)")
    for col in ("log", "channel", "NRMSE", "VAF %", "RMSE [mm]", "offset [mm]",
                "residual lag-1 autocorr."):
        fit.add_column(escape(col), justify="left" if col in ("log", "channel") else "right")
    for _, row in res.fit.iterrows():
        fit.add_row(escape(str(row["experiment"])), escape(str(row["channel"])),
                    f"{row['nrmse']:.4f}" + (" poor" if row["poor"] else ""),
                    f"{row['vaf_percent']:.2f}", f"{1e3 * row['rmse_m']:.4f}",
                    f"{1e3 * row['offset_m']:+.3f}",
                    f"{row['lag1_autocorrelation']:.2f}")
    console.print(fit)
    poor = res.fit[res.fit["poor"]]
    if len(poor):
        worst_row = poor.loc[poor["nrmse"].idxmax()]
        hint = ("the actuators may differ: try --per-actuator" if shared else
                "try --regulator-lag, --dead-time, or check the log's units and rig")
        console.print("[yellow]" + escape(
            f"poor fit on {len(poor)} channel(s) (NRMSE above {POOR_FIT_NRMSE:g}; worst "
            f"{worst_row['experiment']} {worst_row['channel']}: NRMSE {worst_row['nrmse']:.2f}, "
            f"offset {1e3 * worst_row['offset_m']:+.2f} mm): the estimates are not trustworthy; "
            f"{hint}") + "[/yellow]")
    ratio = res.diagnostics["se_ratio_median"]
    console.print(escape("standard errors: autocorrelation-consistent (HAC, prewhitened "
                         f"Bartlett); they are {ratio:.2f}x the white-residual ones (median)"
                         + (" — the residuals are strongly autocorrelated: treat the iid "
                            "column as optimistic" if ratio > 2 else "")))
    worst = float(res.fit["lag1_autocorrelation"].max())
    if worst > 0.9:
        console.print("[yellow]" + escape(
            f"the residuals are far from white (lag-1 autocorrelation up to {worst:.2f}): the "
            "model misses something (try --per-actuator, --regulator-lag, --dead-time; see "
            "residuals.png) or the sensor noise is coloured; the standard errors allow for it "
            "only approximately") + "[/yellow]")
    console.print(escape(f"wrote {len(files)} files to {directory}: "
                         + ", ".join(sorted(p.name for p in files.values()))))
