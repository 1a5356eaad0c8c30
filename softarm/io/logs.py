"""Experiment logs: the on-disk format shared by the simulator, the rig loop and the tools.

A log is stored in one of two ways (:data:`LOG_FORMATS`; the file suffix says which):

``NAME.csv`` + ``NAME.json``
    A comma-separated table, header on line 1, one row per sample, canonical columns in SI units
    (:data:`COLUMN_GROUPS`), and a sidecar with the metadata (:data:`FORMAT`,
    :data:`FORMAT_VERSION`, rig, sample rate, units, source, seed, softarm version, creation
    time, a free ``extra`` dict). Blank cells are legal only in the tracker columns (the camera
    runs at ~16 Hz while the log runs at 1 kHz) and in extra columns.
``NAME.parquet``
    The same table as one Parquet file (zstd-compressed) whose schema metadata holds the same
    metadata under the key :data:`PARQUET_META_KEY`: one self-contained file, written ~100x
    faster than the CSV. Its float columns other than ``t`` are stored as float64 (bit for
    bit) or, with ``precision="float32"`` (:data:`LOG_PRECISIONS`), as float32: 40 % of the
    float64 file's size, and still ~1000x finer than the rig's sensors resolve (see
    ``docs/log-format.md``). ``t`` stays float64 and integer columns stay exact.

CSV stores float64 values bit for bit. The metadata's ``precision`` says which was written.
:meth:`ExperimentLog.write` writes a log; :func:`write_arrays` writes the same file straight from
arrays, without pandas (the simulator's writer).

The reader also imports logs recorded by other software: a ``mapping`` renames their columns onto
canonical ones and ``units`` (or ``name [unit]`` headers, or ``name_unit`` suffixes) declares
their units, which are converted to SI and checked for plausibility. The full specification is
``docs/log-format.md``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import datetime as _dt
import difflib
import json
import math
import re
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from softarm._version import __version__
from softarm.model.parameters import decode_utf8
from softarm.twin.sensing import Encoder

if TYPE_CHECKING:  # pandas is imported where a table is built (LogStream needs none)
    import pandas as pd

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "LOG_FORMATS",
    "LOG_PRECISIONS",
    "study_log_precision",
    "PARQUET_META_KEY",
    "find_log",
    "log_stem",
    "COLUMN_GROUPS",
    "CANONICAL_COLUMNS",
    "UNITS",
    "DEFAULT_COUNTS_TO_M",
    "LogFormatError",
    "ColumnGroup",
    "ExperimentLog",
    "LogStream",
    "write_arrays",
]

FORMAT = "softarm-log"
FORMAT_VERSION = 1
#: On-disk formats of a log (:meth:`ExperimentLog.write`); a file's suffix says which.
LOG_FORMATS = ("parquet", "csv")
_SUFFIX_FORMAT = {".csv": "csv", ".parquet": "parquet"}
#: Storage precisions of a log's float columns other than ``t`` (:meth:`ExperimentLog.write`);
#: float32 only for Parquet, CSV is always float64.
LOG_PRECISIONS = ("float32", "float64")
#: Key of the metadata (the sidecar's JSON object, UTF-8) in a Parquet log's schema metadata.
PARQUET_META_KEY = "softarm-log"

#: Encoder resolution [m/count] of the default :class:`softarm.twin.sensing.Encoder`: LPD3806-600
#: (600 pulses/rev, quadrature x4) with a 5 mm rotor, dl = 2*pi*r_e / (4 n) (paper Eq. 1,
#: the project's model notes). It converts counts to *string* elongation; converting to actuator elongation
#: also needs the linear-ratio compensation (:func:`softarm.twin.sensing.encoder_elongations`).
DEFAULT_COUNTS_TO_M = Encoder().resolution

_PSI = 0.45359237 * 9.80665 / 0.0254**2  # exact definition of the pound-force per square inch

#: Supported units per physical quantity, as factors to SI. Pressures are gauge pressures.
#: ``counts`` for lengths (and ``counts/s`` for velocities) use the reader's ``counts_to_m``.
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "min": 60.0},
    "pressure": {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5, "mbar": 1e2, "psi": _PSI},
    "length": {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "counts": math.nan},
    "velocity": {"m/s": 1.0, "cm/s": 1e-2, "mm/s": 1e-3, "counts/s": math.nan},
    "force": {"N": 1.0, "mN": 1e-3, "kN": 1e3},
    "count": {"counts": 1.0},
}
_UNIT_ALIASES = {
    "sec": "s", "msec": "ms", "usec": "us", "µs": "us", "μs": "us",
    "µm": "um", "μm": "um", "psig": "psi", "count": "counts", "cnt": "counts",
    "m/sec": "m/s", "mm/sec": "mm/s", "count/s": "counts/s",
}
#: Units that may be read from a ``name_unit`` header suffix; velocities are left out because
#: '/' cannot appear in such names and 'mps'-style spellings are not standard.
_SUFFIX_UNITS = ("s", "ms", "us", "Pa", "kPa", "MPa", "bar", "psi", "m", "cm", "mm", "um", "N")


@dataclasses.dataclass(frozen=True)
class ColumnGroup:
    """One row of the canonical column table.

    Attributes
    ----------
    name : str
        Group name used by ``require=`` and :meth:`ExperimentLog.group` (e.g. ``"q"``).
    columns : tuple of str
        Column names in the CSV file.
    unit : str
        SI unit of the stored values.
    quantity : str
        Physical quantity, a key of :data:`UNITS`.
    blanks : bool
        Whether blank cells are legal (tracker samples only exist on some rows).
    plausible : tuple of float
        ``(low, high)`` bounds on the largest ``|value|`` in SI for the unit-plausibility check
        (``nan`` means no check on that side; a peak of exactly 0 is always accepted).
    description : str
        What the column holds.
    """

    name: str
    columns: tuple[str, ...]
    unit: str
    quantity: str
    blanks: bool
    plausible: tuple[float, float]
    description: str


def _three(stem: str) -> tuple[str, str, str]:
    return tuple(f"{stem}_{i}" for i in (1, 2, 3))  # type: ignore[return-value]


_NAN = math.nan
#: The canonical columns: the single table every reader, writer and document derives from.
#: Plausibility bounds: elongations of a 15 cm arm stay far below 0.5 m; regulator pressures are
#: 5-500 kPa (a peak above 2 MPa or below 1 kPa is a unit mistake); a tracker sees the arm within
#: a few metres; actuator forces are A_eff * p <= ~130 N.
COLUMN_GROUPS: tuple[ColumnGroup, ...] = (
    ColumnGroup("t", ("t",), "s", "time", False, (_NAN, _NAN), "sample time"),
    ColumnGroup("p_cmd", _three("p_cmd"), "Pa", "pressure", False, (1e3, 2e6),
                "commanded gauge pressure setpoint of actuator i"),
    ColumnGroup("p_meas", _three("p_meas"), "Pa", "pressure", False, (1e3, 2e6),
                "gauge pressure measured by the regulator of actuator i"),
    ColumnGroup("q", _three("q"), "m", "length", False, (1e-4, 0.5),
                "measured elongation of actuator i (after encoder compensation)"),
    ColumnGroup("qd", _three("qd"), "m/s", "velocity", False, (_NAN, 5.0),
                "elongation rate of actuator i"),
    ColumnGroup("counts", _three("counts"), "counts", "count", False, (_NAN, _NAN),
                "raw encoder counts of string i (integers)"),
    ColumnGroup("q_ref", _three("q_ref"), "m", "length", False, (1e-4, 0.5),
                "reference elongation of actuator i"),
    ColumnGroup("tau", _three("tau"), "N", "force", False, (_NAN, 2e3),
                "commanded actuator force of actuator i"),
    ColumnGroup("cam", ("x_cam", "y_cam", "z_cam"), "m", "length", True, (1e-3, 5.0),
                "tracker position of the end-effector marker (blank between tracker samples)"),
    ColumnGroup("q_true", _three("q_true"), "m", "length", False, (1e-4, 0.5),
                "true elongation of actuator i (simulation only)"),
)
_GROUPS = {g.name: g for g in COLUMN_GROUPS}
#: Column name -> its :class:`ColumnGroup`.
CANONICAL_COLUMNS: dict[str, ColumnGroup] = {c: g for g in COLUMN_GROUPS for c in g.columns}

_TIME_STEP_RANGE = (1e-5, 0.5)  # s: a rig log runs somewhere between 2 Hz and 100 kHz
_RATE_TOLERANCE = 0.05  # relative mismatch allowed between sidecar sample_rate_hz and the data
_SOURCES = ("simulated", "recorded")
_NAN_TEXT = frozenset({"nan", "na", "n/a", "null"})
#: What a numeric cell may look like. Python's float() also accepts '0_0307', non-ASCII digits
#: and surrounding whitespace, none of which a logger writes: such a cell is an error.
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
                     r"|[+-]?(?:inf|infinity)|nan", re.IGNORECASE)
#: |counts| must stay exactly representable (the reader parses through float64)
_COUNTS_LIMIT = 2.0**53
#: deepest JSON nesting accepted in a sidecar (softarm writes 3-4 levels)
_MAX_SIDECAR_DEPTH = 32
_HEADER_UNIT = re.compile(r"^(?P<name>.*?)\s*\[(?P<unit>[^\[\]]*)\]$")


class LogFormatError(ValueError):
    """A log file, its sidecar or its declared units are malformed.

    The message names the file, the column and the 1-based line (header = line 1).
    """


# --------------------------------------------------------------------------------------------
# units


def _normalise_unit(quantity: str, unit: str) -> str | None:
    """Canonical spelling of ``unit`` for ``quantity``, or None when not supported."""
    u = unit.strip()
    u = _UNIT_ALIASES.get(u, u)
    table = UNITS[quantity]
    if u in table:
        return u
    # Case-insensitive match is unambiguous within one quantity (no mPa/MPa clash is supported).
    folded = {k.lower(): k for k in table}
    return folded.get(u.lower())


def _unit_factor(quantity: str, unit: str, counts_to_m: float) -> float:
    factor = UNITS[quantity][unit]
    return counts_to_m if math.isnan(factor) else factor


def _suggest_unit(group: ColumnGroup, peak_raw: float, counts_to_m: float) -> list[str]:
    """Units of ``group.quantity`` under which ``peak_raw`` would be plausible."""
    lo, hi = group.plausible
    out = []
    for unit in UNITS[group.quantity]:
        if unit.startswith("counts"):
            continue
        peak = peak_raw * _unit_factor(group.quantity, unit, counts_to_m)
        if (math.isnan(lo) or peak >= lo) and (math.isnan(hi) or peak <= hi):
            out.append(unit)
    # Prefer the units people actually use for each quantity.
    preferred = {"pressure": ["kPa", "Pa", "bar", "psi", "MPa"], "length": ["mm", "m", "cm", "um"]}
    order = preferred.get(group.quantity, list(UNITS[group.quantity]))
    return sorted(out, key=lambda u: order.index(u) if u in order else len(order))


# --------------------------------------------------------------------------------------------
# the log object


def _validated_columns(t, columns: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The columns of :meth:`ExperimentLog.from_arrays`, checked, in the log's order.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times [s].
    columns : mapping of str to array_like
        As ``**columns`` of :meth:`ExperimentLog.from_arrays` (groups ``(N, 3)``, single
        columns ``(N,)``).

    Returns
    -------
    dict of str to numpy.ndarray, each of shape (N,)
        ``t`` first, then the canonical columns in :data:`CANONICAL_COLUMNS` order, then the
        extra columns in the order given. Canonical columns are float64 (``counts_*``
        int64); extra columns keep their dtype. Columns may be views of the caller's arrays.

    Raises
    ------
    LogFormatError
        As :meth:`ExperimentLog.from_arrays` (the same checks, in the same order).
    """
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise LogFormatError(f"t must have shape (N,) with N >= 1, got {t.shape}")
    n = t.size
    frame: dict[str, np.ndarray] = {"t": t}
    for key, value in columns.items():
        if not isinstance(key, str):
            raise LogFormatError(f"column names must be text, got {key!r}")
        arr = np.asarray(value)
        if key in _GROUPS and key != "t":
            g = _GROUPS[key]
            if arr.shape != (n, len(g.columns)):
                raise LogFormatError(
                    f"{key} must have shape (N, {len(g.columns)}) = ({n}, {len(g.columns)}),"
                    f" got {arr.shape}")
            for j, name in enumerate(g.columns):
                if name in columns:
                    raise LogFormatError(f"both group '{key}' and column '{name}' given")
                frame[name] = arr[:, j]
        else:
            if key == "t":
                raise LogFormatError("t is given twice")
            if arr.shape != (n,):
                raise LogFormatError(f"column {key} must have shape (N,) = ({n},),"
                                     f" got {arr.shape}")
            frame[key] = arr
    ordered = [c for c in CANONICAL_COLUMNS if c in frame]
    ordered += [c for c in frame if c not in CANONICAL_COLUMNS]
    out: dict[str, np.ndarray] = {}
    for name in ordered:
        g = CANONICAL_COLUMNS.get(name)
        if g is None:
            out[name] = frame[name]
            continue
        col = frame[name].astype(float, copy=False)
        if g.name == "counts":
            if not np.all(np.isfinite(col) & (col == np.round(col))):
                raise LogFormatError(f"column {name} must hold integer encoder counts")
            out[name] = col.astype(np.int64)
            continue
        bad = ~np.isfinite(col)
        if g.blanks:
            bad &= ~np.isnan(col)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise LogFormatError(f"column {name} has a non-finite value at sample {i}")
        out[name] = col
    _check_time(out["t"], "log")
    _check_tracker_rows(out, "log")
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class ExperimentLog:
    """One experiment (simulated or recorded): a sample table and its metadata.

    Parameters
    ----------
    data : pandas.DataFrame
        One row per sample, canonical columns (:data:`CANONICAL_COLUMNS`) in SI units, plus any
        extra columns. Must contain a strictly increasing time column ``t`` [s].
    meta : dict
        Sidecar metadata (see ``docs/log-format.md``).

    Notes
    -----
    Use :meth:`read` and :meth:`from_arrays` to build logs; both validate their input. The
    dataclass is frozen, but the DataFrame is not copied: treat it as read-only.
    """

    data: pd.DataFrame
    meta: dict

    def __post_init__(self) -> None:
        if "t" not in self.data.columns:
            raise LogFormatError("log has no time column 't'")

    # ---- construction ----------------------------------------------------------------------

    @classmethod
    def from_arrays(cls, t: np.ndarray, *, meta: Mapping[str, Any] | None = None,
                    **columns: np.ndarray) -> ExperimentLog:
        """Build a log from arrays (for producers: the simulator, the rig loop).

        Parameters
        ----------
        t : array_like, shape (N,)
            Sample times [s], strictly increasing.
        meta : mapping, optional
            Metadata merged over the defaults (``source`` "recorded" unless given; ``rig``
            "unknown"; ``sample_rate_hz`` from the median time step; ``created`` now). Extra
            columns' units may be given in ``meta["units"]``.
        **columns : array_like
            Either a group name with an ``(N, 3)`` array (``p_cmd``, ``p_meas``, ``q``, ``qd``,
            ``counts``, ``q_ref``, ``tau``, ``cam``, ``q_true``; ``cam`` may hold NaN rows where
            the tracker has no sample), a single canonical column with shape (N,) (``q_1``),
            or an extra column with shape (N,). All values in SI units.

        Returns
        -------
        ExperimentLog

        Raises
        ------
        LogFormatError
            If a shape does not match, time is not strictly increasing and finite, a group and
            one of its columns are both given, or ``meta`` is malformed.

        See Also
        --------
        write_arrays : the same log written to a file without building the DataFrame.
        """
        import pandas as pd

        cols = _validated_columns(t, columns)
        return cls(pd.DataFrame(cols), _complete_meta(dict(meta or {}), cols, "log"))

    @classmethod
    def read(cls, path: str | Path, mapping: Mapping[str, str] | None = None,
             units: Mapping[str, str] | None = None, *,
             require: Iterable[str] = ("t",), counts_to_m: float = DEFAULT_COUNTS_TO_M,
             drop_bad_rows: bool = False, check_units: bool = True,
             allow_incomplete: bool = False) -> ExperimentLog:
        """Read a softarm log, or import a log recorded by other software.

        Parameters
        ----------
        path : str or Path
            ``NAME.csv`` (or ``NAME``, or ``NAME.json``); the sidecar ``NAME.json`` is read when
            it exists; or ``NAME.parquet`` (its metadata is in the file). A bare ``NAME`` is
            ``NAME.csv`` if that exists, else ``NAME.parquet`` (:func:`find_log`).
        mapping : mapping of str to str, optional
            Their column name -> canonical name, e.g. ``{"time_ms": "t", "P1": "p_cmd_1"}``.
            Keys may be the full header cell or the name without its ``[unit]`` or ``_unit``.
        units : mapping of str to str, optional
            Unit of their columns (keys as in ``mapping``), e.g. ``{"time_ms": "ms",
            "P1": "kPa", "enc1": "counts", "l1": "mm"}``; supported units in :data:`UNITS`.
            Takes precedence over ``_unit`` suffixes; must agree with ``[unit]`` headers and
            the sidecar.
        require : iterable of str
            Column groups the caller needs (``"t"`` is always required), e.g.
            ``("t", "p_cmd", "q")`` for identification, ``("t", "q", "cam")`` for validation.
        counts_to_m : float
            Length per encoder count [m/count] for columns declared in ``counts`` (lengths) or
            ``counts/s`` (velocities). Default: :data:`DEFAULT_COUNTS_TO_M`.
        drop_bad_rows : bool
            If True, rows with bad cells are skipped, counted and reported (a warning and
            ``meta["skipped_rows"]``); otherwise the first bad row raises.
        check_units : bool
            Check that the values are plausible in their declared units (sidecar units
            included; a sidecar declaring the SI unit of a canonical column is trusted, as
            the writer always writes SI).
        allow_incomplete : bool
            Read a log whose writer did not close it (a run killed or crashed: the sidecar
            says ``"complete": false``, or a rig-loop log with ``tick`` and ``stop`` columns
            has no sidecar): the rows up to the last flush are returned (a cut last line is
            dropped), ``meta["complete"]`` is False and ``meta["incomplete"]`` says why.
            Without it such a log raises :class:`LogFormatError`.

        Returns
        -------
        ExperimentLog
            Canonical columns converted to SI (float64; ``counts_*`` int64; a float32 Parquet
            log's values widened exactly, ``meta["precision"]`` says ``"float32"``), extras
            passed through (numeric where every cell is a number, else text).

        Raises
        ------
        LogFormatError
            On any malformed input, naming file, column and line, and on an incomplete log
            unless ``allow_incomplete``.
        """
        return _Reader(Path(path), mapping or {}, units or {}, tuple(require), counts_to_m,
                       drop_bad_rows, check_units, allow_incomplete).read()

    # ---- output ----------------------------------------------------------------------------

    def write(self, path: str | Path, format: str | None = None, *,
              precision: str = "float64") -> tuple[Path, Path | None]:
        """Write the log: ``NAME.csv`` and its sidecar ``NAME.json``, or ``NAME.parquet``.

        Parameters
        ----------
        path : str or Path
            ``NAME.csv``, ``NAME.parquet`` or ``NAME``; parent folders are created.
        format : {"csv", "parquet"}, optional
            The on-disk format (:data:`LOG_FORMATS`). Default: from the suffix of ``path``
            (CSV for a bare ``NAME``). A suffix that names the other format is an error.
        precision : {"float64", "float32"}
            Storage type of the float columns other than ``t`` (:data:`LOG_PRECISIONS`);
            float32 only for Parquet. ``t`` is always float64, integer and boolean columns keep
            their type. Recorded in the metadata as ``precision``.

        Returns
        -------
        (Path, Path or None)
            The data file and the sidecar (None for Parquet: its metadata is in the file).

        Raises
        ------
        ValueError
            If ``format`` or ``precision`` is unknown, ``format`` contradicts the suffix of
            ``path``, or float32 is asked for a CSV log.

        Notes
        -----
        CSV: floats are written at shortest round-trip precision (by Arrow's C++ formatter), so
        :meth:`read` returns the same float64 values bit for bit; NaN (no tracker sample) is a
        blank cell. Parquet stores the values themselves: float64 bit for bit, or each float
        column but ``t`` rounded to the nearest float32 (relative error <= 2**-24 = 6e-8;
        :meth:`read` returns them widened to float64, exactly the float32 values). float32
        suits signals with fewer than ~7 significant digits of content (every measured and
        simulated signal of the rig); an extra column such as an absolute timestamp is not
        one: write such a log as float64.
        """
        return _write_log(_frame_columns(self.data), self.meta, path, format, precision,
                          frame=self.data)

    def to_pandas(self) -> pd.DataFrame:
        """Return a copy of the sample table (N rows, SI units)."""
        return self.data.copy()

    # ---- accessors -------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.data)

    def has(self, group: str) -> bool:
        """Whether every column of ``group`` (e.g. ``"q"``, ``"cam"``) is present."""
        return all(c in self.data.columns for c in _group(group).columns)

    def group(self, group: str) -> np.ndarray:
        """Columns of one group as an array.

        Parameters
        ----------
        group : str
            A group name of :data:`COLUMN_GROUPS`.

        Returns
        -------
        numpy.ndarray, shape (N, 3) (or (N,) for ``"t"``)
            Values in the group's SI unit (a copy).
        """
        g = _group(group)
        missing = [c for c in g.columns if c not in self.data.columns]
        if missing:
            raise LogFormatError(f"log has no column {', '.join(map(repr, missing))}"
                                 f" (group '{group}')")
        if g.name == "t":
            return self.data["t"].to_numpy(dtype=float, copy=True)
        dtype = np.int64 if g.name == "counts" else float
        return self.data[list(g.columns)].to_numpy(dtype=dtype, copy=True)

    @property
    def t(self) -> np.ndarray:
        """Sample times [s], shape (N,)."""
        return self.group("t")

    @property
    def q(self) -> np.ndarray:
        """Measured elongations [m], shape (N, 3)."""
        return self.group("q")

    @property
    def qd(self) -> np.ndarray:
        """Elongation rates [m/s], shape (N, 3)."""
        return self.group("qd")

    @property
    def p_cmd(self) -> np.ndarray:
        """Commanded pressures [Pa], shape (N, 3)."""
        return self.group("p_cmd")

    @property
    def p_meas(self) -> np.ndarray:
        """Measured pressures [Pa], shape (N, 3)."""
        return self.group("p_meas")

    @property
    def sample_rate_hz(self) -> float:
        """Nominal sample rate [Hz] from the metadata."""
        return float(self.meta["sample_rate_hz"])

    def camera(self) -> tuple[np.ndarray, np.ndarray]:
        """Tracker samples: the rows whose tracker cells are not blank.

        Returns
        -------
        t_cam : numpy.ndarray, shape (M,)
            Log time of each tracker sample [s].
        xyz : numpy.ndarray, shape (M, 3)
            Tracker positions [m] in the tracker frame.
        """
        xyz = self.group("cam")
        rows = ~np.isnan(xyz).any(axis=1)
        return self.t[rows], xyz[rows]


