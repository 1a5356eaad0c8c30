"""References for redundant arms (softarm.model.multisection_references)."""

import numpy as np
import pytest

from softarm import Arm
from softarm.model.multisection import MultiSectionArm
from softarm.model.multisection_references import (FigureEight3D, multisection_reference,
                                              posture_ik, posture_weight, reach,
                                              redundant_path_reference, tip_positions)
from softarm.model.references import Circle, path_reference

ARM = Arm.paper()
#: two unequal sections: the even-strain solution is not a single arc
UNEQUAL = MultiSectionArm((ARM, ARM.replace(length0=0.10, actuator_radius=0.02)))
CIRCLE = Circle(height=0.23, omega=3.0)
EIGHT = FigureEight3D(amplitude=0.05, height=0.22, depth=0.02, omega=3.0)


@pytest.fixture(scope="module")
def refs():
    return {name: redundant_path_reference(UNEQUAL, path)
            for name, path in (("circle", CIRCLE), ("eight", EIGHT))}


@pytest.mark.parametrize("name,path", [("circle", CIRCLE), ("eight", EIGHT)])
def test_tip_follows_the_path(refs, name, path):
    t = np.linspace(0.0, 5.0, 401)          # beyond one period: periodic continuation
    ref = refs[name](t)
    np.testing.assert_allclose(tip_positions(UNEQUAL, ref.q), path.sample(t)[0], rtol=0,
                               atol=1e-9)
    assert refs[name].accuracy <= 1e-10


@pytest.mark.parametrize("name,path", [("circle", CIRCLE), ("eight", EIGHT)])
def test_rates_are_derivatives_of_the_exact_ik(refs, name, path):
    """qd, qdd against central differences of the exact IK solution (not of the spline)."""
    h = 1e-4
    for t in (0.1234, 0.777, 1.9):
        ref = refs[name](t)
        ps = path.sample(np.array([t - h, t, t + h]))[0]
        qm, q0, qp = (posture_ik(UNEQUAL, p, ref.q[0]) for p in ps)
        np.testing.assert_allclose(ref.q[0], q0, rtol=0, atol=1e-11)
        np.testing.assert_allclose(ref.qd[0], (qp - qm) / (2 * h), rtol=0, atol=1e-7)
        np.testing.assert_allclose(ref.qdd[0], (qp - 2 * q0 + qm) / h ** 2, rtol=0, atol=1e-5)


def test_rates_are_derivatives_of_the_returned_q(refs):
    h = 1e-5
    t = np.linspace(0.05, 2.0, 7)
    ref, rp, rm = refs["eight"](t), refs["eight"](t + h), refs["eight"](t - h)
    np.testing.assert_allclose(ref.qd, (rp.q - rm.q) / (2 * h), rtol=0, atol=1e-8)
    np.testing.assert_allclose(ref.qdd, (rp.qd - rm.qd) / (2 * h), rtol=0, atol=1e-6)


def test_continuous_across_the_period(refs):
    r = refs["eight"]
    eps = 1e-9
    a, b = r(r.period - eps), r(r.period + eps)
    for x, y in ((a.q, b.q), (a.qd, b.qd), (a.qdd, b.qdd)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-8)     # rates ~0.1 x 2e-9 s
    # C^2 everywhere: a fine sampling has no jumps beyond rate x step
    dt = 1e-4
    ref = r(np.arange(0.0, 2 * r.period, dt))
    for x, xd in ((ref.q, ref.qd), (ref.qd, ref.qdd)):
        assert np.max(np.abs(np.diff(x, axis=0))) <= 1.01 * dt * np.max(np.abs(xd)) + 1e-12


def test_default_posture_is_even_strain(refs):
    """Three elongations per section, three tip coordinates: the even-strain family reaches
    the path, so the optimum has Phi = 0, equal strains q_j / L0_j in both sections."""
    for q in refs["eight"].grid_q[::8]:
        np.testing.assert_allclose(q[:3] / 0.15, q[3:] / 0.10, rtol=0, atol=1e-11)
        assert np.max(np.abs(q)) > 5e-3


