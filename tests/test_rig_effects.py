"""The optional rig effects of the digital twin (regulator static errors, flow and exhaust limits,
per-actuator area, friction): off by default and then exactly the old behaviour; on, each
shows its documented static or dynamic signature."""

import dataclasses
import math

import numpy as np
import pytest

from softarm.twin.actuation import P_ATM, Actuator, Regulator
from softarm.model.payloads import Payload
from softarm.twin.plant import NX, RigModel, plant_rhs, plant_workspace, static_equilibrium
from softarm.twin.simulation import simulate_open_loop

FS = 0.5e6


def _rig(**reg):
    # the idealised rig: every effect off, so each test turns on only its own
    base = RigModel.preset("paper-rig-idealised")
    return base.replace(regulator=dataclasses.replace(base.regulator, **reg))


def _hold(rig, p, seconds=0.6, seed=0):
    """Settled true pressures (3,) under constant commands p (3,)."""
    t = np.arange(int(seconds * 1000)) * 1e-3
    res = simulate_open_loop(rig, t, np.tile(p, (t.size, 1)), seed=seed,
                             initial_pressure=np.asarray(p, float))
    return res


def test_defaults_are_off_and_a_zero_table_changes_nothing(tmp_path):
    rig = RigModel.preset("paper-rig-idealised")
    assert not rig.regulator.has_static_errors and rig.regulator.flow_max == 0
    assert rig.actuator.is_nominal
    # writing the tables out explicitly with their defaults gives the same run, bit for bit
    f = tmp_path / "explicit.toml"
    rig.to_toml(f)
    assert "[actuator]" in f.read_text() and "flow_max" in f.read_text()
    again = RigModel.from_toml(f)
    t = np.arange(800) * 1e-3
    pc = 1e5 + 4e4 * np.sin(np.outer(t, [3.0, 5.0, 7.0]))
    a = simulate_open_loop(rig, t, pc, payload=Payload.loose(0.2), seed=4)
    b = simulate_open_loop(again, t, pc, payload=Payload.loose(0.2), seed=4)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.p_meas, b.p_meas)


def test_gain_and_offset_errors_as_percent_of_full_scale():
    rig = _rig(gain_error=[2.0, -1.0, 0.0], offset=[0.0, 0.5, -0.4], dead_time=0.0)
    p = np.array([1.0e5, 1.1e5, 1.2e5])
    got = _hold(rig, p).p[-1]
    set_ = _hold(RigModel.preset("paper-rig-idealised").replace(
        regulator=dataclasses.replace(rig.regulator, gain_error=(0, 0, 0), offset=(0, 0, 0))), p).p[-1]
    want = set_ * (1 + np.array([0.02, -0.01, 0.0])) + FS * np.array([0.0, 0.005, -0.004])
    assert np.allclose(got, want, rtol=0, atol=1.0)


def test_linearity_bow_is_largest_at_mid_scale():
    rig = _rig(linearity=1.0, dead_time=0.0)
    base = _rig(dead_time=0.0)
    dev = np.array([_hold(rig, np.full(3, f * FS)).p[-1, 0] - _hold(base, np.full(3, f * FS)).p[-1, 0]
                    for f in (0.1, 0.25, 0.4)])
    # + 1 % FS sin(pi p / FS): 5 kPa at mid-scale, less towards the ends (the arm reaches
    # its length limit above ~0.45 FS, so the bow is sampled on its rising side)
    want = 0.01 * FS * np.sin(np.pi * np.array([0.1, 0.25, 0.4]))
    assert np.allclose(dev, want, atol=60.0)


