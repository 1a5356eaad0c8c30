"""The simulated rig over a real loopback UDP link: SimPlant (rig side) + TrackingPolicy (host).

Exactness is checked without a network (lock-step against ``simulate``, bit for bit); over UDP
the assertions are on completeness, logic and tracking error against the offline simulation,
never on timing figures (shared 2-core machine).
"""

from __future__ import annotations

import functools
import json
import math
import re
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

# several runs here are shorter than the 3 s transient on purpose: their statistics are NaN
pytestmark = pytest.mark.filterwarnings("ignore:.*no samples after the:RuntimeWarning")

from softarm import Arm
from softarm.control import PythonController, make_controller
from softarm.io.logs import ExperimentLog
from softarm.model.payloads import Payload
from softarm.twin.plant import Limits, RigModel
from softarm.model.references import Circle
from softarm.results import MissingSignalError
from softarm.rig import RigServer, StopConditions, UdpRig, run_loop, spawn_server
from softarm.rig.base import SAFE_PRESSURE_PA, Sample, Status
from softarm.rig.experiment import result_from_loop, run_experiment
from softarm.rig.policy import TrackingPolicy
from softarm.rig.sim_plant import PlantFault, SimPlant
from softarm.twin.simulation import simulate

DT = 1e-3


class PyPD(PythonController):
    """A plain-Python controller, to exercise the policy's (and simulate's) Python path."""

    name = "PyPD"

    def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref):
        return 538.0 * q_ref + 3e3 * (q_ref - q) + 80.0 * (qd_ref - qd) + 1.5


def test_policy_logs_an_unnamed_python_controller_state_as_simulate_does():
    """A plain-Python controller need not name its state: on the rig path too its columns
    are state_1..n (they crashed the policy's log row before), the same values as simulate's."""
    from test_simulation import PythonAP   # the AP law called from Python, state unnamed

    model, rig, duration, seed = Arm.paper(), "paper-rig", 0.2, 3
    plant = SimPlant(rig, Payload.none(), seed=seed)
    policy = TrackingPolicy(PythonAP(model), Circle(omega=1.0), rig, duration=duration).prepare()
    names = tuple(f"state_{j}" for j in range(1, 7))
    assert policy.log_columns[-6:] == names
    sim = simulate(PythonAP(model), rig, Circle(omega=1.0), duration=duration, seed=seed)
    assert sim.ctrl_state_names == names
    plant.reset()
    policy.reset()
    for k in range(sim.t.size):
        counts, pressure = plant.read()
        u = policy.update(k * DT, Sample(t=k * DT, seq=k, counts=counts, pressure=pressure))
        assert np.array_equal(policy.log_values()[-6:], sim.ctrl_state[k]), k
        plant.advance(DT, u)


def test_a_controller_naming_the_wrong_number_of_state_entries_is_refused():
    from softarm.control.base import state_columns

    class Odd(PythonController):
        state_names = ("a", "b")

        def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref):
            return np.zeros(3)

    with pytest.raises(ValueError, match="state_names has 2 names but its state has 6"):
        state_columns(Odd(Arm.paper()), 6)


@pytest.mark.parametrize("controller, payload, omega, rig", [
    ("ap", Payload.loose(0.2), 3.0, "paper-rig-idealised"), ("ap", Payload.loose(0.5), 3.0, "paper-rig"),
    ("pdfl", Payload.none(), 1.0, "paper-rig"), ("python", Payload.rigid(0.5), 1.0, "paper-rig")])
def test_lockstep_plant_and_policy_reproduce_simulate_bit_for_bit(controller, payload, omega, rig):
    """Read -> policy -> advance one period, in process: the same numbers as simulate(), on
    the idealised rig (where AP saturates at start) and on the twin (valve errors,
    repeatability stream, friction)."""
    make = (lambda: PyPD(Arm.paper())) if controller == "python" else (lambda: make_controller(controller))
    duration, seed = 1.5, 3
    plant = SimPlant(rig, payload, seed=seed)
    policy = TrackingPolicy(make(), Circle(omega=omega), rig, duration=duration).prepare()
    sim = simulate(make(), rig, Circle(omega=omega), payload=payload, duration=duration,
                   seed=seed)
    plant.reset()
    policy.reset()
    n = sim.t.size
    got = {k: np.zeros((n, 3)) for k in ("tau", "q_meas", "qd_meas", "p_meas", "p_cmd", "counts")}
    sat = np.zeros(n, dtype=int)
    for k in range(n):
        counts, pressure = plant.read()
        u = policy.update(k * DT, Sample(t=k * DT, seq=k, counts=counts, pressure=pressure))
        for name, v in (("tau", policy.tau), ("q_meas", policy.q_meas),
                        ("qd_meas", policy.qd_meas), ("p_meas", pressure), ("p_cmd", u),
                        ("counts", counts)):
            got[name][k] = v
        sat[k] = policy.n_saturated
        plant.advance(DT, u)
    for name, v in got.items():
        ref = getattr(sim, name)
        assert np.array_equal(v, ref), f"{name}: max difference {np.max(np.abs(v - ref))}"
    assert np.array_equal(sat, sim.saturated)
    if rig == "paper-rig-idealised":
        assert sat.sum() > 0  # the comparison covered saturation too


