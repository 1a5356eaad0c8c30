"""The Python API: one function per ``softarm`` command, each returning a result object.

- ``softarm paper``: :func:`paper`, returning :class:`StudyResult`
- ``softarm track``: :func:`track`, returning :class:`TrackResult`
- ``softarm excite``: :func:`excite`, returning :class:`ExcitationResult`
- ``softarm identify``: :func:`identify`, returning
  :class:`~softarm.experiments.identification.IdentificationResult`
- ``softarm validate-kinematics``: :func:`validate_kinematics`, returning :class:`KinematicsResult`
- ``softarm robustness``: :func:`run_robustness`, returning
  :class:`~softarm.experiments.robustness.RobustnessResult`
- ``softarm calibrate``: :func:`calibrate`, returning
  :class:`~softarm.experiments.calibration.CalibrationResult`
- ``softarm animate``: :func:`animate_run`, returning :class:`~softarm.io.animate.AnimationInfo`
- ``softarm rig serve --sim``: :func:`serve_sim`, returning :class:`~softarm.rig.server.RigProcess`
- ``softarm run``: :func:`rig_run`, returning :class:`RigRunResult`

Every result has ``to_pandas()`` (its main table), ``plot()`` (its main figure, a
`matplotlib.figure.Figure`) and ``save(directory)`` (the files the command writes, figures
included). The commands in ``softarm/cli/`` and ``softarm/cli/__init__.py`` only parse options,
call these functions and print; the functions take the same values in SI-style units (the
options' units: kPa for the excitation pressures as ``--offset``, rad/s, kg, s, Hz).

The top-level package exposes them lazily (``softarm.paper`` imports this module on first
use), and this module imports numpy only: the simulator, pandas and matplotlib are imported
when a function runs. Two names differ from their command because the package already has a
module of the command's name: ``softarm.experiments.robustness`` and ``softarm.io.animate`` are modules, so
the functions are :func:`run_robustness` and :func:`animate_run`.

Bad arguments raise `ValueError` (or `softarm.io.animate.AnimationError`, a `ValueError`) with
a message naming the argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .limits import MAX_DURATION_S, MAX_EXCITE_SAMPLES, TRANSIENT_S
from .results import MissingSignalError, TimeResponse

__all__ = ["paper", "track", "excite", "identify", "validate_kinematics", "run_robustness",
           "run_sweep", "calibrate", "animate_run", "serve_sim", "rig_run", "load_model", "StudyResult",
           "TrackResult", "ExcitationResult", "KinematicsResult", "RigRunResult",
           "TRANSIENT_S", "MAX_DURATION_S", "MAX_EXCITE_SAMPLES", "SIGNALS", "TimeResponse",
           "MissingSignalError"]

#: excitation signals: the command's name -> `softarm.experiments.excitation.Programme` kind
SIGNALS = {"chirp": "chirp", "multisine": "multisine", "steps": "step_train"}


# --------------------------------------------------------------------------- argument checks
def _check_pressure_band(offset_kpa: float, amplitude_kpa: float) -> None:
    """offset +- amplitude inside the regulators' range, said in kPa, the unit they are given
    in (`softarm.experiments.excitation.Programme` checks the same in Pa)."""
    from softarm.experiments.excitation import P_MAX, P_MIN

    lo, hi = offset_kpa - amplitude_kpa, offset_kpa + amplitude_kpa
    for value, bound, word, sign in ((lo, P_MIN / 1e3, "below the regulator minimum", "-"),
                                     (hi, P_MAX / 1e3, "above the regulator maximum", "+")):
        if (value < bound) if sign == "-" else (value > bound):
            raise ValueError(f"offset {sign} amplitude = {value:g} kPa is {word} {bound:g} kPa "
                             f"(offset {offset_kpa:g} kPa, amplitude {amplitude_kpa:g} kPa)")


def _check_range(name: str, value, lo: float, hi: float, *, lo_open: bool = False,
                 unit: str = "", why: str = "") -> float:
    """`value` as a float in [lo, hi] ((lo, hi] with `lo_open`), else a ValueError naming it."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number (got {value!r})") from None
    inside = math.isfinite(x) and (x > lo if lo_open else x >= lo) and x <= hi
    if not inside:
        u = f" {unit}" if unit else ""
        raise ValueError(f"{name} must be in {'(' if lo_open else '['}{lo:g}, {hi:g}]{u} "
                         f"(got {value!r})" + (f": {why}" if why else ""))
    return x


def _check_duration(duration) -> float:
    return _check_range("duration", duration, TRANSIENT_S, MAX_DURATION_S, lo_open=True,
                        unit="s", why=f"it must exceed the {TRANSIENT_S:g} s transient (2 s "
                        "start-up ramp + 1 s settling) that the error statistics leave out")


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or \
            not 0 <= int(seed) < 2**32:
        raise ValueError(f"seed must be an integer in [0, 2**32) (got {seed!r})")
    return int(seed)


def _check_jobs(jobs) -> int:
    if isinstance(jobs, bool) or not isinstance(jobs, (int, np.integer)) or int(jobs) < 1:
        raise ValueError(f"jobs must be an integer >= 1 (got {jobs!r})")
    return int(jobs)