def test_hysteresis_band_separates_rising_and_falling_setpoints():
    rig = _rig(hysteresis=1.0, dead_time=0.0)       # 1 % FS = 5 kPa full width
    t = np.arange(3000) * 1e-3
    up_down = np.interp(t, [0, 1.0, 2.0, 3.0], [50e3, 300e3, 300e3, 50e3])
    pc = np.column_stack([up_down] * 3)
    res = simulate_open_loop(rig, t, pc, seed=0, initial_pressure=np.full(3, 50e3))
    ideal = simulate_open_loop(_rig(dead_time=0.0), t, pc, seed=0, initial_pressure=np.full(3, 50e3))
    k_up, k_dn = int(0.6 * 1000), int(2.4 * 1000)    # both pass 200 kPa, one rising, one falling
    lag_up = ideal.p[k_up, 0] - res.p[k_up, 0]
    lag_dn = res.p[k_dn, 0] - ideal.p[k_dn, 0]
    assert lag_up == pytest.approx(2.5e3, abs=150) and lag_dn == pytest.approx(2.5e3, abs=150)
    # and a reversal inside the band does not move the output (sensitivity)
    wiggle = 150e3 + 1e3 * np.sin(2 * np.pi * 2 * t)
    r2 = simulate_open_loop(rig, t, np.column_stack([wiggle] * 3), seed=0,
                            initial_pressure=np.full(3, 150e3))
    assert np.ptp(r2.p[1000:, 0]) < 300.0


def test_repeatability_wanders_with_its_std_and_correlation_time():
    rig = _rig(repeatability=0.5, repeatability_time=0.2, dead_time=0.0, time_constant=1e-3)
    t = np.arange(40000) * 1e-3
    p = np.full((t.size, 3), 2e5)
    res = simulate_open_loop(rig, t, p, seed=3, initial_pressure=p[0])
    e = res.p[:, 0] - res.p_set[:, 0]
    sig = 0.5 * 0.005 * FS                     # +-0.5 % FS as 2 sigma
    assert np.std(e) == pytest.approx(sig, rel=0.3)
    lag = 200
    rho = np.corrcoef(e[:-lag], e[lag:])[0, 1]
    assert rho == pytest.approx(math.exp(-1.0), abs=0.2)
    # seeded: the same seed repeats, another differs; the sensor noise stream is unchanged
    again = simulate_open_loop(rig, t[:2000], p[:2000], seed=3, initial_pressure=p[0])
    assert np.array_equal(again.p, res.p[:2000])
    other = simulate_open_loop(rig, t[:2000], p[:2000], seed=4, initial_pressure=p[0])
    assert not np.array_equal(other.p, res.p[:2000])


def test_flow_limit_caps_the_pressure_slew_by_the_chamber_volume():
    qmax = 2e-5                                 # 1.2 L/min ANR: a restrictive line
    rig = _rig(flow_max=qmax, dead_time=0.0, time_constant=0.01)
    arm, act = rig.arm, rig.actuator
    t = np.arange(400) * 1e-3
    pc = np.zeros((t.size, 3))
    pc[:] = [50e3, 300e3, 300e3]
    res = simulate_open_loop(rig, t, pc, seed=0, initial_pressure=np.full(3, 50e3))
    rate = np.diff(res.p[:, 1]) / 1e-3
    v = act.dead_volume + arm.piston_area * (arm.length0 + res.q[:-1, 1])
    bound = P_ATM * qmax / v
    assert np.all(rate <= bound * 1.0001)
    assert rate.max() > 0.9 * bound.min()       # it is the binding limit
    # without the limit the same step rises many times faster
    fast = simulate_open_loop(_rig(dead_time=0.0, time_constant=0.01), t, pc, seed=0,
                              initial_pressure=np.full(3, 50e3))
    assert fast.p[20, 1] - 50e3 > 5 * (res.p[20, 1] - 50e3)


