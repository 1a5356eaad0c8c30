"""Dynamic parameter identification from experiment logs (paper §V-B).

The paper identifies m, K, D and the Bouc–Wen parameters by "constrained nonlinear least squares
of the sum-squared error" between measured and simulated elongations under a chirp. This module
does the same with *simulation error* (output error): the model is driven by the logged input
alone, from a known initial state, and its elongations are compared with the logged ones,

    minimise  sum_e sum_k sum_i ( q_model,i(t_k; theta, e) - q_log,i(t_k; e) )^2

over the chosen parameters theta, jointly over all experiments e, with
``scipy.optimize.least_squares`` (trust-region reflective, bounds).

Model of one experiment
    The rig's own plant (`softarm.plant.rk4_step`, one RK4 step per log sample, payload none)
    with the non-identified parameters from a base `Arm`. Input ``"p_cmd"``: the commanded
    pressures go through the rig's regulator chain exactly as on the rig (DAC and setpoint
    quantisation, clamping, dead time, first-order lag). Input ``"p_meas"``: the measured
    pressures are applied directly (averaged over each sample interval), which bypasses the
    regulator model but feeds sensor noise into the input.
Initial state
    At rest: q at static equilibrium under the first input pressure (``"equilibrium"``), or the
    logged q at t0 (``"logged"``); qd = 0, h = 0, pressure = the first input.
Parametrisation
    Strictly positive parameters as ``theta = ln(value / initial)``, the Bouc–Wen beta and
    gamma (any sign) as ``theta = value / 50 [1/m]`` and the dead time as ``value / 10 ms``,
    so that every theta is O(1) and a unit step in each changes the response comparably.
Jacobian
    Forward differences in theta; all columns (and all experiments) are simulated in one
    compiled, thread-parallel call.
Standard errors
    From the Jacobian at the optimum, ``cov = s^2 (J^T J)^-1`` with ``s^2 = SSR / (n - p)``
    (``std_error_iid``), and a heteroskedasticity-and-autocorrelation-consistent sandwich
    ``(J^T J)^-1 S (J^T J)^-1`` (``std_error``, the default; S by VAR(1) prewhitening, the
    Bartlett kernel at Andrews' AR(1) plug-in bandwidth, and recolouring). Simulation-error
    residuals are autocorrelated whenever the model is not exact or the sensor noise is
    coloured; the iid formula then understates the uncertainty, often by several times. Both are mapped to physical units by the chain rule of
    the parametrisation. See ``docs/identification.md`` for the caveats.
"""

from __future__ import annotations

import json
import math
import time
from collections import namedtuple
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np
import pandas as pd
import scipy.fft
import scipy.optimize

from ._version import __version__
from .actuation import R_TAU, R_TD, Actuator, Regulator
from .logs import ExperimentLog, LogFormatError, find_log
from .parameters import N_PARAMS, P_AEFF, P_D, P_HA, P_HB, P_HG, P_K, P_M, Arm
from .payloads import Payload
from .plant import NX, RigModel, equilibrium, plant_workspace, rk4_step
from .rig_description import rig_from_metadata
from .tick import Plant, apply, check, new_valves

__all__ = ["identify", "IdentificationResult", "Experiment", "ParameterSpec", "parameter_specs",
           "rig_from_metadata",
           "load_experiment", "simulate_response", "bench_identification", "INPUTS"]

from ._jit import hot, jit

#: input signals an identification can be driven by
INPUTS = ("p_cmd", "p_meas")
_INITIAL_STATES = ("equilibrium", "logged")

# Slots a parameter can write: the Arm.vector indices, then two regulator quantities.
S_TAU = N_PARAMS          # regulator first-order lag [s]
S_TD = N_PARAMS + 1       # regulator dead time [s]
N_SLOTS = N_PARAMS + 2

#: residual scale [m]: residuals are handed to the optimiser in mm so that costs are O(1)
_RES_SCALE = 1e-3
#: forward-difference step in the scaled parameters theta (all O(1))
_FD_STEP = 1e-6
#: elongation written after a simulation failed (non-finite, runaway hysteresis, out of
#: range): far from any data, so the optimiser sees a large but finite cost there
_FAIL_Q = 0.15
#: default divergence checks [m, m, N] (`softarm.plant.Limits` defaults)
_LIMITS = np.array([-0.05, 0.15, 150.0])
_MODE_REGULATED, _MODE_PRESSURE = 0, 1

_STATUS = {0: "ok", 1: "non-finite state", 2: "runaway hysteresis",
           3: "elongation out of range", 4: "no static equilibrium at t0"}


# --------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class ParameterSpec:
    """One identified parameter and how the optimiser sees it.

    Attributes
    ----------
    name : str
        As the `Arm` field (``mass``, ``stiffness``, ``hysteresis_beta``, ...), with ``_1.._3``
        for per-actuator values (``stiffness_2``); ``regulator_time_constant`` and
        ``regulator_dead_time`` for the pressure chain.
    unit : str
        SI unit.
    transform : {"log", "linear"}
        ``theta = ln(value / ref)`` or ``theta = value / ref``.
    ref : float
        Reference value of the transform (the initial value for "log", a typical magnitude for
        "linear").
    lower, upper : float
        Bounds on the physical value.
    slots : tuple of int
        Arm.vector indices (or `S_TAU`, `S_TD`) the value is written to.
    initial : float
        Initial value (inside the bounds).
    """

    name: str
    unit: str
    transform: str
    ref: float
    lower: float
    upper: float
    slots: tuple[int, ...]
    initial: float = math.nan

    def to_theta(self, value: float) -> float:
        return math.log(value / self.ref) if self.transform == "log" else value / self.ref

    def from_theta(self, theta):
        return self.ref * np.exp(theta) if self.transform == "log" else self.ref * theta

    def dvalue_dtheta(self, theta):
        """Chain-rule factor d value / d theta."""
        return self.ref * np.exp(theta) if self.transform == "log" else self.ref


# physical bounds: generous, only there to keep trial simulations physical
_BOUNDS = {
    "mass": (0.02, 50.0),
    "stiffness": (1.0, 1e5),
    "damping": (0.01, 1e5),
    "hysteresis_alpha": (1e-4, 1e4),
    "hysteresis_beta": (-2000.0, 2000.0),
    "hysteresis_gamma": (-2000.0, 2000.0),
    "piston_area": (1e-6, 1e-1),
    "regulator_time_constant": (1e-4, 2.0),
    "regulator_dead_time": (0.0, 0.2),
}
_LINEAR_REF = {"hysteresis_beta": 50.0, "hysteresis_gamma": 50.0, "regulator_dead_time": 0.01}


