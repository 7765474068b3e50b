"""Joint window alignment (``tracker.align_window``, ``Mapper.align_window``): keyframes stored at
perturbed poses are pulled back to their true poses by their pairwise residuals alone, on a
scene ray cast independently of the rasteriser and the tracker."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mope.data import Intrinsics
from mope.geometry import se3_exp
from mope.permanence import PermanenceConfig
from mope.slam.config import AblationConfig, MappingConfig, TrackingConfig
from mope.slam.gaussians import GaussianMap
from mope.slam.keyframes import Keyframe, rotation_angle_deg
from mope.slam.mapper import Mapper
from mope.slam.tracker import WindowView, adjoint8, align_window, to_gray

from test_slam_scene import render_room

INTR = Intrinsics(120.0, 120.0, 80.0, 60.0, 160, 120)
K = torch.tensor(INTR.K, dtype=torch.float32)
F64 = torch.float64
# looking into a corner of the room: three walls constrain every direction of the pose
BASE = se3_exp(torch.tensor([0.3, 0.2, 0.5, 0.15, 0.6, 0.0], dtype=F64))
STEPS = ([0.0, 0, 0, 0, 0, 0], [0.04, 0.01, 0.0, 0.0, 0.015, 0.0],
         [0.08, 0.02, 0.0, 0.0, 0.03, 0.0], [0.12, 0.0, 0.015, 0.005, 0.045, 0.0],
         [0.16, -0.02, 0.03, 0.01, 0.06, 0.0])
TRUE = [BASE @ se3_exp(torch.tensor(x, dtype=F64)) for x in STEPS]


def _perturbed(seed: int, first_free: int = 1) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sd = torch.tensor([0.006] * 3 + [0.005] * 3, dtype=F64)
    return [P if k < first_free else P @ se3_exp(torch.randn(6, generator=g, dtype=F64) * sd)
            for k, P in enumerate(TRUE)]


def _errors(poses) -> list[tuple[float, float]]:
    out = []
    for P, Q in zip(TRUE, poses):
        rel = torch.linalg.inv(P) @ Q.to(F64)
        out.append((float(rel[:3, 3].norm()), rotation_angle_deg(rel[:3, :3])))
    return out


def _views(stored) -> list[WindowView]:
    views = []
    for P, Q in zip(TRUE, stored):
        rgb, depth = (torch.from_numpy(a) for a in render_room(P.numpy(), INTR))
        views.append(WindowView(to_gray(rgb), depth, torch.ones_like(depth), depth > 0, Q))
    return views


def test_pair_increment_is_the_adjoint_of_the_reference_pose():
    """The linearisation the joint system is built on: perturbing P_i <- exp(xi_i) P_i and
    P_j <- exp(xi_j) P_j moves T_ij = P_j^-1 P_i by exp(Ad(P_j^-1) (xi_i - xi_j)), to first order
    (the remainder shrinks with the square of the step)."""
    Pi, Pj = TRUE[1], TRUE[4] @ se3_exp(torch.tensor([0.3, -0.1, 0.2, 0.1, 0.2, -0.3], dtype=F64))
    T = torch.linalg.inv(Pj) @ Pi
    g = torch.Generator().manual_seed(3)
    xi_i, xi_j = torch.randn(6, generator=g, dtype=F64), torch.randn(6, generator=g, dtype=F64)
    A = adjoint8(torch.linalg.inv(Pj))[:6, :6]
    rem = []
    for eps in (1e-3, 1e-4):
        moved = torch.linalg.inv(se3_exp(eps * xi_j) @ Pj) @ se3_exp(eps * xi_i) @ Pi
        predicted = se3_exp(A @ (eps * (xi_i - xi_j))) @ T
        rem.append(float((moved - predicted).norm()))
        assert rem[-1] < 1e-2 * float((moved - T).norm())
    assert rem[1] < 0.02 * rem[0]  # second order: 10x smaller step, ~100x smaller remainder


@pytest.mark.parametrize("depth_weight", [1.0, 0.0])  # RGB-D, and photometric only (monocular)
def test_perturbed_window_returns_to_the_true_poses(depth_weight):
    stored = _perturbed(0)
    before = _errors(stored)
    assert min(t for t, _ in before[1:]) > 0.005 and min(r for _, r in before[1:]) > 0.1
    poses, info = align_window(_views(stored), K, TrackingConfig(depth_weight=depth_weight),
                               fixed=1, iterations=8, span=4)
    after = _errors(poses)
    assert torch.equal(poses[0], stored[0])  # the gauge stays
    for (t0, r0), (t1, r1) in zip(before[1:], after[1:]):
        assert t1 < 1e-3 and r1 < 0.02, (before, after)
    assert info["chi2_after"] < 0.05 * info["chi2_before"]


def test_neighbours_only_still_chain_to_the_fixed_keyframe():
    """span 1: each keyframe sees only its neighbours, so the last reaches the gauge through the
    others; two fixed keyframes keep both exactly."""
    stored = _perturbed(1, first_free=2)
    poses, _ = align_window(_views(stored), K, TrackingConfig(), fixed=2, iterations=8, span=1)
    assert torch.equal(poses[0], stored[0]) and torch.equal(poses[1], stored[1])
    after = _errors(poses)
    assert all(t < 1e-3 and r < 0.02 for t, r in after[2:]), after


def _keyframe(index: int, true_pose: torch.Tensor, stored: torch.Tensor) -> Keyframe:
    rgb, depth = (torch.from_numpy(a) for a in render_room(true_pose.numpy(), INTR))
    return Keyframe(index=index, pose_c2w=stored.clone(), rgb=rgb, depth=depth,
                    p=torch.zeros(120, 160), beta=torch.full((120, 160), 0.3), feats=None,
                    m_sem=None)


@pytest.mark.parametrize("max_step, kept", [(0.02, True), (0.002, False)])
def test_mapper_keeps_a_joint_solution_within_its_step_bound(max_step, kept):
    stored = _perturbed(2)
    window = [_keyframe(k, P, Q) for k, (P, Q) in enumerate(zip(TRUE, stored))]
    mapper = Mapper(GaussianMap(), None, K, 160, 120,
                    MappingConfig(window_align=True, window_align_iterations=8,
                                  window_align_span=4, pose_refine_max_step=max_step),
                    PermanenceConfig(), AblationConfig(), backend="auto", seed=0)
    steps = mapper.align_window(window)
    after = _errors([kf.pose_c2w for kf in window])
    if kept:
        assert steps[0] == 0.0 and all(s > 0.002 for s in steps[1:]), steps
        assert all(t < 1e-3 for t, _ in after[1:]), after
        assert mapper.stats["window_alignments"] == 1
    else:  # a correction above the bound is a divergence: nothing moves
        assert steps == [0.0] * 5
        assert all(torch.equal(kf.pose_c2w, Q) for kf, Q in zip(window, stored))
        assert mapper.stats["window_alignments"] == 0


@pytest.mark.parametrize("on", [True, False])
def test_mapping_a_keyframe_aligns_the_window_first_when_on(on):
    """``map_keyframe`` aligns the window (its corrections in the info) and leaves every pose as
    stored when ``window_align`` is off."""
    stored = _perturbed(3)
    window = [_keyframe(k, P, Q) for k, (P, Q) in enumerate(zip(TRUE, stored))]
    mapper = Mapper(GaussianMap(), None, K, 160, 120,
                    MappingConfig(window_align=on, window_align_iterations=8,
                                  window_align_span=4, iterations=2, first_iterations=2),
                    PermanenceConfig(), AblationConfig(), backend="auto", seed=0)
    info = mapper.map_keyframe(window[-1], window, window)
    after = _errors([kf.pose_c2w for kf in window])
    if on:
        assert len(info["window_corrections_m"]) == 5 and info["window_corrections_m"][4] > 0.002
        assert all(t < 1e-3 for t, _ in after[1:]), after
        assert mapper.stats["window_alignments"] == 1
    else:
        assert "window_corrections_m" not in info
        assert all(torch.equal(kf.pose_c2w, Q) for kf, Q in zip(window, stored))
