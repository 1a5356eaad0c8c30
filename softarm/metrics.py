"""Tracking-error statistics, as the paper reports them (Fig. 11 boxplot, Table II).

Per sample, the L2 norm of the error in actuator space, ``|q - q_d|`` [m], and in task space,
``|FK(q) - p_d|`` [m]. The paper's task-space figures use the forward kinematics of the
*encoder-measured* q ("the task space results are based on encoder measurements and forward
kinematics since the camera is not fast enough"); the simulator also knows the true q, so both
are reported. Statistics are over the samples after a stated transient (default: the smooth
start plus one second), in millimetres.
"""

from __future__ import annotations

import numpy as np

__all__ = ["tracking_metrics", "error_series", "DEFAULT_SETTLE"]

#: seconds after the end of the start-up ramp that are still counted as transient
DEFAULT_SETTLE = 1.0


def error_series(result) -> dict[str, np.ndarray]:
    """Per-sample errors [m]: actuator, task (measured q), task (true q), actuator (true q)."""
    return {
        "actuator": np.linalg.norm(result.q_meas - result.q_ref, axis=1),
        "task": np.linalg.norm(result.tip_meas - result.p_ref, axis=1),
        "task_true": np.linalg.norm(result.tip_true - result.p_ref, axis=1),
        "actuator_true": np.linalg.norm(result.q - result.q_ref, axis=1),
    }


def _stats(e_mm: np.ndarray, prefix: str) -> dict:
    if e_mm.size == 0:
        nan = float("nan")
        return {f"mean_{prefix}_mm": nan, f"std_{prefix}_mm": nan, f"rms_{prefix}_mm": nan,
                f"max_{prefix}_mm": nan}
    return {f"mean_{prefix}_mm": float(e_mm.mean()), f"std_{prefix}_mm": float(e_mm.std()),
            f"rms_{prefix}_mm": float(np.sqrt(np.mean(e_mm ** 2))),
            f"max_{prefix}_mm": float(e_mm.max())}


def tracking_metrics(result, transient: float | None = None) -> dict:
    """Error statistics of a `TrackingResult` after `transient` seconds.

    Returns
    -------
    dict
        ``mean/std/rms/max`` of ``task``, ``task_true``, ``actuator`` and ``actuator_true``
        errors [mm], ``saturated_ticks`` (ticks with at least one actuator saturated) and
        ``saturation_events`` (actuator-ticks), both over the same samples as the error
        statistics, ``saturated_ticks_total`` over the whole run (start-up included),
        ``stable``, ``status``, ``transient_s`` and ``samples`` (number of samples in the
        statistics).
    """
    if transient is None:
        transient = result.meta.get("ramp", 0.0) + DEFAULT_SETTLE
    keep = result.t >= transient
    if not keep.any():
        import warnings
        warnings.warn(f"{result.meta.get('label', 'run')}: no samples after the {transient:g} s "
                      f"transient (the run lasts {result.t[-1] if result.t.size else 0:g} s); "
                      "the statistics are NaN", RuntimeWarning, stacklevel=2)
    out = {"transient_s": float(transient), "samples": int(keep.sum())}
    for name, e in error_series(result).items():
        out.update(_stats(e[keep] * 1e3, name))
    sat = np.asarray(result.saturated)
    out["saturated_ticks"] = int(np.count_nonzero(sat[keep]))
    out["saturation_events"] = int(sat[keep].sum())
    out["saturated_ticks_total"] = int(np.count_nonzero(sat))
    out["stable"] = bool(result.stable)
    out["status"] = result.message
    return out
