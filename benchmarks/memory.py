"""The memory target: peak RSS must not grow with sequence length beyond the map itself.

    python benchmarks/memory.py [--frames 60 240 480] [--scenario static] [--method mope]
                                [--pingpong B] [--width 320] [--height 240] [--out DIR]
                                [--set KEY=VALUE ...] [--json OUT]
    python benchmarks/memory.py --samples RUN_DIR ... [--out DIR] [--json OUT]

Runs the system once per length, each in its own process (a process's peak RSS only grows, so
runs cannot share one). Every frame the child samples its current RSS (/proc/self/statm) and the
size of the state that is allowed to grow: the map (the Gaussians' parameters, 14 float32 each)
and the keyframe store (image, depth, posterior and uncertainty at mapping resolution, plus the
person mask, in the precision ``keyframes.storage`` keeps them). Each run's folder gets the
samples as they come (``memory_samples.tsv``) and all of them at the end (``memory.json``).
Printed per length, side by side with the shortest run: peak RSS, the state at the end, the rest
(RSS - state), and the process's peak including the evaluation after the run (its renders for
metrics.json); for the longest run, the rest's slope over its second half in MB per 100 frames
-- near 0 when nothing but the map and the keyframes grows -- and its state split into map and
keyframes. ``DIR/memory.png`` plots the RSS, the state and the rest per frame for every run;
``--json OUT`` writes the command, the date and each run's numbers without the per-frame samples
(the format docs/benchmarks/ renders). ``--samples RUN_DIR ...`` runs nothing: it reports the
run folders from their ``memory_samples.tsv``, for a soak stopped before its end.

Working memory that scales with the map (gradients, Adam moments, the rasteriser's per-Gaussian
buffers, the cleanup's projections into the evidence keyframes) also lands in "rest" while the
map grows. ``--pingpong B`` separates the two: every length plays one B-frame sequence forward,
backward, forward, ... (the same images, new timestamps), so after the first pass the camera
only revisits what is mapped, the map stops growing, and any growth of the rest is per frame.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
from pathlib import Path

GAUSSIAN_BYTES = 14 * 4  # means 3, quats 4, log-scales 3, opacity 1, colours 3 (float32)


def keyframe_bytes(cfg, width: int, height: int) -> int:
    """Bytes one keyframe keeps for the whole run (mope.slam.keyframes.Keyframe as stored under
    ``keyframes.storage``, with its person mask; features aside: they are dropped when the
    keyframe leaves the window)."""
    import torch

    from mope.slam.keyframes import Keyframe

    s = cfg.mapping.resolution_scale
    h, w = round(height * s), round(width * s)
    z = torch.zeros(h, w)
    kf = Keyframe(index=0, pose_c2w=torch.eye(4, dtype=torch.float64), rgb=torch.zeros(h, w, 3),
                  depth=z, p=z, beta=z, feats=None, m_sem=torch.zeros(h, w, dtype=torch.bool),
                  storage=cfg.keyframes.storage)
    return kf.nbytes()


def pingpong_index(k: int, base: int) -> int:
    """Frame of a ``base``-frame sequence shown at position k of forward-backward play
    (0 1 .. B-1 B-2 .. 1 0 1 ..)."""
    if base == 1:
        return 0
    j = k % (2 * base - 2)
    return j if j < base else 2 * base - 2 - j


def write_pingpong(base: Path, out: Path, frames: int) -> Path:
    """A TUM folder of ``frames`` frames that plays the sequence at ``base`` forward and back:
    rgb.txt / depth.txt / groundtruth.txt name the base's files, timestamps run on at its rate."""
    from mope.data.io import format_tum_line, read_tum_trajectory

    def rows(name):
        return [ln.split() for ln in (base / name).read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]

    rgb, depth = rows("rgb.txt"), rows("depth.txt")
    ts, poses = read_tum_trajectory(base / "groundtruth.txt")
    n = len(rgb)
    if len(depth) != n or len(ts) != n:
        raise SystemExit(f"{base}: rgb.txt, depth.txt and groundtruth.txt must list the same "
                         f"frames one to one (got {n}, {len(depth)}, {len(ts)})")
    dt = (float(rgb[-1][0]) - float(rgb[0][0])) / max(n - 1, 1)
    rel = Path("..") / base.name
    out.mkdir(parents=True, exist_ok=True)
    lists = {"rgb.txt": [], "depth.txt": [], "groundtruth.txt": []}
    for k in range(frames):
        i = pingpong_index(k, n)
        t = float(rgb[0][0]) + k * dt
        lists["rgb.txt"].append(f"{t:.6f} {rel / rgb[i][1]}")
        lists["depth.txt"].append(f"{t:.6f} {rel / depth[i][1]}")
        lists["groundtruth.txt"].append(format_tum_line(t, poses[i]))
    for name, lines in lists.items():
        (out / name).write_text("\n".join(lines) + "\n")
    (out / "intrinsics.txt").write_text((base / "intrinsics.txt").read_text())
    return out


