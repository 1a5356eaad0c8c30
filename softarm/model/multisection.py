"""Kinematics of arms made of several PCC sections in series (the paper's future work).

Section j (j = 1..N) is a three-actuator section described by its own `Arm` and its own
elongations q_j (3,); the stacked q has shape (3N,). Section j's base is the end plate of
section j-1, so the tip is

    T_tip = T_1(q_1, 1) T_2(q_2, 1) ... T_N(q_N, 1),

every T_j the singularity-free one-section transform of `softarm.model.kinematics`. The Jacobian
uses the point Jacobian of one section: with c_j the tip expressed in section j's end frame,
d tip / d q_j = R_{<j} J_point(section j, q_j, c_j), R_{<j} the rotation of section j's base.

The dynamics (the project's model notes §7, docs/model.md §9: mass matrix, Christoffel matrix, gravity, Bouc–Wen, forward
dynamics) are the compiled kernels of `softarm.model.multisection_dynamics`, which take the stacked
parameter array `MultiSectionArm.vector` (N, N_PARAMS).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import multisection_dynamics as _msd
from .kinematics import point_jacobian, transform
from .parameters import Arm

__all__ = ["MultiSectionArm"]


@dataclass(frozen=True)
class MultiSectionArm:
    """N PCC sections in series, base of section j on the end plate of section j - 1.

    The methods mirror those of `Arm` on stacked arrays of shape (3N,) (q = [q_1, ..., q_N],
    section 1 at the base). The dynamics are exact (series moment integrals, no quadrature)
    and go through one general compiled path (`softarm.model.multisection_dynamics`) for every N;
    for N = 1 its coupling terms are exact zeros, so the results are bit for bit `Arm`'s.

    Parameters
    ----------
    sections : sequence of Arm
        The sections, from the base out (each with its own L0, r, m, ...). All must have the
        same `gravity` (the base-frame gravity vector).

    Raises
    ------
    ValueError
        If `sections` is empty, holds something other than `Arm`, or the gravities differ.
    """

    sections: tuple
    vector: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        secs = tuple(self.sections)
        if not secs or not all(isinstance(s, Arm) for s in secs):
            raise ValueError("sections must be a non-empty sequence of Arm")
        bad = [j for j, s in enumerate(secs) if s.gravity != secs[0].gravity]
        if bad:
            raise ValueError(
                "all sections must share one base-frame gravity [m/s^2]: section 1 has "
                f"{list(secs[0].gravity)}, " + ", ".join(
                    f"section {j + 1} has {list(secs[j].gravity)}" for j in bad))
        object.__setattr__(self, "sections", secs)
        vec = np.ascontiguousarray(np.stack([s.vector for s in secs]))
        vec.setflags(write=False)
        object.__setattr__(self, "vector", vec)

    @property
    def n_sections(self) -> int:
        return len(self.sections)

    def _split(self, q) -> list[np.ndarray]:
        q = np.ascontiguousarray(q, dtype=float)
        if q.shape != (3 * self.n_sections,):
            raise ValueError(f"q must have shape ({3 * self.n_sections},) for "
                             f"{self.n_sections} sections (got {q.shape})")
        return [np.ascontiguousarray(q[3 * j:3 * j + 3]) for j in range(self.n_sections)]

    def transform(self, q, section: int | None = None, xi: float = 1.0) -> np.ndarray:
        """Transform (4, 4) of the disk at xi in `section` (0-based; default the last)."""
        qs = self._split(q)
        section = self.n_sections - 1 if section is None else int(section)
        if not 0 <= section < self.n_sections:
            raise ValueError(f"section must be in [0, {self.n_sections}) (got {section})")
        if not 0.0 <= xi <= 1.0:
            raise ValueError(f"xi must be in [0, 1] (got {xi!r})")
        t = np.eye(4)
        for j in range(section):
            t = t @ transform(self.sections[j].vector, qs[j], 1.0)
        return t @ transform(self.sections[section].vector, qs[section], float(xi))

    def tip_position(self, q) -> np.ndarray:
        """Tip position (3,) [m] of stacked elongations q (3N,) [m]."""
        return self.transform(q)[:3, 3].copy()

    def jacobian(self, q) -> np.ndarray:
        """d tip / dq (3, 3N)."""
        qs = self._split(q)
        n = self.n_sections
        ends = [transform(s.vector, qj, 1.0) for s, qj in zip(self.sections, qs)]
        # base frame of each section, and the tip in each section's end frame
        bases = [np.eye(4)]
        for j in range(n - 1):
            bases.append(bases[-1] @ ends[j])
        tip_world = (bases[-1] @ ends[-1])[:, 3]
        jac = np.empty((3, 3 * n))
        for j in range(n):
            end_world = bases[j] @ ends[j]
            c = np.linalg.solve(end_world, tip_world)[:3]     # tip in section j's end frame
            pos, jq = np.empty(3), np.empty((3, 3))
            point_jacobian(self.sections[j].vector, qs[j], np.ascontiguousarray(c), pos, jq)
            jac[:, 3 * j:3 * j + 3] = bases[j][:3, :3] @ jq
        return jac

    def inverse_kinematics(self, p, q0=None, *, tol: float = 1e-10, max_iter: int = 200,
                           damping: float = 1e-3, max_strain: float = 1.0) -> np.ndarray:
        """Elongations q (3N,) reaching tip position p (3,), by damped least squares.

        The problem is redundant for N > 1; starting from q0 (default: all zero), the
        iteration converges to a nearby solution. Elongations stay within
        (-0.95 L0, max_strain L0] of each section (silicone does not stretch for ever).
        Raises ValueError (with the residual) if it does not reach `tol` [m] in `max_iter`
        iterations.
        """
        p = np.asarray(p, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"target position must be 3 finite numbers [m] (got {p!r})")
        q = np.zeros(3 * self.n_sections) if q0 is None else np.array(q0, dtype=float)
        l0 = np.repeat([s.length0 for s in self.sections], 3)
        lo, hi = -0.95 * l0, max_strain * l0
        err = p - self.tip_position(q)
        for _ in range(max_iter):
            if np.linalg.norm(err) < tol:
                return q
            jac = self.jacobian(q)
            step = jac.T @ np.linalg.solve(jac @ jac.T + damping ** 2 * np.eye(3), err)
            q = np.clip(q + step, lo, hi)      # project onto the physical range
            err = p - self.tip_position(q)
        raise ValueError(f"point {p.tolist()} [m] not reached: residual "
                         f"{np.linalg.norm(err):.3g} m after {max_iter} iterations")

    # ------------------------------------------------------------------ dynamics
    def _vec(self, x, name: str = "q", size: int | None = None) -> np.ndarray:
        n = 3 * self.n_sections if size is None else size
        arr = np.ascontiguousarray(x, dtype=np.float64)
        if arr.shape != (n,):
            what = f"{self.n_sections} sections" if size is None else "a force in the base frame"
            raise ValueError(f"{name} must have shape ({n},) for {what} (got {arr.shape})")
        return arr

    def mass_matrix(self, q) -> np.ndarray:
        """Generalised inertia M(q) (3N, 3N) [kg], symmetric positive definite."""
        return _msd.mass_matrix(self.vector, self._vec(q))

    def coriolis_matrix(self, q, qd) -> np.ndarray:
        """Full Christoffel Coriolis/centrifugal matrix C(q, qd) (3N, 3N) [kg/s]."""
        return _msd.coriolis_matrix(self.vector, self._vec(q), self._vec(qd, "qd"))

    def velocity_product(self, q, qd) -> np.ndarray:
        """C(q, qd) qd (3N,) [N]."""
        return _msd.velocity_product(self.vector, self._vec(q), self._vec(qd, "qd"))

    def gravity_vector(self, q) -> np.ndarray:
        """Generalised gravity G(q) = dV/dq (3N,) [N]."""
        return _msd.gravity_vector(self.vector, self._vec(q))

    def hysteresis_rate(self, qd, h) -> np.ndarray:
        """Bouc–Wen rate hdot (3N,) [N/s] for velocities qd (3N,) [m/s] and states h (3N,) [N]."""
        return _msd.hysteresis_rate(self.vector, self._vec(qd, "qd"), self._vec(h, "h"))

    def potential_energy(self, q) -> float:
        """Gravitational + elastic potential energy V(q) [J]."""
        return float(_msd.potential_energy(self.vector, self._vec(q)))

    def kinetic_energy(self, q, qd) -> float:
        """Kinetic energy 1/2 qd^T M(q) qd [J]."""
        qd = self._vec(qd, "qd")
        return 0.5 * float(qd @ self.mass_matrix(q) @ qd)

    def forward_dynamics(self, q, qd, tau, h=None, f_tip=None) -> np.ndarray:
        """Accelerations qdd (3N,) [m/s^2] of the N-section equation of motion (docs/model.md §9).

        ``M qdd + C qd + D qd + K q + G + H = J^T f_tip + tau``.

        Parameters
        ----------
        q, qd : (3N,) float
            Elongations [m] and their rates [m/s].
        tau : (3N,) float
            Actuator forces [N] (A_eff times gauge pressure).
        h : (3N,) float, optional
            Bouc–Wen hysteresis forces [N] (zero if omitted).
        f_tip : (3,) float, optional
            External force at the tip of the last section, in the base frame [N].
        """
        n = 3 * self.n_sections
        return _msd.forward_dynamics_alloc(
            self.vector, self._vec(q), self._vec(qd, "qd"), self._vec(tau, "tau"),
            np.zeros(n) if h is None else self._vec(h, "h"),
            np.zeros(3) if f_tip is None else self._vec(f_tip, "f_tip", 3))