def _check_scenario(omega, payload_kg) -> tuple[float, float]:
    return (_check_range("omega", omega, 0.0, 50.0, lo_open=True, unit="rad/s"),
            _check_range("payload_kg", payload_kg, 0.0, 2.0, unit="kg",
                         why="a chosen bound, 4 times the paper's heaviest payload (0.5 kg)"))


def _rig_text(rig) -> str:
    return rig if isinstance(rig, (str, Path)) else getattr(rig, "name", repr(rig))


def load_model(model="nominal"):
    """The controllers' model arm: a preset name, an Arm TOML file, or an `Arm`.

    Parameters
    ----------
    model : str, Path, Arm or RigModel
        A preset (``nominal``, ``paper-rig``, ``paper-rig-idealised``: that rig's arm), an
        Arm TOML file (flat Arm keys, e.g. an ``identified.toml``; missing keys from the
        ``nominal`` preset's arm), an `Arm`, or a `RigModel` (its arm).

    Returns
    -------
    Arm

    Raises
    ------
    ValueError, OSError
        If the file cannot be read or holds an invalid arm.
    """
    from softarm.model.parameters import Arm
    from softarm.twin.plant import PRESETS, RigModel

    if isinstance(model, Arm):
        return model
    if isinstance(model, RigModel):
        return model.arm
    if str(model) in PRESETS:
        return RigModel.preset(str(model)).arm
    return Arm.from_toml(model, base=RigModel.preset("nominal").arm)


# --------------------------------------------------------------------------- studies
@dataclass(eq=False)
class StudyResult:
    """Tracking runs of a study (`paper`), with the paper's figures, table and report.

    Attributes
    ----------
    runs : list of TrackingResult
        One per scenario, in the study's order (`softarm.experiments.study.paper_scenarios`).
    settings : dict
        What the study ran with (``duration_s``, ``seed``, ``rig``, ...); written to
        ``study.json`` and the report.
    """

    runs: list
    settings: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.runs)

    def __iter__(self):
        return iter(self.runs)

    def __getitem__(self, key):
        """A run by position or by its data ID (``study["AP-L5-3"]``)."""
        if isinstance(key, str):
            for r in self.runs:
                if r.label == key:
                    return r
            raise KeyError(f"no run {key!r}; runs: {', '.join(r.label for r in self.runs)}")
        return self.runs[key]

    @property
    def labels(self) -> list[str]:
        """The runs' data IDs (``AP-F-1``, ...)."""
        return [r.label for r in self.runs]

    def metrics(self) -> dict:
        """``{label: metrics}`` (see `softarm.experiments.metrics.tracking_metrics`; errors in mm)."""
        return {r.label: r.metrics() for r in self.runs}

    def table(self):
        """One row per run, next to the paper's Table II (`softarm.io.reports.study_table`)."""
        from softarm.io.reports import study_table
        return study_table(self.runs)

    def to_pandas(self):
        """The study's table (as `table`): one row per run, errors in mm."""
        return self.table()

    def orderings(self) -> list[tuple[str, bool, str]]:
        """The paper's qualitative claims, each ``(claim, holds, evidence)``."""
        from softarm.io.reports import orderings
        return orderings(self.runs)

    def plot(self):
        """The paper's Fig. 11: boxplots of the per-sample errors of every run."""
        from softarm.io.reports import boxplot_figure
        return boxplot_figure(self.runs)

    def save(self, directory, *, jobs: int = 1, save_runs: bool = True,
             log_format: str = "parquet", log_precision: str | None = None) -> dict:
        """Write what ``softarm paper`` writes into `directory` (created if needed).

        Files: ``fig-<scenario>.png``, ``boxplot.png``, ``table.md``, ``table.csv``,
        ``runs/<label>.parquet`` (or ``runs/<label>.csv|.json``; with `save_runs`),
        ``study.json`` and the self-contained ``report.html`` (`softarm.io.reports.write_study`).

        Parameters
        ----------
        directory : str or Path
            Output folder; files of the same names are overwritten.
        jobs : int
            Worker processes rendering the figures.
        save_runs : bool
            Also write every run's log.
        log_format : {"parquet", "csv"}
            Format of the run logs (docs/log-format.md).
        log_precision : {"float32", "float64"} or None
            Precision of their float columns but ``t``: None is float32 for Parquet, float64
            for CSV (`softarm.io.logs.study_log_precision`).

        Returns
        -------
        dict
            Name -> Path of every file written.
        """
        from softarm.io.reports import write_study
        from softarm.io.logs import study_log_precision

        log_precision = study_log_precision(log_format, log_precision)
        return write_study(self.runs, directory, settings=self.settings, jobs=_check_jobs(jobs),
                           save_runs=save_runs, log_format=log_format,
                           log_precision=log_precision)


class _OneRun:
    """`stable` and `message` of a result that wraps one simulated run (``self.run``)."""

    @property
    def stable(self) -> bool:
        """False if the run diverged (its log is kept up to there)."""
        return self.run.stable

    @property
    def message(self) -> str:
        return self.run.message


