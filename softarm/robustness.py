"""Monte-Carlo robustness: the same scenario on many rigs drawn around a preset.

The paper's point is robustness to the difference between the identified model and the rig.
It shows that on one rig; with a compiled closed loop running hundreds of times faster than
real time, softarm can show it over a population of rigs: each sample scales the rig's
per-actuator stiffness and damping, its mass and inertia, the piston area and the regulator
lag by independent uniform factors in [1 - spread, 1 + spread] (seeded), and every controller
runs the scenario on every sampled rig. The result is the distribution of the tracking error
and the fraction of rigs on which a controller went unstable.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from .parameters import Arm
from .plant import RigModel, load_rig
from .study import Scenario, run_scenario

__all__ = ["sample_rigs", "RobustnessResult", "run_robustness"]


def sample_rigs(base: RigModel, n: int, spread: float, seed: int) -> list[RigModel]:
    """n rigs with parameters scaled by independent U[1 - spread, 1 + spread] factors."""
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1) (got {spread!r})")
    if n < 1:
        raise ValueError(f"samples must be >= 1 (got {n!r})")
    rng = np.random.default_rng(seed)
    rigs = []
    for i in range(n):
        f = rng.uniform(1 - spread, 1 + spread, 10)
        a = base.arm
        arm = a.replace(stiffness=tuple(np.asarray(a.stiffness) * f[0:3]),
                        damping=tuple(np.asarray(a.damping) * f[3:6]),
                        mass=a.mass * f[6], inertia_xx=a.inertia_xx * f[7],
                        inertia_zz=a.inertia_zz * f[7], piston_area=a.piston_area * f[8])
        reg = dataclasses.replace(base.regulator,
                                  time_constant=base.regulator.time_constant * f[9])
        rigs.append(base.replace(arm=arm, regulator=reg, name=f"{base.name}-mc{i}"))
    return rigs


@dataclass
class RobustnessResult:
    """Per (controller, sample) statistics of a Monte-Carlo robustness study."""

    scenario: dict
    spread: float
    seed: int
    table: "object"          # pandas DataFrame: controller, sample, mean_task_mm, ..., stable

    def summary(self):
        """Per controller: the unstable fraction over all rigs, and median / p90 / max of the
        mean task error [mm] over the rigs on which it stayed stable only (an unstable run's
        error up to its divergence is not a tracking error); the column names say so."""
        df = self.table
        out = df.groupby("controller").agg(
            samples=("stable", "size"), stable_runs=("stable", "sum"),
            unstable_fraction=("stable", lambda s: float(1 - np.mean(s))))
        ok = df[df.stable.astype(bool)]
        err = ok.groupby("controller").agg(
            median_task_mm_stable=("mean_task_mm", "median"),
            p90_task_mm_stable=("mean_task_mm", lambda x: float(np.nanpercentile(x, 90))),
            max_task_mm_stable=("mean_task_mm", "max"),
            saturated_ticks_median_stable=("saturated_ticks", "median"))
        return out.join(err)

    def to_pandas(self):
        """The per-(controller, sample) table: errors [mm], saturation, stability, factors."""
        return self.table

    def plot(self):
        from matplotlib.figure import Figure

        fig = Figure(figsize=(7, 4.5), layout="constrained")
        ax = fig.add_subplot()
        names = sorted(self.table["controller"].unique())
        data = [self.table.loc[(self.table.controller == c) & self.table.stable,
                               "mean_task_mm"].to_numpy() for c in names]
        colors = {"AP": "tab:red", "PDFL": "tab:blue"}
        s = self.summary()
        # the unstable fraction goes under each tick label: an annotation inside the axes
        # overlapped a tall box
        ticks = [f"{c}\nunstable on {s.loc[c, 'unstable_fraction']:.0%} of rigs" for c in names]
        bp = ax.boxplot(data, tick_labels=ticks, patch_artist=True)
        for patch, c in zip(bp["boxes"], names):
            patch.set_facecolor(colors.get(c, "tab:green"))
            patch.set_alpha(0.35)
        ax.set_ylabel("mean task-space L2 error [mm]")
        sc = self.scenario
        ax.set_title(f"{len(self.table) // max(1, len(names))} rigs, ±{self.spread:.0%} parameters; "
                     f"ω = {sc['omega']:g} rad/s, payload {sc['payload_kg']:g} kg", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
        return fig

    def save(self, directory):
        import json
        from pathlib import Path

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        self.table.to_csv(d / "robustness.csv", index=False)
        self.summary().to_csv(d / "robustness-summary.csv")
        (d / "robustness.json").write_text(json.dumps(
            {"scenario": self.scenario, "spread": self.spread, "seed": self.seed}, indent=2))
        self.plot().savefig(d / "robustness.png", dpi=110)
        return d


def _job(args):
    i, ctrl, rig, model, sc, duration, seed = args
    r = run_scenario(dataclasses.replace(sc, controller=ctrl), rig, model, duration, seed)
    m = r.metrics()
    return {"controller": "AP" if ctrl == "ap" else ctrl.upper(), "sample": i,
            **{k: m[k] for k in ("mean_task_mm", "rms_task_mm", "max_task_mm",
                                 "mean_actuator_mm", "saturated_ticks", "stable")},
            "stiffness_1": rig.arm.stiffness[0], "mass": rig.arm.mass,
            "piston_area": rig.arm.piston_area, "status": r.message}


def run_robustness(*, omega: float = 3.0, payload_kg: float = 0.5, loose: bool = True,
                   controllers=("ap", "pdfl"), samples: int = 20, spread: float = 0.1,
                   rig="paper-rig", model: Arm | None = None, duration: float = 10.0,
                   seed: int = 0, jobs: int = 1, progress=None) -> RobustnessResult:
    """Run every controller on `samples` rigs drawn around `rig` (see module docstring)."""
    import pandas as pd

    base = load_rig(rig)
    model = model if model is not None else RigModel.preset("nominal").arm
    rigs = sample_rigs(base, samples, spread, seed)
    sc = Scenario("ap", omega, payload_kg, loose=loose)
    tasks = [(i, c, r, model, sc, duration, seed + i) for i, r in enumerate(rigs)
             for c in controllers]
    rows = [_job(tasks[0])]
    if progress:
        progress()
    if jobs > 1 and len(tasks) > 2:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("fork")) as pool:
            for row in pool.map(_job, tasks[1:]):
                rows.append(row)
                if progress:
                    progress()
    else:
        for t in tasks[1:]:
            rows.append(_job(t))
            if progress:
                progress()
    return RobustnessResult(scenario={"omega": omega, "payload_kg": payload_kg, "loose": loose,
                                      "duration": duration, "rig": base.name},
                            spread=spread, seed=seed, table=pd.DataFrame(rows))
