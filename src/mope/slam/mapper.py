"""Mapping on keyframes (paper section III-C/D): gated insertion, window optimisation with the
posterior-weighted loss, online uncertainty training, densification/pruning, and the
Gaussian-level post-cleanup; at the end a global refinement over all keyframes (poses fixed).

Mapping loss per pixel u of a keyframe:

    L_map = mean_u  omega(u) [ alpha L_rgb(u) + (1 - alpha) L_depth(u) ],
    omega(u) = 0.5 / beta~(u)^2   (beta~ = mapping_beta(beta, p), clamped; 0 below a floor)
    L_rgb  = (1 - s) |I^ - I|_1 + s (1 - SSIM(I^, I)) / 2,
    L_depth = alpha^ |D^ - D| + (1 - alpha^) D   (valid D; D^ the expected depth)

The uncertainty model is trained on the same renders (detached), lambda_u L_unc.
"""

from __future__ import annotations

import math
import random

import torch
import torch.nn.functional as F
from torch import Tensor

from mope.geometry import transform_points, unproject
from mope.permanence import (PermanenceConfig, cleanup_candidates, confidence_weight,
                             decay_opacity, dynamic_ratio, gaussian_dynamic_evidence,
                             insertion_gate, mapping_beta, skip_insertion, tracking_weight)
from mope.slam.config import AblationConfig, MappingConfig, TrackingConfig
from mope.slam.gaussians import GaussianMap, render_map
from mope.slam.keyframes import Keyframe


def _ssim_map(a: Tensor, b: Tensor, window: int = 7) -> Tensor:
    """Differentiable SSIM map of (H,W,3) images -> (H,W) (kornia, averaged over channels)."""
    import kornia

    s = kornia.metrics.ssim(a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None], window)
    return s[0].mean(0)


def depth_loss(depth_hat: Tensor, alpha: Tensor, depth: Tensor) -> Tensor:
    """L_depth = alpha |D^ - D| + (1 - alpha) D where D > 0, else 0; all (h,w) -> (h,w).

    The expected L1 error of a pixel that shows the surface at the expected depth D^ with
    probability alpha and nothing (depth 0) otherwise: minimised by D^ = D for any alpha, and it
    pulls alpha up where the depth agrees. (|alpha D^ - D| settles at D^ = D / alpha, behind the
    surface: ~1 cm at 2.5 m, a bias that frame-to-model tracking inherits.)"""
    return torch.where(depth > 0, alpha * (depth_hat - depth).abs() + (1 - alpha) * depth,
                       torch.zeros_like(depth))


def mapping_weight(beta: Tensor, p: Tensor, cfg: MappingConfig, perm: PermanenceConfig) -> Tensor:
    """omega = 0.5 / beta~^2 with beta~ = mapping_beta(beta, p): clamped at max_mapping_weight,
    zero below min_mapping_weight. (h,w) -> (h,w)."""
    bt = mapping_beta(beta, p, perm.mapping_min_static)
    w = (0.5 / (bt * bt)).clamp(max=cfg.max_mapping_weight)
    return torch.where(w < cfg.min_mapping_weight, torch.zeros_like(w), w)