@dataclass(eq=False)
class TrackResult(_OneRun, StudyResult):
    """One tracking run (`track`): a one-run study whose table is the run's ticks.

    ``save`` writes what ``softarm track`` writes (the study's files for one run);
    ``to_pandas`` gives one row per control tick (`TrackingResult.to_pandas`, SI units, the
    columns' units in ``df.attrs["units"]``); ``plot`` the paper's tracking figure;
    ``animate`` a video of the run. ``run`` is the run itself, a
    `softarm.results.TimeResponse` (signals by name: ``result.run["q_meas"]``).
    """

    @property
    def run(self):
        """The `TrackingResult` of the run."""
        return self.runs[0]

    @property
    def label(self) -> str:
        return self.run.label

    def metrics(self) -> dict:
        """The run's error statistics (`softarm.experiments.metrics.tracking_metrics`; errors in mm)."""
        return self.run.metrics()

    def to_pandas(self):
        """One row per control tick, SI-unit columns named like the experiment-log format."""
        return self.run.to_pandas()

    def plot(self):
        """The paper's tracking figure: l1, l2, l3 against the reference, XY and XYZ."""
        return self.run.plot()

    def animate(self, out, **options):
        """Render the run as an MP4 or GIF (options of `animate_run`)."""
        return animate_run(self.run, out, **options)


def paper(*, duration: float = 20.0, seed: int = 0, jobs: int = 1, rig="paper-rig",
          model=None, scenarios=None,
          progress: Callable[[Any], None] | None = None) -> StudyResult:
    """Reproduce the paper's study (§V-D): 12 runs, AP and PDFL, two speeds, three payloads.

    Parameters
    ----------
    duration : float
        Simulated seconds per run [s], more than the 3 s transient, at most 600 s.
    seed : int
        Base seed: run i uses ``seed + i``.
    jobs : int
        Worker processes.
    rig : str, Path or RigModel
        Truth plant: a preset (``paper-rig``, the calibrated twin; ``paper-rig-idealised``;
        ``nominal``) or a rig TOML file.
    model : str, Path or Arm, optional
        The controllers' model (`load_model`; default the ``nominal`` preset's arm).
    scenarios : sequence of Scenario, optional
        Default `softarm.experiments.study.paper_scenarios`.
    progress : callable, optional
        Called with each finished `TrackingResult`.

    Returns
    -------
    StudyResult

    Raises
    ------
    ValueError
        On a bad argument, an unknown rig, or a rig that cannot be simulated (no static
        equilibrium, ...).
    """
    from softarm.twin.plant import load_rig
    from softarm.experiments.study import run_study

    duration, seed, jobs = _check_duration(duration), _check_seed(seed), _check_jobs(jobs)
    rig_model = load_rig(rig)
    arm = load_model(model) if model is not None else None
    try:
        runs = run_study(scenarios, rig=rig_model, model=arm, duration=duration, seed=seed,
                         jobs=jobs, progress=progress)
    except ValueError as exc:
        raise ValueError(f"cannot simulate on rig {_rig_text(rig)!r}: {exc}") from None
    return StudyResult(runs, {"duration_s": duration, "seed": seed, "rig": rig_model.name,
                              "jobs": jobs})


def track(controller: str = "ap", *, omega: float = 1.0, payload_kg: float = 0.0,
          loose: bool = True, duration: float = 20.0, seed: int = 0, rig="paper-rig",
          model="nominal") -> TrackResult:
    """Run one tracking scenario of the study (``softarm track``).

    Parameters
    ----------
    controller : {"ap", "pdfl"}
        Adaptive passivity or PD + feedback linearisation.
    omega : float
        Circle speed [rad/s] (> 0, at most 50; the paper's are 1 and 3).
    payload_kg : float
        Payload mass [kg] (0 .. 2; 0 = none).
    loose : bool
        Loosely attached (swinging) or rigid payload.
    duration : float
        Simulated seconds [s] (more than the 3 s transient, at most 600).
    seed : int
        Random seed (sensor noise, the payload's initial swing).
    rig : str, Path or RigModel
        Truth plant: preset or rig TOML file.
    model : str, Path or Arm
        The controllers' model (`load_model`), e.g. an ``identified.toml``.

    Returns
    -------
    TrackResult
        Check ``.stable``: a diverged run is returned, not raised, with its log up to there.

    Raises
    ------
    ValueError
        On a bad argument or a rig that cannot be simulated.
    """
    from softarm.twin.plant import load_rig
    from softarm.experiments.study import Scenario, run_study

    if str(controller).lower() not in ("ap", "pdfl"):
        raise ValueError(f"controller must be 'ap' or 'pdfl' (got {controller!r})")
    omega, payload_kg = _check_scenario(omega, payload_kg)
    duration, seed = _check_duration(duration), _check_seed(seed)
    rig_model = load_rig(rig)
    arm = load_model(model)
    sc = Scenario(str(controller).lower(), omega, payload_kg, loose=bool(loose))
    try:
        runs = run_study([sc], rig=rig_model, model=arm, duration=duration, seed=seed)
    except ValueError as exc:
        raise ValueError(f"cannot simulate on rig {_rig_text(rig)!r}: {exc}") from None
    model_text = model if isinstance(model, (str, Path)) else getattr(model, "name", "custom")
    return TrackResult(runs, {"duration_s": duration, "seed": seed, "rig": rig_model.name,
                              "model": str(model_text)})


