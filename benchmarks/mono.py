"""Monocular depth side by side: mope-mono vs memoryless-mono vs mope RGB-D on the same frames.

    python benchmarks/mono.py [--frames 240] [--width 320] [--height 240] [--seeds 0 1 2]
                              [--scenarios static stop_and_go linger] [--out DIR] [--json OUT]
                              [--set key=value ...] [--depth-model FILE.onnx]

Per scenario and seed, one synthetic sequence (``mope synth --write-relative-prior``) and three
runs: ``mope-mono`` and ``memoryless-mono`` take depth from the sequence's relative prior
(``depth_prior_relative/``: inverse depth with an unknown per-frame scale and shift, aligned to
the map every frame), or from ``--depth-model`` when given; ``mope-rgbd`` takes the sensor depth.
Printed: ATE after Sim(3) alignment (cm; all three, so they compare), the scale drift (the
Sim(3) scale of the first third against the last third of the trajectory, |s_last/s_first - 1|;
the RGB-D row shows how much of it is tracking noise), ghost-region PSNR, ms per frame (and the
``depth`` stage's share), and a summary over the seeds. The full size (320x240, 240 frames, 3
seeds, 3 scenarios) takes about an hour on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

RUNS = ("mope-mono", "memoryless-mono", "mope-rgbd")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--scenarios", nargs="+", default=["static", "stop_and_go", "linger"])
    ap.add_argument("--out", type=Path, default=Path("bench_out/mono"))
    ap.add_argument("--json", type=Path, default=None, help="write all numbers here")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides for every run, e.g. semantic.kind=none")
    ap.add_argument("--depth-model", type=Path, default=None,
                    help="ONNX depth network for the mono runs instead of the relative prior")
    ap.add_argument("--depth-model-kind", choices=["relative", "metric"], default="relative")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)

    from mope.slam.config import parse_overrides

    overrides = parse_overrides(a.set)
    results: dict = {}
    for scenario in a.scenarios:
        for seed in a.seeds:
            key = f"{scenario}/seed{seed}"
            results[key] = run_one(a, scenario, seed, overrides)
            print(table({key: results[key]}), flush=True)
    summary = summarize(results)
    print("\nsummary over seeds\n" + summary_table(summary))
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()},
                                      "results": results, "summary": summary}, indent=2) + "\n")
    return 0


def sequence(a, scenario: str, seed: int) -> Path:
    """The synthetic sequence (generated once per arguments; reused when it matches)."""
    from mope.synth import GENERATOR_VERSION, SynthConfig, generate

    data = a.out / "data" / f"{scenario}_s{seed}_{a.frames}f_{a.width}x{a.height}"
    meta = data / "meta.json"
    if meta.is_file():
        m = json.loads(meta.read_text())
        if m.get("generator_version") == GENERATOR_VERSION and "relative_prior" in m:
            return data
    generate(SynthConfig(out=data, scenario=scenario, frames=a.frames, width=a.width,
                         height=a.height, seed=seed, write_relative_prior=True, overwrite=True,
                         progress=not a.no_progress))
    return data


def run_one(a, scenario: str, seed: int, overrides: dict) -> dict:
    from mope import eval as ev
    from mope.slam.api import run_slam
    from mope.slam.config import apply_overrides, preset_config

    data = sequence(a, scenario, seed)
    mono = ({"depth_model": str(a.depth_model), "depth_model_kind": a.depth_model_kind}
            if a.depth_model is not None else
            {"depth_prior": str(data / "depth_prior_relative"), "depth_prior_kind": "relative"})
    cfgs = {"mope-mono": preset_config("mope", mono),
            "memoryless-mono": preset_config("memoryless", mono),
            "mope-rgbd": preset_config("mope")}
    out = {}
    for name, cfg in cfgs.items():
        cfg = apply_overrides(cfg, overrides)
        run_dir = a.out / "runs" / f"{scenario}_s{seed}" / name
        res = run_slam(data, run_dir, cfg, progress=not a.no_progress)
        m, t = res["metrics"], res["timing"]
        ate = ev.evaluate_trajectory(run_dir / "traj_est.txt", data / "groundtruth.txt",
                                     align="sim3")
        drift = ev.scale_drift(run_dir / "traj_est.txt", data / "groundtruth.txt")
        out[name] = {"ate_sim3_m": ate["ate_rmse_m"], "sim3_scale": ate["scale"],
                     "scale_drift": drift["scale_drift"], "ghost_psnr_db": m.get("ghost_psnr_db"),
                     "ms_per_frame": t["ms_per_frame"]["total"],
                     "depth_ms_per_frame": t["ms_per_frame"].get("depth"),
                     "num_gaussians": m.get("num_gaussians"), "lost_frames": m.get("lost_frames"),
                     "depth_alignment": {k: v for k, v in (m.get("depth_alignment") or {}).items()
                                         if k not in ("s", "t")} or None}
    return out


def _f(x, scale=1.0, nd=2):
    return "n/a" if x is None else f"{x * scale:.{nd}f}"


def table(results: dict) -> str:
    head = (f"{'run':<34} {'ATE sim3 cm':>11} {'scale drift':>11} {'ghost dB':>9} "
            f"{'ms/frame':>9} {'depth ms':>9} {'Gaussians':>9}")
    lines = [head, "-" * len(head)]
    for key, runs in results.items():
        for name in RUNS:
            r = runs[name]
            lines.append(f"{key + ' ' + name:<34} {_f(r['ate_sim3_m'], 100):>11} "
                         f"{_f(r['scale_drift'], 100, 1) + ' %':>11} "
                         f"{_f(r['ghost_psnr_db']):>9} {_f(r['ms_per_frame'], 1, 0):>9} "
                         f"{_f(r['depth_ms_per_frame'], 1, 1):>9} {r['num_gaussians']:>9}")
    return "\n".join(lines)


def summarize(results: dict) -> dict:
    """Per scenario and run: means over the seeds."""
    import numpy as np

    out: dict = {}
    for key, runs in results.items():
        scenario = key.split("/")[0]
        for name, r in runs.items():
            d = out.setdefault(scenario, {}).setdefault(name, {})
            for k in ("ate_sim3_m", "scale_drift", "ghost_psnr_db", "ms_per_frame"):
                d.setdefault(k, []).append(r[k])
    for scenario in out.values():
        for name, d in scenario.items():
            for k in list(d):
                vals = [v for v in d[k] if v is not None]
                d[k] = {"mean": float(np.mean(vals)) if vals else None, "n": len(vals)}
    return out


def summary_table(summary: dict) -> str:
    head = (f"{'scenario / run':<34} {'ATE sim3 cm':>11} {'scale drift':>11} {'ghost dB':>9} "
            f"{'ms/frame':>9}")
    lines = [head, "-" * len(head)]
    for scenario, runs in summary.items():
        for name in RUNS:
            d = runs[name]
            lines.append(f"{scenario + ' ' + name:<34} {_f(d['ate_sim3_m']['mean'], 100):>11} "
                         f"{_f(d['scale_drift']['mean'], 100, 1) + ' %':>11} "
                         f"{_f(d['ghost_psnr_db']['mean']):>9} "
                         f"{_f(d['ms_per_frame']['mean'], 1, 0):>9}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
