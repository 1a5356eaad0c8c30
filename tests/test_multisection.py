import numpy as np
import pytest

from softarm import Arm
from softarm.model.multisection import MultiSectionArm
from tolerances import EXACT, FINITE_DIFF

ARM = Arm.paper()


def test_one_section_is_the_arm():
    ms = MultiSectionArm((ARM,))
    q = np.array([0.01, 0.03, 0.02])
    np.testing.assert_allclose(ms.tip_position(q), ARM.tip_position(q), atol=EXACT)
    np.testing.assert_allclose(ms.jacobian(q), ARM.jacobian(q), atol=EXACT)


def test_straight_sections_stack_their_lengths():
    ms = MultiSectionArm((ARM, ARM.replace(length0=0.1)))
    q = np.r_[np.full(3, 0.01), np.full(3, 0.02)]
    np.testing.assert_allclose(ms.tip_position(q), [0, 0, 0.15 + 0.01 + 0.1 + 0.02], atol=EXACT)


def test_jacobian_against_finite_differences():
    ms = MultiSectionArm((ARM, ARM.replace(length0=0.12, actuator_radius=0.02), ARM))
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(-0.01, 0.05, 9)
        h = 1e-6
        fd = np.column_stack([(ms.tip_position(q + h * e) - ms.tip_position(q - h * e)) / (2 * h)
                              for e in np.eye(9)])
        np.testing.assert_allclose(ms.jacobian(q), fd, atol=FINITE_DIFF)


def test_second_section_rides_on_the_first():
    ms = MultiSectionArm((ARM, ARM))
    q = np.r_[0.0, 0.03, 0.03, np.zeros(3)]      # bend section 1 only
    t1 = ARM.transform(q[:3], 1.0)
    # section 2 straight: tip = end of section 1 + L0 along its end-plate axis
    np.testing.assert_allclose(ms.tip_position(q), t1[:3, 3] + ARM.length0 * t1[:3, 2],
                               atol=EXACT)


def test_inverse_kinematics_round_trip_and_errors():
    ms = MultiSectionArm((ARM, ARM))
    target = ms.tip_position(np.array([0.0, 0.02, 0.03, 0.03, 0.0, 0.01]))
    q = ms.inverse_kinematics(target)
    np.testing.assert_allclose(ms.tip_position(q), target, atol=1e-9)
    with pytest.raises(ValueError, match="not reached"):
        ms.inverse_kinematics([0.0, 0.0, 2.0])           # far beyond any elongation
    with pytest.raises(ValueError, match=r"q must have shape \(6,\)"):
        ms.tip_position(np.zeros(3))
    with pytest.raises(ValueError, match="non-empty sequence of Arm"):
        MultiSectionArm(())
