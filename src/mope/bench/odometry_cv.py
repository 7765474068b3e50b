"""The classical peer of every tracking table: OpenCV's RGB-D odometry, frame to frame.

``cv2.Odometry`` (OpenCV 5 ``3d`` module, shipped by opencv-contrib-python-headless) estimates the
rigid motion between two RGB-D frames. We chain it frame to frame (no map, no loop closure, no
keyframes), which is exactly the classical visual-odometry baseline: what a tracker achieves
without any scene memory. Variants:

* ``icp``     -- ``ODOMETRY_TYPE_DEPTH`` + ``OdometryAlgoType_COMMON`` (point-to-plane ICP);
* ``fasticp`` -- ``ODOMETRY_TYPE_DEPTH`` + ``OdometryAlgoType_FAST`` (KinectFusion-style FastICP);
* ``rgbd``    -- ``ODOMETRY_TYPE_RGB_DEPTH`` (photometric + ICP, Steinbruecker/Whelan);
* ``rgb``     -- ``ODOMETRY_TYPE_RGB`` (direct photometric, depth only for the 3D points).

With ``gt_masks`` the ground-truth dynamic masks of the sequence remove the people from both
frames (mask cleared and depth zeroed there): an oracle bound of what perfect dynamic
segmentation gives a classical tracker.

Outputs (the same contract as ``mope run --out DIR``, so the bench and the report read both
alike): ``traj_est.txt`` (TUM, every frame), ``metrics.json`` (``ate_rmse_m`` and evo's ATE/RPE
statistics, ``odometry_failures``), ``timing.json`` (``ms_per_frame.tracking`` / ``.total``,
``peak_rss_mb``, ``frames``), ``config.json``.
"""

from __future__ import annotations

import json
import math
import resource
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

VARIANTS = ("icp", "fasticp", "rgbd", "rgb")