def test_flow_model_pressure_drops_as_the_chamber_grows():
    rig = _rig(flow_max=3.3e-3)
    x = np.zeros(NX)
    x[9:12] = 1e5
    x[3:6] = [0.05, 0.0, -0.05]                 # actuator 1 extending, 3 shortening
    dx = np.zeros(NX)
    plant_rhs(rig.arm.vector, rig.regulator.vector, rig.actuator.vector, Payload.none().vector,
              x, np.full(3, 1e5), np.zeros(3), dx, plant_workspace())
    a = rig.arm.piston_area
    v = rig.actuator.dead_volume + a * rig.arm.length0
    assert dx[9] == pytest.approx(-(1e5 + P_ATM) * a * 0.05 / v, rel=1e-12)
    assert dx[10] == 0.0 and dx[11] == pytest.approx(-dx[9], rel=1e-12)


def _iso6358(c, b, p):
    """Independent statement of the ISO 6358 exhaust flow [m^3/s ANR] from gauge p [Pa]."""
    p1 = p + P_ATM
    r = P_ATM / p1
    return c * p1 * (1.0 if r <= b else math.sqrt(max(0.0, 1.0 - ((r - b) / (1 - b)) ** 2)))


def _rate(rig, p, p_set, qd=0.0):
    x = np.zeros(NX)
    x[9:12] = p
    x[3:6] = qd
    dx = np.zeros(NX)
    plant_rhs(rig.arm.vector, rig.regulator.vector, rig.actuator.vector, Payload.none().vector,
              x, np.full(3, p_set, dtype=float), np.zeros(3), dx, plant_workspace())
    return dx[9:12]


@pytest.mark.parametrize("p", [2e3, 2e4, 8e4, 3e5])
def test_exhaust_conductance_limits_venting_by_the_iso6358_flow(p):
    c, b, tp = 1e-9, 0.3, 0.02
    rig = _rig(exhaust_conductance=c, critical_ratio=b, time_constant=tp)
    v = rig.actuator.dead_volume + rig.arm.piston_area * rig.arm.length0
    demand = v * (0.0 - p) / tp                      # what the pure lag would vent [Pa m^3/s]
    cap = P_ATM * _iso6358(c, b, p)
    expected = -cap * math.tanh(-demand / cap) / v   # smooth saturation at the orifice's flow
    assert _rate(rig, p, 0.0)[0] == pytest.approx(expected, rel=1e-12)
    # a deep vent is orifice-limited: far slower than the lag alone near atmospheric pressure
    lag = _rate(_rig(time_constant=tp), p, 0.0)[0]
    if p <= 2e4:
        assert abs(expected) < 0.6 * abs(lag)
    # filling is not the exhaust's business: the same rate as without it
    assert _rate(rig, p, p + 5e4)[0] == _rate(_rig(time_constant=tp), p, p + 5e4)[0]


def test_exhaust_vents_slower_near_atmosphere_and_monotonically():
    rig = _rig(exhaust_conductance=5e-10, time_constant=0.01, dead_time=0.0)
    t = np.arange(1500) * 1e-3
    pc = np.zeros((t.size, 3))
    pc[:] = [5e3, 5e3, 3e5]
    res = simulate_open_loop(rig, t, pc, seed=0, initial_pressure=np.full(3, 3e5))
    free = simulate_open_loop(_rig(time_constant=0.01, dead_time=0.0), t, pc, seed=0,
                              initial_pressure=np.full(3, 3e5))
    assert np.all(np.isfinite(res.p))
    # the lag alone is down to the setpoint in 0.1 s; through the orifice it is still venting
    assert free.p[100, 0] < 6e3 < 2e4 < res.p[100, 0]
    fall = -np.diff(res.p[:, 0])
    assert np.all(fall > -1e-6)                      # monotone vent, no overshoot
    # its rate falls with the chamber pressure (subsonic flow as P1 -> P_atm)
    assert fall[800] < fall[200] < fall[20]


