"""Tracking runs and the study on an N-section rig: ``softarm track --rig two-section`` and
``softarm study multisection``.

`multisection_scenarios()` lists the study's 16 runs: AP and PDFL (Table I gains) on the
"two-section" rig, each on its "two-section-nominal" model, tracking the 3-D figure-eight
(`FigureEight3D`) and the circle at 1 and 3 rad/s, free and with a loose 0.5 kg payload.
Labels follow the paper's data IDs with the path added: ``[controller]-[path]-[F|L<100 g
units>]-[rad/s]``, path ``C`` (circle) or ``8`` (figure-eight), e.g. ``AP-8-L5-3``.

`run_scenarios` runs them (`simulate_multisection`, compiled), `write_outputs` writes what
`softarm paper` writes for the one-section arm: one run log per run in the experiment-log
format (``runs/<label>.parquet``, 3N columns per quantity named by section, see
`MSResult.to_log`), ``runs/<label>-metrics.json``, a tracking figure per scenario
(``fig-<key>.png``), ``boxplot.png``, ``table.csv`` / ``table.md``, ``study.json`` and a
self-contained ``report.html``.

Errors are the paper's: per-sample L2 norms after the transient (the 2 s start ramp + 1 s);
the task-space error uses the forward kinematics of the encoder-measured elongations on the
controllers' model, as the paper does (``mean_task_true_mm``: the rig's true tip).
Run i of a study takes seed + i; the seed drives the rig's pressure-sensor noise (the
payload starts at rest), which the controllers do not read: it changes the logged
``p_meas`` columns, not the tracking.
"""

from __future__ import annotations

import html
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from softarm._version import __version__
from softarm.twin.multisection_sim import _STATUS as _RUN_STATUS
from softarm.twin.multisection_sim import (MULTISECTION_PRESETS, MultiSectionRig, MultiSectionRun,
                                           load_multisection_rig, simulate_multisection)
from softarm.model.payloads import Payload
from softarm.results import TimeResponse, stop_time

__all__ = ["study_multisection", "MultiSectionStudy", "MSScenario", "MSResult",
           "multisection_scenarios", "make_path", "PATHS",
           "PATH_HEIGHT", "TRANSIENT_S", "is_multisection_rig", "load_multisection_model",
           "run_scenario", "run_scenarios", "ms_metrics", "study_table", "findings",
           "tracking_figure", "boxplot_figure", "write_outputs"]

#: plane / mean height of the study's paths below the base [m] (chosen: the two-section arm
#: hangs ~0.29 m long at rest; 0.33 m needs elongations of the order of the one-section
#: study's, within the regulators' range, for both paths)
PATH_HEIGHT = 0.33
#: the paths by CLI name: circle (the paper's, radius 0.05 m) and 3-D figure-eight
#: (amplitude 0.05 m, depth 0.02 m), both at `PATH_HEIGHT`
PATHS = ("circle", "figure8")
_PATH_CODE = {"circle": "C", "figure8": "8"}
#: start ramp (2 s) + settling (1 s) left out of the error statistics [s], as in the paper study
TRANSIENT_S = 3.0
_RAMP_S = 2.0
#: MultiSectionRun.status -> a status code (0: done)
_STATUS_CODE = {v: k for k, v in _RUN_STATUS.items()}
#: as `softarm.io.reports.COLORS` (not imported from there: it loads matplotlib)
COLORS = {"AP": "tab:red", "PDFL": "tab:blue"}


def make_path(name: str, omega: float):
    """The study's path `name` (`PATHS`) at speed omega [rad/s]."""
    from softarm.model.multisection_references import FigureEight3D
    from softarm.model.references import Circle

    if name == "circle":
        return Circle(radius=0.05, height=PATH_HEIGHT, omega=float(omega))
    if name == "figure8":
        return FigureEight3D(amplitude=0.05, height=PATH_HEIGHT, depth=0.02, omega=float(omega))
    raise ValueError(f"unknown path {name!r}; choose one of {', '.join(PATHS)}")


@dataclass(frozen=True)
class MSScenario:
    """One N-section tracking run.

    Parameters
    ----------
    controller : {"ap", "pdfl"}
    path : {"circle", "figure8"}
    omega : float
        Path speed [rad/s].
    payload_kg : float
        Loose payload mass [kg] (0 = none); N-section rigs take loose payloads only.
    """

    controller: str
    path: str
    omega: float
    payload_kg: float = 0.0

    def __post_init__(self):
        if self.controller.lower() not in ("ap", "pdfl"):
            raise ValueError(f"controller must be 'ap' or 'pdfl' (got {self.controller!r})")
        if self.path not in PATHS:
            raise ValueError(f"path must be one of {', '.join(PATHS)} (got {self.path!r})")

    @property
    def payload(self) -> Payload:
        return Payload.loose(self.payload_kg) if self.payload_kg > 0 else Payload.none()

    @property
    def key(self) -> str:
        """The scenario without the controller (AP and PDFL share it), e.g. ``8-L5-3``."""
        return f"{_PATH_CODE[self.path]}-{self.payload.label}-{self.omega:g}"

    @property
    def label(self) -> str:
        name = "AP" if self.controller.lower() == "ap" else "PDFL"
        return f"{name}-{self.key}"


def multisection_scenarios() -> list[MSScenario]:
    """The study's 16 runs: for each path, payload (none, loose 0.5 kg) and speed (1, 3
    rad/s), AP then PDFL."""
    return [MSScenario(c, path, w, kg) for path in PATHS for kg in (0.0, 0.5)
            for w in (1.0, 3.0) for c in ("ap", "pdfl")]


# --------------------------------------------------------------------------- rigs and models
def is_multisection_rig(spec) -> bool:
    """Whether `spec` names an N-section rig: a preset of `MULTISECTION_PRESETS`, a
    `MultiSectionRig`, or a TOML file with ``[[section]]`` tables.

    A file that cannot be read or parsed is not one (the one-section loader then reports
    what is wrong with it).
    """
    from softarm.model.parameters import MAX_TOML_BYTES, parse_toml

    if isinstance(spec, MultiSectionRig):
        return True
    text = str(spec)
    if text in MULTISECTION_PRESETS:
        return True
    path = Path(text)
    try:
        if not path.is_file() or path.stat().st_size > MAX_TOML_BYTES:
            return False
        data = parse_toml(path.read_bytes(), text)
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and "section" in data


