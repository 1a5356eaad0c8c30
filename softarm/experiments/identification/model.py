"""The model identification fits: the rig's plant driven by a log's input (compiled, batched),
and the least-squares problem over the scaled parameters."""

from __future__ import annotations

from collections import namedtuple
from collections.abc import Callable, Sequence

import numba as nb
import numpy as np

from softarm._jit import hot, jit
from softarm.twin.actuation import R_TAU, R_TD, Actuator, Regulator
from softarm.model.parameters import P_HA, Arm
from softarm.model.payloads import Payload
from softarm.twin.plant import NX, Limits, equilibrium, plant_workspace, rk4_step
from softarm.twin.tick import Plant, apply, check, new_valves
from .experiment import Experiment
from .specs import S_TAU, S_TD, ParameterSpec

__all__ = ["simulate_response"]

#: residual scale [m]: residuals are handed to the optimiser in mm so that costs are O(1)
_RES_SCALE = 1e-3
#: forward-difference step in the scaled parameters theta (all O(1))
_FD_STEP = 1e-6
#: elongation written after a simulation failed (non-finite, runaway hysteresis, out of
#: range): far from any data, so the optimiser sees a large but finite cost there
_FAIL_Q = 0.15
#: divergence checks [m, m, N]: the `softarm.twin.plant.Limits` defaults
_LIMITS = np.array([Limits.elongation_min, Limits.elongation_max, Limits.hysteresis_max])
_MODE_REGULATED, _MODE_PRESSURE = 0, 1

_STATUS = {0: "ok", 1: "non-finite state", 2: "runaway hysteresis",
           3: "elongation out of range", 4: "no static equilibrium at t0"}


@jit
def _simulate(plant, td, mode, dt, u, p0, q0, use_q0, out):
    """Model elongations out (N, 3) [m] at the log samples; returns a status (0 = ok).

    The rig side of the shared tick (`softarm.twin.tick`), one plant step per log sample:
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
