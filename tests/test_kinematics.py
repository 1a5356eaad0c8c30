import math

import numpy as np
import pytest

import reference_model as ref
from softarm import Arm
from softarm.model import kinematics as kin
from tolerances import COMPLEX_STEP, EXACT, FINITE_DIFF

ARM = Arm.paper()


def sample_q(rng, n, phi_max=2.5):
    """Elongations spanning the workspace: bending angles up to phi_max, all lengths > 0."""
    out = []
    p = ARM.vector
    while len(out) < n:
        phi = rng.uniform(0.05, phi_max)
        th = rng.uniform(-math.pi, math.pi)
        s = rng.uniform(0.1, 0.25)
        z = np.array([phi * math.cos(th), phi * math.sin(th), s])
        q = np.empty(3)
        kin.q_of_z(p, z, q)
        if np.all(ARM.length0 + q > 0.01):
            out.append(q)
    return out


def test_transform_equals_paper_closed_form():
    rng = np.random.default_rng(1)
    for q in sample_q(rng, 50):
        for xi in (0.0, 0.3, 1.0):
            t_ref = ref.paper_transform(ARM, q, xi)
            np.testing.assert_allclose(ARM.transform(q, xi), t_ref, rtol=0, atol=EXACT,
                                       err_msg=f"transform at q={q}, xi={xi}")


def test_transform_is_rigid():
    rng = np.random.default_rng(2)
    for q in sample_q(rng, 20):
        r = ARM.transform(q, 0.7)[:3, :3]
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=EXACT)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=EXACT)


def test_tip_jacobian_against_complex_step():
    rng = np.random.default_rng(3)
    for q in sample_q(rng, 50):
        np.testing.assert_allclose(ARM.jacobian(q), ref.tip_jacobian(ARM, q),
                                   rtol=COMPLEX_STEP, atol=COMPLEX_STEP * 1e-2)


def test_jacobian_against_finite_differences_through_straight_pose():
    for q in (np.zeros(3), np.full(3, 0.01), np.array([1e-9, 0.0, 0.0])):
        h = 1e-6
        fd = np.column_stack([(ARM.tip_position(q + h * e) - ARM.tip_position(q - h * e)) / (2 * h)
                              for e in np.eye(3)])
        np.testing.assert_allclose(ARM.jacobian(q), fd, atol=FINITE_DIFF)
        assert np.all(np.isfinite(ARM.jacobian(q)))


def test_straight_pose_limits():
    for c in (0.0, 0.02, -0.01):
        q = np.full(3, c)
        np.testing.assert_allclose(ARM.tip_position(q), [0, 0, ARM.length0 + c], atol=EXACT)
        phi, lam, theta = ARM.configuration(q)
        assert phi == 0.0 and lam == math.inf and theta == 0.0
        np.testing.assert_allclose(ARM.transform(q, 0.5)[:3, :3], np.eye(3), atol=EXACT)


def test_no_precision_loss_near_straight():
    # tip_x is odd in u with tip_x = s u / 2 (1 - u^2/12 + ...): for u ~ 1e-8 the linear term
    # is exact to 1e-17, so any division by phi or 1 - cos(phi) would show here.
    for eps in (1e-6, 1e-9, 1e-12):
        q = np.array([-eps, 0.0, 0.0])
        u, _, s = ref.uvs(ARM, q)
        x = ARM.tip_position(q)[0]
        assert x == pytest.approx(s * u / 2, rel=1e-12)


def test_bends_toward_shortest_actuator():
    phi, lam, theta = ARM.configuration([0.0, 0.02, 0.02])
    assert theta == pytest.approx(0.0) and phi > 0
    assert ARM.tip_position([0.0, 0.02, 0.02])[0] > 0


def test_ik_round_trip_over_workspace_including_large_bends():
    rng = np.random.default_rng(4)
    qs = sample_q(rng, 300, phi_max=2.8)
    assert any(ARM.configuration(q)[0] > math.pi / 2 for q in qs)
    for q in qs:
        back = ARM.inverse_kinematics(ARM.tip_position(q))
        np.testing.assert_allclose(back, q, atol=1e-12, err_msg=f"phi={ARM.configuration(q)[0]}")


