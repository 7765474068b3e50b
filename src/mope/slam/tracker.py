"""Frame-to-model tracking: weighted dense Gauss-Newton (LM-damped) alignment of the current RGB-D
frame against the map rendered at the predicted pose, coarse to fine.

Classic DVO / KinectFusion-style analytic Gauss-Newton rather than autograd through the
rasteriser: the map is rendered ONCE per frame at the constant-velocity prediction; each current
pixel u with depth D_t(u) is back-projected, moved by the incremental transform T (current camera
-> render camera), projected, and the render's colour / depth and their image gradients are
sampled there. Residuals (normalised by sigma_I, sigma_D):

    r_I = a I_t(u) + b - I_r(pi(X'))          (affine exposure a, b solved jointly)
    r_D = D_r(pi(X')) - X'_z                   (only where the render is opaque)

Jacobians wrt a left perturbation xi = (rho, phi) of T (geometry.py convention):
dX'/dxi = [I, -[X']_x]. Per-pixel weights: (1 - p_t) w_t (the paper's omega~_t) x robust weight
(``tracking.robust_kernel``, Cauchy by default) x validity.
The tracked camera-to-world pose is T_pred_c2w @ T.

``align_window`` uses the same residuals between the keyframes of the mapping window, to align
their poses jointly before a keyframe is mapped.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import Enum

import torch
import torch.nn.functional as F
from torch import Tensor

from mope.geometry import se3_exp
from mope.slam.config import TrackingConfig


class TrackingState(Enum):
    """How a frame's pose was obtained (``System`` tells them apart; ORB-SLAM2's
    eTrackingState)."""

    FIRST = "first"
    """The first frame with depth: it starts the map at the predicted pose, untracked."""
    OK = "ok"
    SUSPECT = "suspect"
    """Tracked, but the residual stays far above the running median after the retry."""
    LOST = "lost"
    """The alignment failed; the pose is the prediction."""
    NO_DEPTH = "no depth"
    """No depth within the working range: nothing to track or map with (counted as lost)."""

    @property
    def lost(self) -> bool:
        return self in (TrackingState.LOST, TrackingState.NO_DEPTH)


@dataclass
class TrackResult:
    pose_c2w: Tensor
    """(4,4) float64 tracked camera-to-world pose (the prediction when ``lost``)."""
    lost: bool
    reason: str
    residual: float
    """Final weighted mean squared normalised residual."""
    valid_fraction: float
    exposure: tuple[float, float]
    iterations: int
    info: dict = field(default_factory=dict)
    high_residual: bool = False
    """The residual is far above the running median (``max_residual_ratio``): the caller may try
    a second alignment from another starting pose (``System`` retries from the last pose)."""
    far_from_prediction: bool = False
    """The pose is far further from its prediction than recent frames' were (``max_jump_ratio``):
    the alignment may have settled in the wrong basin, so the caller may try again as well."""


def to_gray(rgb: Tensor) -> Tensor:
    """(H,W,3) -> (H,W) luma (ITU-R 601)."""
    return rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114


def _gradients(img: Tensor) -> tuple[Tensor, Tensor]:
    """Central differences (H,W) -> (gx, gy) in units per pixel, zero on the border.
    (Written out: a 3-line difference is clearer than a kornia kernel-normalisation flag.)"""
    gx = torch.zeros_like(img)
    gy = torch.zeros_like(img)
    gx[:, 1:-1] = 0.5 * (img[:, 2:] - img[:, :-2])
    gy[1:-1, :] = 0.5 * (img[2:, :] - img[:-2, :])
    return gx, gy


def _pool(x: Tensor) -> Tensor:
    return F.avg_pool2d(x[None, None], 2)[0, 0]


def _pool_valid(value: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """2x2 average of ``value`` over its valid entries; a coarse pixel is valid if any was."""
    v = valid.to(value.dtype)
    s = _pool(value * v)
    n = _pool(v)
    return torch.where(n > 0, s / n.clamp_min(1e-12), torch.zeros_like(s)), n > 0


def _min_pool3(x: Tensor) -> Tensor:
    """3x3 erosion of a (H,W) map (keeps only pixels whose neighbourhood is valid)."""
    return -F.max_pool2d(-x[None, None], 3, stride=1, padding=1)[0, 0]


@dataclass
class _Frame:
    """The current frame's pixels that can give a residual at one pyramid level (depth > 0 and
    weight > 0): constant over the iterations, and shared by every reference."""

    hw: tuple[int, int]
    K: Tensor  # (3,3) at this level
    X: Tensor  # (3,N) back-projected at the pixel centres, current camera (one row per axis)
    gray: Tensor  # (N,)
    weight: Tensor  # (N,) (1 - p) w
    sigma_d: Tensor  # (N,) the measured depth's noise sigma_D(z) (constant in xi)


@dataclass
class _Level:
    """One pyramid level of one alignment: the current frame against one reference."""

    frame: _Frame
    maps: Tensor
    """(1, C, h, w) the reference, sampled where a frame pixel projects: gray, its gradients gx,
    gy, photometric validity, depth validity, then the geometric residual's: for "depth" the
    depth and its gradients dgx, dgy; for "point_to_plane" the point (3) and unit normal (3)."""


def _n_levels(width: int, cfg: TrackingConfig) -> int:
    """How many pyramid levels an image this wide gets (``pyramid_levels``, ``min_level_width``)."""
    n = 1
    while n < cfg.pyramid_levels and (width >> n) >= cfg.min_level_width:
        n += 1
    return n


def _frame_levels(gray, depth, weight, K, n_levels: int, cfg: TrackingConfig) -> list[_Frame]:
    """The current frame (H,W each, depth 0 = invalid) at n_levels resolutions, finest first."""
    out = []
    valid_d = depth > 0
    for lvl in range(n_levels):
        if lvl > 0:
            gray, weight = _pool(gray), _pool(weight)
            depth, valid_d = _pool_valid(depth, valid_d)
            K = K.clone()
            K[:2] *= 0.5
        d = depth * valid_d
        H, W = d.shape
        idx = ((d > 0) & (weight > 0)).reshape(-1).nonzero()[:, 0]
        v = torch.div(idx, W, rounding_mode="floor")
        u = idx - v * W
        z = d.reshape(-1)[idx]
        X = torch.stack([((u + 0.5) - K[0, 2]) / K[0, 0] * z,
                         ((v + 0.5) - K[1, 2]) / K[1, 1] * z, z])
        out.append(_Frame((H, W), K, X, gray.reshape(-1)[idx], weight.reshape(-1)[idx],
                          cfg.sigma_depth * z.clamp_min(0.5) ** 2))
    return out


def _reference_maps(r_gray, r_depth, r_alpha, K, n_levels: int,
                    cfg: TrackingConfig) -> list[Tensor]:
    """A reference (render or keyframe: gray, depth, alpha (H,W)) at n_levels resolutions,
    finest first, as (1, C, h, w) maps (``_Level.maps``)."""
    out = []
    r_valid = r_alpha > cfg.alpha_valid
    r_dvalid = r_valid & (r_depth > 0)
    for lvl in range(n_levels):
        if lvl > 0:
            r_gray = _pool(r_gray)
            r_depth, r_dvalid = _pool_valid(r_depth, r_dvalid)
            r_valid = _pool(r_valid.to(r_gray.dtype)) > 0.99
            K = K.clone()
            K[:2] *= 0.5
        gx, gy = _gradients(r_gray)
        dgx, dgy = _gradients(r_depth)
        # no depth residual across depth discontinuities (silhouettes blend fore/background)
        smooth = (dgx.abs() + dgy.abs()) < cfg.depth_edge_rel * r_depth.clamp_min(1e-3)
        dv = _border_off(_min_pool3((r_dvalid & smooth).to(r_gray.dtype)))
        pv = _border_off(_min_pool3(r_valid.to(r_gray.dtype)))
        if cfg.depth_residual == "point_to_plane":
            geometry = list(torch.cat(_points_normals(r_depth, K)))
        else:
            geometry = [r_depth, dgx, dgy]
        out.append(torch.stack([r_gray, gx, gy, pv, dv, *geometry])[None])
    return out


def _levels(frames: list[_Frame], maps: list[Tensor]) -> list[_Level]:
    """The frame and a reference's maps, both finest first, paired level by level from the
    finest (as many levels as the shorter has), coarsest first as ``align`` runs them."""
    return [_Level(f, m) for f, m in zip(frames, maps)][::-1]


def _build_pyramid(gray, depth, weight, r_gray, r_depth, r_alpha, K,
                   cfg: TrackingConfig) -> list[_Level]:
    """The current frame and a reference (all (H,W)) as pyramid levels, coarsest first."""
    n = _n_levels(gray.shape[1], cfg)
    return _levels(_frame_levels(gray, depth, weight, K, n, cfg),
                   _reference_maps(r_gray, r_depth, r_alpha, K, n, cfg))


def _border_off(valid: Tensor) -> Tensor:
    """A (H,W) validity map with its 1-pixel image border cleared: the central differences
    (image gradients, normals) are zero there, so no residual may be linearised with them."""
    out = valid.clone()
    out[0, :] = out[-1, :] = 0
    out[:, 0] = out[:, -1] = 0
    return out


def _points_normals(depth: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Back-projected points (3,H,W) of a depth map (H,W) at pixel centres, and unit normals
    (3,H,W) from the cross product of their central differences, oriented toward the camera
    (zero on the border and where a neighbour has no depth)."""
    H, W = depth.shape
    v, u = torch.meshgrid(torch.arange(H, device=depth.device, dtype=depth.dtype) + 0.5,
                          torch.arange(W, device=depth.device, dtype=depth.dtype) + 0.5,
                          indexing="ij")
    pts = torch.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth])
    du = torch.zeros_like(pts)
    dv = torch.zeros_like(pts)
    du[:, :, 1:-1] = pts[:, :, 2:] - pts[:, :, :-2]
    dv[:, 1:-1, :] = pts[:, 2:, :] - pts[:, :-2, :]
    n = torch.cross(du, dv, dim=0)
    n = n * torch.where(n[2] > 0, -1.0, 1.0)  # toward the camera (negative z)
    ok = (depth > 0).to(depth.dtype)
    ok = _min_pool3(ok) > 0
    n = torch.where(ok, n / n.norm(dim=0).clamp_min(1e-12), torch.zeros_like(n))
    return pts, n


