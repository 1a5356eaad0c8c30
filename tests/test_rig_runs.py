"""The rig loop's log and stop path under faults: streamed log, SIGKILL, repeated Ctrl-C, the
encoder geometry of the rig description, and the `run` / `rig serve` option checks.

Processes are real (`python -m softarm.cli.rig run` against a rig server in its own
process, over loopback UDP); every wait is bounded."""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from click.testing import CliRunner

from softarm.io.logs import ExperimentLog, LogFormatError
from softarm.twin.plant import RigModel
from softarm.rig import HoldPolicy, StopConditions, run_loop, spawn_server
from softarm.rig.base import AbstractRig, Sample, Status
from softarm.rig.loop import ElongationFromCounts
from softarm.rig.sim_plant import SimPlant
from softarm.twin.sensing import Encoder, encoder_elongations


class CountingRig(AbstractRig):
    """In-process rig whose counts ramp by one per read (fresh every tick)."""

    def __init__(self, on_read=None):
        self.n, self.on_read, self.armed = 0, on_read, False

    def arm(self):
        self.armed = True

    def disarm(self):
        self.armed = False

    def read(self, timeout=None):
        self.n += 1
        if self.on_read is not None:
            self.on_read(self.n)
        c = np.array([1000 + self.n, 1500, 2000 - self.n])
        return Sample(t=self.n * 1e-3, seq=self.n, counts=c, pressure=np.full(3, 5e3),
                      status=Status.ARMED, fresh=True)

    def write(self, sp):
        return np.clip(np.asarray(sp, float), self.p_min, self.p_max)

    def close(self):
        pass


def test_loop_elongations_use_the_rig_descriptions_encoder():
    # another encoder (1000 ppr, 4 mm rotor, strings at 40 mm): the loop's q columns must be
    # the sensing kernel's numbers with that geometry, not the default LPD3806 / 5 mm / 35 mm
    base = RigModel.preset("paper-rig")
    rm = base.replace(encoder=Encoder(pulses_per_rev=1000, rotor_radius=4e-3, string_radius=40e-3))
    res = run_loop(CountingRig(), HoldPolicy(2e4), duration_s=0.05, rig_model=rm, realtime=False,
                   print_fn=None)
    assert res.stop_reason == "completed", res.stop_detail
    counts = res.columns["counts"]
    want = np.empty((len(counts), 3))
    for k, c in enumerate(counts):
        encoder_elongations(rm.arm.vector, rm.encoder.vector, c.astype(np.int64), want[k])
    np.testing.assert_array_equal(res.columns["q"], want)
    # and it differs from the default geometry (the old hard-coded copy) by far more than rounding
    default = ElongationFromCounts("paper-rig")(counts[0])
    assert np.max(np.abs(default - want[0])) > 1e-3


def test_log_is_on_disk_while_the_loop_runs(tmp_path):
    seen = {}

    def peek(n):  # 0.4 s after the first read, what is in the file already?
        now = time.monotonic()
        seen.setdefault("t0", now)
        if "rows" not in seen and now - seen["t0"] >= 0.4:
            text = (tmp_path / "live.csv").read_text()
            seen["rows"] = text.count("\n") - 1
            seen["sidecar"] = json.loads((tmp_path / "live.json").read_text())

    res = run_loop(CountingRig(peek), HoldPolicy(2e4), duration_s=1.0, log_path=tmp_path / "live",
                   realtime=False, print_fn=None,
                   stop=StopConditions(max_consecutive_stale=10**6, max_stale_fraction=1.0))
    assert res.stop_reason == "completed"
    # flushed at least every 100 ms: 0.4 s in, the file holds the rows up to ~0.2 s at least
    # (0.4 s, less one flush period and the writer's 100 ms backlog), not just a first flush
    assert seen["rows"] >= 150 and seen["sidecar"]["complete"] is False
    back = ExperimentLog.read(tmp_path / "live.csv")
    assert back.meta["complete"] is True and len(back) == 1000
    assert np.array_equal(back.data["tick"].to_numpy(), np.arange(1000))
    np.testing.assert_array_equal(back.q, res.columns["q"])  # same numbers as in memory


