"""Compiled controller kernels and their dispatch by integer kind: the one place where a
compiled loop turns a controller kind into its law (`controller_step` on one section's 3
coordinates, `controller_step_n` on an N-section arm's 3N, the same kinds and laws).

One dispatch function (rather than passing kernels as first-class functions) keeps every
kernel cacheable by numba and callable from the compiled closed loop.
"""

from __future__ import annotations

import numpy as np

from .._jit import hot
from softarm.model.multisection_dynamics import mass_gravity_into, velocity_product_into, workspace
from .laws import (AP_KIND, PDFL_KIND, ap_errors, ap_law, ap_step, c_times_v_points, pdfl_law,
                   pdfl_step)

__all__ = ["controller_step", "ctrl_workspace", "FEEDFORWARD_KIND", "controller_step_n",
           "ctrl_workspace_n", "pdfl_step_n", "ap_step_n"]

#: open-loop pressure programme (used by `simulation.simulate_open_loop`); params = (A_eff,)
FEEDFORWARD_KIND = 2


def ctrl_workspace():
    """Scratch for the one-section controller kernels: (unused, M (3, 3), G (3,), seven (3,)
    vectors).

    Plain Python (called once per run; not compiled, which saves a first run ~0.3 s)."""
    return (np.zeros(0), np.zeros((3, 3)), np.zeros(3), np.zeros(3), np.zeros(3),
            np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))


@hot
def controller_step(kind, params, model, state, t, dt, q, qd, ref, tau, work):
    """Run controller `kind` for one period; writes tau (3,) [N], updates state in place.

    `ref` is the reference row ``(q_ref, qd_ref, qdd_ref)``, three (3,) arrays.
    """
    qr, qdr, qddr = ref
    if kind == PDFL_KIND:
        pdfl_step(params, model, state, t, dt, q, qd, qr, qdr, qddr, tau, work)
    elif kind == AP_KIND:
        ap_step(params, model, state, t, dt, q, qd, qr, qdr, qddr, tau, work)
    elif kind == FEEDFORWARD_KIND:
        # a pressure programme played open loop: the "reference" row holds pressures [Pa]
        for i in range(3):
            tau[i] = params[0] * qr[i]
    else:
        for i in range(3):
            tau[i] = 0.0


# ---------------------------------------------------------------- N sections (3N coordinates)
# The same laws (`laws.pdfl_law`, `laws.ap_errors`, `laws.ap_law`) on the coupled N-section
# model terms; a second entry point because numba types a kernel per array shape (the
# one-section model is a (N_PARAMS,) vector, the N-section one an (N, N_PARAMS) array).

def ctrl_workspace_n(n: int):
    """Scratch for the N-section laws: (dynamics work (n, NWORK), mz (3n, 3n), M (3n, 3n),
    G (3n,), seven (3n,) vectors)."""
    m = 3 * n
    mw, mz = workspace(n)
    return (mw, mz, np.zeros((m, m)), np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m),
            np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m))


@hot
def pdfl_step_n(params, P, state, t, dt, q, qd, qr, qdr, qddr, tau, work):
    """Eq. 12 on 3N coordinates (`laws.pdfl_law` on the coupled N-section terms). params =
    (k_p, k_d, use_coriolis) (as `laws.pdfl_step`); work from `ctrl_workspace_n`."""
    mw, mz, mq, gq, tp, cqd = work[0], work[1], work[2], work[3], work[4], work[5]
    mass_gravity_into(P, q, mw, mz, mq, gq)
    if params[2] != 0.0:
        velocity_product_into(P, q, qd, mw, cqd)                 # C(q, qd) qd
    else:
        for i in range(3 * P.shape[0]):
            cqd[i] = 0.0
    pdfl_law(params, P, q, qd, qr, qdr, qddr, mq, gq, cqd, tp, tau)


@hot
def ap_step_n(params, P, state, t, dt, q, qd, qr, qdr, qddr, tau, work):
    """Eqs. 13-17 on 3N coordinates (`laws.ap_errors`, `laws.ap_law` on the coupled
    N-section terms). params as `laws.ap_step` (Lambda, k_g, Gamma_K, Gamma_D,
    use_coriolis, sigma, use_bounds, K_lo, K_hi, D_lo, D_hi); state = thetahat (6N,) =
    (Khat_1..3N, Dhat_1..3N); work from `ctrl_workspace_n`."""
    mw, mz, mq, gq = work[0], work[1], work[2], work[3]
    v, a, r = work[4], work[5], work[6]
    wp, wm, hp, hm = work[7], work[8], work[9], work[10]
    mass_gravity_into(P, q, mw, mz, mq, gq)
    ap_errors(params[0], q, qd, qr, qdr, qddr, v, a, r)
    if params[4] != 0.0:
        c_times_v_points(qd, v, wp, wm)
        velocity_product_into(P, q, wp, mw, hp)
        velocity_product_into(P, q, wm, mw, hm)
    ap_law(params, state, dt, q, mq, gq, v, a, r, hp, hm, tau)


@hot
def controller_step_n(kind, params, P, state, t, dt, q, qd, ref, tau, work):
    """Run N-section controller `kind` (`PDFL_KIND`, `AP_KIND`) for one period; writes tau
    (3N,) [N] and updates state in place (unknown kinds command zero force).

    `ref` is the reference row ``(q_ref, qd_ref, qdd_ref)``, three (3N,) arrays (as
    `controllers._kernels.controller_step`'s).
    """
    qr, qdr, qddr = ref
    if kind == PDFL_KIND:
        pdfl_step_n(params, P, state, t, dt, q, qd, qr, qdr, qddr, tau, work)
    elif kind == AP_KIND:
        ap_step_n(params, P, state, t, dt, q, qd, qr, qdr, qddr, tau, work)
    else:
        for i in range(3 * P.shape[0]):
            tau[i] = 0.0
