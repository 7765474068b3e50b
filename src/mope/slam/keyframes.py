"""Keyframe selection (motion, map overlap, interval) and the keyframe store.

Keyframes are stored at the MAPPING resolution (memory bounded); the uncertainty features are
kept only while a keyframe is in the mapping window (they are needed to train the uncertainty
model and to re-predict beta), older keyframes keep the beta last predicted for them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from mope.slam.config import KeyframeConfig


@dataclass
class Keyframe:
    """One keyframe at mapping resolution (h, w)."""

    index: int
    """Frame index in the sequence."""
    pose_c2w: Tensor
    """(4,4) float64 tracked pose."""
    rgb: Tensor
    """(h,w,3) float32 image."""
    depth: Tensor
    """(h,w) float32 depth prior D_t (0 = invalid)."""
    p: Tensor
    """(h,w) dynamic posterior p_t."""
    beta: Tensor
    """(h,w) uncertainty beta_t (re-predicted while the keyframe is in the window)."""
    feats: Tensor | None
    """(C,hc,wc) uncertainty features (dropped when the keyframe leaves the window)."""
    m_sem: Tensor | None
    """(h,w) bool semantic person mask M_sem, or None."""


def rotation_angle_deg(R: Tensor) -> float:
    """Angle of a (3,3) rotation in degrees."""
    c = float(((torch.trace(R) - 1) / 2).clamp(-1, 1))
    return math.degrees(math.acos(c))


class KeyframeManager:
    """Decides keyframes and stores them; ``window()`` is the local mapping window."""

    def __init__(self, cfg: KeyframeConfig) -> None:
        self.cfg = cfg
        self.keyframes: list[Keyframe] = []

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def last(self) -> Keyframe | None:
        return self.keyframes[-1] if self.keyframes else None

    def is_keyframe(self, index: int, pose_c2w: Tensor, overlap: float) -> tuple[bool, str]:
        """New keyframe when the camera moved > t_kf or rotated > r_kf since the last keyframe,
        the map covers less than ``min_overlap`` of the frame (render alpha > 0.5), or
        ``max_interval`` frames passed. Returns (decision, reason)."""
        cfg = self.cfg
        last = self.last
        if last is None:
            return True, "first frame"
        rel = torch.linalg.inv(last.pose_c2w) @ pose_c2w.to(last.pose_c2w)
        dt = float(rel[:3, 3].norm())
        dr = rotation_angle_deg(rel[:3, :3])
        if dt > cfg.translation:
            return True, f"translation {dt * 100:.1f} cm"
        if dr > cfg.rotation_deg:
            return True, f"rotation {dr:.1f} deg"
        if overlap < cfg.min_overlap:
            return True, f"overlap {overlap:.2f}"
        if index - last.index >= cfg.max_interval:
            return True, f"interval {index - last.index}"
        return False, ""

    def add(self, kf: Keyframe) -> None:
        self.keyframes.append(kf)
        # features only for the window (the rest keep their last beta)
        for old in self.keyframes[:-self.cfg.window]:
            old.feats = None

    def window(self) -> list[Keyframe]:
        """The last W keyframes."""
        return self.keyframes[-self.cfg.window:]

    def evidence_set(self) -> list[Keyframe]:
        """The bounded set of keyframes used as cleanup evidence (the last ``evidence_keyframes``)."""
        return self.keyframes[-self.cfg.evidence_keyframes:]