def test_streamed_log_is_not_held_in_memory(tmp_path, monkeypatch):
    import softarm.rig.loop as L

    monkeypatch.setattr(L, "_RING_S", 0.0)
    monkeypatch.setattr(L, "_RING_MIN_ROWS", 64)  # a 64-row ring for a 700-row run
    rig = CountingRig()
    res = run_loop(rig, HoldPolicy(2e4), duration_s=0.7, log_path=tmp_path / "ring",
                   realtime=False, print_fn=None,
                   stop=StopConditions(max_consecutive_stale=10**6, max_stale_fraction=1.0))
    assert res.stop_reason == "completed" and res.ticks_logged == 700
    back = ExperimentLog.read(tmp_path / "ring.csv")
    assert np.array_equal(back.data["tick"].to_numpy(), np.arange(700))
    # every executed row holds what was read at its tick, across the ring's wrap-arounds
    d = back.data[back.data["missed"] == 0]
    assert np.array_equal(d["counts_3"].to_numpy() + d["counts_1"].to_numpy(), np.full(len(d), 3000))
    assert np.array_equal(res.columns["counts"], back.group("counts"))
    assert res.log is not None and len(res.log) == 700


# --- real processes -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_server():
    proc = spawn_server(functools.partial(SimPlant, "paper-rig"), rate_hz=1000)
    yield proc
    proc.stop()


def start_run(url, out, label):
    # a 1 s watchdog: a loaded test machine may stall the host for more than the default 50 ms
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    return subprocess.Popen(
        [sys.executable, "-m", "softarm.cli.rig", "run", "--rig", url, "--duration", "30",
         "--out", str(out), "--label", label, "--watchdog", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def wait_for_rows(proc, csv, rows=60, timeout=60.0):
    # complete lines, not bytes: a row's width depends on its values (a 30 kB wait once
    # gave 48 rows, under the 50 the SIGKILL test needs)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if csv.exists() and csv.read_bytes().count(b"\n") > rows + 1:    # + the header
            return
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"run ended before the test signalled it:\n{out}\n{err}")
        time.sleep(0.02)
    proc.kill()
    pytest.fail("the run wrote no rows in time")


def test_sigkill_leaves_a_log_valid_up_to_the_last_flush(sim_server, tmp_path):
    proc = start_run(sim_server.url, tmp_path, "killed")
    csv = tmp_path / "runs" / "killed.csv"
    try:
        wait_for_rows(proc, csv)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        # the killed host never said STOP: the shared server keeps its session until the
        # takeover timeout (1 s) of silence, and would refuse the next test's host as "busy"
        time.sleep(1.5)
    with pytest.raises(LogFormatError, match="incomplete"):
        ExperimentLog.read(csv)
    log = ExperimentLog.read(csv, allow_incomplete=True)
    assert log.meta["complete"] is False
    n = len(log)
    assert n >= 50
    assert np.array_equal(log.data["tick"].to_numpy(), np.arange(n))  # contiguous, nothing torn
    assert np.all(np.isfinite(log.q)) and not (tmp_path / "timing.json").exists()


@pytest.mark.parametrize("gap_s", [0.005, 0.1])
def test_repeated_ctrl_c_does_not_cut_the_safe_stop(sim_server, tmp_path, gap_s):
    proc = start_run(sim_server.url, tmp_path, "int")
    csv = tmp_path / "runs" / "int.csv"
    try:
        wait_for_rows(proc, csv)
        proc.send_signal(signal.SIGINT)
        time.sleep(gap_s)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out + err  # a stopped run exits 1
    assert "Traceback" not in err, err
    assert "realtime: not requested" in out  # SCHED_FIFO / mlockall are opt-in
    timing = json.loads((tmp_path / "timing.json").read_text())
    assert timing["stop_reason"] == "interrupt"
    log = ExperimentLog.read(csv)  # complete: no allow_incomplete needed
    assert log.meta["complete"] is True and log.meta["extra"]["stop_reason"] == "interrupt"
    assert len(log) == timing["ticks_logged"] and log.data["stop"].iloc[-1] == 1
    assert log.data["stop"].iloc[:-1].sum() == 0
    if gap_s < 0.05:  # still inside the safe stop (until timing.json is written): ignored
        assert "signal ignored" in err, err


# --- option checks ------------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["0", "nan", "-0.05", "1e9", "inf", "0.0005"])
def test_watchdog_option_is_checked_and_named(value):
    from softarm.cli.rig import rig, run

    r = CliRunner().invoke(run, ["--rig", "udp://127.0.0.1:9", "--duration", "1", "--watchdog", value])
    assert r.exit_code == 2 and "--watchdog" in r.output and "Traceback" not in r.output, r.output
    r = CliRunner().invoke(rig, ["serve", "--sim", "--port", "0", "--watchdog", value])
    assert r.exit_code == 2 and "--watchdog" in r.output, r.output


def test_realtime_is_opt_in_for_run_and_serve():
    from softarm.cli.rig import rig, run

    for cmd, args in ((run, ["--help"]), (rig, ["serve", "--help"])):
        text = CliRunner().invoke(cmd, args).output
        assert "--realtime / --no-realtime" in text and "[default: no-realtime]" in text
