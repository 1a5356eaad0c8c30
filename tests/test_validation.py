"""Kinematic validation: registration, latency estimation, statistics, reports."""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from tolerances import EXACT  # noqa: E402

from softarm.io.logs import ExperimentLog  # noqa: E402
from softarm.experiments.validation import from_log, register, validate_kinematics  # noqa: E402

L0, R_ACT = 0.15, 0.025  # MODEL.md §5 defaults
FS, FS_CAM = 1000.0, 16.0


def cc_tip(q):
    """Constant-curvature tip position (MODEL.md §1, smooth form), (N, 3) -> (N, 3) [m]."""
    q = np.atleast_2d(q)
    l1, l2, l3 = q.T
    u = (l2 + l3 - 2 * l1) / (3 * R_ACT)
    v = (l3 - l2) / (math.sqrt(3) * R_ACT)
    phi2 = u**2 + v**2
    phi = np.sqrt(phi2)
    small = phi < 1e-3
    safe = np.where(small, 1.0, phi)
    # Series below 1e-3 rad: the closed forms lose digits to cancellation there.
    f1 = np.where(small, 0.5 - phi2 / 24 + phi2**2 / 720, (1 - np.cos(safe)) / safe**2)
    f2 = np.where(small, 1 - phi2 / 6 + phi2**2 / 120, np.sin(safe) / safe)
    lbar = L0 + q.mean(axis=1)
    return lbar[:, None] * np.column_stack([f1 * u, f1 * v, f2])


def q_of_t(t):
    """Smooth, non-periodic-looking elongations [m] within the 0-7 cm stroke."""
    f = np.array([0.31, 0.53, 0.77])
    ph = np.array([0.0, 2.1, 4.2])
    return 0.035 + 0.025 * np.sin(2 * np.pi * f * t[:, None] + ph)


def random_rigid(seed):
    rng = np.random.default_rng(seed)
    qr, rr = np.linalg.qr(rng.standard_normal((3, 3)))
    rot = qr @ np.diag(np.sign(np.diag(rr)))
    if np.linalg.det(rot) < 0:
        rot[:, 0] *= -1
    return rot, rng.uniform(-0.5, 0.5, 3)


def tracker_data(duration, delay, sigma, seed):
    """Log (t, q) at FS and tracker samples at FS_CAM on log rows, in a rotated frame."""
    t = np.arange(int(duration * FS)) / FS
    q = q_of_t(t)
    idx = np.unique(np.round(np.arange(0, duration * FS_CAM) * FS / FS_CAM).astype(int))
    t_cam = t[idx]
    rot, trans = random_rigid(seed)
    p_base = cc_tip(q_of_t(t_cam - delay))
    noise = np.random.default_rng(seed + 1).normal(0.0, sigma, p_base.shape)
    # Tracker frame: p_base = rot @ p_cam + trans.
    p_cam = (p_base - trans) @ rot + noise
    return t, q, t_cam, p_cam, rot, trans


def test_register_recovers_known_transform():
    rot, trans = random_rigid(7)
    a = np.random.default_rng(3).uniform(-0.1, 0.1, (40, 3))
    r, tr = register(a, a @ rot.T + trans)
    np.testing.assert_allclose(r, rot, atol=1e-9, rtol=0)
    np.testing.assert_allclose(tr, trans, atol=1e-9, rtol=0)
    assert abs(np.linalg.det(r) - 1) < EXACT


def test_register_never_returns_a_reflection():
    a = np.random.default_rng(4).uniform(-0.1, 0.1, (30, 3))
    r, _ = register(a, a * np.array([1.0, 1.0, -1.0]))  # a mirror image
    assert np.linalg.det(r) == pytest.approx(1.0, abs=EXACT)


def test_register_weights_ignore_zero_weight_outliers():
    rot, trans = random_rigid(11)
    a = np.random.default_rng(5).uniform(-0.1, 0.1, (20, 3))
    b = a @ rot.T + trans
    b[:3] += 0.05
    w = np.ones(20)
    w[:3] = 0
    r, tr = register(a, b, w)
    np.testing.assert_allclose(r, rot, atol=1e-9, rtol=0)
    np.testing.assert_allclose(tr, trans, atol=1e-9, rtol=0)


