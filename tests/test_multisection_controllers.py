"""PDFL and adaptive passivity for N-section arms (softarm.control.multisection)."""

import numpy as np
import pytest

from softarm import Arm
from softarm.control import PDFL, AdaptivePassivity
from softarm.control.multisection import (MultiSectionAP, MultiSectionPDFL,
                                          make_multisection_controller)
from softarm.model.multisection import MultiSectionArm

ARM = Arm.paper()
NOMINAL = ARM.replace(stiffness=(520.0, 540.0, 560.0), damping=(120.0, 130.0, 140.0))
TWO = MultiSectionArm((NOMINAL, ARM.replace(length0=0.12, actuator_radius=0.02, mass=0.6,
                                            stiffness=(300.0, 310.0, 320.0))))
DT = 1e-3


def _inputs(rng, m):
    q = rng.uniform(-0.01, 0.04, m)
    qd = rng.uniform(-0.1, 0.1, m)
    qr = q + rng.uniform(-0.005, 0.005, m)
    qdr = rng.uniform(-0.1, 0.1, m)
    qddr = rng.uniform(-0.5, 0.5, m)
    return q, qd, qr, qdr, qddr


@pytest.mark.parametrize("coriolis", [True, False])
def test_pdfl_one_section_is_bit_for_bit_the_existing_law(coriolis):
    one = PDFL(NOMINAL, coriolis=coriolis)
    multi = MultiSectionPDFL(NOMINAL, coriolis=coriolis)
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = _inputs(rng, 3)
        a = one.step(one.initial_state(), 0.0, DT, *x)
        b = multi.step(multi.initial_state(), 0.0, DT, *x)
        assert np.array_equal(a, b)


@pytest.mark.parametrize("options", [{}, {"coriolis": True}, {"sigma": 0.3},
                                     {"bounds": ((530.0, 545.0), (125.0, 128.0))}])
def test_ap_one_section_is_bit_for_bit_the_existing_law(options):
    one = AdaptivePassivity(NOMINAL, **options)
    multi = MultiSectionAP(NOMINAL, **options)
    s1, s2 = one.initial_state(), multi.initial_state()
    assert multi.state_names == one.state_names
    rng = np.random.default_rng(2)
    for k in range(30):                     # the estimates evolve: compare every step
        x = _inputs(rng, 3)
        assert np.array_equal(one.step(s1, k * DT, DT, *x), multi.step(s2, k * DT, DT, *x))
        assert np.array_equal(s1, s2)
    assert not np.array_equal(s1, one.initial_state())


@pytest.mark.parametrize("coriolis", [True, False])
def test_pdfl_two_sections_is_eq12_with_the_coupled_model(coriolis):
    ctrl = MultiSectionPDFL(TWO, k_p=400.0, k_d=40.0, coriolis=coriolis)
    kk = np.concatenate([s.stiffness for s in TWO.sections])
    dd = np.concatenate([s.damping for s in TWO.sections])
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd, qr, qdr, qddr = _inputs(rng, 6)
        tau = ctrl.step(ctrl.initial_state(), 0.0, DT, q, qd, qr, qdr, qddr)
        c = TWO.coriolis_matrix(q, qd) @ qd if coriolis else 0.0
        want = (TWO.mass_matrix(q) @ (qddr - 40.0 * (qd - qdr) - 400.0 * (q - qr)) + c
                + dd * qd + kk * q + TWO.gravity_vector(q))
        np.testing.assert_allclose(tau, want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))


def test_pdfl_linearises_the_two_section_arm():
    """With the true model, the plant under PDFL has the error dynamics e'' + k_d e' + k_p e = 0
    (the N-section forward dynamics is the independent side)."""
    ctrl = MultiSectionPDFL(TWO)
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, qd, qr, qdr, qddr = _inputs(rng, 6)
        tau = ctrl.step(ctrl.initial_state(), 0.0, DT, q, qd, qr, qdr, qddr)
        qdd = TWO.forward_dynamics(q, qd, tau)
        np.testing.assert_allclose(qdd, qddr - 60.0 * (qd - qdr) - 900.0 * (q - qr),
                                   rtol=0, atol=1e-9)


@pytest.mark.parametrize("coriolis", [True, False])
def test_ap_two_sections_is_eq13_and_eq16(coriolis):
    ctrl = MultiSectionAP(TWO, Lambda=6.0, k_g=5.0, Gamma_K=2e-5, Gamma_D=3e-2,
                          coriolis=coriolis, sigma=0.1)
    state = ctrl.initial_state()
    rng = np.random.default_rng(5)
    for k in range(4):
        q, qd, qr, qdr, qddr = _inputs(rng, 6)
        th = state.copy()
        tau = ctrl.step(state, k * DT, DT, q, qd, qr, qdr, qddr)
        e, ed = q - qr, qd - qdr
        v, a = qdr - 6.0 * e, qddr - 6.0 * ed
        r = qd - v
        cv = TWO.coriolis_matrix(q, qd) @ v if coriolis else 0.0     # full Christoffel matrix
        want = (TWO.mass_matrix(q) @ a + cv + TWO.gravity_vector(q) - 5.0 * r
                + th[:6] * q + th[6:] * v)
        np.testing.assert_allclose(tau, want, rtol=1e-12, atol=1e-12 * np.max(np.abs(want)))
        gamma = np.r_[np.full(6, 2e-5), np.full(6, 3e-2)]
        y_r = np.r_[q * r, v * r]
        np.testing.assert_allclose(state, th - DT / gamma * (y_r + 0.1 * th), rtol=1e-13)


