"""``MonoDepth``: turns a frame's raw depth prediction into metric depth D_t consistent with the
map, before anything else in ``System.process`` uses depth.

Sources of the raw prediction: an ONNX network run on the frame (``SlamConfig.depth_model``), or
a relative prior read from a folder into ``Frame.depth`` (``depth_prior_kind="relative"``).

Relative predictions (inverse depth up to scale s and shift t, 1 / D = s * pred + t):

* the first frame fixes the map's scale: t = 0 (the prediction is taken as proportional to
  inverse depth; a single view cannot tell the shift) and s such that the median depth is
  ``depth_scale`` (2 m by default);
* every later frame solves (s, t) with ``fit_inverse_depth_affine`` against the map rendered at
  the predicted pose (tracking resolution), over pixels where that render is opaque
  (``mono.align_alpha``) and the *previous frame's committed posterior*, unwarped (the camera
  moves little between frames), says static (``mono.align_static``), pulled toward the previous
  frame's (s, t) (``mono.prior_weight``). The fit sees the prediction divided by its median
  (a relative network's output scale varies per frame; the prior compares normalised
  solutions). Too few such pixels: the previous (s, t) is kept;
* where the aligned depth differs from the render by more than ``mono.disagree_rel`` (relative)
  on those opaque, static pixels, the depth is set to 0 (invalid), so tracking, mapping,
  insertion and the posterior's warp ignore the prior there. Dynamic pixels keep their depth:
  a person in front of the map disagrees with it legitimately.

Metric predictions are used as they are, or with a scale-only refinement fitted the same way
(``mono.metric_refine_scale``; 1 / D = s / pred).
"""

from __future__ import annotations

import dataclasses
import re

import cv2
import numpy as np

from mope.data import DataError, Frame
from mope.depth.align import fit_inverse_depth_affine
from mope.depth.config import MonoDepthConfig