def parameter_specs(initial: Arm, regulator: Regulator, *, shared: bool = True,
                    hysteresis: bool = True, piston_area: bool = False,
                    regulator_lag: bool = False, dead_time: bool = False,
                    bounds: Mapping[str, tuple[float, float]] | None = None
                    ) -> list[ParameterSpec]:
    """The parameters an identification with these options estimates, with their transforms.

    Parameters
    ----------
    initial : Arm
        Initial values of the arm parameters (shared ones start at the actuators' mean).
    regulator : Regulator
        Initial regulator time constant and dead time.
    shared, hysteresis, piston_area, regulator_lag, dead_time : bool
        As in `identify`.
    bounds : mapping, optional
        ``{name: (lower, upper)}`` physical bounds replacing the defaults; a name may be a
        base name (``stiffness``) for all its actuators.

    Returns
    -------
    list of ParameterSpec
    """
    bounds = dict(bounds or {})
    known = set(_BOUNDS) | {f"{b}_{i}" for b in ("stiffness", "damping") for i in (1, 2, 3)}
    unknown = sorted(set(bounds) - known)
    if unknown:
        raise ValueError(f"bounds given for unknown parameter(s) {unknown}; known: "
                         f"{sorted(known)}")
    units = dict(Arm._UNITS, regulator_time_constant="s", regulator_dead_time="s")
    out: list[ParameterSpec] = []

    def add(name, base, value, slots):
        lo, hi = bounds.get(name, bounds.get(base, _BOUNDS[base]))
        if not lo < hi:
            raise ValueError(f"bounds of {name} must satisfy lower < upper (got {lo!r}, {hi!r})")
        value = float(value)
        if base in _LINEAR_REF:
            transform, ref = "linear", _LINEAR_REF[base]
        else:
            if lo <= 0:
                raise ValueError(f"lower bound of {name} must be > 0 [{units[base]}] "
                                 f"(got {lo!r}): it is a positive parameter")
            transform = "log"
        # a start outside (or on) the bounds would be infeasible for the optimiser
        span = hi - lo
        value = min(max(value, lo + 1e-6 * span if transform == "linear" else lo * 1.000001),
                    hi - 1e-6 * span if transform == "linear" else hi / 1.000001)
        if transform == "log":
            ref = value
        out.append(ParameterSpec(name, units[base], transform, ref, lo, hi, tuple(slots),
                                 value))

    add("mass", "mass", initial.mass, [P_M])
    for base, slot in (("stiffness", P_K), ("damping", P_D)):
        values = getattr(initial, base)
        if shared:
            add(base, base, np.mean(values), [slot, slot + 1, slot + 2])
        else:
            for i in range(3):
                add(f"{base}_{i + 1}", base, values[i], [slot + i])
    if hysteresis:
        alpha = initial.hysteresis_alpha if initial.hysteresis_alpha > 0 else 1.0
        add("hysteresis_alpha", "hysteresis_alpha", alpha, [P_HA])
        add("hysteresis_beta", "hysteresis_beta", initial.hysteresis_beta, [P_HB])
        add("hysteresis_gamma", "hysteresis_gamma", initial.hysteresis_gamma, [P_HG])
    if piston_area:
        add("piston_area", "piston_area", initial.piston_area, [P_AEFF])
    if regulator_lag:
        tau = regulator.time_constant if regulator.time_constant > 0 else 0.02
        add("regulator_time_constant", "regulator_time_constant", tau, [S_TAU])
    if dead_time:
        add("regulator_dead_time", "regulator_dead_time", regulator.dead_time, [S_TD])
    return out


# --------------------------------------------------------------------------- experiments
@dataclass(frozen=True, eq=False)
class Experiment:
    """One logged experiment, prepared for identification.

    Attributes
    ----------
    name : str
        Label (the log's file stem).
    t : (N,) float
        Sample times [s], uniform.
    p_cmd : (N, 3) float
        Commanded pressures [Pa] (NaN-free; zeros if the log has none and ``input="p_meas"``).
    p_meas : (N, 3) float or None
        Measured pressures [Pa], if logged.
    q : (N, 3) float
        Logged elongations [m] (the fitted output).
    input : {"p_cmd", "p_meas"}
        Which signal drives the model.
    regulator : Regulator
        The pressure chain of the rig that recorded it (from the log's metadata, else the
        base rig's).
    meta : dict
        The log's sidecar metadata.
    """

    name: str
    t: np.ndarray
    p_cmd: np.ndarray
    p_meas: np.ndarray | None
    q: np.ndarray
    input: str
    regulator: Regulator
    meta: dict = field(default_factory=dict)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])

    @property
    def p0(self) -> np.ndarray:
        """Pressure [Pa] (3,) the arm rests under at t0, as `simulate_open_loop` assumes."""
        if self.input == "p_meas":
            return self.p_meas[0].copy()
        reg = self.regulator
        return np.clip(self.p_cmd[0], reg.p_min, reg.p_max)

    @property
    def input_pressure(self) -> np.ndarray:
        return self.p_meas if self.input == "p_meas" else self.p_cmd


def load_experiment(log: "ExperimentLog | str | Path", input: str = "p_cmd",
                    regulator: Regulator | None = None) -> Experiment:
    """Read a log (or take an `ExperimentLog`) and prepare it for identification.

    Parameters
    ----------
    log : ExperimentLog, str or Path
        The experiment; a path is read with ``require=("t", input, "q")``.
    input : {"p_cmd", "p_meas"}
        Signal that drives the model.
    regulator : Regulator, optional
        Pressure chain to use when the log's metadata describes none (default: the
        ``paper-rig`` preset's).

    Raises
    ------
    LogFormatError
        If the file lacks a needed column or is malformed (the message names file and column).
    ValueError
        If the time column is not uniformly sampled or has fewer than 10 samples.
    """
    if input not in INPUTS:
        raise ValueError(f"input must be one of {INPUTS} (got {input!r})")
    if isinstance(log, ExperimentLog):
        where = str(log.meta.get("path", "log"))
        for group in ("t", input, "q"):
            if not log.has(group):
                raise LogFormatError(f"{where}: identification with input={input!r} needs the "
                                     f"columns of group {group!r}, which the log lacks")
        name = str(log.meta.get("name", "experiment"))
    else:
        path = Path(log)
        if find_log(path) is None:   # NAME, NAME.csv or NAME.parquet
            raise FileNotFoundError(f"log file {path} does not exist")
        log = ExperimentLog.read(path, require=("t", input, "q"))
        where, name = str(path), path.stem
    t = log.t
    if t.size < 10:
        raise ValueError(f"{where}: an identification needs at least 10 samples "
                         f"(got {t.size})")
    dt = np.diff(t)
    if not np.allclose(dt, dt[0], rtol=1e-6, atol=1e-9):
        i = int(np.argmax(np.abs(dt - dt[0])))
        raise ValueError(f"{where}: column 't' must be uniformly sampled for a simulation-error "
                         f"fit (step {dt[i]!r} s at sample {i + 1} vs {dt[0]!r} s)")
    rig = rig_from_metadata(log.meta)
    reg = rig.regulator if rig is not None else (regulator or RigModel.preset("paper-rig")
                                                 .regulator)
    p_meas = log.p_meas if log.has("p_meas") else None
    p_cmd = log.p_cmd if log.has("p_cmd") else np.zeros((t.size, 3))
    return Experiment(name=name, t=t - t[0], p_cmd=p_cmd, p_meas=p_meas, q=log.q, input=input,
                      regulator=reg, meta=dict(log.meta))


