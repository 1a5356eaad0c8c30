"""One closed-loop tick, written once: sense, estimate, control, actuate, advance, check.

Every user of the sampled-data chain runs these stages and nothing else:

==============  ==========================================================  =====================
stage           what it does                                                run by
==============  ==========================================================  =====================
`sense`         rig side: encoder counts and pressure readings of the       simulator, SimPlant
                plant state
`estimate`      host side: counts -> compensated elongations, velocity      simulator, policy
                filter (from a `Sensing` description only)
`control`       controller kernel, then force -> pressure in the realisable  simulator, policy
                range (saturations counted; NaN pressures if not finite)
`apply`         rig side: DAC + regulator setpoint, the valve's static      simulator, SimPlant,
                errors, the dead-time line, `advance` over the tick and      identification
                `check` after every plant step
==============  ==========================================================  =====================

State is named: the truth plant's description is a `Plant`, the valves' discrete state (the
dead-time line, hysteresis and repeatability) a `Valves`, the host's estimate a `Estimate`, a
controller a `Ctrl`, a reference a `Ref` -- namedtuples of arrays, which numba passes without
copies and whose fields are resolved at compile time. The plant state x is one float64 vector
of `NX` (layout in `softarm.twin.plant`).

The dead-time line is indexed by plant step s (RK4 step of h): the valves see at step s the
setpoint written at step s - d, d = dead_time / h; a fractional d blends the two neighbouring
steps linearly (exact at whole steps), the same in the simulator, the simulated rig and
identification.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba as nb
import numpy as np

from softarm._jit import hot
from .actuation import (R_GAIN, R_HYST, R_LIN, R_OFFSET, R_REP, force_to_pressure,
                        regulator_setpoint, regulator_static, repeatability_step)
from softarm.control._kernels import controller_step
from .plant import NX, rk4_step
from .sensing import S_PRES, pressure_reading, sensed_counts, sensed_elongations, velocity_update

__all__ = ["Plant", "Valves", "Estimate", "Ctrl", "Ref", "sense", "estimate", "control",
           "command", "apply", "advance", "check", "delayed_setpoint", "make_valves",
           "STATUS", "dead_time_steps"]

jit = nb.njit(cache=True, error_model="numpy")
#: the per-step stages are inlined at numba level into their callers: passing namedtuples of
#: arrays across a call boundary costs reference counting that shows in the tick
inline = nb.njit(cache=True, error_model="numpy", inline="always")

#: why a run stopped (the `status` of `check` and of the loops)
STATUS = {
    0: "completed",
    1: "non-finite plant state (integration blew up)",
    2: "runaway hysteresis (|h| above limits.hysteresis_max)",
    3: "actuator elongation outside its physical range (limits.elongation_min/max)",
    4: "controller output not finite",
}

#: the truth plant: Arm, Regulator, Actuator, Payload vectors and (elongation_min,
#: elongation_max, hysteresis_max) limits
Plant = namedtuple("Plant", ["arm", "reg", "act", "pay", "limits"])
#: the valves' discrete state: dead-time line ring (nd + 2, 3) [Pa] of the pressures the valves
#: regulate to, p0 (3,) [Pa] before the first step, delay (2,) = (whole steps, fraction),
#: hysteresis operator state hs (3,) [Pa], repeatability error rep (3,) [Pa]; and two (3,)
#: scratch rows [Pa]: target (what they regulate to this tick) and ps (what the plant sees
#: this step). Kept out of the plant's workspace, which every RHS call passes on.
Valves = namedtuple("Valves", ["ring", "p0", "delay", "hs", "rep", "target", "ps"])
#: the host's estimate: q (3,) [m], qd (3,) [m/s], q_prev (3,) [m], counts (3,) int64
Estimate = namedtuple("Estimate", ["q", "qd", "q_prev", "counts"])
#: a compiled controller: kind, params, nominal model vector, and (A_eff, p_min, p_max)
Ctrl = namedtuple("Ctrl", ["kind", "params", "model", "prange"])
#: a reference: q, qd, qdd (N, 3)
Ref = namedtuple("Ref", ["q", "qd", "qdd"])


@hot
def dead_time_steps(dead_time, h):
    """(whole steps, fraction) of a dead time [s] in plant steps of h [s]."""
    ratio = dead_time / h
    nd = int(math.floor(ratio + 1e-9))
    frac = max(ratio - nd, 0.0)
    if frac < 1e-9:
        frac = 0.0
    return nd, frac


@jit
def new_valves(p0, dead_time, h):
    """Fresh `Valves` at rest under p0 (3,) [Pa] for a dead time [s] in plant steps of h [s]."""
    nd, frac = dead_time_steps(dead_time, h)
    ring = np.empty((nd + 2, 3))
    for j in range(nd + 2):
        for i in range(3):
            ring[j, i] = p0[i]
    delay = np.empty(2)
    delay[0] = nd
    delay[1] = frac
    return Valves(ring, p0.copy(), delay, p0.copy(), np.zeros(3), np.zeros(3), np.zeros(3))


def make_valves(reg, p0, h: float) -> Valves:
    """Fresh `Valves` for a `Regulator` at rest under p0 (3,) [Pa], plant step h [s]."""
    p0 = np.ascontiguousarray(np.broadcast_to(np.asarray(p0, dtype=float), (3,)))
    # its Python function: the same arrays, without compiling the constructor (compiled only
    # where a kernel calls it, identification's); saves a first-ever run ~0.5 s
    return new_valves.py_func(p0, float(reg.dead_time), float(h))


# --------------------------------------------------------------------------- stages
@inline
def sense(sens, x, noise_k, counts, p_meas):
    """Rig side: encoder counts (3,) and pressure readings p_meas (3,) [Pa] at plant state x.

    noise_k (3,) [Pa] is this sample's pressure-sensor noise. An ideal encoder (resolution 0)
    writes no counts.
    """
    sensed_counts(sens, x[0:3], counts)
    pressure_reading(x[9:12], noise_k, sens[S_PRES], p_meas)


@inline
def estimate(sens, alpha, first, est):
    """Host side: est.q from est.counts (linear-ratio compensation), then the velocity filter.

    alpha (2,) = (dt of this step [s], filter gain) from `Sensing.alpha`; on the first sample
    the velocity starts at 0.
    """
    sensed_elongations(sens, est.counts, est.q)
    velocity_update(alpha, est.q, est.q_prev, est.qd, first)


@inline
def command(ctrl, tau, p_cmd):
    """Pressures p_cmd (3,) [Pa] for forces tau (3,) [N]: the saturation count (0-3), or -1
    with NaN pressures if a force is not finite."""
    if not (math.isfinite(tau[0]) and math.isfinite(tau[1]) and math.isfinite(tau[2])):
        for i in range(3):
            p_cmd[i] = math.nan
        return -1
    pr = ctrl.prange
    return force_to_pressure(tau, pr[0], pr[1], pr[2], p_cmd)


@inline
def control(ctrl, cstate, t, dt, est, ref, k, tau, p_cmd, cwork):
    """The controller's step on reference row k, then `command`; returns its count."""
    controller_step(ctrl.kind, ctrl.params, ctrl.model, cstate, t, dt, est.q, est.qd,
                    (ref.q[k], ref.qd[k], ref.qdd[k]), tau, cwork)
    return command(ctrl, tau, p_cmd)


