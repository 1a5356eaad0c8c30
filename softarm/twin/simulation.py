"""Sampled-data closed-loop simulation: controller at 1 kHz with zero-order hold, plant in between.

One control tick k (t_k = k dt) does, in this order, exactly what the rig loop does:

1. **sense** the plant state x(t_k): string-encoder counts -> compensated elongations
   (`sensing`), velocity by backward difference + low-pass, regulator pressure readings;
2. **control**: the controller's step from measurements and reference to forces, then
   force -> pressure against the realisable range (saturations counted);
3. **actuate**: DAC + regulator setpoint quantisation, into the dead-time line;
4. **advance** the plant over [t_k, t_k+1) with `substeps` classical RK4 steps (the regulator
   setpoint is piecewise constant on substep boundaries, so RK4 sees smooth inputs);
5. **check** for divergence: non-finite state, runaway hysteresis, elongation outside the
   rig's physical range. A failing check stops the run, keeps the log up to that tick and
   flags the result unstable, with the reason.

The whole loop runs in compiled code for the built-in controllers; a `PythonController` runs
the same compiled sense/actuate/advance kernels with a Python call per tick.

Default step: dt = 1 ms with one RK4 substep, justified by the refinement test
(tests/test_simulation.py: tip error < 10 µm against an 8x finer step on the loose-payload run).
"""

from __future__ import annotations

import math
import time
import numpy as np

from collections import namedtuple

from softarm._version import __version__
from softarm._jit import hot, inline
from softarm.control import CompiledController, Controller
from softarm.control._kernels import FEEDFORWARD_KIND, ctrl_workspace
from softarm.control.base import state_columns
from softarm.model.kinematics import tip_positions
from softarm.model.payloads import Payload
from .plant import NX, RigModel, initial_state, load_rig, plant_workspace, rest_state
from softarm.model.references import Circle, TaskPath, actuator_reference
from softarm.results import TimeResponse, json_default, loadable, stop_time
from .sensing import S_RES, sensed_counts, sensed_elongations, velocity_update
from .tick import (STATUS, Ctrl, Estimate, Plant, Ref, apply, command, control, estimate,
                   make_valves, sense)

__all__ = ["simulate", "TrackingResult", "STATUS", "SimulationDiverged", "TimeResponse"]

#: what one tick logs, one row per tick (see `TrackingResult` for the fields' meaning)
Log = namedtuple("Log", ["x", "qm", "qdm", "counts", "pm", "tau", "pcmd", "pset", "sat", "cs"])
#: per-tick inputs of a run: pressure-sensor noise [Pa], standard normals of the valves'
#: repeatability error, external tip force [N]; all (N, 3)
Inputs = namedtuple("Inputs", ["noise", "xi", "fdist"])
#: the tick's signals between stages: pressure readings, forces, commanded pressures,
#: setpoints (3,) and the last healthy plant state (NX,)
Signals = namedtuple("Signals", ["p_meas", "tau", "p_cmd", "p_set", "x_good"])


class SimulationDiverged(RuntimeError):
    """Raised by `TrackingResult.raise_if_unstable`."""


@inline
def _sim_estimate(sens, alpha, x, noise_k, first, est, p_meas):
    """`sense` then `estimate`, with the simulator's ideal sensors: an encoder of resolution 0
    reads the true q, a filter gain of 0 gives the true qd."""
    sense(sens, x, noise_k, est.counts, p_meas)
    ideal_q = sens[S_RES] <= 0.0
    if not ideal_q and alpha[1] > 0.0:
        estimate(sens, alpha, first, est)
        return
    if ideal_q:
        for i in range(3):
            est.q[i] = x[i]
    else:
        sensed_elongations(sens, est.counts, est.q)
    if alpha[1] <= 0.0:
        for i in range(3):
            est.qd[i] = x[3 + i]
    else:
        velocity_update(alpha, est.q, est.q_prev, est.qd, first)


