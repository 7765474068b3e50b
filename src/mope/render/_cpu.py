"""The ``cpu`` backend: builds (once, cached) and calls the C++ kernel in ``csrc/rasterize.cpp``.

The build directory is ``~/.cache/mope/torch_extensions/<hash>`` where the hash covers the sources,
the torch version and the compiler flags, so every process (pytest included) reuses one build.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import threading
from pathlib import Path

import torch
from torch import Tensor

_CSRC = Path(__file__).parent / "csrc"
_SOURCES = [_CSRC / "rasterize.cpp"]
_lock = threading.Lock()
_module = None

#: 2D covariance dilation in pixels (gsplat's ``eps2d``), the low-pass filter of the EWA splat.
EPS2D = 0.3


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def _cflags() -> list[str]:
    # No -march=native (a cached build must stay portable across the machines that share the
    # cache) and no -ffast-math (it breaks NaN handling and the exact skip/stop comparisons).
    # AVX2+FMA only when this CPU has them; they are part of the cache key.
    # -ffp-contract=off: forward and backward must take identical skip/stop decisions, so the
    # same expression must round the same way in vectorised and scalar loop tails.
    flags = ["-O3", "-ffp-contract=off", "-fno-math-errno"]
    if {"avx2", "fma"} <= _cpu_flags():
        flags += ["-mavx2", "-mfma"]
    return flags


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return name
    return None


def build_dir() -> Path:
    h = hashlib.sha256()
    for src in _SOURCES:
        h.update(src.read_bytes())
    h.update(torch.__version__.encode())
    h.update(" ".join(_cflags()).encode())
    root = Path(os.environ.get("MOPE_CACHE", Path.home() / ".cache" / "mope")) / "torch_extensions"
    return root / h.hexdigest()[:16]


def load_extension():
    """Build (first call only, ~1 min) or load the cached C++ extension."""
    global _module
    if _module is not None:
        return _module
    with _lock:
        if _module is not None:
            return _module
        if _compiler() is None:
            raise RuntimeError(
                "mope cpu rasteriser needs a C++ compiler: apt-get install g++ (or build-essential)")
        from torch.utils.cpp_extension import load

        d = build_dir()
        d.mkdir(parents=True, exist_ok=True)
        _module = load(name=f"mope_raster_{d.name}", sources=[str(s) for s in _SOURCES],
                       extra_cflags=_cflags(), build_directory=str(d), verbose=False)
        return _module


def compiler_available() -> bool:
    return _compiler() is not None


class _Rasterize(torch.autograd.Function):
    """Autograd wrapper: forward and backward both run in C++."""

    @staticmethod
    def forward(ctx, means, quats, log_scales, opacity_logits, colors, viewmat, K, background,
                width, height, near_plane, far_plane):
        ext = load_extension()
        args = [t.detach().contiguous() for t in (means, quats, log_scales, opacity_logits, colors,
                                                  viewmat, K)]
        bg = background.detach().contiguous()
        (color, depth_num, alpha, radii, pixel_count, gdata, offsets, ids, last,
         T_final) = ext.forward(*args, width, height, bg, near_plane, far_plane, EPS2D)
        ctx.save_for_backward(*args[:4], args[5], args[6], bg, gdata, radii, offsets, ids, last,
                              T_final)
        ctx.cfg = (width, height, near_plane, far_plane)
        ctx.mark_non_differentiable(radii, pixel_count)
        return color, depth_num, alpha, radii, pixel_count

    @staticmethod
    def backward(ctx, g_color, g_depth_num, g_alpha, _g_radii, _g_count):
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
    """Returns (color (H,W,3), depth numerator sum w z (H,W), alpha (H,W), radii (N,), pixel_count (N,))."""
    return _Rasterize.apply(means, quats, log_scales, opacity_logits, colors, viewmat, K,
                            background, int(width), int(height), float(near_plane),
                            float(far_plane))