def _sample(maps: Tensor, uv: Tensor) -> Tensor:
    """Bilinear sample (1,C,H,W) at pixel coordinates uv (N,2) (centres at +0.5) -> (C,N);
    outside the image gives 0."""
    H, W = maps.shape[-2:]
    grid = torch.stack([2 * uv[:, 0] / W - 1, 2 * uv[:, 1] / H - 1], -1)[None, None]
    return F.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros",
                         align_corners=False)[0, :, 0]


def robust_weight(r: Tensor, k: float, kernel: str = "cauchy") -> Tensor:
    """IRLS weight rho'(r)/r of a normalised residual r (N,) for scale k > 0 -> (N,) in (0, 1].
    cauchy: 1 / (1 + (r/k)^2); huber: 1 for |r| <= k, else k / |r|."""
    if kernel == "cauchy":
        return 1.0 / (1.0 + (r / k) ** 2)
    if kernel == "huber":
        a = r.abs()
        return torch.where(a <= k, torch.ones_like(a), k / a.clamp_min(1e-12))
    raise ValueError(f"tracking.robust_kernel must be 'cauchy' or 'huber', got {kernel!r}")


def _normal_equations(lvl: _Level, T: Tensor, ab: Tensor, cfg: TrackingConfig):
    """Build H (8,8), g (8,), chi2, total weight, #valid for the current estimate."""
    res = _residuals(lvl, T, ab, cfg)
    if res is None:
        return None
    J, r, w, n_valid = res
    Jt = J.T  # (8, 2N) contiguous, as _residuals builds it
    Jw = Jt * w
    return (Jw @ J).double(), (Jw @ r).double(), float((w * r * r).sum()), float(w.sum()), \
        n_valid


