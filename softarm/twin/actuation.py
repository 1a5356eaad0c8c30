"""The pneumatic chain of one actuator: analog output -> pressure regulator -> force.

    p_cmd [Pa] --(0-5 V, 16-bit DAC)--> V --(12-bit setpoint, 0.005-0.5 MPa clamp)--> p_set
    p_set --(dead time T_d)--> --(first-order lag tau_p)--> p --(A_eff)--> tau = A_eff p

The project's model notes (rig section): SMC ITV1031 regulators (0.005-0.5 MPa, 12-bit setpoint), driven 0-5 V by a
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

from softarm._jit import hot
from softarm.model.parameters import Section

__all__ = ["Regulator", "Actuator", "regulator_setpoint", "regulator_static", "force_to_pressure",
           "R_VMAX", "R_PFULL", "R_PMIN", "R_PMAX", "R_DAC", "R_SET", "R_TD", "R_TAU", "R_GAIN",
           "R_OFFSET", "R_LIN", "R_HYST", "R_REP", "R_REPT", "R_FLOW", "R_EXH", "R_CRIT", "N_REG",
           "A_AREA", "A_V0", "A_FC", "A_FV", "A_VS", "N_ACT", "P_ATM"]

# layout of Regulator.vector: the ideal chain first, then the static and dynamic errors
R_VMAX, R_PFULL, R_PMIN, R_PMAX, R_DAC, R_SET, R_TD, R_TAU = range(8)
R_GAIN = 8        # 8, 9, 10: per-valve gain error [% FS at full-scale input]
R_OFFSET = 11     # 11, 12, 13: per-valve offset [% FS]
R_LIN, R_HYST, R_REP, R_REPT, R_FLOW = 14, 15, 16, 17, 18
R_EXH, R_CRIT = 19, 20   # exhaust sonic conductance, critical pressure ratio
N_REG = 21

# layout of Actuator.vector
A_AREA = 0        # 0, 1, 2: effective-area ratio of each actuator to Arm.piston_area [-]
A_V0, A_FC, A_FV, A_VS, A_KS, A_KB = 3, 4, 5, 6, 7, 8
N_ACT = 9

#: atmospheric pressure [Pa] (gauge pressures throughout; absolute only in the flow model)
P_ATM = 101325.0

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
    gain_error : (3,) float
        Per-valve gain error [% FS at full-scale input]: p_out = (1 + g/100) p_set. 0 = off.
    offset : (3,) float
        Per-valve zero offset [% FS]. 0 = off.
    linearity : float
        Bow-shaped non-linearity [% FS]: + linearity/100 FS sin(pi p_set / FS), largest at
        mid-scale (ITV1000 datasheet class: within +-1 % FS). 0 = off.
    hysteresis : float
        Full width of the valve's hysteresis (play) band [% FS]: the output moves only once the
        setpoint has moved beyond it, so it is also the regulator's sensitivity (ITV1000
        datasheet class: 0.5 % FS hysteresis, 0.2 % FS sensitivity). 0 = off.
    repeatability : float
        +-2 sigma of a slowly wandering output error [% FS] (ITV1000 class: +-0.5 % FS), an
        Ornstein-Uhlenbeck process of correlation time `repeatability_time`, seeded. 0 = off.
    repeatability_time : float
        Correlation time of the repeatability error [s] (assumed 0.5 s).
    flow_max : float
        Largest flow the valve delivers [m^3/s at normal conditions, ANR] (ITV1000 class:
        200 L/min ANR = 3.3e-3 m^3/s; less when tubing restricts it). > 0 turns on the
        volume-aware pressure model: the valve's flow ``V (p_set - p) / time_constant`` is
        limited to +-`flow_max` (smoothly), and the chamber's pressure falls as its volume
        ``V = actuator.dead_volume + A_eff (L0 + l)`` grows (isothermal:
        ``V dP/dt = P_atm Q - P A_eff dl/dt``). 0 = off (pure lag, the pressure held against
        volume changes). It needs a lag: with ``time_constant = 0`` (the ideal regulator sets
        the pressure directly) it has no effect.
    exhaust_conductance : float
        Sonic conductance C of the valve's exhaust (relief) path [m^3/(s Pa) ANR] (ISO 6358).
        > 0 limits the flow out of the chamber to what that orifice passes from the chamber's
        absolute pressure P1 = p + P_atm into the atmosphere:
        ``Q_ex = C P1`` while choked (``P_atm / P1 <= critical_ratio``), else
        ``C P1 sqrt(1 - ((P_atm/P1 - b) / (1 - b))^2)``, which falls to 0 as p -> 0 gauge. A
        chamber near atmospheric pressure therefore vents slowly, however far the setpoint
        drops, while the fill limit (`flow_max`) is not affected. Needs a lag
        (``time_constant > 0``); it also turns on the volume-aware pressure model (so with
        ``flow_max = 0`` the chamber's volume change then enters filling too). 0 = off (assumed value class:
        1e-9-1e-8, i.e. 0.1-1 dm^3/(s bar), for a small regulator's relief port).
    critical_ratio : float
        ISO 6358 critical pressure ratio b of the exhaust path [-] (assumed 0.3; 0 < b < 1).
    """

    section = "regulator"
    #: ranges checked on reading a rig file (upper bounds generous, chosen: they refuse typos)
    bounds = {"v_max": (None, 1e3, "V"), "p_full_scale": (None, 1e8, "Pa"),
              "p_min": (0.0, 1e8, "Pa"), "p_max": (None, 1e8, "Pa"),
              "dac_bits": (0, 32, "bits"), "setpoint_bits": (0, 32, "bits"),
              "dead_time": (0.0, 10.0, "s"), "time_constant": (0.0, 10.0, "s"),
              "gain_error": (-50.0, 50.0, "% FS"), "offset": (-50.0, 50.0, "% FS"),
              "repeatability_time": (None, 1e4, "s"), "flow_max": (0.0, 1.0, "m^3/s ANR"),
              "exhaust_conductance": (0.0, 1e-4, "m^3/(s Pa) ANR"),
              "critical_ratio": (0.0, 1.0, "-")}

    v_max: float = 5.0
    p_full_scale: float = 0.5e6
    p_min: float = 5e3
    p_max: float = 0.5e6
    dac_bits: int = 16
    setpoint_bits: int = 12
    dead_time: float = 5e-3
    time_constant: float = 30e-3
    gain_error: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    linearity: float = 0.0
    hysteresis: float = 0.0
    repeatability: float = 0.0
    repeatability_time: float = 0.5
    flow_max: float = 0.0
    exhaust_conductance: float = 0.0
    critical_ratio: float = 0.3

    def __post_init__(self):
        for f in ("gain_error", "offset"):
            object.__setattr__(self, f, _vec3(f"regulator.{f}", getattr(self, f), "% FS", 50.0))
        for f, hi in (("linearity", 50.0), ("hysteresis", 50.0), ("repeatability", 50.0)):
            v = getattr(self, f)
            if not (_isnum(v) and abs(v) <= hi and (f == "linearity" or v >= 0)):
                raise ValueError(f"regulator.{f} must be a number in "
                                 f"[{-hi if f == 'linearity' else 0:g}, {hi:g}] [% FS] (got {v!r})")
        if not (_isnum(self.repeatability_time) and self.repeatability_time > 0):
            raise ValueError("regulator.repeatability_time must be > 0 [s] "
                             f"(got {self.repeatability_time!r})")
        if not (_isnum(self.flow_max) and self.flow_max >= 0):
            raise ValueError(f"regulator.flow_max must be >= 0 [m^3/s ANR] (got {self.flow_max!r})")
        if not (_isnum(self.exhaust_conductance) and 0 <= self.exhaust_conductance <= 1e-4):
            raise ValueError("regulator.exhaust_conductance must be in [0, 1e-4] [m^3/(s Pa) ANR] "
                             f"(got {self.exhaust_conductance!r})")
        if not (_isnum(self.critical_ratio) and 0 < self.critical_ratio < 1):
            raise ValueError("regulator.critical_ratio must be a number in (0, 1) [-] "
                             f"(got {self.critical_ratio!r})")
        for f in ("v_max", "p_full_scale", "p_max", "p_min"):
            if not _isnum(getattr(self, f)):
                raise ValueError(f"regulator.{f} must be a finite number (got {getattr(self, f)!r})")
        for f in ("v_max", "p_full_scale", "p_max"):
            if not getattr(self, f) > 0:
                raise ValueError(f"regulator.{f} must be > 0 (got {getattr(self, f)!r})")
        if not 0 <= self.p_min < self.p_max:
            raise ValueError(f"regulator.p_min must be in [0, p_max) [Pa] (got {self.p_min!r})")
        for f in ("dead_time", "time_constant"):
            if not (_isnum(getattr(self, f)) and 0 <= getattr(self, f) <= 10.0):
                raise ValueError(f"regulator.{f} must be in [0, 10] [s] (got {getattr(self, f)!r})")
        for f in ("dac_bits", "setpoint_bits"):
            v = getattr(self, f)
            if not _isnum(v) or int(v) != v or not 0 <= v <= 32:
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
                         self.time_constant, *self.gain_error, *self.offset, self.linearity,
                         self.hysteresis, self.repeatability, self.repeatability_time,
                         self.flow_max, self.exhaust_conductance, self.critical_ratio])

    @property
    def has_static_errors(self) -> bool:
        """True if any of gain, offset, linearity, hysteresis or repeatability is on."""
        return bool(any(self.gain_error) or any(self.offset) or self.linearity
                    or self.hysteresis or self.repeatability)

    def to_dict(self) -> dict:
        d = super().to_dict()
        for f in ("gain_error", "offset"):
            d[f] = list(d[f])
        return d


