"""Multi-section dynamics (MODEL.md §7) against an independent derivation.

M and G are checked against `reference_multisection` (chained trigonometric poses, complex-step
velocities, Gauss–Legendre over xi); C against the Christoffel symbols of finite differences
of M; the equation of motion against its terms; energy conservation; N = 1 against `Arm`.
"""

import numpy as np
import pytest
from scipy import integrate

import reference_multisection as rms
from softarm import Arm, MultiSectionArm
from softarm.model import dynamics as dyn
from softarm.model import multisection_dynamics as msd
from tolerances import ENERGY_DRIFT, EXACT, FINITE_DIFF, QUADRATURE

BASE = Arm.paper().replace(gravity=(1.0, -2.0, 9.81))
# deliberately different sections: lengths, radii, masses, inertias, stiffnesses
S2 = BASE.replace(length0=0.12, actuator_radius=0.02, mass=0.6, inertia_xx=2e-4,
                  inertia_zz=5e-4, stiffness=(500.0, 520.0, 540.0), damping=(100.0, 110.0, 120.0))
S3 = BASE.replace(length0=0.1, mass=0.3, inertia_xx=1e-4, inertia_zz=3e-4,
                  hysteresis_alpha=3.0)
TWO = MultiSectionArm((BASE, S2))
THREE = MultiSectionArm((BASE, S2, S3))


def sample(rng, ms, k, spread=0.04):
    """k random stacked elongations (3N,) with bends of up to ~1.5 rad per section."""
    return [rng.uniform(-spread / 2, spread, 3 * ms.n_sections) for _ in range(k)]


def fd_mass_derivative(ms, q, h=1e-6):
    """dM/dq (3N, 3N, 3N), [i] = dM/dq_i, by central differences of the kernel's M."""
    return np.array([(ms.mass_matrix(q + h * e) - ms.mass_matrix(q - h * e)) / (2 * h)
                     for e in np.eye(q.size)])


def christoffel(dm, qd):
    """C[k, j] = sum_i 1/2 (dM[k,j]/dq_i + dM[k,i]/dq_j - dM[i,j]/dq_k) qd_i (paper Eq. 8)."""
    return 0.5 * (np.einsum("ikj,i->kj", dm, qd) + np.einsum("jki,i->kj", dm, qd)
                  - np.einsum("kij,i->kj", dm, qd))


# ------------------------------------------------------------------ N = 1 is Arm
@pytest.mark.parametrize("arm", [BASE, Arm.paper()])
def test_one_section_is_bit_for_bit_the_arm(arm):
    ms = MultiSectionArm((arm,))
    rng = np.random.default_rng(0)
    for k in range(20):
        q = rng.uniform(-0.02, 0.05, 3)
        if k == 0:
            q = np.full(3, 0.01)                  # straight
        qd, tau, h, f = (rng.normal(size=3), 10 * rng.normal(size=3), rng.normal(size=3),
                         rng.normal(size=3))
        assert np.array_equal(ms.forward_dynamics(q, qd, tau, h, f),
                              arm.forward_dynamics(q, qd, tau, h, f))
        assert np.array_equal(ms.forward_dynamics(q, qd, tau), arm.forward_dynamics(q, qd, tau))
        assert np.array_equal(ms.mass_matrix(q), arm.mass_matrix(q))
        assert np.array_equal(ms.gravity_vector(q), arm.gravity_vector(q))
        assert np.array_equal(ms.coriolis_matrix(q, qd), arm.coriolis_matrix(q, qd))
        assert np.array_equal(ms.hysteresis_rate(qd, h), arm.hysteresis_rate(qd, h))
        own = np.empty(3)
        dyn.velocity_product_into(arm.vector, q, qd, own)
        assert np.array_equal(ms.velocity_product(q, qd), own)


# ------------------------------------------------------------------ against the reference
@pytest.mark.parametrize("ms", [TWO, THREE], ids=["2 sections", "3 sections"])
def test_mass_matrix_equals_independent_integral(ms):
    rng = np.random.default_rng(1)
    for q in sample(rng, ms, 2) + [np.r_[0.0, 0.04, 0.04, -0.01, 0.05, 0.0,
                                          0.03, 0.0, 0.0][:3 * ms.n_sections]]:
        m_ref = rms.mass_matrix(ms.sections, q)
        m = ms.mass_matrix(q)
        err = np.linalg.norm(m - m_ref) / np.linalg.norm(m_ref)
        assert err < QUADRATURE, f"M relative error {err:.2e}"
        np.testing.assert_allclose(m, m.T, atol=EXACT * np.abs(m).max())
        assert np.linalg.eigvalsh(m).min() > 0