def _residuals(lvl: _Level, T: Tensor, ab: Tensor, cfg: TrackingConfig):
    """Stacked normalised residuals of one level at the estimate (T (4,4), ab (2,)): J (2N,8)
    (d r / d (xi, a, b), xi a left perturbation of T; the transposed view of a contiguous
    (8, 2N)), r (2N,), IRLS weights w (2N,), #valid
    pixels; photometric rows first, then geometric. None when no pixel has depth and weight."""
    fr = lvl.frame
    if fr.X.shape[1] == 0:
        return None
    H_img, W_img = fr.hw
    K = fr.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # (3,3) @ (3,N): BLAS is fast this way round, not as (N,3) @ (3,3)
    Xp = torch.addmm(T[:3, 3:], T[:3, :3], fr.X)
    x, y, zp = Xp.unbind(0)
    front = zp > 1e-3
    zs = torch.where(front, zp, torch.ones_like(zp))
    uv = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    s = _sample(lvl.maps, uv)
    inside = front & (uv[:, 0] >= 0.5) & (uv[:, 0] <= W_img - 0.5) & (uv[:, 1] >= 0.5) & \
        (uv[:, 1] <= H_img - 0.5)
    valid_I = inside & (s[3] > 0.999)
    valid_D = inside & (s[4] > 0.999)
    N = x.shape[0]

    # dX'/dxi = [I, -[X']x] and d pi / d X' = [[fx/z', 0, -fx x'/z'^2], [0, fy/z', -fy y'/z'^2]];
    # written per column (N,) rather than as (N,2,3) products: the tracker's hot loop
    iz = 1.0 / zs
    du0, du2 = fx * iz, -fx * x * iz * iz
    dv1, dv2 = fy * iz, -fy * y * iz * iz

    def chain(r0: Tensor, r1: Tensor, r2: Tensor) -> list[Tensor]:  # d/dX' -> 6 x d/dxi
        # row . (-[X']x phi) = (X' x row) . phi
        return [r0, r1, r2, y * r2 - zp * r1, zp * r0 - x * r2, x * r1 - y * r0]

    gx, gy = s[1], s[2]  # d I_r / dX' = (gx, gy) d pi / dX'
    JI = chain(-(gx * du0), -(gy * dv1), -(gx * du2 + gy * dv2))
    if cfg.depth_residual == "point_to_plane":
        # r_D = n . (X' - P) with the render's point P and normal n where X' projects (both held
        # fixed in the Jacobian, as in ICP): dr/dX' = n
        nrm = s[8:11]
        length = nrm.norm(dim=0)
        # an interpolated normal shorter than 1 mixes in a missing one (border, hole) or
        # normals of a crease: no plane to measure against there
        valid_D = valid_D & (length > 0.99)
        nrm = nrm / length.clamp_min(1e-12)
        JD = chain(*nrm)
    else:  # r_D = D_r(pi(X')) - z' along the ray
        JD = chain(s[6] * du0, s[7] * dv1, s[6] * du2 + s[7] * dv2 - 1)

    sI = cfg.sigma_photo
    sD = fr.sigma_d
    a, b = ab[0], ab[1]
    Ic = fr.gray
    # J built as its transpose (8, 2N), one contiguous row segment per column: far cheaper to
    # fill and to multiply than a (2N, 8) array interleaved column by column
    Jt = torch.empty(8, 2 * N, dtype=x.dtype, device=x.device)
    ie = torch.ones_like(Ic) if cfg.exposure else torch.zeros_like(Ic)
    for i, c in enumerate(JI + [Ic * ie, ie]):
        torch.div(c, sI, out=Jt[i, :N])
    for i, c in enumerate(JD):
        torch.div(c, sD, out=Jt[i, N:])
    Jt[6:, N:] = 0  # the depth rows do not see the exposure
    r = torch.empty(2 * N, dtype=x.dtype, device=x.device)
    w = torch.empty_like(r)
    rI = (a * Ic + b - s[0]) / sI
    if cfg.depth_residual == "point_to_plane":
        rD = (nrm * (Xp - s[5:8])).sum(0) / sD
    else:
        rD = (s[5] - zp) / sD
    k, kern = cfg.robust_scale, cfg.robust_kernel
    torch.mul(fr.weight * valid_I, robust_weight(rI, k, kern), out=w[:N])
    torch.mul(cfg.depth_weight * fr.weight * valid_D, robust_weight(rD, k, kern), out=w[N:])
    zero = torch.zeros((), dtype=x.dtype, device=x.device)
    torch.where(valid_I, rI, zero, out=r[:N])
    torch.where(valid_D, rD, zero, out=r[N:])
    return Jt.T, r, w, int((valid_I | valid_D).sum())


