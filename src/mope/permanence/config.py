"""Every constant of Motion Permanence, named after the paper's symbol (paper section III).
Defaults are the reference profile that produced the paper's numbers."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

FUSION_FORMS = ("reference", "paper")
WARP_BACKENDS = ("auto", "torch", "cpu")


@dataclass
class PermanenceConfig:
    # --- measurement (paper eqs. w_t, d_t^unc, m_t) ---------------------------------------------
    w_min: float = 0.05
    """w_min: floor of the confidence weight w_t = clip(0.5 / beta_t^2, w_min, 1)."""
    sem_floor: float = 0.70
    """d_sem just above sem_threshold: d_sem = f + (1 - f)(q - thr) / (1 - thr) for q > thr."""
    sem_threshold: float = 0.35
    """d_sem threshold on the person probability q (see ``sem_floor``)."""
    unc_support_alpha: float = 0.9
    """d_unc enters m_t only where the render at the predicted pose is this opaque (0: all)."""

    # --- fusion (paper eqs. L_t, p_t) ---------------------------------------
    fusion: str = "reference"
    """Fusion of L_t: "reference" (prior q = decay p~) or "paper" (L~ + gamma logit P(m_t))."""
    f: float = 0.15
    """f: probability floor of P(s) = f + (1 - 2f) s, which keeps logit finite (0: raw logit)."""
    gain: float = 1.0
    """gamma: measurement gain on logit(P(m_t))."""
    decay: float = 0.95
    """Reference form: the warped posterior is multiplied by this before it becomes the prior."""
    c: float = 4.0
    """c: log-odds clip bound, L_t in [-c, c]."""
    logit_eps: float = 1e-6
    """Probabilities are clamped into [eps, 1 - eps] before logit (matters only when f = 0)."""
    memoryless: bool = False
    """p_t = m_t: temporal fusion off, no memory (the presets memoryless and no_memory)."""

    # --- warp (W(.; T_{t-1->t}, D_t)) --------------------------------------------------------------
    occlusion_rel: float = 0.05
    """Warp occlusion: previous depth nearer than z by over max(rel z, abs): pixel invalid."""
    occlusion_abs: float = 0.05
    """Absolute part of the warp's occlusion tolerance (m)."""
    filter_scale: float = 1.0
    """Resolution factor of the warp (1 = image resolution, 0.5 = half, ...)."""
    semantic_needs_motion: bool = True
    """d_sem and M_sem count only where the surface was once seen arriving (the motion history)."""
    warp_backend: str = "auto"
    """Warp implementation: "auto" (C++ kernel for float32 CPU, else torch), "torch", "cpu"."""

    # --- tracking / mapping weights ------------------------------------------------------------------
    mapping_min_static: float = 1e-4
    """Floor of (1 - p_t) in beta~ = beta / sqrt(max(1 - p_t, floor)): bounds beta~ at 100 beta."""

    # --- insertion gate (s_t, M_t^keep, fail-closed skip) ------------------------------------------
    tau_ins: float = 0.30
    """tau_ins: a pixel may be inserted where s_t = max(p_t, eta M_sem) < tau_ins."""
    eta: float = 0.90
    """eta: semantic floor at insertion."""
    insertion_dilation: int = 2
    """Max-pool radius (pixels) on s_t before thresholding (kernel 2r + 1)."""
    skip_dynamic_fraction: float = 0.50
    """Fail-closed: no insertion from a keyframe whose valid pixels are more dynamic than this."""
    skip_dynamic_p: float = 0.50
    """A pixel counts as dynamic for the skip rule where p_t >= this."""
    skip_keep_fraction: float = 0.20
    """Fail-closed: skip when fewer than this fraction of the valid-depth pixels would be kept."""

    # --- Gaussian-level post-cleanup (r_i^dyn, alpha_i <- max(rho alpha_i, alpha_min)) -------------
    rho: float = 0.45
    """rho: opacity decay factor."""
    alpha_min: float = 0.03
    """alpha_min: opacity floor of the decay."""
    cleanup_depth_rel: float = 0.05
    """Cleanup: a Gaussian is observed where its depth is within max(rel D, abs) of a keyframe's."""
    cleanup_depth_abs: float = 0.08
    """Absolute part of the cleanup depth tolerance (m)."""
    cleanup_dyn_threshold: float = 0.45
    """An observation is a dynamic hit when the keyframe's posterior there is > this."""
    cleanup_min_obs: int = 2
    """h^obs minimum for a cleanup candidate."""
    cleanup_min_dyn: int = 2
    """h^dyn minimum for a cleanup candidate."""
    cleanup_min_ratio: float = 0.55
    """r^dyn = h^dyn / h^obs minimum for a cleanup candidate."""
    cleanup_min_opacity: float = 0.08
    """Only Gaussians with opacity above this are candidates (fainter ones are already faded)."""
    cleanup_max_fraction: float = 0.05
    """At most this fraction of ALL Gaussians is decayed per pass (highest ratio first)."""

    def __post_init__(self) -> None:
        from mope.errors import FLAG, check_fields, choice, count, num

        unit = num(0, 1)
        check_fields(self, "permanence", {
            "w_min": num(0, 1, lo_open=True), "sem_floor": unit,
            "sem_threshold": num(0, 1, hi_open=True), "unc_support_alpha": num(0, 1, hi_open=True),
            "fusion": choice(*FUSION_FORMS), "f": num(0, 0.5, hi_open=True),
            "gain": num(0, lo_open=True), "decay": unit, "c": num(0, lo_open=True),
            "logit_eps": num(0, 0.5, lo_open=True, hi_open=True), "memoryless": FLAG,
            "occlusion_rel": num(0), "occlusion_abs": num(0),
            "filter_scale": num(0, 1, lo_open=True), "warp_backend": choice(*WARP_BACKENDS),
            "semantic_needs_motion": FLAG,
            "mapping_min_static": num(0, 1, lo_open=True), "tau_ins": num(0, 1, lo_open=True),
            "eta": unit, "insertion_dilation": count(0, 100),
            "skip_dynamic_fraction": unit, "skip_dynamic_p": unit, "skip_keep_fraction": unit,
            "rho": num(0, 1, lo_open=True, hi_open=True), "alpha_min": unit,
            "cleanup_depth_rel": num(0), "cleanup_depth_abs": num(0),
            "cleanup_dyn_threshold": unit, "cleanup_min_obs": count(1, 10000),
            "cleanup_min_dyn": count(1, 10000), "cleanup_min_ratio": unit,
            "cleanup_min_opacity": unit, "cleanup_max_fraction": unit})

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PermanenceConfig":
        known = {fl.name for fl in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"PermanenceConfig: unknown field(s) {unknown}")
        return cls(**d)