# --------------------------------------------------------------------------------------------
# helpers shared by reader and writer


def _group(name: str) -> ColumnGroup:
    try:
        return _GROUPS[name]
    except KeyError:
        raise ValueError(f"unknown column group {name!r}; known: {', '.join(_GROUPS)}") from None


def _paths(path: Path) -> tuple[Path, Path]:
    if path.suffix == ".json":
        return path.with_suffix(".csv"), path
    if path.suffix == "":
        path = path.with_suffix(".csv")
    return path, path.with_suffix(".json")


def _resolve(path: Path) -> tuple[Path, Path | None, str]:
    """(data file, sidecar or None, format) that ``path`` names (see :func:`find_log`)."""
    if path.suffix == ".parquet":
        return path, None, "parquet"
    if path.suffix == "":
        csv_path, parquet = path.with_suffix(".csv"), path.with_suffix(".parquet")
        if parquet.is_file() and not csv_path.is_file():
            return parquet, None, "parquet"
    csv_path, json_path = _paths(path)
    return csv_path, json_path, "csv"


def study_log_precision(log_format: str, log_precision: str | None = None) -> str:
    """The storage precision of a study's run logs (``softarm paper``, ``track``, ``study``).

    Parameters
    ----------
    log_format : {"parquet", "csv"}
    log_precision : {"float32", "float64"} or None
        None: float32 for Parquet (the study outputs' default; docs/log-format.md says why it
        loses nothing the rig resolves), float64 for CSV.

    Returns
    -------
    str
        ``"float32"`` or ``"float64"``.

    Raises
    ------
    ValueError
        For an unknown format or precision, or float32 with CSV.
    """
    if log_format not in LOG_FORMATS:
        raise ValueError(f"log format must be one of {', '.join(LOG_FORMATS)}, got"
                         f" {log_format!r}")
    if log_precision is None:
        return "float32" if log_format == "parquet" else "float64"
    if log_precision not in LOG_PRECISIONS:
        raise ValueError(f"log precision must be one of {', '.join(LOG_PRECISIONS)}, got"
                         f" {log_precision!r}")
    if log_format == "csv" and log_precision != "float64":
        # read by API callers (the keywords) and on the command line (the options) alike
        raise ValueError(f"log_precision={log_precision!r} (--log-precision {log_precision})"
                         " needs log_format='parquet' (--log-format parquet): CSV logs are"
                         " always float64 (bit-exact text)")
    return log_precision


