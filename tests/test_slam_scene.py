"""Analytic test scene for the SLAM tests: a closed box room with smooth procedural texture,
ray cast exactly (independent of the rasteriser and of the tracker)."""

from __future__ import annotations

import numpy as np

from mope.data import Intrinsics

# room bounds (x, y, z) in metres; the camera starts near the origin looking +z
LO = np.array([-2.0, -1.5, -1.0])
HI = np.array([2.0, 1.2, 3.0])


def _texture(p: np.ndarray) -> np.ndarray:
    """Smooth colourful texture of world points (...,3) -> rgb (...,3) in [0,1]."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    r = 0.5 + 0.35 * np.sin(3.1 * x + 1.7 * z) * np.cos(2.3 * y)
    g = 0.5 + 0.35 * np.sin(2.2 * y + 0.9 * x + 2.9 * z + 1.0)
    b = 0.5 + 0.35 * np.cos(1.9 * z - 2.7 * x + 0.3) * np.sin(1.3 * y + 0.5)
    return np.stack([r, g, b], -1).clip(0, 1)


def render_room(pose_c2w: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Ray cast the room from camera pose (4,4) -> rgb (H,W,3) float32, depth (H,W) float32 (z)."""
    H, W = intr.height, intr.width
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    R, t = pose_c2w[:3, :3], pose_c2w[:3, 3]
    d = d_cam @ R.T
    best = np.full((H, W), np.inf)
    for axis in range(3):
        for bound in (LO[axis], HI[axis]):
            with np.errstate(divide="ignore", invalid="ignore"):
                s = (bound - t[axis]) / d[..., axis]
            s = np.where(s > 1e-6, s, np.inf)
            best = np.minimum(best, s)
    pts = t + d * best[..., None]
    rgb = _texture(pts).astype(np.float32)
    depth = best.astype(np.float32)  # ray parameter along d_cam with z_cam = 1 -> z depth
    return rgb, depth


def test_room_depth_is_consistent_between_views():
    """The fixture itself: a point seen in view 1 reprojects into view 0 at the depth view 0 sees
    (the analytic ray cast is a valid RGB-D pair generator for the tracker tests)."""
    import torch

    from mope.geometry import project, se3_exp, transform_points, unproject

    intr = Intrinsics(100.0, 100.0, 40.0, 30.0, 80, 60)
    K = torch.tensor(intr.K, dtype=torch.float64)
    P0 = np.eye(4)
    P1 = se3_exp(torch.tensor([0.05, -0.02, 0.03, 0.01, 0.02, -0.01], dtype=torch.float64)).numpy()
    rgb0, d0 = render_room(P0, intr)
    rgb1, d1 = render_room(P1, intr)
    X1 = unproject(torch.from_numpy(d1).double(), K)
    Xw = transform_points(torch.from_numpy(P1), X1)
    uv, z = project(transform_points(torch.linalg.inv(torch.from_numpy(P0)), Xw), K)
    u, v = uv[..., 0], uv[..., 1]
    inside = (u > 1) & (u < 79) & (v > 1) & (v < 59)
    col = u.floor().long().clamp(0, 79)
    row = v.floor().long().clamp(0, 59)
    err = (torch.from_numpy(d0).double()[row, col] - z).abs()[inside]
    assert inside.float().mean() > 0.8
    assert float(err.median()) < 0.02  # nearest-pixel lookup on smooth walls
