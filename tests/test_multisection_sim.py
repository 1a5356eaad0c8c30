"""The simulated N-section rig: rig files, plant kernels, closed loop (softarm.twin.multisection_sim)."""

import numpy as np
import pytest

from softarm import Arm
from softarm.twin.actuation import Actuator, Regulator
from softarm.control.multisection import MultiSectionAP, MultiSectionPDFL
from softarm.model.multisection import MultiSectionArm
from softarm.model.multisection_references import FigureEight3D
from softarm.twin.multisection_sim import (MultiSectionRig, load_multisection_rig, plant_rhs_n,
                                           plant_workspace_n, point_state, rest_state,
                                           simulate_multisection)
from softarm.model.payloads import Payload
from softarm.twin.plant import plant_rhs, plant_workspace
from softarm.model.references import Circle
from softarm.twin.sensing import (Encoder, PressureSensor, VelocityFilter, encoder_counts,
                                  encoder_elongations, pressure_reading)

RIG = MultiSectionRig.preset("two-section")
NOMINAL = MultiSectionRig.preset("two-section-nominal")


# ------------------------------------------------------------------ rig files
def test_presets_and_round_trip(tmp_path):
    assert RIG.n_sections == 2 and RIG.name == "two-section"
    s1, s2 = RIG.arm.sections
    assert s1.stiffness == (559.7, 522.0, 543.6) and s2.length0 == 0.12
    assert RIG.regulator.time_constant == 0.03
    path = tmp_path / "mine.toml"
    RIG.to_toml(path)
    back = MultiSectionRig.from_toml(path)
    assert back.arm.sections == RIG.arm.sections
    assert back.regulator == RIG.regulator and back.limits == RIG.limits
    assert back.encoder == RIG.encoder and back.velocity_filter == RIG.velocity_filter
    assert back.pressure_sensor == RIG.pressure_sensor
    assert RIG.pressure_sensor == PressureSensor(noise_std=500.0, resolution=0.5e6 / 4096)
    assert NOMINAL.pressure_sensor == PressureSensor(noise_std=0.0, resolution=0.0)
    # a file without the table gets the one-section rig's default monitor
    assert _rig("[[section]]\n").pressure_sensor == PressureSensor()
    assert RIG.encoder.pulses_per_rev == 600 and NOMINAL.encoder.pulses_per_rev == 0
    assert load_multisection_rig(str(path)).arm.sections == RIG.arm.sections
    assert load_multisection_rig("two-section-nominal").arm.sections[0] == Arm.paper()


def _rig(text):
    return MultiSectionRig.from_text(text, source="r.toml")


def test_sections_take_missing_keys_from_the_paper_section():
    rig = _rig("[[section]]\nmass = 1.0\n[[section]]\nlength0 = 0.1\n")
    assert rig.arm.sections[0] == Arm.paper().replace(mass=1.0)
    assert rig.arm.sections[1] == Arm.paper().replace(length0=0.1)


