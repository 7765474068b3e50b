"""Everything ``mope run --out DIR`` writes (docs/ARCHITECTURE.md "Outputs of mope run"):

run.json (``mope.slam.runfolder``), config.json, traj_est.txt (TUM, every frame, flushed as it
goes), frames.csv (each frame's tracking state, residual, keyframe decision and stage times, flushed
as it goes), map.ply (3DGS layout), metrics.json, timing.json, images/ (posterior / uncertainty
overlays, input | map render (its 8-bit panels under images/panels/), trajectory).

Ghost metric decision: the final map is rendered at the ESTIMATED poses of the evaluated frames
(the map is built in, and consistent with, the estimated frame; rendering at ground-truth poses
would mix tracking error into a measure of map cleanliness). The ever-covered masks themselves
are computed from the ground-truth background depth with the ground-truth poses (mope.eval).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import resource
from pathlib import Path

import numpy as np
import torch

MONOCULAR_MESSAGE = ("mope run needs a depth prior (sensor depth or --depth-prior DIR) or, for "
                     "monocular video, a depth network (--depth-model FILE.onnx)")


class TrajectoryWriter:
    """TUM trajectory written line by line and flushed, so an interrupted run keeps it.
    ``start``: the file's text to continue from (a resumed run), instead of the header."""

    def __init__(self, path: Path, start: str | None = None) -> None:
        self.path = Path(path)
        self._f = open(self.path, "w")
        self._f.write("# timestamp tx ty tz qx qy qz qw\n" if start is None else start)
        self._f.flush()

    def write(self, timestamp: float, pose_c2w: np.ndarray) -> None:
        from mope.data.io import format_tum_line

        self._f.write(format_tum_line(float(timestamp), _orthonormalise(pose_c2w)) + "\n")
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


#: frames.csv's columns, one row per processed frame: its position in the sequence and
#: timestamp; how its pose was obtained (``TrackingState`` value: first, ok, suspect, lost, no
#: depth) and why; the tracker's final residual, valid pixel fraction, iterations, exposure
#: (a, b) and the distance of its pose from the one it was aligned from (the prediction, or the
#: last pose when retried); the keyframe decision; the map's overlap with the frame and its
#: size; the share of the frame the person prior's mask covers (empty where it did not run);
#: monocular runs' depth alignment (1 / D = s pred + t and the fraction of aligned pixels set
#: invalid); the stage times in ms.
FRAME_LOG_COLUMNS = (
    "frame", "timestamp", "state", "reason", "residual", "valid_fraction", "iterations",
    "exposure_a", "exposure_b", "jump_cm", "jump_deg", "keyframe", "keyframe_reason", "overlap",
    "gaussians", "person_fraction", "depth_s", "depth_t", "depth_masked", "depth_ms",
    "uncertainty_ms", "filter_ms", "tracking_ms", "mapping_ms", "total_ms")


class FrameLogWriter:
    """frames.csv (``FRAME_LOG_COLUMNS``) written row by row and flushed, like the trajectory:
    the first place to look when a run's pose goes wrong at some frame. ``start``: the file's
    text to continue from (a resumed run), instead of the header."""

    def __init__(self, path: Path, start: str | None = None) -> None:
        self.path = Path(path)
        self._f = open(self.path, "w", newline="")
        self._csv = csv.writer(self._f)
        if start is None:
            self._csv.writerow(FRAME_LOG_COLUMNS)
        else:
            self._f.write(start)
        self._f.flush()

    def write(self, position: int, timestamp: float, res) -> None:
        """One ``FrameResult`` ``res`` of the frame at ``position``."""
        info, ms = res.info, res.timings
        a, b = info.get("exposure", (None, None))
        jump_t, jump_r = info.get("jump_t_m"), info.get("jump_r_deg")
        depth = info.get("depth_alignment") or {}
        row = {"frame": position, "timestamp": f"{float(timestamp):.6f}",
               "state": info.get("state"), "reason": info.get("track_reason"),
               "residual": info.get("residual"), "valid_fraction": info.get("valid_fraction"),
               "iterations": info.get("iterations"), "exposure_a": a, "exposure_b": b,
               "jump_cm": None if jump_t is None else 100.0 * jump_t, "jump_deg": jump_r,
               "keyframe": int(res.is_keyframe), "keyframe_reason": info.get("keyframe_reason"),
               "overlap": info.get("overlap"), "gaussians": info.get("num_gaussians"),
               "person_fraction": info.get("person_fraction"),
               "depth_s": depth.get("s"), "depth_t": depth.get("t"),
               "depth_masked": depth.get("masked")}
        row.update({f"{k}_ms": ms.get(k) for k in
                    ("depth", "uncertainty", "filter", "tracking", "mapping", "total")})
        self._csv.writerow([_cell(row[k]) for k in FRAME_LOG_COLUMNS])
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def _cell(v) -> str:
    """A CSV cell: empty for None, floats to 6 significant digits."""
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def read_frame_log(path: Path) -> list[dict]:
    """frames.csv as rows of strings by column name (empty cells as "")."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def frame_log_before(text: str, position: int) -> str:
    """frames.csv's text with only the rows of frames before ``position`` (a resumed run
    starts again there)."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return text
    out = io.StringIO(newline="")
    w = csv.writer(out)
    w.writerow(rows[0])
    for r in rows[1:]:
        if r and int(r[0]) < position:
            w.writerow(r)
    return out.getvalue()


