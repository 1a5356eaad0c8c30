"""`softarm calibrate`: observed-table errors, the loss, free-parameter names, and a small
calibration with known truth (recovered values, held-out predictions, calibrated.toml)."""

import dataclasses
import json
import math

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from softarm.experiments import calibration as cal
from softarm.cli import main
from softarm.twin.plant import RigModel
from softarm.experiments.study import PAPER_TABLE_II


# ---------------------------------------------------------------- observed table
def _write(tmp_path, text, name="obs.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, line, column, words", [
    ("label,mean_task_mm,stable\nAP-F-1,6.8,yes\nAP-F-11,7,yes\n", 3, "label",
     ["unknown label 'AP-F-11'", "did you mean 'AP-F-1'"]),
    ("label,mean_task_mm,stable\nap-l5-3,7,yes\n", 2, "label", ["did you mean 'AP-L5-3'"]),
    ("label,mean_task_mm,stable\nAP-F-1,6.8mm,yes\n", 2, "mean_task_mm",
     ["not a number", "'6.8mm'"]),
    ("label,mean_task_mm,stable\nAP-F-1,-1,yes\n", 2, "mean_task_mm", ["positive"]),
    ("label,mean_task_mm,stable\nAP-F-1,6.8,yes\n\nAP-F-1,6.9,yes\n", 4, "label",
     ["listed twice", "line 2"]),
    ("label,mean_task_mm,stable\nPDFL-L5-3,40,no\n", 2, "mean_task_mm",
     ["marked stable 'no'", "leave it empty"]),
    ("label,mean_task_mm,stable\nAP-F-1,,yes\n", 2, "mean_task_mm", ["needs its mean error"]),
    ("label,mean_task_mm,stable\nAP-F-1,6.8,maybe\n", 2, "stable", ["yes or no", "'maybe'"]),
])
def test_observed_errors_name_file_line_and_column(tmp_path, text, line, column, words):
    p = _write(tmp_path, text)
    with pytest.raises(cal.ObservedTableError) as exc:
        cal.read_observed(p)
    msg = str(exc.value)
    assert str(p) in msg and f"line {line}" in msg and f"column '{column}'" in msg, msg
    for w in words:
        assert w in msg, msg


@pytest.mark.parametrize("text, words", [
    ("", ["empty"]),
    ("\n  \n", ["empty"]),
    ("label,mean_task_mm,stable\n", ["no data rows"]),
    ("label,mean_task,stable\nAP-F-1,6.8,yes\n", ["line 1", "missing column 'mean_task_mm'",
                                                  "did you mean 'mean_task'"]),
])
def test_observed_file_level_errors(tmp_path, text, words):
    p = _write(tmp_path, text)
    with pytest.raises(cal.ObservedTableError) as exc:
        cal.read_observed(p)
    for w in [str(p)] + words:
        assert w in str(exc.value), str(exc.value)


def test_observed_subset_any_order_extra_columns(tmp_path):
    p = _write(tmp_path, "stable,label,note,mean_task_mm\nno,PDFL-L5-3,x,\n"
                         "TRUE,AP-F-3,y,11.5\n")
    t = cal.read_observed(p)
    assert t.labels == ["AP-F-3", "PDFL-L5-3"]            # the paper's order
    assert t["AP-F-3"].mean_task_mm == 11.5 and t["AP-F-3"].stable and t["AP-F-3"].line == 3
    assert t["PDFL-L5-3"].mean_task_mm is None and not t["PDFL-L5-3"].stable


def test_paper_table_ships_and_matches_the_study():
    t = cal.paper_observed()
    assert t.labels == list(PAPER_TABLE_II)
    assert {c.label: c.mean_task_mm for c in t.cells} == PAPER_TABLE_II
    assert PAPER_TABLE_II["PDFL-F-3"] == 38.11 and PAPER_TABLE_II["PDFL-L5-3"] is None


# ---------------------------------------------------------------- loss
def test_cell_loss_is_the_squared_log_ratio_or_the_stability_penalty():
    assert cal.cell_loss(10.0, True, 20.0, True) == pytest.approx(math.log(2) ** 2)
    assert cal.cell_loss(10.0, True, 5.0, True) == pytest.approx(math.log(2) ** 2)
    assert cal.cell_loss(10.0, True, 10.0, True) == 0.0
    assert cal.cell_loss(10.0, True, None, False) == cal.STABILITY_PENALTY
    assert cal.cell_loss(None, False, 12.0, True) == cal.STABILITY_PENALTY
    assert cal.cell_loss(None, False, None, False) == 0.0
    assert cal.cell_loss(10.0, True, None, False, penalty=3.0) == 3.0