def load_multisection_model(spec, rig: MultiSectionRig):
    """The controllers' N-section model (a `MultiSectionArm`).

    ``"nominal"``: the ``two-section-nominal`` preset for the ``two-section`` rig, else the
    rig's own sections (a controller that knows the truth; say so in the outputs). Otherwise
    an N-section preset or rig file, whose sections are taken. Raises ValueError if the
    number of sections differs from the rig's.
    """
    if spec is None or str(spec) == "nominal":
        if rig.name == "two-section":
            return MultiSectionRig.preset("two-section-nominal").arm
        return rig.arm
    model = load_multisection_rig(spec).arm
    if model.n_sections != rig.n_sections:
        raise ValueError(f"model {spec} has {model.n_sections} sections, the rig "
                         f"{rig.name!r} {rig.n_sections}")
    return model


# --------------------------------------------------------------------------- runs
def _section_components(n_sections: int) -> tuple:
    """Component names of a per-actuator signal of an N-section arm: ``s<j>_<i>``."""
    return tuple(f"s{j + 1}_{i + 1}" for j in range(n_sections) for i in range(3))


class MSResult(TimeResponse):
    """One N-section run with what its outputs need: a `~softarm.results.TimeResponse`.

    Signals (units in `softarm.results.SIGNALS`): ``q`` true, ``q_meas`` encoder-measured
    and ``q_ref`` reference elongations (K, 3N) [m], ``tau`` (K, 3N) [N], ``p_cmd`` and
    ``p_meas`` (K, 3N) [Pa], with components ``s<j>_<i>`` (section j from the base, actuator
    i); ``tip_true`` the rig's tip, ``p_ref`` the reference tip and ``tip_meas`` (K, 3) [m]
    (forward kinematics of the encoder-measured elongations on the controllers' model: what
    the task-space error is computed from, as in the paper); ``saturated`` (K,) commands at a
    bound of the pressure range (when the controller's description gives that range).

    The signals are the run's only copy: `errors`, `metrics` and `to_log` read them, so
    ``res["tip_meas"] = ...`` or ``res.replace(q_meas=...)`` is what they see (a signal
    derived from another, ``tip_meas`` from ``q_meas`` or ``saturated`` from ``p_cmd``, is
    not recomputed). `run` is a view of them as a `MultiSectionRun`.

    Parameters
    ----------
    scenario : MSScenario
    run : MultiSectionRun
        The simulator's arrays: they become the signals (shared, not copied), its status the
        result's ``status`` (0: done) and ``reason``.
    tip_meas : (K, 3) [m]
    seed : int
        The run's seed (its pressure-sensor noise).
    rig : dict, optional
        The rig (`MultiSectionRig.to_dict`).

    Attributes
    ----------
    scenario : MSScenario
    rig : dict
    saturated_commands : int
        Commands clipped to the pressure range over the whole run.
    loop_cpu_s, loop_wall_s : float
        CPU and wall time of the compiled loop [s].
    """

    _done_text = "completed"
    _stop_word = "unstable"

    def __init__(self, scenario: MSScenario, run: MultiSectionRun, tip_meas: np.ndarray,
                 seed: int = 0, rig: dict | None = None):
        r = run
        comps = _section_components(r.q.shape[1] // 3)
        signals = {"q": r.q, "q_meas": r.q_measured, "q_ref": r.q_ref, "tau": r.tau,
                   "p_cmd": r.p_cmd, "p_meas": r.p_measured, "tip_true": r.tip,
                   "p_ref": r.tip_ref, "tip_meas": tip_meas}
        p_range = (r.meta.get("controller") or {}).get("p_range")
        if p_range is not None:
            lo, hi = p_range
            signals["saturated"] = np.count_nonzero((r.p_cmd <= lo) | (r.p_cmd >= hi), axis=1)
        code = _STATUS_CODE.get(r.status, -1)
        TimeResponse.__init__(
            self, r.t, signals, meta={**r.meta, "label": scenario.label, "seed": int(seed)},
            status=code, reason=r.status, t_stop=stop_time(r.t, code, r.meta.get("dt", 1e-3)),
            components={k: comps for k in ("q", "q_meas", "q_ref", "tau", "p_cmd", "p_meas")})
        self.scenario = scenario
        self.rig = dict(rig or {})
        self.saturated_commands = int(r.saturated)
        self.loop_cpu_s = float(r.loop_cpu_s)
        self.loop_wall_s = float(r.loop_wall_s)

    def _status_text(self, status: int) -> str:
        return _RUN_STATUS.get(status, f"status {status}")

    def _stop_time(self, status: int) -> float:
        # as `simulate_multisection`: its checks ran on the state after the tick's period
        return stop_time(self.t, status, self.meta.get("dt", 1e-3))

    @property
    def label(self) -> str:
        return self.scenario.label

    @property
    def seed(self) -> int:
        """The run's seed (its pressure-sensor noise; ``meta["seed"]``)."""
        return int(self.meta.get("seed", 0))

    @property
    def run_status(self) -> str:
        """The simulator's word for how the run ended: "done" or the reason it stopped."""
        return _RUN_STATUS[0] if self.stable else self.reason

    @property
    def run(self) -> MultiSectionRun:
        """The run as the simulator returns it, built from the signals (arrays shared)."""
        return MultiSectionRun(
            t=self.t, q=self["q"], q_measured=self["q_meas"], q_ref=self["q_ref"],
            tip=self["tip_true"], tip_ref=self["p_ref"], tau=self["tau"], p_cmd=self["p_cmd"],
            p_measured=self["p_meas"], saturated=self.saturated_commands,
            status=self.run_status, loop_cpu_s=self.loop_cpu_s, loop_wall_s=self.loop_wall_s,
            meta={k: v for k, v in self.meta.items() if k != "label"})

    @property
    def n_sections(self) -> int:
        return self["q_meas"].shape[1] // 3

    def replace(self, **changes) -> "MSResult":
        """`TimeResponse.replace` (signals by name, ``t``, ``meta``, ``status``, ``reason``,
        ``t_stop``), and ``scenario``, ``seed`` and ``rig``."""
        scenario = changes.pop("scenario", None)
        seed = changes.pop("seed", None)
        rig = changes.pop("rig", None)
        new = super().replace(**changes)
        if scenario is not None:
            new.scenario = scenario
            new.meta["label"] = scenario.label
        if seed is not None:
            new.meta["seed"] = int(seed)
        if rig is not None:
            new.rig = dict(rig)
        return new

    def errors(self) -> dict:
        """Per-sample L2 errors [m], (K,) each: ``task`` (FK of the measured q), ``task_true``
        (the rig's tip) and ``actuator`` (norm of the 3N elongation errors, measured q)."""
        ref = self["p_ref"]
        return {"task": np.linalg.norm(self["tip_meas"] - ref, axis=1),
                "task_true": np.linalg.norm(self["tip_true"] - ref, axis=1),
                "actuator": np.linalg.norm(self["q_meas"] - self["q_ref"], axis=1)}

    def saturated_ticks(self) -> np.ndarray:
        """(K,) bool: ticks with at least one command at a bound of the pressure range (the
        ``saturated`` signal; `~softarm.results.MissingSignalError` without it)."""
        return np.asarray(self["saturated"]) > 0

    def metrics(self, transient: float = TRANSIENT_S) -> dict:
        return ms_metrics(self, transient)

    def to_log(self):
        """The run as an `ExperimentLog` (docs/log-format.md).

        Columns: ``t``, then per quantity 3N columns named by section, ``<name>_s<j>_<i>``
        (section j = 1..N from the base, actuator i = 1..3): ``q`` measured elongations [m]
        (encoders), ``q_ref`` [m], ``q_true`` [m], ``tau`` [N], ``p_cmd`` [Pa], ``p_meas``
        [Pa] (pressure-sensor readings); and
        ``tip_x/y/z`` (FK of the measured q on the model), ``tip_true_x/y/z``,
        ``tip_ref_x/y/z`` [m], ``saturated`` (0/1; absent when the result has no
        ``saturated`` signal). The one-section canonical columns (``q_1`` ...) are not
        written: a one-section tool cannot mistake the log for its own.
        """
        from softarm.io.logs import ExperimentLog

        meta, cols = self._log_columns()
        return ExperimentLog.from_arrays(self.t, meta=meta, **cols)

    def _log_columns(self) -> tuple[dict, dict]:
        # (meta, columns) of `to_log`; `save` writes them without a DataFrame
        cols, units = {}, {}
        for name, sig, unit in (("q", "q_meas", "m"), ("q_ref", "q_ref", "m"),
                                ("q_true", "q", "m"), ("tau", "tau", "N"),
                                ("p_cmd", "p_cmd", "Pa"), ("p_meas", "p_meas", "Pa")):
            arr = self[sig]
            for j in range(self.n_sections):
                for i in range(3):
                    key = f"{name}_s{j + 1}_{i + 1}"
                    cols[key] = arr[:, 3 * j + i]
                    units[key] = unit
        for name, sig in (("tip", "tip_meas"), ("tip_true", "tip_true"), ("tip_ref", "p_ref")):
            arr = self[sig]
            for i, ax in enumerate("xyz"):
                cols[f"{name}_{ax}"] = arr[:, i]
                units[f"{name}_{ax}"] = "m"
        if "saturated" in self:
            cols["saturated"] = self.saturated_ticks().astype(float)
            units["saturated"] = ""
        meta_extra = {k: v for k, v in self.meta.items() if k not in ("final_state",)}
        meta_extra.update(label=self.label, n_sections=self.n_sections,
                          columns="<name>_s<section>_<actuator>, sections from the base",
                          status=self.run_status, saturated_commands=self.saturated_commands,
                          rig_model=self.rig)
        meta = {"source": "simulated", "rig": f"{self.meta.get('rig', 'custom')} (simulated, "
                f"{self.n_sections} sections)", "seed": self.seed,
                "sample_rate_hz": 1.0 / self.meta.get("dt", 1e-3), "units": units,
                "extra": meta_extra}
        return meta, cols

    def save(self, directory, log_format: str = "parquet",
             log_precision: str | None = None) -> dict:
        """Write ``<label>.parquet`` (or ``.csv`` + ``.json``) and ``<label>-metrics.json``;
        `log_precision` as `softarm.io.logs.study_log_precision` (None: float32 Parquet)."""
        from softarm.io.logs import study_log_precision, write_arrays

        precision = study_log_precision(log_format, log_precision)
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        meta, cols = self._log_columns()   # what to_log().write writes, without the DataFrame
        log, side = write_arrays(d / self.label, self.t, cols, meta=meta, format=log_format,
                                 precision=precision)
        mpath = d / f"{self.label}-metrics.json"
        mpath.write_text(json.dumps({"label": self.label, **self.metrics()}, indent=2))
        out = {"log": log, "metrics": mpath}
        if side is not None:
            out["json"] = side
        return out


def _stats(e_mm: np.ndarray, name: str) -> dict:
    if e_mm.size == 0:
        return {f"{k}_{name}_mm": math.nan for k in ("mean", "std", "rms", "max")}
    return {f"mean_{name}_mm": float(np.mean(e_mm)), f"std_{name}_mm": float(np.std(e_mm)),
            f"rms_{name}_mm": float(np.sqrt(np.mean(e_mm ** 2))),
            f"max_{name}_mm": float(np.max(e_mm))}


def ms_metrics(result: MSResult, transient: float = TRANSIENT_S) -> dict:
    """Error statistics of a run after `transient` [s]: mean/std/rms/max of the ``task``,
    ``task_true`` and ``actuator`` errors [mm] (`MSResult.errors`), each section's mean
    actuator error, saturated ticks (over the same samples; None without a ``saturated``
    signal), stable, status."""
    keep = result.t >= transient
    out = {"transient_s": float(transient), "samples": int(keep.sum())}
    for name, e in result.errors().items():
        out.update(_stats(e[keep] * 1e3, name))
    dq = (result["q_meas"] - result["q_ref"])[keep]
    for j in range(result.n_sections):
        e = np.linalg.norm(dq[:, 3 * j:3 * j + 3], axis=1) * 1e3
        out[f"mean_actuator_s{j + 1}_mm"] = float(np.mean(e)) if e.size else math.nan
    out["saturated_ticks"] = (int(np.count_nonzero(result.saturated_ticks()[keep]))
                              if "saturated" in result else None)
    out["saturated_commands_total"] = int(result.saturated_commands)
    out["stable"] = bool(result.stable)
    out["status"] = result.run_status
    return out


def run_scenario(sc: MSScenario, rig: MultiSectionRig, model, duration: float,
                 seed: int = 0) -> MSResult:
    """Simulate one scenario: the controller (Table I gains) on `model`, the plant `rig`,
    its pressure-sensor noise from `seed`."""
    from softarm.control.multisection import make_multisection_controller
    from softarm.model.multisection_references import tip_positions

    ctrl = make_multisection_controller(sc.controller, model)
    run = simulate_multisection(rig, ctrl, make_path(sc.path, sc.omega), duration,
                                payload=sc.payload, ramp=_RAMP_S, seed=int(seed))
    tip_meas = tip_positions(model, run.q_measured) if run.t.size else np.zeros((0, 3))
    return MSResult(sc, run, tip_meas, int(seed), rig.to_dict())


def _group_job(args):
    """One scenario's runs (AP and PDFL): simulate, write their logs and the figure."""
    key, scs, rig, model, duration, seed0, out, log_format, log_precision = args
    results = [run_scenario(sc, rig, model, duration, seed0 + i) for i, sc in scs]
    if out is not None:
        from softarm.io.reports import write_png

        for r in results:
            r.save(Path(out) / "runs", log_format=log_format, log_precision=log_precision)
        write_png(tracking_figure(results), Path(out) / f"fig-{key}.png")
    return [(i, r) for (i, _), r in zip(scs, results)]


def run_scenarios(scenarios: Sequence[MSScenario], *, rig="two-section", model="nominal",
                  duration: float = 20.0, seed: int = 0, jobs: int = 1, out_dir=None,
                  log_format: str = "parquet", log_precision: str | None = None,
                  progress=None) -> list[MSResult]:
    """Run the scenarios; with `out_dir`, also write each run's log and metrics (``runs/``)
    and each scenario's tracking figure there, in the same (forked) worker processes.

    Parameters
    ----------
    scenarios : sequence of MSScenario
        E.g. `multisection_scenarios()`; AP and PDFL of one scenario share a job.
    rig : MultiSectionRig, preset name or rig file
        The truth plant.
    model : MultiSectionArm or str
        The controllers' model (`load_multisection_model`).
    duration : float
        Simulated seconds per run [s], more than the 3 s transient, at most 600.
    seed : int
        Base seed: run i takes seed + i (its pressure-sensor noise).
    jobs : int
        Worker processes (forked after the first job has compiled the kernels).
    out_dir : str or Path, optional
        Existing output folder; None writes nothing.
    log_format : {"parquet", "csv"}
        Format of the run logs.
    log_precision : {"float32", "float64"} or None
        Precision of their float columns but ``t`` (`softarm.io.logs.study_log_precision`):
        None is float32 for Parquet, float64 for CSV.
    progress : callable, optional
        Called with each finished `MSResult`.

    Returns
    -------
    list of MSResult
        In the order of `scenarios`.

    Raises
    ------
    ValueError
        On a bad rig, model or duration.
    """
    import multiprocessing as mp
    import os
    from concurrent.futures import ProcessPoolExecutor

    from softarm.io.logs import study_log_precision

    log_precision = study_log_precision(log_format, log_precision)   # checked before work
    rig = load_multisection_rig(rig)
    model = load_multisection_model(model, rig) if not hasattr(model, "n_sections") else model
    if model.n_sections != rig.n_sections:
        raise ValueError(f"the model has {model.n_sections} sections, the rig {rig.n_sections}")
    if not (isinstance(duration, (int, float)) and math.isfinite(duration)
            and TRANSIENT_S < duration <= 600.0):
        raise ValueError(f"duration must exceed the {TRANSIENT_S:g} s transient and be at most "
                         f"600 s (got {duration!r})")
    scenarios = list(scenarios)
    groups: dict[str, list] = {}
    for i, sc in enumerate(scenarios):
        groups.setdefault(sc.key, []).append((i, sc))
    if out_dir is not None:
        (Path(out_dir) / "runs").mkdir(parents=True, exist_ok=True)
    tasks = [(key, g, rig, model, float(duration), int(seed), out_dir, log_format, log_precision)
             for key, g in groups.items()]
    results: list = [None] * len(scenarios)

    def collect(done):
        for i, r in done:
            results[i] = r
            if progress:
                progress(r)

    if not tasks:
        return []
    collect(_group_job(tasks[0]))      # compiles (or loads the cache) before any fork
    jobs = max(1, min(int(jobs), len(tasks) - 1, os.cpu_count() or 1))
    if jobs <= 1:
        for t in tasks[1:]:
            collect(_group_job(t))
    else:
        from softarm._forking import fresh_fonts_after_fork
        fresh_fonts_after_fork()
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("fork")) as pool:
            for done in pool.map(_group_job, tasks[1:]):
                collect(done)
    return results


