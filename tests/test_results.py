"""The one time-response type (`softarm.results.TimeResponse`): named signals with units, the
signal registry, absent signals (a rig run has no truth), tables, archives, figures, and that
every former result class is now this type."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from matplotlib.figure import Figure

from softarm.control import make_controller
from softarm.experiments.metrics import error_series
from softarm.twin.multisection_sim import MultiSectionRun
from softarm.experiments.multisection_study import MSResult, MSScenario
from softarm.model.references import Circle
from softarm.results import SIGNALS, MissingSignalError, Signal, TimeResponse, stop_time
from softarm.rig.experiment import RigTrackingResult, result_from_loop
from softarm.rig.loop import LoopResult
from softarm.rig.policy import TrackingPolicy
from softarm.rig.realtime import RealtimeStatus
from softarm.twin.simulation import (STATUS, TRACKING_SIGNALS, OpenLoopResult, TrackingResult,
                                     simulate, simulate_open_loop)

DURATION = 4.0    # s: one second of statistics after the 2 s ramp + 1 s settling


@pytest.fixture(scope="module")
def sim():
    return simulate(make_controller("ap"), "paper-rig", Circle(omega=1.0), duration=DURATION)


def _loop_of(sim, stop_reason="completed", stop_detail="") -> LoopResult:
    """A rig loop's result whose columns are what the simulated run measured (as the loop logs
    them: groups q, counts, p_meas, p_cmd (N, 3); the policy's columns one by one)."""
    cols = {"t": sim.t, "q": sim.q_meas, "counts": sim.counts, "p_meas": sim.p_meas,
            "p_cmd": sim.p_cmd, "saturated": sim.saturated.astype(float)}
    for stem, arr in (("q_ref", sim.q_ref), ("qd_ref", sim.qd_ref), ("qd", sim.qd_meas),
                      ("tau", sim.tau), ("p_applied", sim.p_set)):
        for i in range(3):
            cols[f"{stem}_{i + 1}"] = arr[:, i]
    for j, name in enumerate(sim.ctrl_state_names):
        cols[name] = sim.ctrl_state[:, j]
    stats = {"p50": 1.0, "p99": 2.0, "max": 3.0, "n": sim.t.size}
    n = sim.t.size
    return LoopResult(stop_reason, stop_detail, 1000.0, n, n, n, 0, 0, 0, 0, 1.0, stats, stats,
                      stats, stats, stats, stats, {}, RealtimeStatus(), cols)


@pytest.fixture(scope="module")
def rig(sim):
    policy = TrackingPolicy(make_controller("ap"), Circle(omega=1.0), "paper-rig",
                            duration=DURATION)
    return result_from_loop(_loop_of(sim), policy, label="AP-F-1")


# --------------------------------------------------------------------------- the registry
def test_the_registry_gives_every_signal_a_unit_and_a_description():
    for name, s in SIGNALS.items():
        assert s.name == name and isinstance(s.unit, str) and s.description, name
    units = {n: s.unit for n, s in SIGNALS.items()}
    assert units["t"] == "s"
    assert {n for n in ("q", "q_meas", "q_ref", "p_ref", "tip_meas", "tip_true",
                        "payload_pos")} == {n for n, u in units.items() if u == "m"}
    assert {n for n, u in units.items() if u == "Pa"} == {"p", "p_meas", "p_cmd", "p_set"}
    assert {n for n, u in units.items() if u == "N"} == {"h", "tau"}
    assert {n for n, u in units.items() if u == "m/s"} == {"qd", "qd_meas", "qd_ref"}
    # only the plant's state is truth: what a rig run cannot have
    assert {n for n, s in SIGNALS.items() if s.truth} == {"q", "qd", "h", "p", "payload_pos",
                                                         "tip_true"}


def test_a_simulated_run_names_and_describes_its_signals(sim):
    assert sim.signal_names == TRACKING_SIGNALS
    assert sim.units == {"t": "s", **{n: SIGNALS[n].unit for n in TRACKING_SIGNALS}}
    assert sim.unit("p_cmd") == "Pa" and sim.info("tau").description == SIGNALS["tau"].description
    assert sim.columns("q") == ["q_1", "q_2", "q_3"] and sim.columns("saturated") == ["saturated"]
    names = sim.ctrl_state_names
    assert names == ("Khat_1", "Khat_2", "Khat_3", "Dhat_1", "Dhat_2", "Dhat_3")
    assert sim.components("ctrl_state") == names and sim.columns("ctrl_state") == list(names)
    # one array, three ways to reach it
    assert sim.q_meas is sim["q_meas"] is sim.signals["q_meas"]
    assert sim["t"] is sim.t and "t" in sim and len(sim) == sim.t.size == 4000
    assert "p_cmd (4000, 3) [Pa]" in sim.describe()


