"""Figures: min/max decimation keeps every peak; the tracking figure draws decimated traces."""


import numpy as np
import pytest

from softarm.io.reports import PLOT_BINS, minmax_indices, tracking_figure


def test_minmax_indices_keep_each_bins_extremes():
    rng = np.random.default_rng(0)
    n, bins = 20_000, 500
    y = np.cumsum(rng.standard_normal(n))
    y[7_777] += 1e3          # one-sample spikes, up and down
    y[12_345] -= 1e3
    idx = minmax_indices(y, bins)
    assert idx.size <= 2 * bins + 2 and np.all(np.diff(idx) > 0)
    assert idx[0] == 0 and idx[-1] == n - 1
    assert {7_777, 12_345} <= set(idx.tolist())
    # every bin of consecutive samples keeps its own minimum and maximum
    size = -(-n // bins)
    for b in range(bins):
        part = y[b * size:(b + 1) * size]
        kept = y[idx[(idx >= b * size) & (idx < (b + 1) * size)]]
        assert kept.min() == part.min() and kept.max() == part.max()


def test_minmax_indices_columns_nan_and_short_traces():
    xy = np.stack([np.sin(np.linspace(0, 60, 9_000)), np.cos(np.linspace(0, 60, 9_000))], 1)
    xy[4_000, 1] = 5.0
    xy[100:200, 0] = np.nan
    idx = minmax_indices(xy, 100)
    assert 4_000 in idx and idx.size <= 2 * 100 * 2 + 2
    assert np.nanmax(xy[idx, 1]) == 5.0 and np.nanmin(xy[idx, 0]) == np.nanmin(xy[:, 0])
    assert minmax_indices(np.arange(10.0), 100).tolist() == list(range(10))   # nothing to drop
    assert minmax_indices(np.full(10_000, np.nan), 10).size >= 2


def _minmax_reference(values, bins):
    """The straightforward algorithm (np.unique of every bin's argmin/argmax per column)."""
    v = np.asarray(values, dtype=float)
    v = v[:, None] if v.ndim == 1 else v
    n, k = v.shape
    if n <= 2 * bins * k:
        return np.arange(n)
    size = -(-n // bins)
    out = [0, n - 1]
    for b in range(bins):
        part = v[b * size:(b + 1) * size]
        if not part.size:                          # bins past the end (size rounds up)
            break
        for j in range(k):
            col = part[:, j]
            if np.isnan(col).all():
                out.append(b * size)
            else:
                out += [b * size + int(np.nanargmin(col)), b * size + int(np.nanargmax(col))]
    return np.unique(out)


@pytest.mark.parametrize("seed", range(6))
def test_minmax_indices_equal_the_straightforward_algorithm(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(50, 30_000))
    k = int(rng.integers(1, 4))
    bins = int(rng.integers(1, 400))
    v = np.cumsum(rng.standard_normal((n, k)), axis=0)
    if seed % 2:                                   # NaN runs, infinities and flat stretches
        v[rng.integers(0, n, n // 50)] = np.nan
        v[rng.integers(0, n, 3), 0] = np.inf
        v[n // 3:n // 3 + 400] = 1.0
        v[-(n // 7):, -1] = np.nan
    got = minmax_indices(v if k > 1 else v[:, 0], bins)
    want = _minmax_reference(v if k > 1 else v[:, 0], bins)
    np.testing.assert_array_equal(got, want)
    assert got.dtype.kind == "i"


def test_tracking_figure_shows_a_one_sample_peak_of_a_long_run():
    from softarm.control import make_controller
    from softarm.twin.plant import RigModel
    from softarm.model.references import Circle
    from softarm.twin.simulation import simulate

    run = simulate(make_controller("ap", RigModel.preset("nominal").arm),
                   RigModel.preset("paper-rig"), Circle(omega=1.0), duration=4.0, seed=0)
    assert run.t.size > 2 * PLOT_BINS        # long enough to be decimated
    q = run.q_meas.copy()
    q[2_345, 0] = 0.5                        # a 1 ms spike to 500 mm
    run = run.replace(q_meas=q)
    fig = tracking_figure([run])
    ax = fig.axes[0]
    lines = [ln for ln in ax.get_lines() if ln.get_label() == "AP"]
    assert len(lines) == 1
    y = np.asarray(lines[0].get_ydata())
    assert y.size < run.t.size               # decimated ...
    assert y.max() == pytest.approx(500.0)   # ... and the peak is still drawn
    assert np.asarray(lines[0].get_xdata())[np.argmax(y)] == run.t[2_345]
    assert not fig.get_layout_engine()       # a fixed layout, no constrained layout


def test_png_bytes_draws_the_pixels_savefig_draws():
    # the report's PNG writer (RGB when opaque, a faster zlib level) against matplotlib's own
    # savefig: the same image, pixel for pixel; a figure with transparency keeps its alpha
    import io

    from matplotlib.figure import Figure
    from PIL import Image

    from softarm.io.reports import FIGURE_DPI, png_bytes

    def pixels(data):
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"))

    rng = np.random.default_rng(1)
    for transparent in (False, True):
        fig = Figure(figsize=(4, 3))
        if transparent:
            fig.patch.set_alpha(0.0)
        ax = fig.add_subplot(projection="3d" if transparent else None)
        ax.plot(*rng.standard_normal((3 if transparent else 2, 300)), color="tab:red")
        ax.set_title("$l_1$ tracking")
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=FIGURE_DPI)
        new = png_bytes(fig)
        img = Image.open(io.BytesIO(new))
        assert img.mode == ("RGBA" if transparent else "RGB")
        assert img.size == (round(4 * FIGURE_DPI), round(3 * FIGURE_DPI))
        assert np.array_equal(pixels(new), pixels(buf.getvalue()))
        assert fig.dpi == Figure().dpi        # the figure's own dpi is left as it was


def test_palette_png_stays_within_a_few_levels_of_the_rendered_pixels():
    # the study's figure files (palette=True): a palette image whose background, text and
    # axes are exact and whose other pixels are close to matplotlib's render, in fewer bytes
    import io

    from matplotlib.figure import Figure
    from PIL import Image

    from softarm.io.reports import COLORS, png_bytes

    rng = np.random.default_rng(3)
    fig = Figure(figsize=(6, 4))
    ax = fig.add_subplot()
    for c in COLORS.values():
        ax.plot(np.cumsum(rng.standard_normal(2000)), color=c, lw=1)
    ax.plot(np.sin(np.linspace(0, 20, 2000)) * 30, "k--")
    ax.set_title("$l_1$ tracking")
    ax.grid(True, alpha=0.3)
    rgb, pal = png_bytes(fig), png_bytes(fig, palette=True)
    assert Image.open(io.BytesIO(pal)).mode == "P"
    a = np.asarray(Image.open(io.BytesIO(rgb)).convert("RGB"), int)
    b = np.asarray(Image.open(io.BytesIO(pal)).convert("RGB"), int)
    err = np.abs(a - b).max(axis=2)
    white, black = (a == 255).all(axis=2), (a == 0).all(axis=2)
    assert white.mean() > 0.5 and black.any()
    assert np.all(b[white] == 255) and np.all(b[black] == 0)
    assert err.mean() < 2.0 and np.mean(err > 16) < 0.01 and err.max() < 96
    assert len(pal) < 0.6 * len(rgb)


def test_the_reused_tracking_figure_draws_what_a_new_one_draws():
    # the study draws each scenario into the previous scenario's figure (new lines, legends
    # and limits, kept ticks): pixel for pixel a new figure's, whatever came before,
    # including a diverged run (its label and far larger limits)
    import io

    from PIL import Image

    from softarm.io import reports
    from softarm.control import make_controller
    from softarm.model.payloads import Payload
    from softarm.twin.plant import RigModel
    from softarm.model.references import Circle
    from softarm.twin.simulation import simulate

    def pixels(data):
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGBA"))

    nominal = RigModel.preset("nominal").arm
    runs = {}
    for ctrl in ("ap", "pdfl"):
        for omega, pay in ((1.0, Payload.none()), (3.0, Payload.loose(0.5))):
            r = simulate(make_controller(ctrl, nominal), "paper-rig", Circle(omega=omega),
                         payload=pay, duration=3.5, seed=2)
            runs[(ctrl, omega)] = r
    wild = runs[("pdfl", 3.0)]
    q = wild.q_meas.copy()
    q[-200:] *= 40.0                                   # diverging: limits 40x larger
    wild = wild.replace(q_meas=q, status=3)
    groups = [[runs[("ap", 1.0)], runs[("pdfl", 1.0)]], [runs[("ap", 3.0)], wild],
              [runs[("ap", 1.0)], runs[("pdfl", 1.0)]], [runs[("ap", 3.0)]]]
    for g in groups:
        buf = io.BytesIO()
        tracking_figure(g).savefig(buf, format="png", dpi=reports.FIGURE_DPI)
        again = reports.png_bytes(reports._tracking_again(g))
        assert np.array_equal(pixels(again), pixels(buf.getvalue()))
    labels = [ln.get_label() for ln in reports._TRACKING_FIGURE[0].axes[0].get_lines()]
    assert labels == ["desired", "AP"]               # the previous scenario's lines are gone


def _font_state_in_child(_):
    import matplotlib.font_manager as fm
    from softarm.io import reports
    return fm._get_font.cache_info().currsize, len(reports._TRACKING_FIGURE), reports._CANVAS


def test_forked_workers_open_their_own_fonts():
    """A forked worker must not use the parent's cached FT2Font objects: their font files'
    descriptors (and seek positions) are shared with the parent and the other workers, and two
    workers drawing at once read each other's glyphs ("FT_Load_Glyph ... invalid outline",
    seen in the test session, whose parent process had drawn figures before forking)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    import matplotlib.font_manager as fm
    from matplotlib.figure import Figure

    from softarm.io import reports
    from softarm._forking import fresh_fonts_after_fork

    fig = Figure()
    fig.text(0.5, 0.5, r"$l_1$ tracking")
    reports.png_bytes(fig)                       # the parent has fonts and a renderer cached
    assert fm._get_font.cache_info().currsize > 0 and reports._CANVAS is not None
    fresh_fonts_after_fork()
    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("fork")) as pool:
        fonts, figures, canvas = pool.submit(_font_state_in_child, 0).result()
    assert fonts == 0 and figures == 0 and canvas is None
    assert fm._get_font.cache_info().currsize > 0          # the parent keeps its own