def test_sim_plant_sub_steps_several_periods_and_carries_remainders():
    a, b, c = SimPlant(), SimPlant(), SimPlant()
    sp = np.array([3e4, 6e4, 9e4])
    a.advance(3e-3, sp)
    for _ in range(3):
        b.advance(1e-3, sp)
    c.advance(1.5e-3, sp)
    c.advance(1.5e-3, sp)
    assert a.t == b.t == c.t == pytest.approx(3e-3)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.x, c.x)
    counts, pressure = a.read()
    assert counts.dtype == np.int64 and counts.shape == (3,) and np.all(np.isfinite(pressure))


def test_sim_plant_divergence_is_a_latched_fault_until_reset():
    # the paper rig's strain limit is beyond what 0.5 MPa reaches (~0.13 m): tighten it
    rig = RigModel.preset("paper-rig").replace(limits=Limits(elongation_max=0.08))
    plant = SimPlant(rig)
    with pytest.raises(PlantFault, match="elongation"):
        for _ in range(5000):
            plant.advance(DT, np.array([5e5, 5e3, 5e3]))
    assert plant.fault and "diverged" in plant.fault
    assert np.all(np.isfinite(plant.x)) and plant.x[0] <= plant.rig.limits.elongation_max
    with pytest.raises(PlantFault):  # stays faulted: a host that clears the latch is refused
        plant.advance(DT, np.full(3, 5e3))
    plant.reset()
    assert plant.fault is None and plant.t == 0.0
    plant.advance(DT, np.full(3, 5e3))

    # through the server: FAULT latched, vented, the reason in its statistics
    with RigServer(SimPlant(rig), rate_hz=1000).start() as server:
        with UdpRig(server.url, watchdog_s=0.5) as rig:
            rig.arm()
            s = rig.read(0.1)
            end = time.monotonic() + 5.0
            while time.monotonic() < end and not s.status & Status.FAULT:
                rig.write([5e5, 5e3, 5e3])
                s = rig.read(0.01)
            assert s.status & Status.FAULT and not s.status & Status.ARMED
            assert np.all(s.p_applied == rig.safe_pressure)
        assert "diverged" in server.stats()["last_fault"]


@pytest.fixture(scope="module")
def sim_server():
    # SCHED_FIFO when permitted (as `softarm rig serve` asks for): keeps the comparison with
    # the offline simulation about the chain, not about what else runs on the machine
    proc = spawn_server(functools.partial(SimPlant, "paper-rig"), rate_hz=1000, realtime=True)
    yield proc
    proc.stop()