@pytest.mark.parametrize("a, b, w, match", [
    (np.zeros((2, 3)), np.zeros((2, 3)), None, "at least 3"),
    (np.zeros((5, 3)), np.zeros((5, 2)), None, "shape"),
    (np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]), None,
     "collinear"),
    (np.eye(3), np.eye(3), -np.ones(3), "weights"),
])
def test_register_rejects_bad_input(a, b, w, match):
    with pytest.raises(ValueError, match=match):
        register(a, b, w)


def test_noiseless_validation_is_exact():
    t, q, t_cam, p_cam, rot, trans = tracker_data(20.0, 0.0, 0.0, seed=1)
    res = validate_kinematics(t, q, t_cam, p_cam, cc_tip, delay=0.0)
    assert res.max < 1e-9
    np.testing.assert_allclose(res.R, rot, atol=1e-9, rtol=0)
    np.testing.assert_allclose(res.t, trans, atol=1e-9, rtol=0)


def test_noise_gives_chi3_mean_error():
    # Isotropic noise sigma per axis: |e| ~ sigma * chi(3), mean sigma * sqrt(8 / pi). With
    # M ~ 4800 samples the standard error of the mean is 0.67 sigma / sqrt(M) ~ 0.6 % of it;
    # registration absorbs 6 of 3M degrees of freedom (~0.04 %). Tolerance: 3 %.
    sigma = 1e-3
    t, q, t_cam, p_cam, *_ = tracker_data(300.0, 0.0, sigma, seed=2)
    res = validate_kinematics(t, q, t_cam, p_cam, cc_tip, delay=0.0)
    assert res.error.size > 4000
    assert res.mean == pytest.approx(sigma * math.sqrt(8 / math.pi), rel=0.03)
    assert res.rms == pytest.approx(sigma * math.sqrt(3), rel=0.03)


def test_latency_is_recovered_within_one_log_sample():
    true_delay = 0.0437
    t, q, t_cam, p_cam, *_ = tracker_data(40.0, true_delay, 0.25e-3, seed=3)
    res = validate_kinematics(t, q, t_cam, p_cam, cc_tip, arm_length=0.149)
    assert res.delay_estimated
    assert abs(res.delay - true_delay) <= 1 / FS
    assert res.mean < 0.6e-3  # noise-level error once aligned


def test_fixed_wrong_delay_is_worse_than_estimated():
    t, q, t_cam, p_cam, *_ = tracker_data(20.0, 0.05, 0.0, seed=4)
    est = validate_kinematics(t, q, t_cam, p_cam, cc_tip)
    fixed = validate_kinematics(t, q, t_cam, p_cam, cc_tip, delay=0.0)
    assert not fixed.delay_estimated and fixed.delay == 0.0
    assert fixed.rms > 10 * est.rms


def test_per_sample_fk_gives_the_same_result():
    def tip_one(q):  # like softarm.Arm.tip_position: (3,) only
        q = np.asarray(q, dtype=float)
        if q.shape != (3,):
            raise ValueError(f"q must have shape (3,) (got {q.shape})")
        return cc_tip(q[None])[0]

    t, q, t_cam, p_cam, *_ = tracker_data(5.0, 0.0, 1e-3, seed=12)
    a = validate_kinematics(t, q, t_cam, p_cam, cc_tip, delay=0.01)
    b = validate_kinematics(t, q, t_cam, p_cam, tip_one, delay=0.01)
    np.testing.assert_array_equal(a.error, b.error)


def test_without_registration_frames_must_agree():
    t, q, t_cam, p_cam, *_ = tracker_data(10.0, 0.0, 0.0, seed=5)
    res = validate_kinematics(t, q, t_cam, p_cam, cc_tip, delay=0.0, register_frame=False)
    np.testing.assert_array_equal(res.R, np.eye(3))
    assert res.mean > 0.01  # the tracker frame is rotated and shifted by decimetres


