"""report.html in a real browser (headless Chromium through Playwright), and the viewer's data.

The browser test needs a Chromium binary (``.ci/run`` installs Debian's ``chromium`` when it is
missing); Playwright drives it and never downloads a browser of its own.
"""

import contextlib
import os
import shutil

import numpy as np
import pytest

from softarm.io.animate import Scene, arm_geometry, frame_indices
from softarm.io.reports import VIEWER_MAX_FRAMES, VIEWER_NXI, viewer_data, write_study
from softarm.experiments.study import Scenario, run_study

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return "/usr/bin/chromium" if os.access("/usr/bin/chromium", os.X_OK) else None


@contextlib.contextmanager
def headless_page(report, tmp_path, ready: str):
    """The report opened in headless Chromium, once `ready` (a JS expression) holds: yields
    (page, problems, requests) -- console errors and page errors, every URL requested."""
    from playwright.sync_api import sync_playwright

    problems, requests = [], []
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=_chromium(), headless=True,
            args=CHROMIUM_FLAGS, viewport={"width": 1400, "height": 1000})
        try:
            page = ctx.new_page()
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
                    if m.type == "error" else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(report.as_uri(), wait_until="load")
            page.wait_for_function(ready)
            yield page, problems, requests
        finally:
            ctx.close()


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    results = run_study([Scenario("ap", 3.0, 0.5), Scenario("pdfl", 3.0, 0.5)], duration=4.0)
    out = tmp_path_factory.mktemp("report")
    written = write_study(results, out, settings={"duration_s": 4.0})
    return results, written["report.html"]


def _decode(b64, unit, n):
    from softarm.io.reports import _replay_decode   # int16, delta-coded varints (viewer.js)
    return _replay_decode(b64, unit, n).ravel()


def test_viewer_data_is_the_kinematics_decimated(study):
    results, _ = study
    data = viewer_data(results)
    (group,) = data["groups"]               # AP and PDFL of one scenario side by side
    assert [r["label"] for r in group["runs"]] == ["AP-L5-3", "PDFL-L5-3"]
    run = group["runs"][0]
    scene = Scene.from_result(results[0])
    idx, _ = frame_indices(scene.t, fps=1.0 / group["step"])
    assert run["n"] == idx.size <= VIEWER_MAX_FRAMES
    assert group["step"] == pytest.approx(1 / 30)       # 4 s: the 30 fps cap applies
    geo = arm_geometry(scene.arm, scene.q[idx], n_backbone=VIEWER_NXI)
    pts = _decode(run["pts"], 1e-4, run["n"]).reshape(run["n"], VIEWER_NXI, 4, 3)
    # int16 in 0.1 mm: the round trip is exact to half a unit
    assert np.max(np.abs(pts[:, :, 0] - geo["backbone"])) <= 0.5e-4 + 1e-12
    assert np.max(np.abs(pts[:, :, 1:] - geo["actuators"].transpose(0, 2, 1, 3))) <= 0.5e-4 + 1e-12
    err = _decode(run["err"], 1e-5, run["n"]).reshape(run["n"], 2)
    np.testing.assert_allclose(err[:, 0], scene.errors()["task"][idx], atol=0.5e-5 + 1e-12)
    pay = _decode(run["pay"], 1e-4, run["n"]).reshape(run["n"], 2, 3)
    np.testing.assert_allclose(pay[:, 1], results[0].payload_pos[idx], atol=0.5e-4 + 1e-12)


def _jumpy(frames: int = 300):
    """A smooth motion [m], shape (frames, 9, 4, 3), with the largest jumps between frames
    (+-9 m, clipped to +-32767 units of 0.1 mm: deltas of 65534, 3-byte varints) and a NaN."""
    rng = np.random.default_rng(5)
    x = np.cumsum(rng.normal(0, 2e-4, (frames, 9, 4, 3)), axis=0)
    x[7, 0, 0, 0], x[8, 0, 0, 0], x[9, 1, 2, 0] = 9.0, -9.0, np.nan  # clipped jumps, NaN
    return x


def _varint_lengths(b64) -> np.ndarray:
    """Bytes of each varint of an `_int16_b64` string."""
    import base64

    raw = np.frombuffer(base64.b64decode(b64), np.uint8)
    return np.diff(np.r_[-1, np.flatnonzero(raw < 0x80)])


def test_replay_encoding_is_lossless_for_the_int16_values_and_smaller():
    """`_int16_b64` (delta-coded zigzag varints) decodes to round(x / unit) exactly, clipped
    to +-32767, NaN as 0, including the largest jumps between frames (3-byte varints)."""
    import base64

    from softarm.io.reports import _int16_b64, _replay_decode

    x = _jumpy(300)
    want = np.clip(np.round(np.nan_to_num(x / 1e-4)), -32767, 32767).reshape(300, -1)
    b64 = _int16_b64(x, 1e-4)
    assert _varint_lengths(b64).max() == 3
    assert np.array_equal(np.round(_replay_decode(b64, 1e-4, 300) / 1e-4), want)
    assert np.array_equal(np.round(_replay_decode(_int16_b64(x[:1], 1e-4), 1e-4, 1) / 1e-4),
                          want[:1])
    assert len(base64.b64decode(b64)) < 0.65 * want.size * 2    # int16 would take 2 bytes


def test_replay_encoding_of_zero_frames_is_empty():
    from softarm.io.reports import _int16_b64, _replay_decode

    for shape in ((0, 9, 4, 3), (0, 3), (0,)):
        assert _int16_b64(np.zeros(shape), 1e-4) == "", shape    # had raised in reshape
    assert _replay_decode("", 1e-4, 0).shape == (0, 0)
    with pytest.raises(ValueError, match="empty but should hold 5 frames"):
        _replay_decode("", 1e-4, 5)


