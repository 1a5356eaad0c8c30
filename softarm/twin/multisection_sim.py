"""The simulated N-section rig and its closed loop (PDFL or AP), compiled.

Rig files
---------
An N-section rig file has one ``[[section]]`` table per section, base section first, each
with the flat keys of `Arm` (those it leaves out are the paper section's, `Arm.paper`), and
the rig tables the N-section plant models::

    name = "two-section"
    [[section]]
    length0 = 0.15
    stiffness = [540.0, 525.0, 552.0]
    [[section]]
    length0 = 0.12
    mass = 0.8
    [regulator]          # one regulator per actuator, all alike (keys of `Regulator`)
    time_constant = 0.03
    dead_time = 0.005
    [encoder]            # one string encoder per actuator (keys of `sensing.Encoder`)
    pulses_per_rev = 600
    [pressure_sensor]    # one pressure monitor per regulator (keys of `sensing.PressureSensor`)
    noise_std = 500.0
    [velocity_filter]    # the host's velocity estimate (keys of `sensing.VelocityFilter`)
    cutoff_hz = 40.0
    [limits]             # keys of `plant.Limits`, for every actuator
    elongation_max = 0.12

Every error names the file, the section (``[[section]] 2``) or table, and the key.

The plant
---------
State x = (q, qd, h, p) (3N each: elongations [m], rates [m/s], Bouc–Wen forces [N],
pressures [Pa]) and, with a loose payload, its position and velocity (3 + 3): 12N + 6.

- actuator forces tau = A_eff,j p (each section's piston area);
- regulators: the command is quantised and clamped as on the one-section rig
  (`actuation.regulator_setpoint`), delayed by ``dead_time`` (rounded to control periods) and
  followed by the first-order lag ``dp/dt = (p_set - p) / time_constant`` per actuator; the
  one-section rig's valve static errors (gain, offset, linearity, hysteresis, repeatability),
  flow limit and exhaust are not modelled here, and a rig file that sets them is refused;
- the N-section forward dynamics (`multisection_dynamics.forward_dynamics`, exact) with the
  Bouc–Wen rates of every section;
- a loose payload hangs from the point at ``offset`` on the last section's end plate (the
  string law of `payloads.loose_payload_force`); its force enters as J_c^T f, J_c (3, 3N)
  the point's Jacobian (`point_state`); rigid payloads are not supported;
- classical RK4 with ``substeps`` steps per control period.

The controller reads the string encoders (`sensing.encoder_counts` and
`sensing.encoder_elongations` per section, with that section's actuator radius in the
linear-ratio compensation) and the host's velocity estimate from them (the low-pass of
`sensing.velocity_update`); ``pulses_per_rev = 0`` and ``cutoff_hz = 0`` make them ideal.
Every regulator has a pressure monitor, read every tick as on the one-section rig
(`sensing.pressure_reading`: Gaussian noise of ``noise_std``, then quantisation to
``resolution``), the noise drawn from ``seed`` as `simulation.simulate` draws it; the
readings are logged (``MultiSectionRun.p_measured``), the controllers do not read them, so
the noise leaves the run itself unchanged. The camera is not simulated for N sections. The
loop (`closed_loop`) is one compiled function, allocation-free (`softarm._jit.hot`
throughout).
"""

from __future__ import annotations

import math
import time
from collections import namedtuple
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from softarm._jit import hot
from .actuation import R_TAU, Regulator, force_to_pressure, regulator_setpoint
from softarm.control._kernels import controller_step_n, ctrl_workspace_n
from softarm.control.multisection import _MultiSectionController
from softarm.model.indices import P_AEFF, P_G
from softarm.model.kinematics import point_jacobian_into, shape_scalars, z_of_q
from softarm.model.multisection import MultiSectionArm
from softarm.model.multisection_dynamics import forward_dynamics, hysteresis_rate_into, workspace
from softarm.model.parameters import Arm, parse_toml, read_toml, show
from softarm.model.payloads import MODE_LOOSE, MODE_NONE, Payload
from .plant import Limits
from .sensing import (Encoder, PressureSensor, VelocityFilter, encoder_counts,
                      encoder_elongations, pressure_reading, velocity_gain)
from .tick import Ref

__all__ = ["MultiSectionRig", "MULTISECTION_PRESETS", "load_multisection_rig", "point_state",
           "chain_poses",
           "plant_rhs_n", "rk4_step_n", "closed_loop", "simulate_multisection",
           "MultiSectionRun", "rest_state", "bench_figures", "BENCH_UNITS"]

#: N-section rig presets shipped in softarm/presets/
MULTISECTION_PRESETS = ("two-section", "two-section-nominal")
_TABLES = {"regulator": Regulator, "encoder": Encoder, "pressure_sensor": PressureSensor,
           "velocity_filter": VelocityFilter, "limits": Limits}