# --------------------------------------------------------------------------- excitation
@dataclass(eq=False)
class ExcitationResult(_OneRun):
    """An excitation experiment on the simulated rig (`excite`): its log, ready to identify.

    Attributes
    ----------
    log : ExperimentLog
        The experiment log (the rig's format; the sidecar holds the programme, the rig and,
        with a camera, the tracker pose). `identify` and `validate_kinematics` take it as is.
    run : OpenLoopResult
        The simulator's arrays (true elongations, pressures, ...).
    programme : Programme
        The pressure programme that drove the rig.
    rig : RigModel
        The simulated rig.
    """

    log: Any
    run: Any
    programme: Any
    rig: Any


    @property
    def camera_frames(self) -> int:
        """Number of tracker frames in the log (0 without a camera)."""
        if not self.log.has("cam"):
            return 0
        return int(np.count_nonzero(~np.isnan(self.log.group("cam")[:, 0])))

    def to_pandas(self):
        """The log's table: one row per sample, SI units (`ExperimentLog.to_pandas`)."""
        return self.log.to_pandas()

    def plot(self):
        """Commanded and measured pressures [kPa] and measured elongations [mm] vs time."""
        from matplotlib.figure import Figure

        fig = Figure(figsize=(9, 5.5), layout="constrained")
        ax_p, ax_q = fig.subplots(2, 1, sharex=True)
        t = self.log.t
        colors = ("tab:orange", "tab:green", "tab:purple")
        for i, c in enumerate(colors):
            ax_p.plot(t, 1e-3 * self.log.p_cmd[:, i], color=c, lw=0.8, ls="--",
                      label=f"p_cmd_{i + 1}")
            ax_p.plot(t, 1e-3 * self.log.p_meas[:, i], color=c, lw=0.8, label=f"p_meas_{i + 1}")
            ax_q.plot(t, 1e3 * self.log.q[:, i], color=c, lw=0.8, label=f"q_{i + 1}")
        ax_p.set(ylabel="pressure [kPa]",
                 title=f"{self.programme.kind} on the simulated rig {self.rig.name}")
        ax_q.set(xlabel="t [s]", ylabel="elongation [mm]")
        for ax in (ax_p, ax_q):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, ncol=3, loc="upper right")
        return fig

    def save(self, path, *, figures: bool = True) -> dict:
        """Write the log (``LOG.csv`` + sidecar ``LOG.json``) and, with `figures`, ``LOG.png``.

        Parameters
        ----------
        path : str or Path
            The log file ``LOG.csv``; a folder (an existing one, or a name without a suffix)
            gets ``excitation.csv`` inside it.
        figures : bool
            Also render `plot` next to the log.

        Returns
        -------
        dict
            ``csv``, ``json`` (and ``png``) -> Path.
        """
        p = Path(path)
        if p.is_dir() or not p.suffix:
            p = p / "excitation.csv"
        p.parent.mkdir(parents=True, exist_ok=True)
        csv_path, json_path = self.log.write(p)
        out = {"csv": csv_path, "json": json_path}
        if figures:
            out["png"] = Path(csv_path).with_suffix(".png")
            self.plot().savefig(out["png"], dpi=110)
        return out