# --------------------------------------------------------------------------- absent signals
def test_a_missing_signal_names_itself_and_lists_the_ones_there_are():
    r = TimeResponse(np.arange(3) * 1e-3, {"q_meas": np.zeros((3, 3))}, meta={"label": "x"})
    assert "q" not in r and "q_meas" in r and r.get("q") is None
    with pytest.raises(KeyError) as exc:
        r["q"]
    msg = str(exc.value)
    assert isinstance(exc.value, MissingSignalError) and exc.value.signal == "q"
    assert "run 'x' has no signal 'q'" in msg and "(true actuator elongations (plant state) [m])" in msg
    assert msg.endswith("its signals: t, q_meas")
    # attribute access: the same error, an AttributeError too (getattr's default works)
    with pytest.raises(AttributeError, match="no signal 'tip_true'.*no truth"):
        r.tip_true
    assert getattr(r, "tip_true", None) is None and not hasattr(r, "payload_pos")
    # a name that is no signal at all is a plain AttributeError
    with pytest.raises(AttributeError) as exc:
        r.not_a_thing
    assert not isinstance(exc.value, MissingSignalError)


def test_bad_signals_are_refused_with_their_name():
    t = np.arange(4) * 1e-3
    with pytest.raises(ValueError, match=r"signal 'q_meas' must have shape \(4,\)"):
        TimeResponse(t, {"q_meas": np.zeros((5, 3))})
    with pytest.raises(ValueError, match="signal 'voltage' is not described"):
        TimeResponse(t, {"voltage": np.zeros(4)})
    with pytest.raises(ValueError, match="'q_meas' has 2 columns but 3 component names"):
        TimeResponse(t, {"q_meas": np.zeros((4, 2))})
    # a signal of its own, described where it is made
    r = TimeResponse(t, {"voltage": np.ones(4)},
                     registry={"voltage": Signal("voltage", "V", "valve drive", ())})
    assert r.unit("voltage") == "V" and r.to_pandas().attrs["units"]["voltage"] == "V"
    # setting a signal checks it the same way
    r.voltage = np.zeros(4)
    assert np.all(r["voltage"] == 0.0)
    with pytest.raises(ValueError, match="'voltage' must have shape"):
        r.voltage = np.zeros(3)


def test_a_rig_run_has_no_truth_and_the_measured_metrics_of_the_same_data(sim, rig):
    assert isinstance(rig, RigTrackingResult) and rig.stable and rig.message == "completed"
    for name in ("q", "qd", "h", "p", "payload_pos", "tip_true"):
        assert name not in rig
        with pytest.raises(MissingSignalError, match=f"no signal '{name}'"):
            rig[name]
    assert rig.signal_names == tuple(n for n in TRACKING_SIGNALS if not SIGNALS[n].truth)
    # the measured signals are the ones the loop logged
    for name in ("q_meas", "qd_meas", "counts", "p_meas", "tau", "p_cmd", "p_set", "q_ref",
                 "qd_ref", "saturated", "ctrl_state"):
        np.testing.assert_array_equal(rig[name], sim[name], err_msg=name)
    assert rig.ctrl_state_names == sim.ctrl_state_names
    np.testing.assert_array_equal(rig.tip_meas, sim.tip_meas)   # FK of q_meas, the model's
    # p_ref is FK(q_ref) on the rig (the host has only q_ref): the path's point to IK accuracy
    np.testing.assert_allclose(rig.p_ref, sim.p_ref, atol=1e-9)
    assert set(error_series(rig)) == {"actuator", "task"}
    assert set(error_series(sim)) == {"actuator", "task", "task_true", "actuator_true"}
    m, ms = rig.metrics(), sim.metrics()
    assert m.keys() == ms.keys() and m["samples"] == ms["samples"] == 1000
    assert m["mean_actuator_mm"] == ms["mean_actuator_mm"]
    assert m["mean_task_mm"] == pytest.approx(ms["mean_task_mm"], abs=1e-6)
    assert m["saturated_ticks"] == ms["saturated_ticks"]
    # what a rig cannot know is reported as not known, not as a number
    assert all(math.isnan(m[k]) for k in m if "_true_" in k)
    assert not math.isnan(ms["mean_task_true_mm"])
    cols = rig.to_pandas().columns
    assert "q_1" not in cols and "tip_true_1" not in cols and "q_meas_1" in cols


