"""OS helpers for a soft real-time loop in CPython on Linux.

None of these is required for correctness: each is attempted, and the outcome (granted or not,
and why) is reported so that a run's timing figures can be interpreted. On other platforms the
calls degrade to "not available".

What they buy, in order of effect on a 1 kHz loop:

* absolute deadlines with sleep-then-spin (:func:`sleep_until_ns`): the OS sleep overshoots by
  50-100 µs, so sleep until ~200 µs before the deadline and busy-wait the rest;
* ``gc.disable()`` for the loop's duration: a generation-2 collection can take milliseconds;
* ``SCHED_FIFO`` (needs CAP_SYS_NICE or ``ulimit -r`` > 0): other processes no longer preempt
  the loop thread;
* ``mlockall`` (needs CAP_IPC_LOCK or a large enough ``ulimit -l``): no page faults to disk;
* timer slack 1 ns (``prctl(PR_SET_TIMERSLACK)``): the kernel does not coalesce our wake-up.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import dataclasses
import gc
import os
import sys
import time
from typing import Callable, Iterator

__all__ = [
    "RealtimeStatus",
    "sleep_until_ns",
    "try_sched_fifo",
    "try_mlockall",
    "munlockall",
    "try_timer_slack",
    "try_affinity",
    "gc_disabled",
    "realtime_section",
]

_MCL_CURRENT, _MCL_FUTURE = 1, 2
_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30

_libc = None


def _get_libc():
    global _libc
    if _libc is None:
        name = ctypes.util.find_library("c")
        if name is None or not sys.platform.startswith("linux"):
            _libc = False
        else:
            try:
                _libc = ctypes.CDLL(name, use_errno=True)
            except OSError:
                _libc = False
    return _libc or None


@dataclasses.dataclass
class RealtimeStatus:
    """What :func:`realtime_section` obtained. ``*_detail`` say why when not granted."""

    sched_fifo: bool = False
    sched_detail: str = "not requested"
    mlockall: bool = False
    mlock_detail: str = "not requested"
    gc_disabled: bool = False
    timer_slack: bool = False
    timer_slack_detail: str = "not requested"
    affinity: bool = False
    affinity_detail: str = "not requested"

    def lines(self) -> list[str]:
        """Human-readable report, one line per measure."""
        def say(ok: bool, detail: str) -> str:
            if ok:
                return f"granted ({detail})"
            if detail.startswith("not requested"):
                return detail
            return f"NOT granted ({detail})"

        return [
            f"realtime: SCHED_FIFO {say(self.sched_fifo, self.sched_detail)}",
            f"realtime: mlockall {say(self.mlockall, self.mlock_detail)}",
            f"realtime: timer slack 1 ns {say(self.timer_slack, self.timer_slack_detail)}",
            f"realtime: CPU affinity {say(self.affinity, self.affinity_detail)}",
            f"realtime: garbage collector {'disabled' if self.gc_disabled else 'left enabled'} for the loop",
        ]

    def line(self) -> str:
        """One line saying what was requested and what the OS granted (what the CLI prints)."""
        gc_txt = "GC disabled for the loop" if self.gc_disabled else "GC left enabled"
        if self.sched_detail.startswith("not requested") and not self.sched_fifo:
            return f"realtime: not requested (opt in with --realtime); {gc_txt}"

        def say(name: str, ok: bool, detail: str) -> str:
            if ok:
                return f"{name} granted"
            if detail.startswith("not requested"):
                return f"{name} not requested"
            return f"{name} NOT granted ({detail})"

        parts = [say("SCHED_FIFO", self.sched_fifo, self.sched_detail),
                 say("mlockall", self.mlockall, self.mlock_detail),
                 say("timer slack 1 ns", self.timer_slack, self.timer_slack_detail),
                 say("CPU affinity", self.affinity, self.affinity_detail)]
        return "realtime: " + ", ".join(parts) + f"; {gc_txt}"

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def sleep_until_ns(deadline_ns: int, spin_ns: int = 200_000) -> int:
    """Wait until ``time.perf_counter_ns() >= deadline_ns``.

    Sleeps (releasing the CPU) until ``spin_ns`` before the deadline, then busy-waits, because
    OS sleeps overshoot by tens of microseconds.

    Parameters
    ----------
    deadline_ns : int
        Absolute deadline on the ``perf_counter_ns`` clock [ns].
    spin_ns : int
        Busy-wait margin [ns].

    Returns
    -------
    int
        The wake-up time [ns] (>= ``deadline_ns``).
    """
    now = time.perf_counter_ns()
    rem = deadline_ns - now - spin_ns
    if rem > 0:
        time.sleep(rem * 1e-9)
    now = time.perf_counter_ns()
    while now < deadline_ns:
        now = time.perf_counter_ns()
    return now


def try_sched_fifo(priority: int = 50) -> tuple[bool, str, Callable[[], None]]:
    """Switch the calling thread to SCHED_FIFO at ``priority``.

    Returns
    -------
    granted : bool
    detail : str
        Why not, when not granted.
    restore : callable
        Puts the previous policy back (no-op if nothing changed).
    """
    if not hasattr(os, "sched_setscheduler"):
        return False, "os.sched_setscheduler not available on this platform", lambda: None
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
        prio = max(os.sched_get_priority_min(os.SCHED_FIFO), min(priority, os.sched_get_priority_max(os.SCHED_FIFO)))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except PermissionError as exc:
        return (
            False,
            f"{exc.strerror}: needs CAP_SYS_NICE or an RLIMIT_RTPRIO >= {priority} (`ulimit -r`)",
            lambda: None,
        )
    except OSError as exc:
        return False, f"{type(exc).__name__}: {exc}", lambda: None

    def restore() -> None:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, old_policy, old_param)

    return True, f"priority {prio}", restore


def try_mlockall() -> tuple[bool, str]:
    """Lock current and future pages of the process in RAM (``mlockall(MCL_CURRENT|MCL_FUTURE)``)."""
    libc = _get_libc()
    if libc is None:
        return False, "libc mlockall not available on this platform"
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        hint = " (needs CAP_IPC_LOCK or a larger `ulimit -l`)" if err in (1, 11, 12) else ""
        return False, f"{os.strerror(err)}{hint}"
    return True, "MCL_CURRENT|MCL_FUTURE"


def munlockall() -> None:
    """Undo :func:`try_mlockall`."""
    libc = _get_libc()
    if libc is not None:
        libc.munlockall()


def try_timer_slack(ns: int = 1) -> tuple[bool, str, Callable[[], None]]:
    """Set the calling thread's timer slack [ns] (Linux ``prctl``); returns a restore function."""
    libc = _get_libc()
    if libc is None:
        return False, "prctl not available on this platform", lambda: None
    old = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0)
    if old < 0 or libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
        return False, os.strerror(ctypes.get_errno()), lambda: None

    def restore() -> None:
        libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(old), 0, 0, 0)

    return True, f"was {old} ns", restore


