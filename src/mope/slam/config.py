"""Every tunable number of the SLAM system, as one nested dataclass (tyro-friendly).

Presets (``PRESETS``, ``preset_config(name)``) are complete configs, one per method the paper
compares; ``mope run --preset NAME`` starts from one and flags or a config file override fields
on top:

* ``mope`` (the defaults) — the paper's full system: temporal fusion, semantic prior, insertion
  gating and opacity decay;
* ``memoryless`` — the WildGS-SLAM-like baseline: the same tracker, mapper and uncertainty model
  with p_t = m_t (``permanence.memoryless``) and none of MoPe's components (no semantic prior,
  no insertion gate, no opacity decay); the uncertainty weights w_t still act;
* the rows of the paper's ablation table (``ABLATION_ROWS``): ``temporal_fusion``,
  ``tf_semantic``, ``tf_gating``, ``tf_decay`` (temporal fusion plus one component; the row
  "full" is ``mope``) and ``no_memory`` (the full system with p_t = m_t: the memory alone off).

A config carries the name of its preset (``SlamConfig.preset``; build configs with
``preset_config``: ``SlamConfig(preset=NAME)`` alone only names one); a run's ``config.json``
(``config_record``) holds that name, the fields that differ from it and the whole config, and
reading it back (``load_config``) refuses a file whose preset no longer gives those values.
No setting is derived from another inside the config; the two rules that pick between two
fields are ``tracking_settings`` and ``mapping_settings`` (monocular depth:
``mono.tracking_depth_weight``, ``mono.insert_behind_rel``, ``mono.color_depth_mix``).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Literal

from mope.errors import FLAG, TEXT, ConfigError, Rule, check_fields, choice, count, counts, num
from mope.depth.config import MonoDepthConfig
from mope.permanence.config import PermanenceConfig
from mope.uncertainty.config import SemanticConfig, UncertaintyConfig


def _default_semantic() -> SemanticConfig:
    # the full system uses the real person segmenter (mediapipe wheel, CPU)
    return SemanticConfig(kind="mediapipe")


#: upper bound of every iteration count (per keyframe or per level): beyond it a run would take
#: hours per frame, which is a typo rather than a setting
MAX_ITERATIONS = 10000


@dataclass
class AblationConfig:
    """The ablation table's component switches (temporal fusion: ``permanence.memoryless``)."""

    semantic_prior: bool = True
    """Semantic prior d_t^sem / M_t^sem from the person segmenter (``SlamConfig.semantic``)."""
    insertion_gating: bool = True
    """Insertion gate M_t^keep = 1[max(p_t, eta M_sem) < tau_ins] (fail-closed); off: insert all."""
    opacity_decay: bool = True
    """Gaussian-level post-cleanup alpha_i <- max(rho alpha_i, alpha_min) on candidates."""

    def __post_init__(self) -> None:
        check_fields(self, "ablation", {f: FLAG for f in (
            "semantic_prior", "insertion_gating", "opacity_decay")})


#: names of the presets (``PRESETS``), in the order ``mope config dump`` and the help list them
PresetName = Literal["mope", "memoryless", "temporal_fusion", "tf_semantic", "tf_gating",
                     "tf_decay", "no_memory"]
PRESET_NAMES: tuple[str, ...] = typing.get_args(PresetName)


