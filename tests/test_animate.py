"""softarm.io.animate: the drawing's kinematics, the scene read from logs, and the video files."""

import math

import numpy as np
import pytest
from click.testing import CliRunner

from softarm.io.animate import (AnimationError, Scene, animate, arm_geometry, frame_indices)
from softarm.cli import main
from softarm.control import make_controller
from softarm.model.kinematics import tip_positions
from softarm.experiments.metrics import error_series
from softarm.model.parameters import Arm
from softarm.model.payloads import Payload
from softarm.twin.plant import RigModel
from softarm.model.references import Circle
from softarm.twin.simulation import simulate


@pytest.fixture(scope="module")
def run():
    """A short loaded run on a rig whose arm is 20 cm long (not the preset's 15 cm), so that
    reading the arm from the log's sidecar is what makes the drawing right."""
    base = RigModel.preset("paper-rig")
    rig = base.replace(arm=base.arm.replace(length0=0.20), name="long-arm")
    model = RigModel.preset("nominal").arm.replace(length0=0.20)
    return simulate(make_controller("ap", model), rig, Circle(omega=3.0, height=0.24),
                    payload=Payload.loose(0.2), duration=1.5, ramp=0.3, seed=3)


@pytest.fixture(scope="module")
def log_path(run, tmp_path_factory):
    d = tmp_path_factory.mktemp("log")
    # a float64 Parquet log (the study default is float32): the errors below are compared
    # with the in-memory run's to 1e-15; `softarm animate` reads Parquet as it reads CSV
    return run.save(d, log_precision="float64")["log"]


# --------------------------------------------------------------------------- geometry
def test_backbone_ends_at_the_tip_and_actuators_have_their_lengths():
    arm = Arm()
    rng = np.random.default_rng(0)
    q = np.vstack([np.zeros(3), rng.uniform(-0.02, 0.06, (4, 3))])
    geo = arm_geometry(arm, q, n_backbone=401, n_disks=5)
    np.testing.assert_allclose(geo["backbone"][:, -1], tip_positions(arm.vector, q), atol=1e-14)
    np.testing.assert_allclose(geo["backbone"][:, 0], 0.0, atol=1e-15)
    # PCC: actuator i is an arc of length L0 + l_i; the polyline converges to it as O(h^2)
    seg = np.linalg.norm(np.diff(geo["actuators"], axis=2), axis=-1).sum(axis=2)
    np.testing.assert_allclose(seg, arm.length0 + q, rtol=2e-6)
    # and it sits at radius r from the backbone, in the disk plane
    d = geo["actuators"] - geo["backbone"][:, None]
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), arm.actuator_radius, rtol=1e-12)


def test_actuator_azimuths_follow_the_model():
    # the arm bends toward the shortest actuator (MODEL.md: theta = 0 when l1 is shortest)
    arm = Arm()
    geo = arm_geometry(arm, np.array([[0.0, 0.03, 0.03]]))
    tip = geo["backbone"][0, -1]
    assert tip[0] > 0.01 and abs(tip[1]) < 1e-12
    a1 = geo["actuators"][0, 0, 0]     # actuator 1 at the base: azimuth 0
    np.testing.assert_allclose(a1, [arm.actuator_radius, 0.0, 0.0], atol=1e-15)


def test_disks_are_circles_normal_to_the_backbone():
    arm = Arm()
    q = np.array([[0.01, 0.04, 0.02]])
    geo = arm_geometry(arm, q, n_backbone=21, n_disks=5, disk_radius=0.04)
    for j, xi in enumerate(np.linspace(0, 1, 5)):
        t = arm.transform(q[0], xi)
        rel = geo["disks"][0, j] - t[:3, 3]
        np.testing.assert_allclose(np.linalg.norm(rel, axis=1), 0.04, rtol=1e-12)
        np.testing.assert_allclose(rel @ t[:3, 2], 0.0, atol=1e-14)   # in the disk plane


def test_geometry_rejects_bad_shapes():
    with pytest.raises(ValueError, match="shape"):
        arm_geometry(Arm(), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="multiple"):
        arm_geometry(Arm(), np.zeros((1, 3)), n_backbone=20, n_disks=4)


def test_frame_indices_show_the_last_sample_before_each_frame():
    t = np.arange(0, 2.0005, 0.001)
    idx, times = frame_indices(t, fps=30, speed=0.5)
    np.testing.assert_allclose(np.diff(times), 0.5 / 30)
    assert times.size == math.floor(2.0 * 30 / 0.5 + 1e-9) + 1
    assert np.all(t[idx] <= times + 1e-12) and np.all(times - t[idx] < 0.001)
    with pytest.raises(AnimationError, match="nothing to show"):
        frame_indices(t, 30, start=1.5, end=1.0)