def insertion_candidates(depth: Tensor, keep: Tensor, render_alpha: Tensor, render_depth: Tensor,
                         cfg: MappingConfig) -> Tensor:
    """Pixels that get a new Gaussian: kept by the gate, valid depth, on the insertion grid, and
    the map is empty there (render alpha < insert_alpha) or lies behind the observed surface.
    All (h,w) -> (h,w) bool."""
    h, w = depth.shape
    grid = torch.zeros(h, w, dtype=torch.bool, device=depth.device)
    s = cfg.insert_stride
    grid[s // 2::s, s // 2::s] = True
    tol = torch.clamp_min(cfg.insert_behind_rel * depth, cfg.insert_behind_abs)
    empty = render_alpha < cfg.insert_alpha
    behind = (render_depth > 0) & (render_depth > depth + tol)
    return grid & keep & (depth > 0) & (empty | behind)


class Mapper:
    """Owns the map's Adam (``self.opt``, with keep_optimizer_state) and references: the map, the
    uncertainty model, intrinsics at mapping resolution."""

    def __init__(self, gmap: GaussianMap, uncertainty, K_map: Tensor, width: int, height: int,
                 cfg: MappingConfig, perm: PermanenceConfig, ablation: AblationConfig,
                 backend: str = "auto", seed: int = 0,
                 tracking: TrackingConfig | None = None) -> None:
        self.map = gmap
        self.unc = uncertainty
        self.K = K_map
        self.w, self.h = int(width), int(height)
        self.cfg, self.perm, self.ablation = cfg, perm, ablation
        self.backend = backend
        self.rng = random.Random(seed)
        self.num_keyframes_mapped = 0
        self.tracking = tracking if tracking is not None else TrackingConfig()
        self.stats = {"inserted": 0, "skipped_insertions": 0, "decayed": 0, "densified": 0,
                      "pruned": 0, "pose_refinements": 0, "window_alignments": 0}
        # the run's Adam (keep_optimizer_state); its rows follow the map's (sync_optimizer)
        self.opt: torch.optim.Adam | None = self._optimizer() if cfg.keep_optimizer_state \
            else None

    # ------------------------------------------------------------------ (1) + (2) insertion
    def insert(self, kf: Keyframe) -> dict:
        """Gate (M_keep + fail-closed skip) and insert Gaussians from the keyframe."""
        with torch.no_grad():
            r = render_map(self.map, kf.pose_c2w, self.K, self.w, self.h, self.backend)
        valid = kf.depth > 0
        map_empty = len(self.map) == 0
        if self.ablation.insertion_gating:
            # The map is seeded from the first keyframe: its posterior comes from a not yet
            # trained uncertainty model (meaningless), so only the semantic prior gates it.
            p_gate = torch.zeros_like(kf.p) if map_empty else kf.p
            keep = insertion_gate(p_gate, kf.m_sem.float() if kf.m_sem is not None else None,
                                  self.perm.eta, self.perm.tau_ins, self.perm.insertion_dilation)
            skip, reason = skip_insertion(keep, kf.p, valid, map_empty, self.perm)
        else:
            keep = torch.ones_like(valid)
            skip, reason = (not bool(valid.any())), "gating off"
        if skip:
            self.stats["skipped_insertions"] += 1
            return {"inserted": 0, "skipped": True, "reason": reason}
        sel = insertion_candidates(kf.depth, keep, r.alpha.detach(), r.depth.detach(), self.cfg)
        n = self.add_from_pixels(kf, sel)
        return {"inserted": n, "skipped": False, "reason": reason}

    def add_from_pixels(self, kf: Keyframe, sel: Tensor) -> int:
        """Create one Gaussian per selected pixel (h,w) bool: centre from depth and pose, colour
        from the image, isotropic scale = depth / f * grid step, opacity init_opacity."""
        n = int(sel.sum())
        if n == 0:
            return 0
        pts_cam = unproject(kf.depth, self.K.to(kf.depth))[sel]
        pts = transform_points(kf.pose_c2w.to(pts_cam.dtype), pts_cam)
        f = float(0.5 * (self.K[0, 0] + self.K[1, 1]))
        scale = self.cfg.scale_factor * kf.depth[sel] / f * self.cfg.insert_stride
        self.map.add(pts, kf.rgb[sel], scale, self.cfg.init_opacity)
        self.stats["inserted"] += n
        return n

    # ------------------------------------------------------------------ (3) optimisation
    def _frame_loss(self, kf: Keyframe, train_uncertainty: bool) -> Tensor:
        cfg = self.cfg
        r = render_map(self.map, kf.pose_c2w, self.K, self.w, self.h, self.backend)
        color = r.color
        l1 = (color - kf.rgb).abs().mean(-1)
        l_rgb = (1 - cfg.ssim_weight) * l1
        if cfg.ssim_weight > 0:
            l_rgb = l_rgb + cfg.ssim_weight * (1 - _ssim_map(color, kf.rgb)) / 2
        l_depth = depth_loss(r.depth, r.alpha, kf.depth)
        if kf.feats is not None:
            kf.beta = self.unc.predict(kf.feats, (self.h, self.w))
        omega = mapping_weight(kf.beta, kf.p, cfg, self.perm)
        a = cfg.color_depth_mix
        loss = (omega * (a * l_rgb + (1 - a) * l_depth)).mean()
        if train_uncertainty and kf.feats is not None:
            for _ in range(cfg.uncertainty_steps):
                lu = self.unc.loss(kf.feats, color.detach(), kf.rgb, r.depth.detach(), kf.depth,
                                   r.alpha.detach())
                self.unc.step(lu)
        return loss

    def train_uncertainty(self, feats: Tensor, pose_c2w: Tensor, rgb: Tensor, depth: Tensor) -> None:
        """``frame_uncertainty_steps`` steps of the uncertainty loss on one tracked frame: the map
        rendered (no grad) at its pose against the frame. rgb (h,w,3), depth (h,w) at mapping
        resolution; feats (C,h',w')."""
        if self.cfg.frame_uncertainty_steps <= 0 or len(self.map) == 0:
            return
        with torch.no_grad():
            r = render_map(self.map, pose_c2w, self.K, self.w, self.h, self.backend)
        self.unc.train_step(feats, r.color, rgb, r.depth, depth, r.alpha,
                            iters=self.cfg.frame_uncertainty_steps)

    def _optimizer(self) -> torch.optim.Adam:
        c = self.cfg
        m = self.map
        # one parameter per group, named after the map's attribute (sync_optimizer)
        return torch.optim.Adam([
            {"params": [m.means], "lr": c.lr_means, "name": "means"},
            {"params": [m.log_scales], "lr": c.lr_log_scales, "name": "log_scales"},
            {"params": [m.quats], "lr": c.lr_quats, "name": "quats"},
            {"params": [m.opacity_logits], "lr": c.lr_opacity, "name": "opacity_logits"},
            {"params": [m.colors], "lr": c.lr_colors, "name": "colors"},
        ], eps=1e-15)

    def sync_optimizer(self) -> None:
        """Point ``self.opt`` at the map's current leaves and move their state along, as gsplat's
        strategy ops do: the moment rows of surviving Gaussians follow them, rows of Gaussians
        added since (insertion, clone, split children) start at zero, and each parameter's
        ``step`` count stays. State whose rows do not match the map's record is dropped (that
        parameter starts afresh)."""
        if self.opt is None:
            return
        origin, base = self.map.take_row_origin()
        n = len(self.map)
        for group in self.opt.param_groups:
            old = group["params"][0]
            new = getattr(self.map, group["name"])
            state = self.opt.state.pop(old, None)
            group["params"][0] = new
            if not state:
                continue
            rows = state["exp_avg"].shape[0]
            if origin is None and rows == n:
                moved = {}
            elif origin is not None and rows == base:
                known = origin >= 0
                moved = {}
                for key in ("exp_avg", "exp_avg_sq"):
                    v = state[key]
                    out = torch.zeros((n,) + tuple(v.shape[1:]), dtype=v.dtype, device=v.device)
                    out[known] = v[origin[known]]
                    moved[key] = out
            else:
                continue
            state.update(moved)
            self.opt.state[new] = state

    def _reset_momentum(self, name: str, rows: Tensor) -> None:
        """Zero the first moment of ``rows`` (N,) bool of the map parameter ``name``."""
        if self.opt is None:
            return
        self.sync_optimizer()
        state = self.opt.state.get(getattr(self.map, name))
        if state:
            state["exp_avg"][rows.to(state["exp_avg"].device)] = 0

    def optimise(self, keyframes: list[Keyframe], iterations: int, train_uncertainty: bool = True,
                 densify: bool = True) -> float:
        """Adam on the map over ``iterations`` random keyframes of ``keyframes`` (poses fixed).
        Densify/prune every ``densify_every`` iterations. Returns the last loss. The Adam is
        ``self.opt``, carried over from call to call, or with keep_optimizer_state off a fresh
        one per call and after each densification."""
        if len(self.map) == 0 or not keyframes or iterations <= 0:
            return math.nan
        cfg = self.cfg
        keep = self.opt is not None
        if keep:
            self.sync_optimizer()
        opt = self.opt if keep else self._optimizer()
        grad_acc = torch.zeros(len(self.map), device=self.map.device)
        n_acc = 0
        last = math.nan
        for it in range(iterations):
            kf = keyframes[-1] if it == 0 else self.rng.choice(keyframes)
            opt.zero_grad(set_to_none=True)
            loss = self._frame_loss(kf, train_uncertainty)
            loss.backward()
            if self.map.means.grad is not None:
                grad_acc += self.map.means.grad.detach().norm(dim=1)
                n_acc += 1
            opt.step()
            with torch.no_grad():
                self.map.quats.data = F.normalize(self.map.quats.data, dim=1)
            last = float(loss.detach())
            if densify and (it + 1) % cfg.densify_every == 0 and it + 1 < iterations:
                self.densify_and_prune(grad_acc / max(n_acc, 1))
                if keep:
                    self.sync_optimizer()
                else:
                    opt = self._optimizer()
                grad_acc = torch.zeros(len(self.map), device=self.map.device)
                n_acc = 0
        return last

    def densify_budget(self) -> int:
        """Gaussians densification may still add: ``densify_total_fraction`` of those inserted
        so far minus those it added already, within ``max_gaussians``."""
        cfg = self.cfg
        room = cfg.max_gaussians - len(self.map)
        if cfg.densify_total_fraction is None:
            return max(room, 0)
        left = int(cfg.densify_total_fraction * self.stats["inserted"]) - self.stats["densified"]
        return max(min(room, left), 0)

    def densify_and_prune(self, grad_norm: Tensor) -> None:
        cfg = self.cfg
        budget = self.densify_budget()
        if budget > 0:
            self.stats["densified"] += self.map.densify(grad_norm, cfg.densify_grad,
                                                        cfg.densify_max_scale,
                                                        len(self.map) + budget,
                                                        cfg.densify_max_fraction)
        self.stats["pruned"] += self.map.prune(cfg.prune_opacity, cfg.prune_max_scale)

    # ------------------------------------------------------------------ (3b) window poses
    def refine_poses(self, keyframes: list[Keyframe]) -> list[float]:
        """Re-align each keyframe against the map rendered at its pose, on the tracker's
        objective (the photometric + depth residuals of ``tracker.align``, weighted by
        (1 - p) w, exposure solved jointly), and keep the correction unless the alignment
        diverges or moves it more than ``pose_refine_max_step`` / ``_deg``. Returns the
        translation of each correction (m; 0 where none was kept). Poses are refined one at a
        time against the map as it stands (block coordinate descent alternating with the map
        optimisation): the mapping loss is no pose objective (``docs/ARCHITECTURE.md``), the
        tracker's is, and it is the same alignment that produced the pose."""
        from mope.slam.tracker import Tracker

        out = []
        tracker = Tracker(self.tracking)  # fresh: no residual history, nothing committed
        for kf in keyframes:
            with torch.no_grad():
                r = render_map(self.map, kf.pose_c2w, self.K, self.w, self.h, self.backend)
                res = tracker.track(kf.rgb, kf.depth, self._source_weight(kf), r.color,
                                    r.depth, r.alpha, self.K, kf.pose_c2w)
            step = None if res.lost else self._bounded_step(kf.pose_c2w, res.pose_c2w)
            if step is None:
                out.append(0.0)
                continue
            kf.pose_c2w = res.pose_c2w.to(kf.pose_c2w).clone()
            out.append(step)
            self.stats["pose_refinements"] += 1
        return out

    def align_window(self, keyframes: list[Keyframe]) -> list[float]:
        """Re-align the window's keyframes but the oldest jointly (``tracker.align_window``):
        each against its neighbours' images and depth, the tracker's residuals and weights,
        the map not involved, the exposure held (keyframes in the map's brightness,
        ``exposure_compensation``). The solution is kept unless it moves a keyframe more than
        ``pose_refine_max_step`` / ``_deg``. Returns each keyframe's correction (m; all 0 when
        none was kept)."""
        from mope.slam.tracker import WindowView, align_window, to_gray

        cfg = self.cfg
        views = [WindowView(to_gray(kf.rgb), kf.depth, self._source_weight(kf),
                            (kf.depth > 0) & (kf.p < self.perm.tau_ins), kf.pose_c2w)
                 for kf in keyframes]
        with torch.no_grad():
            poses, info = align_window(views, self.K, self.tracking, fixed=1,
                                       iterations=cfg.window_align_iterations,
                                       span=cfg.window_align_span,
                                       stride=cfg.window_align_stride)
        if info["iterations"] == 0:
            return [0.0] * len(keyframes)
        steps = [0.0]  # the oldest holds the gauge
        for kf, pose in zip(keyframes[1:], poses[1:]):
            step = self._bounded_step(kf.pose_c2w, pose)
            if step is None:
                return [0.0] * len(keyframes)
            steps.append(step)
        for kf, pose in zip(keyframes[1:], poses[1:]):
            kf.pose_c2w = pose.to(kf.pose_c2w).clone()
        self.stats["window_alignments"] += 1
        return steps

    def _source_weight(self, kf: Keyframe) -> Tensor:
        """(h,w) a keyframe's pixels' weight in a pose alignment, (1 - p) w, as the tracker's."""
        return tracking_weight(kf.p, confidence_weight(kf.beta, self.perm.w_min))

    def _bounded_step(self, pose: Tensor, new: Tensor) -> float | None:
        """The translation (m) of a pose correction (4,4) -> (4,4), or None when it moves more
        than ``pose_refine_max_step`` or turns more than ``pose_refine_max_deg`` (a divergence)."""
        from mope.slam.keyframes import rotation_angle_deg

        rel = torch.linalg.inv(pose.to(torch.float64)) @ new.to(torch.float64)
        step = float(rel[:3, 3].norm())
        if step > self.cfg.pose_refine_max_step or \
                rotation_angle_deg(rel[:3, :3]) > self.cfg.pose_refine_max_deg:
            return None
        return step

    # ------------------------------------------------------------------ (4) cleanup
    def cleanup(self, keyframes: list[Keyframe]) -> int:
        """Gaussian-level post-cleanup over a bounded set of keyframes: evidence h^obs, h^dyn ->
        candidates -> alpha <- max(rho alpha, alpha_min). Returns the number decayed."""
        if not self.ablation.opacity_decay or len(self.map) == 0 or not keyframes:
            return 0
        pc = self.perm
        with torch.no_grad():
            poses = torch.stack([k.pose_c2w for k in keyframes]).to(self.map.device)
            depths = torch.stack([k.depth for k in keyframes])
            posts = torch.stack([k.p for k in keyframes])
            obs, dyn = gaussian_dynamic_evidence(
                self.map.means.detach(), poses, depths, posts, self.K.to(self.map.device),
                depth_rel=pc.cleanup_depth_rel, depth_abs=pc.cleanup_depth_abs,
                dyn_threshold=pc.cleanup_dyn_threshold)
            op = self.map.opacity
            cand = cleanup_candidates(obs, dyn, op, min_obs=pc.cleanup_min_obs,
                                      min_dyn=pc.cleanup_min_dyn, min_ratio=pc.cleanup_min_ratio,
                                      min_opacity=pc.cleanup_min_opacity)
            new = decay_opacity(op, cand, pc.rho, pc.alpha_min, pc.cleanup_max_fraction,
                                ratio=dynamic_ratio(obs, dyn))
            n = int((new < op).sum())
            if n:
                self.map.set_opacity(new)
                # The decay overrules the loss on those rows, and their opacity momentum is that
                # of the loss's trajectory (raising an opacity the photometry still wanted): it
                # would carry them back up, so it is zeroed. Their second moment stays, the scale
                # of their gradients: zeroed too, their next steps would be up to
                # (1 - b1) / sqrt(1 - b2) ~ 3x lr, the largest in the map, undoing the decay.
                self._reset_momentum("opacity_logits", new < op)
        self.stats["decayed"] += n
        return n

    # ------------------------------------------------------------------ keyframe / final
    def map_keyframe(self, kf: Keyframe, window: list[Keyframe], evidence: list[Keyframe]) -> dict:
        """Everything a keyframe triggers, in the paper's order: gate + insert, optimise the
        window (+ train the uncertainty model), cleanup; before them the window's poses are
        aligned jointly (``window_align``)."""
        # keyframes hold the map's brightness only with exposure_compensation, and the joint
        # alignment compares them at a fixed exposure
        align = self.cfg.window_align and self.cfg.exposure_compensation and len(window) > 1
        # before the insertion, so the new keyframe's Gaussians go in at its aligned pose
        corrections = self.align_window(window) if align else None
        info = self.insert(kf)
        if corrections is not None:
            info["window_corrections_m"] = corrections
        iters = self.cfg.first_iterations if self.num_keyframes_mapped == 0 else self.cfg.iterations
        info["loss"] = self.optimise(window, iters)
        if self.cfg.pose_refine and len(window) > 1:
            # the oldest window keyframe stays fixed: with the keyframes before it, it holds
            # the gauge of the map the others are aligned to
            info["pose_corrections_m"] = self.refine_poses(window[1:])
        self.num_keyframes_mapped += 1
        info["decayed"] = 0
        if self.num_keyframes_mapped % self.cfg.cleanup_every == 0:
            info["decayed"] = self.cleanup(evidence)
        return info

    def refine(self, keyframes: list[Keyframe], evidence: list[Keyframe]) -> dict:
        """Global refinement over all keyframes (poses fixed, no uncertainty training, no
        densification), then a final cleanup."""
        iters = min(self.cfg.final_max_iterations,
                    self.cfg.final_iterations_per_keyframe * len(keyframes))
        loss = self.optimise(keyframes, iters, train_uncertainty=False, densify=False)
        self.map.prune(self.cfg.prune_opacity, self.cfg.prune_max_scale)
        return {"iterations": iters, "loss": loss, "decayed": self.cleanup(evidence)}