def test_the_consumers_of_a_rig_run_handle_its_missing_truth(rig, tmp_path):
    from softarm.io.animate import Scene
    from softarm.io.reports import tracking_figure

    scene = Scene.from_result(rig)
    assert scene.payload_pos is None and scene.source == "recorded"
    np.testing.assert_array_equal(scene.q, rig.q_meas)
    assert isinstance(tracking_figure([rig]), Figure)
    out = rig.save(tmp_path)                               # metrics without a log (no loop log)
    metrics = json.loads(out["metrics"].read_text())
    assert metrics["mean_task_true_mm"] is None and metrics["mean_task_mm"] > 0


@pytest.fixture(scope="module")
def thin(sim):
    """A rig run whose policy wrapper logged only the loop's own groups: no reference."""
    loop = _loop_of(sim)
    for k in list(loop.columns):
        if k not in ("t", "q", "counts", "p_meas", "p_cmd"):
            del loop.columns[k]
    policy = TrackingPolicy(make_controller("ap"), Circle(omega=1.0), "paper-rig",
                            duration=DURATION)
    return result_from_loop(loop, policy, label="AP-F-1")


def test_a_rig_run_without_the_reference_is_plotted_and_reported(sim, rig, thin, tmp_path):
    from softarm.io.reports import boxplot_figure, tracking_figure, write_study
    from softarm.rig.experiment import _write_outputs

    assert "q_ref" not in thin and "p_ref" not in thin and error_series(thin) == {}
    # the tracking figure: the measured traces, no desired one (it had raised on r.q_ref)
    fig = tracking_figure([thin])
    for ax in fig.axes[:4]:
        labels = [ln.get_label() for ln in ax.lines]
        assert "desired" not in labels and len(labels) == 1, labels
    line = fig.axes[0].lines[0]                       # l_1 measured, at the samples drawn
    idx = np.searchsorted(thin.t, line.get_xdata())
    np.testing.assert_array_equal(line.get_ydata(), thin.q_meas[idx, 0] * 1e3)
    # next to a run with the reference, that one's reference is drawn
    fig = tracking_figure([thin, rig])
    assert [ln.get_label() for ln in fig.axes[0].lines][0] == "desired"
    # the boxplot: the thin run's box is empty and marked, the other's is its errors (it had
    # raised on es["actuator"])
    other = rig.replace(meta={**rig.meta, "label": "PDFL-F-1"})
    fig = boxplot_figure([thin, other])
    keep = other.t >= other.metrics()["transient_s"]
    for ax, key in zip(fig.axes, ("actuator", "task")):
        assert [t.get_text() for t in ax.texts] == ["no reference"]
        med = [ln.get_ydata()[0] for ln in ax.lines if ln.get_color() == "C1"]   # medians
        assert len(med) == 2 and math.isnan(med[0])
        assert med[1] == pytest.approx(np.median(error_series(other)[key][keep]) * 1e3,
                                       rel=1e-12)
    # write_study: every output, the thin run's statistics NaN (not a number made up)
    out = write_study([thin], tmp_path / "study", save_runs=True)
    for key in ("fig-F-1", "boxplot", "table.csv", "report.html", "study.json"):
        assert out[key].exists(), key
    import pandas as pd
    row = pd.read_csv(out["table.csv"]).iloc[0]
    assert row["label"] == "AP-F-1" and math.isnan(row["mean_task_mm"])
    # the thin run logged no saturation flag: its table says so, never "None"
    md = out["table.md"].read_text()
    assert "n/a (not logged)" in md and "None" not in md
    page = out["report.html"].read_text()
    assert "n/a (not logged)" in page and ">None<" not in page   # (the stats are nan: no reference)
    # the rig experiment's report path: the report, not its fallback
    said = []
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        written = _write_outputs(thin, tmp_path / "rig", {}, said.append)
    assert said == [] and written["report.html"].exists()
    assert "AP-F-1" in written["report.html"].read_text()


def test_a_rig_stop_is_the_status_of_the_response(sim):
    policy = TrackingPolicy(make_controller("ap"), Circle(omega=1.0), "paper-rig",
                            duration=DURATION)
    r = result_from_loop(_loop_of(sim, "elongation_range", "q_2 = 0.2 m"), policy)
    assert (r.status, r.stable, r.t_stop) == (3, False, sim.t[-1])
    assert r.reason == "elongation_range (q_2 = 0.2 m)"
    assert r.message == ("stopped: elongation_range (q_2 = 0.2 m) at t = 3.999 s "
                         "(log kept up to there)")