def test_ap_run_over_udp_logs_every_tick_and_tracks_like_the_offline_simulation(sim_server):
    duration = 5.0
    res = run_experiment(sim_server.url, make_controller("ap"), Circle(omega=1.0), "F", duration,
                         None, realtime=True, print_fn=None,
                         stop=StopConditions(max_consecutive_stale=500, max_stale_fraction=0.9))
    assert res.stop_reason == "completed", res.stop_detail
    cols = res.loop.columns
    assert res.loop.ticks_logged == res.loop.ticks_planned == 5000 == res.t.size
    assert np.array_equal(cols["tick"], np.arange(5000))
    assert res.loop.ticks_executed + res.loop.missed_ticks == 5000
    assert np.all(np.isfinite(res.q_meas)) and np.all(np.isfinite(res.tau))
    assert res.log is not None and {"q_ref_1", "tau_3", "Khat_1", "saturated"} <= set(res.log.data)
    # the rig cannot know the truth: those signals are absent, and asking names them
    assert "tip_true" not in res and "q" not in res and "tip_true_1" not in res.to_pandas()
    with pytest.raises(MissingSignalError, match="no signal 'tip_true'.*no truth"):
        res.tip_true

    sim = simulate(make_controller("ap"), "paper-rig", Circle(omega=1.0), duration=duration)
    m, ms = res.metrics(), sim.metrics()
    assert m["samples"] == ms["samples"] == 2000  # 3-5 s: after ramp + settling
    # Same plant, controller and reference; what differs is timing: a command that misses the
    # rig's next tick (or a host tick missed under load) acts one 1 ms tick late, against a
    # 5 ms dead time + 30 ms regulator lag. Measured: 1.83 vs 1.78 mm without SCHED_FIFO on a
    # loaded machine, 1.272 vs 1.272 mm with it; allow 20 % or 0.3 mm, whichever is larger.
    # A starved host (no SCHED_FIFO and CPU hogs: a quarter of the ticks missed, 2.6 mm
    # measured) is a different experiment; then only a loose bound is checked, with a warning.
    lost = (res.loop.missed_ticks + res.loop.stale_ticks) / res.loop.ticks_planned
    scale = 1.0
    if lost > 0.05:
        scale = 3.0
        warnings.warn(f"host loop starved ({100 * lost:.0f} % of ticks missed or stale): "
                      f"tracking compared with a 3x tolerance\n{res.loop.summary()}")
    for key in ("mean_task_mm", "mean_actuator_mm"):
        tol = scale * max(0.2 * ms[key], 0.3)
        assert abs(m[key] - ms[key]) <= tol, (f"{key}: UDP {m[key]:.3f} mm vs offline "
                                              f"{ms[key]:.3f} mm\n{res.loop.summary()}")
    assert m["mean_task_mm"] < 5.0


class Stall:
    """Wrap a policy; at tick ``at`` the controller hangs for ``pause_s`` (a stuck host)."""

    def __init__(self, policy, at, pause_s):
        self.policy, self.at, self.pause_s = policy, at, pause_s
        self.log_columns = policy.log_columns

    def reset(self):
        self.n = 0
        self.policy.reset()

    def update(self, t, s):
        self.n += 1
        if self.n == self.at:
            time.sleep(self.pause_s)
        return self.policy.update(t, s)

    def log_values(self):
        return self.policy.log_values()


def test_watchdog_vents_when_the_controller_stalls_mid_run():
    ctrl = make_controller("ap")
    policy = TrackingPolicy(ctrl, Circle(), "paper-rig", duration=3.0).prepare()
    with RigServer(SimPlant("paper-rig"), rate_hz=1000, watchdog_s=0.05).start() as server:
        with UdpRig(server.url, watchdog_s=0.05) as rig:
            loop = run_loop(rig, Stall(policy, at=800, pause_s=0.3), rate_hz=1000, duration_s=3.0,
                            q_from_counts=policy.elongations, realtime=False, print_fn=None,
                            stop=StopConditions(max_consecutive_stale=500, max_stale_fraction=0.9))
            after = rig.read(0.2)
        trips = server.stats()["watchdog_trips"]
    assert loop.stop_reason == "rig_fault", loop.stop_detail
    assert "WATCHDOG_TRIPPED" in loop.stop_detail
    assert trips == 1
    cols = loop.columns
    # the sample that stopped the loop shows the rig venting on its own
    assert cols["status"][-1] & Status.WATCHDOG_TRIPPED
    assert cols["p_applied_1"][-1] == cols["p_applied_2"][-1] == SAFE_PRESSURE_PA
    assert cols["stop"][-1] == 1 and 800 < loop.ticks_logged < 3000
    assert not after.status & Status.ARMED and np.all(after.p_applied == rig.safe_pressure)
    res = result_from_loop(loop, policy, label="stall")
    assert not res.stable and "rig_fault" in res.message and res.t.size == loop.ticks_logged



