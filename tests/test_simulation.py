"""Closed-loop simulator: designed error dynamics, adaptation, refinement, divergence, paths."""

import json
import math

import numpy as np
import pytest

from softarm import Arm
from softarm.control import PDFL, AdaptivePassivity, PythonController
from softarm.model.payloads import Payload
from softarm.twin.plant import RigModel
from softarm.model.references import Circle
from softarm.twin.simulation import simulate, simulate_open_loop


def perfect_rig(arm=None):
    """Rig = nominal model, no hysteresis, ideal actuation and sensing."""
    nominal = RigModel.preset("nominal")
    arm = (arm or nominal.arm).replace(hysteresis_alpha=0.0)
    return nominal.replace(arm=arm).ideal()


def _pdfl_design_deviation(dt):
    rig = perfect_rig()
    q_circle0 = rig.arm.inverse_kinematics(Circle(omega=1.0).sample(np.zeros(1))[0][0])
    q0 = q_circle0 + np.array([0.012, -0.008, 0.004])   # start 1 cm off the reference
    res = simulate(PDFL(rig.arm), rig, Circle(omega=1.0), duration=0.4, ramp=0.0, q0=q0, dt=dt)
    assert res.stable and res.saturated.sum() == 0
    e = res.q - res.q_ref
    ed = res.qd - res.qd_ref
    w = 30.0
    predicted = (e[0] + np.outer(res.t, ed[0] + w * e[0])) * np.exp(-w * res.t)[:, None]
    scale = np.abs(e[0]).max()
    assert scale > 0.01  # a real initial error [m]
    assert np.abs(e[-1]).max() < 1e-3 * scale
    return np.abs(e - predicted).max() / scale


def test_pdfl_error_follows_designed_second_order_dynamics():
    # Perfect model: e'' + k_d e' + k_p e = 0, with k_p = w^2, k_d = 2 w (Table I: w = 30), so
    # e(t) = (e0 + (ed0 + w e0) t) exp(-w t). The law is exact in continuous time only: between
    # samples the held force does not follow the arm's own damping, whose time constant
    # M / D ~ 1 ms equals the 1 kHz period, so the sampled loop deviates by O(dt).
    dev_1khz = _pdfl_design_deviation(1e-3)
    dev_10khz = _pdfl_design_deviation(1e-4)
    assert dev_1khz < 0.03
    assert dev_10khz < 0.15 * dev_1khz     # first-order convergence to the design


def test_pdfl_error_decay_is_not_trivially_satisfied():
    # with the wrong model (rig stiffer than nominal) the designed dynamics no longer hold
    rig = perfect_rig(Arm.paper().replace(stiffness=(700.0, 700.0, 700.0)))
    q0 = Arm.paper().inverse_kinematics([0.0, 0.05, 0.19]) + 0.01
    res = simulate(PDFL(Arm.paper()), rig, Circle(omega=1.0), duration=0.4, ramp=0.0, q0=q0)
    assert np.abs(res.q[-1] - res.q_ref[-1]).max() > 1e-3


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_ap_adaptation_drives_stiffness_estimate_to_truth(sign):
    rig = perfect_rig()
    k_true = np.array(rig.arm.stiffness)
    theta0 = np.r_[0.8 * k_true, rig.arm.damping]
    ctrl = AdaptivePassivity(rig.arm, theta0=theta0)
    if sign < 0:
        # the wrong adaptation sign: the same law with -Gamma^-1 replaced by +Gamma^-1
        ctrl._params = ctrl.params.copy()
        ctrl._params[2] *= -1
        ctrl._params[3] *= -1
    res = simulate(ctrl, rig, Circle(omega=1.0), duration=15.0)
    k_hat = res.ctrl_state[:, :3]
    err0 = np.abs(k_hat[0] - k_true).max()
    err_end = np.abs(k_hat[-1] - k_true).max() if res.stable else np.inf
    if sign > 0:
        assert res.stable
        assert err_end < 0.2 * err0, f"Khat {k_hat[-1]} vs true {k_true}"
    else:
        assert not (err_end < 0.5 * err0)


def test_integrator_refinement_tip_error_below_10um():
    kw = dict(payload=Payload.loose(0.5), duration=6.0)
    a = simulate(AdaptivePassivity(), "paper-rig-idealised", Circle(omega=3.0), substeps=1, **kw)
    b = simulate(AdaptivePassivity(), "paper-rig-idealised", Circle(omega=3.0), substeps=8, **kw)
    diff = np.abs(a.tip_true - b.tip_true).max()
    assert diff < 10e-6, f"tip differs by {diff * 1e6:.3f} um between dt and dt/8"


