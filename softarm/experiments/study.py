"""The paper's experimental study (§V-D): circle tracking, two speeds, three payloads, AP vs PDFL.

`paper_scenarios()` lists the 12 runs, ω ∈ {1, 3} rad/s × payload {none, 0.2 kg, 0.5 kg
loosely attached} × {AP, PDFL}, labelled with the paper's data IDs ([controller]-[F|L<100 g
units>]-[rad/s], e.g. ``AP-L2-3``). `run_study` runs them (in parallel processes if asked) and
returns the results in the paper's order; `softarm.io.reports` turns them into the figures, the
table and the HTML report.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
import multiprocessing as mp

from softarm._forking import release_collector
from softarm.control import make_controller
from softarm.model.parameters import Arm
from softarm.model.payloads import Payload
from softarm.twin.plant import RigModel, load_rig
from softarm.model.references import Circle, path_reference
from softarm.twin.simulation import TrackingResult, simulate, tick_times
from .table2 import PAPER_TABLE_II

__all__ = ["Scenario", "paper_scenarios", "run_study", "PAPER_TABLE_II", "run_scenario",
           "run_study_outputs", "StudyOutputs", "write_paper", "paper_cost"]


@dataclass(frozen=True)
class Scenario:
    """One tracking run of the study.

    Parameters
    ----------
    controller : {"ap", "pdfl"}
    omega : float
        Circle speed [rad/s].
    payload_kg : float
        Payload mass [kg] (0 = free).
    loose : bool
        Loosely attached (swinging) rather than rigid.
    options : dict
        Extra controller options (gains), passed to the controller's constructor.
    """

    controller: str
    omega: float
    payload_kg: float = 0.0
    loose: bool = True
    options: dict = field(default_factory=dict, hash=False, compare=False)

    @property
    def payload(self) -> Payload:
        if self.payload_kg <= 0:
            return Payload.none()
        return Payload.loose(self.payload_kg) if self.loose else Payload.rigid(self.payload_kg)

    @property
    def label(self) -> str:
        name = "AP" if self.controller.lower() == "ap" else self.controller.upper()
        return f"{name}-{self.payload.label}-{self.omega:g}"


def paper_scenarios() -> list[Scenario]:
    """The 12 runs in the paper's boxplot order (AP-F-1, PDFL-F-1, AP-F-3, ...)."""
    out = []
    for kg in (0.0, 0.2, 0.5):
        for w in (1.0, 3.0):
            for c in ("ap", "pdfl"):
                out.append(Scenario(c, w, kg, loose=True))
    return out


def run_scenario(sc: Scenario, rig: RigModel, model: Arm, duration: float, seed: int,
                 **sim_options) -> TrackingResult:
    """Simulate one scenario (the controller uses `model`, the plant is `rig`)."""
    ctrl = make_controller(sc.controller, model, **sc.options)
    return simulate(ctrl, rig, Circle(omega=sc.omega), payload=sc.payload, duration=duration,
                    seed=seed, label=sc.label, **sim_options)


def _job(args):
    sc, rig, model, duration, seed, options = args
    return run_scenario(sc, rig, model, duration, seed, **options)


#: The jobs' arguments, set before the worker processes fork: the workers read them from their
#: copy of this process's memory instead of unpickling them. Unpickled parameter arrays are
#: writeable where the originals are read-only, a different numba signature, which made every
#: worker compile the closed loop again (~30 s of CPU each with an empty numba cache).
_FORKED_ARGS: list = []


def _forked(index_and_fn):
    index, fn = index_and_fn
    return fn(_FORKED_ARGS[index])


def _fork_map(fn, args, jobs):
    """``map(fn, args)`` over `jobs` forked workers that inherit `args` (see `_FORKED_ARGS`)."""
    global _FORKED_ARGS
    _FORKED_ARGS = list(args)
    try:
        ctx = mp.get_context("fork")
        from softarm._forking import fresh_fonts_after_fork
        fresh_fonts_after_fork()
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            yield from pool.map(_forked, [(i, fn) for i in range(len(_FORKED_ARGS))])
    finally:
        _FORKED_ARGS = []