def _orthonormalise(T: np.ndarray) -> np.ndarray:
    """Project the rotation block onto SO(3) (float32 round-off on long runs)."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    return T


def peak_rss_mb() -> float:
    """Peak resident set size of this process in MiB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    """Resident set size of this process now, in MiB (Linux: /proc/self/statm)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def json_safe(x):
    """Replace non-finite floats by None and numpy scalars by Python ones (strict JSON)."""
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: Path, data: dict) -> None:
    """Strict JSON, written to a temporary name and renamed (atomic: never half a file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(json_safe(data), indent=2) + "\n")
    os.replace(tmp, path)


def timing_summary(result) -> dict:
    """timing.json content from a run's ``RunResult`` (peak memory: this process, now)."""
    frames = result.frames
    n = max(frames, 1)
    ms = {k: v / n for k, v in result.stage_ms.items()}
    # cpu_ms_per_frame: CPU time of all the process's threads (the prior's worker included)
    # inside process(), per frame: the work done. Against the wall-clock total it shows whether
    # the cores were saturated (then added work costs wall time one for one) or left idle.
    wall_s = result.wall_s
    out = {"ms_per_frame": ms, "cpu_ms_per_frame": result.cpu_ms / n,
           "peak_rss_mb": peak_rss_mb(), "num_gaussians": result.num_gaussians,
           "frames": frames, "keyframes": result.keyframes, "lost_frames": result.lost_frames,
           "filter_share": ms["filter"] / ms["total"] if ms["total"] > 0 else None,
           "fps": frames / wall_s if wall_s > 0 else None, "wall_s": wall_s,
           "finish_ms": result.finish_ms, "device": str(result.device)}
    if result.device.type == "cuda":
        out["peak_gpu_mb"] = torch.cuda.max_memory_allocated() / 2**20
    return out


# ------------------------------------------------------------------ images


def _u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(np.asarray(img, dtype=np.float32) * 255), 0, 255).astype(np.uint8)


def overlay(rgb: np.ndarray, score: np.ndarray, cmap: str = "inferno", strength: float = 0.6
            ) -> np.ndarray:
    """rgb (H,W,3) in [0,1] blended with a colour-mapped score (H,W) in [0,1]."""
    import matplotlib

    col = matplotlib.colormaps[cmap](np.clip(score, 0, 1))[..., :3]
    a = strength * np.clip(score, 0, 1)[..., None] + 0.15
    return np.clip((1 - a) * rgb + a * col, 0, 1)


def write_overlays(folder: Path, index: int, rgb: np.ndarray, p: np.ndarray, beta: np.ndarray
                   ) -> None:
    """images/posterior_<i>.png and images/uncertainty_<i>.png: the score blended over the
    input (beta mapped 0.1..2 -> 0..1), with a title and a colour bar of the score's scale."""
    folder.mkdir(parents=True, exist_ok=True)
    _titled_overlay(folder / f"posterior_{index:05d}.png", overlay(rgb, p), "inferno", (0.0, 1.0),
                    f"dynamic posterior p_t, frame {index}", "p_t (1 = dynamic)")
    b = (np.asarray(beta) - 0.1) / 1.9
    _titled_overlay(folder / f"uncertainty_{index:05d}.png", overlay(rgb, b, "viridis"), "viridis",
                    (0.1, 2.0), f"uncertainty beta_t, frame {index}", "beta_t")