def find_log(path: str | Path) -> Path | None:
    """The data file of the log ``path`` names, or None when there is none.

    ``NAME.csv`` and ``NAME.parquet`` name themselves, ``NAME.json`` its CSV, and a bare
    ``NAME`` is ``NAME.csv`` when it exists, else ``NAME.parquet``.
    """
    data, _, _ = _resolve(Path(path))
    return data if data.is_file() else None


def log_stem(path: str | Path) -> str:
    """The log's name without its suffix (``runs/AP-F-1.parquet`` -> ``AP-F-1``)."""
    p = Path(path)
    return p.stem if p.suffix in (".csv", ".json", ".parquet") else p.name


def _needs_quotes(name: str) -> bool:
    return any(ch in name for ch in ',"\r\n') or name != name.strip()


def _arrow_array(values: np.ndarray, valid: np.ndarray | None = None):
    """A pyarrow array of a 1-D numpy array; ``valid`` (bool, optional) marks the non-null cells.

    Numeric and boolean arrays are wrapped from their buffers: ``pyarrow.array`` on a numpy
    array imports pandas (its pandas shim checks every input for a categorical), ~0.3 s of
    CPU that a log writer does not need. Other dtypes go through ``pyarrow.array``.
    """
    import pyarrow as pa

    values = np.asarray(values)
    if values.dtype.kind not in "fiub" or not values.dtype.isnative:
        return pa.array(values, mask=None if valid is None else ~valid)
    values = np.ascontiguousarray(values)
    data = np.packbits(values, bitorder="little") if values.dtype.kind == "b" else values
    mask = None
    if valid is not None and not valid.all():
        mask = pa.py_buffer(np.packbits(valid, bitorder="little"))
    return pa.Array.from_buffers(pa.from_numpy_dtype(values.dtype), values.size,
                                 [mask, pa.py_buffer(data)])


