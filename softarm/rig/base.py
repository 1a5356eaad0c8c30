"""The rig interface: what a controller loop needs from a (real or simulated) soft-arm rig.

A rig has three pressure regulators (SMC ITV1031 class, 0.005-0.5 MPa) and three string
encoders (integer quadrature counts). :class:`AbstractRig` is the host-side handle; the UDP
client :class:`softarm.rig.udp.UdpRig` implements it over the protocol of
``docs/rig-protocol.md``.
"""

from __future__ import annotations

import abc
import dataclasses
import math

import numpy as np

from .protocol import Status

__all__ = [
    "N_ACTUATORS",
    "P_MIN_PA",
    "P_MAX_PA",
    "SAFE_PRESSURE_PA",
    "Sample",
    "Status",
    "RigError",
    "RigTimeout",
    "RigStopped",
    "AbstractRig",
    "clamp_setpoints",
]

N_ACTUATORS = 3
#: [Pa] lowest setpoint ever sent: the regulators' minimum (0.005 MPa). Also keeps p > 0,
#: which the force-to-pressure maps assume.
P_MIN_PA = 5e3
#: [Pa] highest setpoint ever sent: the regulators' maximum (0.5 MPa). The 0.48 MPa supply
#: saturates slightly below it, which the plant models, not this limit.
P_MAX_PA = 5e5
#: [Pa] default "vent" pressure used when disarmed, on a watchdog trip and on a safe stop.
SAFE_PRESSURE_PA = 5e3


class RigError(RuntimeError):
    """The rig could not be reached, refused the session or reported a fault."""


class RigTimeout(RigError):
    """No answer (ACK, STATE, ...) from the rig within the allowed time."""


class RigStopped(RigError):
    """The rig ended the session (sent STOP)."""


@dataclasses.dataclass(frozen=True, slots=True)
class Sample:
    """One rig measurement.

    Attributes
    ----------
    t : float
        Rig timestamp [s] of the measurement (rig clock, arbitrary epoch).
    seq : int
        Rig sequence number of the STATE it came from (uint32, wraps).
    counts : ndarray of int64, shape (3,)
        Encoder counts (quadrature x4) of strings 1..3.
    pressure : ndarray of float, shape (3,)
        Regulator pressure sensor readings [Pa] (gauge).
    status : Status
        Rig status bits (ARMED, WATCHDOG_TRIPPED, CLAMPED, FAULT, OVERRUN).
    p_applied : ndarray of float, shape (3,)
        Setpoints the rig applied at this tick [Pa] (after clamping / safe fallback).
    cmd_seq : int
        seq of the last command the rig applied (-1 if unknown).
    fresh : bool
        False when no new measurement arrived since the previous read (this is the previous
        one again).
    rx_t : float
        Host receive time [s] (``time.perf_counter`` clock); NaN if not applicable.
    cmd_latency : float
        Rig-measured time [s] from the measurement a command was computed from to the
        command's application (controller + round trip + rig tick alignment); NaN if unknown.
    rtt : float
        Host-measured time [s] from sending the command ``cmd_seq`` to receiving this sample,
        when this sample is the first to report it applied; NaN otherwise.
    """

    t: float
    seq: int
    counts: np.ndarray
    pressure: np.ndarray
    status: Status = Status(0)
    p_applied: np.ndarray | None = None
    cmd_seq: int = -1
    fresh: bool = True
    rx_t: float = math.nan
    cmd_latency: float = math.nan
    rtt: float = math.nan

    def stale(self) -> "Sample":
        """This sample marked as not fresh (re-used because nothing new arrived)."""
        return dataclasses.replace(self, fresh=False, rtt=math.nan)


def clamp_setpoints(setpoints, p_min: float = P_MIN_PA, p_max: float = P_MAX_PA) -> tuple[np.ndarray, bool]:
    """Clamp three pressure setpoints to the safe range.

    Parameters
    ----------
    setpoints : array_like, shape (3,)
        Requested pressures [Pa].
    p_min, p_max : float
        Safe range [Pa].

    Returns
    -------
    clamped : ndarray of float, shape (3,)
    was_clamped : bool
        True if any element changed.

    Raises
    ------
    ValueError
        If the shape is not (3,) or a value is not finite (a diverged controller must be
        stopped, not silently clamped).
    """
    sp = np.asarray(setpoints, dtype=float)
    if sp.shape != (N_ACTUATORS,):
        raise ValueError(f"setpoints must have shape (3,), got {sp.shape}")
    if not np.all(np.isfinite(sp)):
        raise ValueError(f"setpoints must be finite, got {sp}")
    out = np.clip(sp, p_min, p_max)
    return out, bool(np.any(out != sp))


class AbstractRig(abc.ABC):
    """Host-side handle to a 3-actuator pneumatic rig.

    Usage::

        with UdpRig("udp://127.0.0.1:47000") as rig:
            rig.arm()
            s = rig.read()
            rig.write([2e4, 2e4, 2e4])
        # close() vents (safe pressure) and disarms

    Attributes
    ----------
    p_min, p_max : float
        Safe setpoint range [Pa]; :meth:`write` clamps to it.
    safe_pressure : float
        [Pa] pressure written by :meth:`safe` (vent).
    rate_hz : float
        Rig tick rate [Hz] (STATE rate), if known.
    """

    p_min: float = P_MIN_PA
    p_max: float = P_MAX_PA
    safe_pressure: float = SAFE_PRESSURE_PA
    rate_hz: float = math.nan

    @abc.abstractmethod
    def arm(self) -> None:
        """Ask the rig to apply the setpoints that follow; raise :class:`RigError` if refused."""

    @abc.abstractmethod
    def disarm(self) -> None:
        """Ask the rig to vent to its safe pressure and ignore setpoints."""

    @abc.abstractmethod
    def read(self, timeout: float | None = None) -> Sample:
        """Newest measurement (``fresh=False`` if nothing new within ``timeout`` [s])."""

    @abc.abstractmethod
    def write(self, setpoints_pa) -> np.ndarray:
        """Send three pressure setpoints [Pa], shape (3,); returns the clamped values sent."""

    @abc.abstractmethod
    def close(self) -> None:
        """Vent, disarm and release the connection (idempotent)."""

    def safe(self) -> np.ndarray:
        """Write the safe (vent) pressure to all three regulators."""
        return self.write(np.full(N_ACTUATORS, self.safe_pressure))

    def counters(self) -> dict:
        """Link/packet counters (implementation specific; empty if none)."""
        return {}

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