def test_ik_on_axis_limit_and_near_axis_continuity():
    np.testing.assert_allclose(ARM.inverse_kinematics([0, 0, 0.17]), np.full(3, 0.02), atol=EXACT)
    near = ARM.inverse_kinematics([1e-9, 0, 0.17])
    np.testing.assert_allclose(near, np.full(3, 0.02), atol=1e-8)
    np.testing.assert_allclose(ARM.tip_position(near), [1e-9, 0, 0.17], atol=EXACT)


def test_ik_unreachable_points_raise_with_reason():
    with pytest.raises(ValueError, match="on the arm axis at or behind the base"):
        ARM.inverse_kinematics([0.0, 0.0, -0.1])
    with pytest.raises(ValueError, match=r"actuator \d would need length"):
        ARM.inverse_kinematics([0.02, 0.0, 0.001])
    with pytest.raises(ValueError, match="3 finite numbers"):
        ARM.inverse_kinematics([0.0, np.nan, 0.1])


def test_reference_from_task_derivatives_match_finite_differences():
    # a smooth task-space path: the paper's circle
    p = ARM.vector
    w = 3.0

    def path(t):
        return (np.array([0.05 * math.sin(w * t), 0.05 * math.cos(w * t), 0.19]),
                np.array([0.05 * w * math.cos(w * t), -0.05 * w * math.sin(w * t), 0.0]),
                np.array([-0.05 * w * w * math.sin(w * t), -0.05 * w * w * math.cos(w * t), 0.0]))

    def qref(t):
        q, qd, qdd = np.empty(3), np.empty(3), np.empty(3)
        assert kin.reference_from_task(p, *path(t), q, qd, qdd) == 0
        return q, qd, qdd

    h = 1e-5
    for t in (0.0, 0.4, 1.3):
        q, qd, qdd = qref(t)
        qp, qdp, _ = qref(t + h)
        qm, qdm, _ = qref(t - h)
        np.testing.assert_allclose(qd, (qp - qm) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), atol=1e-7)
        np.testing.assert_allclose(ARM.tip_position(q), path(t)[0], atol=EXACT)


def test_point_jacobian_against_finite_differences():
    rng = np.random.default_rng(5)
    c = np.array([0.03, 0.0, 0.0])
    p = ARM.vector
    for q in sample_q(rng, 10) + [np.zeros(3)]:
        pos, jq = np.empty(3), np.empty((3, 3))
        kin.point_jacobian(p, q, c, pos, jq)
        t = ARM.transform(q, 1.0)
        np.testing.assert_allclose(pos, t[:3, :3] @ c + t[:3, 3], atol=EXACT)
        h = 1e-6
        fd = np.empty((3, 3))
        for j in range(3):
            e = np.zeros(3)
            e[j] = h
            tp, tm = ARM.transform(q + e, 1.0), ARM.transform(q - e, 1.0)
            fd[:, j] = ((tp[:3, :3] @ c + tp[:3, 3]) - (tm[:3, :3] @ c + tm[:3, 3])) / (2 * h)
        np.testing.assert_allclose(jq, fd, atol=FINITE_DIFF)


def test_disk_frames_equals_transform_bit_for_bit():
    # the vectorised numpy disk frames (post-processing: replay, animation) against the
    # compiled transform, over the workspace, the straight pose and both series-term ranges
    rng = np.random.default_rng(7)
    qs = sample_q(rng, 60, phi_max=6.0) + [np.zeros(3), np.full(3, 0.02),
                                           np.array([1e-9, 0.0, -1e-9])]
    xi = np.array([0.0, 0.125, 0.3, 0.5, 0.77, 1.0])
    frames = kin.disk_frames(ARM.vector, np.array(qs), xi)
    assert frames.shape == (len(qs), xi.size, 4, 4)
    for f, q in enumerate(qs):
        for j, x in enumerate(xi):
            assert np.array_equal(frames[f, j], kin.transform(ARM.vector, q, float(x)))
