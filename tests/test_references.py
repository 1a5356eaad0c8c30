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


def test_path_reference_cache_returns_fresh_copies_of_the_same_ik():
    from softarm.model import references as refs

    arm = Arm.paper()
    t = np.linspace(0.0, 3.0, 301)
    refs._IK_CACHE.clear()
    first = refs.path_reference(arm, Circle(omega=3.0), t)
    first.q[:] = 0.0          # a caller's edit must not reach the next caller
    again = refs.path_reference(arm, Circle(omega=3.0), t)
    fresh = refs._path_reference(arm, Circle(omega=3.0), t)
    assert len(refs._IK_CACHE) == 1
    for name in ("q", "qd", "qdd"):
        a = getattr(again, name)
        np.testing.assert_array_equal(a, getattr(fresh, name))
        # what the kernels take: writeable, C-contiguous float64
        assert a.flags.writeable and a.flags.c_contiguous and a.dtype == np.float64
    assert np.abs(again.q).max() > 0.01


def test_path_reference_cache_keys_on_path_model_and_times_and_keeps_four():
    from softarm.model import references as refs

    arm = Arm.paper()
    soft = arm.replace(stiffness=(300.0, 300.0, 300.0), length0=0.17)
    t = np.linspace(0.0, 3.0, 301)
    refs._IK_CACHE.clear()
    stiff_q = refs.path_reference(arm, Circle(omega=1.0), t).q
    # the same path and times on another model: its own IK, not the first model's
    soft_q = refs.path_reference(soft, Circle(omega=1.0), t).q
    np.testing.assert_array_equal(soft_q, refs._path_reference(soft, Circle(omega=1.0), t).q)
    assert not np.array_equal(soft_q, stiff_q)
    # other times: another entry
    refs.path_reference(arm, Circle(omega=1.0), t[:100])
    assert len(refs._IK_CACHE) == 3
    for w in (2.0, 3.0, 4.0):
        refs.path_reference(arm, Circle(omega=w), t)
    assert len(refs._IK_CACHE) == refs._IK_CACHE_SIZE == 4
    # first in, first out: the two full-length omega = 1 entries went, the short one stayed
    assert (Circle(omega=1.0), arm.vector.tobytes(), t.tobytes()) not in refs._IK_CACHE
    assert (Circle(omega=1.0), soft.vector.tobytes(), t.tobytes()) not in refs._IK_CACHE
    assert (Circle(omega=1.0), arm.vector.tobytes(), t[:100].tobytes()) in refs._IK_CACHE


def test_circle_center_round_trips_through_describe_and_is_checked():
    from softarm.model import references as refs

    c = Circle(center=[0.01, -0.02], omega=2.0)
    assert c.center == (0.01, -0.02) and hash(c) == hash(Circle(center=(0.01, -0.02), omega=2.0))
    d = c.describe()
    again = Circle(**{k: v for k, v in d.items() if k != "path"})
    assert again == c
    t = np.linspace(0.0, 1.0, 11)
    np.testing.assert_array_equal(refs.path_reference(Arm.paper(), again, t).q,
                                  refs._path_reference(Arm.paper(), c, t).q)
    with pytest.raises(ValueError, match="center must be two numbers"):
        Circle(center=(0.0,))
    with pytest.raises(ValueError, match="center must be finite"):
        Circle(center=(0.0, float("nan")))


def test_path_reference_cache_is_safe_under_threads():
    import sys
    from concurrent.futures import ThreadPoolExecutor

    from softarm.model import references as refs

    arm = Arm.paper()
    t = np.linspace(0.0, 1.0, 51)
    refs._IK_CACHE.clear()
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        with ThreadPoolExecutor(8) as pool:
            outs = list(pool.map(lambda k: refs.path_reference(
                arm, Circle(omega=1.0 + 0.05 * (k % 7)), t).q, range(3000)))
    finally:
        sys.setswitchinterval(old)
    assert len(refs._IK_CACHE) <= refs._IK_CACHE_SIZE
    for k in range(7):
        np.testing.assert_array_equal(
            outs[k], refs._path_reference(arm, Circle(omega=1.0 + 0.05 * k), t).q)


def test_path_reference_does_not_cache_a_user_path():
    from softarm.model import references as refs

    class Drifting(Circle):
        # a user's path whose samples depend on more than its fields
        calls = 0

        def sample(self, t):
            type(self).calls += 1
            p, pd, pdd = super().sample(t)
            return p + [0.0, 0.0, 0.001 * type(self).calls], pd, pdd

    arm = Arm.paper()
    t = np.linspace(0.0, 1.0, 101)
    refs._IK_CACHE.clear()
    a = refs.path_reference(arm, Drifting(), t)
    b = refs.path_reference(arm, Drifting(), t)
    assert Drifting.calls == 2 and not refs._IK_CACHE
    assert not np.array_equal(a.q, b.q)
