"""Identification (softarm.experiments.identification): recovery, standard errors, options, output files.

Data come from `simulate_open_loop` on rigs whose arm the test sets: regulator dead time, lag
and 12-bit setpoints, quantising string encoders (13 µm counts) and noisy pressure sensors are
all on. Logs are 8-15 s long to keep the file well under a minute.
"""

import math

import numpy as np
import pytest
import scipy.signal

from softarm import Arm
from softarm.experiments.excitation import Programme, chirp
from softarm.experiments.identification import identify, load_experiment, simulate_response
from softarm.io.logs import ExperimentLog, LogFormatError
from softarm.twin.plant import RigModel
from softarm.twin.simulation import simulate_open_loop

#: identification's model has no actuator friction, area mismatch or valve repeatability, so
#: the exact-recovery tests use the idealised rig (the twin's effects are outside its class)
PAPER_RIG = RigModel.preset("paper-rig-idealised")

#: the truth for the recovery tests: per-actuator K and D of paper-rig, hysteresis and mass
#: away from the paper's values (which are the identification's default start)
TRUTH = PAPER_RIG.arm.replace(mass=1.32, hysteresis_alpha=6.0, hysteresis_beta=25.0,
                              hysteresis_gamma=-60.0)


def three_chirps(duration, offset=60e3, amplitude=45e3):
    """Phase-shifted chirps on all three actuators: bending in every direction."""
    t = np.arange(int(round(duration * 1000))) / 1000.0
    p = np.column_stack([chirp(t, 0.1, 3.0, duration, offset=offset, amplitude=amplitude,
                               phi=-90.0 + 120.0 * i) for i in range(3)])
    return t, p


def sim_log(arm, t, p, seed=0, rig=PAPER_RIG):
    res = simulate_open_loop(rig.replace(arm=arm), t, p, seed=seed)
    assert res.stable, res.message
    return res, res.to_log()


def shared_arm(base=PAPER_RIG.arm, **kw):
    return base.replace(stiffness=[545.0] * 3, damping=[125.0] * 3, **kw)


def test_model_reproduces_the_simulated_rig_exactly():
    # the identification's compiled model is the rig's plant and regulator chain, sample
    # for sample: with the true parameters the only residual left is the sensor's
    t, p = three_chirps(4.0)
    res, log = sim_log(TRUTH, t, p)
    q = simulate_response(TRUTH, load_experiment(log))
    np.testing.assert_allclose(q, res.q, rtol=0, atol=1e-12)
    q_other = simulate_response(TRUTH.replace(mass=1.2), load_experiment(log))
    assert np.max(np.abs(q_other - res.q)) > 1e-5


def test_recovers_per_actuator_parameters_from_chirps():
    t, p = three_chirps(12.0)
    _, log = sim_log(TRUTH, t, p, seed=3)
    out = identify(log, shared=False)          # starts from Arm.paper()
    assert out.diagnostics["success"]
    est = out.estimates.set_index("parameter")
    truth = {"mass": TRUTH.mass, "hysteresis_alpha": 6.0, "hysteresis_beta": 25.0,
             "hysteresis_gamma": -60.0}
    for i in range(3):
        truth[f"stiffness_{i + 1}"] = TRUTH.stiffness[i]
        truth[f"damping_{i + 1}"] = TRUTH.damping[i]
    assert set(est.index) == set(truth)
    for name, value in truth.items():
        rel = abs(est.loc[name, "estimate"] / value - 1.0)
        # stated tolerances: 0.1 % for m, K, D; 2 % for the weakly excited Bouc–Wen terms
        tol = 0.02 if name.startswith("hysteresis") else 1e-3
        assert rel < tol, (name, est.loc[name, "estimate"], value)
        assert est.loc[name, "std_error"] > 0
    # the identified Arm: estimated fields replaced, the rest from the log's rig metadata
    assert out.arm.stiffness == pytest.approx(TRUTH.stiffness, rel=1e-3)
    assert out.arm.piston_area == TRUTH.piston_area
    assert out.arm.inertia_xx == TRUTH.inertia_xx
    assert (out.fit["vaf_percent"] > 99.9).all()
    # residual = encoder quantisation only: a few µm
    assert out.diagnostics["residual_std_m"] < 6e-6


def _ar1_noise(rng, n, rho, sigma):
    e = rng.normal(0.0, sigma * math.sqrt(1.0 - rho ** 2), (n, 3))
    e[0] = rng.normal(0.0, sigma, 3)
    return scipy.signal.lfilter([1.0], [1.0, -rho], e, axis=0)