# --------------------------------------------------------------------------- tables
_TABLE_COLUMNS = ["label", "controller", "path", "omega", "payload_kg", "mean_task_mm",
                  "std_task_mm", "rms_task_mm", "max_task_mm", "mean_task_true_mm",
                  "mean_actuator_mm"]


def study_table(results: Sequence[MSResult], metrics: Sequence[dict] | None = None):
    """One row per run (pandas): the scenario and its error statistics [mm]."""
    import pandas as pd

    metrics = metrics if metrics is not None else [r.metrics() for r in results]
    n = max((r.n_sections for r in results), default=0)
    sec = [f"mean_actuator_s{j + 1}_mm" for j in range(n)]
    cols = _TABLE_COLUMNS + sec + ["saturated_ticks", "stable", "status"]
    rows = []
    for r, m in zip(results, metrics):
        sc = r.scenario
        rows.append({"label": r.label, "controller": sc.label.split("-")[0], "path": sc.path,
                     "omega": sc.omega, "payload_kg": sc.payload_kg,
                     **{k: m.get(k) for k in cols[5:]}})
    return pd.DataFrame(rows, columns=cols)


def findings(results: Sequence[MSResult], metrics: Sequence[dict] | None = None):
    """What the runs show, as (claim, holds, evidence) on the mean task-space error [mm]
    (an unstable run counts as infinitely bad)."""
    metrics = metrics if metrics is not None else [r.metrics() for r in results]
    by = {r.label: m for r, m in zip(results, metrics)}

    def mean(label):
        m = by.get(label)
        return m["mean_task_mm"] if m and m["stable"] else math.inf

    out = []
    pairs = [(a, "PDFL-" + a[3:]) for a in by if a.startswith("AP-") and "PDFL-" + a[3:] in by]
    if pairs:
        wins = [a for a, p in pairs if mean(a) < mean(p)]
        ev = ", ".join(f"{a[3:]}: {mean(a):.2f} vs {mean(p):.2f}" for a, p in pairs)
        out.append((f"AP lower than PDFL in every scenario (AP lower in {len(wins)} of "
                    f"{len(pairs)})", len(wins) == len(pairs), ev))
    for ctrl in ("AP", "PDFL"):
        grows, ev = [], []
        for lab in by:
            if lab.startswith(ctrl + "-") and lab.endswith("-1"):
                fast = lab[:-2] + "-3"
                if fast in by:
                    grows.append(mean(fast) > mean(lab))
                    ev.append(f"{lab[len(ctrl) + 1:-2]}: {mean(lab):.2f} -> {mean(fast):.2f}")
        if grows:
            out.append((f"{ctrl} error grows with speed (1 -> 3 rad/s; {sum(grows)} of "
                        f"{len(grows)})", all(grows), ", ".join(ev)))
        more, ev = [], []
        for lab in by:
            if lab.startswith(ctrl + "-") and "-F-" in lab:
                heavy = lab.replace("-F-", "-L5-")
                if heavy in by:
                    more.append(mean(heavy) > mean(lab))
                    ev.append(f"{lab[len(ctrl) + 1:].replace('-F', '')}: {mean(lab):.2f} -> "
                              f"{mean(heavy):.2f}")
        if more:
            out.append((f"{ctrl} error grows with the loose 0.5 kg payload ({sum(more)} of "
                        f"{len(more)})", all(more), ", ".join(ev)))
    unstable = [r.label for r in results if not r.stable]
    if results:
        out.append(("every run stable", not unstable, ", ".join(unstable) or "all stable"))
    return out