@inline
def _tick_begin(sens, alpha, x, noise_k, k, est, sig, log):
    """Sense and estimate at tick k; log the state and what the host saw."""
    _sim_estimate(sens, alpha, x, noise_k, k == 0, est, sig.p_meas)
    for i in range(NX):
        log.x[k, i] = x[i]
    for i in range(3):
        log.qm[k, i] = est.q[i]
        log.qdm[k, i] = est.qd[i]
        log.counts[k, i] = est.counts[i]
        log.pm[k, i] = sig.p_meas[i]


@inline
def _tick_end(plant, valves, cfg, x, k, n_sat, cstate, inputs, sig, ws, log):
    """Log the control, then actuate and advance the plant over the period; returns a status."""
    for i in range(3):
        log.tau[k, i] = sig.tau[i]
    for i in range(cstate.shape[0]):
        log.cs[k, i] = cstate[i]
    if n_sat < 0:
        return 4
    nsub = int(cfg[1])
    status, _ = apply(plant, valves, x, sig.x_good, k * nsub, nsub, cfg[0] / nsub, sig.p_cmd,
                      inputs.xi[k], inputs.fdist[k], sig.p_set, ws)
    log.sat[k] = n_sat
    for i in range(3):
        log.pcmd[k, i] = sig.p_cmd[i]
        log.pset[k, i] = sig.p_set[i]
    return status


def _buffers():
    est = Estimate(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, dtype=np.int64))
    sig = Signals(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(NX))
    return est, sig


def _loop_work():
    """The scratch of one closed loop: (Estimate, Signals, PlantWork, controller scratch).

    Plain Python (as the other scratch constructors): the same arrays a compiled constructor
    would return, without its ~2.5 s of compilation on a first run.
    """
    est, sig = _buffers()
    # plant_workspace's Python function: compiled only where a kernel calls it
    return est, sig, plant_workspace.py_func(), ctrl_workspace()


@hot
def _closed_loop(plant, valves, sens, alpha, ctrl, cfg, ref, inputs, x, cstate, log, work):
    """The whole run in compiled code; returns (status, number of ticks logged).

    cfg = (dt [s], RK4 substeps per tick); work = `_loop_work()` (allocated by the caller:
    the loop itself allocates nothing, see `softarm._jit.hot`).
    """
    n = ref.q.shape[0]
    est, sig, ws, cwork = work
    dt = cfg[0]
    for k in range(n):
        _tick_begin(sens, alpha, x, inputs.noise[k], k, est, sig, log)
        n_sat = control(ctrl, cstate, k * dt, dt, est, ref, k, sig.tau, sig.p_cmd, cwork)
        status = _tick_end(plant, valves, cfg, x, k, n_sat, cstate, inputs, sig, ws, log)
        if status != 0:
            return status, k + 1
    return 0, n


#: the signals of a simulated tracking run, in the order of its table (`to_pandas`)
TRACKING_SIGNALS = ("q", "qd", "h", "p", "q_meas", "qd_meas", "counts", "p_meas", "tau",
                    "p_cmd", "p_set", "q_ref", "qd_ref", "p_ref", "tip_meas", "tip_true",
                    "payload_pos", "saturated", "ctrl_state")


class _SimulatedRun(TimeResponse):
    """How a run of the simulator ends (`simulate`, `simulate_open_loop`): `STATUS` texts,
    and the stop time of their checks (the plant's, 1-3, ran on the state after the tick's
    period; the controller's, 4, on the tick itself)."""

    _done_text = STATUS[0]
    _stop_word = "unstable"

    def _status_text(self, status: int) -> str:
        return STATUS.get(status, f"status {status}")

    def _stop_time(self, status: int) -> float:
        return stop_time(self.t, status, self.meta.get("dt", 1e-3), at_last_tick=status == 4)


