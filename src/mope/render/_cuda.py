"""The ``cuda`` backend: gsplat's ``rasterization`` with conventions converted to and from mope's.

gsplat takes exp'd scales, sigmoid'ed opacities, batched viewmats (C,4,4) and Ks (C,3,3); mope
takes log-scales and logits. Rendered in "RGB+D" mode (the depth channel is sum w z; mope divides
by alpha itself so that all backends use the same threshold).

Not run in this repository's CI (no GPU there); ``scripts/gpu_parity.py`` checks it against cpu.
"""

from __future__ import annotations

import torch
from torch import Tensor


def gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def rasterize_cuda(means: Tensor, quats: Tensor, log_scales: Tensor, opacity_logits: Tensor,
                   colors: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int,
                   background: Tensor, near_plane: float, far_plane: float):
    """Returns (color (H,W,3), depth numerator sum w z (H,W), alpha (H,W), radii (N,))."""
    from gsplat import rasterization

    opac = torch.sigmoid(opacity_logits)
    render, alphas, meta = rasterization(
        means, quats, torch.exp(log_scales), opac, colors, viewmat[None], K[None], width, height,
        near_plane=near_plane, far_plane=far_plane, radius_clip=0.0, eps2d=0.3, sh_degree=None,
        packed=False, tile_size=16, backgrounds=background[None], render_mode="RGB+D",
        rasterize_mode="classic", camera_model="pinhole")
    color, depth_num, alpha = render[0, ..., :3], render[0, ..., 3], alphas[0, ..., 0]
    radii = meta["radii"][0]
    if radii.dim() == 2:  # gsplat >= 1.5: per-axis extents
        radii = radii.max(-1).values
    return color, depth_num, alpha, radii.to(torch.int32)
