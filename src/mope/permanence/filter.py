"""Per-pixel Motion Permanence math: measurement, bounded log-odds fusion, posterior, the weights
that tracking and mapping use, and the fail-closed insertion gate (paper section III.B-C).

Pure tensor functions: batched over any leading dimensions unless a docstring says (H, W) or
(B, H, W), device- and dtype-agnostic, no I/O. ``cfg`` arguments are plain ``PermanenceConfig``
values (defaults when None).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .config import PermanenceConfig

_DEFAULT = PermanenceConfig()


def _same_shape(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{name_b} must have the shape of {name_a} {tuple(a.shape)}, "
                         f"got {tuple(b.shape)}")


def _image_batch(name: str, x: Tensor) -> tuple[Tensor, bool]:
    """(H, W) or (B, H, W) -> (B, H, W), was_2d."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() == 2:
        return x[None], True
    if x.dim() == 3:
        return x, False
    raise ValueError(f"{name} must be (H, W) or (B, H, W), got shape {tuple(x.shape)}")


# --------------------------------------------------------------------------------------------------
# measurement
# --------------------------------------------------------------------------------------------------

def confidence_weight(beta: Tensor, w_min: float = _DEFAULT.w_min) -> Tensor:
    """w_t = clip(0.5 / beta^2, w_min, 1). beta (...) > 0 (0 gives w = 1) -> w (...)."""
    return (0.5 / (beta * beta)).clamp(w_min, 1.0)


def semantic_evidence(q: Tensor, sem_floor: float = _DEFAULT.sem_floor,
                      sem_threshold: float = _DEFAULT.sem_threshold) -> Tensor:
    """Soft semantic floor d_sem from a person probability q (...) in [0, 1] -> d_sem (...).

    d_sem = sem_floor + (1 - sem_floor) (q - thr) / (1 - thr) where q > thr, else 0.
    """
    ramp = sem_floor + (1.0 - sem_floor) * (q - sem_threshold) / (1.0 - sem_threshold)
    return torch.where(q > sem_threshold, ramp.clamp(0.0, 1.0), torch.zeros_like(q))