def _arrow_text(text: str):
    """A pyarrow string scalar (``pyarrow.scalar`` imports pandas, see `_arrow_array`)."""
    import pyarrow as pa

    raw = text.encode("utf-8")
    offsets = np.array([0, len(raw)], dtype=np.int32)
    return pa.Array.from_buffers(pa.string(), 1, [None, pa.py_buffer(offsets),
                                                  pa.py_buffer(raw)])[0]


def _arrow_bools(arr) -> np.ndarray:
    """A pyarrow boolean array without nulls as a numpy bool array (read from its bitmap:
    ``to_numpy`` imports pandas, see `_arrow_array`)."""
    bits = np.unpackbits(np.frombuffer(arr.buffers()[1], dtype=np.uint8), bitorder="little")
    return bits[arr.offset:arr.offset + len(arr)].astype(bool)


def _frame_columns(data: "pd.DataFrame") -> dict:
    """A DataFrame's columns as numpy arrays (what the writers take)."""
    return {c: data[c].to_numpy() for c in data.columns}


def _write_csv(columns: Mapping[Any, np.ndarray], path: Path, *,
               frame: "pd.DataFrame | None" = None) -> None:
    """The CSV table, formatted by Arrow (C++): shortest round-trip floats, NaN blank.

    Floats that print as integers get a ``.0`` (as Python's repr writes them), so that an
    extra float column reads back as floats, not integers; booleans are ``True``/``False``.
    A table with text cells or names that need quoting goes through pandas instead.

    Parameters
    ----------
    columns : mapping of column name -> numpy.ndarray, shape (N,)
        The table, in column order.
    path : Path
        The CSV file.
    frame : pandas.DataFrame, optional
        The DataFrame ``columns`` come from (`_frame_columns`), if any: its dtypes decide
        which columns are numeric, and it writes the pandas fallback. Without it the fallback
        builds one (pandas is imported only then).
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pacsv

    names = list(columns)
    kinds = [(frame[c] if frame is not None else np.asarray(columns[c])).dtype.kind
             for c in names]
    if any(k not in "fiub" for k in kinds) or any(_needs_quotes(str(c)) for c in names):
        # text cells need quoting, which Arrow applies to every string cell
        if frame is None:
            import pandas as pd

            frame = pd.DataFrame(dict(columns))
        frame.to_csv(path, index=False, na_rep="", lineterminator="\n")
        return
    arrays = []
    for c, kind in zip(names, kinds):
        values = np.asarray(columns[c])
        if kind == "f":
            # NaN -> null -> blank cell; the cast is Arrow's shortest round-trip formatter
            values = values.astype(np.float64, copy=False)
            text = pc.cast(_arrow_array(values, valid=~np.isnan(values)), pa.string())
            # Arrow writes 3.0 as "3" (and 1e16 as "1e+16"): the cells that are all digits
            # get their ".0". Only a finite whole number can print so; most columns hold
            # none, and the pattern is matched on the few that are (it costs as much as the
            # cast itself on a whole column).
            whole = np.flatnonzero(np.isfinite(values) & (values == np.floor(values)))
            if whole.size:
                digits = pc.match_substring_regex(pc.take(text, _arrow_array(whole)),
                                                  r"^-?[0-9]+$")
                integral = np.zeros(values.size, dtype=bool)
                integral[whole[_arrow_bools(digits)]] = True
                text = pc.if_else(_arrow_array(integral), pc.binary_join_element_wise(
                    text, _arrow_text(".0"), _arrow_text("")), text)
        elif kind == "b":
            text = pc.if_else(_arrow_array(values.astype(bool, copy=False)),
                              _arrow_text("True"), _arrow_text("False"))
        else:
            text = _arrow_array(values)
        arrays.append(text)
    table = pa.Table.from_arrays(arrays, names=[str(c) for c in names])
    with open(path, "wb") as fh:
        fh.write((",".join(map(str, names)) + "\n").encode("utf-8"))
        pacsv.write_csv(table, fh, pacsv.WriteOptions(include_header=False,
                                                      quoting_style="none"))


#: zstd level of Parquet logs. Measured on the 12 runs of `softarm paper` (float32 / float64
#: totals, write CPU): level 1 13.96 / 33.96 MB, level 3 13.72 / 33.60 MB (0.21 / 0.30 s),
#: level 9 13.40 / 33.43 MB (2 % / 0.5 % smaller for 1.5x the CPU), level 19 12.6 / 32.4 MB
#: at 18-30x the CPU; see docs/log-format.md.
_PARQUET_ZSTD_LEVEL = 3


def _write_parquet(columns: Mapping[Any, np.ndarray], meta: dict, path: Path,
                   precision: str = "float64") -> None:
    """The table (column name -> numpy array of shape (N,), in column order) as Parquet,
    with the metadata (JSON) in the schema metadata.

    Float columns with few distinct values (quantised pressure readings, flags) are
    dictionary-encoded; the other float columns use byte-stream-split, which lets zstd
    compress the sign/exponent bytes of smooth signals (a third smaller than plain); integer
    columns (encoder counts) use delta encoding, small steps between samples. With
    ``precision="float32"`` the float columns other than ``t`` are cast to float32.
    Written to a temporary name and renamed, so a reader never sees half a file.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays, dictionary, encoding = [], [], {}
    n = len(next(iter(columns.values()), ()))
    for c, values in columns.items():
        values = np.asarray(values)
        name = str(c)
        kind = values.dtype.kind
        if kind == "O":
            arrays.append(pa.array(values, from_pandas=True))
            dictionary.append(name)
            continue
        if kind == "f" and precision == "float32" and name != "t":
            values = values.astype(np.float32)   # round to nearest (IEEE), NaN stays NaN
        arrays.append(_arrow_array(values))
        if kind in "iu":
            encoding[name] = "DELTA_BINARY_PACKED"   # counts: 6x smaller than a dictionary
        elif kind in "fb" and np.unique(values).size <= max(n // 4, 1):
            dictionary.append(name)
        elif kind == "f":
            encoding[name] = "BYTE_STREAM_SPLIT"
    table = pa.Table.from_arrays(arrays, names=[str(c) for c in columns])
    table = table.replace_schema_metadata(
        {PARQUET_META_KEY: json.dumps(meta, default=_json_default)})
    tmp = path.with_name(path.name + ".tmp")
    try:
        pq.write_table(table, tmp, compression="zstd", compression_level=_PARQUET_ZSTD_LEVEL,
                       use_dictionary=dictionary or False, column_encoding=encoding or None)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)   # a failed write leaves no half file behind


def _write_log(columns: Mapping[Any, np.ndarray], meta: Mapping[str, Any], path, format,
               precision: str, *, frame: "pd.DataFrame | None" = None) -> tuple[Path, Path | None]:
    """:meth:`ExperimentLog.write` of a table given as column name -> numpy array (`frame`:
    the DataFrame the columns come from, if any; see `_write_csv`)."""
    path = Path(path)
    suffix_format = _SUFFIX_FORMAT.get(path.suffix)
    if format is None:
        format = suffix_format or "csv"
    if format not in LOG_FORMATS:
        raise ValueError(f"log format must be one of {', '.join(LOG_FORMATS)}, got"
                         f" {format!r}")
    if suffix_format is not None and suffix_format != format:
        raise ValueError(f"{path}: the suffix says {suffix_format}, format= says {format}")
    if precision not in LOG_PRECISIONS:
        raise ValueError(f"log precision must be one of {', '.join(LOG_PRECISIONS)}, got"
                         f" {precision!r}")
    if format == "csv" and precision != "float64":
        raise ValueError(f"{path}: a CSV log is always float64 (bit-exact text); float32"
                         " is for Parquet logs")
    ext = ".parquet" if format == "parquet" else ".csv"
    if path.suffix in ("", ".json"):
        path = path.with_suffix(ext)
    elif format == "parquet" and suffix_format is None:
        path = path.with_name(path.name + ext)   # the reader knows Parquet by its suffix
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = _complete_meta(dict(meta), columns, str(path))
    meta["precision"] = precision   # what this file stores, whatever the log was read from
    if format == "parquet":
        _write_parquet(columns, meta, path, precision)
        return path, None
    json_path = path.with_suffix(".json")
    _write_csv(columns, path, frame=frame)
    json_path.write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
    return path, json_path


