"""scripts/error_steps.py: a known jump of the estimate is reported as the largest error step,
independent of the rigid transform the alignment removes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation


def _poses(xyz: np.ndarray, rot: Rotation | None = None, offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.tile(np.eye(4), (len(xyz), 1, 1))
    R = np.eye(3) if rot is None else rot.as_matrix()
    T[:, :3, :3] = R
    T[:, :3, 3] = xyz @ R.T + np.asarray(offset)
    return T


def test_a_period_off_lock_is_the_largest_step(load_script, tmp_path):
    es = load_script("error_steps")
    from mope.data.io import write_tum_trajectory

    n = 120
    t = 1000.0 + np.arange(n) / 30.0
    gt = np.stack([0.008 * np.arange(n), 0.05 * np.sin(np.arange(n) / 20.0),
                   np.zeros(n)], 1)  # 8 mm per frame along x, a sway in y
    rng = np.random.default_rng(0)
    est = gt + rng.normal(0, 0.0002, gt.shape)  # 0.2 mm jitter
    est[70:, 1] += 0.07  # locked one 7 cm brick course off from frame 70 on
    # the estimate lives in another frame (a rotation and an offset) that the alignment removes
    write_tum_trajectory(tmp_path / "gt.txt", t, _poses(gt))
    write_tum_trajectory(tmp_path / "est.txt", t, _poses(
        est, Rotation.from_euler("xyz", [0.3, -0.2, 0.5]), (1.0, 2.0, -0.5)))
    r = es.error_steps(tmp_path / "est.txt", tmp_path / "gt.txt")
    assert r["max_step_mm"] == pytest.approx(70.0, abs=2.0)
    assert r["p99_step_mm"] < 5.0  # one jump among 119 steps
    assert r["camera_step_mm"] == pytest.approx(np.linalg.norm(np.diff(gt, axis=0), axis=1).mean()
                                                * 1e3, rel=1e-6)
    # without the jump: only the jitter
    est[70:, 1] -= 0.07
    write_tum_trajectory(tmp_path / "est.txt", t, _poses(est))
    r = es.error_steps(tmp_path / "est.txt", tmp_path / "gt.txt")
    assert r["max_step_mm"] < 2.0 and r["max_err_mm"] < 1.5
