"""The 3-D replay of the N-section study's report: chained geometry, its data, the browser.

The browser test needs a Chromium binary, as tests/test_report_browser.py (whose launch
flags it reuses); Playwright drives it and never downloads a browser of its own.
"""

import json
import re

import numpy as np
import pytest

from softarm.io.animate import arm_geometry, frame_indices, multisection_geometry
from softarm.model.multisection import MultiSectionArm
from softarm.twin.multisection_sim import MultiSectionRig
from softarm.experiments.multisection_study import (MSScenario, MultiSectionStudy, run_scenarios,
                                                    viewer_data)
from softarm.model.parameters import Arm
from softarm.io.reports import VIEWER_MAX_FRAMES, VIEWER_NXI

from test_report_browser import _chromium, headless_page

RIG = MultiSectionRig.preset("two-section")


def _three_sections() -> MultiSectionArm:
    a, b = RIG.arm.sections
    return MultiSectionArm((a, b, Arm.from_dict({"length0": 0.08, "actuator_radius": 0.011},
                                                base=b)))


def _poses(n_sections, seed=3, count=6):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-0.02, 0.04, (count, 3 * n_sections))
    q[0] = 0.0                                   # straight
    q[1, :3] = 0.01                              # section 1 pure extension (straight)
    return q


@pytest.mark.parametrize("arm", [RIG.arm, _three_sections()], ids=["2 sections", "3 sections"])
def test_chained_geometry_is_the_forward_kinematics(arm):
    n = arm.n_sections
    q = _poses(n)
    geo = multisection_geometry(arm, q, n_backbone=VIEWER_NXI, n_disks=5)
    assert geo["backbone"].shape == (q.shape[0], n, VIEWER_NXI, 3)
    assert geo["actuators"].shape == (q.shape[0], n, 3, VIEWER_NXI, 3)
    for f, qf in enumerate(q):
        # the drawn tip is the N-section forward kinematics tip
        np.testing.assert_allclose(geo["backbone"][f, -1, -1], arm.tip_position(qf),
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(geo["tip_frame"][f], arm.transform(qf), rtol=0, atol=1e-12)
        for j in range(1, n):
            # section j's base is section j-1's end plate
            end = arm.transform(qf, section=j - 1, xi=1.0)
            np.testing.assert_allclose(geo["bases"][f, j], end, rtol=0, atol=1e-12)
            np.testing.assert_allclose(geo["backbone"][f, j, 0], end[:3, 3], rtol=0,
                                       atol=1e-12)
            np.testing.assert_allclose(geo["backbone"][f, j, 0], geo["backbone"][f, j - 1, -1],
                                       rtol=0, atol=1e-12)
            # a mid-section disk: the chained transform at xi = 1/2
            mid = arm.transform(qf, section=j, xi=0.5)[:3, 3]
            np.testing.assert_allclose(geo["backbone"][f, j, VIEWER_NXI // 2], mid, rtol=0,
                                       atol=1e-12)
        # actuators sit at their radius around the backbone, in the disk plane
        for j, sec in enumerate(arm.sections):
            d = geo["actuators"][f, j] - geo["backbone"][f, j][None]
            np.testing.assert_allclose(np.linalg.norm(d, axis=-1), sec.actuator_radius,
                                       rtol=1e-12)
    # section 1 is drawn as the one-section geometry (its base is the arm's base)
    one = arm_geometry(arm.sections[0], q[:, :3], n_backbone=VIEWER_NXI, n_disks=5)
    np.testing.assert_allclose(geo["backbone"][:, 0], one["backbone"], rtol=0, atol=1e-15)


def test_chained_geometry_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(F, 6\)"):
        multisection_geometry(RIG.arm, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="disk_radius"):
        multisection_geometry(RIG.arm, np.zeros((1, 6)), disk_radius=[0.02, 0.02, 0.02])


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    scs = [MSScenario(c, "figure8", 3.0, 0.5) for c in ("ap", "pdfl")] + \
          [MSScenario(c, "circle", 1.0, 0.0) for c in ("ap", "pdfl")]
    results = run_scenarios(scs, rig=RIG, model=MultiSectionRig.preset(
        "two-section-nominal").arm, duration=3.2)
    out = tmp_path_factory.mktemp("ms") / "study"
    written = MultiSectionStudy(results, {"duration_s": 3.2}).save(out, log_format="csv")
    return results, written["report.html"]


def _decode(b64, unit, n):
    from softarm.io.reports import _replay_decode   # int16, delta-coded varints (viewer.js)
    return _replay_decode(b64, unit, n).ravel()


def test_replay_data_is_the_chained_kinematics_decimated(study):
    results, _ = study
    data = viewer_data(results)
    assert [g["key"] for g in data["groups"]] == ["8-L5-3", "C-F-1"]
    for g in data["groups"]:
        assert [r["label"].split("-")[0] for r in g["runs"]] == ["AP", "PDFL"]  # side by side
        assert g["step"] == pytest.approx(1 / 30)       # 3.2 s: the 30 fps cap applies
    run, res = data["groups"][0]["runs"][0], results[0]
    idx, _ = frame_indices(res.run.t, fps=30.0)
    assert run["n"] == idx.size <= VIEWER_MAX_FRAMES and run["sections"] == 2
    pts = _decode(run["pts"], 1e-4, run["n"]).reshape(run["n"], 2, VIEWER_NXI, 4, 3)
    geo = multisection_geometry(RIG.arm, res.run.q_measured[idx], n_backbone=VIEWER_NXI)
    # int16 in 0.1 mm: the round trip is exact to half a unit
    assert np.max(np.abs(pts[:, :, :, 0] - geo["backbone"])) <= 0.5e-4 + 1e-12
    assert np.max(np.abs(pts[:, :, :, 1:] - geo["actuators"].transpose(0, 1, 3, 2, 4))) \
        <= 0.5e-4 + 1e-12
    # the drawn tip is the rig's FK of the measured q, within the encoders' error of its
    # true tip
    fk = np.array([RIG.arm.tip_position(q) for q in res.run.q_measured[idx]])
    np.testing.assert_allclose(pts[:, -1, -1, 0], fk, atol=0.5e-4 + 1e-12)
    assert np.max(np.abs(pts[:, -1, -1, 0] - res.run.tip[idx])) < 1e-3
    des = _decode(run["des"], 1e-4, run["n"]).reshape(run["n"], 3)
    np.testing.assert_allclose(des, res.run.tip_ref[idx], atol=0.5e-4 + 1e-12)
    err = _decode(run["err"], 1e-5, run["n"]).reshape(run["n"], 2)
    np.testing.assert_allclose(err[:, 0], res.errors()["task"][idx], atol=0.5e-5 + 1e-12)
    pay = _decode(run["pay"], 1e-4, run["n"]).reshape(run["n"], 2, 3)
    sp = res.scenario.payload
    attach = geo["tip_frame"] @ np.r_[sp.offset, 1.0]        # the point on the end plate
    np.testing.assert_allclose(pay[:, 0], attach[:, :3], atol=0.5e-4 + 1e-12)
    # hanging at rest straight below it (+z down): string length + static stretch
    drop = sp.string_length + sp.mass * 9.81 / sp.string_stiffness
    np.testing.assert_allclose(pay[:, 1] - attach[:, :3], np.tile([0, 0, drop], (run["n"], 1)),
                               atol=1e-4 + 1e-3 * drop)
    assert data["groups"][1]["runs"][0]["pay"] is None  # no payload, none drawn


def test_runs_without_samples_or_rig_have_no_replay(study):
    results, _ = study
    no_rig = [r.replace(rig={}) for r in results[:2]]
    assert viewer_data(no_rig)["groups"] == []
    assert viewer_data(results[:1] + no_rig[1:])["groups"][0]["runs"][0]["label"] == \
        results[0].label


def test_report_holds_the_replay_of_every_scenario(study):
    _, report = study
    doc = report.read_text()
    m = re.search(r'<script type="application/json" id="softarm-viewer-data">(.*?)</script>',
                  doc, re.S)
    data = json.loads(m.group(1))
    assert len(data["groups"]) == 2
    for i, g in enumerate(data["groups"]):
        # the viewer sits under its scenario's heading, before the tracking figure
        sect = doc.split(f"<h3 id='scenario-{g['key']}'>")[1].split("<h3")[0]
        assert f"<div class='softarm-viewer' data-group='{i}'></div>" in sect
        assert sect.index("softarm-viewer") < sect.index("<figure>")
    assert "window.softarmViewers" in doc and ".sv-canvas" in doc   # viewer.js, viewer.css


@pytest.mark.skipif(_chromium() is None, reason="no chromium binary (apt-get install chromium; "
                                                "`.ci/run` does it)")
def test_multisection_report_in_headless_chromium(study, tmp_path):
    _, report = study
    with headless_page(report, tmp_path, "window.softarmViewers && "
                       "window.softarmViewers.length == 2") as (page, problems, requests):
        ink = """() => Array.from(document.querySelectorAll('.sv-canvas')).map(c => {
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < d.length; i += 4) {
              if (d[i] < 200 || d[i + 1] < 200 || d[i + 2] < 200) n++; }
            return n / (d.length / 4); })"""
        canvases = page.evaluate(ink)
        assert len(canvases) == 4                   # 2 scenarios x (AP, PDFL)
        assert min(canvases) > 0.005, f"a viewer canvas is blank: ink {canvases}"
        caption0 = page.locator(".sv-caption").first.inner_text()
        page.evaluate("""() => { const s = document.querySelector('.sv-slider');
            s.value = String(Math.round(0.8 * s.max));
            s.dispatchEvent(new Event('input', {bubbles: true})); }""")
        assert page.locator(".sv-caption").first.inner_text() != caption0
        assert "task error" in caption0
        page.locator(".softarm-viewer").first.screenshot(path=str(tmp_path / "viewer.png"))
    assert not problems, problems
    assert all(u.startswith(("file:", "data:")) for u in requests), requests