def write_arrays(path: str | Path, t: np.ndarray, columns: Mapping[str, Any], *,
                 meta: Mapping[str, Any] | None = None, format: str | None = None,
                 precision: str = "float64") -> tuple[Path, Path | None]:
    """Write a log from arrays without building a DataFrame (pandas is not imported).

    The same as ``ExperimentLog.from_arrays(t, meta=meta, **columns).write(path, format,
    precision=precision)``, file for file (only ``created`` differs, the time of writing),
    with the same checks and errors: the producers' writer (`TrackingResult.save`). A
    table with columns that are neither numeric nor boolean, or with names that need
    quoting in CSV, is written through pandas as before.

    Parameters
    ----------
    path : str or Path
        As :meth:`ExperimentLog.write`.
    t : array_like, shape (N,)
        Sample times [s], strictly increasing.
    columns : mapping of str to array_like
        As the ``**columns`` of :meth:`ExperimentLog.from_arrays` (a mapping, so that no
        column name can clash with a keyword here).
    meta : mapping, optional
        As in :meth:`ExperimentLog.from_arrays`.
    format : {"csv", "parquet"}, optional
        As :meth:`ExperimentLog.write`.
    precision : {"float64", "float32"}
        As :meth:`ExperimentLog.write`.

    Returns
    -------
    (Path, Path or None)
        The data file and the sidecar (None for Parquet).

    Raises
    ------
    LogFormatError
        As :meth:`ExperimentLog.from_arrays`.
    ValueError
        As :meth:`ExperimentLog.write`.
    """
    cols = _validated_columns(t, columns)
    meta = _complete_meta(dict(meta or {}), cols, "log")
    if not all(_plain_dtype(v.dtype) for v in cols.values()):
        # pandas may store such a column differently (text, dates): let it (the log that
        # from_arrays would build, from the columns already checked: any name, even "meta")
        import pandas as pd

        return ExperimentLog(pd.DataFrame(cols), meta).write(path, format, precision=precision)
    return _write_log(cols, meta, path, format, precision)


def _plain_dtype(dtype: np.dtype) -> bool:
    """Whether a DataFrame stores a column of this dtype as is (numeric or boolean, native
    byte order, no float16), so that the array writer writes what pandas would have."""
    return (dtype.kind in "iub" or dtype in (np.float32, np.float64)) and dtype.isnative


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    raise TypeError(f"metadata value of type {type(obj).__name__} is not JSON-serialisable")


def _median_rate(t: np.ndarray) -> float | None:
    if t.size < 2:
        return None
    # 12 significant digits hide the rounding of t = k / fs without hiding a real mismatch.
    return float(f"{1.0 / float(np.median(np.diff(t))):.12g}")


def _complete_meta(meta: dict, data: Mapping, where: str) -> dict:
    """Fill defaults and check the metadata keys the format defines.

    ``data``: the table, a DataFrame or a mapping of column name -> array (its keys in order
    are the columns; ``t`` sets the default sample rate).
    """
    out: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION, "rig": "unknown"}
    out.update(meta)
    out["format"], out["format_version"] = FORMAT, FORMAT_VERSION
    if out.setdefault("source", "recorded") not in _SOURCES:
        raise LogFormatError(f"{where}: meta 'source' must be one of {_SOURCES},"
                             f" got {out['source']!r}")
    if out["source"] == "simulated":
        out.setdefault("seed", None)
    out.setdefault("softarm_version", __version__)
    if out.get("sample_rate_hz") is None:
        out["sample_rate_hz"] = _median_rate(np.asarray(data["t"], dtype=float))
    else:
        _check_rate_value(out["sample_rate_hz"], where)
    out.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    given_units = dict(out.get("units") or {})
    out["units"] = {c: (CANONICAL_COLUMNS[c].unit if c in CANONICAL_COLUMNS
                        else given_units.get(c, "")) for c in data}
    out.setdefault("extra", {})
    if not isinstance(out["extra"], dict):
        raise LogFormatError(f"{where}: meta 'extra' must be a dict, got"
                             f" {type(out['extra']).__name__}")
    return out


def _check_rate_value(rate, where: str) -> None:
    if isinstance(rate, bool) or not isinstance(rate, (int, float, np.integer, np.floating)):
        raise LogFormatError(f"{where}: meta 'sample_rate_hz' must be a number [Hz], got"
                             f" {type(rate).__name__} {rate!r}")
    if not (math.isfinite(rate) and rate > 0):
        raise LogFormatError(f"{where}: meta 'sample_rate_hz' must be a finite rate > 0 Hz,"
                             f" got {rate!r}")


def _json_depth(obj, limit: int) -> int:
    """Nesting depth of a parsed JSON value, stopping at ``limit`` + 1 (iterative)."""
    stack = [(obj, 1)]
    deepest = 0
    while stack:
        o, d = stack.pop()
        deepest = max(deepest, d)
        if d > limit:
            return d
        if isinstance(o, dict):
            stack.extend((v, d + 1) for v in o.values())
        elif isinstance(o, list):
            stack.extend((v, d + 1) for v in o)
    return deepest


def _check_time(t: np.ndarray, where: str, line_of=lambda i: i + 2) -> None:
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise LogFormatError(f"column 't' in {where} line {line_of(i)} is not finite")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise LogFormatError(f"column 't' in {where} line {line_of(i)} is not strictly"
                             f" increasing: {t[i]!r} after {t[i - 1]!r}")


def _check_tracker_rows(data: Mapping, where: str, at=lambda i: f"line {i + 2}") -> None:
    """``data``: a DataFrame or a mapping of column name -> array; the tracker columns are
    floats (NaN = blank) in both."""
    cols = [c for c in _GROUPS["cam"].columns if c in data]
    if not cols:
        return
    blank = np.column_stack([np.isnan(np.asarray(data[c], dtype=float)) for c in cols])
    partial = blank.any(axis=1) & ~blank.all(axis=1)
    if partial.any():
        i = int(np.flatnonzero(partial)[0])
        given = [c for c, b in zip(cols, blank[i]) if not b]
        raise LogFormatError(f"{where} {at(i)}: tracker row is partly blank"
                             f" ({', '.join(given)} given, the others blank)")


# --------------------------------------------------------------------------------------------
# the reader


@dataclasses.dataclass
class _Column:
    raw: str  # header cell as written
    name: str  # canonical or extra name after mapping
    unit: str | None  # normalised declared unit, None = undeclared
    unit_from: str  # "argument" | "header" | "suffix" | "sidecar" | "default"


