"""The one small interface every softarm controller shares, in simulation and on the rig.

A controller is a system like the plant, with its own state (the adaptive law keeps its
parameter estimates there), so closing the loop is composition:

    state = ctrl.initial_state()
    tau = ctrl.step(state, t, dt, q, qd, q_ref, qd_ref, qdd_ref)   # updates state in place
    p_cmd, n_saturated = ctrl.pressures(tau)

Built-in controllers are `CompiledController`s: their ``step`` is a compiled kernel selected by
an integer ``kind``, which the closed-loop simulator calls inside compiled code. A controller
written in plain Python subclasses `PythonController` and implements ``initial_state`` and
``step``; the simulator then runs the same loop with a Python call per tick (slower path, same
results).
"""

from __future__ import annotations

import abc
from typing import Sequence

import numpy as np

from softarm.twin.actuation import Regulator, force_to_pressure
from softarm.model.parameters import Arm

__all__ = ["Controller", "CompiledController", "PythonController", "DEFAULT_P_RANGE",
           "state_columns"]

#: realisable pressure range of the ITV1031 regulators [Pa] (the `Regulator` defaults: one
#: place for the 5 kPa - 0.5 MPa range)
DEFAULT_P_RANGE = (Regulator.p_min, Regulator.p_max)


class Controller(abc.ABC):
    """Abstract controller: initial state, and a step from measurements and reference to forces.

    Parameters
    ----------
    model : Arm
        The nominal model the controller uses (never the rig's truth).
    p_range : (float, float)
        Realisable pressure range [Pa] used to convert forces to pressures.
    """

    name = "controller"
    state_names: Sequence[str] = ()

    def __init__(self, model: Arm, p_range=DEFAULT_P_RANGE):
        if not isinstance(model, Arm):
            raise TypeError(f"model must be an Arm (got {type(model).__name__})")
        lo, hi = (float(p_range[0]), float(p_range[1]))
        if not 0 <= lo < hi:
            raise ValueError(f"p_range must satisfy 0 <= p_min < p_max [Pa] (got {p_range!r})")
        self.model = model
        self.p_range = (lo, hi)

    @abc.abstractmethod
    def initial_state(self) -> np.ndarray:
        """Controller state (n,) float64 at the start of a run (may be empty)."""

    @abc.abstractmethod
    def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref) -> np.ndarray:
        """Actuator forces tau (3,) [N] for one control period; updates `state` in place.

        Parameters
        ----------
        state : (n,) float
            Controller state, advanced over the period dt.
        t, dt : float
            Time [s] and control period [s].
        q, qd : (3,) float
            Measured elongations [m] and their rates [m/s].
        q_ref, qd_ref, qdd_ref : (3,) float
            Reference elongations [m], rates [m/s] and accelerations [m/s^2].
        """

    def pressures(self, tau) -> tuple[np.ndarray, int]:
        """Pressures (3,) [Pa] realising tau = A_eff p in the range, and the saturation count."""
        p = np.empty(3)
        n = force_to_pressure(np.ascontiguousarray(tau, dtype=float), self.model.piston_area,
                              self.p_range[0], self.p_range[1], p)
        return p, int(n)

    def gains(self) -> dict:
        """The controller's parameters, for result metadata."""
        return {}

    def describe(self) -> dict:
        return {"name": self.name, "class": type(self).__name__, "gains": self.gains(),
                "p_range": list(self.p_range), "model": self.model.to_dict()}


class CompiledController(Controller):
    """A controller whose step is the compiled kernel ``controller_step(kind, params, ...)``."""

    kind: int = -1
    _ws = None

    @property
    @abc.abstractmethod
    def params(self) -> np.ndarray:
        """Packed float64 parameters of the kernel."""

    def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref) -> np.ndarray:
        from ._kernels import controller_step, ctrl_workspace
        tau = np.empty(3)
        if self._ws is None:
            self._ws = ctrl_workspace()
        work = self._ws
        f = lambda x: np.ascontiguousarray(x, dtype=np.float64)
        controller_step(self.kind, self.params, self.model.vector, state, float(t), float(dt),
                        f(q), f(qd), (f(q_ref), f(qd_ref), f(qdd_ref)), tau, work)
        return tau


class PythonController(Controller):
    """Base for controllers written in plain Python (the simulator's slower path)."""

    name = "python"

    def initial_state(self) -> np.ndarray:
        return np.zeros(0)


def state_columns(controller, width: int) -> tuple[str, ...]:
    """Names of a controller's ``width`` state entries, as the simulator and the rig policy
    log them: its ``state_names``, or ``state_1..state_<width>`` when it names none (a
    plain-Python controller need not; its state is still kept and logged).

    Raises
    ------
    ValueError
        If the controller names its state but not ``width`` entries.
    """
    names = tuple(getattr(controller, "state_names", ()) or ())
    if not names:
        return tuple(f"state_{j}" for j in range(1, width + 1))
    if len(names) != width:
        raise ValueError(f"controller {getattr(controller, 'name', type(controller).__name__)!r}:"
                         f" state_names has {len(names)} names but its state has {width}"
                         f" entries ({names!r})")
    return names