@pytest.mark.parametrize("text,match", [
    ("[[section]]\n[[section]]\nlenght0 = 0.1\n",
     r"r.toml \[\[section\]\] 2: unknown Arm key\(s\) 'lenght0' \(did you mean 'length0'\?\)"),
    ("[[section]]\nmass = -1.0\n", r"r.toml \[\[section\]\] 1: .*mass"),
    ("[[section]]\nstiffness = 'stiff'\n", r"r.toml \[\[section\]\] 1: .*stiffness"),
    ("[[section]]\n[[section]]\ngravity = [0.0, 0.0, -9.81]\n",
     r"r.toml: all sections must share one base-frame gravity .* section 2 has"),
    ("mass = 1.0\n[[section]]\n", r"unknown key\(s\) or table\(s\) 'mass' \(arm keys go inside"),
    ("[[section]]\n[camera]\nrate_hz = 16.0\n", r"unknown key\(s\) or table\(s\) 'camera'"),
    ("[[section]]\n[encoder]\npulses_per_rev = 1.5\n", r"r.toml \[encoder\].*pulses_per_rev"),
    ("name = 'x'\n", r"r.toml: an N-section rig needs \[\[section\]\] tables"),
    ("section = 3\n", r"section must be an array of tables"),
    ("[[section]]\n[regulator]\ntime_constant = -1.0\n", r"r.toml \[regulator\].*time_constant"),
    ("[[section]]\n[regulator]\nhysteresis = 0.5\n", r"r.toml: the N-section rig models"),
    ("[[section]]\n[regulator]\nflow_max = 1e-3\n",
     r"r.toml: the N-section rig models.*flow_max"),
    ("[[section]]\n[regulator]\nexhaust_conductance = 1e-9\n",
     r"r.toml: the N-section rig models.*exhaust_conductance to 0"),
    ("[[section]]\n[pressure_sensor]\nnoise_std = -1.0\n", r"r.toml \[pressure_sensor\].*noise_std"),
    ("[[section]]\n[pressure_sensor]\nresolution = 'fine'\n",
     r"r.toml \[pressure_sensor\].*resolution"),
    ("[[section]]\n[limits]\nelongation_max = -0.1\n", r"r.toml \[limits\].*elongation"),
])
def test_rig_file_errors_name_the_section_and_key(text, match):
    with pytest.raises(ValueError, match=match):
        _rig(text)


