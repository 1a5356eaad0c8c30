"""The pneumatic chain of one actuator: analog output -> pressure regulator -> force.

    p_cmd [Pa] --(0-5 V, 16-bit DAC)--> V --(12-bit setpoint, 0.005-0.5 MPa clamp)--> p_set
    p_set --(dead time T_d)--> --(first-order lag tau_p)--> p --(A_eff)--> tau = A_eff p

MODEL.md §4: SMC ITV1031 regulators (0.005-0.5 MPa, 12-bit setpoint), driven 0-5 V by a
16-bit analog output board (NI PCI-6703 class). Their dynamics are not in the paper: dead time
plus first-order lag is the documented assumption (5 ms + 30 ms by default).

`Regulator` is the static description; `regulator_setpoint` (quantisation and clamping of one
command) and the pressure ODE in `plant` are the compiled kernels. The controller side's
force-to-pressure conversion (`force_to_pressure`) lives here too, because saturation is a
property of this chain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .parameters import Section

__all__ = ["Regulator", "regulator_setpoint", "force_to_pressure",
           "R_VMAX", "R_PFULL", "R_PMIN", "R_PMAX", "R_DAC", "R_SET", "R_TD", "R_TAU", "N_REG"]

# layout of Regulator.vector
R_VMAX, R_PFULL, R_PMIN, R_PMAX, R_DAC, R_SET, R_TD, R_TAU = range(8)
N_REG = 8

jit = nb.njit(cache=True, error_model="numpy")


@dataclass(frozen=True)
class Regulator(Section):
    """Analog output + proportional pressure regulator, identical for the three actuators.

    Parameters
    ----------
    v_max : float
        Full-scale analog output [V] (0-5 V board).
    p_full_scale : float
        Pressure at full-scale input [Pa] (ITV1031: 0.5 MPa at 5 V).
    p_min, p_max : float
        Output range of the regulator [Pa] (0.005-0.5 MPa).
    dac_bits : int
        Resolution of the analog output (16); 0 means ideal (no quantisation).
    setpoint_bits : int
        Resolution of the regulator's internal setpoint (12); 0 means ideal.
    dead_time : float
        Transport delay of the regulator and tubing [s] (assumed 5 ms).
    time_constant : float
        First-order lag of the pressure response [s] (assumed 30 ms); 0 means instantaneous.
    """

    section = "regulator"

    v_max: float = 5.0
    p_full_scale: float = 0.5e6
    p_min: float = 5e3
    p_max: float = 0.5e6
    dac_bits: int = 16
    setpoint_bits: int = 12
    dead_time: float = 5e-3
    time_constant: float = 30e-3

    def __post_init__(self):
        for f in ("v_max", "p_full_scale", "p_max"):
            if not getattr(self, f) > 0:
                raise ValueError(f"regulator.{f} must be > 0 (got {getattr(self, f)!r})")
        if not 0 <= self.p_min < self.p_max:
            raise ValueError(f"regulator.p_min must be in [0, p_max) [Pa] (got {self.p_min!r})")
        for f in ("dead_time", "time_constant"):
            if not (getattr(self, f) >= 0 and math.isfinite(getattr(self, f))):
                raise ValueError(f"regulator.{f} must be >= 0 [s] (got {getattr(self, f)!r})")
        for f in ("dac_bits", "setpoint_bits"):
            v = getattr(self, f)
            if int(v) != v or not 0 <= v <= 32:
                raise ValueError(f"regulator.{f} must be an integer in [0, 32] (got {v!r})")
            object.__setattr__(self, f, int(v))

    @classmethod
    def ideal(cls) -> "Regulator":
        """No quantisation, no delay, no lag (for perfect-model studies)."""
        return cls(dac_bits=0, setpoint_bits=0, dead_time=0.0, time_constant=0.0)

    @property
    def vector(self) -> np.ndarray:
        """float64 packing (layout ``R_*``) for the compiled kernels."""
        return np.array([self.v_max, self.p_full_scale, self.p_min, self.p_max,
                         float(self.dac_bits), float(self.setpoint_bits), self.dead_time,
                         self.time_constant])


@jit
def _quantise(x, full, bits):
    if bits <= 0.0:
        return x
    levels = 2.0 ** bits - 1.0
    return math.floor(x / full * levels + 0.5) * full / levels


@jit
def regulator_setpoint(reg, p_cmd, p_set):
    """Pressure setpoints p_set (3,) [Pa] the regulators act on, for commands p_cmd (3,) [Pa].

    The command is turned into a voltage, quantised by the DAC (clipped to 0..v_max), read by
    the regulator at its own setpoint resolution, and clamped to its output range.
    """
    vmax, pfs = reg[R_VMAX], reg[R_PFULL]
    for i in range(3):
        v = p_cmd[i] / pfs * vmax
        v = min(max(v, 0.0), vmax)
        v = _quantise(v, vmax, reg[R_DAC])
        ps = _quantise(v / vmax * pfs, pfs, reg[R_SET])
        p_set[i] = min(max(ps, reg[R_PMIN]), reg[R_PMAX])


@jit
def force_to_pressure(tau, area, p_min, p_max, p_cmd):
    """Commanded pressures p_cmd (3,) [Pa] = tau / A_eff, clipped to [p_min, p_max].

    Returns the number of actuators that saturated (0-3): a force the chain cannot realise
    breaks the controllers' stability arguments, so callers count these events.
    """
    n = 0
    for i in range(3):
        p = tau[i] / area
        if p < p_min:
            p = p_min
            n += 1
        elif p > p_max:
            p = p_max
            n += 1
        p_cmd[i] = p
    return n
