"""Kinematic validation against an external tracker (paper §V-C).

The forward kinematics of the encoder-measured elongations ``q`` are compared with the end-effector
positions an optical tracker (the paper's MicronTracker, 16 Hz) reports on its own clock and in
its own frame. Two nuisances are removed before the error is measured:

* the tracker frame: a least-squares rigid registration (:func:`register`) maps tracker
  positions into the arm base frame;
* the tracker latency: a constant delay ``d`` [s], so the tracker sample stamped ``t_cam`` shows
  the arm as it was at ``t_cam - d``; ``d`` is found by minimising the registered RMS error.

The paper reports a tip error of 5.06 +- 3.25 mm, about 3.4 % of the arm length.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import scipy.optimize

from softarm.io.logs import ExperimentLog

__all__ = ["register", "validate_kinematics", "from_log", "KinematicValidationResult"]

#: Default search interval of the tracker latency [s].
DELAY_BOUNDS = (-0.2, 0.2)
#: Most delays tried by the coarse grid before the bounded refinement.
_MAX_GRID = 2001


def register(a: np.ndarray, b: np.ndarray,
             weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid registration (Kabsch / Umeyama without scale).

    Finds the proper rotation ``R`` and translation ``t`` minimising
    ``sum_i w_i |R a_i + t - b_i|^2``: with centroids ``a0, b0`` (weighted) and
    ``H = sum_i w_i (a_i - a0)(b_i - b0)^T = U S V^T``, ``R = V diag(1, 1, det(V U^T)) U^T``
    (the determinant correction excludes reflections) and ``t = b0 - R a0``.

    Parameters
    ----------
    a, b : array_like, shape (N, 3)
        Corresponding points [m], N >= 3, not all on one line.
    weights : array_like, shape (N,), optional
        Non-negative weights (default all 1).

    Returns
    -------
    R : numpy.ndarray, shape (3, 3)
        Rotation, ``det(R) = +1``.
    t : numpy.ndarray, shape (3,)
        Translation [m].

    Raises
    ------
    ValueError
        On mismatched shapes, negative or all-zero weights, fewer than 3 points or collinear
        points (the rotation about their line is then undetermined).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape:
        raise ValueError(f"a and b must both have shape (N, 3), got {a.shape} and {b.shape}")
    if a.shape[0] < 3:
        raise ValueError(f"registration needs at least 3 point pairs, got {a.shape[0]}")
    if weights is None:
        w = np.full(a.shape[0], 1.0 / a.shape[0])
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (a.shape[0],):
            raise ValueError(f"weights must have shape ({a.shape[0]},), got {w.shape}")
        if np.any(w < 0) or not np.all(np.isfinite(w)) or w.sum() <= 0:
            raise ValueError("weights must be finite, >= 0 and not all zero")
        w = w / w.sum()
    a0 = w @ a
    b0 = w @ b
    h = (a - a0).T @ ((b - b0) * w[:, None])
    u, s, vt = np.linalg.svd(h)
    if s[1] <= 1e-12 * max(s[0], np.finfo(float).tiny):
        raise ValueError("points are collinear (or coincide): the rotation is undetermined")
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, b0 - r @ a0


@dataclasses.dataclass(frozen=True, eq=False)
class KinematicValidationResult:
    """Tracker positions against the forward kinematics, aligned in time and frame.

    Attributes
    ----------
    delay : float
        Tracker latency [s]: the sample stamped ``t_cam`` shows the arm at ``t_cam - delay``.
    delay_estimated : bool
        Whether ``delay`` was estimated (else it was given).
    R : numpy.ndarray, shape (3, 3)
        Rotation from the tracker frame to the arm base frame.
    t : numpy.ndarray, shape (3,)
        Translation [m]: ``p_base = R @ p_tracker + t``.
    t_cam : numpy.ndarray, shape (M,)
        Tracker timestamps used [s] (log clock).
    p_meas : numpy.ndarray, shape (M, 3)
        Tracker positions in the arm base frame [m].
    p_model : numpy.ndarray, shape (M, 3)
        Forward-kinematics positions at ``t_cam - delay`` [m], linearly interpolated.
    error : numpy.ndarray, shape (M,)
        Euclidean tip error ``|p_meas - p_model|`` [m].
    arm_length : float or None
        Arm length [m] for the relative error.
    n_unused : int
        Tracker samples outside the log's time span (after the delay), left out.
    """

    delay: float
    delay_estimated: bool
    R: np.ndarray
    t: np.ndarray
    t_cam: np.ndarray
    p_meas: np.ndarray
    p_model: np.ndarray
    error: np.ndarray
    arm_length: float | None = None
    n_unused: int = 0

    @property
    def mean(self) -> float:
        """Mean tip error [m]."""
        return float(np.mean(self.error))

    @property
    def std(self) -> float:
        """Sample standard deviation of the tip error [m] (ddof = 1, as MATLAB's ``std``)."""
        return float(np.std(self.error, ddof=1)) if self.error.size > 1 else 0.0

    @property
    def rms(self) -> float:
        """Root-mean-square tip error [m]."""
        return float(np.sqrt(np.mean(self.error**2)))

    @property
    def max(self) -> float:
        """Largest tip error [m]."""
        return float(np.max(self.error))

    @property
    def mean_percent(self) -> float | None:
        """Mean tip error as a percentage of ``arm_length`` (None without one)."""
        return None if self.arm_length is None else 100.0 * self.mean / self.arm_length

    def statistics(self) -> dict:
        """The scalar results (SI units, JSON-serialisable)."""
        return {
            "mean_m": self.mean, "std_m": self.std, "rms_m": self.rms, "max_m": self.max,
            "mean_percent_of_arm_length": self.mean_percent, "arm_length_m": self.arm_length,
            "delay_s": self.delay, "delay_estimated": self.delay_estimated,
            "R": self.R.tolist(), "t_m": self.t.tolist(),
            "n_samples": int(self.error.size), "n_unused": self.n_unused,
            "summary": self.summary(),
        }

    def summary(self) -> str:
        """One line, e.g. ``"tip error 5.06 ± 3.25 mm (3.4 % of arm length)"``."""
        text = f"tip error {1e3 * self.mean:.2f} ± {1e3 * self.std:.2f} mm"
        if self.mean_percent is not None:
            text += f" ({self.mean_percent:.1f} % of arm length)"
        return text

    def to_pandas(self) -> pd.DataFrame:
        """Aligned samples: ``t_cam`` [s], ``x_meas, y_meas, z_meas``, ``x_model, y_model,
        z_model`` [m] (arm base frame) and ``error`` [m]; M rows."""
        cols = {"t_cam": self.t_cam}
        for j, axis in enumerate("xyz"):
            cols[f"{axis}_meas"] = self.p_meas[:, j]
        for j, axis in enumerate("xyz"):
            cols[f"{axis}_model"] = self.p_model[:, j]
        cols["error"] = self.error
        return pd.DataFrame(cols)

    def save(self, directory: str | Path, name: str = "kinematic_validation",
             plot: bool = False) -> list[Path]:
        """Write ``NAME.csv`` (aligned samples), ``NAME.json`` (statistics), optionally
        ``NAME.png`` (:meth:`plot`) into ``directory`` (created if needed).

        Parameters
        ----------
        directory : str or Path
            Output folder.
        name : str
            File stem.
        plot : bool
            Also render the figure.

        Returns
        -------
        list of Path
            The files written.
        """
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        csv_path, json_path = directory / f"{name}.csv", directory / f"{name}.json"
        self.to_pandas().to_csv(csv_path, index=False, lineterminator="\n")
        json_path.write_text(json.dumps(self.statistics(), indent=2, ensure_ascii=False) + "\n")
        out = [csv_path, json_path]
        if plot:
            png = directory / f"{name}.png"
            self.plot().savefig(png, dpi=150)
            out.append(png)
        return out

    def plot(self):
        """Figure laid out like the paper's: X, Y, Z against time, the path in 3-D, the error.

        Tracker (measured) in red, model in black, millimetres, against the pose time
        ``t_cam - delay``. Built on :class:`matplotlib.figure.Figure` (no pyplot state), so it
        works with any backend; save it with ``fig.savefig(path)``.

        Returns
        -------
        matplotlib.figure.Figure
        """
        from matplotlib.figure import Figure

        tt = self.t_cam - self.delay
        meas, model = 1e3 * self.p_meas, 1e3 * self.p_model
        fig = Figure(figsize=(12.0, 7.5), layout="constrained")
        grid = fig.add_gridspec(2, 6, height_ratios=(1.0, 1.25))
        style_meas = dict(color="tab:red", lw=1.2, label="tracker")
        style_model = dict(color="black", lw=1.0, ls="--", label="model (encoders + FK)")
        for j, axis in enumerate("XYZ"):
            ax = fig.add_subplot(grid[0, 2 * j:2 * j + 2])
            ax.plot(tt, meas[:, j], **style_meas)
            ax.plot(tt, model[:, j], **style_model)
            ax.set(title=f"({'abc'[j]}) {axis} tracking", xlabel="time [s]",
                   ylabel=f"{axis} [mm]")
            ax.grid(alpha=0.3)
            if j == 0:
                ax.legend(loc="best", fontsize="small")
        ax3 = fig.add_subplot(grid[1, 0:3], projection="3d")
        ax3.plot(*meas.T, **style_meas)
        ax3.plot(*model.T, **style_model)
        ax3.set_title("(d) Position in XYZ")
        ax3.set_xlabel("X [mm]", labelpad=8)
        ax3.set_ylabel("Y [mm]", labelpad=8)
        ax3.set_zlabel("Z [mm]", labelpad=8)
        span = np.ptp(np.vstack([meas, model]), axis=0)
        # true proportions, except that no axis is drawn shorter than 2/3 of the longest:
        # a path that moves mostly along one axis otherwise becomes an unreadable sliver
        ax3.set_box_aspect(np.maximum(span, max(span.max(), 1e-9) / 1.5), zoom=0.85)
        from matplotlib.ticker import MaxNLocator
        for axis in (ax3.xaxis, ax3.yaxis, ax3.zaxis):
            axis.set_major_locator(MaxNLocator(4))
        # z points down along the hanging arm (the project's model notes): show it hanging.
        ax3.invert_zaxis()
        ax3.legend(loc="upper left", fontsize="small")
        ax = fig.add_subplot(grid[1, 3:6])
        err = 1e3 * self.error
        ax.plot(tt, err, color="tab:blue", lw=1.0, label="error")
        ax.axhline(1e3 * self.mean, color="black", lw=1.0, ls="--",
                   label=f"mean {1e3 * self.mean:.2f} mm")
        ax.axhspan(1e3 * (self.mean - self.std), 1e3 * (self.mean + self.std), color="0.5",
                   alpha=0.2, label=f"± std {1e3 * self.std:.2f} mm")
        ax.set(title="(e) Task-space error", xlabel="time [s]", ylabel="|error| [mm]")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
        delay = f"delay {1e3 * self.delay:.1f} ms" + (" (estimated)" if self.delay_estimated
                                                     else " (given)")
        fig.suptitle(f"Kinematic validation: {self.summary()}, {delay}")
        return fig


def _as_series(name: str, t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"{name} must have shape (N,) with N >= 2, got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} holds non-finite times")
    if np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise ValueError(f"{name} must be strictly increasing (sample {i}: {t[i]!r} after"
                         f" {t[i - 1]!r} s)")
    return t


def _points(name: str, p: np.ndarray, n: int, n_name: str) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n_name}, 3) = ({n}, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        i = int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])
        raise ValueError(f"{name} row {i} is not finite")
    return p


