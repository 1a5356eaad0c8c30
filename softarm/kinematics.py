"""Piecewise-constant-curvature kinematics of one three-actuator section (MODEL.md §1).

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

from . import _series
from .parameters import P_L0, P_R

__all__ = ["configuration", "transform", "tip_position", "jacobian", "inverse_kinematics",
           "z_of_q", "q_of_z", "shape_functions", "tip_z", "tip_jacobian_z", "tip_bias_z",
           "point_jacobian", "reference_from_task"]

_KIN = _series.KIN
_SQ3 = math.sqrt(3.0)
_NK = _series.N_KIN
# actuator azimuths b_i = 2 pi (i - 1) / 3
_COSB = np.array([1.0, -0.5, -0.5])
_SINB = np.array([0.0, _SQ3 / 2.0, -_SQ3 / 2.0])

jit = nb.njit(cache=True, fastmath=False, error_model="numpy")


# --------------------------------------------------------------------------- coordinates
@jit
def z_of_q(p, q, z):
    """z = (u, v, s) of elongations q (3,); written into z (3,)."""
    r = p[P_R]
    z[0] = (q[1] + q[2] - 2.0 * q[0]) / (3.0 * r)
    z[1] = (q[2] - q[1]) / (_SQ3 * r)
    z[2] = p[P_L0] + (q[0] + q[1] + q[2]) / 3.0


@jit
def q_of_z(p, z, q):
    """Elongations q (3,) of z = (u, v, s): l_i = s - L0 - r (u cos b_i + v sin b_i)."""
    r = p[P_R]
    for i in range(3):
        q[i] = z[2] - p[P_L0] - r * (z[0] * _COSB[i] + z[1] * _SINB[i])


@jit
def a_matrix(p, a):
    """A = dz/dq (3, 3), constant."""
    r = p[P_R]
    a[0, 0], a[0, 1], a[0, 2] = -2.0 / (3.0 * r), 1.0 / (3.0 * r), 1.0 / (3.0 * r)
    a[1, 0], a[1, 1], a[1, 2] = 0.0, -1.0 / (_SQ3 * r), 1.0 / (_SQ3 * r)
    a[2, 0], a[2, 1], a[2, 2] = 1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0


@jit
def shape_functions(y, out):
    """F1, F2, F3, F1', F2', F3', F1'', F2'' at xi = 1 as functions of y = phi^2.

    Written into out (8,); ' = d/dy. Evaluated by Horner on the exact Taylor series.
    """
    for j in range(8):
        out[j] = _KIN[_NK - 1, j]
    for k in range(_NK - 2, -1, -1):
        for j in range(8):
            out[j] = out[j] * y + _KIN[k, j]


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
    t[:3, :3] = rot
    t[:3, 3] = pos
    t[3, 3] = 1.0
    return t


# --------------------------------------------------------------------------- tip
@jit
def tip_z(z, f, out):
    """Tip position (3,) from z and shape functions f (from `shape_functions`)."""
    out[0] = z[2] * f[0] * z[0]
    out[1] = z[2] * f[0] * z[1]
    out[2] = z[2] * f[1]


@jit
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


@jit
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


@jit
def point_jacobian(p, q, c, pos, jq):
    """Position (3,) and Jacobian (3, 3) d/dq of the end-plate point at offset c (3,).

    c is given in the tip frame; the point is tip + R(1) c. Its Jacobian is
    J_tip + R [Wb_j]x c with Wb the body angular Jacobian of the end plate. Results are
    written into pos (3,) and jq (3, 3).
    """
    z = np.empty(3)
    f = np.empty(8)
    jz = np.empty((3, 3))
    a = np.empty((3, 3))
    rot = np.empty((3, 3))
    tip = np.empty(3)
    z_of_q(p, q, z)
    u, v = z[0], z[1]
    x = u * u + v * v
    shape_functions(x, f)
    tip_z(z, f, tip)
    tip_jacobian_z(z, f, jz)
    f1, f2, f3 = f[0], f[1], f[2]
    rot[0, 0] = 1.0 - f1 * u * u
    rot[0, 1] = -f1 * u * v
    rot[0, 2] = f2 * u
    rot[1, 0] = -f1 * u * v
    rot[1, 1] = 1.0 - f1 * v * v
    rot[1, 2] = f2 * v
    rot[2, 0] = -f2 * u
    rot[2, 1] = -f2 * v
    rot[2, 2] = 1.0 - f1 * x
    for i in range(3):
        pos[i] = tip[i] + rot[i, 0] * c[0] + rot[i, 1] * c[1] + rot[i, 2] * c[2]
    # body angular Jacobian columns (d omega_b / d ud, d omega_b / d vd); s does not rotate
    wb = np.empty((3, 2))
    wb[0, 0], wb[1, 0], wb[2, 0] = -f3 * u * v, 1.0 - f3 * v * v, f1 * v
    wb[0, 1], wb[1, 1], wb[2, 1] = -1.0 + f3 * u * u, f3 * u * v, -f1 * u
    for j in range(2):
        # w x c in the tip frame, then rotated to the base frame
        wc0 = wb[1, j] * c[2] - wb[2, j] * c[1]
        wc1 = wb[2, j] * c[0] - wb[0, j] * c[2]
        wc2 = wb[0, j] * c[1] - wb[1, j] * c[0]
        for i in range(3):
            jz[i, j] += rot[i, 0] * wc0 + rot[i, 1] * wc1 + rot[i, 2] * wc2
    a_matrix(p, a)
    for i in range(3):
        for j in range(3):
            jq[i, j] = jz[i, 0] * a[0, j] + jz[i, 1] * a[1, j] + jz[i, 2] * a[2, j]


# --------------------------------------------------------------------------- inverse
@jit
def _ik_z(pt, z):
    """z = (u, v, s) of the PCC arc whose tip is at pt (3,). Returns False if unreachable.

    With rho = |(px, py)|, the bending angle is phi = 2 atan2(rho, pz) (equal to MODEL.md's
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
    Differentiating l_i (not theta, which wraps at +-pi), as MODEL.md asks.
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
    zd = np.linalg.solve(jz, ptd)
    tip_bias_z(z, zd, f, bias)
    zdd = np.linalg.solve(jz, ptdd - bias)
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