def test_study_loss_is_the_mean_over_the_chosen_cells():
    obs = cal.ObservedTable.from_mapping({"AP-F-1": 10.0, "AP-F-3": 10.0, "PDFL-L5-3": None})
    sim = {"AP-F-1": (30.0, True), "AP-F-3": (10.0, True), "PDFL-L5-3": (40.0, True)}
    assert cal.study_loss(obs, sim) == pytest.approx(
        (math.log(3) ** 2 + 0.0 + cal.STABILITY_PENALTY) / 3)
    assert cal.study_loss(obs, sim, ["AP-F-3"]) == 0.0


def test_worst_loss_is_the_largest_agreeing_cell_plus_each_penalty():
    obs = cal.ObservedTable.from_mapping({"AP-F-1": 10.0, "AP-F-3": 10.0, "PDFL-F-1": 20.0,
                                          "PDFL-L5-3": None})
    sim = {"AP-F-1": (30.0, True), "AP-F-3": (12.0, True), "PDFL-F-1": (None, False),
           "PDFL-L5-3": (None, False)}
    worst = cal.study_loss(obs, sim, norm="worst")
    assert worst == pytest.approx(math.log(3) ** 2 + cal.STABILITY_PENALTY)
    # an unstable observed cell that the rig also calls unstable costs nothing either way
    assert cal.study_loss(obs, sim, ["PDFL-L5-3"], norm="worst") == 0.0
    # the worst of agreeing cells, not their mean: halving the best cell's error is no gain
    better = {**sim, "AP-F-3": (10.0, True)}
    assert cal.study_loss(obs, better, norm="worst") == worst
    assert cal.study_loss(obs, better) < cal.study_loss(obs, sim)
    with pytest.raises(ValueError, match="loss norm must be one of mean, worst"):
        cal.study_loss(obs, sim, norm="max")


def test_calibrate_with_the_worst_loss_minimises_and_records_it(tmp_path):
    base = RigModel.preset("nominal")
    obs = cal.ObservedTable.from_mapping({"AP-F-1": 1.5, "AP-F-3": 4.0, "AP-L5-1": 3.0})
    # a budget with room for the profile (20 per free parameter) and a held-out cell: the
    # profile's loop once overwrote the norm (settings["loss"] a float, held-out loss refused)
    res = cal.calibrate(obs, rig=base, free=["stiffness"], budget=20, duration=4.0,
                        loss="worst", check_seeds=0, hold_out="*-3")
    assert res.settings["loss"] == "worst"
    assert res.loss_held_out == pytest.approx(
        cal.study_loss(obs, res.cells, ["AP-F-3"], norm="worst"))
    for e in res.evaluations:
        assert e["loss"] == pytest.approx(cal.study_loss(obs, e["cells"], res.fitted,
                                                         norm="worst"))
    assert res.loss == min(e["loss"] for e in res.evaluations)
    assert "; worst loss " in res.rig_toml().split("# Values without")[0]
    res.save(tmp_path)
    assert "Loss (worst cell)" in (tmp_path / "report.html").read_text()
    with pytest.raises(ValueError, match="loss must be one of mean, worst"):
        cal.calibrate(obs, rig=base, free=["stiffness"], budget=2, duration=4.0, loss="l2")


# ---------------------------------------------------------------- free parameters
@pytest.mark.parametrize("name, words", [
    ("piston_aera", ["unknown free parameter 'piston_aera'", "did you mean 'piston_area'"]),
    ("regulator.time_constnt", ["did you mean 'regulator.time_constant'"]),
    ("regulatr.dead_time", ["did you mean 'regulator.dead_time'", "rig tables:"]),
    ("regulator.dac_bits", ["integer setting"]),
    ("regulator.p_min", ["no bounds known", "regulator.p_min=LO:HI"]),
    ("stiffness[3]", ["index 3 out of range"]),
    ("mass[0]", ["single number"]),
    ("mass=2:1", ["lower < upper"]),
    ("mass=a:b", ["LO:HI"]),
    ("stiffness,stiffness[1]", ["both set stiffness"]),
    ("mass,mass", ["given twice"]),
])
def test_free_names_are_validated(name, words):
    with pytest.raises(ValueError) as exc:
        cal.resolve_free(name, "nominal")
    for w in words:
        assert w in str(exc.value), str(exc.value)


