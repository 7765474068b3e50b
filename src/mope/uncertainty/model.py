"""The per-frame uncertainty model beta_t (WildGS-SLAM): a small MLP on frozen feature cells,
trained online by the mapper from the rendering residuals.

    beta = softplus(MLP(f)) per feature cell, clipped >= beta_min, bilinearly upsampled;
    L_unc = mean_cells[ L'_SSIM / beta^2 + 0.5 log beta + lambda_1 L_depth / beta^2 ]
            + lambda_reg * mean_cells Var(beta over the cells whose features are similar)

The pure functions below compute the pieces; ``UncertaintyModel`` holds the MLP and its Adam
optimiser. The mapper owns the training loop: ``model.loss(...)`` then ``model.step(loss)``.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from mope.uncertainty.config import UncertaintyConfig


class UncertaintyMLP(nn.Module):
    """(N, C) features -> (N,) beta > 0: Linear-[LayerNorm]-ReLU-Dropout x2, Linear, softplus."""

    def __init__(self, in_dim: int = 384, hidden: int = 64, layer_norm: bool = True,
                 dropout: float = 0.2) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(2):
            lin = nn.Linear(in_dim if i == 0 else hidden, hidden)
            nn.init.kaiming_uniform_(lin.weight, nonlinearity="relu")  # WildGS-SLAM's he_uniform
            layers += [lin, nn.LayerNorm(hidden) if layer_norm else nn.Identity(), nn.ReLU()]
            if dropout > 0:
                layers.append(nn.Dropout(dropout))  # active in train() only, unlike the original
        self.hidden = nn.Sequential(*layers)
        self.out = nn.Linear(hidden, 1)
        nn.init.kaiming_uniform_(self.out.weight, nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        return F.softplus(self.out(self.hidden(x)))[..., 0]


def _gaussian_window(size: int, sigma: float, device, dtype) -> Tensor:
    x = torch.arange(size, device=device, dtype=dtype) - size // 2
    g = torch.exp(-(x * x) / (2 * sigma * sigma))
    return g / g.sum()


def ssim_residual(render: Tensor, image: Tensor, *, window: int = 7, sigma: float = 1.5,
                  clip_cs: float = 0.98, weight: float = 668.42, clip: float = 5.0) -> Tensor:
    """L'_SSIM: per-pixel SSIM-based residual of NeRF-on-the-Go / WildGS-SLAM.

    ``clip(weight * (1 - l)(1 - c)(1 - s), max=clip)`` averaged over colour channels, where l, c,
    s are SSIM's luminance, contrast and structure terms over a Gaussian window (zero padding, as
    the original), with c and s clipped at ``clip_cs``. The product form is large only where all
    three disagree, which is why it is robust to exposure changes and noise.

    Args: render, image (H, W, 3) in [0, 1]. Returns (H, W).
    (kornia.metrics.ssim returns only the combined SSIM, not the three terms, hence by hand.)
    """
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    c3 = c2 / 2
    x = render.permute(2, 0, 1)[None]
    y = image.permute(2, 0, 1)[None]
    ch = x.shape[1]
    g = _gaussian_window(window, sigma, x.device, x.dtype)
    win = (g[:, None] * g[None, :]).expand(ch, 1, window, window).contiguous()
    pad = window // 2

    def blur(t: Tensor) -> Tensor:
        return F.conv2d(t, win, padding=pad, groups=ch)

    mu_x, mu_y = blur(x), blur(y)
    eps = torch.finfo(x.dtype).eps
    var_x = (blur(x * x) - mu_x * mu_x).clamp_min(eps)
    var_y = (blur(y * y) - mu_y * mu_y).clamp_min(eps)
    sd_x, sd_y = var_x.sqrt(), var_y.sqrt()
    cov = blur(x * y) - mu_x * mu_y
    cov = torch.sign(cov) * torch.minimum(sd_x * sd_y, cov.abs())
    lum = (2 * mu_x * mu_y + c1) / (mu_x * mu_x + mu_y * mu_y + c1)
    con = ((2 * sd_x * sd_y + c2) / (var_x + var_y + c2)).clamp(max=clip_cs)
    struct = ((cov + c3) / (sd_x * sd_y + c3)).clamp(max=clip_cs)
    res = (weight * (1 - lum) * (1 - con) * (1 - struct)).clamp(max=clip)
    return res.mean(1)[0]


def to_cells(x: Tensor, hw: tuple[int, int]) -> Tensor:
    """(H, W) per-pixel map -> (h, w) cell averages (area resampling: every pixel of a cell counts,
    where WildGS-SLAM's bilinear downsampling picks a few)."""
    if tuple(x.shape[-2:]) == tuple(hw):
        return x
    return F.interpolate(x[None, None], size=hw, mode="area")[0, 0]


def median_filter(x: Tensor, k: int) -> Tensor:
    """(h, w) -> (h, w) k x k median (replicate padding)."""
    if k <= 1:
        return x
    import kornia

    p = k // 2
    xp = F.pad(x[None, None], (p, p, p, p), mode="replicate")
    return kornia.filters.median_blur(xp, (k, k))[0, 0, p:-p, p:-p]


def similarity_variance(beta: Tensor, feats: Tensor, *, threshold: float = 0.75,
                        topk: int = 128) -> Tensor:
    """Feature-similarity variance regulariser (NeRF-on-the-Go eqs. 2-3, WildGS-SLAM).

    For each cell i, S_i = the cells among its ``topk`` most cosine-similar (itself included) whose
    similarity exceeds ``threshold``; the loss is mean_i Var_{j in S_i}(beta_j), pulling cells that
    look alike towards the same uncertainty.

    Args: beta (N,), feats (N, C). Returns a scalar.
    """
    if beta.shape[0] != feats.shape[0]:
        raise ValueError(f"similarity_variance: beta has {beta.shape[0]} cells, feats {feats.shape[0]}")
    fn = F.normalize(feats, dim=-1)
    sim = fn @ fn.T
    k = min(int(topk), sim.shape[1])
    top_sim, top_idx = torch.topk(sim, k=k, dim=-1)
    # S_i as a dense (N, N) 0/1 matrix (the size of sim), not a gather beta[top_idx]: the gather's
    # backward accumulates into beta with index_put_, whose CPU summation order changes with
    # thread timing, so two runs of the same seed drifted apart (measured: mapping diverged at
    # the first keyframe with 2 threads). Matmul and row sums reduce in a fixed order.
    m = (top_sim > threshold).to(beta.dtype)
    w = torch.zeros_like(sim, dtype=beta.dtype).scatter_(1, top_idx, m)  # (N, N)
    cnt = w.sum(-1).clamp_min(1.0)
    mean = (w @ beta) / cnt
    var = (w * (beta[None, :] - mean[:, None]) ** 2).sum(-1) / cnt
    return var.mean()


def uncertainty_nll(beta: Tensor, ssim_res: Tensor, depth_res: Tensor, valid: Tensor, *,
                    lambda_depth: float = 0.2) -> Tensor:
    """mean over valid cells of L'_SSIM / beta^2 + 0.5 log beta + lambda_1 L_depth / beta^2.

    Args: beta, ssim_res, depth_res (h, w) (beta already clipped), valid (h, w) bool.
    Returns a scalar (0 with a gradient path when no cell is valid).
    """
    per = (ssim_res + lambda_depth * depth_res) / (beta * beta) + 0.5 * torch.log(beta)
    n = valid.sum()
    if int(n) == 0:
        return (beta * 0).sum()
    return (per * valid).sum() / n


class UncertaintyModel:
    """The MLP and its Adam optimiser. Everything the mapper needs:

    ``predict(feats (C,h,w), out_hw) -> beta (H, W)``, ``loss(...) -> scalar``, ``step(loss)``,
    ``train_step(...)``, ``state_dict()`` / ``load_state_dict()`` (saved with the map).
    """

    def __init__(self, cfg: UncertaintyConfig | None = None, device: torch.device | str = "cpu") -> None:
        self.cfg = cfg or UncertaintyConfig()
        self.device = torch.device(device)
        with torch.random.fork_rng(devices=[]):  # seeded init without touching the global RNG
            torch.manual_seed(int(self.cfg.seed))
            self.mlp = UncertaintyMLP(self.cfg.feature_dim, self.cfg.hidden, self.cfg.layer_norm,
                                      self.cfg.dropout).to(self.device)
        self.optimizer = torch.optim.Adam(self.mlp.parameters(), lr=self.cfg.lr,
                                          weight_decay=self.cfg.weight_decay)
        self.steps = 0

    # --- forward ---------------------------------------------------------------------------------
    def _check_feats(self, feats: Tensor) -> Tensor:
        if feats.ndim != 3 or feats.shape[0] != self.cfg.feature_dim:
            raise ValueError(f"UncertaintyModel: feats must be ({self.cfg.feature_dim}, h, w), "
                             f"got {tuple(feats.shape)}")
        return feats.to(self.device, torch.float32)

    def cell_beta(self, feats: Tensor) -> Tensor:
        """(C, h, w) -> (h, w) raw softplus output (not clipped), with grad in the current mode."""
        feats = self._check_feats(feats)
        c, h, w = feats.shape
        return self.mlp(feats.reshape(c, h * w).T).reshape(h, w)

    @torch.no_grad()
    def predict(self, feats: Tensor, out_hw: tuple[int, int] | None = None) -> Tensor:
        """beta_t: (C, h, w) -> (H, W) (or (h, w) without ``out_hw``), >= beta_min, eval mode."""
        was_training = self.mlp.training
        self.mlp.eval()  # dropout off at inference (the original left it on)
        try:
            beta = self.cell_beta(feats).clamp_min(self.cfg.beta_min)
        finally:
            self.mlp.train(was_training)
        if out_hw is not None and tuple(out_hw) != tuple(beta.shape):
            beta = F.interpolate(beta[None, None], size=tuple(out_hw), mode="bilinear",
                                 align_corners=False)[0, 0]
            beta = beta.clamp_min(self.cfg.beta_min)
        return beta

    # --- training --------------------------------------------------------------------------------
    def residuals(self, hw: tuple[int, int], render_rgb: Tensor, image: Tensor, render_depth: Tensor | None,
                  depth: Tensor | None, render_alpha: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """Cell-resolution (h, w) L'_SSIM, L_depth and the opacity mask, all without gradients."""
        cfg = self.cfg
        with torch.no_grad():
            render_rgb = torch.as_tensor(render_rgb, device=self.device, dtype=torch.float32).detach()
            image = torch.as_tensor(image, device=self.device, dtype=torch.float32).detach()
            if render_rgb.shape != image.shape or render_rgb.ndim != 3 or render_rgb.shape[-1] != 3:
                raise ValueError(f"UncertaintyModel.loss: render_rgb {tuple(render_rgb.shape)} and "
                                 f"image {tuple(image.shape)} must both be (H, W, 3)")
            H, W = image.shape[:2]
            ssim = ssim_residual(render_rgb, image, window=cfg.ssim_window, sigma=cfg.ssim_sigma,
                                 clip_cs=cfg.ssim_clip_cs, weight=cfg.ssim_weight, clip=cfg.residual_clip)
            if render_alpha is None:
                alpha = torch.ones(H, W, device=self.device)
            else:
                alpha = torch.as_tensor(render_alpha, device=self.device, dtype=torch.float32).detach()
                if alpha.shape != (H, W):
                    raise ValueError(f"UncertaintyModel.loss: render_alpha must be ({H}, {W}), got "
                                     f"{tuple(alpha.shape)}")
            ssim = ssim * alpha  # as WildGS-SLAM: the residual is weighted by the opacity
            ssim_c = median_filter(to_cells(ssim, hw), cfg.median_filter)
            alpha_c = to_cells(alpha, hw)
            depth_c = torch.zeros(hw, device=self.device)
            if depth is not None and render_depth is not None:
                d = torch.as_tensor(depth, device=self.device, dtype=torch.float32).detach()
                rd = torch.as_tensor(render_depth, device=self.device, dtype=torch.float32).detach()
                if d.shape != (H, W) or rd.shape != (H, W):
                    raise ValueError(f"UncertaintyModel.loss: depth {tuple(d.shape)} and render_depth "
                                     f"{tuple(rd.shape)} must be ({H}, {W})")
                pos = d[d > 0.01]
                far = min(cfg.depth_max_factor * float(pos.median()), cfg.depth_max) if pos.numel() else 0.0
                ok = (d > 0.01) & (d < far)
                res = ((rd - d).abs() * ok).clamp(max=cfg.residual_clip)
                # Average over the valid pixels of a cell only (holes are not zero residual).
                num, den = to_cells(res, hw), to_cells(ok.float(), hw)
                depth_c = torch.where(den > 0, num / den.clamp_min(1e-6), torch.zeros_like(num))
            valid = alpha_c > cfg.alpha_threshold
        return ssim_c, depth_c, valid

    def loss(self, feats: Tensor, render_rgb: Tensor, image: Tensor, render_depth: Tensor | None = None,
             depth: Tensor | None = None, render_alpha: Tensor | None = None) -> Tensor:
        """The uncertainty loss of one frame (scalar); gradients reach only the MLP.

        Args:
            feats: (C, h, w) the frame's features.
            render_rgb, image: (H, W, 3) rendered and observed colour in [0, 1].
            render_depth, depth: (H, W) rendered and observed depth in m (0 = invalid), or None.
            render_alpha: (H, W) rendered opacity, or None (= 1).
        """
        feats = self._check_feats(feats)
        res = self.residuals(tuple(feats.shape[-2:]), render_rgb, image, render_depth, depth, render_alpha)
        return self.loss_from_residuals(feats, *res)

    def step(self, loss: Tensor) -> float:
        """zero_grad, backward, one Adam step. Returns the loss value."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.steps += 1
        return float(loss.detach())

    def train_step(self, feats: Tensor, render_rgb: Tensor, image: Tensor, render_depth: Tensor | None = None,
                   depth: Tensor | None = None, render_alpha: Tensor | None = None,
                   iters: int | None = None) -> float:
        """``iters`` (default ``cfg.train_iters``) Adam steps on one frame's loss; the last loss.

        The residuals do not depend on the MLP, so they are computed once."""
        cfg = self.cfg
        feats = self._check_feats(feats)
        hw = tuple(feats.shape[-2:])
        res = self.residuals(hw, render_rgb, image, render_depth, depth, render_alpha)
        last = math.nan
        for _ in range(int(cfg.train_iters if iters is None else iters)):
            last = self.step(self.loss_from_residuals(feats, *res))
        return last

    def loss_from_residuals(self, feats: Tensor, ssim_c: Tensor, depth_c: Tensor, valid: Tensor) -> Tensor:
        """``loss`` from the output of ``residuals`` (which do not depend on the MLP, so a mapper
        that revisits a keyframe can keep them with the features)."""
        cfg = self.cfg
        feats = self._check_feats(feats)
        self.mlp.train()
        raw = self.cell_beta(feats)
        beta = raw.clamp_min(cfg.beta_min) + cfg.beta_eps
        total = uncertainty_nll(beta, ssim_c, depth_c, valid, lambda_depth=cfg.lambda_depth)
        if cfg.lambda_reg > 0:
            s = cfg.reg_stride
            f_sub = feats[:, ::s, ::s]
            total = total + cfg.lambda_reg * similarity_variance(
                raw[::s, ::s].reshape(-1), f_sub.reshape(f_sub.shape[0], -1).T,
                threshold=cfg.sim_threshold, topk=cfg.sim_topk)
        return total

    # --- persistence -----------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"config": self.cfg.to_dict(), "mlp": self.mlp.state_dict(),
                "optimizer": self.optimizer.state_dict(), "steps": self.steps,
                "training": self.mlp.training}

    def load_state_dict(self, state: dict) -> None:
        for k in ("mlp", "optimizer"):
            if k not in state:
                raise ValueError(f"UncertaintyModel.load_state_dict: missing {k!r}")
        saved = state.get("config", {})
        for k in ("feature_dim", "hidden", "layer_norm"):
            if k in saved and saved[k] != getattr(self.cfg, k):
                raise ValueError(f"UncertaintyModel.load_state_dict: saved {k}={saved[k]!r} differs "
                                 f"from this model's {getattr(self.cfg, k)!r}")
        self.mlp.load_state_dict(state["mlp"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.steps = int(state.get("steps", 0))
        self.mlp.train(bool(state.get("training", self.mlp.training)))

    def save(self, path) -> None:
        """Write ``state_dict()`` to ``path`` (torch.save)."""
        torch.save(self.state_dict(), path)

    def load(self, path) -> None:
        """Read weights written by ``save``; a clear error names a missing or bad file."""
        from pathlib import Path

        from mope.data.frame import DataError

        path = Path(path)
        if not path.is_file():
            raise DataError(f"uncertainty model weights not found: {path}")
        try:
            state = torch.load(path, map_location=self.device, weights_only=True)
        except Exception as e:
            raise DataError(f"uncertainty model weights {path} could not be read: {e}") from e
        self.load_state_dict(state)
