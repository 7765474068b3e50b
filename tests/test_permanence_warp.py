"""The SE(3) warp of the previous log-odds: analytic reprojections, kornia's depth warp, validity."""

import math
from pathlib import Path

import cv2
import kornia
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mope.geometry import project, se3_exp, transform_points, unproject
from mope.permanence import warp_log_odds

H, W = 48, 64
K = torch.tensor([[60.0, 0.0, 31.7], [0.0, 58.0, 24.3], [0.0, 0.0, 1.0]])
EYE = torch.eye(4, dtype=torch.float64)


def _linear_L(a=0.05, b=-0.03, c=0.4):
    """L(u, v) = a u + b v + c at pixel centres: bilinear interpolation reproduces it exactly."""
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    return (a * u + b * v + c).to(torch.float32), (a, b, c)


def _pose(tx=0.0, ty=0.0, tz=0.0, rx=0.0, ry=0.0, rz=0.0):
    return se3_exp(torch.tensor([tx, ty, tz, rx, ry, rz], dtype=torch.float64))


def test_identity_pose_returns_input():
    g = torch.Generator().manual_seed(0)
    L = torch.randn(H, W, generator=g) * 3
    # smooth depth (a slanted plane with mild noise): rough depth would make the occlusion test
    # (nearest of the four pixels around the sample) flag the far side of every step
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    D = 1.0 + 0.02 * u + 0.01 * v + 0.01 * torch.rand(H, W, generator=g)
    Lw, valid = warp_log_odds(L, D, EYE, EYE, K, D)
    assert valid.all()
    assert torch.allclose(Lw, L, atol=2e-4)  # float32 grid rounding
    # a pose far from the origin, same for both frames: still the identity
    T = _pose(12.0, -7.0, 30.0, 0.3, -1.1, 2.0)
    Lw2, valid2 = warp_log_odds(L, D, T, T, K, D)
    assert valid2.all() and torch.allclose(Lw2, L, atol=1e-4)


def test_pure_translation_integer_shift():
    # fronto-parallel wall at Z; the current camera sits t to the right of the previous one, so a
    # current pixel u sees what the previous camera saw at u + fx t / Z (here exactly 3 px)
    g = torch.Generator().manual_seed(1)
    L = torch.randn(H, W, generator=g)
    Z = 2.0
    t = 3.0 * Z / K[0, 0].item()
    D = torch.full((H, W), Z)
    Lw, valid = warp_log_odds(L, D, EYE, _pose(tx=t), K, D)
    assert torch.allclose(Lw[:, : W - 3], L[:, 3:], atol=1e-4)
    assert valid[:, : W - 3].all() and not valid[:, W - 3:].any()  # those left the previous image
    assert (Lw[:, W - 3:] == 0).all()


def test_pure_translation_half_pixel_and_depth_dependence():
    L, (a, b, c) = _linear_L()
    # a slanted depth: the shift fx t / Z varies per pixel
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    D = 1.5 + 0.02 * u
    t_x, t_y = 0.04, -0.03
    Lw, valid = warp_log_odds(L, D, EYE, _pose(tx=t_x, ty=t_y), K, None)
    u_prev = u + K[0, 0] * t_x / D
    v_prev = v + K[1, 1] * t_y / D
    inside = (u_prev >= 0.5) & (u_prev <= W - 0.5) & (v_prev >= 0.5) & (v_prev <= H - 0.5)
    expect = a * u_prev + b * v_prev + c
    assert valid[inside].all()
    assert torch.allclose(Lw[inside], expect[inside], atol=1e-4)
    out = (u_prev < 0) | (u_prev >= W) | (v_prev < 0) | (v_prev >= H)
    assert out.any() and not valid[out].any()


def test_pure_rotation_matches_homography():
    L, (a, b, c) = _linear_L()
    D = 1.0 + torch.rand(H, W, generator=torch.Generator().manual_seed(2))  # depth must not matter
    R_cur = _pose(ry=0.05, rx=-0.02)
    Lw, valid = warp_log_odds(L, D, EYE, R_cur, K, None)
    # analytic: x_prev ~ K R K^-1 [u, v, 1] (rotation only), computed in float64
    Kd = K.double()
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5,
                          torch.arange(W, dtype=torch.float64) + 0.5, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1)
    q = pix @ (Kd @ R_cur[:3, :3] @ torch.linalg.inv(Kd)).T
    up, vp = q[..., 0] / q[..., 2], q[..., 1] / q[..., 2]
    inside = (up >= 0.5) & (up <= W - 0.5) & (vp >= 0.5) & (vp <= H - 0.5)
    assert inside.float().mean() > 0.5
    expect = (a * up + b * vp + c).float()
    assert valid[inside].all()
    assert torch.allclose(Lw[inside], expect[inside], atol=1e-4)
    out = (up < 0) | (up >= W) | (vp < 0) | (vp >= H)
    assert out.any() and not valid[out].any()
    # a rotation by more than the field of view: everything leaves the previous frame
    _, v_all = warp_log_odds(L, D, EYE, _pose(ry=math.pi / 2), K, None)
    assert not v_all.any()