def test_kkt_conditions_with_another_posture_weight():
    """W q + J^T lambda = 0 (posture gradient orthogonal to the null space of J) for a weight
    whose minimum the path cannot reach (even strain plus a pull towards q = 0 in section 2)."""
    w = posture_weight(UNEQUAL) + np.diag([0.0, 0.0, 0.0, 30.0, 30.0, 30.0])
    r = redundant_path_reference(UNEQUAL, CIRCLE, weight=w)
    t = np.linspace(0.0, 2.0, 9)
    np.testing.assert_allclose(tip_positions(UNEQUAL, r(t).q), CIRCLE.sample(t)[0], atol=1e-9)
    for q in r.grid_q[::16]:
        null = np.linalg.svd(UNEQUAL.jacobian(q))[2][3:]     # rows span null(J)
        assert np.max(np.abs(w @ q)) > 1e-2                  # the posture term is active
        assert np.max(np.abs(null @ (w @ q))) <= 1e-10
        # and it is a minimum: moving along the constraint (projected back) costs more
        for d in null:
            for s in (1e-3, -1e-3):
                qq = posture_ik(UNEQUAL, UNEQUAL.tip_position(q), q + s * d,
                                weight=np.zeros((6, 6)))  # any point on the constraint
                assert qq @ w @ qq >= q @ w @ q - 1e-15
    with pytest.raises(ValueError, match=r"weight must be a symmetric \(6, 6\)"):
        posture_ik(UNEQUAL, [0.0, 0.0, 0.25], weight=np.eye(3))


def test_equal_sections_give_one_arc():
    """Independent closed form: two equal sections with even strain are one arc of 2 L0, each
    section with half the one-section elongations of the doubled arm."""
    ms = MultiSectionArm((ARM, ARM))
    path = Circle(height=0.33, omega=1.0)
    t = np.linspace(0.0, 7.0, 29)
    ref = redundant_path_reference(ms, path)(t)
    one = path_reference(ARM.replace(length0=0.30), path, t)
    for j in range(2):
        sl = slice(3 * j, 3 * j + 3)
        np.testing.assert_allclose(ref.q[:, sl], one.q / 2, rtol=0, atol=1e-11)
        np.testing.assert_allclose(ref.qd[:, sl], one.qd / 2, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ref.qdd[:, sl], one.qdd / 2, rtol=0, atol=1e-7)


def test_one_section_is_the_closed_form_ik():
    t = np.linspace(0.0, 3.0, 31)
    ref = redundant_path_reference(ARM, CIRCLE)(t)
    one = path_reference(ARM, CIRCLE, t)
    np.testing.assert_allclose(ref.q, one.q, rtol=0, atol=1e-11)
    np.testing.assert_allclose(ref.qd, one.qd, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ref.qdd, one.qdd, rtol=0, atol=1e-7)
    assert np.all(posture_weight(ARM) == 0.0)


def test_figure_eight_3d_derivatives_and_shape():
    path = FigureEight3D(amplitude=0.04, height=0.25, depth=0.01, omega=2.0)
    t = np.linspace(0, 4, 9)
    h = 1e-6
    p, pd, pdd = path.sample(t)
    pp, pdp, _ = path.sample(t + h)
    pm, pdm, _ = path.sample(t - h)
    np.testing.assert_allclose(pd, (pp - pm) / (2 * h), atol=1e-8)
    np.testing.assert_allclose(pdd, (pdp - pdm) / (2 * h), atol=1e-8)
    # the two passes of the crossing (x = y = 0) are at different heights
    cross = path.sample(np.array([0.0, np.pi / 2.0]))[0]
    np.testing.assert_allclose(cross[:, :2], 0.0, atol=1e-15)
    np.testing.assert_allclose(cross[:, 2], [0.26, 0.24])
    with pytest.raises(ValueError, match="amplitude must be > 0"):
        FigureEight3D(amplitude=0.0)