def excite(signal: str = "chirp", *, actuator="1", offset_kpa: float = 60.0,
           amplitude_kpa: float = 50.0, f0: float = 0.05, f1: float = 3.0,
           duration: float = 60.0, rate: float = 1000.0, rig="paper-rig", seed: int = 0,
           camera: bool = False, options: dict | None = None) -> ExcitationResult:
    """Run an excitation programme on the simulated rig (``softarm excite``).

    The programme drives the simulated rig open loop (`softarm.twin.simulation.simulate_open_loop`:
    DAC, regulator dead time and lag, quantising encoders, noisy pressure sensors). With
    `camera` the log also gets tracker columns, made the way a MicronTracker-class camera sees
    the arm (`softarm.twin.tracker.camera_track`), for `validate_kinematics`.

    Parameters
    ----------
    signal : {"chirp", "multisine", "steps"}
        Excitation signal.
    actuator : {1, 2, 3, "all"}
        Excited actuator (the others hold the offset).
    offset_kpa, amplitude_kpa : float
        Mean pressure and peak deviation from it [kPa].
    f0, f1 : float
        Lowest and highest frequency [Hz] (chirp sweep, multisine band; the steps ignore
        them).
    duration : float
        Length [s] (at most 600).
    rate : float
        Loop and log rate [Hz] (1 .. 10000; ``duration * rate`` at most 2e6 samples).
    rig : str, Path or RigModel
        Simulated rig: preset or rig TOML file (values over ``paper-rig``).
    seed : int
        Seed of every random draw (sensor noise, camera noise, multisine phases, step order).
    camera : bool
        Add tracker columns (``x_cam, y_cam, z_cam``) at the rig camera's rate.
    options : dict, optional
        Recorded in the sidecar as ``extra.excite_options`` (default: this call's arguments;
        the command records its own options).

    Returns
    -------
    ExcitationResult
        Check ``.stable``: a diverged run is returned with its log up to there.

    Raises
    ------
    ValueError
        On a bad argument, a programme outside the regulators' range, or a rig that cannot
        be simulated.
    """
    from softarm.experiments.excitation import Programme
    from softarm.io.logs import ExperimentLog
    from softarm.twin.plant import load_rig
    from softarm.twin.simulation import simulate_open_loop
    from softarm.twin.tracker import TRACKER_POSE, camera_track

    if signal not in SIGNALS:
        raise ValueError(f"signal must be one of {', '.join(sorted(SIGNALS))} (got {signal!r})")
    if str(actuator) not in ("1", "2", "3", "all"):
        raise ValueError(f"actuator must be 1, 2, 3 or 'all' (got {actuator!r})")
    actuator = str(actuator)
    offset_kpa = _check_range("offset_kpa", offset_kpa, 0.0, 1e6, unit="kPa")
    amplitude_kpa = _check_range("amplitude_kpa", amplitude_kpa, 0.0, 1e6, unit="kPa")
    _check_pressure_band(offset_kpa, amplitude_kpa)
    f0 = _check_range("f0", f0, 0.0, 1e4, lo_open=True, unit="Hz")
    f1 = _check_range("f1", f1, 0.0, 1e4, lo_open=True, unit="Hz")
    duration = _check_range("duration", duration, 0.0, MAX_DURATION_S, lo_open=True, unit="s")
    rate = _check_range("rate", rate, 1.0, 10000.0, unit="Hz")
    seed = _check_seed(seed)
    recorded = dict(options) if options is not None else {
        "signal": signal, "actuator": actuator, "offset_kpa": offset_kpa,
        "amplitude_kpa": amplitude_kpa, "f0": f0, "f1": f1, "duration": duration,
        "rate": rate, "rig": _rig_text(rig), "seed": seed, "camera": bool(camera)}
    if duration * rate > MAX_EXCITE_SAMPLES:
        raise ValueError(f"duration {duration:g} s at rate {rate:g} Hz gives "
                         f"{duration * rate:.3g} samples; at most {MAX_EXCITE_SAMPLES:.0e} "
                         "(shorten the duration or lower the rate)")
    rig_model = load_rig(rig)
    kind = SIGNALS[signal]
    params = {}
    if kind == "multisine":
        # up to 20 tones, fewer when a short record has fewer harmonics of 1/duration in band
        available = math.floor(f1 * duration + 1e-9) - max(1, math.ceil(f0 * duration - 1e-9)) + 1
        if available < 1:
            raise ValueError(
                f"no harmonic of 1/duration = {1 / duration:g} Hz lies in {f0:g}-{f1:g} Hz; "
                "lengthen duration (--duration) or widen f0/f1 (--f0/--f1)")
        params["n_tones"] = min(20, available)
    prog = Programme(kind=kind, actuators="all" if actuator == "all" else int(actuator),
                     offset=offset_kpa * 1e3, amplitude=amplitude_kpa * 1e3,
                     band=(f0, f1) if kind != "step_train" else (0.05, 3.0),
                     duration=duration, sample_rate=rate, seed=seed, params=params)
    t, p = prog.sample()
    if t.size < 2:
        raise ValueError(f"duration {duration:g} s at rate {rate:g} Hz gives "
                         f"{t.size} sample(s); need at least 2")
    try:
        res = simulate_open_loop(rig_model, t, p, seed=seed)
    except ValueError as exc:
        raise ValueError(f"cannot simulate on rig {_rig_text(rig)!r}: {exc}") from None
    cam = None
    extra_cam = None
    if camera:
        c = rig_model.camera
        cam = camera_track(res.t, res.tip_true, rate_hz=c.rate_hz, latency=c.latency,
                           noise_std=c.noise_std, seed=seed)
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
    extra["excite_options"] = recorded
    if extra_cam is not None:
        extra["camera"] = extra_cam
    meta["extra"] = extra
    meta["rig"] = rig_model.name
    return ExcitationResult(ExperimentLog(log.data, meta), res, prog, rig_model)


# --------------------------------------------------------------------------- identification
def identify(logs, **options):
    """Identify the arm's dynamic parameters from experiment logs (``softarm identify``).

    The same as `softarm.experiments.identification.identify` (see it for every option): simulation-error
    least squares, the model driven by each log's pressures and its elongations fitted to the
    logged ones, all logs jointly.

    Parameters
    ----------
    logs : ExperimentLog, ExcitationResult, str, Path, or a sequence of them
        The experiments (an `ExcitationResult` counts as its log).
    **options
        ``shared``, ``hysteresis``, ``piston_area``, ``regulator_lag``, ``dead_time``,
        ``input``, ``base`` (rig for the parameters not identified), ``initial_state``,
        ``progress``, ... as in `softarm.experiments.identification.identify`.

    Returns
    -------
    IdentificationResult
        ``to_pandas()`` gives the estimates, ``plot()`` the measured against the simulated
        elongations, ``save(dir)`` ``identified.toml`` and the rest.
    """
    from softarm.experiments.identification import identify as _identify

    if isinstance(logs, (ExcitationResult, str, Path)) or hasattr(logs, "meta"):
        logs = [logs]
    logs = [x.log if isinstance(x, ExcitationResult) else x for x in logs]
    return _identify(logs, **options)