def test_injected_encoder_jump_stops_safely_and_flushes_the_partial_log(tmp_path):
    plant = SimPlant("paper-rig")
    plant.inject_encoder_jump(1, 5000, at_time_s=1.0)
    with RigServer(plant, rate_hz=1000).start() as server:
        res = run_experiment(server.url, make_controller("ap"), Circle(), "F", 3.0, tmp_path,
                             realtime=False, print_fn=None,
                             stop=StopConditions(max_consecutive_stale=500, max_stale_fraction=0.9))
    assert res.stop_reason == "encoder_jump", res.stop_detail
    # the injected 5000 counts (plus a few of real motion), on the injected encoder
    jump = re.search(r"encoder (\d) changed by (\d+) counts", res.stop_detail)
    assert jump and jump[1] == "2" and 4900 < int(jump[2]) < 5100, res.stop_detail
    n = res.loop.ticks_logged
    assert 0 < n < 2500  # ~1 s of plant time after the HELLO: well before the end
    cols = res.loop.columns
    assert cols["stop"][-1] == 1 and np.all(cols["p_cmd"][-1] == SAFE_PRESSURE_PA)
    back = ExperimentLog.read(tmp_path / "runs" / f"{res.label}.csv")
    assert len(back) == n and back.meta["extra"]["stop_reason"] == "encoder_jump"
    metrics = json.loads((tmp_path / "runs" / f"{res.label}-metrics.json").read_text())
    assert metrics["stop_reason"] == "encoder_jump" and metrics["stable"] is False
    assert json.loads((tmp_path / "timing.json").read_text())["stop_reason"] == "encoder_jump"


def test_cli_serve_in_a_subprocess_and_run_end_to_end(tmp_path):
    from click.testing import CliRunner

    from softarm.cli.rig import run

    proc = subprocess.Popen(
        [sys.executable, "-m", "softarm.cli.rig", "rig", "serve", "--sim", "--port", "0",
         "--payload", "0.2", "--loose", "--no-realtime"],
        stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "serving udp://127.0.0.1:" in line, line
        url = line.split()[3]
        assert "payload L2 (0.2 kg, loose)" in proc.stdout.readline()
        out = tmp_path / "out"
        r = CliRunner().invoke(run, ["--rig", url, "--controller", "ap", "--omega", "1",
                                     "--payload", "0.2", "--loose", "--duration", "3",
                                     "--out", str(out), "--no-realtime"])
        proc.send_signal(signal.SIGTERM)
        tail, _ = proc.communicate(timeout=60)   # a safety net under load, not a speed claim
    finally:
        if proc.poll() is None:
            proc.kill()
    assert r.exit_code == 0, r.output + repr(r.exception)
    assert "stop reason: COMPLETED" in r.output and "deadlines met" in r.output
    for name in ("runs/AP-L2-1.csv", "runs/AP-L2-1.json", "runs/AP-L2-1-metrics.json",
                 "runs/AP-L2-1-timing.json", "timing.json", "fig-L2-1.png", "report.html"):
        assert (out / name).is_file(), name
    timing = json.loads((out / "timing.json").read_text())
    assert {"p50", "p99", "max"} <= set(timing["jitter_us"]) and "lost" in timing["packets"]
    log = ExperimentLog.read(out / "runs" / "AP-L2-1.csv")
    # timing.json's headline figure agrees with the per-tick log it summarises
    d = log.data
    met = (d["missed"] == 0) & (d["overrun"] == 0) & d["compute_us"].notna()
    assert timing["ticks_logged"] == 3000
    assert timing["deadlines_met_pct"] == pytest.approx(100.0 * met.sum() / 3000, abs=1e-9)
    assert log.meta["complete"] is True
    assert len(log) == 3000 and log.meta["extra"]["payload"]["mass"] == 0.2
    assert proc.returncode == 0 and "terminated (SIGTERM)" in tail


def test_cli_run_reports_an_unreachable_rig_clearly():
    from click.testing import CliRunner

    from softarm.cli.rig import rig, run

    r = CliRunner().invoke(run, ["--rig", "udp://127.0.0.1:9", "--duration", "1"])
    assert r.exit_code != 0 and "no ACK from rig" in r.output
    r = CliRunner().invoke(run, ["--rig", "http://x", "--duration", "1"])
    assert r.exit_code != 0 and "udp://" in r.output
    r = CliRunner().invoke(rig, ["serve"])
    assert r.exit_code != 0 and "--sim" in r.output


def test_bench_rig_quick_reports_its_figures():
    from softarm.rig.experiment import BENCH_UNITS, bench_rig

    import warnings

    with warnings.catch_warnings():
        # `softarm bench --quick` printed NaN errors and "no samples after the transient"
        warnings.simplefilter("error", RuntimeWarning)
        f = bench_rig(quick=True, realtime=False)
    assert set(BENCH_UNITS) <= set(f) and f["rig_stop_reason"] == "completed"
    assert f["rig_step_rtt_p50_us"] > 0 and math.isfinite(f["rig_jitter_p99_us"])
    assert all(math.isfinite(v) for v in f.values() if isinstance(v, float)), f
