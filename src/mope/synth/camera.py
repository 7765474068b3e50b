"""A smooth hand-held camera trajectory (camera-to-world poses, OpenCV camera axes).

The camera stands near the room's back wall, looks at the region where people walk, and drifts
like a hand-held device: position and look-at point are sums of low-frequency sinusoids with
seeded phases, plus a small roll, plus a slight jitter (band-limited noise). At the defaults the
motion stays below ~1.5 cm and ~0.5 degree per frame at 30 fps, which dense tracking follows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class CameraPath:
    """Hand-held trajectory parameters (metres, radians, seconds), world frame of the room.

    Attributes:
        base_position: mean camera centre (x, y, z).
        base_target: mean look-at point (where people walk).
        position_amp: amplitude of the sinusoidal drift of the camera centre per axis.
        position_period_s: period of that drift per axis.
        target_amp: amplitude of the look-at point's drift per axis.
        target_period_s: period of that drift per axis.
        roll_amp_rad: amplitude of the roll about the optical axis.
        roll_period_s: period of the roll.
        jitter_pos_m: std of the hand-shake translation.
        jitter_rot_rad: std of the hand-shake rotation.
        jitter_smooth_frames: Gaussian smoothing of the hand shake over time (frames).
        motion_scale: scales every amplitude (0 = a static camera).
    """

    base_position: tuple = (0.0, -1.5, 1.45)
    base_target: tuple = (0.0, 1.6, 0.95)
    position_amp: tuple = (0.35, 0.15, 0.06)
    position_period_s: tuple = (6.5, 9.0, 4.5)
    target_amp: tuple = (0.45, 0.2, 0.15)
    target_period_s: tuple = (8.0, 11.0, 5.5)
    roll_amp_rad: float = 0.03
    roll_period_s: float = 7.0
    jitter_pos_m: float = 0.0015
    jitter_rot_rad: float = 0.0012
    jitter_smooth_frames: float = 1.5
    motion_scale: float = 1.0


def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """(4, 4) camera-to-world pose at ``position`` looking at ``target`` with world z up,
    OpenCV axes (x right, y down, z forward), rolled by ``roll`` about the optical axis."""
    z = target - position
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    c, s = np.cos(roll), np.sin(roll)
    R = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, position
    return T


def trajectory(path: CameraPath, frames: int, fps: float, rng: np.random.Generator) -> np.ndarray:
    """(frames, 4, 4) float64 camera-to-world poses at t = i / fps."""
    t = np.arange(frames) / fps
    ms = path.motion_scale

    def drift(amp, period):
        ph = rng.uniform(0, 2 * np.pi, 3)
        a = np.asarray(amp) * rng.uniform(0.8, 1.2, 3) * ms
        return a[None, :] * np.sin(2 * np.pi * t[:, None] / np.asarray(period)[None, :] + ph[None, :])

    pos = np.asarray(path.base_position)[None, :] + drift(path.position_amp, path.position_period_s)
    tgt = np.asarray(path.base_target)[None, :] + drift(path.target_amp, path.target_period_s)
    roll = ms * path.roll_amp_rad * np.sin(2 * np.pi * t / path.roll_period_s + rng.uniform(0, 2 * np.pi))

    def jitter(std):
        n = rng.standard_normal((frames, 3))
        if path.jitter_smooth_frames > 0 and frames > 1:
            n = gaussian_filter1d(n, path.jitter_smooth_frames, axis=0, mode="reflect")
            n /= max(float(n.std()), 1e-12)
        return ms * std * n

    jp, jr = jitter(path.jitter_pos_m), jitter(path.jitter_rot_rad)
    out = np.empty((frames, 4, 4))
    for i in range(frames):
        T = look_at(pos[i], tgt[i], roll[i])
        T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(jr[i]).as_matrix()
        T[:3, 3] += jp[i]
        out[i] = T
    return out


def pose_to_tum(T: np.ndarray) -> tuple[float, float, float, float, float, float, float]:
    """(4, 4) camera-to-world pose -> TUM (tx, ty, tz, qx, qy, qz, qw) with qw >= 0."""
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # scipy order: x, y, z, w
    if q[3] < 0:
        q = -q
    return (*map(float, T[:3, 3]), *map(float, q))
