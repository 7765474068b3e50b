"""Keyframe selection (``decide_keyframe``: tracking state, motion, map overlap, interval) and
the keyframe store.

Keyframes are stored at the MAPPING resolution (memory bounded); the uncertainty features are
kept only while a keyframe is in the mapping window (they are needed to train the uncertainty
model and to re-predict beta), older keyframes keep the beta last predicted for them. With
``keyframes.storage = "compact"`` the images are kept at reduced precision (rgb uint8, depth,
p and beta float16) and read back as float32.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import Enum
from typing import Literal, NamedTuple

import torch
from torch import Tensor

from mope.slam.config import KeyframeConfig

KeyframeStorage = Literal["float32", "compact"]
_COMPACT = {"rgb": torch.uint8, "depth": torch.float16, "p": torch.float16,
            "beta": torch.float16}
"""Stored dtype of each image field under ``storage = "compact"``."""


class _Image:
    """A keyframe image field: kept in the keyframe's storage dtype, read as float32.

    A dataclass field whose default is this descriptor goes through ``__set__`` in
    ``__init__``; raising AttributeError on class access leaves the field without a default."""

    def __set_name__(self, owner, name: str) -> None:
        self.name, self.slot = name, "_" + name

    def __get__(self, obj, owner=None) -> Tensor:
        if obj is None:
            raise AttributeError(self.name)
        t = obj.__dict__[self.slot]
        if t.dtype == torch.uint8:
            return t.to(torch.float32) / 255
        return t.to(torch.float32) if t.dtype == torch.float16 else t

    def __set__(self, obj, value: Tensor) -> None:
        if obj.__dict__.get("storage", "float32") == "compact":
            to = _COMPACT[self.name]
            if to == torch.uint8:  # rgb in [0, 1]: 1/510 at most, below the 8-bit input's step
                value = (value.clamp(0, 1) * 255).round()
            value = value.to(to)
        obj.__dict__[self.slot] = value


@dataclass
class Keyframe:
    """One keyframe at mapping resolution (h, w)."""

    index: int
    """Frame index in the sequence."""
    pose_c2w: Tensor
    """(4,4) float64 tracked pose."""
    rgb: Tensor = _Image()
    """(h,w,3) image in [0, 1], read as float32."""
    depth: Tensor = _Image()
    """(h,w) depth prior D_t (0 = invalid), read as float32."""
    p: Tensor = _Image()
    """(h,w) dynamic posterior p_t, read as float32."""
    beta: Tensor = _Image()
    """(h,w) uncertainty beta_t (re-predicted while the keyframe is in the window)."""
    feats: Tensor | None
    """(C,hc,wc) uncertainty features (dropped when the keyframe leaves the window)."""
    m_sem: Tensor | None
    """(h,w) bool semantic person mask M_sem, or None."""
    storage: KeyframeStorage = "float32"
    """How the images are kept: float32 as given, or compact (``_COMPACT``)."""

    def __post_init__(self) -> None:
        self.store(self.storage)

    def store(self, storage: KeyframeStorage) -> None:
        """Keep the images as ``storage`` from now on (beta set later follows it too)."""
        images = {name: getattr(self, name) for name in _COMPACT}
        self.storage = storage
        for name, t in images.items():
            setattr(self, name, t)

    def stored(self, name: str) -> Tensor:
        """The image field ``name`` as kept (uint8 / float16 under compact), not decoded."""
        return self.__dict__["_" + name]

    def nbytes(self) -> int:
        """Bytes of the stored images and the person mask (the pose and features aside)."""
        ts = [self.stored(name) for name in _COMPACT] + [self.m_sem]
        return sum(t.numel() * t.element_size() for t in ts if t is not None)


def rotation_angle_deg(R: Tensor) -> float:
    """Angle of a (3,3) rotation in degrees."""
    c = float(((torch.trace(R) - 1) / 2).clamp(-1, 1))
    return math.degrees(math.acos(c))


class KeyframeReason(Enum):
    """Why a frame is or is not a keyframe; the value starts ``KeyframeDecision.text``."""

    FIRST = "first frame"
    TRANSLATION = "translation"
    ROTATION = "rotation"
    OVERLAP = "overlap"
    INTERVAL = "interval"
    NONE = ""
    LOST = "lost"
    SUSPECT = "suspect pose (high residual)"


class KeyframeDecision(NamedTuple):
    is_keyframe: bool
    reason: KeyframeReason
    detail: str
    """The measured quantity behind the reason ("6.0 cm", "5.2 deg", "0.80", "8"), or ""."""
    deferred_in_a_row: int
    """The suspect frames deferred in a row, this one included (the caller keeps it)."""

    @property
    def text(self) -> str:
        """The reason as one line, e.g. "translation 6.0 cm" ("" for NONE)."""
        return f"{self.reason.value} {self.detail}" if self.detail else self.reason.value


def decide_keyframe(last_kf_index: int | None, last_kf_pose: Tensor | None, index: int,
                    pose_c2w: Tensor, overlap: float, lost: bool, high_residual: bool,
                    deferred_in_a_row: int, cfg: KeyframeConfig) -> KeyframeDecision:
    """Is frame ``index`` (tracked pose (4,4), map ``overlap`` in [0, 1]) a keyframe, after the
    last keyframe (its index and (4,4) pose; None before the first)?

    In order: a lost frame never is (the deferral count stays). A suspect frame
    (``high_residual`` after the retry) is deferred when ``cfg.defer_suspect``, at most
    ``cfg.max_interval`` in a row. Otherwise the count resets and it is one when it is the
    first, the camera moved > ``translation`` or rotated > ``rotation_deg`` since the last
    keyframe, the map covers less than ``min_overlap`` of the frame (render alpha > 0.5), or
    ``max_interval`` frames passed."""
    if lost:
        return KeyframeDecision(False, KeyframeReason.LOST, "", deferred_in_a_row)
    if high_residual and cfg.defer_suspect and deferred_in_a_row < cfg.max_interval:
        return KeyframeDecision(False, KeyframeReason.SUSPECT, "", deferred_in_a_row + 1)
    if last_kf_pose is None:
        return KeyframeDecision(True, KeyframeReason.FIRST, "", 0)
    rel = torch.linalg.inv(last_kf_pose) @ pose_c2w.to(last_kf_pose)
    dt = float(rel[:3, 3].norm())
    dr = rotation_angle_deg(rel[:3, :3])
    if dt > cfg.translation:
        return KeyframeDecision(True, KeyframeReason.TRANSLATION, f"{dt * 100:.1f} cm", 0)
    if dr > cfg.rotation_deg:
        return KeyframeDecision(True, KeyframeReason.ROTATION, f"{dr:.1f} deg", 0)
    if overlap < cfg.min_overlap:
        return KeyframeDecision(True, KeyframeReason.OVERLAP, f"{overlap:.2f}", 0)
    if index - last_kf_index >= cfg.max_interval:
        return KeyframeDecision(True, KeyframeReason.INTERVAL, f"{index - last_kf_index}", 0)
    return KeyframeDecision(False, KeyframeReason.NONE, "", 0)


class KeyframeManager:
    """Stores the keyframes; ``window()`` is the local mapping window."""

    def __init__(self, cfg: KeyframeConfig) -> None:
        self.cfg = cfg
        self.keyframes: list[Keyframe] = []

    def __len__(self) -> int:
        return len(self.keyframes)

    @property
    def last(self) -> Keyframe | None:
        return self.keyframes[-1] if self.keyframes else None

    def add(self, kf: Keyframe) -> None:
        kf.store(self.cfg.storage)
        self.keyframes.append(kf)
        # features only for the window (the rest keep their last beta)
        for old in self.keyframes[:-self.cfg.window]:
            old.feats = None

    def recent(self, n: int) -> list[Keyframe]:
        """The last n keyframes (fewer at the start), oldest first."""
        return self.keyframes[-n:] if n > 0 else []

    def window(self) -> list[Keyframe]:
        """The last W keyframes."""
        return self.recent(self.cfg.window)

    def evidence_set(self) -> list[Keyframe]:
        """The bounded set of keyframes used as cleanup evidence (the last ``evidence_keyframes``)."""
        return self.recent(self.cfg.evidence_keyframes)

    @property
    def final(self) -> int:
        """How many keyframes (the oldest) no longer change while frames are processed: those
        before the window have no features (beta is not re-predicted) and no pose refinement
        (``pose_refine`` works on the window). A checkpoint writes them once."""
        return max(0, len(self.keyframes) - self.cfg.window)

    def state_dict(self, start: int = 0, stop: int | None = None) -> dict:
        """The keyframes ``start:stop`` as CPU tensors (a checkpoint keeps the final ones,
        before ``final``, in files of their own)."""
        return {"start": int(start),
                "keyframes": [keyframe_state(k) for k in self.keyframes[start:stop]]}

    def load_state_dict(self, d: dict, before: list[dict] = (), device="cpu") -> None:
        """Restore from ``state_dict(start)``; ``before``: the ``start`` keyframes it left out
        (as ``keyframe_state`` dicts)."""
        if len(before) != d["start"]:
            raise ValueError(f"keyframe store: {len(before)} keyframes given before position "
                             f"{d['start']}")
        self.keyframes = [keyframe_from_state(k, device) for k in [*before, *d["keyframes"]]]


def keyframe_state(kf: Keyframe) -> dict:
    """A keyframe as a dict of CPU tensors (None kept), for torch.save; the images as stored
    (``Keyframe(**state)`` keeps them so under the same ``storage``)."""
    out = {}
    for f in fields(Keyframe):
        v = kf.stored(f.name) if f.name in _COMPACT else getattr(kf, f.name)
        if isinstance(v, Tensor):
            v = v.detach().cpu()
            if v.untyped_storage().nbytes() != v.nbytes:  # a view: torch.save writes its storage
                v = v.clone()
        out[f.name] = v
    return out


def keyframe_from_state(d: dict, device="cpu") -> Keyframe:
    return Keyframe(**{f.name: (d[f.name].to(device) if isinstance(d[f.name], Tensor)
                                else d[f.name]) for f in fields(Keyframe)})
