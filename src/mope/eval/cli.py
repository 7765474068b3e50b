"""``mope eval traj`` (ATE/RPE of a TUM trajectory) and ``mope eval images`` (image metrics)."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from mope.data.frame import DataError
from mope.data.io import read_mask

USAGE = """usage: mope eval {traj,images} [options]

  traj    ATE (evo, SE(3)/Sim(3) alignment) and RPE of an estimated TUM trajectory
  images  PSNR / SSIM / MAE (and background-only, LPIPS) of rendered images vs ground truth
          (two folders, or the renders a `mope run` folder saved: --run-dir DIR)

`mope eval traj --help` / `mope eval images --help` show the options."""


@dataclass
class TrajArgs:
    """ATE and RPE of an estimated trajectory against ground truth (both TUM format)."""

    est: Path
    """estimated trajectory (t tx ty tz qx qy qz qw per line, camera-to-world)"""
    gt: Path
    """ground-truth trajectory, same format"""
    align: Literal["se3", "sim3", "none"] = "se3"
    """se3 for metric-depth runs, sim3 (with scale) for monocular runs"""
    max_diff: float = 0.02
    """maximum timestamp difference in seconds for associating poses"""
    offset: float = 0.0
    """time offset in seconds added to the estimate's timestamps"""
    rpe_delta: float = 1.0
    """RPE time step in seconds (TUM evaluate_rpe.py --fixed_delta)"""
    json: Path | None = None
    """write the metrics as JSON here"""
    plot: Path | None = None
    """write a trajectory plot (PNG) here"""


@dataclass
class ImagesArgs:
    """Image metrics of rendered images against ground-truth images, matched by file name."""

    render_dir: Path | None = None
    """folder of rendered images (PNG/JPG)"""
    gt_dir: Path | None = None
    """folder of ground-truth images with the same file names"""
    run_dir: Path | None = None
    """instead of the two folders: a `mope run --out` folder; the final map rendered at frame
    i's estimated pose is scored against the input frame, from the 8-bit panels of each
    images/render_<i>.png that the run keeps in images/panels/"""
    mask_dir: Path | None = None
    """optional folder of dynamic masks (same stems, PNG, >127 = dynamic): adds background metrics"""
    tail_fraction: float = 0.25
    """fraction of the (name-sorted) frames that form the tail segment"""
    json: Path | None = None
    """write the metrics as JSON here"""


def _json_safe(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def traj_main(argv: list[str]) -> int:
    import tyro

    from mope.eval.plot import plot_trajectory
    from mope.eval.traj import evaluate_trajectory, format_result, result_to_json

    from mope.errors import describe, user_errors

    args = tyro.cli(TrajArgs, args=argv, prog="mope eval traj")
    try:
        _check_out_files(args.json, args.plot)
        # evaluate_trajectory's ValueErrors are about its inputs (too few matched poses, a
        # degenerate alignment, bad options): the user's files or flags
        res = evaluate_trajectory(args.est, args.gt, align=args.align, max_diff=args.max_diff,
                                  offset=args.offset, rpe_delta=args.rpe_delta)
        print(format_result(res))
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(_json_safe(result_to_json(res)), indent=2) + "\n")
            print(f"wrote {args.json}")
        if args.plot is not None:
            plot_trajectory(res, args.plot)
            print(f"wrote {args.plot}")
    except (ValueError, *user_errors()) as e:
        print(f"mope eval traj: error: {describe(e)}", file=sys.stderr)
        return 2
    return 0


def _check_out_files(*paths: Path | None) -> None:
    """--json / --plot name files to write: a folder there is a user error, said before any
    work is done."""
    for p in paths:
        if p is not None and Path(p).is_dir():
            raise IsADirectoryError(f"{p}: is a folder; give the file to write")


_IMAGE_EXT = (".png", ".jpg", ".jpeg")


def _read_image(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    try:
        a = np.asarray(iio.imread(path))
    except Exception as e:
        raise DataError(f"{path}: cannot read image ({e})") from None
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] < 3:
        raise DataError(f"{path}: expected an RGB image, got shape {a.shape}")
    a = a[..., :3]
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    if a.dtype == np.uint16:
        return a.astype(np.float64) / 65535.0
    raise DataError(f"{path}: unsupported image dtype {a.dtype} (8- or 16-bit expected)")


def evaluate_image_dirs(render_dir: Path, gt_dir: Path, mask_dir: Path | None = None,
                        tail_fraction: float = 0.25) -> dict:
    """Mean PSNR/SSIM/MAE (+ LPIPS when available, + background metrics with masks) over the
    images present in both folders (matched by file name, processed in name order)."""
    for d in (render_dir, gt_dir) + ((mask_dir,) if mask_dir else ()):
        if not Path(d).is_dir():
            raise DataError(f"{d}: folder not found")
    renders = {p.name: p for p in Path(render_dir).iterdir() if p.suffix.lower() in _IMAGE_EXT}
    gts = {p.name: p for p in Path(gt_dir).iterdir() if p.suffix.lower() in _IMAGE_EXT}
    names = sorted(set(renders) & set(gts))
    if not names:
        raise DataError(f"no image file names in common between {render_dir} "
                        f"({len(renders)} images) and {gt_dir} ({len(gts)} images)")

    def pairs():
        for name in names:
            r, g = _read_image(renders[name]), _read_image(gts[name])
            if r.shape != g.shape:
                raise DataError(f"{renders[name]}: shape {r.shape} != {gts[name]} shape {g.shape}")
            yield name, r, g

    return _score(pairs(), len(names), mask_dir, tail_fraction)


