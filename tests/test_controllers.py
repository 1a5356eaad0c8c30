import numpy as np
import pytest

from softarm import Arm
from softarm.control import PDFL, AdaptivePassivity, make_controller

ARM = Arm.paper()
RNG = np.random.default_rng(7)


def _state():
    q = np.array([0.03, 0.045, 0.05])
    qd = RNG.normal(size=3) * 0.05
    qr = q + RNG.normal(size=3) * 0.003
    return q, qd, qr, RNG.normal(size=3) * 0.05, RNG.normal(size=3) * 0.2


def test_pdfl_is_eq13():
    q, qd, qr, qdr, qddr = _state()
    c = PDFL(ARM)
    tau = c.step(c.initial_state(), 0.0, 1e-3, q, qd, qr, qdr, qddr)
    tp = qddr - 60.0 * (qd - qdr) - 900.0 * (q - qr)
    ref = (ARM.mass_matrix(q) @ tp + ARM.coriolis_matrix(q, qd) @ qd
           + np.asarray(ARM.damping) * qd + np.asarray(ARM.stiffness) * q + ARM.gravity_vector(q))
    np.testing.assert_allclose(tau, ref, rtol=1e-10)


@pytest.mark.parametrize("coriolis", [False, True])
def test_ap_is_eq14_and_its_update_eq17(coriolis):
    q, qd, qr, qdr, qddr = _state()
    c = AdaptivePassivity(ARM, coriolis=coriolis)
    th = c.initial_state()
    th0 = th.copy()
    dt = 1e-3
    tau = c.step(th, 0.0, dt, q, qd, qr, qdr, qddr)
    lam, kg = 8.0, 8.0
    e, ed = q - qr, qd - qdr
    v, a = qdr - lam * e, qddr - lam * ed
    r = qd - v
    ref = ARM.mass_matrix(q) @ a + ARM.gravity_vector(q) - kg * r + th0[:3] * q + th0[3:] * v
    if coriolis:
        # the full Christoffel matrix of Eq. 8 times v
        ref += ARM.coriolis_matrix(q, qd) @ v
    np.testing.assert_allclose(tau, ref, rtol=1e-10, atol=1e-10)
    # thetahat_dot = -Gamma^-1 Y^T r, Y = [diag(q), diag(v)], explicit Euler over dt
    np.testing.assert_allclose(th[:3], th0[:3] - dt / 1e-5 * q * r, rtol=1e-12)
    np.testing.assert_allclose(th[3:], th0[3:] - dt / 1e-2 * v * r, rtol=1e-12)


def test_ap_sigma_modification_and_bounds():
    q, qd, qr, qdr, qddr = _state()
    c = AdaptivePassivity(ARM, bounds=((500.0, 540.0), (100.0, 200.0)))
    th = np.array([600.0, 300.0, 538.0, 130.0, 130.0, 130.0])
    c.step(th, 0.0, 1e-3, q, qd, qr, qdr, qddr)
    assert th[0] == 540.0 and th[1] == 500.0        # projected onto the bounds
    th2 = np.array([538.0] * 3 + [130.0] * 3)
    c2 = AdaptivePassivity(ARM, sigma=0.5)
    c3 = AdaptivePassivity(ARM, sigma=0.0)
    th3 = th2.copy()
    c2.step(th2, 0.0, 1e-3, q, qd, qr, qdr, qddr)
    c3.step(th3, 0.0, 1e-3, q, qd, qr, qdr, qddr)
    # leakage: -Gamma^-1 sigma thetahat on top of the plain law
    np.testing.assert_allclose(th2[:3] - th3[:3], -1e-3 / 1e-5 * 0.5 * 538.0, rtol=1e-9)


def test_pressures_clip_and_count():
    c = PDFL(ARM)
    p, n = c.pressures([-5.0, 26.0, 1e4])
    assert n == 2
    np.testing.assert_allclose(p, [5e3, 1e5, 5e5])


def test_factory_and_validation():
    assert isinstance(make_controller("AP"), AdaptivePassivity)
    assert isinstance(make_controller("pdfl"), PDFL)
    with pytest.raises(ValueError, match="unknown controller"):
        make_controller("lqr")
    with pytest.raises(ValueError, match="Lambda must be > 0"):
        AdaptivePassivity(Lambda=0.0)
    with pytest.raises(ValueError, match="PDFL gains must be > 0"):
        PDFL(k_p=-1.0)
    with pytest.raises(ValueError, match="theta0 must have shape"):
        AdaptivePassivity(theta0=[1.0, 2.0])