@dataclass(frozen=True)
class MultiSectionRig:
    """An N-section simulated rig: the sections (the truth), the regulators and the limits.

    Parameters
    ----------
    arm : MultiSectionArm
        The rig's sections (its truth, not the controllers' nominal model).
    regulator : Regulator
        One per actuator, all alike (lag, dead time, quantisation, range; module docstring).
    encoder : Encoder
        One string encoder per actuator, all alike (each section's own actuator radius in
        the linear-ratio compensation).
    pressure_sensor : PressureSensor
        One pressure monitor per regulator, all alike (read every tick, logged; the
        controllers do not use it).
    velocity_filter : VelocityFilter
        The host's velocity estimate from the encoder readings (0 Hz: the true velocity).
    limits : Limits
        Range of every actuator's elongation and of the Bouc–Wen states.
    name : str
    """

    arm: MultiSectionArm = field(default_factory=lambda: MultiSectionArm((Arm(), Arm())))
    regulator: Regulator = field(default_factory=Regulator)
    encoder: Encoder = field(default_factory=Encoder)
    pressure_sensor: PressureSensor = field(default_factory=PressureSensor)
    velocity_filter: VelocityFilter = field(default_factory=VelocityFilter)
    limits: Limits = field(default_factory=Limits)
    name: str = "custom"

    def __post_init__(self):
        if not isinstance(self.arm, MultiSectionArm):
            raise TypeError(f"arm must be a MultiSectionArm (got {type(self.arm).__name__})")
        reg = self.regulator
        if reg.has_static_errors or reg.flow_max > 0 or reg.exhaust_conductance > 0:
            raise ValueError(
                "the N-section rig models the regulators' quantisation, range, dead time and "
                "lag only: set regulator gain_error, offset, linearity, hysteresis, "
                "repeatability, flow_max and exhaust_conductance to 0")

    @property
    def n_sections(self) -> int:
        return self.arm.n_sections

    @property
    def limits_vector(self) -> np.ndarray:
        """(elongation_min, elongation_max, hysteresis_max) for the compiled loop."""
        lim = self.limits
        return np.array([lim.elongation_min, lim.elongation_max, lim.hysteresis_max])

    @classmethod
    def preset(cls, name: str) -> "MultiSectionRig":
        """A shipped N-section preset (`MULTISECTION_PRESETS`)."""
        if name not in MULTISECTION_PRESETS:
            raise ValueError(f"unknown N-section rig preset {name!r}; presets: "
                             f"{', '.join(MULTISECTION_PRESETS)}")
        text = resources.files("softarm.presets").joinpath(f"{name}.toml").read_text()
        return cls.from_text(text, source=f"preset {name}", name=name)

    @classmethod
    def from_toml(cls, path) -> "MultiSectionRig":
        """Read an N-section rig file (module docstring)."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"rig file {path} does not exist")
        return cls._from_data(read_toml(path), source=str(path), name=path.stem)

    @classmethod
    def from_text(cls, text, source: str = "rig", name: str = "custom") -> "MultiSectionRig":
        """Parse rig TOML text (bytes or str); `source` names it in errors."""
        return cls._from_data(parse_toml(text, source), source=source, name=name)

    @classmethod
    def _from_data(cls, data: dict, source: str, name: str) -> "MultiSectionRig":
        data.pop("softarm_version", None)
        name = data.pop("name", name)
        if not (isinstance(name, str) and 0 < len(name) <= 100 and name.isprintable()):
            raise ValueError(f"{source}: name must be a short string (1-100 printable "
                             f"characters; got {show(name)})")
        secs = data.pop("section", None)
        if secs is None:
            raise ValueError(f"{source}: an N-section rig needs [[section]] tables (one per "
                             "section, base first, each with the keys of an arm)")
        if not (isinstance(secs, list) and secs and all(isinstance(s, dict) for s in secs)):
            raise ValueError(f"{source}: section must be an array of tables, [[section]] "
                             f"(got {show(secs)})")
        base = Arm.paper()
        arms = []
        for j, sec in enumerate(secs):
            arms.append(Arm.from_dict(sec, base=base, source=f"{source} [[section]] {j + 1}"))
        parts = {}
        for key, kind in _TABLES.items():
            table = data.pop(key, None)
            if table is None:
                parts[key] = kind()
                continue
            try:
                parts[key] = kind.from_dict(table, source=f"{source} [{key}]")
            except (TypeError, ValueError) as exc:
                msg = str(exc)
                raise ValueError(msg if msg.startswith(source) else
                                 f"{source} [{key}]: {msg}") from None
        if data:
            keys = sorted(show(k) for k in data)
            arm_keys = [k for k in data if k in Arm.field_names()]
            hint = (" (arm keys go inside each [[section]] table)" if arm_keys else
                    f"; an N-section rig file has name, [[section]] tables and "
                    f"{', '.join(f'[{k}]' for k in _TABLES)}")
            raise ValueError(f"{source}: unknown key(s) or table(s) {', '.join(keys)}{hint}")
        try:
            return cls(arm=MultiSectionArm(tuple(arms)), name=name, **parts)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from None

    def to_toml(self, path=None) -> str:
        """The rig as an N-section rig file (round-trips through `from_toml`)."""
        import tomli_w
        doc = {"name": self.name, "section": [s.to_dict() for s in self.arm.sections],
               **{k: getattr(self, k).to_dict() for k in _TABLES}}
        text = tomli_w.dumps(doc)
        if path is not None:
            Path(path).write_text(text)
        return text

    def to_dict(self) -> dict:
        return {"name": self.name, "sections": [s.to_dict() for s in self.arm.sections],
                **{k: getattr(self, k).to_dict() for k in _TABLES}}


def load_multisection_rig(spec) -> MultiSectionRig:
    """A preset name (`MULTISECTION_PRESETS`), an N-section rig file, or a MultiSectionRig."""
    if isinstance(spec, MultiSectionRig):
        return spec
    spec = str(spec)
    if spec in MULTISECTION_PRESETS:
        return MultiSectionRig.preset(spec)
    if spec.endswith(".toml") or Path(spec).exists():
        return MultiSectionRig.from_toml(spec)
    raise ValueError(f"rig must be an N-section preset ({', '.join(MULTISECTION_PRESETS)}) or "
                     f"a .toml file (got {spec!r})")


# --------------------------------------------------------------------------- kernels
#: scratch of the plant kernels (make one per loop with `plant_workspace_n`, reuse it)
MSPlantWork = namedtuple("MSPlantWork", [
    "mw", "mz",          # N-section dynamics scratch (N, NWORK), (3N, 3N)
    "tau", "qdd", "hd",  # (3N,)
    "z", "zero3",        # (3,) one section's (u, v, s); zeros (no tip force)
    "jc",                # (3, 3N) Jacobian of the attachment point
    "pos", "vel",        # (3,) attachment point position and velocity
    "rb", "pb",          # (N, 9), (N + 1, 3): base rotations (row-major) and positions;
                         # pb[N] is the last end plate's position, rb_end its rotation
    "rend",              # (9,) rotation of the last end plate
    "cj", "pj", "jq",    # (3,), (3,), (3, 3) one section's point, position, Jacobian
    "k1", "k2", "k3", "k4", "xs",   # (NX,) RK4 stages and stage state
])


def plant_workspace_n(n: int) -> MSPlantWork:
    """Scratch for `plant_rhs_n` / `rk4_step_n` / `point_state` of an n-section plant."""
    m = 3 * n
    nx = 4 * m + 6
    mw, mz = workspace(n)
    return MSPlantWork(mw, mz, np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(3), np.zeros(3),
                       np.zeros((3, m)), np.zeros(3), np.zeros(3), np.zeros((n, 9)),
                       np.zeros((n + 1, 3)), np.zeros(9), np.zeros(3), np.zeros(3),
                       np.zeros((3, 3)), np.zeros(nx), np.zeros(nx), np.zeros(nx),
                       np.zeros(nx), np.zeros(nx))


@hot
def chain_poses(P, q, ws):
    """Base pose of every section (ws.rb (N, 9) row-major rotations, ws.pb (N + 1, 3)
    positions; pb[N] is the tip) and the last end plate's rotation ws.rend (9,)."""
    n = P.shape[0]
    rb, pb, z = ws.rb, ws.pb, ws.z
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    t0, t1, t2 = 0.0, 0.0, 0.0
    for j in range(n):
        rb[j, 0], rb[j, 1], rb[j, 2] = r00, r01, r02
        rb[j, 3], rb[j, 4], rb[j, 5] = r10, r11, r12
        rb[j, 6], rb[j, 7], rb[j, 8] = r20, r21, r22
        pb[j, 0], pb[j, 1], pb[j, 2] = t0, t1, t2
        z_of_q(P[j], q[3 * j:3 * j + 3], z)
        u, v, s = z[0], z[1], z[2]
        x = u * u + v * v
        f1, f2 = shape_scalars(x)[0:2]
        a00, a01, a02 = 1.0 - f1 * u * u, -f1 * u * v, f2 * u
        a10, a11, a12 = -f1 * u * v, 1.0 - f1 * v * v, f2 * v
        a20, a21, a22 = -f2 * u, -f2 * v, 1.0 - f1 * x
        e0, e1, e2 = s * f1 * u, s * f1 * v, s * f2
        t0 += r00 * e0 + r01 * e1 + r02 * e2
        t1 += r10 * e0 + r11 * e1 + r12 * e2
        t2 += r20 * e0 + r21 * e1 + r22 * e2
        r00, r01, r02 = (r00 * a00 + r01 * a10 + r02 * a20, r00 * a01 + r01 * a11 + r02 * a21,
                         r00 * a02 + r01 * a12 + r02 * a22)
        r10, r11, r12 = (r10 * a00 + r11 * a10 + r12 * a20, r10 * a01 + r11 * a11 + r12 * a21,
                         r10 * a02 + r11 * a12 + r12 * a22)
        r20, r21, r22 = (r20 * a00 + r21 * a10 + r22 * a20, r20 * a01 + r21 * a11 + r22 * a21,
                         r20 * a02 + r21 * a12 + r22 * a22)
    pb[n, 0], pb[n, 1], pb[n, 2] = t0, t1, t2
    re = ws.rend
    re[0], re[1], re[2], re[3], re[4], re[5] = r00, r01, r02, r10, r11, r12
    re[6], re[7], re[8] = r20, r21, r22


