"""TUM RGB-D format helpers: timestamp association, ground truth per frame, the Bonn correction."""

from __future__ import annotations

import numpy as np

#: TUM's associate.py / evaluate_ate.py default maximum time difference (seconds).
TUM_MAX_DIFF = 0.02


def associate(first: np.ndarray, second: np.ndarray, max_difference: float = TUM_MAX_DIFF,
              offset: float = 0.0) -> list[tuple[int, int]]:
    """Greedy one-to-one timestamp association, the algorithm of TUM's ``associate.py``.

    All pairs with ``|a - (b + offset)| < max_difference`` are sorted by (difference, a, b) and
    taken greedily while both sides are still free; the matches are returned sorted by ``a``.
    Written with numpy windows instead of associate.py's all-pairs Python loop (O(N M)), which
    takes seconds on full sequences; the pair order and hence the result are the same.

    Args:
        first: (N,) timestamps, second: (M,) timestamps (any order).
    Returns:
        list of (i, j) index pairs into ``first`` / ``second``, sorted by first[i].
    """
    a = np.asarray(first, dtype=np.float64).reshape(-1)
    b = np.asarray(second, dtype=np.float64).reshape(-1)
    if len(a) == 0 or len(b) == 0:
        return []
    order = np.argsort(b, kind="stable")
    bs = b[order] + offset
    # windows with a little slack; the exact test below is associate.py's strict inequality
    lo = np.searchsorted(bs, a - max_difference * 1.000001 - 1e-9, side="left")
    hi = np.searchsorted(bs, a + max_difference * 1.000001 + 1e-9, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(len(a)), counts)
    starts = np.repeat(lo, counts)
    within = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    kb = starts + within
    diff = np.abs(a[ia] - bs[kb])
    keep = diff < max_difference
    ia, kb, diff = ia[keep], kb[keep], diff[keep]
    jb = order[kb]
    # sort by (diff, a, b) exactly like Python's tuple sort in associate.py
    srt = np.lexsort((b[jb], a[ia], diff))
    used_a = np.zeros(len(a), bool)
    used_b = np.zeros(len(b), bool)
    matches = []
    for i, j in zip(ia[srt].tolist(), jb[srt].tolist()):
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            matches.append((i, j))
    matches.sort(key=lambda m: (a[m[0]], b[m[1]]))
    return matches


def nearest_in_span(query: np.ndarray, ref: np.ndarray, max_diff: float = TUM_MAX_DIFF
                    ) -> np.ndarray:
    """Index of the nearest ``ref`` timestamp per query, or -1.

    -1 when the query lies outside ``[ref[0], ref[-1]]`` (no extrapolation of the ground truth) or
    the nearest reference is ``max_diff`` or more away (TUM's evaluation uses 0.02 s).

    Args:
        query: (N,) timestamps; ref: (M,) sorted timestamps.
    Returns:
        (N,) int64 indices into ``ref``.
    """
    q = np.asarray(query, dtype=np.float64)
    r = np.asarray(ref, dtype=np.float64)
    out = np.full(len(q), -1, dtype=np.int64)
    if len(r) == 0 or len(q) == 0:
        return out
    k = np.clip(np.searchsorted(r, q), 1, max(len(r) - 1, 1))
    left = np.clip(k - 1, 0, len(r) - 1)
    right = np.clip(k, 0, len(r) - 1)
    pick = np.where(np.abs(q - r[left]) <= np.abs(r[right] - q), left, right)
    ok = (q >= r[0]) & (q <= r[-1]) & (np.abs(r[pick] - q) < max_diff)
    out[ok] = pick[ok]
    return out


# Bonn RGB-D Dynamic ground truth is the pose of the motion-capture marker body in the mocap (ROS)
# frame; the camera pose needs a frame change and the marker-to-camera offset T_m. Formula and
# values as used by several independent public loaders of the dataset (WildGS-SLAM
# src/utils/datasets.py ``TUM_RGBD.correct_gt_pose_bonn``: ``T_ROS.T @ T @ T_ROS @ Tm``, and others
# citing the dataset page https://www.ipb.uni-bonn.de/data/rgbd-dynamic-dataset/). T_ROS is its own
# inverse and transpose, so this is T_ros @ T @ T_ros^-1 @ T_m.
BONN_T_ROS = np.array([[-1.0, 0.0, 0.0, 0.0],
                       [0.0, 0.0, 1.0, 0.0],
                       [0.0, 1.0, 0.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]])
BONN_T_M = np.array([[1.0157, 0.1828, -0.2389, 0.0113],
                     [0.0009, -0.8431, -0.6413, -0.0098],
                     [-0.3009, 0.6147, -0.8085, 0.0111],
                     [0.0, 0.0, 0.0, 1.0]])


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    """(3, 3) -> the closest rotation matrix (polar decomposition by SVD)."""
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


#: T_m with its 3x3 block projected onto SO(3). The published block is a rotation times a uniform
#: 1.0593 (all three singular values), which would make every corrected pose non-rigid.
BONN_T_M_RIGID = BONN_T_M.copy()
BONN_T_M_RIGID[:3, :3] = _nearest_rotation(BONN_T_M[:3, :3])


def bonn_correct_pose(T_gt: np.ndarray, rigid: bool = True) -> np.ndarray:
    """Bonn ground truth (marker in mocap frame) -> camera-to-world: T_ros @ T @ T_ros^-1 @ T_m.

    Args:
        T_gt: (..., 4, 4) poses as read from a Bonn ``groundtruth.txt``.
        rigid: use T_m with its rotation block projected onto SO(3) (default). The camera
            positions, and hence ATE, are the same either way (T_m's rotation block does not
            touch the translation); only the orientations lose the spurious 1.0593 scale.
    Returns:
        (..., 4, 4) corrected poses.
    """
    T_m = BONN_T_M_RIGID if rigid else BONN_T_M
    return BONN_T_ROS @ np.asarray(T_gt, dtype=np.float64) @ np.linalg.inv(BONN_T_ROS) @ T_m
