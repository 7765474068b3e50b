"""Settings of the monocular depth path (``SlamConfig.mono``): the network's input and the
per-frame alignment of its output to the map. The model file and its kind are top-level fields
of ``SlamConfig`` (``depth_model``, ``depth_model_kind``, ``depth_model_sha256``,
``depth_prior_kind``, ``depth_scale``)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class MonoDepthConfig:
    """Network input normalisation and the alignment of relative depth to the map."""

    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    """Per-channel mean subtracted from the RGB input in [0, 1] (ImageNet, as Depth Anything)."""
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)
    """Per-channel std the RGB input is divided by after the mean (ImageNet)."""
    input_size: int = 518
    """Dynamic-size models: the shorter image side fed to the network (px; 518: DA-V2)."""
    multiple_of: int = 14
    """Dynamic input sizes are rounded to a multiple of this (the ViT patch size, 14)."""
    threads: int = 0
    """onnxruntime intra-op threads (0: onnxruntime's default, one per core)."""
    align_alpha: float = 0.95
    """Alignment uses pixels where the map rendered at the predicted pose is this opaque ..."""
    align_static: float = 0.5
    """... and where the previous frame's committed dynamic posterior is below this."""
    robust_scale: float = 0.05
    """k of the Cauchy weight 1 / (1 + (e/k)^2) on the relative inverse-depth residual e."""
    iterations: int = 8
    """IRLS iterations of the alignment."""
    trim_fraction: float = 0.6
    """Without a previous (s, t): the IRLS starts from a trimmed fit keeping this pixel fraction."""
    prior_weight: float = 0.1
    """Stiffness of the pull of (s, t) toward the previous frame's, relative to the data."""
    align_max_pixels: int = 5000
    """The alignment uses at most about this many pixels (a regular grid subsample)."""
    min_pixels: int = 50
    """Fewer usable pixels than this: the previous frame's (s, t) is kept."""
    disagree_rel: float = 0.15
    """Aligned depth off the opaque static render by more than this fraction: invalid (0: off)."""
    max_depth: float = 10.0
    """Aligned depth beyond this (m), or a non-positive inverse depth, is invalid (0)."""
    tracking_depth_weight: float | None = 0.0
    """Monocular runs: the tracker's depth-term weight lambda_D (None: tracking.depth_weight)."""
    tracking_keyframe_weight: float | None = 0.0
    """Monocular runs: the tracker's keyframe-term weight (None: tracking.keyframe_weight)."""
    tracking_max_jump_ratio: float | None = 2.5
    """Monocular runs: the tracker's retry ratio (None: tracking.max_jump_ratio)."""
    metric_refine_scale: bool = False
    """Metric models: fit a per-frame scale (no shift) to the map; off: the output as is."""
    insert_behind_rel: float | None = 0.15
    """Monocular runs: insert where the map lies over this fraction of D_t behind (None: mapping's)."""
    color_depth_mix: float | None = 0.8
    """Monocular runs: the mapping loss's alpha, the colour's share (None: mapping.color_depth_mix)."""
    window_align: bool | None = False
    """Monocular runs: the joint window alignment of keyframe poses (None: mapping.window_align)."""

    def __post_init__(self) -> None:
        from mope.errors import FLAG, Rule, check_fields, count, num

        if isinstance(self.mean, list):
            self.mean = tuple(self.mean)
        if isinstance(self.std, list):
            self.std = tuple(self.std)

        def three(positive: bool) -> Rule:
            return Rule(lambda v: isinstance(v, tuple) and len(v) == 3 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                and (x > 0 or not positive) for x in v),
                "three positive finite numbers" if positive else "three finite numbers")

        check_fields(self, "mono", {
            "mean": three(False), "std": three(True), "input_size": count(1, 8192),
            "multiple_of": count(1, 1024), "threads": count(0, 1024),
            "align_alpha": num(0, 1), "align_static": num(0, 1),
            "robust_scale": num(0, lo_open=True), "iterations": count(1, 1000),
            "trim_fraction": num(0, 1, lo_open=True), "prior_weight": num(0),
            "align_max_pixels": count(100, 10_000_000), "min_pixels": count(3, 10_000_000),
            "disagree_rel": num(0), "max_depth": num(0, lo_open=True),
            "tracking_depth_weight": num(0, none=True), "metric_refine_scale": FLAG,
            "tracking_keyframe_weight": num(0, none=True),
            "tracking_max_jump_ratio": num(0, none=True),
            "insert_behind_rel": num(0, none=True), "color_depth_mix": num(0, 1, none=True),
            "window_align": Rule(lambda v: isinstance(v, bool), "true or false", none=True)})