def test_integrator_refinement_on_the_twin():
    """The twin's Coulomb friction (1.2 N, tanh at 1 mm/s) is stiff near rest: the 1 ms step is
    off by ~90 um at the tip against the converged solution (8 vs 32 substeps agree to 0.01 um,
    2 substeps are within 8 um), and the study's statistic by far less than its reporting
    precision (0.01 mm): 13.0100 vs 13.0089 mm."""
    kw = dict(payload=Payload.loose(0.5), duration=6.0)
    a = simulate(AdaptivePassivity(), "paper-rig", Circle(omega=3.0), substeps=1, **kw)
    b = simulate(AdaptivePassivity(), "paper-rig", Circle(omega=3.0), substeps=8, **kw)
    c = simulate(AdaptivePassivity(), "paper-rig", Circle(omega=3.0), substeps=32, **kw)
    assert np.abs(b.tip_true - c.tip_true).max() < 0.1e-6          # converged
    assert np.abs(a.tip_true - c.tip_true).max() < 150e-6
    ma, mb = a.metrics()["mean_task_mm"], b.metrics()["mean_task_mm"]
    assert abs(ma - mb) < 1e-3 * mb


class PythonPDFL(PythonController):
    """Eq. 12 written again in plain Python with the Arm methods."""

    name = "PDFL"

    def __init__(self, model, k_p=900.0, k_d=60.0):
        super().__init__(model)
        self.k_p, self.k_d = k_p, k_d

    def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref):
        m = self.model
        tp = qdd_ref - self.k_d * (qd - qd_ref) - self.k_p * (q - q_ref)
        return (m.mass_matrix(q) @ tp + m.coriolis_matrix(q, qd) @ qd
                + np.asarray(m.damping) * qd + np.asarray(m.stiffness) * q + m.gravity_vector(q))


def test_python_controller_path_matches_compiled():
    model = RigModel.preset("nominal").arm
    kw = dict(payload=Payload.loose(0.2), duration=1.5, seed=3)
    a = simulate(PDFL(model), "paper-rig", Circle(omega=3.0), **kw)
    b = simulate(PythonPDFL(model), "paper-rig", Circle(omega=3.0), **kw)
    assert b.meta["compiled"] is False and a.meta["compiled"] is True
    np.testing.assert_allclose(b.q, a.q, atol=1e-9)
    np.testing.assert_allclose(b.tau, a.tau, atol=1e-6)


class PythonAP(PythonController):
    """The compiled AP law called from Python, its 6-entry state left unnamed (a user's
    controller need not name its state; `softarm bench` does this)."""

    def __init__(self, model):
        super().__init__(model)
        self._ap = AdaptivePassivity(model)

    def initial_state(self):
        return self._ap.initial_state()

    def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref):
        return self._ap.step(state, t, dt, q, qd, q_ref, qd_ref, qdd_ref)


def test_python_controller_with_an_unnamed_state_runs_and_logs_it(tmp_path):
    model = RigModel.preset("nominal").arm
    kw = dict(duration=3.2, seed=1)      # past the metrics' 3 s transient: save() has stats
    a = simulate(AdaptivePassivity(model), "paper-rig", Circle(omega=1.0), **kw)
    b = simulate(PythonAP(model), "paper-rig", Circle(omega=1.0), **kw)
    # the state is kept, its columns named state_1..6 (the controller gave no names)
    assert b.ctrl_state.shape == a.ctrl_state.shape == (b.t.size, 6)
    assert b.ctrl_state_names == tuple(f"state_{j}" for j in range(1, 7))
    np.testing.assert_allclose(b.ctrl_state, a.ctrl_state, rtol=1e-9, atol=1e-12)
    from softarm.io.logs import ExperimentLog
    log = ExperimentLog.read(b.save(tmp_path, log_precision="float64")["log"])
    np.testing.assert_array_equal(log.data["state_6"].to_numpy(), b.ctrl_state[:, 5])


def test_divergence_stops_with_message_and_keeps_partial_log(tmp_path):
    class FullPressure(PythonController):
        """Commands the maximum force for ever: the actuators run out of their range."""

        def step(self, state, t, dt, q, qd, q_ref, qd_ref, qdd_ref):
            return np.full(3, 1e4)

    from softarm.twin.plant import Limits
    rig = RigModel.preset("paper-rig")
    rig = rig.replace(limits=Limits(elongation_max=0.08))
    res = simulate(FullPressure(Arm.paper()), rig, duration=10.0)
    assert not res.stable
    assert res.t.size < 10000
    assert "unstable" in res.message and "t =" in res.message
    with pytest.warns(RuntimeWarning, match="no samples after"):
        files = res.save(tmp_path, log_format="csv")   # a 0.1 s run: NaN statistics, said so
    lines = files["csv"].read_text().splitlines()
    assert len(lines) == res.t.size + 1          # header + every tick up to the stop
    metrics = json.loads(files["metrics"].read_text())
    assert metrics["stable"] is False


def test_nan_controller_output_is_reported():
    class Broken(PythonController):
        def step(self, state, t, dt, *args):
            return np.full(3, np.nan) if t > 0.1 else np.full(3, 5.0)

    res = simulate(Broken(Arm.paper()), "paper-rig", duration=1.0)
    assert not res.stable and "controller output not finite" in res.message
    assert res.t[-1] == pytest.approx(0.101, abs=1e-9)