def test_exhaust_off_is_bit_for_bit_the_flow_limited_model():
    # the pre-exhaust model, written out: V dP/dt = s tanh(V (p_set - p)/tau / s)
    # - (p + P_atm) A dl/dt with s = P_atm q_max
    qmax, tp = 3.3e-3, 0.03
    rig = _rig(flow_max=qmax, time_constant=tp)
    arm, act = rig.arm, rig.actuator
    a = arm.piston_area
    for p, ps, qd in ((1e5, 2e4, 0.03), (2e4, 3e5, -0.02), (4e5, 4e5, 0.01)):
        v = act.dead_volume + a * arm.length0
        s = P_ATM * qmax
        want = (s * math.tanh(v * (ps - p) / tp / s) - (p + P_ATM) * a * qd) / v
        got = _rate(rig, p, ps, qd=qd)
        assert got[0] == want, (p, ps, qd)


def test_filling_is_the_same_with_the_exhaust_on_while_the_chamber_moves():
    # with a fill limit set, the exhaust orifice changes only venting, also at dl/dt != 0
    off = _rig(flow_max=3.3e-3, time_constant=0.02)
    on = _rig(flow_max=3.3e-3, time_constant=0.02, exhaust_conductance=1e-9)
    for p, ps, qd in ((2e4, 2e5, 0.04), (1e5, 1.5e5, -0.03)):
        assert np.array_equal(_rate(on, p, ps, qd=qd), _rate(off, p, ps, qd=qd))
    assert not np.array_equal(_rate(on, 2e4, 0.0, qd=0.04), _rate(off, 2e4, 0.0, qd=0.04))


def test_area_ratio_scales_each_actuators_force():
    arm = RigModel.preset("nominal").arm
    p = np.full(3, 1e5)
    q1 = static_equilibrium(arm, p)
    q2 = static_equilibrium(arm, p, actuator=Actuator(area_ratio=(1.1, 1.0, 0.9)))
    # more force, more elongation; the straight pose is broken the right way
    assert q2[0] > q1[0] > q2[2]
    k = np.asarray(arm.stiffness)
    r = k * q2 + arm.gravity_vector(q2) - arm.piston_area * np.array([1.1, 1.0, 0.9]) * p
    assert np.max(np.abs(r)) < 1e-9


def _extra_force(rig, other, q, qd):
    """The generalised force [N] that `other`'s actuator table adds to `rig`'s plant at
    (q, qd): M (qdd_other - qdd_rig), from the plant's own RHS."""
    x = np.zeros(NX)
    x[0:3] = q
    x[3:6] = qd
    x[9:12] = 1e5
    ws = plant_workspace()
    out = []
    for r in (rig, other):
        dx = np.zeros(NX)
        plant_rhs(r.arm.vector, r.regulator.vector, r.actuator.vector, Payload.none().vector,
                  x, x[9:12], np.zeros(3), dx, ws)
        out.append(dx[3:6].copy())
    return rig.arm.mass_matrix(x[0:3]) @ (out[1] - out[0])


def test_friction_force_in_the_plant():
    rig = RigModel.preset("nominal")
    fric = rig.replace(actuator=Actuator(friction_coulomb=2.0, friction_viscous=5.0,
                                         friction_velocity=1e-3))
    qd = np.array([0.02, -0.01, 0.0])
    f = _extra_force(rig, fric, [0.01, 0.012, 0.011], qd)
    want = -(2.0 * np.tanh(qd / 1e-3) + 5.0 * qd)
    assert np.allclose(f, want, rtol=1e-9, atol=1e-9)


def test_strain_stiffening_force_in_the_plant():
    # the extra elastic force of a stiffening actuator: -K_i kappa l_i |l_i|, nothing else
    rig = RigModel.preset("nominal")
    stiff = rig.replace(actuator=Actuator(strain_stiffening=8.0))
    q = np.array([0.03, -0.012, 0.011])
    f = _extra_force(rig, stiff, q, [0.02, -0.01, 0.0])
    want = -np.asarray(rig.arm.stiffness) * 8.0 * q * np.abs(q)
    assert np.allclose(f, want, rtol=1e-9, atol=1e-9)


