import math

import numpy as np
import pytest

import reference_model as ref
from softarm import Arm
from softarm.model import dynamics as dyn
from test_kinematics import sample_q
from tolerances import ENERGY_DRIFT, EXACT, FINITE_DIFF, QUADRATURE

ARM = Arm.paper()


def fd_mass_derivative(arm, q, h=1e-6):
    out = np.empty((3, 3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        out[i] = (arm.mass_matrix(q + e) - arm.mass_matrix(q - e)) / (2 * h)
    return out


def test_mass_matrix_equals_exact_xi_integral():
    rng = np.random.default_rng(10)
    for q in sample_q(rng, 6, phi_max=3.0) + [np.array([0.0, 0.01, 0.02])]:
        m_ref = ref.mass_matrix(ARM, q)
        err = np.linalg.norm(ARM.mass_matrix(q) - m_ref) / np.linalg.norm(m_ref)
        assert err < QUADRATURE, f"M relative error {err:.2e} at phi={ARM.configuration(q)[0]:.3f}"


def test_gravity_equals_exact_integral():
    rng = np.random.default_rng(11)
    arm = ARM.replace(gravity=(1.0, -2.0, 9.81))
    for q in sample_q(rng, 20, phi_max=3.0):
        g_ref = ref.gravity_vector(arm, q)
        np.testing.assert_allclose(arm.gravity_vector(q), g_ref, rtol=QUADRATURE,
                                   atol=QUADRATURE * np.abs(g_ref).max())


def test_hanging_straight_gravity_is_minus_mg_over_six():
    np.testing.assert_allclose(ARM.gravity_vector(np.zeros(3)), -ARM.mass * 9.81 / 6 * np.ones(3),
                               rtol=EXACT)


def test_mass_matrix_spd_over_workspace():
    rng = np.random.default_rng(12)
    for q in sample_q(rng, 200, phi_max=3.0) + [np.zeros(3)]:
        m = ARM.mass_matrix(q)
        np.testing.assert_allclose(m, m.T, atol=EXACT * np.abs(m).max())
        assert np.linalg.eigvalsh(m).min() > 0


def test_mass_matrix_derivative_against_finite_differences():
    rng = np.random.default_rng(13)
    for q in sample_q(rng, 10) + [np.zeros(3), np.full(3, 0.01)]:
        np.testing.assert_allclose(dyn.mass_matrix_derivative(ARM.vector, q),
                                   fd_mass_derivative(ARM, q), rtol=FINITE_DIFF, atol=FINITE_DIFF)


def test_mdot_minus_2c_is_skew_symmetric():
    rng = np.random.default_rng(14)
    for q in sample_q(rng, 20) + [np.zeros(3)]:
        qd = rng.normal(size=3)
        dm = dyn.mass_matrix_derivative(ARM.vector, q)
        mdot = np.einsum("ijk,i->jk", dm, qd)
        n = mdot - 2 * ARM.coriolis_matrix(q, qd)
        np.testing.assert_allclose(n, -n.T, atol=EXACT * max(1.0, np.abs(mdot).max()))


def test_coriolis_identity_catches_index_order():
    # C qd = Mdot qd - 1/2 d(qd^T M qd)/dq, with the derivative taken by finite differences
    rng = np.random.default_rng(15)
    for q in sample_q(rng, 20):
        qd = rng.normal(size=3)
        dm = fd_mass_derivative(ARM, q)
        lhs = ARM.coriolis_matrix(q, qd) @ qd
        rhs = np.einsum("ijk,i,k->j", dm, qd, qd) - 0.5 * np.einsum("kij,i,j->k", dm, qd, qd)
        np.testing.assert_allclose(lhs, rhs, rtol=1e-6, atol=1e-6)


def test_forward_dynamics_solves_equation_of_motion():
    rng = np.random.default_rng(16)
    for q in sample_q(rng, 20):
        qd, tau, h, f = rng.normal(size=3), rng.normal(size=3) * 10, rng.normal(size=3), rng.normal(size=3)
        qdd = ARM.forward_dynamics(q, qd, tau, h=h, f_tip=f)
        lhs = (ARM.mass_matrix(q) @ qdd + ARM.coriolis_matrix(q, qd) @ qd
               + np.diag(ARM.damping) @ qd + np.diag(ARM.stiffness) @ q
               + ARM.gravity_vector(q) + h)
        rhs = ARM.jacobian(q).T @ f + tau
        np.testing.assert_allclose(lhs, rhs, rtol=1e-10, atol=1e-9)


def test_free_undamped_motion_conserves_energy():
    arm = ARM.replace(damping=(0.0, 0.0, 0.0), gravity=(0.3, 0.0, 9.81))
    p = arm.vector
    zero = np.zeros(3)
    q = np.array([0.03, 0.0, 0.015])
    qd = np.array([0.0, 0.2, -0.1])

    def energy(q, qd):
        return arm.kinetic_energy(q, qd) + arm.potential_energy(q)

    def acc(q, qd):
        return dyn.forward_dynamics_alloc(p, q, qd, zero, zero, zero)

    e0 = energy(q, qd)
    scale = abs(e0) + arm.kinetic_energy(q, qd)
    dt = 2e-4
    for _ in range(int(round(2.0 / dt))):       # classical RK4
        k1q, k1v = qd, acc(q, qd)
        k2q, k2v = qd + 0.5 * dt * k1v, acc(q + 0.5 * dt * k1q, qd + 0.5 * dt * k1v)
        k3q, k3v = qd + 0.5 * dt * k2v, acc(q + 0.5 * dt * k2q, qd + 0.5 * dt * k2v)
        k4q, k4v = qd + dt * k3v, acc(q + dt * k3q, qd + dt * k3v)
        q = q + dt / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
        qd = qd + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    drift = abs(energy(q, qd) - e0) / scale
    assert drift < ENERGY_DRIFT, f"relative energy drift {drift:.2e}"


def test_hysteresis_rate_form_and_loading_curve():
    arm = ARM
    # rate form: hdot = qd (alpha - (beta sgn(qd h) + gamma) |h|)
    hd = arm.hysteresis_rate([0.1, -0.1, 0.0], [0.5, 0.5, 0.5])
    a, b, g = arm.hysteresis_alpha, arm.hysteresis_beta, arm.hysteresis_gamma
    np.testing.assert_allclose(hd, [0.1 * (a - (b + g) * 0.5), -0.1 * (a - (-b + g) * 0.5), 0.0])
    # loading from h = 0 at unit rate: h(l) = (alpha / k)(exp(k l) - 1), k = -(beta + gamma)
    k = -(b + g)
    h, dl = 0.0, 1e-5
    for _ in range(int(0.05 / dl)):     # RK4 in l
        f = lambda hh: arm.hysteresis_rate([1.0, 0, 0], [hh, 0, 0])[0]
        k1 = f(h); k2 = f(h + dl / 2 * k1); k3 = f(h + dl / 2 * k2); k4 = f(h + dl * k3)
        h += dl / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert h == pytest.approx(a / k * (math.exp(k * 0.05) - 1), rel=1e-9)


@pytest.mark.parametrize("x", [1e-4, 0.3, 0.5, 0.51, 1.9, 2.1, 8.9, 9.1, 24.0, 26.0, 39.0])
def test_truncated_series_match_full_series(x):
    # the kernels truncate the stored series adaptively in x = phi^2; the full 36/24-term sums
    # (exact to float64 for phi < 2 pi) are the reference
    from softarm.model import _series
    from softarm.model.dynamics import _integrals
    from softarm.model.kinematics import shape_functions

    c = np.empty(14)
    _integrals(x, c)
    full = np.array([np.polyval(_series.DYN[::-1, j], x) for j in range(14)])
    np.testing.assert_allclose(c, full, rtol=1e-15, atol=1e-18)
    f = np.empty(8)
    shape_functions(x, f)
    fullk = np.array([np.polyval(_series.KIN[::-1, j], x) for j in range(8)])
    np.testing.assert_allclose(f, fullk, rtol=1e-15, atol=1e-18)