# --------------------------------------------------------------------------- kernels
@jit
def _simulate(plant, td, mode, dt, u, p0, q0, use_q0, out):
    """Model elongations out (N, 3) [m] at the log samples; returns a status (0 = ok).

    The rig side of the shared tick (`softarm.tick`), one plant step per log sample:
    mode 0: u (N, 3) are the commanded pressures, through `tick.apply` (DAC and regulator,
    the valves' deterministic static errors, dead time td [s] -- a fractional delay blends
    the two neighbouring samples exactly as the simulator does -- and the regulator lag).
    mode 1: u are the actual pressures, applied as their mean over each sample interval.
    out[k] is the state before the step from t_k, as the rig samples its encoders.
    """
    n = u.shape[0]
    x = np.zeros(NX)
    q = np.zeros(3)
    if use_q0:
        for i in range(3):
            q[i] = q0[i]
    elif not equilibrium(plant.arm, plant.act, plant.pay, p0, q):
        for j in range(n):
            for i in range(3):
                out[j, i] = _FAIL_Q
        return 4
    for i in range(3):
        x[i] = q[i]
        x[9 + i] = p0[i]
    valves = new_valves(p0, td if mode == 0 else 0.0, dt)
    scratch = (np.zeros(NX), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    return _run(plant, valves, mode, dt, u, x, plant_workspace(), scratch, out)


@hot
def _run(plant, valves, mode, dt, u, x, ws, scratch, out):
    """The time loop of `_simulate` from state x (NX,); allocation-free (`softarm._jit.hot`).

    scratch = (x_good (NX,), f_tip, xi, p_set, ps (3,)), all zero on entry.
    """
    x_good, f_tip, xi, p_set, ps = scratch
    n = u.shape[0]
    status = 0
    k = 0
    for k in range(n):
        for i in range(3):
            out[k, i] = x[i]
        if mode == 0:
            status, _ = apply(plant, valves, x, x_good, k, 1, dt, u[k], xi, f_tip, p_set, ws)
        else:
            kn = k + 1 if k + 1 < n else k
            for i in range(3):
                ps[i] = 0.5 * (u[k, i] + u[kn, i])
            rk4_step(plant.arm, plant.reg, plant.act, plant.pay, x, ps, f_tip, dt, ws)
            status = check(x, plant.limits)
        if status != 0:
            break
    if status != 0:
        for j in range(k + 1, n):
            for i in range(3):
                out[j, i] = _FAIL_Q
    return status


#: the experiments of one identification, stacked (see `_simulate_batch`)
_Stack = namedtuple("_Stack", "modes dts u offsets p0 q0")


@nb.njit(cache=True, error_model="numpy", parallel=True)
def _simulate_batch(arms, regs, tds, stack, use_q0, act, pay, limits, out, status):
    """All (parameter column c, experiment e) simulations, in parallel.

    arms (C, N_PARAMS), regs (C, E, N_REG), tds (C, E) [s], `stack` the experiments
    (`_Stack`: modes (E,), dts (E,) [s], u (Ntot, 3) inputs of all experiments stacked, offsets
    (E + 1,) their row ranges, p0, q0 (E, 3)), out (C, Ntot, 3), status (C, E).
    """
    modes, dts, u, offsets, p0, q0 = stack
    n_c = arms.shape[0]
    n_e = modes.shape[0]
    for idx in nb.prange(n_c * n_e):
        c = idx // n_e
        e = idx % n_e
        a = offsets[e]
        b = offsets[e + 1]
        plant = Plant(arms[c], regs[c, e], act, pay, limits)
        status[c, e] = _simulate(plant, tds[c, e], modes[e], dts[e], u[a:b], p0[e], q0[e],
                                 use_q0, out[c, a:b])


# --------------------------------------------------------------------------- the problem
class _Problem:
    """Stacked experiments + parameter mapping; residuals and Jacobians in scaled units."""

    def __init__(self, experiments: Sequence[Experiment], base: Arm, specs: list[ParameterSpec],
                 initial_state: str, hysteresis: bool):
        self.experiments = list(experiments)
        self.specs = specs
        base_vec = base.vector.copy()
        if not hysteresis:
            base_vec[P_HA] = 0.0
        self.base_vec = base_vec
        lens = [e.t.size for e in self.experiments]
        self.offsets = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        # the model input: the commands (through the shared regulator stage) or the pressures
        self.u = np.ascontiguousarray(np.vstack([e.input_pressure for e in self.experiments]))
        self.y = np.ascontiguousarray(np.vstack([e.q for e in self.experiments]))
        self.modes = np.array([_MODE_PRESSURE if e.input == "p_meas" else _MODE_REGULATED
                               for e in self.experiments], dtype=np.int64)
        self.dts = np.array([e.dt for e in self.experiments])
        self.p0 = np.ascontiguousarray(np.array([e.p0 for e in self.experiments]))
        self.q0 = np.ascontiguousarray(np.array([e.q[0] for e in self.experiments]))
        self.use_q0 = initial_state == "logged"
        regs = []
        tds = []
        for e in self.experiments:
            r = e.regulator.vector.copy()
            if e.input == "p_meas":
                r[R_TAU] = 0.0      # the pressure is the input: no regulator state
                td = 0.0
            else:
                # a fractional dead time blends neighbouring samples, as the simulator does
                td = e.regulator.dead_time
            regs.append(r)
            tds.append(td)
        self.regs_base = np.array(regs)
        self.tds_base = np.array(tds)
        self.pay = Payload.none().vector
        # the model's actuators are the arm's (per-actuator K, D are fitted parameters)
        self.act = Actuator().vector
        self.n_exp = len(self.experiments)
        self.nfev = 0
        self.njev = 0
        self.progress: Callable[[dict], None] | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self.last_status: np.ndarray | None = None

    @property
    def n_par(self) -> int:
        return len(self.specs)

    def vectors(self, thetas: np.ndarray):
        """Arm vectors (C, N_PARAMS), regulator vectors (C, E, N_REG), dead times (C, E)."""
        thetas = np.atleast_2d(thetas)
        n_c = thetas.shape[0]
        arms = np.tile(self.base_vec, (n_c, 1))
        regs = np.tile(self.regs_base, (n_c, 1, 1))
        tds = np.tile(self.tds_base, (n_c, 1))
        for j, s in enumerate(self.specs):
            values = s.from_theta(thetas[:, j])
            for slot in s.slots:
                if slot == S_TAU:
                    regs[:, :, R_TAU] = values[:, None]
                elif slot == S_TD:
                    tds[:, :] = np.maximum(values, 0.0)[:, None]
                    regs[:, :, R_TD] = np.maximum(values, 0.0)[:, None]
                else:
                    arms[:, slot] = values
        return np.ascontiguousarray(arms), np.ascontiguousarray(regs), np.ascontiguousarray(tds)

    def simulate(self, thetas: np.ndarray):
        """Model outputs (C, Ntot, 3) [m] and statuses (C, E) for parameter rows thetas."""
        arms, regs, tds = self.vectors(thetas)
        n_c = arms.shape[0]
        out = np.empty((n_c, self.y.shape[0], 3))
        status = np.zeros((n_c, self.n_exp), dtype=np.int64)
        stack = _Stack(self.modes, self.dts, self.u, self.offsets, self.p0, self.q0)
        _simulate_batch(arms, regs, tds, stack, self.use_q0, self.act, self.pay, _LIMITS, out,
                        status)
        return out, status

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        """Scaled residuals (Ntot * 3,) = (q_model - q_log) / 1 mm, row-major (time, channel).

        The statuses of the last simulation are kept in ``last_status`` (E,).
        """
        if self._last is not None and np.array_equal(self._last[0], theta):
            return self._last[1].copy()   # least_squares re-evaluates x0; so do we, at the end
        out, status = self.simulate(theta[None, :])
        r = ((out[0] - self.y) / _RES_SCALE).ravel()
        self.nfev += 1
        self.last_status = status[0]
        self._last = (theta.copy(), r.copy())
        if self.progress is not None:
            self.progress({"stage": "fit", "nfev": self.nfev, "njev": self.njev,
                           "cost": 0.5 * float(r @ r)})
        return r

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """d residuals / d theta (Ntot * 3, p) by forward differences, one parallel batch."""
        p = self.n_par
        if self._last is not None and np.array_equal(self._last[0], theta):
            r0 = self._last[1]
            rows = np.tile(theta, (p, 1)) + _FD_STEP * np.eye(p)
            out, _ = self.simulate(rows)
        else:
            rows = np.vstack([theta, np.tile(theta, (p, 1)) + _FD_STEP * np.eye(p)])
            out_all, _ = self.simulate(rows)
            r0 = ((out_all[0] - self.y) / _RES_SCALE).ravel()
            out = out_all[1:]
        jac = np.empty((r0.size, p))
        for j in range(p):
            jac[:, j] = (((out[j] - self.y) / _RES_SCALE).ravel() - r0) / _FD_STEP
        self.njev += 1
        return jac


# --------------------------------------------------------------------------- statistics
def _andrews_bandwidth(g: np.ndarray) -> float:
    """Andrews (1991) AR(1) plug-in bandwidth for the Bartlett kernel [samples].

    Each score component is standardised first, so that they weigh equally.
    """
    t = g.shape[0]
    num = 0.0
    den = 0.0
    for a in range(g.shape[1]):
        x = g[:, a]
        s = float(np.std(x))
        if s == 0.0:
            continue
        x = x / s
        rho = float(np.dot(x[1:], x[:-1]) / max(np.dot(x[:-1], x[:-1]), 1e-300))
        rho = min(max(rho, -0.999), 0.999)
        sig2 = float(np.var(x[1:] - rho * x[:-1]))
        num += 4.0 * rho ** 2 * sig2 ** 2 / ((1.0 - rho) ** 6 * (1.0 + rho) ** 2)
        den += sig2 ** 2 / (1.0 - rho) ** 4
    if den == 0.0:
        return 0.0
    return 1.1447 * (num / den * t) ** (1.0 / 3.0)


def _bartlett_lrv(g: np.ndarray, bandwidth: float) -> np.ndarray:
    """sum_{|l| <= L} (1 - |l| / (L + 1)) sum_t g_{t+l} g_t^T, by FFT (g (T, p))."""
    t, p = g.shape
    lag_max = int(min(math.floor(bandwidth), t - 1))
    if lag_max <= 0:
        return g.T @ g
    nfft = scipy.fft.next_fast_len(t + lag_max + 1)
    w = np.zeros(nfft)
    lags = np.arange(lag_max + 1)
    w[:lag_max + 1] = 1.0 - lags / (lag_max + 1.0)
    w[nfft - lag_max:] = w[1:lag_max + 1][::-1]
    wk = np.real(np.fft.fft(w))
    f = np.fft.fft(g, n=nfft, axis=0)
    s = (f * wk[:, None]).T @ f.conj() / nfft
    return np.real(s)


def _covariances(jac: np.ndarray, r: np.ndarray, offsets: np.ndarray, prewhiten: bool = True):
    """iid and HAC covariance of theta (p, p), plus diagnostics; jac, r in scaled units."""
    n, p = jac.shape
    dof = max(n - p, 1)
    u, sv, vt = np.linalg.svd(jac, full_matrices=False)
    tol = sv[0] * max(n, p) * np.finfo(float).eps if sv.size else 0.0
    inv_s = np.where(sv > tol, 1.0 / np.where(sv > tol, sv, 1.0), 0.0)
    a = (vt.T * inv_s ** 2) @ vt          # (J^T J)^-1 (pseudo-inverse if rank deficient)
    s2 = float(r @ r) / dof
    cov_iid = s2 * a
    # scores per time sample: the three channels of one sample are summed, so correlation
    # across channels at equal times is accounted for as well
    g = (jac.reshape(-1, 3, p) * r.reshape(-1, 3, 1)).sum(axis=1)
    s = np.zeros((p, p))
    bandwidths = []
    for e in range(offsets.size - 1):
        lrv, bw = _long_run_variance(g[offsets[e]:offsets[e + 1]], prewhiten)
        bandwidths.append(bw)
        s += lrv
    cov_hac = n / dof * (a @ s @ a)
    return cov_iid, cov_hac, {"rank": int(np.sum(sv > tol)), "n_parameters": p,
                              "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0
                              else math.inf, "hac_bandwidth_samples": bandwidths, "s2": s2}


def _long_run_variance(g: np.ndarray, prewhiten: bool = True) -> tuple[np.ndarray, float]:
    """Long-run variance sum_l E[g_t g_{t-l}^T] of scores g (T, p), and the bandwidth used.

    Andrews & Monahan (1992): prewhiten with a VAR(1) fit g_t = B g_{t-1} + e_t (singular
    values of B capped at 0.97, on standardised components so that the cap is scale-free),
    take the Bartlett/Andrews estimate of e, recolour with (I - B)^-1. Prewhitening removes
    most of the kernel estimator's downward bias for the strongly autocorrelated scores that
    smooth model errors or coloured sensor noise produce.
    """
    t, p = g.shape
    scale = np.std(g, axis=0)
    scale[scale == 0.0] = 1.0
    z = g / scale
    if prewhiten and t > 20 * p:
        coef, *_ = np.linalg.lstsq(z[:-1], z[1:], rcond=None)
        u, sv, vt = np.linalg.svd(coef.T)
        b = (u * np.minimum(sv, 0.97)) @ vt
        e = z[1:] - z[:-1] @ b.T
        bw = min(_andrews_bandwidth(e), e.shape[0] / 5.0)
        recolour = np.linalg.inv(np.eye(p) - b)
        lrv = recolour @ _bartlett_lrv(e, bw) @ recolour.T * (t / (t - 1.0))
    else:
        bw = min(_andrews_bandwidth(z), t / 5.0)
        lrv = _bartlett_lrv(z, bw)
    return lrv * np.outer(scale, scale), bw


def _acf(x: np.ndarray, max_lag: int) -> np.ndarray:
    x = x - x.mean()
    n = x.size
    nfft = scipy.fft.next_fast_len(2 * n)
    f = np.fft.rfft(x, nfft)
    c = np.fft.irfft(f * f.conj(), nfft)[:max_lag + 1]
    return c / c[0] if c[0] > 0 else np.zeros(max_lag + 1)


def _integrated_time(acf: np.ndarray) -> float:
    """Integrated autocorrelation time 1 + 2 sum rho_l, summed up to the first negative lag."""
    neg = np.flatnonzero(acf[1:] <= 0)
    stop = neg[0] + 1 if neg.size else acf.size
    return float(1.0 + 2.0 * np.sum(acf[1:stop]))


#: NRMSE above which a channel's fit counts as poor (chosen: the simulated elongation misses a
#: quarter of the measured channel's spread)
POOR_FIT_NRMSE = 0.25


def _fit_quality(y: np.ndarray, yhat: np.ndarray) -> dict:
    e = y - yhat
    sd = float(np.std(y))
    var = sd ** 2
    mse = float(np.mean(e ** 2))
    rmse = math.sqrt(mse)
    # VAF from the mean-square error, offset included (1 - NRMSE^2): a fit that follows the
    # shape at a constant offset does not account for the variance it misses
    return {"rmse_m": rmse, "nrmse": rmse / sd if sd > 0 else math.inf,
            "vaf_percent": 100.0 * (1.0 - mse / var) if var > 0 else -math.inf,
            "offset_m": float(np.mean(e))}


# --------------------------------------------------------------------------- the result
@dataclass(eq=False)
class IdentificationResult:
    """An identification: estimates, their uncertainty, fit quality and the identified arm.

    Attributes
    ----------
    arm : Arm
        The identified arm: estimated fields replaced, all others from the base arm
        (``hysteresis_alpha = 0`` when hysteresis was off).
    rig : RigModel
        The base rig with `arm` and, if identified, the regulator lag/dead time.
    estimates : pandas.DataFrame
        One row per parameter: ``parameter`` (Arm field name, ``_1.._3`` per actuator),
        ``estimate``, ``std_error`` (autocorrelation-consistent, HAC), ``unit``,
        ``std_error_iid`` (white-residual formula), ``initial``, ``lower``, ``upper``,
        ``at_bound``.
    correlation : pandas.DataFrame
        (p, p) correlation matrix of the estimates (from the HAC covariance), labelled by
        parameter.
    covariance : numpy.ndarray
        (p, p) HAC covariance in physical units (rows/columns as `estimates`).
    covariance_iid : numpy.ndarray
        (p, p) white-residual covariance ``s^2 (J^T J)^-1`` in physical units.
    fit : pandas.DataFrame
        One row per (experiment, channel): ``experiment``, ``channel`` (``q_1..q_3``),
        ``rmse_m``, ``nrmse`` (RMSE / std of the measured channel), ``vaf_percent``
        (``100 (1 - mean(e^2) / var(y))`` = ``100 (1 - nrmse^2)``: the offset counts as
        unexplained), ``offset_m`` (mean residual [m]), ``poor`` (``nrmse`` above
        `POOR_FIT_NRMSE`), ``lag1_autocorrelation``,
        ``integrated_autocorrelation_time`` [samples] of the residual.
    experiments : list of Experiment
    q_model : list of (N_e, 3) arrays
        Simulated elongations [m] at the optimum, per experiment.
    cost : float
        ``1/2 sum residual^2`` [m^2] at the optimum.
    initial_cost : float
        The same at the initial guess [m^2].
    diagnostics : dict
        Optimiser status, evaluations, wall time, rank and condition number of J, HAC
        bandwidths, ``se_ratio`` (HAC / iid), residual standard deviation.
    options : dict
        The options the identification ran with.
    """

    arm: Arm
    rig: RigModel
    estimates: pd.DataFrame
    correlation: pd.DataFrame
    covariance: np.ndarray
    covariance_iid: np.ndarray
    fit: pd.DataFrame
    experiments: list
    q_model: list
    cost: float
    initial_cost: float
    diagnostics: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)

    # ------------------------------------------------------------- accessors
    def value(self, name: str) -> float:
        """Estimate of one parameter (by its ``parameter`` name) in SI units."""
        row = self.estimates.loc[self.estimates["parameter"] == name]
        if row.empty:
            raise KeyError(f"parameter {name!r} was not identified; identified: "
                           f"{', '.join(self.estimates['parameter'])}")
        return float(row["estimate"].iloc[0])

    def std_error(self, name: str, kind: str = "hac") -> float:
        """Standard error of one parameter; ``kind`` "hac" (default) or "iid"."""
        col = {"hac": "std_error", "iid": "std_error_iid"}[kind]
        row = self.estimates.loc[self.estimates["parameter"] == name]
        if row.empty:
            raise KeyError(f"parameter {name!r} was not identified")
        return float(row[col].iloc[0])

    def to_pandas(self) -> pd.DataFrame:
        """The estimates table (`estimates`): one row per parameter, SI units."""
        return self.estimates

    @property
    def residuals(self) -> list:
        """Measured minus simulated elongations [m], (N_e, 3) per experiment."""
        return [e.q - qm for e, qm in zip(self.experiments, self.q_model)]

    def summary(self) -> str:
        """Plain-text table of estimates +- standard errors and the fit quality."""
        lines = [f"identified {len(self.estimates)} parameter(s) from "
                 f"{len(self.experiments)} experiment(s), input {self.options.get('input')}; "
                 f"{self.diagnostics.get('message', '')}"]
        w = max(len(p) for p in self.estimates["parameter"])
        for _, row in self.estimates.iterrows():
            lines.append(f"  {row['parameter']:<{w}}  {row['estimate']:>12.6g} ± "
                         f"{row['std_error']:<10.3g} {row['unit']:<7} "
                         f"(iid ± {row['std_error_iid']:.3g})"
                         + ("  AT BOUND" if row["at_bound"] else ""))
        lines.append("fit (per channel): NRMSE, VAF %")
        for _, row in self.fit.iterrows():
            lines.append(f"  {row['experiment']} {row['channel']}: NRMSE {row['nrmse']:.4f}, "
                         f"VAF {row['vaf_percent']:.2f} %, RMSE {1e3 * row['rmse_m']:.4f} mm")
        ratio = self.diagnostics.get("se_ratio_median", 1.0)
        lines.append(f"HAC/iid standard-error ratio: {ratio:.2f} (median over parameters)")
        return "\n".join(lines)

    # ------------------------------------------------------------- figures
    def plot(self, experiment: int = 0):
        """The paper's identification figure for one experiment.

        Left: input pressure [kPa] against time; right: measured (blue) and simulated (red)
        elongation [mm] of each actuator.

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure

        e = self.experiments[experiment]
        qm = self.q_model[experiment]
        fig = Figure(figsize=(11.0, 6.0), layout="constrained")
        grid = fig.add_gridspec(3, 2)
        ax = fig.add_subplot(grid[:, 0])
        p = e.input_pressure
        for i in range(3):
            ax.plot(e.t, p[:, i] / 1e3, lw=0.8, label=f"actuator {i + 1}")
        ax.set(xlabel="time [s]", ylabel=f"input pressure {e.input} [kPa]",
               title=f"input ({e.name})")
        ax.legend(loc="best", fontsize="small")
        ax.grid(alpha=0.3)
        fq = self.fit[self.fit["experiment"] == e.name]
        for i in range(3):
            axq = fig.add_subplot(grid[i, 1])
            axq.plot(e.t, 1e3 * e.q[:, i], color="tab:blue", lw=1.0, label="measured")
            axq.plot(e.t, 1e3 * qm[:, i], color="tab:red", lw=0.9, label="simulated")
            vaf = fq["vaf_percent"].iloc[i] if len(fq) == 3 else float("nan")
            axq.set(ylabel=f"l{i + 1} [mm]", title=f"elongation l{i + 1} (VAF {vaf:.1f} %)")
            axq.grid(alpha=0.3)
            if i == 0:
                axq.legend(loc="best", fontsize="small")
            if i == 2:
                axq.set_xlabel("time [s]")
        return fig

    def plot_residuals(self, max_lag_s: float = 0.5):
        """Residuals (measured - simulated) against time, their autocorrelation and histogram.

        One row per experiment; the autocorrelation panel shows the white-noise band
        +-2/sqrt(N), outside which the iid standard errors are not to be trusted.

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure

        n = len(self.experiments)
        fig = Figure(figsize=(12.0, 3.2 * n + 0.6), layout="constrained")
        grid = fig.add_gridspec(n, 3, width_ratios=(2.2, 1.2, 1.0))
        colors = ("tab:blue", "tab:orange", "tab:green")
        for k, (e, res) in enumerate(zip(self.experiments, self.residuals)):
            ax = fig.add_subplot(grid[k, 0])
            for i in range(3):
                ax.plot(e.t, 1e3 * res[:, i], lw=0.6, color=colors[i], label=f"l{i + 1}")
            ax.set(xlabel="time [s]", ylabel="residual [mm]", title=f"{e.name}: measured - "
                   "simulated")
            ax.legend(loc="best", fontsize="small")
            ax.grid(alpha=0.3)
            axc = fig.add_subplot(grid[k, 1])
            lags = max(1, min(int(max_lag_s / e.dt), e.t.size - 1))
            for i in range(3):
                axc.plot(np.arange(lags + 1) * e.dt, _acf(res[:, i], lags), color=colors[i],
                         lw=0.9)
            band = 2.0 / math.sqrt(e.t.size)
            axc.axhspan(-band, band, color="0.85")
            axc.set(xlabel="lag [s]", ylabel="autocorrelation", title="residual ACF")
            axc.grid(alpha=0.3)
            axh = fig.add_subplot(grid[k, 2])
            for i in range(3):
                axh.hist(1e3 * res[:, i], bins=60, histtype="step", color=colors[i])
            axh.set(xlabel="residual [mm]", ylabel="count", title="histogram")
        return fig

    # ------------------------------------------------------------- output
    def to_toml(self, path: str | Path | None = None) -> str:
        """The identified arm as TOML (`Arm.to_toml`), with the estimates as comments."""
        head = [f"# identified by softarm {__version__} from "
                + ", ".join(e.name for e in self.experiments)
                + f" (input {self.options.get('input')})"]
        for _, row in self.estimates.iterrows():
            head.append(f"#   {row['parameter']} = {row['estimate']:.6g} ± {row['std_error']:.3g}"
                        f" {row['unit']} (HAC standard error)")
        text = "\n".join(head) + "\n" + self.arm.to_toml()
        if path is not None:
            Path(path).write_text(text)
        return text

    def save(self, directory: str | Path, figures: bool = True) -> dict:
        """Write the identification into ``directory`` (created if needed).

        Files: ``identified.toml`` (the arm; `Arm.from_toml` and `RigModel.from_toml` read
        it), ``identified-rig.toml`` (the whole rig, identified regulator included),
        ``estimates.csv``, ``correlation.csv``, ``fit.json`` and, with ``figures``,
        ``identification.png`` (``identification-2.png``, ... for further experiments) and
        ``residuals.png``.

        Returns
        -------
        dict
            Name -> Path of every file written.
        """
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        out = {"identified.toml": d / "identified.toml",
               "identified-rig.toml": d / "identified-rig.toml",
               "estimates.csv": d / "estimates.csv", "correlation.csv": d / "correlation.csv",
               "fit.json": d / "fit.json"}
        self.to_toml(out["identified.toml"])
        self.rig.to_toml(out["identified-rig.toml"])
        self.estimates.to_csv(out["estimates.csv"], index=False, lineterminator="\n")
        self.correlation.to_csv(out["correlation.csv"], lineterminator="\n")
        fit = {"softarm_version": __version__, "cost_m2": self.cost,
               "initial_cost_m2": self.initial_cost, "options": self.options,
               "diagnostics": self.diagnostics,
               "channels": self.fit.to_dict(orient="records"),
               "estimates": self.estimates.to_dict(orient="records")}
        out["fit.json"].write_text(json.dumps(fit, indent=2, default=_json_default) + "\n")
        if figures:
            for k in range(len(self.experiments)):
                name = "identification.png" if k == 0 else f"identification-{k + 1}.png"
                out[name] = d / name
                self.plot(k).savefig(out[name], dpi=120)
            out["residuals.png"] = d / "residuals.png"
            self.plot_residuals().savefig(out["residuals.png"], dpi=120)
        return out


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    return str(o)