@hot
def point_state(P, q, qd, c, ws):
    """Position ws.pos (3,) [m], velocity ws.vel (3,) [m/s] and Jacobian ws.jc (3, 3N) of the
    point at offset c (3,) [m] on the last section's end plate (c in that plate's frame).

    The chain of section transforms (base j = end plate j - 1), then column block j of J_c is
    R_<j times the one-section point Jacobian of section j at the point expressed in section
    j's end frame (`kinematics.point_jacobian_into`), as `MultiSectionArm.jacobian` does.
    """
    n = P.shape[0]
    rb, pb, cj, pj, jq, jc = ws.rb, ws.pb, ws.cj, ws.pj, ws.jq, ws.jc
    chain_poses(P, q, ws)
    re = ws.rend
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (re[0], re[1], re[2], re[3], re[4], re[5],
                                                   re[6], re[7], re[8])
    t0, t1, t2 = pb[n, 0], pb[n, 1], pb[n, 2]
    # the point in the base frame
    w0 = t0 + r00 * c[0] + r01 * c[1] + r02 * c[2]
    w1 = t1 + r10 * c[0] + r11 * c[1] + r12 * c[2]
    w2 = t2 + r20 * c[0] + r21 * c[1] + r22 * c[2]
    ws.pos[0], ws.pos[1], ws.pos[2] = w0, w1, w2
    for j in range(n):
        # end frame of section j = base of j + 1 (or the last plate): R_e^T (w - p_e)
        if j + 1 < n:
            e00, e01, e02 = rb[j + 1, 0], rb[j + 1, 1], rb[j + 1, 2]
            e10, e11, e12 = rb[j + 1, 3], rb[j + 1, 4], rb[j + 1, 5]
            e20, e21, e22 = rb[j + 1, 6], rb[j + 1, 7], rb[j + 1, 8]
        else:
            e00, e01, e02, e10, e11, e12, e20, e21, e22 = (r00, r01, r02, r10, r11, r12, r20,
                                                           r21, r22)
        d0, d1, d2 = w0 - pb[j + 1, 0], w1 - pb[j + 1, 1], w2 - pb[j + 1, 2]
        cj[0] = e00 * d0 + e10 * d1 + e20 * d2
        cj[1] = e01 * d0 + e11 * d1 + e21 * d2
        cj[2] = e02 * d0 + e12 * d1 + e22 * d2
        point_jacobian_into(P[j], q[3 * j:3 * j + 3], cj, pj, jq)
        for k in range(3):
            for i in range(3):
                jc[i, 3 * j + k] = (rb[j, 3 * i] * jq[0, k] + rb[j, 3 * i + 1] * jq[1, k]
                                    + rb[j, 3 * i + 2] * jq[2, k])
    m = 3 * n
    for i in range(3):
        acc = 0.0
        for k in range(m):
            acc += jc[i, k] * qd[k]
        ws.vel[i] = acc


