import math

import numpy as np
import pytest

from softarm import Arm
from softarm.model.kinematics import q_of_z, z_of_q
from softarm.twin.sensing import Encoder, encoder_counts, encoder_elongations, velocity_update

ARM = Arm.paper()


def test_resolution_is_paper_eq1():
    enc = Encoder(pulses_per_rev=600, rotor_radius=0.005)
    # dl = 2 pi r_e p / (4 n): one count
    assert enc.resolution == pytest.approx(2 * math.pi * 0.005 / (4 * 600))
    assert enc.resolution == pytest.approx(13.09e-6, rel=1e-3)


def test_counts_are_integers_of_the_string_elongation():
    enc = Encoder()
    q = np.full(3, 0.02)          # straight: strings elongate like the actuators
    counts = np.zeros(3, dtype=np.int64)
    encoder_counts(ARM.vector, enc.vector, q, counts)
    assert counts.dtype == np.int64
    np.testing.assert_array_equal(counts, np.round(0.02 / enc.resolution))


def test_string_geometry_matches_pcc_at_the_string_radius():
    # a string at radius r_s on actuator i's azimuth has length s - r_s (u cos b + v sin b)
    enc = Encoder(pulses_per_rev=600)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(0.0, 0.06, 3)
        z = np.empty(3)
        z_of_q(ARM.vector, q, z)
        ls = np.empty(3)
        q_of_z(ARM.replace(actuator_radius=enc.string_radius).vector, z, ls)
        counts = np.zeros(3, dtype=np.int64)
        encoder_counts(ARM.vector, enc.vector, q, counts)
        np.testing.assert_array_equal(counts, np.floor(ls / enc.resolution + 0.5))


def test_linear_ratio_compensation_is_exact():
    # with a vanishing count size the chain counts -> compensated q is the identity
    rng = np.random.default_rng(1)
    tiny = np.array([1e-12, 0.035])
    for _ in range(50):
        q = rng.uniform(-0.01, 0.07, 3)
        counts = np.zeros(3, dtype=np.int64)
        encoder_counts(ARM.vector, tiny, q, counts)
        back = np.empty(3)
        encoder_elongations(ARM.vector, tiny, counts, back)
        np.testing.assert_allclose(back, q, atol=2e-12)
    # and with the real encoder, within the compensated quantisation step
    enc = Encoder()
    counts = np.zeros(3, dtype=np.int64)
    q = np.array([0.031, 0.047, 0.012])
    encoder_counts(ARM.vector, enc.vector, q, counts)
    back = np.empty(3)
    encoder_elongations(ARM.vector, enc.vector, counts, back)
    assert np.abs(back - q).max() <= enc.resolution


def test_velocity_filter_converges_to_ramp_slope():
    dt, fc = 1e-3, 40.0
    alpha = np.array([dt, dt / (dt + 1 / (2 * math.pi * fc))])
    q_prev, qd = np.zeros(3), np.zeros(3)
    for k in range(500):
        velocity_update(alpha, np.full(3, 0.1 * k * dt), q_prev, qd, k == 0)
    np.testing.assert_allclose(qd, 0.1, rtol=1e-9)


def test_encoder_validation():
    with pytest.raises(ValueError, match="encoder.string_radius"):
        Encoder(string_radius=0.0)
    with pytest.raises(ValueError, match="encoder.pulses_per_rev"):
        Encoder(pulses_per_rev=-1)
