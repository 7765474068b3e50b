"""The tracker's analytic Jacobians against central finite differences of its own residuals.

On a render of a tilted plane with a texture linear in the image, every residual the tracker
forms is exactly what its Jacobian linearises: bilinear sampling of a linear texture is exact,
central differences are its exact gradient, and the point-to-plane distance to a plane does not
depend on where on the plane the point is sampled. So the columns must agree to rounding."""

from __future__ import annotations

import pytest
import torch

from mope.geometry import se3_exp
from mope.slam.config import TrackingConfig
from mope.slam.tracker import _build_pyramid, _residuals

H, W = 60, 80
K = torch.tensor([[70.0, 0, 40.0], [0, 70.0, 30.0], [0, 0, 1.0]], dtype=torch.float64)


def _plane_render(n, d):
    """Depth (H,W) of the plane n . X = d seen from the camera (n toward the camera side)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5,
                          torch.arange(W, dtype=torch.float64) + 0.5, indexing="ij")
    ray = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)])
    return d / (n[:, None, None] * ray).sum(0), u, v


@pytest.mark.parametrize("residual", ["point_to_plane", "depth"])
def test_jacobian_matches_finite_differences(residual):
    n = torch.tensor([0.25, -0.2, 1.0], dtype=torch.float64)
    n = n / n.norm()
    plane = _plane_render(n, 2.0) if residual == "point_to_plane" else \
        _plane_render(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 2.0)
    r_depth, u, v = plane
    r_gray = 0.3 + 0.004 * u + 0.003 * v  # linear in the image: bilinear sampling is exact
    cfg = TrackingConfig(pyramid_levels=1, depth_residual=residual, robust_scale=1e6)
    # the "current frame": the same plane seen from a slightly moved camera (any frame will do)
    T_true = se3_exp(torch.tensor([0.01, -0.005, 0.02, 0.004, -0.003, 0.002], dtype=torch.float64))
    cur_depth = r_depth.clone()
    cur_gray = (0.3 + 0.004 * u + 0.003 * v) * 0.97 + 0.01
    f = torch.float64
    lvl = _build_pyramid(cur_gray.to(f), cur_depth.to(f), torch.ones(H, W, dtype=f),
                         r_gray.to(f), r_depth.to(f), torch.ones(H, W, dtype=f), K, cfg)[0]
    ab = torch.tensor([1.02, -0.01], dtype=f)
    J, r, w, _ = _residuals(lvl, T_true, ab, cfg)
    valid = w > 0
    assert int(valid.sum()) > 0.5 * r.numel()
    eps = 1e-6
    for k in range(8):
        e = torch.zeros(8, dtype=f)
        e[k] = eps
        if k < 6:
            Tp, Tm, abp, abm = se3_exp(e[:6]) @ T_true, se3_exp(-e[:6]) @ T_true, ab, ab
        else:
            Tp = Tm = T_true
            abp, abm = ab + e[6:], ab - e[6:]
        rp = _residuals(lvl, Tp, abp, cfg)
        rm = _residuals(lvl, Tm, abm, cfg)
        both = valid & (rp[2] > 0) & (rm[2] > 0)
        fd = (rp[1] - rm[1])[both] / (2 * eps)
        an = J[both, k]
        scale = float(an.abs().max()) + 1e-12
        assert float((fd - an).abs().max()) < 1e-5 * scale + 1e-6, (residual, k)


def test_keyframe_residuals_through_the_adjoint_match_finite_differences():
    """The keyframe term is linearised in the keyframe's camera and carried to the render's
    increment by ``adjoint8``: J(A T) Ad(A) must be the derivative of the residual at
    A exp(xi) T."""
    from mope.slam.tracker import adjoint8

    r_depth, u, v = _plane_render(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 2.0)
    r_gray = 0.3 + 0.004 * u + 0.003 * v
    cfg = TrackingConfig(pyramid_levels=1, depth_residual="depth", robust_scale=1e6)
    f = torch.float64
    lvl = _build_pyramid(r_gray.to(f), r_depth.to(f), torch.ones(H, W, dtype=f), r_gray.to(f),
                         r_depth.to(f), torch.ones(H, W, dtype=f), K, cfg)[0]
    A = se3_exp(torch.tensor([0.03, 0.01, -0.02, 0.02, -0.01, 0.03], dtype=f))
    T = se3_exp(torch.tensor([0.01, -0.005, 0.02, 0.004, -0.003, 0.002], dtype=f))
    ab = torch.tensor([1.0, 0.0], dtype=f)
    J, r, w, _ = _residuals(lvl, A @ T, ab, cfg)
    J = J @ adjoint8(A)
    eps = 1e-6
    for k in range(6):
        e = torch.zeros(6, dtype=f)
        e[k] = eps
        rp = _residuals(lvl, A @ se3_exp(e) @ T, ab, cfg)
        rm = _residuals(lvl, A @ se3_exp(-e) @ T, ab, cfg)
        both = (w > 0) & (rp[2] > 0) & (rm[2] > 0)
        assert int(both.sum()) > 0.3 * r.numel()
        fd = (rp[1] - rm[1])[both] / (2 * eps)
        an = J[both, k]
        assert float((fd - an).abs().max()) < 1e-5 * (float(an.abs().max()) + 1e-12) + 1e-6, k