# --------------------------------------------------------------------------- the entry point
def _as_rig(base) -> RigModel | None:
    if base is None:
        return None
    if isinstance(base, RigModel):
        return base
    if isinstance(base, Arm):
        return RigModel.preset("paper-rig").replace(arm=base, name="custom")
    from .plant import load_rig
    return load_rig(base)


def _initial_arm(initial, base_arm: Arm) -> Arm:
    if initial is None:
        return Arm.paper()
    if isinstance(initial, Arm):
        return initial
    if isinstance(initial, Mapping):
        changes: dict[str, Any] = {}
        per = {"stiffness": list(Arm.paper().stiffness), "damping": list(Arm.paper().damping)}
        for k, v in initial.items():
            stem, _, idx = k.rpartition("_")
            if stem in per and idx in ("1", "2", "3"):
                per[stem][int(idx) - 1] = float(v)
                changes[stem] = per[stem]
            elif k in Arm.field_names():
                changes[k] = v
                if k in per:
                    per[k] = list(np.broadcast_to(np.asarray(v, float), 3))
            elif k not in ("regulator_time_constant", "regulator_dead_time"):
                raise ValueError(f"initial: unknown parameter {k!r}")
        return Arm.paper().replace(**changes)
    raise TypeError(f"initial must be an Arm, a mapping or None (got {type(initial).__name__})")


