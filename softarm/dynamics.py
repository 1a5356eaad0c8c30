"""Euler–Lagrange dynamics of one three-actuator PCC section (MODEL.md §2).

    M(q) qdd + C(q, qd) qd + D qd + K q + G(q) + H = J(q)^T F_ext + tau

Derivation used here (so a reader can check it line by line). Work in z = (u, v, s) (see
`kinematics`); with rho = (u, v), x = |rho|^2, sigma = rho . rhod, the kinetic energy
T = 1/2 int_0^1 (m |dP/dt|^2 + w_b^T diag(Ixx, Ixx, Izz) w_b) dxi is, by the arm's symmetry
about its axis,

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
The ``*_into`` kernels write into caller-provided arrays and allocate nothing: they are the
ones the closed-loop simulator calls.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from . import _series
from .kinematics import a_matrix, shape_functions, tip_jacobian_z, z_of_q, _COSB, _SINB
from .parameters import P_AEFF, P_D, P_G, P_HA, P_HB, P_HG, P_IXX, P_IZZ, P_K, P_L0, P_M, P_R

__all__ = ["mass_matrix", "mass_matrix_derivative", "coriolis_matrix", "gravity_vector",
           "hysteresis_rate", "forward_dynamics", "forward_dynamics_alloc", "potential_energy",
           "model_z_into", "NWORK"]

_DYN = _series.DYN
_ND = _series.N_DYN

jit = nb.njit(cache=True, error_model="numpy")

#: size of the scratch buffer that `model_z_into` needs
NWORK = 14


@jit
def _integrals(x, c):
    """A1, A2, A3, A4, B1, F1, F2 and their x-derivatives at x = phi^2, into c (14,)."""
    for j in range(14):
        c[j] = _DYN[_ND - 1, j]
    for k in range(_ND - 2, -1, -1):
        for j in range(14):
            c[j] = c[j] * x + _DYN[k, j]


@jit
def model_z_into(p, z, mz, dmz, gz, c):
    """Inertia M_z (3, 3), its derivatives dmz[i] = dM_z/dz_i (3, 3, 3) and gravity dV/dz (3,).

    c is a scratch buffer of size `NWORK`. Everything is in z = (u, v, s) coordinates.
    """
    u, v, s = z[0], z[1], z[2]
    m, ixx, izz = p[P_M], p[P_IXX], p[P_IZZ]
    x = u * u + v * v
    _integrals(x, c)
    a1, a2, a3, a4, b1, F1, F2 = c[0], c[1], c[2], c[3], c[4], c[5], c[6]
    a1x, a2x, a3x, a4x, b1x, F1x, F2x = c[7], c[8], c[9], c[10], c[11], c[12], c[13]
    rot = ixx * b1 + izz * a1
    rotx = ixx * b1x + izz * a1x
    ms2 = m * s * s
    a = ms2 * a1 + ixx / 3.0 + x * rot
    b = ms2 * a2 - rot
    e = m * s * a3
    cc = m * a4
    # d/dx and d/ds of the four scalar coefficients
    ax = ms2 * a1x + rot + x * rotx
    bx = ms2 * a2x - rotx
    ex = m * s * a3x
    cx = m * a4x
    as_ = 2.0 * m * s * a1
    bs = 2.0 * m * s * a2
    es = m * a3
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
    gx, gy, gzz = p[P_G], p[P_G + 1], p[P_G + 2]
    gp = gx * u + gy * v
    gz[0] = -m * s * (2.0 * u * (F1x * gp + F2x * gzz) + F1 * gx)
    gz[1] = -m * s * (2.0 * v * (F1x * gp + F2x * gzz) + F1 * gy)
    gz[2] = -m * (F1 * gp + F2 * gzz)


@jit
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
    z, mz, dmz, gz, a = _work(p, q)
    out = np.empty((3, 3))
    _congruence(a, mz, out)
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


@jit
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
    z, mz, dmz, gz, a = _work(p, q)
    return a.T @ gz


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


@jit
def hysteresis_rate_into(p, qd, h, out):
    """Bouc–Wen rate form (MODEL.md §2), written into out (3,) [N/s].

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