def measurement(beta: Tensor, d_sem: Tensor | None = None,
                w_min: float = _DEFAULT.w_min, support: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """m_t = max(d_unc, d_sem) with d_unc = 1 - w_t. beta (...), d_sem (...) or None -> (m, w).

    ``support`` (...) bool, optional: where it is False d_unc counts as 0 in m_t (w_t, the
    tracking confidence, is unchanged). The system passes "the map renders opaque here": the
    uncertainty model is trained only there, so elsewhere beta_t is an extrapolation, and letting
    the memory accumulate it would keep a never-mapped static region gated out for good."""
    w = confidence_weight(beta, w_min)
    m = 1.0 - w
    if support is not None:
        _same_shape("beta", beta, "support", support)
        m = torch.where(support, m, torch.zeros_like(m))
    if d_sem is not None:
        _same_shape("beta", beta, "d_sem", d_sem)
        m = torch.maximum(m, d_sem.to(m.dtype))
    return m, w


# --------------------------------------------------------------------------------------------------
# bounded log-odds fusion
# --------------------------------------------------------------------------------------------------

def bounded_probability(s: Tensor, f: float = _DEFAULT.f) -> Tensor:
    """P(s) = f + (1 - 2f) s for a score s (...) in [0, 1] (clamped into [0, 1] first)."""
    return s.clamp(0.0, 1.0).mul_(1.0 - 2.0 * f).add_(f)


def bounded_logit(s: Tensor, f: float = _DEFAULT.f, eps: float = _DEFAULT.logit_eps) -> Tensor:
    """logit(P(s)), finite for every s in [0, 1] (clamped at eps when f = 0)."""
    return torch.logit_(bounded_probability(s, f), eps=eps)


def posterior_from_log_odds(L: Tensor, cfg: PermanenceConfig | None = None) -> Tensor:
    """Posterior p (...) in [0, 1] from log-odds L (...).

    reference: p = clamp((sigmoid(L) - f) / (1 - 2f), 0, 1) (re-normalised: undoes the floor f, so
    an L reached only by floor-level evidence reads as exactly 0 or 1); paper: p = sigmoid(L).
    """
    cfg = cfg or _DEFAULT
    s = torch.sigmoid(L)
    if cfg.fusion == "paper":
        return s
    return s.sub_(cfg.f).div_(1.0 - 2.0 * cfg.f).clamp_(0.0, 1.0)


def prior_log_odds(L_warped: Tensor, cfg: PermanenceConfig | None = None) -> Tensor:
    """The prior term that fusion adds, from the warped log-odds L~ (...).

    reference: logit(P(decay * p~)) with p~ = posterior_from_log_odds(L~); paper: L~ itself.
    """
    cfg = cfg or _DEFAULT
    if cfg.fusion == "paper":
        return L_warped
    # in place on one temporary (each full-size op costs ~10 us at 320x240 on CPU)
    q = posterior_from_log_odds(L_warped, cfg).mul_(cfg.decay * (1.0 - 2.0 * cfg.f)).add_(cfg.f)
    return torch.logit_(q, eps=cfg.logit_eps)


def fuse(m: Tensor, L_warped: Tensor | None = None, valid: Tensor | None = None,
         cfg: PermanenceConfig | None = None) -> tuple[Tensor, Tensor]:
    """One bounded log-odds update. m (...) in [0, 1]; L_warped (...) the previous log-odds warped
    into this frame (None: first frame, no prior); valid (...) bool, where the warp gave a prior
    (None: everywhere). Returns (L_t (...) in [-c, c], p_t (...) in [0, 1]).

    L_t = clip(prior + gain * logit(P(m)), -c, c), the prior term left out (prior probability
    0.5) where ``valid`` is False. With ``cfg.memoryless`` p_t = m_t (the baseline) and L_t is the
    measurement-only log-odds (so a state that is switched back on starts from no memory).
    """
    cfg = cfg or _DEFAULT
    if not isinstance(m, Tensor) or not m.is_floating_point():
        raise ValueError("m must be a floating-point torch.Tensor")
    L = bounded_logit(m, cfg.f, cfg.logit_eps)
    if cfg.gain != 1.0:
        L.mul_(cfg.gain)
    if L_warped is not None and not cfg.memoryless:
        _same_shape("m", m, "L_warped", L_warped)
        prior = prior_log_odds(L_warped.to(L.dtype), cfg)
        if valid is not None:
            _same_shape("m", m, "valid", valid)
            prior = prior * valid  # multiply by the bool mask: cheaper than torch.where on CPU
        L.add_(prior)
    L.clamp_(-cfg.c, cfg.c)
    p = m.clamp(0.0, 1.0) if cfg.memoryless else posterior_from_log_odds(L, cfg)
    return L, p


# --------------------------------------------------------------------------------------------------
# weights for tracking and mapping
# --------------------------------------------------------------------------------------------------

def tracking_weight(p: Tensor, w: Tensor) -> Tensor:
    """Posterior-guided tracking weight omega~ = (1 - p) * w. p, w (...) -> (...)."""
    _same_shape("p", p, "w", w)
    return (1.0 - p) * w


def mapping_beta(beta: Tensor, p: Tensor,
                 min_static: float = _DEFAULT.mapping_min_static) -> Tensor:
    """Temporally informed uncertainty beta~ = beta / sqrt(max(1 - p, min_static)).

    beta (...) > 0, p (...) in [0, 1] -> beta~ (...) >= beta. Why this mapping: the mapping loss
    divides by beta~^2, so its per-pixel weight becomes (1 - p) / beta^2 -- exactly the factor
    (1 - p) that the paper applies to the tracking weight, i.e. the same posterior scales both
    objectives, p = 0 leaves WildGS-SLAM's weight unchanged and the weight falls linearly to ~0
    as p -> 1. ``min_static`` keeps beta~ finite (at most beta / sqrt(min_static)).
    """
    _same_shape("beta", beta, "p", p)
    return beta / (1.0 - p).clamp_min(min_static).sqrt()


# --------------------------------------------------------------------------------------------------
# insertion gate
# --------------------------------------------------------------------------------------------------

def insertion_score(p: Tensor, m_sem: Tensor | None = None, eta: float = _DEFAULT.eta,
                    dilation: int = _DEFAULT.insertion_dilation) -> Tensor:
    """s_t = max-pool_{2r+1}(max(p, eta * M_sem)). p, m_sem (H, W) or (B, H, W) -> s (same)."""
    s, was_2d = _image_batch("p", p)
    if m_sem is not None:
        _same_shape("p", p, "m_sem", m_sem)
        s = torch.maximum(s, eta * m_sem.reshape(s.shape).to(s.dtype))
    if dilation > 0:
        # max_pool2d pads with -inf, so the border is not dilated by phantom values
        s = F.max_pool2d(s[:, None], kernel_size=2 * dilation + 1, stride=1, padding=dilation)[:, 0]
    return s[0] if was_2d else s


def insertion_gate(p: Tensor, m_sem: Tensor | None = None, eta: float = _DEFAULT.eta,
                   tau_ins: float = _DEFAULT.tau_ins,
                   dilation: int = _DEFAULT.insertion_dilation) -> Tensor:
    """M_keep = 1[dilate(max(p, eta * M_sem)) < tau_ins]. (H, W) or (B, H, W) -> bool, same shape."""
    return insertion_score(p, m_sem, eta, dilation) < tau_ins


def skip_insertion(keep: Tensor, dynamic: Tensor, valid_depth: Tensor, map_empty: bool,
                   cfg: PermanenceConfig | None = None, *,
                   dynamic_fraction: float | None = None, keep_fraction: float | None = None,
                   dynamic_p: float | None = None) -> tuple[bool, str]:
    """Fail-closed decision for one keyframe's insertion.

    keep (H, W) bool from ``insertion_gate``; dynamic (H, W): a posterior (float, dynamic where
    >= dynamic_p) or a bool mask; valid_depth (H, W) bool. Skip when more than
    ``dynamic_fraction`` of the valid-depth pixels are dynamic, or fewer than ``keep_fraction`` of
    them would be kept. Never skipped while the map is empty (the first keyframe must seed it).
    Explicit keyword thresholds override ``cfg``. Returns (skip, reason).
    """
    cfg = cfg or _DEFAULT
    dynamic_fraction = cfg.skip_dynamic_fraction if dynamic_fraction is None else dynamic_fraction
    keep_fraction = cfg.skip_keep_fraction if keep_fraction is None else keep_fraction
    dynamic_p = cfg.skip_dynamic_p if dynamic_p is None else dynamic_p
    for name, x in (("keep", keep), ("dynamic", dynamic), ("valid_depth", valid_depth)):
        if not isinstance(x, Tensor) or x.dim() != 2:
            raise ValueError(f"skip_insertion: {name} must be an (H, W) tensor, got "
                             f"{tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__}")
    _same_shape("keep", keep, "dynamic", dynamic)
    _same_shape("keep", keep, "valid_depth", valid_depth)
    valid = valid_depth.bool()
    n_valid = int(valid.sum())
    if n_valid == 0:
        return True, "no valid depth"
    if map_empty:
        return False, "map empty: insertion always runs"
    dyn = dynamic.bool() if dynamic.dtype == torch.bool else dynamic >= dynamic_p
    frac_dyn = float((dyn & valid).sum()) / n_valid
    frac_keep = float((keep.bool() & valid).sum()) / n_valid
    if frac_dyn > dynamic_fraction:
        return True, f"dynamic fraction {frac_dyn:.3f} > {dynamic_fraction:.3f}"
    if frac_keep < keep_fraction:
        return True, f"kept fraction {frac_keep:.3f} < {keep_fraction:.3f}"
    return False, f"insert (dynamic {frac_dyn:.3f}, kept {frac_keep:.3f})"