def _area(x: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    if x.shape[:2] == tuple(hw):
        return x
    return cv2.resize(x, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


class MonoDepth:
    """Per-frame metric depth from a network or a relative prior (see the module docstring).

    ``kind``: "relative" or "metric"; ``network``: a ``DepthNetwork`` or None (the prediction
    is then ``Frame.depth``). ``history``: per frame {s, t, pixels, fallback, masked}."""

    def __init__(self, kind: str, cfg: MonoDepthConfig, depth_scale: float = 2.0,
                 network=None) -> None:
        if kind not in ("relative", "metric"):
            raise ValueError(f"config: depth kind must be 'relative' or 'metric', got {kind!r}")
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"config: depth_scale must be a positive number of metres, got "
                             f"{depth_scale!r}")
        self.kind, self.cfg, self.depth_scale, self.network = kind, cfg, float(depth_scale), network
        self.prev: tuple[float, float] | None = None
        self.history: list[dict] = []

    def prediction(self, frame: Frame) -> np.ndarray:
        """(H, W) float32 raw prediction (from a folder: non-finite or <= 0 is unusable)."""
        if self.network is not None:
            return self.network.predict(frame.rgb)
        if frame.depth is None:
            raise DataError(f"frame {frame.index}: no depth prior to align (a relative prior "
                            f"folder or --depth-model is required)")
        d = np.asarray(frame.depth, np.float32)
        return np.where(np.isfinite(d) & (d > 0), d, np.nan).astype(np.float32)

    def metric_frame(self, frame: Frame, render, posterior, prediction: np.ndarray | None = None,
                     network_ms: float | None = None, ran: str | None = None) -> Frame:
        """The frame with ``depth`` replaced by metric depth (H, W) float32 m, 0 = invalid.

        ``render``: the map rendered at the predicted pose (``.depth``, ``.alpha`` (h, w)
        tensors); ``posterior``: the ``PosteriorState`` (its committed posterior is the
        previous frame's, None before the first frame). ``prediction``: the frame's raw
        prediction when it was computed already (``prediction(frame)``, e.g. on the prefetch
        worker); ``network_ms`` and ``ran`` ("ahead", "waited", "in_line"): how long the network
        took for it and where, recorded in ``history``."""
        pred = self.prediction(frame) if prediction is None else prediction
        c = self.cfg
        rel = self.kind == "relative"
        if self.kind == "metric":  # work in inverse depth: 1 / D = s * (1 / pred)
            pred = np.where(np.isfinite(pred) & (pred > 0), 1.0 / np.maximum(pred, 1e-12), np.nan)
        # a relative network's output scale changes from frame to frame: (s, t) are solved for
        # the prediction divided by its median, so that the temporal prior compares like with like
        good = pred[np.isfinite(pred) & (pred > 0)]
        if good.size == 0:
            raise DataError(f"frame {frame.index}: the depth prediction has no positive value")
        norm = float(np.median(good)) if rel else 1.0
        pred = (pred / norm).astype(np.float32)
        entry = {"frame": frame.index, "pixels": 0, "fallback": False, "masked": 0.0}
        if self.network is not None:
            entry.update(network_ms=network_ms, ran=ran)
        hw = tuple(render.alpha.shape)
        small = _area(np.nan_to_num(pred, nan=0.0).astype(np.float32), hw)
        small_ok = _area(np.isfinite(pred).astype(np.float32), hw) > 0.999
        small = np.where(small_ok, small, np.nan)
        ref = render.depth.detach().float().cpu().numpy()
        alpha = render.alpha.detach().float().cpu().numpy()
        weight = ((alpha > c.align_alpha) & (ref > 0)).astype(np.float64)
        p_prev = posterior.posterior if posterior is not None else None
        if p_prev is not None:
            weight *= _area(p_prev.detach().float().cpu().numpy(), hw) < c.align_static
        if self.prev is None:  # the first frame fixes the scale
            if rel:  # the normalised prediction's median is 1
                s, t = 1.0 / self.depth_scale, 0.0
            else:
                s, t = 1.0, 0.0
        elif rel or c.metric_refine_scale:
            g = max(1, int(np.ceil(np.sqrt(small.size / c.align_max_pixels))))  # grid step
            s, t, info = fit_inverse_depth_affine(
                small[::g, ::g], ref[::g, ::g], weight[::g, ::g], prior=self.prev,
                prior_weight=c.prior_weight, fit_shift=rel,
                robust_scale=c.robust_scale, iterations=c.iterations,
                trim_fraction=c.trim_fraction) if int((weight > 0).sum()) >= c.min_pixels \
                else (*self.prev, {"pixels": int((weight > 0).sum()), "fallback": True})
            entry.update(pixels=info["pixels"], fallback=info["fallback"])
        else:
            s, t = 1.0, 0.0
        self.prev = (s, t)
        inv = s * pred + t
        ok = np.isfinite(inv) & (inv > 1.0 / c.max_depth)
        depth = np.where(ok, 1.0 / np.where(ok, inv, 1.0), 0.0).astype(np.float32)
        if c.disagree_rel > 0 and bool((weight > 0).any()):
            inv_s = s * small + t
            with np.errstate(divide="ignore", invalid="ignore"):
                d_s = np.where(np.isfinite(inv_s) & (inv_s > 0), 1.0 / inv_s, 0.0)
                off = (weight > 0) & (np.abs(d_s - ref) > c.disagree_rel * ref)
            if off.any():
                H, W = depth.shape
                up = cv2.resize(off.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST)
                depth[up > 0] = 0.0
                entry["masked"] = float(off.sum() / max(1, int((weight > 0).sum())))
        entry.update(s=s / norm, t=t)  # of the raw prediction: 1 / D = s * pred + t
        self.history.append(entry)
        return dataclasses.replace(frame, depth=depth)

    def summary(self) -> dict:
        """metrics.json's ``depth_alignment``: kind, frames, frames that kept the previous
        (s, t), mean fraction of aligned pixels set invalid, first and last (s, t), and the
        per-frame ``s`` and ``t`` (1 / D = s * pred + t; metric models: pred = 1 / output).
        With a network also ``network_ms_mean`` (its inference per frame, wall time on the
        thread that ran it) and ``network_ran`` (frames whose output the prefetch worker had
        computed ahead, that the main thread waited for, or that were computed in line)."""
        h = self.history
        out = {"kind": self.kind, "network": None if self.network is None else
               str(self.network.path), "frames": len(h),
               "fallback_frames": sum(bool(e["fallback"]) for e in h),
               "masked_fraction_mean": float(np.mean([e["masked"] for e in h])) if h else None,
               "first": [h[0]["s"], h[0]["t"]] if h else None,
               "last": [h[-1]["s"], h[-1]["t"]] if h else None,
               "s": [e["s"] for e in h], "t": [e["t"] for e in h]}
        if self.network is not None:
            ms = [e["network_ms"] for e in h if e.get("network_ms") is not None]
            out["network_ms_mean"] = float(np.mean(ms)) if ms else None
            out["network_ran"] = {k: sum(e.get("ran") == k for e in h)
                                  for k in ("ahead", "waited", "in_line")}
        return out


def make_depth_source(cfg, device=None) -> MonoDepth | None:
    """The ``MonoDepth`` a ``SlamConfig`` asks for, or None (sensor depth or a metric prior)."""
    if cfg.depth_model is None and cfg.depth_prior_kind == "metric":
        return None
    network = None
    if cfg.depth_model is not None:
        from mope.depth.network import DepthNetwork

        sha = cfg.depth_model_sha256
        if sha is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", str(sha).strip()):
            raise ValueError(f"config: depth_model_sha256 must be 64 hex digits, got {sha!r}")
        providers = None
        if device is not None and str(device).startswith("cuda"):
            try:
                import onnxruntime as ort
                if "CUDAExecutionProvider" in ort.get_available_providers():
                    providers = ["CUDAExecutionProvider", "CPUExecutionProvider"]
            except ImportError:
                pass  # DepthNetwork raises the install hint
        m = cfg.mono
        network = DepthNetwork(cfg.depth_model, sha256=sha, mean=m.mean, std=m.std,
                               input_size=m.input_size, multiple_of=m.multiple_of,
                               threads=m.threads, providers=providers)
        kind = cfg.depth_model_kind
    else:
        kind = cfg.depth_prior_kind
    return MonoDepth(kind, cfg.mono, cfg.depth_scale, network)
