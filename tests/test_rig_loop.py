"""Real-time loop over a real loopback UDP link to a rig server in its own process.

Assertions are on counts and logic, never on timing figures (shared 2-core machine)."""

from __future__ import annotations

import functools
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from softarm.rig import (
    STOP_REASONS,
    HoldPolicy,
    StopConditions,
    UdpRig,
    bench_loop,
    bench_round_trip,
    run_loop,
    spawn_server,
)
from softarm.rig.base import AbstractRig, Sample, Status

M_PER_COUNT = 2 * math.pi * 0.005 / (4 * 600)
A_EFF, K = 2.6e-4, 538.0


class StandInPlant:
    """First-order pressure lag, static elongation p * A_eff / K, integer encoder counts.

    ``jump_at_s``: that long after a setpoint first rose above the vent pressure (i.e. into
    the control run, whatever the set-up took), encoder 1 starts reading ``jump_counts`` more
    (fault injection: a slipped string or a counter glitch).
    """

    def __init__(self, tau_s=0.03, jump_at_s=None, jump_counts=5000):
        self.tau_s, self.jump_at_s, self.jump_counts = tau_s, jump_at_s, jump_counts
        self.reset()

    def reset(self):
        self.p = np.full(3, 5e3)
        self.t_active = None

    def advance(self, dt_s, setpoints_pa):
        sp = np.asarray(setpoints_pa)
        self.p += (1.0 - math.exp(-dt_s / self.tau_s)) * (sp - self.p)
        if self.t_active is not None:
            self.t_active += dt_s
        elif sp.max() > 6e3:
            self.t_active = 0.0

    def read(self):
        counts = np.rint(self.p * A_EFF / K / M_PER_COUNT).astype(np.int64)
        if self.jump_at_s is not None and self.t_active is not None and self.t_active >= self.jump_at_s:
            counts[0] += self.jump_counts
        return counts, self.p.copy()


class PPolicy:
    """Feed-forward + proportional elongation tracking of a slow sine (string elongation)."""

    log_columns = ("q_ref_1", "q_ref_2", "q_ref_3")

    def __init__(self, q0=0.01, amp=0.003, freq_hz=1.0, kp=2e5, fail_at=None, fail="nan"):
        self.q0, self.amp, self.f, self.kp = q0, amp, freq_hz, kp
        self.fail_at, self.fail = fail_at, fail

    def reset(self):
        self.n = 0
        self.q_ref = np.full(3, self.q0)

    def update(self, t, s: Sample):
        self.n += 1
        if self.fail_at is not None and self.n == self.fail_at:
            if self.fail == "nan":
                return np.array([1e4, math.nan, 1e4])
            if self.fail == "raise":
                raise ZeroDivisionError("controller blew up")
            if self.fail == "sigint":
                os.kill(os.getpid(), signal.SIGINT)
            if self.fail == "pause":
                time.sleep(0.3)
        self.q_ref = self.q0 + self.amp * np.sin(2 * np.pi * self.f * t + np.array([0.0, 2.1, 4.2]))
        q = s.counts * M_PER_COUNT
        return np.clip(self.q_ref * K / A_EFF + self.kp * (self.q_ref - q), 5e3, 5e5)

    def log_values(self):
        return self.q_ref


@pytest.fixture(scope="module")
def rig_server():
    proc = spawn_server(StandInPlant, rate_hz=1000)
    yield proc
    proc.stop()


LENIENT = dict(max_consecutive_stale=500, max_stale_fraction=0.9)


