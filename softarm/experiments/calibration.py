"""Digital-twin calibration: fit bounded rig-mismatch parameters to an observed Table II.

`softarm paper` runs the paper's 12-run study (`softarm.experiments.study`) on a simulated rig. This
module turns it around: given the mean task-space errors a rig *showed* (the paper's Table II,
or any subset of its 12 cells in the columns of ``table.csv``), it searches the rig-file values
named as free (bounded, each with its provenance) for the rig whose simulated study reproduces
them, and says which of those values the data does not pin down.

Pieces, each usable alone:

- `read_observed(path)` / `paper_observed()`: the observed table (``label, mean_task_mm,
  stable``), with errors that name the file, line and column.
- `REGISTRY`, `DEFAULT_FREE`, `resolve_free(names, rig)`, `apply_free(rig, free, x)`: named,
  bounded rig parameters. A name is a rig-file key: a flat arm key (``piston_area``), a table
  field (``regulator.time_constant``), a per-actuator list field as one common factor
  (``stiffness``) or one entry of it (``stiffness[0]``). Any numeric field of any rig table
  resolves; bounds come from the registry or are given inline (``name=LO:HI``).
- `cell_loss`, `study_loss`: squared log-ratio of the mean errors plus a penalty where the
  stability verdicts disagree.
- `calibrate(observed, ...) -> CalibrationResult`: scipy's differential evolution over the
  free parameters (seeded, bounded, candidates evaluated in forked worker processes), every
  evaluation recorded; `CalibrationResult.save(dir)` writes ``calibrated.toml``,
  ``calibration.csv``, ``evaluations.csv`` (and ``.parquet``), ``convergence.png``, ``calibration.json`` and
  ``report.html``.

Every value this fits is a *fit to the observed table*, not a measurement; the written rig
file says so next to each fitted value. See ``docs/calibration.md``.
"""

from __future__ import annotations

import csv
import dataclasses
import difflib
import fnmatch
import math
import os
import re
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np

from softarm.model.parameters import Arm
from softarm.twin.plant import RigModel, load_rig
from softarm.twin.rig_description import field_value as _field_value, known_names as _known_names
from softarm.twin.rig_description import rig_tables as _tables
from .study import Scenario, paper_scenarios, run_scenario

__all__ = ["ObservedCell", "ObservedTable", "ObservedTableError", "read_observed",
           "paper_observed", "Bound", "REGISTRY", "DEFAULT_FREE", "FreeParameter",
           "resolve_free", "apply_free", "cell_loss", "study_loss", "STABILITY_PENALTY",
           "LOSS_NORMS",
           "CalibrationResult", "calibrate", "DEFAULT_BUDGET", "DEFAULT_DURATION",
           "DEFAULT_BASE"]

#: rig the search starts from (see docs/calibration.md: the identified model, so that every
#: departure from it is fitted rather than assumed)
DEFAULT_BASE = "nominal"
#: study evaluations (one evaluation = every fitted and held-out cell simulated once)
DEFAULT_BUDGET = 240
#: simulated seconds per run, as `softarm paper`
DEFAULT_DURATION = 20.0
#: loss of one cell whose stability verdict disagrees with the observation; equal to the
#: squared log-ratio of a factor e (2.72) error, so a wrong verdict costs more than any
#: plausible error mismatch but does not swamp the other cells
STABILITY_PENALTY = 1.0

_LABELS = tuple(s.label for s in paper_scenarios())
_YES = {"yes", "y", "true", "1"}
_NO = {"no", "n", "false", "0"}


# =========================================================================== observed table
class ObservedTableError(ValueError):
    """An observed table that cannot be read; the message names file, line and column."""


@dataclass(frozen=True)
class ObservedCell:
    """One observed cell of Table II.

    Parameters
    ----------
    label : str
        The paper's data ID (``AP-L5-3``).
    mean_task_mm : float or None
        Mean task-space L2 error after the transient [mm]; None where the run was unstable.
    stable : bool
    line : int
        Line of the source file (0 for tables built in code).
    """

    label: str
    mean_task_mm: float | None
    stable: bool
    line: int = 0


@dataclass(frozen=True)
class ObservedTable:
    """Observed cells in the paper's order, and where they came from."""

    cells: tuple[ObservedCell, ...]
    source: str

    @property
    def labels(self) -> list[str]:
        return [c.label for c in self.cells]

    def __getitem__(self, label: str) -> ObservedCell:
        for c in self.cells:
            if c.label == label:
                return c
        raise KeyError(label)

    @classmethod
    def from_mapping(cls, values: Mapping[str, float | None],
                     source: str = "table given in code") -> "ObservedTable":
        """From ``{label: mean_task_mm or None (unstable)}``."""
        cells = []
        for label, v in values.items():
            _check_label(label, source)
            if v is not None and not (math.isfinite(float(v)) and float(v) > 0):
                raise ObservedTableError(f"{source}: {label}: mean_task_mm must be a positive "
                                         f"number of mm or None (unstable) (got {v!r})")
            cells.append(ObservedCell(label, None if v is None else float(v), v is not None))
        return cls(_paper_order(cells), source)


def _check_label(label: str, where: str) -> None:
    if label in _LABELS:
        return
    close = difflib.get_close_matches(label.upper(), [x.upper() for x in _LABELS], n=1)
    hint = ""
    if close:
        hint = f" (did you mean '{_LABELS[[x.upper() for x in _LABELS].index(close[0])]}'?)"
    raise ObservedTableError(f"{where}: unknown label {label!r}{hint}; the study's labels are "
                             f"{', '.join(_LABELS)}")


def _paper_order(cells):
    return tuple(sorted(cells, key=lambda c: _LABELS.index(c.label)))


