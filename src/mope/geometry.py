"""Small SE(3) / camera helpers shared by the pipeline (pure torch, batched, device-agnostic).

Conventions used everywhere in mope:
  * camera frame: OpenCV (x right, y down, z forward);
  * poses are 4x4 matrices; ``T_c2w`` maps camera to world, ``viewmat = inv(T_c2w)`` world to camera;
  * se(3) tangent vectors are ``xi = (rho, phi)`` (translation first, then rotation), left-multiplied:
    ``T_new = exp(xi) @ T``;
  * Gaussian rotations are quaternions ``(w, x, y, z)`` (gsplat's order);
  * pixel centres are at integer + 0.5 (pixel (0, 0) covers [0, 1) x [0, 1)).
"""

from __future__ import annotations

import torch
from torch import Tensor


def skew(v: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def so3_exp(phi: Tensor) -> Tensor:
    """(..., 3) axis-angle -> (..., 3, 3) rotation (Rodrigues, stable near zero)."""
    theta2 = (phi * phi).sum(-1, keepdim=True)[..., None]
    theta = theta2.clamp_min(1e-24).sqrt()
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def se3_exp(xi: Tensor) -> Tensor:
    """(..., 6) tangent (rho, phi) -> (..., 4, 4) pose."""
    rho, phi = xi[..., :3], xi[..., 3:]
    # Rodrigues' coefficients shared by R (as ``so3_exp``) and V: the tracker calls this once per
    # step on a single vector, where each tensor op costs more than its arithmetic
    theta2 = (phi * phi).sum(-1, keepdim=True)[..., None]
    theta = theta2.clamp_min(1e-24).sqrt()
    small = theta2 < 1e-8
    K = skew(phi)
    KK = K @ K
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(K)
    sin = torch.sin(theta)
    a = torch.where(small, 1 - theta2 / 6, sin / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-24))
    c = torch.where(small, 1.0 / 6 - theta2 / 120,
                    (theta - sin) / (theta2 * theta).clamp_min(1e-36))
    V = eye + b * K + c * KK
    T = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = eye + a * K + b * KK
    T[..., :3, 3] = (V @ rho[..., None])[..., 0]
    T[..., 3, 3] = 1
    return T


def invert_pose(T: Tensor) -> Tensor:
    """(..., 4, 4) rigid transform -> its inverse (no general matrix inverse)."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    Ti = torch.zeros_like(T)
    Ti[..., :3, :3] = R.transpose(-1, -2)
    Ti[..., :3, 3:] = -R.transpose(-1, -2) @ t
    Ti[..., 3, 3] = 1
    return Ti


def quat_to_rotmat(q: Tensor) -> Tensor:
    """(..., 4) quaternion (w, x, y, z), any norm -> (..., 3, 3) rotation."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return R.reshape(*q.shape[:-1], 3, 3)


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> Tensor:
    """(H, W, 2) pixel-centre coordinates (u, v) = (col + 0.5, row + 0.5)."""
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype) + 0.5,
                          torch.arange(width, device=device, dtype=dtype) + 0.5, indexing="ij")
    return torch.stack([u, v], dim=-1)


def unproject(depth: Tensor, K: Tensor) -> Tensor:
    """Back-project a depth map. depth (H, W) metres, K (3, 3) -> points (H, W, 3) in the camera frame."""
    H, W = depth.shape[-2:]
    uv = pixel_grid(H, W, depth.device, depth.dtype)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0]
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    return torch.stack([x * depth, y * depth, depth], dim=-1)


def project(points: Tensor, K: Tensor, eps: float = 1e-6) -> tuple[Tensor, Tensor]:
    """Project camera-frame points (..., 3) -> (uv (..., 2), z (...,)). z <= eps gives uv = inf."""
    z = points[..., 2]
    zs = torch.where(z > eps, z, torch.full_like(z, float("inf")))
    u = K[0, 0] * points[..., 0] / zs + K[0, 2]
    v = K[1, 1] * points[..., 1] / zs + K[1, 2]
    return torch.stack([u, v], dim=-1), z


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply a (4, 4) transform to points (..., 3)."""
    return points @ T[:3, :3].transpose(0, 1) + T[:3, 3]
