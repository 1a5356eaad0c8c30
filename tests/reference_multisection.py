"""Independent numpy reference of the multi-section model (MODEL.md §7), for tests only.

Written from MODEL.md directly: the disk poses are chained with the trigonometric one-section
poses of ``reference_model.disk`` (not the series), velocities are complex-step derivatives of
the chained pose (not the hand-derived Jacobians), and the xi-integrals are Gauss–Legendre
quadrature with enough nodes that its error is below float64 rounding for phi <= 3 per
section (the integrands are entire in xi). Nothing here is shared with softarm's kernels.
"""

import numpy as np

import reference_model as ref

XI, WXI = np.polynomial.legendre.leggauss(40)
XI, WXI = 0.5 * (XI + 1.0), 0.5 * WXI


def chained_disk(arms, q, j, xi):
    """R (3, 3), P (3,) of the disk at xi of section j (0-based), base frame; complex-safe."""
    rot = np.eye(3, dtype=complex)
    pos = np.zeros(3, dtype=complex)
    for k in range(j):
        rk, pk = ref.disk(arms[k], q[3 * k:3 * k + 3], 1.0)
        pos = pos + rot @ pk
        rot = rot @ rk
    rj, pj = ref.disk(arms[j], q[3 * j:3 * j + 3], xi)
    return rot @ rj, pos + rot @ pj


def _cs(fun, q, h=1e-30):
    """Complex-step derivative of fun(q) along every coordinate, stacked on a last axis."""
    cols = []
    for k in range(q.size):
        dq = np.zeros(q.size, dtype=complex)
        dq[k] = 1j * h
        cols.append(np.imag(fun(np.asarray(q, dtype=complex) + dq)) / h)
    return np.stack(cols, axis=-1)


def mass_matrix(arms, q):
    """M = sum_j int m_j Jp^T Jp + Wb^T diag(Ixx, Ixx, Izz) Wb dxi (3N, 3N)."""
    n = 3 * len(arms)
    out = np.zeros((n, n))
    for j, arm in enumerate(arms):
        inertia = np.diag([arm.inertia_xx, arm.inertia_xx, arm.inertia_zz])
        for xi, w in zip(XI, WXI):
            rot = np.real(chained_disk(arms, q, j, xi)[0])
            jp = _cs(lambda qq: chained_disk(arms, qq, j, xi)[1], q)
            dr = _cs(lambda qq: chained_disk(arms, qq, j, xi)[0], q)
            wb = np.empty((3, n))
            for k in range(n):
                s = rot.T @ dr[:, :, k]
                wb[:, k] = [s[2, 1], s[0, 2], s[1, 0]]
            out += w * (arm.mass * jp.T @ jp + wb.T @ inertia @ wb)
    return out


def potential(arms, q):
    """Gravity potential -sum_j m_j int g . P dxi [J] (complex-safe in q)."""
    g = np.asarray(arms[0].gravity)
    v = 0.0
    for j, arm in enumerate(arms):
        for xi, w in zip(XI, WXI):
            v = v - w * arm.mass * (g @ chained_disk(arms, q, j, xi)[1])
    return v


def gravity_vector(arms, q):
    return _cs(lambda qq: np.atleast_1d(potential(arms, qq)), q)[0]