def read_observed(path: str | Path) -> ObservedTable:
    """Read an observed Table II: CSV with columns ``label, mean_task_mm, stable``.

    The columns are those of `softarm paper`'s ``table.csv`` (other columns are ignored).
    ``mean_task_mm`` is in mm and empty where the run was unstable; ``stable`` is yes/no
    (true/false, 1/0 accepted). Rows may be any subset of the 12 labels, in any order.

    Raises
    ------
    ObservedTableError
        Naming the file, line and column: missing file or columns, an empty table, an unknown
        or duplicated label, a non-numeric or non-positive error, a stable run without an
        error or an unstable one with an error.
    """
    p = Path(path)
    if not p.is_file():
        raise ObservedTableError(f"{p}: no such file")
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ObservedTableError(f"{p}: cannot read: {exc}") from None
    lines = text.splitlines()
    if not any(s.strip() for s in lines):
        raise ObservedTableError(f"{p}: the file is empty; expected a header "
                                 "'label,mean_task_mm,stable' and one row per observed cell")
    reader = csv.reader(lines)
    header, header_line = None, 0
    for header_line, row in enumerate(reader, start=1):
        if any(c.strip() for c in row):
            header = [c.strip() for c in row]
            break
    cols = {}
    for name in ("label", "mean_task_mm", "stable"):
        if name not in header:
            close = difflib.get_close_matches(name, header, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise ObservedTableError(
                f"{p} line {header_line}: missing column '{name}'{hint}; the header must have "
                f"label, mean_task_mm, stable (got {', '.join(header) or 'nothing'})")
        cols[name] = header.index(name)
    cells, seen = [], {}
    for lineno, row in enumerate(reader, start=header_line + 1):
        if not any(c.strip() for c in row):
            continue
        where = f"{p} line {lineno}"
        if len(row) < len(header):
            raise ObservedTableError(f"{where}: {len(row)} fields, the header has {len(header)}")
        label = row[cols["label"]].strip()
        _check_label(label, f"{where} column 'label'")
        if label in seen:
            raise ObservedTableError(f"{where} column 'label': {label} is listed twice "
                                     f"(first on line {seen[label]})")
        seen[label] = lineno
        st = row[cols["stable"]].strip().lower()
        if st in _YES:
            stable = True
        elif st in _NO:
            stable = False
        else:
            raise ObservedTableError(f"{where} column 'stable': expected yes or no "
                                     f"(got {row[cols['stable']]!r})")
        raw = row[cols["mean_task_mm"]].strip()
        value = None
        if raw:
            try:
                value = float(raw)
            except ValueError:
                raise ObservedTableError(f"{where} column 'mean_task_mm': not a number: "
                                         f"{raw!r} (mm; leave it empty for an unstable run)"
                                         ) from None
            if not (math.isfinite(value) and value > 0):
                raise ObservedTableError(f"{where} column 'mean_task_mm': must be a positive, "
                                         f"finite error in mm (got {raw!r})")
        if stable and value is None:
            raise ObservedTableError(f"{where} column 'mean_task_mm': empty, but stable is "
                                     "'yes'; a stable run needs its mean error [mm]")
        if not stable and value is not None:
            raise ObservedTableError(f"{where} column 'mean_task_mm': {raw} given for a run "
                                     "marked stable 'no'; leave it empty for an unstable run")
        cells.append(ObservedCell(label, value, stable, lineno))
    if not cells:
        raise ObservedTableError(f"{p}: no data rows after the header (line {header_line})")
    return ObservedTable(_paper_order(cells), str(p))


def paper_observed() -> ObservedTable:
    """The paper's Table II, from the package data file ``softarm/data/table2.csv``."""
    from importlib import resources

    with resources.as_file(resources.files("softarm").joinpath("data/table2.csv")) as f:
        table = read_observed(f)
    return ObservedTable(table.cells, "the paper's Table II (softarm/data/table2.csv)")


def _as_observed(observed) -> ObservedTable:
    if isinstance(observed, ObservedTable):
        return observed
    if isinstance(observed, str) and observed == "paper":
        return paper_observed()
    if isinstance(observed, Mapping):
        return ObservedTable.from_mapping(observed)
    return read_observed(observed)


# =========================================================================== free parameters
@dataclass(frozen=True)
class Bound:
    """Bounds and provenance of one free rig parameter.

    Parameters
    ----------
    lower, upper : float
        Search interval: the value itself (``kind="value"``) or a factor on the base rig's
        value (``kind="scale"``, used for per-actuator lists: one factor scales all three).
    kind : {"value", "scale"}
    unit : str
        Unit of the value (``"-"`` for a factor).
    source : str
        Why these bounds: a datasheet class, a paper, or "assumed: ...".
    """

    lower: float
    upper: float
    kind: str = "value"
    unit: str = ""
    source: str = "assumed"

    def __post_init__(self):
        if self.kind not in ("value", "scale"):
            raise ValueError(f"bound kind must be 'value' or 'scale' (got {self.kind!r})")
        if not (math.isfinite(self.lower) and math.isfinite(self.upper)
                and self.lower < self.upper):
            raise ValueError(f"bounds must be finite with lower < upper (got "
                             f"{self.lower!r}, {self.upper!r})")


#: Known free parameters with physically plausible bounds and where the bounds come from.
#: A per-actuator list field (``stiffness``) is fitted as one common factor; ``stiffness[i]``
#: uses the same entry for actuator i alone. New rig-file fields need only an entry here.
REGISTRY: dict[str, Bound] = {
    "piston_area": Bound(
        2.0e-4, 3.4e-4, "value", "m^2",
        "assumed: nominal 2.6e-4 m^2 is itself assumed (two chambers of ~1.3e-4 m^2, the project's model notes "
        "§5); the effective area of a fibre-reinforced chamber changes with its inflation, so "
        "-25 %/+30 % is allowed"),
    "stiffness": Bound(
        0.7, 1.4, "scale", "-",
        "assumed: factor on the identified 538.18 N/m (paper §V-B, one chirp on one actuator); "
        "silicone stiffness depends on strain and temperature"),
    "damping": Bound(
        0.5, 2.0, "scale", "-",
        "assumed: factor on the identified 130.42 N s/m (paper §V-B); damping is the least "
        "certain identified value"),
    "mass": Bound(
        1.05, 1.50, "value", "kg",
        "assumed: identified 1.17 kg (paper §V-B) -10 %, +0.33 kg for fittings, T-connectors, "
        "tubes and encoder strings"),
    "inertia_xx": Bound(2.5e-4, 1.0e-3, "value", "kg m^2", "assumed: thin plates, r = 3-5 cm"),
    "inertia_zz": Bound(5.0e-4, 2.0e-3, "value", "kg m^2", "assumed: Izz ~ 2 Ixx"),
    "hysteresis_alpha": Bound(0.0, 20.0, "value", "N/m",
                              "assumed: identified 4.78 N/m (paper §V-B), 0 to 4x"),
    "regulator.time_constant": Bound(
        0.01, 0.20, "value", "s",
        "SMC ITV1000-series datasheet class: response time <= 0.1 s without load; tubing and "
        "the actuator volume slow it, so up to 0.2 s (upper part assumed)"),
    "regulator.dead_time": Bound(
        0.0, 0.05, "value", "s",
        "assumed: regulator pilot valve plus a few metres of 4 mm tubing (~10 ms per 3 m at the "
        "speed of sound)"),
    # the rig effects of docs/simulated-rig.md (off in every preset but the twin)
    "regulator.linearity": Bound(
        -1.0, 1.0, "value", "% FS", "SMC ITV1000-series datasheet class: linearity within +-1 % FS"),
    "regulator.hysteresis": Bound(
        0.0, 1.0, "value", "% FS",
        "SMC ITV1000-series datasheet class: hysteresis 0.5 % FS (up to 2x allowed, assumed)"),
    "regulator.repeatability": Bound(
        0.0, 1.0, "value", "% FS",
        "SMC ITV1000-series datasheet class: repeatability +-0.5 % FS (up to 2x allowed, assumed)"),
    "regulator.gain_error": Bound(
        -2.0, 2.0, "value", "% FS", "assumed: per-valve gain within the datasheet's linearity "
        "class, 2x; use gain_error[i] for one valve"),
    "regulator.offset": Bound(
        -1.0, 1.0, "value", "% FS", "assumed: per-valve zero offset, use offset[i] for one valve"),
    "regulator.flow_max": Bound(
        1e-4, 3.3e-3, "value", "m^3/s ANR",
        "SMC ITV1000-series datasheet class: 200 L/min ANR = 3.3e-3 m^3/s at most; long or "
        "narrow tubing restricts it (lower part assumed)"),
    "regulator.exhaust_conductance": Bound(
        0.0, 1e-8, "value", "m^3/(s Pa) ANR",
        "assumed: ISO 6358 sonic conductance of a small regulator's relief path, 0-1 "
        "dm^3/(s bar); 0 = venting limited only by flow_max"),
    "actuator.area_ratio": Bound(
        0.8, 1.35, "scale", "-",
        "assumed: force per pressure of a fibre-reinforced pair relative to the model's "
        "piston_area (which is itself assumed); use area_ratio[i] for one actuator"),
    "actuator.friction_coulomb": Bound(
        0.0, 4.0, "value", "N", "assumed: sleeve and string-guide friction, up to ~3 % of the "
        "largest actuator force (125-130 N)"),
    "actuator.friction_viscous": Bound(
        0.0, 40.0, "value", "N s/m", "assumed: up to ~30 % of the identified damping"),
    "actuator.dead_volume": Bound(
        2e-6, 5e-5, "value", "m^3", "assumed: 0.2-4 m of 4 mm tubing and fittings"),
    "actuator.bending_stiffness": Bound(
        -250.0, 250.0, "value", "N/m", "assumed: the bending mode's stiffness departs from the "
        "lumped per-actuator K (identified from one actuator's chirp, a mixed mode) by up to "
        "+-half of K (~540 N/m), either way"),
    "actuator.strain_stiffening": Bound(
        0.0, 10.0, "value", "1/m", "assumed: silicone stiffening with stretch; 10 /m doubles "
        "the tangent stiffness at 5 cm of elongation"),
    "camera.latency": Bound(0.0, 0.1, "value", "s", "assumed"),
    "velocity_filter.cutoff_hz": Bound(5.0, 200.0, "value", "Hz", "assumed"),
}

#: the free set `softarm calibrate` fits unless told otherwise (today's rig-file fields)
DEFAULT_FREE = ("piston_area", "stiffness", "damping", "mass", "regulator.time_constant",
                "regulator.dead_time")

_NAME_RE = re.compile(r"^(?:(?P<table>[A-Za-z_]\w*)\.)?(?P<field>[A-Za-z_]\w*)"
                      r"(?:\[(?P<index>\d+)\])?$")


@dataclass(frozen=True)
class FreeParameter:
    """One resolved free parameter: where it lives in the rig and how it is searched.

    ``table`` is ``"arm"`` for the flat arm keys; ``index`` is None for a scalar or a common
    factor/value on a whole list, else one list entry. x (the optimiser's coordinate) is the
    value itself (``kind="value"``) or the factor on the base rig's value (``kind="scale"``).
    """

    name: str
    table: str
    field: str
    index: int | None
    bound: Bound
    base_value: float | tuple
    bounds_source: str = "registry"

    @property
    def lower(self) -> float:
        return self.bound.lower

    @property
    def upper(self) -> float:
        return self.bound.upper

    @property
    def start(self) -> float:
        """The base rig's x: 1 for a factor, else the base value (clipped into the bounds)."""
        if self.bound.kind == "scale":
            x = 1.0
        else:
            v = self.base_value
            x = float(np.mean(v)) if isinstance(v, tuple) and self.index is None else (
                float(v[self.index]) if isinstance(v, tuple) else float(v))
        return min(max(x, self.lower), self.upper)

    @property
    def unit(self) -> str:
        return self.bound.unit

    def rig_value(self, x: float, current):
        """The new field value for coordinate x, given the field's current value."""
        if isinstance(current, tuple):
            base = self.base_value
            out = list(current)
            idx = range(len(out)) if self.index is None else [self.index]
            for i in idx:
                out[i] = base[i] * x if self.bound.kind == "scale" else x
            return tuple(out)
        return float(self.base_value) * x if self.bound.kind == "scale" else float(x)

    def describe(self) -> str:
        what = "factor on the base value" if self.bound.kind == "scale" else self.unit
        return f"{self.name} in [{self.lower:g}, {self.upper:g}] ({what})"


def resolve_free(names: str | Sequence[str] | None, rig: RigModel | str = DEFAULT_BASE
                 ) -> list[FreeParameter]:
    """Resolve free-parameter names against a rig.

    Parameters
    ----------
    names : str or sequence of str, optional
        Comma-separated string or list; None = `DEFAULT_FREE`. Each item is ``NAME`` or
        ``NAME=LO:HI``; NAME is a flat arm key (``mass``), ``table.field``
        (``regulator.time_constant``), a list field (``stiffness``: one common factor) or one
        entry (``stiffness[2]``). Inline bounds replace the registry's (they are the value
        itself for scalars, the factor for list fields unless the registry says otherwise).
    rig : RigModel or str
        The base rig (its values are the start point and the reference of factors).

    Raises
    ------
    ValueError
        Unknown name (with a did-you-mean), a non-numeric or integer field, an index out of
        range, no bounds known and none given, bad or repeated names.
    """
    rig = load_rig(rig)
    if names is None:
        items = list(DEFAULT_FREE)
    elif isinstance(names, str):
        items = [s.strip() for s in names.split(",") if s.strip()]
    else:
        items = [str(s).strip() for s in names]
    if not items:
        raise ValueError("no free parameters given")
    known = _known_names(rig)
    tables = _tables(rig)
    out: list[FreeParameter] = []
    for item in items:
        name, _, bounds_txt = item.partition("=")
        name = name.strip()
        m = _NAME_RE.match(name)
        if not m:
            raise ValueError(f"free parameter {item!r}: expected NAME, table.NAME, NAME[i] or "
                             "any of these followed by =LO:HI")
        table = m["table"] or "arm"
        fname = m["field"]
        key = fname if table == "arm" else f"{table}.{fname}"
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1, cutoff=0.5)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            if table != "arm" and table not in tables:
                hint += f"; rig tables: {', '.join(tables)}"
            raise ValueError(f"unknown free parameter {name!r}{hint}; flat arm keys: "
                             f"{', '.join(Arm.field_names())}; table fields as "
                             "table.field (e.g. regulator.time_constant)")
        value = _field_value(rig, table, fname)
        index = int(m["index"]) if m["index"] is not None else None
        if isinstance(value, tuple):
            if index is not None and not 0 <= index < len(value):
                raise ValueError(f"free parameter {name!r}: index {index} out of range "
                                 f"({key} has {len(value)} entries, 0-{len(value) - 1})")
        elif index is not None:
            raise ValueError(f"free parameter {name!r}: {key} is a single number, not a list")
        elif isinstance(value, bool) or isinstance(value, int):
            raise ValueError(f"free parameter {name!r}: {key} is an integer setting "
                             f"({value!r}); only continuous values can be fitted")
        elif not isinstance(value, float):
            raise ValueError(f"free parameter {name!r}: {key} is not numeric ({value!r})")
        reg = REGISTRY.get(name) or REGISTRY.get(key)
        src = "registry"
        if bounds_txt:
            try:
                lo, hi = (float(v) for v in bounds_txt.split(":"))
            except ValueError:
                raise ValueError(f"free parameter {item!r}: bounds must be LO:HI, two numbers "
                                 "(e.g. piston_area=2.4e-4:3.0e-4)") from None
            kind = reg.kind if reg else ("scale" if isinstance(value, tuple) and index is None
                                         else "value")
            unit = reg.unit if reg else ""
            try:
                reg = Bound(lo, hi, kind, unit, "bounds given by the user")
            except ValueError as exc:
                raise ValueError(f"free parameter {item!r}: {exc}") from None
            src = "user"
        if reg is None:
            raise ValueError(f"free parameter {name!r}: no bounds known for {key}; give them "
                             f"as {name}=LO:HI, or add {key!r} to softarm.experiments.calibration.REGISTRY")
        if any(p.name == name for p in out):
            raise ValueError(f"free parameter {name!r} given twice")
        clash = [p.name for p in out if p.table == table and p.field == fname
                 and (p.index is None or index is None)]
        if clash:
            raise ValueError(f"free parameters {clash[0]!r} and {name!r} both set {key}")
        entries = (value if index is None else (value[index],)) if isinstance(value, tuple) \
            else (value,)
        if reg.kind == "scale" and all(v == 0 for v in entries):
            raise ValueError(f"free parameter {name!r}: a factor on a base value of 0 does "
                             "nothing; give value bounds instead")
        out.append(FreeParameter(name, table, fname, index, reg, value, src))
    return out