def evaluate_run_images(run_dir: Path) -> dict:
    """Mean PSNR/SSIM/MAE (+ LPIPS when available) of the renders a ``mope run`` folder saved:
    for each ``images/render_<i>.png`` (a titled figure for people) the run keeps its two panels,
    ``images/panels/render_<i>.png`` (the final map rendered at frame i's estimated pose) and
    ``images/panels/input_<i>.png`` (the input frame), 8-bit; these are scored (metrics.json
    scores the float renders, so its values differ in the last digits)."""
    from mope.slam.outputs import render_panels

    panels = render_panels(run_dir)
    if not panels:
        old = sorted((Path(run_dir) / "images").glob("render_*.png"))
        raise DataError(f"{run_dir}: not a mope run folder with saved renders "
                        f"(images/panels/render_*.png)" +
                        (f"; its {len(old)} images/render_*.png were written by an older mope "
                         f"without the panels: rerun it" if old else ""))
    for r, g in panels.values():
        if not g.is_file():
            raise DataError(f"{r}: its input panel {g} is missing")

    def pairs():
        for r, g in panels.values():  # in frame order
            a, b = _read_image(r), _read_image(g)
            if a.shape != b.shape:
                raise DataError(f"{r}: shape {a.shape} != {g} shape {b.shape}")
            yield r.name, a, b

    return _score(pairs(), len(panels), None, 0.25)


def _score(pairs, total: int, mask_dir: Path | None, tail_fraction: float) -> dict:
    from tqdm import tqdm

    from mope.eval.image import BackgroundMetrics, mae_8bit, psnr, ssim
    from mope.eval.lpips import load_lpips, lpips

    model, lpips_reason = load_lpips()
    rows = []
    bg = BackgroundMetrics() if mask_dir is not None else None
    for name, r, g in tqdm(pairs, total=total, desc="image metrics", unit="img"):
        row = {"name": name, "psnr_db": psnr(r, g), "ssim": ssim(r, g), "mae": mae_8bit(r, g)}
        if model is not None:
            row["lpips"] = lpips(r, g)[0]
        rows.append(row)
        if mask_dir is not None:
            mp = Path(mask_dir) / (Path(name).stem + ".png")
            if not mp.is_file():
                raise DataError(f"{mp}: mask for {name} not found")
            m = read_mask(mp)
            if m.shape != r.shape[:2]:
                raise DataError(f"{mp}: mask shape {m.shape} != image shape {r.shape[:2]}")
            bg.add(r, g, m)
    out = {"images": len(rows),
           "psnr_db": float(np.mean([x["psnr_db"] for x in rows])),
           "ssim": float(np.mean([x["ssim"] for x in rows])),
           "mae": float(np.mean([x["mae"] for x in rows])),
           "lpips": float(np.mean([x["lpips"] for x in rows])) if model is not None else None}
    if model is None:
        out["lpips_unavailable"] = lpips_reason
    if mask_dir is not None:
        out.update(bg.result(tail_fraction))
    out["per_image"] = rows
    return out


def images_main(argv: list[str]) -> int:
    import tyro

    from mope.errors import describe, user_errors

    args = tyro.cli(ImagesArgs, args=argv, prog="mope eval images")
    try:
        _check_out_files(args.json)
        if not 0 < args.tail_fraction <= 1:
            raise DataError(f"--tail-fraction must be in (0, 1], got {args.tail_fraction}")
        if args.run_dir is not None:
            if args.render_dir or args.gt_dir or args.mask_dir:
                raise DataError("give either --run-dir or --render-dir/--gt-dir, not both")
            res = evaluate_run_images(args.run_dir)
        elif args.render_dir is None or args.gt_dir is None:
            raise DataError("give --render-dir and --gt-dir, or --run-dir (a mope run folder)")
        else:
            res = evaluate_image_dirs(args.render_dir, args.gt_dir, args.mask_dir,
                                      args.tail_fraction)
        for k, v in res.items():
            if k != "per_image":
                print(f"{k} {v:.6f}" if isinstance(v, float) else f"{k} {v}")
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(_json_safe(res), indent=2) + "\n")
            print(f"wrote {args.json}")
    except user_errors() as e:
        print(f"mope eval images: error: {describe(e)}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    sub, rest = argv[0], argv[1:]
    if sub == "traj":
        return traj_main(rest)
    if sub == "images":
        return images_main(rest)
    print(f"mope eval: unknown subcommand {sub!r}\n\n{USAGE}", file=sys.stderr)
    return 2
