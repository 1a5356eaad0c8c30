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

__all__ = ["tracking_metrics", "error_series", "saturated_text", "DEFAULT_SETTLE",
           "SERIES"]

#: seconds after the end of the start-up ramp that are still counted as transient
DEFAULT_SETTLE = 1.0


#: the error series, and the signals each needs (a run without them has no such series)
SERIES = {"actuator": ("q_meas", "q_ref"), "task": ("tip_meas", "p_ref"),
          "task_true": ("tip_true", "p_ref"), "actuator_true": ("q", "q_ref")}


def error_series(result) -> dict[str, np.ndarray]:
    """Per-sample errors [m]: actuator, task (measured q), task (true q), actuator (true q).

    Only the series whose signals the result has: a run recorded on a rig has no truth, so
    no ``task_true`` / ``actuator_true`` (and a result without a reference, none).
    """
    out = {}
    for name, (value, ref) in SERIES.items():
        if value in result and ref in result:
            out[name] = np.linalg.norm(result[value] - result[ref], axis=1)
    return out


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
        errors [mm] (NaN for a series the run has no signals for: the ``*_true`` ones of a
        run recorded on a rig), ``saturated_ticks`` (ticks with at least one actuator saturated) and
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
    series = error_series(result)
    for name in SERIES:
        # a series the run cannot have (the truth of a rig run) is reported as NaN
        e = series.get(name, np.zeros(0))
        out.update(_stats(e[keep] * 1e3 if e.size else e, name))
    if "saturated" in result:
        sat = np.asarray(result["saturated"])
        out["saturated_ticks"] = int(np.count_nonzero(sat[keep]))
        out["saturation_events"] = int(sat[keep].sum())
        out["saturated_ticks_total"] = int(np.count_nonzero(sat))
    else:   # not logged (a rig policy wrapper without the policy's columns): unknown
        out.update(saturated_ticks=None, saturation_events=None, saturated_ticks_total=None)
    out["stable"] = bool(result.stable)
    out["status"] = result.message
    return out


#: printed for a count the run did not log (``saturated_ticks`` None: no ``saturated`` signal)
NOT_LOGGED = "n/a (not logged)"


def saturated_text(n: int | None) -> str:
    """A metrics count for a table or a summary line: the number, or ``n/a (not logged)`` for
    a run without the signal it counts (`tracking_metrics`'s ``saturated_ticks`` is None
    then: unknown, not zero)."""
    return NOT_LOGGED if n is None else str(int(n))
