"""The identified parameters: which ones, their bounds and their scaled coordinates theta."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from softarm.twin.actuation import Regulator
from softarm.model.parameters import N_PARAMS, P_AEFF, P_D, P_HA, P_HB, P_HG, P_K, P_M, Arm

__all__ = ["ParameterSpec", "parameter_specs", "S_TAU", "S_TD", "N_SLOTS"]

# Slots a parameter can write: the Arm.vector indices, then two regulator quantities.
S_TAU = N_PARAMS          # regulator first-order lag [s]
S_TD = N_PARAMS + 1       # regulator dead time [s]
N_SLOTS = N_PARAMS + 2


@dataclass(frozen=True)
class ParameterSpec:
    """One identified parameter and how the optimiser sees it.

    Attributes
    ----------
    name : str
        As the `Arm` field (``mass``, ``stiffness``, ``hysteresis_beta``, ...), with ``_1.._3``
        for per-actuator values (``stiffness_2``); ``regulator_time_constant`` and
        ``regulator_dead_time`` for the pressure chain.
    unit : str
        SI unit.
    transform : {"log", "linear"}
        ``theta = ln(value / ref)`` or ``theta = value / ref``.
    ref : float
        Reference value of the transform (the initial value for "log", a typical magnitude for
        "linear").
    lower, upper : float
        Bounds on the physical value.
    slots : tuple of int
        Arm.vector indices (or `S_TAU`, `S_TD`) the value is written to.
    initial : float
        Initial value (inside the bounds).
    """

    name: str
    unit: str
    transform: str
    ref: float
    lower: float
    upper: float
    slots: tuple[int, ...]
    initial: float = math.nan

    def to_theta(self, value: float) -> float:
        return math.log(value / self.ref) if self.transform == "log" else value / self.ref

    def from_theta(self, theta):
        return self.ref * np.exp(theta) if self.transform == "log" else self.ref * theta

    def dvalue_dtheta(self, theta):
        """Chain-rule factor d value / d theta."""
        return self.ref * np.exp(theta) if self.transform == "log" else self.ref


# physical bounds: generous, only there to keep trial simulations physical
_BOUNDS = {
    "mass": (0.02, 50.0),
    "stiffness": (1.0, 1e5),
    "damping": (0.01, 1e5),
    "hysteresis_alpha": (1e-4, 1e4),
    "hysteresis_beta": (-2000.0, 2000.0),
    "hysteresis_gamma": (-2000.0, 2000.0),
    "piston_area": (1e-6, 1e-1),
    "regulator_time_constant": (1e-4, 2.0),
    "regulator_dead_time": (0.0, 0.2),
}
_LINEAR_REF = {"hysteresis_beta": 50.0, "hysteresis_gamma": 50.0, "regulator_dead_time": 0.01}


def parameter_specs(initial: Arm, regulator: Regulator, *, shared: bool = True,
                    hysteresis: bool = True, piston_area: bool = False,
                    regulator_lag: bool = False, dead_time: bool = False,
                    bounds: Mapping[str, tuple[float, float]] | None = None
                    ) -> list[ParameterSpec]:
    """The parameters an identification with these options estimates, with their transforms.

    Parameters
    ----------
    initial : Arm
        Initial values of the arm parameters (shared ones start at the actuators' mean).
    regulator : Regulator
        Initial regulator time constant and dead time.
    shared, hysteresis, piston_area, regulator_lag, dead_time : bool
        As in `identify`.
    bounds : mapping, optional
        ``{name: (lower, upper)}`` physical bounds replacing the defaults; a name may be a
        base name (``stiffness``) for all its actuators.

    Returns
    -------
    list of ParameterSpec
    """
    bounds = dict(bounds or {})
    known = set(_BOUNDS) | {f"{b}_{i}" for b in ("stiffness", "damping") for i in (1, 2, 3)}
    unknown = sorted(set(bounds) - known)
    if unknown:
        raise ValueError(f"bounds given for unknown parameter(s) {unknown}; known: "
                         f"{sorted(known)}")
    units = dict(Arm._UNITS, regulator_time_constant="s", regulator_dead_time="s")
    out: list[ParameterSpec] = []

    def add(name, base, value, slots):
        lo, hi = bounds.get(name, bounds.get(base, _BOUNDS[base]))
        if not lo < hi:
            raise ValueError(f"bounds of {name} must satisfy lower < upper (got {lo!r}, {hi!r})")
        value = float(value)
        if base in _LINEAR_REF:
            transform, ref = "linear", _LINEAR_REF[base]
        else:
            if lo <= 0:
                raise ValueError(f"lower bound of {name} must be > 0 [{units[base]}] "
                                 f"(got {lo!r}): it is a positive parameter")
            transform = "log"
        # a start outside (or on) the bounds would be infeasible for the optimiser
        span = hi - lo
        value = min(max(value, lo + 1e-6 * span if transform == "linear" else lo * 1.000001),
                    hi - 1e-6 * span if transform == "linear" else hi / 1.000001)
        if transform == "log":
            ref = value
        out.append(ParameterSpec(name, units[base], transform, ref, lo, hi, tuple(slots),
                                 value))

    add("mass", "mass", initial.mass, [P_M])
    for base, slot in (("stiffness", P_K), ("damping", P_D)):
        values = getattr(initial, base)
        if shared:
            add(base, base, np.mean(values), [slot, slot + 1, slot + 2])
        else:
            for i in range(3):
                add(f"{base}_{i + 1}", base, values[i], [slot + i])
    if hysteresis:
        alpha = initial.hysteresis_alpha if initial.hysteresis_alpha > 0 else 1.0
        add("hysteresis_alpha", "hysteresis_alpha", alpha, [P_HA])
        add("hysteresis_beta", "hysteresis_beta", initial.hysteresis_beta, [P_HB])
        add("hysteresis_gamma", "hysteresis_gamma", initial.hysteresis_gamma, [P_HG])
    if piston_area:
        add("piston_area", "piston_area", initial.piston_area, [P_AEFF])
    if regulator_lag:
        tau = regulator.time_constant if regulator.time_constant > 0 else 0.02
        add("regulator_time_constant", "regulator_time_constant", tau, [S_TAU])
    if dead_time:
        add("regulator_dead_time", "regulator_dead_time", regulator.dead_time, [S_TD])
    return out