# --------------------------------------------------------------------------- scene
def test_scene_from_log_reads_the_rig_reference_and_errors(run, log_path):
    scene = Scene.from_log(log_path)
    assert scene.arm.length0 == pytest.approx(0.20)          # the sidecar's rig, not a preset
    assert scene.model.length0 == pytest.approx(0.20)
    assert scene.controller == "AP" and scene.payload.mode == "loose"
    assert scene.label == run.label
    # the errors shown are the paper's (softarm.experiments.metrics) ones
    ref = error_series(run)
    err = scene.errors()
    np.testing.assert_allclose(err["actuator"], ref["actuator"], atol=1e-15)
    np.testing.assert_allclose(err["task"], ref["task"], atol=1e-12)
    # the result itself gives the same scene; the log carries the loose payload's position
    direct = Scene.from_result(run)
    np.testing.assert_array_equal(direct.q, scene.q)
    assert direct.payload_pos is not None and scene.payload_pos is not None
    np.testing.assert_allclose(scene.payload_pos, direct.payload_pos, rtol=0, atol=1e-12)


#: float32's unit roundoff: round to nearest moves a (normal) value x by at most 2**-24 |x|
F32 = 2.0 ** -24


def _jacobian_norms(model, q, h=1e-6):
    """Frobenius norm of d tip / d q [m/m] per sample (central differences, O(h**2))."""
    cols = [(tip_positions(model.vector, q + h * e) - tip_positions(model.vector, q - h * e))
            / (2 * h) for e in np.eye(3)]
    return np.linalg.norm(np.stack(cols, axis=-1), axis=(1, 2))


def test_scene_from_the_default_float32_log_is_the_run_to_float32_rounding(run, tmp_path):
    """The study's default log (float32 Parquet) shows the run's errors to within what
    rounding q and q_ref to float32 can change, a bound derived per sample below."""
    from softarm.io.logs import ExperimentLog

    path = run.save(tmp_path)["log"]                       # the default: float32
    assert ExperimentLog.read(path).meta["precision"] == "float32"
    scene = Scene.from_log(path)
    direct = Scene.from_result(run)
    # the logged values are the run's rounded to the nearest float32, exactly
    np.testing.assert_array_equal(scene.q, direct.q.astype(np.float32).astype(float))
    assert not np.array_equal(scene.q, direct.q)           # the rounding is real
    ref, err = error_series(run), scene.errors()
    # actuator error | |a'| - |a| | <= |a' - a| <= |dq| + |dq_ref| <= 2**-24 (|q| + |q_ref|)
    # (each component rounded by at most 2**-24 of itself); + 1e-15 for float64's own sums
    q, q_ref = run.q_meas, run.q_ref
    bound = F32 * (np.linalg.norm(q, axis=1) + np.linalg.norm(q_ref, axis=1))
    dev = np.abs(err["actuator"] - ref["actuator"])
    assert np.all(dev <= bound + 1e-15) and dev.max() > 0
    # task error: FK moves by at most |J| |dq| (J = d tip / d q, linear at 1e-9 m steps; the
    # Frobenius norm bounds the spectral one), at q and at q_ref, + 1e-12 for FK(q_ref) vs
    # the path's point (IK accuracy, the float64 test's tolerance); x 2 for the difference
    # quotient's O(h**2) and the dropped second-order terms
    jq, jr = _jacobian_norms(scene.model, q), _jacobian_norms(scene.model, q_ref)
    bound = 2 * F32 * (jq * np.linalg.norm(q, axis=1) + jr * np.linalg.norm(q_ref, axis=1))
    dev = np.abs(err["task"] - ref["task"])
    assert np.all(dev <= bound + 1e-12), (dev / (bound + 1e-12)).max()
    # the payload's logged position: each component within its own float32 half step
    np.testing.assert_allclose(scene.payload_pos, direct.payload_pos, rtol=F32, atol=0)


def test_scene_uses_logged_payload_columns(run, tmp_path):
    log = run.to_log()
    cols = {f"payload_pos_{i + 1}": run.payload_pos[:, i] for i in range(3)}
    data = log.data.assign(**cols)
    from softarm.io.logs import ExperimentLog
    ExperimentLog(data, log.meta).write(tmp_path / "p.csv")
    scene = Scene.from_log(tmp_path / "p.csv")
    np.testing.assert_array_equal(scene.payload_pos, run.payload_pos)


def test_hanging_payload_sits_below_its_attachment(run, log_path):
    scene = Scene.from_log(log_path)
    geo = arm_geometry(scene.arm, scene.q[:3])
    attach, pos, note = scene.payload_positions(geo["tip_frame"])
    pay = scene.payload
    drop = pay.string_length + pay.mass * 9.81 / pay.string_stiffness
    np.testing.assert_allclose(pos - attach, np.tile([0, 0, drop], (3, 1)), atol=1e-15)
    assert "not logged" in note