def _titled_overlay(path: Path, img: np.ndarray, cmap: str, limits: tuple[float, float],
                    title: str, label: str) -> None:
    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    h, w = img.shape[:2]
    fig_w = 6.0
    fig, ax = plt.subplots(figsize=(fig_w, fig_w * 0.82 * h / w + 0.6))
    ax.imshow(np.clip(img, 0, 1), interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(title, fontsize=10)
    bar = fig.colorbar(ScalarMappable(Normalize(*limits), cmap), ax=ax, fraction=0.046, pad=0.02)
    bar.set_label(label + " (blended over the input)", fontsize=8)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


def write_side_by_side(folder: Path, index: int, render: np.ndarray, image: np.ndarray) -> None:
    """images/render_<i>.png: the input and the map rendered at frame i's estimated pose, titled,
    each panel labelled. The two panels themselves go to images/panels/input_<i>.png and
    images/panels/render_<i>.png (8-bit, the pixels the figure shows, unscaled)."""
    import imageio.v3 as iio

    from mope.slam.runfolder import PANELS

    # the programs that read the panels (mope eval images --run-dir, mope report) take these
    # files: the figure is for people, its layout may change, it is never cropped
    panels = folder / PANELS
    panels.mkdir(parents=True, exist_ok=True)
    r8, i8 = _u8(render), _u8(image)
    iio.imwrite(panels / f"render_{index:05d}.png", r8)
    iio.imwrite(panels / f"input_{index:05d}.png", i8)
    _titled_pair(folder / f"render_{index:05d}.png", i8, r8, index)


def render_panels(run_dir: Path) -> dict[int, tuple[Path, Path]]:
    """The panels a run saved: {frame index: (render PNG, input PNG)} for every render panel
    (the input's path is where it should be; a caller that needs it checks that it is there)."""
    from mope.slam.runfolder import PANELS

    folder = Path(run_dir) / "images" / PANELS
    out = {}
    for p in sorted(folder.glob("render_*.png")) if folder.is_dir() else []:
        try:
            i = int(p.stem[len("render_"):])
        except ValueError:
            continue
        out[i] = (p, folder / f"input_{p.stem[len('render_'):]}.png")
    return dict(sorted(out.items()))


def _titled_pair(path: Path, image_u8: np.ndarray, render_u8: np.ndarray, index: int) -> None:
    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt

    h, w = image_u8.shape[:2]
    fig_w = 9.0
    fig, axes = plt.subplots(1, 2, figsize=(fig_w, fig_w / 2 * h / w + 0.5), layout="constrained")
    for ax, img, label in ((axes[0], image_u8, "input"),
                           (axes[1], render_u8, "map render at the estimated pose")):
        ax.imshow(img, interpolation="nearest")
        ax.set_axis_off()
        ax.set_title(label, fontsize=9)
    fig.suptitle(f"frame {index}: the input and the final map", fontsize=10)
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)


# ------------------------------------------------------------------ metrics