# --------------------------------------------------------------------------- kinematics
class KinematicsResult:
    """A kinematic validation (`validate_kinematics`) with the rig whose arm gave the FK.

    Every attribute of the `softarm.experiments.validation.KinematicValidationResult` (``mean``, ``std``,
    ``rms``, ``max``, ``delay``, ``R``, ``t``, ``error``, ``summary()``, ...) is available
    here too.

    Attributes
    ----------
    validation : KinematicValidationResult
    rig : RigModel
        The rig whose arm gave the forward kinematics.
    """

    def __init__(self, validation, rig):
        self.validation = validation
        self.rig = rig

    def __getattr__(self, name):
        if name in ("validation", "rig"):   # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.validation, name)

    def __repr__(self) -> str:
        return f"KinematicsResult({self.validation.summary()!r}, rig={self.rig.name!r})"

    @property
    def rotation_deg(self) -> float:
        """Angle of the registration's rotation R [deg]."""
        r = self.validation.R
        return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))))

    def to_pandas(self):
        """The aligned samples: tracker and FK positions [m] and their error, per frame."""
        return self.validation.to_pandas()

    def plot(self):
        """The tip error over time and the two paths (`KinematicValidationResult.plot`)."""
        return self.validation.plot()

    def save(self, directory, *, figures: bool = True) -> list:
        """Write ``kinematic_validation.csv``, ``.json`` and, with `figures`, ``.png``."""
        return self.validation.save(directory, plot=figures)


def validate_kinematics(log, *, rig=None, delay: float | None = None) -> KinematicsResult:
    """Compare tracker positions with the forward kinematics of the logged elongations (§V-C).

    The tracker frame is registered onto the arm base (rigid least squares) and its latency
    estimated (`softarm.experiments.validation.validate_kinematics`).

    Parameters
    ----------
    log : str, Path, ExperimentLog or ExcitationResult
        A log with ``t``, ``q_1..3`` and tracker columns ``x_cam, y_cam, z_cam`` (e.g.
        ``excite(..., camera=True)``).
    rig : str, Path or RigModel, optional
        Rig whose arm gives the forward kinematics (default: the log's metadata, else
        ``paper-rig``).
    delay : float, optional
        Tracker latency [s] (default: estimated).

    Returns
    -------
    KinematicsResult

    Raises
    ------
    softarm.io.logs.LogFormatError
        If the log cannot be read or lacks the columns (a `ValueError`).
    ValueError
        If the rig in the log's sidecar is invalid, or too few tracker samples overlap.
    FileNotFoundError
        If the log file does not exist.
    """
    from softarm.twin.rig_description import rig_from_metadata
    from softarm.io.logs import ExperimentLog
    from softarm.twin.plant import RigModel, load_rig
    from softarm.experiments.validation import from_log

    name = "log"
    if isinstance(log, ExcitationResult):
        data = log.log
    elif isinstance(log, ExperimentLog):
        data = log
    else:
        p = Path(log)
        name = str(log)
        if not (p.is_file() or p.with_suffix(".csv").is_file()):
            raise FileNotFoundError(f"log file {log} does not exist")
        data = ExperimentLog.read(p, require=("t", "q", "cam"))
    if rig is not None:
        rig_model = load_rig(rig)
    else:
        try:
            rig_model = rig_from_metadata(data.meta) or RigModel.preset("paper-rig")
        except (ValueError, TypeError) as exc:
            # as identify does: a bad rig in the sidecar is the log's fault, said cleanly
            raise ValueError(f"{name}: the rig in the log's sidecar is not valid: {exc}; pass "
                             "--rig to use another") from None
    arm = rig_model.arm
    try:
        res = from_log(data, arm.tip_position, arm_length=arm.length0, delay=delay)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    return KinematicsResult(res, rig_model)


# --------------------------------------------------------------------------- robustness
def run_robustness(*, omega: float = 3.0, payload_kg: float = 0.5, loose: bool = True,
                   samples: int = 20, spread: float = 0.1, duration: float = 10.0,
                   seed: int = 0, jobs: int = 1, rig="paper-rig", model=None,
                   controllers=("ap", "pdfl"), progress: Callable[[], None] | None = None,
                   scheduler: str | None = None):
    """Monte-Carlo robustness (``softarm robustness``): every controller on many sampled rigs.

    Each sample scales the rig's stiffness, damping, mass, inertia, piston area and regulator
    lag by independent uniform factors in ``[1 - spread, 1 + spread]`` (seeded); see
    `softarm.experiments.robustness`.

    Parameters
    ----------
    omega : float
        Circle speed [rad/s].
    payload_kg : float
        Payload mass [kg].
    loose : bool
        Loosely attached (swinging) or rigid payload.
    samples : int
        Rigs drawn around the base rig.
    spread : float
        Relative half-width of the factors (0 .. 0.9).
    duration : float
        Simulated seconds per run [s] (more than the 3 s transient, at most 600).
    seed : int
        Seeds the rig draws (and the runs: rig i uses ``seed + i``).
    jobs : int
        Worker processes of the local Dask cluster (1 = in this process).
    rig : str, Path or RigModel
        The base rig.
    model : str, Path or Arm, optional
        The controllers' model (`load_model`; default ``nominal``).
    controllers : sequence of str
        Controllers to compare.
    progress : callable, optional
        Called with no argument after each run.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler to run on (see docs/sweeps.md).

    Returns
    -------
    RobustnessResult
        ``to_pandas()`` (one row per controller and rig), ``summary()``, ``plot()``,
        ``save(dir)``.
    """
    from softarm.twin.plant import load_rig
    from softarm.experiments.robustness import run_robustness as _run

    omega, payload_kg = _check_scenario(omega, payload_kg)
    spread = _check_range("spread", spread, 0.0, 0.9,
                          why="factors 1 +- spread must stay positive")
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise ValueError(f"samples must be an integer >= 1 (got {samples!r})")
    duration, seed, jobs = _check_duration(duration), _check_seed(seed), _check_jobs(jobs)
    rig_model = load_rig(rig)
    arm = load_model(model) if model is not None else None
    try:
        return _run(omega=omega, payload_kg=payload_kg, loose=bool(loose), samples=int(samples),
                    spread=spread, rig=rig_model, model=arm, duration=duration, seed=seed,
                    jobs=jobs, controllers=tuple(controllers), progress=progress,
                    scheduler=scheduler)
    except ValueError as exc:
        raise ValueError(f"cannot simulate on rig {_rig_text(rig)!r}: {exc}") from None