def _evaluate_fk(fk: Callable[[np.ndarray], np.ndarray], q: np.ndarray) -> np.ndarray:
    """fk over all samples, (N, 3) -> (N, 3), whether fk is vectorised or per-sample."""
    try:
        probe = np.asarray(fk(q[:1]), dtype=float)
    except (ValueError, TypeError, IndexError):
        # A per-sample fk such as softarm.Arm.tip_position rejects a (1, 3) input.
        probe = None
    if probe is not None and probe.shape == (1, 3):
        out = np.asarray(fk(q), dtype=float)
        if out.shape != q.shape:
            raise ValueError(f"fk returned shape {out.shape} for q of shape {q.shape}; it must"
                             " map (N, 3) elongations to (N, 3) positions")
        return out
    out = np.empty_like(q)
    for i, qi in enumerate(q):
        p = np.asarray(fk(qi), dtype=float)
        if p.size != 3:
            raise ValueError(f"fk returned shape {p.shape} for q of shape {q.shape} and"
                             f" {p.shape} for one sample of shape (3,); it must map (N, 3)"
                             " elongations to (N, 3) positions, or (3,) to (3,)")
        out[i] = p.reshape(3)
    return out


def validate_kinematics(t: np.ndarray, q: np.ndarray, t_cam: np.ndarray, p_cam: np.ndarray,
                        fk: Callable[[np.ndarray], np.ndarray], *, delay: float | None = None,
                        register_frame: bool = True, arm_length: float | None = None,
                        delay_bounds: tuple[float, float] = DELAY_BOUNDS,
                        ) -> KinematicValidationResult:
    """Compare the forward kinematics of measured elongations with tracker positions.

    For a delay ``d`` the model tip positions ``fk(q)`` are interpolated linearly at
    ``t_cam - d``; the tracker positions are registered onto them (:func:`register`) and the
    error is ``e_i = |R p_cam,i + t - fk(q)(t_cam,i - d)|``. With ``delay=None``, ``d``
    minimises ``rms(e)`` over ``delay_bounds``: a grid at the log's sample step, then a bounded
    scalar refinement (so a periodic motion cannot trap it in a local minimum of the grid's
    resolution). Only tracker samples with ``t_cam - d`` inside the log for every ``d`` in the
    bounds are used, so that every delay is judged on the same samples.

    Parameters
    ----------
    t : array_like, shape (N,)
        Log times [s], strictly increasing.
    q : array_like, shape (N, 3)
        Measured elongations [m].
    t_cam : array_like, shape (M,)
        Tracker timestamps on the log clock [s], strictly increasing.
    p_cam : array_like, shape (M, 3)
        Tracker positions of the end-effector marker [m], tracker frame.
    fk : callable
        Forward kinematics to the tracked marker [m], in the arm base frame: vectorised,
        (N, 3) elongations -> (N, 3) positions, or per sample, (3,) -> (3,) (e.g.
        ``softarm.Arm.tip_position``); which one is found by calling it on one sample.
    delay : float, optional
        Fixed tracker latency [s]; estimated when None.
    register_frame : bool
        Register the tracker frame onto the base frame; if False the tracker positions are
        taken to be in the base frame already (``R = I``, ``t = 0``).
    arm_length : float, optional
        Arm length [m] for the error in percent (the paper's ~0.149 m).
    delay_bounds : (float, float)
        Search interval of the delay [s].

    Returns
    -------
    KinematicValidationResult

    Raises
    ------
    ValueError
        On inconsistent shapes, non-increasing times, ``fk`` returning the wrong shape, or
        fewer than 3 tracker samples inside the log's time span.
    """
    t = _as_series("t", t)
    t_cam = _as_series("t_cam", t_cam)
    q = _points("q", q, t.size, "N")
    p_cam = _points("p_cam", p_cam, t_cam.size, "M")
    if arm_length is not None and not arm_length > 0:
        raise ValueError(f"arm_length must be > 0 m (got {arm_length!r})")
    p_fk = _evaluate_fk(fk, q)
    if delay is None:
        lo, hi = (float(b) for b in delay_bounds)
        if not lo < hi:
            raise ValueError(f"delay_bounds must satisfy low < high (got {delay_bounds!r} s)")
    else:
        lo = hi = float(delay)
        if not math.isfinite(lo):
            raise ValueError(f"delay must be finite (got {delay!r} s)")
    use = (t_cam - hi >= t[0]) & (t_cam - lo <= t[-1])
    need = 3 if register_frame else 1
    if use.sum() < need:
        raise ValueError(f"only {int(use.sum())} tracker samples lie inside the log's time span"
                         f" [{t[0]:g}, {t[-1]:g}] s for delays in [{lo:g}, {hi:g}] s; need"
                         f" at least {need}")
    tc, pc = t_cam[use], p_cam[use]

    def align(d: float):
        model = np.column_stack([np.interp(tc - d, t, p_fk[:, j]) for j in range(3)])
        if register_frame:
            r, tr = register(pc, model)
        else:
            r, tr = np.eye(3), np.zeros(3)
        meas = pc @ r.T + tr
        return r, tr, meas, model, np.linalg.norm(meas - model, axis=1)

    def rms(d: float) -> float:
        return float(np.sqrt(np.mean(align(d)[4] ** 2)))

    if delay is None:
        step = max(float(np.median(np.diff(t))), (hi - lo) / (_MAX_GRID - 1))
        grid = np.linspace(lo, hi, int(round((hi - lo) / step)) + 1)
        costs = np.array([rms(d) for d in grid])
        i = int(np.argmin(costs))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
        res = scipy.optimize.minimize_scalar(rms, bounds=(a, b), method="bounded",
                                             options={"xatol": 1e-3 * step})
        d_best = float(res.x) if res.fun <= costs[i] else float(grid[i])
    else:
        d_best = lo
    r, tr, meas, model, err = align(d_best)
    return KinematicValidationResult(
        delay=d_best, delay_estimated=delay is None, R=r, t=tr, t_cam=tc, p_meas=meas,
        p_model=model, error=err, arm_length=arm_length, n_unused=int((~use).sum()))


def from_log(log: ExperimentLog, fk: Callable[[np.ndarray], np.ndarray],
             **kwargs) -> KinematicValidationResult:
    """:func:`validate_kinematics` on a log with columns ``t``, ``q_1..3`` and tracker rows.

    Parameters
    ----------
    log : ExperimentLog
        The experiment; the tracker samples are its non-blank ``x_cam, y_cam, z_cam`` rows.
    fk : callable
        Forward kinematics, vectorised (N, 3) -> (N, 3) or per sample (3,) -> (3,) [m].
    **kwargs
        ``delay``, ``register_frame``, ``arm_length``, ``delay_bounds`` as in
        :func:`validate_kinematics`.

    Returns
    -------
    KinematicValidationResult
    """
    t_cam, p_cam = log.camera()
    return validate_kinematics(log.t, log.q, t_cam, p_cam, fk, **kwargs)