@hot
def plant_rhs_n(P, reg, pay, x, p_set, dx, ws):
    """Time derivative dx of the N-section plant state x (module docstring).

    P: the rig's sections (N, N_PARAMS); reg the `Regulator` vector; pay the `Payload`
    vector (none or loose); p_set (3N,) [Pa] the (delayed) setpoints; ws from
    `plant_workspace_n`.
    """
    n = P.shape[0]
    m = 3 * n
    q = x[0:m]
    qd = x[m:2 * m]
    h = x[2 * m:3 * m]
    p = x[3 * m:4 * m]
    tau, qdd, hd, jc = ws.tau, ws.qdd, ws.hd, ws.jc
    for j in range(n):
        area = P[j, P_AEFF]
        for i in range(3):
            tau[3 * j + i] = area * p[3 * j + i]
    o = 4 * m
    for i in range(6):
        dx[o + i] = 0.0
    if int(pay[0]) == MODE_LOOSE:
        point_state(P, q, qd, pay[2:5], ws)
        length, k, d = pay[5], pay[6], pay[7]
        pos, vel = ws.pos, ws.vel
        dx0, dx1, dx2 = x[o] - pos[0], x[o + 1] - pos[1], x[o + 2] - pos[2]
        dist = math.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)
        tension = 0.0
        if dist > length and dist != 0.0:
            rate = (dx0 * (x[o + 3] - vel[0]) + dx1 * (x[o + 4] - vel[1])
                    + dx2 * (x[o + 5] - vel[2])) / dist
            tension = max(k * (dist - length) + d * rate, 0.0)
        if tension > 0.0:
            f0, f1, f2 = tension * dx0 / dist, tension * dx1 / dist, tension * dx2 / dist
        else:
            f0, f1, f2 = 0.0, 0.0, 0.0
        for i in range(m):
            tau[i] += jc[0, i] * f0 + jc[1, i] * f1 + jc[2, i] * f2
        mp = pay[1]
        dx[o], dx[o + 1], dx[o + 2] = x[o + 3], x[o + 4], x[o + 5]
        dx[o + 3] = P[0, P_G] - f0 / mp
        dx[o + 4] = P[0, P_G + 1] - f1 / mp
        dx[o + 5] = P[0, P_G + 2] - f2 / mp
    forward_dynamics(P, q, qd, tau, h, ws.zero3, qdd, ws.mw, ws.mz)
    hysteresis_rate_into(P, qd, h, hd)
    tp = reg[R_TAU]
    for i in range(m):
        dx[i] = qd[i]
        dx[m + i] = qdd[i]
        dx[2 * m + i] = hd[i]
        dx[3 * m + i] = 0.0 if tp <= 0.0 else (p_set[i] - p[i]) / tp