def try_affinity(cpu: int | None) -> tuple[bool, str, Callable[[], None]]:
    """Pin the calling thread to one CPU (None: leave as is)."""
    if cpu is None:
        return False, "not requested (pass cpu=N)", lambda: None
    if not hasattr(os, "sched_setaffinity"):
        return False, "os.sched_setaffinity not available", lambda: None
    try:
        old = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        return False, f"{type(exc).__name__}: {exc}", lambda: None
    return True, f"CPU {cpu}", lambda: os.sched_setaffinity(0, old)


@contextlib.contextmanager
def gc_disabled() -> Iterator[None]:
    """Collect once, then keep the cyclic garbage collector off; restore its state on exit."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


@contextlib.contextmanager
def realtime_section(
    enable: bool = False,
    *,
    priority: int = 50,
    lock_memory: bool = True,
    cpu: int | None = None,
    print_fn: Callable[[str], None] | None = print,
) -> Iterator[RealtimeStatus]:
    """Apply the real-time measures for the duration of a ``with`` block (calling thread).

    Every measure is attempted independently and undone on exit; the status is printed
    (:meth:`RealtimeStatus.line`, one line) through ``print_fn`` unless it is None.

    Parameters
    ----------
    enable : bool
        Opt in to SCHED_FIFO, mlockall, timer slack and CPU pinning. False (default): attempt
        nothing except disabling the GC, report "not requested".
    priority : int
        SCHED_FIFO priority (1-99).
    lock_memory : bool
        Attempt ``mlockall``.
    cpu : int or None
        Pin the thread to this CPU.
    print_fn : callable or None
        Where the status lines go.

    Yields
    ------
    RealtimeStatus
    """
    st = RealtimeStatus()
    restores: list[Callable[[], None]] = []
    locked = False
    try:
        if enable:
            st.sched_fifo, st.sched_detail, r = try_sched_fifo(priority)
            restores.append(r)
            if lock_memory:
                st.mlockall, st.mlock_detail = try_mlockall()
                locked = st.mlockall
            else:
                st.mlock_detail = "not requested (lock_memory=False)"
            st.timer_slack, st.timer_slack_detail, r = try_timer_slack(1)
            restores.append(r)
            st.affinity, st.affinity_detail, r = try_affinity(cpu)
            restores.append(r)
        else:
            st.sched_detail = st.mlock_detail = st.timer_slack_detail = "not requested (realtime=False)"
            st.affinity_detail = "not requested (realtime=False)"
        st.gc_disabled = True
        if print_fn is not None:
            print_fn(st.line())
        with gc_disabled():
            yield st
    finally:
        for r in reversed(restores):
            r()
        if locked:
            munlockall()