def compute_metrics(result, seq, out: Path, cfg, sample_frames: list[int],
                    progress: bool = False) -> dict:
    """metrics.json content of a finished (or stopped) run, from its ``RunResult``
    (mope.slam.result) and the sequence it ran on. ``cfg``: the run's config (ATE alignment,
    ``eval_every``). ``progress``: a bar on stderr over the evaluated frames (both passes)."""
    from tqdm import tqdm

    from mope import eval as ev
    from mope.eval.plot import plot_trajectory_views

    est, timestamps, gt = result.estimated, result.timestamps, result.ground_truth
    m: dict = {"num_gaussians": result.num_gaussians, "frames": result.frames,
               "keyframes": result.keyframes, "lost_frames": result.lost_frames,
               "method": result.preset, "mapping_stats": dict(result.mapping_stats)}
    depth_is_metric = cfg.depth_source == "sensor" and cfg.depth_prior is None and \
        cfg.depth_model is None
    align = "se3" if depth_is_metric else "sim3"
    m["ate_align"] = align
    m["ate_rmse_m"] = None
    keys = sorted(k for k in est if k in gt)
    plotted = False
    if len(keys) >= 3:
        try:
            res = ev.evaluate_trajectory(
                (np.array([timestamps[k] for k in keys]), np.stack([est[k] for k in keys])),
                (np.array([timestamps[k] for k in keys]), np.stack([gt[k] for k in keys])),
                align=align, max_diff=0.02)
            m.update({k: v for k, v in ev.result_to_json(res).items() if not isinstance(v, dict)})
            m["rpe"] = {k: v for k, v in ev.result_to_json(res).items() if isinstance(v, dict)}
            al = res["aligned"]
            plot_trajectory_views(al["timestamps"], al["est_xyz"], out / "images" / "trajectory.png",
                                  gt_xyz=al["gt_xyz"], up="z",
                                  title=f"{cfg.preset}: ATE {res['ate_rmse_m'] * 100:.2f} cm "
                                        f"({align}, {res['pairs']} poses)")
            plotted = True
        except Exception as e:  # evo raises its own GeometryException on degenerate input
            m["ate_error"] = f"{type(e).__name__}: {e}"
        if align == "sim3":  # the scale is not observable: how much it drifts
            m["scale_drift"] = None
            try:
                m.update(ev.scale_drift(
                    (np.array([timestamps[k] for k in keys]), np.stack([est[k] for k in keys])),
                    (np.array([timestamps[k] for k in keys]), np.stack([gt[k] for k in keys])),
                    max_diff=0.02))
            except Exception as e:
                m["scale_drift_error"] = f"{type(e).__name__}: {e}"
    else:
        m["ate_error"] = ((getattr(seq, "gt_note", None) or "no ground truth") if not gt else
                          f"fewer than 3 frames with a ground-truth pose ({len(keys)})")
    if not plotted and est:
        # no ground truth (or no ATE): the estimate alone, in its first camera's frame
        k = sorted(est)
        plot_trajectory_views([timestamps[i] for i in k], np.stack([est[i][:3, 3] for i in k]),
                              out / "images" / "trajectory.png", up="-y",
                              title=f"{cfg.preset}: estimated trajectory ({m['ate_error']})")

    if result.depth_alignment is not None:
        m["depth_alignment"] = result.depth_alignment
    # rendering metrics at every eval_every-th frame and the keyframes, at the estimated poses;
    # one frame at a time (two passes when the ghost metric needs the covered surface first), so
    # the memory of evaluation does not grow with the sequence
    kf_idx = set(result.keyframe_positions)
    positions = sorted(set(range(0, len(est), max(cfg.eval_every, 1))) | (kf_idx & set(est))
                       | (set(sample_frames) & set(est)))
    bar = tqdm(total=2 * len(positions), desc=f"mope run ({cfg.preset}): evaluation",
               unit="frame", dynamic_ncols=True, disable=not progress or not positions)
    surface = _covered_surface(seq, positions, bar) if positions else None
    bar.total = bar.n + len(positions)  # the first pass may stop early (no ghost metric)
    bar.refresh()
    bg = ev.BackgroundMetrics()
    ghost = ev.GhostMetrics()
    have_masks = bool(positions)
    psnrs, ssims, lpipss = [], [], []
    lpips_reason = None
    for i in positions:
        fr = seq[i]
        r = result.final_map.render(est[i]).color.clamp(0, 1).cpu().numpy()
        psnrs.append(ev.psnr(r, fr.rgb))
        ssims.append(ev.ssim(r, fr.rgb))
        if lpips_reason is None:
            val, reason = ev.lpips(r, fr.rgb) if min(r.shape[:2]) >= 32 else (None, "image < 32 px")
            if val is None:
                lpips_reason = reason
            else:
                lpipss.append(val)
        have_masks = have_masks and fr.dynamic_mask is not None
        if have_masks:
            bg.add(r, fr.rgb, np.asarray(fr.dynamic_mask, bool), frame=i)
        if surface is not None:
            ex = fr.extras
            ghost.add(r, ex["background_rgb"], surface.mask(ex["background_depth"], fr.pose_c2w, i),
                      frame=i)
        if i in sample_frames:
            write_side_by_side(out / "images", i, r, fr.rgb)
        bar.update(1)
    bar.close()
    m["psnr_db"] = float(np.mean(psnrs)) if psnrs else None
    m["ssim"] = float(np.mean(ssims)) if ssims else None
    m["lpips"] = float(np.mean(lpipss)) if lpipss else None
    if not lpipss:
        m["lpips_unavailable"] = lpips_reason or "no frames"
    m["render_frames"] = len(positions)
    for key in ("bg_psnr_db", "bg_mae", "tail_bg_psnr_db", "tail_bg_mae", "ghost_psnr_db",
                "ghost_mae"):
        m.setdefault(key, None)
    if have_masks:
        bm = bg.result()
        m.update({k: bm[k] for k in ("bg_psnr_db", "bg_mae", "tail_bg_psnr_db", "tail_bg_mae")})
    else:
        m["bg_unavailable"] = "the data has no dynamic masks"
    if surface is not None:
        m.update(ghost.result())
    else:
        m["ghost_unavailable"] = "the data has no clean background / masks / ground truth"
    return m


def _covered_surface(seq, positions: list[int], bar=None):
    """Pass 1 of the ghost metric: the surface the dynamic objects covered over the evaluated
    frames (mope.eval.CoveredSurface), or None when a frame lacks what the metric needs (a clean
    background image and depth, a dynamic mask, a ground-truth pose)."""
    from mope import eval as ev

    surface = ev.CoveredSurface(seq.intrinsics.K)
    for i in positions:
        fr = seq[i]
        ex = fr.extras or {}
        if fr.dynamic_mask is None or fr.pose_c2w is None or \
                ex.get("background_rgb") is None or ex.get("background_depth") is None:
            return None
        surface.add(ex["background_depth"], fr.pose_c2w, np.asarray(fr.dynamic_mask, bool), frame=i)
        if bar is not None:
            bar.update(1)
    return surface