def test_viewer_data_stays_small_for_long_runs(study):
    results, _ = study
    # a 20 s run is decimated to VIEWER_MAX_FRAMES frames, not 20 x 30
    long = results[0].replace(t=results[0].t * 5.0)
    group = viewer_data([long])["groups"][0]
    assert group["runs"][0]["n"] == VIEWER_MAX_FRAMES
    assert group["step"] == pytest.approx(20.0 / (VIEWER_MAX_FRAMES - 1), rel=1e-3)


@pytest.mark.skipif(_chromium() is None, reason="no chromium binary (apt-get install chromium; "
                                                "`.ci/run` does it)")
def test_report_in_headless_chromium(study, tmp_path):
    _, report = study
    with headless_page(report, tmp_path, "window.softarmViewers && "
                       "window.softarmViewers.length > 0") as (page, problems, requests):
        images = page.evaluate("""() => Array.from(document.images).map(
            i => [i.alt, i.complete, i.naturalWidth, i.naturalHeight])""")
        assert len(images) == 2                     # boxplot + one tracking figure
        for alt, complete, w, h in images:
            assert complete and w > 0 and h > 0, f"image {alt!r} did not decode"

        ink = """(sel) => Array.from(document.querySelectorAll(sel)).map(c => {
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < d.length; i += 4) {
              if (d[i] < 200 || d[i + 1] < 200 || d[i + 2] < 200) n++; }
            return n / (d.length / 4); })"""
        # pixels stay in the page (shipping them to Python is slow): snapshot, then diff
        snapshot = """() => { window.__px = Array.from(document.querySelectorAll(
            '.sv-canvas')).map(c => c.getContext('2d').getImageData(
            0, 0, c.width, c.height).data.slice()); }"""
        changed = """() => Array.from(document.querySelectorAll('.sv-canvas')).map((c, j) => {
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            const b = window.__px[j];
            let n = 0;
            for (let i = 0; i < d.length; i += 4) {
              if (Math.abs(d[i] - b[i]) + Math.abs(d[i + 1] - b[i + 1])
                  + Math.abs(d[i + 2] - b[i + 2]) > 30) n++; }
            return n / (d.length / 4); })"""
        canvases = page.evaluate(ink, ".sv-canvas")
        assert len(canvases) == 2                   # AP and PDFL side by side
        assert min(canvases) > 0.005, f"a viewer canvas is blank: ink {canvases}"

        page.evaluate(snapshot)
        caption0 = page.locator(".sv-caption").first.inner_text()
        page.evaluate("""() => { const s = document.querySelector('.sv-slider');
            s.value = String(Math.round(0.8 * s.max));
            s.dispatchEvent(new Event('input', {bubbles: true})); }""")
        moved = page.evaluate(changed)
        assert min(moved) > 0.001, f"moving the slider did not move the arm: {moved}"
        assert page.locator(".sv-caption").first.inner_text() != caption0

        # play advances the time, pause stops it
        page.evaluate("""() => { const s = document.querySelector('.sv-slider');
            s.value = '0'; s.dispatchEvent(new Event('input')); }""")
        page.locator(".sv-play").first.click()
        page.wait_for_function("document.querySelector('.sv-slider').value > 3")
        page.locator(".sv-play").first.click()
        v1 = page.evaluate("document.querySelector('.sv-slider').value")
        page.wait_for_timeout(200)
        assert page.evaluate("document.querySelector('.sv-slider').value") == v1

        # viewer.js decodes the replay data to exactly what Python encoded (0.1 mm, 0.01 mm)
        results, _ = study
        data = viewer_data(results)
        for j, spec in enumerate(data["groups"][0]["runs"]):
            for key, unit in (("pts", 1e-4), ("des", 1e-4), ("pay", 1e-4), ("err", 1e-5)):
                js = np.asarray(page.evaluate(
                    f"Array.from(window.softarmViewers[0].runs[{j}].{key})"))
                py = _decode(spec[key], unit, spec["n"]) * 1e3          # [mm], as viewer.js
                assert js.shape == py.shape and js.size > 0, key
                np.testing.assert_allclose(js, py, rtol=2.0**-23, atol=1e-9, err_msg=key)
        # ... and so it does for the largest jumps (3-byte varints, which a replay's smooth
        # motion never has): a synthetic vector through the page's own decoder (Run's)
        from softarm.io.reports import _int16_b64

        b64 = _int16_b64(_jumpy(40), 1e-4)
        assert _varint_lengths(b64).max() == 3
        js = np.asarray(page.evaluate("""(b64) => {
            const Run = window.softarmViewers[0].runs[0].constructor;
            return Array.from(new Run({n: 40, pts: b64}, 9).pts); }""", b64))
        py = _decode(b64, 1e-4, 40) * 1e3                               # [mm], as viewer.js
        assert js.shape == py.shape == (40 * 9 * 4 * 3,)
        assert np.abs(py).max() == pytest.approx(3276.7)                # the clipped jumps
        np.testing.assert_allclose(js, py, rtol=2.0**-23, atol=1e-9)

        page.locator(".softarm-viewer").first.screenshot(path=str(tmp_path / "viewer.png"))
    assert not problems, problems
    # self-contained: nothing but the file itself (and inline data: URLs) is fetched
    assert all(u.startswith(("file:", "data:")) for u in requests), requests
    assert report.stat().st_size < 10e6