def test_agrees_with_kornia_warp_frame_depth():
    g = torch.Generator().manual_seed(3)
    # smooth L (kornia blends with zeros outside the image, we clamp: compare the interior)
    L = torch.nn.functional.avg_pool2d(torch.randn(1, 1, H, W, generator=g), 5, 1, 2)[0, 0] * 5
    D = 2.0 + 0.5 * torch.rand(H, W, generator=g)
    T_prev = _pose(0.3, -0.1, 0.2, 0.05, 0.1, -0.02)
    T_cur = T_prev @ _pose(0.05, -0.02, 0.03, 0.01, 0.02, -0.015)
    Lw, valid = warp_log_odds(L, D, T_prev, T_cur, K, None)
    # kornia: integer pixel centres (align_corners=True) -> same geometry with cx, cy shifted by 0.5
    Kk = K.clone()
    Kk[0, 2] -= 0.5
    Kk[1, 2] -= 0.5
    rel = (torch.linalg.inv(T_prev) @ T_cur).float()
    ref = kornia.geometry.depth.warp_frame_depth(L[None, None], D[None, None], rel[None], Kk[None])[0, 0]
    # interior: the projected point is at least one pixel away from the border
    pts = transform_points(rel, unproject(D, K))
    uv, z = project(pts, K)
    interior = (uv[..., 0] > 1.0) & (uv[..., 0] < W - 1.0) & (uv[..., 1] > 1.0) & (uv[..., 1] < H - 1.0)
    assert interior.float().mean() > 0.6
    assert valid[interior].all()
    assert torch.allclose(Lw[interior], ref[interior], atol=1e-4)


def test_occlusion_and_holes():
    # previous frame: a person (1 m) in front of a wall (3 m); now the person has gone
    D_prev = torch.full((H, W), 3.0)
    D_prev[10:30, 20:35] = 1.0
    D_prev[40:44, 5:9] = 0.0  # a sensor hole
    D_cur = torch.full((H, W), 3.0)
    L = torch.full((H, W), 2.5)
    Lw, valid = warp_log_odds(L, D_cur, EYE, EYE, K, D_prev)
    # the uncovered wall was hidden in the previous frame: no prior there (and a one-pixel rim,
    # because the occlusion test takes the nearest of the four pixels around the sample)
    assert not valid[10:30, 20:35].any()
    rim = torch.zeros(H, W, dtype=torch.bool)
    rim[9:31, 19:36] = True
    assert valid[~rim].all()
    assert (Lw[~valid] == 0).all() and torch.allclose(Lw[valid], torch.tensor(2.5))
    # holes in the previous depth give no evidence of an occluder: valid
    assert valid[40:44, 5:9].all()
    # within the tolerance max(5 %, 5 cm) the previous frame saw the same surface: valid
    D_near = torch.full((H, W), 3.0 * 0.96)
    _, v_near = warp_log_odds(L, D_cur, EYE, EYE, K, D_near)
    assert v_near.all()
    D_far = torch.full((H, W), 3.0 * 0.9)
    _, v_far = warp_log_odds(L, D_cur, EYE, EYE, K, D_far, occlusion_rel=0.05, occlusion_abs=0.05)
    assert not v_far.any()
    # at half resolution the uncovered region is invalid too (up to the coarser rim)
    _, v_half = warp_log_odds(L, D_cur, EYE, EYE, K, D_prev, scale=0.5)
    assert not v_half[12:28, 22:33].any()
    rim2 = torch.zeros(H, W, dtype=torch.bool)
    rim2[7:33, 17:38] = True
    assert v_half[~rim2].all()
    # a current point nearer than the previous surface (a person walked in) is not occluded
    D_cur2 = D_cur.clone()
    D_cur2[5:15, 40:50] = 1.2
    _, v2 = warp_log_odds(L, D_cur2, EYE, EYE, K, torch.full((H, W), 3.0))
    assert v2.all()


def test_no_depth_and_behind_camera_invalid():
    L = torch.ones(H, W)
    D = torch.full((H, W), 2.0)
    D[0, :4] = torch.tensor([0.0, -1.0, float("nan"), float("inf")])
    Lw, valid = warp_log_odds(L, D, EYE, EYE, K, D)
    assert not valid[0, :4].any() and valid[0, 4:].all() and valid[1:].all()
    assert torch.isfinite(Lw).all()
    # previous camera 5 m in front of the current one: every point (2 m) is behind it
    _, v_behind = warp_log_odds(L, torch.full((H, W), 2.0), _pose(tz=5.0), EYE, K, None)
    assert not v_behind.any()


