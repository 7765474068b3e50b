"""The 3D Gaussian map: parameters as leaf tensors on the system device, add/remove, densify/prune,
and the 3DGS PLY layout (x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3).

Optimiser state is not kept here, but the map records where each of its rows came from since the
last ``take_row_origin`` (an earlier row or a new one), so that the mapper can carry Adam's moments
across additions, removals and densification (``Mapper.sync_optimizer``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

SH_C0 = 0.28209479177387814
"""Zeroth spherical-harmonic constant: f_dc = (rgb - 0.5) / SH_C0 in the 3DGS PLY."""
NUM_REST = 45
"""f_rest_* coefficients of degree-3 SH written as zeros (viewers expect them)."""

PARAMS = ("means", "quats", "log_scales", "opacity_logits", "colors")


class GaussianMap:
    """N Gaussians: means (N,3) m, quats (N,4) wxyz, log_scales (N,3), opacity_logits (N,),
    colors (N,3) in [0,1] (clamped when rendering). All float32 leaves with requires_grad."""

    def __init__(self, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        z = lambda *s: torch.zeros(*s, dtype=torch.float32, device=self.device)  # noqa: E731
        self.means, self.quats, self.log_scales = z(0, 3), z(0, 4), z(0, 3)
        self.opacity_logits, self.colors = z(0), z(0, 3)
        self._origin: Tensor | None = None  # None: no row edit since the last take_row_origin
        self._origin_base = 0
        self._leaf()

    # ------------------------------------------------------------------ basics
    def _leaf(self) -> None:
        for name in PARAMS:
            setattr(self, name, getattr(self, name).detach().requires_grad_(True))

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def _record(self, keep: Tensor | None, n_new: int) -> None:
        """Note a row edit: the rows ``keep`` (index or mask over the current rows; None: all)
        stay in order, then ``n_new`` new rows follow. Call before the parameters change."""
        n = len(self)
        if self._origin is None:
            self._origin = torch.arange(n, device=self.device)
            self._origin_base = n
        origin = self._origin if keep is None else self._origin[keep.to(self.device)]
        self._origin = torch.cat([origin, torch.full((n_new,), -1, dtype=torch.long,
                                                     device=self.device)])

    def take_row_origin(self) -> tuple[Tensor | None, int]:
        """(origin, base) since the last call, and start afresh: origin (N,) long gives each
        current row's index among the ``base`` rows of then, -1 for a row added since; None when
        no rows were added or removed (base: the current N). Only edits through add, remove,
        append_params and densify/prune are recorded (assigning the tensors is not)."""
        origin, base = self._origin, self._origin_base
        self._origin = None
        if origin is None or origin.shape[0] != len(self):
            return None, len(self)
        return origin, base

    @property
    def params(self) -> dict[str, Tensor]:
        return {name: getattr(self, name) for name in PARAMS}

    @property
    def opacity(self) -> Tensor:
        """(N,) opacity in (0, 1), detached."""
        return torch.sigmoid(self.opacity_logits.detach())

    def set_opacity(self, opacity: Tensor) -> None:
        """Overwrite the opacities (N,) in (0,1) (used by the cleanup's decay)."""
        o = opacity.detach().clamp(1e-6, 1 - 1e-6).to(self.opacity_logits)
        self.opacity_logits = torch.logit(o).requires_grad_(True)

    def add(self, means: Tensor, colors: Tensor, scales: Tensor, opacity: float | Tensor,
            quats: Tensor | None = None) -> None:
        """Append M Gaussians: means (M,3), colors (M,3), scales (M,) isotropic or (M,3) in
        metres, opacity scalar or (M,) in (0,1), quats (M,4) (identity when None)."""
        M = int(means.shape[0])
        if M == 0:
            return
        dev, f32 = self.device, torch.float32
        means = means.detach().to(dev, f32)
        scales = scales.detach().to(dev, f32)
        if scales.dim() == 1:
            scales = scales[:, None].expand(M, 3)
        if quats is None:
            quats = torch.zeros(M, 4, device=dev, dtype=f32)
            quats[:, 0] = 1
        op = torch.as_tensor(opacity, dtype=f32, device=dev).expand(M).clamp(1e-4, 1 - 1e-4)
        # random order: the rasteriser breaks depth ties by index, and new Gaussians come in
        # raster order, which would bias every render of a fronto-parallel surface up-left
        perm = torch.randperm(M, device=dev)
        means, colors, scales, op = means[perm], colors[perm], scales[perm], op[perm]
        quats = quats[perm]
        new = {"means": means, "quats": quats.detach().to(dev, f32),
               "log_scales": scales.clamp_min(1e-6).log(), "opacity_logits": torch.logit(op),
               "colors": colors.detach().to(dev, f32).clamp(0, 1)}
        self._record(None, M)
        for name in PARAMS:
            setattr(self, name, torch.cat([getattr(self, name).detach(), new[name]], 0))
        self._leaf()

    def remove(self, mask: Tensor) -> None:
        """Remove the Gaussians where ``mask`` (N,) bool is True."""
        keep = ~mask.to(self.device)
        self._record(keep, 0)
        for name in PARAMS:
            setattr(self, name, getattr(self, name).detach()[keep])
        self._leaf()

    def select(self, idx: Tensor) -> dict[str, Tensor]:
        """Detached copies of the parameters of a subset (index or mask)."""
        return {name: getattr(self, name).detach()[idx].clone() for name in PARAMS}

    def append_params(self, p: dict[str, Tensor]) -> None:
        """Append Gaussians given by their parameters (as ``select`` returns them)."""
        self._record(None, int(p["means"].shape[0]))
        for name in PARAMS:
            setattr(self, name, torch.cat([getattr(self, name).detach(), p[name]], 0))
        self._leaf()

    # ------------------------------------------------------------------ densify / prune
    def prune(self, min_opacity: float, max_scale: float, protect: Tensor | None = None) -> int:
        """Remove Gaussians with opacity < min_opacity or any scale > max_scale (m); ``protect``
        (N,) bool exempts some from the opacity rule. Returns the number removed."""
        if len(self) == 0:
            return 0
        low = self.opacity < min_opacity
        if protect is not None:
            low &= ~protect
        huge = self.log_scales.detach().max(dim=1).values > math.log(max_scale)
        bad = low | huge | ~torch.isfinite(self.means.detach()).all(1)
        n = int(bad.sum())
        if n:
            self.remove(bad)
        return n

    def densify(self, grad_norm: Tensor, grad_threshold: float, split_scale: float,
                max_gaussians: int, max_fraction: float = 1.0) -> int:
        """3DGS-style densification on the averaged mean-gradient norm (N,): small Gaussians with
        a large gradient are cloned (same parameters), large ones split into two children at
        +-1 sigma along their largest axis with scales / 1.6. At most ``max_fraction`` of N
        (the largest gradients first) per call. Returns the number added."""
        N = len(self)
        if N == 0 or N >= max_gaussians:
            return 0
        hot = grad_norm > grad_threshold
        budget = min(max_gaussians - N, max(1, int(max_fraction * N)))
        if int(hot.sum()) > budget:  # exactly the budget's largest (a threshold lets ties in)
            top = torch.zeros_like(hot)
            top[torch.topk(grad_norm, budget).indices] = True
            hot &= top
        smax = self.log_scales.detach().exp().max(dim=1).values
        clone = hot & (smax <= split_scale)
        split = hot & (smax > split_scale)
        cloned = self.select(clone)
        parents = self.select(split)
        added = int(clone.sum()) + int(split.sum())
        if split.any():
            from mope.geometry import quat_to_rotmat
            R = quat_to_rotmat(parents["quats"])
            s = parents["log_scales"].exp()
            axis = s.argmax(dim=1)
            offs = R[torch.arange(len(axis)), :, axis] * s.max(dim=1).values[:, None]
            children = []
            for sign in (1.0, -1.0):
                c = {k: v.clone() for k, v in parents.items()}
                c["means"] = parents["means"] + sign * offs
                c["log_scales"] = parents["log_scales"] - math.log(1.6)
                children.append(c)
            self.remove(split)  # the parents are replaced by their two children
            for c in children:
                self.append_params(c)
        if clone.any():
            self.append_params(cloned)
        return added

    # ------------------------------------------------------------------ PLY
    def to_ply(self, path: str | Path) -> None:
        """Write the 3DGS PLY layout (what common splat viewers open)."""
        from plyfile import PlyData, PlyElement

        n = len(self)
        means = self.means.detach().cpu().numpy().astype(np.float32)
        f_dc = ((self.colors.detach().cpu().numpy() - 0.5) / SH_C0).astype(np.float32)
        attrs = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                 + [f"f_rest_{i}" for i in range(NUM_REST)]
                 + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
        data = np.zeros(n, dtype=[(a, "f4") for a in attrs])
        data["x"], data["y"], data["z"] = means[:, 0], means[:, 1], means[:, 2]
        for i in range(3):
            data[f"f_dc_{i}"] = f_dc[:, i]
            data[f"scale_{i}"] = self.log_scales.detach().cpu().numpy()[:, i]
        data["opacity"] = self.opacity_logits.detach().cpu().numpy()
        q = self.quats.detach()
        q = (q / q.norm(dim=1, keepdim=True).clamp_min(1e-12)).cpu().numpy()
        for i in range(4):
            data[f"rot_{i}"] = q[:, i]
        PlyData([PlyElement.describe(data, "vertex")]).write(str(path))

    @classmethod
    def from_ply(cls, path: str | Path, device: torch.device | str = "cpu") -> "GaussianMap":
        """Read a 3DGS PLY (as written by ``to_ply`` or 3DGS training code)."""
        from plyfile import PlyData

        path = Path(path)
        try:
            v = PlyData.read(str(path))["vertex"]
        except Exception as e:  # plyfile raises several types on bad files
            raise ValueError(f"{path}: not a readable 3DGS PLY ({e})") from e
        names = v.data.dtype.names
        need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
                "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
        missing = [k for k in need if k not in names]
        if missing:
            raise ValueError(f"{path}: PLY vertex lacks 3DGS properties {missing}")
        col = lambda keys: torch.from_numpy(  # noqa: E731
            np.stack([np.asarray(v[k], dtype=np.float32) for k in keys], 1))
        m = cls(device)
        m.means = col(["x", "y", "z"]).to(m.device)
        m.colors = (col(["f_dc_0", "f_dc_1", "f_dc_2"]) * SH_C0 + 0.5).to(m.device)
        m.opacity_logits = col(["opacity"])[:, 0].to(m.device)
        m.log_scales = col(["scale_0", "scale_1", "scale_2"]).to(m.device)
        m.quats = col(["rot_0", "rot_1", "rot_2", "rot_3"]).to(m.device)
        m._leaf()
        return m


class EmptyRender:
    """What rendering an empty map gives: black, zero depth and alpha (no rasteriser call)."""

    def __init__(self, height: int, width: int, device) -> None:
        self.color = torch.zeros(height, width, 3, device=device)
        self.depth = torch.zeros(height, width, device=device)
        self.alpha = torch.zeros(height, width, device=device)
        self.backend = "empty"


def render_map(gmap: GaussianMap, pose_c2w: Tensor, K: Tensor, width: int, height: int,
               backend: str = "auto"):
    """Render the map from camera pose (4,4) c2w with intrinsics K (3,3) at (width, height).
    Returns mope.render's RenderOutput (color (H,W,3), depth (H,W), alpha (H,W), ...)."""
    if len(gmap) == 0:
        return EmptyRender(height, width, gmap.device)
    from mope.geometry import invert_pose
    from mope.render import rasterize

    viewmat = invert_pose(pose_c2w.to(torch.float64)).to(gmap.device, torch.float32)
    return rasterize(gmap.means, gmap.quats, gmap.log_scales, gmap.opacity_logits,
                     gmap.colors.clamp(0, 1), viewmat, K.to(gmap.device, torch.float32),
                     int(width), int(height), backend=backend)