def test_mass_matrix_at_large_bends():
    # up to ~2.5 rad per section: the series cut-offs must hold there too
    ms = TWO
    q = np.r_[0.0, 0.06, 0.06, 0.05, -0.02, 0.06]
    m_ref = rms.mass_matrix(ms.sections, q)
    assert np.linalg.norm(ms.mass_matrix(q) - m_ref) / np.linalg.norm(m_ref) < QUADRATURE


@pytest.mark.parametrize("ms", [TWO, THREE], ids=["2 sections", "3 sections"])
def test_gravity_and_potential_equal_independent_integral(ms):
    rng = np.random.default_rng(2)
    k = np.concatenate([s.stiffness for s in ms.sections])
    for q in sample(rng, ms, 3):
        g_ref = rms.gravity_vector(ms.sections, q)
        np.testing.assert_allclose(ms.gravity_vector(q), g_ref, rtol=QUADRATURE,
                                   atol=QUADRATURE * np.abs(g_ref).max())
        v_ref = float(np.real(rms.potential(ms.sections, q))) + 0.5 * float(k @ (q * q))
        assert ms.potential_energy(q) == pytest.approx(v_ref, rel=QUADRATURE)


def test_moment_series_equal_their_integrals():
    # F1, F2, F3, F11, F12, F22, G at phi up to 2 pi, against adaptive quadrature of the
    # trigonometric closed forms (and the x-derivatives against central differences)
    def shapes(xi, phi):
        return ((1 - np.cos(xi * phi)) / phi**2, np.sin(xi * phi) / phi,
                (xi * phi - np.sin(xi * phi)) / phi**3)

    for phi in (0.3, 1.0, 2.0, 3.0, 5.0, 2 * np.pi):
        x = phi * phi
        mom = msd._moments(x)

        def ints(ph):
            def f(i):
                def g(xi):
                    f1, f2, f3 = shapes(xi, ph)
                    return (f1, f2, f3, f1 * f1, f1 * f2, f2 * f2)[i]
                return integrate.quad(g, 0, 1, epsabs=1e-14, epsrel=1e-13, limit=200)[0]
            return [f(i) for i in range(6)]

        # absolute floor: the integrals are O(1e-2 .. 0.5) and some vanish at phi = 2 pi, where
        # the series' alternating terms leave ~1e-15 of cancellation
        np.testing.assert_allclose(mom[:6], ints(phi), rtol=QUADRATURE, atol=1e-13)
        # G = int (f2 f1' - f1 f2'), ' = d/dx: by central differences of f1, f2 in x
        hx = 1e-5 * x

        def g_int(xi):
            p_, m_ = np.sqrt(x + hx), np.sqrt(x - hx)
            f1, f2, _ = shapes(xi, phi)
            f1x = (shapes(xi, p_)[0] - shapes(xi, m_)[0]) / (2 * hx)
            f2x = (shapes(xi, p_)[1] - shapes(xi, m_)[1]) / (2 * hx)
            return f2 * f1x - f1 * f2x

        assert mom[6] == pytest.approx(integrate.quad(g_int, 0, 1)[0], rel=FINITE_DIFF)
        mp, mm = np.array(msd._moments(x + hx)), np.array(msd._moments(x - hx))
        np.testing.assert_allclose(mom[7:14], ((mp - mm) / (2 * hx))[:7], rtol=FINITE_DIFF,
                                   atol=FINITE_DIFF * 1e-3)
        np.testing.assert_allclose(mom[14:16], ((mp - mm) / (2 * hx))[7:9], rtol=FINITE_DIFF,
                                   atol=FINITE_DIFF * 1e-3)


