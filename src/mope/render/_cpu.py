"""The ``cpu`` backend: builds (once, cached, see ``mope._native``) and calls the C++ kernel in
``csrc/rasterize.cpp``.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from mope import _native

_CSRC = Path(__file__).parent / "csrc"
_SOURCES = [_CSRC / "rasterize.cpp"]
_WHAT = "mope cpu rasteriser"
_module = None

#: 2D covariance dilation in pixels (gsplat's ``eps2d``), the low-pass filter of the EWA splat.
EPS2D = 0.3


def _cflags() -> list[str]:
    # No -ffast-math (it breaks NaN handling and the exact skip/stop comparisons).
    # -ffp-contract=off: forward and backward must take identical skip/stop decisions, so the
    # same expression must round the same way in vectorised and scalar loop tails.
    return [*_native.STRICT_CFLAGS, *_native.simd_cflags()]


def build_dir() -> Path:
    return _native.build_dir(_SOURCES, _cflags())


def load_extension():
    """Build (first call only, ~1 min) or load the cached C++ extension (a cached build loads
    without a compiler)."""
    global _module
    if _module is None:
        _module = _native.load_extension("mope_raster", _SOURCES, _cflags(), what=_WHAT)
    return _module


def usable() -> bool:
    """The kernel can be loaded: it is loaded, built for this torch already, or can be built."""
    return (_module is not None or _native.is_built("mope_raster", _SOURCES, _cflags())
            or _native.compiler() is not None)


class _Rasterize(torch.autograd.Function):
    """Autograd wrapper: forward and backward both run in C++."""

    @staticmethod
    def forward(ctx, means, quats, log_scales, opacity_logits, colors, viewmat, K, background,
                width, height, near_plane, far_plane):
        ext = load_extension()
        args = [t.detach().contiguous() for t in (means, quats, log_scales, opacity_logits, colors,
                                                  viewmat, K)]
        bg = background.detach().contiguous()
        color, depth_num, alpha, radii, gdata, offsets, ids, last, T_final = ext.forward(*args, width, height, bg, near_plane, far_plane, EPS2D)
        ctx.save_for_backward(*args[:4], args[5], args[6], bg, gdata, radii, offsets, ids, last,
                              T_final)
        ctx.cfg = (width, height, near_plane, far_plane)
        ctx.mark_non_differentiable(radii)
        return color, depth_num, alpha, radii

    @staticmethod
    def backward(ctx, g_color, g_depth_num, g_alpha, _g_radii):
        (means, quats, log_scales, opacity_logits, viewmat, K, bg, gdata, radii, offsets, ids,
         last, T_final) = ctx.saved_tensors
        width, height, near_plane, far_plane = ctx.cfg
        H, W = height, width
        z = means.new_zeros
        g_color = z(H, W, 3) if g_color is None else g_color.contiguous()
        g_depth_num = z(H, W) if g_depth_num is None else g_depth_num.contiguous()
        g_alpha = z(H, W) if g_alpha is None else g_alpha.contiguous()
        v_means, v_quats, v_ls, v_logit, v_colors, v_view = load_extension().backward(
            means, quats, log_scales, opacity_logits, viewmat, K, width, height, bg, near_plane,
            far_plane, EPS2D, gdata, radii, offsets, ids, last, T_final, g_color, g_depth_num,
            g_alpha)
        v_bg = None
        if ctx.needs_input_grad[7]:
            v_bg = (T_final[..., None] * g_color).sum((0, 1))
        return (v_means, v_quats, v_ls, v_logit, v_colors, v_view, None, v_bg, None, None, None,
                None)


def rasterize_cpu(means: Tensor, quats: Tensor, log_scales: Tensor, opacity_logits: Tensor,
                  colors: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int,
                  background: Tensor, near_plane: float, far_plane: float):
    """Returns (color (H,W,3), depth numerator sum w z (H,W), alpha (H,W), radii (N,))."""
    return _Rasterize.apply(means, quats, log_scales, opacity_logits, colors, viewmat, K,
                            background, int(width), int(height), float(near_plane),
                            float(far_plane))
