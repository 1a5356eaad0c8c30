"""The shipped digital twin (preset paper-rig): provenance files, the report's account of it."""

import json
from importlib import resources

import numpy as np
import pytest

from softarm.experiments.calibration import apply_free, resolve_free
from softarm.twin.plant import RigModel
from softarm.io.reports import _twin_section, twin_provenance

DATA = resources.files("softarm").joinpath("data")
EXAMPLES = __import__("pathlib").Path(__file__).resolve().parents[1] / "examples"


def test_twin_preset_is_the_fit_its_provenance_file_records():
    meta = json.loads(DATA.joinpath("paper-rig-fit.json").read_text())
    base = RigModel.from_toml(EXAMPLES / "twin-base.toml", base=None)
    free = resolve_free([f"{p['name']}={p['lower']}:{p['upper']}" for p in meta["spec"]["free"]],
                        base)
    rebuilt = apply_free(base, free, [meta["best"][p.name] for p in free])
    twin = RigModel.preset("paper-rig")
    assert twin.arm == rebuilt.arm
    assert twin.regulator == rebuilt.regulator and twin.actuator == rebuilt.actuator
    # the preset file says what it is, next to every fitted value
    text = resources.files("softarm.presets").joinpath("paper-rig.toml").read_text()
    assert "FIT to the paper's" in text and text.count("# FITTED") == len(free)


def test_idealised_preset_keeps_the_old_rig_with_every_effect_off():
    ideal = RigModel.preset("paper-rig-idealised")
    assert not ideal.regulator.has_static_errors and ideal.regulator.flow_max == 0
    assert ideal.actuator.is_nominal
    assert ideal.arm.piston_area == 2.5e-4 and ideal.arm.stiffness == (559.7, 522.0, 543.6)


def test_report_section_lists_fitted_and_held_out_cells():
    prov = twin_provenance()
    assert prov is not None
    held = [r for r in prov["holdout"]["cells"] if r["held_out"] == "yes"]
    assert {r["label"] for r in held} == {f"{c}-{p}-3" for c in ("AP", "PDFL")
                                         for p in ("F", "L2", "L5")}

    class Run:
        meta = {"rig": RigModel.preset("paper-rig").to_dict()}
    html = _twin_section([Run()])
    assert "a digital twin, fitted to Table II" in html and "predicted (held out)" in html
    for p in prov["fit"]["meta"]["spec"]["free"]:
        assert p["name"] in html

    class Other:
        meta = {"rig": {**RigModel.preset("paper-rig-idealised").to_dict(), "name": "paper-rig"}}
    assert _twin_section([Other()]) == ""


def test_a_rig_file_can_name_its_base_preset(tmp_path):
    f = tmp_path / "stiffer.toml"
    f.write_text('base = "paper-rig-idealised"\nstiffness = [600.0, 600.0, 600.0]\n')
    rig = RigModel.from_toml(f)
    assert rig.arm.stiffness == (600.0, 600.0, 600.0)
    assert rig.actuator.is_nominal and not rig.regulator.has_static_errors
    # without it, the values not given are the twin's (its fitted effects included)
    g = tmp_path / "plain.toml"
    g.write_text("stiffness = [600.0, 600.0, 600.0]\n")
    assert RigModel.from_toml(g).actuator == RigModel.preset("paper-rig").actuator
    h = tmp_path / "bad.toml"
    h.write_text('base = "no-such"\n')
    with pytest.raises(ValueError, match="base must be a preset name"):
        RigModel.from_toml(h)


def test_twin_reproduces_the_papers_orderings_it_is_claimed_to():
    """The README's and the report's claims on the default twin, on the paper's own seeds:
    PDFL-L5-3 diverges, AP-L5-3 does not, AP beats PDFL and its error grows with speed."""
    from softarm.experiments.study import paper_scenarios, run_scenario
    rig = RigModel.preset("paper-rig")
    model = RigModel.preset("nominal").arm
    scen = {sc.label: (i, sc) for i, sc in enumerate(paper_scenarios())}

    def run(label):
        i, sc = scen[label]
        return run_scenario(sc, rig, model, 20.0, i)     # softarm paper's seed for run i

    ap51, ap53, pd53, pd51 = (run(x) for x in ("AP-L5-1", "AP-L5-3", "PDFL-L5-3", "PDFL-L5-1"))
    assert not pd53.stable and pd53.t[-1] > 10.0           # late, as on the paper's rig
    assert ap53.stable and ap51.stable and pd51.stable
    m = lambda r: r.metrics()["mean_task_mm"]
    assert m(ap53) > m(ap51)                                 # AP's error grows with speed
    assert m(ap51) < m(pd51)                                 # AP better than PDFL
