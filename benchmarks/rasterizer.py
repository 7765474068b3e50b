"""Rasteriser benchmark: forward and forward+backward milliseconds per backend.

    python benchmarks/rasterizer.py [--threads 2] [--repeats 5] [--json OUT]

Scene: N Gaussians uniformly inside the camera frustum at depth 1.5-5 m, random rotations,
isotropic-ish scales 5-30 mm (a 1-9 px screen radius at 320x240, like a SLAM map seeded from
depth pixels), opacities sigmoid(N(0,1)), random colours; the camera intrinsics scale with the
image so both resolutions see the same world. The loss for the backward pass is a fixed random
linear function of colour, depth and alpha (all gradients are computed, pose included).

Backends side by side: ``cpu`` (the C++ kernel) and ``reference`` (dense pure PyTorch: P x N
tensors, so it only runs where P*N <= --ref-max-elems; larger cells print n/a). gsplat's own
pure-PyTorch path (``gsplat.cuda._torch_impl._rasterize_to_pixels``) calls gsplat's CUDA kernel
``rasterize_to_indices_in_range`` and nerfacc, so it cannot run on a CPU; the script says so.
Ratios are reference / cpu.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import torch
from tqdm import tqdm

from mope.render import rasterize


def make_scene(n: int, width: int, height: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    z = 1.5 + 3.5 * torch.rand(n, generator=g)
    u = torch.rand(n, generator=g) * width
    v = torch.rand(n, generator=g) * height
    means = torch.stack([(u - width / 2) / f * z, (v - height / 2) / f * z, z], -1)
    quats = torch.randn(n, 4, generator=g)
    log_scales = torch.log(0.005 + 0.025 * torch.rand(n, 3, generator=g))
    opacity_logits = torch.randn(n, generator=g)
    colors = torch.rand(n, 3, generator=g)
    viewmat = torch.eye(4)
    return means, quats, log_scales, opacity_logits, colors, viewmat, K


def time_backend(backend: str, scene, width: int, height: int, repeats: int):
    means, quats, log_scales, opacity_logits, colors, viewmat, K = scene
    g = torch.Generator().manual_seed(1)
    wc = torch.randn(height, width, 3, generator=g)
    wd = torch.randn(height, width, generator=g)
    wa = torch.randn(height, width, generator=g)

    def fwd(grad: bool):
        ps = [t.clone().requires_grad_(grad) for t in (means, quats, log_scales, opacity_logits,
                                                       colors, viewmat)]
        with torch.set_grad_enabled(grad):
            out = rasterize(*ps, K, width, height, backend=backend)
            if grad:
                loss = (out.color * wc).sum() + (out.depth * wd).sum() + (out.alpha * wa).sum()
                loss.backward()
        return out

    fwd(True)  # warm-up (and the one-time extension build for cpu)
    best_f = best_fb = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fwd(False)
        t1 = time.perf_counter()
        fwd(True)
        t2 = time.perf_counter()
        best_f, best_fb = min(best_f, t1 - t0), min(best_fb, t2 - t1)
    return 1e3 * best_f, 1e3 * best_fb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--repeats", type=int, default=10, help="timed runs per cell; the best is kept")
    ap.add_argument("--sizes", type=str, default="10000,50000,200000")
    ap.add_argument("--resolutions", type=str, default="320x240,640x480")
    ap.add_argument("--ref-max-elems", type=float, default=2e7,
                    help="run the dense reference only where pixels*N is at most this")
    ap.add_argument("--json", type=str, default=None, help="also write the records here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    try:
        from gsplat.cuda._torch_impl import _rasterize_to_pixels  # noqa: F401
        gsplat_note = ("gsplat importable, but its pure-PyTorch rasteriser calls the CUDA kernel "
                       "rasterize_to_indices_in_range (and nerfacc): not runnable on CPU")
    except Exception as e:  # not installed
        gsplat_note = f"gsplat not importable ({type(e).__name__}); its torch path is CUDA-bound anyway"

    load0 = os.getloadavg()
    sizes = [int(s) for s in args.sizes.split(",")]
    resolutions = [tuple(int(x) for x in r.split("x")) for r in args.resolutions.split(",")]
    # one small cell where the dense reference fits, so there is at least one ratio
    cells = [(500, 160, 120)] + [(n, w, h) for (w, h) in resolutions for n in sizes]
    records = []
    for n, w, h in tqdm(cells, desc="cells", unit="cell"):
        scene = make_scene(n, w, h)
        row = {"n": n, "width": w, "height": h}
        for backend in ("cpu", "reference"):
            if backend == "reference" and n * w * h > args.ref_max_elems:
                row[backend] = None
                continue
            f, fb = time_backend(backend, scene, w, h, args.repeats if backend == "cpu" else 2)
            row[backend] = (f, fb)
            records.append({"backend": backend, "n": n, "width": w, "height": h,
                            "forward_ms": round(f, 3), "forward_backward_ms": round(fb, 3)})
        rows_printed = row
        tqdm.write(_fmt(rows_printed))

    load = os.getloadavg()
    print(f"\nthreads={args.threads}; best of {args.repeats} (cpu) / 2 (reference); ratio = reference / cpu; "
          f"load average at start {load0[0]:.1f}, at end {load[0]:.1f} (other jobs on the cores inflate times)")
    print(f"{'N':>7} {'res':>8} | {'cpu fwd':>9} {'cpu f+b':>9} | {'ref fwd':>9} {'ref f+b':>9} | {'ratio f':>8} {'ratio fb':>8}")
    for n, w, h in cells:
        c = next(r for r in records if r["backend"] == "cpu" and (r["n"], r["width"], r["height"]) == (n, w, h))
        ref = [r for r in records if r["backend"] == "reference" and (r["n"], r["width"], r["height"]) == (n, w, h)]
        if ref:
            rf, rfb = ref[0]["forward_ms"], ref[0]["forward_backward_ms"]
            tail = f"{rf:9.1f} {rfb:9.1f} | {rf / c['forward_ms']:8.1f} {rfb / c['forward_backward_ms']:8.1f}"
        else:
            tail = f"{'n/a':>9} {'n/a':>9} | {'n/a':>8} {'n/a':>8}"
        print(f"{n:>7} {w}x{h:<4} | {c['forward_ms']:9.1f} {c['forward_backward_ms']:9.1f} | {tail}")
    print(f"gsplat: {gsplat_note}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(records, fh, indent=1)
        print(f"wrote {args.json}")


def _fmt(row) -> str:
    parts = [f"N={row['n']} {row['width']}x{row['height']}"]
    for b in ("cpu", "reference"):
        v = row.get(b)
        parts.append(f"{b}: " + ("n/a" if v is None else f"fwd {v[0]:.1f} ms, f+b {v[1]:.1f} ms"))
    return "  ".join(parts)


if __name__ == "__main__":
    main()
