"""The arm's static model: an immutable parameter set in SI units, TOML in and out.

`Arm` is the static half of the static-model / dynamic-state split (as MuJoCo's ``Model`` vs
``Data``): it never changes during a run, and the state (q, qd, h, ...) lives in plain arrays.
Compiled kernels cannot take a dataclass, so `Arm.vector` packs the fields into one float64
array whose layout is given by the ``P_*`` index constants below; every kernel reads its
parameters from that vector.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import reprlib
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Arm", "Section", "P_L0", "P_R", "P_M", "P_IXX", "P_IZZ", "P_K", "P_D", "P_G", "P_HA", "P_HB",
           "P_HG", "P_AEFF", "N_PARAMS"]

# Layout of Arm.vector (one section; an N-section arm stacks N such rows): in the leaf module
# `softarm.model.indices`, which the kernels import, re-exported here
from .indices import (N_PARAMS, P_AEFF, P_D, P_G, P_HA, P_HB, P_HG, P_IXX, P_IZZ, P_K,  # noqa: E402
                      P_L0, P_M, P_R)

_VECTOR_FIELDS = ("stiffness", "damping", "gravity")


_REPR = reprlib.Repr()
_REPR.maxstring, _REPR.maxother, _REPR.maxlist, _REPR.maxtuple = 40, 40, 4, 4


def show(value: Any) -> str:
    """A short repr for error messages (a huge array must not become a huge message)."""
    return _REPR.repr(value)


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _as_vec3(name: str, value: Any) -> tuple[float, float, float]:
    if _is_real(value):
        items = [value] * 3
    elif isinstance(value, np.ndarray) and value.shape == (3,):
        items = list(value)
    elif isinstance(value, (list, tuple)) and len(value) == 3:
        items = list(value)
    else:
        shape = (f"{len(value)} entries" if isinstance(value, (list, tuple)) else
                 f"shape {value.shape}" if isinstance(value, np.ndarray) else "not a list")
        raise ValueError(f"{name} must have shape (3,): 3 numbers or one (got {shape}: "
                         f"{show(value)})")
    if not all(_is_real(x) for x in items):
        raise ValueError(f"{name} must be 3 numbers (got {show(value)})")
    out = tuple(float(x) for x in items)
    if not all(math.isfinite(x) for x in out):
        raise ValueError(f"{name} must be finite (got {show(value)})")
    return out


def _as_scalar(name: str, value: Any) -> float:
    if isinstance(value, (list, tuple, dict, np.ndarray)):
        raise ValueError(f"{name} must be a single number (got {show(value)})")
    if not _is_real(value):
        raise ValueError(f"{name} must be a number (got {show(value)})")
    x = float(value)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite (got {show(value)})")
    return x


def check_number(name: str, value: Any, lo: float | None = None, hi: float | None = None, *,
                 lo_open: bool = False, integer: bool = False, unit: str = "") -> float | int:
    """`value` as a finite number (an int if `integer`) within [lo, hi], or a ValueError.

    The error names `name` (e.g. ``regulator.dac_bits``), the range and the unit.
    """
    x = _as_scalar(name, value)
    if integer:
        if x != math.floor(x):
            raise ValueError(f"{name} must be a whole number (got {show(value)})")
        x = int(x)
    u = f" [{unit}]" if unit else ""
    if (lo is not None and (x <= lo if lo_open else x < lo)) or (hi is not None and x > hi):
        lo_t = "-inf" if lo is None else f"{lo:g}"
        hi_t = "inf" if hi is None else f"{hi:g}"
        raise ValueError(f"{name} must be in {'(' if lo_open else '['}{lo_t}, {hi_t}]{u} "
                         f"(got {show(value)})")
    return x


#: largest TOML file a rig/arm description may be [bytes] (the presets are ~2 kB)
MAX_TOML_BYTES = 256 * 1024
#: deepest nesting of tables and arrays a rig/arm description needs (table > array)
MAX_TOML_DEPTH = 4


def read_toml(path: str | Path) -> dict:
    """Parse a rig or arm TOML file with short, located errors.

    Raises
    ------
    ValueError
        Naming the file: a missing or unreadable file, one larger than `MAX_TOML_BYTES`, a
        byte sequence that is not UTF-8 (with its line), invalid TOML, or nesting deeper
        than `MAX_TOML_DEPTH`.
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_TOML_BYTES:
            raise ValueError(f"{path}: {size} bytes is too large for a rig/arm file "
                             f"(at most {MAX_TOML_BYTES})")
        raw = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return parse_toml(raw, str(path))


