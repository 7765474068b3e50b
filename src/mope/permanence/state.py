"""The one piece of state Motion Permanence keeps between frames: the log-odds L of the last
committed frame, with that frame's depth and pose (needed to warp L into the next frame)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from .config import PermanenceConfig
from .filter import fuse as _fuse
from .filter import posterior_from_log_odds
from .warp import depth_changes, warp_log_odds


class PosteriorState:
    """Holds L_{t-1}, D_{t-1}, T_c2w_{t-1} between frames.

    ``fuse`` computes the posterior of the current frame from the stored previous frame without
    changing it and keeps the result as *pending*; ``commit`` makes the pending frame the previous
    one. So the orchestrator can fuse with the predicted pose, track, fuse again with the tracked
    pose and commit once.
    """

    def __init__(self, cfg: PermanenceConfig, K: Tensor, height: int, width: int,
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> None:
        if not isinstance(cfg, PermanenceConfig):
            raise ValueError(f"cfg must be a PermanenceConfig, got {type(cfg).__name__}")
        K = torch.as_tensor(K)
        if K.shape != (3, 3):
            raise ValueError(f"K must be (3, 3), got {tuple(K.shape)}")
        if int(height) <= 0 or int(width) <= 0:
            raise ValueError(f"height and width must be positive, got {height} x {width}")
        self.cfg = cfg
        self.device = torch.device(device)
        self.dtype = dtype
        self.K = K.to(self.device, dtype)
        self.height, self.width = int(height), int(width)
        self.reset()

    # ---------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: the next frame is fused without a prior."""
        self._L: Tensor | None = None
        self._depth: Tensor | None = None
        self._pose: Tensor | None = None
        self._pending: tuple[Tensor, Tensor, Tensor] | None = None
        self._moved: Tensor | None = None  # (H, W) float 0/1 of the last committed frame
        self._moved_pending: Tensor | None = None
        self.last_valid: Tensor | None = None
        """(H, W) bool: where the last ``fuse`` had a warped prior (for visualisation)."""
        self.last_posterior: Tensor | None = None
        """(H, W): the posterior the last ``fuse`` returned."""

    @property
    def has_prior(self) -> bool:
        return self._L is not None

    @property
    def log_odds(self) -> Tensor | None:
        """(H, W) log-odds of the last committed frame (None before the first commit)."""
        return self._L

    @property
    def posterior(self) -> Tensor | None:
        """(H, W) posterior of the last committed frame (None before the first commit)."""
        return None if self._L is None else posterior_from_log_odds(self._L, self.cfg)

    def _check(self, name: str, x: Tensor, shape: tuple[int, ...]) -> Tensor:
        if not isinstance(x, Tensor):
            x = torch.as_tensor(x)
        if tuple(x.shape) != shape:
            raise ValueError(f"PosteriorState.fuse: {name} must be {shape}, got {tuple(x.shape)}")
        return x.to(self.device)

    # ---------------------------------------------------------------------------------------------
    def fuse(self, m: Tensor, depth: Tensor, pose_c2w: Tensor) -> Tensor:
        """m (H, W) measurement in [0, 1], depth (H, W) metres (0 = invalid), pose_c2w (4, 4)
        -> posterior p_t (H, W) in [0, 1]. Does not change the stored previous frame."""
        HW = (self.height, self.width)
        m = self._check("m", m, HW).to(self.dtype)
        depth = self._check("depth", depth, HW).to(self.dtype)
        pose = self._check("pose_c2w", pose_c2w, (4, 4)).to(torch.float64)
        if self._L is None or self.cfg.memoryless:
            L_w, valid = None, torch.zeros(HW, dtype=torch.bool, device=self.device)
        else:
            L_w, valid = warp_log_odds(self._L, depth, self._pose, pose, self.K, self._depth,
                                       occlusion_rel=self.cfg.occlusion_rel,
                                       occlusion_abs=self.cfg.occlusion_abs,
                                       scale=self.cfg.filter_scale,
                                       backend=self.cfg.warp_backend)
        L, p = _fuse(m, L_w, valid, self.cfg)
        self._pending = (L, depth, pose)
        self.last_valid = valid
        self.last_posterior = p
        return p

    def motion_history(self, depth: Tensor, pose_c2w: Tensor) -> Tensor:
        """(H, W) bool: where the surface seen now was once seen arriving in front of what the
        frame before saw (``depth_changes``), a memory warped with the camera motion like L:
        set where a surface arrives, cleared where one departs (the older surface it uncovers
        never moved), kept where the depth agrees, unknown (False) where the warp has no prior.
        Kept as pending with the next ``fuse`` and committed with it. depth (H, W) metres,
        pose_c2w (4, 4)."""
        HW = (self.height, self.width)
        depth = self._check("depth", depth, HW).to(self.dtype)
        pose = self._check("pose_c2w", pose_c2w, (4, 4)).to(torch.float64)
        if self._depth is None:
            moved = torch.zeros(HW, dtype=self.dtype, device=self.device)
        else:
            prev = self._moved if self._moved is not None else torch.zeros_like(depth)
            carried, valid = warp_log_odds(prev, depth, self._pose, pose, self.K, self._depth,
                                           occlusion_rel=self.cfg.occlusion_rel,
                                           occlusion_abs=self.cfg.occlusion_abs,
                                           backend=self.cfg.warp_backend)
            arrived, departed = depth_changes(depth, self._pose, pose, self.K, self._depth,
                                              rel=self.cfg.occlusion_rel,
                                              abs_m=self.cfg.occlusion_abs)
            moved = torch.where(arrived, 1.0, torch.where(departed, 0.0,
                                                          (carried > 0.5).to(self.dtype)))
        self._moved_pending = moved
        return moved > 0.5

    def commit(self) -> None:
        """The last ``fuse`` result (L, depth, pose) becomes the previous frame."""
        if self._pending is None:
            raise RuntimeError("PosteriorState.commit: no pending fuse() result to commit")
        self._L, self._depth, self._pose = self._pending
        self._pending = None
        if self._moved_pending is not None:
            self._moved, self._moved_pending = self._moved_pending, None

    # ---------------------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to resume: config, K, size and the committed frame (CPU tensors),
        with its motion history (``motion_history``)."""
        cpu = (lambda x: None if x is None else x.detach().cpu())
        return {"version": 2, "cfg": self.cfg.to_dict(), "K": cpu(self.K),
                "height": self.height, "width": self.width,
                "L": cpu(self._L), "depth": cpu(self._depth), "pose": cpu(self._pose),
                "moved": cpu(self._moved)}

    def load_state_dict(self, d: dict) -> None:
        """Restore from ``state_dict()``; the size must match this state's."""
        for key in ("height", "width", "L", "depth", "pose"):
            if key not in d:
                raise ValueError(f"PosteriorState.load_state_dict: missing key {key!r}")
        if (d["height"], d["width"]) != (self.height, self.width):
            raise ValueError(f"PosteriorState.load_state_dict: saved size {d['height']}x{d['width']}"
                             f" != {self.height}x{self.width}")
        if (d["L"] is None) != (d["depth"] is None) or (d["L"] is None) != (d["pose"] is None):
            raise ValueError("PosteriorState.load_state_dict: L, depth and pose must all be set or "
                             "all be None")
        if "cfg" in d:
            self.cfg = PermanenceConfig.from_dict(d["cfg"])
        if "K" in d:
            self.K = torch.as_tensor(d["K"]).to(self.device, self.dtype)
        self.reset()
        if d["L"] is not None:
            self._L = self._check("L", d["L"], (self.height, self.width)).to(self.dtype)
            self._depth = self._check("depth", d["depth"], (self.height, self.width)).to(self.dtype)
            self._pose = self._check("pose", d["pose"], (4, 4)).to(torch.float64)
        if d.get("moved") is not None:  # version 1 had no motion history
            self._moved = self._check("moved", d["moved"], (self.height, self.width)).to(self.dtype)

    def save(self, path: str | Path) -> None:
        torch.save(self.state_dict(), Path(path))

    def load(self, path: str | Path) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"PosteriorState.load: no file {path}")
        try:
            d = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises several types for a corrupt file
            raise ValueError(f"PosteriorState.load: cannot read {path}: {e}") from e
        if not isinstance(d, dict):
            raise ValueError(f"PosteriorState.load: {path} does not hold a state dict")
        self.load_state_dict(d)