@hot
def rk4_step_n(P, reg, pay, x, p_set, dt, ws):
    """Advance x in place by one classical Runge–Kutta step of dt [s]."""
    k1, k2, k3, k4, xs = ws.k1, ws.k2, ws.k3, ws.k4, ws.xs
    m = 3 * P.shape[0]
    nx = x.shape[0]
    if reg[R_TAU] <= 0.0:
        for i in range(m):             # ideal regulator: the pressure is the setpoint
            x[3 * m + i] = p_set[i]
    plant_rhs_n(P, reg, pay, x, p_set, k1, ws)
    for i in range(nx):
        xs[i] = x[i] + 0.5 * dt * k1[i]
    plant_rhs_n(P, reg, pay, xs, p_set, k2, ws)
    for i in range(nx):
        xs[i] = x[i] + 0.5 * dt * k2[i]
    plant_rhs_n(P, reg, pay, xs, p_set, k3, ws)
    for i in range(nx):
        xs[i] = x[i] + dt * k3[i]
    plant_rhs_n(P, reg, pay, xs, p_set, k4, ws)
    for i in range(nx):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


#: loop scratch: the controller's measured q, qd, forces, commands, setpoints and the delay line
LoopWork = namedtuple("LoopWork", ["qm", "qdm", "tau", "pcmd", "pset", "cin", "cout", "delay",
                                   "counts", "qprev"])
#: the truth plant of the loop: the rig's sections arm (N, N_PARAMS), the `Regulator` vector
#: reg, the `Payload` vector pay (none or loose) and limits = (elongation_min [m],
#: elongation_max [m], hysteresis_max [N]) (`MultiSectionRig.limits_vector`)
MSPlant = namedtuple("MSPlant", ["arm", "reg", "pay", "limits"])
#: a compiled N-section controller: kind (`PDFL_KIND`, `AP_KIND`), params (its packing), the
#: nominal model (N, N_PARAMS) and prange = (p_lo, p_hi) [Pa], the commanded pressure range
MSCtrl = namedtuple("MSCtrl", ["kind", "params", "model", "prange"])
#: the loop's logs, one row per control period: true q (K, 3N) [m], measured q (K, 3N) [m],
#: tip position (K, 3) [m], forces tau (K, 3N) [N], commanded pressures p (K, 3N) [Pa],
#: pressure-sensor readings pm (K, 3N) [Pa]
MSLog = namedtuple("MSLog", ["q", "qm", "tip", "tau", "p", "pm"])
#: the pressure monitors of the loop: resolution [Pa] (0 = none) and this run's noise
#: (K, 3N) [Pa], one row per control period (drawn by the caller from the seed)
MSPres = namedtuple("MSPres", ["resolution", "noise"])
#: the loop's scratch: (`ctrl_workspace_n`, `plant_workspace_n`, `loop_workspace`)
MSWork = namedtuple("MSWork", ["ctrl", "plant", "loop"])


def loop_workspace(n: int, delay_ticks: int) -> LoopWork:
    m = 3 * n
    return LoopWork(np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m),
                    np.zeros(3), np.zeros(3), np.zeros((delay_ticks + 1, m)),
                    np.zeros((n, 3), dtype=np.int64), np.zeros(m))