@inline
def check(x, limits):
    """0 if the plant state x (NX,) is healthy, else the `STATUS` code of what failed."""
    for i in range(NX):
        if not math.isfinite(x[i]):
            return 1
    for i in range(3):
        if abs(x[6 + i]) > limits[2]:
            return 2
    for i in range(3):
        if x[i] < limits[0] or x[i] > limits[1]:
            return 3
    return 0


@inline
def delayed_setpoint(valves, s, out):
    """out (3,) [Pa]: what the valves regulate to at plant step s (the dead-time line)."""
    ring = valves.ring
    nring = ring.shape[0]
    nd = int(valves.delay[0])
    frac = valves.delay[1]
    src = s - nd
    for i in range(3):
        a = ring[src % nring, i] if src >= 0 else valves.p0[i]
        if frac > 0.0:
            b = ring[(src - 1) % nring, i] if src - 1 >= 0 else valves.p0[i]
            out[i] = (1.0 - frac) * a + frac * b
        else:
            out[i] = a


@inline
def _has_static_errors(reg):
    if reg[R_LIN] != 0.0 or reg[R_HYST] > 0.0 or reg[R_REP] > 0.0:
        return True
    for i in range(3):
        if reg[R_GAIN + i] != 0.0 or reg[R_OFFSET + i] != 0.0:
            return True
    return False


@inline
def advance(plant, valves, x, s, h, f_tip, ps, ws):
    """One RK4 step of h [s] of the plant state x at plant step s (the valves delayed)."""
    delayed_setpoint(valves, s, ps)
    rk4_step(plant.arm, plant.reg, plant.act, plant.pay, x, ps, f_tip, h, ws)


@inline
def apply(plant, valves, x, x_good, s0, nsteps, h, sp, xi, f_tip, p_set, ws):
    """Rig side of one tick: setpoints sp (3,) [Pa] for nsteps plant steps of h from step s0.

    The DAC and regulator quantise and clamp sp (`p_set` (3,) receives the setpoint the
    valves were sent); their static errors (hysteresis, gain, offset, linearity, the
    repeatability error advanced with standard normals xi (3,)) give the pressure they
    regulate to, which enters the dead-time line at every step. After every step `check`
    runs; x_good keeps the last state that passed. Returns (status, steps done).
    """
    regulator_setpoint(plant.reg, sp, p_set)
    ps = valves.ps
    target = valves.target
    if _has_static_errors(plant.reg):
        repeatability_step(plant.reg, nsteps * h, xi, valves.rep)
        regulator_static(plant.reg, p_set, valves.hs, valves.rep, target)
    else:
        for i in range(3):
            target[i] = p_set[i]
    ring = valves.ring
    nring = ring.shape[0]
    for j in range(nsteps):
        s = s0 + j
        for i in range(3):
            ring[s % nring, i] = target[i]
        for i in range(NX):
            x_good[i] = x[i]
        advance(plant, valves, x, s, h, f_tip, ps, ws)
        status = check(x, plant.limits)
        if status != 0:
            return status, j + 1
    return 0, nsteps
