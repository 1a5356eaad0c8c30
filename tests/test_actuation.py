import numpy as np
import pytest

from softarm.twin.actuation import Regulator, force_to_pressure, regulator_setpoint


def test_setpoint_quantisation_and_clamp():
    reg = Regulator()
    out = np.empty(3)
    regulator_setpoint(reg.vector, np.array([123456.0, 1.0, 9e5]), out)
    step = 0.5e6 / 4095
    assert out[0] == pytest.approx(round(123456.0 / step) * step, abs=1e-6)  # 12-bit setpoint
    assert out[1] == reg.p_min                                              # clamped low
    assert out[2] == reg.p_max                                              # clamped high


def test_ideal_regulator_passes_through():
    out = np.empty(3)
    regulator_setpoint(Regulator.ideal().vector, np.array([123456.789, 6e3, 4e5]), out)
    np.testing.assert_allclose(out, [123456.789, 6e3, 4e5], rtol=1e-15)


def test_force_to_pressure_counts_saturation():
    p = np.empty(3)
    n = force_to_pressure(np.array([-1.0, 26.0, 1e3]), 2.6e-4, 5e3, 5e5, p)
    assert n == 2
    np.testing.assert_allclose(p, [5e3, 1e5, 5e5])


def test_regulator_validation():
    with pytest.raises(ValueError, match="regulator.p_min"):
        Regulator(p_min=6e5)
    with pytest.raises(ValueError, match="regulator.dead_time"):
        Regulator(dead_time=-1.0)
    with pytest.raises(ValueError, match="regulator.dac_bits"):
        Regulator(dac_bits=3.5)
