"""Every constant of the uncertainty model and the semantic prior.

Defaults follow WildGS-SLAM's published code (``src/utils/dyn_uncertainty/*`` and its configs:
``ssim_window_size: 7``, ``ssim_median_filter_size: 5``, ``opacity_th_for_uncer_loss: 0.9``,
``uncer_depth_mult: 0.2``, ``train_frac_fix: 0.3``, ``reg_mult: 0.5``, ``reg_stride: 2``, top-k 128
and similarity threshold 0.75 in its DINO regulariser, Adam lr 4e-4 / weight decay 1e-5), except
where a field's doc says otherwise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

EXTRACTORS = ("efficientnet", "dinov2", "handcrafted")
SEMANTIC_KINDS = ("none", "mediapipe", "folder")
PERSON_CHECKS = ("off", "frame", "components")


def check_person_check(value: str) -> None:
    """ValueError naming the field unless ``value`` is one of PERSON_CHECKS."""
    from mope.errors import ConfigError

    if value not in PERSON_CHECKS:
        raise ConfigError(f"config: semantic.person_check must be one of {PERSON_CHECKS}, "
                          f"got {value!r}")


def check_count(name: str, value, minimum: int = 1) -> None:
    """ValueError naming ``SemanticConfig.<name>`` unless ``value`` is an integer >= minimum."""
    from mope.errors import ConfigError

    if not (isinstance(value, int) and value >= minimum):
        raise ConfigError(f"config: semantic.{name} must be an integer >= {minimum}, got {value!r}")


@dataclass
class UncertaintyConfig:
    # --- features -------------------------------------------------------------------------------
    extractor: str = "efficientnet"
    """Frozen features: "efficientnet" (Lite0, ImageNet), "dinov2" (ViT-S/14) or "handcrafted"."""
    dinov2_checkpoint: str | None = None
    """Local dinov2_vits14_pretrain.pth (or its reg4 variant) for "dinov2"; never downloaded."""
    feature_dim: int = 384
    """C: channels of every extractor's output (the MLP's input), DINOv2 ViT-S's width."""
    projection_seed: int = 0
    """Seed of the fixed orthonormal projection of CNN / hand-crafted channels to feature_dim."""
    efficientnet_blocks: tuple[int, ...] = (4, 10)
    """EfficientNet-Lite0 blocks concatenated (4: 40 ch at stride 8; 10: 112 ch, upsampled)."""
    handcrafted_stride: int = 8
    """Cell size in pixels of the hand-crafted features (same as EfficientNet's)."""
    handcrafted_scales: tuple[int, ...] = (5, 11, 21)
    """Box-window sizes (px) of the hand-crafted local means / standard deviations."""

    # --- MLP (WildGS-SLAM: 384 -> 64 -> 64 -> 1, ReLU, softplus) --------------------------------
    hidden: int = 64
    """Width of the two hidden layers."""
    layer_norm: bool = True
    """LayerNorm after each hidden linear layer, as WildGS-SLAM's MLPNetwork has."""
    dropout: float = 0.2
    """Dropout after each hidden layer, in training only (prediction runs without it)."""
    seed: int = 0
    """Seed of the MLP's initialisation (He-uniform as in WildGS-SLAM)."""

    # --- optimiser ------------------------------------------------------------------------------
    lr: float = 4e-4
    """Adam learning rate."""
    weight_decay: float = 1e-5
    """Adam weight decay."""
    train_iters: int = 10
    """Adam iterations per keyframe that the mapper (or the benchmark) runs on the loss."""

    # --- loss -----------------------------------------------------------------------------------
    beta_min: float = 0.1
    """beta_min: beta is clipped at >= beta_min (loss and prediction)."""
    beta_eps: float = 1e-3
    """Added to the clipped beta inside the loss (WildGS-SLAM's ``+ 1e-3``)."""
    ssim_window: int = 7
    """Window (px) of the Gaussian SSIM statistics of L'_SSIM."""
    ssim_sigma: float = 1.5
    """Standard deviation (px) of that Gaussian window."""
    ssim_clip_cs: float = 0.98
    """SSIM contrast and structure terms are clipped at this value (NeRF-on-the-Go)."""
    ssim_train_frac: float = 0.3
    """x in the weight 100 + 900 bias(x, 0.8) of L'_SSIM = weight (1 - l)(1 - c)(1 - s)."""
    residual_clip: float = 5.0
    """Clip of L'_SSIM and of the depth residual |D_render - D| (m)."""
    median_filter: int = 5
    """Median filter (cells) on the cell-resolution L'_SSIM."""
    alpha_threshold: float = 0.9
    """Only cells whose rendered opacity exceeds this enter the data terms."""
    lambda_depth: float = 0.2
    """lambda_1: weight of L_depth / beta^2."""
    depth_max_factor: float = 10.0
    """Depth pixels beyond min(depth_max_factor * median depth, depth_max) are ignored."""
    depth_max: float = 50.0
    """Absolute far limit (m) of the depth term."""
    lambda_reg: float = 0.5
    """Weight of the feature-similarity variance regulariser (WildGS-SLAM's ``reg_mult``)."""
    sim_threshold: float = 0.75
    """Cosine similarity above which two feature cells count as similar in the regulariser."""
    sim_topk: int = 128
    """Each cell's similar set is taken among its ``sim_topk`` most similar cells."""
    reg_stride: int = 2
    """The regulariser uses every ``reg_stride``-th cell in each direction (cost ~ cells^2)."""

    def __post_init__(self) -> None:
        from mope.errors import FLAG, TEXT, ConfigError, check_fields, choice, count, counts, num

        for name in ("efficientnet_blocks", "handcrafted_scales"):
            if isinstance(getattr(self, name), list):
                setattr(self, name, tuple(getattr(self, name)))
        check_fields(self, "uncertainty", {
            "extractor": choice(*EXTRACTORS), "dinov2_checkpoint": TEXT,
            "feature_dim": count(1, 4096), "projection_seed": count(0),
            "efficientnet_blocks": counts(0, 15), "handcrafted_stride": count(1, 64),
            "handcrafted_scales": counts(1, 1001), "hidden": count(1, 4096), "layer_norm": FLAG,
            "dropout": num(0, 1, hi_open=True), "seed": count(0), "lr": num(0, lo_open=True),
            "weight_decay": num(0), "train_iters": count(1, 10000),
            "beta_min": num(0, lo_open=True), "beta_eps": num(0), "ssim_window": count(1, 99),
            "ssim_sigma": num(0, lo_open=True), "ssim_clip_cs": num(0, 1, lo_open=True),
            "ssim_train_frac": num(0, 1), "residual_clip": num(0, lo_open=True),
            "median_filter": count(1, 99), "alpha_threshold": num(0, 1, hi_open=True),
            "lambda_depth": num(0), "depth_max_factor": num(0, lo_open=True),
            "depth_max": num(0, lo_open=True), "lambda_reg": num(0), "sim_threshold": num(-1, 1),
            "sim_topk": count(1, 100000), "reg_stride": count(1, 64)})
        if self.ssim_window % 2 == 0 or self.median_filter % 2 == 0:
            raise ConfigError("config: uncertainty.ssim_window and uncertainty.median_filter "
                              f"must be odd, got {self.ssim_window} and {self.median_filter}")

    @property
    def ssim_weight(self) -> float:
        """100 + 900 * bias(ssim_train_frac, 0.8), bias(x, s) = x / (1 + (1 - x)(1/s - 2))."""
        x, s = self.ssim_train_frac, 0.8
        return 100.0 + 900.0 * x / (1.0 + (1.0 - x) * (1.0 / s - 2.0))

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "UncertaintyConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"UncertaintyConfig: unknown fields {sorted(unknown)}")
        return cls(**d)