def child(data: Path, out: Path, method: str, width: int, height: int, overrides: list) -> dict:
    from mope.slam.api import run_slam
    from mope.slam.config import parse_overrides, preset_config
    from mope.slam.outputs import current_rss_mb, peak_rss_mb

    cfg = preset_config(method, parse_overrides(overrides))
    kf_b = keyframe_bytes(cfg, width, height)
    samples: list[tuple[int, float, float]] = []  # (frame, rss MB, state MB)
    kfs = gauss = 0
    # one line per frame as it comes: a long soak can be watched, and a killed one keeps its data
    log = (out / "memory_samples.tsv").open("w", buffering=1)
    log.write("frame\trss_mb\tstate_mb\tkeyframes\tgaussians\n")

    def on_frame(i, res):
        nonlocal kfs, gauss
        kfs += int(res.is_keyframe)
        gauss = res.info["num_gaussians"]
        state = (gauss * GAUSSIAN_BYTES + kfs * kf_b) / 2**20
        samples.append((i, current_rss_mb(), state))
        log.write(f"{i}\t{samples[-1][1]:.1f}\t{state:.2f}\t{kfs}\t{gauss}\n")

    # overwrite: the script owns the folder (it also holds the script's memory.json)
    r = run_slam(data, out, cfg, progress=False, on_frame=on_frame, overwrite=True)
    log.close()
    # the state at the last frame, split (the run's final refinement and cleanup come after)
    return {"frames": len(samples), "keyframes": kfs, "gaussians": r["metrics"]["num_gaussians"],
            "peak_rss_mb": r["timing"]["peak_rss_mb"], "peak_rss_eval_mb": peak_rss_mb(),
            "map_mb": gauss * GAUSSIAN_BYTES / 2**20,
            "keyframes_mb": kfs * kf_b / 2**20, "keyframe_storage": cfg.keyframes.storage,
            "rest_slope_mb_per_100": slope_per_100(samples), "samples": samples}