@dataclass
class TrackingConfig:
    """Frame-to-model dense alignment (weighted Gauss-Newton / LM on SE(3), coarse to fine)."""

    resolution_scale: float | None = None
    """Finest tracking resolution, fraction of the input; None: the mapping resolution."""
    pyramid_levels: int = 3
    """Number of pyramid levels (each halves the resolution)."""
    min_level_width: int = 40
    """Coarser levels are used only while they are at least this many pixels wide."""
    iterations: tuple[int, ...] = (12, 8, 5)
    """Gauss-Newton iterations per pyramid level, coarsest first (fewer levels: the last ones)."""
    sigma_photo: float = 0.03
    """sigma_I: photometric noise scale (grayscale in [0, 1]); residuals are divided by it."""
    sigma_depth: float = 0.0025
    """sigma_D at 1 m (m): the depth noise is sigma_D(z) = sigma_depth z^2."""
    depth_residual: Literal["point_to_plane", "depth"] = "depth"
    """Geometric residual: "depth" D_r - z' along the ray, or "point_to_plane" n . (X' - P)."""
    depth_edge_rel: float = 0.05
    """No depth residual where the render depth changes by more than this fraction per pixel."""
    depth_weight: float = 1.0
    """lambda_D: weight of the depth term relative to the photometric term."""
    keyframe_weight: float = 1.0
    """Weight of the residuals against recent keyframes' own images and depth (0: map only)."""
    keyframe_levels: int = 1
    """The keyframe residuals enter this many of the finest pyramid levels."""
    keyframe_count: int = 3
    """How many of the most recent keyframes are references, each with its own residuals."""
    robust_kernel: Literal["cauchy", "huber"] = "cauchy"
    """IRLS weight of a normalised residual r: "cauchy" 1 / (1 + (r/k)^2), "huber" min(1, k/|r|)."""
    robust_scale: float = 2.0
    """k: scale of the robust kernel on the normalised residual (in units of sigma)."""
    alpha_valid: float = 0.95
    """A render pixel is valid for the residuals where its alpha exceeds this."""
    lm_damping: float = 1e-3
    """Levenberg-Marquardt damping, relative to the Hessian diagonal."""
    exposure: bool = True
    """Affine exposure compensation a I_t + b, solved jointly (8-dof system)."""
    exposure_prior: float = 1e2
    """Prior stiffness pulling (a, b) toward (1, 0) (in units of the normalised Hessian)."""
    min_valid_fraction: float = 0.05
    """Divergence: fewer valid residual pixels than this fraction of the image -> lost."""
    max_translation_jump: float = 0.10
    """Divergence: tracked pose further than this (m) from the constant-velocity prediction."""
    max_rotation_jump_deg: float = 10.0
    """Divergence: tracked rotation further than this (deg) from the prediction."""
    max_residual_ratio: float = 4.0
    """Suspect frame: residual above this x the running median (realigned from the last pose)."""
    max_jump_ratio: float = 0.0
    """Retry from the last pose when this x further from the prediction than the median (0: off)."""
    residual_history: int = 20
    """How many past frames the running median residual uses (every tracked frame enters it)."""
    max_lost_frames: int = 5
    """Recovery: after this many lost frames in a row, any finite, well-supported pose is kept."""
    convergence_eps: float = 1e-5
    """Stop a level when the update norm falls below this."""
    depth_max: float = 10.0
    """Ignore input depth beyond this (m)."""

    def __post_init__(self) -> None:
        if isinstance(self.iterations, list):
            self.iterations = tuple(self.iterations)
        check_fields(self, "tracking", {
            "resolution_scale": num(0, 1, lo_open=True, none=True),
            "pyramid_levels": count(1, 8), "min_level_width": count(1, 10000),
            "iterations": Rule(lambda v: counts(0, MAX_ITERATIONS).accepts(v) and sum(v) > 0,
                               f"a non-empty list of integers in [0, {MAX_ITERATIONS}], not all 0"),
            "sigma_photo": num(0, lo_open=True), "sigma_depth": num(0, lo_open=True),
            "depth_edge_rel": num(0, lo_open=True), "depth_weight": num(0),
            "keyframe_weight": num(0), "keyframe_levels": count(1, 8),
            "keyframe_count": count(1, 8),
            "robust_kernel": choice("cauchy", "huber"), "robust_scale": num(0, lo_open=True),
            "depth_residual": choice("point_to_plane", "depth"),
            "alpha_valid": num(0, 1, hi_open=True), "lm_damping": num(0), "exposure": FLAG,
            "exposure_prior": num(0), "min_valid_fraction": num(0, 1),
            "max_translation_jump": num(0, lo_open=True),
            "max_rotation_jump_deg": num(0, 180, lo_open=True),
            "max_residual_ratio": num(1, lo_open=True), "max_jump_ratio": num(0),
            "residual_history": count(1, 10000), "max_lost_frames": count(0, 10000),
            "convergence_eps": num(0, lo_open=True), "depth_max": num(0, lo_open=True)})