def run_study(scenarios=None, *, rig="paper-rig", model: Arm | None = None,
              duration: float = 20.0, seed: int = 0, jobs: int = 1, progress=None,
              **sim_options) -> list[TrackingResult]:
    """Run the scenarios; results in the same order.

    Parameters
    ----------
    scenarios : list of Scenario
        Default `paper_scenarios()`.
    rig : RigModel or str
        The truth plant (default ``paper-rig``).
    model : Arm
        The controllers' nominal model (default: the ``nominal`` preset's arm).
    duration : float
        Simulated seconds per run.
    seed : int
        Base seed; run i uses seed + i, so runs differ but the study is reproducible.
    jobs : int
        Worker processes (forked after compiling in this process).
    progress : callable, optional
        Called with each finished result.
    """
    scenarios = list(scenarios) if scenarios is not None else paper_scenarios()
    rig = load_rig(rig)
    model = model if model is not None else RigModel.preset("nominal").arm
    tasks = [(sc, rig, model, duration, seed + i, sim_options) for i, sc in enumerate(scenarios)]
    if not tasks:
        return []
    # compile once here (or load the numba cache) so that forked workers inherit it
    first = _job(tasks[0])
    results = [first]
    if progress:
        progress(first)
    jobs = max(1, min(int(jobs), len(tasks) - 1, os.cpu_count() or 1))
    if jobs == 1 or len(tasks) == 1:
        for t in tasks[1:]:
            r = _job(t)
            results.append(r)
            if progress:
                progress(r)
        return results
    for r in _fork_map(_job, tasks[1:], jobs):
        results.append(r)
        if progress:
            progress(r)
    return results


@dataclass
class StudyOutputs:
    """What `run_study_outputs` made: the results and what the workers already wrote.

    Attributes
    ----------
    results : list of TrackingResult
        In the order of the scenarios.
    figures : list of (str, str, str)
        Per scenario: (key, title, base64 PNG) of ``fig-<key>.png``, written already.
    viewer_groups : dict
        Per scenario key: the report's replay data (`softarm.io.reports.viewer_group`).
    simulation_cpu_s : float
        CPU time [s] the simulations themselves took, summed over the processes.
    metrics : list of dict
        The results' `TrackingResult.metrics()`, once `write_paper` has computed them (empty
        before).
    """

    results: list
    figures: list
    viewer_groups: dict
    simulation_cpu_s: float
    metrics: list = field(default_factory=list)


def _preload(first) -> None:
    """Import, load and initialise once, before the workers fork, what every job needs (the
    workers inherit it instead of each paying for it again): the plotting and Parquet
    modules, the kinematics kernels of the replay data, the fonts and the mathtext parser."""
    import io

    import matplotlib.backends.backend_agg  # noqa: F401
    import mpl_toolkits.mplot3d  # noqa: F401
    import pyarrow.parquet  # noqa: F401
    from matplotlib.figure import Figure

    from softarm.io import reports

    reports.viewer_group("preload", [first], max_frames=2)
    fig = Figure(figsize=(1, 1))
    fig.add_subplot(projection="3d").set_title("$l_1$ [mm]")
    fig.savefig(io.BytesIO(), format="png", dpi=20)


def _shared_references(scenarios, model: Arm, duration: float, sim_options: dict) -> None:
    """Compute each distinct circle's IK here, before the workers fork: they find it in their
    copy of `softarm.model.references`' cache instead of each solving it again (~15 ms of CPU
    per circle and worker; the study has two circles)."""
    t = tick_times(duration, sim_options.get("dt", 1e-3))
    for omega in dict.fromkeys(sc.omega for sc in scenarios):
        try:
            path_reference(model, Circle(omega=omega), t)
        except ValueError:
            pass        # out of reach: the run itself reports it, with its label