def test_free_parameters_set_the_rig_fields():
    base = RigModel.preset("paper-rig-idealised")
    free = cal.resolve_free("stiffness,damping[2],piston_area,regulator.time_constant,"
                            "regulator.p_min=4000:6000", base)
    assert [p.start for p in free] == [1.0, 1.0, 2.5e-4, 0.03, 5000.0]
    rig = cal.apply_free(base, free, [1.1, 2.0, 3e-4, 0.08, 4500.0])
    assert rig.arm.stiffness == pytest.approx(np.array(base.arm.stiffness) * 1.1)
    assert rig.arm.damping == pytest.approx(base.arm.damping[:2] + (base.arm.damping[2] * 2,))
    assert rig.arm.piston_area == 3e-4 and rig.regulator.time_constant == 0.08
    assert rig.regulator.p_min == 4500.0
    assert rig.arm.mass == base.arm.mass and rig.encoder == base.encoder
    assert free[-1].bounds_source == "user"
    # every registry entry resolves on today's rig, or names a field the rig lacks (new ones)
    known = cal._known_names(base)
    for name in cal.REGISTRY:
        if name in known:
            cal.resolve_free(name, base)


# ---------------------------------------------------------------- calibration, known truth
TRUTH = {"piston_area": 2.9e-4, "regulator.time_constant": 0.08}
FIT = ["AP-F-1", "PDFL-F-1", "AP-L5-1", "PDFL-L5-1"]
HELD = ["AP-F-3", "PDFL-F-3"]
DURATION = 5.0


@pytest.fixture(scope="module")
def synthetic():
    """A rig the calibration does not know (nominal with two values moved), its table, and a
    calibration of the 1 rad/s cells from `nominal`, the 3 rad/s cells held out."""
    base = RigModel.preset("nominal")
    free = cal.resolve_free(list(TRUTH), base)
    truth = cal.apply_free(base, free, list(TRUTH.values()))
    obs_table = cal.ObservedTable.from_mapping({k: 1.0 for k in FIT + HELD})
    prob = cal._Problem(obs_table, tuple(FIT + HELD), (), truth, base.arm, (), DURATION, 0)
    cells = prob.simulate([])
    assert all(c[1] for c in cells.values())
    observed = {k: c[0] for k, c in cells.items()}
    res = cal.calibrate(observed, rig=base, free=list(TRUTH), hold_out="*-3", duration=DURATION,
                        jobs=1, seed=0, budget=60, polish=True)
    return base, observed, res


def test_calibration_recovers_known_truth(synthetic):
    base, observed, res = synthetic
    assert len(res.evaluations) <= 60
    assert res.fitted == FIT and res.held_out == HELD
    # the start (nominal) is far off: 11 % in area, a factor 2.7 in lag
    start = res.evaluations[0]
    assert start["x"] == [2.6e-4, 0.03] and start["loss"] > 0.05
    fitted = dict(zip([p.name for p in res.free], res.x))
    assert fitted["piston_area"] == pytest.approx(TRUTH["piston_area"], rel=0.02)
    assert fitted["regulator.time_constant"] == pytest.approx(
        TRUTH["regulator.time_constant"], rel=0.1)
    assert res.loss < 1e-3
    # the held-out cells (not fitted) are predicted within 5 %
    for lab in HELD:
        assert res.cells[lab][0] == pytest.approx(observed[lab], rel=0.05), lab
    assert res.loss_held_out < 0.0025
    h = res.history()
    assert (np.diff(h["best_loss"]) <= 0).all() and h["best_loss"].iloc[-1] == res.loss


def test_calibration_table_marks_the_held_out_cells(synthetic, tmp_path):
    _, observed, res = synthetic
    written = res.save(tmp_path)
    df = pd.read_csv(written["calibration.csv"])
    assert list(df.columns) == ["label", "observed_mm", "simulated_mm", "stable_observed",
                                "stable_simulated", "held_out"]
    order = ["AP-F-1", "PDFL-F-1", "AP-F-3", "PDFL-F-3", "AP-L5-1", "PDFL-L5-1"]  # the paper's
    assert list(df.label) == order
    assert dict(zip(df.label, df.held_out)) == {**{k: "no" for k in FIT},
                                                **{k: "yes" for k in HELD}}
    assert df.observed_mm.tolist() == pytest.approx([observed[k] for k in order])
    meta = json.loads(written["calibration.json"].read_text())
    assert meta["spec"]["held_out_cells"] == HELD and meta["settings"]["seed"] == 0
    assert set(meta["best"]) == set(TRUTH) and len(meta["identifiability"]) == 2
    html = written["report.html"].read_text()
    assert "Held out: predictions" in html and "data:image/png;base64," in html
    assert written["convergence.png"].stat().st_size > 1000