@dataclass
class KeyframeConfig:
    """Keyframe selection and the local mapping window."""

    translation: float = 0.06
    """t_kf: new keyframe when the camera moved more than this (m) since the last keyframe."""
    rotation_deg: float = 5.0
    """r_kf: ... or rotated more than this (deg)."""
    min_overlap: float = 0.85
    """... or the map covers (render alpha > 0.5) less than this fraction of the frame."""
    max_interval: int = 8
    """... or at least every this many tracked frames (also the cap of deferred suspect frames)."""
    window: int = 5
    """W: mapping window = the last W keyframes."""
    evidence_keyframes: int = 30
    """Bounded set of keyframes kept for cleanup evidence (memory bounded)."""
    defer_suspect: bool = True
    """A suspect frame (tracking.max_residual_ratio) is no keyframe, up to max_interval in a row."""
    storage: Literal["float32", "compact"] = "float32"
    """Keyframe images in memory: float32, or compact (rgb uint8, depth, p, beta float16)."""

    def __post_init__(self) -> None:
        check_fields(self, "keyframes", {
            "translation": num(0, lo_open=True), "rotation_deg": num(0, 180, lo_open=True),
            "min_overlap": num(0, 1), "max_interval": count(1, 10000),
            "window": count(1, 1000), "evidence_keyframes": count(1, 10000),
            "defer_suspect": FLAG, "storage": choice("float32", "compact")})


@dataclass
class MappingConfig:
    """Insertion, window optimisation, densification/pruning, cleanup, final refinement."""

    resolution_scale: float = 0.5
    """Mapping resolution as a fraction of the input (0.5: 160x120 for a 320x240 input)."""
    insert_stride: int = 1
    """Insert a Gaussian every this many pixels (grid step at mapping resolution)."""
    insert_alpha: float = 0.5
    """Insert where the render alpha is below this (map empty) ..."""
    insert_behind_rel: float = 0.05
    """... or where the render lies behind the observed depth D by more than max(rel D, abs)."""
    insert_behind_abs: float = 0.05
    """Absolute part of the behind-surface tolerance (m)."""
    exposure_compensation: bool = True
    """Keyframes (and beta's training) in the map's brightness a I + b (the tracker's exposure)."""
    init_opacity: float = 0.9
    """Initial opacity of new Gaussians."""
    scale_factor: float = 0.5
    """Initial scale of a new Gaussian: scale_factor * depth / f_map * insert_stride (m)."""
    iterations: int = 15
    """Window optimisation iterations per keyframe (one random window keyframe each)."""
    first_iterations: int = 40
    """Iterations after the first keyframe (map initialisation)."""
    lr_means: float = 1e-3
    """Adam learning rate of the means (m)."""
    lr_log_scales: float = 5e-3
    """... of the log-scales."""
    lr_quats: float = 1e-3
    """... of the quaternions."""
    lr_opacity: float = 5e-2
    """... of the opacity logits."""
    lr_colors: float = 5e-3
    """... of the colours."""
    keep_optimizer_state: bool = True
    """Keep one Adam and its moments across keyframes and densification (off: a fresh one each)."""
    color_depth_mix: float = 0.5
    """alpha: loss = alpha * L_rgb + (1 - alpha) * L_depth (0.5; 0.8 for TUM)."""
    ssim_weight: float = 0.2
    """Weight of the SSIM term inside L_rgb: (1 - s) L1 + s (1 - SSIM)/2."""
    min_mapping_weight: float = 0.1
    """Pixels whose mapping weight 0.5 / beta~^2 is below this are left out."""
    max_mapping_weight: float = 5.0
    """Upper clamp of the mapping weight 0.5 / beta~^2 (beta clipped at 0.1 gives up to 50)."""
    uncertainty_steps: int = 1
    """Uncertainty-model training steps per mapping iteration (lambda_u L_unc, renders detached)."""
    frame_uncertainty_steps: int = 3
    """Uncertainty-model steps on every tracked frame (map rendered at its pose); 0: keyframes."""
    densify_every: int = 10
    """Densify/prune every this many mapping iterations."""
    densify_grad: float = 2e-4
    """Clone/split Gaussians whose mean-gradient norm (averaged) exceeds this."""
    densify_max_fraction: float = 0.02
    """Cap of the map fraction cloned/split per densification (largest gradients first)."""
    densify_total_fraction: float | None = 0.5
    """Densification adds at most this fraction of the Gaussians inserted so far (None: no cap)."""
    densify_max_scale: float = 0.05
    """Split instead of clone above this scale (m)."""
    prune_opacity: float = 0.02
    """Prune Gaussians with opacity below this (but not those the cleanup faded: see alpha_min)."""
    prune_max_scale: float = 0.5
    """Prune Gaussians larger than this (m)."""
    max_gaussians: int = 200_000
    """Hard cap on the map size (densification stops there)."""
    pose_refine: bool = False
    """Re-align the window keyframes but the oldest to the map after each window optimisation."""
    window_align: bool = True
    """Before mapping a keyframe, re-align the window's poses jointly on their pairwise residuals."""
    window_align_span: int = 2
    """The joint alignment compares keyframes at most this many window places apart."""
    window_align_iterations: int = 3
    """LM iterations of the joint alignment (at the finest pyramid level)."""
    window_align_stride: int = 2
    """A keyframe's pixels enter the joint alignment on a grid of this step (1: every pixel)."""
    pose_refine_max_step: float = 0.02
    """A refinement that moves a keyframe more than this (m) is not kept (a divergence)."""
    pose_refine_max_deg: float = 1.0
    """... or that rotates it more than this (deg)."""
    cleanup_every: int = 1
    """Online cleanup every this many keyframes."""
    final_iterations_per_keyframe: int = 5
    """Global refinement at the end: this many iterations per keyframe (poses fixed)."""
    final_max_iterations: int = 300
    """Cap of the global refinement iterations."""

    def __post_init__(self) -> None:
        lr = num(0, lo_open=True)
        fraction = num(0, 1)
        check_fields(self, "mapping", {
            "resolution_scale": num(0, 1, lo_open=True), "insert_stride": count(1, 64),
            "insert_alpha": num(0, 1, lo_open=True), "insert_behind_rel": num(0), "insert_behind_abs": num(0),
            "init_opacity": num(0, 1, lo_open=True, hi_open=True),
            "scale_factor": num(0, lo_open=True),
            "iterations": count(0, MAX_ITERATIONS), "first_iterations": count(0, MAX_ITERATIONS),
            "lr_means": lr, "lr_log_scales": lr, "lr_quats": lr, "lr_opacity": lr,
            "lr_colors": lr, "keep_optimizer_state": FLAG, "color_depth_mix": fraction,
            "ssim_weight": fraction,
            "min_mapping_weight": num(0), "max_mapping_weight": num(0, lo_open=True),
            "uncertainty_steps": count(0, 1000), "frame_uncertainty_steps": count(0, 1000),
            "densify_every": count(1, MAX_ITERATIONS), "densify_grad": num(0),
            "densify_max_fraction": fraction, "densify_total_fraction": num(0, none=True),
            "densify_max_scale": num(0, lo_open=True), "prune_opacity": num(0, 1, hi_open=True),
            "prune_max_scale": num(0, lo_open=True), "max_gaussians": count(1, 100_000_000),
            "cleanup_every": count(1, 10000), "exposure_compensation": FLAG,
            "pose_refine": FLAG, "pose_refine_max_step": num(0, lo_open=True),
            "window_align": FLAG, "window_align_span": count(1, 1000),
            "window_align_iterations": count(1, MAX_ITERATIONS),
            "window_align_stride": count(1, 64),
            "pose_refine_max_deg": num(0, 180, lo_open=True),
            "final_iterations_per_keyframe": count(0, MAX_ITERATIONS),
            "final_max_iterations": count(0, 10 * MAX_ITERATIONS)})
        if self.max_mapping_weight < self.min_mapping_weight:
            raise ConfigError(f"config: mapping.max_mapping_weight ({self.max_mapping_weight}) "
                              f"must be >= mapping.min_mapping_weight "
                              f"({self.min_mapping_weight})")