@hot
def closed_loop(plant, enc, alpha, pres, ctrl, cfg, ref, x, cstate, log, work):
    """Run the N-section closed loop for ref.q.shape[0] control periods of dt [s].

    plant an `MSPlant` (the rig: sections, regulators, payload, limits), ctrl an `MSCtrl`,
    cfg = (dt [s], nsub: RK4 steps per period), ref a `softarm.twin.tick.Ref` of (K, 3N) arrays,
    x the plant state (advanced in place), cstate the controller state (updated in place),
    log an `MSLog`, work an `MSWork` (allocated by the caller: the loop allocates nothing).

    Each period: the controller (`controller_step_n` of ctrl.kind on the nominal model) reads
    the encoders (enc = `Encoder.vector`, resolution 0 = ideal) and the velocity estimate
    (alpha = (dt, gain), gain 0 = the true velocity); the pressure monitors (pres an `MSPres`)
    read the regulated pressures (`sensing.pressure_reading` per section, the one-section
    kernel), logged only: no controller reads them; its forces become pressures with the
    nominal areas, clipped to ctrl.prange (counted); the regulators quantise and clamp them
    (`regulator_setpoint`), delay them by the dead time (the delay line of work.loop, one row
    per period plus one) and the plant advances by nsub RK4 steps. Logs (before the step): the
    true q, the measured q, the tip position, the forces, the commanded and the measured
    pressures.
    Returns (ticks run, saturated commands, status): status 0 = done, 1 = left the elongation
    range, 2 = Bouc–Wen runaway, 3 = non-finite state.
    """
    P, reg, pay, lim = plant.arm, plant.reg, plant.pay, plant.limits
    kind, cparams, Pc = ctrl.kind, ctrl.params, ctrl.model
    p_lo, p_hi = ctrl.prange[0], ctrl.prange[1]
    dt, nsub = cfg
    qr, qdr, qddr = ref.q, ref.qd, ref.qdd
    log_q, log_qm, log_tip, log_tau, log_p = log.q, log.qm, log.tip, log.tau, log.p
    log_pm = log.pm
    pres_res, noise = pres.resolution, pres.noise
    cwork, pwork, lw = work.ctrl, work.plant, work.loop
    n = P.shape[0]
    m = 3 * n
    ticks = qr.shape[0]
    qm, qdm, tau, pcmd, pset, cin, cout, buf = (lw.qm, lw.qdm, lw.tau, lw.pcmd, lw.pset,
                                                lw.cin, lw.cout, lw.delay)
    nbuf = buf.shape[0]
    for i in range(m):          # the delay line starts full of the initial pressures
        for b in range(nbuf):
            buf[b, i] = x[3 * m + i]
    nsat = 0
    h = dt / nsub
    counts, qprev = lw.counts, lw.qprev
    for k in range(ticks):
        # measurements: string encoders (per section: its own actuator radius) and the
        # host's velocity estimate (as `sensing.velocity_update`)
        if enc[0] == 0.0:
            for i in range(m):
                qm[i] = x[i]
        else:
            for j in range(n):
                encoder_counts(P[j], enc, x[3 * j:3 * j + 3], counts[j])
                encoder_elongations(P[j], enc, counts[j], qm[3 * j:3 * j + 3])
        if alpha[1] == 0.0:
            for i in range(m):
                qdm[i] = x[m + i]
        else:
            for i in range(m):
                if k == 0:
                    qdm[i] = 0.0
                else:
                    qdm[i] += alpha[1] * ((qm[i] - qprev[i]) / alpha[0] - qdm[i])
                qprev[i] = qm[i]
        # the regulators' pressure monitors (as `tick.sense` reads the one-section rig's)
        for j in range(n):
            pressure_reading(x[3 * m + 3 * j:3 * m + 3 * j + 3], noise[k, 3 * j:3 * j + 3],
                             pres_res, log_pm[k, 3 * j:3 * j + 3])
        status = 0
        for i in range(m):
            xi = x[i]
            if not (math.isfinite(xi) and math.isfinite(x[m + i]) and math.isfinite(x[2 * m + i])):
                status = 3
            elif xi < lim[0] or xi > lim[1]:
                status = 1
            elif abs(x[2 * m + i]) > lim[2]:
                status = 2
        if status != 0:
            return k, nsat, status
        chain_poses(P, x[0:m], pwork)
        for i in range(3):
            log_tip[k, i] = pwork.pb[n, i]
        controller_step_n(kind, cparams, Pc, cstate, k * dt, dt, qm, qdm,
                          (qr[k], qdr[k], qddr[k]), tau, cwork)
        for j in range(n):
            # force -> pressure and the range clamp: the one-section chain's own kernel
            nsat += force_to_pressure(tau[3 * j:3 * j + 3], Pc[j, P_AEFF], p_lo, p_hi, cin)
            for i in range(3):
                pcmd[3 * j + i] = cin[i]
            regulator_setpoint(reg, cin, cout)
            for i in range(3):
                buf[k % nbuf, 3 * j + i] = cout[i]
        slot = (k + 1) % nbuf          # written `delay` periods ago (nbuf = delay + 1)
        for i in range(m):
            pset[i] = buf[slot, i]
            log_q[k, i] = x[i]
            log_qm[k, i] = qm[i]
            log_tau[k, i] = tau[i]
            log_p[k, i] = pcmd[i]
        for _ in range(nsub):
            rk4_step_n(P, reg, pay, x, pset, h, pwork)
    return ticks, nsat, 0


# --------------------------------------------------------------------------- Python side
def rest_state(rig: MultiSectionRig, pressures=None, payload: Payload | None = None,
               tol: float = 1e-10) -> np.ndarray:
    """Plant state at rest under constant pressures (3N,) [Pa] (default the regulators'
    minimum), a loose payload hanging still below its attachment point.

    Solves K q + G(q) = A_eff p + J_c^T m_p g by Newton's method (central-difference
    Jacobian of G). Raises ValueError if there is no rest position within the arm's length.
    """
    arm = rig.arm
    n, m = arm.n_sections, 3 * arm.n_sections
    p = np.full(m, rig.regulator.p_min) if pressures is None else \
        np.asarray(pressures, dtype=float) * np.ones(m)
    pay = Payload.none() if payload is None else payload
    hanging = pay.vector[0] == MODE_LOOSE
    if pay.vector[0] not in (MODE_NONE, MODE_LOOSE):
        raise ValueError("N-section rigs take loose payloads only (mode 'loose' or 'none')")
    kk = np.concatenate([s.stiffness for s in arm.sections])
    area = np.repeat([s.piston_area for s in arm.sections], 3)
    g = np.asarray(arm.sections[0].gravity)
    ws = plant_workspace_n(n)
    c = np.ascontiguousarray(pay.offset, dtype=float)

    def resid(q):
        r = kk * q + arm.gravity_vector(q) - area * p
        if hanging:
            point_state(arm.vector, q, np.zeros(m), c, ws)
            r -= ws.jc.T @ (pay.mass * g)
        return r

    q = np.zeros(m)
    shortest = min(s.length0 for s in arm.sections)
    for _ in range(50):
        r = resid(q)
        if np.max(np.abs(r)) < tol:
            break
        jac = np.column_stack([(resid(q + 1e-7 * e) - resid(q - 1e-7 * e)) / 2e-7
                               for e in np.eye(m)])
        q = q - np.linalg.solve(jac, r)
        if not np.all(np.isfinite(q)) or np.max(np.abs(q)) > shortest:
            break
    if not (np.all(np.isfinite(q)) and np.max(np.abs(q)) <= shortest
            and np.max(np.abs(resid(q))) < 1e3 * tol):
        raise ValueError(f"no rest position of rig {rig.name!r} under pressures "
                         f"{p.tolist()} Pa (check stiffness, mass and piston_area)")
    x = np.zeros(4 * m + 6)
    x[:m] = q
    x[3 * m:4 * m] = p
    if hanging:
        point_state(arm.vector, q, np.zeros(m), c, ws)
        gn = float(np.linalg.norm(g))
        down = g / gn if gn > 0 else np.array([0.0, 0.0, 1.0])
        stretch = pay.mass * gn / pay.string_stiffness
        x[4 * m:4 * m + 3] = ws.pos + down * (pay.string_length + stretch)
    return x


