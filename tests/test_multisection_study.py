"""N-section commands: `softarm track --rig two-section`, `softarm study multisection`, the
bench figure and the exports (softarm.experiments.multisection_study, softarm.cli.multisection)."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from softarm import MultiSectionArm
from softarm.cli import main
from softarm.io.logs import ExperimentLog
from softarm.twin.multisection_sim import MultiSectionRig
from softarm.experiments.multisection_study import (MSScenario, findings, is_multisection_rig,
                                                    multisection_scenarios)

NOMINAL = MultiSectionRig.preset("two-section-nominal")


def _invoke(args):
    return CliRunner().invoke(main, args, catch_exceptions=False)


def _mean_task_from_log(log: ExperimentLog, transient: float = 3.0) -> float:
    """The mean task-space error [mm], recomputed from the log's own columns."""
    d = log.data
    keep = d["t"].to_numpy() >= transient
    tip = d[["tip_x", "tip_y", "tip_z"]].to_numpy()[keep]
    ref = d[["tip_ref_x", "tip_ref_y", "tip_ref_z"]].to_numpy()[keep]
    return float(1e3 * np.mean(np.linalg.norm(tip - ref, axis=1)))


def _float32_slack(log: ExperimentLog, transient: float = 3.0) -> float:
    """How far [mm] `_mean_task_from_log` of a float32 log may be from the run's own mean.

    Round to nearest moves each logged component x by at most 2**-24 |x|, so per sample
    | |a'| - |a| | <= |a' - a| <= 2**-24 (|tip| + |tip_ref|) (a = tip - tip_ref, triangle
    inequality), and the mean of those bounds bounds the change of the mean. The tip sits
    ~0.33 m from the base, so this is 3.7e-5 - 4e-5 mm, 1.5e-6 - 1.2e-5 of the means of the
    study: a flat rtol of 1e-6 is not a bound (measured: PDFL-C-F-1 is off by 1.9e-6, as its
    tip_z, nearly constant on a circle, is rounded the same way at every sample, so the
    rounding does not average out).
    """
    d = log.data
    keep = d["t"].to_numpy() >= transient
    tip = d[["tip_x", "tip_y", "tip_z"]].to_numpy()[keep]
    ref = d[["tip_ref_x", "tip_ref_y", "tip_ref_z"]].to_numpy()[keep]
    return float(1e3 * 2.0 ** -24 * np.mean(np.linalg.norm(tip, axis=1)
                                             + np.linalg.norm(ref, axis=1)))


def _q(log: ExperimentLog, name: str, n: int = 2) -> np.ndarray:
    return log.data[[f"{name}_s{j}_{i}" for j in range(1, n + 1)
                     for i in (1, 2, 3)]].to_numpy()


# ------------------------------------------------------------------ track
def test_track_two_section_figure8_outputs(tmp_path):
    out = tmp_path / "t"
    # float64 logs: the metrics are recomputed from the log's columns to 1e-12 below
    res = _invoke(["track", "--rig", "two-section", "--path", "figure8", "--payload", "0.5",
                   "--omega", "3", "--duration", "4", "--out", str(out),
                   "--log-precision", "float64"])
    assert res.exit_code == 0, res.output
    assert "AP-8-L5-3" in res.output
    for name in ("report.html", "table.csv", "table.md", "study.json", "boxplot.png",
                 "fig-8-L5-3.png", "runs/AP-8-L5-3.parquet", "runs/AP-8-L5-3-metrics.json"):
        assert (out / name).is_file(), name
    log = ExperimentLog.read(out / "runs" / "AP-8-L5-3.parquet")
    assert log.meta["source"] == "simulated" and log.meta["extra"]["n_sections"] == 2
    assert log.meta["units"]["q_s2_3"] == "m" and log.meta["units"]["p_cmd_s1_1"] == "Pa"
    assert log.meta["units"]["p_meas_s2_3"] == "Pa" and log.meta["seed"] == 0
    # the pressure monitors' readings: on the preset's 12-bit grid, noisy about the pressures
    pm = _q(log, "p_meas")
    np.testing.assert_allclose(pm / (0.5e6 / 4096), np.round(pm / (0.5e6 / 4096)), atol=1e-9)
    assert pm.shape == (4000, 6) and np.all(np.isfinite(pm))
    assert "q_1" not in log.data.columns          # not mistaken for a one-section log
    assert len(log) == 4000 and np.allclose(np.diff(log.t), 1e-3)
    # the measured tip column is the forward kinematics of the measured elongations on the
    # controllers' model (checked here through the Python FK, not the compiled batch one)
    q = _q(log, "q")
    tip = log.data[["tip_x", "tip_y", "tip_z"]].to_numpy()
    for k in (0, 1234, 3999):
        assert np.allclose(NOMINAL.arm.tip_position(q[k]), tip[k], atol=1e-12)
    metrics = json.loads((out / "runs" / "AP-8-L5-3-metrics.json").read_text())
    assert metrics["mean_task_mm"] == pytest.approx(_mean_task_from_log(log), rel=1e-12)
    dq = np.linalg.norm(q - _q(log, "q_ref"), axis=1)[log.t >= 3.0] * 1e3
    assert metrics["mean_actuator_mm"] == pytest.approx(float(np.mean(dq)), rel=1e-12)
    assert metrics["stable"] and metrics["samples"] == 1000
    table = pd.read_csv(out / "table.csv")
    assert list(table["label"]) == ["AP-8-L5-3"]
    assert table["mean_task_mm"][0] == pytest.approx(metrics["mean_task_mm"], rel=1e-12)