@dataclass
class SlamConfig:
    """The whole system. ``mope run --config FILE`` reads it (JSON/YAML); flags override."""

    preset: PresetName = "mope"
    """Preset the other settings start from: mope, memoryless or an ablation row (``PRESETS``)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where every tensor lives; auto: cuda when available, else cpu."""
    render_backend: Literal["auto", "reference", "cpu", "cuda"] = "auto"
    """mope.render backend; auto picks cuda (gsplat) on GPU, the C++ kernel on CPU."""
    seed: int = 0
    """Random seed (mapping keyframe sampling, torch)."""
    depth_source: Literal["sensor", "prior"] = "sensor"
    """D_t: sensor depth of the dataset, or its depth_prior/ folder (``depth_prior`` overrides)."""
    depth_prior: str | None = None
    """Folder of predicted depth maps used as D_t (overrides depth_source)."""
    depth_prior_kind: Literal["metric", "relative"] = "metric"
    """metric: the depth prior is in metres; relative: inverse depth up to scale and shift."""
    depth_model: str | None = None
    """ONNX depth network (e.g. Depth Anything V2 Small) giving D_t on every frame (onnxruntime)."""
    depth_model_kind: Literal["relative", "metric"] = "relative"
    """relative: the network predicts inverse depth up to scale and shift; metric: metres."""
    depth_model_sha256: str | None = None
    """Expected SHA-256 (hex) of the depth model file; checked before loading when given."""
    depth_scale: float = 2.0
    """Relative depth: the median depth (m) given to the first frame, which sets the map's scale."""
    mono: MonoDepthConfig = field(default_factory=MonoDepthConfig)
    """Monocular depth: network input normalisation and the per-frame alignment to the map."""
    max_frames: int | None = None
    """Use at most this many frames."""
    stride: int = 1
    """Use every stride-th frame."""
    start: int = 0
    """First frame index."""
    resize: tuple[int, int] | None = None
    """Resize input images to (W, H) before use (intrinsics follow)."""
    trim_heap_every: int = 10
    """Give the C heap's free pages back to the OS every this many mapped keyframes (0: never)."""
    checkpoint_every: int = 10
    """Checkpoint for ``mope run --resume`` every this many keyframes and when stopped (0: never)."""
    eval_every: int = 5
    """Rendering metrics at every this-th frame (and at keyframes)."""
    num_overlay_frames: int = 6
    """Posterior / uncertainty overlays written for this many sampled frames."""
    ablation: AblationConfig = field(default_factory=AblationConfig)
    """The ablation table's component switches (semantic prior, insertion gate, opacity decay)."""
    permanence: PermanenceConfig = field(default_factory=PermanenceConfig)
    """Motion Permanence: measurement m_t, fusion L_t / p_t, warp, insertion gate, cleanup."""
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)
    """The uncertainty model beta_t: frozen features, MLP, its optimiser and loss."""
    semantic: SemanticConfig = field(default_factory=_default_semantic)
    """Semantic prior source (used when ablation.semantic_prior is on and kind != none)."""
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    """Frame-to-model dense alignment (weighted Gauss-Newton / LM on SE(3), coarse to fine)."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    """Keyframe selection and the local mapping window."""
    mapping: MappingConfig = field(default_factory=MappingConfig)
    """Insertion, window optimisation, densification / pruning, cleanup, final refinement."""

    def __post_init__(self) -> None:
        if isinstance(self.resize, list):
            self.resize = tuple(self.resize)
        part = {"ablation": AblationConfig, "permanence": PermanenceConfig,
                "uncertainty": UncertaintyConfig, "semantic": SemanticConfig,
                "tracking": TrackingConfig, "keyframes": KeyframeConfig, "mapping": MappingConfig}
        rules = {name: Rule(lambda v, c=cls: isinstance(v, c), f"a {cls.__name__}")
                 for name, cls in part.items()}
        check_fields(self, "", {
            **rules,
            "preset": choice(*PRESET_NAMES), "device": choice("auto", "cpu", "cuda"),
            "render_backend": choice("auto", "reference", "cpu", "cuda"),
            "seed": count(0, 2**63 - 1), "depth_source": choice("sensor", "prior"),
            "depth_prior": TEXT, "max_frames": count(1, none=True), "stride": count(1, 10000),
            "start": count(0), "trim_heap_every": count(0, 100000), "eval_every": count(1),
            "checkpoint_every": count(0, 100000),
            "num_overlay_frames": count(1, 10000),
            "depth_prior_kind": choice("metric", "relative"), "depth_model": TEXT,
            "depth_model_kind": choice("relative", "metric"),
            "depth_model_sha256": Rule(lambda v: isinstance(v, str) and len(v) == 64 and all(
                c in "0123456789abcdefABCDEF" for c in v), "64 hex digits", none=True),
            "depth_scale": num(0, lo_open=True), "mono": Rule(
                lambda v: isinstance(v, MonoDepthConfig), "a MonoDepthConfig"),
            "resize": Rule(lambda v: isinstance(v, tuple) and len(v) == 2
                           and all(isinstance(x, int) and not isinstance(x, bool)
                                   and 8 <= x <= 16384 for x in v),
                           "(width, height) with each in [8, 16384]", none=True)})


# ------------------------------------------------------------------ presets


def _preset(name: str, *, semantic_prior: bool = True, insertion_gating: bool = True,
            opacity_decay: bool = True, memoryless: bool = False) -> SlamConfig:
    return SlamConfig(preset=name, permanence=PermanenceConfig(memoryless=memoryless),
                      ablation=AblationConfig(semantic_prior, insertion_gating, opacity_decay))


#: every preset as a complete config; the keys are PRESET_NAMES
PRESETS: dict[str, typing.Callable[[], SlamConfig]] = {
    "mope": SlamConfig,
    # the baseline inserts everywhere, as WildGS-SLAM does: the gate is what keeps MoPe's map
    # smaller (the paper's runtime/memory claim), so it is not part of the comparison's baseline
    "memoryless": lambda: _preset("memoryless", semantic_prior=False, insertion_gating=False,
                                  opacity_decay=False, memoryless=True),
    "temporal_fusion": lambda: _preset("temporal_fusion", semantic_prior=False,
                                       insertion_gating=False, opacity_decay=False),
    "tf_semantic": lambda: _preset("tf_semantic", insertion_gating=False, opacity_decay=False),
    "tf_gating": lambda: _preset("tf_gating", semantic_prior=False, opacity_decay=False),
    "tf_decay": lambda: _preset("tf_decay", semantic_prior=False, insertion_gating=False),
    "no_memory": lambda: _preset("no_memory", memoryless=True),
}
assert tuple(PRESETS) == PRESET_NAMES

#: the rows of the paper's ablation table (in its order) -> the preset each runs; "full" is the
#: whole system, and ``no_memory`` (not in the paper) isolates Motion Permanence itself
ABLATION_ROWS: dict[str, str] = {
    "temporal_fusion": "temporal_fusion", "tf_semantic": "tf_semantic", "tf_gating": "tf_gating",
    "tf_decay": "tf_decay", "full": "mope", "no_memory": "no_memory"}


def preset_config(name: str, overrides: dict | None = None) -> SlamConfig:
    """The complete config of preset ``name``, with dotted ``overrides`` (``apply_overrides``)
    on top. An unknown name is a ConfigError listing the presets."""
    if not isinstance(name, str) or name not in PRESETS:
        raise ConfigError(f"config: unknown preset {name!r}; valid: {list(PRESETS)}")
    cfg = PRESETS[name]()
    return apply_overrides(cfg, overrides) if overrides else cfg


def config_overrides(cfg: SlamConfig) -> dict:
    """``{dotted key: value}`` of every field where ``cfg`` differs from its preset."""
    return _dotted_diff(config_to_dict(cfg), config_to_dict(preset_config(cfg.preset)))


def _dotted_diff(new: dict, old: dict, prefix: str = "") -> dict:
    out: dict = {}
    for k in sorted(set(new) | set(old)):
        a, b = new.get(k, _ABSENT), old.get(k, _ABSENT)
        if isinstance(a, dict) and isinstance(b, dict):
            out.update(_dotted_diff(a, b, prefix + k + "."))
        elif a != b and prefix + k != "preset":
            out[prefix + k] = a
    return out


class _Absent:
    def __repr__(self) -> str:
        return "absent"


_ABSENT = _Absent()


def tracking_settings(cfg: SlamConfig) -> TrackingConfig:
    """The tracker's settings of a run: ``cfg.tracking``, except that on monocular depth
    (``is_monocular``) the depth-term and keyframe-term weights and the retry ratio are
    ``mono.tracking_depth_weight``, ``mono.tracking_keyframe_weight`` and
    ``mono.tracking_max_jump_ratio``, each unless it is None. The config keeps every field as
    given (and its config.json)."""
    return _with_mono(cfg, cfg.tracking, {"tracking_depth_weight": "depth_weight",
                                          "tracking_keyframe_weight": "keyframe_weight",
                                          "tracking_max_jump_ratio": "max_jump_ratio"})


def mapping_settings(cfg: SlamConfig) -> MappingConfig:
    """The mapper's settings of a run: ``cfg.mapping``, except on monocular depth, where each
    of ``mono.insert_behind_rel`` and ``mono.color_depth_mix`` replaces its ``mapping`` field
    unless it is None. A network's depth is off the map by several percent per frame, so the
    sensor's insertion tolerance would stack a new Gaussian in front of the surface wherever it
    errs; and a relative network's depth is aligned to the map itself, so a depth loss as
    strong as a sensor's holds the map to its own drift, which the colour's multi-view
    consistency corrects (metric networks get the same share). The config keeps every field
    as given."""
    return _with_mono(cfg, cfg.mapping, {"insert_behind_rel": "insert_behind_rel",
                                         "color_depth_mix": "color_depth_mix",
                                         "window_align": "window_align"})


def _with_mono(cfg: SlamConfig, section, fields: dict[str, str]):
    """``section`` itself on sensor depth; on monocular depth a copy in which each ``mono``
    field of ``fields`` (mono name -> section name) that is not None replaces its field."""
    if not is_monocular(cfg):
        return section
    out = {name: getattr(cfg.mono, m) for m, name in fields.items()
           if getattr(cfg.mono, m) is not None}
    return dataclasses.replace(section, **out)


def is_monocular(cfg: SlamConfig) -> bool:
    """Depth from a network or a relative prior: its scale comes from the first frame
    (``depth_scale``), not from a sensor."""
    return cfg.depth_model is not None or cfg.depth_prior_kind == "relative"


# ------------------------------------------------------------------ dict / file / overrides


def config_to_dict(cfg) -> dict:
    """Nested plain dict (JSON-able) of a config dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def _field_types(cls) -> dict:
    return typing.get_type_hints(cls)


