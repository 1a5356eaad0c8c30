import math

import numpy as np
import pytest

from softarm import Arm
from softarm.model.parameters import N_PARAMS, P_K, P_M


def test_paper_defaults_match_model_md():
    arm = Arm.paper()
    assert arm.mass == 1.17
    assert arm.stiffness == (538.18, 538.18, 538.18)
    assert arm.damping == (130.42, 130.42, 130.42)
    assert (arm.hysteresis_alpha, arm.hysteresis_beta, arm.hysteresis_gamma) == (4.78, 17.67, -68.95)
    assert arm.length0 == 0.15 and arm.actuator_radius == 0.025
    assert arm.gravity == (0.0, 0.0, 9.81)
    assert arm.inertia_zz == pytest.approx(2 * arm.inertia_xx)


def test_vector_packing_and_immutability():
    arm = Arm.paper().replace(stiffness=(1.0, 2.0, 3.0))
    assert arm.vector.shape == (N_PARAMS,)
    assert arm.vector[P_M] == arm.mass
    assert list(arm.vector[P_K:P_K + 3]) == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError):
        arm.vector[0] = 1.0          # read-only view
    with pytest.raises(AttributeError):
        arm.mass = 2.0               # frozen


def test_toml_round_trip_is_exact(tmp_path):
    arm = Arm.paper().replace(mass=1.0 / 3.0, stiffness=(math.pi, 538.18, 1e-7),
                              gravity=(0.1, -0.2, 9.80665))
    path = tmp_path / "arm.toml"
    arm.to_toml(path)
    back = Arm.from_toml(path)
    assert back == arm
    assert np.array_equal(back.vector, arm.vector)


def test_toml_partial_with_base(tmp_path):
    path = tmp_path / "stiffer.toml"
    path.write_text("stiffness = [600.0, 600.0, 610.0]\n")
    arm = Arm.from_toml(path, base=Arm.paper())
    assert arm.stiffness == (600.0, 600.0, 610.0) and arm.mass == Arm.paper().mass
    with pytest.raises(ValueError, match="missing Arm key"):
        Arm.from_toml(path)


@pytest.mark.parametrize("field, value, message", [
    ("length0", 0.0, "length0 must be > 0"),
    ("actuator_radius", -0.01, "actuator_radius must be > 0"),
    ("mass", -1.0, "mass must be > 0"),
    ("inertia_xx", 0.0, "inertia_xx must be > 0"),
    ("inertia_zz", -1e-4, "inertia_zz must be > 0"),
    ("piston_area", 0.0, "piston_area must be > 0"),
    ("mass", float("nan"), "mass must be finite"),
    ("length0", float("inf"), "length0 must be finite"),
    ("stiffness", (1.0, 2.0), r"stiffness must have shape \(3,\)"),
    ("damping", (1.0, float("nan"), 2.0), "damping must be finite"),
    ("gravity", [[0, 0, 9.81]], r"gravity must have shape \(3,\)"),
    ("stiffness", (-1.0, 1.0, 1.0), "stiffness must be >= 0"),
    ("mass", "heavy", "mass must be a number"),
    ("mass", (1.0, 2.0), "mass must be a single number"),
])
def test_validation_errors_name_field_and_value(field, value, message):
    with pytest.raises(ValueError, match=message):
        Arm.paper().replace(**{field: value})


def test_unknown_keys_rejected(tmp_path):
    with pytest.raises(ValueError, match="unknown Arm field"):
        Arm.paper().replace(stifness=1.0)
    path = tmp_path / "bad.toml"
    path.write_text(Arm.paper().to_toml() + "stifness = [1.0, 1.0, 1.0]\n")
    with pytest.raises(ValueError, match=r"bad.toml: unknown Arm key\(s\) 'stifness' \(did you mean 'stiffness'\?\)"):
        Arm.from_toml(path)


def test_invalid_toml_value_names_file(tmp_path):
    path = tmp_path / "neg.toml"
    path.write_text(Arm.paper().to_toml().replace("mass = 1.17", "mass = -1.17"))
    with pytest.raises(ValueError, match=r"neg.toml: mass must be > 0 \[kg\] \(got -1.17\)"):
        Arm.from_toml(path)
    path.write_text("mass = = 1\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        Arm.from_toml(path)


def test_method_inputs_are_shape_checked():
    with pytest.raises(ValueError, match=r"q must have shape \(3,\)"):
        Arm.paper().tip_position([0.0, 0.0])
    with pytest.raises(ValueError, match=r"xi must be in \[0, 1\]"):
        Arm.paper().transform(np.zeros(3), 1.5)
