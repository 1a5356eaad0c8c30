"""Host side of the tracking experiment: a :func:`~softarm.rig.loop.run_loop` policy.

Per tick, exactly the host half of :func:`softarm.twin.simulation.simulate`'s chain:

    counts --encoder_elongations--> q_meas --velocity_update--> qd_meas
    reference sample k (precomputed) --controller.step--> tau --controller.pressures--> p_cmd

with the same kernels, the same filter constants (``alpha = dt / (dt + 1 / (2 pi f_c))``) and
the same reference (the path's IK, blended over ``ramp`` from the first measured elongations,
as ``simulate`` does). Fed the same measurements, it
returns the same pressures as ``simulate`` to the last bit (``tests/test_rig_sim.py``).

What a link adds, and how it is handled:

* a tick without a fresh rig sample (``sample.fresh`` False) holds q_meas and qd_meas (no new
  information); the controller still steps, so the reference and the adaptation keep time;
* a fresh sample after a gap of g rig ticks (lost STATEs, or the rig fell behind) differentiates
  over g periods, with the filter gain of a g-period step.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .._jit import hot
from softarm.control import CompiledController, Controller
from softarm.control._kernels import ctrl_workspace
from softarm.control.base import state_columns
from softarm.twin.plant import RigModel, load_rig, static_equilibrium
from softarm.model.references import Circle, TaskPath, blend_reference, path_reference
from softarm.twin.sensing import Sensing, sensed_elongations, velocity_gain
from softarm.twin.tick import Ctrl, Estimate, Ref, command, control, estimate
from .base import Sample
from .protocol import seq_diff

__all__ = ["TrackingPolicy"]

#: largest rig-tick gap a fresh sample is differentiated over (the loop's encoder check caps
#: its gap at the same value)
_MAX_GAP = 100

#: what a tick's sample brings: nothing new, a fresh sample, the first sample of the run
HOLD, FRESH, FIRST = 0, 1, 2

jit = nb.njit(cache=True, error_model="numpy")


@hot
def _log_row(ref, k, est, tau, n, cstate, logv):
    """The policy's log row (`TrackingPolicy.log_columns`) for tick k."""
    for i in range(3):
        logv[i] = ref.q[k, i]
        logv[3 + i] = ref.qd[k, i]
        logv[6 + i] = est.qd[i]
        v = tau[i]
        logv[9 + i] = v if math.isfinite(v) else 0.0
    logv[12] = n if n > 0 else 0
    for i in range(cstate.shape[0]):
        logv[13 + i] = cstate[i]


@hot
def _step(sens, alpha, mode, est, ctrl, cstate, t, dt, ref, k, io, cwork):
    """One whole compiled host tick: `estimate` on a fresh sample (mode FRESH or FIRST), then
    `control` on reference row k (NaN pressures if the forces are not finite), then the log
    row. io = (tau (3,), p_cmd (3,), log row). Returns the saturation count, -1 if the
    forces are not finite."""
    if mode != HOLD:
        estimate(sens, alpha, mode == FIRST, est)
    tau, p_cmd, logv = io
    n = control(ctrl, cstate, t, dt, est, ref, k, tau, p_cmd, cwork)
    _log_row(ref, k, est, tau, n, cstate, logv)
    return n