@loadable
class TrackingResult(_SimulatedRun):
    """One closed-loop run: a `~softarm.results.TimeResponse` of one row per control tick.

    Signals (units and meaning in `softarm.results.SIGNALS`; N <= the planned number of ticks
    when the run stopped early): ``q``, ``qd``, ``h``, ``p`` (N, 3) true elongations [m],
    rates [m/s], hysteresis forces [N], pressures [Pa]; ``payload_pos`` (N, 3) [m]; ``q_meas``,
    ``qd_meas`` (N, 3) what the controller saw; ``counts`` (N, 3) encoder counts; ``p_meas``
    (N, 3) pressure readings [Pa]; ``tau`` (N, 3) commanded forces [N]; ``p_cmd`` (N, 3)
    commanded pressures [Pa]; ``p_set`` (N, 3) regulator setpoints [Pa]; ``saturated`` (N,)
    actuators saturated per tick; ``ctrl_state`` (N, n) controller state after the tick's
    update (the forces of tick k used the state of row k - 1; components
    ``ctrl_state_names``); ``q_ref``, ``qd_ref`` (N, 3), ``p_ref`` (N, 3) task-space
    reference [m]; ``tip_meas`` (N, 3) FK of the measured q (as the paper reports);
    ``tip_true`` (N, 3) FK of the true q. Each is an attribute too (``res.q_meas``).

    ``status`` is a `STATUS` code (0: completed); ``reason`` and ``t_stop`` say what failed
    and when.
    """

    @property
    def ctrl_state_names(self) -> tuple:
        """Names of the controller-state columns (the components of ``ctrl_state``)."""
        return self.components("ctrl_state") if "ctrl_state" in self else ()

    def raise_if_unstable(self) -> "TrackingResult":
        if not self.stable:
            raise SimulationDiverged(self.message)
        return self

    def metrics(self, transient: float | None = None) -> dict:
        """Error statistics (see `softarm.experiments.metrics.tracking_metrics`)."""
        from softarm.experiments.metrics import tracking_metrics
        return tracking_metrics(self, transient=transient)

    def to_log(self):
        """The run as an `ExperimentLog` (the rig's on-disk format, with the truth added)."""
        from softarm.io.logs import ExperimentLog

        meta, columns = self._log_columns()
        return ExperimentLog.from_arrays(self.t, meta=meta, **columns)

    def _log_columns(self) -> tuple[dict, dict]:
        # (meta, columns) of the log: to_log builds the ExperimentLog from them, save writes
        # them directly (softarm.io.logs.write_arrays: no DataFrame, so no pandas import)
        extra = {f"{n}": self.ctrl_state[:, j] for j, n in enumerate(self.ctrl_state_names)}
        meta = {"source": "simulated", "rig": self.meta.get("rig", {}).get("name", "sim"),
                "seed": self.meta.get("seed"), "softarm_version": __version__,
                "sample_rate_hz": 1.0 / self.meta.get("dt", 1e-3),
                "extra": {k: v for k, v in self.meta.items() if k not in ("seed",)}}
        columns = dict(p_cmd=self.p_cmd, p_meas=self.p_meas, q=self.q_meas, qd=self.qd_meas,
                       counts=self.counts.astype(float), q_ref=self.q_ref, tau=self.tau,
                       q_true=self.q, saturated=self.saturated.astype(float),
                       **self._payload_columns(), **extra)
        return meta, columns

    def _payload_columns(self) -> dict:
        # a loose payload's position (for the animation); nothing for none or rigid
        if self.meta.get("payload", {}).get("mode") != "loose":
            return {}
        return {f"payload_pos_{i + 1}": self.payload_pos[:, i] for i in range(3)}

    def save(self, directory, log_format: str = "parquet",
             log_precision: str | None = None) -> dict:
        """Write the log (``<label>.parquet``, or ``<label>.csv`` + ``<label>.json`` with
        ``log_format="csv"``; see docs/log-format.md) and ``<label>-metrics.json``.
        `log_precision`: as `softarm.io.logs.study_log_precision` (None: float32 Parquet).

        Returns the paths written: ``log``, ``metrics`` and, for CSV, ``csv`` and ``json``.
        (`to_npz` writes every signal losslessly, for `TimeResponse.load`.)
        """
        import json
        from pathlib import Path

        from softarm.io.logs import study_log_precision, write_arrays

        precision = study_log_precision(log_format, log_precision)
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        meta, columns = self._log_columns()
        # the file to_log().write would write, without the DataFrame
        log, side = write_arrays(d / self.label, self.t, columns, meta=meta, format=log_format,
                                 precision=precision)
        mpath = d / f"{self.label}-metrics.json"
        mpath.write_text(json.dumps({"label": self.label, "status": self.message,
                                     **self.metrics()}, indent=2, default=json_default))
        out = {"log": log, "metrics": mpath}
        if side is not None:
            out.update(csv=log, json=side)
        return out

    def animate(self, out, **kw):
        """Render the run as an MP4 or GIF (see `softarm.io.animate.animate` for the options)."""
        from softarm.io.animate import animate
        return animate(self, out, **kw)

    def plot(self, other: "TrackingResult | None" = None, *, signals=None):
        """The paper's tracking figure (l1, l2, l3; XY; XYZ) for this run (and `other`);
        with `signals`, those signals against time (`TimeResponse.plot`)."""
        if signals is not None:
            return TimeResponse.plot(self, signals)
        from softarm.io.reports import tracking_figure
        runs = [self] if other is None else [self, other]
        return tracking_figure(runs)