def apply_free(rig: RigModel, free: Sequence[FreeParameter], x) -> RigModel:
    """The rig with free parameter i set to coordinate x[i] (validated by the rig's types)."""
    changes: dict[str, dict] = {}
    for p, xi in zip(free, np.asarray(x, dtype=float)):
        cur = changes.setdefault(p.table, {})
        current = cur.get(p.field, _field_value(rig, p.table, p.field))
        cur[p.field] = p.rig_value(float(xi), current)
    parts = {}
    for table, ch in changes.items():
        if table == "arm":
            parts["arm"] = rig.arm.replace(**ch)
        else:
            parts[table] = dataclasses.replace(getattr(rig, table), **ch)
    return rig.replace(**parts)


# =========================================================================== loss
def cell_loss(obs_mm: float | None, obs_stable: bool, sim_mm: float | None,
              sim_stable: bool, penalty: float = STABILITY_PENALTY) -> float:
    """Loss of one cell: ``log(sim / obs)^2`` if both stable, 0 if both unstable, else `penalty`.

    A simulated divergence is a result (a verdict), not an error of the search.
    """
    if _both_stable(obs_stable, sim_mm, sim_stable):
        return math.log(sim_mm / obs_mm) ** 2
    if not obs_stable and not sim_stable:
        return 0.0
    return float(penalty)


