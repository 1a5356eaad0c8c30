"""The host's real-time control loop: read the rig, run a policy, write setpoints, log every tick.

:func:`run_loop` is three parts and the tick that uses them (:class:`_Ticks`): a scheduler
(:class:`_Scheduler`: absolute deadlines on ``perf_counter_ns``, sleep until ~200 µs before the
deadline, then spin; never bursts to catch up: a tick more than one period late skips ahead and
the skipped ticks are logged as ``missed``), the stop conditions (:class:`_SafetyChecks`
applying :class:`StopConditions`) and a log writer (:class:`_TickLog`: one row per scheduled
tick, streamed to disk while the loop runs and flushed at least every 100 ms, the newest rows
only held in memory; :func:`_close_log` ends it and builds the result). It stops safely -- safe
pressure, disarm, log closed -- on Ctrl-C, SIGTERM, an encoder jump, an out-of-range
elongation, too many ticks without a fresh rig sample, a rig fault (watchdog, FAULT, disarmed)
or a diverging policy; :attr:`LoopResult.stop_reason` says which. Repeated Ctrl-C during that
safe stop are ignored (:class:`InterruptGuard`).

A *policy* is any object with

* ``reset() -> None``, called once before the rig is armed (do slow set-up there: compiling,
  allocating);
* ``update(t, sample) -> setpoints_pa``: ``t`` [s] is the scheduled time of the tick since the
  loop started (``tick / rate_hz``, not the wall clock, so references are reproducible),
  ``sample`` a :class:`~softarm.rig.base.Sample` (check ``sample.fresh``: on a tick without a
  new rig measurement the previous one is passed again); returns three pressures [Pa];
* optionally ``log_columns`` (sequence of column names) and ``log_values() -> (k,)``, called
  once after ``reset()`` and after each ``update``: extra per-tick values to log (e.g.
  ``q_ref_1..3``, ``tau_1..3``; canonical names of ``softarm.io.logs`` are recognised by the log
  writer). Rows of missed ticks repeat the previous values.
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import threading
import time
import traceback
import warnings
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from softarm.twin.sensing import encoder_elongations
from .base import N_ACTUATORS, AbstractRig, RigError, Sample, Status
from .protocol import seq_diff
from .realtime import RealtimeStatus, realtime_section

__all__ = [
    "STOP_REASONS",
    "StopConditions",
    "ElongationFromCounts",
    "HoldPolicy",
    "LoopResult",
    "InterruptGuard",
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
#: the streamed log reaches the file at least this often [ns] while the loop runs
_FLUSH_NS = 100_000_000
#: a streamed log keeps this much of the newest rows in memory [s] (at least _RING_MIN_ROWS)
_RING_S = 5.0
_RING_MIN_ROWS = 2048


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
    """Actuator elongations [m] (3,) from string-encoder counts (3,) (docs/model.md §4).

    The compiled sensing kernel :func:`softarm.twin.sensing.encoder_elongations` with the rig
    description's encoder (resolution, string radius) and arm geometry (actuator radius): the
    same numbers as the policy's own sensing. Used by the loop's range check and its ``q_*``
    log columns.

    Parameters
    ----------
    rig_model : str or Path or RigModel
        The rig's sensing description (preset name, TOML file or
        :class:`~softarm.twin.plant.RigModel`); its encoder must quantise (``pulses_per_rev > 0``).
    """

    def __init__(self, rig_model="paper-rig"):
        from softarm.twin.plant import load_rig

        rm = load_rig(rig_model)
        if not rm.encoder.resolution > 0:
            raise ValueError("rig_model.encoder must quantise (pulses_per_rev > 0): a rig reports counts")
        self.rig_model = rm
        self._arm = np.ascontiguousarray(rm.arm.vector, dtype=float)
        self._enc = np.ascontiguousarray(rm.encoder.vector, dtype=float)
        self._c = np.zeros(N_ACTUATORS, dtype=np.int64)
        self(self._c)  # compile / load the kernel now, not after the rig is armed

    @property
    def m_per_count(self) -> float:
        """String length per count [m]."""
        return float(self._enc[0])

    def __call__(self, counts) -> np.ndarray:
        c = self._c
        c[:] = counts
        q = np.empty(N_ACTUATORS)
        encoder_elongations(self._arm, self._enc, c, q)
        return q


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
    log : softarm.io.logs.ExperimentLog or None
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
        if rc.get("clamped"):
            lines.append(f"loop: {rc['clamped']} command(s) clamped to the rig's setpoint range "
                         "(the log's p_cmd columns hold the values sent)")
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


# --- interrupts --------------------------------------------------------------------------------


class InterruptGuard:
    """Turn Ctrl-C (SIGINT) and SIGTERM into a stop request for the duration of a run.

    The first signal sets :attr:`requested` (``"interrupt"`` or ``"sigterm"``): the loop stops
    safely at the end of its tick. Further signals are counted in :attr:`ignored` and ignored
    (one line on stderr says so) until the guard exits, so a second or third Ctrl-C cannot cut
    the safe stop, the log or ``timing.json``. Guards nest: an inner one (``run_loop``'s) shares
    the outer one (``run_experiment``'s), which therefore keeps the signals deferred until the
    outputs are written. Outside the main thread (where Python cannot install handlers) it does
    nothing.
    """

    _active: "InterruptGuard | None" = None

    def __init__(self) -> None:
        self.requested: str | None = None
        self.ignored = 0
        self._old: dict = {}
        self._outer: InterruptGuard | None = None
        self.installed = False

    def _on_signal(self, signum, frame) -> None:
        if self.requested is None:
            self.requested = "interrupt" if signum == signal.SIGINT else "sigterm"
        else:
            self.ignored += 1
            try:
                os.write(2, b"softarm: signal ignored: venting the rig and flushing the log\n")
            except OSError:
                pass

    def __enter__(self) -> "InterruptGuard":
        outer = InterruptGuard._active
        if outer is not None:
            self._outer = outer
            return outer
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._on_signal)
            self.installed = True
            InterruptGuard._active = self
        return self

    def __exit__(self, *exc) -> None:
        if self._outer is not None or not self.installed:
            return
        InterruptGuard._active = None
        for sig, h in self._old.items():
            signal.signal(sig, h)
        self.installed = False


# --- the three parts of the loop: scheduler, stop conditions, log writer -----------------------


class _Scheduler:
    """Absolute deadlines ``t0 + i * period`` on ``perf_counter_ns``: sleep, then spin."""

    def __init__(self, period_ns: int, spin_ns: int):
        self.period_ns, self.spin_ns = period_ns, spin_ns
        self.t0 = 0

    def start(self) -> None:
        self.t0 = time.perf_counter_ns() + self.period_ns

    def wait(self, i: int, idle: Callable[[int], None] | None = None) -> tuple[int, int]:
        """Wait for tick ``i``'s deadline; returns ``(wake, lateness)`` [ns].

        ``idle(until_ns)`` may use the time before the spin phase (the log writer formats rows
        there); it must return by ``until_ns``.
        """
        deadline = self.t0 + i * self.period_ns
        perf = time.perf_counter_ns
        if idle is not None:
            idle(deadline - self.spin_ns)
        rem = deadline - perf() - self.spin_ns
        if rem > 0:
            time.sleep(rem * 1e-9)
        wake = perf()
        while wake < deadline:
            wake = perf()
        return wake, wake - deadline


class _SafetyChecks:
    """The :class:`StopConditions` applied to each tick's measurement (raise :class:`_Stop`)."""

    def __init__(self, stop: StopConditions, rig_rate_hz: float):
        self.stop = stop
        self.rig_rate = rig_rate_hz
        self.q_lo, self.q_hi = stop.q_range
        self.max_jump = int(stop.max_count_jump)
        self.alpha = 1.0 / max(1, stop.stale_window)
        self.consec_stale = 0
        self.ema = 0.0
        self.prev_fresh: Sample | None = None
        self.armed_here = False

    def missed(self, missed: int) -> None:
        lim = self.stop.max_missed_ticks
        if lim is not None and missed > lim:
            raise _Stop("missed_deadlines", f"{missed} ticks missed (limit {lim})")

    def sample(self, i: int, s: Sample, qv: np.ndarray, t_tick: float) -> None:
        stop = self.stop
        if s.fresh:
            self.consec_stale = 0
            self.ema -= self.ema * self.alpha
            pf = self.prev_fresh
            if pf is not None:
                # rig ticks elapsed, from the rig's clock: a rig that fell behind skips ticks
                # without skipping sequence numbers
                gap = min(100, max(seq_diff(s.seq, pf.seq), round((s.t - pf.t) * self.rig_rate)))
                if gap > 0:
                    jump = np.abs(s.counts - pf.counts)
                    j = int(np.argmax(jump))
                    if jump[j] > self.max_jump * gap:
                        raise _Stop("encoder_jump", f"encoder {j + 1} changed by {int(jump[j])} counts in "
                                    f"{gap} rig tick(s) (limit {self.max_jump} per tick)")
            self.prev_fresh = s
            if stop.stop_on_rig_fault:
                st = int(s.status)
                if st & (Status.WATCHDOG_TRIPPED | Status.FAULT):
                    raise _Stop("rig_fault", f"rig status {Status(st)!r}")
                if self.armed_here and not st & Status.ARMED:
                    raise _Stop("rig_fault", f"rig no longer ARMED (status {Status(st)!r})")
        else:
            self.consec_stale += 1
            self.ema += (1.0 - self.ema) * self.alpha
            if self.consec_stale > stop.max_consecutive_stale:
                raise _Stop("packet_loss", f"{self.consec_stale} ticks in a row without a fresh rig sample")
            if i >= stop.stale_window and self.ema > stop.max_stale_fraction:
                raise _Stop("packet_loss", f"{100 * self.ema:.0f} % of recent ticks without a fresh "
                            f"rig sample (limit {100 * stop.max_stale_fraction:.0f} %)")
        if not (self.q_lo <= qv.min() and qv.max() <= self.q_hi):
            raise _Stop("elongation_range", f"elongations {np.round(qv, 4).tolist()} m outside "
                        f"[{self.q_lo:g}, {self.q_hi:g}] m")
        for cond in stop.custom:
            msg = cond(t_tick, s)
            if msg:
                raise _Stop("custom", str(msg))


#: float columns of the tick log, in file order (after ``t``); the int columns follow
_FLOAT_COLS = ("p_cmd_1", "p_cmd_2", "p_cmd_3", "p_meas_1", "p_meas_2", "p_meas_3",
               "q_1", "q_2", "q_3", "t_wake", "rig_t", "p_applied_1", "p_applied_2", "p_applied_3",
               "lateness_us", "compute_us", "io_us", "rtt_us", "latency_us")
_INT_COLS = ("counts_1", "counts_2", "counts_3", "tick", "rig_seq", "fresh", "missed", "late",
             "overrun", "stop", "status")


class _TickLog:
    """The loop's log writer: one row per scheduled tick, streamed to disk as it is final.

    Rows live in two preallocated matrices (floats, ints; the per-column arrays are views, so
    the loop writes in place and nothing allocates per tick). A row is final at the end of its
    tick (or when missed ticks are filled); final rows are formatted into the
    :class:`~softarm.io.logs.LogStream` in the idle time before the next deadline (a row of ~50
    floats at shortest round-trip precision costs ~0.1 ms: kept off the sample-to-actuation
    path), and the stream is flushed at least every 100 ms, so a killed process leaves a log
    valid up to the last flush. If the loop has no idle time (a rate too high for the machine)
    and more than 100 ms of rows wait, one row per tick is formatted after the command went
    out. The matrices also give :attr:`LoopResult.columns`.
    """

    def __init__(self, n: int, dt: float, extra_names: tuple, path, meta: dict | None):
        self.n, self.dt = n, dt
        self.extra_names = extra_names
        self.float_names = ("t",) + _FLOAT_COLS + tuple(extra_names)
        self.int_names = _INT_COLS
        # Streamed to disk, the log is held in memory only as a ring of the last 5 s of rows
        # (the rows not yet formatted live there); without a file, all rows are kept.
        cap = n if path is None else min(n, max(_RING_MIN_ROWS, int(round(_RING_S / dt))))
        self.cap = cap
        # np.full writes every page now, not during the loop
        self.F = np.full((cap, len(self.float_names)), math.nan)
        self.I = np.zeros((cap, len(self.int_names)), dtype=np.int64)
        self._blank_f = np.full(len(self.float_names), math.nan)
        self._blank_i = np.zeros(len(self.int_names), dtype=np.int64)
        self._blank_i[4] = -1  # rig_seq unknown
        f = {name: j for j, name in enumerate(self.float_names)}
        F, I = self.F, self.I
        self.p_cmd, self.p_meas, self.q = F[:, f["p_cmd_1"]:f["p_cmd_1"] + 3], \
            F[:, f["p_meas_1"]:f["p_meas_1"] + 3], F[:, f["q_1"]:f["q_1"] + 3]
        self.t_wake, self.rig_t = F[:, f["t_wake"]], F[:, f["rig_t"]]
        self.p_app = F[:, f["p_applied_1"]:f["p_applied_1"] + 3]
        self.lateness, self.compute, self.io = F[:, f["lateness_us"]], F[:, f["compute_us"]], F[:, f["io_us"]]
        self.rtt, self.lat = F[:, f["rtt_us"]], F[:, f["latency_us"]]
        k = len(self.float_names) - len(extra_names)
        self.extra = F[:, k:]
        self.counts = I[:, 0:3]
        (self.rig_seq, self.fresh, self.missed, self.late, self.overrun, self.stop,
         self.status) = (I[:, j] for j in range(4, 11))
        self.written = 0  # rows formatted into the stream
        self.final = 0  # rows that will not change any more
        self.stream = None
        self._last_flush = time.perf_counter_ns()
        self._row_ns = 400_000  # cost estimate of formatting one row (updated as measured)
        self._backlog = max(1, int(round(0.1 / dt)))
        if path is not None:
            from softarm.io.logs import LogStream  # pandas: not imported before the loop needs it

            self.stream = LogStream(path, self.float_names + self.int_names, meta=meta,
                                    units=dict(_EXTRA_UNITS, **{k: "" for k in extra_names}))

    def slot(self, i: int) -> int:
        """Start row ``i``: its index in the ring, reset to blanks (``t``, ``tick`` set)."""
        j = i % self.cap
        if i >= self.cap:
            while self.written <= i - self.cap:  # never overwrite a row not yet on its way to disk
                self._format_row()
        F, I = self.F, self.I
        F[j] = self._blank_f
        I[j] = self._blank_i
        F[j, 0] = i * self.dt
        I[j, 3] = i
        return j

    def fill_from_prev(self, a: int, b: int, last_cmd, last_extra, prev: Sample | None, q_prev,
                       missed: bool = False) -> None:
        """Rows [a, b) repeat the last known measurement and command (missed / stop rows)."""
        for r in range(a, b):
            j = self.slot(r)
            self.p_cmd[j] = last_cmd
            if self.extra_names:
                self.extra[j] = last_extra
            if missed:
                self.missed[j] = 1
            if prev is not None:
                self.put_sample(j, prev, q_prev)

    def put_sample(self, j: int, s: Sample, q) -> None:
        """Row slot j gets the rig's sample s (time, sequence, status, pressures, counts, the
        applied pressures if the rig reports them) and the elongations q computed from it."""
        self.rig_t[j] = s.t
        self.rig_seq[j] = s.seq
        self.status[j] = int(s.status)
        self.p_meas[j] = s.pressure
        self.counts[j] = s.counts
        self.q[j] = q
        if s.p_applied is not None:
            self.p_app[j] = s.p_applied

    def commit(self, upto: int) -> None:
        """Rows before ``upto`` are final (they are streamed in idle time)."""
        if upto > self.final:
            self.final = upto
        if self.stream is None:
            self.written = self.final
        elif self.final - self.written > self._backlog:  # no idle time: keep the file moving
            self._format_row()
            self._maybe_flush(time.perf_counter_ns())

    def _format_row(self) -> None:
        r = self.written
        j = r % self.cap
        self.stream.write_line(",".join(map(_cell, self.F[j].tolist())) + ","
                               + ",".join(map(str, self.I[j].tolist())))
        self.written = r + 1

    def _maybe_flush(self, now: int) -> None:
        if now - self._last_flush >= _FLUSH_NS:
            if self.written > self.stream.flushed_rows:
                self.stream.flush()
            self._last_flush = now

    def idle(self, until_ns: int) -> None:
        """Format final rows while a row still fits before ``until_ns``; flush when due."""
        if self.stream is None:
            return
        perf = time.perf_counter_ns
        now = perf()
        while self.written < self.final and now + 2 * self._row_ns < until_ns:
            self._format_row()
            t = perf()
            self._row_ns += (t - now - self._row_ns) >> 3  # running mean of the row cost
            now = t
        self._maybe_flush(now)

    #: columns returned as (m, 3) groups instead of one by one
    _GROUPED = frozenset(("t", "p_cmd_1", "p_cmd_2", "p_cmd_3", "p_meas_1", "p_meas_2", "p_meas_3",
                          "q_1", "q_2", "q_3", "counts_1", "counts_2", "counts_3"))

    def columns(self, m: int) -> dict:
        """The rows in memory of the first ``m`` (all of them without a file; the last
        ``cap`` otherwise): ``t``, groups ``p_cmd``/``p_meas``/``q``/``counts`` (k, 3), the
        other columns (k,)."""
        a = max(0, m - self.cap)
        idx = np.arange(a, m) % self.cap
        F, I = self.F[idx], self.I[idx]
        return _columns_of(F, I, self.float_names, self.int_names)

    def finish(self, m: int):
        """Stream every row, flush, and read the file back (the result's columns and log)."""
        from softarm.io.logs import ExperimentLog

        self.commit(m)
        while self.written < self.final:
            self._format_row()
        self.stream.flush()
        return ExperimentLog.read(self.stream.csv_path, allow_incomplete=True, check_units=False)

    def close(self, meta_extra: dict, m: int) -> tuple | None:
        """Stream the last rows and write the final sidecar; returns the paths (or None)."""
        if self.stream is None:
            return None
        self.commit(m)
        while self.written < self.final:
            self._format_row()
        return self.stream.close(extra=meta_extra)

    def abandon(self) -> None:
        if self.stream is not None:
            self.stream.abandon()


def _columns_of(F: np.ndarray, I: np.ndarray, float_names, int_names) -> dict:
    cols = {"t": F[:, 0].copy(), "p_cmd": F[:, 1:4], "p_meas": F[:, 4:7], "q": F[:, 7:10],
            "counts": I[:, 0:3]}
    for mat, names in ((F, float_names), (I, int_names)):
        for j, name in enumerate(names):
            if name not in _TickLog._GROUPED:
                cols[name] = mat[:, j]
    return cols


def _columns_of_frame(data, float_names, int_names) -> dict:
    F = data[list(float_names)].to_numpy(dtype=float)
    I = data[list(int_names)].to_numpy(dtype=np.int64)
    return _columns_of(F, I, float_names, int_names)


def _cell(v: float) -> str:
    # shortest round-trip repr; NaN (no value) is a blank cell, as ExperimentLog.write does
    return "" if v != v else repr(v)


class _Ticks:
    """The tick that uses the three parts: sense, check, control, actuate, log.

    Holds the run's state (tick index, counters, the last sample, command and extra values),
    so that `run_loop` only sets up, handles how the loop ended and builds the result.
    """

    def __init__(self, rig: AbstractRig, policy, q_fn, sched: _Scheduler, checks: _SafetyChecks,
                 log: _TickLog, *, n: int, fresh_wait: float, late_tol_ns: int,
                 safe: np.ndarray, extra_names: tuple):
        self.rig, self.policy, self.q_fn = rig, policy, q_fn
        self.sched, self.checks, self.log = sched, checks, log
        self.n, self.period_ns, self.dt = n, sched.period_ns, sched.period_ns / _NS
        self.fresh_wait, self.late_tol_ns = fresh_wait, late_tol_ns
        self.extra_names = extra_names
        self.get_extra = getattr(policy, "log_values", None) if extra_names else None
        self.i = 0  # next tick
        self.logged = 0  # rows started
        self.executed = self.missed = self.late = self.stale = 0
        self.prev: Sample | None = None
        self.last_cmd = safe.copy()
        self.q_prev = np.full(3, math.nan)
        self.last_extra = np.full(len(extra_names), math.nan)
        self.err = ""  # traceback of what stopped the loop, if anything raised

    def reset_policy(self) -> None:
        self.policy.reset()
        if self.get_extra is not None:
            self.last_extra = np.asarray(self.get_extra(), dtype=float).copy()
            if self.last_extra.shape != (len(self.extra_names),):
                raise ValueError(f"policy.log_values() returned shape {self.last_extra.shape}, "
                                 f"expected ({len(self.extra_names)},) for log_columns "
                                 f"{self.extra_names}")

    def start(self, arm: bool) -> None:
        """Arm (if asked), take the first sample, start the clock."""
        if arm:
            self.rig.arm()
            self.checks.armed_here = True
        self.prev = self.rig.read()
        self.q_prev = np.asarray(self.q_fn(self.prev.counts), dtype=float)
        self.checks.prev_fresh = self.prev
        self.sched.start()

    def run(self, requested: Callable[[], None]) -> None:
        """Every scheduled tick, or until a stop condition raises :class:`_Stop`."""
        sched, log, period_ns = self.sched, self.log, self.period_ns
        while self.i < self.n:
            wake, lateness = sched.wait(self.i, log.idle)
            if lateness >= period_ns:
                lateness = self._skip(lateness)
                if self.i >= self.n:
                    break
            self._tick(wake, lateness)
            requested()

    def _skip(self, lateness: int) -> int:
        # skip ahead instead of bursting; the skipped rows repeat the last values
        i = self.i
        k = min(lateness // self.period_ns, self.n - i)
        self.log.fill_from_prev(i, i + k, self.last_cmd, self.last_extra, self.prev, self.q_prev,
                                missed=True)
        self.missed += k
        self.i = self.logged = i + k
        self.log.commit(self.i)
        self.checks.missed(self.missed)
        return lateness - k * self.period_ns

    def _tick(self, wake: int, lateness: int) -> None:
        i, log, perf = self.i, self.log, time.perf_counter_ns
        deadline = self.sched.t0 + i * self.period_ns
        t_tick = i * self.dt
        # -- sense ----------------------------------------------------------------------
        try:
            s = self.rig.read(self.fresh_wait)
        except (RigError, OSError) as exc:
            raise _Stop("rig_error", f"read failed: {type(exc).__name__}: {exc}") from exc
        t_read = perf()
        qv = np.asarray(self.q_fn(s.counts), dtype=float)
        self.prev, self.q_prev = s, qv
        j = self._log_sample(i, s, qv, wake, lateness)
        # -- safety checks on the measurement -------------------------------------------
        self.checks.sample(i, s, qv, t_tick)
        # -- control ----------------------------------------------------------------------
        tc0 = perf()
        try:
            u = self.policy.update(t_tick, s)
        except Exception as exc:
            self.err = traceback.format_exc()
            raise _Stop("policy_exception", f"{type(exc).__name__}: {exc}") from exc
        tc1 = perf()
        u = np.asarray(u, dtype=float)
        if u.shape != (N_ACTUATORS,) or not np.all(np.isfinite(u)):
            raise _Stop("policy_nonfinite", f"policy returned {u!r} (need 3 finite pressures in Pa)")
        if self.get_extra is not None:
            log.extra[j] = self.last_extra = self.get_extra()
        # -- actuate ----------------------------------------------------------------------
        try:
            sent = self.rig.write(u)
        except (RigError, OSError) as exc:
            raise _Stop("rig_error", f"write failed: {type(exc).__name__}: {exc}") from exc
        tw = perf()
        self.last_cmd = sent
        log.p_cmd[j] = sent
        log.compute[j] = (tc1 - tc0) * 1e-3
        log.io[j] = ((t_read - wake) + (tw - tc1)) * 1e-3
        if tw > deadline + self.period_ns:
            log.overrun[j] = 1
        self.executed += 1
        self.i = i + 1
        # -- log (after the command went out: off the sample->actuation path) --------------
        log.commit(self.i)

    def _log_sample(self, i: int, s: Sample, qv: np.ndarray, wake: int, lateness: int) -> int:
        """Start row i with the measurement (and the command still in force); its slot."""
        log = self.log
        j = log.slot(i)
        log.t_wake[j] = (wake - self.sched.t0) * 1e-9
        log.lateness[j] = lateness * 1e-3
        log.put_sample(j, s, qv)
        log.p_cmd[j] = self.last_cmd
        if self.get_extra is not None:
            log.extra[j] = self.last_extra
        self.logged = i + 1
        if lateness > self.late_tol_ns:
            log.late[j] = 1
            self.late += 1
        if s.fresh:
            log.fresh[j] = 1
            if not math.isnan(s.cmd_latency):
                log.lat[j] = s.cmd_latency * 1e6
            if not math.isnan(s.rtt):
                log.rtt[j] = s.rtt * 1e6
        else:
            self.stale += 1
        return j

    def mark_stop(self, reason: str, safe: np.ndarray) -> int:
        """The tick that stopped the loop is logged (flag "stop") with the safe command it
        ended on; returns the number of rows."""
        log = self.log
        if reason != "completed" and self.logged < self.n and self.prev is not None:
            if self.logged == self.i:  # stop row not started: repeat the last measurement
                log.fill_from_prev(self.i, self.i + 1, self.last_cmd, self.last_extra, self.prev,
                                   self.q_prev)
            self.logged = self.i + 1
        if reason != "completed" and self.logged > log.written:
            jj = (self.logged - 1) % log.cap
            log.stop[jj] = 1
            log.p_cmd[jj] = safe
        return self.logged


def run_loop(
    rig: AbstractRig,
    policy,
    rate_hz: float = 1000.0,
    duration_s: float = 10.0,
    log_path: str | Path | None = None,
    *,
    stop: StopConditions | None = None,
    q_from_counts: Callable[[np.ndarray], np.ndarray] | None = None,
    rig_model="paper-rig",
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
        Stream the log there (``NAME.csv`` + ``NAME.json``) during the run: the sidecar is
        first written with ``"complete": false``, rows are flushed at least every 100 ms, and
        the final sidecar replaces it when the loop ends, however it ends.
    stop : StopConditions or None
        Safety limits (defaults: :class:`StopConditions`).
    q_from_counts : callable or None
        counts (3,) -> elongations [m] (3,) for the range check and the ``q_*`` columns
        (default :class:`ElongationFromCounts` of ``rig_model``).
    rig_model : str or Path or RigModel
        The rig's sensing description (encoder and arm geometry) for the default
        ``q_from_counts``.
    fresh_wait_s : float or None
        [s] how long a tick waits for a fresh rig sample after its deadline (default 0.3
        period): the host and rig clocks are independent, so a STATE can arrive just after the
        deadline.
    spin_s : float
        [s] busy-wait margin before each deadline.
    late_tol_s : float or None
        [s] wake-up delay beyond which a tick counts as late (default 0.2 period).
    realtime : bool
        Opt in to SCHED_FIFO (``rt_priority``), ``mlockall`` (``lock_memory``), timer slack
        and CPU pinning (``cpu``); one line says what was granted. The GC is disabled in any
        case.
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
    Ctrl-C and SIGTERM (main thread) are handled by an :class:`InterruptGuard`: the first stops
    the loop safely at the end of its tick (``stop_reason`` "interrupt" / "sigterm"), further
    ones are ignored until the rig is vented and the log closed.
    """
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz}")
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration_s must be a positive number of seconds, got {duration_s}")
    for name in ("reset", "update"):
        if not callable(getattr(policy, name, None)):
            raise TypeError(f"policy must implement {name}(); got {type(policy).__name__}")
    stop = stop if stop is not None else StopConditions()
    q_fn = q_from_counts if q_from_counts is not None else ElongationFromCounts(rig_model)
    out = print_fn if print_fn is not None else (lambda s: None)

    n = max(1, int(round(duration_s * rate_hz)))
    period_ns = int(round(_NS / rate_hz))
    dt = period_ns / _NS
    extra_names = tuple(getattr(policy, "log_columns", ()) or ())
    safe = np.full(N_ACTUATORS, float(rig.safe_pressure))
    rig_rate = float(getattr(rig, "rate_hz", math.nan))
    if not (rig_rate > 0):
        rig_rate = float(rate_hz)

    user = dict(meta or {})
    log_meta = {
        "source": user.pop("source", "recorded"),
        "rig": str(user.pop("rig", getattr(rig, "url", type(rig).__name__))),
        "sample_rate_hz": float(rate_hz),
        "extra": {"policy": type(policy).__name__, **_json_safe(user)},
    }
    log = _TickLog(n, dt, extra_names, log_path, log_meta)
    ticks = _Ticks(rig, policy, q_fn, _Scheduler(period_ns, int(spin_s * _NS)),
                   _SafetyChecks(stop, rig_rate), log, n=n,
                   fresh_wait=0.3 * dt if fresh_wait_s is None else float(fresh_wait_s),
                   late_tol_ns=int((0.2 * dt if late_tol_s is None else late_tol_s) * _NS),
                   safe=safe, extra_names=extra_names)

    reason, detail = "completed", ""
    counters0 = _numeric(rig.counters())
    rt_status = RealtimeStatus()
    wall0 = time.perf_counter()
    guard = None

    def requested() -> None:
        if guard.requested == "interrupt":
            raise _Stop("interrupt", "Ctrl-C (SIGINT)")
        if guard.requested == "sigterm":
            raise _Stop("sigterm", "SIGTERM received")
        if stop_event is not None and stop_event.is_set():
            raise _Stop("requested", "stop_event set")

    with InterruptGuard() as guard:
        try:
            ticks.reset_policy()
            with realtime_section(realtime, priority=rt_priority, lock_memory=lock_memory, cpu=cpu,
                                  print_fn=print_fn) as rt_status:
                try:
                    requested()
                    ticks.start(arm)
                    ticks.run(requested)
                except _Stop as exc:
                    reason, detail = exc.reason, exc.detail
                    if exc.__cause__ is not None and not ticks.err:
                        ticks.err = "".join(traceback.format_exception(exc.__cause__))
                except KeyboardInterrupt:  # a thread without the guard's handler
                    reason, detail = "interrupt", "KeyboardInterrupt (Ctrl-C)"
                except (RigError, OSError) as exc:  # arming or the first read failed
                    reason, detail = "rig_error", f"{type(exc).__name__}: {exc}"
                    ticks.err = traceback.format_exc()
                except Exception as exc:  # a bug must still vent the rig and keep the log
                    reason, detail = "error", f"{type(exc).__name__}: {exc}"
                    ticks.err = traceback.format_exc()
                finally:
                    notes = _safe_stop(rig, safe)
                    if notes:
                        detail = f"{detail}; {notes}" if detail else notes
        except KeyboardInterrupt:  # during policy.reset() in a thread without the guard
            reason, detail = "interrupt", "KeyboardInterrupt (Ctrl-C) before the first tick"
        except (RigError, OSError) as exc:
            reason, detail = "rig_error", f"{type(exc).__name__}: {exc}"
            ticks.err = traceback.format_exc()
        except BaseException:
            log.abandon()  # the sidecar stays "complete": false: the reader will say so
            raise
        wall = time.perf_counter() - wall0
        m = ticks.mark_stop(reason, safe)
        result = _close_log(ticks, m, reason=reason, detail=detail, rate_hz=rate_hz,
                            counters0=counters0, rt_status=rt_status, wall=wall,
                            log_path=log_path, log_meta=log_meta,
                            signals_ignored=guard.ignored, out=out)
    out(result.summary())
    return result


def _close_log(ticks: _Ticks, m: int, *, reason, detail, rate_hz, counters0, rt_status, wall,
               log_path, log_meta, signals_ignored, out) -> LoopResult:
    """The log writer's end: every row on disk and read back (the file is the result), the
    final sidecar, the result; a failing disk never loses the result (a warning says so)."""
    log = ticks.log
    disk = None
    if m and log.stream is not None:
        try:
            disk = log.finish(m)  # every row on disk, read back: the file is the result
            columns = _columns_of_frame(disk.data, log.float_names, log.int_names)
        except Exception as exc:  # never lose the result because the disk failed
            msg = f"could not write the log to {log_path}: {type(exc).__name__}: {exc}"
            out(f"loop: WARNING: {msg}")
            warnings.warn(msg, RuntimeWarning, stacklevel=3)
            columns = log.columns(m)
    else:
        columns = log.columns(m)
    result = _loop_result(columns, m=m, dt=ticks.dt, reason=reason, detail=detail,
                          err=ticks.err, rate_hz=rate_hz, n=ticks.n, executed=ticks.executed,
                          missed=ticks.missed, late=ticks.late, stale=ticks.stale, rig=ticks.rig,
                          counters0=counters0, rt_status=rt_status, wall=wall)
    if disk is not None:
        closing = {"loop": _json_safe(result.figures()), "stop_reason": reason,
                   "stop_detail": detail, "realtime": rt_status.as_dict(),
                   "rig_counters": result.rig_counters, "signals_ignored": signals_ignored}
        try:
            result.log_paths = log.close(closing, m)
            from softarm.io.logs import ExperimentLog

            meta = dict(log.stream.meta)
            meta["units"] = disk.meta["units"]
            result.log = ExperimentLog(disk.data, meta)
        except Exception as exc:
            msg = f"could not close the log {log_path}: {type(exc).__name__}: {exc}"
            out(f"loop: WARNING: {msg}")
            warnings.warn(msg, RuntimeWarning, stacklevel=3)
    elif log.stream is not None:
        log.abandon()
    if m and result.log is None and log.cap >= m:
        result.log = _memory_log(columns, log_meta, result, rt_status, ticks.extra_names, reason,
                                 detail)
    return result


def _loop_result(columns: dict, *, m, dt, reason, detail, err, rate_hz, n, executed, missed,
                 late, stale, rig, counters0, rt_status, wall) -> LoopResult:
    c = columns
    k = len(c["t"])  # m, or the rows still in memory if the file failed
    executed_rows = c["missed"] == 0
    wakes = c["t_wake"]
    consecutive = executed_rows[1:] & executed_rows[:-1]
    jitter = np.abs(np.diff(wakes) - dt)[consecutive] * 1e6 if k > 1 else np.empty(0)
    met = int(np.count_nonzero(executed_rows & (c["overrun"] == 0) & ~np.isnan(c["compute_us"])))
    counters1 = _numeric(rig.counters())
    rig_delta = {k: counters1[k] - counters0.get(k, 0) for k in counters1}
    return LoopResult(
        stop_reason=reason, stop_detail=detail, rate_hz=float(rate_hz), ticks_planned=n,
        ticks_logged=m, ticks_executed=executed, missed_ticks=missed, late_ticks=late,
        overrun_ticks=int(np.count_nonzero(c["overrun"])), stale_ticks=stale,
        deadline_met_fraction=met / k if k else 0.0,
        jitter_us=_stats(jitter), lateness_us=_stats(c["lateness_us"]),
        compute_us=_stats(c["compute_us"]), io_us=_stats(c["io_us"]),
        ctrl_rtt_us=_stats(c["latency_us"]), cmd_rtt_us=_stats(c["rtt_us"]),
        rig_counters=rig_delta, realtime=rt_status, columns=columns, error=err, wall_s=wall,
    )


def _memory_log(columns, log_meta, result, rt_status, extra_names, reason, detail):
    """The log as an :class:`softarm.io.logs.ExperimentLog` (same rows as the streamed file)."""
    from softarm.io.logs import ExperimentLog

    cols = dict(columns)
    t = cols.pop("t")
    meta = dict(log_meta)
    meta["units"] = dict(_EXTRA_UNITS, **{k: "" for k in extra_names})
    meta["extra"] = {**log_meta["extra"], "loop": _json_safe(result.figures()),
                     "stop_reason": reason, "stop_detail": detail,
                     "realtime": rt_status.as_dict(), "rig_counters": result.rig_counters}
    meta["complete"] = True
    try:
        return ExperimentLog.from_arrays(t, meta=meta, **cols)
    except Exception as exc:  # e.g. a policy column with inf: the file on disk still has it
        warnings.warn(f"loop: could not build the in-memory log: {exc}", RuntimeWarning, stacklevel=4)
        return None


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
