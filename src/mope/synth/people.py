"""Articulated walking people: a schedule (walk / pause / hidden / gone), a path on the floor and a
capsule body whose limbs swing with the distance walked.

World frame of the synthetic room: x right, y away from the camera's rest position, z up (metres),
floor at z = 0. A body's local frame: x forward (walking direction), y to its left, z up.

The walk cycle is driven by the arc length walked, not by time, so a paused person stands still;
the swing amplitude fades to zero over ``GAIT_RAMP_M`` before and after every stop, so a paused
person stands with the limbs at rest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATES = ("walk", "pause", "hidden", "gone")
GAIT_STRIDE_M = 1.3  # distance of one full walk cycle (two steps)
GAIT_RAMP_M = 0.35  # distance over which the limb swing fades in / out around a stop
HIP_SWING_RAD = 0.42  # thigh swing amplitude at full gait
KNEE_FLEX_RAD = 0.65  # extra knee bend in the swing phase
ARM_SWING_RAD = 0.35  # upper-arm swing amplitude
SWAY_PERIOD_S = 2.7  # a standing person's slow lateral sway


@dataclass(frozen=True)
class Segment:
    """One schedule entry: frames [frame_start, frame_end) (half-open) in ``state``; the person's
    arc length along the path goes linearly from s_start to s_end (equal unless walking)."""

    state: str
    frame_start: int
    frame_end: int
    s_start: float = 0.0
    s_end: float = 0.0


@dataclass(frozen=True)
class Primitive:
    """A body part: a capsule (a-b, radius r) or a sphere (centre a, radius r, b unused).
    ``tex`` names the person's texture, ``ref`` (3,) is a unit vector perpendicular-ish to the
    axis that fixes the angular texture coordinate (the body's forward direction)."""

    kind: str
    a: np.ndarray
    b: np.ndarray
    r: float
    tex: str
    ref: np.ndarray


@dataclass
class Person:
    """A scheduled walker. ``path`` (K, 2) floor waypoints; ``segments`` cover frames [0, frames).

    Appearance: ``height`` (m), colours (RGB in [0, 1]) and ``sway_m`` (standing sway amplitude).
    """

    pid: int
    path: np.ndarray
    segments: list[Segment]
    height: float = 1.75
    shirt: tuple = (0.7, 0.2, 0.2)
    trousers: tuple = (0.15, 0.18, 0.3)
    skin_tone: tuple = (0.85, 0.65, 0.52)
    hair: tuple = (0.2, 0.13, 0.08)
    sway_m: float = 0.003
    fps: float = 30.0
    _cum: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.path = np.asarray(self.path, np.float64)
        seg = np.linalg.norm(np.diff(self.path, axis=0), axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])

    # -- schedule --------------------------------------------------------------------------
    @property
    def path_length(self) -> float:
        return float(self._cum[-1])

    def segment_at(self, frame: float) -> Segment:
        for s in self.segments:
            if s.frame_start <= frame < s.frame_end:
                return s
        return self.segments[-1]

    def state_at(self, frame: float) -> str:
        return self.segment_at(frame).state

    def arclength_at(self, frame: float) -> float:
        s = self.segment_at(frame)
        if s.state != "walk" or s.frame_end <= s.frame_start:
            return s.s_end if s.state == "walk" else s.s_start
        a = (frame - s.frame_start) / (s.frame_end - s.frame_start)
        return s.s_start + a * (s.s_end - s.s_start)

    def _walk_runs(self) -> list[tuple[float, float]]:
        """Arc-length ranges of maximal runs of consecutive walk segments."""
        runs, cur = [], None
        for s in self.segments:
            if s.state == "walk":
                cur = (s.s_start, s.s_end) if cur is None else (cur[0], s.s_end)
            elif cur is not None:
                runs.append(cur)
                cur = None
        if cur is not None:
            runs.append(cur)
        return runs

    def gait_weight(self, frame: float) -> float:
        """Limb swing amplitude in [0, 1]: 0 when standing, ramping over GAIT_RAMP_M near stops."""
        seg = self.segment_at(frame)
        if seg.state != "walk":
            return 0.0
        s = self.arclength_at(frame)
        for a, b in self._walk_runs():
            if a - 1e-9 <= s <= b + 1e-9:
                return float(np.clip(min(s - a, b - s) / GAIT_RAMP_M, 0.0, 1.0))
        return 0.0

    def position(self, s: float) -> np.ndarray:
        """Floor point (2,) at arc length s along the path."""
        s = float(np.clip(s, 0.0, self._cum[-1]))
        i = int(np.clip(np.searchsorted(self._cum, s, side="right") - 1, 0, len(self.path) - 2))
        seg = self._cum[i + 1] - self._cum[i]
        a = 0.0 if seg <= 0 else (s - self._cum[i]) / seg
        return (1 - a) * self.path[i] + a * self.path[i + 1]

    def heading(self, s: float) -> float:
        """Facing direction (radians about z) at arc length s: the path tangent, smoothed over
        +-0.2 m so corners turn the body gradually."""
        p0, p1 = self.position(s - 0.2), self.position(s + 0.2)
        d = p1 - p0
        if np.hypot(*d) < 1e-9:
            d = self.path[-1] - self.path[0]
        return float(np.arctan2(d[1], d[0]))

    def present(self, frame: float) -> bool:
        return self.state_at(frame) != "gone"

    # -- body ------------------------------------------------------------------------------
    def primitives(self, frame: float) -> list[Primitive]:
        """The body at (possibly fractional) ``frame`` as world-frame capsules and a head sphere."""
        s = self.arclength_at(frame)
        w = self.gait_weight(frame)
        xy = self.position(s)
        yaw = self.heading(s)
        phase = 2 * np.pi * s / GAIT_STRIDE_M
        t = frame / self.fps
        standing = self.state_at(frame) in ("pause", "hidden")
        sway = self.sway_m * np.sin(2 * np.pi * t / SWAY_PERIOD_S) if standing else 0.0
        return body_primitives(xy, yaw, phase, w, self.height, sway)

    def joints(self, frame: float) -> np.ndarray:
        """(M, 3) all primitive end points: a compact summary of the body pose (for tests)."""
        return np.concatenate([np.stack([p.a, p.b]) for p in self.primitives(frame)])


