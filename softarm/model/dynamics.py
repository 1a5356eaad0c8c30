"""Euler–Lagrange dynamics of one three-actuator PCC section (docs/model.md §4–7).

    M(q) qdd + C(q, qd) qd + D qd + K q + G(q) + H = J(q)^T F_ext + tau

Derivation used here (so a reader can check it line by line). Work in z = (u, v, s) (see
`kinematics`); with rho = (u, v), x = ``|rho|^2``, sigma = rho . rhod, the kinetic energy
T = 1/2 int_0^1 (m ``|dP/dt|^2`` + w_b^T diag(Ixx, Ixx, Izz) w_b) dxi is, by the arm's symmetry
about its axis, ::

    2 T = a |rhod|^2 + b sigma^2 + 2 e sigma sd + c sd^2,
    M_z = [[a I2 + b rho rho^T, e rho], [e rho^T, c]],

    a = m s^2 A1 + Ixx / 3 + x (Ixx B1 + Izz A1),   b = m s^2 A2 - (Ixx B1 + Izz A1),
    e = m s A3,                                       c = m A4,

from P = s (f1 u, f1 v, f2) and the body angular velocity w_b = (xi I - f1 W + f3 W^2) wd,
wd = (-vd, ud, 0). A1..A4, B1 are the exact xi-integrals of products of f1, f2, f3 (power
series in x, `_series`). The potential of gravity is V = -m s (F1 (g_x u + g_y v) + F2 g_z),
F1 = int f1, F2 = int f2. Since z = A q + b is linear, M = A^T M_z A, C = A^T C_z A,
G = A^T dV/dz. Christoffel symbols (paper Eq. 8) are formed from dM_z/dz in closed form.

All functions are ``numba.njit(cache=True)`` kernels on float64 arrays taking ``p = Arm.vector``.
`forward_dynamics`, `mass_gravity_into` and `velocity_product_into` work on scalars (the
inertia coefficients a, b, e, c and the closed-form Coriolis vector below) and write into
caller-provided arrays: they allocate nothing and are the ones the closed-loop simulator and
the controllers call. The array-based `model_z_into` (with the full dM/dz and the Christoffel
symbols) serves `mass_matrix_derivative` and `coriolis_matrix`, and is the independent route
the tests check the closed forms against.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from softarm._jit import hot
from . import _series
from .kinematics import _COSB, _SINB, _SQ3, a_matrix, n_terms, shape_scalars, solve3_scalars, z_of_q
from .indices import P_AEFF, P_D, P_G, P_HA, P_HB, P_HG, P_IXX, P_IZZ, P_K, P_L0, P_M, P_R

__all__ = ["mass_matrix", "mass_matrix_derivative", "coriolis_matrix", "gravity_vector",
           "hysteresis_rate", "forward_dynamics", "forward_dynamics_alloc", "potential_energy",
           "model_z_into", "mass_gravity_into", "velocity_product_into", "section_rhs",
           "coefficients_g", "z_to_q_into",
           "NWORK"]

_DYN = _series.DYN
_ND = _series.N_DYN
_DCUTS = _series.DYN_CUTS

jit = nb.njit(cache=True, error_model="numpy")

#: size of the scratch buffer that `model_z_into` needs
NWORK = 14


@hot
def _integrals(x, c):
    """A1, A2, A3, A4, B1, F1, F2 and their x-derivatives at x = phi^2, into c (14,)."""
    n = n_terms(x, _DCUTS)
    for j in range(14):
        c[j] = _DYN[n - 1, j]
    for k in range(n - 2, -1, -1):
        for j in range(14):
            c[j] = c[j] * x + _DYN[k, j]


@hot
def model_z_into(p, z, mz, dmz, gz, c):
    """Inertia M_z (3, 3), its derivatives dmz[i] = dM_z/dz_i (3, 3, 3) and gravity dV/dz (3,).

    c is a scratch buffer of size `NWORK`. Everything is in z = (u, v, s) coordinates.
    """
    u, v, s = z[0], z[1], z[2]
    a, b, e, cc, ax, bx, ex, cx, as_, bs, es, gz[0], gz[1], gz[2] = _coefficients(p, u, v, s)
    mz[0, 0] = a + b * u * u
    mz[0, 1] = b * u * v
    mz[1, 0] = mz[0, 1]
    mz[1, 1] = a + b * v * v
    mz[0, 2] = e * u
    mz[2, 0] = mz[0, 2]
    mz[1, 2] = e * v
    mz[2, 1] = mz[1, 2]
    mz[2, 2] = cc
    # dM/du and dM/dv: d(.)/du = 2 u d(.)/dx for the scalar coefficients
    for i in range(2):
        w = z[i]
        da, db, de, dc = 2.0 * w * ax, 2.0 * w * bx, 2.0 * w * ex, 2.0 * w * cx
        d = dmz[i]
        d[0, 0] = da + db * u * u
        d[0, 1] = db * u * v
        d[1, 1] = da + db * v * v
        d[0, 2] = de * u
        d[1, 2] = de * v
        d[2, 2] = dc
        if i == 0:
            d[0, 0] += 2.0 * b * u
            d[0, 1] += b * v
            d[0, 2] += e
        else:
            d[1, 1] += 2.0 * b * v
            d[0, 1] += b * u
            d[1, 2] += e
        d[1, 0] = d[0, 1]
        d[2, 0] = d[0, 2]
        d[2, 1] = d[1, 2]
    d = dmz[2]
    d[0, 0] = as_ + bs * u * u
    d[0, 1] = bs * u * v
    d[1, 0] = d[0, 1]
    d[1, 1] = as_ + bs * v * v
    d[0, 2] = es * u
    d[2, 0] = d[0, 2]
    d[1, 2] = es * v
    d[2, 1] = d[1, 2]
    d[2, 2] = 0.0


@hot
def _congruence(a, mz, out):
    """out = A^T mz A for 3x3 matrices."""
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                for l in range(3):
                    acc += a[k, i] * mz[k, l] * a[l, j]
            out[i, j] = acc


@jit
def _work(p, q):
    z = np.empty(3)
    z_of_q(p, q, z)
    mz = np.empty((3, 3))
    dmz = np.empty((3, 3, 3))
    gz = np.empty(3)
    c = np.empty(NWORK)
    model_z_into(p, z, mz, dmz, gz, c)
    a = np.empty((3, 3))
    a_matrix(p, a)
    return z, mz, dmz, gz, a


@jit
def mass_matrix(p, q):
    """M(q) (3, 3) [kg]."""
    out = np.empty((3, 3))
    g = np.empty(3)
    mass_gravity_into(p, q, out, g)
    return out


@jit
def mass_matrix_derivative(p, q):
    """dM/dq (3, 3, 3) [kg/m], index [i] = dM/dq_i."""
    z, mz, dmz, gz, a = _work(p, q)
    out = np.zeros((3, 3, 3))
    tmp = np.empty((3, 3))
    for i in range(3):
        for k in range(3):
            _congruence(a, dmz[k], tmp)
            out[i] += a[k, i] * tmp
    return out


@hot
def _christoffel_z(dmz, zd, cz):
    """C_z[k, j] = sum_i 1/2 (dM[k,j]/dz_i + dM[k,i]/dz_j - dM[i,j]/dz_k) zd_i (paper Eq. 8)."""
    for k in range(3):
        for j in range(3):
            acc = 0.0
            for i in range(3):
                acc += 0.5 * (dmz[i, k, j] + dmz[j, k, i] - dmz[k, i, j]) * zd[i]
            cz[k, j] = acc


@jit
def coriolis_matrix(p, q, qd):
    """Full Christoffel matrix C(q, qd) (3, 3) [kg/s] (not only C qd)."""
    z, mz, dmz, gz, a = _work(p, q)
    zd = a @ qd
    cz = np.empty((3, 3))
    _christoffel_z(dmz, zd, cz)
    out = np.empty((3, 3))
    _congruence(a, cz, out)
    return out


@jit
def gravity_vector(p, q):
    """G(q) = dV/dq (3,) [N]."""
    out = np.empty((3, 3))
    g = np.empty(3)
    mass_gravity_into(p, q, out, g)
    return g


@jit
def potential_energy(p, q):
    """Gravitational plus elastic potential energy V(q) [J] (zero at q = 0 for elasticity)."""
    z = np.empty(3)
    z_of_q(p, q, z)
    c = np.empty(NWORK)
    _integrals(z[0] * z[0] + z[1] * z[1], c)
    g = p[P_G:P_G + 3]
    vg = -p[P_M] * z[2] * (c[5] * (g[0] * z[0] + g[1] * z[1]) + c[6] * g[2])
    ve = 0.0
    for i in range(3):
        ve += 0.5 * p[P_K + i] * q[i] * q[i]
    return vg + ve


@hot
def hysteresis_rate_into(p, qd, h, out):
    """Bouc–Wen rate form (docs/model.md §7), written into out (3,) [N/s].

    hdot_i = qd_i (alpha_h - (beta_h sgn(qd_i h_i) + gamma_h) |h_i|).
    """
    al, be, ga = p[P_HA], p[P_HB], p[P_HG]
    for i in range(3):
        sg = 1.0 if qd[i] * h[i] > 0.0 else (-1.0 if qd[i] * h[i] < 0.0 else 0.0)
        out[i] = qd[i] * (al - (be * sg + ga) * abs(h[i]))


@jit
def hysteresis_rate(p, qd, h):
    """Bouc–Wen hdot (3,) [N/s] for qd (3,) [m/s] and h (3,) [N]."""
    out = np.empty(3)
    hysteresis_rate_into(p, qd, h, out)
    return out


@hot
def _coefficients(p, u, v, s):
    """The scalar coefficients of T and V at z = (u, v, s), without arrays (hot path).

    Returns a, b, e, c; their x-derivatives a_x, b_x, e_x, c_x and s-derivatives a_s, b_s,
    e_s (c_s = 0); and dV/dz = (g_u, g_v, g_s). See the module docstring for the definitions.
    """
    return coefficients_g(p, u, v, s, p[P_G], p[P_G + 1], p[P_G + 2])


@hot
def coefficients_g(p, u, v, s, gx, gy, gz):
    """`_coefficients` with the gravity vector (gx, gy, gz) [m/s^2] given in the section's base
    frame (a section of a multi-section arm sees the base-frame g rotated into its own base)."""
    m, ixx, izz = p[P_M], p[P_IXX], p[P_IZZ]
    x = u * u + v * v
    n = n_terms(x, _DCUTS)
    k = n - 1
    a1, a2, a3, a4, b1, F1, F2 = (_DYN[k, 0], _DYN[k, 1], _DYN[k, 2], _DYN[k, 3], _DYN[k, 4],
                                  _DYN[k, 5], _DYN[k, 6])
    a1x, a2x, a3x, a4x, b1x, F1x, F2x = (_DYN[k, 7], _DYN[k, 8], _DYN[k, 9], _DYN[k, 10],
                                         _DYN[k, 11], _DYN[k, 12], _DYN[k, 13])
    for k in range(n - 2, -1, -1):
        a1 = a1 * x + _DYN[k, 0]
        a2 = a2 * x + _DYN[k, 1]
        a3 = a3 * x + _DYN[k, 2]
        a4 = a4 * x + _DYN[k, 3]
        b1 = b1 * x + _DYN[k, 4]
        F1 = F1 * x + _DYN[k, 5]
        F2 = F2 * x + _DYN[k, 6]
        a1x = a1x * x + _DYN[k, 7]
        a2x = a2x * x + _DYN[k, 8]
        a3x = a3x * x + _DYN[k, 9]
        a4x = a4x * x + _DYN[k, 10]
        b1x = b1x * x + _DYN[k, 11]
        F1x = F1x * x + _DYN[k, 12]
        F2x = F2x * x + _DYN[k, 13]
    rot = ixx * b1 + izz * a1
    rotx = ixx * b1x + izz * a1x
    ms2 = m * s * s
    a = ms2 * a1 + ixx / 3.0 + x * rot
    b = ms2 * a2 - rot
    e = m * s * a3
    c = m * a4
    ax = ms2 * a1x + rot + x * rotx
    bx = ms2 * a2x - rotx
    ex = m * s * a3x
    cx = m * a4x
    as_ = 2.0 * m * s * a1
    bs = 2.0 * m * s * a2
    es = m * a3
    gp = gx * u + gy * v
    w = 2.0 * (F1x * gp + F2x * gz)
    gu = -m * s * (u * w + F1 * gx)
    gv = -m * s * (v * w + F1 * gy)
    gs = -m * (F1 * gp + F2 * gz)
    return a, b, e, c, ax, bx, ex, cx, as_, bs, es, gu, gv, gs


@hot
def _velocity_product_z(u, v, ud, vd, sd, k):
    """C_z(z, zd) zd in closed form (k = the coefficients b, e, a_x, b_x, e_x, c_x, a_s, b_s,
    e_s of `coefficients_g`), from Lagrange's equations of
    2T = a |rhod|^2 + b sigma^2 + 2 e sigma sd + c sd^2:

        h_rho = (2 a_x sigma + a_s sd) rhod
                + ((b - a_x)|rhod|^2 + b_x sigma^2 + b_s sigma sd + (e_s - c_x) sd^2) rho
        h_s   = (e - a_s / 2)|rhod|^2 + (2 e_x - b_s / 2) sigma^2 + 2 c_x sigma sd

    (tests check it against the Christoffel symbols of `coriolis_matrix`).
    """
    b, e, ax, bx, ex, cx, as_, bs, es = k
    sig = u * ud + v * vd
    w2 = ud * ud + vd * vd
    k1 = 2.0 * ax * sig + as_ * sd
    k2 = (b - ax) * w2 + bx * sig * sig + bs * sig * sd + (es - cx) * sd * sd
    hu = k1 * ud + k2 * u
    hv = k1 * vd + k2 * v
    hs = (e - 0.5 * as_) * w2 + (2.0 * ex - 0.5 * bs) * sig * sig + 2.0 * cx * sig * sd
    return hu, hv, hs


@hot
def _state_terms(p, q, qd, o, gx, gy, gz):
    """z = (u, v, s), the inertia coefficients a, b, e, c, dV/dz and C_z zd at (q, qd) (the
    section's entries o..o+2)."""
    ir = 1.0 / p[P_R]
    u = (q[o + 1] + q[o + 2] - 2.0 * q[o + 0]) * (ir / 3.0)
    v = (q[o + 2] - q[o + 1]) * (ir / _SQ3)
    s = p[P_L0] + (q[o + 0] + q[o + 1] + q[o + 2]) * (1.0 / 3.0)
    ud = (qd[o + 1] + qd[o + 2] - 2.0 * qd[o + 0]) * (ir / 3.0)
    vd = (qd[o + 2] - qd[o + 1]) * (ir / _SQ3)
    sd = (qd[o + 0] + qd[o + 1] + qd[o + 2]) * (1.0 / 3.0)
    a, b, e, c, ax, bx, ex, cx, as_, bs, es, gu, gv, gs = coefficients_g(p, u, v, s, gx, gy, gz)
    hu, hv, hs = _velocity_product_z(u, v, ud, vd, sd, (b, e, ax, bx, ex, cx, as_, bs, es))
    return u, v, s, a, b, e, c, gu, gv, gs, hu, hv, hs


@hot
def section_rhs(p, q, qd, tau, h, o, f_tip, g, tip):
    """One section's own terms of the equation of motion in z = (u, v, s); scalars only.

    The section's q, qd, tau, h are entries o..o+2 of the given arrays (o = 0 for one
    section; offsets rather than slices keep the hot path free of array views). Returns u, v,
    s, the right-hand side (f_u, f_v, f_s) of ``M_z zdd = f`` and the entries m00, m01, m02,
    m11, m12, m22 of the symmetric M_z. f = A^-T (tau - D qd - K q - H) - dV/dz - C_z zd
    (+ J_z^T f_tip if `tip`, f_tip = (ft0, ft1, ft2) [N] in the section's base frame, a tuple),
    with gravity g = (gx, gy, gz) [m/s^2] in the section's base frame (a tuple).
    `forward_dynamics` and `multisection_dynamics` share it.
    """
    ft0, ft1, ft2 = f_tip
    gx, gy, gz = g
    r = p[P_R]
    u, v, s, a, b, e, c, gu, gv, gs, hu, hv, hs = _state_terms(p, q, qd, o, gx, gy, gz)
    # generalised non-conservative forces in q, pulled back to z by A^-T
    fu, fv, fs = -gu - hu, -gv - hv, -gs - hs
    for i in range(3):
        fq = tau[o + i] - p[P_D + i] * qd[o + i] - p[P_K + i] * q[o + i] - h[o + i]
        fu -= r * _COSB[i] * fq
        fv -= r * _SINB[i] * fq
        fs += fq
    if tip and (ft0 != 0.0 or ft1 != 0.0 or ft2 != 0.0):
        f1, f2, _, f1p, f2p, _, _, _ = shape_scalars(u * u + v * v)
        fu += s * ((f1 + 2.0 * u * u * f1p) * ft0 + 2.0 * u * v * f1p * ft1
                   + 2.0 * u * f2p * ft2)
        fv += s * (2.0 * u * v * f1p * ft0 + (f1 + 2.0 * v * v * f1p) * ft1
                   + 2.0 * v * f2p * ft2)
        fs += f1 * u * ft0 + f1 * v * ft1 + f2 * ft2
    return (u, v, s, fu, fv, fs, a + b * u * u, b * u * v, e * u, a + b * v * v, e * v, c)


@hot
def forward_dynamics(p, q, qd, tau, h, f_tip, qdd):
    """qdd (3,) [m/s^2] of the equation of motion; allocation-free, scalars only.

    Parameters
    ----------
    p : (N_PARAMS,) float
        `Arm.vector`.
    q, qd, tau, h, f_tip : (3,) float
        Elongations [m], rates [m/s], actuator forces [N], hysteresis forces [N], external force
        at the tip in the base frame [N].
    qdd : (3,) float
        Output accelerations.

    Notes
    -----
    Solved in z: M_z zdd = A^-T (tau - D qd - K q - H) + J_z^T f - dV/dz - C_z zd, then
    qdd = A^-1 zdd, with M_z = [[a I + b rho rho^T, e rho], [e rho^T, c]].
    """
    r = p[P_R]
    _, _, _, fu, fv, fs, m00, m01, m02, m11, m12, m22 = section_rhs(
        p, q, qd, tau, h, 0, (f_tip[0], f_tip[1], f_tip[2]), (p[P_G], p[P_G + 1], p[P_G + 2]),
        True)
    uu, vv, ss = solve3_scalars(m00, m01, m02, m01, m11, m12, m02, m12, m22, fu, fv, fs)
    for i in range(3):
        qdd[i] = ss - r * (uu * _COSB[i] + vv * _SINB[i])


@jit
def forward_dynamics_alloc(p, q, qd, tau, h, f_tip):
    """Allocating convenience form of `forward_dynamics`; returns qdd (3,)."""
    qdd = np.empty(3)
    forward_dynamics(p, q, qd, tau, h, f_tip, qdd)
    return qdd


@hot
def mass_gravity_into(p, q, mq, gq):
    """M(q) (3, 3) and G(q) (3,) into caller arrays; scalars only, no allocation."""
    ir = 1.0 / p[P_R]
    u = (q[1] + q[2] - 2.0 * q[0]) * (ir / 3.0)
    v = (q[2] - q[1]) * (ir / _SQ3)
    s = p[P_L0] + (q[0] + q[1] + q[2]) * (1.0 / 3.0)
    a, b, e, c, _, _, _, _, _, _, _, gu, gv, gs = _coefficients(p, u, v, s)
    z_to_q_into(p, (a + b * u * u, b * u * v, e * u, a + b * v * v, e * v, c), (gu, gv, gs),
                mq, gq, 0)


@hot
def z_to_q_into(p, mz, g_z, mq, gq, o):
    """mq[o:o+3, o:o+3] = A^T M_z A and gq[o:o+3] = A^T g_z for a symmetric M_z given by its
    upper entries ``mz = (m00, m01, m02, m11, m12, m22)`` and ``g_z = (gu, gv, gs)`` (A = dz/dq
    of section `p`); scalars only."""
    m00, m01, m02, m11, m12, m22 = mz
    gu, gv, gs = g_z
    ir = 1.0 / p[P_R]
    ku, kv = ir / 3.0, ir / _SQ3
    # columns i of A = dz/dq
    au = (-2.0 * ku, ku, ku)
    av = (0.0, -kv, kv)
    t = 1.0 / 3.0
    for i in range(3):
        bu = m00 * au[i] + m01 * av[i] + m02 * t
        bv = m01 * au[i] + m11 * av[i] + m12 * t
        bs = m02 * au[i] + m12 * av[i] + m22 * t
        for j in range(i, 3):
            val = au[j] * bu + av[j] * bv + t * bs
            mq[o + i, o + j] = val
            mq[o + j, o + i] = val
        gq[o + i] = au[i] * gu + av[i] * gv + t * gs


@hot
def velocity_product_into(p, q, qd, out):
    """C(q, qd) qd (3,) [N] (Coriolis and centrifugal forces) in closed form."""
    ir = 1.0 / p[P_R]
    _, _, _, _, _, _, _, _, _, _, hu, hv, hs = _state_terms(p, q, qd, 0, p[P_G], p[P_G + 1],
                                                           p[P_G + 2])
    # generalised forces pull back by A^T
    ku, kv = ir / 3.0, ir / _SQ3
    out[0] = -2.0 * ku * hu + hs / 3.0
    out[1] = ku * hu - kv * hv + hs / 3.0
    out[2] = ku * hu + kv * hv + hs / 3.0