def identify(logs, *, shared: bool = True, hysteresis: bool = True,
             piston_area: bool = False, regulator_lag: bool = False, dead_time: bool = False,
             input: str = "p_cmd", base=None, initial=None,
             initial_state: str = "equilibrium",
             bounds: Mapping[str, tuple[float, float]] | None = None,
             max_nfev: int | None = None, tol: float = 1e-10,
             progress: Callable[[dict], None] | None = None) -> IdentificationResult:
    """Identify arm (and optionally regulator) parameters from one or more experiment logs.

    Parameters
    ----------
    logs : ExperimentLog, str, Path, or a sequence of them
        The experiments, fitted jointly. Paths are read with ``require=("t", input, "q")``.
    shared : bool
        One stiffness and one damping for all actuators (``stiffness``, ``damping``; the
        paper's choice) or one per actuator (``stiffness_1..3``, ``damping_1..3``).
    hysteresis : bool
        Estimate the Bouc–Wen ``hysteresis_alpha, _beta, _gamma``; off means alpha = 0.
    piston_area : bool
        Also estimate ``piston_area`` [m^2]. Poorly separable from m, K, D and alpha (they
        all scale together but for gravity and the disk inertias): expect large correlations.
    regulator_lag : bool
        Also estimate the regulator's first-order time constant ``regulator_time_constant``
        [s] (input p_cmd only).
    dead_time : bool
        Also estimate the regulator dead time ``regulator_dead_time`` [s] (input p_cmd only;
        fractional sample delays are interpolated).
    input : {"p_cmd", "p_meas"}
        Drive the model with the commanded pressures through the regulator model, or with the
        measured pressures directly.
    base : Arm, RigModel, str or None
        Where the non-identified parameters (and the regulator model) come from: an Arm, a rig,
        a preset name or a rig TOML file. Default: the rig described by the first log's
        metadata (simulated logs carry it), else ``Arm.paper()`` with the ``paper-rig``
        pressure chain. A log's own regulator metadata takes precedence for that log.
    initial : Arm or mapping, optional
        Initial guess: an Arm, or ``{parameter: value}`` over ``Arm.paper()``. Default
        ``Arm.paper()`` (the paper's identified values); regulator quantities start at the
        base regulator's.
    initial_state : {"equilibrium", "logged"}
        Start each simulation at rest at static equilibrium under the first input pressure,
        or at the logged q at t0.
    bounds : mapping, optional
        ``{parameter: (lower, upper)}`` physical bounds replacing the defaults.
    max_nfev : int, optional
        Limit on residual evaluations (default: scipy's, 100 p).
    tol : float
        ``ftol`` and ``gtol`` of ``least_squares`` (``xtol`` is 1e-8 on the scaled
        parameters, far below any standard error).
    progress : callable, optional
        Called as ``progress(info)`` after each evaluation, ``info`` a dict with ``stage``
        ("fit" or "covariance"), ``nfev``, ``njev``, ``cost`` (scaled, mm^2).

    Returns
    -------
    IdentificationResult

    Raises
    ------
    ValueError
        On unknown options, a log without the needed columns (`LogFormatError`), or an
        initial guess the model cannot simulate.
    """
    t_start = time.perf_counter()
    if input not in INPUTS:
        raise ValueError(f"input must be one of {INPUTS} (got {input!r})")
    if initial_state not in _INITIAL_STATES:
        raise ValueError(f"initial_state must be one of {_INITIAL_STATES} (got {initial_state!r})")
    if input == "p_meas" and (regulator_lag or dead_time):
        raise ValueError("regulator_lag and dead_time need input='p_cmd': with input='p_meas' "
                         "the measured pressure drives the model and the regulator is bypassed")
    if isinstance(logs, (str, Path, ExperimentLog)):
        logs = [logs]
    logs = list(logs)
    if not logs:
        raise ValueError("identify needs at least one log")
    base_rig = _as_rig(base)
    experiments = []
    for lg in logs:
        exp = load_experiment(lg, input=input,
                              regulator=base_rig.regulator if base_rig is not None else None)
        if base_rig is None and not experiments:
            base_rig = rig_from_metadata(exp.meta)
        experiments.append(exp)
    if base_rig is None:
        base_rig = RigModel.preset("paper-rig").replace(arm=Arm.paper(), name="paper-defaults")
    names = [e.name for e in experiments]
    if len(set(names)) != len(names):   # keep labels unique for the fit table
        experiments = [Experiment(**{**e.__dict__, "name": f"{e.name}#{k + 1}"})
                       for k, e in enumerate(experiments)]
    base_arm = base_rig.arm
    init_arm = _initial_arm(initial, base_arm)
    init_reg = base_rig.regulator
    if isinstance(initial, Mapping):
        init_reg = init_reg.__class__(**{
            **init_reg.to_dict(),
            **({"time_constant": float(initial["regulator_time_constant"])}
               if "regulator_time_constant" in initial else {}),
            **({"dead_time": float(initial["regulator_dead_time"])}
               if "regulator_dead_time" in initial else {})})
    specs = parameter_specs(init_arm, init_reg, shared=shared, hysteresis=hysteresis,
                            piston_area=piston_area, regulator_lag=regulator_lag,
                            dead_time=dead_time, bounds=bounds)
    prob = _Problem(experiments, base_arm, specs, initial_state, hysteresis)
    prob.progress = progress
    theta0 = np.array([s.to_theta(s.initial) for s in specs])
    lower = np.array([s.to_theta(s.lower) for s in specs])
    upper = np.array([s.to_theta(s.upper) for s in specs])
    r0 = prob.residuals(theta0).copy()
    st0 = prob.last_status
    if np.any(st0 != 0):
        bad = [(experiments[e].name, _STATUS[int(st0[e])]) for e in range(len(experiments))
               if st0[e] != 0]
        raise ValueError(f"the initial guess cannot be simulated: {bad}; give a better "
                         "`initial` (e.g. the paper's values) or check the log's units")
    initial_cost = 0.5 * float(r0 @ r0) * _RES_SCALE ** 2
    sol = scipy.optimize.least_squares(
        prob.residuals, theta0, jac=prob.jacobian, bounds=(lower, upper), method="trf",
        x_scale=1.0, ftol=tol, gtol=tol, xtol=1e-8, max_nfev=max_nfev)
    theta = sol.x
    # covariance from a fresh Jacobian at the optimum (least_squares may return an older one)
    if progress is not None:
        progress({"stage": "covariance", "nfev": prob.nfev, "njev": prob.njev,
                  "cost": float(sol.cost)})
    r = prob.residuals(theta)
    jac = prob.jacobian(theta)
    cov_iid_t, cov_hac_t, diag = _covariances(jac, r, prob.offsets)
    dvals = np.array([s.dvalue_dtheta(th) for s, th in zip(specs, theta)])
    cov_iid = cov_iid_t * np.outer(dvals, dvals)
    cov_hac = cov_hac_t * np.outer(dvals, dvals)
    values = np.array([float(s.from_theta(th)) for s, th in zip(specs, theta)])
    se_hac = np.sqrt(np.maximum(np.diag(cov_hac), 0.0))
    se_iid = np.sqrt(np.maximum(np.diag(cov_iid), 0.0))
    at_bound = (np.isclose(theta, lower, rtol=0, atol=1e-6)
                | np.isclose(theta, upper, rtol=0, atol=1e-6))
    est = pd.DataFrame({
        "parameter": [s.name for s in specs], "estimate": values, "std_error": se_hac,
        "unit": [s.unit for s in specs], "std_error_iid": se_iid,
        "initial": [float(s.from_theta(t0)) for s, t0 in zip(specs, theta0)],
        "lower": [s.lower for s in specs], "upper": [s.upper for s in specs],
        "at_bound": at_bound})
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_hac / np.outer(se_hac, se_hac)
    corr = pd.DataFrame(corr, index=est["parameter"], columns=est["parameter"])
    # the identified arm and rig
    arms, regs, tds = prob.vectors(theta[None, :])
    vec = arms[0]
    changes: dict[str, Any] = {
        "mass": vec[P_M], "stiffness": tuple(vec[P_K:P_K + 3]),
        "damping": tuple(vec[P_D:P_D + 3]), "hysteresis_alpha": vec[P_HA],
        "hysteresis_beta": vec[P_HB], "hysteresis_gamma": vec[P_HG],
        "piston_area": vec[P_AEFF]}
    arm = base_arm.replace(**{k: v for k, v in changes.items()})
    reg_changes = {}
    if regulator_lag:
        reg_changes["time_constant"] = float(regs[0, 0, R_TAU])
    if dead_time:
        reg_changes["dead_time"] = float(tds[0, 0])
    reg = base_rig.regulator
    if reg_changes:
        reg = Regulator(**{**reg.to_dict(), **reg_changes})
    rig = base_rig.replace(arm=arm, regulator=reg, name=f"{base_rig.name}-identified")
    # fit quality and residual whiteness per experiment and channel
    q_all = prob.y + _RES_SCALE * r.reshape(-1, 3)
    q_model = [q_all[prob.offsets[k]:prob.offsets[k + 1]].copy()
               for k in range(len(experiments))]
    rows = []
    for e, qm in zip(experiments, q_model):
        for i in range(3):
            res = e.q[:, i] - qm[:, i]
            acf = _acf(res, min(2000, e.t.size - 1))
            rows.append({"experiment": e.name, "channel": f"q_{i + 1}",
                         **_fit_quality(e.q[:, i], qm[:, i]),
                         "lag1_autocorrelation": float(acf[1]) if acf.size > 1 else 0.0,
                         "integrated_autocorrelation_time": _integrated_time(acf)})
    fit = pd.DataFrame(rows)
    fit["poor"] = fit["nrmse"] > POOR_FIT_NRMSE
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = se_hac / se_iid
    diag.update({
        "message": sol.message, "success": bool(sol.success), "status": int(sol.status),
        "nfev": prob.nfev, "njev": prob.njev, "wall_time_s": time.perf_counter() - t_start,
        "n_residuals": int(r.size), "residual_std_m": math.sqrt(diag.pop("s2")) * _RES_SCALE,
        "se_ratio": dict(zip(est["parameter"], ratio.tolist())),
        "se_ratio_median": float(np.nanmedian(ratio)) if ratio.size else 1.0,
        "parameters_at_bound": [s.name for s, b in zip(specs, at_bound) if b]})
    options = {"shared": shared, "hysteresis": hysteresis, "piston_area": piston_area,
               "regulator_lag": regulator_lag, "dead_time": dead_time, "input": input,
               "initial_state": initial_state, "base": base_rig.name,
               "experiments": [e.name for e in experiments]}
    return IdentificationResult(
        arm=arm, rig=rig, estimates=est, correlation=corr, covariance=cov_hac,
        covariance_iid=cov_iid, fit=fit, experiments=experiments, q_model=q_model,
        cost=float(sol.cost) * _RES_SCALE ** 2, initial_cost=initial_cost, diagnostics=diag,
        options=options)