def _both_stable(obs_stable: bool, sim_mm: float | None, sim_stable: bool) -> bool:
    """Observed and simulated both stable, with a usable simulated error (a ratio exists)."""
    return bool(obs_stable and sim_stable and sim_mm is not None and math.isfinite(sim_mm)
                and sim_mm > 0)


def _verdicts_agree(obs_stable: bool, sim_mm: float | None, sim_stable: bool) -> bool:
    """The cell's stability verdicts agree: both stable (with an error) or both unstable."""
    return _both_stable(obs_stable, sim_mm, sim_stable) or (not obs_stable and not sim_stable)


#: the loss norms of `study_loss` (``calibrate(loss=...)``, ``softarm calibrate --loss``)
LOSS_NORMS = ("mean", "worst")


def study_loss(observed: ObservedTable, simulated: Mapping[str, tuple], labels=None,
               penalty: float = STABILITY_PENALTY, norm: str = "mean") -> float:
    """`cell_loss` over `labels` (default: every observed cell), as their mean or worst.

    Parameters
    ----------
    simulated : mapping
        ``{label: (mean_task_mm or None, stable)}``.
    norm : {"mean", "worst"}
        ``"mean"``: the mean of the cells' losses (squared log-ratios and penalties).
        ``"worst"``: the largest squared log-ratio of the cells whose stability agrees, plus
        the penalty of each cell that disagrees. So it fits for "every cell within a factor,
        every verdict the same": a disagreeing verdict costs as much as a cell off by a factor
        e (as in the mean, where every term is divided by the number of cells), and where
        verdicts disagree the candidates are still ranked by their worst error rather than
        by a flat penalty.
    """
    if norm not in LOSS_NORMS:
        raise ValueError(f"loss norm must be one of {', '.join(LOSS_NORMS)} (got {norm!r})")
    labels = observed.labels if labels is None else list(labels)
    if not labels:
        return float("nan")
    total, worst, penalties = 0.0, 0.0, 0.0
    for lab in labels:
        o = observed[lab]
        mm, st = simulated[lab][:2]
        c = cell_loss(o.mean_task_mm, o.stable, mm, st, penalty)
        total += c
        if _verdicts_agree(o.stable, mm, st):
            worst = max(worst, c)
        else:
            penalties += c
    if norm == "mean":
        return total / len(labels)
    return worst + penalties


# =========================================================================== evaluation
#: seed offset between the repeats of a cell (`--seeds`, the seed check): far from the paper
#: indices 0-11, so a repeat never reuses another cell's noise
SEED_STRIDE = 1000

#: the loss of a candidate whose rig the rig's own validation refuses (far above any study)
INVALID_LOSS = 100.0


@dataclass(frozen=True)
class _Problem:
    """What one evaluation needs (picklable; a module global in the forked workers)."""

    observed: ObservedTable
    fitted: tuple[str, ...]
    held_out: tuple[str, ...]
    base: RigModel
    model: Arm
    free: tuple[FreeParameter, ...]
    duration: float
    seed: int
    seeds: int = 1
    norm: str = "mean"

    def simulate(self, x, labels=None, seed_offset: int = 0, rig=None) -> dict[str, tuple]:
        """``{label: (mean_task_mm or None, stable, message)}`` of the rig at x.

        seed_offset shifts every run's seed (0: the numbers of `softarm paper --seed S`); `rig`
        is the rig at x if the caller has built it already."""
        rig = apply_free(self.base, self.free, x) if rig is None else rig
        scen = {s.label: (i, s) for i, s in enumerate(paper_scenarios())}
        out = {}
        for lab in (labels if labels is not None else self.fitted + self.held_out):
            i, sc = scen[lab]
            # seed + paper index, as run_study gives `softarm paper --seed`: the calibrated
            # rig reproduces these numbers in the full study
            r = run_scenario(sc, rig, self.model, self.duration, self.seed + seed_offset + i)
            with warnings.catch_warnings():
                # a run that diverged inside the transient has NaN statistics: a verdict
                warnings.simplefilter("ignore", RuntimeWarning)
                mm = r.metrics()["mean_task_mm"]
            ok = bool(r.stable) and math.isfinite(mm)
            out[lab] = (float(mm) if ok else None, ok, r.message)
        return out

    def evaluate(self, x) -> tuple[float, dict]:
        """Loss at x and the cells of the first seed. With ``seeds > 1`` the loss is the mean
        of `study_loss` over the runs at seed offsets 0, SEED_STRIDE, ...: a verdict that only
        some noise realisations give costs its share of the penalty. A point whose rig is not
        valid (a combination of values the rig refuses, each inside its bounds) costs
        `INVALID_LOSS`, and its cells say why."""
        try:
            rig = apply_free(self.base, self.free, x)
        except ValueError as exc:
            why = f"invalid rig: {exc}"
            return INVALID_LOSS, {lab: (None, False, why) for lab in self.fitted + self.held_out}
        cells = self.simulate(x, rig=rig)
        loss = study_loss(self.observed, cells, self.fitted, norm=self.norm)
        for k in range(1, self.seeds):
            more = self.simulate(x, self.fitted, seed_offset=SEED_STRIDE * k, rig=rig)
            loss += study_loss(self.observed, more, self.fitted, norm=self.norm)
        return loss / self.seeds, cells


def _seed_batch(problem: _Problem, items) -> list[dict]:
    """One engine task: `problem.simulate(x, seed_offset=o)` for (x, o) in items."""
    return [problem.simulate(np.asarray(x, dtype=float), seed_offset=int(o)) for x, o in items]


def _diverged_at(message: str) -> float | None:
    m = re.search(r"at t = ([0-9.]+) s", message or "")
    return float(m.group(1)) if m else None


#: a divergence in the last fifth of the run is reported as late (a shorter run would not see it)
LATE_FRACTION = 0.8


def seed_check(evaluations: Sequence[dict], duration: float) -> dict:
    """Per cell, over the runs at several seeds of the best point: how often it was stable, the
    range of its error and of its divergence time. ``{label: {"seeds": n, "stable": k,
    "min_mm", "max_mm", "diverged_at_s": [...], "late": every divergence in the last fifth of
    the run, "robust": the stability verdict is the same at every seed}}``."""
    out = {}
    for lab in evaluations[0]:
        runs = [ev[lab] for ev in evaluations]
        mms = [r[0] for r in runs if r[1]]
        k = sum(1 for r in runs if r[1])
        times = [t for t in (_diverged_at(r[2]) for r in runs if not r[1]) if t is not None]
        out[lab] = {"seeds": len(runs), "stable": k,
                    "min_mm": min(mms) if mms else None, "max_mm": max(mms) if mms else None,
                    "diverged_at_s": times,
                    "late": bool(times) and min(times) > LATE_FRACTION * duration,
                    "robust": k in (0, len(runs))}
    return out


def _evaluate_batch(problem: _Problem, xs) -> list[tuple[float, dict]]:
    """One sweep-engine task: the study evaluations of the candidates xs (a process-side loop
    over compiled closed-loop runs)."""
    return [problem.evaluate(np.asarray(x, dtype=float)) for x in xs]