def test_a_diverged_run_keeps_its_reason_and_time():
    t = np.arange(5) * 1e-3
    r = TrackingResult(t, {"q_meas": np.zeros((5, 3))}, meta={"dt": 1e-3}, status=2,
                       reason=STATUS[2], t_stop=stop_time(t, 2, 1e-3))
    assert not r.stable and r.t_stop == pytest.approx(5e-3)
    assert r.message == f"unstable: {STATUS[2]} at t = 0.005 s (log kept up to there)"
    # a non-finite controller output is found at the last logged tick itself
    assert stop_time(t, 4, 1e-3, at_last_tick=True) == pytest.approx(4e-3)
    assert stop_time(t, 0, 1e-3) is None
    ok = TrackingResult(t, {}, status=0, reason="ignored", t_stop=1.0)
    assert ok.stable and ok.reason == "" and ok.t_stop is None and ok.message == STATUS[0]


# --------------------------------------------------------------------------- table, file, figure
def test_to_pandas_has_one_column_per_component_and_their_units(sim):
    df = sim.to_pandas()
    expected = ["t"]
    for name in TRACKING_SIGNALS[:-2]:
        expected += [f"{name}_{i}" for i in (1, 2, 3)]
    expected += ["saturated", *sim.ctrl_state_names]
    assert list(df.columns) == expected and len(df) == sim.t.size
    np.testing.assert_array_equal(df["p_cmd_2"], sim.p_cmd[:, 1])
    np.testing.assert_array_equal(df["Dhat_3"], sim.ctrl_state[:, 5])
    units = df.attrs["units"]
    assert set(units) == set(df.columns)
    assert (units["t"], units["p_cmd_2"], units["q_1"], units["tau_3"], units["saturated"],
            units["Khat_1"]) == ("s", "Pa", "m", "N", "", "mixed")
    assert df.attrs["signals"]["Khat_1"] == "ctrl_state" and df.attrs["signals"]["q_2"] == "q"


def test_save_and_load_round_trip_every_signal(sim, rig, tmp_path):
    path = sim.to_npz(tmp_path / "run")
    assert path.name == "run.npz"
    back = TimeResponse.load(path)
    assert type(back) is TrackingResult
    assert back.signal_names == sim.signal_names
    for name in sim.signal_names:
        assert back[name].dtype == sim[name].dtype, name
        np.testing.assert_array_equal(back[name], sim[name], err_msg=name)
    np.testing.assert_array_equal(back.t, sim.t)
    assert back.ctrl_state_names == sim.ctrl_state_names
    assert (back.status, back.message, back.label) == (sim.status, sim.message, sim.label)
    assert back.meta["controller"] == json.loads(json.dumps(sim.meta["controller"]))
    assert back.metrics() == sim.metrics()
    # the base class's save writes the same archive; a rig run comes back without its loop
    rpath = rig.save(tmp_path / "rig-npz")
    assert set(rpath) == {"metrics", "timing"}             # a rig run's own files
    plain = TimeResponse(sim.t, {"p_cmd": sim.p_cmd}, meta={"label": "p"}, status=1,
                         reason="why", t_stop=0.5)
    out = plain.save(tmp_path / "plain")
    again = TimeResponse.load(out["npz"])
    assert type(again) is TimeResponse and (again.status, again.reason, again.t_stop) == (1, "why", 0.5)
    r2 = TimeResponse.load(rig.to_npz(tmp_path / "rig.npz"))
    assert type(r2) is TrackingResult and "q" not in r2
    np.testing.assert_array_equal(r2.q_meas, rig.q_meas)
    with pytest.raises(ValueError, match="holds a TimeResponse, not a TrackingResult"):
        TrackingResult.load(out["npz"])
    np.savez(tmp_path / "other.npz", t=sim.t)
    with pytest.raises(ValueError, match="not a softarm time-response archive"):
        TimeResponse.load(tmp_path / "other.npz")


def test_plot_returns_a_figure_with_the_units(sim):
    fig = TimeResponse.plot(sim, ["q_meas", "p_cmd", "saturated"])
    assert isinstance(fig, Figure) and len(fig.axes) == 3
    assert [ax.get_ylabel() for ax in fig.axes] == ["q_meas [m]", "p_cmd [Pa]", "saturated"]
    assert len(fig.axes[1].lines) == 3
    assert isinstance(sim.plot(), Figure)                               # the paper's figure
    assert len(sim.plot(signals=["tau"]).axes) == 1
    with pytest.raises(MissingSignalError, match="no signal 'h'"):
        TimeResponse(sim.t, {"tau": sim.tau}).plot(["h"])