def _scenario_key(label: str) -> str:
    # as softarm.io.reports groups runs: AP-L2-3 and PDFL-L2-3 share the figure "L2-3"
    return label.split("-", 1)[1] if "-" in label else label


def _group_job(args):
    """Simulate one scenario's runs, then write their logs, figure and replay data."""
    import time

    from softarm.io.reports import _save_run, _scenario_png, viewer_group

    key, tasks, done, out, log_format, log_precision = args
    t0 = time.process_time()
    indexed = [(i, done[i] if i in done else _job(t)) for i, t in tasks]
    sim_cpu = time.process_time() - t0
    runs = [r for _, r in indexed]
    if log_format is not None:
        for r in runs:
            _save_run((r, out / "runs", log_format, log_precision))
    fig = _scenario_png((key, runs, out))
    return indexed, fig, viewer_group(key, runs), sim_cpu


def run_study_outputs(scenarios=None, out_dir=None, *, rig="paper-rig", model: Arm | None = None,
                      duration: float = 20.0, seed: int = 0, jobs: int = 1, progress=None,
                      log_format: str | None = "parquet", log_precision: str | None = None,
                      **sim_options) -> StudyOutputs:
    """Run the scenarios and, in the same worker processes, write their logs and figures.

    Each scenario's runs (AP and PDFL of one speed and payload) go to one job, which
    simulates them, writes ``runs/<label>.parquet`` (or ``.csv``) and ``fig-<key>.png`` into
    `out_dir` and computes the report's replay data; so figures render in parallel with
    the other scenarios' simulations. `softarm.io.reports.write_study` with ``figures=`` and
    ``viewer_groups=`` then writes the rest (boxplot, tables, report).

    Parameters
    ----------
    scenarios, rig, model, duration, seed, jobs, progress, **sim_options
        As for `run_study` (same results, same seeds: run i uses seed + i).
    out_dir : str or Path
        Existing output folder (e.g. the staging folder of `softarm.io.outputs.staged_dir`).
    log_format : {"parquet", "csv"} or None
        Format of the run logs; None writes none.
    log_precision : {"float32", "float64"} or None
        Precision of the logs' float columns but ``t`` (`softarm.io.logs.study_log_precision`):
        None is float32 for Parquet, float64 for CSV. The results (and so every metric and
        table) are the float64 values in memory, whichever is stored.

    Returns
    -------
    StudyOutputs
    """
    import time
    from pathlib import Path

    if log_format is not None:
        from softarm.io.logs import study_log_precision
        log_precision = study_log_precision(log_format, log_precision)   # checked before work
    out = Path(out_dir)
    if log_format is not None:
        (out / "runs").mkdir(parents=True, exist_ok=True)
    scenarios = list(scenarios) if scenarios is not None else paper_scenarios()
    rig = load_rig(rig)
    model = model if model is not None else RigModel.preset("nominal").arm
    tasks = [(sc, rig, model, duration, seed + i, sim_options) for i, sc in enumerate(scenarios)]
    if not tasks:
        return StudyOutputs([], [], {}, 0.0)
    groups: dict[str, list] = {}
    for i, (sc, t) in enumerate(zip(scenarios, tasks)):
        groups.setdefault(_scenario_key(sc.label), []).append((i, t))
    # the first run here: it compiles (or loads the numba cache) before the workers fork
    t0 = time.process_time()
    first = _job(tasks[0])
    sim_cpu = time.process_time() - t0
    if progress:
        progress(first)
    _preload(first)
    _shared_references(scenarios, model, duration, sim_options)
    # start-up is over: the softarm program's hold of the garbage collector ends here, before
    # the workers fork (see softarm._forking.hold_collector; a no-op in library use)
    release_collector()
    args = [(key, g, {0: first} if g[0][0] == 0 else {}, out, log_format, log_precision)
            for key, g in groups.items()]
    jobs = max(1, min(int(jobs), len(args), os.cpu_count() or 1))
    results: list = [None] * len(tasks)
    figures, viewers = [], {}

    def collect(done):
        nonlocal sim_cpu
        indexed, fig, viewer, cpu = done
        sim_cpu += cpu
        for i, r in indexed:
            results[i] = r
            if progress and i != 0:
                progress(r)
        figures.append(fig)
        viewers[fig[0]] = viewer

    if jobs == 1:
        for a in args:
            collect(_group_job(a))
    else:
        for done in _fork_map(_group_job, args, jobs):
            collect(done)
    order = {key: k for k, key in enumerate(groups)}
    figures.sort(key=lambda f: order[f[0]])
    return StudyOutputs(results, figures, {k: viewers[k] for k in groups}, sim_cpu)


