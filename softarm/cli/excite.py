"""``softarm excite``: run an excitation programme on the simulated rig and write its log.

A thin shell over `softarm.api.excite` (the programme, the open-loop simulation and the
simulated tracker, `softarm.twin.tracker.camera_track`, live there).
"""

from __future__ import annotations

import click

from ._options import (EXCITE_DURATION, MAX_DURATION_S, MAX_EXCITE_SAMPLES, RATE, SEED,
                       FiniteFloat)
from softarm.twin.tracker import TRACKER_POSE, camera_track  # noqa: F401  (their former home)

__all__ = ["excite", "camera_track", "TRACKER_POSE"]

_SIGNALS = ("chirp", "multisine", "steps")


@click.command("excite")
@click.option("--signal", "signal", type=click.Choice(sorted(_SIGNALS)), default="chirp",
              show_default=True, help="Excitation signal.")
@click.option("--actuator", type=click.Choice(["1", "2", "3", "all"]), default="1",
              show_default=True, help="Excited actuator (the others hold the offset).")
@click.option("--offset", type=FiniteFloat(0.0, 1e6, unit="kPa"), default=60.0, show_default=True,
              help="Mean pressure [kPa].")
@click.option("--amplitude", type=FiniteFloat(0.0, 1e6, unit="kPa"), default=50.0, show_default=True,
              help="Peak deviation from the offset [kPa].")
@click.option("--f0", type=FiniteFloat(0.0, 1e4, lo_open=True, unit="Hz"), default=0.05, show_default=True,
              help="Lowest frequency [Hz] (chirp start, multisine band).")
@click.option("--f1", type=FiniteFloat(0.0, 1e4, lo_open=True, unit="Hz"), default=3.0, show_default=True,
              help="Highest frequency [Hz] (chirp end, multisine band).")
@click.option("--duration", type=EXCITE_DURATION, default=60.0, show_default=True,
              help=f"Length [s] (at most {MAX_DURATION_S:g}).")
@click.option("--rate", type=RATE, default=1000.0, show_default=True,
              help=f"Loop and log rate [Hz] (1 .. 10000; duration x rate at most "
                   f"{MAX_EXCITE_SAMPLES:.0e} samples).")
@click.option("--rig", "rig_spec", default="paper-rig", show_default=True,
              help="Rig preset name, or a TOML file giving the values that differ from "
                   "paper-rig.")
@click.option("--seed", type=SEED, default=0, show_default=True,
              help="Seed of every random draw (sensor noise, camera noise, multisine phases, "
                   "step order).")
@click.option("--camera", is_flag=True,
              help="Add tracker columns (x_cam, y_cam, z_cam) at the rig camera's rate.")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="Log to write (LOG.csv; the sidecar LOG.json goes next to it).")
def excite(signal, actuator, offset, amplitude, f0, f1, duration, rate, rig_spec, seed, camera,
           out):
    """Run an excitation programme on the simulated rig and write the experiment log."""
    from ..api import excite as run_excitation
    from softarm.twin.plant import load_rig

    if duration * rate > MAX_EXCITE_SAMPLES:
        raise click.BadParameter(
            f"--duration {duration:g} s at --rate {rate:g} Hz gives {duration * rate:.3g} "
            f"samples; at most {MAX_EXCITE_SAMPLES:.0e} (shorten --duration or lower --rate)",
            param_hint="--duration/--rate")
    try:
        load_rig(rig_spec)
    except (ValueError, OSError) as exc:
        raise click.BadParameter(str(exc), param_hint="--rig") from None
    try:
        res = run_excitation(signal, actuator=actuator, offset_kpa=offset, amplitude_kpa=amplitude,
                             f0=f0, f1=f1, duration=duration, rate=rate, rig=rig_spec, seed=seed,
                             camera=camera, options=dict(click.get_current_context().params))
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    written = [p for p in res.log.write(out) if p is not None]
    what = f"{signal} on actuator{'s 1-3' if actuator == 'all' else ' ' + actuator}"
    click.echo(f"wrote {' and '.join(map(str, written))}: {len(res.run.t)} samples at {rate:g} Hz, "
               f"{what}, {offset:g} ± {amplitude:g} kPa, rig {res.rig.name}, seed {seed}"
               + (f", {res.camera_frames} tracker frames" if camera else ""))
    if not res.stable:
        raise click.ClickException(f"the simulated rig went {res.message}; the log was "
                                   f"written up to there")