def test_standard_errors_cover_the_truth_despite_autocorrelated_noise():
    # 10 seeds x 6 parameters. Each seed draws its own truth (+-10 % about paper-rig with
    # shared K, D) and adds AR(1) encoder noise (rho = 0.9 at 1 kHz, 20 µm: string vibration)
    # on top of the quantisation. |est - true| < 2 SE holds for 95 % of pairs if the SEs are
    # right; we require >= 80 % for the HAC errors (a wrong SE formula scores far lower: the
    # white-residual one, understating by ~sqrt((1 + rho) / (1 - rho)) = 4.4, gets ~40 %,
    # which we require to stay below 70 % so that the check itself is shown to matter).
    t, p = Programme(kind="chirp", actuators=1, duration=10.0).sample()
    hits_hac, hits_iid = [], []
    names = ("mass", "stiffness", "damping", "hysteresis_alpha", "hysteresis_beta",
             "hysteresis_gamma")
    for seed in range(10):
        rng = np.random.default_rng(seed)
        f = rng.uniform(0.9, 1.1, 6)
        arm = PAPER_RIG.arm.replace(
            mass=1.25 * f[0], stiffness=[545.0 * f[1]] * 3, damping=[125.0 * f[2]] * 3,
            hysteresis_alpha=4.78 * f[3], hysteresis_beta=17.67 * f[4],
            hysteresis_gamma=-68.95 * f[5])
        _, log = sim_log(arm, t, p, seed=seed)
        data = log.data.copy()
        noise = _ar1_noise(rng, t.size, 0.9, 20e-6)
        for i in range(3):
            data[f"q_{i + 1}"] += noise[:, i]
        # start at the truth: coverage is a property of the optimum, not of the path to it
        # (convergence from afar is tested above)
        out = identify(ExperimentLog(data, log.meta), initial=arm)
        est = out.estimates.set_index("parameter")
        truth = dict(zip(names, (arm.mass, arm.stiffness[0], arm.damping[0],
                                 arm.hysteresis_alpha, arm.hysteresis_beta,
                                 arm.hysteresis_gamma)))
        for name in names:
            err = abs(est.loc[name, "estimate"] - truth[name])
            hits_hac.append(err < 2.0 * est.loc[name, "std_error"])
            hits_iid.append(err < 2.0 * est.loc[name, "std_error_iid"])
        # the residual diagnostics see the colour of the noise
        assert out.fit["lag1_autocorrelation"].min() > 0.8
    assert np.mean(hits_hac) >= 0.8, np.mean(hits_hac)
    assert np.mean(hits_iid) < 0.7, np.mean(hits_iid)


def test_hysteresis_off_explains_hysteretic_data_worse():
    arm = shared_arm(hysteresis_alpha=8.0, hysteresis_beta=20.0, hysteresis_gamma=-70.0)
    t, p = Programme(kind="chirp", actuators=1, duration=10.0).sample()
    _, log = sim_log(arm, t, p, seed=2)
    on = identify(log)
    off = identify(log, hysteresis=False)
    assert "hysteresis_alpha" not in set(off.estimates["parameter"])
    assert off.arm.hysteresis_alpha == 0.0
    assert off.cost > 10.0 * on.cost
    vaf_on = on.fit.set_index("channel").loc["q_1", "vaf_percent"]
    vaf_off = off.fit.set_index("channel").loc["q_1", "vaf_percent"]
    nrmse_on = on.fit.set_index("channel").loc["q_1", "nrmse"]
    nrmse_off = off.fit.set_index("channel").loc["q_1", "nrmse"]
    assert vaf_off < vaf_on and nrmse_off > 3.0 * nrmse_on


