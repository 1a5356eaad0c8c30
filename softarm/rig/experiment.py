"""A tracking experiment on a rig over UDP, with the outputs of ``softarm track``.

:func:`run_experiment` runs a controller on a rig server (``softarm rig serve --sim`` or
firmware speaking ``docs/rig-protocol.md``) through :func:`~softarm.rig.loop.run_loop` and
:class:`~softarm.rig.policy.TrackingPolicy`, turns the loop's log into a
:class:`RigTrackingResult` (a :class:`~softarm.twin.simulation.TrackingResult` without the truth
signals, so :func:`softarm.experiments.metrics.tracking_metrics` and the report code take it as they take
a simulated run) and writes, in ``out_dir``:

* what ``softarm track`` writes (:func:`softarm.io.reports.write_study`): ``runs/<label>.csv`` +
  ``.json`` (the loop's experiment log: every scheduled tick, timing columns and the policy's
  ``q_ref_*``, ``qd_ref_*``, ``qd_*``, ``tau_*``, ``saturated`` and controller-state columns;
  written by the loop itself, so it is flushed however the run ends), ``runs/<label>-metrics.json``,
  the tracking figure ``fig-<scenario>.png`` (``tracking_figure``), ``boxplot.png``,
  ``table.md``/``.csv``, ``study.json`` and ``report.html``;
* ``timing.json`` (and ``runs/<label>-timing.json``): the loop's timing statistics
  (:func:`timing_summary`).

:func:`bench_rig` measures the figures of ``softarm bench`` for the rig link.
"""

from __future__ import annotations

import functools
import os
import json
import math
import re
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .._version import __version__
from softarm.control import Controller
from softarm.model.kinematics import tip_positions
from softarm.model.payloads import Payload
from softarm.twin.plant import RigModel
from softarm.model.references import Circle, TaskPath
from softarm.twin.simulation import TRACKING_SIGNALS, TrackingResult
from softarm.results import TimeResponse
from .base import RigError
from .loop import InterruptGuard, LoopResult, StopConditions, run_loop
from .policy import TrackingPolicy

__all__ = ["RigTrackingResult", "run_experiment", "result_from_loop", "summary_line",
           "timing_summary", "bench_rig", "BENCH_UNITS"]

#: status codes of a RigTrackingResult (``TrackingResult.status`` uses 0-4 of
#: ``simulation.STATUS``; the loop's other stop reasons have no simulator counterpart)
_STATUS_OF_REASON = {"completed": 0, "elongation_range": 3, "policy_nonfinite": 4}

#: units of the :func:`bench_rig` figures, for ``softarm bench``'s table
BENCH_UNITS = {
    "rig_step_rtt_p50_us": "µs, AP step + COMMAND + PING round trip over loopback, median",
    "rig_step_rtt_p99_us": "µs, AP step + COMMAND + PING round trip over loopback, p99",
    "rig_deadlines_met_pct": "% of 1 kHz ticks whose command was sent before the next deadline",
    "rig_jitter_p50_us": "µs, |wake interval - period| of the host loop, median",
    "rig_jitter_p99_us": "µs, |wake interval - period| of the host loop, p99",
    "rig_jitter_max_us": "µs, |wake interval - period| of the host loop, max",
    "rig_compute_p99_us": "µs, policy update (sense + AP step + pressures) per tick, p99",
    "rig_missed_ticks": "host ticks skipped (loop more than one period late)",
    "rig_late_ticks": "host ticks woken more than 0.2 period late",
    "rig_stale_ticks": "host ticks without a fresh rig sample",
    "rig_packets_lost": "STATE packets lost (sequence gaps)",
    "rig_packets_late": "STATE packets late (transit > fastest + 2 periods)",
    "rig_mean_task_mm": "mm, mean task-space error of the AP run over UDP (after the transient; "
                        "--quick: after the 2 s ramp)",
    "rig_sim_mean_task_mm": "mm, same scenario by the offline simulator",
}