def _coerce(value, tp, where: str):
    """Coerce a JSON value to the annotated type ``tp`` (tuples from lists, ints to floats)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if value is None:
        if type(None) in args or tp is type(None):
            return None
        raise ConfigError(f"config: {where} may not be null")
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError:
                continue
        raise ConfigError(f"config: {where}: {value!r} does not fit {tp}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"config: {where} must be one of {list(args)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config: {where} must be a list, got {value!r}")
        inner = args[0] if args else object
        return tuple(_coerce(v, inner, where) for v in value)
    if is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"config: {where} must be a mapping, got {value!r}")
        return _from_dict(tp, value, where + ".")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config: {where} must be true/false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config: {where} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config: {where} must be an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config: {where} must be a string, got {value!r}")
        return value
    return value


def _from_dict(cls, d: dict, prefix: str = ""):
    types = _field_types(cls)
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ConfigError(f"config: unknown key {prefix}{unknown[0]}; valid keys under "
                         f"{prefix.rstrip('.') or 'the top level'}: {names}")
    kwargs = {k: _coerce(v, types[k], prefix + k) for k, v in d.items()}
    return cls(**kwargs)


def config_from_dict(d: dict, base: SlamConfig | None = None) -> SlamConfig:
    """SlamConfig from a (possibly partial) nested dict; missing keys keep ``base``'s values.
    A top-level ``preset`` key names the preset the other keys apply to: without ``base`` that
    preset is the base; with a ``base`` of another preset it is a ConfigError (a preset is where
    the settings start, not a setting of its own)."""
    name = d.get("preset")
    if base is None:
        base = SlamConfig() if name is None else preset_config(name)
    if name is not None and name != base.preset:
        raise ConfigError(f"config: preset {name!r} differs from the preset the settings start "
                          f"from ({base.preset!r}); name the preset once")
    merged = config_to_dict(base)
    _merge(merged, d, "")
    return _from_dict(SlamConfig, merged)


# keys of earlier versions: a config file that still has one gets told what replaced it
RENAMED_KEYS = {
    "tracking.huber": "tracking.robust_scale (the Huber kernel is tracking.robust_kernel: huber; "
                      "the default is now cauchy)",
    "method": "preset (mope run --preset NAME; a preset sets every field of its method)",
    "ablation.temporal_fusion": "permanence.memoryless (its negation: temporal fusion off is "
                                "memoryless true)",
    "semantic.sem_floor": "permanence.sem_floor (the d_sem floor; the semantic section's copy "
                          "was never read)",
}


def _merge(dst: dict, src: dict, prefix: str) -> None:
    for k, v in src.items():
        if k not in dst:
            hint = RENAMED_KEYS.get(prefix + k)
            raise ConfigError(f"config: unknown key {prefix}{k}; "
                             + (f"it is now {hint}" if hint else
                                f"valid keys under {prefix.rstrip('.') or 'the top level'}: "
                                f"{sorted(dst)}"))
        if isinstance(dst[k], dict) and isinstance(v, dict):
            _merge(dst[k], v, prefix + k + ".")
        else:
            dst[k] = v


def apply_overrides(cfg: SlamConfig, overrides: dict) -> SlamConfig:
    """Apply dotted overrides, e.g. ``{"permanence.tau_ins": 0.5}``; unknown keys raise a
    ValueError naming the key and listing the valid ones."""
    nested: dict = {}
    for key, value in overrides.items():
        parts = key.split(".")
        node = nested
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ConfigError(f"config: override {key!r} conflicts with another override")
        node[parts[-1]] = value
    return config_from_dict(nested, base=cfg)


def parse_overrides(items) -> dict:
    """``["mapping.iterations=10", "semantic.kind=none"]`` -> ``{key: value}`` for
    ``apply_overrides``: values are JSON where they parse (numbers, true/false, lists), else
    strings. An item without ``=`` raises a ValueError naming it."""
    out = {}
    for item in items:
        key, sep, text = str(item).partition("=")
        if not sep or not key:
            raise ConfigError(f"config: override {item!r} is not KEY=VALUE")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError:
            out[key] = text
    return out


def load_config(path: Path, preset: str | None = None) -> SlamConfig:
    """Read a config FILE (.json, or .yaml/.yml when pyyaml is installed): either settings (a
    nested mapping of fields, optionally with a top-level ``preset``; the others apply on top
    of it) or a run's config.json (``config_record``: rebuilt from its preset and overrides,
    and refused when that no longer gives the config the run recorded). ``preset``: the preset
    asked for (``--preset``); a file that names another is refused. Every problem is a
    ConfigError naming the file: missing, unreadable, not UTF-8, invalid JSON / YAML (YAML's
    python tags included: only plain data is read), unknown keys, values out of range."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist"
                          + (" (it is a folder)" if path.is_dir() else ""))
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"config file {path}: not a text file (not UTF-8: byte {e.start})"
                          ) from None
    except OSError as e:
        raise ConfigError(f"config file {path}: cannot read ({e.strerror or e})") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError as e:
            raise ConfigError(f"config file {path}: YAML needs pyyaml (pip install pyyaml), "
                              f"or write the config as JSON") from e
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            where = f":{mark.line + 1}" if mark is not None else ""
            what = getattr(e, "problem", None) or str(e).split("\n")[0]
            raise ConfigError(f"config file {path}{where}: invalid YAML ({what})") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"config file {path}:{e.lineno}: invalid JSON ({e.msg})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: the top level must be a mapping")
    named = data.get("preset")
    if preset is not None and named is not None and named != preset:
        raise ConfigError(f"config file {path}: its preset is {named!r}, not {preset!r} as "
                          f"asked (--preset); name the preset once")
    try:
        if "resolved" in data:
            return config_from_record(data)
        return config_from_dict(data, base=None if preset is None else preset_config(preset))
    except ValueError as e:
        raise ConfigError(f"config file {path}: {e}") from None