# ------------------------------------------------------------------ Coriolis
@pytest.mark.parametrize("ms", [TWO, THREE], ids=["2 sections", "3 sections"])
def test_coriolis_matrix_is_the_christoffel_matrix_of_m(ms):
    rng = np.random.default_rng(3)
    for q in sample(rng, ms, 3):
        qd = 0.3 * rng.normal(size=q.size)
        dm = fd_mass_derivative(ms, q)
        c_ref = christoffel(dm, qd)
        c = ms.coriolis_matrix(q, qd)
        np.testing.assert_allclose(c, c_ref, atol=FINITE_DIFF * np.abs(c_ref).max())
        # Mdot - 2C skew-symmetric
        s = np.einsum("ijk,i->jk", dm, qd) - 2 * c
        np.testing.assert_allclose(s + s.T, 0.0, atol=FINITE_DIFF * np.abs(c_ref).max())
        # C qd = Mdot qd - 1/2 d(qd^T M qd)/dq (catches index-order mistakes)
        rhs = np.einsum("ijk,i,k->j", dm, qd, qd) - 0.5 * np.einsum("kij,i,j->k", dm, qd, qd)
        np.testing.assert_allclose(c @ qd, rhs, atol=FINITE_DIFF * np.abs(rhs).max())
        np.testing.assert_allclose(ms.velocity_product(q, qd), c @ qd,
                                   atol=EXACT * np.abs(rhs).max())


def test_coriolis_of_resting_arm_is_zero():
    q = np.r_[0.0, 0.02, 0.03, 0.01, 0.0, 0.02]
    assert np.array_equal(TWO.coriolis_matrix(q, np.zeros(6)), np.zeros((6, 6)))


# ------------------------------------------------------------------ equation of motion
@pytest.mark.parametrize("ms", [TWO, THREE], ids=["2 sections", "3 sections"])
def test_forward_dynamics_solves_the_equation_of_motion(ms):
    rng = np.random.default_rng(4)
    k = np.concatenate([s.stiffness for s in ms.sections])
    d = np.concatenate([s.damping for s in ms.sections])
    for q in sample(rng, ms, 3):
        n = q.size
        qd, tau, h, f = (0.3 * rng.normal(size=n), 10 * rng.normal(size=n), rng.normal(size=n),
                         rng.normal(size=3))
        qdd = ms.forward_dynamics(q, qd, tau, h, f)
        # J from the (numpy) kinematics of multisection.py, an independent path to the tip force
        lhs = (ms.mass_matrix(q) @ qdd + ms.coriolis_matrix(q, qd) @ qd + d * qd + k * q
               + ms.gravity_vector(q) + h)
        rhs = ms.jacobian(q).T @ f + tau
        np.testing.assert_allclose(lhs, rhs, atol=1e-11 * np.abs(tau).max())


def test_compiled_kernel_reads_no_stale_scratch():
    # the allocation-free kernel with a workspace full of NaN gives the fresh result exactly
    ms = THREE
    rng = np.random.default_rng(5)
    q, qd, tau, h = (rng.uniform(-0.01, 0.04, 9), rng.normal(size=9), 10 * rng.normal(size=9),
                     rng.normal(size=9))
    f = rng.normal(size=3)
    for fv in (f, np.zeros(3)):
        work, mz = msd.workspace(3)
        work[:], mz[:] = np.nan, np.nan
        qdd = np.empty(9)
        msd.forward_dynamics(ms.vector, q, qd, tau, h, fv, qdd, work, mz)
        assert np.array_equal(qdd, ms.forward_dynamics(q, qd, tau, h, fv))
        mq, gq = np.empty((9, 9)), np.empty(9)
        work[:], mz[:] = np.nan, np.nan
        msd.mass_gravity_into(ms.vector, q, work, mz, mq, gq)
        assert np.array_equal(mq, ms.mass_matrix(q)) and np.array_equal(gq, ms.gravity_vector(q))


def _rk4_energy_drift(ms, q, qd, t_end, dt):
    def rhs(y):
        n = y.size // 2
        return np.concatenate([y[n:], ms.forward_dynamics(y[:n], y[n:], zero)])

    zero = np.zeros(q.size)
    y = np.concatenate([q, qd])
    energy = lambda y: ms.kinetic_energy(y[:q.size], y[q.size:]) + ms.potential_energy(y[:q.size])
    e0 = energy(y)
    drift = 0.0
    for i in range(int(round(t_end / dt))):
        k1 = rhs(y)
        k2 = rhs(y + 0.5 * dt * k1)
        k3 = rhs(y + 0.5 * dt * k2)
        k4 = rhs(y + dt * k3)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        if i % 50 == 0:
            drift = max(drift, abs(energy(y) - e0))
    return max(drift, abs(energy(y) - e0)) / abs(e0)


