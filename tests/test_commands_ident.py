"""CLI: ``excite``, ``identify`` and ``validate-kinematics`` (invoked as command objects)."""

import json
import math

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from softarm import Arm
from softarm.cli.excite import excite
from softarm.cli.identify import identify
from softarm.cli.validate import validate_kinematics
from softarm.io.logs import ExperimentLog
from softarm.twin.plant import RigModel


def run(cmd, args):
    result = CliRunner().invoke(cmd, [str(a) for a in args], catch_exceptions=False)
    return result


def test_excite_then_identify_writes_every_file(tmp_path):
    # a rig file giving only what differs from paper-rig: shared K and D, so that the
    # default shared fit is the right model
    rig_file = tmp_path / "shared.toml"
    rig_file.write_text('base = "paper-rig-idealised"\n'
                        "stiffness = [545.0, 545.0, 545.0]\ndamping = [125.0, 125.0, 125.0]\n")
    log = tmp_path / "chirp.csv"
    r = run(excite, ["--signal", "chirp", "--actuator", "1", "--duration", 8, "--f0", 0.1,
                     "--rig", rig_file, "--seed", 3, "--out", log])
    assert r.exit_code == 0, r.output
    side = json.loads(log.with_suffix(".json").read_text())
    assert side["seed"] == 3 and side["softarm_version"]
    assert side["extra"]["programme"]["kind"] == "chirp"
    assert side["extra"]["rig"]["arm"]["stiffness"] == [545.0] * 3
    assert side["extra"]["rig"]["arm"]["mass"] == RigModel.preset("paper-rig").arm.mass

    out = tmp_path / "ident"
    r = run(identify, [log, "--out", out])
    assert r.exit_code == 0, r.output
    for name in ("identified.toml", "identified-rig.toml", "estimates.csv", "correlation.csv",
                 "fit.json", "identification.png", "residuals.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    est = pd.read_csv(out / "estimates.csv").set_index("parameter")
    assert list(est.index) == ["mass", "stiffness", "damping", "hysteresis_alpha",
                               "hysteresis_beta", "hysteresis_gamma"]
    assert est.loc["stiffness", "estimate"] == pytest.approx(545.0, rel=1e-3)
    assert est.loc["mass", "estimate"] == pytest.approx(1.25, rel=1e-3)
    arm = Arm.from_toml(out / "identified.toml")
    assert arm.stiffness == pytest.approx((545.0,) * 3, rel=1e-3)
    assert RigModel.from_toml(out / "identified.toml").arm == arm
    # the printed table: every parameter with its standard error, and the fit quality
    for name in est.index:
        assert name in r.output
    assert "VAF" in r.output and "NRMSE" in r.output
    assert "poor fit" not in r.output and "converged)" in r.output  # not scipy's raw message
    fit = json.loads((out / "fit.json").read_text())
    assert len(fit["channels"]) == 3 and fit["diagnostics"]["success"]


def test_identify_options_per_actuator_without_hysteresis(tmp_path):
    log = tmp_path / "all.csv"
    assert run(excite, ["--signal", "multisine", "--actuator", "all", "--duration", 4,
                        "--f0", 0.2, "--f1", 3, "--amplitude", 40, "--rig",
                        "paper-rig-idealised", "--out", log]).exit_code == 0
    r = run(identify, [log, "--per-actuator", "--no-hysteresis", "--no-figures",
                       "--out", tmp_path / "o"])
    assert r.exit_code == 0, r.output
    est = pd.read_csv(tmp_path / "o" / "estimates.csv")
    assert "stiffness_3" in set(est["parameter"]) and "hysteresis_alpha" not in set(
        est["parameter"])
    assert not (tmp_path / "o" / "identification.png").exists()


def test_excite_camera_then_validate_recovers_registration_and_noise(tmp_path):
    log = tmp_path / "cam.csv"
    r = run(excite, ["--actuator", "1", "--duration", 20, "--f1", 1.0, "--camera",
                     "--seed", 7, "--out", log])
    assert r.exit_code == 0, r.output
    data = ExperimentLog.read(log, require=("t", "q", "cam"))
    t_cam, _ = data.camera()
    assert np.median(np.diff(t_cam)) == pytest.approx(1 / 16, abs=1.5e-3)   # 16 Hz tracker
    cam = data.meta["extra"]["camera"]
    out = tmp_path / "val"
    r = run(validate_kinematics, [log, "--out", out])
    assert r.exit_code == 0, r.output
    assert "mm" in r.output and "% of arm length" in r.output
    stats = json.loads((out / "kinematic_validation.json").read_text())
    r_est, t_est = np.array(stats["R"]), np.array(stats["t_m"])
    r_true, t_true = np.array(cam["R_base_from_tracker"]), np.array(cam["t_base_from_tracker_m"])
    angle = math.degrees(math.acos(min(1.0, (np.trace(r_est.T @ r_true) - 1.0) / 2.0)))
    assert angle < 0.5
    np.testing.assert_allclose(t_est, t_true, atol=2e-3)
    assert stats["delay_s"] == pytest.approx(cam["latency_s"], abs=2e-3)
    # Gaussian noise sigma per axis: |e| has mean 2 sigma sqrt(2/pi) = 0.40 mm for 0.25 mm
    expected = 2.0 * cam["noise_std_m"] * math.sqrt(2.0 / math.pi)
    assert stats["mean_m"] == pytest.approx(expected, rel=0.2)
    assert (out / "kinematic_validation.png").is_file()


def test_bad_input_gives_clean_errors(tmp_path):
    r = CliRunner().invoke(identify, [str(tmp_path / "nope.csv")])
    assert r.exit_code != 0 and "does not exist" in r.output
    assert r.exception is None or isinstance(r.exception, SystemExit)   # no traceback
    log = tmp_path / "short.csv"
    assert run(excite, ["--duration", 1, "--out", log]).exit_code == 0
    # a log without the tracker columns cannot be validated; one without q not identified
    r = CliRunner().invoke(validate_kinematics, [str(log)])
    assert r.exit_code == 1 and "x_cam" in r.output and "Traceback" not in r.output
    df = pd.read_csv(log).drop(columns=["q_2"])
    df.to_csv(tmp_path / "noq.csv", index=False)
    r = CliRunner().invoke(identify, [str(tmp_path / "noq.csv")])
    assert r.exit_code == 1 and "q_2" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(identify, [str(log), "--input", "p_meas", "--regulator-lag"])
    assert r.exit_code == 1 and "p_cmd" in r.output
    # excitation outside the regulator range, unknown rig
    r = CliRunner().invoke(excite, ["--offset", 20, "--amplitude", 50, "--out",
                                    str(tmp_path / "x.csv")])
    assert r.exit_code == 1 and "regulator minimum" in r.output
    r = CliRunner().invoke(excite, ["--rig", "no-such-rig", "--out", str(tmp_path / "x.csv")])
    assert r.exit_code == 2 and "no-such-rig" in r.output and "--rig" in r.output


def test_vaf_counts_the_offset_as_unexplained():
    from softarm.experiments.identification import _fit_quality

    t = np.linspace(0.0, 10.0, 2001)
    y = 0.01 * np.sin(t)
    fq = _fit_quality(y, y - 0.02)  # the right shape, 20 mm off
    assert fq["offset_m"] == pytest.approx(0.02)
    assert fq["nrmse"] > 1.0
    assert fq["vaf_percent"] == pytest.approx(100.0 * (1.0 - fq["nrmse"] ** 2))
    assert fq["vaf_percent"] < 0.0  # was ~100 %: var(e) ignored the offset


def test_identify_flags_a_poor_shared_fit_and_recommends_per_actuator(tmp_path):
    # actuators that differ (stiffness, area): the default shared model cannot fit them
    rig_file = tmp_path / "differ.toml"
    rig_file.write_text("stiffness = [380.0, 720.0, 540.0]\n[actuator]\n"
                        "area_ratio = [1.25, 0.8, 1.0]\n")
    log = tmp_path / "ms.csv"
    r = run(excite, ["--signal", "multisine", "--actuator", "all", "--duration", 4, "--f0", 0.25,
                     "--rig", rig_file, "--out", log])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(identify, [str(log), "--out", str(tmp_path / "o"), "--no-figures"],
                           terminal_width=200)
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    assert "poor fit" in text and "--per-actuator" in text and "offset" in text


def test_validate_kinematics_reports_a_bad_sidecar_rig_cleanly(tmp_path):
    import json
    from click.testing import CliRunner
    from softarm.cli import main
    run = CliRunner()
    log = tmp_path / "cam.csv"
    r = run.invoke(main, ["excite", "--signal", "multisine", "--duration", "3", "--camera",
                          "--out", str(log)])
    assert r.exit_code == 0, r.output
    side = tmp_path / "cam.json"
    meta = json.loads(side.read_text())
    meta["extra"]["rig"]["arm"]["stiffness"] = "abc"
    side.write_text(json.dumps(meta))
    r = run.invoke(main, ["validate-kinematics", str(log)])
    assert r.exit_code == 1
    assert "sidecar is not valid" in r.output and "stiffness" in r.output
    assert "Traceback" not in r.output


@pytest.mark.parametrize("args, said", [
    (["--offset", "900"], "offset + amplitude = 950 kPa is above the regulator maximum 500 kPa"),
    (["--offset", "20", "--signal", "steps"],
     "offset - amplitude = -30 kPa is below the regulator minimum 5 kPa"),
])
def test_excite_refuses_an_offset_out_of_range_in_the_unit_it_takes(tmp_path, args, said):
    # --offset and --amplitude are kPa: the refusal says kPa too (it said Pa, x1000)
    r = CliRunner().invoke(excite, args + ["--duration", "1", "--out", str(tmp_path / "x.csv")])
    assert r.exit_code != 0 and said in r.output and " Pa" not in r.output
    assert not (tmp_path / "x.csv").exists()