def _solve(Hn: Tensor, gn: Tensor, ab: Tensor, lam: float, cfg: TrackingConfig) -> Tensor | None:
    """LM step of the normalised 8x8 system (exposure prior toward a = 1, b = 0)."""
    A = Hn + lam * torch.diag(torch.diag(Hn).clamp_min(1e-9))
    gn = gn.clone()
    A[6, 6] += cfg.exposure_prior
    A[7, 7] += cfg.exposure_prior
    gn[6] += cfg.exposure_prior * (ab[0] - 1)
    gn[7] += cfg.exposure_prior * ab[1]
    if not cfg.exposure:
        A[6:, :] = 0
        A[:, 6:] = 0
        A[6, 6] = A[7, 7] = 1
        gn[6:] = 0
    try:
        delta = -torch.linalg.solve(A, gn)
    except RuntimeError:
        return None
    return delta if bool(torch.isfinite(delta).all()) else None


@dataclass
class KeyframeReference:
    """A recent keyframe's own image as a further reference of the alignment (its colour in the
    map's brightness, its measured depth), beside the map's render.

    gray, depth (H,W) at the tracking resolution (depth 0 = invalid); valid (H,W) bool: pixels
    that may be compared (depth, and static in the keyframe's posterior); ref_to_kf (4,4):
    render-camera -> keyframe-camera, inv(T_kf) T_ref.
    """

    gray: Tensor
    depth: Tensor
    valid: Tensor
    ref_to_kf: Tensor
    key: int | None = None
    """The keyframe's identity (its frame index): ``Tracker`` keeps the reference's maps under it
    from frame to frame, as a keyframe's images do not change; None builds them per call."""
    maps: list[Tensor] | None = None
    """Its ``keyframe_maps``, when already built."""


