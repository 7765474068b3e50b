"""Window pose refinement (``Mapper.refine_poses``): a keyframe stored at a perturbed pose is
pulled back toward its true pose by re-aligning it against the map the other keyframes built,
on a scene ray cast independently of the rasteriser and the tracker."""

from __future__ import annotations

import numpy as np
import torch

from mope.data import Intrinsics
from mope.geometry import se3_exp
from mope.permanence import PermanenceConfig
from mope.slam.config import AblationConfig, MappingConfig
from mope.slam.gaussians import GaussianMap
from mope.slam.keyframes import Keyframe, rotation_angle_deg
from mope.slam.mapper import Mapper

from test_slam_scene import render_room

INTR = Intrinsics(120.0, 120.0, 80.0, 60.0, 160, 120)
K = torch.tensor(INTR.K, dtype=torch.float32)


def _keyframe(index: int, true_pose: np.ndarray, stored_pose: torch.Tensor) -> Keyframe:
    rgb, depth = render_room(true_pose, INTR)
    return Keyframe(index=index, pose_c2w=stored_pose.clone(), rgb=torch.from_numpy(rgb),
                    depth=torch.from_numpy(depth), p=torch.zeros(120, 160),
                    beta=torch.full((120, 160), 0.3), feats=None, m_sem=None)


def _errors(kf: Keyframe, true_pose: np.ndarray) -> tuple[float, float]:
    rel = torch.linalg.inv(torch.from_numpy(true_pose)) @ kf.pose_c2w
    return float(rel[:3, 3].norm()), rotation_angle_deg(rel[:3, :3])


def test_refinement_pulls_a_perturbed_keyframe_back_and_leaves_true_ones():
    torch.manual_seed(0)
    # looking into a corner of the room: three walls constrain every direction of the pose
    base = se3_exp(torch.tensor([0.3, 0.2, 0.5, 0.15, 0.6, 0.0], dtype=torch.float64))
    poses = [(base @ se3_exp(torch.tensor(x, dtype=torch.float64))).numpy() for x in
             ([0.0, 0, 0, 0, 0, 0], [0.08, 0.02, 0.0, 0.0, 0.03, 0.0],
              [0.16, -0.02, 0.03, 0.01, 0.06, 0.0])]
    gmap = GaussianMap()
    # a fresh Adam per keyframe, the map the bounds below were set on: the kept Adam's map pulls
    # the keyframe back less (11.7 -> 7.0 mm, 0.41 -> 0.25 deg; docs/decisions.md). The joint
    # window alignment off: it would correct the keyframe before this refinement is called
    mapper = Mapper(gmap, None, K, 160, 120,
                    MappingConfig(pose_refine=False, keep_optimizer_state=False,
                                  window_align=False),
                    PermanenceConfig(), AblationConfig(), backend="auto", seed=0)
    window = []
    for i, P in enumerate(poses[:2]):  # two keyframes at their true poses build the map
        window.append(_keyframe(i, P, torch.from_numpy(P)))
        mapper.map_keyframe(window[-1], window, window)
    # the third keyframe was tracked 1.2 cm / 0.4 deg off; mapping it inserts what it newly sees
    # at that wrong pose and optimises the map with it, as a run would
    delta = torch.tensor([0.008, -0.006, 0.006, 0.004, -0.005, 0.003], dtype=torch.float64)
    wrong = torch.from_numpy(poses[2]) @ se3_exp(delta)
    window.append(_keyframe(2, poses[2], wrong))
    mapper.map_keyframe(window[-1], window, window)
    t0, r0 = _errors(window[2], poses[2])
    assert t0 > 0.01 and r0 > 0.3
    steps = mapper.refine_poses(window[1:])
    t1, r1 = _errors(window[2], poses[2])
    assert steps[1] > 0.0
    print(f"C: {t0 * 1000:.1f} -> {t1 * 1000:.1f} mm, {r0:.2f} -> {r1:.2f} deg")
    assert t1 < 0.5 * t0 and r1 < 0.5 * r0, (t0, t1, r0, r1)
    tb, rb = _errors(window[1], poses[1])  # a keyframe at its true pose stays there
    assert tb < 3e-3 and rb < 0.1, (tb, rb)  # the tracker's own precision here: ~2 mm
