"""References for redundant (N-section) arms: a task-space path to 3N elongations.

An N-section arm has 3N elongations for a 3-D tip position, so the inverse kinematics has a
(3N - 3)-dimensional family of solutions. The reference picks, at every instant, the one with
the most even strain distribution: it solves

    minimise  Phi(q) = 1/2 sum_i sum_j (eps_ij - mean_j eps_ij)^2,   eps_ij = l_ij / L0_j,
    subject to  tip(q) = p(t),

(actuator i = 1..3 of section j = 1..N). Phi = 0 when every section carries the same strains;
those configurations are a 3-parameter family (q_j = L0_j c, c in R^3), which generically
reaches the point, so the optimum is usually exactly even (for equal sections: a single
constant-curvature arc of the total length). Any other symmetric positive semi-definite
posture Hessian W can be given (``weight``), e.g. to trade evenness against a rest posture.
Its solution is the fixed point of
damped least squares with a null-space term, and satisfies the first-order (KKT) conditions

    W q + J(q)^T lambda = 0,   tip(q) = p,          (W = d^2 Phi / dq^2, constant, (3N, 3N))

which `posture_ik` solves to rounding: first `MultiSectionArm.inverse_kinematics` (damped least
squares onto the path), then sequential-quadratic steps whose null-space part is the exact
minimiser of Phi on the linearised constraint (fixed point: the KKT conditions, no damping bias).

Time derivatives. The solution q*(t) is a smooth (analytic, for the analytic paths here)
function of time. It is solved exactly on a grid (one period for periodic paths, else the
requested span), and the reference is the quintic B-spline interpolating the grid values
(scipy, periodic end conditions for periodic paths). qd and qdd are the spline's own
derivatives, so q, qd, qdd are consistent exactly (qd is d/dt of the q that is returned) and
C^4 in time. The grid is refined (step halved, the new points solved exactly) until the spline
agrees with the exact IK at the midpoints of the grid to `tol` [m] (default 1e-10 m): that
is the (tested) accuracy of q, and through the Jacobian (of norm ~ 1) of the tip. For N = 1 the
problem is not redundant (W = 0) and the result is the one-section closed-form IK to that
accuracy.

A run starts from rest: `multisection_reference` blends from the first measured elongations
onto the path with the same quintic smoothstep as the one-section `references.blend_reference`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from softarm._jit import jit
from .kinematics import transform
from .multisection import MultiSectionArm
from .parameters import Arm
from .references import (ActuatorReference, Circle, FigureEight, PathReference, TaskPath,
                         blend_reference)

__all__ = ["FigureEight3D", "posture_weight", "posture_ik", "reach", "redundant_path_reference",
           "multisection_reference", "tip_positions", "RedundantPathReference"]


@dataclass(frozen=True)
class FigureEight3D(TaskPath):
    """A 3-D figure-eight: the lemniscate of Gerono, its two passes of the crossing at
    different heights (so the curve does not intersect itself).

        X = A sin(2 w t) / 2,   Y = A sin(w t),   Z = height + depth cos(w t)

    Parameters
    ----------
    amplitude : float
        A [m] (half the width of the eight along Y).
    height : float
        Mean Z [m] (along the hanging arm).
    depth : float
        Z excursion [m]: the crossing is passed at height + depth and height - depth.
    omega : float
        w [rad/s]; the period is 2 pi / abs(w).
    """

    amplitude: float = 0.05
    height: float = 0.30
    depth: float = 0.02
    omega: float = 1.0

    def __post_init__(self):
        for name in ("amplitude", "height", "depth", "omega"):
            val = getattr(self, name)
            if not isinstance(val, (int, float)) or not math.isfinite(val):
                raise ValueError(f"FigureEight3D {name} must be a finite number (got {val!r})")
        if not self.amplitude > 0:
            raise ValueError(f"FigureEight3D amplitude must be > 0 [m] (got {self.amplitude!r})")

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        w, a, d = self.omega, self.amplitude, self.depth
        s1, c1 = np.sin(w * t), np.cos(w * t)
        s2, c2 = np.sin(2 * w * t), np.cos(2 * w * t)
        p = np.column_stack([a * s2 / 2, a * s1, self.height + d * c1])
        pd = np.column_stack([a * w * c2, a * w * c1, -d * w * s1])
        pdd = np.column_stack([-2 * a * w * w * s2, -a * w * w * s1, -d * w * w * c1])
        return p, pd, pdd

    def describe(self):
        return {"path": "figure-eight-3d", "amplitude": self.amplitude, "height": self.height,
                "depth": self.depth, "omega": self.omega}


def _as_multi(arm) -> MultiSectionArm:
    if isinstance(arm, MultiSectionArm):
        return arm
    if isinstance(arm, Arm):
        return MultiSectionArm((arm,))
    raise TypeError(f"arm must be a MultiSectionArm or an Arm (got {type(arm).__name__})")


def posture_weight(arm) -> np.ndarray:
    """Hessian W (3N, 3N) of the even-strain posture cost Phi(q) = 1/2 q^T W q.

    Phi = 1/2 sum_i sum_j (eps_ij - mean_j eps_ij)^2 with eps_ij = q[3j + i] / L0_j: W is
    positive semi-definite, zero on the configurations with equal strains in every section
    (and W = 0 for N = 1).
    """
    arm = _as_multi(arm)
    n = arm.n_sections
    # eps = S q, S = diag(1 / L0_j); centring across sections C = I - (1/n) 1 1^T per actuator
    s = np.repeat([1.0 / sec.length0 for sec in arm.sections], 3)
    centre = np.kron(np.eye(n) - np.full((n, n), 1.0 / n), np.eye(3))
    return (centre * s[None, :]).T @ (centre * s[None, :])


def reach(arm, max_strain: float = 1.0) -> float:
    """Largest tip distance from the base [m]: every section straight at its longest,
    sum_j (1 + max_strain) L0_j (the elongation bound of `MultiSectionArm.inverse_kinematics`)."""
    arm = _as_multi(arm)
    return float(sum((1.0 + max_strain) * s.length0 for s in arm.sections))


def _check_options(tol, max_strain):
    for name, val in (("tol", tol), ("max_strain", max_strain)):
        if not (isinstance(val, (int, float)) and not isinstance(val, bool)
                and math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite number > 0 (got {val!r})")


def _check_weight(arm, weight) -> np.ndarray:
    m = 3 * arm.n_sections
    if weight is None:
        return posture_weight(arm)
    w = np.asarray(weight, dtype=float)
    ok = w.shape == (m, m) and np.all(np.isfinite(w))
    if ok:
        scale = max(1.0, float(np.max(np.abs(w))))
        ok = np.allclose(w, w.T, rtol=0, atol=1e-12 * scale) and \
            float(np.min(np.linalg.eigvalsh(0.5 * (w + w.T)))) >= -1e-12 * scale
    if not ok:
        raise ValueError(f"weight must be a symmetric ({m}, {m}) positive semi-definite matrix "
                         f"of finite numbers for {arm.n_sections} sections (got shape {w.shape})")
    return np.ascontiguousarray(0.5 * (w + w.T))


def posture_ik(arm, p, q0=None, *, weight=None, tol: float = 1e-12, max_iter: int = 100,
               max_strain: float = 1.0) -> np.ndarray:
    """Elongations q (3N,) [m] putting the tip at p (3,) [m] with the most even strains.

    Solves the KKT conditions of the module docstring to rounding, starting from q0 (default
    zero; give the previous point's solution along a path). `weight` (3N, 3N), symmetric
    positive semi-definite, replaces the posture cost's W (default `posture_weight`: even
    strains); W = 0 gives the nearest solution to q0 (minimum-norm Newton steps).

    Raises
    ------
    ValueError
        If p is beyond `reach` (naming the point and the reach), if the iteration does not
        converge, or if the solution needs an elongation outside (-0.95 L0, max_strain L0].
    """
    arm = _as_multi(arm)
    p = np.asarray(p, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"target position must be 3 finite numbers [m] (got {p!r})")
    _check_options(tol, max_strain)
    m = 3 * arm.n_sections
    if q0 is not None:
        q0 = np.asarray(q0, dtype=float)
        if q0.shape != (m,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0 must be {m} finite elongations [m] for {arm.n_sections} "
                             f"sections (got shape {q0.shape})")
    far = reach(arm, max_strain)
    dist = float(np.linalg.norm(p))
    if dist > far:
        raise ValueError(
            f"point {p.tolist()} [m] is out of reach: it is {dist:.4g} m from the base, and the "
            f"{arm.n_sections}-section arm reaches {far:.4g} m at most (every section straight "
            f"at elongation {max_strain:g} L0)")
    w = _check_weight(arm, weight)
    try:
        q = arm.inverse_kinematics(p, q0, tol=1e-9, max_strain=max_strain)
    except ValueError as exc:
        raise ValueError(f"{exc}; the arm reaches {far:.4g} m from the base at most") from None
    # Newton / SQP steps on the KKT conditions (for N = 1, W = 0: Newton on tip(q) = p)
    kkt = np.zeros((m + 3, m + 3))
    rhs = np.empty(m + 3)
    # a proximal term keeps the (W-block of the) system regular; it multiplies the step, so
    # it does not move the fixed point
    prox = 1e-8 * max(1.0, float(np.max(np.diag(w))))
    for _ in range(max_iter):
        jac = arm.jacobian(q)
        kkt[:m, :m] = w + prox * np.eye(m)
        kkt[:m, m:] = jac.T
        kkt[m:, :m] = jac
        rhs[:m] = -(w @ q)
        rhs[m:] = p - arm.tip_position(q)
        step = np.linalg.solve(kkt, rhs)[:m]
        q = q + step
        if np.linalg.norm(step) <= tol:
            break
    else:
        raise ValueError(f"point {p.tolist()} [m]: the even-strain inverse kinematics did "
                         f"not converge in {max_iter} iterations (last step "
                         f"{np.linalg.norm(step):.3g} m)")
    err = float(np.linalg.norm(p - arm.tip_position(q)))
    if not err <= max(1e3 * tol, 1e-11):
        raise ValueError(f"point {p.tolist()} [m] not reached: residual {err:.3g} m; the arm "
                         f"reaches {far:.4g} m from the base at most")
    l0 = np.repeat([s.length0 for s in arm.sections], 3)
    bad = np.flatnonzero((q <= -0.95 * l0) | (q > max_strain * l0))
    if bad.size:
        k = int(bad[0])
        raise ValueError(
            f"point {p.tolist()} [m] needs elongation {q[k]:.4g} m of actuator {k % 3 + 1} in "
            f"section {k // 3 + 1}, outside (-0.95 L0, {max_strain:g} L0] = "
            f"({-0.95 * l0[k]:.4g}, {max_strain * l0[k]:.4g}] m")
    return q


def _period(path) -> float | None:
    """The period [s] of the built-in closed paths, None for others (or omega = 0)."""
    if isinstance(path, (Circle, FigureEight, FigureEight3D)) and path.omega != 0.0:
        return 2.0 * math.pi / abs(path.omega)
    return None


@dataclass
class RedundantPathReference:
    """Even-strain IK of a path: the quintic spline through exact solutions on a grid.

    Attributes
    ----------
    spline : scipy.interpolate.BSpline
        q(t) (3N,) [m]; its derivatives are qd [m/s] and qdd [m/s^2].
    grid_t, grid_q : (K,), (K, 3N)
        The grid and the exact IK solutions on it.
    period : float or None
        Period [s] of the path (the spline is periodic), or None.
    accuracy : float
        Largest abs(q_spline - q_exact) [m] at the midpoints of the final grid.
    """

    spline: object
    grid_t: np.ndarray
    grid_q: np.ndarray
    period: float | None
    accuracy: float

    def __call__(self, t) -> PathReference:
        """q, qd, qdd (len(t), 3N) at times t [s]."""
        t = np.ascontiguousarray(np.atleast_1d(np.asarray(t, dtype=float)))
        sp = self.spline
        tt = t if self.period is None else np.mod(t, self.period)
        q = np.ascontiguousarray(sp(tt))
        qd = np.ascontiguousarray(sp(tt, 1))
        qdd = np.ascontiguousarray(sp(tt, 2))
        return PathReference(t=t, q=q, qd=qd, qdd=qdd)


def _solve_grid(arm, path, ts, q0, max_strain, w):
    ps = np.asarray(path.sample(ts)[0], dtype=float)
    out = np.empty((ts.size, 3 * arm.n_sections))
    q = q0
    for k in range(ts.size):
        try:
            q = posture_ik(arm, ps[k], q, max_strain=max_strain, weight=w)
        except ValueError as exc:
            raise ValueError(f"reference point at t = {ts[k]:.4f} s: {exc}") from None
        out[k] = q
    return out


def redundant_path_reference(arm, path: TaskPath, t_span=None, *, weight=None,
                             tol: float = 1e-10,
                             max_strain: float = 1.0, q0=None,
                             max_points: int = 1 << 14) -> RedundantPathReference:
    """Even-strain IK of `path`, as a smooth function of time (module docstring).

    Parameters
    ----------
    arm : MultiSectionArm or Arm
    path : TaskPath
        Circle, FigureEight and FigureEight3D are periodic (one period is solved); any other
        path is solved over `t_span`.
    t_span : (float, float), optional
        Time span [s] for non-periodic paths (required for them).
    weight : (3N, 3N) float, optional
        Posture cost Hessian W (default `posture_weight`, even strains).
    tol : float
        Accuracy [m] of q against the exact IK (checked at the grid midpoints).
    max_strain : float
        Largest elongation, in units of each section's L0.
    q0 : (3N,) float, optional
        Start of the first IK solve (default zero: the straight arm).
    max_points : int
        Refinement limit of the grid.

    Raises
    ------
    ValueError
        For a point out of reach (naming the time, the point and the reach), a path whose
        solution does not close over a period, or a grid that would need more than max_points.

    Notes
    -----
    Results are cached by (arm, path, weight, options) (32 entries; the returned object is
    shared and its arrays are read-only): the runs of a study solve each path once.
    """
    arm = _as_multi(arm)
    if not isinstance(path, TaskPath):
        raise TypeError(f"path must be a TaskPath (got {type(path).__name__})")
    _check_options(tol, max_strain)
    w = _check_weight(arm, weight)
    period = _period(path)
    key = None
    try:
        key = (arm.vector.tobytes(), path, w.tobytes(), float(tol), float(max_strain),
               None if period is not None else (t_span[0], t_span[1]) if t_span else None,
               None if q0 is None else np.asarray(q0, dtype=float).tobytes(), max_points)
        hash(key)
    except TypeError:        # an unhashable path: no caching
        key = None
    if key is not None and key in _CACHE:
        return _CACHE[key]
    ref = _redundant_path_reference(arm, path, t_span, w, period, tol, max_strain, q0,
                                    max_points)
    if key is not None:
        if len(_CACHE) >= 32:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = ref
    return ref


#: solved references by (arm, path, weight, options): runs of a study share them
_CACHE: dict = {}


def _redundant_path_reference(arm, path, t_span, w, period, tol, max_strain, q0, max_points):
    from scipy.interpolate import make_interp_spline

    if period is None:
        if t_span is None:
            raise ValueError(f"{type(path).__name__} is not periodic: give t_span = (t0, t1) [s]")
        t0, t1 = (float(t_span[0]), float(t_span[1]))
        if not (math.isfinite(t0) and math.isfinite(t1) and t1 >= t0):
            raise ValueError(f"t_span must be two finite times t0 <= t1 [s] (got {t_span!r})")
    else:
        t0, t1 = 0.0, period
    qstart = np.zeros(3 * arm.n_sections) if q0 is None else np.asarray(q0, dtype=float)
    if t1 == t0:                          # a single point: constant reference
        q = _solve_grid(arm, path, np.array([t0]), qstart, max_strain, w)
        from scipy.interpolate import BSpline
        spline = BSpline(np.array([t0 - 1.0, t0 + 1.0]), q, 0, extrapolate=True)
        return RedundantPathReference(spline, np.array([t0]), q, None, 0.0)
    n = 128
    ts = np.linspace(t0, t1, n + 1)
    qs = _solve_grid(arm, path, ts, qstart, max_strain, w)
    if period is not None:
        gap = float(np.max(np.abs(qs[-1] - qs[0])))
        if gap > 1e3 * tol:
            raise ValueError(f"the even-strain IK of {type(path).__name__} does not close over "
                             f"its period (jump {gap:.3g} m): the solution switches branch")
        qs[-1] = qs[0]
    while True:
        bc = "periodic" if period is not None else None
        spline = make_interp_spline(ts, qs, k=5, bc_type=bc)
        mid = 0.5 * (ts[1:] + ts[:-1])
        qm = np.empty((mid.size, qs.shape[1]))
        for k in range(mid.size):           # warm start each midpoint from its left neighbour
            qm[k] = _solve_grid(arm, path, mid[k:k + 1], qs[k], max_strain, w)[0]
        acc = float(np.max(np.abs(spline(mid) - qm)))
        if acc <= tol:
            break
        if 2 * n > max_points:
            raise ValueError(f"the reference needs more than {max_points} grid points to reach "
                             f"{tol:g} m (reached {acc:.3g} m): the path is too fast or sharp")
        merged_t = np.empty(2 * n + 1)
        merged_q = np.empty((2 * n + 1, qs.shape[1]))
        merged_t[0::2], merged_t[1::2] = ts, mid
        merged_q[0::2], merged_q[1::2] = qs, qm
        ts, qs, n = merged_t, merged_q, 2 * n
    if period is not None:
        from scipy.interpolate import BSpline
        spline = BSpline(spline.t, spline.c, spline.k, extrapolate="periodic")
    for a in (spline.t, spline.c, ts, qs):
        a.setflags(write=False)            # shared through the cache
    return RedundantPathReference(spline, ts, qs, period, acc)


@jit
def _tip_positions(P, qs):
    n = qs.shape[0]
    ns = P.shape[0]
    out = np.empty((n, 3))
    for k in range(n):
        t = np.eye(4)
        for j in range(ns):
            t = t @ transform(P[j], qs[k, 3 * j:3 * j + 3].copy(), 1.0)
        out[k, 0], out[k, 1], out[k, 2] = t[0, 3], t[1, 3], t[2, 3]
    return out


def tip_positions(arm, qs) -> np.ndarray:
    """Tip positions (K, 3) [m] of many stacked elongation vectors qs (K, 3N) [m]."""
    arm = _as_multi(arm)
    qs = np.ascontiguousarray(qs, dtype=np.float64)
    if qs.ndim != 2 or qs.shape[1] != 3 * arm.n_sections:
        raise ValueError(f"qs must have shape (K, {3 * arm.n_sections}) (got {qs.shape})")
    return _tip_positions(arm.vector, qs)


def multisection_reference(arm, path: TaskPath, t, q_start=None, ramp: float = 2.0, *,
                           weight=None, tol: float = 1e-10,
                           max_strain: float = 1.0) -> ActuatorReference:
    """Actuator-space reference (len(t), 3N) of `path` for an N-section arm, from rest.

    The even-strain IK (`redundant_path_reference`) blended from q_start (3N,) [m] (default
    zero) onto the path by the quintic smoothstep of `references.blend_reference` over `ramp`
    seconds; ``p`` is the task-space reference FK(q_d).

    Raises
    ------
    ValueError
        If a point of the path is out of reach (with its time, position and the reach).
    """
    arm = _as_multi(arm)
    t = np.ascontiguousarray(t, dtype=float)
    if t.ndim != 1 or t.size == 0 or not np.all(np.isfinite(t)):
        raise ValueError("t must be a non-empty 1-D array of finite times [s] (got shape "
                         f"{t.shape})")
    m = 3 * arm.n_sections
    q0 = np.zeros(m) if q_start is None else np.asarray(q_start, dtype=float)
    if q0.shape != (m,):
        raise ValueError(f"q_start must have shape ({m},) (got {q0.shape})")
    ref = redundant_path_reference(arm, path, (float(t.min()), float(t.max())), weight=weight,
                                   tol=tol, max_strain=max_strain)(t)
    out = blend_reference(None, ref, q0, ramp, task=False)
    out.p = tip_positions(arm, out.q)
    return out