def test_track_two_section_default_float32_log_holds_the_metrics(tmp_path):
    """The default log (float32 Parquet) gives back the run's metrics within float32
    rounding (`_float32_slack`); the float64 test above checks them bit for bit."""
    out = tmp_path / "t"
    res = _invoke(["track", "--rig", "two-section", "--path", "figure8", "--payload", "0.5",
                   "--omega", "3", "--duration", "3.5", "--out", str(out)])
    assert res.exit_code == 0, res.output
    log = ExperimentLog.read(out / "runs" / "AP-8-L5-3.parquet")
    assert log.meta["precision"] == "float32" and len(log) == 3500
    q = _q(log, "q")
    assert np.array_equal(q, q.astype(np.float32))         # float32 values, widened
    metrics = json.loads((out / "runs" / "AP-8-L5-3-metrics.json").read_text())
    slack = _float32_slack(log)
    assert 0 < slack < 1e-5 * metrics["mean_task_mm"]       # a bound, and a tight one
    assert abs(metrics["mean_task_mm"] - _mean_task_from_log(log)) <= slack
    # the actuator mean, by the same argument on (q, q_ref), (N, 6)
    keep = log.t >= 3.0
    q_ref = _q(log, "q_ref")
    dq = np.linalg.norm(q - q_ref, axis=1)[keep] * 1e3
    slack = 1e3 * 2.0 ** -24 * float(np.mean((np.linalg.norm(q, axis=1)
                                              + np.linalg.norm(q_ref, axis=1))[keep]))
    assert abs(metrics["mean_actuator_mm"] - float(np.mean(dq))) <= slack
    assert metrics["stable"] and metrics["samples"] == 500
    table = pd.read_csv(out / "table.csv")
    assert table["mean_task_mm"][0] == pytest.approx(metrics["mean_task_mm"], rel=1e-12)


def test_track_rig_file_pdfl_circle_csv(tmp_path):
    rig = tmp_path / "mine.toml"
    MultiSectionRig.preset("two-section").to_toml(rig)
    assert is_multisection_rig(rig) and is_multisection_rig("two-section")
    out = tmp_path / "t"
    res = _invoke(["track", "--rig", str(rig), "--model", "two-section-nominal",
                   "--controller", "pdfl", "--duration", "3.5", "--log-format", "csv",
                   "--out", str(out)])
    assert res.exit_code == 0, res.output
    log = ExperimentLog.read(out / "runs" / "PDFL-C-F-1.csv")
    assert (out / "runs" / "PDFL-C-F-1.json").is_file()
    p = _q(log, "p_cmd")
    assert p.shape == (3500, 6) and np.all((p >= 0) & (p <= 5e5))
    settings = json.loads((out / "study.json").read_text())["settings"]
    assert settings["model"] == "two-section-nominal" and settings["sections"] == 2


def test_is_multisection_rig(tmp_path):
    one = tmp_path / "one.toml"
    one.write_text('name = "x"\n[arm]\nmass = 1.0\n')
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml")
    assert not is_multisection_rig("paper-rig")
    assert not is_multisection_rig(one)
    assert not is_multisection_rig(bad)
    assert not is_multisection_rig(tmp_path / "missing.toml")