def keyframe_maps(kref: KeyframeReference, K: Tensor, n_levels: int,
                  cfg: TrackingConfig) -> list[Tensor]:
    """A keyframe reference's maps (``_Level.maps``) at its finest n_levels, finest first, K
    (3,3) float32 at its resolution: its valid depth below ``depth_max``."""
    f32 = torch.float32
    kd = kref.depth.detach()
    kd = torch.where(kref.valid & (kd < cfg.depth_max), kd, torch.zeros_like(kd))
    return _reference_maps(kref.gray.detach().to(f32), kd.to(f32), kref.valid.to(f32), K,
                           n_levels, cfg)


def adjoint8(A: Tensor) -> Tensor:
    """(8,8): the SE(3) adjoint of A (4,4) on the pose block, ordered (v, omega) as the
    tracker's increments, and the identity on the exposure (a, b). A exp(xi) = exp(Ad xi) A,
    so a residual's Jacobian J wrt the left increment of A T is J Ad wrt that of T."""
    R, t = A[:3, :3], A[:3, 3]
    tx = torch.zeros(3, 3, dtype=A.dtype, device=A.device)
    tx[0, 1], tx[0, 2], tx[1, 2] = -t[2], t[1], -t[0]
    tx = tx - tx.T
    Ad = torch.eye(8, dtype=A.dtype, device=A.device)
    Ad[:3, :3], Ad[:3, 3:6], Ad[3:6, 3:6] = R, tx @ R, R
    return Ad


def align(gray: Tensor, depth: Tensor, weight: Tensor, r_gray: Tensor, r_depth: Tensor,
          r_alpha: Tensor, K: Tensor, cfg: TrackingConfig,
          keyframes: Sequence[KeyframeReference] = ()) -> tuple[Tensor, Tensor, dict]:
    """Dense alignment of the current frame to a render.

    Args: gray, depth, weight (H,W) current frame (depth 0 = invalid; weight = (1-p) w);
    r_gray, r_depth, r_alpha (H,W) render at the reference pose; K (3,3) at (H,W); keyframes:
    further references (recent keyframes) whose residuals, each weighted by
    ``cfg.keyframe_weight``, enter the same normal equations (through ``adjoint8``).
    Returns: T (4,4) float64 current-camera -> render-camera, (a, b) exposure, info dict
    (chi2 = weighted mean squared normalised residual, valid = #valid residual pixels at the
    finest level, iterations).
    """
    dev = gray.device
    f32 = torch.float32
    gray, depth, weight = gray.detach(), depth.detach(), weight.detach()
    r_gray, r_depth, r_alpha = r_gray.detach(), r_depth.detach(), r_alpha.detach()
    depth = torch.where((depth > 0) & (depth < cfg.depth_max), depth, torch.zeros_like(depth))
    K = K.detach().to(dev, f32)
    n = _n_levels(gray.shape[1], cfg)
    frames = _frame_levels(gray.to(f32), depth.to(f32), weight.to(f32), K, n, cfg)
    levels = _levels(frames, _reference_maps(r_gray.to(f32), r_depth.to(f32), r_alpha.to(f32),
                                             K, n, cfg))
    if keyframes and cfg.keyframe_weight > 0:
        # the finest keyframe_levels only: the coarse levels find the basin, which the map's
        # render gives as well; a keyframe corrects a sub-pixel bias (and costs as much again)
        n_kf = min(cfg.keyframe_levels, n)
        # the same frame pixels for every keyframe, their weight scaled by the term's
        kf_frames = [replace(f, weight=f.weight * cfg.keyframe_weight) for f in frames[:n_kf]]
        terms = []  # per keyframe: its levels (finest n_kf), render -> keyframe A, Ad(A)
        for kref in keyframes:
            kf_maps = kref.maps if kref.maps is not None else keyframe_maps(kref, K, n_kf, cfg)
            kf_levels = _levels(kf_frames, kf_maps)
            A = kref.ref_to_kf.to(dev, torch.float64)
            terms.append((kf_levels, A, adjoint8(A)))
        first_kf = len(levels) - n_kf

        def equations(li: int, T: Tensor, ab: Tensor):
            ne = _normal_equations(levels[li], T, ab, cfg)
            if li < first_kf or ne is None:
                return ne, ne
            Hm, g, chi2, wsum, n_valid = ne
            for kf_levels, A, Ad in terms:
                ne_k = _normal_equations(kf_levels[li - first_kf], (A @ T.double()).to(f32),
                                         ab, cfg)
                if ne_k is not None:
                    Hm, g = Hm + Ad.T @ ne_k[0] @ Ad, g + Ad.T @ ne_k[1]
                    chi2, wsum = chi2 + ne_k[2], wsum + ne_k[3]
            return (Hm, g, chi2, wsum, n_valid), ne
    else:
        def equations(li: int, T: Tensor, ab: Tensor):
            ne = _normal_equations(levels[li], T, ab, cfg)
            return ne, ne
    T = torch.eye(4, dtype=torch.float64, device=dev)
    ab = torch.tensor([1.0, 0.0], dtype=torch.float64, device=dev)
    iters = list(cfg.iterations)[-len(levels):] if len(levels) <= len(cfg.iterations) else \
        [cfg.iterations[0]] * (len(levels) - len(cfg.iterations)) + list(cfg.iterations)
    total_it = 0
    # per level: the equations at (T, ab) with every reference, and the map's render alone
    for li in range(len(levels)):
        ne, ne_map = equations(li, T.to(f32), ab.to(f32))
        lam = cfg.lm_damping
        for _ in range(iters[li]):
            if ne is None:
                break
            Hm, g, chi2, wsum, n_valid = ne
            if wsum <= 0 or n_valid < 12:
                break
            delta = _solve(Hm / wsum, g / wsum, ab, lam, cfg)
            if delta is None:
                break
            T_new = se3_exp(delta[:6]) @ T
            ab_new = ab + delta[6:]
            ne_new, ne_map_new = equations(li, T_new.to(f32), ab_new.to(f32))
            total_it += 1
            # Levenberg-Marquardt: accept only steps that lower the mean weighted residual
            if ne_new is not None and ne_new[3] > 0 and ne_new[2] / ne_new[3] <= chi2 / wsum:
                T, ab, ne, ne_map = T_new, ab_new, ne_new, ne_map_new
                lam = max(lam * 0.3, 1e-7)
                if float(delta[:6].norm()) < cfg.convergence_eps:
                    break
            else:
                lam *= 10.0
                if lam > 1e4:
                    break
    # the final residual: the finest level's at (T, ab), of the map's render alone (the
    # divergence tests and the retry compare it across frames and hypotheses, and it is defined
    # whether or not a keyframe term was used)
    info = {"chi2": float("inf"), "valid": 0, "iterations": total_it}
    if ne_map is not None:
        _, _, chi2, wsum, n_valid = ne_map
        info = {"chi2": chi2 / max(wsum, 1e-12), "valid": n_valid, "iterations": total_it}
    return T, ab, info


