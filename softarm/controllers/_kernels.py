"""Compiled controller kernels and their dispatch by integer kind.

One dispatch function (rather than passing kernels as first-class functions) keeps every
kernel cacheable by numba and callable from the compiled closed loop.
"""

from __future__ import annotations

import numpy as np

from .._jit import hot
from .laws import AP_KIND, PDFL_KIND, ap_step, pdfl_step

__all__ = ["controller_step", "ctrl_workspace", "FEEDFORWARD_KIND"]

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
