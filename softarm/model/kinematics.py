"""Piecewise-constant-curvature kinematics of one three-actuator section (docs/model.md §1–3).

Actuator space q = (l1, l2, l3) [m] maps *linearly* onto the smooth coordinates

    u = (l2 + l3 - 2 l1) / (3 r) = phi cos(theta),   v = (l3 - l2) / (sqrt(3) r) = phi sin(theta),
    s = L0 + (l1 + l2 + l3) / 3                      (backbone arc length),

z = (u, v, s) = A q + b. In z the disk at xi in [0, 1] is

    R(xi) = I + f2 W + f1 W^2,  W = skew(-v, u, 0),   P(xi) = s (f1 u, f1 v, f2),

with f1, f2 entire functions of x = u^2 + v^2 (see ``_series``). Nothing divides by phi, so
every map is exact and smooth through the straight pose q1 = q2 = q3 (paper Eq. 3 is singular
there). Jacobians in q are those in z times the constant A.

All functions here are ``numba.njit(cache=True)`` kernels on float64 arrays, taking the packed
parameter vector ``p = Arm.vector``; the ``Arm`` methods are thin wrappers.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from softarm._jit import hot
from . import _series
from .indices import P_L0, P_R

__all__ = ["configuration", "transform", "disk_frames", "tip_position", "jacobian", "inverse_kinematics",
           "z_of_q", "q_of_z", "shape_functions", "tip_z", "tip_jacobian_z", "tip_bias_z",
           "point_jacobian", "point_jacobian_into", "shape_scalars",
           "reference_from_task", "tip_positions"]

_KIN = _series.KIN
_KCUTS = _series.KIN_CUTS
_SQ3 = math.sqrt(3.0)
_NK = _series.N_KIN
# actuator azimuths b_i = 2 pi (i - 1) / 3
_COSB = np.array([1.0, -0.5, -0.5])
_SINB = np.array([0.0, _SQ3 / 2.0, -_SQ3 / 2.0])

jit = nb.njit(cache=True, fastmath=False, error_model="numpy")


# --------------------------------------------------------------------------- coordinates
@hot
def z_of_q(p, q, z):
    """z = (u, v, s) of elongations q (3,); written into z (3,)."""
    ir = 1.0 / p[P_R]
    z[0] = (q[1] + q[2] - 2.0 * q[0]) * (ir / 3.0)
    z[1] = (q[2] - q[1]) * (ir / _SQ3)
    z[2] = p[P_L0] + (q[0] + q[1] + q[2]) * (1.0 / 3.0)


@hot
def q_of_z(p, z, q):
    """Elongations q (3,) of z = (u, v, s): l_i = s - L0 - r (u cos b_i + v sin b_i)."""
    r = p[P_R]
    for i in range(3):
        q[i] = z[2] - p[P_L0] - r * (z[0] * _COSB[i] + z[1] * _SINB[i])


@hot
def a_matrix(p, a):
    """A = dz/dq (3, 3), constant."""
    r = p[P_R]
    a[0, 0], a[0, 1], a[0, 2] = -2.0 / (3.0 * r), 1.0 / (3.0 * r), 1.0 / (3.0 * r)
    a[1, 0], a[1, 1], a[1, 2] = 0.0, -1.0 / (_SQ3 * r), 1.0 / (_SQ3 * r)
    a[2, 0], a[2, 1], a[2, 2] = 1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0


@hot
def n_terms(x, cuts):
    """Number of series terms needed at x (rows of cuts: x upper bound, terms)."""
    for i in range(cuts.shape[0]):
        if x <= cuts[i, 0]:
            return int(cuts[i, 1])
    return int(cuts[cuts.shape[0] - 1, 1])


@hot
def shape_scalars(y):
    """F1, F2, F3, F1', F2', F3', F1'', F2'' at xi = 1 as functions of y = phi^2.

    A tuple of 8 scalars (' = d/dy), by Horner on the exact Taylor series.
    """
    n = n_terms(y, _KCUTS)
    k = n - 1
    f0, f1, f2, f3 = _KIN[k, 0], _KIN[k, 1], _KIN[k, 2], _KIN[k, 3]
    f4, f5, f6, f7 = _KIN[k, 4], _KIN[k, 5], _KIN[k, 6], _KIN[k, 7]
    for k in range(n - 2, -1, -1):
        f0 = f0 * y + _KIN[k, 0]
        f1 = f1 * y + _KIN[k, 1]
        f2 = f2 * y + _KIN[k, 2]
        f3 = f3 * y + _KIN[k, 3]
        f4 = f4 * y + _KIN[k, 4]
        f5 = f5 * y + _KIN[k, 5]
        f6 = f6 * y + _KIN[k, 6]
        f7 = f7 * y + _KIN[k, 7]
    return f0, f1, f2, f3, f4, f5, f6, f7


@hot
def shape_functions(y, out):
    """`shape_scalars` written into out (8,)."""
    out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7] = shape_scalars(y)


@hot
def solve3_scalars(a00, a01, a02, a10, a11, a12, a20, a21, a22, b0, b1, b2):
    """x = A^-1 b for a 3x3 A given entry by entry, by the adjugate; returns 3 scalars.

    One division and independent products (a Cholesky or LU factorisation's chain of
    dependent divisions costs more latency at this size). Used where A is far from singular:
    the inertia M_z and the tip Jacobian away from phi = 2 pi.
    """
    c00 = a11 * a22 - a12 * a21
    c01 = a02 * a21 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c10 = a12 * a20 - a10 * a22
    c11 = a00 * a22 - a02 * a20
    c12 = a02 * a10 - a00 * a12
    c20 = a10 * a21 - a11 * a20
    c21 = a01 * a20 - a00 * a21
    c22 = a00 * a11 - a01 * a10
    inv = 1.0 / (a00 * c00 + a01 * c10 + a02 * c20)
    return ((c00 * b0 + c01 * b1 + c02 * b2) * inv, (c10 * b0 + c11 * b1 + c12 * b2) * inv,
            (c20 * b0 + c21 * b1 + c22 * b2) * inv)


@hot
def solve3(m, b0, b1, b2):
    """`solve3_scalars` for a (3, 3) array m."""
    return solve3_scalars(m[0, 0], m[0, 1], m[0, 2], m[1, 0], m[1, 1], m[1, 2], m[2, 0],
                          m[2, 1], m[2, 2], b0, b1, b2)


# --------------------------------------------------------------------------- configuration
@jit
def configuration(p, q):
    """(phi [rad], lam [m], theta [rad]); lam = inf and theta = 0 when straight."""
    z = np.empty(3)
    z_of_q(p, q, z)
    phi = math.sqrt(z[0] * z[0] + z[1] * z[1])
    if phi == 0.0:
        return 0.0, math.inf, 0.0
    return phi, z[2] / phi, math.atan2(z[1], z[0])


@jit
def _disk(p, q, xi, rot, pos):
    z = np.empty(3)
    f = np.empty(8)
    z_of_q(p, q, z)
    u, v, s = z[0], z[1], z[2]
    x = u * u + v * v
    shape_functions(xi * xi * x, f)
    f1 = xi * xi * f[0]
    f2 = xi * f[1]
    rot[0, 0] = 1.0 - f1 * u * u
    rot[0, 1] = -f1 * u * v
    rot[0, 2] = f2 * u
    rot[1, 0] = -f1 * u * v
    rot[1, 1] = 1.0 - f1 * v * v
    rot[1, 2] = f2 * v
    rot[2, 0] = -f2 * u
    rot[2, 1] = -f2 * v
    rot[2, 2] = 1.0 - f1 * x
    pos[0] = s * f1 * u
    pos[1] = s * f1 * v
    pos[2] = s * f2


@jit
def transform(p, q, xi):
    """Homogeneous transform (4, 4) of the disk at xi in [0, 1]."""
    t = np.zeros((4, 4))
    rot = np.empty((3, 3))
    pos = np.empty(3)
    _disk(p, q, xi, rot, pos)
    # element by element: a slice assignment (t[:3, :3] = rot) makes numba compile its
    # shape-mismatch error path with string formatting, 4-7 s of a first-ever run
    for i in range(3):
        for j in range(3):
            t[i, j] = rot[i, j]
        t[i, 3] = pos[i]
    t[3, 3] = 1.0
    return t


def disk_frames(p, q, xi) -> np.ndarray:
    """`transform` of many poses at many xi at once, in numpy (nothing to compile).

    For post-processing (the report's replay, animations): the same formulas as `_disk`,
    evaluated element-wise in the same order, with the same number of series terms per
    element (`n_terms`), so each frame equals `transform(p, q[f], xi[j])`.

    Parameters
    ----------
    p : (NP,) float
        Packed parameters (`Arm.vector`).
    q : (F, 3) float
        Elongations [m], one pose per row.
    xi : (B,) float
        Positions along the backbone, in [0, 1].

    Returns
    -------
    numpy.ndarray, shape (F, B, 4, 4)
        Homogeneous transforms of the disks.
    """
    q = np.asarray(q, dtype=float).reshape(-1, 3)
    xi = np.asarray(xi, dtype=float).reshape(1, -1)
    ir = 1.0 / p[P_R]
    u = ((q[:, 1] + q[:, 2] - 2.0 * q[:, 0]) * (ir / 3.0))[:, None]
    v = ((q[:, 2] - q[:, 1]) * (ir / _SQ3))[:, None]
    s = (p[P_L0] + (q[:, 0] + q[:, 1] + q[:, 2]) * (1.0 / 3.0))[:, None]
    x = u * u + v * v
    y = xi * xi * x                                              # (F, B)
    # Horner on F1, F2 with each element's own number of terms (as n_terms / shape_scalars)
    n = np.full(y.shape, int(_KCUTS[-1, 1]))
    for cut, terms in _KCUTS[::-1]:
        n = np.where(y <= cut, int(terms), n)
    g1 = np.zeros(y.shape)
    g2 = np.zeros(y.shape)
    for k in range(_NK - 1, -1, -1):
        start, inside = n - 1 == k, k < n - 1
        g1 = np.where(start, _KIN[k, 0], np.where(inside, g1 * y + _KIN[k, 0], g1))
        g2 = np.where(start, _KIN[k, 1], np.where(inside, g2 * y + _KIN[k, 1], g2))
    f1 = xi * xi * g1
    f2 = xi * g2
    out = np.zeros(y.shape + (4, 4))
    out[..., 0, 0] = 1.0 - f1 * u * u
    out[..., 0, 1] = -f1 * u * v
    out[..., 0, 2] = f2 * u
    out[..., 1, 0] = -f1 * u * v
    out[..., 1, 1] = 1.0 - f1 * v * v
    out[..., 1, 2] = f2 * v
    out[..., 2, 0] = -f2 * u
    out[..., 2, 1] = -f2 * v
    out[..., 2, 2] = 1.0 - f1 * x
    out[..., 0, 3] = s * f1 * u
    out[..., 1, 3] = s * f1 * v
    out[..., 2, 3] = s * f2
    out[..., 3, 3] = 1.0
    return out


# --------------------------------------------------------------------------- tip
@hot
def tip_z(z, f, out):
    """Tip position (3,) from z and shape functions f (from `shape_functions`)."""
    out[0] = z[2] * f[0] * z[0]
    out[1] = z[2] * f[0] * z[1]
    out[2] = z[2] * f[1]


@hot
def tip_jacobian_z(z, f, jz):
    """d tip / dz (3, 3) from z and shape functions f."""
    u, v, s = z[0], z[1], z[2]
    f1, f2, f1p, f2p = f[0], f[1], f[3], f[4]
    jz[0, 0] = s * (f1 + 2.0 * u * u * f1p)
    jz[1, 0] = s * 2.0 * u * v * f1p
    jz[2, 0] = s * 2.0 * u * f2p
    jz[0, 1] = s * 2.0 * u * v * f1p
    jz[1, 1] = s * (f1 + 2.0 * v * v * f1p)
    jz[2, 1] = s * 2.0 * v * f2p
    jz[0, 2] = f1 * u
    jz[1, 2] = f1 * v
    jz[2, 2] = f2


@hot
def tip_bias_z(z, zd, f, out):
    """Second-order term D^2 tip(z)[zd, zd] (3,): tip acceleration when zdd = 0."""
    u, v, s = z[0], z[1], z[2]
    ud, vd, sd = zd[0], zd[1], zd[2]
    f1, f2, f1p, f2p, f1pp, f2pp = f[0], f[1], f[3], f[4], f[6], f[7]
    xd = 2.0 * (u * ud + v * vd)
    xdd = 2.0 * (ud * ud + vd * vd)
    g1d = f1p * xd                      # d/dt F1
    g1dd = f1pp * xd * xd + f1p * xdd   # d2/dt2 F1 at zdd = 0
    out[0] = 2.0 * sd * (ud * f1 + u * g1d) + s * (2.0 * ud * g1d + u * g1dd)
    out[1] = 2.0 * sd * (vd * f1 + v * g1d) + s * (2.0 * vd * g1d + v * g1dd)
    out[2] = 2.0 * sd * f2p * xd + s * (f2pp * xd * xd + f2p * xdd)


@jit
def tip_position(p, q):
    """Tip position (3,) [m]."""
    z = np.empty(3)
    f = np.empty(8)
    out = np.empty(3)
    z_of_q(p, q, z)
    shape_functions(z[0] * z[0] + z[1] * z[1], f)
    tip_z(z, f, out)
    return out


@jit
def jacobian(p, q):
    """Tip Jacobian d tip / dq (3, 3)."""
    z = np.empty(3)
    f = np.empty(8)
    jz = np.empty((3, 3))
    a = np.empty((3, 3))
    z_of_q(p, q, z)
    shape_functions(z[0] * z[0] + z[1] * z[1], f)
    tip_jacobian_z(z, f, jz)
    a_matrix(p, a)
    return jz @ a


@hot
def point_jacobian_into(p, q, c, pos, jq):
    """Position (3,) and Jacobian (3, 3) d/dq of the end-plate point at offset c (3,).

    c is given in the tip frame; the point is tip + R(1) c. Its Jacobian is
    J_tip + R [Wb_j]x c with Wb the body angular Jacobian of the end plate,
    Wb = (I - f1 W + f3 W^2) dw/dz, w = (-v, u, 0). Written into pos (3,) and jq (3, 3);
    scalars only, no allocation.
    """
    ir = 1.0 / p[P_R]
    u = (q[1] + q[2] - 2.0 * q[0]) * (ir / 3.0)
    v = (q[2] - q[1]) * (ir / _SQ3)
    s = p[P_L0] + (q[0] + q[1] + q[2]) * (1.0 / 3.0)
    x = u * u + v * v
    f1, f2, f3, f1p, f2p, _, _, _ = shape_scalars(x)
    r00, r01, r02 = 1.0 - f1 * u * u, -f1 * u * v, f2 * u
    r10, r11, r12 = -f1 * u * v, 1.0 - f1 * v * v, f2 * v
    r20, r21, r22 = -f2 * u, -f2 * v, 1.0 - f1 * x
    pos[0] = s * f1 * u + r00 * c[0] + r01 * c[1] + r02 * c[2]
    pos[1] = s * f1 * v + r10 * c[0] + r11 * c[1] + r12 * c[2]
    pos[2] = s * f2 + r20 * c[0] + r21 * c[1] + r22 * c[2]
    # tip Jacobian in z, columns (u, v, s)
    ju0, ju1, ju2 = s * (f1 + 2.0 * u * u * f1p), s * 2.0 * u * v * f1p, s * 2.0 * u * f2p
    jv0, jv1, jv2 = s * 2.0 * u * v * f1p, s * (f1 + 2.0 * v * v * f1p), s * 2.0 * v * f2p
    js0, js1, js2 = f1 * u, f1 * v, f2
    # body angular Jacobian columns; (w x c) in the tip frame, rotated to the base frame
    w0, w1, w2 = -f3 * u * v, 1.0 - f3 * v * v, f1 * v
    a0, a1, a2 = w1 * c[2] - w2 * c[1], w2 * c[0] - w0 * c[2], w0 * c[1] - w1 * c[0]
    ju0 += r00 * a0 + r01 * a1 + r02 * a2
    ju1 += r10 * a0 + r11 * a1 + r12 * a2
    ju2 += r20 * a0 + r21 * a1 + r22 * a2
    w0, w1, w2 = -1.0 + f3 * u * u, f3 * u * v, -f1 * u
    a0, a1, a2 = w1 * c[2] - w2 * c[1], w2 * c[0] - w0 * c[2], w0 * c[1] - w1 * c[0]
    jv0 += r00 * a0 + r01 * a1 + r02 * a2
    jv1 += r10 * a0 + r11 * a1 + r12 * a2
    jv2 += r20 * a0 + r21 * a1 + r22 * a2
    # times A = dz/dq: du/dq = (-2, 1, 1) / (3 r), dv/dq = (0, -1, 1) / (sqrt(3) r), ds/dq = 1/3
    ku, kv = ir / 3.0, ir / _SQ3
    jq[0, 0] = -2.0 * ku * ju0 + js0 / 3.0
    jq[1, 0] = -2.0 * ku * ju1 + js1 / 3.0
    jq[2, 0] = -2.0 * ku * ju2 + js2 / 3.0
    jq[0, 1] = ku * ju0 - kv * jv0 + js0 / 3.0
    jq[1, 1] = ku * ju1 - kv * jv1 + js1 / 3.0
    jq[2, 1] = ku * ju2 - kv * jv2 + js2 / 3.0
    jq[0, 2] = ku * ju0 + kv * jv0 + js0 / 3.0
    jq[1, 2] = ku * ju1 + kv * jv1 + js1 / 3.0
    jq[2, 2] = ku * ju2 + kv * jv2 + js2 / 3.0


@hot
def point_jacobian(p, q, c, pos, jq):
    """Position (3,) and Jacobian (3, 3) of the end-plate point at offset c (3,) (see
    `point_jacobian_into`)."""
    point_jacobian_into(p, q, c, pos, jq)


# --------------------------------------------------------------------------- inverse
@hot
def _ik_z(pt, z):
    """z = (u, v, s) of the PCC arc whose tip is at pt (3,). Returns False if unreachable.

    With rho = |(px, py)|, the bending angle is phi = 2 atan2(rho, pz) (equal to the project's model notes'
    atan2(pz, lam - rho) for phi <= pi, and right up to 2 pi), lam = |p|^2 / (2 rho), so
    u = phi px / rho, v = phi py / rho and s = lam phi are all |p|^2- or p-multiples of
    g = atan2(rho, pz) / rho, which is smooth through the axis (g -> 1 / pz).
    """
    px, py, pz = pt[0], pt[1], pt[2]
    rho = math.hypot(px, py)
    if rho <= 1e-6 * abs(pz):
        if pz <= 0.0:
            return False
        t2 = (rho / pz) ** 2
        g = (1.0 - t2 / 3.0 + t2 * t2 / 5.0) / pz   # atan(t) / t, t = rho / pz, |t| < 1e-6
    else:
        g = math.atan2(rho, pz) / rho
    z[0] = 2.0 * px * g
    z[1] = 2.0 * py * g
    z[2] = (px * px + py * py + pz * pz) * g
    return True


@jit
def inverse_kinematics(p, pt, q):
    """Closed-form IK: elongations q (3,) putting the tip at pt (3,) [m].

    Returns 0 on success, 1 if the point is on the axis at or behind the base, 2 if an
    actuator would need a length <= 0. q is written in every case except 1.
    """
    z = np.empty(3)
    if not _ik_z(pt, z):
        return 1
    q_of_z(p, z, q)
    for i in range(3):
        if p[P_L0] + q[i] <= 0.0:
            return 2
    return 0


@jit
def reference_from_task(p, pt, ptd, ptdd, q, qd, qdd):
    """Actuator-space reference (q, qd, qdd) of a task-space one (pt, ptd, ptdd), analytic.

    z = IK(pt); zd = Jz^-1 ptd; zdd = Jz^-1 (ptdd - D^2 tip[zd, zd]); q = A^-1 (z - b).
    Differentiating l_i (not theta, which wraps at +-pi), as the project's model notes ask.
    Returns the IK status (see `inverse_kinematics`).
    """
    z = np.empty(3)
    f = np.empty(8)
    jz = np.empty((3, 3))
    bias = np.empty(3)
    if not _ik_z(pt, z):
        return 1
    shape_functions(z[0] * z[0] + z[1] * z[1], f)
    tip_jacobian_z(z, f, jz)
    zd = np.empty(3)
    zd[0], zd[1], zd[2] = solve3(jz, ptd[0], ptd[1], ptd[2])
    tip_bias_z(z, zd, f, bias)
    zdd = np.empty(3)
    zdd[0], zdd[1], zdd[2] = solve3(jz, ptdd[0] - bias[0], ptdd[1] - bias[1], ptdd[2] - bias[2])
    q_of_z(p, z, q)
    r = p[P_R]
    for i in range(3):
        qd[i] = zd[2] - r * (zd[0] * _COSB[i] + zd[1] * _SINB[i])
        qdd[i] = zdd[2] - r * (zdd[0] * _COSB[i] + zdd[1] * _SINB[i])
    for i in range(3):
        if p[P_L0] + q[i] <= 0.0:
            return 2
    return 0


def inverse_kinematics_checked(arm, pt) -> np.ndarray:
    """`inverse_kinematics` for one point, raising ValueError on unreachable points."""
    pt = np.ascontiguousarray(pt, dtype=np.float64)
    if pt.shape != (3,) or not np.all(np.isfinite(pt)):
        raise ValueError(f"target position must be 3 finite numbers [m] (got {pt!r})")
    q = np.empty(3)
    status = inverse_kinematics(arm.vector, pt, q)
    if status == 1:
        raise ValueError(f"point {pt.tolist()} [m] is unreachable: it lies on the arm axis at "
                         "or behind the base (z <= 0), which no constant-curvature arc reaches")
    if status == 2:
        bad = int(np.argmin(q))
        raise ValueError(
            f"point {pt.tolist()} [m] is unreachable: actuator {bad + 1} would need length "
            f"L0 + l = {arm.length0 + q[bad]:.4g} m <= 0")
    return q


@jit
def tip_positions(p, qs):
    """Tip positions (N, 3) [m] of many elongation vectors qs (N, 3) [m]."""
    n = qs.shape[0]
    out = np.empty((n, 3))
    z = np.empty(3)
    f = np.empty(8)
    for k in range(n):
        z_of_q(p, qs[k], z)
        shape_functions(z[0] * z[0] + z[1] * z[1], f)
        tip_z(z, f, out[k])
    return out