# --------------------------------------------------------------------------- one type
def _ms_result(status="done") -> MSResult:
    k, m = 5, 6
    rng = np.random.default_rng(0)
    run = MultiSectionRun(
        t=np.arange(k) * 1e-3, q=rng.random((k, m)), q_measured=rng.random((k, m)),
        q_ref=rng.random((k, m)), tip=rng.random((k, 3)), tip_ref=rng.random((k, 3)),
        tau=rng.random((k, m)), p_cmd=np.array([[5e3, 1e5, 2e5, 3e5, 4e5, 5e5]] * k),
        p_measured=rng.random((k, m)), saturated=2 * k, status=status, loop_cpu_s=0.0,
        loop_wall_s=0.0, meta={"dt": 1e-3, "controller": {"p_range": [5e3, 5e5]}})
    return MSResult(MSScenario("ap", "circle", 1.0, 0.0), run, rng.random((k, 3)), 0, {})


def test_every_former_result_class_is_the_one_type(sim, rig):
    for cls in (TrackingResult, OpenLoopResult, RigTrackingResult, MSResult):
        assert issubclass(cls, TimeResponse), cls
    assert isinstance(sim, TimeResponse) and isinstance(rig, TimeResponse)
    ol = simulate_open_loop("paper-rig", np.arange(50) * 1e-3, np.full((50, 3), 6e4))
    assert isinstance(ol, TimeResponse) and ol.stable and ol.unit("p_set") == "Pa"
    assert "tau" not in ol and ol.columns("tip_true") == ["tip_true_1", "tip_true_2",
                                                          "tip_true_3"]
    ms = _ms_result()
    assert isinstance(ms, TimeResponse) and ms.stable and ms.label == "AP-C-F-1"
    assert ms.columns("q_meas") == [f"q_meas_s{j}_{i}" for j in (1, 2) for i in (1, 2, 3)]
    np.testing.assert_array_equal(ms.q_meas, ms.run.q_measured)
    np.testing.assert_array_equal(ms.p_ref, ms.run.tip_ref)
    # commands at a bound of the pressure range, per tick (5 kPa and 500 kPa here)
    np.testing.assert_array_equal(ms.saturated, [2] * 5)
    assert np.all(ms.saturated_ticks())
    assert ms.to_pandas().attrs["units"]["p_cmd_s2_3"] == "Pa"
    bad = _ms_result("left the elongation range")
    assert (bad.stable, bad.status, bad.reason) == (False, 1, "left the elongation range")
    assert bad.t_stop == pytest.approx(5e-3)
    # the message says why and when, as every other result's does
    assert ms.message == "completed"
    assert bad.message == ("unstable: left the elongation range at t = 0.005 s "
                           "(log kept up to there)")


def test_an_ms_result_replaces_signals_and_status_as_every_result_does():
    ms = _ms_result()
    q = np.zeros((5, 6))
    other = ms.replace(q_meas=q)
    assert type(other) is MSResult and other.q_meas is q and ms.q_meas is not q
    assert other.run.q_measured is q                      # the run is a view of the signals
    np.testing.assert_array_equal(other.errors()["actuator"], np.linalg.norm(ms.q_ref, axis=1))
    assert other.scenario is ms.scenario and other.label == ms.label
    stopped = ms.replace(status=1)
    assert type(stopped) is MSResult and not stopped.stable and ms.stable
    assert stopped.reason == "left the elongation range"
    assert stopped.run.status == "left the elongation range" and not stopped.run.stable
    # a plant check on the state after the last tick's period, as simulate_multisection's
    assert stopped.t_stop == pytest.approx(ms.t[-1] + 1e-3)
    assert stopped.metrics()["stable"] is False
    assert stopped.metrics()["status"] == "left the elongation range"
    with pytest.raises(TypeError, match="'colour': not a signal"):
        ms.replace(colour=1)