def simulate(controller: Controller, rig: "RigModel | str" = "paper-rig",
             path: TaskPath | None = None, *, payload: Payload | None = None,
             duration: float = 20.0, dt: float = 1e-3, substeps: int = 1, ramp: float = 2.0,
             disturbance=None, seed: int = 0, label: str | None = None,
             payload_jitter: float = 0.005, q0=None) -> TrackingResult:
    """Run one closed-loop tracking experiment on the simulated rig.

    Parameters
    ----------
    controller : Controller
        PDFL, AdaptivePassivity, or any PythonController (slower path).
    rig : RigModel or str
        The truth plant (preset name or TOML path); default ``paper-rig``.
    path : TaskPath
        Task-space path (default: the paper's circle at 1 rad/s).
    payload : Payload
        None, rigid or loose (default none).
    duration : float
        Simulated time [s].
    dt : float
        Control period [s] (1 ms: the paper's 1 kHz loop).
    substeps : int
        RK4 steps of the plant per control period.
    ramp : float
        Smooth start from rest onto the path [s].
    disturbance : callable or (N, 3) array, optional
        External tip force [N, base frame] per tick: an array, or f(t (N,)) -> (N, 3).
    seed : int
        Seeds the pressure-sensor noise and the initial swing of a loose payload.
    label : str
        Name of the run (default: the paper's code, e.g. ``AP-L2-3``).
    payload_jitter : float
        Standard deviation of the loose payload's initial horizontal offset [m] (seeded).
    q0 : (3,) float, optional
        Start the plant at rest at these elongations [m], held by the pressures that balance
        them (default: at rest under the lowest pressure the controller can command). Either
        way the reference starts from the elongations the encoders read at t = 0.

    Returns
    -------
    TrackingResult
        Flagged unstable (not raised) if the run diverged; the log is kept up to there.
    """
    rig = load_rig(rig)
    payload = payload if payload is not None else Payload.none()
    path = path if path is not None else Circle()
    if not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"duration must be > 0 [s] (got {duration!r})")
    if not (dt > 0 and substeps >= 1 and int(substeps) == substeps):
        raise ValueError(f"need dt > 0 [s] and an integer substeps >= 1 (got {dt!r}, {substeps!r})")
    substeps = int(substeps)
    t = tick_times(duration, dt)
    n = t.size
    rng = np.random.default_rng(seed)

    model = controller.model
    p_lo, p_hi = controller.p_range
    if q0 is None:
        # start at rest under the lowest pressure the controller can command
        p0 = np.full(3, max(p_lo, rig.regulator.p_min))
        x = initial_state(rig, payload, p0)
    else:
        q0 = np.ascontiguousarray(q0, dtype=float)
        if q0.shape != (3,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0 must be 3 finite elongations [m] (got {q0!r})")
        x, p0 = rest_state(rig, payload, q0)
    if payload.mode == "loose" and payload.mass > 0 and payload_jitter > 0:
        x[12:14] += rng.normal(0.0, payload_jitter, 2)
    # the reference starts from what the encoders read at t = 0, as on a rig
    ref = actuator_reference(model, path, t, q_start=first_measurement(rig, x), ramp=ramp)

    noise = np.ascontiguousarray(rng.normal(0.0, rig.pressure_sensor.noise_std, (n, 3)))
    if disturbance is None:
        fdist = np.zeros((n, 3))
    elif callable(disturbance):
        fdist = np.ascontiguousarray(disturbance(t), dtype=float)
    else:
        fdist = np.ascontiguousarray(disturbance, dtype=float)
    if fdist.shape != (n, 3):
        raise ValueError(f"disturbance must give shape ({n}, 3) [N] (got {fdist.shape})")

    plant, valves, sens, alpha, cfg, xi = _rig_setup(rig, payload, p0, dt, substeps, n, seed)
    ctrl = Ctrl(controller.kind if isinstance(controller, CompiledController) else -1,
                controller.params if isinstance(controller, CompiledController) else np.zeros(0),
                model.vector, np.array([model.piston_area, p_lo, p_hi]))
    inputs = Inputs(noise, xi, fdist)
    cstate = np.ascontiguousarray(controller.initial_state(), dtype=float)
    log = _new_log(n, cstate.size)
    refs = Ref(ref.q, ref.qd, ref.qdd)
    wall, cpu = time.perf_counter(), time.process_time()
    if isinstance(controller, CompiledController):
        status, n_done = _closed_loop(plant, valves, sens, alpha, ctrl, cfg, refs, inputs, x,
                                      cstate, log, _loop_work())
    else:
        status, n_done = _python_loop(controller, plant, valves, sens, alpha, ctrl, cfg, refs,
                                      inputs, x, cstate, log)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu

    k = n_done
    logs = log._asdict()
    xs = logs["x"][:k]
    qm = logs["qm"][:k]
    label = label or f"{controller.name}-{payload.label}-{_fmt(getattr(path, 'omega', 0))}"
    meta = {
        "label": label, "controller": controller.describe(), "rig": rig.to_dict(),
        "payload": payload.to_dict(), "path": path.describe(), "duration": duration, "dt": dt,
        "substeps": substeps, "ramp": ramp, "seed": seed, "softarm_version": __version__,
        "wall_time_s": wall, "cpu_time_s": cpu, "status": STATUS[status],
        "compiled": isinstance(controller, CompiledController),
    }
    signals = {
        "q": xs[:, 0:3].copy(), "qd": xs[:, 3:6].copy(), "h": xs[:, 6:9].copy(),
        "p": xs[:, 9:12].copy(), "q_meas": qm.copy(), "qd_meas": logs["qdm"][:k].copy(),
        "counts": logs["counts"][:k].copy(), "p_meas": logs["pm"][:k].copy(),
        "tau": logs["tau"][:k].copy(), "p_cmd": logs["pcmd"][:k].copy(),
        "p_set": logs["pset"][:k].copy(), "q_ref": ref.q[:k].copy(),
        "qd_ref": ref.qd[:k].copy(), "p_ref": ref.p[:k].copy(),
        "tip_meas": tip_positions(model.vector, np.ascontiguousarray(qm)),
        "tip_true": tip_positions(rig.arm.vector, np.ascontiguousarray(xs[:, 0:3])),
        "payload_pos": xs[:, 12:15].copy(), "saturated": logs["sat"][:k].copy(),
        "ctrl_state": logs["cs"][:k].copy()}
    return TrackingResult(
        t[:k], {name: signals[name] for name in TRACKING_SIGNALS}, meta=meta,
        status=int(status), reason=STATUS[status] if status else "",
        t_stop=stop_time(t[:k], status, dt, at_last_tick=status == 4),
        components={"ctrl_state": state_columns(controller, logs["cs"].shape[1])})



def tick_times(duration: float, dt: float = 1e-3) -> np.ndarray:
    """The times of a `simulate` run's ticks.

    Parameters
    ----------
    duration, dt : float
        Run length and control period [s], as given to `simulate`.

    Returns
    -------
    numpy.ndarray, shape (round(duration / dt),)
        ``k * dt`` [s], k = 0, 1, ...: the very values `simulate` samples the reference at
        (`softarm.model.references.path_reference` caches the IK under them).
    """
    return np.arange(int(round(duration / dt))) * dt


def first_measurement(rig: RigModel, x: np.ndarray) -> np.ndarray:
    """Elongations (3,) [m] the host reads from the encoders at plant state x (NX,)."""
    sens = rig.sensing.vector
    q = np.ascontiguousarray(x[0:3], dtype=float)
    if sens[S_RES] <= 0.0:
        return q.copy()
    counts = np.zeros(3, dtype=np.int64)
    sensed_counts(sens, q, counts)
    out = np.empty(3)
    sensed_elongations(sens, counts, out)
    return out


def _fmt(x: float) -> str:
    return f"{x:g}"


def _rig_setup(rig: RigModel, payload: Payload, p0, dt: float, substeps: int, n: int, seed: int):
    """Kernel arguments of the rig side of a run: Plant, Valves, sensing, filter, cfg, xi.

    The valves' repeatability noise comes from its own stream (seed, 1), drawn only when that
    error is on, so turning it on does not change the pressure-sensor noise.
    """
    plant = Plant(rig.arm.vector, rig.regulator.vector, rig.actuator.vector, payload.vector,
                  rig.limits_vector)
    valves = make_valves(rig.regulator, p0, dt / substeps)
    sensing = rig.sensing
    if rig.regulator.repeatability > 0:
        xi = np.random.default_rng([seed, 1]).standard_normal((n, 3))
    else:
        xi = np.zeros((n, 3))
    return (plant, valves, sensing.vector, sensing.alpha(dt), np.array([dt, float(substeps)]),
            xi)


def _new_log(n: int, ns: int):
    return Log(np.zeros((n, NX)), np.zeros((n, 3)), np.zeros((n, 3)),
               np.zeros((n, 3), dtype=np.int64), np.zeros((n, 3)), np.zeros((n, 3)),
               np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, dtype=np.int64), np.zeros((n, ns)))


