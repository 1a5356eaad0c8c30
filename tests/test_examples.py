"""The examples keep working (they are documentation that runs)."""

import importlib.util
from pathlib import Path

from softarm.twin.plant import RigModel

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def test_custom_controller_example_runs_and_tracks():
    spec = importlib.util.spec_from_file_location("custom_controller",
                                                  EXAMPLES / "custom_controller.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(duration=4.0)
    assert set(out) == {"PID-FF", "AP"}
    assert 0 < out["PID-FF"] < 30 and 0 < out["AP"] < 30


def test_stiffer_rig_example_overrides_only_what_it_says():
    rig = RigModel.from_toml(EXAMPLES / "stiffer-rig.toml")
    base = RigModel.preset("paper-rig")
    assert rig.arm.stiffness == (640.0, 620.0, 655.0)
    assert rig.regulator.time_constant == 0.05
    assert rig.arm.mass == base.arm.mass and rig.encoder == base.encoder


def test_readme_python_snippets_run(tmp_path, monkeypatch):
    import re

    text = (EXAMPLES.parent / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks
    monkeypatch.chdir(tmp_path)          # the snippets write into out/
    for code in blocks:
        exec(compile(code, "README.md", "exec"), {})
    assert (tmp_path / "out").is_dir()