class _Reader:
    """State of one :meth:`ExperimentLog.read` call (kept apart so that read() stays short)."""

    def __init__(self, path, mapping, units, require, counts_to_m, drop_bad_rows, check_units,
                 allow_incomplete=False):
        self.allow_incomplete = allow_incomplete
        self.incomplete: str | None = None
        self.csv_path, self.json_path, self.kind = _resolve(path)
        self.where = str(self.csv_path)
        #: where the metadata lives (the sidecar, or the Parquet file itself)
        self.meta_where = str(self.json_path or self.csv_path)
        self.mapping = dict(mapping)
        self.units = dict(units)
        self.require = ("t",) + tuple(g for g in require if g != "t")
        for g in self.require:
            _group(g)
        if not (counts_to_m > 0 and math.isfinite(counts_to_m)):
            raise ValueError(f"counts_to_m must be a positive length per count in m,"
                             f" got {counts_to_m!r}")
        self.counts_to_m = float(counts_to_m)
        self.drop_bad_rows = drop_bad_rows
        self.check_units = check_units
        self.bad: dict[int, str] = {}  # row index -> first reason

    # ---- steps -----------------------------------------------------------------------------

    def read(self) -> ExperimentLog:
        sidecar = self.read_sidecar()
        if sidecar is not None and sidecar.get("complete") is False:
            self.incomplete = (f"{self.meta_where} says \"complete\": false: its writer never"
                               " closed it (the run was killed or crashed)")
        self.has_sidecar = sidecar is not None
        header, cells = self.read_table()
        if self.incomplete is not None and not self.allow_incomplete:
            raise LogFormatError(f"incomplete log: {self.incomplete}; pass allow_incomplete=True"
                                 " to read the rows up to the last flush")
        columns = self.resolve_columns(header, sidecar)
        self.check_required(columns)
        data = self.convert(columns, cells)
        t = data["t"].to_numpy()
        self.mark_time(t)
        keep = np.ones(len(data), dtype=bool)
        if self.bad:
            rows = sorted(self.bad)
            if not self.drop_bad_rows:
                raise LogFormatError(self.bad[rows[0]])
            keep[rows] = False
            data = data[keep].reset_index(drop=True)
            lines = [self.number(r) for r in rows]
            shown = "; ".join(self.bad[r] for r in rows[:3])
            warnings.warn(f"{self.where}: skipped {len(rows)} bad row(s) at {self.word}s"
                          f" {_line_list(lines)} (first: {shown})", stacklevel=3)
        if data.empty:
            raise LogFormatError(f"{self.where} has no valid data rows")
        self.check_tracker(data, keep)
        if self.check_units:
            self.check_plausible(columns, data)
        meta = self.build_meta(sidecar, columns, data)
        if self.bad:
            rows = sorted(self.bad)
            meta["skipped_rows"] = {"count": len(rows),
                                    f"{self.word}s": [self.number(r) for r in rows],
                                    "reasons": [self.bad[r] for r in rows]}
        if self.incomplete is not None:
            meta["complete"] = False
            meta["incomplete"] = self.incomplete
        return ExperimentLog(data, meta)

    # rows are named as an editor shows them: CSV line (header = line 1), Parquet row (1-based)
    @property
    def word(self) -> str:
        return "row" if self.kind == "parquet" else "line"

    def number(self, i: int) -> int:
        return i + 1 if self.kind == "parquet" else i + 2

    def at(self, i: int) -> str:
        return f"{self.word} {self.number(i)}"

    def read_sidecar(self) -> dict | None:
        if self.kind == "parquet":
            return self.read_parquet_meta()
        if not self.json_path.exists():
            return None
        where = str(self.json_path)
        text = decode_utf8(self.json_path.read_bytes(), where, LogFormatError)
        return self.check_sidecar(text, where)

    def read_parquet_meta(self) -> dict | None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.csv_path.exists():
            raise FileNotFoundError(f"log file {self.where} does not exist")
        try:
            self.table = pq.read_table(self.csv_path)
        except (pa.ArrowException, OSError) as exc:
            raise LogFormatError(f"{self.where}: not a readable Parquet file ({exc})") from None
        raw = (self.table.schema.metadata or {}).get(PARQUET_META_KEY.encode())
        if raw is None:   # a Parquet table from other software: no metadata, like a bare CSV
            return None
        where = f"{self.where} (schema metadata {PARQUET_META_KEY!r})"
        return self.check_sidecar(decode_utf8(raw, where, LogFormatError), where)

    def check_sidecar(self, text: str, where: str) -> dict:
        try:
            meta = json.loads(text)
        except json.JSONDecodeError as exc:
            raise LogFormatError(f"{where} line {exc.lineno}: not valid JSON"
                                 f" ({exc.msg})") from None
        except RecursionError:
            raise LogFormatError(f"{where}: JSON nested too deeply (more than"
                                 f" {_MAX_SIDECAR_DEPTH} levels)") from None
        if not isinstance(meta, dict):
            raise LogFormatError(f"{where}: sidecar must be a JSON object")
        if _json_depth(meta, _MAX_SIDECAR_DEPTH) > _MAX_SIDECAR_DEPTH:
            raise LogFormatError(f"{where}: JSON nested too deeply (more than"
                                 f" {_MAX_SIDECAR_DEPTH} levels)")
        if meta.get("format") != FORMAT:
            raise LogFormatError(f"{where}: unknown format {meta.get('format')!r}"
                                 f" (expected {FORMAT!r})")
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise LogFormatError(f"{where}: unknown format_version {version!r}"
                                 f" (this softarm reads version {FORMAT_VERSION})")
        units = meta.get("units", {})
        if not isinstance(units, dict) or not all(isinstance(u, str) for u in units.values()):
            raise LogFormatError(f"{where}: 'units' must map column names to unit strings")
        for key in ("rig", "source", "created", "softarm_version"):
            if key in meta and meta[key] is not None and not isinstance(meta[key], str):
                raise LogFormatError(f"{where}: {key!r} must be a string, got"
                                     f" {type(meta[key]).__name__}")
        if "extra" in meta and not isinstance(meta["extra"], dict):
            raise LogFormatError(f"{where}: 'extra' must be a JSON object, got"
                                 f" {type(meta['extra']).__name__}")
        if "complete" in meta and not isinstance(meta["complete"], bool):
            raise LogFormatError(f"{where}: 'complete' must be true or false")
        if "precision" in meta and meta["precision"] not in LOG_PRECISIONS:
            raise LogFormatError(f"{where}: 'precision' must be one of"
                                 f" {', '.join(map(repr, LOG_PRECISIONS))}, got"
                                 f" {meta['precision']!r}")
        if meta.get("sample_rate_hz") is not None:
            _check_rate_value(meta["sample_rate_hz"], where)
        return meta

    def read_table(self) -> tuple[list[str], Any]:
        if self.kind == "parquet":
            return self.read_parquet_table()
        import pandas as pd

        if not self.csv_path.exists():
            raise FileNotFoundError(f"log file {self.where} does not exist")
        text = decode_utf8(self.csv_path.read_bytes(), self.where, LogFormatError, "utf-8-sig")
        header = next(csv.reader(io.StringIO(text, newline="")), None)
        if (not getattr(self, "has_sidecar", True) and header
                and {"tick", "stop"} <= {h.strip() for h in header}):
            self.incomplete = (f"{self.where} is a rig-loop log (tick and stop columns) without"
                               " its sidecar: the run never closed it (killed or crashed)")
        if self.incomplete is not None:
            if not self.allow_incomplete:
                return header or [], pd.DataFrame()
            if not text.endswith("\n"):
                # the writer was killed within a row: everything after the last newline is cut
                text = text[:text.rfind("\n") + 1]
        if not header or all(not h.strip() for h in header):
            raise LogFormatError(f"{self.where} is empty (expected a header of column names on"
                                 " line 1)")
        header = [h.strip() for h in header]
        if len(header) == 1 and any(sep in header[0] for sep in ";\t"):
            raise LogFormatError(f"{self.where} line 1: a single column {header[0]!r}; the format"
                                 " is comma-separated")
        for i, h in enumerate(header):
            if not h:
                raise LogFormatError(f"{self.where} line 1: column {i + 1} has no name")
            if h in header[:i]:
                raise LogFormatError(f"{self.where} line 1: column {h!r} appears twice")
        try:
            cells = pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False,
                                na_filter=False, skip_blank_lines=False)
        except pd.errors.ParserError as exc:
            raise LogFormatError(f"{self.where}: {_parser_message(exc)}") from None
        cells.columns = header
        # Trailing blank lines carry no data (editors add them); interior ones are bad rows.
        blank_row = cells.apply(lambda c: c.str.strip().eq("")).all(axis=1).to_numpy()
        n = len(cells)
        while n and blank_row[n - 1]:
            n -= 1
        cells = cells.iloc[:n]
        if n == 0:
            raise LogFormatError(f"{self.where} has a header but no data rows")
        for i in np.flatnonzero(blank_row[:n]):
            self.bad.setdefault(int(i), f"{self.where} line {i + 2} is blank")
        return header, cells

    def read_parquet_table(self):
        header = [str(h) for h in self.table.column_names]
        for i, h in enumerate(header):
            if not h.strip():
                raise LogFormatError(f"{self.where}: column {i + 1} has no name")
            if h in header[:i]:
                raise LogFormatError(f"{self.where}: column {h!r} appears twice")
        if self.table.num_rows == 0:
            raise LogFormatError(f"{self.where} has columns but no data rows")
        return header, self.table

    def lookup(self, table: Mapping[str, str], raw: str, bare: str, stem: str | None):
        for key in (raw, bare, stem):
            if key is not None and key in table:
                return key, table[key]
        return None, None

    def resolve_columns(self, header: list[str], sidecar: dict | None) -> list[_Column]:
        used_map, used_units = set(), set()
        side_units = (sidecar or {}).get("units", {})
        out: list[_Column] = []
        for raw in header:
            m = _HEADER_UNIT.match(raw)
            bare, header_unit = (m["name"], m["unit"].strip()) if m else (raw, None)
            stem, suffix = None, None
            if "_" in bare and bare not in CANONICAL_COLUMNS:
                s, _, u = bare.rpartition("_")
                if u in _SUFFIX_UNITS and s:
                    stem, suffix = s, u
            key, target = self.lookup(self.mapping, raw, bare, stem)
            if key is not None:
                used_map.add(key)
            if target is None:
                # 'p_cmd_1_kPa' is p_cmd_1 in kPa, but 'p_cmd_1_m' is just a name: a suffix
                # only counts as a unit when it is one for the quantity it would qualify.
                stem_group = CANONICAL_COLUMNS.get(stem) if header_unit is None else None
                if stem_group and _normalise_unit(stem_group.quantity, suffix) is not None:
                    target = stem
                else:
                    target = bare
            elif target not in CANONICAL_COLUMNS:
                close = difflib.get_close_matches(target, CANONICAL_COLUMNS, n=1, cutoff=0.8)
                if close:
                    raise LogFormatError(
                        f"mapping for column {raw!r} of {self.where}: {target!r} is not a"
                        f" canonical column; did you mean {close[0]!r}?")
            ukey, arg_unit = self.lookup(self.units, raw, bare, stem)
            if ukey is not None:
                used_units.add(ukey)
            declared = [(src, u) for src, u in (("argument", arg_unit), ("header", header_unit),
                                                ("sidecar", side_units.get(target)))
                        if u not in (None, "")]
            col = self.declare(raw, target, declared, suffix)
            out.append(col)
        for table, used, what in ((self.mapping, used_map, "mapping"),
                                  (self.units, used_units, "units")):
            for key in table:
                if key not in used:
                    close = difflib.get_close_matches(key, header, n=1, cutoff=0.6)
                    hint = f"; did you mean {close[0]!r}?" if close else ""
                    raise LogFormatError(f"{what} names column {key!r}, which is not in"
                                         f" {self.where}{hint}")
        names = [c.name for c in out]
        for i, name in enumerate(names):
            if name in names[:i]:
                others = [c.raw for c in out if c.name == name]
                raise LogFormatError(f"{self.where}: columns {', '.join(map(repr, others))}"
                                     f" all map to {name!r}")
        return out

    def declare(self, raw: str, target: str, declared, suffix: str | None) -> _Column:
        g = CANONICAL_COLUMNS.get(target)
        if g is None:  # extra column: the unit is only carried along
            unit = declared[0][1] if declared else ""
            return _Column(raw, target, unit, declared[0][0] if declared else "default")
        normalised = []
        for src, u in declared:
            nu = _normalise_unit(g.quantity, u)
            if nu is None:
                raise LogFormatError(
                    f"column {raw!r} in {self.where}: unit {u!r} ({src}) is not a {g.quantity}"
                    f" unit; supported: {', '.join(UNITS[g.quantity])}")
            normalised.append((src, nu))
        if len({u for _, u in normalised}) > 1:
            desc = ", ".join(f"{u!r} ({src})" for src, u in normalised)
            raise LogFormatError(f"column {raw!r} in {self.where}: conflicting units {desc}")
        if normalised:
            return _Column(raw, target, normalised[0][1], normalised[0][0])
        if suffix is not None:
            nu = _normalise_unit(g.quantity, suffix)
            if nu is not None:  # a suffix of another quantity is not a unit, just a name part
                return _Column(raw, target, nu, "suffix")
        return _Column(raw, target, None, "default")

    def check_required(self, columns: list[_Column]) -> None:
        present = {c.name for c in columns}
        for gname in self.require:
            g = _GROUPS[gname]
            missing = [c for c in g.columns if c not in present]
            if not missing:
                continue
            candidates = [c.raw for c in columns if c.name not in CANONICAL_COLUMNS]
            close = [(m, difflib.get_close_matches(m, candidates, n=1, cutoff=0.6))
                     for m in missing]
            guesses = [(m, c[0]) for m, c in close if c]
            if len(missing) == 1:
                msg = f"column {missing[0]!r} missing in {self.where}"
                if guesses:
                    msg += f"; did you mean {guesses[0][1]!r}?"
            else:
                msg = (f"columns {', '.join(map(repr, missing))} missing in {self.where}"
                       f" (required group {gname!r})")
                if guesses:
                    msg += f"; did you mean {', '.join(repr(c) for _, c in guesses)}?"
            if guesses:
                msg += (" (pass mapping={" + ", ".join(f"{c!r}: {m!r}" for m, c in guesses)
                        + "})")
            raise LogFormatError(msg)

    def convert(self, columns: list[_Column], cells) -> pd.DataFrame:
        import pandas as pd

        if self.kind == "parquet":
            return pd.DataFrame(self.convert_parquet(columns, cells))
        out: dict[str, Any] = {}
        required = {c for g in self.require for c in _GROUPS[g].columns}
        for j, col in enumerate(columns):
            text = cells.iloc[:, j].str.strip().to_numpy(dtype=object)
            g = CANONICAL_COLUMNS.get(col.name)
            if g is None:
                out[col.name] = _extra_values(text)
                continue
            values = self.parse_numbers(col, g, text, col.name in required)
            unit = col.unit or g.unit
            factor = _unit_factor(g.quantity, unit, self.counts_to_m)
            if g.name == "counts":
                ok = np.isfinite(values)
                huge = ok & (np.abs(np.where(ok, values, 0)) >= _COUNTS_LIMIT)
                for i in np.flatnonzero(huge):
                    self.bad.setdefault(int(i), f"column {_label(col)} in {self.where} line"
                                        f" {i + 2}: count {text[i]!r} is out of range (|counts|"
                                        f" < 2**53)")
                ok &= ~huge
                frac = ok & (values != np.round(values))
                for i in np.flatnonzero(frac):
                    self.bad.setdefault(int(i), f"column {_label(col)} in {self.where} line"
                                        f" {i + 2} is not an integer count: {text[i]!r}")
                values = np.where(ok & ~frac, values, 0).astype(np.int64)
            elif factor != 1.0:
                values = values * factor
            out[col.name] = values
        return pd.DataFrame(out)

    def convert_parquet(self, columns: list[_Column], table) -> dict[str, np.ndarray]:
        """Typed columns: canonical ones must be numeric; NaN and nulls are missing values."""
        import pyarrow as pa
        import pyarrow.compute as pc

        out: dict[str, np.ndarray] = {}
        required = {c for g in self.require for c in _GROUPS[g].columns}
        for j, col in enumerate(columns):
            arr = table.column(j)
            g = CANONICAL_COLUMNS.get(col.name)
            if g is None:
                values = arr.to_numpy()
                # a float32 log's extra columns come back as float64, as its canonical ones
                out[col.name] = values.astype(np.float64) if values.dtype.kind == "f" else values
                continue
            kind = arr.type
            if not (pa.types.is_integer(kind) or pa.types.is_floating(kind)):
                raise LogFormatError(f"column {_label(col)} in {self.where} must be numeric,"
                                     f" it is of type {kind}")
            name = _label(col)
            nulls = arr.is_null().to_numpy(zero_copy_only=False)
            if g.name == "counts" and pa.types.is_integer(kind) and not nulls.any():
                values = pc.cast(arr, pa.int64()).to_numpy()
                missing = np.zeros(values.size, dtype=bool)
            else:
                values = pc.cast(arr, pa.float64()).to_numpy(zero_copy_only=False)
                missing = nulls | np.isnan(values)
                for i in np.flatnonzero(np.isinf(values)):
                    self.bad.setdefault(int(i), f"column {name} in {self.where} {self.at(i)} is"
                                        f" not finite: {values[i]!r}")
                if g.name == "counts":
                    ok = np.isfinite(values)
                    huge = ok & (np.abs(np.where(ok, values, 0)) >= _COUNTS_LIMIT)
                    frac = ok & ~huge & (values != np.round(values))
                    for i in np.flatnonzero(huge | frac):
                        self.bad.setdefault(int(i), f"column {name} in {self.where}"
                                            f" {self.at(i)} is not an integer count below"
                                            f" 2**53: {values[i]!r}")
                    values = np.where(ok & ~huge & ~frac, values, 0).astype(np.int64)
            if not g.blanks:
                what = "required" if col.name in required else "present"
                for i in np.flatnonzero(missing):
                    self.bad.setdefault(int(i), f"column {name} in {self.where} {self.at(i)} is"
                                        f" missing (null or NaN); a {what} column must hold a"
                                        f" number on every row")
            if g.name != "counts":
                factor = _unit_factor(g.quantity, col.unit or g.unit, self.counts_to_m)
                if factor != 1.0:
                    values = values * factor
            out[col.name] = values
        return out

    def parse_numbers(self, col: _Column, g: ColumnGroup, text: np.ndarray,
                      required: bool) -> np.ndarray:
        import pandas as pd

        blank = text == ""
        nan_text = pd.Series(text).str.lower().isin(_NAN_TEXT).to_numpy()
        missing = blank | nan_text
        values = np.full(text.size, np.nan)
        syntax_ok = pd.Series(text, dtype=object).str.fullmatch(_NUMBER).fillna(False).to_numpy(
            dtype=bool)
        for i in np.flatnonzero(~missing & ~syntax_ok):
            self.bad.setdefault(int(i), f"column {_label(col)} in {self.where} line"
                                f" {i + 2} is not a number: {text[i]!r}")
        filled = np.flatnonzero(~missing & syntax_ok)
        # Python's float() (which numpy uses for str objects) is correctly rounded, so
        # written logs read back bit for bit; the syntax was checked above.
        values[filled] = np.asarray(text[filled], dtype=float)
        name = _label(col)
        for i in np.flatnonzero(np.isinf(values)):
            self.bad.setdefault(int(i), f"column {name} in {self.where} line {i + 2} is not"
                                f" finite: {text[i]!r}")
        if not g.blanks:
            what = "required" if required else "present"
            for i in np.flatnonzero(missing):
                kind = "blank" if blank[i] else f"NaN ({text[i]!r})"
                self.bad.setdefault(int(i), f"column {name} in {self.where} line {i + 2} is"
                                    f" {kind}; a {what} column must hold a number on every row")
        return values

    def mark_time(self, t: np.ndarray) -> None:
        if not self.bad and np.all(np.diff(t) > 0):
            return
        ok = np.ones(t.size, dtype=bool)
        ok[list(self.bad)] = False
        last, last_i = -np.inf, None
        # Running maximum over the rows kept so far: a row that goes back in time is bad.
        for i in np.flatnonzero(ok):
            if t[i] > last:
                last, last_i = t[i], i
            else:
                self.bad[int(i)] = (f"column 't' in {self.where} {self.at(i)} is not strictly"
                                    f" increasing: {t[i]!r} after {last!r} ({self.at(last_i)})")

    def check_tracker(self, data: pd.DataFrame, keep: np.ndarray) -> None:
        rows = np.flatnonzero(keep)
        _check_tracker_rows(data, self.where, at=lambda i: self.at(int(rows[i])))
        if "cam" in self.require and data[list(_GROUPS["cam"].columns)].isna().all(axis=None):
            raise LogFormatError(f"{self.where}: tracker columns x_cam, y_cam, z_cam are all blank")

    def check_plausible(self, columns: list[_Column], data: pd.DataFrame) -> None:
        for col in columns:
            g = CANONICAL_COLUMNS.get(col.name)
            # softarm's writer always declares canonical columns in SI: such a sidecar unit
            # is trusted; any other sidecar unit is checked like a guessed one
            if g is None or (col.unit_from == "sidecar" and col.unit == g.unit):
                continue
            unit = col.unit or g.unit
            factor = _unit_factor(g.quantity, unit, self.counts_to_m)
            values = data[col.name].to_numpy(dtype=float)
            label = _label(col)
            if g.name == "t":
                rate_check = _median_step_check(values, factor)
                if rate_check is not None:
                    step_raw, suggestion = rate_check
                    raise LogFormatError(
                        f"column {label} in {self.where}: median time step {step_raw!r}"
                        f" declared as {unit} looks like {suggestion}; declare the unit, e.g."
                        f" units={{{col.raw!r}: {suggestion!r}}} or a header"
                        f" '{col.name} [{suggestion}]'")
                continue
            lo, hi = g.plausible
            finite = values[np.isfinite(values)]
            if finite.size == 0 or unit.startswith("counts"):
                continue
            peak = float(np.max(np.abs(finite)))
            peak_raw = float(f"{peak / factor:.12g}")
            if (not math.isnan(hi) and peak > hi) or (not math.isnan(lo) and 0 < peak < lo):
                guess = _suggest_unit(g, peak_raw, self.counts_to_m)
                if guess:
                    how = f"look like {guess[0]}" + (f" (or {', '.join(guess[1:])})"
                                                     if len(guess) > 1 else "")
                else:
                    how = f"are implausible for {g.description}"
                raise LogFormatError(
                    f"column {label} in {self.where}: values up to {peak_raw!r} declared as"
                    f" {unit} {how}; declare the unit with units= or a '[unit]' header, or"
                    f" pass check_units=False")

    def build_meta(self, sidecar: dict | None, columns: list[_Column],
                   data: pd.DataFrame) -> dict:
        if sidecar:
            meta = dict(sidecar)
        else:
            # Without a sidecar the file's modification time is the best creation time known.
            mtime = _dt.datetime.fromtimestamp(self.csv_path.stat().st_mtime, _dt.timezone.utc)
            meta = {"source": "recorded", "created": mtime.isoformat(timespec="seconds")}
        meta.pop("skipped_rows", None)
        meta["units"] = {c.name: c.unit or "" for c in columns if c.name not in CANONICAL_COLUMNS}
        converted = {c.name: c.unit for c in columns
                     if c.name in CANONICAL_COLUMNS and c.unit not in (None, CANONICAL_COLUMNS[
                         c.name].unit)}
        meta = _complete_meta(meta, data, self.where)
        rate = _median_rate(data["t"].to_numpy())
        declared_rate = meta.get("sample_rate_hz")
        if sidecar and declared_rate and rate and abs(rate / declared_rate - 1) > _RATE_TOLERANCE:
            raise LogFormatError(f"{self.meta_where}: sample_rate_hz {declared_rate!r} does not"
                                 f" match the median time step of {self.where} ({rate!r} Hz)")
        if self.mapping:
            meta["imported_mapping"] = {c.raw: c.name for c in columns if c.raw != c.name}
        if converted:
            meta["converted_from_units"] = converted
        return meta


