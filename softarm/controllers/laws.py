"""The compiled control laws: PDFL (Eq. 12) and adaptive passivity (Eqs. 13-17).

A leaf of the controllers package: the kernels and their integer kinds, which the dispatch
(`_kernels.controller_step`) and the public classes (`pdfl.PDFL`,
`adaptive_passivity.AdaptivePassivity`, where the laws are written out and their signs
argued) both import. All of them are `softarm._jit.hot` (allocation-free, in the tick).
"""

from __future__ import annotations

from .._jit import hot
from ..dynamics import mass_gravity_into, velocity_product_into
from ..indices import P_D, P_K

__all__ = ["PDFL_KIND", "AP_KIND", "pdfl_step", "ap_step"]

#: the kinds `controller_step` dispatches on
PDFL_KIND = 0
AP_KIND = 1


@hot
def pdfl_step(params, model, state, t, dt, q, qd, qr, qdr, qddr, tau, work):
    """Eq. 12. params = (k_p, k_d, use_coriolis); no state."""
    kp, kd, use_c = params[0], params[1], params[2]
    mq, gq, tp, cqd = work[1], work[2], work[4], work[5]
    mass_gravity_into(model, q, mq, gq)
    if use_c != 0.0:
        velocity_product_into(model, q, qd, cqd)                 # C(q, qd) qd
    else:
        cqd[0] = 0.0
        cqd[1] = 0.0
        cqd[2] = 0.0
    for i in range(3):
        e = q[i] - qr[i]
        ed = qd[i] - qdr[i]
        tp[i] = qddr[i] - kd * ed - kp * e                      # tau'
    for i in range(3):
        acc = mq[i, 0] * tp[0] + mq[i, 1] * tp[1] + mq[i, 2] * tp[2]            # alpha tau'
        acc += cqd[i] + model[P_D + i] * qd[i] + model[P_K + i] * q[i] + gq[i]  # beta
        tau[i] = acc


@hot
def _c_times_v(model, q, qd, v, out, wp, wm, hp, hm):
    """C(q, qd) v into out[:, 0] (out is (3, 3) scratch); wp, wm, hp, hm (3,) scratch."""
    for i in range(3):
        wp[i] = qd[i] + v[i]
        wm[i] = qd[i] - v[i]
    velocity_product_into(model, q, wp, hp)
    velocity_product_into(model, q, wm, hm)
    for i in range(3):
        out[i, 0] = 0.25 * (hp[i] - hm[i])


@hot
def ap_step(params, model, state, t, dt, q, qd, qr, qdr, qddr, tau, work):
    """Eqs. 13–17. params = (Lambda, k_g, Gamma_K, Gamma_D, use_coriolis, sigma, use_bounds,
    K_lo, K_hi, D_lo, D_hi); state = thetahat (6,) = (Khat_1..3, Dhat_1..3)."""
    lam, kg, gk, gd, use_c, sigma = params[0], params[1], params[2], params[3], params[4], params[5]
    mq, gq, cv = work[1], work[2], work[3]
    v, a, r = work[4], work[5], work[6]
    mass_gravity_into(model, q, mq, gq)
    for i in range(3):
        e = q[i] - qr[i]
        ed = qd[i] - qdr[i]
        v[i] = qdr[i] - lam * e
        a[i] = qddr[i] - lam * ed
        r[i] = qd[i] - v[i]
    if use_c != 0.0:
        # C(q, qd) v: Christoffel symbols are symmetric in their velocity indices, so
        # C(q, qd) v = (h(qd + v) - h(qd - v)) / 4 with h(w) = C(q, w) w in closed form
        _c_times_v(model, q, qd, v, cv, work[7], work[8], work[9], work[10])
    for i in range(3):
        acc = mq[i, 0] * a[0] + mq[i, 1] * a[1] + mq[i, 2] * a[2] + gq[i] - kg * r[i]
        acc += state[i] * q[i] + state[3 + i] * v[i]              # Y thetahat
        if use_c != 0.0:
            acc += cv[i, 0]
        tau[i] = acc
    # adaptation law (Eq. 16), explicit Euler over the period
    for i in range(3):
        state[i] -= dt / gk * (q[i] * r[i] + sigma * state[i])
        state[3 + i] -= dt / gd * (v[i] * r[i] + sigma * state[3 + i])
    if params[6] != 0.0:
        for i in range(3):
            state[i] = min(max(state[i], params[7]), params[8])
            state[3 + i] = min(max(state[3 + i], params[9]), params[10])