def decode_utf8(raw: bytes, where: str, error: type[Exception] = ValueError,
                encoding: str = "utf-8") -> str:
    """`raw` decoded as UTF-8, or `error` naming `where`, the line and the offending byte.

    The one decoder behind rig/arm TOML files and experiment logs (CSV and sidecar).
    """
    try:
        return raw.decode(encoding)
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise error(f"{where} line {line}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at "
                    f"offset {exc.start})") from None


def parse_toml(raw: bytes | str, source: str) -> dict:
    """`read_toml` on bytes or text already in memory (`source` names it in errors)."""
    if isinstance(raw, bytes):
        if len(raw) > MAX_TOML_BYTES:
            raise ValueError(f"{source}: {len(raw)} bytes is too large for a rig/arm file "
                             f"(at most {MAX_TOML_BYTES})")
        text = decode_utf8(raw, f"{source}:")
    else:
        text = raw
        if len(text) > MAX_TOML_BYTES:
            raise ValueError(f"{source}: too large for a rig/arm file (at most "
                             f"{MAX_TOML_BYTES} bytes)")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ValueError(f"{source}: arrays or tables nested too deeply (a rig/arm file needs "
                         f"at most {MAX_TOML_DEPTH} levels)") from None
    stack = [(data, 1, "")]
    while stack:  # iterative: the depth is what is being checked
        node, depth, where = stack.pop()
        if depth > MAX_TOML_DEPTH:
            raise ValueError(f"{source}: {where or 'the file'} is nested {depth} levels deep "
                             f"(a rig/arm file needs at most {MAX_TOML_DEPTH})")
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for k, v in items:
            if isinstance(v, (dict, list)):
                stack.append((v, depth + 1, f"{where}.{k}" if where else str(k)))
    return data


class Section:
    """`to_dict` / `from_dict` for the small frozen dataclasses a rig is made of.

    Each is one TOML table (``[regulator]``, ``[encoder]``, ...); `section` names it in errors.
    """

    section = "section"
    #: ``{field: (lo, hi, unit)}``: the range `from_dict` checks (on top of __post_init__'s)
    bounds: dict = {}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def check_types(cls, d: dict) -> None:
        """Refuse values of the wrong kind before construction (a string for a number, a
        table for a list, ...); a ValueError names ``<section>.<field>``."""
        types = {f.name: str(f.type) for f in fields(cls)}
        for k, v in d.items():
            name, kind = f"{cls.section}.{k}", types[k]
            if kind.startswith("tuple"):
                if not (_is_real(v) or (isinstance(v, (list, tuple)) and len(v) <= 3
                                        and all(_is_real(x) for x in v))):
                    raise ValueError(f"{name} must be 3 finite numbers (got {show(v)})")
            elif kind in ("int", "float"):
                _as_scalar(name, v) if not _is_real(v) else None
            elif kind == "str" and not isinstance(v, str):
                raise ValueError(f"{name} must be a string (got {show(v)})")

    def check_values(self) -> None:
        """Every number field finite, whole where an int, and within `bounds`."""
        for f in fields(self):
            v = getattr(self, f.name)
            name, kind = f"{self.section}.{f.name}", str(f.type)
            lo, hi, unit = self.bounds.get(f.name, (None, None, ""))
            if kind.startswith("tuple"):
                for x in _as_vec3(name, v):
                    if (lo is not None and x < lo) or (hi is not None and x > hi):
                        raise ValueError(f"{name} entries must be in [{lo:g}, {hi:g}] [{unit}] "
                                         f"(got {show(v)})")
            elif kind in ("int", "float"):
                check_number(name, v, lo, hi, integer=kind == "int", unit=unit)

    @classmethod
    def from_dict(cls, d: dict, source: str | None = None):
        if not isinstance(d, dict):
            raise ValueError(f"{source or cls.section}: [{cls.section}] must be a table "
                             f"(got {show(d)})")
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"{source or cls.section}: unknown {cls.section} key(s) "
                             f"{sorted(show(k) for k in unknown)}; known: {sorted(names)}")
        cls.check_types(d)
        obj = cls(**d)
        obj.check_values()
        return obj


