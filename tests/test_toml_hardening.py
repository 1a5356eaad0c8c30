"""Issue 10 item 5: every rig/arm TOML field is type-, finiteness- and range-checked, with the
error naming the field; bad bytes get a line; deep nesting and huge arrays are refused short;
an impossible rig is refused with the reason by every command that loads one."""

import pytest
from click.testing import CliRunner

from softarm.cli import main
from softarm.model.parameters import Arm
from softarm.twin.plant import load_rig


@pytest.mark.parametrize("text, field", [
    ("[regulator]\ndac_bits = inf\n", "regulator.dac_bits"),
    ("[regulator]\ndac_bits = 8.5\n", "regulator.dac_bits"),
    ('[regulator]\nv_max = "5"\n', "regulator.v_max"),
    ("[regulator]\nv_max = nan\n", "regulator.v_max"),
    ("[regulator]\ntime_constant = 1e300\n", "regulator.time_constant"),
    ("[regulator]\ndead_time = inf\n", "regulator.dead_time"),
    ("[regulator]\np_min = [1, 2]\n", "regulator.p_min"),
    ("[regulator]\ngain_error = \"x\"\n", "regulator.gain_error"),
    ("[encoder]\npulses_per_rev = 0.5\n", "encoder.pulses_per_rev"),
    ("[encoder]\npulses_per_rev = 1e30\n", "encoder.pulses_per_rev"),
    ("[encoder]\nrotor_radius = true\n", "encoder.rotor_radius"),
    ("[limits]\nelongation_max = inf\n", "limits.elongation_max"),
    ("[limits]\nhysteresis_max = nan\n", "limits.hysteresis_max"),
    ("[camera]\nrate_hz = 1e300\n", "camera.rate_hz"),
    ("[camera]\nlatency = {a = 1}\n", "camera.latency"),
    ("[pressure_sensor]\nnoise_std = inf\n", "pressure_sensor.noise_std"),
    ("[velocity_filter]\ncutoff_hz = -1\n", "velocity_filter.cutoff_hz"),
    ("[actuator]\ndead_volume = 1e300\n", "actuator.dead_volume"),
    ("[actuator]\narea_ratio = [1, 1]\n", "actuator.area_ratio"),
    ("name = 5\n", "name"),
    ('name = ""\n', "name"),
    ('name = "a\\"b"\n', "name"),  # to_toml could not write it back
    ('mass = "1.2"\n', "mass"),
    ("mass = 1e300\n", "mass"),
    ("piston_area = 1e10\n", "piston_area"),
    ("stiffness = [1, 2]\n", "stiffness"),
    ('stiffness = "538"\n', "stiffness"),
    ("gravity = [0, 0, 1e9]\n", "gravity"),
    ("hysteresis_alpha = inf\n", "hysteresis_alpha"),
    ("regulator = 5\n", "regulator"),
    ("[bogus]\nx = 1\n", "bogus"),
])
def test_bad_rig_values_name_the_field(tmp_path, text, field):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ValueError) as info:
        load_rig(f)
    msg = str(info.value)
    assert field in msg and str(f) in msg, msg
    assert len(msg) < 400, msg


@pytest.mark.parametrize("text, words", [
    # over paper-rig (bending stiffness -92 N/m) no stiffness is also a negative bending one
    ("stiffness = 0\n", "stiffness negative"),
    ("piston_area = 0.5\n", "no static equilibrium"),
    ("stiffness = [1e-3, 1e-3, 1e-3]\nmass = 900\n", "stiffness negative"),
    ("stiffness = [1e-3, 1e-3, 1e-3]\nmass = 900\n[actuator]\nbending_stiffness = 0\n",
     "no static equilibrium"),
])
def test_impossible_rig_is_refused_with_the_reason(tmp_path, text, words):
    f = tmp_path / "impossible.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=words) as info:
        load_rig(f)
    assert "impossible rig" in str(info.value) and str(f) in str(info.value)


def test_non_utf8_gets_a_line_number(tmp_path):
    f = tmp_path / "latin1.toml"
    f.write_bytes(b"mass = 1.2\n# caf\xe9 au lait\nlength0 = 0.15\n")
    with pytest.raises(ValueError, match="line 2: not UTF-8"):
        load_rig(f)
    with pytest.raises(ValueError, match="line 2: not UTF-8"):
        Arm.from_toml(f, base=Arm())


def test_deep_nesting_and_huge_arrays_are_refused_short(tmp_path):
    f = tmp_path / "deep.toml"
    f.write_text("stiffness = " + "[" * 20000 + "]" * 20000 + "\n")
    with pytest.raises(ValueError, match="nested") as info:
        load_rig(f)
    assert len(str(info.value)) < 300
    f.write_text("stiffness = [[[[[1]]]]]\n")  # parses, but deeper than any rig file needs
    with pytest.raises(ValueError, match="nested"):
        load_rig(f)
    f.write_text("stiffness = [" + "1.0, " * 200_000 + "]\n")  # ~1 MB
    with pytest.raises(ValueError, match="too large") as info:
        load_rig(f)
    assert len(str(info.value)) < 300
    f.write_text("stiffness = [" + "1.0, " * 20_000 + "]\n")
    with pytest.raises(ValueError, match="stiffness") as info:
        Arm.from_toml(f, base=Arm())
    assert len(str(info.value)) < 400


def test_integral_floats_are_accepted_as_counts(tmp_path):
    f = tmp_path / "ok.toml"
    f.write_text("[encoder]\npulses_per_rev = 600.0\n[regulator]\nv_max = 5\n")
    rig = load_rig(f)
    assert rig.encoder.pulses_per_rev == 600 and isinstance(rig.encoder.pulses_per_rev, int)
    assert rig.regulator.v_max == 5.0


@pytest.mark.parametrize("args", [
    ["track", "--duration", "3.5", "--rig"],
    ["excite", "--duration", "1", "--out", "x.csv", "--rig"],
    ["rig", "serve", "--sim", "--port", "0", "--rig"],
    ["run", "--rig", "udp://127.0.0.1:9", "--duration", "1", "--rig-model"],
    ["robustness", "--rig"],
    ["paper", "--rig"],
])
def test_commands_refuse_an_impossible_rig_naming_the_file(tmp_path, monkeypatch, args):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "impossible.toml"
    f.write_text("stiffness = 0\n")
    r = CliRunner().invoke(main, [*args, str(f), *(["--out", str(tmp_path / "o")]
                                                   if args[0] in ("track", "robustness", "paper")
                                                   else [])])
    assert r.exit_code == 2, (r.output, r.exception)
    assert "impossible.toml" in r.output and "impossible rig" in r.output
    assert "stiffness" in r.output
    assert "Traceback" not in r.output


@pytest.mark.parametrize("kw", [{"mass": "5"}, {"mass": float("nan")}, {"mass": 1e300},
                                {"mass": True}, {"mass": 0.5, "offset": "abc"},
                                {"mass": 0.5, "offset": (0.0, float("inf"), 0.0)},
                                {"mass": 0.5, "string_length": "x"}])
def test_payload_values_are_checked(kw):
    from softarm.model.payloads import Payload

    with pytest.raises(ValueError, match="payload"):
        Payload(mode="loose", **kw)
