"""Monte-Carlo robustness: the same scenario on many rigs drawn around a preset.

The paper's point is robustness to the difference between the identified model and the rig.
It shows that on one rig; with a compiled closed loop running hundreds of times faster than
real time, softarm can show it over a population of rigs: each sample scales the rig's
per-actuator stiffness and damping, its mass and inertia, the piston area and the regulator
lag by independent uniform factors in [1 - spread, 1 + spread] (seeded), and every controller
runs the scenario on every sampled rig. The result is the distribution of the tracking error
and the fraction of rigs on which a controller went unstable.

The runs go to the sweep engine (`softarm.experiments.sweep.Engine`: a local Dask cluster, a remote one
with ``scheduler="tcp://HOST:PORT"``, or this process for one job) in batches; the rigs are
drawn here, from the seed, so the table does not depend on where the runs ran.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from softarm.model.parameters import Arm
from softarm.twin.plant import RigModel, load_rig

__all__ = ["sample_rigs", "RobustnessResult", "run_robustness"]


def _sample_factors(n: int, spread: float, seed: int) -> np.ndarray:
    """(n, 10) factors U[1 - spread, 1 + spread]: rows as `sample_rigs` draws them."""
    if not 0 <= spread < 1:
        raise ValueError(f"spread must be in [0, 1) (got {spread!r})")
    if n < 1:
        raise ValueError(f"samples must be >= 1 (got {n!r})")
    rng = np.random.default_rng(seed)
    # one row of 10 per sample, in order (the same stream as n draws of 10)
    return np.array([rng.uniform(1 - spread, 1 + spread, 10) for _ in range(n)])


def _scaled_rig(base: RigModel, f, i: int) -> RigModel:
    """Sample i: the base rig with its parameters scaled by the factors f (10,)."""
    a = base.arm
    arm = a.replace(stiffness=tuple(np.asarray(a.stiffness) * f[0:3]),
                    damping=tuple(np.asarray(a.damping) * f[3:6]),
                    mass=a.mass * f[6], inertia_xx=a.inertia_xx * f[7],
                    inertia_zz=a.inertia_zz * f[7], piston_area=a.piston_area * f[8])
    reg = dataclasses.replace(base.regulator, time_constant=base.regulator.time_constant * f[9])
    return base.replace(arm=arm, regulator=reg, name=f"{base.name}-mc{i}")


def sample_rigs(base: RigModel, n: int, spread: float, seed: int) -> list[RigModel]:
    """n rigs with parameters scaled by independent U[1 - spread, 1 + spread] factors."""
    return [_scaled_rig(base, f, i) for i, f in enumerate(_sample_factors(n, spread, seed))]


@dataclass
class RobustnessResult:
    """Per (controller, sample) statistics of a Monte-Carlo robustness study."""

    scenario: dict
    spread: float
    seed: int
    table: "object"          # pandas DataFrame: controller, sample, mean_task_mm, ..., stable
    run_info: dict = field(default_factory=dict)   # engine, workers, wall time, versions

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
        from .sweep import _have
        if _have("pyarrow"):              # the [sweep] extra
            self.table.to_parquet(d / "robustness.parquet", index=False)
        self.summary().to_csv(d / "robustness-summary.csv")
        (d / "robustness.json").write_text(json.dumps(
            {"scenario": self.scenario, "spread": self.spread, "seed": self.seed,
             "seeds": "rigs: default_rng(seed); run of sample i: seed + i",
             **self.run_info}, indent=2, default=str))
        self.plot().savefig(d / "robustness.png", dpi=110)
        return d


def _robustness_batch(ctx: dict, items: list) -> list[dict]:
    """One batch of robustness runs (on a sweep-engine worker): items ``(sample, controller,
    factors (10,), seed)``; the rig is rebuilt from the factors here, so a task carries 10
    numbers per run rather than a rig."""
    from .sweep import run_row

    base, model, sc = ctx["base"], ctx["model"], ctx["scenario"]
    rows = []
    for i, ctrl, f, seed in items:
        rig = _scaled_rig(base, np.asarray(f), i)
        m = run_row(rig, model, ctrl, sc["omega"], sc["payload_kg"], sc["loose"], {},
                    ctx["duration"], seed)
        status = ("completed" if m["stable"] else
                  f"unstable: {m['why']} at t = {m['time_s']:.3f} s (log kept up to there)"
                  if not m["why"].startswith("cannot start") else m["why"])
        rows.append({"controller": "AP" if ctrl == "ap" else ctrl.upper(), "sample": int(i),
                     **{k: m[k] for k in ("mean_task_mm", "rms_task_mm", "max_task_mm",
                                          "mean_actuator_mm", "saturated_ticks", "stable")},
                     "stiffness_1": rig.arm.stiffness[0], "mass": rig.arm.mass,
                     "piston_area": rig.arm.piston_area, "status": status, "seed": int(seed),
                     "why": m["why"], "time_s": m["time_s"]})
    return rows


def run_robustness(*, omega: float = 3.0, payload_kg: float = 0.5, loose: bool = True,
                   controllers=("ap", "pdfl"), samples: int = 20, spread: float = 0.1,
                   rig="paper-rig", model: Arm | None = None, duration: float = 10.0,
                   seed: int = 0, jobs: int = 1, scheduler: str | None = None,
                   progress=None) -> RobustnessResult:
    """Run every controller on `samples` rigs drawn around `rig` (see module docstring).

    Parameters
    ----------
    omega : float
        Circle speed [rad/s].
    payload_kg : float
        Payload [kg] (`loose`: swinging, else rigid).
    controllers : sequence of {"ap", "pdfl"}
    samples : int
        Rigs drawn (`sample_rigs`).
    spread : float
        Half-width of the uniform factors, in [0, 1).
    rig : RigModel or str
        Base rig.
    model : Arm, optional
        The controllers' model (default the ``nominal`` arm).
    duration : float
        Simulated seconds per run.
    seed : int
        Draws the rigs; run of sample i uses seed + i (both controllers the same), as before
        the sweep engine, so tables do not depend on the engine or the worker count.
    jobs : int
        Worker processes of the local Dask cluster (1: in this process).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler (see `softarm.experiments.sweep.Engine`).
    progress : callable, optional
        Called once per finished run.
    """
    import pandas as pd

    from .sweep import Engine, _versions

    base = load_rig(rig)
    model = model if model is not None else RigModel.preset("nominal").arm
    factors = _sample_factors(samples, spread, seed)
    sc = {"omega": float(omega), "payload_kg": float(payload_kg), "loose": bool(loose)}
    items = [(i, c, factors[i].tolist(), seed + i) for i in range(samples) for c in controllers]
    ctx = {"base": base, "model": model, "scenario": sc, "duration": float(duration)}
    t0 = time.perf_counter()
    with Engine(scheduler, jobs) as engine:
        workers = engine.n_workers()
        # ~8 tasks per worker at least; at most 64 runs (a few s of CPU) per task
        bs = max(1, min(64, math.ceil(len(items) / (8 * workers))))
        batches = [items[k:k + bs] for k in range(0, len(items), bs)]

        def on_result(_, rows):
            if progress:
                for _ in rows:
                    progress()

        results = engine.map(_robustness_batch, ctx, batches, on_result=on_result)
        kind = engine.kind
    rows = [r for batch in results for r in batch]
    return RobustnessResult(scenario={"omega": omega, "payload_kg": payload_kg, "loose": loose,
                                      "duration": duration, "rig": base.name},
                            spread=spread, seed=seed, table=pd.DataFrame(rows),
                            run_info={"wall_s": time.perf_counter() - t0, "engine": kind,
                                      "workers": workers, "batch_size": bs,
                                      "scheduler": scheduler or kind, "versions": _versions()})