def test_out_of_reach_names_the_point_and_the_reach():
    far = reach(UNEQUAL)
    assert far == pytest.approx(2 * 0.15 + 2 * 0.10)
    with pytest.raises(ValueError, match=r"point \[0.0, 0.0, 0.6\] \[m\] is out of reach.*"
                                         r"reaches 0.5 m"):
        posture_ik(UNEQUAL, [0.0, 0.0, 0.6])
    tall = Circle(radius=0.05, height=0.6, omega=1.0)
    with pytest.raises(ValueError, match=r"t = 0.0000 s: point \[0.0, 0.05, 0.6\] \[m\] is "
                                         r"out of reach"):
        multisection_reference(UNEQUAL, tall, np.arange(0.0, 1.0, 1e-3))
    wide = Circle(radius=0.3, height=0.3, omega=1.0)     # within the reach, beyond the strains
    with pytest.raises(ValueError, match="needs elongation .* outside"):
        redundant_path_reference(UNEQUAL, wide)


def test_reference_from_rest():
    t = np.arange(0.0, 4.0, 1e-3)
    q0 = np.full(6, 0.005)
    ref = multisection_reference(UNEQUAL, EIGHT, t, q_start=q0, ramp=1.0)
    assert ref.q.shape == ref.qd.shape == ref.qdd.shape == (t.size, 6)
    np.testing.assert_allclose(ref.q[0], q0, atol=1e-15)
    np.testing.assert_allclose(ref.qd[0], 0.0, atol=1e-15)
    after = t >= 1.0
    np.testing.assert_allclose(ref.p[after], EIGHT.sample(t[after])[0], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match=r"q_start must have shape \(6,\)"):
        multisection_reference(UNEQUAL, EIGHT, t, q_start=np.zeros(3))


def test_non_periodic_paths_need_a_span():
    from softarm.model.references import TaskPath

    class Ramp(TaskPath):
        def sample(self, t):
            t = np.asarray(t, dtype=float)
            p = np.column_stack([0.02 * t, 0.0 * t, 0.2 + 0.01 * t])
            return p, np.tile([0.02, 0.0, 0.01], (t.size, 1)), np.zeros((t.size, 3))

    with pytest.raises(ValueError, match="not periodic: give t_span"):
        redundant_path_reference(UNEQUAL, Ramp())
    r = redundant_path_reference(UNEQUAL, Ramp(), (0.0, 1.0))
    t = np.linspace(0.0, 1.0, 11)
    ref = r(t)
    np.testing.assert_allclose(tip_positions(UNEQUAL, ref.q), Ramp().sample(t)[0], atol=1e-9)
    jq = np.array([UNEQUAL.jacobian(q) @ qd for q, qd in zip(ref.q, ref.qd)])
    np.testing.assert_allclose(jq, Ramp().sample(t)[1], atol=1e-8)     # J qd = p dot


def test_solved_references_are_cached_and_read_only(refs):
    again = redundant_path_reference(UNEQUAL, CIRCLE)
    assert again is refs["circle"]
    assert not again.grid_q.flags.writeable and not again.spline.c.flags.writeable
    other = redundant_path_reference(UNEQUAL, Circle(height=0.23, omega=1.0))
    assert other is not again     # another path (its period differs)


def test_option_errors():
    with pytest.raises(ValueError, match=r"q0 must be 6 finite elongations"):
        posture_ik(UNEQUAL, [0.0, 0.0, 0.25], np.zeros(3))
    with pytest.raises(ValueError, match="tol must be a finite number > 0"):
        redundant_path_reference(UNEQUAL, CIRCLE, tol=0.0)
    with pytest.raises(ValueError, match="max_strain must be a finite number > 0"):
        posture_ik(UNEQUAL, [0.0, 0.0, 0.25], max_strain=float("nan"))
    with pytest.raises(TypeError, match="path must be a TaskPath"):
        redundant_path_reference(UNEQUAL, "circle")
    with pytest.raises(TypeError, match="MultiSectionArm or an Arm"):
        posture_weight("arm")
    with pytest.raises(ValueError, match=r"t must be a non-empty 1-D array"):
        multisection_reference(UNEQUAL, CIRCLE, np.array([]))