def test_summary_statistics_and_save(tmp_path):
    t, q, t_cam, p_cam, *_ = tracker_data(10.0, 0.0, 1e-3, seed=6)
    res = validate_kinematics(t, q, t_cam, p_cam, cc_tip, delay=0.0, arm_length=0.149)
    e = res.error
    assert res.mean == pytest.approx(e.mean(), rel=EXACT)
    assert res.std == pytest.approx(e.std(ddof=1), rel=EXACT)
    assert res.max == e.max()
    assert res.mean_percent == pytest.approx(100 * e.mean() / 0.149, rel=EXACT)
    assert res.summary() == (f"tip error {1e3 * e.mean():.2f} ± {1e3 * e.std(ddof=1):.2f} mm"
                             f" ({100 * e.mean() / 0.149:.1f} % of arm length)")
    files = res.save(tmp_path)
    stats = json.loads((tmp_path / "kinematic_validation.json").read_text())
    assert stats["mean_m"] == res.mean and stats["n_samples"] == e.size
    table = res.to_pandas()
    assert list(table.columns[:4]) == ["t_cam", "x_meas", "y_meas", "z_meas"]
    saved = np.loadtxt(files[0], delimiter=",", skiprows=1)
    np.testing.assert_array_equal(saved, table.to_numpy())


def test_from_log_uses_tracker_rows_only():
    t, q, t_cam, p_cam, *_ = tracker_data(10.0, 0.0, 0.0, seed=8)
    cam = np.full((t.size, 3), np.nan)
    cam[np.searchsorted(t, t_cam)] = p_cam
    log = ExperimentLog.from_arrays(t, q=q, cam=cam)
    res = from_log(log, cc_tip, delay=0.0)
    assert res.error.size == t_cam.size
    assert res.max < 1e-9


@pytest.mark.parametrize("change, match", [
    (dict(q=np.zeros((10, 3))), r"q must have shape \(N, 3\)"),
    (dict(t_cam=np.array([0.5, 0.4, 0.6])), "t_cam must be strictly increasing"),
    (dict(fk=lambda q: np.zeros(2)), "fk returned shape"),
    (dict(t_cam=np.array([100.0, 101.0, 102.0])), "only 0 tracker samples"),
    (dict(arm_length=-1.0), "arm_length"),
])
def test_bad_input_is_named(change, match):
    t, q, t_cam, p_cam, *_ = tracker_data(2.0, 0.0, 0.0, seed=9)
    args = dict(t=t, q=q, t_cam=t_cam, p_cam=p_cam, fk=cc_tip)
    args.update(change)
    if "t_cam" in change:
        args["p_cam"] = np.zeros((change["t_cam"].size, 3))
    kw = {k: args.pop(k) for k in ("arm_length",) if k in args}
    with pytest.raises(ValueError, match=match):
        validate_kinematics(**args, **kw)


def test_plot_renders_png(tmp_path):
    t, q, t_cam, p_cam, *_ = tracker_data(20.0, 0.03, 1e-3, seed=10)
    res = validate_kinematics(t, q, t_cam, p_cam, cc_tip, arm_length=0.149)
    fig = res.plot()
    assert len(fig.axes) == 5
    path = tmp_path / "kv.png"
    fig.savefig(path, dpi=80)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 20_000  # five panels of curves, not a blank canvas


def test_plot_3d_panel_is_not_a_sliver():
    # a path that moves mostly along z (the hanging arm) made panel (d) a thin unreadable column
    t, q, t_cam, p_cam, *_ = tracker_data(20.0, 0.03, 1e-3, seed=10)
    res = validate_kinematics(t, q, t_cam, p_cam, cc_tip, arm_length=0.149)
    ax3 = res.plot().axes[3]
    aspect = np.asarray(ax3.get_box_aspect(), dtype=float)
    assert aspect.min() >= aspect.max() * (2 / 3) - 1e-9, aspect