def config_record(cfg: SlamConfig) -> dict:
    """What a run's config.json holds: ``{"preset": name, "overrides": {dotted key: value} of
    the fields that differ from the preset, "resolved": every field}``."""
    return {"preset": cfg.preset, "overrides": config_overrides(cfg),
            "resolved": config_to_dict(cfg)}


def config_from_record(record: dict) -> SlamConfig:
    """The config of a ``config_record``: its preset with its overrides, which must give its
    ``resolved`` fields; a ConfigError names the first field that differs (the preset or a
    default changed since the record was written)."""
    if set(record) != {"preset", "overrides", "resolved"} or \
            not isinstance(record["overrides"], dict) or not isinstance(record["resolved"], dict):
        raise ConfigError("config: a run record has exactly the keys preset, overrides "
                          "(a mapping) and resolved (a mapping)")
    cfg = preset_config(record["preset"], record["overrides"])
    diff = _dotted_diff(record["resolved"], config_to_dict(cfg))
    if diff:
        key = next(iter(diff))
        now = _lookup(config_to_dict(cfg), key)
        raise ConfigError(
            f"config: preset {record['preset']!r} with the recorded overrides now gives {key} = "
            f"{now!r}, the run recorded {diff[key]!r} ({len(diff)} field(s) differ: the preset or "
            f"a default changed since); to rerun the recorded values use the record's "
            f"\"resolved\" mapping as the config file")
    return cfg


def _lookup(d: dict, key: str):
    for part in key.split("."):
        d = d.get(part, _ABSENT) if isinstance(d, dict) else _ABSENT
    return d


def save_config(cfg: SlamConfig, path: Path) -> None:
    """Write ``config_record(cfg)`` as JSON (what ``load_config`` reads back as ``cfg``)."""
    Path(path).write_text(json.dumps(config_record(cfg), indent=2) + "\n")
