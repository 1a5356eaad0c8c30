"""The simulated rig ("truth" plant): arm + pneumatic chain + sensors + limits, and its presets.

A `RigModel` bundles everything that differs between the nominal model the controllers use and
the rig they run on: the rig's own `Arm` (per-actuator stiffness and damping, extra mass,
hysteresis), its `Regulator`, `Encoder`, `PressureSensor`, the host's `VelocityFilter`, a
`Camera` and the physical `Limits`. Presets ship as TOML files in ``softarm/presets/``
(``nominal``, ``paper-rig``); a user file needs only the values that differ from a base preset,
with the arm under the same flat keys that `Arm.to_toml` writes.

Plant state (one float64 vector of `NX`): q (3), qd (3), h (3) Bouc–Wen forces, p (3) actual
pressures, payload position (3) and velocity (3).
"""

from __future__ import annotations

import math
from collections import namedtuple
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np

from softarm._jit import hot
from .actuation import A_AREA, A_FC, A_FV, A_KB, A_KS, A_V0, A_VS, P_ATM, R_CRIT, R_EXH, R_FLOW, R_TAU, Actuator, Regulator
from softarm.model.dynamics import forward_dynamics, gravity_vector, hysteresis_rate_into, mass_gravity_into
from softarm.model.kinematics import point_jacobian_into, solve3
from softarm.model.parameters import (MAX_TOML_BYTES, P_AEFF, P_G, P_K, P_L0, Arm, Section, parse_toml,
                                      show)
from softarm.model.payloads import MODE_LOOSE, MODE_NONE, MODE_RIGID, Payload, loose_payload_force
from .sensing import Camera, Encoder, PressureSensor, Sensing, VelocityFilter

__all__ = ["Limits", "RigModel", "NX", "plant_rhs", "rk4_step", "PRESETS", "load_rig",
           "static_equilibrium"]

NX = 18
PRESETS = ("nominal", "paper-rig", "paper-rig-idealised")

jit = nb.njit(cache=True, error_model="numpy")


@dataclass(frozen=True)
class Limits(Section):
    """Physical range of the rig; leaving it stops a run as unstable.

    Parameters
    ----------
    elongation_min, elongation_max : float
        Range of each actuator's elongation l_i [m] (silicone strain limits, assumed).
    hysteresis_max : float
        ``|h_i|`` beyond which the Bouc–Wen state counts as runaway [N] (beyond any realisable
        actuator force, 0.5 MPa x A_eff = 130 N).
    """

    section = "limits"

    elongation_min: float = -0.05
    elongation_max: float = 0.15
    hysteresis_max: float = 150.0

    def __post_init__(self):
        if not self.elongation_min < 0 < self.elongation_max:
            raise ValueError("limits: need elongation_min < 0 < elongation_max [m] (got "
                             f"{self.elongation_min!r}, {self.elongation_max!r})")
        if not self.hysteresis_max > 0:
            raise ValueError(f"limits.hysteresis_max must be > 0 [N] (got {self.hysteresis_max!r})")


_SECTIONS = {
    "regulator": Regulator,
    "actuator": Actuator,
    "encoder": Encoder,
    "pressure_sensor": PressureSensor,
    "velocity_filter": VelocityFilter,
    "camera": Camera,
    "limits": Limits,
}


#: tables a rig file may leave out (their defaults are "as the model": the effect is off)
_OPTIONAL_SECTIONS = ("actuator",)


