"""The simulated external tracker: tip positions as a MicronTracker-class camera reports them.

`camera_track` turns the true tip positions of a simulated run into the tracker columns of an
experiment log (``x_cam, y_cam, z_cam``): slow frames (the rig camera's rate), delayed by its
latency, noisy, and expressed in the tracker's own frame (`TRACKER_POSE`), so that a kinematic
validation (`softarm.experiments.validation`) has to register the frame and estimate the delay, as on the
real rig. ``softarm excite --camera`` and `softarm.excite` (``camera=True``) use it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["camera_track", "TRACKER_POSE", "rotation"]


def rotation(axis, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about `axis` (3,) by `angle` [rad] (Rodrigues' formula)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


#: Pose of the simulated tracker: ``p_base = R @ p_tracker + t`` (R (3, 3), t (3,) [m]).
#: An arbitrary, documented pose (about 0.7 m from the arm, rotated about a skew axis) so that
#: a registration that ignored the frame could not pass by accident.
TRACKER_POSE = (rotation((1.0, -2.0, 0.5), 2.0), np.array([0.35, -0.20, 0.60]))


def camera_track(t: np.ndarray, tip: np.ndarray, *, rate_hz: float, latency: float,
                 noise_std: float, seed: int, pose=TRACKER_POSE) -> np.ndarray:
    """Tracker columns (N, 3) [m] for a log: NaN except on rows where a camera frame arrives.

    Frames are captured every ``1 / rate_hz`` from t[0] (at the nearest log sample), show the
    tip where it was at capture, with Gaussian noise of ``noise_std`` per axis (seeded), in the
    tracker frame ``p_tracker = R^T (p_base - t)``; each frame is written on the row where it
    arrives, ``latency`` after capture (so a validation should find that delay).

    Parameters
    ----------
    t : (N,) float
        Uniform log times [s].
    tip : (N, 3) float
        True tip positions [m], arm base frame.
    rate_hz, latency, noise_std : float
        Frame rate [Hz], delay [s], noise [m] (a `softarm.twin.sensing.Camera`'s fields).
    seed : int
        Seed of the noise draw.
    pose : tuple
        Tracker pose in the base frame: ``(R, t)``, R (3, 3), t (3,) [m].

    Returns
    -------
    (N, 3) ndarray
        Tracker positions [m] in the tracker frame, NaN on rows without a frame.

    Raises
    ------
    ValueError
        If the frame rate is above half the log rate (two frames could share a row).
    """
    dt = float(t[1] - t[0])
    if rate_hz * dt > 0.5:
        raise ValueError(f"camera rate {rate_hz:g} Hz is too close to the log rate "
                         f"{1 / dt:g} Hz for one frame per row")
    n = t.size
    lag = int(round(latency / dt))
    capture = np.unique(np.round(np.arange(0.0, t[-1] - t[0] + 1e-12, 1.0 / rate_hz) / dt)
                        .astype(np.int64))
    capture = capture[capture + lag < n]
    rot, trans = pose
    rng = np.random.default_rng([int(seed), 0xCA3E7A])   # independent of the rig's own draws
    seen = tip[capture] + rng.normal(0.0, noise_std, (capture.size, 3))
    out = np.full((n, 3), np.nan)
    out[capture + lag] = (seen - trans) @ rot     # R^T (p - t), row-wise
    return out