def test_rig_file_errors_files(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        MultiSectionRig.from_toml(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[section]\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        MultiSectionRig.from_toml(bad)
    with pytest.raises(ValueError, match="N-section preset"):
        load_multisection_rig("paper-rig")


# ------------------------------------------------------------------ kernels
def test_point_state_against_the_kinematics():
    arm = RIG.arm
    rng = np.random.default_rng(0)
    ws = plant_workspace_n(2)
    for _ in range(4):
        q, qd = rng.uniform(-0.01, 0.04, 6), rng.uniform(-0.2, 0.2, 6)
        c = rng.uniform(-0.03, 0.03, 3)
        point_state(arm.vector, q, qd, c, ws)
        want = arm.transform(q) @ np.r_[c, 1.0]
        np.testing.assert_allclose(ws.pos, want[:3], rtol=0, atol=1e-15)
        h = 1e-6
        fd = np.empty((3, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            fd[:, k] = ((arm.transform(q + e) @ np.r_[c, 1.0])[:3]
                        - (arm.transform(q - e) @ np.r_[c, 1.0])[:3]) / (2 * h)
        np.testing.assert_allclose(ws.jc, fd, rtol=0, atol=1e-8)
        np.testing.assert_allclose(ws.vel, ws.jc @ qd, rtol=1e-14, atol=1e-16)
        point_state(arm.vector, q, qd, np.zeros(3), ws)
        np.testing.assert_allclose(ws.jc, arm.jacobian(q), rtol=0, atol=1e-14)


def test_plant_rhs_is_the_coupled_model():
    arm = RIG.arm
    reg = RIG.regulator.vector
    rng = np.random.default_rng(1)
    x = np.zeros(30)
    x[:6], x[6:12] = rng.uniform(0.0, 0.03, 6), rng.uniform(-0.1, 0.1, 6)
    x[12:18], x[18:24] = rng.uniform(-2, 2, 6), rng.uniform(1e4, 1e5, 6)
    pset = rng.uniform(1e4, 1e5, 6)
    dx = np.empty(30)
    plant_rhs_n(arm.vector, reg, Payload.none().vector, x, pset, dx, plant_workspace_n(2))
    tau = np.repeat([s.piston_area for s in arm.sections], 3) * x[18:24]
    np.testing.assert_array_equal(dx[:6], x[6:12])
    np.testing.assert_allclose(dx[6:12], arm.forward_dynamics(x[:6], x[6:12], tau, x[12:18]),
                               rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(dx[12:18], arm.hysteresis_rate(x[6:12], x[12:18]), rtol=1e-14)
    np.testing.assert_allclose(dx[18:24], (pset - x[18:24]) / 0.03, rtol=1e-14)
    np.testing.assert_array_equal(dx[24:], 0.0)


@pytest.mark.parametrize("payload", [Payload.none(), Payload.loose(0.5)])
def test_one_section_plant_is_the_one_section_rig(payload):
    """N = 1 against the existing one-section plant (its own payload code)."""
    arm = Arm.paper().replace(stiffness=(520.0, 540.0, 560.0))
    reg = Regulator(flow_max=0.0)
    rng = np.random.default_rng(2)
    x = np.zeros(18)
    x[:3], x[3:6], x[6:9], x[9:12] = (rng.uniform(0.0, 0.03, 3), rng.uniform(-0.1, 0.1, 3),
                                      rng.uniform(-2, 2, 3), rng.uniform(1e4, 1e5, 3))
    ms = MultiSectionArm((arm,))
    tip = ms.transform(x[:3]) @ np.r_[payload.offset, 1.0]
    x[12:15] = tip[:3] + [0.0, 0.01, 0.045]           # string taut: the force acts
    x[15:18] = rng.uniform(-0.2, 0.2, 3)
    pset = rng.uniform(1e4, 1e5, 3)
    a, b = np.empty(18), np.empty(18)
    plant_rhs(arm.vector, reg.vector, Actuator().vector, payload.vector, x, pset, np.zeros(3),
              a, plant_workspace())
    plant_rhs_n(ms.vector, reg.vector, payload.vector, x, pset, b, plant_workspace_n(1))
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
    if payload.mass:
        assert np.max(np.abs(a[15:18] - arm.gravity)) > 1.0     # the string pulls


def test_rest_state_is_static():
    pay = Payload.loose(0.2)
    x = rest_state(RIG, payload=pay)
    dx = np.empty(x.size)
    plant_rhs_n(RIG.arm.vector, RIG.regulator.vector, pay.vector, x, x[18:24], dx,
                plant_workspace_n(2))
    assert np.max(np.abs(dx)) < 1e-6
    with pytest.raises(ValueError, match="loose payloads only"):
        rest_state(RIG, payload=Payload.rigid(0.2))


# ------------------------------------------------------------------ closed loop
def _ideal(rig):
    """The nominal arm as its own rig, without hysteresis, ideal regulators."""
    secs = tuple(s.replace(hysteresis_alpha=0.0) for s in rig.arm.sections)
    return MultiSectionRig(arm=MultiSectionArm(secs), regulator=Regulator.ideal(),
                           encoder=Encoder(pulses_per_rev=0),
                           velocity_filter=VelocityFilter(cutoff_hz=0.0), name="ideal")


def test_pdfl_on_its_own_model_tracks_exactly():
    """Perfect model, ideal actuation, no saturation (rest under 30 kPa): the loop is
    e'' + k_d e' + k_p e = 0 up to the zero-order hold of the forces over a period, so the
    tracking error vanishes as dt -> 0 (and is far below the real rig's)."""
    ideal = _ideal(NOMINAL)
    ctrl = MultiSectionPDFL(ideal.arm)
    path = Circle(height=0.33, omega=1.0)
    err = {}
    for dt in (1e-3, 1e-4):
        run = simulate_multisection(ideal, ctrl, path, 1.5, dt=dt, ramp=1.0, p0=3e4)
        assert run.stable and run.saturated == 0
        err[dt] = np.max(np.linalg.norm(run.tip - run.tip_ref, axis=1))
    assert err[1e-4] < 2e-5 and err[1e-4] < err[1e-3] / 30      # [m]
    after = run.t >= 1.0
    np.testing.assert_allclose(run.tip_ref[after], path.sample(run.t[after])[0], atol=1e-9)
    real = simulate_multisection(RIG, MultiSectionPDFL(NOMINAL.arm), path, 1.5, ramp=1.0)
    assert real.stable and real.tracking_error_mm() > 1e3 * 20 * err[1e-4]


def test_ap_closed_loop_with_a_loose_payload():
    path = FigureEight3D(height=0.33, omega=3.0)
    pay = Payload.loose(0.2)
    ctrl = MultiSectionAP(NOMINAL.arm)
    run = simulate_multisection(RIG, ctrl, path, 3.0, payload=pay, ramp=1.0)
    assert run.stable and run.q.shape == (3000, 6) and run.tip.shape == (3000, 3)
    assert run.tracking_error_mm() < 30.0
    assert run.meta["dead_time_ticks"] == 5
    theta = run.meta["controller_state"]
    assert theta.shape == (12,) and not np.array_equal(theta, ctrl.initial_state())
    # the time step converges: one and four RK4 steps per period agree closely
    fine = simulate_multisection(RIG, ctrl, path, 3.0, payload=pay, ramp=1.0, substeps=4)
    assert np.max(np.abs(fine.q - run.q)) < 1e-5
    # the logged tip is the rig's forward kinematics of the logged q
    np.testing.assert_allclose(run.tip[::500], [RIG.arm.tip_position(q) for q in run.q[::500]],
                               atol=1e-14)


def test_unstable_runs_stop_with_a_reason():
    tight = MultiSectionRig(arm=RIG.arm, regulator=RIG.regulator, encoder=RIG.encoder,
                            limits=RIG.limits.__class__(elongation_max=0.02))
    run = simulate_multisection(tight, MultiSectionPDFL(NOMINAL.arm), Circle(height=0.33),
                                3.0, ramp=1.0)
    assert not run.stable and run.status == "left the elongation range"
    assert np.max(run.q) <= 0.02 and run.t.size < 3000


def test_simulation_argument_errors():
    ctrl = MultiSectionPDFL(NOMINAL.arm)
    with pytest.raises(ValueError, match="controller's model has 1 sections, the rig 2"):
        simulate_multisection(RIG, MultiSectionPDFL(Arm.paper()), Circle(), 1.0)
    with pytest.raises(TypeError, match="N-section controller"):
        from softarm.control import PDFL
        simulate_multisection(RIG, PDFL(), Circle(), 1.0)
    with pytest.raises(ValueError, match="duration must be a finite number > 0"):
        simulate_multisection(RIG, ctrl, Circle(height=0.33), -1.0)
    with pytest.raises(ValueError, match="substeps must be an integer"):
        simulate_multisection(RIG, ctrl, Circle(height=0.33), 1.0, substeps=0)
    with pytest.raises(ValueError, match="out of reach"):
        simulate_multisection(RIG, ctrl, Circle(height=0.6), 1.0)


def test_the_controller_reads_the_encoders():
    """Measured q are the one-section encoder kernels applied per section (each with its own
    actuator radius), within the quantisation of the true q."""
    run = simulate_multisection(RIG, MultiSectionAP(NOMINAL.arm), Circle(height=0.33), 1.0,
                                ramp=1.0)
    enc = RIG.encoder.vector
    counts = np.zeros(3, dtype=np.int64)
    for k in (0, 333, 999):
        for j, sec in enumerate(RIG.arm.sections):
            sl = slice(3 * j, 3 * j + 3)
            want = np.empty(3)
            encoder_counts(sec.vector, enc, np.ascontiguousarray(run.q[k, sl]), counts)
            encoder_elongations(sec.vector, enc, counts, want)
            np.testing.assert_array_equal(run.q_measured[k, sl], want)
            bound = RIG.encoder.resolution * (0.5 + sec.actuator_radius / 0.035)
            assert np.max(np.abs(run.q_measured[k, sl] - run.q[k, sl])) <= bound
    assert np.any(run.q_measured != run.q)


def test_bench_figures_are_reported():
    from softarm.twin.multisection_sim import BENCH_UNITS, bench_figures
    figs = bench_figures(quick=True)
    assert set(figs) == set(BENCH_UNITS)
    assert all(np.isfinite(v) and v > 0 for v in figs.values())
    # the loop's CPU time is one tick per control period: the figures are consistent
    assert figs["multisection_closed_loop_cpu_rtf"] == pytest.approx(
        1e3 / figs["multisection_closed_loop_tick_us"], rel=1e-9)


def test_the_plant_and_loop_are_hot_kernels():
    from softarm.twin.multisection_sim import closed_loop, rk4_step_n
    from softarm.twin.multisection_sim import chain_poses
    for kernel in (chain_poses, point_state, plant_rhs_n, rk4_step_n, closed_loop):
        assert kernel.targetoptions.get("_nrt") is False, kernel.py_func.__name__


# ------------------------------------------------------------------ pressure sensors
def _held(sensor):
    """The two-section rig with a 1 s dead time and the given monitor: for the first second the
    regulators hold the rest pressures exactly (the delay line starts full of them and the lag
    has nothing to follow), whatever the controller commands."""
    reg = Regulator(dead_time=1.0, time_constant=0.03)
    return MultiSectionRig(arm=RIG.arm, regulator=reg, encoder=RIG.encoder,
                           pressure_sensor=sensor, velocity_filter=RIG.velocity_filter,
                           limits=RIG.limits, name="held")


P_HELD = 30333.0          # [Pa], off the quantisation grids below


@pytest.mark.parametrize("std,res", [(500.0, 0.0), (0.0, 1000.0), (1000.0, 1000.0)])
def test_pressure_sensor_noise_and_resolution_on_a_held_pressure(std, res):
    rig = _held(PressureSensor(noise_std=std, resolution=res))
    run = simulate_multisection(rig, MultiSectionPDFL(NOMINAL.arm), Circle(height=0.33), 0.99,
                                ramp=1.0, p0=P_HELD, seed=3)
    assert run.stable and run.p_measured.shape == (990, 6)
    err = run.p_measured - P_HELD
    if res > 0:       # every reading on the grid
        np.testing.assert_allclose(run.p_measured / res, np.round(run.p_measured / res),
                                   rtol=0, atol=1e-9)
    if std == 0.0:    # no noise: the quantised pressure itself, every tick
        assert np.all(run.p_measured == round(P_HELD / res) * res)
        return
    # 5940 samples: the std within 4 % (its standard error is ~1 %), the mean within 4 sigma;
    # quantising adds res^2 / 12 to the variance (Sheppard; accurate for std >= res)
    want = np.sqrt(std ** 2 + res ** 2 / 12.0)
    assert np.std(err) == pytest.approx(want, rel=0.04)
    assert abs(np.mean(err)) < 4.0 * want / np.sqrt(err.size)
    # sections are independent: no correlation between two actuators' noise
    assert abs(np.corrcoef(err[:, 0], err[:, 3])[0, 1]) < 0.1
    # the readings are the one-section kernel on numpy.random.default_rng(seed)'s normals
    noise = np.random.default_rng(3).normal(0.0, std, (990, 6))
    want_k = np.empty(3)
    for k in (0, 500, 989):
        for j in range(2):
            pressure_reading(np.full(3, P_HELD), noise[k, 3 * j:3 * j + 3], res, want_k)
            np.testing.assert_array_equal(run.p_measured[k, 3 * j:3 * j + 3], want_k)


def test_pressure_noise_is_seeded_and_leaves_the_run_unchanged():
    ctrl = MultiSectionAP(NOMINAL.arm)
    path = FigureEight3D(height=0.33, omega=3.0)
    runs = [simulate_multisection(RIG, ctrl, path, 0.6, payload=Payload.loose(0.2), ramp=0.5,
                                  seed=s) for s in (11, 11, 12)]
    a, b, c = runs
    assert all(r.stable for r in runs) and a.meta["seed"] == 11
    np.testing.assert_array_equal(a.p_measured, b.p_measured)       # same seed, same run
    assert np.mean(a.p_measured != c.p_measured) > 0.9              # another seed, other noise
    for f in ("q", "q_measured", "tip", "tau", "p_cmd"):            # controllers read encoders
        np.testing.assert_array_equal(getattr(a, f), getattr(c, f))
    # the readings follow the true pressures: within a few noise std + a grid step
    assert np.max(np.abs(a.p_measured - c.p_measured)) < 2 * (6 * 500.0 + 123.0)
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        simulate_multisection(RIG, ctrl, path, 0.1, seed=-1)