# --------------------------------------------------------------------------- files
def _gif_frames(path):
    from PIL import Image, ImageSequence
    with Image.open(path) as im:
        frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
        durations = [f.info["duration"] for f in ImageSequence.Iterator(im)]
    return frames, durations


def test_gif_has_the_frames_and_timing_asked_for(log_path, tmp_path):
    out = tmp_path / "run.gif"
    calls = []
    info = animate(log_path, out, fps=15, width=320, end=1.0,
                   progress=lambda d, n: calls.append((d, n)))
    frames, durations = _gif_frames(out)
    assert info.frames == len(frames) == 16 and info.size == (320, 180)
    assert frames[0].shape == (180, 320, 3)
    # whole-centisecond delays alternate so that the mean rate is the one asked for
    assert sum(durations[:15]) == 1000
    assert calls[-1] == (16, 16) and len(calls) == 16
    # the arm moves: first and last frames differ
    assert np.mean(np.any(frames[0] != frames[-1], axis=2)) > 0.002


def test_mp4_decodes_to_moving_frames(run, tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    out = tmp_path / "run.mp4"
    info = animate(run, out, width=480, fps=20, speed=0.5, end=0.75)
    assert info.frames == 31 and info.size == (480, 270)
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    assert meta["size"] == (480, 270) and meta["fps"] == 20
    frames = [np.frombuffer(f, np.uint8).reshape(270, 480, 3) for f in reader]
    assert len(frames) == 31
    # the 3-D panel (left half) holds dark strokes (backbone) and changes over time
    left = [f[:, :240].astype(int) for f in frames]
    assert np.mean(left[0].sum(axis=2) < 150) > 0.001
    assert np.mean(np.abs(left[0] - left[-1]).sum(axis=2) > 60) > 0.001


def test_log_without_reference_still_animates(run, tmp_path):
    log = run.to_log()
    from softarm.io.logs import ExperimentLog
    data = log.data.drop(columns=[f"q_ref_{i}" for i in (1, 2, 3)])
    ExperimentLog(data, log.meta).write(tmp_path / "noref.csv")
    info = animate(tmp_path / "noref.csv", tmp_path / "noref.gif", width=320, fps=10, end=0.3)
    assert info.frames == 4
    assert Scene.from_log(tmp_path / "noref.csv").errors() is None


# --------------------------------------------------------------------------- errors
def test_bad_suffix_and_options_are_named(run, tmp_path):
    with pytest.raises(AnimationError, match=r"\.mp4 or \.gif.*'\.avi'"):
        animate(run, tmp_path / "x.avi")
    with pytest.raises(AnimationError, match="speed"):
        animate(run, tmp_path / "x.gif", speed=0)
    with pytest.raises(AnimationError, match="width"):
        animate(run, tmp_path / "x.gif", width=321)
    with pytest.raises(AnimationError, match="cannot animate a int"):
        animate(3, tmp_path / "x.gif")


def test_missing_ffmpeg_is_a_clear_error(run, tmp_path, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)    # import fails
    with pytest.raises(AnimationError, match=r"imageio-ffmpeg.*softarm\[anim\]"):
        animate(run, tmp_path / "x.mp4", end=0.1)
    assert not (tmp_path / "x.mp4").exists()


def test_cli_animate_writes_and_reports(log_path, tmp_path):
    out = tmp_path / "cli.gif"
    res = CliRunner().invoke(main, ["animate", str(log_path), "--out", str(out), "--width",
                                    "320", "--fps", "10", "--end", "0.5"])
    assert res.exit_code == 0, res.output
    assert out.is_file() and "6 frames" in res.output


@pytest.mark.parametrize("args, message", [
    (["{log}", "--out", "{tmp}/x.avi"], "must end in .mp4 or .gif"),
    (["{tmp}/missing.csv", "--out", "{tmp}/x.gif"], "does not exist"),
    (["{tmp}/bad.csv", "--out", "{tmp}/x.gif"], "bad.csv"),
    (["{log}", "--out", "{tmp}/x.gif", "--width", "401"], "must be even"),
    (["{log}", "--out", "{tmp}/x.gif", "--speed", "0"], "--speed"),
])
def test_cli_animate_errors(log_path, tmp_path, args, message):
    (tmp_path / "bad.csv").write_text("t,q_1,q_2\n0,1,2\n")
    args = [a.format(log=log_path, tmp=tmp_path) for a in args]
    res = CliRunner().invoke(main, ["animate", *args])
    assert res.exit_code != 0
    assert message in res.output
    assert "Traceback" not in res.output