class RigTrackingResult(TrackingResult):
    """A tracking run recorded on a rig: a `~softarm.results.TimeResponse` without the truth.

    Signals (from the loop log): ``q_meas`` (compensated encoder elongations), ``qd_meas``
    (the policy's velocity estimate), ``counts``, ``p_meas`` (regulator readings), ``p_cmd``
    (setpoints sent), ``p_set`` (setpoints the rig reports applied at that tick: after its
    clamp, before the regulator's own quantisation), ``tau``, ``saturated``, ``ctrl_state``,
    ``q_ref``, ``qd_ref``; ``p_ref`` = FK(q_ref) and ``tip_meas`` = FK(q_meas) with the
    controller's model. The rig cannot report the truth: ``q``, ``qd``, ``h``, ``p``,
    ``payload_pos`` and ``tip_true`` are absent (``"q" in res`` is False, ``res.q`` raises
    `~softarm.results.MissingSignalError`), and the ``*_true`` metrics are NaN. A policy
    wrapper that does not log its columns leaves those signals out too: without ``q_ref``
    there is no ``p_ref`` and no error series, so the metrics are NaN and the figures and
    report draw the measured traces without a reference (empty boxes, marked so).

    ``status`` is 0 when the loop completed, 3 when it stopped on the elongation range, 4 on a
    non-finite controller output, -1 on any other safe stop; :attr:`stop_reason` says which.

    Attributes
    ----------
    stop_reason, stop_detail : str
        From :class:`~softarm.rig.loop.LoopResult`.
    timing : dict
        :func:`timing_summary` of the loop.
    log : softarm.io.logs.ExperimentLog or None
        The loop's log (what :meth:`to_log` returns).
    loop : LoopResult or None
        The loop's full result (not saved).
    """

    _done_text = "completed"
    _stop_word = "stopped"

    def _stop_time(self, status: int) -> float:
        # the loop checks the tick it logged last (`result_from_loop`)
        return TimeResponse._stop_time(self, status)

    def __init__(self, t, signals, *, stop_reason: str = "completed", stop_detail: str = "",
                 timing: dict | None = None, log: Any = None, loop: Any = None, **kw):
        kw.setdefault("reason", stop_reason + (f" ({stop_detail})" if stop_detail else ""))
        super().__init__(t, signals, **kw)
        self.stop_reason = stop_reason
        self.stop_detail = stop_detail
        self.timing = dict(timing or {})
        self.log = log
        self.loop = loop

    def to_log(self):
        """The loop's experiment log (:class:`softarm.io.logs.ExperimentLog`)."""
        if self.log is None:
            raise RigError("this rig run has no log (no tick was logged)")
        return self.log

    def save(self, directory) -> dict:
        """Write ``<label>.csv`` + ``.json`` (the log), ``<label>-metrics.json``, ``<label>-timing.json``.

        The files of :meth:`TrackingResult.save <softarm.twin.simulation.TrackingResult.save>` plus
        the timing; the log is not rewritten where the loop already wrote it.

        Parameters
        ----------
        directory : str or Path
            Created if needed.

        Returns
        -------
        dict
            Paths written: ``csv``, ``json`` (when there is a log), ``metrics``, ``timing``.
        """
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        out: dict = {}
        csv = d / f"{self.label}.csv"
        loop_paths = getattr(self.loop, "log_paths", None)
        if loop_paths and csv.exists() and Path(loop_paths[0]).resolve() == csv.resolve():
            out["csv"], out["json"] = Path(loop_paths[0]), Path(loop_paths[1])
        elif self.log is not None:
            out["csv"], out["json"] = self.log.write(csv)
        mpath = d / f"{self.label}-metrics.json"
        metrics = {"label": self.label, "status": self.message, "stop_reason": self.stop_reason,
                   **self.metrics()}
        mpath.write_text(json.dumps(_json_safe(metrics), indent=2) + "\n")
        out["metrics"] = mpath
        tpath = d / f"{self.label}-timing.json"
        tpath.write_text(json.dumps(_json_safe(self.timing), indent=2) + "\n")
        out["timing"] = tpath
        return out


def _write_timing(result: RigTrackingResult, out_dir: Path) -> Path:
    """``timing.json`` (and ``runs/<label>-timing.json``), each replaced atomically."""
    text = json.dumps(_json_safe(result.timing), indent=2) + "\n"
    paths = (out_dir / "timing.json", out_dir / "runs" / f"{result.label}-timing.json")
    for p in paths:
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, p)
    return paths[0]