def _label(col: _Column) -> str:
    """How error messages name a column: as the user wrote it, with its canonical name."""
    return repr(col.raw) if col.raw == col.name else f"{col.raw!r} ({col.name})"


def _extra_values(text: np.ndarray) -> np.ndarray:
    """Extra columns pass through: integers, booleans or floats when every cell is one (blank
    cells make a float column NaN there), else the text as is."""
    import pandas as pd

    filled = text != ""
    strict = pd.Series(text[filled], dtype=object).str.fullmatch(_NUMBER).fillna(False)
    if not strict.all():
        if filled.all() and np.isin(text, ("True", "False")).all():
            return text == "True"
        return text
    if filled.all():
        try:
            return np.asarray(text, dtype=np.int64)
        except (ValueError, OverflowError):
            pass
        if np.isin(text, ("True", "False")).all():
            return text == "True"
    values = np.full(text.size, np.nan)
    try:
        values[filled] = np.asarray(text[filled], dtype=float)
    except ValueError:
        return text
    return values


def _median_step_check(t_raw: np.ndarray, factor: float) -> tuple[float, str] | None:
    """(median step in declared unit, suggested unit) if the step is implausible, else None."""
    if t_raw.size < 2:
        return None
    step_raw = float(np.median(np.diff(t_raw))) / factor
    step_raw = float(f"{step_raw:.12g}")
    lo, hi = _TIME_STEP_RANGE
    if lo <= step_raw * factor <= hi:
        return None
    for unit, f in UNITS["time"].items():
        if lo <= step_raw * f <= hi:
            return step_raw, unit
    return step_raw, "another unit"


