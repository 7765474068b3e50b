"""mope.render: one differentiable Gaussian rasteriser interface, three backends.

``rasterize(...)`` -> :class:`RenderOutput`. Backends:
  * ``cpu``: native C++ kernel (``csrc/rasterize.cpp``), built once and cached;
  * ``cuda``: gsplat on CUDA tensors;
  * ``reference``: dense pure PyTorch, small scenes only (the tests' independent expectation);
  * ``auto``: cuda when the tensors are on CUDA and gsplat is importable, else cpu.

All backends follow gsplat 1.5.3's rules: EWA projection with a 0.3 px dilation, opacity-aware
extents, 16x16 tiles, depth order by camera z, alpha clamped to 0.999, contributions below 1/255
skipped, stop before transmittance falls to 1e-4, pixel centres at +0.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

__all__ = ["rasterize", "RenderOutput", "available_backends", "BACKENDS", "DEPTH_ALPHA_EPS"]

BACKENDS = ("cpu", "cuda", "reference")
#: expected depth is sum(w z) / alpha where alpha > this, 0 elsewhere.
DEPTH_ALPHA_EPS = 1e-6


@dataclass
class RenderOutput:
    """color (H,W,3), depth (H,W) expected z-depth, alpha (H,W), radii (N,) int32 screen radius in
    pixels (0 = culled), visible (N,) bool, backend: the backend that ran."""

    color: Tensor
    depth: Tensor
    alpha: Tensor
    radii: Tensor
    visible: Tensor
    backend: str


def available_backends() -> list[str]:
    """Backends usable in this process (cpu needs a C++ compiler or a cached build)."""
    from mope.render import _cpu, _cuda

    out = []
    if _cpu.usable():
        out.append("cpu")
    if _cuda.gsplat_available():
        out.append("cuda")
    out.append("reference")
    return out


def _check_tensor(name: str, t, shape: tuple, dtype, device) -> None:
    if not isinstance(t, Tensor):
        raise ValueError(f"rasterize: {name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"rasterize: {name} must have shape {want}, got {tuple(t.shape)}")
    if dtype is not None and t.dtype != dtype:
        raise ValueError(f"rasterize: {name} has dtype {t.dtype} but means has {dtype}; all float "
                         "inputs must share one dtype")
    if t.device != device:
        raise ValueError(f"rasterize: {name} is on {t.device} but means is on {device}")
    # CPU: numpy's single-threaded check; torch's would fork/join its OpenMP pool per call,
    # which costs a scheduler time slice per call on shared cores
    finite = (bool(np.isfinite(t.detach().numpy()).all()) if t.device.type == "cpu"
              else bool(torch.isfinite(t).all()))
    if not finite:
        raise ValueError(f"rasterize: {name} contains NaN or inf")


def _validate(means, quats, log_scales, opacity_logits, colors, viewmat, K, width, height,
              background, near_plane, far_plane) -> None:
    if not isinstance(means, Tensor) or means.dim() != 2 or means.shape[-1] != 3:
        got = tuple(means.shape) if isinstance(means, Tensor) else type(means).__name__
        raise ValueError(f"rasterize: means must have shape (N, 3), got {got}")
    if means.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"rasterize: means must be float32 (or float64 for the reference "
                         f"backend), got {means.dtype}")
    N, dt, dev = means.shape[0], means.dtype, means.device
    _check_tensor("means", means, (None, 3), dt, dev)
    for name, t, shape in (("quats", quats, (N, 4)), ("log_scales", log_scales, (N, 3)),
                           ("opacity_logits", opacity_logits, (N,)), ("colors", colors, (N, 3)),
                           ("viewmat", viewmat, (4, 4)), ("K", K, (3, 3))):
        _check_tensor(name, t, shape, dt, dev)
    if background is not None:
        _check_tensor("background", background, (3,), dt, dev)
    if N and bool(((quats.detach().numpy() == 0).all(-1) if quats.device.type == "cpu"
                   else (quats == 0).all(-1)).any()):
        raise ValueError("rasterize: quats has a zero-norm row (no rotation defined)")
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"rasterize: {name} must be an int >= 1, got {v!r}")
    if not (float(K[0, 0]) > 0 and float(K[1, 1]) > 0):
        raise ValueError(f"rasterize: K must have positive focal lengths, got fx={float(K[0, 0])}, "
                         f"fy={float(K[1, 1])}")
    if not (math.isfinite(near_plane) and 0 < near_plane < far_plane):
        raise ValueError(f"rasterize: need 0 < near_plane < far_plane, got {near_plane}, {far_plane}")


def _pick_backend(backend: str, means: Tensor) -> str:
    from mope.render import _cuda

    if backend not in ("auto",) + BACKENDS:
        raise ValueError(f"rasterize: backend must be one of auto, {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "auto":
        if means.is_cuda:
            if not _cuda.gsplat_available():
                raise RuntimeError("rasterize: tensors are on CUDA but gsplat is not importable; "
                                   "pip install gsplat (or move the tensors to the CPU)")
            return "cuda"
        return "cpu"
    if backend == "cpu" and means.device.type != "cpu":
        raise ValueError(f"rasterize: the cpu backend needs CPU tensors, got {means.device}")
    if backend == "cpu" and means.dtype != torch.float32:
        raise ValueError(f"rasterize: the cpu backend needs float32 tensors, got {means.dtype}")
    if backend == "cuda" and not means.is_cuda:
        raise ValueError(f"rasterize: the cuda backend needs CUDA tensors, got {means.device}")
    if backend == "cuda" and not _cuda.gsplat_available():
        raise RuntimeError("rasterize: the cuda backend needs gsplat and a CUDA device")
    return backend


def rasterize(means: Tensor, quats: Tensor, log_scales: Tensor, opacity_logits: Tensor,
              colors: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int, *,
              background: Tensor | None = None, backend: str = "auto", near_plane: float = 0.01,
              far_plane: float = 1e10) -> RenderOutput:
    """Render N 3D Gaussians into one pinhole camera.

    means (N,3) world, quats (N,4) wxyz (any non-zero norm), log_scales (N,3), opacity_logits (N,),
    colors (N,3) RGB, viewmat (4,4) world->camera (OpenCV frame), K (3,3), width, height >= 1,
    background (3,) or None (black). Colour is sum w_i c_i + T_final * background; depth is
    sum w_i z_i / alpha (0 where alpha <= DEPTH_ALPHA_EPS). Differentiable w.r.t. means, quats,
    log_scales, opacity_logits, colors, viewmat and background.
    """
    _validate(means, quats, log_scales, opacity_logits, colors, viewmat, K, width, height,
              background, near_plane, far_plane)
    name = _pick_backend(backend, means)
    if background is None:
        background = means.new_zeros(3)
    if name == "cpu":
        from mope.render._cpu import rasterize_cpu as fn
    elif name == "cuda":
        from mope.render._cuda import rasterize_cuda as fn
    else:
        from mope.render.reference import rasterize_reference as fn
    color, depth_num, alpha, radii = fn(
        means, quats, log_scales, opacity_logits, colors, viewmat, K, width, height, background,
        near_plane, far_plane)
    has = alpha > DEPTH_ALPHA_EPS
    depth = torch.where(has, depth_num / torch.where(has, alpha, torch.ones_like(alpha)),
                        torch.zeros_like(alpha))
    return RenderOutput(color=color, depth=depth, alpha=alpha, radii=radii, visible=radii > 0,
                        backend=name)
