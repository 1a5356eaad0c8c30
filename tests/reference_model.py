"""Independent numpy reference of the one-section model, for tests only.

Written from MODEL.md and the paper directly, with trigonometric closed forms (not the series
of ``softarm.model._series``) and derivatives by complex step (not the hand-derived Jacobians), so
agreement with the compiled kernels checks both the algebra and the series.
"""

import numpy as np
from scipy import integrate

SQ3 = np.sqrt(3.0)


def uvs(arm, q):
    q = np.asarray(q)
    r = arm.actuator_radius
    u = (q[1] + q[2] - 2 * q[0]) / (3 * r)
    v = (q[2] - q[1]) / (SQ3 * r)
    s = arm.length0 + (q[0] + q[1] + q[2]) / 3
    return u, v, s


def disk(arm, q, xi):
    """R (3,3), P (3,) of the disk at xi; complex-safe (for complex step), phi != 0."""
    u, v, s = uvs(arm, q)
    phi = np.sqrt(u * u + v * v)
    f1 = (1 - np.cos(xi * phi)) / phi**2
    f2 = np.sin(xi * phi) / phi
    w = np.array([[0, 0, u], [0, 0, v], [-u, -v, 0]], dtype=complex)
    R = np.eye(3) + f2 * w + f1 * (w @ w)
    P = s * np.array([f1 * u, f1 * v, f2])
    return R, P


def paper_transform(arm, q, xi):
    """Paper Eq. 3-4 (with atan2): Rotz(theta) Transx(lam) Roty(xi phi) Transx(-lam) Rotz(-theta)."""
    l1, l2, l3 = q
    r, L0 = arm.actuator_radius, arm.length0
    s_ = np.sqrt(l1**2 + l2**2 + l3**2 - l1 * l2 - l2 * l3 - l1 * l3)
    phi = 2 * s_ / (3 * r)
    lam = (3 * L0 + l1 + l2 + l3) * r / (2 * s_)
    theta = np.arctan2(SQ3 * (l3 - l2), l2 + l3 - 2 * l1)

    def rotz(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def roty(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])

    def transx(d):
        t = np.eye(4)
        t[0, 3] = d
        return t

    return rotz(theta) @ transx(lam) @ roty(xi * phi) @ transx(-lam) @ rotz(-theta)


def _cs_jac(fun, q, h=1e-30):
    """Complex-step derivative of fun(q) -> array, stacked along a new last axis."""
    cols = []
    for j in range(3):
        dq = np.zeros(3, dtype=complex)
        dq[j] = 1j * h
        cols.append(np.imag(fun(np.asarray(q, dtype=complex) + dq)) / h)
    return np.stack(cols, axis=-1)


def tip(arm, q):
    return np.real(disk(arm, q, 1.0)[1])


def tip_jacobian(arm, q):
    return _cs_jac(lambda qq: disk(arm, qq, 1.0)[1], q)


def integrand_mass(arm, q, xi):
    """m Jp^T Jp + Wb^T diag(Ixx, Ixx, Izz) Wb at xi (MODEL.md §2)."""
    R = np.real(disk(arm, q, xi)[0])
    jp = _cs_jac(lambda qq: disk(arm, qq, xi)[1], q)
    dr = _cs_jac(lambda qq: disk(arm, qq, xi)[0], q)   # (3, 3, 3): dR/dq_j along last axis
    wb = np.empty((3, 3))
    for j in range(3):
        s = R.T @ dr[:, :, j]
        wb[:, j] = [s[2, 1], s[0, 2], s[1, 0]]
    inertia = np.diag([arm.inertia_xx, arm.inertia_xx, arm.inertia_zz])
    return arm.mass * jp.T @ jp + wb.T @ inertia @ wb


def mass_matrix(arm, q):
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(i, 3):
            val, _ = integrate.quad(lambda xi: integrand_mass(arm, q, xi)[i, j], 0.0, 1.0,
                                    epsabs=1e-15, epsrel=1e-13, limit=200)
            out[i, j] = out[j, i] = val
    return out


def gravity_vector(arm, q):
    """dV/dq with V = -m int g . P dxi, by complex step of a quadrature-free closed form."""
    g = np.asarray(arm.gravity)

    def v(qq):
        u, vv, s = uvs(arm, qq)
        phi = np.sqrt(u * u + vv * vv)
        # int_0^1 f1 dxi = (1 - sin(phi)/phi) / phi^2, int_0^1 f2 dxi = (1 - cos phi) / phi^2
        F1 = (1 - np.sin(phi) / phi) / phi**2
        F2 = (1 - np.cos(phi)) / phi**2
        return -arm.mass * s * (g[0] * F1 * u + g[1] * F1 * vv + g[2] * F2)

    return _cs_jac(lambda qq: np.atleast_1d(v(qq)), q)[0]