@dataclass(frozen=True)
class Arm:
    """Parameters of one three-actuator PCC soft arm section (SI units throughout).

    Defaults are those of the project's model notes (rig and default parameters): identified values from the paper where it gives
    them (mass, stiffness, damping, Bouc–Wen), documented assumptions otherwise.

    Parameters
    ----------
    length0 : float
        L0, rest length of the actuators [m] (assumed 0.15: 15 cm silicone).
    actuator_radius : float
        r, distance of each actuator from the backbone axis [m] (assumed 0.025).
    mass : float
        m, moving mass, spread uniformly along the backbone xi in [0, 1] [kg] (identified 1.17).
    inertia_xx : float
        Ixx, total body inertia of the disks about an in-plane axis [kg m^2] (assumed 4.68e-4).
    inertia_zz : float
        Izz, total body inertia of the disks about the backbone axis [kg m^2] (assumed 9.36e-4,
        thin plates: Izz = 2 Ixx).
    stiffness : (3,) float
        k_i, axial stiffness of actuator i [N/m] (identified 538.18 each).
    damping : (3,) float
        d_i, axial damping of actuator i [N s/m] (identified 130.42 each).
    gravity : (3,) float
        g, gravitational acceleration in the base frame [m/s^2] (the arm hangs: z points down
        along the arm, g = (0, 0, +9.81)).
    hysteresis_alpha, hysteresis_beta, hysteresis_gamma : float
        Bouc–Wen parameters alpha_h [N/m], beta_h [1/m], gamma_h [1/m] of
        ``hdot = qd (alpha_h - (beta_h sgn(qd h) + gamma_h) |h|)`` (identified 4.78, 17.67,
        -68.95).
    piston_area : float
        A_eff, effective area converting gauge pressure to actuator force, tau = A_eff p
        [m^2] (assumed 2.6e-4: two chambers of ~1.3e-4 m^2).

    Notes
    -----
    Instances are immutable; derive variants with `replace`. `vector` is the float64 packing
    that the compiled kernels take.
    """

    length0: float = 0.15
    actuator_radius: float = 0.025
    mass: float = 1.17
    inertia_xx: float = 4.68e-4
    inertia_zz: float = 9.36e-4
    stiffness: tuple[float, float, float] = (538.18, 538.18, 538.18)
    damping: tuple[float, float, float] = (130.42, 130.42, 130.42)
    gravity: tuple[float, float, float] = (0.0, 0.0, 9.81)
    hysteresis_alpha: float = 4.78
    hysteresis_beta: float = 17.67
    hysteresis_gamma: float = -68.95
    piston_area: float = 2.6e-4
    vector: np.ndarray = field(init=False, repr=False, compare=False)

    _POSITIVE = ("length0", "actuator_radius", "mass", "inertia_xx", "inertia_zz", "piston_area")
    #: upper bounds (generous: far beyond any pneumatic soft arm; they refuse typos like 1e300
    #: that no simulation survives); |value| for the signed fields
    _UPPER = {"length0": 10.0, "actuator_radius": 1.0, "mass": 1e3, "inertia_xx": 1e3,
              "inertia_zz": 1e3, "stiffness": 1e7, "damping": 1e6, "gravity": 100.0,
              "hysteresis_alpha": 1e6, "hysteresis_beta": 1e6, "hysteresis_gamma": 1e6,
              "piston_area": 1.0}
    _UNITS = {
        "length0": "m", "actuator_radius": "m", "mass": "kg", "inertia_xx": "kg m^2",
        "inertia_zz": "kg m^2", "stiffness": "N/m", "damping": "N s/m", "gravity": "m/s^2",
        "hysteresis_alpha": "N/m", "hysteresis_beta": "1/m", "hysteresis_gamma": "1/m",
        "piston_area": "m^2",
    }

    def __post_init__(self) -> None:
        for f in self.field_names():
            value = getattr(self, f)
            if f in _VECTOR_FIELDS:
                value = _as_vec3(f, value)
                big = max(abs(x) for x in value)
            else:
                value = _as_scalar(f, value)
                if f in self._POSITIVE and value <= 0.0:
                    raise ValueError(f"{f} must be > 0 [{self._UNITS[f]}] (got {value!r})")
                big = abs(value)
            if big > self._UPPER[f]:
                raise ValueError(f"{f} must be at most {self._UPPER[f]:g} [{self._UNITS[f]}] in "
                                 f"magnitude (got {show(getattr(self, f))})")
            object.__setattr__(self, f, value)
        for f in ("stiffness", "damping"):
            if min(getattr(self, f)) < 0.0:
                raise ValueError(f"{f} must be >= 0 [{self._UNITS[f]}] (got {getattr(self, f)!r})")
        vec = np.empty(N_PARAMS)
        vec[P_L0], vec[P_R], vec[P_M] = self.length0, self.actuator_radius, self.mass
        vec[P_IXX], vec[P_IZZ] = self.inertia_xx, self.inertia_zz
        vec[P_K:P_K + 3] = self.stiffness
        vec[P_D:P_D + 3] = self.damping
        vec[P_G:P_G + 3] = self.gravity
        vec[P_HA], vec[P_HB], vec[P_HG] = (self.hysteresis_alpha, self.hysteresis_beta,
                                           self.hysteresis_gamma)
        vec[P_AEFF] = self.piston_area
        vec.setflags(write=False)
        object.__setattr__(self, "vector", vec)

    # ------------------------------------------------------------------ construction / IO
    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of the user-settable fields, in TOML order."""
        return tuple(f.name for f in fields(cls) if f.init)

    @classmethod
    def paper(cls) -> "Arm":
        """The defaults of the project's model notes (identified values of the paper + assumptions)."""
        return cls()

    def replace(self, **changes: Any) -> "Arm":
        """Return a copy with some fields changed (validated like the constructor)."""
        unknown = set(changes) - set(self.field_names())
        if unknown:
            raise ValueError(f"unknown Arm field(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain ``{field: float | list[float]}`` view (SI units)."""
        out: dict[str, Any] = {}
        for f in self.field_names():
            v = getattr(self, f)
            out[f] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, base: "Arm | None" = None,
                  source: str = "dict") -> "Arm":
        """Build from a mapping of field names; missing fields come from `base` if given.

        Raises
        ------
        ValueError
            On unknown keys, missing keys (without `base`), or invalid values; the message
            names the field and `source`.
        """
        names = cls.field_names()
        if not isinstance(data, dict):
            raise ValueError(f"{source}: an arm must be a table of keys (got {show(data)})")
        unknown = [k for k in data if k not in names]
        if unknown:
            import difflib
            hints = []
            for k in unknown:
                close = difflib.get_close_matches(k, names, n=1)
                hints.append(show(k) + (f" (did you mean '{close[0]}'?)" if close else ""))
            raise ValueError(f"{source}: unknown Arm key(s) {', '.join(hints)}; "
                             f"known keys: {', '.join(names)}")
        if base is None:
            missing = [k for k in names if k not in data]
            if missing:
                raise ValueError(f"{source}: missing Arm key(s) {', '.join(missing)}")
            values = dict(data)
        else:
            values = {**base.to_dict(), **data}
        try:
            return cls(**values)
        except ValueError as exc:
            raise ValueError(f"{source}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path, *, base: "Arm | None" = None) -> "Arm":
        """Read an arm from a TOML file written by `to_toml` (flat keys = field names, SI).

        Parameters
        ----------
        path : str or Path
            The TOML file.
        base : Arm, optional
            If given, keys absent from the file are taken from it ("this arm, but stiffer").
        """
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"arm file {path} does not exist")
        data = read_toml(path)
        data.pop("softarm_version", None)
        return cls.from_dict(data, base=base, source=str(path))

    def to_toml(self, path: str | Path | None = None) -> str:
        """Write the arm as TOML (flat keys, SI units, unit comments); return the text.

        Floats are written with ``repr`` precision, so ``Arm.from_toml`` round-trips exactly.
        """
        from softarm._version import __version__
        lines = [f"# softarm Arm parameters (SI units), softarm {__version__}"]
        for f in self.field_names():
            v = getattr(self, f)
            text = ("[" + ", ".join(repr(float(x)) for x in v) + "]"
                    if isinstance(v, tuple) else repr(float(v)))
            lines.append(f"{f} = {text}  # [{self._UNITS[f]}]")
        text = "\n".join(lines) + "\n"
        if path is not None:
            Path(path).write_text(text)
        return text

    # ------------------------------------------------------------------ model methods
    # Thin wrappers over the compiled kernels; imported lazily to keep this module light.
    def configuration(self, q):
        """Configuration (phi [rad], lam [m], theta [rad]) of elongations q (3,) [m].

        lam = inf and theta = 0 when the arm is straight (q1 = q2 = q3).
        """
        from . import kinematics
        return kinematics.configuration(self.vector, _q(q))

    def transform(self, q, xi=1.0):
        """Homogeneous transform (4, 4) of the disk at xi in [0, 1] in the base frame."""
        from . import kinematics
        if not 0.0 <= float(xi) <= 1.0:
            raise ValueError(f"xi must be in [0, 1] (got {xi!r})")
        return kinematics.transform(self.vector, _q(q), float(xi))

    def tip_position(self, q):
        """Tip (end-plate centre) position (3,) [m] of elongations q (3,) [m]."""
        from . import kinematics
        return kinematics.tip_position(self.vector, _q(q))

    def jacobian(self, q):
        """Tip Jacobian d tip / dq (3, 3) [m/m]."""
        from . import kinematics
        return kinematics.jacobian(self.vector, _q(q))

    def inverse_kinematics(self, p):
        """Elongations q (3,) [m] that put the tip at p (3,) [m] (closed form, docs/model.md §3).

        Raises
        ------
        ValueError
            If no PCC configuration reaches p (behind the base, or at an actuator length <= 0).
        """
        from . import kinematics
        return kinematics.inverse_kinematics_checked(self, p)

    def mass_matrix(self, q):
        """Generalised inertia M(q) (3, 3) [kg], symmetric positive definite."""
        from . import dynamics
        return dynamics.mass_matrix(self.vector, _q(q))

    def coriolis_matrix(self, q, qd):
        """Full Christoffel Coriolis/centrifugal matrix C(q, qd) (3, 3) [kg/s]."""
        from . import dynamics
        return dynamics.coriolis_matrix(self.vector, _q(q), _q(qd, "qd"))

    def gravity_vector(self, q):
        """Generalised gravity G(q) = dV/dq (3,) [N]."""
        from . import dynamics
        return dynamics.gravity_vector(self.vector, _q(q))

    def hysteresis_rate(self, qd, h):
        """Bouc–Wen rate hdot (3,) [N/s] for velocities qd (3,) [m/s] and states h (3,) [N]."""
        from . import dynamics
        return dynamics.hysteresis_rate(self.vector, _q(qd, "qd"), _q(h, "h"))

    def potential_energy(self, q):
        """Gravitational + elastic potential energy V(q) [J]."""
        from . import dynamics
        return dynamics.potential_energy(self.vector, _q(q))

    def kinetic_energy(self, q, qd):
        """Kinetic energy 1/2 qd^T M(q) qd [J]."""
        m = self.mass_matrix(q)
        qd = _q(qd, "qd")
        return 0.5 * float(qd @ m @ qd)

    def forward_dynamics(self, q, qd, tau, h=None, f_tip=None):
        """Accelerations qdd (3,) [m/s^2] of docs/model.md §7's equation of motion.

        ``M qdd + C qd + D qd + K q + G + H = J^T f_tip + tau``.

        Parameters
        ----------
        q, qd : (3,) float
            Elongations [m] and their rates [m/s].
        tau : (3,) float
            Actuator forces [N] (A_eff times gauge pressure).
        h : (3,) float, optional
            Bouc–Wen hysteresis forces [N] (zero if omitted).
        f_tip : (3,) float, optional
            External force at the tip in the base frame [N] (zero if omitted).
        """
        from . import dynamics
        return dynamics.forward_dynamics_alloc(
            self.vector, _q(q), _q(qd, "qd"), _q(tau, "tau"),
            _ZERO3 if h is None else _q(h, "h"),
            _ZERO3 if f_tip is None else _q(f_tip, "f_tip"))


_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


def _q(x, name: str = "q") -> np.ndarray:
    """Coerce to a contiguous float64 (3,) array or say what is wrong."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (3,) \
            and x.flags.c_contiguous:
        return x
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) (got {arr.shape})")
    return arr
