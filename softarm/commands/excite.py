"""``softarm excite``: run an excitation programme on the simulated rig and write its log.

The programme (`softarm.excitation.Programme`) drives the simulated rig open loop
(`softarm.simulation.simulate_open_loop`: DAC, regulator dead time and lag, quantising encoders,
noisy pressure sensors). With ``--camera`` the log also gets tracker columns, made the way a
MicronTracker-class camera sees the arm (see `camera_track`), for ``softarm
validate-kinematics``.
"""

from __future__ import annotations

import math

import click
import numpy as np

from ._options import (EXCITE_DURATION, MAX_DURATION_S, MAX_EXCITE_SAMPLES, RATE, SEED,
                       FiniteFloat)

__all__ = ["excite", "camera_track", "TRACKER_POSE"]

_SIGNALS = {"chirp": "chirp", "multisine": "multisine", "steps": "step_train"}


def _rotation(axis, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


#: Pose of the simulated tracker: ``p_base = R @ p_tracker + t`` (R (3, 3), t (3,) [m]).
#: An arbitrary, documented pose (about 0.7 m from the arm, rotated about a skew axis) so that
#: a registration that ignored the frame could not pass by accident.
TRACKER_POSE = (_rotation((1.0, -2.0, 0.5), 2.0), np.array([0.35, -0.20, 0.60]))


def camera_track(t: np.ndarray, tip: np.ndarray, *, rate_hz: float, latency: float,
                 noise_std: float, seed: int, pose=TRACKER_POSE) -> np.ndarray:
    """Tracker columns (N, 3) [m] for a log: NaN except on rows where a camera frame arrives.

    Frames are captured every ``1 / rate_hz`` from t[0] (at the nearest log sample), show the
    tip where it was at capture, with Gaussian noise of ``noise_std`` per axis (seeded), in the
    tracker frame ``p_tracker = R^T (p_base - t)``; each frame is written on the row where it
    arrives, ``latency`` after capture (so a validation should find that delay).

    Parameters
    ----------
    t : (N,) float
        Uniform log times [s].
    tip : (N, 3) float
        True tip positions [m], arm base frame.
    rate_hz, latency, noise_std : float
        Frame rate [Hz], delay [s], noise [m] (a `softarm.sensing.Camera`'s fields).
    seed : int
        Seed of the noise draw.
    pose : (R (3, 3), t (3,))
        Tracker pose in the base frame.
    """
    dt = float(t[1] - t[0])
    if rate_hz * dt > 0.5:
        raise ValueError(f"camera rate {rate_hz:g} Hz is too close to the log rate "
                         f"{1 / dt:g} Hz for one frame per row")
    n = t.size
    lag = int(round(latency / dt))
    capture = np.unique(np.round(np.arange(0.0, t[-1] - t[0] + 1e-12, 1.0 / rate_hz) / dt)
                        .astype(np.int64))
    capture = capture[capture + lag < n]
    rot, trans = pose
    rng = np.random.default_rng([int(seed), 0xCA3E7A])   # independent of the rig's own draws
    seen = tip[capture] + rng.normal(0.0, noise_std, (capture.size, 3))
    out = np.full((n, 3), np.nan)
    out[capture + lag] = (seen - trans) @ rot     # R^T (p - t), row-wise
    return out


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
    from ..excitation import Programme
    from ..logs import ExperimentLog
    from ..plant import load_rig
    from ..simulation import simulate_open_loop

    if duration * rate > MAX_EXCITE_SAMPLES:
        raise click.BadParameter(
            f"--duration {duration:g} s at --rate {rate:g} Hz gives {duration * rate:.3g} "
            f"samples; at most {MAX_EXCITE_SAMPLES:.0e} (shorten --duration or lower --rate)",
            param_hint="--duration/--rate")
    try:
        rig = load_rig(rig_spec)
    except (ValueError, OSError) as exc:
        raise click.BadParameter(str(exc), param_hint="--rig") from None
    kind = _SIGNALS[signal]
    params = {}
    if kind == "multisine":
        # up to 20 tones, fewer when a short record has fewer harmonics of 1/duration in band
        available = math.floor(f1 * duration + 1e-9) - max(1, math.ceil(f0 * duration - 1e-9)) + 1
        if available < 1:
            raise click.ClickException(
                f"no harmonic of 1/duration = {1 / duration:g} Hz lies in {f0:g}-{f1:g} Hz; "
                "lengthen --duration or widen --f0/--f1")
        params["n_tones"] = min(20, available)
    try:
        prog = Programme(kind=kind, actuators="all" if actuator == "all" else int(actuator),
                         offset=offset * 1e3, amplitude=amplitude * 1e3,
                         band=(f0, f1) if kind != "step_train" else (0.05, 3.0),
                         duration=duration, sample_rate=rate, seed=seed, params=params)
        t, p = prog.sample()
    except ValueError as exc:
        raise click.ClickException(str(exc)) from None
    if t.size < 2:
        raise click.ClickException(f"--duration {duration:g} s at --rate {rate:g} Hz gives "
                                   f"{t.size} sample(s); need at least 2")
    try:
        res = simulate_open_loop(rig, t, p, seed=seed)
    except ValueError as exc:
        raise click.ClickException(f"cannot simulate on rig {rig_spec!r}: {exc}") from None
    cam = None
    extra_cam = None
    if camera:
        c = rig.camera
        try:
            cam = camera_track(res.t, res.tip_true, rate_hz=c.rate_hz, latency=c.latency,
                               noise_std=c.noise_std, seed=seed)
        except ValueError as exc:
            raise click.ClickException(str(exc)) from None
        rot, trans = TRACKER_POSE
        extra_cam = {"rate_hz": c.rate_hz, "latency_s": c.latency, "noise_std_m": c.noise_std,
                     "seed": seed, "R_base_from_tracker": rot.tolist(),
                     "t_base_from_tracker_m": trans.tolist(),
                     "convention": "p_base = R_base_from_tracker @ p_tracker + "
                                   "t_base_from_tracker_m; frames captured every 1/rate_hz, "
                                   "written latency_s later"}
    log = res.to_log(camera_xyz=cam)
    meta = dict(log.meta)
    extra = dict(meta.get("extra") or {})
    extra["programme"] = prog.as_dict()
    extra["excite_options"] = dict(click.get_current_context().params)
    if extra_cam is not None:
        extra["camera"] = extra_cam
    meta["extra"] = extra
    meta["rig"] = rig.name
    csv_path, json_path = ExperimentLog(log.data, meta).write(out)
    what = f"{signal} on actuator{'s 1-3' if actuator == 'all' else ' ' + actuator}"
    click.echo(f"wrote {csv_path} and {json_path}: {len(res.t)} samples at {rate:g} Hz, {what},"
               f" {offset:g} ± {amplitude:g} kPa, rig {rig.name}, seed {seed}"
               + (f", {int(np.sum(~np.isnan(cam[:, 0])))} tracker frames" if camera else ""))
    if not res.stable:
        raise click.ClickException(f"the simulated rig went {res.message}; the log was "
                                   f"written up to there")