def slope_per_100(samples: list) -> float | None:
    """Least-squares slope of RSS - state (MB per 100 frames) over the second half."""
    import numpy as np

    half = samples[len(samples) // 2:]
    if len(half) < 2:
        return None
    f = np.array([s[0] for s in half], float)
    rest = np.array([s[1] - s[2] for s in half])
    return float(np.polyfit(f, rest, 1)[0] * 100)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[60, 240, 480])
    ap.add_argument("--scenario", default="static")
    ap.add_argument("--method", default="mope")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pingpong", type=int, default=None, metavar="B",
                    help="every length plays one B-frame sequence forward and back")
    ap.add_argument("--out", type=Path, default=Path("bench_out/memory"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides, e.g. mapping.densify_grad=1e9")
    ap.add_argument("--samples", nargs="+", type=Path, default=None, metavar="RUN_DIR",
                    help="no runs: summarise these run folders from their memory_samples.tsv "
                         "(a run stopped before its end)")
    ap.add_argument("--child", nargs=2, type=Path, metavar=("DATA", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        res = child(a.child[0], a.child[1], a.method, a.width, a.height, a.set)
        (a.child[1] / "memory.json").write_text(json.dumps(res))
        return 0

    if a.samples:
        results = {}
        for d in a.samples:
            r = from_samples(d)
            results[r["frames"]] = r
        # the setting as the runs had it (their run.json), for the JSON
        a.width, a.height, a.set = r.pop("width", a.width), r.pop("height", a.height), \
            r.pop("overrides", a.set)
        return report(results, a, argv, a.out / "memory.png")

    from mope.synth import SynthConfig, generate

    def synth(n: int) -> Path:
        data = a.out / f"data_{a.scenario}_{a.width}x{a.height}_{n}_s{a.seed}"
        if not (data / "rgb.txt").is_file():
            generate(SynthConfig(out=data, scenario=a.scenario, frames=n, width=a.width,
                                 height=a.height, seed=a.seed, overwrite=True))
        return data

    results = {}
    for n in sorted(a.frames):
        if a.pingpong:
            base = synth(a.pingpong)
            data = write_pingpong(base, a.out / f"{base.name}_pingpong_{n}", n)
        else:
            data = synth(n)
        out = a.out / f"run_{a.method}_{n}{'_pingpong' if a.pingpong else ''}"
        out.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, __file__, "--child", str(data), str(out), "--method",
                        a.method, "--width", str(a.width), "--height", str(a.height),
                        "--set", *a.set], check=True)
        results[n] = json.loads((out / "memory.json").read_text())
    return report(results, a, argv, a.out / "memory.png")


def report(results: dict, a, argv, png: Path) -> int:
    print(table(results))
    print(f"plot: {plot(results, png)}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        cmd = "python benchmarks/memory.py " + shlex.join(sys.argv[1:] if argv is None else argv)
        a.json.write_text(json.dumps(record(results, cmd, a), indent=2) + "\n")
    return 0


def from_samples(run: Path) -> dict:
    """A run's result from its ``memory_samples.tsv`` alone (a run stopped before its end wrote
    no memory.json): the peak RSS is the largest sample (no process peak, no evaluation), the
    keyframe storage is that of the run's config.json; the size and overrides the child was
    given (its run.json's command) come along as width, height and overrides."""
    rows = [ln.split("\t") for ln in (run / "memory_samples.tsv").read_text().splitlines()[1:]
            if ln.strip()]
    if not rows:
        raise SystemExit(f"{run}: memory_samples.tsv holds no samples")
    samples = [(int(f), float(rss), float(st)) for f, rss, st, _, _ in rows]
    kfs, gauss = int(rows[-1][3]), int(rows[-1][4])
    storage = "float32"
    cfg = run / "config.json"
    if cfg.is_file():
        storage = json.loads(cfg.read_text())["resolved"]["keyframes"].get("storage", storage)
    map_mb = gauss * GAUSSIAN_BYTES / 2**20
    given = {}
    if (run / "run.json").is_file():
        cmd = json.loads((run / "run.json").read_text()).get("command", [])
        for flag in ("--width", "--height"):
            if flag in cmd:
                given[flag[2:]] = int(cmd[cmd.index(flag) + 1])
        if "--set" in cmd:
            given["overrides"] = cmd[cmd.index("--set") + 1:]
    return {**given, "frames": len(samples), "keyframes": kfs, "gaussians": gauss,
            "peak_rss_mb": max(x[1] for x in samples), "peak_rss_eval_mb": None,
            "map_mb": map_mb, "keyframes_mb": samples[-1][2] - map_mb,
            "keyframe_storage": storage, "rest_slope_mb_per_100": slope_per_100(samples),
            "stopped_early": True, "samples": samples}


def summary(r: dict) -> dict:
    """One run without its per-frame samples (they stay in the run folder's memory.json), with
    the rest (RSS - state) at its first frame, half way and its last frame."""
    out = {k: v for k, v in r.items() if k != "samples"}
    rest = [x[1] - x[2] for x in r["samples"]]
    out.update(state_mb=r["samples"][-1][2], rest_first_mb=rest[0],
               rest_half_mb=rest[len(rest) // 2], rest_last_mb=rest[-1], rest_max_mb=max(rest))
    return out


def record(results: dict, command: str, a) -> dict:
    """What ``--json`` writes (docs/benchmarks/ renders it): the command, the date, the setting
    and every run's ``summary``."""
    import datetime

    return {"memory": {"command": command, "date": datetime.date.today().isoformat(),
                       "scenario": a.scenario, "method": a.method, "width": a.width,
                       "height": a.height, "seed": a.seed, "pingpong": a.pingpong,
                       "overrides": list(a.set),
                       "runs": {str(n): summary(r) for n, r in sorted(results.items())}}}


def plot(results: dict, path: Path) -> Path:
    """A PNG of each run per frame: its RSS (top) and, below, its state (map + keyframes, dashed)
    and the growth of the rest (RSS - state, solid, against its first sample). In a bounded run
    the rest levels off once the working sets are full, while the state grows with the map."""
    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt

    fig, (top, low) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for n, r in sorted(results.items()):
        f = [x[0] for x in r["samples"]]
        line, = top.plot(f, [x[1] for x in r["samples"]], label=f"{n} frames")
        c = line.get_color()
        rest0 = r["samples"][0][1] - r["samples"][0][2]
        low.plot(f, [x[1] - x[2] - rest0 for x in r["samples"]], color=c,
                 label=f"{n}: rest, growth")
        low.plot(f, [x[2] for x in r["samples"]], "--", color=c, label=f"{n}: map + keyframes")
    n = max(results)
    slope = slope_per_100(results[n]["samples"])
    top.set_title(f"RSS per frame; {n} frames: RSS - state over the second half "
                  f"{'n/a' if slope is None else f'{slope:+.1f}'} MB per 100 frames", fontsize=9)
    top.set_ylabel("RSS MB")
    low.set_ylabel("MB (rest: RSS - state)")
    low.set_xlabel("frame")
    for ax in (top, low):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, ncol=2)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def table(results: dict) -> str:
    """One row per length: counts, peak RSS (of the run, timing.json's), state and rest at the
    end, each against the shortest run, and the process's peak with the evaluation after the
    run (metrics.json's renders); the longest run's slope of the rest."""
    base = results[min(results)]
    b_rest = base["samples"][-1][1] - base["samples"][-1][2]
    head = (f"{'frames':>6} {'kf':>4} {'Gauss':>7} {'peak RSS MB':>12} {'x short':>8} "
            f"{'state MB':>9} {'rest MB':>8} {'rest - short':>13} {'with eval MB':>13}")
    lines = [head, "-" * len(head)]
    for n, r in sorted(results.items()):
        _, rss, state = r["samples"][-1]
        lines.append(f"{n:>6} {r['keyframes']:>4} {r['gaussians']:>7} {r['peak_rss_mb']:>12.0f} "
                     f"{r['peak_rss_mb'] / base['peak_rss_mb']:>8.2f} {state:>9.1f} "
                     f"{rss - state:>8.0f} {rss - state - b_rest:>+13.0f} "
                     f"{r.get('peak_rss_eval_mb') or math.nan:>13.0f}")
    longest = results[max(results)]
    s = slope_per_100(longest["samples"])
    lines.append(f"longest run ({max(results)} frames): RSS - state over its second half "
                 f"{'n/a' if s is None else f'{s:+.1f}'} MB per 100 frames")
    if "map_mb" in longest:
        lines.append(f"its state at the last frame: map {longest['map_mb']:.1f} MB, keyframes "
                     f"{longest['keyframes_mb']:.1f} MB ({longest['keyframe_storage']})")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
