"""The shared tick's stages, each against an independent statement of what it must do.

These also kill the mutations a mutation check found surviving the rest of the suite: the
velocity-filter gain without 2 pi, the rigid payload without its inertia, a wrong D-hat
regressor, a Bouc-Wen law driven by q instead of qd, and a policy that ignores a sample gap.
"""

import dataclasses
import math

import numpy as np
import pytest

import reference_model as ref
from softarm.control import AdaptivePassivity
from softarm.model.payloads import Payload
from softarm.twin.plant import NX, RigModel, plant_rhs, plant_workspace
from softarm.model.references import Circle
from softarm.rig.base import Sample
from softarm.rig.policy import TrackingPolicy
from softarm.twin.sensing import velocity_update
from softarm.twin.simulation import simulate, simulate_open_loop


def test_velocity_filter_is_3_db_down_at_its_cutoff():
    rig = RigModel.preset("paper-rig")
    fc, dt = rig.velocity_filter.cutoff_hz, 1e-3
    alpha = rig.sensing.alpha(dt)
    t = np.arange(4000) * dt

    def gain(f):
        q = 1e-3 * np.sin(2 * np.pi * f * t)
        qp, qd, out = np.zeros(3), np.zeros(3), []
        for k in range(t.size):
            velocity_update(alpha, np.full(3, q[k]), qp, qd, k == 0)
            out.append(qd[0])
        out = np.array(out[2000:])
        return (out.max() - out.min()) / 2 / (1e-3 * 2 * np.pi * f)

    # the discrete filter, alpha (1 - z^-1) / dt / (1 - (1 - alpha) z^-1), written out
    w = 2 * np.pi * fc * dt
    z1 = np.exp(-1j * w)
    exact = abs(alpha[1] * (1 - z1) / dt / (1 - (1 - alpha[1]) * z1)) / (2 * np.pi * fc)
    assert gain(fc) == pytest.approx(exact, rel=0.01)
    # which is the first-order low-pass's -3 dB at f_c, up to the 1 kHz discretisation
    assert gain(fc) == pytest.approx(1 / math.sqrt(2), rel=0.07)
    assert gain(fc / 10) == pytest.approx(1.0, rel=0.02)


def _jc_fd(arm, q, c, eps=1e-7):
    """Jacobian (3, 3) of the end-plate point c by central differences of Arm.transform."""
    def point(qq):
        t = arm.transform(qq, 1.0)
        return t[:3, :3] @ c + t[:3, 3]
    return np.column_stack([(point(q + eps * e) - point(q - eps * e)) / (2 * eps)
                            for e in np.eye(3)])


def test_rigid_payload_adds_its_inertia_through_the_point_jacobian():
    """At rest (qd = 0) M_tot qdd = A p - K q - G(q) - h + Jc^T m g with
    M_tot = M + m Jc^T Jc, Jc written independently by finite differences of the pose."""
    rig = RigModel.preset("nominal")
    pay = Payload.rigid(0.5)
    arm = rig.arm
    q = np.array([0.02, 0.035, 0.01])
    x = np.zeros(NX)
    x[0:3] = q
    x[6:9] = [0.3, -0.2, 0.1]
    x[9:12] = [1.2e5, 0.9e5, 1.0e5]
    dx = np.zeros(NX)
    plant_rhs(arm.vector, rig.regulator.vector, rig.actuator.vector, pay.vector, x, x[9:12],
              np.zeros(3), dx, plant_workspace())
    jc = _jc_fd(arm, q, np.asarray(pay.offset, float))
    m_tot = ref.mass_matrix(arm, q) + pay.mass * jc.T @ jc
    rhs = (arm.piston_area * x[9:12] - np.asarray(arm.stiffness) * q - ref.gravity_vector(arm, q)
           - x[6:9] + jc.T @ (pay.mass * np.asarray(arm.gravity)))
    assert np.allclose(dx[3:6], np.linalg.solve(m_tot, rhs), rtol=1e-6, atol=1e-9)


def _perfect_rig(**arm):
    base = RigModel.preset("nominal").ideal()
    return base.replace(arm=base.arm.replace(hysteresis_alpha=0.0, **arm))


def test_adaptive_passivity_storage_function_never_grows():
    """On a perfect model (C included, ideal sensors and valves, no hysteresis) Eqs. 13-16 give
    dV/dt = -k_g |r|^2 <= 0 for V = 1/2 r^T M r + 1/2 (thetahat - theta)^T Gamma (...).
    A wrong regressor (D-hat driven by anything but v) or a flipped update breaks it."""
    rig = _perfect_rig(stiffness=[620.0, 480.0, 560.0], damping=[100.0, 160.0, 120.0])
    model = RigModel.preset("nominal").arm.replace(hysteresis_alpha=0.0)
    ctrl = AdaptivePassivity(model, coriolis=True, Gamma_K=1e-5, Gamma_D=1e-3)
    res = simulate(ctrl, rig, Circle(omega=3.0), duration=4.0, q0=[0.02, 0.02, 0.02], seed=0)
    assert res.stable
    lam = ctrl.Lambda
    e = res.q - res.q_ref
    v = res.qd_ref - lam * e
    r = res.qd - v
    theta = np.r_[rig.arm.stiffness, rig.arm.damping]
    gam = np.r_[[ctrl.Gamma_K] * 3, [ctrl.Gamma_D] * 3]
    # ctrl_state row k is the estimate after tick k's update, used by tick k + 1's force
    th = np.vstack([ctrl.initial_state(), res.ctrl_state[:-1]]) - theta
    vv = np.array([0.5 * r[k] @ rig.arm.mass_matrix(res.q[k]) @ r[k] for k in range(0, r.shape[0], 10)])
    vv += 0.5 * np.sum(gam * th[::10] ** 2, axis=1)
    assert vv[-1] < 0.97 * vv[0]
    # non-increasing up to the sampled-data error of the 1 kHz loop
    assert np.max(np.diff(vv)) < 1e-3 * vv[0]