class _Recorder:
    """Map-like `workers` for differential_evolution that records every evaluation.

    It evaluates the candidates with the problem's own `evaluate` (which returns the loss and
    the cells; the optimiser's `func` returns only the loss of the same x) and stops charging
    the budget: once it is spent, further candidates get +inf without being simulated.
    """

    def __init__(self, problem: _Problem, engine, budget: int, progress):
        self.problem, self.engine, self.budget, self.progress = problem, engine, budget, progress
        self.records: list[dict] = []
        self._cache: dict[tuple, float] = {}

    @property
    def spent(self) -> int:
        return len(self.records)

    def run(self, xs) -> list[float]:
        xs = [np.asarray(x, dtype=float) for x in xs]
        todo = []
        for x in xs:
            k = tuple(x.tolist())
            if k not in self._cache and k not in {tuple(t.tolist()) for t in todo}:
                todo.append(x)
        todo = todo[:max(0, self.budget - self.spent)]
        if todo:
            # one task per candidate (12 runs or fewer); the engine returns them in order
            results = ([r for b in self.engine.map(_evaluate_batch, self.problem,
                                                   [[x.tolist()] for x in todo]) for r in b]
                       if self.engine is not None else map(self.problem.evaluate, todo))
            for x, (loss, cells) in zip(todo, results):
                self._cache[tuple(x.tolist())] = loss
                self.records.append({"x": x.tolist(), "loss": loss, "cells": cells})
                if self.progress:
                    self.progress(self.spent, self.budget)
        return [self._cache.get(tuple(x.tolist()), math.inf) for x in xs]

    def __call__(self, func, iterable):
        return self.run(list(iterable))