def _python_loop(controller, plant, valves, sens, alpha, ctrl, cfg, ref, inputs, x, cstate, log):
    """The closed loop with a Python controller: the same compiled tick stages, one Python
    call per tick for the control law."""
    n = ref.q.shape[0]
    est, sig, ws, _ = _loop_work()
    dt = cfg[0]
    for k in range(n):
        _tick_begin(sens, alpha, x, inputs.noise[k], k, est, sig, log)
        tau = np.ascontiguousarray(controller.step(cstate, k * dt, dt, est.q.copy(), est.qd.copy(),
                                                   ref.q[k], ref.qd[k], ref.qdd[k]), dtype=float)
        if tau.shape != (3,):
            raise ValueError(f"{type(controller).__name__}.step must return 3 forces "
                             f"(got shape {tau.shape})")
        sig.tau[:] = tau
        n_sat = command(ctrl, sig.tau, sig.p_cmd)
        status = _tick_end(plant, valves, cfg, x, k, n_sat, cstate, inputs, sig, ws, log)
        if status != 0:
            return status, k + 1
    return 0, n


@loadable
class OpenLoopResult(_SimulatedRun):
    """An open-loop (pressure-programme) run on the simulated rig: a
    `~softarm.results.TimeResponse` with the signals ``q``, ``qd``, ``h``, ``p``, ``q_meas``,
    ``qd_meas``, ``counts``, ``p_meas``, ``p_cmd``, ``p_set`` and ``tip_true`` (as in
    `TrackingResult`)."""

    def to_log(self, camera_xyz=None):
        """As an `ExperimentLog`; `camera_xyz` (N, 3) with NaN rows adds tracker columns."""
        from softarm.io.logs import ExperimentLog

        cols = dict(p_cmd=self.p_cmd, p_meas=self.p_meas, q=self.q_meas, qd=self.qd_meas,
                    counts=self.counts.astype(float), q_true=self.q)
        if camera_xyz is not None:
            cols["cam"] = camera_xyz
        meta = {"source": "simulated", "rig": self.meta.get("rig", {}).get("name", "sim"),
                "seed": self.meta.get("seed"), "softarm_version": __version__,
                "sample_rate_hz": 1.0 / self.meta.get("dt", 1e-3), "extra": self.meta}
        return ExperimentLog.from_arrays(self.t, meta=meta, **cols)