def test_ap_passivity_identity_on_two_sections():
    """True model, C kept: the closed loop is M rdot + C r + (D + k_g) r = 0 (Eq. 13's
    design identity, which gives Vdot = -r^T (D + K_G) r)."""
    ctrl = MultiSectionAP(TWO, coriolis=True)
    dd = np.concatenate([s.damping for s in TWO.sections])
    rng = np.random.default_rng(6)
    for _ in range(5):
        q, qd, qr, qdr, qddr = _inputs(rng, 6)
        tau = ctrl.step(ctrl.initial_state(), 0.0, DT, q, qd, qr, qdr, qddr)
        v, a = qdr - 8.0 * (q - qr), qddr - 8.0 * (qd - qdr)
        r = qd - v
        rdot = TWO.forward_dynamics(q, qd, tau) - a
        resid = TWO.mass_matrix(q) @ rdot + TWO.coriolis_matrix(q, qd) @ r + (dd + 8.0) * r
        assert np.max(np.abs(resid)) <= 1e-9 * np.max(np.abs(tau))


def test_interface_pressures_and_errors():
    ctrl = make_multisection_controller("ap", TWO)
    assert isinstance(ctrl, MultiSectionAP) and ctrl.n_sections == 2
    assert len(ctrl.initial_state()) == 12 and ctrl.state_names[6] == "Dhat_1"
    assert isinstance(make_multisection_controller("PDFL", TWO), MultiSectionPDFL)
    d = ctrl.describe()
    assert d["name"] == "AP" and len(d["model"]["sections"]) == 2
    a_eff = TWO.sections[0].piston_area
    p, n = ctrl.pressures(np.r_[a_eff * 1e5, -1.0, 1e6, np.full(3, 10.0)])
    assert n == 2 and p[0] == pytest.approx(1e5) and p[1] == ctrl.p_range[0]
    assert p[2] == ctrl.p_range[1]
    np.testing.assert_allclose(p[3:], 10.0 / TWO.sections[1].piston_area)
    with pytest.raises(ValueError, match=r"q must have shape \(6,\) for 2 sections"):
        ctrl.step(ctrl.initial_state(), 0.0, DT, np.zeros(3), *([np.zeros(6)] * 4))
    with pytest.raises(ValueError, match=r"state must be .* shape \(12,\)"):
        ctrl.step(np.zeros(6), 0.0, DT, *([np.zeros(6)] * 5))
    with pytest.raises(ValueError, match=r"theta0 must be 12 finite numbers"):
        MultiSectionAP(TWO, theta0=np.zeros(6))
    with pytest.raises(ValueError, match="Lambda must be > 0"):
        MultiSectionAP(TWO, Lambda=0.0)
    with pytest.raises(ValueError, match="PDFL gains must be > 0"):
        MultiSectionPDFL(TWO, k_p=-1.0)
    with pytest.raises(TypeError, match="MultiSectionArm or an Arm"):
        MultiSectionPDFL("arm")
    with pytest.raises(ValueError, match="unknown controller"):
        make_multisection_controller("pid", TWO)


def test_the_laws_are_hot_kernels():
    """Compiled without numba's runtime: they cannot allocate (softarm._jit rules)."""
    from softarm.control._kernels import ap_step_n, controller_step_n, pdfl_step_n
    for kernel in (pdfl_step_n, ap_step_n, controller_step_n):
        assert kernel.targetoptions.get("_nrt") is False, kernel.py_func.__name__


def test_one_section_and_n_sections_run_the_same_law_code():
    """Issue 13: a one-section arm is N = 1, not a separate code path. The equations (Eq. 12,
    Eqs. 13-17) are the inlined kernels of `laws`, which the one-section and the N-section
    kernels both call; neither writes a law of its own (no loop of its own over the
    coordinates beyond zeroing C qd)."""
    from softarm.control import laws
    from softarm.control._kernels import ap_step_n, pdfl_step_n
    for body in (laws.pdfl_law, laws.ap_errors, laws.ap_law, laws.c_times_v_points):
        assert body.targetoptions.get("inline") == "always", body.py_func.__name__
    for kernel in (laws.pdfl_step, pdfl_step_n):
        assert "pdfl_law" in kernel.py_func.__code__.co_names, kernel.py_func.__name__
    for kernel in (laws.ap_step, ap_step_n):
        names = kernel.py_func.__code__.co_names
        assert {"ap_errors", "ap_law", "c_times_v_points"} <= set(names), names
        assert "range" not in names, kernel.py_func.__name__