@dataclass
class WindowView:
    """One keyframe of a joint window alignment (``align_window``), at one resolution.

    gray, depth (H,W) its image in the map's brightness and its depth (0 = invalid); weight
    (H,W) its pixels' weight as a source, (1 - p) w; valid (H,W) bool: pixels other views may be
    compared against (depth, and static); pose_c2w (4,4) its current estimate.
    """

    gray: Tensor
    depth: Tensor
    weight: Tensor
    valid: Tensor
    pose_c2w: Tensor


def align_window(views: Sequence[WindowView], K: Tensor, cfg: TrackingConfig, fixed: int = 1,
                 iterations: int = 4, span: int = 2, stride: int = 1
                 ) -> tuple[list[Tensor], dict]:
    """Joint refinement of the poses of a window of keyframes on their pairwise residuals: every
    view i's pixels against every view j's image and depth with 0 < |i - j| <= span, the
    tracker's photometric and depth residuals (``_residuals``, its weights, sigmas and robust
    kernel; the exposure held at (1, 0), as keyframes are stored in the map's brightness).

    The first ``fixed`` views hold the gauge. Increments are left perturbations in the world,
    P_i <- exp(xi_i) P_i, so the pair's transform T_ij = P_j^-1 P_i moves by
    Ad(P_j^-1) (xi_i - xi_j) (``adjoint8``). LM on the stacked 6(n - fixed) system at the full
    resolution (the poses start within a few mm of their optimum), steps kept only when the
    mean weighted residual falls. A view's own pixels enter on a grid of this ``stride`` (its
    image and depth, as a reference, at full resolution): the pairs cost stride^2 less, and
    neighbouring pixels add little information.

    Args: views (n,); K (3,3) at the views' resolution. Returns the poses (n) (4,4) float64 (the
    inputs where no step was kept) and an info dict (chi2 before / after, iterations kept).
    """
    n = len(views)
    dev = views[0].gray.device
    poses = [v.pose_c2w.detach().to(dev, torch.float64) for v in views]
    info = {"chi2_before": float("nan"), "chi2_after": float("nan"), "iterations": 0}
    free = n - fixed
    if free <= 0:
        return poses, info
    f32 = torch.float32
    cfg = replace(cfg, exposure=False)
    K = K.detach().to(dev, f32)
    frames, maps = [], []
    for v in views:
        d = torch.where((v.depth > 0) & (v.depth < cfg.depth_max), v.depth,
                        torch.zeros_like(v.depth)).to(f32)
        w = v.weight.to(f32)
        if stride > 1:
            grid = torch.zeros_like(w)
            grid[stride // 2::stride, stride // 2::stride] = 1
            w = w * grid
        frames.append(_frame_levels(v.gray.to(f32), d, w, K, 1, cfg)[0])
        dv = torch.where(v.valid, d, torch.zeros_like(d))
        maps.append(_reference_maps(v.gray.to(f32), dv, v.valid.to(f32), K, 1, cfg)[0])
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j and abs(i - j) <= span
             and (i >= fixed or j >= fixed)]
    ab = torch.tensor([1.0, 0.0], dtype=f32, device=dev)

    def system(ps: list[Tensor]):
        H = torch.zeros(6 * free, 6 * free, dtype=torch.float64, device=dev)
        g = torch.zeros(6 * free, dtype=torch.float64, device=dev)
        chi2 = wsum = 0.0
        for i, j in pairs:
            inv_j = torch.linalg.inv(ps[j])
            ne = _normal_equations(_Level(frames[i], maps[j]), (inv_j @ ps[i]).to(f32), ab, cfg)
            if ne is None:
                continue
            A = adjoint8(inv_j)[:6, :6]
            Hp, gp = A.T @ ne[0][:6, :6] @ A, A.T @ ne[1][:6]
            chi2, wsum = chi2 + ne[2], wsum + ne[3]
            for a, sa in ((i, 1.0), (j, -1.0)):
                if a < fixed:
                    continue
                ra = slice(6 * (a - fixed), 6 * (a - fixed + 1))
                g[ra] += sa * gp
                for b, sb in ((i, 1.0), (j, -1.0)):
                    if b >= fixed:
                        rb = slice(6 * (b - fixed), 6 * (b - fixed + 1))
                        H[ra, rb] += sa * sb * Hp
        return H, g, chi2, wsum

    H, g, chi2, wsum = system(poses)
    if wsum <= 0:
        return poses, info
    info["chi2_before"] = info["chi2_after"] = chi2 / wsum
    lam = cfg.lm_damping
    for _ in range(iterations):
        A = H / wsum + lam * torch.diag(torch.diag(H / wsum).clamp_min(1e-9))
        try:
            delta = -torch.linalg.solve(A, g / wsum)
        except RuntimeError:
            break
        if not bool(torch.isfinite(delta).all()):
            break
        new = poses[:fixed] + [se3_exp(delta[6 * k:6 * k + 6]) @ poses[fixed + k]
                               for k in range(free)]
        H_n, g_n, chi2_n, wsum_n = system(new)
        if wsum_n > 0 and chi2_n / wsum_n <= chi2 / wsum:
            poses, H, g, chi2, wsum = new, H_n, g_n, chi2_n, wsum_n
            info["iterations"] += 1
            lam = max(lam * 0.3, 1e-7)
            if float(delta.norm()) < cfg.convergence_eps:
                break
        else:
            lam *= 10.0
            if lam > 1e4:
                break
    info["chi2_after"] = chi2 / wsum
    return poses, info