def _parser_message(exc: Exception) -> str:
    msg = str(exc).strip()
    m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", msg)
    if m:
        return f"line {m[2]} has {m[3]} fields, the header has {m[1]}"
    return msg


def _line_list(lines: list[int], limit: int = 10) -> str:
    shown = ", ".join(map(str, lines[:limit]))
    return shown + (f", ... ({len(lines) - limit} more)" if len(lines) > limit else "")


# --------------------------------------------------------------------------------------------
# streamed writing


def _write_json_atomic(path: Path, obj: dict) -> None:
    """Write ``obj`` to ``path`` so that a reader (or a kill) sees the old or the new file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _cell(v) -> str:
    # repr of a Python float is its shortest round-trip form; NaN is a blank cell
    if v != v:
        return ""
    return repr(v)


class LogStream:
    """Write a log row by row while it is recorded (the rig loop's writer).

    The sidecar is written first with ``"complete": false`` and the CSV header; rows are
    appended to a buffer that :meth:`flush` hands to the OS (so a SIGKILL afterwards loses
    nothing flushed); :meth:`close` flushes and atomically replaces the sidecar with the final
    one (``"complete": true``). :meth:`ExperimentLog.read` reports a log that was never closed
    as incomplete.

    Parameters
    ----------
    path : str or Path
        ``NAME.csv`` or ``NAME``; parent folders are created.
    columns : sequence of str
        Column names, ``t`` first; canonical names carry their SI unit.
    meta : dict or None
        Sidecar metadata (``rig``, ``source``, ``sample_rate_hz``, ``extra``, ...).
    units : dict or None
        Units of extra columns.
    buffer_bytes : int
        Write buffer [bytes]; rows reach the file at :meth:`flush` (or when it fills).
    """

    def __init__(self, path, columns, *, meta: dict | None = None, units: dict | None = None,
                 buffer_bytes: int = 1 << 20):
        self.csv_path, self.json_path = _paths(Path(path))
        cols = [str(c) for c in columns]
        if not cols or cols[0] != "t":
            raise ValueError("LogStream columns must start with 't'")
        if len(set(cols)) != len(cols):
            raise ValueError("LogStream columns must be unique")
        self.columns = cols
        given = dict(units or {})
        meta = dict(meta or {})
        meta.pop("complete", None)
        m: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION, "rig": "unknown",
                             "source": "recorded"}
        m.update(meta)
        m["format"], m["format_version"] = FORMAT, FORMAT_VERSION
        if m["source"] not in _SOURCES:
            raise LogFormatError(f"{self.csv_path}: meta 'source' must be one of {_SOURCES},"
                                 f" got {m['source']!r}")
        if m.get("sample_rate_hz") is not None:
            _check_rate_value(m["sample_rate_hz"], str(self.csv_path))
        m.setdefault("softarm_version", __version__)
        m.setdefault("created", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
        m["units"] = {c: (CANONICAL_COLUMNS[c].unit if c in CANONICAL_COLUMNS
                          else given.get(c, "")) for c in cols}
        m.setdefault("extra", {})
        self.meta = m
        self.rows = 0
        self.flushed_rows = 0
        self.closed = False
        self.csv_path.parent.mkdir(parents=True, exist_ok=True)
        _write_json_atomic(self.json_path, {**m, "complete": False})
        self._fh = open(self.csv_path, "w", encoding="utf-8", newline="",
                        buffering=int(buffer_bytes))
        self._fh.write(",".join(cols) + "\n")
        self._fh.flush()

    def write_row(self, values) -> None:
        """Append one row: Python floats/ints in column order (NaN = blank cell)."""
        self.write_line(",".join(map(_cell, values)))

    def write_line(self, line: str) -> None:
        """Append one already formatted row (no newline; cells as :meth:`write_row` makes)."""
        self._fh.write(line + "\n")
        self.rows += 1

    def flush(self) -> None:
        """Hand the buffered rows to the OS (they survive a kill of this process)."""
        self._fh.flush()
        self.flushed_rows = self.rows

    def close(self, *, extra: dict | None = None, meta: dict | None = None) -> tuple[Path, Path]:
        """Flush, close the CSV and write the final sidecar (``"complete": true``).

        Parameters
        ----------
        extra : dict or None
            Merged into the sidecar's ``extra``.
        meta : dict or None
            Merged into the sidecar's top level.

        Returns
        -------
        (Path, Path)
            The CSV and JSON paths.
        """
        if not self.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            self.closed = True
        m = dict(self.meta)
        m.update(meta or {})
        m["extra"] = {**self.meta.get("extra", {}), **(extra or {})}
        m["complete"] = True
        _write_json_atomic(self.json_path, m)
        self.meta = m
        return self.csv_path, self.json_path

    def abandon(self) -> None:
        """Close the CSV without marking the log complete (it stays ``"complete": false``)."""
        if not self.closed:
            self._fh.flush()
            self._fh.close()
            self.closed = True

    def __enter__(self) -> "LogStream":
        return self

    def __exit__(self, *exc) -> None:
        if not self.closed:
            self.abandon()