def test_joint_fit_of_two_logs_and_the_saved_files(tmp_path):
    arm = shared_arm(mass=1.3, hysteresis_alpha=5.5)
    logs = []
    for k, act in enumerate((1, 2)):
        t, p = Programme(kind="chirp", actuators=act, duration=8.0, band=(0.1, 3.0)).sample()
        logs.append(sim_log(arm, t, p, seed=10 + k)[1])
    out = identify(logs)
    est = out.estimates.set_index("parameter")
    assert est.loc["mass", "estimate"] == pytest.approx(1.3, rel=1e-3)
    assert est.loc["stiffness", "estimate"] == pytest.approx(545.0, rel=1e-3)
    assert est.loc["damping", "estimate"] == pytest.approx(125.0, rel=1e-3)
    assert est.loc["hysteresis_alpha", "estimate"] == pytest.approx(5.5, rel=0.02)
    assert len(out.fit) == 6 and out.fit["experiment"].nunique() == 2
    # joint is at least as informative as either log alone
    alone = identify(logs[0], initial=out.arm)
    assert est.loc["stiffness", "std_error_iid"] < alone.std_error("stiffness", "iid")
    assert list(out.estimates.columns[:4]) == ["parameter", "estimate", "std_error", "unit"]
    # the correlation is the HAC covariance normalised, and the standard errors its diagonal
    # (|r| <= 1, asserted here before, holds for any covariance: it checked nothing)
    corr, cov = out.correlation.to_numpy(), out.covariance
    sd = np.sqrt(np.diag(cov))
    np.testing.assert_allclose(corr, cov / np.outer(sd, sd), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(est["std_error"].to_numpy(), sd, rtol=1e-10)

    files = out.save(tmp_path / "ident")
    for name in ("identified.toml", "identified-rig.toml", "estimates.csv", "correlation.csv",
                 "fit.json", "identification.png", "identification-2.png", "residuals.png"):
        assert files[name].is_file() and files[name].stat().st_size > 0, name
    assert Arm.from_toml(files["identified.toml"]) == out.arm
    rig = RigModel.from_toml(files["identified.toml"])
    # an arm-only file over the default base (the twin); identified-rig.toml is the whole rig
    assert rig.arm == out.arm and rig.regulator == RigModel.preset("paper-rig").regulator
    assert RigModel.from_toml(files["identified-rig.toml"]).arm == out.arm


def test_regulator_lag_and_dead_time_are_identified():
    from softarm.twin.actuation import Regulator

    reg = Regulator(time_constant=0.045, dead_time=0.008)
    rig = PAPER_RIG.replace(regulator=reg)
    arm = shared_arm(hysteresis_alpha=0.0)
    t, p = Programme(kind="chirp", actuators=1, duration=8.0, band=(0.2, 5.0)).sample()
    _, log = sim_log(arm, t, p, seed=4, rig=rig)
    out = identify(log, regulator_lag=True, dead_time=True, hysteresis=False,
                   initial={"regulator_time_constant": 0.03, "regulator_dead_time": 0.005})
    assert out.value("regulator_time_constant") == pytest.approx(0.045, rel=0.02)
    assert out.value("regulator_dead_time") == pytest.approx(0.008, abs=5e-4)
    assert out.rig.regulator.time_constant == pytest.approx(0.045, rel=0.02)
    assert out.value("stiffness") == pytest.approx(545.0, rel=2e-3)


def test_measured_pressure_input():
    # p_meas bypasses the regulator model but carries the sensor's noise and quantisation:
    # estimates stay close, and the structured residual inflates the HAC errors over iid
    arm = shared_arm(hysteresis_alpha=0.0)
    t, p = Programme(kind="chirp", actuators=1, duration=8.0).sample()
    _, log = sim_log(arm, t, p, seed=5)
    out = identify(log, input="p_meas", hysteresis=False)
    assert out.value("stiffness") == pytest.approx(545.0, rel=5e-3)
    assert out.value("damping") == pytest.approx(125.0, rel=5e-3)
    assert out.value("mass") == pytest.approx(1.25, rel=2e-2)
    assert out.std_error("stiffness") > out.std_error("stiffness", "iid")


def test_bad_input_is_reported_by_name(tmp_path):
    t, p = Programme(kind="chirp", actuators=1, duration=1.0).sample()
    _, log = sim_log(PAPER_RIG.arm, t, p)
    no_cmd = ExperimentLog(log.data.drop(columns=["p_cmd_2"]), log.meta)
    path = no_cmd.write(tmp_path / "no_cmd.csv")[0]
    with pytest.raises(LogFormatError, match="p_cmd_2"):
        identify(path)
    with pytest.raises(FileNotFoundError, match="missing.csv"):
        identify(tmp_path / "missing.csv")
    with pytest.raises(ValueError, match="input='p_cmd'"):
        identify(log, input="p_meas", regulator_lag=True)
    jittered = log.data.copy()
    jittered.loc[100:, "t"] += 2e-4
    with pytest.raises(ValueError, match="uniformly sampled"):
        identify(ExperimentLog(jittered, log.meta))
    with pytest.raises(ValueError, match="unknown parameter"):
        identify(log, bounds={"stifness": (1.0, 2.0)})
