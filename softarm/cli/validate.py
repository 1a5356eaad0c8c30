"""``softarm validate-kinematics``: encoder forward kinematics against a tracker (§V-C)."""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["validate_kinematics"]


@click.command("validate-kinematics")
@click.argument("log", metavar="LOG")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Output folder [default: LOG-kinematics next to the log].")
@click.option("--rig", "rig_spec", default=None,
              help="Rig preset or TOML file whose arm gives the forward kinematics "
                   "[default: the log's metadata, else paper-rig].")
@click.option("--delay", type=float, default=None,
              help="Tracker latency [s] [default: estimated].")
def validate_kinematics(log, out, rig_spec, delay):
    """Compare tracker positions with the forward kinematics of the logged elongations.

    LOG is an experiment log, CSV (with its JSON sidecar) or Parquet (docs/log-format.md).

    The tracker frame is registered onto the arm base (rigid least squares) and its latency
    estimated; prints the tip error as the paper does (mean ± std mm, % of arm length) and
    writes the aligned samples, the statistics and the figure.
    """
    from ..api import validate_kinematics as run_validation
    from softarm.io.logs import LogFormatError, find_log, log_stem
    from softarm.twin.plant import load_rig

    p = Path(log)
    if find_log(p) is None:
        raise click.ClickException(f"log file {log} does not exist")
    if rig_spec is not None:
        try:
            load_rig(rig_spec)
        except (ValueError, OSError) as exc:
            raise click.ClickException(f"--rig {rig_spec}: {exc}") from None
    try:
        res = run_validation(log, rig=rig_spec, delay=delay)
    except (LogFormatError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    rig, arm = res.rig, res.rig.arm
    stem = log_stem(p)
    directory = Path(out) if out is not None else p.parent / f"{stem}-kinematics"
    files = res.save(directory)
    click.echo(f"{res.summary()}  [rig {rig.name}, arm length L0 = {1e3 * arm.length0:.0f} mm]")
    click.echo(f"  rms {1e3 * res.rms:.2f} mm, max {1e3 * res.max:.2f} mm over "
               f"{res.error.size} tracker samples ({res.n_unused} outside the log)")
    click.echo(f"  tracker latency {1e3 * res.delay:.1f} ms"
               f" ({'estimated' if res.delay_estimated else 'given'}); registration: rotation "
               f"{res.rotation_deg:.2f} deg, translation "
               f"[{', '.join(f'{1e3 * x:.1f}' for x in res.t)}] mm")
    click.echo("wrote " + ", ".join(str(f) for f in files))