def _sagittal(theta: float, lateral: float = 0.0) -> np.ndarray:
    """Unit limb direction in the body frame, swung forward by theta from straight down."""
    v = np.array([np.sin(theta), lateral, -np.cos(theta)])
    return v / np.linalg.norm(v)


def body_primitives(xy: np.ndarray, yaw: float, phase: float, gait: float, height: float,
                    sway: float = 0.0) -> list[Primitive]:
    """A ~``height`` tall capsule person standing at floor point xy, facing yaw.

    Args: phase (rad) of the walk cycle, gait in [0, 1] swing amplitude, sway (m) lateral offset.
    """
    k = height / 1.75
    parts: list[tuple[str, np.ndarray, np.ndarray, float, str]] = []  # body frame, before lifting
    hip_z = 0.93 * k
    thigh, shin, foot = 0.44 * k, 0.44 * k, 0.15 * k
    feet_lo = []
    for side, sgn in (("l", 1.0), ("r", -1.0)):
        ph = phase if side == "l" else phase + np.pi
        th = gait * HIP_SWING_RAD * np.sin(ph)
        knee_flex = gait * KNEE_FLEX_RAD * max(0.0, np.cos(ph)) + 0.05
        hip = np.array([0.0, sgn * 0.09 * k, hip_z])
        knee = hip + thigh * _sagittal(th)
        ankle = knee + shin * _sagittal(th - knee_flex)
        toe = ankle + np.array([foot, 0.0, -0.02 * k])
        parts += [("capsule", hip, knee, 0.072 * k, "trousers"),
                  ("capsule", knee, ankle, 0.056 * k, "trousers"),
                  ("capsule", ankle, toe, 0.042 * k, "shoes")]
        feet_lo += [ankle[2] - 0.042 * k, toe[2] - 0.042 * k]
        sh = np.array([0.0, sgn * 0.20 * k, 1.42 * k])
        ps = -gait * ARM_SWING_RAD * np.sin(ph)
        elbow = sh + 0.29 * k * _sagittal(ps, sgn * 0.12)
        wrist = elbow + 0.27 * k * _sagittal(ps + 0.25 + 0.2 * gait, sgn * 0.05)
        parts += [("capsule", sh, elbow, 0.05 * k, "shirt"),
                  ("capsule", elbow, wrist, 0.042 * k, "shirt")]
    for sgn in (1.0, -1.0):  # torso: two side-by-side capsules make a wide, shallow chest
        parts.append(("capsule", np.array([0.0, sgn * 0.07 * k, 1.0 * k]),
                      np.array([0.0, sgn * 0.07 * k, 1.36 * k]), 0.12 * k, "shirt"))
    parts.append(("capsule", np.array([0.0, 0.09 * k, 0.95 * k]),
                  np.array([0.0, -0.09 * k, 0.95 * k]), 0.115 * k, "trousers"))
    parts.append(("capsule", np.array([0.0, 0.0, 1.40 * k]), np.array([0.0, 0.0, 1.52 * k]),
                  0.05 * k, "skin"))
    parts.append(("sphere", np.array([0.01, 0.0, 1.63 * k]), np.array([0.01, 0.0, 1.63 * k]),
                  0.105 * k, "skin"))
    # lift so the lower foot rests on the floor (the walk bobs the body a little)
    lift = -min(feet_lo)
    c, s_ = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    off = np.array([xy[0], xy[1], lift]) + R @ np.array([0.0, sway, 0.0])
    fwd = R[:, 0]
    return [Primitive(kind, (R @ a + off).astype(np.float32), (R @ b + off).astype(np.float32),
                      float(r), tex, fwd.astype(np.float32)) for kind, a, b, r, tex in parts]


