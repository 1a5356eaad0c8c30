"""``softarm validate-kinematics``: encoder forward kinematics against a tracker (§V-C)."""

from __future__ import annotations

import math
from pathlib import Path

import click
import numpy as np

__all__ = ["validate_kinematics"]


def _rotation_angle_deg(r: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))))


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
    from ..identification import rig_from_metadata
    from ..logs import ExperimentLog, LogFormatError, find_log, log_stem
    from ..plant import RigModel, load_rig
    from ..validation import from_log

    p = Path(log)
    if find_log(p) is None:
        raise click.ClickException(f"log file {log} does not exist")
    try:
        data = ExperimentLog.read(p, require=("t", "q", "cam"))
    except LogFormatError as exc:
        raise click.ClickException(str(exc)) from None
    if rig_spec is not None:
        try:
            rig = load_rig(rig_spec)
        except (ValueError, OSError) as exc:
            raise click.ClickException(f"--rig {rig_spec}: {exc}") from None
    else:
        try:
            rig = rig_from_metadata(data.meta) or RigModel.preset("paper-rig")
        except (ValueError, TypeError) as exc:
            # as identify does: a bad rig in the sidecar is the log's fault, said cleanly
            raise click.ClickException(f"{log}: the rig in the log's sidecar is not valid: "
                                       f"{exc}; pass --rig to use another") from None
    arm = rig.arm
    try:
        res = from_log(data, arm.tip_position, arm_length=arm.length0, delay=delay)
    except ValueError as exc:
        raise click.ClickException(f"{log}: {exc}") from None
    stem = log_stem(p)
    directory = Path(out) if out is not None else p.parent / f"{stem}-kinematics"
    files = res.save(directory, plot=True)
    click.echo(f"{res.summary()}  [rig {rig.name}, arm length L0 = {1e3 * arm.length0:.0f} mm]")
    click.echo(f"  rms {1e3 * res.rms:.2f} mm, max {1e3 * res.max:.2f} mm over "
               f"{res.error.size} tracker samples ({res.n_unused} outside the log)")
    click.echo(f"  tracker latency {1e3 * res.delay:.1f} ms"
               f" ({'estimated' if res.delay_estimated else 'given'}); registration: rotation "
               f"{_rotation_angle_deg(res.R):.2f} deg, translation "
               f"[{', '.join(f'{1e3 * x:.1f}' for x in res.t)}] mm")
    click.echo("wrote " + ", ".join(str(f) for f in files))