def test_setting_an_ms_signal_is_what_its_errors_and_log_read():
    ms = _ms_result()
    tip = np.ones((5, 3))
    ms["tip_meas"] = tip
    assert ms.tip_meas is tip
    np.testing.assert_allclose(ms.errors()["task"], np.linalg.norm(tip - ms.p_ref, axis=1))
    log = ms.to_log()
    np.testing.assert_array_equal(log.data[["tip_x", "tip_y", "tip_z"]].to_numpy(), tip)
    q = np.full((5, 6), 0.25)
    ms.q_meas = q
    np.testing.assert_array_equal(ms.to_log().data["q_s2_3"].to_numpy(), q[:, 5])
    np.testing.assert_allclose(ms.errors()["actuator"], np.linalg.norm(q - ms.q_ref, axis=1))
    # no field of its own can fall out of step with a signal: they are not stored twice
    assert not {"tip_meas", "run"} & set(vars(ms))


def test_replace_makes_a_copy_with_signals_and_status_changed(sim):
    q = sim.q_meas.copy()
    q[10, 0] = 0.5
    other = sim.replace(q_meas=q, status=3)
    assert other.q_meas[10, 0] == 0.5 and sim.q_meas[10, 0] != 0.5     # the original is kept
    assert other.p_cmd is sim.p_cmd                                     # the rest is shared
    assert type(other) is TrackingResult and sim.stable and not other.stable
    # as `simulate` says it: the plant check ran on the state after the last tick's period
    assert other.reason == STATUS[3] and other.t_stop == pytest.approx(sim.t[-1] + 1e-3)
    assert other.message.startswith(f"unstable: {STATUS[3]} at t = 4.000 s")
    # a non-finite controller output is seen at the tick itself
    assert sim.replace(status=4).t_stop == sim.t[-1]
    slow = sim.replace(t=sim.t * 5.0)
    assert slow.t[-1] == pytest.approx(5 * sim.t[-1]) and slow.q_meas is sim.q_meas
    with pytest.raises(TypeError, match="'colour': not a signal"):
        sim.replace(colour=1)
    with pytest.raises(ValueError, match="has 4000 samples, t 3"):
        sim.replace(t=sim.t[:3])
    ms = _ms_result()
    assert ms.replace(seed=3).seed == 3


def test_a_rig_run_of_a_controller_without_state_has_an_empty_state_signal():
    sim = simulate(make_controller("pdfl"), "paper-rig", Circle(omega=1.0), duration=0.2)
    policy = TrackingPolicy(make_controller("pdfl"), Circle(omega=1.0), "paper-rig",
                            duration=0.2)
    r = result_from_loop(_loop_of(sim), policy, label="PDFL-F-1")
    assert r.ctrl_state.shape == sim.ctrl_state.shape == (200, 0)
    truth = {f"{n}_{i}" for n in ("q", "qd", "h", "p", "payload_pos", "tip_true")
             for i in (1, 2, 3)}
    assert list(r.to_pandas().columns) == [c for c in sim.to_pandas().columns
                                           if c not in truth]


def test_saturated_ticks_of_a_run_that_did_not_log_them_print_as_not_logged(sim, monkeypatch,
                                                                           capsys):
    from softarm.cli import _print_summary
    from softarm.rig.experiment import summary_line

    bare = TrackingResult(sim.t, {k: v for k, v in sim.signals.items() if k != "saturated"},
                          meta=sim.meta, components={"ctrl_state": sim.ctrl_state_names})
    m = bare.metrics()
    assert m["saturated_ticks"] is None                  # unknown, not zero
    assert summary_line(bare, m).endswith("; saturated ticks n/a (not logged)")
    n = sim.metrics()["saturated_ticks"]
    assert isinstance(n, int) and summary_line(sim).endswith(f"; {n} ticks saturated")
    monkeypatch.setenv("COLUMNS", "200")                 # one table row per run, unwrapped
    _print_summary([bare, sim])
    out = capsys.readouterr().out
    assert "None" not in out
    rows = [ln for ln in out.splitlines() if sim.label in ln]
    assert len(rows) == 2 and "n/a (not logged)" in rows[0] and f" {n} " in rows[1]
    # the N-section table: a run without the pressure range in its controller's description
    ms = _ms_result()
    ms_bare = MSResult(ms.scenario, dataclasses.replace(ms.run, meta={"dt": 1e-3}),
                       ms.tip_meas)
    assert "saturated" not in ms_bare and ms_bare.metrics()["saturated_ticks"] is None
    assert ms.metrics(transient=0.0)["saturated_ticks"] == 5     # 2 bound commands a tick
    assert "saturated" not in ms_bare.to_log().data.columns
    from softarm.cli.multisection import _summary
    _summary([ms_bare, ms], "N-section")
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ms.label in ln]
    assert len(rows) == 2 and "n/a (not logged)" in rows[0] and "None" not in rows[1]