# --------------------------------------------------------------------------- sweeps
def run_sweep(spec, out=None, *, scheduler: str | None = None, workers: int | None = None,
              resume: bool = False, figures: bool = True, progress=None):
    """A sweep on the Dask engine (``softarm sweep``; see `softarm.experiments.sweep.run_sweep` and
    ``docs/sweeps.md``).

    Parameters
    ----------
    spec : str, Path, dict or SweepSpec
        A spec file (TOML), the same content as a dict, or a `SweepSpec`.
    out : str or Path, optional
        Output folder (None: nothing written until ``.save(dir)``).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler (default: a local cluster).
    workers : int, optional
        Worker processes of the local cluster (default one per core; 1 = in this process).
    resume, figures, progress
        As `softarm.experiments.sweep.run_sweep`.

    Returns
    -------
    SweepResult
        ``to_pandas()`` (one row per run), ``summary()`` (bootstrap CIs), ``plot()``,
        ``save(dir)``.
    """
    from softarm.experiments.sweep import SweepSpec, run_sweep as _run

    if isinstance(spec, dict):
        spec = SweepSpec.from_dict(spec, source="spec")
    if workers is not None:
        workers = _check_jobs(workers)
    return _run(spec, out, scheduler=scheduler, workers=workers, resume=bool(resume),
                figures=bool(figures), progress=progress)


# --------------------------------------------------------------------------- calibration
def calibrate(observed="paper", **options):
    """Fit a digital twin of a rig to an observed Table II (``softarm calibrate``).

    The same as `softarm.experiments.calibration.calibrate` (see it and ``docs/calibration.md``).

    Parameters
    ----------
    observed : str, Path, mapping or ObservedTable
        ``"paper"`` (the paper's Table II, shipped), a CSV with the columns of
        ``softarm paper``'s ``table.csv``, or ``{label: mean_task_mm or None}``.
    **options
        ``rig``, ``free``, ``hold_out``, ``duration``, ``jobs``, ``seed``, ``budget``,
        ``model``, ``polish``, ``progress`` as in `softarm.experiments.calibration.calibrate`.

    Returns
    -------
    CalibrationResult
        ``to_pandas()`` (observed against simulated cells), ``parameters()``, ``plot()``
        (convergence), ``save(dir)`` (``calibrated.toml`` and the report).
    """
    from softarm.experiments.calibration import calibrate as _calibrate
    return _calibrate(observed, **options)


# --------------------------------------------------------------------------- animation
def animate_run(source, out, **options):
    """Animate a run as an MP4 or a GIF (``softarm animate``).

    The same as `softarm.io.animate.animate`: the backbone, disks and actuators by forward
    kinematics of the logged elongations, the payload, the desired path, the tip's trail, the
    time and the current errors.

    Parameters
    ----------
    source : TrackResult, TrackingResult, ExperimentLog, str or Path
        The run, or the path of its log (``runs/<label>.csv``).
    out : str or Path
        ``.mp4`` (needs ``imageio-ffmpeg``, extra ``softarm[anim]``) or ``.gif``.
    **options
        ``speed``, ``fps``, ``width``, ``start``, ``end``, ``rig``, ``progress``.

    Returns
    -------
    AnimationInfo
    """
    from softarm.io.animate import animate

    if isinstance(source, TrackResult):
        source = source.run
    return animate(source, out, **options)


# --------------------------------------------------------------------------- rig
def _payload(payload_kg: float, loose: bool):
    from softarm.model.payloads import Payload

    if payload_kg <= 0:
        return Payload.none()
    return Payload.loose(payload_kg) if loose else Payload.rigid(payload_kg)