class Tracker:
    """Holds the running residual statistics used for divergence detection."""

    def __init__(self, cfg: TrackingConfig) -> None:
        self.cfg = cfg
        self.history: list[float] = []
        self.consecutive_lost = 0
        self.jumps: list[float] = []  # committed poses' distances (m) from their predictions
        self._kf_maps: dict[int, list[Tensor]] = {}  # keyframe key -> its maps (last call's)

    def track(self, rgb: Tensor, depth: Tensor, weight: Tensor, render_rgb: Tensor,
              render_depth: Tensor, render_alpha: Tensor, K: Tensor, pose_pred_c2w: Tensor,
              keyframes: Sequence[KeyframeReference] = ()) -> TrackResult:
        """Track frame t against the render at the predicted pose. rgb (H,W,3), depth (H,W),
        weight (H,W) = (1-p_t) w_t, render_* at ``pose_pred_c2w`` (4,4). Divergence (non-finite
        solution, too few valid pixels, pose jump) returns the prediction with ``lost=True``;
        after ``max_lost_frames`` lost frames in a row the pose-jump test is waived (recovery).
        A residual far above the running median only sets ``high_residual``. Call ``commit``
        with the result the caller keeps."""
        cfg = self.cfg
        # un-premultiply: where alpha < 1 the render's colour is darkened by the missing mass
        a = render_alpha.detach()
        r_rgb = torch.where(a[..., None] > 1e-3, render_rgb.detach() / a.clamp_min(1e-3)[..., None],
                            torch.zeros_like(render_rgb))
        T, ab, info = align(to_gray(rgb), depth, weight, to_gray(r_rgb.clamp(0, 1)), render_depth,
                            render_alpha, K, cfg, self._with_maps(keyframes, K, depth))
        pose = pose_pred_c2w.to(torch.float64) @ T
        H, W = depth.shape
        frac = info["valid"] / float(H * W)
        jump_t = float(T[:3, 3].norm())
        cos = float(((torch.trace(T[:3, :3]) - 1) / 2).clamp(-1, 1))
        jump_r = math.degrees(math.acos(cos))
        med = float(torch.tensor(self.history).median()) if len(self.history) >= 3 else None
        reason = ""
        recovering = self.consecutive_lost >= cfg.max_lost_frames
        if not math.isfinite(info["chi2"]) or not torch.isfinite(T).all():
            reason = "non-finite solution"
        elif frac < cfg.min_valid_fraction:
            reason = f"too few valid pixels ({frac:.1%})"
        elif (jump_t > cfg.max_translation_jump or jump_r > cfg.max_rotation_jump_deg) \
                and not recovering:
            reason = f"pose jump {jump_t * 100:.1f} cm / {jump_r:.1f} deg vs prediction"
        lost = bool(reason)
        high = (not lost and med is not None and info["chi2"] > cfg.max_residual_ratio * med)
        # an alignment that settled in a wrong basin near the prediction can keep a normal
        # residual; its distance from the prediction shows it (docs/decisions.md)
        jump_med = float(torch.tensor(self.jumps).median()) \
            if cfg.max_jump_ratio > 0 and len(self.jumps) >= 5 else None
        far = not lost and jump_med is not None and jump_t > cfg.max_jump_ratio * jump_med
        if high:
            reason = f"high residual {info['chi2']:.3g} > {cfg.max_residual_ratio} x median {med:.3g}"
        elif far:
            reason = (f"{jump_t * 100:.2f} cm from the prediction > {cfg.max_jump_ratio} x median "
                      f"{jump_med * 100:.2f} cm")
        elif not lost and recovering:
            reason = f"recovered after {self.consecutive_lost} lost frames"
        return TrackResult(pose_pred_c2w.to(torch.float64).clone() if lost else pose, lost, reason,
                           info["chi2"], frac, (float(ab[0]), float(ab[1])), info["iterations"],
                           {"jump_t": jump_t, "jump_r_deg": jump_r}, high, far)

    def _with_maps(self, keyframes: Sequence[KeyframeReference], K: Tensor,
                   depth: Tensor) -> list[KeyframeReference]:
        """The keyframes with their maps, built once per keyframe key and kept while that
        keyframe is still a reference (the maps cost about as much as one residual pass)."""
        if not keyframes or self.cfg.keyframe_weight <= 0:
            return list(keyframes)
        n_kf = min(self.cfg.keyframe_levels, _n_levels(depth.shape[1], self.cfg))
        K = K.detach().to(depth.device, torch.float32)  # as ``align`` takes it
        kept, out = {}, []
        for kref in keyframes:
            if kref.key is None or kref.maps is not None:
                out.append(kref)
                continue
            maps = self._kf_maps.get(kref.key)
            if maps is None:
                maps = keyframe_maps(kref, K, n_kf, self.cfg)
            kept[kref.key] = maps
            out.append(replace(kref, maps=maps))
        self._kf_maps = kept
        return out

    def commit(self, result: TrackResult) -> None:
        """Record the result the caller keeps: its residual enters the running median (so the
        median follows the scene) unless it is lost; lost results count toward recovery."""
        if result.lost:
            self.consecutive_lost += 1
            return
        self.consecutive_lost = 0
        self.history.append(result.residual)
        self.history = self.history[-self.cfg.residual_history:]
        if "jump_t" in result.info:
            self.jumps.append(float(result.info["jump_t"]))
            self.jumps = self.jumps[-self.cfg.residual_history:]

    def state_dict(self) -> dict:
        """The running statistics (residual history, distances from the prediction, lost frames
        in a row), for a checkpoint."""
        return {"history": list(self.history), "jumps": list(self.jumps),
                "consecutive_lost": self.consecutive_lost}

    def load_state_dict(self, d: dict) -> None:
        self.history = [float(x) for x in d["history"]]
        self.jumps = [float(x) for x in d.get("jumps", [])]
        self.consecutive_lost = int(d["consecutive_lost"])
