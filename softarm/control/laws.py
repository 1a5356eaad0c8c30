"""The compiled control laws: PDFL (Eq. 12) and adaptive passivity (Eqs. 13-17), written once.

A leaf of the controllers package: the laws and their integer kinds, which the dispatch
(`_kernels.controller_step`), the public classes (`pdfl.PDFL`,
`adaptive_passivity.AdaptivePassivity`, where the laws are written out and their signs
argued) and the N-section controllers (`multisection`) all import.

The equations are written once, on stacked 3N coordinates (N sections, ``P`` the (N,
N_PARAMS) stacked `Arm.vector` rows), as `numba` inline kernels that take the model terms
already evaluated: `pdfl_law` (Eq. 12), `ap_errors` (Eqs. 13-14), `ap_law` (Eqs. 15-17). A
one-section arm is N = 1: `pdfl_step` and `ap_step` evaluate M, G and C of the one-section
model in closed form (`softarm.model.dynamics`) and run these same laws on ``model`` viewed as one
row; `_kernels.pdfl_step_n` and `_kernels.ap_step_n` evaluate the coupled N-section
terms (`softarm.model.multisection_dynamics`, bit for bit `Arm`'s for N = 1) and run them too. All
kernels are `softarm._jit.hot` or `inline` (allocation-free, in the tick).
"""

from __future__ import annotations

from .._jit import hot, inline
from softarm.model.dynamics import mass_gravity_into, velocity_product_into
from softarm.model.indices import P_D, P_K

__all__ = ["PDFL_KIND", "AP_KIND", "pdfl_step", "ap_step", "pdfl_law", "ap_errors",
           "ap_law", "c_times_v_points"]

#: the kinds `controller_step` dispatches on
PDFL_KIND = 0
AP_KIND = 1


# --------------------------------------------------------------------------- the laws (3N)
@inline
def pdfl_law(params, P, q, qd, qr, qdr, qddr, mq, gq, cqd, tp, tau):
    """Eq. 12 on 3N coordinates, given the model terms: tau = M tau' + C qd + D qd + K q + G.

    params = (k_p, k_d, use_coriolis); P (N, N_PARAMS) (its D and K per actuator); mq
    (3N, 3N) = M(q), gq (3N,) = G(q), cqd (3N,) = C(q, qd) qd (zeros if C is dropped); tp
    (3N,) scratch (tau'); writes tau (3N,) [N].
    """
    kp, kd = params[0], params[1]
    m = q.shape[0]
    for i in range(m):
        e = q[i] - qr[i]
        ed = qd[i] - qdr[i]
        tp[i] = qddr[i] - kd * ed - kp * e                      # tau'
    for i in range(m):
        j, k = i // 3, i % 3
        acc = mq[i, 0] * tp[0]                                  # alpha tau', left to right
        for c in range(1, m):
            acc += mq[i, c] * tp[c]
        acc += cqd[i] + P[j, P_D + k] * qd[i] + P[j, P_K + k] * q[i] + gq[i]  # beta
        tau[i] = acc


@inline
def ap_errors(lam, q, qd, qr, qdr, qddr, v, a, r):
    """Eqs. 13-14 on 3N coordinates: v = qd_d - Lambda e, a = qdd_d - Lambda edot, r = qd - v
    into v, a, r (3N,), e = q - q_d."""
    for i in range(q.shape[0]):
        e = q[i] - qr[i]
        ed = qd[i] - qdr[i]
        v[i] = qdr[i] - lam * e
        a[i] = qddr[i] - lam * ed
        r[i] = qd[i] - v[i]


@inline
def c_times_v_points(qd, v, wp, wm):
    """wp = qd + v, wm = qd - v: where the AP law's C(q, qd) v is evaluated.

    Christoffel symbols are symmetric in their velocity indices, so C(q, qd) v =
    (c(qd + v) - c(qd - v)) / 4 with c(w) = C(q, w) w in closed form (`ap_law` takes c(wp),
    c(wm)).
    """
    for i in range(qd.shape[0]):
        wp[i] = qd[i] + v[i]
        wm[i] = qd[i] - v[i]


@inline
def ap_law(params, state, dt, q, mq, gq, v, a, r, hp, hm, tau):
    """Eqs. 15-17 on 3N coordinates, given the model terms and `ap_errors`' v, a, r.

    tau = M a + [C(q, qd) v] + G - k_g r + Khat q + Dhat v (writes tau (3N,) [N]), then the
    adaptation law (Eq. 16) by explicit Euler over dt [s] and the optional bounds, on state =
    thetahat (6N,) = (Khat_1..3N, Dhat_1..3N). params = (Lambda, k_g, Gamma_K, Gamma_D,
    use_coriolis, sigma, use_bounds, K_lo, K_hi, D_lo, D_hi); hp, hm (3N,) = c(qd + v),
    c(qd - v) (`c_times_v_points`; read only with use_coriolis).
    """
    kg, gk, gd, use_c, sigma = params[1], params[2], params[3], params[4], params[5]
    m = q.shape[0]
    for i in range(m):
        acc = mq[i, 0] * a[0]
        for c in range(1, m):
            acc += mq[i, c] * a[c]
        acc = acc + gq[i] - kg * r[i]
        acc += state[i] * q[i] + state[m + i] * v[i]              # Y thetahat
        if use_c != 0.0:
            acc += 0.25 * (hp[i] - hm[i])                         # C(q, qd) v
        tau[i] = acc
    # adaptation law (Eq. 16), explicit Euler over the period
    for i in range(m):
        state[i] -= dt / gk * (q[i] * r[i] + sigma * state[i])
        state[m + i] -= dt / gd * (v[i] * r[i] + sigma * state[m + i])
    if params[6] != 0.0:
        for i in range(m):
            state[i] = min(max(state[i], params[7]), params[8])
            state[m + i] = min(max(state[m + i], params[9]), params[10])


# --------------------------------------------------------------------------- N = 1
@hot
def pdfl_step(params, model, state, t, dt, q, qd, qr, qdr, qddr, tau, work):
    """Eq. 12 for one section (`pdfl_law` with N = 1). params = (k_p, k_d, use_coriolis); no
    state; work from `_kernels.ctrl_workspace`."""
    mq, gq, tp, cqd = work[1], work[2], work[3], work[4]
    mass_gravity_into(model, q, mq, gq)
    if params[2] != 0.0:
        velocity_product_into(model, q, qd, cqd)                 # C(q, qd) qd
    else:
        for i in range(3):
            cqd[i] = 0.0
    pdfl_law(params, model.reshape((1, model.shape[0])), q, qd, qr, qdr, qddr, mq, gq, cqd,
             tp, tau)


@hot
def ap_step(params, model, state, t, dt, q, qd, qr, qdr, qddr, tau, work):
    """Eqs. 13-17 for one section (`ap_errors`, `ap_law` with N = 1). params as `ap_law`;
    state = thetahat (6,) = (Khat_1..3, Dhat_1..3); work from `_kernels.ctrl_workspace`."""
    mq, gq = work[1], work[2]
    v, a, r, wp, wm, hp, hm = work[3], work[4], work[5], work[6], work[7], work[8], work[9]
    mass_gravity_into(model, q, mq, gq)
    ap_errors(params[0], q, qd, qr, qdr, qddr, v, a, r)
    if params[4] != 0.0:
        c_times_v_points(qd, v, wp, wm)
        velocity_product_into(model, q, wp, hp)
        velocity_product_into(model, q, wm, hm)
    ap_law(params, state, dt, q, mq, gq, v, a, r, hp, hm, tau)
