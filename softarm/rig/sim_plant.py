"""The simulated soft-arm rig as a :class:`~softarm.rig.server.RigServer` plant.

This is the rig side of the sampled-data chain of :func:`softarm.twin.simulation.simulate`, cut at
the UDP link: what arrives from the host are pressure setpoints [Pa]; each server tick

1. runs the rig side of the shared tick (:func:`softarm.twin.tick.apply`): DAC + regulator
   quantisation and clamping, the valves' static errors, the dead-time line
   (``rig.regulator.dead_time``), and the truth plant (arm + pneumatics + payload) in RK4 steps
   of ``dt`` over the elapsed tick time (several periods at once when the server fell behind),
   checking for divergence after every step,
2. and :meth:`SimPlant.read` returns what the rig's sensors would (:func:`softarm.twin.tick.sense`):
   integer string-encoder counts and noisy, quantised regulator pressure readings.

The host side of the chain (counts -> elongations -> velocity filter -> controller -> pressures)
is :class:`softarm.rig.policy.TrackingPolicy`. Driven in lock-step (read, policy, advance one
period) the two reproduce ``simulate`` to rounding; over UDP they differ only by the link's
timing (a command that misses the rig's next tick is applied one tick later).

Divergence (non-finite state, runaway hysteresis, an elongation outside ``rig.limits``) raises
:class:`PlantFault` from :meth:`SimPlant.advance`; :class:`~softarm.rig.server.RigServer` turns
any plant exception into its latched FAULT status (vent, disarm) and reports the text in
``stats()["last_fault"]``. The plant then stays faulted -- every further ``advance`` raises
again, so a host that clears the latch is refused again -- until :meth:`SimPlant.reset` (a new
HELLO) restarts it from rest.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from softarm.model.payloads import Payload
from softarm.twin.plant import NX, RigModel, initial_state, load_rig, plant_workspace
from softarm.twin.tick import STATUS, Plant, apply, make_valves, sense
from .base import N_ACTUATORS, SAFE_PRESSURE_PA

__all__ = ["SimPlant", "PlantFault"]

#: noise rows drawn at a time (the generator is called once per block, not once per tick)
_NOISE_BLOCK = 4096


class PlantFault(RuntimeError):
    """The simulated rig diverged (the server latches FAULT and vents)."""


class SimPlant:
    """The simulated rig behind ``softarm rig serve --sim`` (plant interface of ``RigServer``).

    Parameters
    ----------
    rig : str or Path or RigModel
        Truth rig: preset name (``nominal``, ``paper-rig``), TOML file (values over
        ``paper-rig``) or a :class:`~softarm.twin.plant.RigModel`.
    payload : Payload or None
        What hangs from the end plate (default none). It lives here, on the rig: a host cannot
        see or change it (label its runs to match, see ``docs/rig-howto.md``).
    seed : int
        Seeds the pressure-sensor noise and the initial swing of a loose payload, re-seeded at
        every :meth:`reset` so each session is reproducible (same stream layout as
        :func:`~softarm.twin.simulation.simulate` with the same seed).
    dt : float
        RK4 step of the plant [s]; the tick period should be a multiple of it (a remainder is
        carried over to the next tick, so time is never lost).
    p0 : float or (3,) float or None
        [Pa] pressure the arm rests under after :meth:`reset` (default the larger of the
        server's default safe pressure and ``rig.regulator.p_min``: what ``simulate`` starts
        from with the built-in controllers).
    payload_jitter : float
        [m] standard deviation of a loose payload's initial horizontal offset (as ``simulate``).
    encoder_jumps : sequence of (int, int, float)
        Faults to inject, as for :meth:`inject_encoder_jump` (useful with
        :func:`~softarm.rig.server.spawn_server`, where the plant lives in another process).

    Attributes
    ----------
    rig : RigModel
    payload : Payload
    x : ndarray, shape (18,)
        Plant state (q, qd, h, p, payload position, payload velocity), SI units.
    t : float
        [s] plant time since the last :meth:`reset`.
    fault : str or None
        Why the plant diverged (None while healthy).

    Raises
    ------
    ValueError
        If the rig's encoder is ideal (``pulses_per_rev = 0``: the protocol carries integer
        counts) or ``dt`` is not positive.
    """

    def __init__(self, rig: "str | Path | RigModel" = "paper-rig", payload: Payload | None = None,
                 seed: int = 0, dt: float = 1e-3, p0=None, payload_jitter: float = 0.005,
                 encoder_jumps=()):
        self.rig = load_rig(rig)
        self.payload = payload if payload is not None else Payload.none()
        if not isinstance(self.payload, Payload):
            raise TypeError(f"payload must be a softarm.model.payloads.Payload (got {type(payload).__name__})")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive step [s] (got {dt!r})")
        if self.rig.encoder.resolution <= 0:
            raise ValueError("the simulated rig needs a quantising encoder (encoder.pulses_per_rev > 0): "
                             "the rig protocol carries integer counts")
        self.seed = int(seed)
        self.dt = float(dt)
        self.payload_jitter = float(payload_jitter)
        if p0 is None:
            p0 = max(SAFE_PRESSURE_PA, self.rig.regulator.p_min)
        self.p0 = np.broadcast_to(np.asarray(p0, dtype=float), (N_ACTUATORS,)).copy()
        # packed model vectors for the kernels
        self._plant = Plant(self.rig.arm.vector, self.rig.regulator.vector,
                            self.rig.actuator.vector, self.payload.vector, self.rig.limits_vector)
        self._sens = self.rig.sensing.vector
        self._noise_std = float(self.rig.pressure_sensor.noise_std)
        self._ws = plant_workspace()
        self._sp = np.zeros(N_ACTUATORS)
        self._p_set = np.zeros(N_ACTUATORS)
        self._f_tip = np.zeros(3)
        self._x_good = np.zeros(NX)
        self._counts = np.zeros(N_ACTUATORS, dtype=np.int64)
        self._p_meas = np.zeros(N_ACTUATORS)
        self._jumps: list[tuple[int, int, float]] = []
        for j in encoder_jumps:
            self.inject_encoder_jump(*j)
        self.reset()
        self._warm_up()

    # -- plant interface ----------------------------------------------------------------------

    def reset(self) -> None:
        """Start a session from rest: equilibrium under ``p0``, empty dead-time line, re-seeded noise."""
        self.x = initial_state(self.rig, self.payload, self.p0)
        self._rng = np.random.default_rng(self.seed)
        # same draw order as simulate(): the payload's swing first, then the sensor noise
        if self.payload.mode == "loose" and self.payload.mass > 0 and self.payload_jitter > 0:
            self.x[12:14] += self._rng.normal(0.0, self.payload_jitter, 2)
        self._noise = np.empty((0, N_ACTUATORS))
        self._noise_i = 0
        self._valves = make_valves(self.rig.regulator, self.p0, self.dt)
        # the valves' repeatability error has its own stream, as in simulate()
        self._xi_rng = np.random.default_rng([self.seed, 1])
        self._xi = np.zeros(N_ACTUATORS)
        self._step = 0
        self._carry = 0.0
        self.fault: str | None = None

    def advance(self, dt_s: float, setpoints_pa) -> None:
        """Apply ``setpoints_pa`` (3,) [Pa] for ``dt_s`` seconds of plant time.

        Raises
        ------
        PlantFault
            If the plant diverged (now or earlier in this session); the state is left at the
            last step that passed the checks.
        """
        if self.fault is not None:
            raise PlantFault(self.fault)
        sp = self._sp
        sp[:] = setpoints_pa  # a copy: the server reuses its array
        total = self._carry + float(dt_s)
        n = int(math.floor(total / self.dt + 1e-9))
        self._carry = max(0.0, total - n * self.dt)
        if n <= 0:
            return
        if self.rig.regulator.repeatability > 0:
            self._xi[:] = self._xi_rng.standard_normal(N_ACTUATORS)
        status, done = apply(self._plant, self._valves, self.x, self._x_good, self._step, n,
                             self.dt, sp, self._xi, self._f_tip, self._p_set, self._ws)
        self._step += done
        if status != 0:
            self.x[:] = self._x_good
            self.fault = f"simulated rig diverged at t = {self.t:.3f} s: {STATUS[status]}"
            raise PlantFault(self.fault)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """Sensor readings now.

        Returns
        -------
        counts : ndarray of int64, shape (3,)
            String-encoder counts (quadrature x4), plus any injected jump due by now.
        pressure : ndarray of float, shape (3,)
            Regulator pressure readings [Pa]: true pressure + Gaussian noise, quantised.
        """
        if self._noise_i >= self._noise.shape[0]:
            self._noise = self._rng.normal(0.0, self._noise_std, (_NOISE_BLOCK, N_ACTUATORS))
            self._noise_i = 0
        sense(self._sens, self.x, self._noise[self._noise_i], self._counts, self._p_meas)
        self._noise_i += 1
        if self._jumps:
            t = self.t
            for i, c, at in self._jumps:
                if t >= at - 1e-12:
                    self._counts[i] += c
        return self._counts.copy(), self._p_meas.copy()

    # -- extras -------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """[s] plant time since the last :meth:`reset`."""
        return self._step * self.dt

    def inject_encoder_jump(self, actuator: int, counts: int, at_time_s: float) -> None:
        """From plant time ``at_time_s`` on, encoder ``actuator`` reads ``counts`` more.

        Simulates a slipped string or a counter glitch, for testing the host loop's
        ``encoder_jump`` safe stop. The schedule survives :meth:`reset`; ``at_time_s`` counts
        from the latest reset (a new HELLO), so it includes the host's set-up between
        connecting and its first tick (a few ms with :func:`softarm.rig.experiment.run_experiment`,
        which compiles before connecting).

        Parameters
        ----------
        actuator : int
            0, 1 or 2.
        counts : int
            Offset added to that encoder's reading [counts].
        at_time_s : float
            [s] plant time since reset at which the offset appears.
        """
        if int(actuator) != actuator or not 0 <= actuator < N_ACTUATORS:
            raise ValueError(f"actuator must be 0, 1 or 2 (got {actuator!r})")
        if int(counts) != counts:
            raise ValueError(f"counts must be an integer (got {counts!r})")
        if not (at_time_s >= 0 and math.isfinite(at_time_s)):
            raise ValueError(f"at_time_s must be a time >= 0 [s] (got {at_time_s!r})")
        self._jumps.append((int(actuator), int(counts), float(at_time_s)))

    def clear_injections(self) -> None:
        """Remove every injected fault."""
        self._jumps.clear()

    def describe(self) -> str:
        """One line: rig, payload, seed, step (printed by ``softarm rig serve``)."""
        p = self.payload
        pay = "no payload" if p.label == "F" else f"payload {p.label} ({p.mass:g} kg, {p.mode})"
        return (f"simulated rig '{self.rig.name}', {pay}, seed {self.seed}, RK4 step "
                f"{self.dt * 1e3:g} ms, dead time {self.rig.regulator.dead_time * 1e3:g} ms")

    def _warm_up(self) -> None:
        # compile (or load from the numba cache) now, so that the server's first tick is fast
        self.advance(self.dt, self.p0)
        self.read()
        self.reset()