class TrackingPolicy:
    """Run a softarm controller on a rig through :func:`~softarm.rig.loop.run_loop`.

    Parameters
    ----------
    controller : Controller
        :class:`~softarm.control.AdaptivePassivity`, :class:`~softarm.control.PDFL` or
        any :class:`~softarm.control.PythonController`. Its ``model`` is the nominal model
        (reference IK, start pose); its ``p_range`` bounds the pressures.
    path : TaskPath or None
        Task-space path (default the paper's circle at 1 rad/s).
    rig_model : str or Path or RigModel
        The rig description; the policy uses only its sensing part (`RigModel.sensing`:
        encoder resolution and string radius, the actuator radius the compensation uses, the
        velocity filter cutoff) and the regulators' lowest pressure. For a real rig: a TOML
        file describing it. A cutoff of 0 (the simulator's "true velocity") is not available
        on a rig: it gives the unfiltered backward difference instead.
    ramp : float
        [s] smooth start from rest onto the path.
    duration : float
        [s] run length: the reference is precomputed for ``round(duration * rate_hz)`` ticks
        (later ticks hold the last one).
    rate_hz : float
        Control rate [Hz]; must equal the loop's and the rig's.

    Attributes
    ----------
    log_columns : tuple of str
        ``q_ref_1..3`` [m], ``qd_ref_1..3`` [m/s], ``qd_1..3`` (velocity estimate) [m/s],
        ``tau_1..3`` [N], ``saturated`` (actuators saturated this tick) and the controller's
        state names (e.g. ``Khat_1..3`` [N/m], ``Dhat_1..3`` [N s/m]).
    q_start : ndarray, shape (3,)
        [m] start of the reference (nominal static equilibrium under ``p0``).
    p0 : ndarray, shape (3,)
        [Pa] pressure the run starts from (the larger of the controller's ``p_min`` and the
        rig's regulator minimum, as ``simulate``).
    """

    def __init__(self, controller: Controller, path: TaskPath | None = None,
                 rig_model: "str | RigModel" = "paper-rig", *, ramp: float = 2.0,
                 duration: float = 20.0, rate_hz: float = 1000.0):
        if not isinstance(controller, Controller):
            raise TypeError(f"controller must be a softarm Controller (got {type(controller).__name__})")
        if not (duration > 0 and math.isfinite(duration)):
            raise ValueError(f"duration must be > 0 [s] (got {duration!r})")
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz must be > 0 [Hz] (got {rate_hz!r})")
        if not (ramp >= 0 and math.isfinite(ramp)):
            raise ValueError(f"ramp must be >= 0 [s] (got {ramp!r})")
        self.controller = controller
        self.path = path if path is not None else Circle()
        self.rig_model = load_rig(rig_model)
        if self.rig_model.encoder.resolution <= 0:
            raise ValueError("rig_model.encoder must quantise (pulses_per_rev > 0): a rig reports counts")
        self.ramp = float(ramp)
        self.duration = float(duration)
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.n_ticks = max(1, int(round(self.duration * self.rate_hz)))
        model = controller.model
        p_lo, p_hi = controller.p_range
        self.p0 = np.full(3, max(p_lo, self.rig_model.regulator.p_min))
        self.q_start = static_equilibrium(model, self.p0)
        self._compiled = isinstance(controller, CompiledController)
        self.sensing: Sensing = self.rig_model.sensing
        self._sens = self.sensing.vector
        self._ctrl = Ctrl(controller.kind if self._compiled else -1,
                          controller.params if self._compiled else np.zeros(0), model.vector,
                          np.array([model.piston_area, p_lo, p_hi]))
        # (dt, gain) of a g-tick step, g = 0.._MAX_GAP; row 1 is simulate()'s constant
        fc = self.sensing.velocity_filter.cutoff_hz
        self._alpha = np.ascontiguousarray(
            [[g * self.dt, velocity_gain(g * self.dt, fc) if fc > 0 else 1.0]
             for g in range(_MAX_GAP + 1)])
        self.state_names = state_columns(controller, len(controller.initial_state()))
        self.log_columns = (
            *(f"q_ref_{i}" for i in (1, 2, 3)), *(f"qd_ref_{i}" for i in (1, 2, 3)),
            *(f"qd_{i}" for i in (1, 2, 3)), *(f"tau_{i}" for i in (1, 2, 3)), "saturated",
            *self.state_names,
        )
        self.ref = None
        self._prepared = False

    # -- set-up ---------------------------------------------------------------------------------

    def prepare(self) -> "TrackingPolicy":
        """Precompute the reference and compile the kernels (idempotent; slow the first time).

        :func:`~softarm.rig.experiment.run_experiment` calls it before connecting, so that the
        rig waits only for :meth:`reset`.

        Raises
        ------
        ValueError
            If the path is out of reach (from ``actuator_reference``).
        """
        if self._prepared:
            return self
        t = np.arange(self.n_ticks) * self.dt
        self._path_ref = path_reference(self.controller.model, self.path, t)
        # until the first sample arrives, blend from the model's rest pose (the dry tick)
        self.ref = blend_reference(self.controller.model, self._path_ref, self.q_start,
                                   self.ramp, task=False)
        self._ref = Ref(self.ref.q, self.ref.qd, self.ref.qdd)
        self._cwork = ctrl_workspace()
        self._prepared = True
        # one dry tick from the start pose, on throw-away state, compiles every kernel
        self.reset()
        counts = np.zeros(3, dtype=np.int64)
        self.update(0.0, Sample(t=0.0, seq=0, counts=counts, pressure=self.p0.copy()))
        self.reset()
        return self

    def reset(self) -> None:
        """Fresh controller state and estimator; called by ``run_loop`` before arming."""
        if not self._prepared:
            self.prepare()
            return
        self.cstate = np.ascontiguousarray(self.controller.initial_state(), dtype=float)
        self.q_meas = np.zeros(3)
        self.qd_meas = np.zeros(3)
        self._q_prev = np.zeros(3)
        self.tau = np.zeros(3)
        self.p_cmd = self.p0.copy()
        self.n_saturated = 0
        self._est = Estimate(self.q_meas, self.qd_meas, self._q_prev,
                             np.zeros(3, dtype=np.int64))
        self._counts = self._est.counts
        self._first = True
        self._last_seq = 0
        self._last_t = 0.0
        self.ticks = 0
        self.stale_holds = 0
        self._k = 0
        self._logv = np.zeros(len(self.log_columns))
        self._fill_log()

    # -- per tick ---------------------------------------------------------------------------------

    def update(self, t: float, sample: Sample) -> np.ndarray:
        """Pressures (3,) [Pa] for scheduled time ``t`` [s] from rig ``sample``.

        Returns NaN pressures if the controller's output is not finite (the loop then stops
        with ``policy_nonfinite``).
        """
        k = min(int(round(t * self.rate_hz)), self.n_ticks - 1)
        self._k = k
        first = self._first
        sense = sample.fresh or first
        gap = 1
        if sense:
            self._counts[:] = sample.counts
            if first:
                # start the reference from the first measured pose, as simulate() does
                q0 = np.empty(3)
                sensed_elongations(self._sens, self._counts, q0)
                self.ref = blend_reference(self.controller.model, self._path_ref, q0, self.ramp,
                                           task=False)
                self._ref = Ref(self.ref.q, self.ref.qd, self.ref.qdd)
            if not first:
                gap = max(seq_diff(sample.seq, self._last_seq),
                          int(round((sample.t - self._last_t) * self.rate_hz)))
                gap = min(max(gap, 1), _MAX_GAP)
            self._last_seq, self._last_t = sample.seq, sample.t
        else:
            self.stale_holds += 1
        ref = self.ref
        if self._compiled:
            # sense + control + log row in one compiled call
            mode = FIRST if first else (FRESH if sense else HOLD)
            n = _step(self._sens, self._alpha[gap], mode, self._est, self._ctrl, self.cstate, t,
                      self.dt, self._ref, k, (self.tau, self.p_cmd, self._logv), self._cwork)
            self._first = False
            self.ticks += 1
            self.n_saturated = n if n > 0 else 0
            return self.p_cmd
        if sense:
            estimate(self._sens, self._alpha[gap], first, self._est)
            self._first = False
        tau = np.asarray(self.controller.step(self.cstate, t, self.dt, self.q_meas.copy(),
                                              self.qd_meas.copy(), ref.q[k], ref.qd[k],
                                              ref.qdd[k]), dtype=float)
        if tau.shape != (3,):
            raise ValueError(f"{type(self.controller).__name__}.step must return 3 forces "
                             f"(got shape {tau.shape})")
        self.tau[:] = tau
        n = command(self._ctrl, self.tau, self.p_cmd)
        self.ticks += 1
        self.n_saturated = int(n) if n > 0 else 0
        self._fill_log()
        return self.p_cmd

    def _fill_log(self) -> None:
        v, k, ref = self._logv, self._k, self.ref
        v[0:3] = ref.q[k]
        v[3:6] = ref.qd[k]
        v[6:9] = self.qd_meas
        # a non-finite tau would make the log unwritable; the stop reason tells the story
        tau = self.tau
        for i in range(3):
            x = float(tau[i])
            v[9 + i] = x if math.isfinite(x) else 0.0
        v[12] = self.n_saturated
        v[13:] = self.cstate

    def log_values(self) -> np.ndarray:
        """This tick's values of :attr:`log_columns` (a copy)."""
        return self._logv.copy()

    # -- helpers for run_loop ---------------------------------------------------------------------

    def elongations(self, counts) -> np.ndarray:
        """Compensated elongations (3,) [m] from counts (3,), with this policy's geometry.

        Pass it as ``run_loop(q_from_counts=...)`` so that the loop's ``q_*`` columns and range
        check use the same numbers as the controller.
        """
        q = np.empty(3)
        sensed_elongations(self._sens, np.ascontiguousarray(counts, dtype=np.int64), q)
        return q

    def describe(self) -> dict:
        return {"policy": type(self).__name__, "controller": self.controller.describe(),
                "path": self.path.describe(), "ramp": self.ramp, "duration": self.duration,
                "rate_hz": self.rate_hz, "rig_model": self.rig_model.name,
                "p0": self.p0.tolist(), "q_start": self.q_start.tolist()}
