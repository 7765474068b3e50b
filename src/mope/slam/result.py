"""``RunResult``: what a finished (or stopped) run leaves for evaluation, taken from the System
once when the frame loop ends, so that metrics and timing read a fixed record rather than the live
system.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping

import numpy as np
import torch


@dataclass(frozen=True)
class FinalMap:
    """The map as the run left it, with the camera it is evaluated in (input resolution).

    ``gaussians`` is the System's map object itself (no copy: nothing changes it once the run
    has ended); ``render`` draws it like ``System.render``."""

    gaussians: object  # mope.slam.gaussians.GaussianMap
    K: torch.Tensor
    width: int
    height: int
    backend: str
    device: torch.device

    def __len__(self) -> int:
        return len(self.gaussians)

    def render(self, pose_c2w):
        """The map rendered (no grad) at a pose (4,4) c2w: mope.render's RenderOutput."""
        from mope.slam.gaussians import render_map

        pose = torch.as_tensor(np.asarray(pose_c2w), dtype=torch.float64, device=self.device)
        with torch.no_grad():
            return render_map(self.gaussians, pose, self.K, self.width, self.height,
                              self.backend)


@dataclass(frozen=True)
class RunResult:
    """A run's outcome. Poses, timestamps and ground truth are keyed by sequence position (the
    frames processed; ground truth only where the frame has it)."""

    preset: str
    """The config's preset name (``SlamConfig.preset``: mope, memoryless, ...)."""
    estimated: Mapping[int, np.ndarray]
    timestamps: Mapping[int, float]
    ground_truth: Mapping[int, np.ndarray]
    final_map: FinalMap
    keyframe_positions: tuple[int, ...]
    lost_frames: int
    mapping_stats: Mapping[str, int]
    stage_ms: Mapping[str, float]
    """Milliseconds summed over the frames, per stage (System.totals)."""
    cpu_ms: float
    """Process CPU time (all threads) spent processing the frames."""
    device: torch.device
    depth_alignment: Mapping | None = None
    """The depth source's summary (a depth network or prior), None without one."""
    person_prior: str = "off"
    person_prior_frames: Mapping[str, int] | None = None
    """Frames the person prior ran on (``ran``) and marked someone on (``marked``)."""
    finish_ms: float | None = None
    """Time of the final refinement; None when the run did not reach it."""
    wall_s: float = 0.0

    @property
    def frames(self) -> int:
        return len(self.estimated)

    @property
    def keyframes(self) -> int:
        return len(self.keyframe_positions)

    @property
    def num_gaussians(self) -> int:
        return len(self.final_map)

    @classmethod
    def from_system(cls, system, estimated: dict, timestamps: dict, ground_truth: dict, *,
                    finish_ms: float | None = None, wall_s: float = 0.0) -> "RunResult":
        """Take the record from ``system`` (a mope.slam.system.System whose frame loop has
        ended); the dicts are copied."""
        cam = system.cam.input
        ds = getattr(system, "depth_source", None)
        return cls(
            preset=system.cfg.preset,
            estimated=MappingProxyType(dict(estimated)),
            timestamps=MappingProxyType(dict(timestamps)),
            ground_truth=MappingProxyType(dict(ground_truth)),
            final_map=FinalMap(system.map, cam.K, cam.w, cam.h, system.backend, system.device),
            keyframe_positions=tuple(k.index for k in system.keyframes.keyframes),
            lost_frames=int(system.lost_frames),
            mapping_stats=MappingProxyType(dict(system.mapper.stats)),
            stage_ms=MappingProxyType(dict(system.totals)),
            cpu_ms=float(system.cpu_ms),
            device=system.device,
            depth_alignment=ds.summary() if ds is not None else None,
            person_prior=system.cfg.semantic.kind if system.semantic is not None else "off",
            person_prior_frames=MappingProxyType(dict(system.prior_frames))
            if system.semantic is not None else None,
            finish_ms=finish_ms,
            wall_s=wall_s,
        )
