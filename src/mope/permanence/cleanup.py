"""Gaussian-level post-cleanup (paper section III.D): multi-keyframe dynamic evidence per Gaussian,
the dynamic ratio r = h^dyn / h^obs, the candidate rule and the capped opacity decay
alpha <- max(rho alpha, alpha_min). Pure tensor code, vectorised over Gaussians and keyframes."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from mope.geometry import invert_pose

from .config import PermanenceConfig

_DEFAULT = PermanenceConfig()


def gaussian_dynamic_evidence(means: Tensor, poses_c2w: Tensor, depths: Tensor, posteriors: Tensor,
                              Kmat: Tensor, *,
                              depth_rel: float = _DEFAULT.cleanup_depth_rel,
                              depth_abs: float = _DEFAULT.cleanup_depth_abs,
                              dyn_threshold: float = _DEFAULT.cleanup_dyn_threshold,
                              chunk: int = 8) -> tuple[Tensor, Tensor]:
    """Count observations and dynamic hits of each Gaussian centre over a set of keyframes.

    Args:
        means: (N, 3) Gaussian centres in world coordinates.
        poses_c2w: (K, 4, 4) keyframe camera-to-world poses.
        depths: (K, H, W) keyframe depth in metres (<= 0 or non-finite = no depth).
        posteriors: (K, H, W) keyframe dynamic posteriors p in [0, 1].
        Kmat: (3, 3) intrinsics of the (H, W) keyframes.
        depth_rel, depth_abs: observed when |z - D| <= max(depth_rel * D, depth_abs), with z the
            centre's camera depth and D the keyframe depth at the pixel containing the centre.
        dyn_threshold: an observation is a dynamic hit when p there is > dyn_threshold.
        chunk: keyframes processed at once (memory ~ chunk * N * 3 floats).

    Returns:
        (obs, dyn): (N,) int64 counts h^obs and h^dyn (dyn <= obs).
    """
    if not isinstance(means, Tensor) or means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(f"means must be (N, 3), got {tuple(getattr(means, 'shape', ()))}")
    if poses_c2w.dim() != 3 or poses_c2w.shape[1:] != (4, 4):
        raise ValueError(f"poses_c2w must be (K, 4, 4), got {tuple(poses_c2w.shape)}")
    nk = poses_c2w.shape[0]
    if depths.dim() != 3 or depths.shape[0] != nk:
        raise ValueError(f"depths must be (K={nk}, H, W), got {tuple(depths.shape)}")
    if posteriors.shape != depths.shape:
        raise ValueError(f"posteriors must have the shape of depths {tuple(depths.shape)}, "
                         f"got {tuple(posteriors.shape)}")
    if Kmat.shape != (3, 3):
        raise ValueError(f"Kmat must be (3, 3), got {tuple(Kmat.shape)}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    N = means.shape[0]
    _, H, W = depths.shape
    dev = means.device
    obs = torch.zeros(N, dtype=torch.long, device=dev)
    dyn = torch.zeros(N, dtype=torch.long, device=dev)
    # world -> camera in float64 (large world coordinates), then the projection in the means' dtype
    viewmats = invert_pose(poses_c2w.to(torch.float64))
    Kd = Kmat.to(means.dtype)
    pts = means.to(torch.float64)
    for k0 in range(0, nk, chunk):
        V = viewmats[k0:k0 + chunk]
        Xc = (torch.einsum("kij,nj->kni", V[:, :3, :3], pts) + V[:, None, :3, 3]).to(means.dtype)
        z = Xc[..., 2]
        zs = torch.where(z > 1e-6, z, torch.ones_like(z))
        u = Kd[0, 0] * Xc[..., 0] / zs + Kd[0, 2]
        v = Kd[1, 1] * Xc[..., 1] / zs + Kd[1, 2]
        inside = (z > 1e-6) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        # the pixel that contains the centre: pixel (i, j) covers [i, i+1) x [j, j+1)
        col = torch.where(inside, u, torch.zeros_like(u)).floor().long().clamp(0, W - 1)
        row = torch.where(inside, v, torch.zeros_like(v)).floor().long().clamp(0, H - 1)
        flat = row * W + col  # (k, N)
        D = torch.gather(depths[k0:k0 + chunk].reshape(len(V), -1).to(means.dtype), 1, flat)
        P = torch.gather(posteriors[k0:k0 + chunk].reshape(len(V), -1).to(means.dtype), 1, flat)
        good_d = torch.isfinite(D) & (D > 0)
        Dz = torch.where(good_d, D, torch.zeros_like(D))
        tol = torch.clamp_min(depth_rel * Dz, depth_abs)
        seen = inside & good_d & ((z - Dz).abs() <= tol)
        obs += seen.sum(0)
        dyn += (seen & (P > dyn_threshold)).sum(0)
    return obs, dyn


def dynamic_ratio(obs: Tensor, dyn: Tensor) -> Tensor:
    """r^dyn = h^dyn / h^obs (0 where h^obs = 0). (N,) ints -> (N,) float32."""
    if obs.shape != dyn.shape:
        raise ValueError(f"dyn must have the shape of obs {tuple(obs.shape)}, got {tuple(dyn.shape)}")
    o = obs.to(torch.float32)
    return torch.where(obs > 0, dyn.to(torch.float32) / o.clamp_min(1), torch.zeros_like(o))


def cleanup_candidates(obs: Tensor, dyn: Tensor, opacity: Tensor, *,
                       min_obs: int = _DEFAULT.cleanup_min_obs,
                       min_dyn: int = _DEFAULT.cleanup_min_dyn,
                       min_ratio: float = _DEFAULT.cleanup_min_ratio,
                       min_opacity: float = _DEFAULT.cleanup_min_opacity) -> Tensor:
    """Candidate rule: h^obs >= min_obs, h^dyn >= min_dyn, r^dyn >= min_ratio, alpha > min_opacity.

    obs, dyn (N,) ints, opacity (N,) in [0, 1] -> (N,) bool.
    """
    if opacity.shape != obs.shape:
        raise ValueError(f"opacity must have the shape of obs {tuple(obs.shape)}, "
                         f"got {tuple(opacity.shape)}")
    r = dynamic_ratio(obs, dyn)
    return (obs >= min_obs) & (dyn >= min_dyn) & (r >= min_ratio) & (opacity > min_opacity)


def select_for_decay(candidates: Tensor, max_fraction: float = _DEFAULT.cleanup_max_fraction,
                     ratio: Tensor | None = None, opacity: Tensor | None = None) -> Tensor:
    """The per-pass cap: at most floor(max_fraction * N) of ALL N Gaussians are decayed. If more
    candidates qualify, the highest dynamic ratio goes first (the strongest evidence), ties broken
    by higher opacity (the most visible ghost), then by index. (N,) bool -> (N,) bool."""
    N = candidates.shape[0]
    cap = math.floor(max_fraction * N + 1e-9)
    n = int(candidates.sum())
    if n <= cap:
        return candidates.clone()
    key_r = ratio if ratio is not None else torch.zeros(N, device=candidates.device)
    key_o = opacity if opacity is not None else torch.zeros(N, device=candidates.device)
    idx = torch.arange(N, device=candidates.device)
    # lexicographic descending sort by (candidate, ratio, opacity): stable sorts, least key first
    order = idx
    for key in (key_o, key_r, candidates.to(torch.float32)):
        order = order[torch.sort(key[order].to(torch.float32), descending=True, stable=True).indices]
    out = torch.zeros_like(candidates)
    out[order[:cap]] = True
    return out


def decay_opacity(opacity: Tensor, candidates: Tensor, rho: float = _DEFAULT.rho,
                  alpha_min: float = _DEFAULT.alpha_min,
                  max_fraction: float = _DEFAULT.cleanup_max_fraction,
                  ratio: Tensor | None = None) -> Tensor:
    """alpha <- max(rho alpha, alpha_min) on the (capped) candidates; never raises an opacity that
    is already below alpha_min. opacity (N,) in [0, 1], candidates (N,) bool, ratio (N,) or None
    (used to choose under the cap, see ``select_for_decay``) -> new opacity (N,)."""
    if opacity.dim() != 1 or candidates.shape != opacity.shape:
        raise ValueError(f"opacity and candidates must both be (N,), got {tuple(opacity.shape)} "
                         f"and {tuple(candidates.shape)}")
    sel = select_for_decay(candidates.bool(), max_fraction, ratio, opacity)
    decayed = torch.minimum(opacity, torch.clamp_min(rho * opacity, alpha_min))
    return torch.where(sel, decayed, opacity)