def test_strain_stiffened_rig_settles_where_its_elastic_law_says():
    # static signature, gravity off and equal pressures (straight arm): A p = K l (1 + kappa l)
    # has the closed-form root below; the static solver and a long open-loop run (the plant's
    # own RHS, settling through the regulator chain) both land on it
    kappa, p = 6.0, 2.0e5
    base = RigModel.preset("nominal")
    arm = base.arm.replace(gravity=[0.0, 0.0, 0.0], hysteresis_alpha=0.0)
    rig = base.replace(arm=arm, actuator=Actuator(strain_stiffening=kappa)).ideal()
    k = np.asarray(arm.stiffness)
    want = (-1.0 + np.sqrt(1.0 + 4.0 * kappa * arm.piston_area * p / k)) / (2.0 * kappa)
    lin = arm.piston_area * p / k
    assert np.all(want < 0.9 * lin)        # visibly stiffer than the linear model
    q = static_equilibrium(arm, np.full(3, p), actuator=rig.actuator)
    assert np.allclose(q, want, rtol=0, atol=1e-12)
    t = np.arange(6000) * 1e-3
    res = simulate_open_loop(rig, t, np.full((t.size, 3), p), initial_pressure=np.full(3, 5e3))
    assert res.stable
    assert np.allclose(res.q[-1], want, rtol=0, atol=1e-7)
    # and the model's own (linear) equilibrium is not where it settles
    assert np.all(np.abs(res.q[-1] - lin) > 1e-3)


def test_rest_state_of_a_strain_stiffened_rig_is_at_rest():
    # rest_state's holding pressures include the stiffening: the plant starts with zero
    # acceleration (without it they would be short by K kappa q |q|)
    from softarm.twin.plant import rest_state
    base = RigModel.preset("nominal")
    rig = base.replace(actuator=Actuator(strain_stiffening=6.0)).ideal()
    x, p0 = rest_state(rig, Payload.none(), [0.04, 0.02, 0.03])
    dx = np.zeros(NX)
    plant_rhs(rig.arm.vector, rig.regulator.vector, rig.actuator.vector, Payload.none().vector,
              x, p0, np.zeros(3), dx, plant_workspace())
    assert np.max(np.abs(dx[3:6])) < 1e-9
    x_lin, p_lin = rest_state(base.ideal(), Payload.none(), [0.04, 0.02, 0.03])
    assert np.all(p0 > p_lin + 1e3)


@pytest.mark.parametrize("kb", [-150.0, 400.0])
def test_bending_stiffness_force_is_conservative_and_bending_only(kb):
    # the extra force is -k_b (l_i - mean l): the gradient of V = k_b/2 sum (l_i - mean l)^2,
    # zero for an axial (equal) elongation
    rig = RigModel.preset("nominal")
    bent = rig.replace(actuator=Actuator(bending_stiffness=kb))
    q = np.array([0.03, -0.012, 0.011])
    f = _extra_force(rig, bent, q, [0.02, -0.01, 0.0])

    def energy(x):
        return 0.5 * kb * np.sum((x - x.mean()) ** 2)
    grad = np.array([(energy(q + 1e-6 * e) - energy(q - 1e-6 * e)) / 2e-6 for e in np.eye(3)])
    assert np.allclose(f, -grad, rtol=1e-8, atol=1e-9)
    assert np.allclose(_extra_force(rig, bent, np.full(3, 0.02), np.zeros(3)), 0.0, atol=1e-12)