@dataclass(frozen=True)
class CvOdometryConfig:
    """Settings of the OpenCV odometry peer (defaults: OpenCV's own, depth range widened)."""

    variant: str = "rgbd"
    """One of ``VARIANTS`` (see the module docstring)."""
    gt_masks: bool = False
    """Oracle: drop the ground-truth dynamic pixels (Frame.dynamic_mask) from both frames."""
    min_depth: float = 0.1
    """Depth below this (m) is ignored (OpenCV's default 0 keeps sensor noise at the lens)."""
    max_depth: float = 10.0
    """Depth above this (m) is ignored (OpenCV's default 4 m cuts our synthetic rooms' far walls)."""
    max_depth_diff: float = 0.07
    """ICP correspondence rejection: largest depth difference (m) of a point pair (OpenCV default)."""
    max_translation: float = 0.15
    """Largest accepted translation per frame pair (m); larger is a failure (OpenCV default)."""
    max_rotation_deg: float = 15.0
    """Largest accepted rotation per frame pair (deg); larger is a failure (OpenCV default)."""
    align: str = "se3"
    """ATE alignment of the estimate onto the ground truth (metric depth: se3)."""
    max_diff: float = 0.02
    """ATE timestamp association tolerance (s), the TUM tools' default."""
    threads: int = 1
    """OpenCV threads during the run (1: FastICP repeats to the bit; 0: OpenCV's own setting)."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"opencv odometry: variant must be one of {VARIANTS}, got {self.variant!r}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"opencv odometry: threads must be an integer >= 0, got "
                             f"{self.threads!r}")
        if not (0 <= self.min_depth < self.max_depth):
            raise ValueError(f"opencv odometry: need 0 <= min_depth < max_depth, got "
                             f"{self.min_depth} / {self.max_depth}")


def check_opencv_odometry(cv2) -> None:
    """Raise a one-line RuntimeError when ``cv2`` lacks the OpenCV 5 odometry API (OpenCV 4.x
    has ``cv2.rgbd.Odometry_create`` instead, with other settings and results)."""
    if not all(hasattr(cv2, n) for n in ("Odometry", "OdometryFrame", "OdometrySettings")):
        raise RuntimeError(f"the OpenCV odometry peer needs OpenCV >= 5 (cv2.Odometry); this is "
                           f"OpenCV {cv2.__version__}: pip install "
                           f"'opencv-contrib-python-headless>=5'")


def _make_odometry(cfg: CvOdometryConfig, K: np.ndarray):
    import cv2

    check_opencv_odometry(cv2)

    otype, algo = {
        "icp": (cv2.ODOMETRY_TYPE_DEPTH, cv2.OdometryAlgoType_COMMON),
        "fasticp": (cv2.ODOMETRY_TYPE_DEPTH, cv2.OdometryAlgoType_FAST),
        "rgbd": (cv2.ODOMETRY_TYPE_RGB_DEPTH, cv2.OdometryAlgoType_COMMON),
        "rgb": (cv2.ODOMETRY_TYPE_RGB, cv2.OdometryAlgoType_COMMON),
    }[cfg.variant]
    s = cv2.OdometrySettings()
    s.setCameraMatrix(np.asarray(K, dtype=np.float32))  # OpenCV 5 asserts CV_32F
    s.setMinDepth(cfg.min_depth)
    s.setMaxDepth(cfg.max_depth)
    s.setMaxDepthDiff(cfg.max_depth_diff)
    s.setMaxTranslation(cfg.max_translation)
    s.setMaxRotation(cfg.max_rotation_deg)
    return cv2.Odometry(otype=otype, settings=s, algtype=algo)


def _odometry_frame(frame, cfg: CvOdometryConfig, where: str):
    """Frame -> prepared-to-be cv2.OdometryFrame (gray uint8 image, float32 depth, uint8 mask)."""
    import cv2

    from mope.data import DataError

    if frame.depth is None:
        raise DataError(f"{where}: frame {frame.index} has no depth; the OpenCV odometry peer "
                        "needs RGB-D input")
    rgb8 = np.clip(np.asarray(frame.rgb) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    gray = cv2.cvtColor(rgb8, cv2.COLOR_RGB2GRAY)
    depth = np.asarray(frame.depth, dtype=np.float32).copy()
    valid = np.isfinite(depth) & (depth > 0)
    if cfg.gt_masks:
        if frame.dynamic_mask is None:
            raise DataError(f"{where}: frame {frame.index} has no ground-truth dynamic mask "
                            "(mask/ folder); the +GT-mask oracle needs one")
        valid &= ~np.asarray(frame.dynamic_mask, dtype=bool)
    depth[~valid] = 0.0
    mask = valid.astype(np.uint8) * 255
    return cv2.OdometryFrame(image=gray, depth=depth, mask=mask)


def reset_peak_rss() -> bool:
    """Reset this process's peak-RSS counter (Linux >= 4.0: ``5 > /proc/self/clear_refs``), so
    that a worker process reused for several runs reports each run's own peak. False if not
    possible (then :func:`peak_rss_mb` is the process's peak so far)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_mb() -> float:
    """Peak resident memory (MiB) since the last :func:`reset_peak_rss` (VmHWM of
    /proc/self/status), else the process's peak (ru_maxrss, KiB on Linux)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_cv_odometry(sequence, out: Path, cfg: CvOdometryConfig, progress: bool = False) -> dict:
    """Chain OpenCV odometry over ``sequence`` and write the run folder ``out``.

    Args:
        sequence: a mope.data sequence (``intrinsics``, ``len``, ``[i] -> Frame``).
        out: output folder (created).
        cfg: the peer's settings.
    Returns:
        the metrics dict also written to ``out/metrics.json``.

    Pose chaining: ``compute(src=current, dst=previous)`` returns Rt with ``Rt * p_src = p_dst``,
    i.e. T_{prev<-cur}; so T_c2w(cur) = T_c2w(prev) @ Rt. The first pose is the identity (the ATE
    alignment removes the gauge). A failed pair keeps the previous pose (and is counted).
    OpenCV runs on ``cfg.threads`` threads meanwhile (its setting is restored after); with one,
    two runs on the same frames give the same trajectory to the bit.
    """
    import cv2

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    n = len(sequence)
    if n < 2:
        raise ValueError(f"opencv odometry: sequence {getattr(sequence, 'name', '?')} has {n} "
                         "frame(s); need at least 2")
    reset_peak_rss()
    K = sequence.intrinsics.K
    odo = _make_odometry(cfg, K)
    # one OpenCV thread by default: FastICP's parallel reduction sums in another order on every
    # run, so two runs on the same frames differed by up to 1.8 cm
    threads = cv2.getNumThreads()
    if cfg.threads > 0:
        cv2.setNumThreads(cfg.threads)
    try:
        return _chain(sequence, out, cfg, odo, n, progress)
    finally:
        cv2.setNumThreads(threads)


def _chain(sequence, out: Path, cfg: CvOdometryConfig, odo, n: int, progress: bool) -> dict:
    """The frame-to-frame loop of ``run_cv_odometry`` and its output files."""
    from mope.data.io import write_tum_trajectory

    where = str(getattr(sequence, "root", getattr(sequence, "name", "sequence")))

    iterator = range(n)
    if progress:
        from tqdm import tqdm
        iterator = tqdm(iterator, desc=f"cv-{cfg.variant}", unit="frame", leave=False)

    poses = np.zeros((n, 4, 4))
    stamps = np.zeros(n)
    failures = 0
    track_s = 0.0
    t_start = time.perf_counter()
    prev = None
    pose = np.eye(4)
    gt_t, gt_pose = [], []
    for i in iterator:
        frame = sequence[i]
        stamps[i] = frame.timestamp
        if frame.pose_c2w is not None:
            gt_t.append(frame.timestamp)
            gt_pose.append(np.asarray(frame.pose_c2w, dtype=np.float64))
        cur = _odometry_frame(frame, cfg, where)
        t0 = time.perf_counter()
        odo.prepareFrame(cur)
        if prev is not None:
            ok, Rt = odo.compute(cur, prev)
            Rt = np.asarray(Rt, dtype=np.float64)
            if ok and Rt.shape == (4, 4) and np.isfinite(Rt).all():
                pose = pose @ Rt
            else:
                failures += 1
        track_s += time.perf_counter() - t0
        poses[i] = pose
        prev = cur
    total_s = time.perf_counter() - t_start

    write_tum_trajectory(out / "traj_est.txt", stamps, poses)
    metrics: dict = {"method": f"opencv-{cfg.variant}" + ("+gt-masks" if cfg.gt_masks else ""),
                     "frames": n, "odometry_failures": failures}
    if len(gt_t) >= 2:
        metrics.update(_ate(out / "traj_est.txt", (np.asarray(gt_t), np.stack(gt_pose)), cfg))
    else:
        metrics["ate_rmse_m"] = None
        metrics["ate_unavailable"] = "sequence has no ground-truth trajectory"
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    timing = {"ms_per_frame": {"tracking": 1000.0 * track_s / n, "total": 1000.0 * total_s / n},
              "peak_rss_mb": peak_rss_mb(), "frames": n}
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    (out / "config.json").write_text(json.dumps({"opencv_odometry": asdict(cfg)}, indent=2) + "\n")
    return metrics


def _ate(est_path: Path, gt: tuple, cfg: CvOdometryConfig) -> dict:
    """ATE against the per-frame ground-truth poses the loader attached (so dataset-specific
    corrections, e.g. Bonn's, apply exactly as for the SLAM runs)."""
    from mope.eval.traj import evaluate_trajectory, result_to_json

    res = result_to_json(evaluate_trajectory(est_path, gt, align=cfg.align, max_diff=cfg.max_diff))
    res.pop("est", None)  # file names, not metrics (and they differ between hosts)
    res.pop("gt", None)
    return {k: v for k, v in res.items() if not (isinstance(v, float) and math.isnan(v))}