def test_plant_hysteresis_follows_bouc_wen_driven_by_the_rate():
    """h(t) in a closed-loop run equals an independent integration of
    hdot = qd (alpha - (beta sgn(qd h) + gamma)|h|) driven by the logged qd (MODEL.md: the
    paper's Eq. 11 writes q where qd is meant)."""
    rig = RigModel.preset("nominal").ideal()
    res = simulate(AdaptivePassivity(rig.arm), rig, Circle(omega=3.0), duration=3.0, seed=0)
    a, b, g = rig.arm.hysteresis_alpha, rig.arm.hysteresis_beta, rig.arm.hysteresis_gamma
    t = res.t
    fine = 10
    tt = np.linspace(t[0], t[-1], (t.size - 1) * fine + 1)
    qd = np.column_stack([np.interp(tt, t, res.qd[:, i]) for i in range(3)])
    h = res.h[0].copy()
    out = [h.copy()]
    dt = tt[1] - tt[0]
    for k in range(tt.size - 1):
        qdm = 0.5 * (qd[k] + qd[k + 1])
        h = h + dt * qdm * (a - (b * np.sign(qdm * h) + g) * np.abs(h))
        if (k + 1) % fine == 0:
            out.append(h.copy())
    out = np.array(out)
    scale = np.max(np.abs(res.h))
    assert scale > 1e-3
    assert np.max(np.abs(out - res.h)) < 0.02 * scale


def test_policy_differentiates_a_fresh_sample_over_the_gap():
    """A ramp of constant rate, with 4 samples lost: the velocity estimate after the gap stays
    at the rate (differentiated over 5 periods), instead of jumping to 5x it."""
    rig = RigModel.preset("paper-rig")
    pol = TrackingPolicy(AdaptivePassivity(), Circle(), rig, duration=1.0).prepare()
    pol.reset()
    res = rig.encoder.resolution
    rate_counts = 3                        # counts per tick on every string
    dt = pol.dt
    seq = 0
    for k in range(200):
        c = np.full(3, 1000 + rate_counts * k, dtype=np.int64)
        fresh = not (150 <= k < 154)
        if fresh:
            seq += 1 if k < 154 or k > 154 else 5
        s = Sample(t=k * dt, seq=seq if fresh else seq, counts=c, pressure=np.full(3, 5e3))
        s = dataclasses.replace(s, fresh=fresh) if hasattr(s, "__dataclass_fields__") else s
        pol.update(k * dt, s)
        if k == 154:
            after_gap = pol.qd_meas.copy()
    true_rate = rate_counts * res / dt      # the mean elongation rate [m/s]
    assert np.allclose(after_gap, true_rate, rtol=0.02)


def test_fractional_dead_time_is_the_same_in_simulator_and_identification():
    from softarm.experiments.identification import load_experiment, simulate_response
    # identification's model has no friction, area mismatch or repeatability noise
    base = RigModel.preset("paper-rig-idealised")
    rig = base.replace(regulator=dataclasses.replace(base.regulator, dead_time=2.5e-3))
    t = np.arange(1500) * 1e-3
    pc = 1e5 + 4e4 * np.sin(np.outer(t, [4.0, 6.0, 9.0]))
    ol = simulate_open_loop(rig, t, pc, seed=0)
    q = simulate_response(rig.arm, load_experiment(ol.to_log()), regulator=rig.regulator)
    assert np.max(np.abs(q - ol.q)) < 1e-12
    # and it is a delay between the whole-step ones
    lo = simulate_open_loop(base.replace(regulator=dataclasses.replace(base.regulator, dead_time=2e-3)), t, pc)
    hi = simulate_open_loop(base.replace(regulator=dataclasses.replace(base.regulator, dead_time=3e-3)), t, pc)
    mid = 0.5 * (lo.q + hi.q)
    assert np.max(np.abs(ol.q - mid)) < 0.05 * np.max(np.abs(hi.q - lo.q))


def test_adaptive_passivity_error_decays_as_designed_after_a_push():
    """With the true parameters and no adaptation, Eq. 13 with Y = [diag(q), diag(v)] leaves
    M rdot + (C + D + k_g) r = 0 (the plant's D qd against the law's D v): after a push at the
    tip, r decays as expm(-(k_g + D) M^-1 t). A D-hat regressor of qd instead of v would
    remove D from it and decay far slower."""
    from scipy.linalg import expm
    rig = _perfect_rig()
    arm = rig.arm
    ctrl = AdaptivePassivity(arm.replace(hysteresis_alpha=0.0), coriolis=True, Gamma_K=1e12,
                             Gamma_D=1e12)
    n = 1500
    f = np.zeros((n, 3))
    f[1000:1010] = [3.0, 0.0, 1.0]                       # a 10 ms push at the tip [N]
    res = simulate(ctrl, rig, Circle(omega=0.5), duration=n * 1e-3, disturbance=f, seed=0)
    v = res.qd_ref - ctrl.Lambda * (res.q - res.q_ref)
    r = res.qd - v
    k0, lag = 1012, 15
    m = arm.mass_matrix(res.q[k0])
    kd = ctrl.k_g * np.eye(3) + np.diag(arm.damping)
    want = expm(-np.linalg.solve(m, kd) * lag * 1e-3) @ r[k0]
    assert np.linalg.norm(r[k0]) > 1e-3
    assert np.allclose(r[k0 + lag], want, atol=0.1 * np.linalg.norm(r[k0]))