def _isnum(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _vec3(name, value, unit, bound):
    arr = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    if arr is None or arr.ndim > 1 or arr.size not in (1, 3) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers [{unit}] (got {value!r})")
    arr = np.broadcast_to(arr, (3,))
    if np.any(np.abs(arr) > bound):
        raise ValueError(f"{name} must lie within +-{bound:g} [{unit}] (got {value!r})")
    return tuple(float(x) for x in arr)


@dataclass(frozen=True)
class Actuator(Section):
    """Per-actuator differences between the rig's three actuators and the lumped model.

    Everything defaults to "as the model": a rig file without an ``[actuator]`` table runs
    exactly as before these effects existed.

    Parameters
    ----------
    area_ratio : (3,) float
        Effective area of actuator i relative to ``Arm.piston_area`` [-] (a reinforced pair's
        force per pressure differs from actuator to actuator; 1 = as the arm's).
    dead_volume : float
        Air volume of the tubing and fittings of each actuator [m^3] (assumed 1e-5: ~1 m of
        4 mm tube); used only by the regulator's flow model (``regulator.flow_max > 0``).
    friction_coulomb : float
        Coulomb friction of each actuator (sleeve and string guides) [N]; smoothed as
        ``F_c tanh(l' / friction_velocity)``. 0 = off.
    friction_viscous : float
        Viscous friction on top of the arm's damping [N s/m]. 0 = off.
    friction_velocity : float
        Velocity scale of the Coulomb smoothing [m/s] (assumed 1 mm/s).
    strain_stiffening : float
        Strain stiffening of the silicone [1/m]: actuator i's elastic force is
        ``K_i l_i (1 + strain_stiffening |l_i|)``, its tangent stiffness
        ``K_i (1 + 2 strain_stiffening |l_i|)`` (hyperelastic rubber stiffens as it
        stretches; the lumped model's K is the tangent at rest). 0 = off (linear, as the model).
    bending_stiffness : float
        Stiffness k_b [N/m] of the structure that couples the actuators (sleeve, end plates,
        string guides) against *bending* only: actuator i feels ``-k_b (l_i - mean(l))``, so
        an equal elongation of all three (axial) meets only K while a differential one
        (bending) meets K + k_b. The lumped PCC model gives both modes the same per-actuator
        K. 0 = off (assumed; fitted values are labelled so).
    """

    section = "actuator"
    #: ranges checked on reading a rig file (chosen, generous)
    bounds = {"area_ratio": (None, 10.0, "-"), "dead_volume": (0.0, 1.0, "m^3"),
              "friction_coulomb": (0.0, 1e4, "N"), "friction_viscous": (0.0, 1e6, "N s/m"),
              "friction_velocity": (None, 10.0, "m/s"), "strain_stiffening": (0.0, 1e3, "1/m"),
              "bending_stiffness": (-1e6, 1e6, "N/m")}

    area_ratio: tuple[float, float, float] = (1.0, 1.0, 1.0)
    dead_volume: float = 1e-5
    friction_coulomb: float = 0.0
    friction_viscous: float = 0.0
    friction_velocity: float = 1e-3
    strain_stiffening: float = 0.0
    bending_stiffness: float = 0.0

    def __post_init__(self):
        arr = _vec3("actuator.area_ratio", self.area_ratio, "-", 10.0)
        if min(arr) <= 0:
            raise ValueError(f"actuator.area_ratio must be > 0 (got {self.area_ratio!r})")
        object.__setattr__(self, "area_ratio", arr)
        for f, unit in (("dead_volume", "m^3"), ("friction_coulomb", "N"),
                        ("friction_viscous", "N s/m"), ("strain_stiffening", "1/m")):
            v = getattr(self, f)
            if not (_isnum(v) and v >= 0):
                raise ValueError(f"actuator.{f} must be a finite number >= 0 [{unit}] (got {v!r})")
        if not _isnum(self.bending_stiffness):
            raise ValueError("actuator.bending_stiffness must be a finite number [N/m] "
                             f"(got {self.bending_stiffness!r})")
        if not (_isnum(self.friction_velocity) and self.friction_velocity > 0):
            raise ValueError("actuator.friction_velocity must be > 0 [m/s] "
                             f"(got {self.friction_velocity!r})")

    @property
    def vector(self) -> np.ndarray:
        """float64 packing (layout ``A_*``) for the compiled kernels."""
        return np.array([*self.area_ratio, self.dead_volume, self.friction_coulomb,
                         self.friction_viscous, self.friction_velocity, self.strain_stiffening,
                         self.bending_stiffness])

    @property
    def is_nominal(self) -> bool:
        return (self.area_ratio == (1.0, 1.0, 1.0) and self.friction_coulomb == 0
                and self.friction_viscous == 0 and self.strain_stiffening == 0
                and self.bending_stiffness == 0)

    def to_dict(self) -> dict:
        d = super().to_dict()
        d["area_ratio"] = list(d["area_ratio"])
        return d


@hot
def _quantise(x, full, bits):
    if bits <= 0.0:
        return x
    levels = 2.0 ** bits - 1.0
    return math.floor(x / full * levels + 0.5) * full / levels


@hot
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


@hot
def regulator_static(reg, p_set, hs, rep, out):
    """The valve's static errors: the pressure out (3,) [Pa] it regulates to for p_set (3,).

    hs (3,) [Pa] is the state of the hysteresis (play) operator, rep (3,) [Pa] the current
    repeatability error (advanced by the caller); both are updated/used in place. With every
    error off, out = p_set exactly.
    """
    pfs = reg[R_PFULL]
    w = 0.5e-2 * reg[R_HYST] * pfs
    for i in range(3):
        p = p_set[i]
        if w > 0.0:
            # play operator: the output follows only once the input leaves the band
            if p > hs[i] + w:
                hs[i] = p - w
            elif p < hs[i] - w:
                hs[i] = p + w
            p = hs[i]
        else:
            hs[i] = p
        p = p * (1.0 + 1e-2 * reg[R_GAIN + i]) + 1e-2 * pfs * reg[R_OFFSET + i]
        if reg[R_LIN] != 0.0:
            p += 1e-2 * reg[R_LIN] * pfs * math.sin(math.pi * min(max(p_set[i] / pfs, 0.0), 1.0))
        p += rep[i]
        out[i] = min(max(p, 0.0), reg[R_PMAX])


@hot
def repeatability_step(reg, dt, xi, rep):
    """Advance the repeatability error rep (3,) [Pa] by dt [s] with standard normals xi (3,).

    Ornstein-Uhlenbeck with stationary std = repeatability / 2 [% FS] (the datasheet's +-
    bound read as 2 sigma) and correlation time ``repeatability_time``.
    """
    sig = 0.5e-2 * reg[R_REP] * reg[R_PFULL]
    if sig <= 0.0:
        return
    a = math.exp(-dt / reg[R_REPT])
    b = sig * math.sqrt(1.0 - a * a)
    for i in range(3):
        rep[i] = a * rep[i] + b * xi[i]


@hot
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