@dataclass
class MultiSectionRun:
    """One closed-loop run of an N-section rig.

    Attributes
    ----------
    t : (K,) [s]
    q, q_measured, q_ref : (K, 3N) [m] true, measured (encoders) and reference elongations
    tip, tip_ref : (K, 3) [m] tip position of the rig and of the reference (FK of q_ref on the
        nominal model)
    tau, p_cmd : (K, 3N) [N], [Pa] controller forces and commanded pressures
    p_measured : (K, 3N) [Pa]
        The regulators' pressure-monitor readings (noise and quantisation of the rig's
        ``pressure_sensor``, seeded), at the start of each period.
    saturated : int
        Commands clipped to the pressure range.
    status : str
        "done" or why the run stopped (left the elongation range, hysteresis runaway,
        non-finite state).
    loop_cpu_s, loop_wall_s : float
        CPU and wall time of the compiled loop alone [s].
    """

    t: np.ndarray
    q: np.ndarray
    q_measured: np.ndarray
    q_ref: np.ndarray
    tip: np.ndarray
    tip_ref: np.ndarray
    tau: np.ndarray
    p_cmd: np.ndarray
    p_measured: np.ndarray
    saturated: int
    status: str
    loop_cpu_s: float
    loop_wall_s: float
    meta: dict = field(default_factory=dict)

    @property
    def stable(self) -> bool:
        return self.status == "done"

    @property
    def realtime_factor(self) -> float:
        """Simulated time per CPU second of the compiled loop."""
        dur = self.t.size * self.meta.get("dt", 1e-3)
        return dur / self.loop_cpu_s if self.loop_cpu_s > 0 else math.inf

    def tracking_error_mm(self, after: float | None = None) -> float:
        """Mean task-space L2 error norm(tip - tip_ref) [mm] from `after` [s] (default: the end of
        the start ramp) to the end."""
        t0 = self.meta.get("ramp", 0.0) if after is None else after
        sel = self.t >= t0
        if not np.any(sel):
            raise ValueError(f"no samples after t = {t0} s")
        return float(1e3 * np.mean(np.linalg.norm(self.tip[sel] - self.tip_ref[sel], axis=1)))


_STATUS = {0: "done", 1: "left the elongation range", 2: "Bouc-Wen hysteresis runaway",
           3: "non-finite state"}


