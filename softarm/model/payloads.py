"""Payloads on the end plate: none, rigidly attached, or loosely attached (paper §V-D).

The paper's payloads were "loosely attached to one of the holes on the end plate" so that they
"move in a random style", swinging and jerking the arm. Here a loose payload is a point mass
hanging from the end-plate point at offset ``c`` (tip frame) on a string of rest length ``l``:
the string is a unilateral spring-damper (tension only, slack when shorter than ``l``), so the
mass swings like a pendulum and jerks the arm when the string snaps taut. It acts on the arm
through that point's Jacobian, ``J_c(q)^T F``. A rigid payload is a point mass fixed at ``c``,
which adds ``m_p J_c^T J_c`` to the inertia.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numba as nb
import numpy as np

from softarm._jit import hot
from .kinematics import point_jacobian, point_jacobian_into

__all__ = ["Payload", "loose_payload_force", "MODE_NONE", "MODE_RIGID", "MODE_LOOSE"]

MODE_NONE, MODE_RIGID, MODE_LOOSE = 0, 1, 2
_MODES = {"none": MODE_NONE, "rigid": MODE_RIGID, "loose": MODE_LOOSE}

jit = nb.njit(cache=True, error_model="numpy")


def _isnum(v) -> bool:
    return (isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)
            and math.isfinite(v))


@dataclass(frozen=True)
class Payload:
    """A payload hanging from (or fixed to) the end plate.

    Parameters
    ----------
    mass : float
        m_p [kg] (0 = no payload).
    mode : {"none", "rigid", "loose"}
        How it is attached.
    offset : (3,) float
        Attachment point c in the tip frame [m] (assumed 3 cm off-centre: a hole of the plate).
    string_length : float
        Rest length l of the string of a loose payload [m] (assumed 4 cm).
    string_stiffness : float
        Axial stiffness of the string in tension [N/m] (assumed 3000: a short fishing line and
        knot).
    string_damping : float
        Axial damping of the string [N s/m] (assumed 2).
    """

    mass: float = 0.0
    mode: str = "none"
    offset: tuple = (0.03, 0.0, 0.0)
    string_length: float = 0.04
    string_stiffness: float = 3000.0
    string_damping: float = 2.0
    vector: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ValueError(f"payload mode must be one of {sorted(_MODES)} (got {self.mode!r})")
        if not (_isnum(self.mass) and 0 <= self.mass <= 1e3):
            raise ValueError(f"payload_kg must be >= 0 and at most 1000 [kg] (got {self.mass!r})")
        try:
            off = tuple(float(x) for x in np.asarray(self.offset, dtype=float).reshape(-1))
        except (TypeError, ValueError):
            off = ()
        if len(off) != 3 or not all(math.isfinite(x) for x in off) or isinstance(self.offset, str):
            raise ValueError(f"payload offset must be 3 finite numbers [m] (got {self.offset!r})")
        object.__setattr__(self, "offset", off)
        for f in ("string_length", "string_stiffness", "string_damping"):
            v = getattr(self, f)
            if not (_isnum(v) and v >= 0):
                raise ValueError(f"payload {f} must be a finite number >= 0 (got {v!r})")
        if self.mode == "loose" and (self.string_length <= 0 or self.string_stiffness <= 0):
            raise ValueError("a loose payload needs string_length > 0 and string_stiffness > 0")
        mode = _MODES[self.mode] if self.mass > 0 else MODE_NONE
        object.__setattr__(self, "vector", np.array(
            [float(mode), self.mass, *off, self.string_length, self.string_stiffness,
             self.string_damping]))

    @classmethod
    def none(cls) -> "Payload":
        return cls()

    @classmethod
    def loose(cls, mass: float, **kw) -> "Payload":
        return cls(mass=mass, mode="loose" if mass > 0 else "none", **kw)

    @classmethod
    def rigid(cls, mass: float, **kw) -> "Payload":
        return cls(mass=mass, mode="rigid" if mass > 0 else "none", **kw)

    @property
    def label(self) -> str:
        """The paper's code: F (free) or L<mass in 100 g units>."""
        if self.mass <= 0 or self.mode == "none":
            return "F"
        units = self.mass / 0.1
        text = f"{units:.0f}" if abs(units - round(units)) < 1e-9 else f"{units:g}"
        return ("L" if self.mode == "loose" else "R") + text

    def to_dict(self):
        d = asdict(self)
        d.pop("vector", None)
        d["offset"] = list(self.offset)
        return d

    def hanging_position(self, arm, q) -> np.ndarray:
        """Equilibrium position (3,) of a loose payload below its attachment point at q [m]."""
        c = np.asarray(self.offset)
        pos, jq = np.empty(3), np.empty((3, 3))
        point_jacobian(arm.vector, np.ascontiguousarray(q, dtype=float), c, pos, jq)
        g = np.asarray(arm.gravity)
        gn = np.linalg.norm(g)
        if gn == 0:
            return pos + np.array([0.0, 0.0, self.string_length])
        stretch = self.mass * gn / self.string_stiffness if self.string_stiffness > 0 else 0
        return pos + g / gn * (self.string_length + stretch)


@hot
def loose_payload_force(arm, pay, q, qd, xp, vp, pos, f_arm, jq):
    """String force on the arm f_arm (3,) [N, base frame] and J_c (3, 3) at the attachment.

    Returns the tension [N] (0 when slack). pay = `Payload.vector`; xp, vp (3,) are the
    payload's position [m] and velocity [m/s]; pos (3,) receives the attachment point [m].
    """
    c = pay[2:5]
    length, k, d = pay[5], pay[6], pay[7]
    point_jacobian_into(arm, q, c, pos, jq)
    dx0, dx1, dx2 = xp[0] - pos[0], xp[1] - pos[1], xp[2] - pos[2]
    dist = math.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)
    f_arm[0] = 0.0
    f_arm[1] = 0.0
    f_arm[2] = 0.0
    if dist <= length or dist == 0.0:
        return 0.0
    vc0 = jq[0, 0] * qd[0] + jq[0, 1] * qd[1] + jq[0, 2] * qd[2]
    vc1 = jq[1, 0] * qd[0] + jq[1, 1] * qd[1] + jq[1, 2] * qd[2]
    vc2 = jq[2, 0] * qd[0] + jq[2, 1] * qd[1] + jq[2, 2] * qd[2]
    rate = (dx0 * (vp[0] - vc0) + dx1 * (vp[1] - vc1) + dx2 * (vp[2] - vc2)) / dist
    tension = k * (dist - length) + d * rate
    if tension <= 0.0:
        return 0.0
    f_arm[0] = tension * dx0 / dist
    f_arm[1] = tension * dx1 / dist
    f_arm[2] = tension * dx2 / dist
    return tension