def test_bending_stiffness_static_signature():
    # gravity off, hysteresis off: an equal pressure rise extends the arm as the model says; a
    # differential one bends it by K/(K + k_b) of the model's differential elongation
    kb = 250.0
    base = RigModel.preset("nominal")
    arm = base.arm.replace(gravity=[0.0, 0.0, 0.0], hysteresis_alpha=0.0,
                           stiffness=[540.0, 540.0, 540.0])
    act = Actuator(bending_stiffness=kb)
    p_axial = np.full(3, 1.5e5)
    assert np.allclose(static_equilibrium(arm, p_axial, actuator=act),
                       static_equilibrium(arm, p_axial), rtol=0, atol=1e-12)
    p_diff = np.array([2.0e5, 1.0e5, 1.2e5])
    q_lin = static_equilibrium(arm, p_diff)
    q_b = static_equilibrium(arm, p_diff, actuator=act)
    assert np.isclose(q_b.mean(), q_lin.mean(), rtol=1e-10)
    assert np.allclose(q_b - q_b.mean(), (q_lin - q_lin.mean()) * 540.0 / (540.0 + kb),
                       rtol=1e-9, atol=1e-12)
    # the plant's own dynamics settle there too (regulator chain, RK4)
    rig = base.replace(arm=arm, actuator=act).ideal()
    t = np.arange(6000) * 1e-3
    res = simulate_open_loop(rig, t, np.tile(p_diff, (t.size, 1)),
                             initial_pressure=np.full(3, 5e3))
    assert res.stable and np.allclose(res.q[-1], q_b, rtol=0, atol=1e-7)


def test_rest_state_holds_a_bent_pose_against_bending_stiffness():
    from softarm.twin.plant import rest_state
    base = RigModel.preset("nominal")
    rig = base.replace(actuator=Actuator(bending_stiffness=-120.0)).ideal()
    x, p0 = rest_state(rig, Payload.loose(0.2), [0.04, 0.02, 0.03])
    dx = np.zeros(NX)
    plant_rhs(rig.arm.vector, rig.regulator.vector, rig.actuator.vector,
              Payload.loose(0.2).vector, x, p0, np.zeros(3), dx, plant_workspace())
    assert np.max(np.abs(dx[3:6])) < 1e-9
    x0, p_lin = rest_state(base.ideal(), Payload.loose(0.2), [0.04, 0.02, 0.03])
    assert not np.allclose(p0, p_lin, rtol=1e-3)


def test_a_bending_stiffness_that_makes_the_arm_unstable_is_refused(tmp_path):
    base = RigModel.preset("nominal")                       # K = 538.18 N/m each
    base.replace(actuator=Actuator(bending_stiffness=-500.0))   # still positive: accepted
    with pytest.raises(ValueError, match="actuator.bending_stiffness = -600 N/m with stiffness"):
        base.replace(actuator=Actuator(bending_stiffness=-600.0))
    f = tmp_path / "bent.toml"
    f.write_text('base = "nominal"\n[actuator]\nbending_stiffness = -800.0\n')
    with pytest.raises(ValueError, match="bending stiffness negative|makes the bending"):
        RigModel.from_toml(f)


@pytest.mark.parametrize("table, key, value, msg", [
    ("regulator", "gain_error", [1, 2], "regulator.gain_error must be 3 finite numbers"),
    ("regulator", "hysteresis", -1.0, "regulator.hysteresis must be a number in"),
    ("regulator", "flow_max", float("nan"), "regulator.flow_max must be >= 0"),
    ("regulator", "exhaust_conductance", -1e-9, "regulator.exhaust_conductance must be in"),
    ("regulator", "critical_ratio", 1.0, "regulator.critical_ratio must be a number in"),
    ("actuator", "area_ratio", [1.0, 0.0, 1.0], "actuator.area_ratio must be > 0"),
    ("actuator", "friction_coulomb", -2.0, "actuator.friction_coulomb must be a finite number >= 0"),
    ("actuator", "strain_stiffening", -1.0, "actuator.strain_stiffening must be a finite number >= 0"),
    ("actuator", "bending_stiffness", "x", "actuator.bending_stiffness"),
])
def test_bad_effect_values_name_the_field(tmp_path, table, key, value, msg):
    import tomli_w
    f = tmp_path / "bad.toml"
    f.write_text(tomli_w.dumps({table: {key: value}}))
    with pytest.raises(ValueError, match=msg):
        RigModel.from_toml(f)