def test_calibrated_toml_loads_back_and_reproduces_the_numbers(synthetic, tmp_path):
    base, _, res = synthetic
    path = res.save(tmp_path)["calibrated.toml"]
    text = path.read_text()
    assert "FITTED piston_area" in text and "FITTED regulator.time_constant" in text
    assert "fitted by softarm calibrate to" in text and "[0.0002, 0.00034]" in text
    rig = RigModel.from_toml(path)
    assert rig.to_dict() == {**res.rig.to_dict(), "name": rig.name}
    # loaded over a different base it is still complete
    assert RigModel.from_toml(path, base="paper-rig").to_dict() == rig.to_dict()
    again = cal._Problem(res.observed, tuple(FIT + HELD), (), rig, base.arm, (), DURATION,
                         0).simulate([])
    for lab in FIT + HELD:
        assert again[lab][0] == res.cells[lab][0], lab


def test_seed_check_reports_the_verdicts_over_the_seeds(synthetic, tmp_path):
    _, _, res = synthetic
    # default: the best point's cells at its own seed and 3 more
    assert set(res.seed_check) == set(FIT + HELD)
    for lab, c in res.seed_check.items():
        assert c["seeds"] == 4 and c["stable"] == 4 and c["robust"], lab
        assert c["min_mm"] <= res.cells[lab][0] <= c["max_mm"]
    assert res.fragile_cells == [] and "same at all 4 seeds" in res.seed_summary()
    meta = json.loads(res.save(tmp_path)["calibration.json"].read_text())
    assert meta["seed_check"]["AP-F-1"]["seeds"] == 4 and meta["settings"]["check_seeds"] == 3
    assert "Seed check" in (tmp_path / "report.html").read_text()


def test_seed_check_flags_a_verdict_that_depends_on_the_noise():
    late = "unstable: actuator elongation outside its physical range at t = 19.598 s"
    a = {"PDFL-L5-3": (None, False, late), "AP-F-1": (5.0, True, "completed")}
    b = {"PDFL-L5-3": (60.0, True, "completed"), "AP-F-1": (5.5, True, "completed")}
    chk = cal.seed_check([a, b, a], 20.0)
    assert chk["PDFL-L5-3"] == {"seeds": 3, "stable": 1, "min_mm": 60.0, "max_mm": 60.0,
                                "diverged_at_s": [19.598, 19.598], "late": True,
                                "robust": False}
    assert chk["AP-F-1"]["robust"] and chk["AP-F-1"]["min_mm"] == 5.0
    assert not chk["AP-F-1"]["late"]
    early = {"PDFL-L5-3": (None, False, "unstable: ... at t = 6.2 s"), "AP-F-1": a["AP-F-1"]}
    assert not cal.seed_check([early, early], 20.0)["PDFL-L5-3"]["late"]


def test_seed_check_uses_seeds_the_search_never_saw(monkeypatch):
    # with seeds = 2 the search simulates offsets 0 and 1000; the check must use others
    seen = {"search": set(), "check": set()}
    phase = ["search"]
    real = cal._Problem.simulate

    def spy(self, x, labels=None, seed_offset=0, rig=None):
        seen[phase[0]].add(seed_offset)
        return real(self, x, labels, seed_offset, rig)
    monkeypatch.setattr(cal._Problem, "simulate", spy)
    real_batch = cal._seed_batch

    def batch(problem, items):
        phase[0] = "check"
        return real_batch(problem, items)
    monkeypatch.setattr(cal, "_seed_batch", batch)
    base = RigModel.preset("nominal")
    res = cal.calibrate({"AP-F-1": 1.5}, rig=base, free=["stiffness"], budget=3,
                        duration=4.0, seeds=2, check_seeds=2)
    assert seen["search"] == {0, cal.SEED_STRIDE}
    assert seen["check"] == {2 * cal.SEED_STRIDE, 3 * cal.SEED_STRIDE}
    assert res.seed_check["AP-F-1"]["seeds"] == 3


