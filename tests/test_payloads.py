import numpy as np
import pytest

from softarm import Arm
from softarm.model.kinematics import point_jacobian
from softarm.model.payloads import Payload, loose_payload_force
from softarm.twin.plant import static_equilibrium

ARM = Arm.paper()


def test_hanging_payload_pulls_with_its_weight_through_jc_transpose():
    pay = Payload.loose(0.5)
    q = np.array([0.03, 0.04, 0.05])
    xp = pay.hanging_position(ARM, q)
    f, jc, pos = np.empty(3), np.empty((3, 3)), np.empty(3)
    tension = loose_payload_force(ARM.vector, pay.vector, q, np.zeros(3), xp, np.zeros(3), pos,
                                  f, jc)
    g = np.asarray(ARM.gravity)
    np.testing.assert_allclose(f, pay.mass * g, rtol=1e-9)
    assert tension == pytest.approx(pay.mass * 9.81, rel=1e-9)
    # the generalised load is J_c^T m g, J_c of the attachment point (not the tip centre)
    p2, j2 = np.empty(3), np.empty((3, 3))
    point_jacobian(ARM.vector, q, np.asarray(pay.offset), p2, j2)
    np.testing.assert_allclose(jc.T @ f, j2.T @ (pay.mass * g), rtol=1e-9)
    assert not np.allclose(j2, ARM.jacobian(q))


def test_slack_string_pushes_nothing():
    pay = Payload.loose(0.2)
    q = np.full(3, 0.02)
    f, jc, pos = np.empty(3), np.empty((3, 3)), np.empty(3)
    tip = ARM.tip_position(q) + np.asarray(pay.offset)
    tension = loose_payload_force(ARM.vector, pay.vector, q, np.zeros(3),
                                  tip + np.array([0, 0, 0.02]), np.zeros(3), pos, f, jc)
    assert tension == 0.0 and np.all(f == 0.0)


def test_static_equilibrium_with_payload_balances_forces():
    pay = Payload.rigid(0.5)
    p = np.array([9e4, 7e4, 8e4])
    q = static_equilibrium(ARM, p, pay)
    pos, jc = np.empty(3), np.empty((3, 3))
    point_jacobian(ARM.vector, q, np.asarray(pay.offset), pos, jc)
    resid = (np.asarray(ARM.stiffness) * q + ARM.gravity_vector(q) - ARM.piston_area * p
             - jc.T @ (pay.mass * np.asarray(ARM.gravity)))
    assert np.abs(resid).max() < 1e-9


def test_labels_follow_the_paper():
    assert Payload.none().label == "F"
    assert Payload.loose(0.2).label == "L2"
    assert Payload.loose(0.5).label == "L5"
    assert Payload.rigid(0.5).label == "R5"
    with pytest.raises(ValueError, match="payload mode"):
        Payload(mass=0.1, mode="glued")