def test_deterministic_given_seed_and_seed_matters():
    kw = dict(payload=Payload.loose(0.2), duration=1.0)
    a = simulate(AdaptivePassivity(), "paper-rig", seed=5, **kw)
    b = simulate(AdaptivePassivity(), "paper-rig", seed=5, **kw)
    c = simulate(AdaptivePassivity(), "paper-rig", seed=6, **kw)
    assert np.array_equal(a.q, b.q)
    assert not np.array_equal(a.q, c.q)
    assert a.meta["seed"] == 5


def test_loose_payload_swings_relative_to_the_plate():
    res = simulate(AdaptivePassivity(), "paper-rig", Circle(omega=3.0),
                   payload=Payload.loose(0.5), duration=5.0)
    # attachment point from kinematics of the true q
    from softarm.model.kinematics import point_jacobian
    arm = RigModel.preset("paper-rig").arm
    c = np.array(Payload.loose(0.5).offset)
    rel = []
    for q, xp in zip(res.q[::50], res.payload_pos[::50]):
        pos, jq = np.empty(3), np.empty((3, 3))
        point_jacobian(arm.vector, np.ascontiguousarray(q), c, pos, jq)
        rel.append(xp - pos)
    rel = np.array(rel)
    angle = np.degrees(np.arctan2(np.hypot(rel[:, 0], rel[:, 1]), rel[:, 2]))
    assert angle.max() - angle.min() > 1.0     # it swings (degrees)
    assert np.all(np.linalg.norm(rel, axis=1) < 0.06)


def test_open_loop_rest_matches_static_equilibrium_with_payload():
    from softarm.twin.plant import static_equilibrium
    # the idealised rig: the twin's friction and valve errors move the rest point by design
    rig = RigModel.preset("paper-rig-idealised")
    rig = rig.replace(arm=rig.arm.replace(hysteresis_alpha=0.0))
    t = np.arange(4000) * 1e-3
    p = np.tile([80e3, 60e3, 70e3], (t.size, 1))
    pay = Payload.loose(0.5)
    res = simulate_open_loop(rig, t, p, payload=pay, initial_pressure=[5e3, 5e3, 5e3])
    # the regulators quantise the setpoint; compare with the equilibrium at those pressures
    q_eq = static_equilibrium(rig.arm, res.p_set[-1], pay)
    np.testing.assert_allclose(res.q[-1], q_eq, atol=2e-6)


def test_result_to_pandas_and_plot(tmp_path):
    res = simulate(AdaptivePassivity(), "paper-rig", duration=1.0)
    df = res.to_pandas()
    assert len(df) == 1000 and {"t", "q_1", "tip_meas_3", "Khat_2"} <= set(df.columns)
    fig = res.plot()
    fig.savefig(tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 10000


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="duration must be > 0"):
        simulate(PDFL(), duration=-1)
    with pytest.raises(ValueError, match="unknown rig preset|must be a preset"):
        simulate(PDFL(), rig="no-such-rig")
    with pytest.raises(ValueError, match="payload_kg must be >= 0"):
        Payload.loose(-0.2)
    with pytest.raises(ValueError, match="unreachable"):
        simulate(PDFL(), path=Circle(radius=0.02, height=0.001), duration=0.1)


def test_open_loop_inputs_are_checked():
    t = np.arange(10) * 1e-3
    p = np.full((10, 3), 5e4)
    with pytest.raises(ValueError, match="disturbance must have shape"):
        simulate_open_loop("paper-rig", t, p, disturbance=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="substeps must be an integer"):
        simulate_open_loop("paper-rig", t, p, substeps=0)


def test_reference_starts_at_the_first_measured_pose():
    res = simulate(PDFL(), "paper-rig", payload=Payload.loose(0.5), duration=0.2)
    np.testing.assert_allclose(res.q_ref[0], res.q_meas[0], atol=1e-15)
    assert np.abs(res.q_meas[0] - res.q[0]).max() < 2e-5   # within the encoder quantisation


def test_pdfl_runs_away_when_the_rig_pushes_harder_than_its_model_ap_adapts():
    # PDFL feeds back +K_nom q; with (A_rig / A_nom) K_nom > K_rig + M k_p the loop's net
    # stiffness is negative (README, "The study, simulated"). AP's Khat adapts that term.
    base = RigModel.preset("paper-rig")
    nominal = RigModel.preset("nominal").arm
    rig = base.replace(arm=base.arm.replace(piston_area=1.2 * nominal.piston_area))
    kw = dict(payload=Payload.loose(0.5), duration=12.0, seed=0)
    pdfl = simulate(PDFL(nominal), rig, Circle(omega=3.0), **kw)
    ap = simulate(AdaptivePassivity(nominal), rig, Circle(omega=3.0), **kw)
    assert not pdfl.stable and "elongation outside its physical range" in pdfl.message
    assert ap.stable and ap.metrics()["mean_task_mm"] < 15.0
    # with the model's own area PDFL is stable on the same rig
    ok = simulate(PDFL(nominal), base.replace(arm=base.arm.replace(
        piston_area=nominal.piston_area)), Circle(omega=3.0), **kw)
    assert ok.stable