def simulate_multisection(rig, controller, path, duration: float, *, dt: float = 1e-3,
                          substeps: int = 1, payload: Payload | None = None,
                          ramp: float = 2.0, p0=None, seed: int = 0) -> MultiSectionRun:
    """Closed-loop run of an N-section rig tracking a task-space path.

    Parameters
    ----------
    rig : MultiSectionRig, preset name or rig file
        The truth.
    controller : MultiSectionPDFL or MultiSectionAP
        With its own nominal model (same number of sections as the rig).
    path : TaskPath
        Circle, FigureEight, FigureEight3D, ... (the reference is the even-strain IK of the
        controller's nominal model, `multisection_references.multisection_reference`, blended
        from the rest position over `ramp` s).
    duration, dt : float
        Run length and control period [s].
    substeps : int
        RK4 steps of the plant per control period.
    payload : Payload, optional
        A loose payload on the last end plate (default none).
    ramp : float
        Duration of the blend from rest onto the path [s].
    p0 : float or (3N,) float, optional
        Pressures [Pa] the rig rests under at t = 0 (default the regulators' minimum).
    seed : int
        Seeds the pressure-sensor noise (``numpy.random.default_rng(seed)``, (K, 3N) normals
        of ``pressure_sensor.noise_std``, as `simulation.simulate` draws its (K, 3)); the
        same seed gives the same run. The controllers read the encoders, not the pressures,
        so the seed changes only ``p_measured``.
    """
    from softarm.model.multisection_references import multisection_reference

    rig = load_multisection_rig(rig)
    if not isinstance(controller, _MultiSectionController):
        raise TypeError("controller must be an N-section controller (MultiSectionPDFL or "
                        f"MultiSectionAP; got {type(controller).__name__})")
    if controller.n_sections != rig.n_sections:
        raise ValueError(f"the controller's model has {controller.n_sections} sections, the "
                         f"rig {rig.n_sections}")
    for name, val in (("duration", duration), ("dt", dt)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ValueError(f"{name} must be a finite number > 0 [s] (got {val!r})")
    if not (isinstance(substeps, int) and 1 <= substeps <= 100):
        raise ValueError(f"substeps must be an integer in [1, 100] (got {substeps!r})")
    pay = Payload.none() if payload is None else payload
    if not isinstance(pay, Payload):
        raise TypeError(f"payload must be a Payload (got {type(pay).__name__})")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0 (got {seed!r})")
    n, m = rig.n_sections, 3 * rig.n_sections
    x = rest_state(rig, p0, payload=pay)
    ticks = int(round(duration / dt))
    t = np.arange(ticks) * dt
    ref = multisection_reference(controller.model, path, t, q_start=x[:m], ramp=ramp)
    delay = int(round(rig.regulator.dead_time / dt))
    cstate = controller.initial_state()
    log = MSLog(np.zeros((ticks, m)), np.zeros((ticks, m)), np.zeros((ticks, 3)),
                np.zeros((ticks, m)), np.zeros((ticks, m)), np.zeros((ticks, m)))
    rng = np.random.default_rng(int(seed))
    ps = rig.pressure_sensor
    pres = MSPres(float(ps.resolution),
                  np.ascontiguousarray(rng.normal(0.0, ps.noise_std, (ticks, m))))
    alpha = np.array([dt, velocity_gain(dt, rig.velocity_filter.cutoff_hz)])
    plant = MSPlant(rig.arm.vector, rig.regulator.vector, pay.vector, rig.limits_vector)
    ctrl = MSCtrl(controller.kind, controller.params, controller.model.vector,
                  np.array([float(controller.p_range[0]), float(controller.p_range[1])]))
    work = MSWork(ctrl_workspace_n(n), plant_workspace_n(n), loop_workspace(n, delay))
    args = (plant, rig.encoder.vector, alpha, pres, ctrl, (float(dt), int(substeps)),
            Ref(ref.q, ref.qd, ref.qdd), x, cstate, log, work)
    c0, w0 = time.process_time(), time.perf_counter()
    done, nsat, status = closed_loop(*args)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    sl = slice(0, done)
    return MultiSectionRun(
        t=t[sl], q=log.q[sl], q_measured=log.qm[sl], q_ref=ref.q[sl], tip=log.tip[sl],
        tip_ref=ref.p[sl], tau=log.tau[sl], p_cmd=log.p[sl], p_measured=log.pm[sl],
        saturated=int(nsat),
        status=_STATUS[status],
        loop_cpu_s=cpu, loop_wall_s=wall,
        meta={"dt": dt, "ramp": ramp, "substeps": substeps, "rig": rig.name,
              "controller": controller.describe(), "path": path.describe(),
              "payload": pay.to_dict(), "dead_time_ticks": delay, "seed": int(seed),
              "final_state": x.copy(), "controller_state": cstate.copy()})


#: units of `bench_figures` (for `softarm bench`)
BENCH_UNITS = {
    "multisection_closed_loop_rtf": "simulated s per wall s, 2 sections, AP, loose 0.5 kg, "
                                    "3-D figure-eight at 3 rad/s, compiled loop",
    "multisection_closed_loop_cpu_rtf": "simulated s per CPU s of that loop (one core)",
    "multisection_closed_loop_tick_us": "µs CPU per 1 kHz tick of that run (median)",
    "multisection_run_wall_s": "s wall of one whole 20 s run (reference, loop, results)",
}


def bench_figures(quick: bool = False) -> dict:
    """Speed of the two-section closed loop (medians over repeats; compile excluded).

    The "two-section" rig under AP on its "two-section-nominal" model with a loose 0.5 kg
    payload, tracking `FigureEight3D(height=0.33, omega=3.0)` for 20 s (5 s if quick).
    Raises RuntimeError if a run does not complete.
    """
    from softarm.control.multisection import MultiSectionAP
    from softarm.model.multisection_references import FigureEight3D

    rig = MultiSectionRig.preset("two-section")
    ctrl = MultiSectionAP(MultiSectionRig.preset("two-section-nominal").arm)
    path = FigureEight3D(height=0.33, omega=3.0)
    pay = Payload.loose(0.5)
    duration = 5.0 if quick else 20.0
    simulate_multisection(rig, ctrl, path, 0.1, payload=pay)           # compile, cache the path
    runs, whole = [], []
    for _ in range(3 if quick else 7):
        t0 = time.perf_counter()
        runs.append(simulate_multisection(rig, ctrl, path, duration, payload=pay))
        whole.append(time.perf_counter() - t0)
    bad = [r.status for r in runs if not r.stable]
    if bad:
        raise RuntimeError(f"the benchmark run did not complete: {bad[0]}")
    wall = float(np.median([r.loop_wall_s for r in runs]))
    cpu = float(np.median([r.loop_cpu_s for r in runs]))
    return {"multisection_closed_loop_rtf": duration / wall,
            "multisection_closed_loop_cpu_rtf": duration / cpu,
            "multisection_closed_loop_tick_us": cpu / runs[0].t.size * 1e6,
            "multisection_run_wall_s": float(np.median(whole))}
