import pytest

from softarm import Arm
from softarm.twin.plant import RigModel, load_rig


def test_presets_load_and_differ_from_nominal():
    nominal = RigModel.preset("nominal")
    rig = RigModel.preset("paper-rig")
    assert nominal.arm == Arm.paper()
    assert rig.arm.stiffness != nominal.arm.stiffness
    assert rig.arm.mass > nominal.arm.mass


def test_rig_toml_round_trip(tmp_path):
    rig = RigModel.preset("paper-rig")
    rig.to_toml(tmp_path / "r.toml")
    assert RigModel.from_toml(tmp_path / "r.toml") == rig


def test_partial_rig_file_over_paper_rig(tmp_path):
    path = tmp_path / "stiffer.toml"
    path.write_text("stiffness = [700.0, 700.0, 700.0]\n[regulator]\ndead_time = 0.01\n")
    rig = load_rig(str(path))
    base = RigModel.preset("paper-rig")
    assert rig.arm.stiffness == (700.0, 700.0, 700.0)
    assert rig.regulator.dead_time == 0.01
    assert rig.regulator.time_constant == base.regulator.time_constant
    assert rig.arm.mass == base.arm.mass


def test_identified_arm_file_is_a_rig_file(tmp_path):
    Arm.paper().replace(mass=1.3).to_toml(tmp_path / "identified.toml")
    rig = RigModel.from_toml(tmp_path / "identified.toml")
    assert rig.arm.mass == 1.3


@pytest.mark.parametrize("text, message", [
    ("stifness = [1.0, 1.0, 1.0]\n", "unknown Arm key"),
    ("[regulator]\ndeadtime = 0.1\n", r"\[regulator\].*unknown regulator key"),
    ("[limits]\nelongation_max = -1.0\n", "limits"),
    ("mass = \n", "not valid TOML"),
])
def test_bad_rig_files_name_the_problem(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        RigModel.from_toml(path)


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown rig preset"):
        RigModel.preset("nope")


def test_a_multi_section_preset_given_to_a_one_section_command_names_the_commands():
    from softarm.twin.plant import load_rig
    with pytest.raises(ValueError, match="'two-section' is a multi-section rig: softarm track"):
        load_rig("two-section")
    with pytest.raises(ValueError, match="multi-section rig"):
        RigModel.preset("two-section")
    with pytest.raises(ValueError) as info:
        load_rig("nonsense")
    assert "multi-section" not in str(info.value)
