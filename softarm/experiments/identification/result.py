"""The result of an identification: estimates, uncertainties, fit quality, figures, files."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from softarm._version import __version__
from softarm.model.parameters import Arm
from softarm.twin.plant import RigModel
from softarm.results import json_default
from .covariance import _acf

__all__ = ["IdentificationResult", "POOR_FIT_NRMSE"]

#: NRMSE above which a channel's fit counts as poor (chosen: the simulated elongation misses a
#: quarter of the measured channel's spread)
POOR_FIT_NRMSE = 0.25


def _fit_quality(y: np.ndarray, yhat: np.ndarray) -> dict:
    e = y - yhat
    sd = float(np.std(y))
    var = sd ** 2
    mse = float(np.mean(e ** 2))
    rmse = math.sqrt(mse)
    # VAF from the mean-square error, offset included (1 - NRMSE^2): a fit that follows the
    # shape at a constant offset does not account for the variance it misses
    return {"rmse_m": rmse, "nrmse": rmse / sd if sd > 0 else math.inf,
            "vaf_percent": 100.0 * (1.0 - mse / var) if var > 0 else -math.inf,
            "offset_m": float(np.mean(e))}


@dataclass(eq=False)
class IdentificationResult:
    """An identification: estimates, their uncertainty, fit quality and the identified arm.

    Attributes
    ----------
    arm : Arm
        The identified arm: estimated fields replaced, all others from the base arm
        (``hysteresis_alpha = 0`` when hysteresis was off).
    rig : RigModel
        The base rig with `arm` and, if identified, the regulator lag/dead time.
    estimates : pandas.DataFrame
        One row per parameter: ``parameter`` (Arm field name, ``_1.._3`` per actuator),
        ``estimate``, ``std_error`` (autocorrelation-consistent, HAC), ``unit``,
        ``std_error_iid`` (white-residual formula), ``initial``, ``lower``, ``upper``,
        ``at_bound``.
    correlation : pandas.DataFrame
        (p, p) correlation matrix of the estimates (from the HAC covariance), labelled by
        parameter.
    covariance : numpy.ndarray
        (p, p) HAC covariance in physical units (rows/columns as `estimates`).
    covariance_iid : numpy.ndarray
        (p, p) white-residual covariance ``s^2 (J^T J)^-1`` in physical units.
    fit : pandas.DataFrame
        One row per (experiment, channel): ``experiment``, ``channel`` (``q_1..q_3``),
        ``rmse_m``, ``nrmse`` (RMSE / std of the measured channel), ``vaf_percent``
        (``100 (1 - mean(e^2) / var(y))`` = ``100 (1 - nrmse^2)``: the offset counts as
        unexplained), ``offset_m`` (mean residual [m]), ``poor`` (``nrmse`` above
        `POOR_FIT_NRMSE`), ``lag1_autocorrelation``,
        ``integrated_autocorrelation_time`` [samples] of the residual.
    experiments : list of Experiment
    q_model : list of (N_e, 3) arrays
        Simulated elongations [m] at the optimum, per experiment.
    cost : float
        ``1/2 sum residual^2`` [m^2] at the optimum.
    initial_cost : float
        The same at the initial guess [m^2].
    diagnostics : dict
        Optimiser status, evaluations, wall time, rank and condition number of J, HAC
        bandwidths, ``se_ratio`` (HAC / iid), residual standard deviation.
    options : dict
        The options the identification ran with.
    """

    arm: Arm
    rig: RigModel
    estimates: pd.DataFrame
    correlation: pd.DataFrame
    covariance: np.ndarray
    covariance_iid: np.ndarray
    fit: pd.DataFrame
    experiments: list
    q_model: list
    cost: float
    initial_cost: float
    diagnostics: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)

    # ------------------------------------------------------------- accessors
    def value(self, name: str) -> float:
        """Estimate of one parameter (by its ``parameter`` name) in SI units."""
        row = self.estimates.loc[self.estimates["parameter"] == name]
        if row.empty:
            raise KeyError(f"parameter {name!r} was not identified; identified: "
                           f"{', '.join(self.estimates['parameter'])}")
        return float(row["estimate"].iloc[0])

    def std_error(self, name: str, kind: str = "hac") -> float:
        """Standard error of one parameter; ``kind`` "hac" (default) or "iid"."""
        col = {"hac": "std_error", "iid": "std_error_iid"}[kind]
        row = self.estimates.loc[self.estimates["parameter"] == name]
        if row.empty:
            raise KeyError(f"parameter {name!r} was not identified")
        return float(row[col].iloc[0])

    def to_pandas(self) -> pd.DataFrame:
        """The estimates table (`estimates`): one row per parameter, SI units."""
        return self.estimates

    @property
    def residuals(self) -> list:
        """Measured minus simulated elongations [m], (N_e, 3) per experiment."""
        return [e.q - qm for e, qm in zip(self.experiments, self.q_model)]

    def summary(self) -> str:
        """Plain-text table of estimates +- standard errors and the fit quality."""
        lines = [f"identified {len(self.estimates)} parameter(s) from "
                 f"{len(self.experiments)} experiment(s), input {self.options.get('input')}; "
                 f"{self.diagnostics.get('message', '')}"]
        w = max(len(p) for p in self.estimates["parameter"])
        for _, row in self.estimates.iterrows():
            lines.append(f"  {row['parameter']:<{w}}  {row['estimate']:>12.6g} ± "
                         f"{row['std_error']:<10.3g} {row['unit']:<7} "
                         f"(iid ± {row['std_error_iid']:.3g})"
                         + ("  AT BOUND" if row["at_bound"] else ""))
        lines.append("fit (per channel): NRMSE, VAF %")
        for _, row in self.fit.iterrows():
            lines.append(f"  {row['experiment']} {row['channel']}: NRMSE {row['nrmse']:.4f}, "
                         f"VAF {row['vaf_percent']:.2f} %, RMSE {1e3 * row['rmse_m']:.4f} mm")
        ratio = self.diagnostics.get("se_ratio_median", 1.0)
        lines.append(f"HAC/iid standard-error ratio: {ratio:.2f} (median over parameters)")
        return "\n".join(lines)

    # ------------------------------------------------------------- figures
    def plot(self, experiment: int = 0):
        """The paper's identification figure for one experiment.

        Left: input pressure [kPa] against time; right: measured (blue) and simulated (red)
        elongation [mm] of each actuator.

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure

        e = self.experiments[experiment]
        qm = self.q_model[experiment]
        fig = Figure(figsize=(11.0, 6.0), layout="constrained")
        grid = fig.add_gridspec(3, 2)
        ax = fig.add_subplot(grid[:, 0])
        p = e.input_pressure
        for i in range(3):
            ax.plot(e.t, p[:, i] / 1e3, lw=0.8, label=f"actuator {i + 1}")
        ax.set(xlabel="time [s]", ylabel=f"input pressure {e.input} [kPa]",
               title=f"input ({e.name})")
        ax.legend(loc="best", fontsize="small")
        ax.grid(alpha=0.3)
        fq = self.fit[self.fit["experiment"] == e.name]
        for i in range(3):
            axq = fig.add_subplot(grid[i, 1])
            axq.plot(e.t, 1e3 * e.q[:, i], color="tab:blue", lw=1.0, label="measured")
            axq.plot(e.t, 1e3 * qm[:, i], color="tab:red", lw=0.9, label="simulated")
            vaf = fq["vaf_percent"].iloc[i] if len(fq) == 3 else float("nan")
            axq.set(ylabel=f"l{i + 1} [mm]", title=f"elongation l{i + 1} (VAF {vaf:.1f} %)")
            axq.grid(alpha=0.3)
            if i == 0:
                axq.legend(loc="best", fontsize="small")
            if i == 2:
                axq.set_xlabel("time [s]")
        return fig

    def plot_residuals(self, max_lag_s: float = 0.5):
        """Residuals (measured - simulated) against time, their autocorrelation and histogram.

        One row per experiment; the autocorrelation panel shows the white-noise band
        +-2/sqrt(N), outside which the iid standard errors are not to be trusted.

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure

        n = len(self.experiments)
        fig = Figure(figsize=(12.0, 3.2 * n + 0.6), layout="constrained")
        grid = fig.add_gridspec(n, 3, width_ratios=(2.2, 1.2, 1.0))
        colors = ("tab:blue", "tab:orange", "tab:green")
        for k, (e, res) in enumerate(zip(self.experiments, self.residuals)):
            ax = fig.add_subplot(grid[k, 0])
            for i in range(3):
                ax.plot(e.t, 1e3 * res[:, i], lw=0.6, color=colors[i], label=f"l{i + 1}")
            ax.set(xlabel="time [s]", ylabel="residual [mm]", title=f"{e.name}: measured - "
                   "simulated")
            ax.legend(loc="best", fontsize="small")
            ax.grid(alpha=0.3)
            axc = fig.add_subplot(grid[k, 1])
            lags = max(1, min(int(max_lag_s / e.dt), e.t.size - 1))
            for i in range(3):
                axc.plot(np.arange(lags + 1) * e.dt, _acf(res[:, i], lags), color=colors[i],
                         lw=0.9)
            band = 2.0 / math.sqrt(e.t.size)
            axc.axhspan(-band, band, color="0.85")
            axc.set(xlabel="lag [s]", ylabel="autocorrelation", title="residual ACF")
            axc.grid(alpha=0.3)
            axh = fig.add_subplot(grid[k, 2])
            for i in range(3):
                axh.hist(1e3 * res[:, i], bins=60, histtype="step", color=colors[i])
            axh.set(xlabel="residual [mm]", ylabel="count", title="histogram")
        return fig

    # ------------------------------------------------------------- output
    def to_toml(self, path: str | Path | None = None) -> str:
        """The identified arm as TOML (`Arm.to_toml`), with the estimates as comments."""
        head = [f"# identified by softarm {__version__} from "
                + ", ".join(e.name for e in self.experiments)
                + f" (input {self.options.get('input')})"]
        for _, row in self.estimates.iterrows():
            head.append(f"#   {row['parameter']} = {row['estimate']:.6g} ± {row['std_error']:.3g}"
                        f" {row['unit']} (HAC standard error)")
        text = "\n".join(head) + "\n" + self.arm.to_toml()
        if path is not None:
            Path(path).write_text(text)
        return text

    def save(self, directory: str | Path, figures: bool = True) -> dict:
        """Write the identification into ``directory`` (created if needed).

        Files: ``identified.toml`` (the arm; `Arm.from_toml` and `RigModel.from_toml` read
        it), ``identified-rig.toml`` (the whole rig, identified regulator included),
        ``estimates.csv``, ``correlation.csv``, ``fit.json`` and, with ``figures``,
        ``identification.png`` (``identification-2.png``, ... for further experiments) and
        ``residuals.png``.

        Returns
        -------
        dict
            Name -> Path of every file written.
        """
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        out = {"identified.toml": d / "identified.toml",
               "identified-rig.toml": d / "identified-rig.toml",
               "estimates.csv": d / "estimates.csv", "correlation.csv": d / "correlation.csv",
               "fit.json": d / "fit.json"}
        self.to_toml(out["identified.toml"])
        self.rig.to_toml(out["identified-rig.toml"])
        self.estimates.to_csv(out["estimates.csv"], index=False, lineterminator="\n")
        self.correlation.to_csv(out["correlation.csv"], lineterminator="\n")
        fit = {"softarm_version": __version__, "cost_m2": self.cost,
               "initial_cost_m2": self.initial_cost, "options": self.options,
               "diagnostics": self.diagnostics,
               "channels": self.fit.to_dict(orient="records"),
               "estimates": self.estimates.to_dict(orient="records")}
        out["fit.json"].write_text(json.dumps(fit, indent=2, default=json_default) + "\n")
        if figures:
            for k in range(len(self.experiments)):
                name = "identification.png" if k == 0 else f"identification-{k + 1}.png"
                out[name] = d / name
                self.plot(k).savefig(out[name], dpi=120)
            out["residuals.png"] = d / "residuals.png"
            self.plot_residuals().savefig(out["residuals.png"], dpi=120)
        return out


