"""Per-frame cost of the Motion Permanence filter: measurement + warp + fusion.

Runs ``PosteriorState.fuse`` (measurement from beta, SE(3) warp with occlusion test, bounded
log-odds fusion) on a synthetic moving camera, at 320x240 and 640x480, with the warp at full, half
and quarter resolution, next to the memoryless baseline (measurement only, p = m), each with the
warp's torch path and its fused C++ kernel (``warp_log_odds(backend=...)``). Prints ms per frame
of both, their ratio, and for the C++ path the ratio to the full-resolution filter and the share of
the paper's 24.5 ms tracking step (where the filter added 0.3 ms on an RTX 4090; target here:
<= 2 ms at 320x240 on 2 CPU cores).

    python benchmarks/filter.py [--threads 2] [--frames 60] [--device cpu] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch
from tqdm import tqdm

from mope.geometry import se3_exp
from mope.permanence import PermanenceConfig, PosteriorState, measurement
from mope.permanence.warp import load_kernel

PAPER_TRACKING_MS = 24.5  # the paper's tracking step (RTX 4090), to which the filter adds 0.3 ms


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_filter(width: int, height: int, scale: float, frames: int, device: torch.device,
                memoryless: bool = False, backend: str = "auto") -> tuple[float, float, float]:
    """(median, min, median CPU) ms per frame of measurement + fuse (warp + fusion) over
    ``frames`` frames. The min is close to what the code costs on an idle machine; on a shared one
    the wall-clock median can be far higher (an OpenMP thread waiting for a busy core stalls every
    op). The CPU time (process_time, all threads) is not inflated by preemption; with one thread
    it is the cost of the work itself."""
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[0.8 * width, 0, width / 2], [0, 0.8 * width, height / 2], [0, 0, 1.0]])
    cfg = PermanenceConfig(filter_scale=scale, memoryless=memoryless, warp_backend=backend)
    state = PosteriorState(cfg, K, height, width, device=device)
    # a wall at 2-3 m with a "person" block at 1.2 m, sensor-like holes
    depth = 2.0 + torch.rand(height, width, generator=g)
    depth[height // 4: 3 * height // 4, width // 3: width // 2] = 1.2
    depth[torch.rand(height, width, generator=g) < 0.05] = 0.0
    depth = depth.to(device)
    beta = (0.3 + 2.0 * torch.rand(height, width, generator=g)).to(device)
    step = se3_exp(torch.tensor([0.01, 0.0, 0.005, 0.0, 0.004, 0.0], dtype=torch.float64))
    pose = torch.eye(4, dtype=torch.float64)
    times, cpu = [], []
    for i in range(frames + 5):
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        m, w = measurement(beta, None, cfg.w_min)
        p = state.fuse(m, depth, pose.to(device))
        state.commit()
        _sync(device)
        if i >= 5:  # warm-up frames excluded
            times.append((time.perf_counter() - t0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
        pose = pose @ step
    assert torch.isfinite(p).all()
    times.sort()
    cpu.sort()
    return times[len(times) // 2], times[0], cpu[len(cpu) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ap.add_argument("--frames", type=int, default=60, help="timed frames per setting")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path, default=None, help="write records to this file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    sizes = [(320, 240), (640, 480)]
    scales = [1.0, 0.5, 0.25]
    backends = ["torch"]
    try:
        if device.type == "cpu":
            load_kernel()  # build outside the timing (first run only)
            backends.append("cpu")
    except RuntimeError as e:
        print(f"C++ warp kernel unavailable, timing the torch path only: {e}")
    records = []
    jobs = [(w, h, s, b) for (w, h) in sizes for s in scales for b in backends]
    jobs = [(w, h, None, None) for (w, h) in sizes] + jobs
    results = {}
    for (w, h, s, b) in tqdm(jobs, desc="filter benchmark", unit="setting"):
        if s is None:
            results[(w, h, None, None)] = time_filter(w, h, 1.0, args.frames, device,
                                                      memoryless=True)
        else:
            results[(w, h, s, b)] = time_filter(w, h, s, args.frames, device, backend=b)

    fast = backends[-1]  # the C++ path where it is available
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nMotion Permanence filter, {device}, {torch.get_num_threads()} threads, "
          f"median of {args.frames} frames, 1-min load average {load:.2f} on {os.cpu_count()} CPUs")
    print(f"(torch / C++: the warp's backend; min, cpu and the ratios are of the {fast} path)")
    print(f"{'image':>9} {'filter res':>11} {'torch ms':>9} {'C++ ms':>7} {'torch/C++':>9} "
          f"{'min ms':>7} {'cpu ms':>7} {'vs full':>8} {'vs memoryless':>14} {'% of 24.5 ms':>13}")
    na = "n/a"
    for (w, h) in sizes:
        base, base_min, base_cpu = results[(w, h, None, None)]
        full = results[(w, h, 1.0, fast)][0]
        print(f"{w}x{h:<5} {'memoryless':>11} {base:9.3f} {base:7.3f} {1.0:9.2f} {base_min:7.3f} "
              f"{base_cpu:7.3f} {base / full:8.2f} {1.0:14.2f} "
              f"{100 * base / PAPER_TRACKING_MS:12.1f}%")
        records.append({"width": w, "height": h, "filter_resolution": "memoryless",
                        "backend": None, "ms_per_frame": base, "ms_per_frame_min": base_min,
                        "cpu_ms_per_frame": base_cpu})
        for s in scales:
            fw, fh = max(1, round(w * s)), max(1, round(h * s))
            t_ms = results[(w, h, s, "torch")][0]
            ms, ms_min, ms_cpu = results[(w, h, s, fast)]
            c_txt = f"{ms:7.3f}" if fast == "cpu" else f"{na:>7}"
            r_txt = f"{t_ms / ms:9.2f}" if fast == "cpu" else f"{na:>9}"
            print(f"{w}x{h:<5} {f'{fw}x{fh}':>11} {t_ms:9.3f} {c_txt} {r_txt} {ms_min:7.3f} "
                  f"{ms_cpu:7.3f} {ms / full:8.2f} {ms / base:14.2f} "
                  f"{100 * ms / PAPER_TRACKING_MS:12.1f}%")
            for b in backends:
                b_ms, b_min, b_cpu = results[(w, h, s, b)]
                records.append({"width": w, "height": h, "filter_resolution": [fw, fh],
                                "filter_scale": s, "backend": b, "ms_per_frame": b_ms,
                                "ms_per_frame_min": b_min, "cpu_ms_per_frame": b_cpu})
    for b in backends:
        target, target_min, _ = results[(320, 240, 1.0, b)]
        print(f"target <= 2 ms at 320x240 (full-res filter), warp backend {b!r}: median "
              f"{target:.3f} ms, min {target_min:.3f} ms ({'met' if target <= 2.0 else 'NOT met'} "
              f"by the median)")
    print(f"paper: 0.3 ms = {100 * 0.3 / PAPER_TRACKING_MS:.1f}% of tracking")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"device": str(device), "threads": torch.get_num_threads(),
                                         "load_average": load,
                                         "frames": args.frames, "records": records}, indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