def test_track_errors_name_the_file_and_option(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[section]]\nlength0 = 0.15\n[[section]]\nmasss = 0.8\n')
    res = _invoke(["track", "--rig", str(bad), "--duration", "4", "--out",
                   str(tmp_path / "o")])
    assert res.exit_code == 2
    assert "bad.toml" in res.output and "[[section]] 2" in res.output
    assert "masss" in res.output and "Traceback" not in res.output
    res = _invoke(["track", "--rig", "two-section", "--payload", "0.5", "--rigid",
                   "--duration", "4", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--rigid" in res.output and "loose" in res.output
    res = _invoke(["track", "--path", "figure8", "--duration", "4", "--out",
                   str(tmp_path / "o")])
    assert res.exit_code == 2 and "--path" in res.output and "N-section" in res.output
    three = tmp_path / "three.toml"
    three.write_text('[[section]]\n[[section]]\n[[section]]\n')
    res = _invoke(["track", "--rig", "two-section", "--model", str(three), "--duration",
                   "4", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--model" in res.output and "3 sections" in res.output
    assert not (tmp_path / "o").exists()      # nothing written on a usage error


# ------------------------------------------------------------------ the study
def test_scenarios():
    scs = multisection_scenarios()
    labels = [s.label for s in scs]
    assert len(scs) == 16 and len(set(labels)) == 16
    assert {s.controller for s in scs} == {"ap", "pdfl"}
    assert {s.path for s in scs} == {"circle", "figure8"}
    assert {s.omega for s in scs} == {1.0, 3.0} and {s.payload_kg for s in scs} == {0.0, 0.5}
    assert "AP-8-L5-3" in labels and "PDFL-C-F-1" in labels
    with pytest.raises(ValueError, match="path"):
        MSScenario("ap", "square", 1.0)


def test_study_multisection_short(tmp_path):
    out = tmp_path / "s"
    res = _invoke(["study", "multisection", "--out", str(out), "--duration", "3.5",
                   "--jobs", "2", "--seed", "7", "--log-precision", "float64"])
    assert res.exit_code == 0, res.output
    table = pd.read_csv(out / "table.csv")
    labels = [s.label for s in multisection_scenarios()]
    assert list(table["label"]) == labels
    study = json.loads((out / "study.json").read_text())
    assert study["settings"]["seed"] == 7 and len(study["runs"]) == 16
    html = (out / "report.html").read_text()
    for _, row in table.iterrows():
        lab = row["label"]
        assert lab in res.output and lab in html
        # every number of the table is its run's: the metrics file and the log agree
        m = json.loads((out / "runs" / f"{lab}-metrics.json").read_text())
        for col in ("mean_task_mm", "max_task_mm", "mean_actuator_mm", "mean_task_true_mm",
                    "mean_actuator_s1_mm", "mean_actuator_s2_mm", "saturated_ticks"):
            assert row[col] == pytest.approx(m[col], rel=1e-12), (lab, col)
        assert study["runs"][lab]["mean_task_mm"] == pytest.approx(row["mean_task_mm"])
    for lab in ("AP-8-L5-3", "PDFL-C-F-1"):
        log = ExperimentLog.read(out / "runs" / f"{lab}.parquet")
        row = table.set_index("label").loc[lab]
        assert row["mean_task_mm"] == pytest.approx(_mean_task_from_log(log), rel=1e-12)
    from PIL import Image

    for key in ("C-F-1", "C-F-3", "C-L5-1", "C-L5-3", "8-F-1", "8-F-3", "8-L5-1", "8-L5-3"):
        assert (out / f"fig-{key}.png").is_file()
    # 256-colour PNGs, as softarm paper writes (a third of the bytes; the report embeds them)
    for name in ("fig-C-L5-3.png", "boxplot.png"):
        with Image.open(out / name) as img:
            assert img.mode == "P" and img.width > 1000, (name, img.mode, img.size)
    assert "AP lower than PDFL in every scenario" in res.output


def test_study_multisection_default_float32_logs_hold_the_table(tmp_path):
    """The study's default logs (float32 Parquet): the table is still its runs' metrics
    exactly, and each log gives back its run's mean within float32 rounding
    (`_float32_slack`); the float64 test above checks the logs bit for bit."""
    out = tmp_path / "s"
    res = _invoke(["study", "multisection", "--out", str(out), "--duration", "3.5",
                   "--jobs", "2", "--seed", "7"])
    assert res.exit_code == 0, res.output
    table = pd.read_csv(out / "table.csv").set_index("label")
    assert list(table.index) == [s.label for s in multisection_scenarios()]
    for lab, row in table.iterrows():
        m = json.loads((out / "runs" / f"{lab}-metrics.json").read_text())
        assert row["mean_task_mm"] == pytest.approx(m["mean_task_mm"], rel=1e-12), lab
        log = ExperimentLog.read(out / "runs" / f"{lab}.parquet")
        assert log.meta["precision"] == "float32", lab
        slack = _float32_slack(log)
        assert 0 < slack < 2e-5 * row["mean_task_mm"], lab
        assert abs(row["mean_task_mm"] - _mean_task_from_log(log)) <= slack, lab


class _R:
    def __init__(self, label, stable=True):
        self.label, self.stable = label, stable


def test_findings_count_what_the_numbers_say():
    rs = [_R("AP-C-F-1"), _R("PDFL-C-F-1"), _R("AP-C-F-3"), _R("PDFL-C-F-3", stable=False),
          _R("AP-C-L5-1"), _R("PDFL-C-L5-1")]
    ms = [{"mean_task_mm": v, "stable": r.stable} for v, r in zip((5, 6, 7, 1, 30, 15), rs)]
    out = {c.split(" (")[0]: (h, e) for c, h, e in findings(rs, ms)}
    claim = next(c for c, _, _ in findings(rs, ms) if c.startswith("AP lower"))
    assert "AP lower in 2 of 3" in claim          # PDFL-C-F-3 unstable counts as worse
    assert out["AP lower than PDFL in every scenario"][0] is False
    assert out["AP error grows with speed"][0] is True
    assert out["PDFL error grows with speed"][0] is True      # unstable at 3 rad/s
    assert out["AP error grows with the loose 0.5 kg payload"][0] is True
    assert out["every run stable"] == (False, "PDFL-C-F-3")


def test_study_errors(tmp_path):
    res = _invoke(["study", "multisection", "--rig", "paper-rig", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--rig" in res.output and "N-section" in res.output
    res = _invoke(["study", "multisection", "--duration", "2", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "--duration" in res.output
    bad = tmp_path / "arm2.toml"
    bad.write_text('[[section]]\nstiffness = [1.0, 2.0]\n')
    res = _invoke(["study", "multisection", "--rig", str(bad), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "arm2.toml" in res.output and "stiffness" in res.output
    assert "[[section]] 1" in res.output
    taken = tmp_path / "file"
    taken.write_text("not a folder")
    res = _invoke(["study", "multisection", "--out", str(taken)])
    assert res.exit_code == 2 and "--out" in res.output and "is a file" in res.output
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ bench and exports
def test_bench_registers_the_closed_loop_figure():
    from softarm import bench

    assert "multisection_closed_loop" in bench.BENCHMARKS
    figures = bench.run(["multisection_closed_loop"], quick=True)
    assert figures["multisection_closed_loop_rtf"] > 0
    assert "multisection_closed_loop_cpu_rtf" in bench.UNITS


def test_exports_are_the_classes_and_lazy():
    import softarm
    from softarm.control import MultiSectionAP, MultiSectionPDFL
    from softarm.control import multisection as cm
    from softarm.model.multisection_references import FigureEight3D
    from softarm.twin.multisection_sim import MultiSectionRig as Rig, simulate_multisection

    assert MultiSectionAP is cm.MultiSectionAP and MultiSectionPDFL is cm.MultiSectionPDFL
    assert softarm.MultiSectionAP is MultiSectionAP and softarm.MultiSectionRig is Rig
    assert softarm.simulate_multisection is simulate_multisection
    assert softarm.FigureEight3D is FigureEight3D and softarm.MultiSectionArm is MultiSectionArm
    code = ("import sys, softarm; assert 'numba' not in sys.modules; "
            "softarm.MultiSectionPDFL; assert 'softarm.control.multisection' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_run_logs_carry_the_seeded_pressure_readings():
    """run_scenarios gives run i the seed seed + i; its log's p_meas columns are the run's
    readings, next to p_cmd, and the seed is the log's."""
    from softarm.experiments.multisection_study import run_scenario, run_scenarios

    rig = MultiSectionRig.preset("two-section")
    scs = [MSScenario("ap", "circle", 1.0), MSScenario("pdfl", "circle", 1.0)]
    res = run_scenarios(scs, rig=rig, model=NOMINAL.arm, duration=3.1, seed=40)
    assert [r.seed for r in res] == [40, 41]
    again = run_scenario(scs[1], rig, NOMINAL.arm, 3.1, seed=41)
    np.testing.assert_array_equal(again.run.p_measured, res[1].run.p_measured)
    other = run_scenario(scs[1], rig, NOMINAL.arm, 3.1, seed=42)
    assert np.mean(other.run.p_measured != res[1].run.p_measured) > 0.9
    np.testing.assert_array_equal(other.run.q, res[1].run.q)
    log = res[1].to_log()
    assert log.meta["seed"] == 41 and log.meta["units"]["p_meas_s1_2"] == "Pa"
    cols = list(log.data.columns)
    assert [c for c in cols if c.startswith("p_meas_")] == [
        f"p_meas_s{j}_{i}" for j in (1, 2) for i in (1, 2, 3)]
    assert cols.index("p_meas_s1_1") == cols.index("p_cmd_s2_3") + 1
    np.testing.assert_array_equal(_q(log, "p_meas"), res[1].run.p_measured)