def test_5s_run_at_1khz_logs_every_tick(rig_server, tmp_path, capsys):
    from softarm.io.logs import ExperimentLog

    with UdpRig(rig_server.url, watchdog_s=0.5) as rig:
        res = run_loop(rig, PPolicy(), rate_hz=1000, duration_s=5.0, log_path=tmp_path / "run",
                       stop=StopConditions(**LENIENT), realtime=True)
        after = rig.read(0.2)
    out = capsys.readouterr().out
    rt_lines = [ln for ln in out.splitlines() if ln.startswith("realtime:")]
    assert len(rt_lines) == 1, rt_lines  # one line says what was granted
    for what in ("SCHED_FIFO", "mlockall", "GC disabled"):
        assert what in rt_lines[0]
    assert "stop reason: COMPLETED" in out
    assert res.stop_reason == "completed", res.stop_detail
    # every scheduled tick has a row, no silent gaps
    assert len(res.log) == 5000 == res.ticks_logged == res.ticks_planned
    cols = res.columns
    assert np.array_equal(cols["tick"], np.arange(5000))
    assert np.allclose(np.diff(cols["t"]), 1e-3)
    assert res.ticks_executed + res.missed_ticks == 5000
    assert int(cols["missed"].sum()) == res.missed_ticks
    assert int((cols["fresh"] == 0).sum()) == res.stale_ticks + res.missed_ticks
    executed = cols["missed"] == 0
    assert np.all(np.isfinite(cols["compute_us"][executed]))
    assert res.stale_ticks < 2500  # the link worked (most ticks had a fresh sample)
    # the rig followed: counts moved, pressures in range, the command reached the plant
    p_cmd = res.log.p_cmd
    assert np.all((p_cmd >= 5e3) & (p_cmd <= 5e5))
    assert cols["counts"][-1].min() > 500  # ~0.007 m and more
    assert np.all(cols["status"][executed & (cols["fresh"] == 1)] & Status.ARMED)
    # the headline figure is the fraction of rows executed without overrun
    met = executed & (cols["overrun"] == 0)
    assert res.deadline_met_fraction == np.count_nonzero(met) / 5000
    # the file on disk is a valid experiment log with the same rows
    back = ExperimentLog.read(tmp_path / "run.csv")
    assert len(back) == 5000
    assert back.meta["extra"]["stop_reason"] == "completed"
    assert np.array_equal(back.data["tick"].to_numpy(), np.arange(5000))
    assert {"q_ref_1", "p_applied_1", "fresh", "missed", "rig_seq"} <= set(back.data.columns)
    # safe stop: the rig was vented and disarmed
    assert not after.status & Status.ARMED
    assert np.all(after.p_applied == rig.safe_pressure)
    assert res.stop_reason in STOP_REASONS


def test_rig_watchdog_fires_when_host_stops_sending(rig_server):
    with UdpRig(rig_server.url, watchdog_s=0.05) as rig:
        rig.arm()
        end = time.monotonic() + 0.1
        while time.monotonic() < end:
            rig.read(0.01)
            rig.write([3e4, 3e4, 3e4])
        s = rig.read(0.05)
        assert s.status & Status.ARMED and not s.status & Status.WATCHDOG_TRIPPED
        # keep reading, stop sending
        tripped = None
        end = time.monotonic() + 0.5
        while time.monotonic() < end and tripped is None:
            s = rig.read(0.01)
            if s.status & Status.WATCHDOG_TRIPPED:
                tripped = s
        assert tripped is not None, "watchdog did not trip"
        assert not tripped.status & Status.ARMED
        assert np.all(tripped.p_applied == rig.safe_pressure)
        # sending again does not re-arm: the trip is latched
        for _ in range(30):
            rig.write([3e4, 3e4, 3e4])
            s = rig.read(0.01)
        assert s.status & Status.WATCHDOG_TRIPPED and np.all(s.p_applied == rig.safe_pressure)
        # arm() clears the latch explicitly
        rig.arm()
        rig.write([3e4, 3e4, 3e4])
        s = rig.read(0.05)
        assert s.status & Status.ARMED and not s.status & Status.WATCHDOG_TRIPPED


