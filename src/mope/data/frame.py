"""The one frame type every loader yields, and the camera intrinsics that go with it."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


class DataError(ValueError):
    """Bad input data: the message names the file or field and the problem."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an undistorted image of ``width`` x ``height`` pixels.

    Pixel centres are at integer + 0.5 in the continuous image coordinates used for projection
    (the gsplat / OpenCV convention: u = fx * x / z + cx with the first pixel covering [0, 1)).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "width", "height"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise DataError(f"intrinsics: {name} must be positive and finite, got {v!r}")
        for name in ("cx", "cy"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise DataError(f"intrinsics: {name} must be finite, got {v!r}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, sx: float, sy: float) -> "Intrinsics":
        """Intrinsics of the image resized by (sx, sy)."""
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy,
                          int(round(self.width * sx)), int(round(self.height * sy)))

    def cropped(self, left: int, top: int, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the sub-image starting at pixel (left, top)."""
        return replace(self, cx=self.cx - left, cy=self.cy - top, width=width, height=height)


@dataclass
class Frame:
    """One time step of a sequence.

    Attributes:
        index: position in the (strided) sequence, 0-based.
        timestamp: seconds.
        rgb: (H, W, 3) float32 in [0, 1].
        depth: (H, W) float32 metres, 0 where invalid; None when the sequence has no depth prior.
        pose_c2w: (4, 4) float64 ground-truth camera-to-world pose, or None.
        dynamic_mask: (H, W) bool, True on dynamic pixels (ground truth or given), or None.
        extras: optional per-frame arrays a loader knows about (e.g. the synthetic benchmark's
            ``background_rgb`` / ``background_depth``), keyed by name.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray | None = None
    pose_c2w: np.ndarray | None = None
    dynamic_mask: np.ndarray | None = None
    extras: dict | None = None

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])