def _de_sizes(n_free: int, budget: int) -> tuple[int, int]:
    """(popsize multiplier, maxiter) so that popsize*n*(maxiter + 1) <= budget."""
    # a small population and more generations: on a budget of a few hundred evaluations
    # DE's default 15 x n_free would spend it all on the initial population
    pop = max(3, min(15, budget // (8 * n_free)), -(-5 // n_free))   # DE needs >= 5 members
    while pop * n_free > budget and pop > 1:
        pop -= 1
    maxiter = max(0, budget // (pop * n_free) - 1)
    return pop, maxiter


# =========================================================================== result
@dataclass
class CalibrationResult:
    """Outcome of `calibrate`: the fitted rig, the per-cell comparison, every evaluation.

    Attributes
    ----------
    rig : RigModel
        The calibrated rig (the base rig with the best free values).
    base : RigModel
    free : list of FreeParameter
    x : (n_free,) ndarray
        Best coordinates (values, or factors for ``kind="scale"``).
    loss : float
        `study_loss` on the fitted cells at x, of the norm in ``settings["loss"]``.
    loss_held_out : float
        Same on the held-out cells (nan if none).
    cells : dict
        ``{label: (mean_task_mm or None, stable, message)}`` simulated at x.
    observed : ObservedTable
    fitted, held_out : list of str
    evaluations : list of dict
        ``{"x": [...], "loss": float, "cells": {...}}`` in evaluation order.
    identifiability : list of dict
        Per free parameter: spread of the near-best evaluations relative to the bounds and
        a verdict (see `identifiability`).
    settings : dict
        Duration, seed, budget, jobs, hold-out pattern, the loss norm (``"loss"``: "mean" or
        "worst"), timings, versions.
    seed_check : dict
        `seed_check` of the best point over its own seed and ``check_seeds`` more: per cell
        the number of stable runs, the error range and whether the verdict is robust.
    """

    rig: RigModel
    base: RigModel
    free: list
    x: np.ndarray
    loss: float
    loss_held_out: float
    cells: dict
    observed: ObservedTable
    fitted: list
    held_out: list
    evaluations: list
    identifiability: list
    settings: dict = field(default_factory=dict)
    seed_check: dict = field(default_factory=dict)

    @property
    def fragile_cells(self) -> list[str]:
        """Cells whose stability verdict changes with the noise seed (`seed_check`)."""
        return [lab for lab, c in self.seed_check.items() if not c["robust"]]

    # ------------------------------------------------------------ tables
    def to_pandas(self):
        """One row per observed cell: ``label, observed_mm, simulated_mm, stable_observed,
        stable_simulated, held_out, ratio`` (mm; empty/NaN where unstable)."""
        import pandas as pd

        rows = []
        for c in self.observed.cells:
            mm, st, _msg = self.cells[c.label]
            rows.append({"label": c.label, "observed_mm": c.mean_task_mm,
                         "simulated_mm": mm, "stable_observed": "yes" if c.stable else "no",
                         "stable_simulated": "yes" if st else "no",
                         "held_out": "yes" if c.label in self.held_out else "no",
                         "ratio": (mm / c.mean_task_mm if mm is not None and c.stable
                                   else float("nan"))})
        return pd.DataFrame(rows, columns=["label", "observed_mm", "simulated_mm",
                                           "stable_observed", "stable_simulated", "held_out",
                                           "ratio"])

    def parameters(self):
        """One row per free parameter: start, bounds, fitted value, change, identifiability."""
        import pandas as pd

        rows = []
        for p, xi, ident in zip(self.free, self.x, self.identifiability):
            rows.append({"name": p.name, "kind": p.bound.kind, "unit": p.unit,
                         "start": p.start, "lower": p.lower, "upper": p.upper,
                         "fitted": float(xi),
                         "change_pct": 100.0 * (xi / p.start - 1.0) if p.start else float("nan"),
                         "near_best_spread": ident["spread"],
                         "profile_minus": ident.get("profile_minus", float("nan")),
                         "profile_plus": ident.get("profile_plus", float("nan")),
                         "pinned_down": ident["pinned"],
                         "source": p.bound.source})
        return pd.DataFrame(rows)

    def history(self):
        """Every evaluation: index, free coordinates, loss, best loss so far."""
        import pandas as pd

        names = [p.name for p in self.free]
        df = pd.DataFrame([r["x"] for r in self.evaluations], columns=names)
        df.insert(0, "evaluation", np.arange(1, len(df) + 1))
        df["loss"] = [r["loss"] for r in self.evaluations]
        df["best_loss"] = df["loss"].cummin()
        return df

    # ------------------------------------------------------------ figure
    def plot(self):
        """Convergence: loss of every evaluation and the best so far vs evaluations."""
        from matplotlib.figure import Figure

        h = self.history()
        fig = Figure(figsize=(7, 4), layout="constrained")
        ax = fig.add_subplot()
        ax.scatter(h["evaluation"], h["loss"], s=6, color="0.6", label="each evaluation")
        ax.step(h["evaluation"], h["best_loss"], where="post", color="tab:red", label="best")
        ax.set_yscale("log")
        ax.set_xlabel("study evaluations")
        ax.set_ylabel("loss (mean squared log-ratio + stability penalty)")
        ax.set_title(f"calibration of {len(self.free)} parameters on {len(self.fitted)} cells",
                     fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        return fig

    # ------------------------------------------------------------ files
    def provenance(self, short: bool = False) -> str:
        """"fitted by softarm calibrate to <source>, cells ..., seed, duration, date"."""
        s = self.settings
        cells = (f"the {len(self.fitted)} listed at the top" if short
                 else ", ".join(self.fitted))
        return (f"fitted by softarm calibrate to {self.observed.source}, cells: {cells}; "
                f"seed {s.get('seed')}, {s.get('duration_s')} s runs, {s.get('date')}")

    def rig_toml(self) -> str:
        """`calibrated.toml`: the complete rig, every fitted value commented."""
        text = self.rig.to_toml()
        notes: dict[tuple[str, str], list[str]] = {}
        for p, xi in zip(self.free, self.x):
            what = "factor" if p.bound.kind == "scale" else p.unit
            sel = "" if p.index is None else f" (entry {p.index})"
            notes.setdefault((p.table, p.field), []).append(
                f"{p.name}{sel}: fitted {xi:.6g} {what} in [{p.lower:g}, {p.upper:g}], "
                f"start {p.start:.6g}")
        out = [
            f"# softarm rig {self.rig.name!r}: a digital twin FITTED to an observed Table II, "
            "not a measurement.",
            f"# {self.provenance()}.",
            f"# Base rig: {self.base.name}; free parameters: "
            f"{', '.join(p.name for p in self.free)}; {self.settings.get('loss', 'mean')} "
            f"loss {self.loss:.4g} on {len(self.fitted)} cells"
            + (f", held out: {', '.join(self.held_out)}" if self.held_out else "") + ".",
            "# Values without a 'fitted' comment are the base rig's.",
        ]
        table = "arm"
        for line in text.splitlines():
            m = re.match(r"^\[(\w+)\]\s*$", line)
            if m:
                table = m.group(1)
            k = re.match(r"^(\w+)\s*=", line)
            if k and (table, k.group(1)) in notes:
                for p in self.free:
                    if (p.table, p.field) == (table, k.group(1)):
                        out.append(f"# FITTED {notes[(table, k.group(1))].pop(0)}")
                        out.append(f"#   bounds: {p.bound.source}")
                out.append(f"#   {self.provenance(short=True)}")
            out.append(line)
        return "\n".join(out) + "\n"

    def save(self, directory) -> dict[str, Path]:
        """Write the calibration's files into `directory`; returns their paths."""
        import json

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        written = {}
        path = d / "calibrated.toml"
        path.write_text(self.rig_toml())
        written["calibrated.toml"] = path
        df = self.to_pandas()
        df.drop(columns=["ratio"]).to_csv(d / "calibration.csv", index=False)
        written["calibration.csv"] = d / "calibration.csv"
        hist = self.history()
        hist.to_csv(d / "evaluations.csv", index=False)
        written["evaluations.csv"] = d / "evaluations.csv"
        from .sweep import _have
        if _have("pyarrow"):              # the [sweep] extra
            hist.to_parquet(d / "evaluations.parquet", index=False)
            written["evaluations.parquet"] = d / "evaluations.parquet"
        import io
        import base64
        buf = io.BytesIO()
        self.plot().savefig(buf, format="png", dpi=110)
        (d / "convergence.png").write_bytes(buf.getvalue())
        written["convergence.png"] = d / "convergence.png"
        (d / "calibration.json").write_text(json.dumps(self.to_json(), indent=2, default=str))
        written["calibration.json"] = d / "calibration.json"
        (d / "report.html").write_text(self.html(base64.b64encode(buf.getvalue()).decode()))
        written["report.html"] = d / "report.html"
        return written

    def to_json(self) -> dict:
        return {
            "spec": {"observed": self.observed.source, "base_rig": self.base.name,
                     "free": [{"name": p.name, "table": p.table, "field": p.field,
                               "index": p.index, "kind": p.bound.kind, "unit": p.unit,
                               "lower": p.lower, "upper": p.upper, "start": p.start,
                               "bounds_source": p.bounds_source, "source": p.bound.source}
                              for p in self.free],
                     "fitted_cells": self.fitted, "held_out_cells": self.held_out,
                     "stability_penalty": STABILITY_PENALTY},
            "settings": self.settings,
            "best": {p.name: float(x) for p, x in zip(self.free, self.x)},
            "loss": self.loss, "loss_held_out": self.loss_held_out,
            "evaluations": len(self.evaluations),
            "cells": {k: {"simulated_mm": v[0], "stable": v[1], "status": v[2]}
                      for k, v in self.cells.items()},
            "identifiability": self.identifiability,
            "seed_check": self.seed_check,
        }

    def html(self, png_b64: str | None = None) -> str:
        """A small self-contained HTML page: `html_section` with a head and a style."""
        return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>softarm calibrate</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}}
table{{border-collapse:collapse}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
td:first-child,td:last-child{{text-align:left}}img{{max-width:100%}}</style></head><body>
{self.html_section(png_b64)}
</body></html>"""

    def seed_summary(self) -> str:
        """One sentence on how the best point's cells depend on the noise seed."""
        if not self.seed_check:
            return "no seed check (check_seeds = 0)"
        n = next(iter(self.seed_check.values()))["seeds"]
        frag = self.fragile_cells
        late = [lab for lab, c in self.seed_check.items() if c.get("late")]
        tail = ("; diverges only late in the run (a shorter run would call it stable): "
                + ", ".join(f"{lab} at {min(self.seed_check[lab]['diverged_at_s']):.1f}-"
                            f"{max(self.seed_check[lab]['diverged_at_s']):.1f} s" for lab in late)
                if late else "")
        if not frag:
            return f"every stability verdict is the same at all {n} seeds checked" + tail
        return ("NOT ROBUST: the stability verdict changes with the noise seed for "
                + ", ".join(f"{lab} (stable at {self.seed_check[lab]['stable']} of {n} seeds)"
                            for lab in frag)
                + "; refit with seeds > 1 before trusting it" + tail)

    def _seed_html(self) -> str:
        import html as _h
        if not self.seed_check:
            return ""
        rows = "".join(
            f"<tr><td>{_h.escape(lab)}</td><td>{c['stable']} of {c['seeds']}</td>"
            f"<td>{_mm(c['min_mm'])} – {_mm(c['max_mm'])}</td></tr>"
            for lab, c in self.seed_check.items())
        n = next(iter(self.seed_check.values()))["seeds"]
        return (f"<h3>Seed check</h3><p>The best point's cells at {n} noise seeds: "
                f"{_h.escape(self.seed_summary())}.</p><table><tr><th>data ID</th>"
                f"<th>stable</th><th>error range over the stable seeds [mm]</th></tr>{rows}</table>")

    def html_section(self, png_b64: str | None = None) -> str:
        """The calibration as an HTML fragment (h2 + tables + embedded convergence PNG), to
        embed in another report (e.g. the study's)."""
        import html as _h

        esc = _h.escape
        if png_b64 is None:
            import base64
            import io
            buf = io.BytesIO()
            self.plot().savefig(buf, format="png", dpi=110)
            png_b64 = base64.b64encode(buf.getvalue()).decode()
        df = self.to_pandas()

        def cell_rows(sub):
            return "".join(
                "<tr>" + "".join(f"<td>{esc(str(v))}</td>" for v in (
                    r.label, _mm(r.observed_mm), _mm(r.simulated_mm),
                    "" if math.isnan(r.ratio) else f"{r.ratio:.2f}",
                    r.stable_observed, r.stable_simulated)) + "</tr>"
                for r in sub.itertuples())

        head = ("<tr><th>data ID</th><th>observed [mm]</th><th>simulated [mm]</th>"
                "<th>sim/obs</th><th>stable (observed)</th><th>stable (simulated)</th></tr>")
        fitted = df[df.held_out == "no"]
        held = df[df.held_out == "yes"]
        held_html = (f"<h3>Held out: predictions (not fitted)</h3><table>{head}"
                     f"{cell_rows(held)}</table><p>loss on the held-out cells: "
                     f"{self.loss_held_out:.4g}</p>") if len(held) else ""
        prow = "".join(
            "<tr>" + "".join(f"<td>{esc(str(v))}</td>" for v in (
                r.name, f"{r.start:.4g}", f"[{r.lower:g}, {r.upper:g}]", f"{r.fitted:.4g}",
                f"{r.change_pct:+.1f} %", r.unit, f"{r.near_best_spread:.2f}",
                f"{r.profile_minus:+.3g} / {r.profile_plus:+.3g}",
                "yes" if r.pinned_down else "NO", r.source)) + "</tr>"
            for r in self.parameters().itertuples())
        s = self.settings
        return f"""<section class="calibration">
<h2>Calibration: a rig fitted to an observed Table II</h2>
<p>The values below are a <b>fit</b> to {esc(self.observed.source)}, not measurements. Base rig
{esc(self.base.name)}; {len(self.evaluations)} study evaluations (differential evolution, seed
{esc(str(s.get('seed')))}), {esc(str(s.get('duration_s')))} s per run, wall time
{s.get('wall_s', float('nan')):.0f} s. {_loss_text(s.get('loss', 'mean'))}: {self.loss:.4g}.</p>
<h3>Fitted cells</h3><table>{head}{cell_rows(fitted)}</table>
{held_html}
<h3>Free parameters</h3>
<table><tr><th>name</th><th>start</th><th>bounds</th><th>fitted</th><th>change</th><th>unit</th>
<th>near-best spread / bounds</th><th>profile: loss change at ∓{PROFILE_STEP:g} of the bounds</th>
<th>pinned down</th><th>bounds source</th></tr>{prow}</table>
<p>{esc(_ident_note())}</p>
{self._seed_html()}
<h3>Convergence</h3><img src="data:image/png;base64,{png_b64}">
</section>"""


def _loss_text(norm: str) -> str:
    """What the loss of `study_loss` with this norm is, for the report."""
    if norm == "worst":
        return ("Loss (worst cell) = the largest (log(simulated/observed))<sup>2</sup> of the "
                f"fitted cells whose stability agrees, plus {STABILITY_PENALTY:g} per cell "
                "whose verdict disagrees")
    return ("Loss = mean over the fitted cells of (log(simulated/observed))<sup>2</sup>, plus "
            f"{STABILITY_PENALTY:g} per cell whose stability verdict disagrees")


def _mm(v) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


#: near-best set: evaluations with loss <= best * (1 + IDENT_REL) + IDENT_ABS
IDENT_REL, IDENT_ABS = 0.1, 0.01
#: a parameter whose near-best points spread over more than this fraction of its bounds
#: is reported as not pinned down by the data
IDENT_SPREAD = 0.3
#: profile step: the best point moved by this fraction of the bounds, each way, per parameter
PROFILE_STEP = 0.1


def _ident_note() -> str:
    return (f"Near-best spread: the 10-90 % range of the parameter over every evaluation whose "
            f"loss is within best x {1 + IDENT_REL:g} + {IDENT_ABS:g}, as a fraction of its "
            f"bounds; above {IDENT_SPREAD:g} the data does not pin the parameter down (other "
            "values fit about as well; judged with 5 or more such points). The points are those "
            "the optimiser visited, so a small spread can also mean an unexplored direction. "
            f"Profile: the loss change when the best point moves by {PROFILE_STEP:g} of the "
            f"bounds in this parameter alone; below {IDENT_ABS:g} both ways, the cells barely "
            "feel the parameter.")


def identifiability(free: Sequence[FreeParameter], evaluations: Sequence[dict],
                    profile: Sequence[dict] | None = None) -> list[dict]:
    """Per free parameter: does the data pin it down?

    Two checks, both on evaluations already made:

    - near-best spread: ``low``/``high`` are the 10th/90th percentiles of the parameter over the
      evaluations whose loss is within ``best * (1 + IDENT_REL) + IDENT_ABS``, and
      ``spread = (high - low) / (upper - lower)``; more than `IDENT_SPREAD` means other values
      fit about as well (judged with at least 5 such points);
    - profile: the loss at the best point moved by ± `PROFILE_STEP` of the bounds in this
      parameter alone; pinned only if the loss rises by at least `IDENT_ABS` on every side
      that could be evaluated (a side where it falls means the fit is not at a minimum along
      it, which counts as not pinned).

    `evaluations` are the optimiser's own; the profile runs are not part of the spread (they
    sit on the axes through the best point by construction).

    Returns ``[{"name", "spread", "low", "high", "n_near_best", "profile_minus",
    "profile_plus", "pinned"}]`` where ``pinned`` is False if a check says not pinned, True if
    the checks that could be made say pinned, None if neither could be made.
    """
    losses = np.array([e["loss"] for e in evaluations], dtype=float)
    xs = np.array([e["x"] for e in evaluations], dtype=float).reshape(len(evaluations), -1)
    best = np.nanmin(losses) if len(losses) and np.isfinite(losses).any() else np.nan
    near = losses <= best * (1 + IDENT_REL) + IDENT_ABS if np.isfinite(best) else \
        np.zeros(len(losses), bool)
    prof = {p["name"]: p for p in (profile or [])}
    out = []
    for j, p in enumerate(free):
        v = xs[near, j]
        lo, hi = (np.percentile(v, [10, 90]) if v.size else (np.nan, np.nan))
        spread = float((hi - lo) / (p.upper - p.lower))
        verdicts = []
        if near.sum() >= 5:
            verdicts.append(spread <= IDENT_SPREAD)
        pr = prof.get(p.name, {})
        dm, dp = pr.get("minus", float("nan")), pr.get("plus", float("nan"))
        sides = [d for d in (dm, dp) if math.isfinite(d)]
        if sides:
            # pinned only if moving it either way costs at least IDENT_ABS; a side where the
            # loss falls means the fit is not at a minimum along this parameter
            verdicts.append(min(sides) >= IDENT_ABS)
        out.append({"name": p.name, "spread": spread, "low": float(lo), "high": float(hi),
                    "n_near_best": int(near.sum()), "profile_minus": dm, "profile_plus": dp,
                    "pinned": (all(verdicts) if verdicts else None)})
    return out


def _profile_points(x, free, step=PROFILE_STEP):
    """[(parameter index, side, point)] for the 1-D profile around x."""
    pts = []
    for j, p in enumerate(free):
        for side, sign in (("minus", -1.0), ("plus", 1.0)):
            y = np.array(x, dtype=float)
            y[j] = min(max(y[j] + sign * step * (p.upper - p.lower), p.lower), p.upper)
            if y[j] != x[j]:
                pts.append((j, side, y))
    return pts


# =========================================================================== calibrate
def calibrate(observed, *, rig: RigModel | str = DEFAULT_BASE,
              free: str | Sequence[str] | None = None, hold_out: str | Sequence[str] | None = None,
              duration: float = DEFAULT_DURATION, jobs: int = 1, seed: int = 0,
              budget: int = DEFAULT_BUDGET, model: Arm | None = None,
              polish: bool = False, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None, seeds: int = 1,
              check_seeds: int = 3, loss: str = "mean") -> CalibrationResult:
    """Fit the free rig parameters so that the simulated study reproduces `observed`.

    Parameters
    ----------
    observed : path, "paper", mapping or ObservedTable
        The observed Table II: a CSV (`read_observed`), ``"paper"`` (the shipped Table II),
        or ``{label: mean_task_mm or None}``.
    rig : RigModel or str
        Base rig: start point of the search and the values that are not free (default
        ``nominal``, the identified model).
    free : str or sequence of str, optional
        Free parameters (`resolve_free`); default `DEFAULT_FREE`.
    hold_out : str or sequence of str, optional
        fnmatch patterns on the labels (``"*-3"``): matching cells are left out of the loss
        and reported as predictions.
    duration : float
        Simulated seconds per run [s] (as `softarm paper --duration`).
    jobs : int
        Worker processes of the local Dask cluster evaluating candidates (1: this process);
        see `softarm.experiments.sweep.Engine`.
    seed : int
        Seeds the optimiser and, as in `softarm paper --seed`, the runs (seed + paper index).
    budget : int
        Maximum number of study evaluations (each simulates every observed cell once).
    model : Arm, optional
        The controllers' model (default the ``nominal`` arm, as `softarm paper`).
    polish : bool
        Spend up to a quarter of the budget on a bounded Nelder–Mead from the best point.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler: the candidates are evaluated on its
        workers (one task per candidate). The result does not depend on where they ran.
    progress : callable, optional
        ``progress(evaluations_done, budget)``.
    seeds : int
        Noise realisations per fitted cell in every evaluation (default 1). The loss is the
        mean over them, so a stability verdict that depends on the noise is not rewarded;
        each evaluation costs `seeds` times as much. The reported cells are those of the
        first (the `softarm paper --seed S` numbers).
    check_seeds : int
        After the search, simulate every cell of the best point at this many further seeds
        (offsets of `SEED_STRIDE`) and report how robust each verdict and error is
        (`CalibrationResult.seed_check`); 0 = no check.
    loss : {"mean", "worst"}
        The norm of `study_loss` the search minimises: the mean over the cells (default), or
        the worst cell's squared log-ratio plus the penalty of each disagreeing verdict (for
        "every cell within a factor of the observed").

    Returns
    -------
    CalibrationResult
    """
    from scipy.optimize import differential_evolution, minimize

    from .sweep import Engine

    obs = _as_observed(observed)
    base = load_rig(rig)
    params = resolve_free(free, base)
    if duration <= 3.0:
        raise ValueError(f"duration must exceed the 3 s transient the statistics leave out "
                         f"(got {duration:g} s)")
    for name, v, lo in (("seeds", seeds, 1), ("check_seeds", check_seeds, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= 100:
            raise ValueError(f"{name} must be an integer in [{lo}, 100] (got {v!r})")
    if loss not in LOSS_NORMS:
        raise ValueError(f"loss must be one of {', '.join(LOSS_NORMS)} (got {loss!r})")
    norm = loss         # the name `loss` is the profile's loop variable below
    budget = int(budget)
    if budget < 2:
        raise ValueError(f"budget must be >= 2 study evaluations (got {budget})")
    patterns = [hold_out] if isinstance(hold_out, str) else list(hold_out or [])
    held = [lab for lab in obs.labels if any(fnmatch.fnmatchcase(lab, pat) for pat in patterns)]
    for pat in patterns:
        if not any(fnmatch.fnmatchcase(lab, pat) for lab in obs.labels):
            raise ValueError(f"hold-out pattern {pat!r} matches no observed label "
                             f"({', '.join(obs.labels)})")
    fitted = [lab for lab in obs.labels if lab not in held]
    if not fitted:
        raise ValueError(f"hold-out {patterns} leaves no cell to fit")
    model = model if model is not None else RigModel.preset("nominal").arm
    start = np.array([p.start for p in params])
    for j, p in enumerate(params):
        # every bound must give a rig the rig's own validation accepts (the others at their
        # start): refused before the search, not as a worker's traceback in the middle of it
        for v in (p.lower, p.upper):
            x = start.copy()
            x[j] = v
            try:
                apply_free(base, params, x)
            except ValueError as exc:
                raise ValueError(f"--free {p.name}: its bound {v:g} gives a rig that is not "
                                 f"valid ({exc}); narrow the bounds (name=LO:HI)") from None
    problem = _Problem(obs, tuple(fitted), tuple(held), base, model, tuple(params),
                       float(duration), int(seed), int(seeds), norm)
    bounds = [(p.lower, p.upper) for p in params]
    x0 = np.array([p.start for p in params])
    import resource
    t0, c0 = time.perf_counter(), time.process_time()
    ch0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # the profile (2 evaluations per parameter) comes out of the budget when it fits in a
    # tenth of it
    n_profile = 2 * len(params) if budget >= 20 * len(params) else 0
    de_budget = budget - n_profile - ((budget - n_profile) // 4 if polish else 0)
    popsize, maxiter = _de_sizes(len(params), max(1, de_budget - 1))
    engine = None
    jobs = max(1, min(int(jobs), os.cpu_count() or 1))
    rec = _Recorder(problem, None, budget, progress)
    rec.run([x0])            # here: the start point (and compile errors) before any cluster
    try:
        if jobs > 1 or scheduler is not None:
            engine = Engine(scheduler, jobs if scheduler is None else None)
            if engine.kind == "process":
                engine = None
            else:
                engine.__enter__()
                rec.engine = engine
        rec.budget = min(budget, 1 + de_budget)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # +inf beyond the budget
            differential_evolution(
                lambda x: 0.0, bounds, x0=x0, seed=seed, popsize=popsize, maxiter=maxiter,
                init="latinhypercube", updating="deferred", workers=rec, polish=False,
                tol=0.0, atol=0.0,
                callback=lambda *a, **k: rec.spent >= rec.budget)
        rec.budget = budget
        best_i = int(np.argmin([r["loss"] for r in rec.records]))
        if polish and rec.spent < budget - n_profile:
            bx = np.array(rec.records[best_i]["x"])
            rec.budget = budget - n_profile
            minimize(lambda x: rec.run([x])[0], bx, method="Nelder-Mead", bounds=bounds,
                     options={"maxfev": budget - n_profile - rec.spent, "xatol": 1e-4,
                              "fatol": 1e-5, "initial_simplex": _simplex(bx, bounds)})
            rec.budget = budget
        profile = []
        n_search = len(rec.records)        # the optimiser's evaluations; profile runs follow
        if n_profile:
            best_i = int(np.argmin([r["loss"] for r in rec.records]))
            bx, bl = np.array(rec.records[best_i]["x"]), rec.records[best_i]["loss"]
            pts = _profile_points(bx, params)
            losses = rec.run([y for _, _, y in pts])
            prof = {p.name: {"name": p.name, "minus": float("nan"), "plus": float("nan")}
                    for p in params}
            for (j, side, _), loss in zip(pts, losses):
                prof[params[j].name][side] = loss - bl
            profile = list(prof.values())
        checks = {}
        if check_seeds:
            best_i = int(np.argmin([r["loss"] for r in rec.records]))
            bx = rec.records[best_i]["x"]
            # seeds the search never saw: the fit used offsets 0 .. seeds - 1 (x SEED_STRIDE)
            items = [[bx, SEED_STRIDE * (seeds - 1 + k)] for k in range(1, check_seeds + 1)]
            runs = ([r for b in engine.map(_seed_batch, problem, [[it] for it in items])
                     for r in b] if engine is not None else _seed_batch(problem, items))
            checks = seed_check([rec.records[best_i]["cells"]] + runs, float(duration))
        engine_info = ({"kind": engine.kind, "workers": engine.n_workers(),
                        "scheduler": engine.scheduler} if engine is not None else
                       {"kind": "process", "workers": 1, "scheduler": "process"})
    finally:
        if engine is not None:
            engine.close()
    ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0 + (ch1.ru_utime + ch1.ru_stime - ch0.ru_utime - ch0.ru_stime)
    best_i = int(np.argmin([r["loss"] for r in rec.records]))
    best = rec.records[best_i]
    x = np.array(best["x"])
    cells = best["cells"]
    loss_h = study_loss(obs, cells, held, norm=norm) if held else float("nan")
    rig_fit = apply_free(base, params, x).replace(name=f"calibrated-{base.name}")
    import datetime
    import platform
    import numba
    import scipy
    from softarm._version import __version__
    settings = {"duration_s": float(duration), "seed": int(seed), "budget": budget,
                "jobs": jobs, "engine": engine_info, "hold_out": patterns, "polish": polish,
                "de_popsize_multiplier": popsize, "de_maxiter": maxiter,
                "seeds": int(seeds), "check_seeds": int(check_seeds), "loss": norm,
                # cpu_s: this process and the local workers it reaped; not a remote cluster's
                "wall_s": wall, "cpu_s": cpu,
                "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                "versions": {"softarm": __version__, "numpy": np.__version__,
                             "scipy": scipy.__version__, "numba": numba.__version__,
                             "python": platform.python_version()}}
    return CalibrationResult(rig=rig_fit, base=base, free=params, x=x, loss=float(best["loss"]),
                             loss_held_out=loss_h, cells=cells, observed=obs, fitted=fitted,
                             held_out=held, evaluations=rec.records,
                             identifiability=identifiability(params, rec.records[:n_search],
                                                             profile),
                             settings=settings, seed_check=checks)


def _simplex(x, bounds, frac: float = 0.1) -> np.ndarray:
    """Initial Nelder–Mead simplex: x and one step of frac x (bound width) per coordinate."""
    pts = [np.array(x, dtype=float)]
    for j, (lo, hi) in enumerate(bounds):
        y = pts[0].copy()
        step = frac * (hi - lo)
        y[j] = y[j] + step if y[j] + step <= hi else y[j] - step
        pts.append(y)
    return np.array(pts)