def test_policy_pause_logs_missed_ticks_and_stops_on_rig_watchdog(rig_server):
    with UdpRig(rig_server.url, watchdog_s=0.05) as rig:
        res = run_loop(rig, PPolicy(fail_at=100, fail="pause"), duration_s=2.0,
                       stop=StopConditions(**LENIENT), realtime=False, print_fn=None)
    assert res.stop_reason == "rig_fault", res.stop_detail
    assert "WATCHDOG_TRIPPED" in res.stop_detail
    assert res.missed_ticks >= 200  # 0.3 s pause at 1 kHz, skipped ahead, not burst
    cols = res.columns
    assert np.array_equal(cols["tick"], np.arange(res.ticks_logged))
    assert int(cols["missed"].sum()) == res.missed_ticks
    assert cols["stop"][-1] == 1 and cols["stop"][:-1].sum() == 0
    assert res.ticks_logged < 2000


def test_encoder_jump_triggers_safe_stop(tmp_path):
    proc = spawn_server(functools.partial(StandInPlant, jump_at_s=0.3, jump_counts=5000))
    try:
        with UdpRig(proc.url) as rig:
            res = run_loop(rig, PPolicy(), duration_s=3.0, log_path=tmp_path / "jump.csv",
                           stop=StopConditions(**LENIENT), realtime=False, print_fn=None)
            after = rig.read(0.2)
    finally:
        proc.stop()
    assert res.stop_reason == "encoder_jump", res.stop_detail
    assert "encoder 1" in res.stop_detail
    assert 250 < res.ticks_logged < 3000  # stopped ~0.3 s into the run
    assert res.columns["stop"][-1] == 1
    assert np.all(res.columns["p_cmd"][-1] == rig.safe_pressure)
    assert (tmp_path / "jump.csv").exists() and (tmp_path / "jump.json").exists()
    assert not after.status & Status.ARMED and np.all(after.p_applied == rig.safe_pressure)


@pytest.mark.parametrize("fail, reason", [("nan", "policy_nonfinite"), ("raise", "policy_exception"),
                                          ("sigint", "interrupt")])
def test_policy_failures_stop_safely(rig_server, fail, reason):
    handler = signal.getsignal(signal.SIGINT)
    with UdpRig(rig_server.url) as rig:
        res = run_loop(rig, PPolicy(fail_at=50, fail=fail), duration_s=2.0,
                       stop=StopConditions(**LENIENT), realtime=False, print_fn=None)
        after = rig.read(0.2)
    assert res.stop_reason == reason, res.stop_detail
    assert res.ticks_executed <= 50  # the 50th update failed (ticks missed under load add rows)
    assert res.columns["stop"][-1] == 1
    if fail == "raise":
        assert "ZeroDivisionError" in res.error and "controller blew up" in res.stop_detail
    assert not after.status & Status.ARMED and np.all(after.p_applied == rig.safe_pressure)
    assert signal.getsignal(signal.SIGINT) is handler


def test_elongation_out_of_range_stops(rig_server):
    with UdpRig(rig_server.url) as rig:
        res = run_loop(rig, HoldPolicy(6e4), duration_s=2.0, realtime=False, print_fn=None,
                       stop=StopConditions(q_range=(-0.01, 0.02), **LENIENT))
    assert res.stop_reason == "elongation_range", res.stop_detail
    assert res.columns["q"][-1].max() > 0.02


class SilentRig(AbstractRig):
    """In-process rig whose measurements stop arriving after ``fresh_ticks`` reads."""

    def __init__(self, fresh_ticks):
        self.n, self.fresh_ticks, self.writes, self.armed = 0, fresh_ticks, [], False

    def arm(self):
        self.armed = True

    def disarm(self):
        self.armed = False

    def read(self, timeout=None):
        self.n += 1
        fresh = self.n <= self.fresh_ticks
        seq = min(self.n, self.fresh_ticks)
        return Sample(t=seq * 1e-3, seq=seq, counts=np.array([100, 100, 100]),
                      pressure=np.full(3, 5e3), status=Status.ARMED, fresh=fresh)

    def write(self, sp):
        sp = np.clip(np.asarray(sp, float), self.p_min, self.p_max)
        self.writes.append(sp)
        return sp

    def close(self):
        pass


