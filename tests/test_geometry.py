"""SE(3) helpers against independent implementations (scipy's rotations, kornia's Lie groups)."""

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mope.geometry import (invert_pose, pixel_grid, project, quat_to_rotmat, se3_exp, so3_exp,
                           transform_points, unproject)


def test_so3_exp_matches_scipy():
    rng = np.random.default_rng(0)
    for phi in list(rng.normal(size=(5, 3))) + [np.array([1e-9, 0, 0]), np.zeros(3)]:
        R = so3_exp(torch.tensor(phi, dtype=torch.float64)).numpy()
        np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)


def test_se3_exp_matches_kornia():
    import kornia.geometry.liegroup as lg

    xi = torch.tensor([[0.1, -0.2, 0.3, 0.4, -0.5, 0.2], [1e-3, 0, 0, 1e-9, 0, 0]], dtype=torch.float64)
    T = se3_exp(xi)
    # kornia's Se3.exp uses the same (translation, rotation) order
    torch.testing.assert_close(T, lg.Se3.exp(xi).matrix().detach(), atol=1e-10, rtol=0)
    # and the matrix exponential of the twist is the definition
    from scipy.linalg import expm

    from mope.geometry import skew
    X = torch.zeros(4, 4, dtype=torch.float64)
    X[:3, :3], X[:3, 3] = skew(xi[0, 3:]), xi[0, :3]
    np.testing.assert_allclose(T[0].numpy(), expm(X.numpy()), atol=1e-12)


def test_invert_pose_and_quaternions():
    q = torch.tensor([0.9, 0.1, -0.3, 0.2], dtype=torch.float64)
    R = quat_to_rotmat(q).numpy()
    qn = (q / q.norm()).numpy()
    np.testing.assert_allclose(R, Rotation.from_quat([qn[1], qn[2], qn[3], qn[0]]).as_matrix(), atol=1e-12)
    T = se3_exp(torch.tensor([0.3, 0.1, -0.2, 0.2, 0.1, 0.05], dtype=torch.float64))
    torch.testing.assert_close(invert_pose(T) @ T, torch.eye(4, dtype=torch.float64))


def test_unproject_project_round_trip_and_pixel_centres():
    K = torch.tensor([[100.0, 0, 32.0], [0, 110.0, 24.0], [0, 0, 1]], dtype=torch.float64)
    depth = torch.rand(48, 64, dtype=torch.float64) + 0.5
    pts = unproject(depth, K)
    uv, z = project(pts, K)
    torch.testing.assert_close(uv, pixel_grid(48, 64, dtype=torch.float64))
    torch.testing.assert_close(z, depth)
    # the principal point pixel centre maps onto the optical axis
    assert pixel_grid(48, 64)[24, 32].tolist() == [32.5, 24.5]
    T = se3_exp(torch.tensor([0.1, 0, 0, 0, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(transform_points(T, pts)[..., 0], pts[..., 0] + 0.1)
