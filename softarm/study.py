"""The paper's experimental study (§V-D): circle tracking, two speeds, three payloads, AP vs PDFL.

`paper_scenarios()` lists the 12 runs, ω ∈ {1, 3} rad/s × payload {none, 0.2 kg, 0.5 kg
loosely attached} × {AP, PDFL}, labelled with the paper's data IDs ([controller]-[F|L<100 g
units>]-[rad/s], e.g. ``AP-L2-3``). `run_study` runs them (in parallel processes if asked) and
returns the results in the paper's order; `softarm.reports` turns them into the figures, the
table and the HTML report.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
import multiprocessing as mp

from .controllers import make_controller
from .parameters import Arm
from .payloads import Payload
from .plant import RigModel, load_rig
from .references import Circle
from .simulation import TrackingResult, simulate

__all__ = ["Scenario", "paper_scenarios", "run_study", "PAPER_TABLE_II", "run_scenario"]

def _read_table_ii() -> dict:
    """The paper's Table II from the package data file ``softarm/data/table2.csv``."""
    import csv
    from importlib import resources

    text = resources.files("softarm").joinpath("data/table2.csv").read_text()
    return {row["label"]: (float(row["mean_task_mm"]) if row["mean_task_mm"].strip() else None)
            for row in csv.DictReader(text.splitlines())}


#: Table II of the paper: mean task-space L2 error [mm]; PDFL-L5-3 went unstable (None).
#: Read from ``softarm/data/table2.csv`` (the file `softarm calibrate --paper` fits).
PAPER_TABLE_II = _read_table_ii()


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
    ctx = mp.get_context("fork")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        for r in pool.map(_job, tasks[1:]):
            results.append(r)
            if progress:
                progress(r)
    return results