def serve_sim(rig="paper-rig", *, payload_kg: float = 0.0, loose: bool = True, seed: int = 0,
              dt: float = 1e-3, rate_hz: float = 1000.0, watchdog_s: float = 0.05,
              port: int = 0, host: str = "127.0.0.1", secret: bytes | None = None):
    """Serve the simulated rig over UDP in a child process (``softarm rig serve --sim``).

    Use it as a context manager (the server stops at the end of the block)::

        with softarm.serve_sim() as server:
            result = softarm.rig_run(server.url, duration=3.0)

    Parameters
    ----------
    rig : str, Path or RigModel
        Truth rig (preset or rig TOML file).
    payload_kg : float
        Payload hanging from the end plate [kg]; give `rig_run` the same value (the protocol
        cannot report it).
    loose : bool
        Loosely attached (swinging) or rigid payload.
    seed : int
        Seeds the sensor noise and the loose payload's initial swing.
    dt : float
        RK4 step of the simulated plant [s] (at most 2 ms and one tick period).
    rate_hz : float
        Default tick rate [Hz].
    watchdog_s : float
        Default watchdog [s]: longest gap between commands before the rig vents.
    port : int
        UDP port (0: any free port; see ``.url``).
    host : str
        Address to bind; a non-loopback one needs `secret`.
    secret : bytes, optional
        Shared secret (>= 16 bytes) authenticating every datagram.

    Returns
    -------
    softarm.rig.server.RigProcess
        ``.url``, ``.stop()`` (returns the server's statistics); a context manager.

    Raises
    ------
    RuntimeError
        If the server process does not start (e.g. the rig has no equilibrium).
    """
    import functools

    from .rig.server import spawn_server
    from .rig.sim_plant import SimPlant

    _, payload_kg = _check_scenario(1.0, payload_kg)
    _check_range("dt", dt, 1e-6, min(2e-3, 1.0 / rate_hz * (1 + 1e-9)), unit="s",
                 why="at most 2 ms (RK4 diverges from 2.5 ms on paper-rig) and one tick period")
    spec = str(rig) if isinstance(rig, Path) else rig
    factory = functools.partial(SimPlant, spec, _payload(payload_kg, bool(loose)),
                                seed=_check_seed(seed), dt=float(dt))
    kw = {"port": int(port), "host": host, "rate_hz": float(rate_hz),
          "watchdog_s": float(watchdog_s)}
    if secret is not None:
        kw["secret"] = secret
    return spawn_server(factory, **kw)


class RigRunResult(TrackResult):
    """A tracking run recorded on a rig (`rig_run`): a `TrackResult` plus the loop's timing.

    ``run`` is a `softarm.rig.experiment.RigTrackingResult` (the rig cannot report the truth:
    it has no ``q``, ``tip_true`` ... signals, and asking for one raises
    `softarm.results.MissingSignalError`). ``save`` writes what ``softarm run`` writes.
    """

    @property
    def timing(self) -> dict:
        """The loop's timing figures (`softarm.rig.experiment.timing_summary`)."""
        return self.run.timing

    def save(self, directory, **_ignored) -> dict:
        """Write ``softarm track``'s outputs plus ``timing.json`` into `directory`."""
        from .rig.experiment import _write_outputs
        return _write_outputs(self.run, Path(directory), self.settings, None)


def rig_run(url: str, controller: str = "ap", *, omega: float = 1.0, payload_kg: float = 0.0,
            loose: bool = True, duration: float = 20.0, out=None, model="nominal",
            rig_model="paper-rig", rate_hz: float = 1000.0, ramp: float = 2.0,
            watchdog_s: float = 0.05, label: str | None = None, realtime: bool = False,
            secret: bytes | None = None, cpu: int | None = None,
            print_fn: Callable[[str], None] | None = None) -> RigRunResult:
    """Track the paper's circle on a rig over UDP (``softarm run``).

    Parameters
    ----------
    url : str
        ``udp://HOST:PORT`` of the rig server (`serve_sim`'s ``.url``).
    controller : {"ap", "pdfl"}
    omega : float
        Circle speed [rad/s].
    payload_kg : float
        Payload on the rig [kg]: labels the run only; must match the rig's.
    loose : bool
        How the rig's payload is attached (label only).
    duration : float
        Run length [s] (wall time: the loop runs in real time).
    out : str or Path, optional
        Output folder, written during and after the run as ``softarm run --out`` does (the
        log streams to ``runs/<label>.csv``); None writes nothing (``save`` later).
    model : str, Path or Arm
        The controllers' model (`load_model`).
    rig_model : str, Path or RigModel
        The rig's sensing (encoder geometry, velocity filter).
    rate_hz : float
        Loop and rig rate [Hz].
    ramp : float
        Smooth start onto the path [s].
    watchdog_s : float
        Rig watchdog to request [s].
    label : str, optional
        Run name (default the paper's code, e.g. ``AP-F-1``).
    realtime : bool
        Opt in to SCHED_FIFO / mlockall.
    secret : bytes, optional
        The rig's shared secret.
    cpu : int, optional
        Pin the loop to this CPU.
    print_fn : callable, optional
        Status lines (default silent).

    Returns
    -------
    RigRunResult
        Whatever the stop reason: check ``.stable`` and ``.run.stop_reason``.

    Raises
    ------
    softarm.rig.base.RigError
        If the rig cannot be reached or refuses the session.
    ValueError
        On a bad argument or a path out of reach.
    """
    from softarm.control import make_controller
    from softarm.twin.plant import load_rig
    from softarm.model.references import Circle
    from .rig.experiment import run_experiment

    if str(controller).lower() not in ("ap", "pdfl"):
        raise ValueError(f"controller must be 'ap' or 'pdfl' (got {controller!r})")
    omega, payload_kg = _check_scenario(omega, payload_kg)
    arm = load_model(model)
    sensing = load_rig(rig_model)
    payload = _payload(payload_kg, bool(loose))
    result = run_experiment(url, make_controller(str(controller).lower(), arm),
                            Circle(omega=omega), payload, duration,
                            out, rig_model=sensing, rate_hz=rate_hz, ramp=ramp,
                            watchdog_s=watchdog_s, label=label, realtime=realtime,
                            print_fn=print_fn, cpu=cpu, secret=secret)
    settings = {"rig": url, "rig_model": sensing.name, "duration_s": duration,
                "rate_hz": rate_hz, "payload": payload.label,
                "source": "recorded"}
    return RigRunResult([result], settings)
