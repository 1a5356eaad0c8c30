"""Reference trajectories: task-space closed paths turned into actuator-space references.

The paper's task (§V-D): X = 0.05 sin(w t), Y = 0.05 cos(w t), Z = 0.19 m, converted to
actuator space by the closed-form IK (Eqs. 19–20 with the repairs of docs/model.md §3). qd_d and qdd_d are
analytic (`kinematics.reference_from_task`), not finite differences. A run starts from rest:
the reference is blended from the starting elongations onto the path by a quintic smoothstep
over `ramp` seconds, in actuator space, so q_d, qd_d and qdd_d are continuous and start at
(q_start, 0, 0). The simulator and the rig loop both start the blend from the first measured
elongations, as a controller on a real rig would.
"""

from __future__ import annotations

import abc
import math
import threading
from dataclasses import dataclass

import numba as nb
import numpy as np

from .kinematics import reference_from_task
from .parameters import Arm

__all__ = ["TaskPath", "Circle", "FigureEight", "ActuatorReference", "PathReference",
           "path_reference", "blend_reference", "actuator_reference"]


class TaskPath(abc.ABC):
    """A task-space path p(t) with analytic derivatives."""

    @abc.abstractmethod
    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities, accelerations, each (N, 3) [m, m/s, m/s^2], at times t (N,)."""

    def describe(self) -> dict:
        return {"path": type(self).__name__, **self.__dict__}


@dataclass(frozen=True)
class Circle(TaskPath):
    """The paper's circle: X = cx + R sin(w t + ph), Y = cy + R cos(w t + ph), Z = height.

    Parameters
    ----------
    radius : float
        R [m] (0.05).
    height : float
        Z of the circle's plane [m] (0.19, along the hanging arm).
    omega : float
        Angular speed w [rad/s] (1 or 3 in the paper).
    center : (float, float)
        (cx, cy) [m].
    phase : float
        ph [rad].
    """

    radius: float = 0.05
    height: float = 0.19
    omega: float = 1.0
    center: tuple = (0.0, 0.0)
    phase: float = 0.0

    def __post_init__(self):
        if not self.radius > 0:
            raise ValueError(f"circle radius must be > 0 [m] (got {self.radius!r})")
        if not math.isfinite(self.omega):
            raise ValueError(f"omega must be finite [rad/s] (got {self.omega!r})")
        # a tuple of two floats whatever was given (a list from `describe()`, an array): the
        # circle stays hashable, which `path_reference`'s cache keys on
        try:
            cx, cy = (float(v) for v in self.center)
        except (TypeError, ValueError):
            raise ValueError(f"circle center must be two numbers (cx, cy) [m] "
                             f"(got {self.center!r})") from None
        if not (math.isfinite(cx) and math.isfinite(cy)):
            raise ValueError(f"circle center must be finite [m] (got {self.center!r})")
        object.__setattr__(self, "center", (cx, cy))

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        w, r = self.omega, self.radius
        a = w * t + self.phase
        s, c = np.sin(a), np.cos(a)
        p = np.column_stack([self.center[0] + r * s, self.center[1] + r * c,
                             np.full_like(t, self.height)])
        pd = np.column_stack([r * w * c, -r * w * s, np.zeros_like(t)])
        pdd = np.column_stack([-r * w * w * s, -r * w * w * c, np.zeros_like(t)])
        return p, pd, pdd

    def describe(self):
        return {"path": "circle", "radius": self.radius, "height": self.height,
                "omega": self.omega, "center": list(self.center), "phase": self.phase}


@dataclass(frozen=True)
class FigureEight(TaskPath):
    """A lemniscate of Gerono in a horizontal plane: X = A sin(2 w t) / 2, Y = A sin(w t)."""

    amplitude: float = 0.05
    height: float = 0.19
    omega: float = 1.0

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        w, a = self.omega, self.amplitude
        s1, c1 = np.sin(w * t), np.cos(w * t)
        s2, c2 = np.sin(2 * w * t), np.cos(2 * w * t)
        p = np.column_stack([a * s2 / 2, a * s1, np.full_like(t, self.height)])
        pd = np.column_stack([a * w * c2, a * w * c1, np.zeros_like(t)])
        pdd = np.column_stack([-2 * a * w * w * s2, -a * w * w * s1, np.zeros_like(t)])
        return p, pd, pdd

    def describe(self):
        return {"path": "figure-eight", "amplitude": self.amplitude, "height": self.height,
                "omega": self.omega}


@dataclass
class ActuatorReference:
    """Sampled actuator-space reference (all (N, 3) except t (N,))."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    p: np.ndarray | None   # task-space reference FK(q_d) (equals the path after the ramp)


@nb.njit(cache=True)
def _ik_batch(arm, p, pd, pdd, q, qd, qdd):
    for k in range(p.shape[0]):
        status = reference_from_task(arm, p[k], pd[k], pdd[k], q[k], qd[k], qdd[k])
        if status != 0:
            return k, status
    return -1, 0