@dataclass(frozen=True)
class RigModel:
    """Everything the simulated rig is made of (see module docstring)."""

    arm: Arm = field(default_factory=Arm)
    regulator: Regulator = field(default_factory=Regulator)
    actuator: Actuator = field(default_factory=Actuator)
    encoder: Encoder = field(default_factory=Encoder)
    pressure_sensor: PressureSensor = field(default_factory=PressureSensor)
    velocity_filter: VelocityFilter = field(default_factory=VelocityFilter)
    camera: Camera = field(default_factory=Camera)
    limits: Limits = field(default_factory=Limits)
    name: str = "custom"

    def __post_init__(self):
        kb = self.actuator.bending_stiffness
        if kb < 0:
            # the elastic stiffness in elongation space, diag(K) + k_b (I - 1 1^T / 3), must
            # stay positive definite: else the arm's bending mode pushes itself over
            k = np.diag(np.asarray(self.arm.stiffness, dtype=float)) + kb * (
                np.eye(3) - np.full((3, 3), 1.0 / 3.0))
            lo = float(np.linalg.eigvalsh(k).min())
            if not lo > 0:
                raise ValueError(
                    f"impossible rig: actuator.bending_stiffness = {kb:g} N/m with stiffness "
                    f"{[round(v, 6) for v in self.arm.stiffness]} N/m makes the bending "
                    f"stiffness negative ({lo:.4g} N/m); keep it above -min(stiffness)")

    # --------------------------------------------------------------- presets and TOML
    @classmethod
    def preset(cls, name: str) -> "RigModel":
        """A preset shipped with softarm: ``nominal``, ``paper-rig`` (the digital twin, a fit to
        the paper's Table II) or ``paper-rig-idealised`` (the rig before the twin)."""
        if name not in PRESETS:
            raise ValueError(f"unknown rig preset {name!r}; presets: {', '.join(PRESETS)}"
                             f"{_multisection_hint(name)}")
        text = resources.files("softarm.presets").joinpath(f"{name}.toml").read_text()
        return cls._from_text(text, source=f"preset {name}", base=None, name=name)

    @classmethod
    def from_toml(cls, path: str | Path, base: "RigModel | str | None" = "paper-rig") -> "RigModel":
        """Read a rig file; values it does not give come from `base` (a preset or a RigModel).

        A file can name its own base preset with a top-level ``base = "paper-rig-idealised"``
        (e.g. to start from the rig without the twin's fitted effects); it overrides `base`.
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"rig file {path} does not exist")
        if isinstance(base, str):
            base = cls.preset(base)
        try:
            size = path.stat().st_size
            raw = path.read_bytes() if size <= MAX_TOML_BYTES else b""
        except OSError as exc:
            raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
        if size > MAX_TOML_BYTES:
            raise ValueError(f"{path}: {size} bytes is too large for a rig file "
                             f"(at most {MAX_TOML_BYTES})")
        return cls._from_text(raw, source=str(path), base=base, name=path.stem)

    @classmethod
    def _from_text(cls, text: "str | bytes", source: str, base: "RigModel | None", name: str):
        # size, UTF-8 (with the line), TOML syntax and nesting depth: short errors
        data = parse_toml(text, source)
        data.pop("softarm_version", None)
        # a file may name the preset it is written over (default: the caller's base)
        over = data.pop("base", None)
        if over is not None:
            if not (isinstance(over, str) and over in PRESETS):
                raise ValueError(f"{source}: base must be a preset name ({', '.join(PRESETS)}; "
                                 f"got {show(over)})")
            base = cls.preset(over)
        name = data.pop("name", name)
        if not (isinstance(name, str) and 0 < len(name) <= 100 and name.isprintable()
                and not set(name) & set('"\\')):
            raise ValueError(f"{source}: name must be a short string (1-100 printable "
                             f"characters, no quotes or backslashes; got {show(name)})")
        parts: dict[str, Any] = {}
        for key, kind in _SECTIONS.items():
            section = data.pop(key, None)
            if section is None and key in _OPTIONAL_SECTIONS:
                parts[key] = getattr(base, key) if base is not None else kind()
                continue
            if section is None:
                if base is None:
                    raise ValueError(f"{source}: missing [{key}] table")
                parts[key] = getattr(base, key)
                continue
            if not isinstance(section, dict):
                raise ValueError(f"{source}: {key} must be a table (got {show(section)})")
            start = getattr(base, key).to_dict() if base is not None else {}
            try:
                parts[key] = kind.from_dict({**start, **section}, source=f"{source} [{key}]")
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{source} [{key}]: {exc}") from None
        arm = Arm.from_dict(data, base=base.arm if base is not None else None, source=source)
        try:
            rig = cls(arm=arm, name=name, **parts)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from None
        # a rig without a rest position (no stiffness against gravity, forces beyond any
        # elongation) cannot start a run: say why here rather than deep inside a command
        p_rest = np.full(3, rig.regulator.p_min)
        try:
            static_equilibrium(rig.arm, p_rest, actuator=rig.actuator)
        except ValueError as exc:
            raise ValueError(f"{source}: impossible rig: {exc} under the regulators' minimum "
                             "pressure (check stiffness, mass, gravity and piston_area)") from None
        return rig

    def to_toml(self, path: str | Path | None = None) -> str:
        """Write the whole rig (flat arm keys + one table per component); return the text."""
        import tomli_w

        lines = [self.arm.to_toml().rstrip("\n"), f'name = "{self.name}"', ""]
        text = "\n".join(lines) + "\n" + tomli_w.dumps(
            {k: getattr(self, k).to_dict() for k in _SECTIONS})
        if path is not None:
            Path(path).write_text(text)
        return text

    def to_dict(self) -> dict:
        return {"name": self.name, "arm": self.arm.to_dict(),
                **{k: getattr(self, k).to_dict() for k in _SECTIONS}}

    def replace(self, **changes) -> "RigModel":
        return replace(self, **changes)

    def ideal(self) -> "RigModel":
        """Same arm with ideal actuation and sensing (no delay, lag, quantisation or noise)."""
        return replace(self, regulator=Regulator.ideal(),
                       encoder=Encoder(pulses_per_rev=0),
                       pressure_sensor=PressureSensor(noise_std=0.0, resolution=0.0),
                       velocity_filter=VelocityFilter(cutoff_hz=0.0), name=self.name + "-ideal")

    @property
    def sensing(self) -> Sensing:
        """The sensing description (encoders, pressure monitor, velocity filter, r): what the
        host side may know of this rig."""
        return Sensing(self.encoder, self.pressure_sensor, self.velocity_filter,
                       self.arm.actuator_radius)

    @property
    def limits_vector(self) -> np.ndarray:
        lim = self.limits
        return np.array([lim.elongation_min, lim.elongation_max, lim.hysteresis_max])


def load_rig(spec: "str | Path | RigModel") -> RigModel:
    """A preset name, a TOML file path (values over ``paper-rig``), or a RigModel."""
    if isinstance(spec, RigModel):
        return spec
    spec = str(spec)
    if spec in PRESETS:
        return RigModel.preset(spec)
    if spec.endswith(".toml") or Path(spec).exists():
        return RigModel.from_toml(spec)
    raise ValueError(f"--rig must be a preset ({', '.join(PRESETS)}) or a .toml file (got "
                     f"{spec!r}){_multisection_hint(spec)}")


def _multisection_hint(name) -> str:
    """The presets folder also holds the multi-section rigs, which RigModel cannot load: name
    the commands that take one."""
    if not (isinstance(name, str) and name.isprintable() and "/" not in name
            and resources.files("softarm.presets").joinpath(f"{name}.toml").is_file()):
        return ""
    return (f"; {name!r} is a multi-section rig: softarm track --rig {name}, or softarm study "
            "multisection")


# --------------------------------------------------------------------------- kernels
#: scratch of `plant_rhs` / `rk4_step`, one array per name (a namedtuple: names, not slots)
PlantWork = namedtuple("PlantWork", [
    "mq",     # (3, 3) mass matrix (+ rigid payload)
    "qtmp",   # (3,) perturbed q / gravity scratch
    "k1", "k2", "k3", "k4", "xs",   # (NX,) RK4 stages and stage state
    "tau",    # (3,) actuator forces
    "qdd",    # (3,) accelerations
    "f",      # (3,) loose payload string force
    "hd",     # (3,) Bouc-Wen rates
    "jc",     # (3, 3) attachment point Jacobian
    "pos",    # (3,) attachment point position
    "jp", "jm",   # (3, 3) Jacobians at q +- eps qd (rigid payload)
    "qdd0",   # (3,) accelerations without the rigid payload's inertia
    "tot",    # (3,) forces including the rigid payload's load
])


@jit
def plant_workspace():
    """Scratch for `plant_rhs` / `rk4_step` (a `PlantWork`; make one per loop, reuse it)."""
    return PlantWork(np.zeros((3, 3)), np.zeros(3), np.zeros(NX), np.zeros(NX), np.zeros(NX),
                     np.zeros(NX), np.zeros(NX), np.zeros(3), np.zeros(3), np.zeros(3),
                     np.zeros(3), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3)),
                     np.zeros((3, 3)), np.zeros(3), np.zeros(3))


@hot
def _rigid_payload_qdd(arm, pay, q, qd, tau, h, f_tip, qdd, ws):
    """qdd with a point mass fixed at the end-plate offset: (M + m Jc^T Jc) qdd = ...

    The velocity-product term Jcdot qd is taken by a central difference of J_c along qd, whose
    error (~1e-10 relative) is far below the model's.
    """
    pos, jc, jp, jm, qdd0, qtmp, mq = ws.pos, ws.jc, ws.jp, ws.jm, ws.qdd0, ws.qtmp, ws.mq
    m = pay[1]
    c = pay[2:5]
    point_jacobian_into(arm, q, c, pos, jc)
    nqd = math.sqrt(qd[0] ** 2 + qd[1] ** 2 + qd[2] ** 2)
    b0 = b1 = b2 = 0.0
    if nqd > 0.0:
        eps = 1e-6 / nqd
        for i in range(3):
            qtmp[i] = q[i] + eps * qd[i]
        point_jacobian_into(arm, qtmp, c, pos, jp)
        for i in range(3):
            qtmp[i] = q[i] - eps * qd[i]
        point_jacobian_into(arm, qtmp, c, pos, jm)
        k = 1.0 / (2.0 * eps)
        b0 = k * ((jp[0, 0] - jm[0, 0]) * qd[0] + (jp[0, 1] - jm[0, 1]) * qd[1]
                  + (jp[0, 2] - jm[0, 2]) * qd[2])
        b1 = k * ((jp[1, 0] - jm[1, 0]) * qd[0] + (jp[1, 1] - jm[1, 1]) * qd[1]
                  + (jp[1, 2] - jm[1, 2]) * qd[2])
        b2 = k * ((jp[2, 0] - jm[2, 0]) * qd[0] + (jp[2, 1] - jm[2, 1]) * qd[1]
                  + (jp[2, 2] - jm[2, 2]) * qd[2])
    g0, g1, g2 = m * (arm[P_G] - b0), m * (arm[P_G + 1] - b1), m * (arm[P_G + 2] - b2)
    tot = ws.tot
    for i in range(3):
        tot[i] = tau[i] + jc[0, i] * g0 + jc[1, i] * g1 + jc[2, i] * g2
    forward_dynamics(arm, q, qd, tot, h, f_tip, qdd0)
    # (M + m Jc^T Jc) qdd = M qdd0
    mass_gravity_into(arm, q, mq, qtmp)
    r0 = mq[0, 0] * qdd0[0] + mq[0, 1] * qdd0[1] + mq[0, 2] * qdd0[2]
    r1 = mq[1, 0] * qdd0[0] + mq[1, 1] * qdd0[1] + mq[1, 2] * qdd0[2]
    r2 = mq[2, 0] * qdd0[0] + mq[2, 1] * qdd0[1] + mq[2, 2] * qdd0[2]
    for i in range(3):
        for j in range(3):
            mq[i, j] += m * (jc[0, i] * jc[0, j] + jc[1, i] * jc[1, j] + jc[2, i] * jc[2, j])
    qdd[0], qdd[1], qdd[2] = solve3(mq, r0, r1, r2)


@hot
def plant_rhs(arm, reg, act, pay, x, p_set, f_tip, dx, ws):
    """Time derivative dx (NX,) of the plant state x (NX,).

    arm, reg, act, pay are the `Arm`, `Regulator`, `Actuator` and `Payload` vectors; p_set (3,)
    [Pa] is the (delayed) pressure the regulators act on, f_tip (3,) [N] an external force at
    the tip in the base frame; ws a `PlantWork`.
    """
    q = x[0:3]
    qd = x[3:6]
    h = x[6:9]
    p = x[9:12]
    tau, qdd, f, hd, jc, pos = ws.tau, ws.qdd, ws.f, ws.hd, ws.jc, ws.pos
    area = arm[P_AEFF]
    for i in range(3):
        tau[i] = area * act[A_AREA + i] * p[i]
    fc, fv = act[A_FC], act[A_FV]
    if fc > 0.0 or fv > 0.0:
        # actuator friction (sleeves, string guides): smoothed Coulomb + viscous
        for i in range(3):
            tau[i] -= fc * math.tanh(qd[i] / act[A_VS]) + fv * qd[i]
    ks = act[A_KS]
    if ks != 0.0:
        # strain stiffening: the elastic force beyond the model's linear K_i l_i
        for i in range(3):
            tau[i] -= arm[P_K + i] * ks * q[i] * abs(q[i])
    kb = act[A_KB]
    if kb != 0.0:
        # bending-only coupling of the actuators (sleeve, plates): resists l_i - mean(l)
        qm = (q[0] + q[1] + q[2]) / 3.0
        for i in range(3):
            tau[i] -= kb * (q[i] - qm)
    mode = int(pay[0])
    for i in range(12, NX):
        dx[i] = 0.0
    if mode == MODE_LOOSE:
        loose_payload_force(arm, pay, q, qd, x[12:15], x[15:18], pos, f, jc)
        for i in range(3):
            tau[i] += jc[0, i] * f[0] + jc[1, i] * f[1] + jc[2, i] * f[2]
        m = pay[1]
        for i in range(3):
            dx[12 + i] = x[15 + i]
            dx[15 + i] = arm[P_G + i] - f[i] / m
        forward_dynamics(arm, q, qd, tau, h, f_tip, qdd)
    elif mode == MODE_RIGID:
        _rigid_payload_qdd(arm, pay, q, qd, tau, h, f_tip, qdd, ws)
    else:
        forward_dynamics(arm, q, qd, tau, h, f_tip, qdd)
    hysteresis_rate_into(arm, qd, h, hd)
    tp = reg[R_TAU]
    qmax = reg[R_FLOW]
    cex = reg[R_EXH]
    for i in range(3):
        dx[i] = qd[i]
        dx[3 + i] = qdd[i]
        dx[6 + i] = hd[i]
        if tp <= 0.0:
            dx[9 + i] = 0.0
        elif qmax > 0.0 or cex > 0.0:
            dx[9 + i] = _pressure_rate(arm, act, i, qmax, cex, reg[R_CRIT], tp, q[i], qd[i],
                                       p[i], p_set[i])
        else:
            dx[9 + i] = (p_set[i] - p[i]) / tp


@hot
def _pressure_rate(arm, act, i, qmax, cex, b, tp, l, ld, p, ps):
    """dp/dt [Pa/s] of chamber i with the valve's flow limits and the chamber's volume change.

    Isothermal filling: V dP/dt = P_atm Q - P A_i dl/dt with V = V_dead + A_i (L0 + l). The
    valve's flow Q = V (p_set - p) / (P_atm tau_p), i.e. the pure lag while the volume is
    constant, is limited smoothly (s tanh(Q/s)) to +qmax [m^3/s ANR] filling and, venting, to
    the smaller of qmax and the exhaust orifice's ISO 6358 flow C P1 psi(P_atm/P1) (cex = C
    [m^3/(s Pa) ANR], b the critical ratio). The limit switches at Q = 0, where both branches
    equal Q to first order, so the rate stays continuous with a continuous slope. qmax = 0 is
    no fill limit; cex = 0 no exhaust limit beyond qmax.
    """
    a = arm[P_AEFF] * act[A_AREA + i]
    v = act[A_V0] + a * (arm[P_L0] + l)
    w = v * (ps - p) / tp
    s = P_ATM * qmax if qmax > 0.0 else math.inf
    if w < 0.0 and cex > 0.0:
        p1 = p + P_ATM
        r = P_ATM / p1
        if r >= 1.0:
            psi = 0.0
        elif r <= b:
            psi = 1.0
        else:
            z = (r - b) / (1.0 - b)
            psi = math.sqrt(1.0 - z * z)
        s = min(s, P_ATM * cex * p1 * psi)
    if s <= 0.0:
        w = 0.0
    elif s < math.inf:
        w = s * math.tanh(w / s)
    return (w - (p + P_ATM) * a * ld) / v


@hot
def rk4_step(arm, reg, act, pay, x, p_set, f_tip, dt, ws):
    """Advance x (NX,) in place by one classical Runge–Kutta step of dt [s]."""
    k1, k2, k3, k4, xs = ws.k1, ws.k2, ws.k3, ws.k4, ws.xs
    if reg[R_TAU] <= 0.0:
        # ideal regulator: the pressure is the setpoint, no state
        for i in range(3):
            x[9 + i] = p_set[i]
    plant_rhs(arm, reg, act, pay, x, p_set, f_tip, k1, ws)
    for i in range(NX):
        xs[i] = x[i] + 0.5 * dt * k1[i]
    plant_rhs(arm, reg, act, pay, xs, p_set, f_tip, k2, ws)
    for i in range(NX):
        xs[i] = x[i] + 0.5 * dt * k2[i]
    plant_rhs(arm, reg, act, pay, xs, p_set, f_tip, k3, ws)
    for i in range(NX):
        xs[i] = x[i] + dt * k3[i]
    plant_rhs(arm, reg, act, pay, xs, p_set, f_tip, k4, ws)
    for i in range(NX):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


def static_equilibrium(arm: Arm, pressures, payload: Payload | None = None,
                       q0=None, actuator: Actuator | None = None) -> np.ndarray:
    """Elongations q (3,) [m] at rest under constant pressures (3,) [Pa] (and a payload).

    Solves ``K q (1 + kappa |q|) + k_b (q - mean q) + G(q) = A_eff a_i p + J_c^T m_p g`` with
    the area ratios a_i, strain stiffening kappa and bending stiffness k_b of `actuator`
    (default the model's: a_i = 1, kappa = 0, k_b = 0)
    and the hysteresis at zero, by Newton's method with a finite-difference Jacobian, in compiled code
    (:func:`equilibrium`, which identification's model shares).

    Raises
    ------
    ValueError
        If it does not converge (no equilibrium within the arm's length), naming the pressures.
    """
    p = np.ascontiguousarray(np.asarray(pressures, dtype=float) * np.ones(3))
    q = np.zeros(3) if q0 is None else np.array(q0, dtype=float)
    act = (actuator if actuator is not None else Actuator()).vector
    pay = (payload if payload is not None else Payload.none()).vector
    if not np.all(np.isfinite(p)) or not equilibrium(arm.vector, act, pay, p, q):
        raise ValueError(f"no static equilibrium found for pressures {p.tolist()} Pa "
                         f"(stiffness {list(arm.stiffness)} N/m, mass {arm.mass} kg, "
                         f"piston_area {arm.piston_area} m^2)")
    return q


@jit
def _static_residual(arm, act, pay, p, q, out, pos, jc):
    """out (3,) = K q (1 + kappa |q|) + k_b (q - mean q) + G(q) - A_eff a_i p_i - J_c^T m_p g
    (the payload hanging still; kappa = the actuators' strain stiffening, 0 = linear; k_b the
    bending-only stiffness, 0 = off)."""
    gq = gravity_vector(arm, q)
    qm = (q[0] + q[1] + q[2]) / 3.0
    for i in range(3):
        out[i] = (arm[P_K + i] * q[i] * (1.0 + act[A_KS] * abs(q[i])) + gq[i]
                  + act[A_KB] * (q[i] - qm) - arm[P_AEFF] * act[A_AREA + i] * p[i])
    if int(pay[0]) != MODE_NONE and pay[1] > 0.0:
        point_jacobian_into(arm, q, pay[2:5], pos, jc)
        m = pay[1]
        for i in range(3):
            out[i] -= m * (jc[0, i] * arm[P_G] + jc[1, i] * arm[P_G + 1] + jc[2, i] * arm[P_G + 2])


@jit
def equilibrium(arm, act, pay, p, q):
    """Static equilibrium of the plant under pressures p (3,) [Pa] by Newton's method.

    q (3,) holds the start and receives the solution (residual < 1e-10 N); the Jacobian is a
    forward difference of step 1e-7 m. Returns False if it did not converge within 50
    iterations or left ``|q| < L0``.
    """
    r = np.empty(3)
    rp = np.empty(3)
    qp = np.empty(3)
    jac = np.empty((3, 3))
    pos = np.empty(3)
    jc = np.empty((3, 3))
    for _ in range(50):
        _static_residual(arm, act, pay, p, q, r, pos, jc)
        if max(abs(r[0]), abs(r[1]), abs(r[2])) < 1e-10:
            return True
        for j in range(3):
            for i in range(3):
                qp[i] = q[i]
            qp[j] += 1e-7
            _static_residual(arm, act, pay, p, qp, rp, pos, jc)
            for i in range(3):
                jac[i, j] = (rp[i] - r[i]) / 1e-7
        d0, d1, d2 = solve3(jac, r[0], r[1], r[2])
        q[0] -= d0
        q[1] -= d1
        q[2] -= d2
        for i in range(3):
            if not math.isfinite(q[i]) or abs(q[i]) > arm[P_L0]:
                return False
    return False


def initial_state(rig: RigModel, payload: Payload, p0) -> np.ndarray:
    """Plant state (NX,) at rest under constant pressures p0 (3,) [Pa], payload hanging."""
    x = np.zeros(NX)
    q = static_equilibrium(rig.arm, p0, payload, actuator=rig.actuator)
    x[0:3] = q
    x[9:12] = p0
    if payload.mode == "loose" and payload.mass > 0:
        x[12:15] = payload.hanging_position(rig.arm, q)
    return x


def rest_state(rig: RigModel, payload: Payload, q0) -> tuple[np.ndarray, np.ndarray]:
    """Plant state (NX,) at rest at elongations q0 (3,) and the pressures (3,) [Pa] holding it.

    The pressures balance ``K q0 (1 + kappa |q0|) + k_b (q0 - mean q0) + G(q0) - J_c^T m_p g``
    (payload hanging still, kappa the actuators' strain stiffening, k_b their bending-only
    stiffness); they are not
    clipped, so a pose the regulators cannot hold is visible in the returned pressures.
    """
    arm = rig.arm
    q0 = np.ascontiguousarray(q0, dtype=float)
    f = (np.asarray(arm.stiffness) * q0 * (1.0 + rig.actuator.strain_stiffening * np.abs(q0))
         + rig.actuator.bending_stiffness * (q0 - q0.mean()) + arm.gravity_vector(q0))
    if payload.mode != "none" and payload.mass > 0:
        pos, jc = np.empty(3), np.empty((3, 3))
        point_jacobian_into(arm.vector, q0, np.asarray(payload.offset, dtype=float), pos, jc)
        f = f - jc.T @ (payload.mass * np.asarray(arm.gravity))
    p0 = f / (arm.piston_area * np.asarray(rig.actuator.area_ratio))
    x = np.zeros(NX)
    x[0:3] = q0
    x[9:12] = p0
    if payload.mode == "loose" and payload.mass > 0:
        x[12:15] = payload.hanging_position(arm, q0)
    return x, p0


__all__ += ["initial_state", "plant_workspace", "rest_state", "equilibrium", "PlantWork"]