def _write_outputs(result: RigTrackingResult, out_dir: Path, settings: dict, print_fn) -> dict:
    """``softarm track``'s outputs (``softarm.io.reports.write_study``) plus ``timing.json``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tpath = _write_timing(result, out_dir)
    fallback = None
    try:
        from softarm.io.reports import write_study
    except ImportError:
        fallback = "softarm.io.reports is not available: figures and report skipped"
    else:
        try:
            written = dict(write_study([result], out_dir, settings=settings))
        except Exception as exc:  # the log is on disk already; a report failure must not hide it
            fallback = f"report failed ({type(exc).__name__}: {exc}); log, metrics and timing are saved"
            warnings.warn("rig: " + fallback, RuntimeWarning, stacklevel=3)
    if fallback is not None:
        if print_fn:
            print_fn("rig: " + fallback)
        written = {f"runs/{k}": v for k, v in result.save(out_dir / "runs").items()}
    else:
        label = result.label
        for ext in (".csv", ".json", "-metrics.json", "-timing.json"):
            written[f"runs/{label}{ext}"] = out_dir / "runs" / f"{label}{ext}"
    written["timing.json"] = tpath
    return written


def _json_safe(obj):
    # strict JSON: NaN/inf become null, numpy scalars plain numbers
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    return str(obj)


def timing_summary(loop: LoopResult) -> dict:
    """The loop's timing statistics as one JSON-ready dict.

    Returns
    -------
    dict
        ``rate_hz``; tick counts (``ticks_planned``, ``ticks_logged``, ``ticks_executed``,
        ``missed_ticks``, ``late_ticks``, ``overrun_ticks``, ``stale_ticks``);
        ``deadlines_met_pct``; ``{p50, p99, max, n}`` [µs] of ``jitter_us`` (wake interval
        error), ``lateness_us``, ``compute_us`` (policy update), ``io_us`` (rig read + write),
        ``sample_to_actuation_us`` (rig-measured, incl. the wait for the rig's next tick) and
        ``command_round_trip_us`` (host-measured); ``packets`` (change of the link counters:
        ``lost``, ``late``, ``duplicated``, ``reordered``, ``flooded``, ``malformed``, ...);
        ``realtime`` (what the OS granted); ``stop_reason``, ``stop_detail``, ``wall_s``.
    """
    return {
        "rate_hz": loop.rate_hz,
        "ticks_planned": loop.ticks_planned,
        "ticks_logged": loop.ticks_logged,
        "ticks_executed": loop.ticks_executed,
        "missed_ticks": loop.missed_ticks,
        "late_ticks": loop.late_ticks,
        "overrun_ticks": loop.overrun_ticks,
        "stale_ticks": loop.stale_ticks,
        "deadlines_met_pct": 100.0 * loop.deadline_met_fraction,
        "jitter_us": dict(loop.jitter_us),
        "lateness_us": dict(loop.lateness_us),
        "compute_us": dict(loop.compute_us),
        "io_us": dict(loop.io_us),
        "sample_to_actuation_us": dict(loop.ctrl_rtt_us),
        "command_round_trip_us": dict(loop.cmd_rtt_us),
        "packets": dict(loop.rig_counters),
        "realtime": loop.realtime.as_dict(),
        "stop_reason": loop.stop_reason,
        "stop_detail": loop.stop_detail,
        "wall_s": loop.wall_s,
    }


def _payload_info(payload) -> tuple[str, dict]:
    """(paper code, Payload.to_dict()) of a Payload or of a code such as 'F', 'L2', 'R5'."""
    if isinstance(payload, str):
        code = payload.strip()
        m = re.fullmatch(r"([LR])(\d+(?:\.\d+)?)", code)
        if code == "F":
            payload = Payload.none()
        elif m:
            mass = float(m.group(2)) * 0.1  # the paper's codes count 100 g units
            payload = Payload.loose(mass) if m.group(1) == "L" else Payload.rigid(mass)
        else:
            raise ValueError(f"payload_label must be a Payload or a code F, L<n> or R<n> (n x 100 g), "
                             f"got {payload!r}")
    if not isinstance(payload, Payload):
        raise TypeError(f"payload_label must be a Payload or a code such as 'F' or 'L2' (got {payload!r})")
    return payload.label, payload.to_dict()


def result_from_loop(loop: LoopResult, policy: TrackingPolicy, *, label: str = "run",
                     meta: dict | None = None) -> RigTrackingResult:
    """Build a :class:`RigTrackingResult` from a loop run with a :class:`TrackingPolicy`.

    Parameters
    ----------
    loop : LoopResult
        From :func:`~softarm.rig.loop.run_loop` (its ``columns``: one row per logged tick).
    policy : TrackingPolicy
        The policy the loop ran (its controller's model gives the FK; its columns are read).
    label : str
        Name of the run.
    meta : dict or None
        Merged into the result's metadata.
    """
    cols = loop.columns
    n = int(loop.ticks_logged)
    model = policy.controller.model
    names = tuple(policy.state_names)
    sig: dict = {}

    def three(stem):
        # a wrapper without the policy's log columns gives a thinner result: absent, not NaN
        if f"{stem}_1" in cols:
            sig[stem] = np.column_stack([cols[f"{stem}_{i}"] for i in (1, 2, 3)]).astype(float)

    if n:
        t = np.asarray(cols["t"], dtype=float)
        q_meas = np.ascontiguousarray(cols["q"], dtype=float)
        sig["q_meas"] = q_meas
        three("qd")
        sig["counts"] = np.asarray(cols["counts"], dtype=np.int64)
        sig["p_meas"] = np.asarray(cols["p_meas"], dtype=float)
        three("tau")
        sig["p_cmd"] = np.asarray(cols["p_cmd"], dtype=float)
        three("p_applied")
        three("q_ref")
        three("qd_ref")
        if "saturated" in cols:
            sig["saturated"] = np.nan_to_num(np.asarray(cols["saturated"], dtype=float)
                                             ).astype(np.int64)
        if all(s in cols for s in names):      # PDFL: no state, an (N, 0) signal
            sig["ctrl_state"] = (np.column_stack([cols[s] for s in names]) if names
                                 else np.zeros((n, 0)))
    else:
        t = np.zeros(0)
        q_meas = np.zeros((0, 3))
        sig = {"q_meas": q_meas, "qd": np.zeros((0, 3)), "counts": np.zeros((0, 3), np.int64),
               "p_meas": np.zeros((0, 3)), "tau": np.zeros((0, 3)), "p_cmd": np.zeros((0, 3)),
               "p_applied": np.zeros((0, 3)), "q_ref": np.zeros((0, 3)),
               "qd_ref": np.zeros((0, 3)), "saturated": np.zeros(0, dtype=np.int64),
               "ctrl_state": np.zeros((0, len(names)))}
    # the log's names -> the result's signals (TrackingResult's order, truth left out)
    rename = {"qd": "qd_meas", "p_applied": "p_set"}
    sig = {rename.get(k, k): v for k, v in sig.items()}
    if "q_ref" in sig:
        q_ref = np.ascontiguousarray(sig["q_ref"])
        sig["q_ref"] = q_ref
        sig["p_ref"] = tip_positions(model.vector, q_ref)
    sig["tip_meas"] = tip_positions(model.vector, q_meas)
    signals = {k: sig[k] for k in TRACKING_SIGNALS if k in sig}
    m = {
        "label": label, "source": "recorded", "controller": policy.controller.describe(),
        "path": policy.path.describe(), "duration": policy.duration, "dt": policy.dt,
        "ramp": policy.ramp, "rate_hz": policy.rate_hz, "softarm_version": __version__,
        "stop_reason": loop.stop_reason, "stop_detail": loop.stop_detail,
        "status": loop.stop_reason, "wall_time_s": loop.wall_s,
        "rig_model": policy.rig_model.name, "stale_holds": getattr(policy, "stale_holds", 0),
    }
    m.update(meta or {})
    status = _STATUS_OF_REASON.get(loop.stop_reason, -1)
    return RigTrackingResult(
        t, signals, meta=m, status=status,
        t_stop=None if status == 0 else (float(t[-1]) if t.size else 0.0),
        components={"ctrl_state": names} if "ctrl_state" in signals else None,
        stop_reason=loop.stop_reason, stop_detail=loop.stop_detail, timing=timing_summary(loop),
        log=loop.log, loop=loop,
    )


def run_experiment(
    url: str,
    controller: Controller,
    path: TaskPath | None = None,
    payload_label: "str | Payload" = "F",
    duration: float = 20.0,
    out_dir: "str | Path | None" = None,
    *,
    rig_model: "str | Path | RigModel" = "paper-rig",
    rate_hz: float = 1000.0,
    ramp: float = 2.0,
    watchdog_s: float = 0.05,
    label: str | None = None,
    realtime: bool = False,
    stop: StopConditions | None = None,
    stop_event=None,
    connect_timeout: float = 2.0,
    meta: dict | None = None,
    print_fn: Callable[[str], None] | None = print,
    cpu: int | None = None,
    secret: bytes | None = None,
) -> RigTrackingResult:
    """Run a tracking experiment on the rig at ``url`` and save what ``softarm track`` saves.

    Parameters
    ----------
    url : str
        ``udp://host:port`` of the rig server.
    controller : Controller
        E.g. ``make_controller("ap")``; its model is the nominal one.
    path : TaskPath or None
        Task-space path (default ``Circle()``: the paper's circle at 1 rad/s).
    payload_label : str or Payload
        What hangs on the rig, for the label and metadata only: the payload physically lives on
        the rig (``softarm rig serve --payload``), which the protocol cannot report; it must
        match what the server was started with.
    duration : float
        [s] run length (``round(duration * rate_hz)`` ticks).
    out_dir : str or Path or None
        Where to write the outputs (module docstring); None writes nothing.
    rig_model : str or Path or RigModel
        The rig's sensing description (encoder geometry, velocity filter), see
        :class:`~softarm.rig.policy.TrackingPolicy`.
    rate_hz : float
        [Hz] loop and rig tick rate (requested in the HELLO).
    ramp : float
        [s] smooth start onto the path.
    watchdog_s : float
        [s] rig watchdog requested in the HELLO: longest gap between commands before the rig
        vents.
    label : str or None
        Run name; default the paper's code ``<controller>-<payload>-<omega>`` (e.g. ``AP-F-1``).
    realtime : bool
        Opt in to SCHED_FIFO / mlockall for the loop (default off; one line says what was granted).
    stop : StopConditions or None
        Safety limits of the loop (defaults: :class:`~softarm.rig.loop.StopConditions`).
    stop_event : threading.Event or None
        Set it from another thread to stop the run safely.
    connect_timeout : float
        [s] for the HELLO/ACK handshake.
    meta : dict or None
        Extra metadata (log sidecar and result).
    print_fn : callable or None
        Status lines (None: silent).
    cpu : int or None
        Pin the loop to this CPU (with ``realtime``).
    secret : bytes or None
        The rig's shared secret (HMAC-SHA256 on every datagram), if it has one.

    Returns
    -------
    RigTrackingResult
        Whatever the loop's stop reason (check ``result.stable`` / ``result.stop_reason``).

    Raises
    ------
    RigError
        If the rig cannot be reached, refuses the session or runs at another rate.
    ValueError
        If the path is out of reach or an argument is invalid.
    """
    out = print_fn if print_fn is not None else (lambda s: None)
    path = path if path is not None else Circle()
    pay_label, pay_meta = _payload_info(payload_label)
    omega = getattr(path, "omega", 0.0)
    label = label or f"{controller.name}-{pay_label}-{omega:g}"
    policy = TrackingPolicy(controller, path, rig_model, ramp=ramp, duration=duration,
                            rate_hz=rate_hz)
    t0 = time.perf_counter()
    policy.prepare()  # compile before connecting: the rig then waits milliseconds, not seconds
    out(f"rig: policy ready in {time.perf_counter() - t0:.2f} s ({controller.name}, "
        f"{policy.n_ticks} ticks at {rate_hz:g} Hz); connecting to {url}")
    log_path = Path(out_dir) / "runs" / label if out_dir is not None else None
    run_meta = {"source": "recorded", "rig": url, "label": label, "payload": pay_meta,
                "controller": controller.name, "path": path.describe(), "ramp": ramp,
                "rig_model": policy.rig_model.name, **(meta or {})}
    from .udp import UdpRig

    # Ctrl-C / SIGTERM from here on stop the run safely; repeated ones are ignored until the
    # rig is vented and the log and timing.json are on disk
    with InterruptGuard():
        with UdpRig(url, rate_hz=rate_hz, watchdog_s=watchdog_s, timeout=connect_timeout,
                    secret=secret) as rig:
            if abs(rig.rate_hz - rate_hz) > 1e-9 * rate_hz:
                raise RigError(f"rig at {url} runs at {rig.rate_hz:g} Hz, not the requested {rate_hz:g} Hz")
            loop = run_loop(rig, policy, rate_hz=rate_hz, duration_s=duration, log_path=log_path,
                            stop=stop, q_from_counts=policy.elongations, realtime=realtime,
                            stop_event=stop_event, meta=run_meta, print_fn=print_fn, cpu=cpu)
        result = result_from_loop(loop, policy, label=label,
                                  meta={"rig": {"name": url, "url": url,
                                                "rig_model": policy.rig_model.to_dict()},
                                        "payload": pay_meta, **(meta or {})})
        if out_dir is not None:
            _write_timing(result, Path(out_dir))
    out(summary_line(result))
    out(timing_line(result.timing))
    if out_dir is not None:
        settings = {"rig": url, "rig_model": policy.rig_model.name, "duration_s": duration,
                    "rate_hz": rate_hz, "payload": pay_label, "source": "recorded"}
        written = _write_outputs(result, Path(out_dir), settings, print_fn)
        out(f"rig: wrote {len(written)} files to {out_dir}/ (timing: {written['timing.json']})")
    return result


def summary_line(result, metrics: dict | None = None) -> str:
    """The line `run_experiment` prints at the end of a run: how it ended, its errors [mm] and
    its saturated ticks ("n/a (not logged)" for a run without the ``saturated`` signal)."""
    from softarm.experiments.metrics import NOT_LOGGED

    m = metrics if metrics is not None else result.metrics()
    if m["samples"]:
        err = (f"mean task error {m['mean_task_mm']:.3f} mm (rms {m['rms_task_mm']:.3f}, max "
               f"{m['max_task_mm']:.3f}) over {m['samples']} ticks after {m['transient_s']:g} s; "
               f"actuator {m['mean_actuator_mm']:.3f} mm")
    else:
        err = (f"no error statistics: the run ended within the {m['transient_s']:g} s transient "
               f"(ramp + settling)")
    n = m["saturated_ticks"]
    sat = f"saturated ticks {NOT_LOGGED}" if n is None else f"{n} ticks saturated"
    return f"rig: {result.label}: {result.message}; {err}; {sat}"


def timing_line(timing: dict) -> str:
    """One printable line of the headline timing figures of :func:`timing_summary`."""
    j, c = timing["jitter_us"], timing["compute_us"]
    pk = timing.get("packets", {})

    def f(x):
        return "nan" if x is None or not math.isfinite(x) else f"{x:.0f}"

    return (f"rig: timing: jitter p50 {f(j['p50'])} / p99 {f(j['p99'])} / max {f(j['max'])} µs; "
            f"compute p50 {f(c['p50'])} / p99 {f(c['p99'])} µs; deadlines met "
            f"{timing['deadlines_met_pct']:.2f} %; {timing['late_ticks']} late, "
            f"{timing['missed_ticks']} missed, {timing['stale_ticks']} stale ticks; packets lost "
            f"{pk.get('lost', 0)}, late {pk.get('late', 0)}")


def _pin_apart(server_pid: int):
    """Pin this process to CPU 0 and every thread of the server to the last CPU.

    As a real rig target runs on its own hardware, the simulated one should not share a core
    with the host loop (on this 2-core machine it trims ~5-10 µs off the p99 round trip).
    Returns the previous affinity of this process (None if pinning is not possible).
    """
    if not hasattr(os, "sched_setaffinity") or (os.cpu_count() or 1) < 2:
        return None
    try:
        before = os.sched_getaffinity(0)
        last = max(before)
        first = min(before)
        if first == last:
            return None
        for tid in os.listdir(f"/proc/{server_pid}/task"):
            os.sched_setaffinity(int(tid), {last})
        os.sched_setaffinity(0, {first})
        return before
    except OSError:
        return None


def bench_rig(quick: bool = False, *, realtime: bool = True,
              print_fn: Callable[[str], None] | None = None) -> dict:
    """Benchmark the rig link with the AP controller against a SimPlant server process.

    Two measurements, against :class:`~softarm.rig.sim_plant.SimPlant` (``paper-rig``, no
    payload) served at 1 kHz by :func:`~softarm.rig.server.spawn_server`:

    1. **step + round trip**: N times (2000; 300 when quick), with a fresh rig sample in hand:
       one policy update (sense, AP step, pressures), send the COMMAND, then PING the rig and
       wait for the PONG -- the host-measured time of a controller step plus a packet round
       trip, without the wait for the rig's tick (``rig_step_rtt_p50_us``/``_p99_us``);
    2. **run**: a 20 s (4 s when quick, with the statistics from 2 s on, right after the
       start-up ramp, so that a loaded machine's missed ticks still leave samples) AP run of
       the paper's circle at 1 rad/s through
       :func:`run_experiment`: ``rig_deadlines_met_pct``, ``rig_jitter_*_us``, missed/late/stale
       ticks, lost/late packets, and its mean task-space error next to the offline simulator's
       for the same scenario.

    Returns
    -------
    dict
        Figures named as in :data:`BENCH_UNITS`.
    """
    from softarm.control import make_controller
    from softarm.twin.simulation import simulate
    from .realtime import realtime_section
    from .server import spawn_server
    from .sim_plant import SimPlant
    from .udp import UdpRig

    duration = 4.0 if quick else 20.0
    # quick: statistics from the end of the 2 s ramp (default: after the 3 s transient)
    transient = 2.0 if quick else None
    n_rtt = 300 if quick else 2000
    rate = 1000.0
    dt = 1.0 / rate
    path = Circle(omega=1.0)
    proc = spawn_server(functools.partial(SimPlant, "paper-rig"), rate_hz=rate,
                        realtime=realtime)
    restore = _pin_apart(proc.pid)
    try:
        policy = TrackingPolicy(make_controller("ap"), path, "paper-rig",
                                duration=(n_rtt + 100) * dt).prepare()
        rtt = []
        with UdpRig(proc.url, rate_hz=rate, watchdog_s=0.2) as rig:
            policy.reset()
            rig.arm()
            perf = time.perf_counter_ns
            # under the same OS measures as the loop, or the figure measures the scheduler
            with realtime_section(realtime, print_fn=None):
                for k in range(n_rtt + 50):
                    s = rig.read(5 * dt)
                    t0 = perf()
                    rig.write(policy.update(k * dt, s))
                    pong = rig.ping(0.05)
                    t1 = perf()
                    if k >= 50 and pong is not None:  # the first ones warm caches up
                        rtt.append((t1 - t0) * 1e-3)
            rig.disarm()
        # a benchmark reports a loaded machine's figures instead of stopping on stale samples
        res = run_experiment(proc.url, make_controller("ap"), path, "F", duration, None,
                             realtime=realtime, print_fn=print_fn,
                             stop=StopConditions(max_consecutive_stale=1000, max_stale_fraction=1.0))
    finally:
        proc.stop()
        if restore is not None:
            os.sched_setaffinity(0, restore)
    sim = simulate(make_controller("ap"), "paper-rig", path, duration=duration)
    a = np.asarray(rtt)
    t = res.timing
    pk = t["packets"]
    return {
        "rig_step_rtt_p50_us": float(np.percentile(a, 50)) if a.size else math.nan,
        "rig_step_rtt_p99_us": float(np.percentile(a, 99)) if a.size else math.nan,
        "rig_deadlines_met_pct": t["deadlines_met_pct"],
        "rig_jitter_p50_us": t["jitter_us"]["p50"],
        "rig_jitter_p99_us": t["jitter_us"]["p99"],
        "rig_jitter_max_us": t["jitter_us"]["max"],
        "rig_compute_p99_us": t["compute_us"]["p99"],
        "rig_missed_ticks": t["missed_ticks"],
        "rig_late_ticks": t["late_ticks"],
        "rig_stale_ticks": t["stale_ticks"],
        "rig_packets_lost": pk.get("lost", 0),
        "rig_packets_late": pk.get("late", 0),
        "rig_mean_task_mm": res.metrics(transient)["mean_task_mm"],
        "rig_sim_mean_task_mm": sim.metrics(transient)["mean_task_mm"],
        "rig_stop_reason": res.stop_reason,
    }