def simulate_response(arm: Arm, experiment: Experiment, *, regulator: Regulator | None = None,
                      initial_state: str = "equilibrium") -> np.ndarray:
    """Model elongations (N, 3) [m] of `arm` driven by one experiment's input.

    The same compiled simulation the identification fits (see the module docstring); for a
    log simulated with `simulate_open_loop` on a rig with this arm and regulator it reproduces
    the true elongations (``OpenLoopResult.q``) to rounding error.

    Raises
    ------
    RuntimeError
        If the simulation diverges (the message says how).
    """
    if regulator is not None:
        experiment = Experiment(**{**experiment.__dict__, "regulator": regulator})
    prob = _Problem([experiment], arm, [], initial_state, True)
    out, st = prob.simulate(np.zeros((1, 0)))
    if st[0, 0] != 0:
        raise RuntimeError(f"simulation of {experiment.name} failed: {_STATUS[int(st[0, 0])]}")
    return out[0]


# --------------------------------------------------------------------------- benchmark
def bench_identification(quick: bool = False) -> dict:
    """Wall time of a 60 s / 1 kHz identification (m, K, D shared; Bouc–Wen alpha, beta, gamma).

    Data: a chirp (0.05-3 Hz, 60 +- 50 kPa) on actuator 1 of the ``paper-rig`` preset with
    shared stiffness/damping, through its regulator and quantising encoders; the fit starts
    from ``Arm.paper()``. Compilation is done (or loaded from the numba cache) beforehand and
    not counted. ``quick`` skips the repeated single-simulation timing.

    Returns
    -------
    dict
        ``identify_60s_wall_s`` [s], ``identify_60s_cpu_s`` [s, all threads], ``identify_60s_nfev``, ``identify_60s_njev``,
        ``simulate_60s_s`` [s] (one model simulation of the 60 s log).
    """
    from .excitation import Programme
    from .simulation import simulate_open_loop

    rig = RigModel.preset("paper-rig")
    rig = rig.replace(arm=rig.arm.replace(stiffness=[545.0] * 3, damping=[125.0] * 3))
    t, p = Programme(kind="chirp", actuators=1, duration=60.0).sample()
    log = simulate_open_loop(rig, t, p, seed=1).to_log()
    # warm-up: compile or load every kernel on a short piece of the same data
    short = ExperimentLog(log.data.iloc[:200].reset_index(drop=True), log.meta)
    identify(short, max_nfev=2)
    exp = load_experiment(log)
    sims = []
    for _ in range(1 if quick else 5):
        t0 = time.perf_counter()
        simulate_response(rig.arm, exp)
        sims.append(time.perf_counter() - t0)
    t0, c0 = time.perf_counter(), time.process_time()
    res = identify(log)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"identify_60s_wall_s": wall, "identify_60s_cpu_s": cpu,
            "identify_60s_nfev": res.diagnostics["nfev"],
            "identify_60s_njev": res.diagnostics["njev"],
            "simulate_60s_s": float(np.median(sims))}
