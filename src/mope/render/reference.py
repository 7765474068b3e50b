"""The ``reference`` backend: a short, dense, obviously correct pure-PyTorch rasteriser.

Every pixel is composited against every Gaussian (P x N tensors), so it is only for small scenes
(tests: 64x48 images, a few hundred Gaussians). It follows the same rules as the cpu and cuda
backends (gsplat's): EWA projection with 0.3 px dilation, opacity-aware extents (gsplat 1.5.3), 16x16 tiles,
depth order, alpha clamped to 0.999, contributions under 1/255 skipped, stop when the
transmittance would fall to 1e-4. Gradients come from torch autograd; works in float32 and float64.
"""

from __future__ import annotations

import torch
from torch import Tensor

from mope.geometry import pixel_grid, quat_to_rotmat

TILE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.999
T_MIN = 1e-4


def project_gaussians(means: Tensor, quats: Tensor, log_scales: Tensor, opacity: Tensor,
                      viewmat: Tensor, K: Tensor, width: int, height: int, near_plane: float,
                      far_plane: float, eps2d: float = 0.3):
    """EWA projection (gsplat 1.5.3's rules).

    Returns mean2d (N,2), conic (N,3) = (a, b, c) of the inverse 2D covariance, z (N,),
    extents (N,2) int per-axis pixel half-extents (0 = culled), cov2d (N,2,2).
    """
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = means @ R.T + t
    x, y, z = pc.unbind(-1)
    valid = (z >= near_plane) & (z <= far_plane)
    zs = torch.where(valid, z, torch.ones_like(z))  # culled ones get a harmless stand-in
    M = quat_to_rotmat(quats) * torch.exp(log_scales)[:, None, :]
    cov_c = R @ (M @ M.transpose(-1, -2)) @ R.T
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    tx = zs * torch.clamp(x / zs, -(cx / fx + 0.3 * tan_x), (width - cx) / fx + 0.3 * tan_x)
    ty = zs * torch.clamp(y / zs, -(cy / fy + 0.3 * tan_y), (height - cy) / fy + 0.3 * tan_y)
    O = torch.zeros_like(zs)
    J = torch.stack([fx / zs, O, -fx * tx / zs**2, O, fy / zs, -fy * ty / zs**2], -1).reshape(-1, 2, 3)
    cov2d = J @ cov_c @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=means.dtype, device=means.device)
    a, b, c = cov2d[:, 0, 0], cov2d[:, 0, 1], cov2d[:, 1, 1]
    det = a * c - b * b
    det_s = torch.where(det > 0, det, torch.ones_like(det))
    conic = torch.stack([c / det_s, -b / det_s, a / det_s], -1)
    mean2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    with torch.no_grad():
        # opacity-aware extent: the box where alpha >= 1/255 can hold (at most 3.33 sigma)
        extend = torch.sqrt(2 * torch.log(torch.clamp(opacity / ALPHA_MIN, min=1.0))).clamp(max=3.33)
        rx, ry = torch.ceil(extend * torch.sqrt(a)), torch.ceil(extend * torch.sqrt(c))
        u, v = mean2d.unbind(-1)
        onscreen = (u + rx > 0) & (u - rx < width) & (v + ry > 0) & (v - ry < height)
        keep = valid & (det > 0) & (opacity >= ALPHA_MIN) & ((rx > 0) | (ry > 0)) & onscreen
        ext = torch.where(keep[:, None], torch.stack([rx, ry], -1).clamp(max=1e7),
                          torch.zeros_like(mean2d))  # (the cpu kernel's int-safe bound)
    return mean2d, conic, z, ext.to(torch.int32), cov2d


def rasterize_reference(means: Tensor, quats: Tensor, log_scales: Tensor, opacity_logits: Tensor,
                        colors: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int,
                        background: Tensor, near_plane: float, far_plane: float):
    """Returns (color (H,W,3), depth numerator sum w z (H,W), alpha (H,W), radii (N,))."""
    H, W, N = height, width, means.shape[0]
    opac = torch.sigmoid(opacity_logits)
    mean2d, conic, z, ext, _ = project_gaussians(means, quats, log_scales, opac, viewmat, K, W, H,
                                                 near_plane, far_plane)
    radius = ext.max(-1).values if N > 0 else torch.zeros(0, dtype=torch.int32, device=means.device)
    pix = pixel_grid(H, W, means.device, means.dtype).reshape(-1, 2)        # (P,2)
    d = mean2d[None, :, :] - pix[:, None, :]                                  # (P,N,2)
    dx, dy = d[..., 0], d[..., 1]
    sigma = 0.5 * (conic[:, 0] * dx**2 + conic[:, 2] * dy**2) + conic[:, 1] * dx * dy
    alpha = torch.clamp(opac * torch.exp(-sigma), max=ALPHA_MAX)
    with torch.no_grad():
        # the Gaussian is composited only in the tiles its extent box touches
        r = ext.to(means.dtype) / TILE
        t = mean2d.detach() / TILE
        tiles = (pix / TILE).floor()                                          # (P,2)
        in_tile = ((tiles[:, None, :] >= (t - r).floor()) & (tiles[:, None, :] < (t + r).ceil())).all(-1)
        ok = in_tile & (radius > 0)[None] & (sigma >= 0) & (alpha >= ALPHA_MIN)
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    order = torch.argsort(torch.where(radius > 0, z, torch.full_like(z, float("inf"))), stable=True)
    a = alpha[:, order]
    with torch.no_grad():
        # gsplat stops *before* the Gaussian that would bring T to <= 1e-4; T only decreases, so
        # the composited Gaussians are the prefix where the running product stays above T_MIN.
        included = torch.cumprod(1 - a, dim=1) > T_MIN
    a = torch.where(included, a, torch.zeros_like(a))
    trans = torch.cumprod(1 - a, dim=1)
    T_before = torch.cat([torch.ones_like(trans[:, :1]), trans[:, :-1]], dim=1)
    w = a * T_before                                                          # (P,N) sorted
    T_final = trans[:, -1] if N > 0 else torch.ones(H * W, dtype=means.dtype, device=means.device)
    color = w @ colors[order] + T_final[:, None] * background
    depth_num = w @ z[order]
    return color.reshape(H, W, 3), depth_num.reshape(H, W), (1 - T_final).reshape(H, W), radius