def simulate_open_loop(rig: "RigModel | str", t, p_cmd, *, payload: Payload | None = None,
                       seed: int = 0, substeps: int = 1, disturbance=None,
                       initial_pressure=None) -> OpenLoopResult:
    """Drive the simulated rig with a pressure programme (e.g. a chirp) and record it.

    Parameters
    ----------
    rig : RigModel or str
        Truth plant (preset name, TOML path or RigModel).
    t : (N,) float
        Uniform sample times [s] starting at 0 (the loop period is t[1] - t[0]).
    p_cmd : (N, 3) float
        Commanded pressures [Pa] per sample (through the DAC/regulator chain).
    payload : Payload, optional
    seed : int
        Seeds the sensor noise.
    initial_pressure : (3,) float, optional
        Pressures the rig rests under at t = 0 (default p_cmd[0]).
    """
    rig = load_rig(rig)
    payload = payload if payload is not None else Payload.none()
    t = np.ascontiguousarray(t, dtype=float)
    p_cmd = np.ascontiguousarray(p_cmd, dtype=float)
    n = t.size
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise ValueError(f"substeps must be an integer >= 1 (got {substeps!r})")
    if n < 2 or p_cmd.shape != (n, 3):
        raise ValueError(f"need t (N,) with N >= 2 and p_cmd (N, 3) [Pa] (got {t.shape}, "
                         f"{p_cmd.shape})")
    dt = float(t[1] - t[0])
    if not np.allclose(np.diff(t), dt, rtol=1e-6, atol=1e-12):
        raise ValueError("t must be uniformly sampled for a simulated experiment")
    rng = np.random.default_rng(seed)
    p0 = np.asarray(initial_pressure if initial_pressure is not None else
                    np.clip(p_cmd[0], rig.regulator.p_min, rig.regulator.p_max), dtype=float)
    x = initial_state(rig, payload, p0)
    noise = np.ascontiguousarray(rng.normal(0.0, rig.pressure_sensor.noise_std, (n, 3)))
    fdist = (np.zeros((n, 3)) if disturbance is None
             else np.ascontiguousarray(disturbance, dtype=float))
    if fdist.shape != (n, 3):
        raise ValueError(f"disturbance must have shape ({n}, 3) [N] (got {fdist.shape})")
    plant, valves, sens, alpha, cfg, xi = _rig_setup(rig, payload, p0, dt, substeps, n, seed)
    # the closed loop with the pressure programme as a feed-forward "controller"; commanded
    # pressures are clipped by the chain itself, not by a controller
    area = rig.arm.piston_area
    ctrl = Ctrl(FEEDFORWARD_KIND, np.array([area]), rig.arm.vector,
                np.array([area, -np.inf, np.inf]))
    zeros = np.zeros((n, 3))
    log = _new_log(n, 0)
    status, k = _closed_loop(plant, valves, sens, alpha, ctrl, cfg, Ref(p_cmd, zeros, zeros),
                             Inputs(noise, xi, fdist), x, np.zeros(0), log, _loop_work())
    logs = [log.x, log.qm, log.qdm, log.counts, log.pm, log.pcmd, log.pset]
    xs = logs[0][:k]
    meta = {"rig": rig.to_dict(), "payload": payload.to_dict(), "dt": dt, "seed": seed,
            "substeps": substeps, "softarm_version": __version__, "status": STATUS[status]}
    signals = {
        "q": xs[:, 0:3].copy(), "qd": xs[:, 3:6].copy(), "h": xs[:, 6:9].copy(),
        "p": xs[:, 9:12].copy(), "q_meas": logs[1][:k].copy(), "qd_meas": logs[2][:k].copy(),
        "counts": logs[3][:k].copy(), "p_meas": logs[4][:k].copy(),
        "p_cmd": logs[5][:k].copy(), "p_set": logs[6][:k].copy(),
        "tip_true": tip_positions(rig.arm.vector, np.ascontiguousarray(xs[:, 0:3]))}
    return OpenLoopResult(t[:k].copy(), signals, meta=meta, status=int(status),
                          reason=STATUS[status] if status else "",
                          t_stop=stop_time(t[:k], status, dt, at_last_tick=status == 4))


__all__ += ["simulate_open_loop", "OpenLoopResult", "tick_times"]