def write_paper(out_dir, *, duration: float = 20.0, seed: int = 0, jobs: int = 2,
                rig="paper-rig", log_format: str = "parquet", log_precision: str | None = None,
                progress=None, command: str = "softarm paper"):
    """`softarm paper`'s work: the 12 runs, their logs, figures, tables and report in `out_dir`.

    The folder is written whole or not at all (`softarm.io.outputs.staged_dir`).

    Returns
    -------
    results : list of TrackingResult
    written : dict of str to Path
        Files written (paths inside `out_dir`).
    outputs : StudyOutputs
        Includes ``simulation_cpu_s`` and the results' ``metrics``.
    """
    from pathlib import Path

    from softarm.io.outputs import staged_dir
    from softarm.io.reports import write_study

    rig_model = load_rig(rig)
    settings = {"duration_s": duration, "seed": seed, "rig": rig_model.name, "jobs": jobs}
    with staged_dir(out_dir, command) as stage:
        outs = run_study_outputs(paper_scenarios(), stage, rig=rig_model, duration=duration,
                                 seed=seed, jobs=jobs, progress=progress, log_format=log_format,
                                 log_precision=log_precision)
        outs.metrics = [r.metrics() for r in outs.results]      # once, for every output
        written = write_study(outs.results, stage, settings=settings, save_runs=False,
                              figures=outs.figures, viewer_groups=outs.viewer_groups,
                              metrics=outs.metrics)
    final = Path(out_dir)
    written = {k: final / Path(v).relative_to(stage) for k, v in written.items()}
    return outs.results, written, outs


def paper_cost(*, duration: float = 20.0, seed: int = 0, jobs: int = 2, rig="paper-rig",
               log_format: str = "parquet", log_precision: str | None = None) -> dict:
    """Run `softarm paper`'s pipeline (`write_paper`) into a temporary folder and measure it.

    For `softarm bench`. Call it in a process that has already imported softarm and
    compiled (or loaded) the kernels, for the warm figures.

    Returns
    -------
    dict
        ``cpu_s``: CPU time [s] (user + system, this process and its workers);
        ``wall_s``: wall time [s]; ``simulation_cpu_s``: the part of ``cpu_s`` spent in the
        simulations; ``output_mb``: size of the output folder [MB = 1e6 bytes].
    """
    import resource
    import shutil
    import tempfile
    import time
    from pathlib import Path

    def cpu():
        a = resource.getrusage(resource.RUSAGE_SELF)
        b = resource.getrusage(resource.RUSAGE_CHILDREN)
        return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime

    tmp = Path(tempfile.mkdtemp(prefix="softarm-paper-cost-"))
    try:
        out = tmp / "paper-out"
        c0, w0 = cpu(), time.perf_counter()
        _, _, outs = write_paper(out, duration=duration, seed=seed, jobs=jobs, rig=rig,
                                 log_format=log_format, log_precision=log_precision)
        wall, cpu_s = time.perf_counter() - w0, cpu() - c0
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"cpu_s": cpu_s, "wall_s": wall, "simulation_cpu_s": outs.simulation_cpu_s,
            "output_mb": size / 1e6}
