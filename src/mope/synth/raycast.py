"""Analytic ray casting against the few primitives the synthetic scenes are made of (pure numpy).

This is the benchmark's own, independent renderer: the system under test renders with Gaussians,
so the ground truth must never come from that code. Every function works on a batch of rays that
share one origin (a pinhole camera):

  * ``o`` (3,) float32, the ray origin (camera centre, world frame);
  * ``d`` (N, 3) float32, ray directions, *not* normalised. The generator uses
    ``d = R_c2w @ ((u - cx) / fx, (v - cy) / fy, 1)``, so the ray parameter ``t`` of a hit
    ``p = o + t d`` is exactly the camera z-depth of that hit.

Misses are ``+inf``. Hits closer than ``T_MIN`` are ignored (nothing sits on the lens).
"""

from __future__ import annotations

import numpy as np

T_MIN = 1e-3
INF = np.float32(np.inf)


def rowdot(d: np.ndarray, v) -> np.ndarray:
    """(N, 3) . (3,) -> (N,). Written out instead of ``d @ v``: that is a BLAS call, and a
    multithreaded BLAS spin-waits on such small products, doubling the CPU time of a frame."""
    return d[:, 0] * v[0] + d[:, 1] * v[1] + d[:, 2] * v[2]


def ray_box_interior(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exit of rays that start inside an axis-aligned box (the room's walls, floor and ceiling).

    Args: o (3,), d (N, 3), lo / hi (3,) box corners with lo < hi and lo < o < hi.
    Returns: t (N,) float32, axis (N,) int8 in {0, 1, 2} of the plane hit, and side (N,) int8:
        1 for the ``hi`` plane, 0 for the ``lo`` plane (face index ``2 * axis + side``).
    """
    n = d.shape[0]
    t = np.full(n, INF, np.float32)
    axis = np.zeros(n, np.int8)
    side = np.zeros(n, np.int8)
    for a in range(3):  # one axis at a time on (N,) columns: cheaper than (N, 3) reductions
        da = d[:, a]
        pos = da > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (np.where(pos, hi[a], lo[a]) - o[a]) / da
        upd = ta < t  # false for NaN (da = 0) and keeps the nearest positive exit
        upd &= ta > 0
        t[upd] = ta[upd]
        axis[upd] = a
        side[upd] = pos[upd]
    return t, axis, side


def ray_box(o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray]:
    """Entry of rays into a solid axis-aligned box (slab test), seen from outside.

    Args: o (3,), d (N, 3), lo / hi (3,).
    Returns: t (N,) float32 (inf on a miss) and axis (N,) int8 of the entry face; the outward
        normal there is ``-sign(d[axis])`` along that axis.
    """
    n = d.shape[0]
    t_near = np.full(n, -INF, np.float32)
    t_far = np.full(n, INF, np.float32)
    axis = np.zeros(n, np.int8)
    for a in range(3):
        da = d[:, a]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = (1.0 / da).astype(np.float32)
            t1 = (lo[a] - o[a]) * inv
            t2 = (hi[a] - o[a]) * inv
        # fmin/fmax ignore the NaN of 0 * inf (a ray parallel to, and on, a slab plane)
        lo_t, hi_t = np.fmin(t1, t2), np.fmax(t1, t2)
        upd = lo_t > t_near
        t_near = np.where(upd, lo_t, t_near)
        axis[upd] = a
        t_far = np.fmin(t_far, hi_t)
    hit = (t_near <= t_far) & (t_near > T_MIN)
    return np.where(hit, t_near, INF).astype(np.float32), axis


def ray_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float,
               dd: np.ndarray | None = None) -> np.ndarray:
    """First hit of rays with a sphere (centre c (3,), radius r). Returns t (N,), inf on a miss.

    ``dd`` (N,) optionally passes the precomputed squared ray lengths d . d.
    """
    oc = (o - c).astype(np.float32)
    a = np.einsum("ij,ij->i", d, d) if dd is None else dd
    b = rowdot(d, oc)
    cc = float(oc @ oc) - r * r
    h = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(h)) / a
    return np.where((h >= 0) & (t > T_MIN), t, INF).astype(np.float32)


def ray_capsule(o: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray, r: float,
                dd: np.ndarray | None = None) -> np.ndarray:
    """First hit of rays with a capsule (segment a-b (3,) swept by radius r). Returns t (N,).

    The closed form of Inigo Quilez's capsule intersector, generalised to unnormalised ``d``;
    ``dd`` (N,) optionally passes the precomputed d . d.
    """
    ba = (b - a).astype(np.float32)
    oa = (o - a).astype(np.float32)
    baba = float(ba @ ba)
    baoa = float(ba @ oa)
    oaoa = float(oa @ oa)
    dd = np.einsum("ij,ij->i", d, d) if dd is None else dd
    bard = rowdot(d, ba)
    rdoa = rowdot(d, oa)
    k2 = baba * dd - bard * bard
    k1 = baba * rdoa - baoa * bard
    k0 = baba * oaoa - baoa * baoa - r * r * baba
    h = k1 * k1 - k2 * k0
    with np.errstate(invalid="ignore", divide="ignore"):
        t_body = (-k1 - np.sqrt(h)) / k2
    y = baoa + t_body * bard
    cyl = (h >= 0) & (k2 > 1e-12)
    body = cyl & (y > 0) & (y < baba) & (t_body > T_MIN)
    t = np.where(body, t_body, INF).astype(np.float32)
    # end caps, only for rays that can still hit one: the sphere at whichever end the cylinder
    # hit fell beyond (a if y <= 0 else b); rays parallel to the axis (k2 ~ 0): the nearer cap
    need = np.nonzero(~body & ((h >= 0) | (k2 <= 1e-12)))[0]
    if need.size:
        dn, ddn = d[need], dd[need]
        t_a = ray_sphere(o, dn, a, r, ddn)
        t_b = ray_sphere(o, dn, b, r, ddn)
        yn = y[need]
        t[need] = np.where(cyl[need], np.where(yn <= 0, t_a, t_b), np.fmin(t_a, t_b))
    return t


def capsule_normal(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit normal at surface points p (N, 3) of capsule a-b, and the axial coordinate
    h (N,) in [0, 1] of each point's closest axis point (used for texture coordinates)."""
    ba = b - a
    pa = p - a
    h = np.clip(rowdot(pa, ba) / float(ba @ ba), 0.0, 1.0)
    n = pa - h[:, None] * ba
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
    return n.astype(np.float32), h.astype(np.float32)


def nearest(*ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest of several hit arrays t_k (N,). Returns (t (N,), index k (N,) int16; -1 = no hit)."""
    stack = np.stack(ts, axis=0)
    k = np.argmin(stack, axis=0).astype(np.int16)
    t = np.take_along_axis(stack, k[None].astype(np.int64), axis=0)[0]
    return t, np.where(np.isfinite(t), k, -1).astype(np.int16)