@dataclass
class SemanticConfig:
    kind: str = "none"
    """Person prior: "none", "mediapipe" (selfie segmentation, CPU) or "folder" (your own masks)."""
    folder: str | None = None
    """Per-frame person masks for kind "folder" (PNG/JPG/NPY, matched by file stem or order)."""
    folder_invert: bool = False
    """The folder holds *static* masks (1 = static, e.g. DynaSLAM's): use 1 - mask."""
    mediapipe_model: int = 0
    """MediaPipe selfie model: 0 general (256x256, better at a distance), 1 landscape (144x256)."""
    person_check: str = "frame"
    """Pose check of the selfie mask: "frame" (q = 0 with no one in view), "components", "off"."""
    person_check_every: int = 5
    """After the pose check finds someone, check again this many prior runs later."""
    person_search_every: int = 2
    """After the pose check finds no one, check again this many prior runs later (q = 0)."""
    every: int = 1
    """Run the person prior on every this-th frame only (1: every frame)."""
    prefetch_frames: int = 8
    """Upcoming frames whose person prior and network depth are computed during mapping (0: none)."""
    prior_nice: int = 10
    """Niceness added to the prefetch worker's threads (prior, depth network; Linux; 0: none)."""
    sem_threshold: float = 0.35
    """person_check "components": the regions q > this that must hold a pose landmark."""
    mask_threshold: float = 0.5
    """M_sem = q > mask_threshold (the insertion mask)."""

    def __post_init__(self) -> None:
        from mope.errors import FLAG, TEXT, check_fields, choice, count, num

        every = count(1, 10000)
        check_fields(self, "semantic", {
            "kind": choice(*SEMANTIC_KINDS), "folder": TEXT, "folder_invert": FLAG,
            "mediapipe_model": choice(0, 1), "person_check": choice(*PERSON_CHECKS),
            "person_check_every": every, "person_search_every": every, "every": every,
            "prefetch_frames": count(0), "prior_nice": count(0, 19),
            "sem_threshold": num(0, 1, hi_open=True),
            "mask_threshold": num(0, 1)})
