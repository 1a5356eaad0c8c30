"""Animations of a run: the arm drawn from its logged elongations, as an MP4 or a GIF.

`animate(source, out)` takes a `TrackingResult`, an `ExperimentLog` or the path of a log in the
experiment-log format (``docs/log-format.md``; simulated runs and rig runs write one) and draws,
frame by frame:

- the backbone and the disks of the section by forward kinematics of the logged q (the rig's
  own arm, from the log's sidecar), and the three actuators at radius r around the backbone;
- the payload and its string when the run had one (at the logged payload position if the log
  or result has one, else hanging at rest below its attachment point, and said so);
- the desired path (FK of the logged reference q_ref) and the tip's trail;
- the time and the current errors (actuator ``|q - q_ref|`` and task ``|FK(q) - FK(q_ref)|``, with the
  controller's model as the paper's Table II does).

`arm_geometry` is the drawing's kinematics on its own (backbone, actuator and disk points of
many poses); the report's 3-D viewer uses it too.

Frames are drawn with matplotlib's Agg canvas by blitting: the axes, the desired path and the
legend are rendered once, and each frame restores that background and draws only the moving
artists. MP4 goes through the ffmpeg binary that the ``imageio-ffmpeg`` package ships (extra
``softarm[anim]``); GIF through Pillow. The base frame has +z pointing down along gravity (the
arm hangs), so the 3-D view's z axis is inverted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from softarm.model.kinematics import disk_frames, tip_positions
from softarm.model.parameters import Arm
from softarm.model.payloads import Payload

__all__ = ["animate", "Scene", "AnimationError", "AnimationInfo", "arm_geometry",
           "multisection_geometry",
           "frame_indices", "SUFFIXES"]

#: output formats by file suffix
SUFFIXES = (".mp4", ".gif")
#: disk (end-plate) radius as a multiple of the actuator radius: drawing size only (assumed:
#: the paper's plates are ~4 cm, the actuators sit at 2.5 cm)
DISK_RADIUS_FACTOR = 1.6
#: default frame width [px] per format (the height is 9/16 of it)
DEFAULT_WIDTH = {".mp4": 1280, ".gif": 800}
#: default frame rate [frames/s] per format (GIF delays are whole centiseconds: 20 fps is exact)
DEFAULT_FPS = {".mp4": 30.0, ".gif": 20.0}
_FIG_IN = (12.8, 7.2)   # figure size [in]; the dpi sets the pixels
_ACTUATOR_COLORS = ("tab:orange", "tab:green", "tab:purple")
_RUN_COLORS = {"AP": "tab:red", "PDFL": "tab:blue"}


class AnimationError(ValueError):
    """The animation cannot be made: a bad source, option or output, or no ffmpeg."""


@dataclass(frozen=True)
class AnimationInfo:
    """What `animate` wrote.

    Attributes
    ----------
    path : Path
        The file written.
    frames : int
        Number of frames.
    fps : float
        Frames per second of the file.
    speed : float
        Run seconds per video second (1 = real time).
    size : (int, int)
        Frame width and height [px].
    run_seconds : float
        Span of run time shown [s].
    """

    path: Path
    frames: int
    fps: float
    speed: float
    size: tuple
    run_seconds: float


# --------------------------------------------------------------------------- the scene
@dataclass(frozen=True, eq=False)
class Scene:
    """Everything an animation of one run draws, in SI units.

    Attributes
    ----------
    t : (N,) float
        Sample times [s].
    q : (N, 3) float
        Elongations drawn [m] (the measured ones, as a rig log has).
    q_ref : (N, 3) float or None
        Reference elongations [m], if logged.
    arm : Arm
        Kinematics of the drawn arm (the rig's arm).
    model : Arm
        Kinematics of the errors and the desired path (the controller's model if the log
        says which, else `arm`).
    label : str
        Run name.
    controller : str
        Controller name ("AP", "PDFL", ...) or "".
    payload : Payload or None
        The payload, if the run had one.
    payload_pos : (N, 3) float or None
        Logged payload position [m, base frame], if known.
    source : str
        "simulated", "recorded" or "".
    """

    t: np.ndarray
    q: np.ndarray
    q_ref: np.ndarray | None
    arm: Arm
    model: Arm
    label: str = "run"
    controller: str = ""
    payload: Payload | None = None
    payload_pos: np.ndarray | None = None
    source: str = ""

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        q = np.asarray(self.q, dtype=float)
        if t.ndim != 1 or t.size < 1:
            raise AnimationError(f"{self.label}: the run has no samples")
        if q.shape != (t.size, 3):
            raise AnimationError(f"{self.label}: q must have shape ({t.size}, 3), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise AnimationError(f"{self.label}: q has non-finite values")
        for name in ("q_ref", "payload_pos"):
            v = getattr(self, name)
            if v is not None and np.asarray(v).shape != (t.size, 3):
                raise AnimationError(f"{self.label}: {name} must have shape ({t.size}, 3), "
                                     f"got {np.asarray(v).shape}")

    # ---- constructors ---------------------------------------------------------------------
    @classmethod
    def from_result(cls, result) -> "Scene":
        """From a `TrackingResult` (or any object with its ``t``, ``q_meas``, ``q_ref``,
        ``payload_pos`` and ``meta``)."""
        meta = dict(getattr(result, "meta", {}) or {})
        rig_meta = meta.get("rig")
        if isinstance(rig_meta, Mapping) and "arm" not in rig_meta \
                and isinstance(rig_meta.get("rig_model"), Mapping):
            rig_meta = rig_meta["rig_model"]    # a rig run: the model it was driven with
        rig = _rig_of({"extra": {"rig": rig_meta}, "rig": rig_meta})
        arm = rig.arm
        model = _model_of(meta.get("controller"), arm)
        payload = _payload_of(meta.get("payload"))
        # a rig cannot see its payload: a rig run has no payload_pos signal (getattr gives
        # None: MissingSignalError is an AttributeError); one with non-finite values (a
        # result built by hand, an old log's NaN columns) is drawn as if it had none
        ppos = _opt(getattr(result, "payload_pos", None))
        if ppos is not None and not np.all(np.isfinite(ppos)):
            ppos = None
        q = getattr(result, "q_meas", None)
        q = q if q is not None else result.q
        return cls(t=np.asarray(result.t, float), q=np.asarray(q, float),
                   q_ref=_opt(getattr(result, "q_ref", None)), arm=arm, model=model,
                   label=str(meta.get("label", getattr(result, "label", "run"))),
                   controller=_controller_name(meta.get("controller")), payload=payload,
                   payload_pos=ppos if payload is not None and payload.mode == "loose" else None,
                   source=str(meta.get("source") or ("recorded" if hasattr(result, "stop_reason")
                                                     else "simulated")))

    @classmethod
    def from_log(cls, log, rig=None, label: str | None = None) -> "Scene":
        """From an `ExperimentLog` (or a path to one); `rig` overrides the sidecar's rig.

        Reads the columns ``t`` and ``q`` (required), ``q_ref`` and ``payload_pos_1..3``
        [m] (optional), and from the sidecar the rig (``extra.rig``, ``extra.rig_model`` or a
        preset named by ``rig``; else ``paper-rig``), the controller and its model
        (``extra.controller``) and the payload (``extra.payload``).
        """
        from .logs import ExperimentLog, LogFormatError, find_log, log_stem

        if not isinstance(log, ExperimentLog):
            path = Path(log)
            if find_log(path) is None:
                raise AnimationError(f"log file {path} does not exist")
            try:
                log = ExperimentLog.read(path, require=("t", "q"))
            except LogFormatError as exc:
                raise AnimationError(str(exc)) from None
            label = label or log_stem(path)
        elif not log.has("q"):
            raise AnimationError("log has no elongation columns q_1, q_2, q_3 (group 'q')")
        meta = log.meta
        extra = meta.get("extra") if isinstance(meta.get("extra"), Mapping) else {}
        if rig is not None:
            from softarm.twin.plant import load_rig
            try:
                arm = load_rig(rig).arm
            except (ValueError, OSError) as exc:
                raise AnimationError(f"rig {rig}: {exc}") from None
        else:
            arm = _rig_of(meta).arm
        model = _model_of(extra.get("controller"), arm)
        payload = _payload_of(extra.get("payload"))
        cols = log.data.columns
        ppos = None
        names = [f"payload_pos_{i}" for i in (1, 2, 3)]
        if all(c in cols for c in names):
            ppos = log.data[names].to_numpy(dtype=float)
            if not np.all(np.isfinite(ppos)):
                ppos = None
        return cls(t=log.t, q=log.q, q_ref=log.group("q_ref") if log.has("q_ref") else None,
                   arm=arm, model=model,
                   label=str(label or extra.get("label") or "run"),
                   controller=_controller_name(extra.get("controller")), payload=payload,
                   payload_pos=ppos, source=str(meta.get("source", "")))

    @classmethod
    def of(cls, source, rig=None) -> "Scene":
        """A Scene from a Scene, a TrackingResult, an ExperimentLog or a log path."""
        from .logs import ExperimentLog

        if isinstance(source, Scene):
            return source
        if isinstance(source, (str, Path, ExperimentLog)):
            return cls.from_log(source, rig=rig)
        if hasattr(source, "t") and hasattr(source, "meta"):
            return cls.from_result(source)
        raise AnimationError(f"cannot animate a {type(source).__name__}: give a TrackingResult, "
                             "an ExperimentLog or the path of a log")

    # ---- derived quantities ---------------------------------------------------------------
    def tips(self) -> np.ndarray:
        """Tip positions (N, 3) [m] of the drawn arm."""
        return tip_positions(self.arm.vector, np.ascontiguousarray(self.q))

    def desired(self) -> np.ndarray | None:
        """Desired tip positions (N, 3) [m]: FK of q_ref with the model, or None."""
        if self.q_ref is None:
            return None
        return tip_positions(self.model.vector, np.ascontiguousarray(self.q_ref))

    def errors(self) -> dict[str, np.ndarray] | None:
        """Per-sample errors [m]: ``actuator`` ``|q - q_ref|`` and ``task`` ``|FK(q) - FK(q_ref)|``
        (model kinematics, as `softarm.experiments.metrics`), or None without a reference."""
        if self.q_ref is None:
            return None
        tip_m = tip_positions(self.model.vector, np.ascontiguousarray(self.q))
        return {"actuator": np.linalg.norm(self.q - self.q_ref, axis=1),
                "task": np.linalg.norm(tip_m - self.desired(), axis=1)}

    def payload_positions(self, tip_frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
        """(attachment points (F, 3), payload positions (F, 3), note) for tip frames (F, 4, 4).

        Rigid: the payload sits on the plate at its offset. Loose: at the logged position if
        any (``payload_pos`` sampled at the same frames by the caller), else hanging at rest
        below the attachment point (the note says so).
        """
        pay = self.payload
        c = np.r_[np.asarray(pay.offset, float), 1.0]
        attach = np.einsum("fij,j->fi", tip_frames, c)[:, :3]
        if pay.mode == "rigid":
            return attach, attach.copy(), ""
        g = np.asarray(self.arm.gravity, float)
        gn = float(np.linalg.norm(g))
        down = g / gn if gn > 0 else np.array([0.0, 0.0, 1.0])
        stretch = pay.mass * gn / pay.string_stiffness if pay.string_stiffness > 0 else 0.0
        return attach, attach + down * (pay.string_length + stretch), \
            "payload position not logged: drawn hanging at rest"


def _opt(a):
    return None if a is None else np.asarray(a, dtype=float)


def _rig_of(meta: Mapping[str, Any]):
    """The rig a log (or a result's meta) describes; paper-rig when it says nothing usable."""
    from softarm.twin.rig_description import rig_from_metadata
    from softarm.twin.plant import PRESETS, RigModel

    rig = None
    try:
        rig = rig_from_metadata(meta)
    except (TypeError, ValueError, KeyError):
        rig = None
    if rig is None:
        extra = meta.get("extra") if isinstance(meta.get("extra"), Mapping) else {}
        name = extra.get("rig_model")   # rig runs name the model they were driven with
        rig = RigModel.preset(name if isinstance(name, str) and name in PRESETS else "paper-rig")
    return rig


def _model_of(controller, arm: Arm) -> Arm:
    if isinstance(controller, Mapping) and isinstance(controller.get("model"), Mapping):
        try:
            return Arm.from_dict(dict(controller["model"]), base=arm, source="log metadata")
        except (TypeError, ValueError):
            return arm
    return arm


def _controller_name(controller) -> str:
    if isinstance(controller, Mapping):
        return str(controller.get("name", ""))
    return str(controller) if isinstance(controller, str) else ""


def _payload_of(d) -> Payload | None:
    if not isinstance(d, Mapping):
        return None
    try:
        keys = ("mass", "mode", "offset", "string_length", "string_stiffness", "string_damping")
        pay = Payload(**{k: d[k] for k in keys if k in d})
    except (TypeError, ValueError):
        return None
    return pay if pay.mode != "none" and pay.mass > 0 else None


# --------------------------------------------------------------------------- geometry
def arm_geometry(arm: Arm, q, *, n_backbone: int = 21, n_disks: int = 5,
                 n_circle: int = 36, disk_radius: float | None = None) -> dict[str, np.ndarray]:
    """Points of the drawn arm for many poses, by the PCC forward kinematics.

    Parameters
    ----------
    arm : Arm
        Kinematic parameters (L0, r).
    q : (F, 3) float
        Elongations [m], one pose per row.
    n_backbone : int
        Backbone points per pose, at xi = 0, 1/(n-1), ..., 1.
    n_disks : int
        Disks per pose, evenly spaced from the base plate (xi = 0) to the end plate (xi = 1);
        ``n_backbone - 1`` must be a multiple of ``n_disks - 1``.
    n_circle : int
        Points per disk outline (closed: the first point is repeated at the end).
    disk_radius : float, optional
        Disk radius [m] (default `DISK_RADIUS_FACTOR` x the actuator radius).

    Returns
    -------
    dict
        ``xi`` (B,); ``backbone`` (F, B, 3) [m]; ``actuators`` (F, 3, B, 3) [m], actuator i at
        azimuth 2 pi i / 3 and radius r in each disk frame; ``disks`` (F, n_disks,
        n_circle + 1, 3) [m]; ``tip_frame`` (F, 4, 4), the end plate's transform.
    """
    q = np.ascontiguousarray(np.atleast_2d(q), dtype=float)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"q must have shape (F, 3) [m] (got {q.shape})")
    if n_backbone < 2 or n_disks < 2 or (n_backbone - 1) % (n_disks - 1):
        raise ValueError(f"need n_backbone - 1 ({n_backbone - 1}) a multiple of n_disks - 1 "
                         f"({n_disks - 1}), both >= 1")
    xi = np.linspace(0.0, 1.0, n_backbone)
    p = arm.vector
    frames = disk_frames(p, q, xi)   # = transform(p, q[f], xi[j]), vectorised
    pos = frames[:, :, :3, 3]
    rot = frames[:, :, :3, :3]
    r = arm.actuator_radius
    b = 2.0 * np.pi * np.arange(3) / 3.0
    offs = np.stack([r * np.cos(b), r * np.sin(b), np.zeros(3)], axis=1)   # (3, 3)
    act = pos[:, None] + _rotate(rot[:, None], offs[None, :, None])
    step = (n_backbone - 1) // (n_disks - 1)
    rd = DISK_RADIUS_FACTOR * r if disk_radius is None else float(disk_radius)
    a = np.linspace(0.0, 2.0 * np.pi, n_circle + 1)
    circle = np.stack([rd * np.cos(a), rd * np.sin(a), np.zeros_like(a)], axis=1)
    dpos, drot = pos[:, ::step], rot[:, ::step]
    disks = dpos[:, :, None] + _rotate(drot[:, :, None], circle[None, None])
    return {"xi": xi, "backbone": pos, "actuators": act, "disks": disks,
            "tip_frame": frames[:, -1]}


def multisection_geometry(arm, q, *, n_backbone: int = 21, n_disks: int = 5,
                          n_circle: int = 36, disk_radius=None) -> dict[str, np.ndarray]:
    """Points of a drawn N-section arm (`MultiSectionArm`) for many poses, sections chained.

    Each section is drawn by `arm_geometry` in its own base frame, then carried into the arm's
    base frame by the pose of its base, the end plate of the section before it (section 1
    sits on the arm's base): base_j = T_1(q_1, 1) ... T_{j-1}(q_{j-1}, 1), as
    `MultiSectionArm.transform` chains them.

    Parameters
    ----------
    arm : MultiSectionArm
        The sections (each one's L0 and r).
    q : (F, 3N) float
        Stacked elongations [m], one pose per row (section 1 first).
    n_backbone, n_disks, n_circle : int
        Per section, as `arm_geometry`.
    disk_radius : float or sequence of float, optional
        Disk radius [m], one for all sections or one per section (default
        `DISK_RADIUS_FACTOR` x each section's actuator radius).

    Returns
    -------
    dict
        ``xi`` (B,); ``backbone`` (F, N, B, 3) [m]; ``actuators`` (F, N, 3, B, 3) [m];
        ``disks`` (F, N, n_disks, n_circle + 1, 3) [m]; ``bases`` (F, N, 4, 4), the pose of
        each section's base plate; ``tip_frame`` (F, 4, 4), the last end plate's pose.
    """
    secs = tuple(arm.sections)
    n = len(secs)
    q = np.ascontiguousarray(np.atleast_2d(q), dtype=float)
    if q.ndim != 2 or q.shape[1] != 3 * n:
        raise ValueError(f"q must have shape (F, {3 * n}) [m] for {n} sections "
                         f"(got {q.shape})")
    radii = [disk_radius] * n if disk_radius is None or np.ndim(disk_radius) == 0 \
        else list(disk_radius)
    if len(radii) != n:
        raise ValueError(f"disk_radius must be one value or {n} values [m] (got {len(radii)})")
    f = q.shape[0]
    base = np.broadcast_to(np.eye(4), (f, 4, 4)).copy()
    out = {"backbone": [], "actuators": [], "disks": [], "bases": []}
    for j, sec in enumerate(secs):
        g = arm_geometry(sec, q[:, 3 * j:3 * j + 3], n_backbone=n_backbone, n_disks=n_disks,
                         n_circle=n_circle, disk_radius=radii[j])
        rot, pos = base[:, :3, :3], base[:, :3, 3]
        out["bases"].append(base)
        out["backbone"].append(pos[:, None] + _rotate(rot[:, None], g["backbone"]))
        out["actuators"].append(pos[:, None, None]
                                + _rotate(rot[:, None, None], g["actuators"]))
        out["disks"].append(pos[:, None, None] + _rotate(rot[:, None, None], g["disks"]))
        base = base @ g["tip_frame"]       # as MultiSectionArm.transform: t = t @ T_j(q_j, 1)
        out["xi"] = g["xi"]
    return {"xi": out["xi"], **{k: np.stack(out[k], axis=1) for k in
                                ("backbone", "actuators", "disks", "bases")},
            "tip_frame": base}


def _rotate(rot, v):
    """rot @ v over broadcast leading axes: rot (..., 3, 3), v (..., 3) -> (..., 3).

    Three broadcast products (numpy's einsum without a path is ~10x slower at these sizes)."""
    return (rot[..., 0] * v[..., 0, None] + rot[..., 1] * v[..., 1, None]
            + rot[..., 2] * v[..., 2, None])


def frame_indices(t: np.ndarray, fps: float, speed: float = 1.0, start: float | None = None,
                  end: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Sample index and run time of every video frame.

    Frame k shows run time t0 + k speed / fps (t0 = `start` or the first sample), up to `end`
    (default the last sample); each frame shows the last sample at or before its time.

    Returns
    -------
    (idx (F,) int, times (F,) float [s])
    """
    t = np.asarray(t, dtype=float)
    t0 = t[0] if start is None else max(float(start), t[0])
    t1 = t[-1] if end is None else min(float(end), t[-1])
    if t1 < t0:
        raise AnimationError(f"nothing to show: start {t0:g} s is after end {t1:g} s "
                             f"(the run spans {t[0]:g}-{t[-1]:g} s)")
    n = int(math.floor((t1 - t0) * fps / speed + 1e-9)) + 1
    times = t0 + np.arange(n) * (speed / fps)
    idx = np.clip(np.searchsorted(t, times + 1e-12, side="right") - 1, 0, t.size - 1)
    return idx, times


# --------------------------------------------------------------------------- writers
def _ffmpeg():
    """The imageio_ffmpeg module and its ffmpeg binary, or a clear AnimationError."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise AnimationError(
            "writing an MP4 needs ffmpeg from the imageio-ffmpeg package, which is not "
            "installed: pip install 'softarm[anim]' (or write a .gif)") from None
    try:
        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError as exc:
        raise AnimationError(f"no ffmpeg binary found for the MP4 ({exc}); reinstall "
                             "imageio-ffmpeg or set IMAGEIO_FFMPEG_EXE (or write a .gif)"
                             ) from None
    return imageio_ffmpeg, exe


class _Mp4Writer:
    def __init__(self, path: Path, size, fps: float):
        imageio_ffmpeg, self.exe = _ffmpeg()
        self.gen = imageio_ffmpeg.write_frames(
            str(path), size, fps=fps, codec="libx264", pix_fmt_in="rgba",
            pix_fmt_out="yuv420p", quality=None, bitrate=None, macro_block_size=2,
            ffmpeg_log_level="error",
            output_params=["-preset", "ultrafast", "-crf", "23", "-movflags", "+faststart"])
        self.gen.send(None)

    def add(self, rgba: np.ndarray) -> None:
        # the Agg buffer is contiguous RGBA: ffmpeg drops the alpha (no copy here)
        self.gen.send(rgba)

    def close(self) -> None:
        self.gen.close()


class _GifWriter:
    def __init__(self, path: Path, size, fps: float):
        self.path, self.fps, self.frames = path, fps, []

    def add(self, rgba: np.ndarray) -> None:
        from PIL import Image
        # one adaptive palette per frame; FASTOCTREE is ~10x faster than median cut
        img = Image.fromarray(rgba, "RGBA").convert("RGB")
        self.frames.append(img.quantize(256, method=Image.Quantize.FASTOCTREE))

    def close(self) -> None:
        if not self.frames:
            return
        # GIF delays are whole centiseconds: alternate them so the average rate stays exact
        ticks = np.round(np.arange(len(self.frames) + 1) * 100.0 / self.fps).astype(int)
        durations = [max(1, int(d)) * 10 for d in np.diff(ticks)]
        self.frames[0].save(self.path, save_all=True, append_images=self.frames[1:],
                            duration=durations, loop=0, disposal=1)
        self.frames = []


# --------------------------------------------------------------------------- drawing
def _payload_text(pay: Payload | None) -> str:
    if pay is None:
        return "no payload"
    how = "loosely attached" if pay.mode == "loose" else "rigid"
    return f"{pay.mass * 1e3:.0f} g {how} payload"


def animate(source, out, *, speed: float = 1.0, fps: float | None = None,
            width: int | None = None, start: float | None = None, end: float | None = None,
            rig=None, progress: Callable[[int, int], None] | None = None) -> AnimationInfo:
    """Animate a run as an MP4 or a GIF.

    Parameters
    ----------
    source : TrackingResult, ExperimentLog, Scene, str or Path
        The run: a result, a log, or the path of a log (``NAME.csv``).
    out : str or Path
        Output file, ``.mp4`` (H.264, through imageio-ffmpeg's ffmpeg) or ``.gif`` (Pillow).
    speed : float
        Run seconds per video second (1 = real time, 0.5 = slow motion).
    fps : float, optional
        Frames per second (default 30 for MP4, 20 for GIF).
    width : int, optional
        Frame width [px], even, >= 320 (default 1280 for MP4, 800 for GIF); height 9/16 of it.
    start, end : float, optional
        Run-time window to show [s] (default the whole run).
    rig : RigModel or str, optional
        Rig whose arm is drawn, overriding the log's sidecar (logs only).
    progress : callable, optional
        Called as ``progress(frames_done, frames_total)`` after every frame.

    Returns
    -------
    AnimationInfo

    Raises
    ------
    AnimationError
        Bad suffix or option, unreadable log, or no ffmpeg for an MP4.
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in SUFFIXES:
        raise AnimationError(f"output {out} must end in .mp4 or .gif (got "
                             f"{out.suffix or 'no suffix'!r})")
    if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
        raise AnimationError(f"speed must be a number > 0 (got {speed!r})")
    fps = DEFAULT_FPS[suffix] if fps is None else fps
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and 0 < fps <= 120):
        raise AnimationError(f"fps must be in (0, 120] frames/s (got {fps!r})")
    width = DEFAULT_WIDTH[suffix] if width is None else width
    if not (isinstance(width, (int, np.integer)) and width >= 320 and width % 2 == 0):
        raise AnimationError(f"width must be an even number of pixels >= 320 (got {width!r})")
    if suffix == ".mp4":
        _ffmpeg()     # before any work: a missing ffmpeg is said at once
    scene = Scene.of(source, rig=rig)
    idx, times = frame_indices(scene.t, fps, speed, start, end)
    out.parent.mkdir(parents=True, exist_ok=True)
    drawer = _Drawer(scene, idx, times, width, speed)
    writer = _Mp4Writer(out, drawer.size, fps) if suffix == ".mp4" else \
        _GifWriter(out, drawer.size, fps)
    ok = False
    try:
        for k in range(idx.size):
            writer.add(drawer.frame(k))
            if progress is not None:
                progress(k + 1, idx.size)
        ok = True
    finally:
        writer.close()
        if not ok and out.exists():
            out.unlink()   # never leave a truncated file behind
    return AnimationInfo(path=out, frames=int(idx.size), fps=float(fps), speed=float(speed),
                         size=drawer.size, run_seconds=float(times[-1] - times[0]))


class _Drawer:
    """The figure of one animation: static background rendered once, moving artists blitted."""

    def __init__(self, scene: Scene, idx: np.ndarray, times: np.ndarray, width: int,
                 speed: float):
        import matplotlib.colors
        import matplotlib.transforms
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D
        from mpl_toolkits.mplot3d import proj3d

        self.scene, self.idx, self.times, self.speed = scene, idx, times, speed
        dpi = width / _FIG_IN[0]
        height = 2 * int(round(_FIG_IN[1] * dpi / 2))
        self.size = (int(width), int(height))
        fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
        self.fig, self.canvas = fig, FigureCanvasAgg(fig)

        mm = 1e3
        geo = arm_geometry(scene.arm, scene.q[idx])
        self.geo = {k: v * mm if k in ("backbone", "actuators", "disks") else v
                    for k, v in geo.items()}
        tips = scene.tips() * mm
        desired = scene.desired()
        desired = desired * mm if desired is not None else None
        errs = scene.errors()
        self.err = {k: v * mm for k, v in errs.items()} if errs is not None else None
        # the trail at <= 100 points per second of run time, plus the exact current tip
        t = scene.t
        stride = max(1, int(round(0.01 / max(np.median(np.diff(t)), 1e-9)))) if t.size > 1 else 1
        self.trail_idx = np.arange(int(idx[0]), t.size, stride)   # from the window's start
        self.tips, self.desired = tips, desired
        self.payload_note = ""
        self.pay = None
        if scene.payload is not None:
            attach, ppos, note = scene.payload_positions(geo["tip_frame"])
            if scene.payload_pos is not None and scene.payload.mode == "loose":
                ppos, note = scene.payload_pos[idx], ""
            self.pay = (attach * mm, ppos * mm)
            self.payload_note = note

        color = _RUN_COLORS.get(scene.controller, "tab:green")
        gs = fig.add_gridspec(2, 2, width_ratios=(1.45, 1.0), height_ratios=(1.5, 1.0),
                              left=0.01, right=0.97, bottom=0.08, top=0.90, wspace=0.12,
                              hspace=0.32)
        ax3 = fig.add_subplot(gs[:, 0], projection="3d")
        axy = fig.add_subplot(gs[0, 1])
        aer = fig.add_subplot(gs[1, 1])
        self.ax3, self.axy, self.aer = ax3, axy, aer

        # ---- limits from everything that will be drawn
        pts = [self.geo["disks"].reshape(-1, 3), self.geo["backbone"].reshape(-1, 3)]
        if desired is not None:
            pts.append(desired)
        if self.pay is not None:
            pts.append(self.pay[1])
        allp = np.concatenate(pts)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
        lo[2] = min(lo[2], 0.0)
        pad = 0.06 * float(np.max(hi - lo)) + 5.0
        lo, hi = lo - pad, hi + pad
        ax3.set_xlim(lo[0], hi[0])
        ax3.set_ylim(lo[1], hi[1])
        ax3.set_zlim(lo[2], hi[2])
        ax3.set_box_aspect(tuple(hi - lo))
        ax3.invert_zaxis()     # +z points down along gravity: the arm hangs from its base
        ax3.view_init(elev=16, azim=-60)
        ax3.set_xlabel("X [mm]")
        ax3.set_ylabel("Y [mm]")
        ax3.set_zlabel("Z [mm], +z down (gravity)")
        ax3.tick_params(labelsize=8)

        # ---- static: base mount, desired path
        b = self.geo["disks"][0, 0]
        ax3.plot(b[:, 0], b[:, 1], b[:, 2], color="0.25", lw=2.5)
        if desired is not None:
            ax3.plot(desired[:, 0], desired[:, 1], desired[:, 2], color="black", ls="--",
                     lw=1.0, alpha=0.8)
            axy.plot(desired[:, 0], desired[:, 1], color="black", ls="--", lw=1.0,
                     label="desired")
        a = {}
        kw = dict(animated=True)
        # ---- top view
        a["trailxy"], = axy.plot([], [], color=color, lw=1.0, label="tip trail", **kw)
        if desired is not None:
            a["goalxy"], = axy.plot([], [], "x", color="black", ms=8, mew=2, **kw)
        a["tipxy"], = axy.plot([], [], "o", color=color, ms=6, **kw)
        if self.pay is not None:
            a["payxy"], = axy.plot([], [], "o", color="saddlebrown", ms=6, **kw)
        xy = np.concatenate([tips[:, :2]] + ([desired[:, :2]] if desired is not None else [])
                            + ([self.pay[1][:, :2]] if self.pay is not None else []))
        c = (xy.min(axis=0) + xy.max(axis=0)) / 2
        half = 0.55 * float(np.max(xy.max(axis=0) - xy.min(axis=0))) + 3.0
        axy.set_xlim(c[0] - half, c[0] + half)
        axy.set_ylim(c[1] - half, c[1] + half)
        axy.set_aspect("equal", adjustable="box")
        axy.set_xlabel("X [mm]")
        axy.set_ylabel("Y [mm]")
        axy.set_title("top view (looking up the arm, +z down)", fontsize=10)
        axy.grid(alpha=0.3)
        axy.tick_params(labelsize=8)

        # ---- errors over time
        if self.err is not None:
            win = slice(int(idx[0]), int(idx[-1]) + 1)
            top = float(np.nanmax([self.err["task"][win].max(), self.err["actuator"][win].max()]))
            aer.set_ylim(0, 1.1 * top + 0.5)
            a["etask"], = aer.plot([], [], color=color, lw=1.0, label="task |FK(q) - p_d|",
                                   **kw)
            a["eact"], = aer.plot([], [], color="0.4", lw=1.0,
                                  label="actuator |q - q_d|", **kw)
            aer.legend(loc="upper left", fontsize=8, ncol=2)
            aer.set_ylabel("L2 error [mm]")
        else:
            aer.text(0.5, 0.5, "no reference (q_ref) logged: no errors", ha="center",
                     va="center", transform=aer.transAxes, color="0.4")
        aer.set_xlim(times[0], max(times[-1], times[0] + 1e-3))
        a["cursor"] = aer.axvline(times[0], color="black", lw=0.8, **kw)
        aer.set_xlabel("t [s]")
        aer.grid(alpha=0.3)
        aer.tick_params(labelsize=8)

        # ---- text
        src = {"simulated": "simulated run", "recorded": "rig run"}.get(scene.source, "run")
        who = f"{scene.controller}, " if scene.controller else ""
        fig.text(0.01, 0.965, f"{scene.label}: {who}{_payload_text(scene.payload)} ({src})",
                 fontsize=13, weight="bold", va="center")
        how = "real time" if abs(speed - 1) < 1e-12 else f"{speed:g}x speed"
        # static labels in the background, only the numbers are drawn per frame (glyph
        # rendering is a large part of a frame's cost)
        row = dict(fontsize=11, va="center")
        fig.text(0.01, 0.925, "t =", **row)
        a["clock"] = fig.text(0.074, 0.925, "", ha="right", **row, **kw)
        fig.text(0.077, 0.925, "s", **row)
        if self.err is not None:
            fig.text(0.11, 0.925, "task error", **row)
            a["etext"] = fig.text(0.215, 0.925, "", ha="right", **row, **kw)
            fig.text(0.218, 0.925, "mm", **row)
            fig.text(0.26, 0.925, "actuator error", **row)
            a["atext"] = fig.text(0.392, 0.925, "", ha="right", **row, **kw)
            fig.text(0.395, 0.925, "mm", **row)
        fig.text(0.01, 0.02, "backbone and disks by PCC forward kinematics of the logged q; "
                             f"errors with the controller's model; {how}"
                 + (f"; {self.payload_note}" if self.payload_note else ""),
                 fontsize=8, color="0.35")
        handles = [Line2D([], [], color="black", lw=2.8, label="backbone"),
                   Line2D([], [], color="0.35", lw=1.4, label="disks")]
        handles += [Line2D([], [], color=_ACTUATOR_COLORS[i], lw=2.2,
                           label=f"actuator {i + 1}") for i in range(3)]
        if desired is not None:
            handles.append(Line2D([], [], color="black", ls="--", lw=1.0, label="desired path"))
        handles.append(Line2D([], [], color=color, lw=1.1, label="tip trail"))
        if self.pay is not None:
            handles.append(Line2D([], [], color="saddlebrown", marker="o", ls="-", lw=1.0,
                                  mec="saddlebrown", label="payload + string"))
        ax3.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.8)
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(fig.bbox)

        # ---- the 3-D view's moving parts: the view is fixed, so every point is projected
        # once here (ax3.M exists after the first draw) and drawn as a plain 2-D line in the
        # 3-D axes' data coordinates; the same as Line3D but without its per-draw projection
        def proj(x):
            x = np.asarray(x, dtype=float)
            flat = x.reshape(-1, 3)
            u, v, _ = proj3d.proj_transform(flat[:, 0], flat[:, 1], flat[:, 2], ax3.M)
            return np.stack([u, v], axis=-1).reshape(*x.shape[:-1], 2)

        g = self.geo
        self.p3 = {"backbone": proj(g["backbone"]), "act": proj(g["actuators"]),
                   "disks": proj(g["disks"]), "tips": proj(tips)}
        if desired is not None:
            self.p3["desired"] = proj(desired)
        if self.pay is not None:
            self.p3["attach"], self.p3["pay"] = proj(self.pay[0]), proj(self.pay[1])

        # every polyline of the 3-D view in one collection (one draw call per frame), in
        # drawing order: trail, disks, actuators, backbone, string
        rgba = matplotlib.colors.to_rgba
        n_disks = g["disks"].shape[1]
        styles = [(rgba(color, 0.75), 1.1)] + [(rgba("0.35"), 1.4)] * n_disks
        styles += [(rgba(c), 2.2) for c in _ACTUATOR_COLORS] + [(rgba("black"), 2.8)]
        if self.pay is not None:
            styles.append((rgba("0.1"), 1.0))
        self.lines3 = LineCollection([], colors=[c for c, _ in styles],
                                     linewidths=[w for _, w in styles], animated=True,
                                     capstyle="round", joinstyle="round")
        ax3.add_collection(self.lines3, autolim=False)
        a3 = {"lines3": self.lines3}

        def marker3(name, **kwargs):
            ln = Line2D([], [], ls="none", animated=True, **kwargs)
            ax3.add_line(ln)
            a3[name] = ln

        if desired is not None:
            marker3("goal3", marker="x", color="black", ms=9, mew=2)
        marker3("tip3", marker="o", color=color, ms=6)
        if self.pay is not None:
            marker3("payload", marker="o", color="saddlebrown",
                    ms=7 + 10 * min(scene.payload.mass, 1.0))
        self.texts = {k: a.pop(k) for k in ("clock", "etext", "atext") if k in a}
        self.artists = {**a3, **a}
        # the band of the figure that holds the numbers: redrawn only when they change
        band = matplotlib.transforms.Bbox([[0.0, 0.905], [1.0, 0.945]])
        self.text_band = matplotlib.transforms.TransformedBbox(band, fig.transFigure)
        self.text_cache, self.text_key = None, None
        # the clock's resolution: 0.1 s of run time, finer in slow motion so that it moves
        self.clock_digits = 1 if speed >= 0.5 else 2

    def frame(self, k: int) -> np.ndarray:
        """RGBA image (H, W, 4) uint8 of frame k (a view of the canvas buffer)."""
        a, p3, sc = self.artists, self.p3, self.scene
        i = int(self.idx[k])
        tnow = float(self.times[k])
        self.canvas.restore_region(self.background)
        tr = self.trail_idx[self.trail_idx <= i]
        tr = np.append(tr, i)     # the trail ends at the current tip
        segs = [p3["tips"][tr], *p3["disks"][k], *p3["act"][k], p3["backbone"][k]]
        if self.pay is not None:
            segs.append(np.stack([p3["attach"][k], p3["pay"][k]]))
            a["payload"].set_data(p3["pay"][k:k + 1].T)
            a["payxy"].set_data(self.pay[1][k:k + 1, 0], self.pay[1][k:k + 1, 1])
        self.lines3.set_segments(segs)
        a["trailxy"].set_data(self.tips[tr, 0], self.tips[tr, 1])
        a["tip3"].set_data(p3["tips"][i:i + 1].T)
        a["tipxy"].set_data(self.tips[i:i + 1, 0], self.tips[i:i + 1, 1])
        if self.err is not None:
            a["goal3"].set_data(p3["desired"][i:i + 1].T)
            a["goalxy"].set_data(self.desired[i:i + 1, 0], self.desired[i:i + 1, 1])
            a["etask"].set_data(sc.t[tr], self.err["task"][tr])
            a["eact"].set_data(sc.t[tr], self.err["actuator"][tr])
        a["cursor"].set_xdata([tnow, tnow])
        for art in a.values():
            art.axes.draw_artist(art)
        # the numbers: laying out text is a large part of a frame's cost, so they are
        # redrawn only when the clock's text changes (every 0.1 s of run time)
        scale = 10 ** self.clock_digits      # a clock floors: 9.97 s shows as 9.9 s
        key = f"{math.floor(tnow * scale + 1e-9) / scale:.{self.clock_digits}f}"
        if key != self.text_key:
            tx = self.texts
            tx["clock"].set_text(key)
            if self.err is not None:
                tx["etext"].set_text(f"{self.err['task'][i]:.2f}")
                tx["atext"].set_text(f"{self.err['actuator'][i]:.2f}")
            for art in tx.values():
                self.fig.draw_artist(art)
            self.text_cache = self.canvas.copy_from_bbox(self.text_band)
            self.text_key = key
        else:
            self.canvas.restore_region(self.text_cache)
        return np.asarray(self.canvas.buffer_rgba())