def build_schedule(ops: list[tuple], path: np.ndarray, fps: float, frames: int,
                   time_scale: float, fill_s: float, min_pause_frames: int) -> list[Segment]:
    """Turn a plan into frame segments covering [0, frames).

    ``ops`` entries: ("gone", seconds) before entering, ("walk", waypoint_index, speed_mps),
    ("pause", seconds or None) and ("hidden", seconds or None) standing still (None = ``fill_s``).
    Every duration is multiplied by ``time_scale`` (< 1 compresses a plan into a short sequence);
    pauses last at least ``min_pause_frames``. After the last op the person is "gone".
    """
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    segs: list[Segment] = []
    t, s, f = 0.0, 0.0, 0
    for op in ops:
        kind = op[0]
        if kind == "walk":
            s_to = float(cum[op[1]])
            dur = time_scale * abs(s_to - s) / op[2]
        elif kind in ("pause", "hidden", "gone"):
            dur = fill_s if op[1] is None else time_scale * op[1]
            s_to = s
        else:
            raise ValueError(f"schedule: unknown op {kind!r}")
        t_end = t + dur
        f_end = int(round(t_end * fps))
        if kind in ("pause", "hidden"):
            f_end = max(f_end, f + min_pause_frames)
        f_end = min(f_end, frames)
        if f_end > f:
            segs.append(Segment(kind, f, f_end, s, s_to))
        t, s, f = max(t_end, f_end / fps), s_to, max(f, f_end)
        if f >= frames:
            break
    if f < frames:
        segs.append(Segment("gone", f, frames, s, s))
    # segments tile [0, frames) exactly (consecutive, no gaps)
    assert segs[0].frame_start == 0 and segs[-1].frame_end == frames
    return segs