def test_missing_rig_samples_are_flagged_then_stop_the_loop():
    rig = SilentRig(fresh_ticks=100)
    res = run_loop(rig, HoldPolicy(2e4), duration_s=1.0, realtime=False, print_fn=None,
                   stop=StopConditions(max_consecutive_stale=20))
    assert res.stop_reason == "packet_loss"
    fresh = res.columns["fresh"][res.columns["missed"] == 0]  # missed ticks read nothing
    assert fresh[:99].all() and not fresh[99:].any()  # the initial read used sample 1
    assert res.stale_ticks == 21 and not rig.armed
    assert np.all(rig.writes[-1] == rig.safe_pressure)


def test_bench_functions_report_figures():
    rt = bench_round_trip(n=200, n_commands=50)
    # over loopback most PINGs and COMMANDs are answered (figures are medians of those)
    assert rt["n"] == 200 and 0 <= rt["lost"] < 100 and math.isfinite(rt["p50_us"])
    assert rt["cmd_n"] == 50 and 0 <= rt["cmd_lost"] < 25 and math.isfinite(rt["cmd_p50_us"])
    f = bench_loop(duration_s=0.3, realtime=False)
    assert f["loop_ticks"] == 300 and f["loop_stop_reason"] == "completed"
    assert "loop_jitter_p99_us" in f and "loop_packets_lost" in f


def test_serve_prints_port_and_exits_cleanly_on_sigterm():
    code = "from softarm.rig.server import serve, LoopbackPlant; serve(LoopbackPlant(), port=0)"
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "serving udp://127.0.0.1:" in line
        url = line.split()[3]
        with UdpRig(url) as rig:
            assert rig.ping(0.5) is not None
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert "terminated (SIGTERM)" in out


def test_sigterm_inside_the_plants_tick_still_stops_the_server():
    """The signal handler raises in the main thread wherever it is; arriving inside the tick's
    plant call (whose `except Exception` turns plant errors into a vented FAULT) it was
    swallowed and the server ran on -- seen as a flaky 10 s timeout of the test above under
    load. Here the plant itself sends the SIGTERM from inside `read`, every time."""
    code = (
        "import os, signal\n"
        "from softarm.rig.server import serve, LoopbackPlant\n"
        "class P(LoopbackPlant):\n"
        "    n = 0\n"
        "    def read(self):\n"
        "        P.n += 1\n"
        "        if P.n == 200:\n"
        "            os.kill(os.getpid(), signal.SIGTERM)\n"
        "        return super().read()\n"
        "serve(P(), port=0)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "terminated (SIGTERM)" in out and "FAULT" not in out


class _Overdrive:
    """A policy that asks for more than the rig's range on every 10th tick."""

    def reset(self):
        self.k = 0

    def update(self, t, sample):
        self.k += 1
        return np.array([1e6, 2e4, 2e4]) if self.k % 10 == 0 else np.full(3, 2e4)


def test_clamped_writes_are_reported_not_silent(rig_server, capsys):
    with UdpRig(rig_server.url) as rig:
        sent = rig.write(np.array([1e6, -5.0, 2e4]))          # above and below the range
        assert sent.tolist() == [rig.p_max, rig.p_min, 2e4]
        assert rig.clamped_writes == 1 and rig.counters()["clamped"] == 1
        rig.write(np.full(3, 2e4))                              # inside: not counted
        assert rig.counters()["clamped"] == 1
        res = run_loop(rig, _Overdrive(), duration_s=0.2, stop=StopConditions(**LENIENT),
                       realtime=False)
    executed = res.columns["missed"] == 0
    asked = int(np.count_nonzero(res.columns["p_cmd"][executed][:, 0] == rig.p_max))
    assert res.rig_counters["clamped"] == asked > 0              # the run's own count
    assert f"loop: {asked} command(s) clamped" in capsys.readouterr().out