@jit
def _solve_spd3(m, b, x):
    """x = m^-1 b for a symmetric positive definite 3x3 m (Cholesky, no pivoting needed)."""
    l00 = math.sqrt(m[0, 0])
    l10 = m[1, 0] / l00
    l20 = m[2, 0] / l00
    l11 = math.sqrt(m[1, 1] - l10 * l10)
    l21 = (m[2, 1] - l20 * l10) / l11
    l22 = math.sqrt(m[2, 2] - l20 * l20 - l21 * l21)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    x[2] = y2 / l22
    x[1] = (y1 - l21 * x[2]) / l11
    x[0] = (y0 - l10 * x[1] - l20 * x[2]) / l00


@jit
def forward_dynamics(p, q, qd, tau, h, f_tip, qdd, work):
    """qdd (3,) [m/s^2] of the equation of motion; allocation-free.

    Parameters
    ----------
    p : (N_PARAMS,) float
        `Arm.vector`.
    q, qd, tau, h, f_tip : (3,) float
        Elongations [m], rates [m/s], actuator forces [N], hysteresis forces [N], external force
        at the tip in the base frame [N].
    qdd : (3,) float
        Output accelerations.
    work : (>= 64,) float
        Scratch buffer (see `new_work`).

    Notes
    -----
    Solved in z: M_z zdd = A^-T (tau - D qd - K q - H) + J_z^T f - dV/dz - C_z zd, then
    qdd = A^-1 zdd; C_z zd is formed as Mdot zd - 1/2 d(zd^T M zd)/dz, cheaper than C.
    """
    z = work[0:3]
    zd = work[3:6]
    mz = work[6:15].reshape((3, 3))
    dmz = work[15:42].reshape((3, 3, 3))
    gz = work[42:45]
    c = work[45:45 + NWORK]
    fz = work[59:62]
    zdd = work[62:65]
    r = p[P_R]
    z_of_q(p, q, z)
    zd[0] = (qd[1] + qd[2] - 2.0 * qd[0]) / (3.0 * r)
    zd[1] = (qd[2] - qd[1]) / (math.sqrt(3.0) * r)
    zd[2] = (qd[0] + qd[1] + qd[2]) / 3.0
    model_z_into(p, z, mz, dmz, gz, c)
    # generalised non-conservative forces in q, pulled back to z by A^-T
    for j in range(3):
        fz[j] = 0.0
    for i in range(3):
        fq = tau[i] - p[P_D + i] * qd[i] - p[P_K + i] * q[i] - h[i]
        fz[0] -= r * _COSB[i] * fq
        fz[1] -= r * _SINB[i] * fq
        fz[2] += fq
    # external tip force through the tip Jacobian (in z)
    if f_tip[0] != 0.0 or f_tip[1] != 0.0 or f_tip[2] != 0.0:
        f = np.empty(8)
        jz = np.empty((3, 3))
        shape_functions(z[0] * z[0] + z[1] * z[1], f)
        tip_jacobian_z(z, f, jz)
        for j in range(3):
            fz[j] += jz[0, j] * f_tip[0] + jz[1, j] * f_tip[1] + jz[2, j] * f_tip[2]
    # Coriolis/centrifugal: C_z zd = Mdot zd - 1/2 d(zd^T M zd)/dz
    for k in range(3):
        acc = 0.0
        for i in range(3):
            for j in range(3):
                acc += (dmz[i, k, j] - 0.5 * dmz[k, i, j]) * zd[i] * zd[j]
        fz[k] -= acc + gz[k]
    _solve_spd3(mz, fz, zdd)
    for i in range(3):
        qdd[i] = zdd[2] - r * (zdd[0] * _COSB[i] + zdd[1] * _SINB[i])


#: length of the scratch buffer `forward_dynamics` needs
FD_WORK = 72


@jit
def forward_dynamics_alloc(p, q, qd, tau, h, f_tip):
    """Allocating convenience form of `forward_dynamics`; returns qdd (3,)."""
    qdd = np.empty(3)
    work = np.empty(FD_WORK)
    forward_dynamics(p, q, qd, tau, h, f_tip, qdd, work)
    return qdd


@jit
def forward_dynamics_general_into(p, q, qd, tau, h, jq_t_f, qdd, work):
    """Like `forward_dynamics`, but with the external generalised force J^T F (3,) given in q.

    Used for loads at arbitrary points of the end plate (payload strings, disturbances).
    """
    zero = work[65:68]
    zero[0] = 0.0
    zero[1] = 0.0
    zero[2] = 0.0
    tot = work[68:71]
    for i in range(3):
        tot[i] = tau[i] + jq_t_f[i]
    forward_dynamics(p, q, qd, tot, h, zero, qdd, work)