def test_reduced_resolution_agrees_with_full():
    L, (a, b, c) = _linear_L()
    D = torch.full((H, W), 2.0)
    T = _pose(tx=0.02, ty=0.01, ry=0.01)
    full, vf = warp_log_odds(L, D, EYE, T, K, D)
    for s in (0.5, 0.25):
        half, vh = warp_log_odds(L, D, EYE, T, K, D, scale=s)
        assert half.shape == (H, W) and vh.shape == (H, W)
        both = vf & vh
        assert both.float().mean() > 0.8
        # the result is linear in (u, v) away from the validity edge, so bilinear upsampling is exact
        inner = both.clone()
        inner[:, -int(4 / s):] = False
        inner[:, : int(4 / s)] = False
        inner[: int(4 / s)] = False
        inner[-int(4 / s):] = False
        assert torch.allclose(half[inner], full[inner], atol=2e-3)
        # validity differs from full resolution only along its edge
        assert (vf ^ vh).float().mean() < 0.1
    with pytest.raises(ValueError, match="scale"):
        warp_log_odds(L, D, EYE, T, K, D, scale=0.0)


def test_batched_equals_loop_and_shape_errors():
    g = torch.Generator().manual_seed(5)
    B = 3
    L = torch.randn(B, H, W, generator=g)
    D = 1.5 + torch.rand(B, H, W, generator=g)
    Dp = 1.5 + torch.rand(B, H, W, generator=g)
    Tp = torch.stack([_pose(0.01 * i, 0, 0, 0, 0.01 * i, 0) for i in range(B)])
    Tc = torch.stack([_pose(0.03, -0.01 * i, 0.02, 0.01, 0, 0) for i in range(B)])
    Lw, valid = warp_log_odds(L, D, Tp, Tc, K, Dp)
    for i in range(B):
        Li, vi = warp_log_odds(L[i], D[i], Tp[i], Tc[i], K, Dp[i])
        assert torch.equal(vi, valid[i])
        assert torch.allclose(Li, Lw[i], atol=1e-6)
    with pytest.raises(ValueError, match="depth_cur"):
        warp_log_odds(L[0], D[0, :10], EYE, EYE, K)
    with pytest.raises(ValueError, match="pose_cur_c2w"):
        warp_log_odds(L[0], D[0], EYE, torch.eye(3), K)
    with pytest.raises(ValueError, match="K"):
        warp_log_odds(L[0], D[0], EYE, EYE, torch.eye(4))
    with pytest.raises(ValueError, match="L_prev"):
        warp_log_odds(torch.zeros(2, 2, 3, 4), D[0], EYE, EYE, K)


def test_real_tum_frames_photometric_consistency():
    """Real data: two TUM fr3/walking_xyz RGB-D frames 3 s apart with mocap ground-truth poses.
    Warping frame A's grey image into frame B (B's depth, the GT relative pose) must explain B on
    static pixels far better than no warp; the pixels the occlusion test (A's depth) rejects must
    be the photometrically inconsistent ones."""
    root = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tum"
    assert root.is_dir(), f"reference data missing: {root}"
    gt = np.loadtxt(root / "groundtruth" / "fr3_walking_xyz.txt")

    def pose(t):
        r = gt[np.argmin(np.abs(gt[:, 0] - t))]
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(r[4:8]).as_matrix()  # TUM: qx qy qz qw (scipy's order)
        T[:3, 3] = r[1:4]
        return torch.tensor(T)

    fr = root / "frames" / "walking_xyz"
    (ta, da), (tb, db) = ("1341846313.592026", "1341846313.592088"), ("1341846316.570121", "1341846316.570146")
    grey = lambda t: torch.tensor(cv2.imread(str(fr / "rgb" / f"{t}.png"), cv2.IMREAD_GRAYSCALE) / 255.0,
                                  dtype=torch.float32)
    depth = lambda t: torch.tensor(cv2.imread(str(fr / "depth" / f"{t}.png"), cv2.IMREAD_UNCHANGED) / 5000.0,
                                   dtype=torch.float32)
    ga, gb, Da, Db = grey(ta), grey(tb), depth(da), depth(db)
    mask_b = cv2.imread(str(fr / "mask" / f"{tb}.png"), cv2.IMREAD_UNCHANGED)
    static = torch.tensor(mask_b > 0) & (gb > 0.02)  # DynaSLAM static mask; people are blacked out
    Kt = torch.tensor([[535.4, 0.0, 320.1], [0.0, 539.2, 247.6], [0.0, 0.0, 1.0]])
    Ta, Tb = pose(float(ta)), pose(float(tb))
    Lw, valid = warp_log_odds(ga, Db, Ta, Tb, Kt, Da)
    Lw0, valid0 = warp_log_odds(ga, Db, Ta, Tb, Kt, None)
    assert valid.float().mean() > 0.2 and (valid & ~valid0).sum() == 0
    sel = valid & static
    err_warp = (Lw - gb).abs()[sel].mean()
    err_none = (ga - gb).abs()[sel].mean()
    assert err_warp < 0.5 * err_none
    rejected = valid0 & ~valid & static
    assert rejected.sum() > 1000
    assert (Lw0 - gb).abs()[rejected].mean() > 2.0 * err_warp
