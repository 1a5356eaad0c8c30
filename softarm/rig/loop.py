"""The host's real-time control loop: read the rig, run a policy, write setpoints, log every tick.

:func:`run_loop` keeps absolute deadlines (``perf_counter_ns``; sleep until ~200 µs before the
deadline, then spin), never bursts to catch up (a tick more than one period late skips ahead and
the skipped ticks are logged as ``missed``), logs every scheduled tick into preallocated arrays
and stops safely -- safe pressure, disarm, log flushed -- on Ctrl-C, SIGTERM, an encoder jump,
an out-of-range elongation, too many ticks without a fresh rig sample, a rig fault (watchdog,
FAULT, disarmed) or a diverging policy. :attr:`LoopResult.stop_reason` says which.

A *policy* is any object with

* ``reset() -> None``, called once before the rig is armed (do slow set-up there: compiling,
  allocating);
* ``update(t, sample) -> setpoints_pa``: ``t`` [s] is the scheduled time of the tick since the
  loop started (``tick / rate_hz``, not the wall clock, so references are reproducible),
  ``sample`` a :class:`~softarm.rig.base.Sample` (check ``sample.fresh``: on a tick without a
  new rig measurement the previous one is passed again); returns three pressures [Pa];
* optionally ``log_columns`` (sequence of column names) and ``log_values() -> (k,)``, called
  once after ``reset()`` and after each ``update``: extra per-tick values to log (e.g.
  ``q_ref_1..3``, ``tau_1..3``; canonical names of ``softarm.logs`` are recognised by the log
  writer). Rows of missed ticks repeat the previous values.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import threading
import time
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .base import N_ACTUATORS, AbstractRig, RigError, Sample, Status
from .protocol import seq_diff
from .realtime import RealtimeStatus, realtime_section

__all__ = [
    "STOP_REASONS",
    "StopConditions",
    "ElongationFromCounts",
    "HoldPolicy",
    "LoopResult",
    "run_loop",
    "bench_loop",
]

#: Values of :attr:`LoopResult.stop_reason`.
STOP_REASONS = (
    "completed",  # ran for duration_s
    "interrupt",  # KeyboardInterrupt / SIGINT
    "sigterm",  # SIGTERM
    "requested",  # stop_event set by another thread
    "encoder_jump",  # counts changed by more than max_count_jump per rig tick
    "elongation_range",  # an elongation left q_range
    "packet_loss",  # too many ticks without a fresh rig sample
    "missed_deadlines",  # more missed host ticks than max_missed_ticks
    "rig_fault",  # rig reports WATCHDOG_TRIPPED, FAULT or not ARMED
    "rig_error",  # the rig could not be read / written (RigError, OSError)
    "policy_nonfinite",  # policy returned NaN/inf or a wrong shape
    "policy_exception",  # policy raised
    "custom",  # a StopConditions.custom callable asked to stop
    "error",  # an unexpected exception in the loop itself (see LoopResult.error)
)

_NS = 1_000_000_000
#: [m/count] 5 mm rotor, 600 ppr, quadrature x4 (MODEL.md §4-5); same as softarm.logs
_M_PER_COUNT = 2.0 * math.pi * 0.005 / (4 * 600)


@dataclasses.dataclass
class StopConditions:
    """When :func:`run_loop` stops early (all checked every tick).

    Attributes
    ----------
    max_count_jump : int
        Largest plausible change of one encoder between consecutive rig samples [counts per rig
        tick] (scaled by the rig ticks elapsed, from the seq gap or the rig timestamps, up to
        100, when samples were lost or the rig fell behind). 200 counts at 1 kHz is 2.6 m/s,
        far beyond what the arm does: a larger jump is a sensor or wiring fault.
    q_range : (float, float)
        [m] allowed elongation of every actuator (15 cm actuators, ~7 cm working stroke).
    max_consecutive_stale : int
        Ticks in a row without a fresh rig sample.
    max_stale_fraction : float
        Fraction of stale ticks (exponential moving average over ``stale_window`` ticks,
        checked once ``stale_window`` ticks have run).
    stale_window : int
        Averaging window of the stale fraction [ticks].
    max_missed_ticks : int or None
        Missed host deadlines (ticks skipped) before stopping; None: never stop for that.
    stop_on_rig_fault : bool
        Stop when a STATE reports WATCHDOG_TRIPPED or FAULT, or no longer ARMED after arming.
    custom : sequence of callables
        ``f(t, sample) -> str | None``; a non-empty string stops the loop (reason "custom",
        the string as detail).
    """

    max_count_jump: int = 200
    q_range: tuple[float, float] = (-0.02, 0.10)
    max_consecutive_stale: int = 50
    max_stale_fraction: float = 0.2
    stale_window: int = 1000
    max_missed_ticks: int | None = None
    stop_on_rig_fault: bool = True
    custom: Sequence[Callable[[float, Sample], str | None]] = ()


class ElongationFromCounts:
    """Actuator elongations [m] (3,) from string-encoder counts (3,) (MODEL.md §4).

    ``l_s = counts * m_per_count``, then the exact linear-ratio compensation
    ``l_i = lbar_s + radius_ratio * (l_s,i - lbar_s)`` with ``radius_ratio = r / r_s``.
    Used by the loop's range check and the ``q_*`` log columns, independently of the policy's
    own sensing.
    """

    def __init__(self, m_per_count: float = _M_PER_COUNT, radius_ratio: float = 0.025 / 0.035):
        self.m_per_count = float(m_per_count)
        self.radius_ratio = float(radius_ratio)

    def __call__(self, counts) -> np.ndarray:
        ls = np.asarray(counts, dtype=float) * self.m_per_count
        lbar = ls.mean()
        return lbar + self.radius_ratio * (ls - lbar)


class HoldPolicy:
    """Hold constant pressures [Pa] (3,) -- for benchmarks and link checks."""

    def __init__(self, pressure_pa=5e3):
        self.p = np.broadcast_to(np.asarray(pressure_pa, dtype=float), (N_ACTUATORS,)).copy()

    def reset(self) -> None:
        pass

    def update(self, t: float, sample: Sample) -> np.ndarray:
        return self.p


def _stats(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "n": 0}
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max()), "n": int(x.size)}


@dataclasses.dataclass
class LoopResult:
    """Outcome of :func:`run_loop`.

    Timing statistics are dicts ``{"p50", "p99", "max", "n"}`` in µs.

    Attributes
    ----------
    stop_reason : str
        One of :data:`STOP_REASONS`.
    stop_detail : str
        What exactly happened.
    ticks_planned, ticks_logged, ticks_executed : int
        Scheduled ticks (``duration_s * rate_hz``), rows logged (executed + missed up to the
        stop), ticks whose policy ran.
    missed_ticks : int
        Ticks skipped because the loop was more than one period late.
    late_ticks : int
        Executed ticks that woke more than ``late_tol_s`` after their deadline.
    overrun_ticks : int
        Executed ticks whose command was sent after the next tick's deadline.
    stale_ticks : int
        Executed ticks without a fresh rig sample.
    deadline_met_fraction : float
        Logged ticks whose command was sent before the next deadline, over all logged ticks.
    jitter_us : dict
        ``|wake interval - period|`` between consecutive executed ticks.
    lateness_us, compute_us, io_us : dict
        Wake-up delay after the deadline; ``policy.update`` time; rig read (incl. the wait for
        a fresh sample) + write time.
    ctrl_rtt_us : dict
        Rig-measured time from a measurement to the application of the command computed from
        it (controller + network round trip + rig tick alignment).
    cmd_rtt_us : dict
        Host-measured time from sending a command to receiving the first STATE reporting it
        applied.
    rig_counters : dict
        Change of the rig's packet counters (lost, late, duplicated, ...) during the loop.
    realtime : RealtimeStatus
    columns : dict of str to ndarray
        The per-tick log, one 1-D array per column (``tick`` contiguous from 0).
    log : softarm.logs.ExperimentLog or None
        The same as an experiment log (None if nothing was logged or it could not be built).
    log_paths : tuple of Path or None
        CSV and JSON files written, if ``log_path`` was given.
    error : str
        Traceback of the exception that stopped the loop, if any.
    """

    stop_reason: str
    stop_detail: str
    rate_hz: float
    ticks_planned: int
    ticks_logged: int
    ticks_executed: int
    missed_ticks: int
    late_ticks: int
    overrun_ticks: int
    stale_ticks: int
    deadline_met_fraction: float
    jitter_us: dict
    lateness_us: dict
    compute_us: dict
    io_us: dict
    ctrl_rtt_us: dict
    cmd_rtt_us: dict
    rig_counters: dict
    realtime: RealtimeStatus
    columns: dict
    log: Any = None
    log_paths: tuple | None = None
    error: str = ""
    wall_s: float = math.nan

    @property
    def ok(self) -> bool:
        return self.stop_reason == "completed"

    def figures(self) -> dict:
        """Flat dict of the headline numbers (for ``softarm bench``)."""
        f = {
            "loop_rate_hz": self.rate_hz,
            "loop_ticks": self.ticks_logged,
            "loop_deadline_met_fraction": self.deadline_met_fraction,
            "loop_missed_ticks": self.missed_ticks,
            "loop_late_ticks": self.late_ticks,
            "loop_overrun_ticks": self.overrun_ticks,
            "loop_stale_ticks": self.stale_ticks,
            "loop_stop_reason": self.stop_reason,
            "loop_sched_fifo": self.realtime.sched_fifo,
            "loop_mlockall": self.realtime.mlockall,
        }
        for name in ("jitter_us", "lateness_us", "compute_us", "io_us", "ctrl_rtt_us", "cmd_rtt_us"):
            d = getattr(self, name)
            stem = name[:-3]
            for k in ("p50", "p99", "max"):
                f[f"loop_{stem}_{k}_us"] = d[k]
        for k in ("lost", "late", "duplicated", "reordered", "flooded", "malformed"):
            if k in self.rig_counters:
                f[f"loop_packets_{k}"] = self.rig_counters[k]
        return f

    def summary(self) -> str:
        """Multi-line human-readable report."""
        def s(d):
            return f"p50 {d['p50']:.1f} / p99 {d['p99']:.1f} / max {d['max']:.1f} µs"

        rc = self.rig_counters
        pk = ", ".join(f"{k} {rc[k]}" for k in ("lost", "late", "duplicated", "reordered", "flooded", "malformed")
                       if k in rc)
        lines = [
            f"loop: stop reason: {self.stop_reason.upper()}" + (f" ({self.stop_detail})" if self.stop_detail else ""),
            f"loop: {self.ticks_logged}/{self.ticks_planned} ticks logged at {self.rate_hz:g} Hz, "
            f"{self.ticks_executed} executed, {self.missed_ticks} missed, {self.late_ticks} late, "
            f"{self.overrun_ticks} overrun, {self.stale_ticks} without fresh sample; "
            f"deadlines met {100 * self.deadline_met_fraction:.2f} %",
            f"loop: period jitter {s(self.jitter_us)}; wake lateness {s(self.lateness_us)}",
            f"loop: compute {s(self.compute_us)}; rig I/O {s(self.io_us)}",
            f"loop: sample->actuation {s(self.ctrl_rtt_us)}; command round trip {s(self.cmd_rtt_us)}",
        ]
        if pk:
            lines.append(f"loop: rig packets: {pk}")
        if self.log_paths:
            lines.append(f"loop: log written to {self.log_paths[0]} (+ {Path(self.log_paths[1]).name})")
        return "\n".join(lines)


class _Stop(Exception):
    def __init__(self, reason: str, detail: str = ""):
        super().__init__(reason, detail)
        self.reason, self.detail = reason, detail


#: per-tick columns besides the canonical groups, with their units
_EXTRA_UNITS = {
    "tick": "", "t_wake": "s", "rig_t": "s", "rig_seq": "", "fresh": "", "missed": "", "late": "",
    "overrun": "", "stop": "", "status": "", "p_applied_1": "Pa", "p_applied_2": "Pa",
    "p_applied_3": "Pa", "lateness_us": "us", "compute_us": "us", "io_us": "us", "rtt_us": "us",
    "latency_us": "us",
}


def _write_log(path, arrays: dict, meta: dict):
    """Build the experiment log (:class:`softarm.logs.ExperimentLog`) and write it if ``path``.

    ``arrays`` holds ``t`` (N,), canonical groups as (N, 3) arrays and extra columns (N,).
    Returns ``(log, paths)`` (``paths`` None when ``path`` is None).
    """
    from softarm.logs import ExperimentLog  # pandas: imported only when a loop ends

    cols = dict(arrays)
    t = cols.pop("t")
    log = ExperimentLog.from_arrays(t, meta=meta, **cols)
    return log, (tuple(log.write(path)) if path is not None else None)


def run_loop(
    rig: AbstractRig,
    policy,
    rate_hz: float = 1000.0,
    duration_s: float = 10.0,
    log_path: str | Path | None = None,
    *,
    stop: StopConditions | None = None,
    q_from_counts: Callable[[np.ndarray], np.ndarray] | None = None,
    fresh_wait_s: float | None = None,
    spin_s: float = 2e-4,
    late_tol_s: float | None = None,
    realtime: bool = False,
    rt_priority: int = 50,
    lock_memory: bool = True,
    cpu: int | None = None,
    arm: bool = True,
    stop_event: threading.Event | None = None,
    meta: dict | None = None,
    print_fn: Callable[[str], None] | None = print,
) -> LoopResult:
    """Run ``policy`` on ``rig`` at a fixed rate, logging every tick.

    Parameters
    ----------
    rig : AbstractRig
        Connected rig (e.g. :class:`~softarm.rig.udp.UdpRig`). It is armed here (unless
        ``arm=False``) after all set-up, and always vented and disarmed at the end.
    policy : object
        ``reset()``, ``update(t, sample) -> (3,) [Pa]``; see the module docstring.
    rate_hz : float
        Loop rate [Hz].
    duration_s : float
        Run length [s]; ``round(duration_s * rate_hz)`` ticks are scheduled.
    log_path : str or Path or None
        Write the log there (``NAME.csv`` + ``NAME.json``) when the loop ends, however it ends.
    stop : StopConditions or None
        Safety limits (defaults: :class:`StopConditions`).
    q_from_counts : callable or None
        counts (3,) -> elongations [m] (3,) for the range check and the ``q_*`` columns
        (default :class:`ElongationFromCounts`).
    fresh_wait_s : float or None
        [s] how long a tick waits for a fresh rig sample after its deadline (default 0.3
        period): the host and rig clocks are independent, so a STATE can arrive just after the
        deadline.
    spin_s : float
        [s] busy-wait margin before each deadline.
    late_tol_s : float or None
        [s] wake-up delay beyond which a tick counts as late (default 0.2 period).
    realtime : bool
        Attempt SCHED_FIFO (``rt_priority``), ``mlockall`` (``lock_memory``), timer slack and
        CPU pinning (``cpu``); each outcome is printed. The GC is disabled in any case.
    arm : bool
        Arm the rig before the first tick.
    stop_event : threading.Event or None
        Set it (from another thread) to stop with reason "requested".
    meta : dict or None
        Extra metadata for the log sidecar (merged into its ``extra``; ``source``/``rig``
        keys go to the top level).
    print_fn : callable or None
        Where status lines and the summary go (None: silent).

    Returns
    -------
    LoopResult

    Notes
    -----
    Ctrl-C is handled: the loop stops safely and returns with ``stop_reason == "interrupt"``
    (further Ctrl-C are ignored until the rig is vented and the log written).
    """
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration_s must be a positive number of seconds, got {duration_s}")
    for name in ("reset", "update"):
        if not callable(getattr(policy, name, None)):
            raise TypeError(f"policy must implement {name}(); got {type(policy).__name__}")
    stop = stop if stop is not None else StopConditions()
    q_fn = q_from_counts if q_from_counts is not None else ElongationFromCounts()
    out = print_fn if print_fn is not None else (lambda s: None)

    n = max(1, int(round(duration_s * rate_hz)))
    period_ns = int(round(_NS / rate_hz))
    dt = period_ns / _NS
    spin_ns = int(spin_s * _NS)
    fresh_wait = 0.3 * dt if fresh_wait_s is None else float(fresh_wait_s)
    late_tol_ns = int((0.2 * dt if late_tol_s is None else late_tol_s) * _NS)
    extra_names = tuple(getattr(policy, "log_columns", ()) or ())
    get_extra = getattr(policy, "log_values", None) if extra_names else None
    q_lo, q_hi = stop.q_range
    max_jump = int(stop.max_count_jump)
    alpha = 1.0 / max(1, stop.stale_window)
    safe = np.full(N_ACTUATORS, float(rig.safe_pressure))
    rig_rate = float(getattr(rig, "rate_hz", math.nan))
    if not (rig_rate > 0):
        rig_rate = float(rate_hz)

    # -- preallocated log (np.full writes every page now, not during the loop) ------------------
    nan = math.nan
    c_t_wake = np.full(n, nan)
    c_rig_t = np.full(n, nan)
    c_rig_seq = np.full(n, -1, dtype=np.int64)
    c_fresh = np.full(n, 0, dtype=np.int8)
    c_missed = np.full(n, 0, dtype=np.int8)
    c_late = np.full(n, 0, dtype=np.int8)
    c_overrun = np.full(n, 0, dtype=np.int8)
    c_stop = np.full(n, 0, dtype=np.int8)
    c_status = np.full(n, 0, dtype=np.int64)
    c_p_cmd = np.full((n, 3), nan)
    c_p_meas = np.full((n, 3), nan)
    c_p_app = np.full((n, 3), nan)
    c_q = np.full((n, 3), nan)
    c_counts = np.full((n, 3), 0, dtype=np.int64)
    c_lateness = np.full(n, nan)
    c_compute = np.full(n, nan)
    c_io = np.full(n, nan)
    c_rtt = np.full(n, nan)
    c_lat = np.full(n, nan)
    c_extra = np.full((n, len(extra_names)), nan)

    reason, detail, err = "completed", "", ""
    executed = missed = late = stale = 0
    i = 0
    logged = 0
    perf = time.perf_counter_ns
    sleep = time.sleep
    counters0 = _numeric(rig.counters())
    term = []
    old_term = None
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        old_term = signal.signal(signal.SIGTERM, lambda *a: term.append(1))
    rt_status = RealtimeStatus()
    wall0 = time.perf_counter()
    prev: Sample | None = None
    last_cmd = safe.copy()
    armed_here = False

    def fill_from_prev(a: int, b: int) -> None:
        """Rows [a, b) repeat the last known measurement and command (missed / stop rows)."""
        c_p_cmd[a:b] = last_cmd
        if get_extra is not None:
            c_extra[a:b] = last_extra
        if prev is not None:
            c_rig_t[a:b] = prev.t
            c_rig_seq[a:b] = prev.seq
            c_status[a:b] = int(prev.status)
            c_p_meas[a:b] = prev.pressure
            c_counts[a:b] = prev.counts
            c_q[a:b] = q_prev
            if prev.p_applied is not None:
                c_p_app[a:b] = prev.p_applied

    q_prev = np.full(3, nan)
    last_extra = np.full(len(extra_names), nan)
    try:
        policy.reset()
        if get_extra is not None:
            last_extra = np.asarray(get_extra(), dtype=float).copy()
            if last_extra.shape != (len(extra_names),):
                raise ValueError(f"policy.log_values() returned shape {last_extra.shape}, "
                                 f"expected ({len(extra_names)},) for log_columns {extra_names}")
        with realtime_section(realtime, priority=rt_priority, lock_memory=lock_memory, cpu=cpu,
                              print_fn=print_fn) as rt_status:
            try:
                if arm:
                    rig.arm()
                    armed_here = True
                prev = rig.read()
                q_prev = np.asarray(q_fn(prev.counts), dtype=float)
                prev_fresh = prev
                consec_stale = 0
                ema = 0.0
                t0 = perf() + period_ns
                while i < n:
                    deadline = t0 + i * period_ns
                    rem = deadline - perf() - spin_ns
                    if rem > 0:
                        sleep(rem * 1e-9)
                    wake = perf()
                    while wake < deadline:
                        wake = perf()
                    lateness = wake - deadline
                    if lateness >= period_ns:
                        k = min(lateness // period_ns, n - i)
                        fill_from_prev(i, i + k)
                        c_missed[i:i + k] = 1
                        missed += k
                        i += k
                        logged = i
                        if stop.max_missed_ticks is not None and missed > stop.max_missed_ticks:
                            raise _Stop("missed_deadlines", f"{missed} ticks missed (limit {stop.max_missed_ticks})")
                        if i >= n:
                            break
                        deadline += k * period_ns
                        lateness -= k * period_ns
                    t_tick = i * dt

                    # -- sense --------------------------------------------------------------
                    try:
                        s = rig.read(fresh_wait)
                    except (RigError, OSError) as exc:
                        raise _Stop("rig_error", f"read failed: {type(exc).__name__}: {exc}") from exc
                    t_read = perf()
                    qv = np.asarray(q_fn(s.counts), dtype=float)
                    prev, q_prev = s, qv
                    c_t_wake[i] = (wake - t0) * 1e-9
                    c_lateness[i] = lateness * 1e-3
                    c_rig_t[i] = s.t
                    c_rig_seq[i] = s.seq
                    c_status[i] = st = int(s.status)
                    c_p_meas[i] = s.pressure
                    c_counts[i] = s.counts
                    c_q[i] = qv
                    if s.p_applied is not None:
                        c_p_app[i] = s.p_applied
                    c_p_cmd[i] = last_cmd
                    if get_extra is not None:
                        c_extra[i] = last_extra
                    logged = i + 1
                    if lateness > late_tol_ns:
                        c_late[i] = 1
                        late += 1

                    # -- safety checks on the measurement -----------------------------------
                    if s.fresh:
                        c_fresh[i] = 1
                        consec_stale = 0
                        ema -= ema * alpha
                        # rig ticks elapsed, from the rig's clock: a rig that fell behind
                        # skips ticks without skipping sequence numbers
                        gap = min(100, max(seq_diff(s.seq, prev_fresh.seq),
                                           round((s.t - prev_fresh.t) * rig_rate)))
                        if gap > 0:
                            jump = np.abs(s.counts - prev_fresh.counts)
                            j = int(np.argmax(jump))
                            if jump[j] > max_jump * gap:
                                raise _Stop("encoder_jump", f"encoder {j + 1} changed by {int(jump[j])} counts in "
                                            f"{gap} rig tick(s) (limit {max_jump} per tick)")
                        prev_fresh = s
                        if not math.isnan(s.cmd_latency):
                            c_lat[i] = s.cmd_latency * 1e6
                        if not math.isnan(s.rtt):
                            c_rtt[i] = s.rtt * 1e6
                        if stop.stop_on_rig_fault:
                            if st & (Status.WATCHDOG_TRIPPED | Status.FAULT):
                                raise _Stop("rig_fault", f"rig status {Status(st)!r}")
                            if armed_here and not st & Status.ARMED:
                                raise _Stop("rig_fault", f"rig no longer ARMED (status {Status(st)!r})")
                    else:
                        stale += 1
                        consec_stale += 1
                        ema += (1.0 - ema) * alpha
                        if consec_stale > stop.max_consecutive_stale:
                            raise _Stop("packet_loss", f"{consec_stale} ticks in a row without a fresh rig sample")
                        if i >= stop.stale_window and ema > stop.max_stale_fraction:
                            raise _Stop("packet_loss", f"{100 * ema:.0f} % of recent ticks without a fresh "
                                        f"rig sample (limit {100 * stop.max_stale_fraction:.0f} %)")
                    if not (q_lo <= qv.min() and qv.max() <= q_hi):
                        raise _Stop("elongation_range", f"elongations {np.round(qv, 4).tolist()} m outside "
                                    f"[{q_lo:g}, {q_hi:g}] m")
                    for cond in stop.custom:
                        msg = cond(t_tick, s)
                        if msg:
                            raise _Stop("custom", str(msg))

                    # -- control ------------------------------------------------------------
                    tc0 = perf()
                    try:
                        u = policy.update(t_tick, s)
                    except Exception as exc:
                        err = traceback.format_exc()
                        raise _Stop("policy_exception", f"{type(exc).__name__}: {exc}") from exc
                    tc1 = perf()
                    u = np.asarray(u, dtype=float)
                    if u.shape != (N_ACTUATORS,) or not np.all(np.isfinite(u)):
                        raise _Stop("policy_nonfinite", f"policy returned {u!r} (need 3 finite pressures in Pa)")
                    if get_extra is not None:
                        c_extra[i] = last_extra = get_extra()

                    # -- actuate ------------------------------------------------------------
                    try:
                        sent = rig.write(u)
                    except (RigError, OSError) as exc:
                        raise _Stop("rig_error", f"write failed: {type(exc).__name__}: {exc}") from exc
                    tw = perf()
                    last_cmd = sent
                    c_p_cmd[i] = sent
                    c_compute[i] = (tc1 - tc0) * 1e-3
                    c_io[i] = ((t_read - wake) + (tw - tc1)) * 1e-3
                    if tw > deadline + period_ns:
                        c_overrun[i] = 1
                    executed += 1
                    i += 1
                    if term:
                        raise _Stop("sigterm", "SIGTERM received")
                    if stop_event is not None and stop_event.is_set():
                        raise _Stop("requested", "stop_event set")
            except _Stop as exc:
                reason, detail = exc.reason, exc.detail
                if exc.__cause__ is not None and not err:
                    err = "".join(traceback.format_exception(exc.__cause__))
            except KeyboardInterrupt:
                reason, detail = "interrupt", "KeyboardInterrupt (Ctrl-C)"
            except (RigError, OSError) as exc:  # arming or the first read failed
                reason, detail = "rig_error", f"{type(exc).__name__}: {exc}"
                err = traceback.format_exc()
            except Exception as exc:  # a bug must still vent the rig and keep the log
                reason, detail = "error", f"{type(exc).__name__}: {exc}"
                err = traceback.format_exc()
            finally:
                old_int = None
                if in_main:  # the rig must be vented even if the operator hits Ctrl-C again
                    old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
                try:
                    notes = _safe_stop(rig, safe)
                    if notes:
                        detail = f"{detail}; {notes}" if detail else notes
                finally:
                    if in_main:
                        signal.signal(signal.SIGINT, old_int)
    except KeyboardInterrupt:  # during policy.reset() or the real-time set-up
        reason, detail = "interrupt", "KeyboardInterrupt (Ctrl-C) before the first tick"
    except (RigError, OSError) as exc:
        reason, detail = "rig_error", f"{type(exc).__name__}: {exc}"
        err = traceback.format_exc()
    finally:
        if in_main and old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    wall = time.perf_counter() - wall0

    # The tick that stopped the loop is logged (flag "stop") with the safe command it ended on.
    if reason != "completed" and logged < n and prev is not None:
        if logged == i:  # stop row not started: repeat the last measurement
            fill_from_prev(i, i + 1)
        logged = i + 1
    if reason != "completed" and 0 < logged:
        c_stop[logged - 1] = 1
        c_p_cmd[logged - 1] = safe
    m = logged
    ticks = np.arange(m, dtype=np.int64)
    columns = {
        "t": ticks * dt,
        "p_cmd": c_p_cmd[:m], "p_meas": c_p_meas[:m], "q": c_q[:m], "counts": c_counts[:m],
        "tick": ticks, "t_wake": c_t_wake[:m], "rig_t": c_rig_t[:m], "rig_seq": c_rig_seq[:m],
        "fresh": c_fresh[:m], "missed": c_missed[:m], "late": c_late[:m], "overrun": c_overrun[:m],
        "stop": c_stop[:m], "status": c_status[:m],
        "p_applied_1": c_p_app[:m, 0], "p_applied_2": c_p_app[:m, 1], "p_applied_3": c_p_app[:m, 2],
        "lateness_us": c_lateness[:m], "compute_us": c_compute[:m], "io_us": c_io[:m],
        "rtt_us": c_rtt[:m], "latency_us": c_lat[:m],
    }
    for j, name in enumerate(extra_names):
        columns[name] = c_extra[:m, j]

    executed_rows = c_missed[:m] == 0
    wakes = c_t_wake[:m]
    consecutive = executed_rows[1:] & executed_rows[:-1]
    jitter = np.abs(np.diff(wakes) - dt)[consecutive] * 1e6 if m > 1 else np.empty(0)
    met = int(np.count_nonzero(executed_rows & (c_overrun[:m] == 0) & ~np.isnan(c_compute[:m])))
    counters1 = _numeric(rig.counters())
    rig_delta = {k: counters1[k] - counters0.get(k, 0) for k in counters1}

    result = LoopResult(
        stop_reason=reason, stop_detail=detail, rate_hz=float(rate_hz), ticks_planned=n,
        ticks_logged=m, ticks_executed=executed, missed_ticks=missed, late_ticks=late,
        overrun_ticks=int(np.count_nonzero(c_overrun[:m])), stale_ticks=stale,
        deadline_met_fraction=met / m if m else 0.0,
        jitter_us=_stats(jitter), lateness_us=_stats(c_lateness[:m]),
        compute_us=_stats(c_compute[:m]), io_us=_stats(c_io[:m]),
        ctrl_rtt_us=_stats(c_lat[:m]), cmd_rtt_us=_stats(c_rtt[:m]),
        rig_counters=rig_delta, realtime=rt_status, columns=columns, error=err, wall_s=wall,
    )
    if m:
        user = dict(meta or {})
        log_meta = {
            "source": user.pop("source", "recorded"),
            "rig": user.pop("rig", getattr(rig, "url", type(rig).__name__)),
            "sample_rate_hz": float(rate_hz),
            "units": dict(_EXTRA_UNITS, **{k: "" for k in extra_names}),
            "extra": {
                "loop": _json_safe(result.figures()),
                "stop_reason": reason,
                "stop_detail": detail,
                "policy": type(policy).__name__,
                "realtime": rt_status.as_dict(),
                "rig_counters": rig_delta,
                **_json_safe(user),
            },
        }
        try:
            result.log, result.log_paths = _write_log(log_path, columns, log_meta)
        except Exception as exc:  # never lose the in-memory result because the disk failed
            msg = f"could not write the log to {log_path}: {type(exc).__name__}: {exc}"
            out(f"loop: WARNING: {msg}")
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
    out(result.summary())
    return result


def _safe_stop(rig: AbstractRig, safe: np.ndarray) -> str:
    """Vent and disarm; return a note of what failed (empty if all went well)."""
    notes = []
    try:
        rig.write(safe)
    except Exception as exc:  # the link may be what failed; still try to disarm
        notes.append(f"safe pressure write failed ({type(exc).__name__}: {exc})")
    try:
        rig.disarm()
    except Exception as exc:
        notes.append(f"disarm failed ({type(exc).__name__}: {exc})")
    return "; ".join(notes)


def _json_safe(d: dict) -> dict:
    # strict JSON has no NaN/inf: the sidecar says null instead
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _numeric(d: dict) -> dict:
    return {k: v for k, v in d.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def bench_loop(
    duration_s: float = 20.0,
    rate_hz: float = 1000.0,
    *,
    url: str | None = None,
    plant_factory: Callable | None = None,
    realtime: bool = True,
    print_fn: Callable[[str], None] | None = None,
) -> dict:
    """Run a hold-pressure loop against a rig server and report the deadline figures.

    Parameters
    ----------
    duration_s, rate_hz : float
        Loop length [s] and rate [Hz].
    url : str or None
        Rig to use; None starts a server (:class:`~softarm.rig.server.LoopbackPlant` unless
        ``plant_factory``) in a child process.
    realtime : bool
        Attempt SCHED_FIFO / mlockall in the loop thread.
    print_fn : callable or None
        Status lines and summary (None: silent).

    Returns
    -------
    dict
        :meth:`LoopResult.figures` (``loop_deadline_met_fraction``, ``loop_jitter_p99_us``, ...).
    """
    from .server import served
    from .udp import UdpRig

    with served(url, plant_factory, rate_hz) as url:
        with UdpRig(url, rate_hz=rate_hz, watchdog_s=0.2) as rig:
            res = run_loop(rig, HoldPolicy(2e4), rate_hz=rate_hz, duration_s=duration_s,
                           realtime=realtime, print_fn=print_fn,
                           stop=StopConditions(max_consecutive_stale=1000, max_stale_fraction=1.0))
    return res.figures()