@dataclass
class PathReference:
    """Actuator-space image of a task-space path, before the smooth start (all (N, 3))."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


#: the last IKs of the built-in paths (`path_reference`), first in, first out: a study runs
#: the same circle for every controller and payload. Keyed on the path (a frozen dataclass of
#: its parameters), the model's parameter vector and the sample times; (q, qd, qdd) of a few
#: runs of at most `_IK_CACHE_MAX_SAMPLES` samples (20 s at 1 kHz: 1.4 MB each).
_IK_CACHE: dict = {}
_IK_CACHE_SIZE = 4
_IK_CACHE_MAX_SAMPLES = 100_000
_IK_CACHE_LOCK = threading.Lock()    # a user's thread pool, a Dask worker with threads


def path_reference(arm: Arm, path: TaskPath, t: np.ndarray) -> PathReference:
    """Closed-form IK of `path` at times t (N,) with analytic rates and accelerations.

    The IK of a built-in path (`Circle`, `FigureEight`) of up to 100 000 samples is kept for
    the next calls with the same path, model and times (they get copies of it).

    Raises
    ------
    ValueError
        If a point of the path is out of reach (with its time and position).
    """
    t = np.ascontiguousarray(t, dtype=float)
    # only the built-in paths: their samples are a function of their fields alone (a user's
    # TaskPath may sample anything)
    key = None
    if type(path) in (Circle, FigureEight) and t.size <= _IK_CACHE_MAX_SAMPLES:
        key = (path, arm.vector.tobytes(), t.tobytes())
        try:
            hash(key)
        except TypeError:          # a field that does not hash (a FigureEight given a list)
            key = None
    if key is None:
        return _path_reference(arm, path, t)
    with _IK_CACHE_LOCK:
        hit = _IK_CACHE.get(key)
    if hit is None:
        ref = _path_reference(arm, path, t)
        with _IK_CACHE_LOCK:
            while len(_IK_CACHE) >= _IK_CACHE_SIZE:
                _IK_CACHE.pop(next(iter(_IK_CACHE)), None)
            _IK_CACHE[key] = (ref.q.copy(), ref.qd.copy(), ref.qdd.copy())
        return ref
    q, qd, qdd = hit
    return PathReference(t=t, q=q.copy(), qd=qd.copy(), qdd=qdd.copy())


def _path_reference(arm: Arm, path: TaskPath, t: np.ndarray) -> PathReference:
    p, pd, pdd = (np.ascontiguousarray(a) for a in path.sample(t))
    n = t.size
    q, qd, qdd = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    k, status = _ik_batch(arm.vector, p, pd, pdd, q, qd, qdd)
    if k >= 0:
        why = ("on the axis behind the base" if status == 1
               else "needing an actuator length <= 0")
        raise ValueError(f"reference point at t = {t[k]:.3f} s, p = {p[k].tolist()} m is "
                         f"unreachable ({why})")
    return PathReference(t=t, q=q, qd=qd, qdd=qdd)


def blend_reference(arm: Arm, ref: PathReference, q_start=None, ramp: float = 2.0,
                    task: bool = True) -> ActuatorReference:
    """Start `ref` smoothly from rest at q_start (3,) [m]: quintic blend over `ramp` s.

    q_d = q0 + s(t)(q_c - q0) with s(0) = s'(0) = s''(0) = 0 and s = 1 from t = ramp on, so
    q_d, qd_d, qdd_d are continuous and start at (q0, 0, 0). With ``task=False`` the task-space
    reference FK(q_d) is not computed (``p`` is None; the rig loop computes it afterwards).
    """
    from .kinematics import tip_positions

    t, q, qd, qdd = ref.t, ref.q, ref.qd, ref.qdd
    if ramp > 0:
        q0 = np.zeros(3) if q_start is None else np.asarray(q_start, dtype=float)
        tau = np.clip(t / ramp, 0.0, 1.0)[:, None]
        inside = (t < ramp)[:, None]
        s = tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)
        sd = np.where(inside, 30 * tau ** 2 * (1 - tau) ** 2 / ramp, 0.0)
        sdd = np.where(inside, 60 * tau * (1 - tau) * (1 - 2 * tau) / ramp ** 2, 0.0)
        dq = q - q0
        qdd = sdd * dq + 2 * sd * qd + s * qdd
        qd = sd * dq + s * qd
        q = q0 + s * dq
    q, qd, qdd = (np.ascontiguousarray(a) for a in (q, qd, qdd))
    pref = tip_positions(arm.vector, q) if task else None
    return ActuatorReference(t=t, q=q, qd=qd, qdd=qdd, p=pref)


def actuator_reference(arm: Arm, path: TaskPath, t: np.ndarray, q_start=None,
                       ramp: float = 2.0) -> ActuatorReference:
    """Actuator-space reference of `path` at times t, blended from q_start over `ramp` s.

    Raises
    ------
    ValueError
        If a point of the path is out of reach (with its time and position).
    """
    return blend_reference(arm, path_reference(arm, path, t), q_start, ramp)
