"""Does the tracking error jump? The per-frame change of a run's position error, after alignment.

A photometric alignment on a periodic texture (brick courses, tiles) can lock one period off:
the error then steps by about a period between two frames. This prints, per run folder, the
largest and the 99th-percentile change of the aligned position error from one frame to the
next, beside the largest error and the camera's mean step per frame, all in mm. A step of a
texture's period (the camera-like world's brick courses are ~7 cm) would stand out.

    python scripts/error_steps.py DATA RUN [RUN ...] [--align se3|sim3]

DATA holds groundtruth.txt; each RUN holds traj_est.txt (a ``mope run --out`` folder or an
OpenCV peer's). docs/decisions.md has the measurements.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mope.eval.traj import evaluate_trajectory


def error_steps(est: Path, gt: Path, align: str = "se3") -> dict:
    """{max_err_mm, max_step_mm, p99_step_mm, camera_step_mm} of the trajectory ``est``
    (TUM file) against ``gt`` after ``align`` alignment (evo, as the ATE)."""
    a = evaluate_trajectory(est, gt, align=align)["aligned"]
    err = a["est_xyz"] - a["gt_xyz"]  # (M, 3) in metres
    step = np.linalg.norm(np.diff(err, axis=0), axis=1)
    cam = np.linalg.norm(np.diff(a["gt_xyz"], axis=0), axis=1)
    return {"max_err_mm": 1e3 * float(np.linalg.norm(err, axis=1).max()),
            "max_step_mm": 1e3 * float(step.max()), "p99_step_mm": 1e3 * float(np.percentile(step, 99)),
            "camera_step_mm": 1e3 * float(cam.mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="sequence folder with groundtruth.txt")
    ap.add_argument("runs", type=Path, nargs="+", help="run folders with traj_est.txt")
    ap.add_argument("--align", choices=["se3", "sim3"], default="se3")
    a = ap.parse_args()
    print(f"{'run':40s} {'max error':>10s} {'max step':>9s} {'p99 step':>9s} {'camera step':>12s}  (mm)")
    for run in a.runs:
        r = error_steps(run / "traj_est.txt", a.data / "groundtruth.txt", a.align)
        print(f"{str(run):40s} {r['max_err_mm']:10.2f} {r['max_step_mm']:9.2f} "
              f"{r['p99_step_mm']:9.2f} {r['camera_step_mm']:12.2f}")


if __name__ == "__main__":
    main()
