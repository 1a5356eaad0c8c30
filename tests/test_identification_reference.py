"""Identification on data from an independently written plant (issue 8).

The other identification tests fit data made by the very model they fit, so a bug shared by
the simulator and identification's model (both run `softarm.twin.plant`) cannot show there. Here
the data come from a plant written from MODEL.md §2 with numpy only: M by Gauss-Legendre
quadrature of m Jp^T Jp + Wb^T I Wb with complex-step Jacobians of the trigonometric closed
forms (`tests/reference_model.py`'s disk, vectorised over the nodes, instead of its slow
adaptive quadrature), C(q, qd) qd from the identity Mdot qd - 1/2 d(qd^T M qd)/dq by finite
differences, G from `reference_model.gravity_vector`, the static equilibrium by scipy's
root finder. None of it calls softarm's kernels. The record is short (1 s at 400 Hz) so that
this plant costs a few seconds.
"""

import numpy as np
import pytest
from scipy import optimize

import reference_model as ref
from softarm.experiments.identification import identify
from softarm.io.logs import ExperimentLog
from softarm.model.parameters import Arm
from softarm.twin.plant import RigModel

_XI, _W = np.polynomial.legendre.leggauss(8)      # exact to ~1e-15 here (MODEL.md: a handful)
_XI, _W = 0.5 * (_XI + 1.0), 0.5 * _W
_H = 1e-30                                        # complex step


def _disks(arm, q):
    """R (n, 3, 3) and P (n, 3) of the disks at the quadrature nodes; complex-safe."""
    u, v, s = ref.uvs(arm, q)
    phi = np.sqrt(u * u + v * v)
    f1 = (1 - np.cos(_XI * phi)) / phi**2
    f2 = np.sin(_XI * phi) / phi
    w = np.array([[0, 0, u], [0, 0, v], [-u, -v, 0]], dtype=complex)
    R = np.eye(3) + f2[:, None, None] * w + f1[:, None, None] * (w @ w)
    return R, s * np.stack([f1 * u, f1 * v, f2], axis=1)


def mass_matrix(arm, q):
    """M(q) (3, 3) = int_0^1 m Jp^T Jp + Wb^T diag(Ixx, Ixx, Izz) Wb dxi (MODEL.md §2)."""
    q = np.asarray(q, dtype=float)
    R = np.real(_disks(arm, q)[0])
    jp = np.empty((_XI.size, 3, 3))
    wb = np.empty((_XI.size, 3, 3))
    for j in range(3):
        dq = np.zeros(3, dtype=complex)
        dq[j] = 1j * _H
        Rc, Pc = _disks(arm, q + dq)
        jp[:, :, j] = np.imag(Pc) / _H
        S = np.transpose(R, (0, 2, 1)) @ (np.imag(Rc) / _H)        # R^T dR/dq_j
        wb[:, :, j] = np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=1)
    inertia = np.diag([arm.inertia_xx, arm.inertia_xx, arm.inertia_zz])
    f = arm.mass * np.transpose(jp, (0, 2, 1)) @ jp + np.transpose(wb, (0, 2, 1)) @ inertia @ wb
    return np.tensordot(_W, f, axes=1)


def accelerations(arm, q, qd, p, coriolis=True):
    """qdd of M qdd + C qd + D qd + K q + G = A_eff p (no hysteresis, no external force)."""
    m0 = mass_matrix(arm, q)
    f = (arm.piston_area * p - np.asarray(arm.damping) * qd - np.asarray(arm.stiffness) * q
         - ref.gravity_vector(arm, q))
    if coriolis:
        eps = 1e-7            # forward differences: their error, ~eps |M''|, is far below 1e-6
        mdot = (mass_matrix(arm, q + eps * qd) - m0) / eps
        grad = np.array([qd @ (mass_matrix(arm, q + eps * e) - m0) @ qd / eps for e in np.eye(3)])
        f -= mdot @ qd - 0.5 * grad
    return np.linalg.solve(m0, f)