def test_energy_is_conserved_without_damping_and_hysteresis():
    secs = [s.replace(damping=(0.0, 0.0, 0.0)) for s in (BASE, S2)]
    ms = MultiSectionArm(secs)
    q0 = np.r_[0.0, 0.03, 0.02, 0.02, -0.01, 0.0]
    qd0 = np.r_[0.2, -0.3, 0.1, -0.2, 0.4, 0.1]
    drift = _rk4_energy_drift(ms, q0, qd0, 2.0, 2e-4)
    assert drift < ENERGY_DRIFT, f"relative energy drift {drift:.2e} over 2 s"


# ------------------------------------------------------------------ straight sections
def test_smooth_through_straight_sections():
    ms = TWO
    straight = np.r_[np.full(3, 0.01), np.full(3, 0.02)]
    qd = np.r_[0.1, -0.2, 0.05, 0.3, 0.0, -0.1]
    tau = np.full(6, 5.0)

    def values(phi):
        # bend both sections by phi: u = (l2 + l3 - 2 l1) / (3 r) = phi
        dq = np.concatenate([phi * s.actuator_radius * np.r_[-1.0, 0.5, 0.5]
                             for s in ms.sections])
        q = straight + dq
        return [ms.mass_matrix(q), ms.coriolis_matrix(q, qd), ms.gravity_vector(q),
                ms.forward_dynamics(q, qd, tau)]

    v0 = values(0.0)
    assert all(np.all(np.isfinite(v)) for v in v0)
    for a, b in zip(values(1e-15), v0):
        np.testing.assert_allclose(a, b, atol=1e-12 * np.abs(b).max(), rtol=0)
    # no kink: the difference quotients at phi = 1e-9 and 1e-6 agree (terms odd in phi, e.g.
    # e rho in M_z, make the change O(phi), so values at 1e-9 differ from straight by ~1e-8)
    for v9, v6, b in zip(values(1e-9), values(1e-6), v0):
        d9, d6 = (v9 - b) / 1e-9, (v6 - b) / 1e-6
        np.testing.assert_allclose(d9, d6, atol=1e-5 * np.abs(d6).max() + 1e-6 * np.abs(b).max(),
                                   rtol=0)


# ------------------------------------------------------------------ validation
def test_mismatched_gravities_name_the_sections():
    other = BASE.replace(gravity=(0.0, 0.0, 9.81))
    with pytest.raises(ValueError, match=r"section 1 has \[1.0, -2.0, 9.81\].*section 3 has"):
        MultiSectionArm((BASE, BASE, other))


@pytest.mark.parametrize("call, name", [
    (lambda: TWO.mass_matrix(np.zeros(3)), r"q must have shape \(6,\)"),
    (lambda: TWO.gravity_vector(np.zeros((2, 3))), r"q must have shape \(6,\)"),
    (lambda: TWO.coriolis_matrix(np.zeros(6), np.zeros(5)), r"qd must have shape \(6,\)"),
    (lambda: TWO.hysteresis_rate(np.zeros(6), np.zeros(3)), r"h must have shape \(6,\)"),
    (lambda: TWO.forward_dynamics(np.zeros(6), np.zeros(6), np.zeros(3)),
     r"tau must have shape \(6,\)"),
    (lambda: TWO.forward_dynamics(np.zeros(6), np.zeros(6), np.zeros(6), f_tip=np.zeros(6)),
     r"f_tip must have shape \(3,\)"),
])
def test_mismatched_shapes_name_the_argument(call, name):
    with pytest.raises(ValueError, match=name):
        call()


def test_hysteresis_is_per_section():
    qd, h = np.r_[0.1, -0.2, 0.3, 0.1, -0.2, 0.3, 0.0, 0.1, 0.1], np.full(9, 0.5)
    out = THREE.hysteresis_rate(qd, h)
    for j, s in enumerate(THREE.sections):
        np.testing.assert_array_equal(out[3 * j:3 * j + 3], s.hysteresis_rate(qd[3 * j:3 * j + 3],
                                                                             h[3 * j:3 * j + 3]))