def test_bounds_that_give_an_invalid_rig_are_refused_before_the_search():
    base = RigModel.preset("nominal")
    with pytest.raises(ValueError, match="--free actuator.bending_stiffness: its bound -5000"):
        cal.calibrate({"AP-F-1": 1.5}, rig=base, free=["actuator.bending_stiffness=-5000:0"],
                      budget=3, duration=4.0)
    # a combination of valid values that the rig refuses costs INVALID_LOSS, with the reason
    free = tuple(cal.resolve_free(["stiffness=0.7:1.4", "actuator.bending_stiffness=-450:0"],
                                  base))
    obs = cal.ObservedTable.from_mapping({"AP-F-1": 1.5})
    prob = cal._Problem(obs, ("AP-F-1",), (), base, base.arm, free, 4.0, 0)
    loss, cells = prob.evaluate([0.7, -450.0])
    assert loss == cal.INVALID_LOSS and "bending_stiffness" in cells["AP-F-1"][2]


def test_loss_over_several_seeds_is_the_mean_of_the_per_seed_losses():
    base = RigModel.preset("paper-rig")              # noisy sensors and valves
    obs = cal.ObservedTable.from_mapping({"AP-F-1": 1.5, "PDFL-F-1": 3.0})
    one = cal._Problem(obs, ("AP-F-1", "PDFL-F-1"), (), base,
                       RigModel.preset("nominal").arm, (), 4.0, 0)
    two = dataclasses.replace(one, seeds=2)
    l2, cells = two.evaluate([])
    l0 = cal.study_loss(obs, one.simulate([]))
    l1 = cal.study_loss(obs, one.simulate([], seed_offset=cal.SEED_STRIDE))
    assert l0 != l1                                   # the noise moves the cells
    assert l2 == pytest.approx((l0 + l1) / 2, rel=1e-14)
    assert cells == one.simulate([])                  # reported: the first seed's cells
    with pytest.raises(ValueError, match="seeds must be an integer"):
        cal.calibrate(obs, rig=base, free=["stiffness"], budget=2, duration=4.0, seeds=0)


# ---------------------------------------------------------------- command line
def test_cli_reports_file_errors_and_usage(tmp_path):
    bad = _write(tmp_path, "label,mean_task_mm,stable\nAP-F-1,abc,yes\n")
    r = CliRunner().invoke(main, ["calibrate", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "line 2" in r.output and "mean_task_mm" in r.output, r.output
    assert "Traceback" not in r.output
    r = CliRunner().invoke(main, ["calibrate", str(bad), "--paper"])
    assert r.exit_code == 2 and "exactly one" in r.output
    r = CliRunner().invoke(main, ["calibrate", "--paper", "--free", "piston_aera"])
    assert r.exit_code == 2 and "did you mean 'piston_area'" in r.output
    r = CliRunner().invoke(main, ["calibrate", "--paper", "--hold-out", "XX-*", "--budget", "2",
                                  "--duration", "4", "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "matches no observed label" in r.output


def test_cli_small_run_writes_every_file(tmp_path):
    obs = _write(tmp_path, "label,mean_task_mm,stable\nAP-F-1,2.0,yes\nAP-F-3,5.0,yes\n")
    out = tmp_path / "calib"
    r = CliRunner().invoke(main, ["calibrate", str(obs), "--out", str(out), "--duration", "4",
                                  "--budget", "6", "--jobs", "1", "--free",
                                  "piston_area,stiffness[0]", "--hold-out", "*-3"])
    assert r.exit_code == 0, r.output
    for name in ("calibrated.toml", "calibration.csv", "evaluations.csv", "convergence.png",
                 "calibration.json", "report.html"):
        assert (out / name).is_file(), name
    assert "observed [mm]" in r.output and "held out" in r.output and "[0.7, 1.4]" in r.output
    rig = RigModel.from_toml(out / "calibrated.toml")
    df = pd.read_csv(out / "evaluations.csv")
    best = df.loc[df.loss.idxmin()]
    assert rig.arm.piston_area == best["piston_area"]
    assert rig.arm.stiffness[0] == pytest.approx(538.18 * best["stiffness[0]"])


def test_profile_verdict_needs_a_rise_on_every_side():
    from softarm.experiments.calibration import IDENT_ABS, identifiability, resolve_free
    free = resolve_free("piston_area", "nominal")
    evals = [{"loss": 1.0, "x": [2.6e-4]}, {"loss": 2.0, "x": [2.2e-4]}]
    up = identifiability(free, evals, [{"name": "piston_area", "minus": 2 * IDENT_ABS,
                                        "plus": 3 * IDENT_ABS}])
    down = identifiability(free, evals, [{"name": "piston_area", "minus": -2 * IDENT_ABS,
                                          "plus": 3 * IDENT_ABS}])
    assert up[0]["pinned"] is True
    assert down[0]["pinned"] is False      # not at a minimum along it: not pinned
