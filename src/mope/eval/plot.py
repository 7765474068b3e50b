"""Trajectory plot: estimate vs ground truth after alignment, top (x-y) and side (x-z) views."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def plot_trajectory(result_or_trajs: dict[str, Any] | tuple, out_png: str | Path,
                    title: str | None = None) -> Path:
    """Write a PNG with x-y and x-z views of the aligned estimate and the ground truth.

    Args:
        result_or_trajs: an :func:`mope.eval.traj.evaluate_trajectory` result (uses its
            ``aligned`` positions), or a tuple ``(est_xyz (M, 3), gt_xyz (M, 3))`` of positions
            already in a common frame.
        out_png: output path (parent folders are created).
        title: figure title; defaults to the ATE RMSE when a result is given.
    Returns:
        The written path.
    """
    import matplotlib

    matplotlib.use("Agg")  # headless: never needs a display
    import matplotlib.pyplot as plt

    if isinstance(result_or_trajs, dict):
        if "aligned" not in result_or_trajs:
            raise ValueError("plot_trajectory: result has no 'aligned' positions (pass the dict "
                             "returned by evaluate_trajectory, not its JSON)")
        est = np.asarray(result_or_trajs["aligned"]["est_xyz"], dtype=float)
        gt = np.asarray(result_or_trajs["aligned"]["gt_xyz"], dtype=float)
        if title is None and "ate_rmse_m" in result_or_trajs:
            title = (f"ATE RMSE {result_or_trajs['ate_rmse_m']:.4f} m "
                     f"({result_or_trajs.get('align', '?')}, {result_or_trajs.get('pairs', len(est))} pairs)")
    else:
        est, gt = (np.asarray(a, dtype=float) for a in result_or_trajs)
    for name, a in (("est_xyz", est), ("gt_xyz", gt)):
        if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
            raise ValueError(f"plot_trajectory: {name} must be a non-empty (M, 3) array, got {a.shape}")
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for ax, (a, b, la, lb) in zip(axes, ((0, 1, "x [m]", "y [m]"), (0, 2, "x [m]", "z [m]"))):
        ax.plot(gt[:, a], gt[:, b], "-", color="0.3", lw=1.5, label="ground truth")
        ax.plot(est[:, a], est[:, b], "-", color="tab:blue", lw=1.0, label="estimate")
        ax.plot(gt[0, a], gt[0, b], "o", color="0.3", ms=4)
        ax.set_xlabel(la)
        ax.set_ylabel(lb)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
    axes[0].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png
