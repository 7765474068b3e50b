"""cpu vs cuda (gsplat) parity of mope.render.rasterize, for a machine with a GPU and gsplat.

    python scripts/gpu_parity.py [--json OUT]

Renders the test-suite's scenes (tests/test_render.py: mixed edge cases, dense, plain, an odd
image size, 1x1, empty) with backend="cpu" on CPU tensors and backend="cuda" on the same tensors
moved to the GPU, then compares colour, depth, alpha, radii, visibility, pixel counts and every
gradient (means, quats, log_scales, opacity_logits, colors, viewmat) of a fixed random loss.
Prints one line per scene with the worst errors and PASS/FAIL, exits 1 on any failure.

Tolerances: images 1e-4 (depth 1e-4 * max z), gradients 2e-3 * |cpu| + 5e-4 * max|cpu|, the same
as the cpu-vs-reference tests. gsplat uses __expf/__logf (fast approximations) and fused
multiply-adds, so a rare pixel may flip across the 1/255 or 1e-4 thresholds, and a rare
extent may round to a different integer: radii and pixel counts are therefore reported as the
number of mismatching Gaussians (allowed: at most 1% of them) instead of being required equal.

Status: written before any GPU was available to this project; not yet run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_render import BG, NAMES, W, H, _scene  # noqa: E402

from mope.render import available_backends, rasterize  # noqa: E402

SCENES = [("mixed", (W, H)), ("dense", (W, H)), ("plain", (W, H)), ("plain", (37, 21)),
          ("mixed", (1, 1)), ("empty", (W, H)), ("plain-big", (640, 480))]


def render(backend, params, K, w, h, device):
    ps = [p.detach().clone().to(device).requires_grad_(True) for p in params]
    Kd = K.to(device)
    out = rasterize(*ps, Kd, w, h, background=torch.tensor(BG, device=device), backend=backend)
    g = torch.Generator().manual_seed(7)
    rnd = lambda t: torch.randn(t.shape, generator=g).to(device)  # noqa: E731
    loss = (out.color * rnd(out.color)).sum() + (out.depth * rnd(out.depth)).sum() + \
        (out.alpha * rnd(out.alpha)).sum()
    grads = [None] * len(ps)
    if loss.requires_grad:
        loss.backward()
        grads = [p.grad.cpu() for p in ps]
    return out, grads


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if "cuda" not in available_backends():
        print("no cuda backend here (needs torch.cuda and gsplat); nothing to compare")
        return 2
    records, ok_all = [], True
    for kind, (w, h) in SCENES:
        base = kind.split("-")[0]
        params, K = _scene(base, n=20000 if kind.endswith("big") else 150)
        if (w, h) == (1, 1):
            K = torch.tensor([[50.0, 0, 0.5], [0, 50.0, 0.5], [0, 0, 1]])
        if kind.endswith("big"):
            K = K.clone()
            K[:2] *= 10
        cpu, gc = render("cpu", params, K, w, h, "cpu")
        gpu, gg = render("cuda", params, K, w, h, "cuda")
        zmax = float(params[0][:, 2].abs().max()) + 1 if params[0].numel() else 1.0
        rec = {"scene": kind, "width": w, "height": h,
               "color": float((cpu.color - gpu.color.cpu()).abs().max()) if w * h else 0.0,
               "alpha": float((cpu.alpha - gpu.alpha.cpu()).abs().max()),
               "depth": float((cpu.depth - gpu.depth.cpu()).abs().max()),
               "radii_mismatch": int((cpu.radii != gpu.radii.cpu()).sum()),
               "visible_mismatch": int((cpu.visible != gpu.visible.cpu()).sum()),
               "covered_mismatch": int(((cpu.alpha > 0) != (gpu.alpha.cpu() > 0)).sum())}
        n = max(1, params[0].shape[0])
        ok = (rec["color"] <= 1e-4 and rec["alpha"] <= 1e-4 and rec["depth"] <= 1e-4 * zmax
              and max(rec["radii_mismatch"], rec["visible_mismatch"]) <= 0.01 * n
              and rec["covered_mismatch"] <= 0.01 * w * h)
        for name, a, b in zip(NAMES, gc, gg):
            if a is None:
                continue
            err = (a - b).abs()
            scale = float(a.abs().max()) or 1.0
            rec[f"grad_{name}"] = float(err.max()) / scale
            ok &= bool((err <= 2e-3 * a.abs() + 5e-4 * scale).all())
        rec["pass"] = bool(ok)
        ok_all &= ok
        records.append(rec)
        print(("PASS " if ok else "FAIL ") + " ".join(
            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in rec.items()
            if k != "pass"))
    if args.json:
        Path(args.json).write_text(json.dumps(records, indent=1))
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
