"""How steady is a monocular run's depth scale? The per-frame alignment of the relative prior,
measured against the true depth.

A monocular run turns each frame's relative inverse depth ``pred`` into ``1 / D = s * pred + t``
(its ``metrics.json`` keeps the per-frame ``s`` and ``t`` in ``depth_alignment``). Against the
true depth the aligned inverse depth is, per frame, about ``a * (1 / D_true) + b``: a map held
at one scale would give the same (a, b) in every frame. This prints, per run, how much the
ratio aligned / true changes from one frame to the next at the far and the near end of the
scene (the 10th and 90th percentiles of the true inverse depth), in percent: the median, the
90th percentile and the largest change.

    python scripts/alignment_jitter.py DATA RUN [RUN ...] [--prior DIR] [--truth DIR]

DATA is a ``mope synth --write-relative-prior`` sequence (or any TUM-layout folder with a
relative prior and a true depth per frame); RUN a ``mope run --out`` folder of a run over the
whole sequence (from its first frame, no stride). The prior defaults to DATA/depth_prior_relative,
the truth to DATA/background_depth (a static scene's depth; use DATA/depth where people are in
view only if the sensor depth is the truth you want), both read as ``mope run`` reads a depth
folder (16-bit PNG, 5000 units per metre). docs/decisions.md has the measurements.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mope.data.io import read_depth, read_tum_list


def affine_vs_true(s: float, t: float, pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(a, b) of the least-squares fit s * pred + t ~ a / truth + b over the pixels where both
    are positive. pred, truth: (H, W)."""
    ok = np.isfinite(pred) & (pred > 0) & np.isfinite(truth) & (truth > 0)
    x = 1.0 / truth[ok].astype(np.float64)
    y = s * pred[ok].astype(np.float64) + t
    (a, b), *_ = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), y, rcond=None)
    return float(a), float(b)


def scale_changes(ab: np.ndarray, inv_far: float, inv_near: float) -> dict:
    """Frame-to-frame change of (a x + b) / x at x = inv_far and x = inv_near, each ratio
    divided by its median over the frames; ab: (N, 2) per-frame (a, b). Returns
    ``{"far": {...}, "near": {...}}`` with ``median``, ``p90`` and ``max`` in percent."""
    out = {}
    for name, x in (("far", inv_far), ("near", inv_near)):
        r = (ab[:, 0] * x + ab[:, 1]) / x
        d = 100.0 * np.abs(np.diff(r / np.median(r)))
        out[name] = {"median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
                     "max": float(d.max())}
    return out


def alignment_jitter(data: Path, run: Path, prior: Path, truth: Path) -> dict:
    """scale_changes of one run (see the module docstring)."""
    da = json.loads((run / "metrics.json").read_text()).get("depth_alignment")
    if not da or not da.get("s"):
        raise SystemExit(f"{run / 'metrics.json'}: no per-frame depth_alignment (not a "
                         f"monocular run?)")
    _, rows = read_tum_list(data / "rgb.txt")
    stems = [Path(r[0]).stem for r in rows]
    n = len(da["s"])
    if n > len(stems):
        raise SystemExit(f"{run}: {n} aligned frames, but {data / 'rgb.txt'} lists {len(stems)}")
    ab, lo, hi = [], [], []
    for i in range(n):
        pred = read_depth(prior / f"{stems[i]}.png")
        true = read_depth(truth / f"{stems[i]}.png")
        ab.append(affine_vs_true(da["s"][i], da["t"][i], pred, true))
        inv = 1.0 / true[true > 0].astype(np.float64)
        lo.append(np.percentile(inv, 10))
        hi.append(np.percentile(inv, 90))
    return scale_changes(np.array(ab), float(np.median(lo)), float(np.median(hi)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path, help="sequence folder (rgb.txt, the prior, the truth)")
    ap.add_argument("runs", type=Path, nargs="+", help="monocular run folders (metrics.json)")
    ap.add_argument("--prior", type=Path, help="relative prior folder (DATA/depth_prior_relative)")
    ap.add_argument("--truth", type=Path, help="true depth folder (DATA/background_depth)")
    a = ap.parse_args()
    prior = a.prior or a.data / "depth_prior_relative"
    truth = a.truth or a.data / "background_depth"
    print(f"{'run':40s} {'far: median':>11s} {'p90':>6s} {'max':>6s}   "
          f"{'near: median':>12s} {'p90':>6s} {'max':>6s}  (% per frame)")
    for run in a.runs:
        r = alignment_jitter(a.data, run, prior, truth)
        f, n = r["far"], r["near"]
        print(f"{str(run):40s} {f['median']:11.2f} {f['p90']:6.2f} {f['max']:6.2f}   "
              f"{n['median']:12.2f} {n['p90']:6.2f} {n['max']:6.2f}")


if __name__ == "__main__":
    main()
