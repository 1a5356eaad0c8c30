import numpy as np
import pytest

from softarm import Arm
from softarm.model.references import Circle, FigureEight, actuator_reference

ARM = Arm.paper()


@pytest.mark.parametrize("path", [Circle(omega=3.0), FigureEight(omega=1.0)])
def test_reference_is_smooth_from_rest_and_consistent(path):
    dt = 1e-3
    t = np.arange(6000) * dt
    q0 = np.full(3, 0.006)
    ref = actuator_reference(ARM, path, t, q_start=q0, ramp=2.0)
    np.testing.assert_allclose(ref.q[0], q0, atol=1e-15)
    np.testing.assert_allclose(ref.qd[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(ref.qdd[0], 0.0, atol=1e-12)
    # derivatives agree with central differences everywhere, across the end of the ramp too
    np.testing.assert_allclose(ref.qd[1:-1], (ref.q[2:] - ref.q[:-2]) / (2 * dt), atol=2e-6)
    np.testing.assert_allclose(ref.qdd[1:-1], (ref.qd[2:] - ref.qd[:-2]) / (2 * dt), atol=2e-4)
    # after the ramp, the tip is on the path
    p, _, _ = path.sample(t)
    after = t >= 2.0
    np.testing.assert_allclose(ref.p[after], p[after], atol=1e-12)


def test_circle_is_the_papers():
    p, pd, pdd = Circle(omega=1.0).sample(np.array([0.0, np.pi / 2]))
    np.testing.assert_allclose(p, [[0, 0.05, 0.19], [0.05, 0, 0.19]], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(pd, axis=1), 0.05)
