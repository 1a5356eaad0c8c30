"""Sensors of the rig and the host-side estimates made from them (the project's model notes, rig section).

String encoders (LPD3806-600BM): a string parallel to actuator i, at the larger radius r_s on
the same azimuth, turns a rotor of radius r_e; the counter reads integer quadrature counts,
``dl = 2 pi r_e p / (4 n)`` (paper Eq. 1). Under PCC the string at radius r_s elongates by
``l_s,i = lbar + (r_s / r)(l_i - lbar)`` with the same mean lbar as the actuators, so the
paper's "linear ratio" compensation ``l_i = lbar_s + (r / r_s)(l_s,i - lbar_s)`` is exact.

Velocities are not measured: the host differentiates the compensated elongations and low-pass
filters them (first order, cutoff `VelocityFilter.cutoff_hz`); the same estimator runs in the
simulator and in the rig loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from softarm._jit import hot
from softarm.model.parameters import P_R, Section

__all__ = ["Encoder", "PressureSensor", "VelocityFilter", "Camera", "Sensing", "encoder_counts",
           "encoder_elongations", "velocity_update", "pressure_reading", "sensed_counts",
           "sensed_elongations", "velocity_gain", "S_RES", "S_RS", "S_R", "S_PRES", "N_SENS"]

# layout of Sensing.vector: what the host must know of the rig's sensors, and nothing else
S_RES, S_RS, S_R, S_PRES = range(4)
N_SENS = 4

jit = nb.njit(cache=True, error_model="numpy")


def _check_nonneg(obj, prefix, *names):
    for n in names:
        v = getattr(obj, n)
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                and v >= 0):
            raise ValueError(f"{prefix}.{n} must be a finite number >= 0 (got {v!r})")


@dataclass(frozen=True)
class Encoder(Section):
    """String encoder geometry and resolution.

    Parameters
    ----------
    pulses_per_rev : int
        n, pulses per revolution (600); 0 means an ideal, unquantised length sensor.
    rotor_radius : float
        r_e, radius the string winds on [m] (assumed 5 mm: 13 µm per count).
    string_radius : float
        r_s, distance of the string from the backbone axis [m] (assumed 35 mm).
    """

    section = "encoder"
    #: ranges checked on reading a rig file (chosen, generous)
    bounds = {"pulses_per_rev": (0, 1_000_000, "pulses"), "rotor_radius": (None, 1.0, "m"),
              "string_radius": (None, 1.0, "m")}

    pulses_per_rev: int = 600
    rotor_radius: float = 5e-3
    string_radius: float = 35e-3

    def __post_init__(self):
        _check_nonneg(self, "encoder", "pulses_per_rev", "rotor_radius", "string_radius")
        if int(self.pulses_per_rev) != self.pulses_per_rev:
            raise ValueError(f"encoder.pulses_per_rev must be a whole number (got "
                             f"{self.pulses_per_rev!r})")
        object.__setattr__(self, "pulses_per_rev", int(self.pulses_per_rev))
        if self.string_radius <= 0 or self.rotor_radius <= 0:
            raise ValueError("encoder.string_radius and encoder.rotor_radius must be > 0 [m]")

    @property
    def resolution(self) -> float:
        """Length per count [m]: 2 pi r_e / (4 n); 0 if ideal."""
        if self.pulses_per_rev == 0:
            return 0.0
        return 2.0 * math.pi * self.rotor_radius / (4.0 * self.pulses_per_rev)

    @property
    def vector(self) -> np.ndarray:
        return np.array([self.resolution, self.string_radius])


@dataclass(frozen=True)
class PressureSensor(Section):
    """Regulator pressure monitor: Gaussian noise, then quantisation.

    Parameters
    ----------
    noise_std : float
        Standard deviation of the reading noise [Pa].
    resolution : float
        Quantisation step [Pa] (0 = none); 0.5 MPa / 4096 for a 12-bit monitor output.
    """

    section = "pressure_sensor"
    bounds = {"noise_std": (0.0, 1e6, "Pa"), "resolution": (0.0, 1e6, "Pa")}

    noise_std: float = 500.0
    resolution: float = 0.5e6 / 4096

    def __post_init__(self):
        _check_nonneg(self, "pressure_sensor", "noise_std", "resolution")


@dataclass(frozen=True)
class VelocityFilter(Section):
    """Host-side velocity estimate: backward difference, then a first-order low-pass.

    Parameters
    ----------
    cutoff_hz : float
        Cutoff of the low-pass [Hz]; 0 means use the true velocity (simulation only: an ideal
        sensor for perfect-model studies).
    """

    section = "velocity_filter"
    bounds = {"cutoff_hz": (0.0, 1e5, "Hz")}

    cutoff_hz: float = 40.0

    def __post_init__(self):
        _check_nonneg(self, "velocity_filter", "cutoff_hz")


@dataclass(frozen=True)
class Camera(Section):
    """External tracker for kinematic validation (MicronTracker class, too slow for feedback).

    Parameters
    ----------
    rate_hz : float
        Sample rate [Hz] (16).
    noise_std : float
        Position noise per axis [m] (assumed 0.25 mm RMS).
    latency : float
        Delay of each sample [s].
    """

    section = "camera"
    bounds = {"rate_hz": (None, 1e4, "Hz"), "noise_std": (0.0, 1.0, "m"), "latency": (0.0, 10.0, "s")}

    rate_hz: float = 16.0
    noise_std: float = 0.25e-3
    latency: float = 0.03

    def __post_init__(self):
        _check_nonneg(self, "camera", "rate_hz", "noise_std", "latency")
        if self.rate_hz <= 0:
            raise ValueError(f"camera.rate_hz must be > 0 (got {self.rate_hz!r})")


def velocity_gain(dt: float, cutoff_hz: float) -> float:
    """Gain of the velocity low-pass for a step of dt [s]: dt / (dt + 1 / (2 pi f_c)).

    The one place this constant is computed (simulator, rig policy, identification alike);
    0 for ``cutoff_hz = 0`` (the simulator's "true velocity" flag).
    """
    if cutoff_hz <= 0:
        return 0.0
    return dt / (dt + 1.0 / (2.0 * math.pi * cutoff_hz))


@dataclass(frozen=True)
class Sensing:
    """The sensing description of a rig: all the host side (policy, loop) may know of it.

    The truth plant (arm, regulators, payload) stays on the rig side; the host needs only the
    encoders' geometry and resolution, the actuator radius the linear-ratio compensation
    uses, the pressure monitor and its own velocity filter. `RigModel.sensing` builds one.

    Parameters
    ----------
    encoder : Encoder
    pressure_sensor : PressureSensor
    velocity_filter : VelocityFilter
    actuator_radius : float
        r, actuator distance from the backbone axis [m] (of the rig description).
    """

    encoder: Encoder
    pressure_sensor: PressureSensor
    velocity_filter: VelocityFilter
    actuator_radius: float

    @property
    def vector(self) -> np.ndarray:
        """float64 packing (layout ``S_*``) for the compiled kernels."""
        return np.array([self.encoder.resolution, self.encoder.string_radius,
                         self.actuator_radius, self.pressure_sensor.resolution])

    def alpha(self, dt: float, gap: int = 1) -> np.ndarray:
        """(dt_gap [s], gain) of a velocity-filter step over ``gap`` periods of dt [s]."""
        return np.array([gap * dt, velocity_gain(gap * dt, self.velocity_filter.cutoff_hz)])


# --------------------------------------------------------------------------- kernels
@hot
def _counts(res, rs, r, q, counts):
    if res == 0.0:
        return
    qbar = (q[0] + q[1] + q[2]) / 3.0
    ratio = rs / r
    for i in range(3):
        ls = qbar + ratio * (q[i] - qbar)
        counts[i] = np.int64(math.floor(ls / res + 0.5))


@hot
def _elongations(res, rs, r, counts, q):
    l0 = counts[0] * res
    l1 = counts[1] * res
    l2 = counts[2] * res
    lbar = (l0 + l1 + l2) / 3.0
    ratio = r / rs
    q[0] = lbar + ratio * (l0 - lbar)
    q[1] = lbar + ratio * (l1 - lbar)
    q[2] = lbar + ratio * (l2 - lbar)


@hot
def sensed_counts(sens, q, counts):
    """Integer counts (3,) (int64) the string encoders read at true elongations q (3,) [m].

    sens = `Sensing.vector`. With an ideal encoder (resolution 0) nothing is written.
    """
    _counts(sens[S_RES], sens[S_RS], sens[S_R], q, counts)


@hot
def sensed_elongations(sens, counts, q):
    """Compensated actuator elongations q (3,) [m] from counts (3,); sens = `Sensing.vector`."""
    _elongations(sens[S_RES], sens[S_RS], sens[S_R], counts, q)


@hot
def encoder_counts(arm, enc, q, counts):
    """`sensed_counts` with the geometry as (`Arm.vector`, `Encoder.vector`).

    enc = (resolution [m/count], r_s [m]). With resolution 0 (ideal) nothing is written:
    callers use q directly.
    """
    _counts(enc[0], enc[1], arm[P_R], q, counts)


@hot
def encoder_elongations(arm, enc, counts, q):
    """Compensated actuator elongations q (3,) [m] from string-encoder counts (3,)."""
    _elongations(enc[0], enc[1], arm[P_R], counts, q)


@hot
def velocity_update(alpha, q, q_prev, qd_est, first):
    """One step of the velocity estimate: qd_est <- qd_est + alpha (dq/dt - qd_est).

    alpha = dt / (dt + 1 / (2 pi f_c)); on the first call the estimate starts at 0.
    q_prev is updated to q. All arrays (3,).
    """
    for i in range(3):
        if first:
            qd_est[i] = 0.0
        else:
            qd_est[i] += alpha[1] * ((q[i] - q_prev[i]) / alpha[0] - qd_est[i])
        q_prev[i] = q[i]


@hot
def pressure_reading(p, noise, res, out):
    """Sensor readings out (3,) [Pa] = quantise(p + noise) with step res (0 = none)."""
    for i in range(3):
        x = p[i] + noise[i]
        if res > 0.0:
            x = math.floor(x / res + 0.5) * res
        out[i] = x