# --------------------------------------------------------------------------- figures
def _color(r: MSResult) -> str:
    return COLORS.get(r.label.split("-")[0], "tab:green")


def _scenario_title(r: MSResult) -> str:
    sc = r.scenario
    what = "no load" if sc.payload_kg <= 0 else f"{sc.payload_kg * 1e3:.0f} g loose payload"
    path = "3-D figure-eight" if sc.path == "figure8" else "circle"
    return f"{path}, ω = {sc.omega:g} rad/s, {what}"


def tracking_figure(results: Sequence[MSResult]):
    """The paper's tracking figure for an N-section scenario: one row of elongation panels
    (l_j1, l_j2, l_j3 against the dashed reference) per section, then the tip in XY and XYZ
    (FK of the measured q; +z down along gravity). AP red, PDFL blue, desired black."""
    from matplotlib.figure import Figure

    from softarm.io.reports import minmax_indices

    n = results[0].n_sections
    fig = Figure(figsize=(13, 2.6 * n + 4.4))
    gs = fig.add_gridspec(n + 1, 6, left=0.05, right=0.99, bottom=0.05, top=0.97,
                          wspace=0.8, hspace=0.45, height_ratios=[1.0] * n + [1.8])
    ref = results[0].run
    for j in range(n):
        for i in range(3):
            ax = fig.add_subplot(gs[j, 2 * i:2 * i + 2])
            c = 3 * j + i
            ri = minmax_indices(ref.q_ref[:, c])
            ax.plot(ref.t[ri], ref.q_ref[ri, c] * 1e3, color="black", lw=1.4, ls="--",
                    label="desired")
            for r in results:
                ri = minmax_indices(r.run.q_measured[:, c])
                ax.plot(r.run.t[ri], r.run.q_measured[ri, c] * 1e3, color=_color(r), lw=0.9,
                        label=r.label.split("-")[0] + ("" if r.stable else " (unstable)"))
            ax.set_ylabel(f"$l_{{{j + 1},{i + 1}}}$ [mm]")
            ax.set_title(f"section {j + 1}, actuator {i + 1}", fontsize=9)
            ax.grid(alpha=0.3)
            if j == n - 1:
                ax.set_xlabel("t [s]")
            if j == 0 and i == 0:
                ax.legend(loc="best", fontsize=7)
    ax = fig.add_subplot(gs[n, 0:3])
    rp = ref.tip_ref[minmax_indices(ref.tip_ref)] * 1e3
    tips = [r.tip_meas[minmax_indices(r.tip_meas)] * 1e3 for r in results]
    ax.plot(rp[:, 0], rp[:, 1], color="black", ls="--", lw=1.4, label="desired")
    for r, tip in zip(results, tips):
        ax.plot(tip[:, 0], tip[:, 1], color=_color(r), lw=0.8, label=r.label.split("-")[0])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_title("tip in the XY plane (seen from below, +z down)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax = fig.add_subplot(gs[n, 3:6], projection="3d")
    ax.plot(rp[:, 0], rp[:, 1], rp[:, 2], color="black", ls="--", lw=1.4)
    for r, tip in zip(results, tips):
        ax.plot(tip[:, 0], tip[:, 1], tip[:, 2], color=_color(r), lw=0.8)
    ax.set_xlabel("X [mm]")
    ax.set_ylabel("Y [mm]")
    ax.set_zlabel("Z [mm], +z down")
    ax.invert_zaxis()
    ax.set_box_aspect((1, 1, 0.6))
    ax.set_title("tip in XYZ", fontsize=10)
    return fig


def boxplot_figure(results: Sequence[MSResult], transient: float = TRANSIENT_S):
    """Boxplots of the per-sample L2 errors after the transient, actuator space (3N) and task
    space [mm], one box per run (AP red, PDFL blue; unstable runs marked)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    fig = Figure(figsize=(13, 7))
    fig.subplots_adjust(left=0.06, right=0.99, top=0.93, bottom=0.15, hspace=0.55)
    axes = [fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)]
    errs = [r.errors() for r in results]
    for ax, key, name in ((axes[0], "actuator", "actuator space (3N)"),
                          (axes[1], "task", "task space")):
        data = []
        for r, e in zip(results, errs):
            x = e[key][r.run.t >= transient] * 1e3
            data.append(x if x.size else np.array([np.nan]))
        bp = ax.boxplot(data, tick_labels=[r.label for r in results], showfliers=False,
                        patch_artist=True)
        for patch, r in zip(bp["boxes"], results):
            patch.set_facecolor(_color(r))
            patch.set_alpha(0.35)
        for i, r in enumerate(results):
            if not r.stable:
                ax.annotate("unstable", (i + 1, 0.95), xycoords=("data", "axes fraction"),
                            ha="center", va="top", fontsize=8, rotation=90)
        ax.set_ylabel(f"L2 error, {name} [mm]", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        ax.tick_params(axis="x", labelrotation=45)
    axes[1].set_xlabel("[controller]-[path: C circle, 8 figure-eight]-[F free, L5 loose "
                       "0.5 kg]-[speed, rad/s]")
    names = list(dict.fromkeys(r.label.split("-")[0] for r in results))
    axes[0].legend(handles=[Patch(facecolor=COLORS.get(n, "tab:green"), alpha=0.35,
                                  edgecolor="black", label=n) for n in names],
                   loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=len(names), fontsize=8,
                   frameon=False)
    return fig


# --------------------------------------------------------------------------- the 3-D replay
def viewer_group(key: str, runs: Sequence[MSResult], *, max_frames: int | None = None,
                 fps: float | None = None) -> dict | None:
    """One scenario's group of the report's 3-D replay (AP and PDFL side by side), in the
    format of `softarm.io.reports.viewer_group` that ``softarm/viewer/viewer.js`` reads, for N
    sections: per run ``sections`` = N and ``pts`` (n, N * VIEWER_NXI, 4, 3), section by
    section from the base, each section's backbone with its three actuators
    (`softarm.io.animate.multisection_geometry` of the rig's sections, the encoder-measured
    elongations, as the one-section replay draws); ``actuator_radius_mm`` and
    ``disk_radius_mm`` per section. Decimated as the one-section replay
    (`softarm.io.reports.VIEWER_MAX_FRAMES`, `VIEWER_FPS`). The N-section simulator does not
    log the loose payload's position: it is drawn hanging at rest below its attachment
    point. None when no run has samples and a rig (`MSResult.rig`).
    """
    import matplotlib.colors

    from softarm.io.animate import frame_indices, multisection_geometry
    from softarm.model.multisection import MultiSectionArm
    from softarm.model.parameters import Arm
    from softarm.io.reports import VIEWER_FPS, VIEWER_MAX_FRAMES, VIEWER_NXI, _int16_b64

    max_frames = VIEWER_MAX_FRAMES if max_frames is None else max_frames
    fps = VIEWER_FPS if fps is None else fps
    # a result built without its rig (MSResult.rig empty) has nothing to draw the arm with
    runs = [r for r in runs if r.run.t.size > 0 and (r.rig or {}).get("sections")]
    if not runs:
        return None
    span = max(float(r.run.t[-1] - r.run.t[0]) for r in runs)
    step = max(1.0 / fps, span / max(1, max_frames - 1))
    specs = []
    for r in runs:
        arm = MultiSectionArm(tuple(Arm.from_dict(dict(s), source=f"{r.label}: rig section")
                                    for s in r.rig["sections"]))
        n = arm.n_sections
        idx, _ = frame_indices(r.run.t, fps=1.0 / step)
        geo = multisection_geometry(arm, r.run.q_measured[idx], n_backbone=VIEWER_NXI,
                                    n_disks=5)
        pts = np.concatenate([geo["backbone"][:, :, :, None],
                              geo["actuators"].transpose(0, 1, 3, 2, 4)], axis=3)
        err = r.errors()
        spec = {"label": r.label, "controller": r.label.split("-")[0],
                "color": matplotlib.colors.to_hex(_color(r)), "n": int(idx.size),
                "sections": n,
                "pts": _int16_b64(pts.reshape(idx.size, n * VIEWER_NXI, 4, 3), 1e-4),
                "actuator_radius_mm": [s.actuator_radius * 1e3 for s in arm.sections],
                "disk_radius_mm": [float(np.linalg.norm(geo["disks"][0, j, 0, 0]
                                                        - geo["backbone"][0, j, 0])) * 1e3
                                   for j in range(n)],
                "payload_kg": float(r.scenario.payload_kg), "stable": bool(r.stable),
                "message": str(r.message),
                "des": _int16_b64(r.run.tip_ref[idx], 1e-4),
                "err": _int16_b64(np.stack([err["task"][idx], err["actuator"][idx]], axis=1),
                                  1e-5),
                "pay": None}
        pay = r.scenario.payload
        if pay.mode != "none" and pay.mass > 0:
            attach = np.einsum("fij,j->fi", geo["tip_frame"],
                               np.r_[np.asarray(pay.offset, float), 1.0])[:, :3]
            g = np.asarray(arm.sections[0].gravity, float)
            gn = float(np.linalg.norm(g))
            down = g / gn if gn > 0 else np.array([0.0, 0.0, 1.0])
            stretch = pay.mass * gn / pay.string_stiffness if pay.string_stiffness > 0 else 0.0
            spec["pay"] = _int16_b64(np.stack(
                [attach, attach + down * (pay.string_length + stretch)], axis=1), 1e-4)
        specs.append(spec)
    return {"key": key, "title": _scenario_title(runs[0]), "step": step, "runs": specs}


def viewer_data(results: Sequence[MSResult]) -> dict:
    """The report's replay data: one `viewer_group` per scenario, in the order of the runs."""
    from softarm.io.reports import VIEWER_NXI

    by_key: dict[str, list] = {}
    for r in results:
        by_key.setdefault(r.scenario.key, []).append(r)
    groups = [g for g in (viewer_group(k, rs) for k, rs in by_key.items()) if g is not None]
    return {"nxi": VIEWER_NXI, "disks": list(range(0, VIEWER_NXI, (VIEWER_NXI - 1) // 4)),
            "groups": groups}


# --------------------------------------------------------------------------- outputs
def _b64(path: Path) -> str:
    import base64
    return base64.b64encode(path.read_bytes()).decode("ascii")


def write_outputs(results: Sequence[MSResult], out_dir, *, settings: dict | None = None,
                  title: str = "N-section tracking study") -> dict:
    """Write the boxplot, tables, ``study.json`` and ``report.html`` into `out_dir`, where
    `run_scenarios` (with ``out_dir``) wrote the run logs and tracking figures.

    Returns the paths written (keys ``fig-<key>``, ``boxplot``, ``table.csv``, ``table.md``,
    ``study.json``, ``report.html``).
    """
    out = Path(out_dir)
    metrics = [r.metrics() for r in results]
    written: dict[str, Path] = {}
    keys = list(dict.fromkeys(r.scenario.key for r in results))
    for key in keys:
        path = out / f"fig-{key}.png"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: the tracking figure was not written")
        written[f"fig-{key}"] = path
    from softarm.io.reports import write_png

    write_png(boxplot_figure(results), out / "boxplot.png")
    written["boxplot"] = out / "boxplot.png"
    df = study_table(results, metrics)
    df.to_csv(out / "table.csv", index=False)
    written["table.csv"] = out / "table.csv"
    (out / "table.md").write_text(f"# {title}: mean L2 errors after the transient [mm]\n\n"
                                  + _markdown(df))
    written["table.md"] = out / "table.md"
    checks = findings(results, metrics)
    (out / "study.json").write_text(json.dumps({
        "softarm_version": __version__, "settings": settings or {},
        "runs": {r.label: m for r, m in zip(results, metrics)},
        "findings": [{"claim": c, "holds": h, "evidence": e} for c, h, e in checks]},
        indent=2, default=str))
    written["study.json"] = out / "study.json"
    written["report.html"] = _html(results, metrics, df, checks, settings or {}, keys, out,
                                   title)
    return written


def _markdown(df) -> str:
    cols = [c for c in df.columns if c != "status"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, row in df.iterrows():
        lines.append("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v)
                                       for v in (row[c] for c in cols)) + " |")
    return "\n".join(lines) + "\n"


def _html(results, metrics, df, checks, settings, keys, out: Path, title: str) -> Path:
    from softarm.io.reports import _CSS, _saturated_cell, _table

    esc = html.escape
    show = ["label", "mean_task_mm", "std_task_mm", "rms_task_mm", "max_task_mm",
            "mean_task_true_mm", "mean_actuator_mm"]
    show += [c for c in df.columns if c.startswith("mean_actuator_s")] + ["saturated_ticks",
                                                                           "stable"]
    rows = [[("yes" if row[c] else "NO") if c == "stable" else
             _saturated_cell(row[c]) if c == "saturated_ticks" else
             round(float(row[c]), 2) if isinstance(row[c], float) else row[c] for c in show]
            for _, row in df.iterrows()]
    table = _table(show, rows, "Mean per-sample L2 errors after the transient [mm]")
    check_rows = "".join(
        f"<tr><td>{esc(c)}</td><td class='text {'ok' if h else 'no'}'>"
        f"{'holds' if h else 'does not hold'}</td><td class=text>{esc(e)}</td></tr>"
        for c, h, e in checks)
    by_key = {}
    for r in results:
        by_key.setdefault(r.scenario.key, []).append(r)
    from softarm.viewer import asset

    data = viewer_data(results)
    index = {g["key"]: i for i, g in enumerate(data["groups"])}
    figs = "".join(
        f"<h3 id='scenario-{esc(k)}'>{esc(_scenario_title(by_key[k][0]))}</h3>"
        + (f"<div class='softarm-viewer' data-group='{index[k]}'></div>" if k in index else "")
        + "<figure><img "
        f"alt='tracking figure {esc(k)}' src='data:image/png;base64,{_b64(out / f'fig-{k}.png')}'>"
        "<figcaption>Elongations of every actuator of every section (measured, AP red, PDFL "
        "blue) against the dashed reference, then the tip (forward kinematics of the measured "
        "elongations on the controllers' model) against the desired path.</figcaption>"
        "</figure>" for k in keys)
    unstable = "".join(f"<li><b>{esc(r.label)}</b>: {esc(r.message)}</li>" for r in results
                       if not r.stable) or "<li>none</li>"
    first = results[0]
    rig = first.rig
    sec_names = list(dict.fromkeys(k for s in rig.get("sections", []) for k in s))
    model = first.run.meta["controller"]["model"]["sections"]
    srows = [[k] + [s.get(k, "") for s in rig.get("sections", [])] + [s.get(k, "") for s in model]
             for k in sec_names]
    sheader = (["parameter"] + [f"rig section {j + 1}" for j in range(len(rig["sections"]))]
               + [f"model section {j + 1}" for j in range(len(model))])
    parts = [(t, k, v) for t in ("regulator", "encoder", "pressure_sensor", "velocity_filter",
                                 "limits")
             for k, v in (rig.get(t) or {}).items()]
    ctrl = {}
    for r in results:
        c = r.run.meta["controller"]
        ctrl.setdefault(c["name"], [c["class"], c["gains"], c["p_range"]])
    params = (_table(("setting", "value"), sorted(settings.items()), "Settings")
              + _table(sheader, srows, f"Sections: the rig {rig.get('name', '')} (truth) and "
                       "the controllers' model")
              + _table(("component", "parameter", "value"), parts, "Rig: pressure chain, "
                       "sensors, limits")
              + _table(("controller", "class", "gains", "pressure range [Pa]"),
                       [[k, *v] for k, v in ctrl.items()], "Controllers"))
    box_b64 = _b64(out / "boxplot.png")
    payload_json = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    doc = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>softarm: {esc(title)}</title>
<link rel="icon" href="data:,"><style>{_CSS}{asset("viewer.css")}</style></head><body>
<h1>{esc(title)}</h1>
<p>softarm {esc(__version__)}: AP (red) and PDFL (blue), Table I gains, on the simulated
{first.n_sections}-section rig <code>{esc(str(rig.get('name')))}</code>, each controller on its
own model, tracking a circle (radius 50 mm) and a 3-D figure-eight (amplitude 50 mm, depth
20 mm) at a height of {PATH_HEIGHT * 1e3:.0f} mm below the base. The rig is simulated, not
measured: its values are assumptions (labelled so in its preset file), so these numbers say
how the two controllers compare on that model, not on a built arm. The reference is the
even-strain inverse kinematics of the controllers' model. Errors are per-sample L2 norms after
the {TRANSIENT_S:g} s transient; the task-space error uses the forward kinematics of the
encoder-measured elongations ("true": the rig's own tip). The base frame has +z down along
gravity. The seed drives the pressure-sensor noise only (the controllers read the
encoders).</p>
<h2>Errors</h2>{table}
<h2>What the runs show</h2>
<table><tr><th>claim</th><th class=text>result</th><th class=text>evidence (mean task error,
mm)</th></tr>{check_rows}</table>
<h2>Unstable runs</h2><ul>{unstable}</ul>
<h2>Boxplot</h2><figure><img alt="boxplot of the L2 errors"
src='data:image/png;base64,{box_b64}'><figcaption>Per run, the spread of the per-sample L2
error after the transient, in actuator space (all 3N elongations, top) and task space
(bottom); boxes: quartiles, whiskers 1.5 IQR, outliers not drawn.</figcaption></figure>
<h2>The runs: 3-D replay and tracking figures</h2>
<p>For each scenario, a replay of the arm as the log recorded it (the encoder-measured
elongations drawn on the rig's sections, chained: each section's base is the end plate of the
one before it; backbone black, actuators orange/green/purple, disks grey, tip trail in the
controller's colour, desired path dashed, the desired tip ×), the runs side by side on one
time slider, then the tracking figure. The N-section simulator does not log the loose
payload's position: the payload (brown) is drawn hanging at rest below its attachment
point.</p>{figs}
<h2>Parameters used</h2><div class=params>{params}</div>
<script type="application/json" id="softarm-viewer-data">{payload_json}</script>
<script>{asset("viewer.js")}</script>
</body></html>"""
    path = out / "report.html"
    path.write_text(doc, encoding="utf-8")
    return path


# --------------------------------------------------------------------------- the Python API
@dataclass(eq=False)
class MultiSectionStudy:
    """The runs of `study_multisection` (``softarm study multisection``).

    ``to_pandas`` gives the table (one row per run, errors in mm), ``plot`` the boxplot,
    ``findings`` what the numbers show, ``save`` the command's files.

    Attributes
    ----------
    results : list of MSResult
    settings : dict
        Duration, seed, rig, model, sections.
    """

    results: list
    settings: dict

    def to_pandas(self):
        """One row per run (`study_table`)."""
        return study_table(self.results)

    def plot(self):
        """The boxplot of the per-sample errors (`boxplot_figure`)."""
        return boxplot_figure(self.results)

    def findings(self) -> list:
        """(claim, holds, evidence) on the mean task-space errors (`findings`)."""
        return findings(self.results)

    def save(self, out_dir, log_format: str = "parquet",
             log_precision: str | None = None) -> dict:
        """Write what ``softarm study multisection --out out_dir`` writes: ``runs/`` (logs and
        metrics), ``fig-<key>.png``, ``boxplot.png``, ``table.csv``, ``table.md``,
        ``study.json``, ``report.html``. The folder is replaced as a whole
        (`softarm.io.outputs.staged_dir`). Returns the paths of `write_outputs`."""
        from softarm.io.outputs import check_out_dir, staged_dir
        from softarm.io.reports import write_png

        check_out_dir(out_dir)
        groups: dict[str, list] = {}
        for r in self.results:
            groups.setdefault(r.scenario.key, []).append(r)
        with staged_dir(out_dir, "softarm study multisection") as stage:
            for r in self.results:
                r.save(Path(stage) / "runs", log_format=log_format,
                       log_precision=log_precision)
            for key, runs in groups.items():
                write_png(tracking_figure(runs), Path(stage) / f"fig-{key}.png")
            written = write_outputs(self.results, stage, settings=self.settings,
                                    title=_study_title(self.results))
        return {k: Path(out_dir) / Path(v).relative_to(stage) for k, v in written.items()}


def _study_title(results) -> str:
    n = results[0].n_sections if results else 0
    return f"AP vs PDFL on the {n}-section arm"


def study_multisection(*, duration: float = 20.0, seed: int = 0, jobs: int = 1,
                       rig="two-section", model="nominal", scenarios=None,
                       progress=None) -> MultiSectionStudy:
    """AP against PDFL on an N-section arm (``softarm study multisection``).

    Parameters
    ----------
    duration : float
        Simulated seconds per run [s], more than the 3 s transient, at most 600.
    seed : int
        Base seed: run i takes seed + i (its pressure-sensor noise).
    jobs : int
        Worker processes.
    rig : str, Path or MultiSectionRig
        The truth plant: an N-section preset or rig file (default ``two-section``).
    model : str, Path or MultiSectionArm
        The controllers' model (`load_multisection_model`; default ``nominal``).
    scenarios : sequence of MSScenario, optional
        Default `multisection_scenarios()` (16 runs).
    progress : callable, optional
        Called with each finished `MSResult`.

    Returns
    -------
    MultiSectionStudy

    Raises
    ------
    ValueError
        On a bad rig, model or duration.
    """
    rig_model = load_multisection_rig(rig)
    arm = model if hasattr(model, "n_sections") else load_multisection_model(model, rig_model)
    scs = list(scenarios) if scenarios is not None else multisection_scenarios()
    results = run_scenarios(scs, rig=rig_model, model=arm, duration=duration, seed=seed,
                            jobs=jobs, progress=progress)
    text = model if isinstance(model, (str, Path)) else "custom"
    return MultiSectionStudy(results, {"duration_s": duration, "seed": seed,
                                       "rig": rig_model.name, "model": str(text),
                                       "sections": rig_model.n_sections})