def record(arm, t, p, coriolis=True):
    """Elongations (N, 3) at the samples t, from rest at static equilibrium under p[0]: one
    classical RK4 step per sample with the mean pressure of the interval (the sampling that
    identification's "p_meas" input assumes)."""
    def g(q):
        return np.asarray(arm.stiffness) * q + ref.gravity_vector(arm, q) - arm.piston_area * p[0]
    sol = optimize.root(g, arm.piston_area * p[0] / np.asarray(arm.stiffness), tol=1e-14)
    assert sol.success
    x = np.concatenate([sol.x, np.zeros(3)])
    out = np.empty((t.size, 3))

    def rhs(x, pk):
        return np.concatenate([x[3:], accelerations(arm, x[:3], x[3:], pk, coriolis)])

    for k in range(t.size):
        out[k] = x[:3]
        if k + 1 == t.size:
            break
        dt, pk = t[k + 1] - t[k], 0.5 * (p[k] + p[k + 1])
        k1 = rhs(x, pk)
        k2 = rhs(x + 0.5 * dt * k1, pk)
        k3 = rhs(x + 0.5 * dt * k2, pk)
        k4 = rhs(x + dt * k3, pk)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return out


#: the truth: the paper's arm with other m, K, D and no hysteresis (fitted with hysteresis off)
TRUTH = Arm.paper().replace(mass=1.4, stiffness=[600.0] * 3, damping=[100.0] * 3,
                            hysteresis_alpha=0.0)


@pytest.fixture(scope="module")
def reference_log():
    # 400 Hz: one RK4 step per sample (both plants) must resolve the stiff extension mode
    # (its D / m is ~600 1/s: RK4 diverges from 4.5 ms steps on)
    t = np.arange(400) / 400.0
    rng = np.random.default_rng(7)
    # a multisine per actuator (0.3-6 Hz, random phases) around 60 kPa, seeded
    f = np.array([0.3, 0.7, 1.3, 2.1, 3.4, 6.0])
    ph = rng.uniform(0, 2 * np.pi, (3, f.size))
    p = 6e4 + 8e3 * np.sum(np.sin(2 * np.pi * f * t[:, None, None] + ph[None]), axis=2)
    return t, p, record(TRUTH, t, p)


def _fit(t, p, q):
    log = ExperimentLog.from_arrays(t, meta={"source": "simulated", "rig": "reference plant"}, p_meas=p, q=q)
    base = RigModel.preset("paper-rig").replace(arm=TRUTH, name="truth")
    return identify(log, input="p_meas", hysteresis=False, base=base)


def test_the_reference_plant_agrees_with_the_model_where_it_can_be_compared():
    # guards the guard: the independent M and C qd against softarm's (whose M test_dynamics
    # checks against reference_model's adaptive quadrature)
    q, qd = np.array([0.01, 0.03, 0.02]), np.array([0.05, -0.02, 0.1])
    np.testing.assert_allclose(mass_matrix(TRUTH, q), TRUTH.mass_matrix(q), rtol=0, atol=1e-13)
    c_ours = (accelerations(TRUTH, q, qd, np.zeros(3))
              - accelerations(TRUTH, q, qd, np.zeros(3), coriolis=False))
    c_model = -np.linalg.solve(TRUTH.mass_matrix(q), TRUTH.coriolis_matrix(q, qd) @ qd)
    np.testing.assert_allclose(c_ours, c_model, rtol=1e-5, atol=1e-9)


def test_identification_recovers_the_independent_plant(reference_log):
    t, p, q = reference_log
    assert np.ptp(q, axis=0).min() > 3e-3           # every actuator moves several mm
    res = _fit(t, p, q)
    # measured: within 1e-9 of the truth, residual 6e-12 m (the two plants agree to rounding)
    for name, truth in (("mass", 1.4), ("stiffness", 600.0), ("damping", 100.0)):
        assert res.value(name) == pytest.approx(truth, rel=1e-6), name
    assert res.fit["rmse_m"].max() < 1e-9


def test_a_plant_without_the_velocity_product_is_not_recovered(reference_log):
    # the same fit on data whose plant leaves C(q, qd) qd out: a shared model missing it
    # would be invisible in the tests that fit the simulator's own data, here it is not
    # (measured: mass off by 1.5e-3, residual 1.1e-5 m)
    t, p, _ = reference_log
    res = _fit(t, p, record(TRUTH, t, p, coriolis=False))
    assert abs(res.value("mass") / 1.4 - 1) > 1e-4 and res.fit["rmse_m"].max() > 1e-6
