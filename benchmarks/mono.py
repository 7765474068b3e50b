"""Monocular depth side by side: mope-mono vs memoryless-mono vs mope RGB-D on the same frames.

    python benchmarks/mono.py [--frames 240] [--width 320] [--height 240] [--seeds 0 1 2]
                              [--scenarios static stop_and_go linger] [--out DIR] [--json OUT]
                              [--set key=value ...] [--depth-model FILE.onnx] [--warmup-frames 8]
                              [--peers rgbd ...] [--keep-finished]

Per scenario and seed, one synthetic sequence (``mope synth --write-relative-prior``) and three
runs: ``mope-mono`` and ``memoryless-mono`` take depth from the sequence's relative prior
(``depth_prior_relative/``: inverse depth with an unknown per-frame scale and shift, aligned to
the map every frame), or from ``--depth-model`` when given; ``mope-rgbd`` takes the sensor depth.
Printed: ATE after Sim(3) alignment (cm; every row, so they compare), the scale drift (the
Sim(3) scale of the first third against the last third of the trajectory, |s_last/s_first - 1|;
the RGB-D row shows how much of it is tracking noise), ghost-region PSNR, ms per frame (and the
``depth`` stage's share), a summary over the seeds (means) and the targets, each with its
value and PASS / FAIL. Beside them the classical peer on the same frames (``--peers``, default
``rgbd``: OpenCV's frame-to-frame RgbdICP odometry, ``cv-rgbd``), with the sensor depth: no
classical monocular odometry ships with OpenCV, so the peer is the classical reference for
what the sensor depth gives, beside mope RGB-D. The targets are:

* static: mope-mono ATE <= 2x mope RGB-D's;
* stop_and_go, linger: mope-mono ATE <= 0.85x memoryless-mono's;
* every scenario: mope-mono scale drift <= 5 % (stated for 240 frames);
* stop_and_go, linger: mope-mono ghost PSNR >= memoryless-mono's + 1 dB.

All numbers go to ``--json`` (default ``OUT/mono.json``) and a labelled figure of the four
measures next to it (same name, ``.png``). Before the timed runs each of the three configs runs
once untimed on the first ``--warmup-frames`` frames (one-time costs would otherwise fall on the
first method). The full size (320x240, 240 frames, 3 seeds, 3 scenarios: 27 runs) takes hours on
2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

RUNS = ("mope-mono", "memoryless-mono", "mope-rgbd")
PEER_COLORS = {"cv-rgbd": "tab:green", "cv-fasticp": "tab:olive", "cv-icp": "tab:brown",
               "cv-rgb": "tab:purple"}
MEASURES = ("ate_sim3_m", "scale_drift", "ghost_psnr_db", "ms_per_frame", "depth_ms_per_frame")
DYNAMIC = ("stop_and_go", "linger")
TARGET_FRAMES = 240  # the scale-drift target is stated over this many frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--scenarios", nargs="+", default=["static", "stop_and_go", "linger"])
    ap.add_argument("--out", type=Path, default=Path("bench_out/mono"))
    ap.add_argument("--json", type=Path, default=None,
                    help="write all numbers here (default OUT/mono.json; the figure goes next "
                         "to it as .png)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides for every run, e.g. semantic.kind=none (or as mope "
                         "run takes them: --semantic.kind none)")
    ap.add_argument("--depth-model", type=Path, default=None,
                    help="ONNX depth network for the mono runs instead of the relative prior")
    ap.add_argument("--depth-model-kind", choices=["relative", "metric"], default="relative")
    ap.add_argument("--warmup-frames", type=int, default=8,
                    help="untimed run of each config on this many frames first (0: none)")
    ap.add_argument("--rgbd-scenarios", nargs="*", default=None,
                    help="run mope RGB-D only on these scenarios (default: all; the targets need "
                         "it on static only, and benchmarks/slam.py runs it on the others)")
    from mope.bench.odometry_cv import VARIANTS

    ap.add_argument("--peers", nargs="*", default=["rgbd"], choices=VARIANTS,
                    help="OpenCV odometry variants run on the same frames with the sensor depth, "
                         "on every scenario and always anew (cheap; none: --peers with no value)")
    ap.add_argument("--keep-finished", action="store_true",
                    help="reuse a run folder that holds a completed run of the same data and "
                         "config instead of running it again (an interrupted sweep goes on)")
    ap.add_argument("--no-progress", action="store_true")
    from mope.slam.cli import split_slam_flags
    from mope.slam.config import parse_overrides

    argv, slam_flags = split_slam_flags(list(sys.argv[1:] if argv is None else argv))
    a = ap.parse_args(argv)
    if a.depth_model is not None and not a.depth_model.is_file():
        print(f"benchmarks/mono.py: {a.depth_model}: depth model file not found", file=sys.stderr)
        return 2
    overrides = {**parse_overrides(a.set), **slam_flags}
    json_path = a.json if a.json is not None else a.out / "mono.json"
    results: dict = {}
    for scenario in a.scenarios:
        for seed in a.seeds:
            key = f"{scenario}/seed{seed}"
            results[key] = run_one(a, scenario, seed, overrides, warm=not results)
            print(table({key: results[key]}), flush=True)
    summary = summarize(results)
    print(f"\nsummary over seeds {a.seeds} ({a.frames} frames, {a.width}x{a.height}, depth: "
          f"{a.depth_model or 'relative prior'})\n" + summary_table(summary))
    tg = targets(summary, a.frames)
    print("\ntargets (means over the seeds)\n" + targets_table(tg))
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()},
                                     "overrides": overrides, "results": results,
                                     "summary": summary, "targets": tg}, indent=2) + "\n")
    fig = json_path.with_suffix(".png")
    figure(summary, results, fig, f"{a.frames} frames, {a.width}x{a.height}, seeds "
           f"{' '.join(map(str, a.seeds))}, depth: "
           f"{a.depth_model.name if a.depth_model else 'relative prior'}")
    print(f"\nwrote {json_path} and {fig}")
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


def configs(a, data: Path, overrides: dict) -> dict:
    from mope.slam.config import apply_overrides, preset_config

    mono = ({"depth_model": str(a.depth_model), "depth_model_kind": a.depth_model_kind}
            if a.depth_model is not None else
            {"depth_prior": str(data / "depth_prior_relative"), "depth_prior_kind": "relative"})
    cfgs = {"mope-mono": preset_config("mope", mono),
            "memoryless-mono": preset_config("memoryless", mono),
            "mope-rgbd": preset_config("mope")}
    return {k: apply_overrides(c, overrides) for k, c in cfgs.items()}


def run_one(a, scenario: str, seed: int, overrides: dict, warm: bool = False) -> dict:
    from mope.slam.api import finished_run, run_slam, warm_up

    data = sequence(a, scenario, seed)
    cfgs = configs(a, data, overrides)
    if a.rgbd_scenarios is not None and scenario not in a.rgbd_scenarios:
        del cfgs["mope-rgbd"]
    if warm and a.warmup_frames > 0:
        # one warm-up folder per sequence: two processes on other scenarios may share --out
        warm_up(data, a.out / "_warmup" / data.name, list(cfgs.values()), a.warmup_frames,
                overwrite=True)
    out = {}
    for name, cfg in cfgs.items():
        run_dir = a.out / "runs" / f"{scenario}_s{seed}" / name
        # overwrite: the script owns these folders (a rerun replaces its runs)
        res = ((finished_run(data, run_dir, cfg) if a.keep_finished else None)
               or run_slam(data, run_dir, cfg, progress=not a.no_progress, overwrite=True))
        m, t = res["metrics"], res["timing"]
        out[name] = {**sim3_measures(data, run_dir), "ghost_psnr_db": m.get("ghost_psnr_db"),
                     "ms_per_frame": t["ms_per_frame"]["total"],
                     "depth_ms_per_frame": t["ms_per_frame"].get("depth"),
                     "cpu_ms_per_frame": t.get("cpu_ms_per_frame"),
                     "num_gaussians": m.get("num_gaussians"), "lost_frames": m.get("lost_frames"),
                     "depth_alignment": {k: v for k, v in (m.get("depth_alignment") or {}).items()
                                         if k not in ("s", "t")} or None}
    for variant in a.peers:
        out[f"cv-{variant}"] = peer_row(data, a.out / "runs" / f"{scenario}_s{seed}" /
                                        f"cv-{variant}", variant)
    return out


def sim3_measures(data: Path, run_dir: Path) -> dict:
    """ATE after Sim(3) alignment, its scale and the scale drift of ``run_dir/traj_est.txt``
    against ``data/groundtruth.txt``: what every row of the table is measured by."""
    from mope import eval as ev

    est, gt = run_dir / "traj_est.txt", data / "groundtruth.txt"
    ate = ev.evaluate_trajectory(est, gt, align="sim3")
    return {"ate_sim3_m": ate["ate_rmse_m"], "sim3_scale": ate["scale"],
            "scale_drift": ev.scale_drift(est, gt)["scale_drift"]}


def peer_row(data: Path, run_dir: Path, variant: str) -> dict:
    """One OpenCV odometry run (sensor depth) on ``data``, measured as the mope rows are: ATE
    after Sim(3) alignment and the scale drift of its trajectory, its ms per frame."""
    from mope.bench.odometry_cv import CvOdometryConfig, run_cv_odometry
    from mope.data import open_sequence

    run_cv_odometry(open_sequence(data), run_dir, CvOdometryConfig(variant=variant))
    timing = json.loads((run_dir / "timing.json").read_text())
    return {**sim3_measures(data, run_dir), "ghost_psnr_db": None,
            "ms_per_frame": timing["ms_per_frame"]["total"], "depth_ms_per_frame": None,
            "cpu_ms_per_frame": timing.get("cpu_ms_per_frame"), "num_gaussians": None,
            "lost_frames": None, "depth_alignment": None}


def run_names(runs: dict) -> list[str]:
    """The names in ``runs`` in table order: mope's runs (RUNS), then the peers."""
    return [n for n in RUNS if n in runs] + [n for n in runs if n not in RUNS]


def _f(x, scale=1.0, nd=2):
    return "n/a" if x is None else f"{x * scale:.{nd}f}"


def table(results: dict) -> str:
    head = (f"{'run':<34} {'ATE sim3 cm':>11} {'scale drift':>11} {'ghost dB':>9} "
            f"{'ms/frame':>9} {'depth ms':>9} {'Gaussians':>9}")
    lines = [head, "-" * len(head)]
    for key, runs in results.items():
        for name in run_names(runs):
            r = runs[name]
            lines.append(f"{key + ' ' + name:<34} {_f(r['ate_sim3_m'], 100):>11} "
                         f"{_f(r['scale_drift'], 100, 1) + ' %':>11} "
                         f"{_f(r['ghost_psnr_db']):>9} {_f(r['ms_per_frame'], 1, 0):>9} "
                         f"{_f(r['depth_ms_per_frame'], 1, 1):>9} "
                         f"{_f(r['num_gaussians'], 1, 0):>9}")
    return "\n".join(lines)


def summarize(results: dict) -> dict:
    """Per scenario and run: mean (and the per-seed values) of each measure over the seeds."""
    import numpy as np

    out: dict = {}
    for key, runs in results.items():
        scenario = key.split("/")[0]
        for name, r in runs.items():
            d = out.setdefault(scenario, {}).setdefault(name, {})
            for k in MEASURES:
                d.setdefault(k, []).append(r[k])
    for scenario in out.values():
        for name, d in scenario.items():
            for k in list(d):
                vals = [v for v in d[k] if v is not None]
                d[k] = {"mean": float(np.mean(vals)) if vals else None, "n": len(vals),
                        "values": d[k]}
    return out


def summary_table(summary: dict) -> str:
    head = (f"{'scenario / run':<34} {'ATE sim3 cm':>11} {'scale drift':>11} {'ghost dB':>9} "
            f"{'ms/frame':>9} {'depth ms':>9}")
    lines = [head, "-" * len(head)]
    for scenario, runs in summary.items():
        for name in run_names(runs):
            d = runs[name]
            lines.append(f"{scenario + ' ' + name:<34} {_f(d['ate_sim3_m']['mean'], 100):>11} "
                         f"{_f(d['scale_drift']['mean'], 100, 1) + ' %':>11} "
                         f"{_f(d['ghost_psnr_db']['mean']):>9} "
                         f"{_f(d['ms_per_frame']['mean'], 1, 0):>9} "
                         f"{_f(d['depth_ms_per_frame']['mean'], 1, 1):>9}")
    return "\n".join(lines)


def targets(summary: dict, frames: int) -> list[dict]:
    """The issue's targets on the means over the seeds: one entry per target and scenario run,
    with ``value``, ``limit`` and ``passed`` (None where a number is missing)."""
    def mean(sc, run, k):  # None where the run was not made (e.g. --rgbd-scenarios)
        return summary[sc][run][k]["mean"] if run in summary[sc] else None

    def check(name, sc, value, limit, ok, unit):
        return {"target": name, "scenario": sc, "value": value, "limit": limit, "unit": unit,
                "passed": None if value is None or limit is None else bool(ok(value, limit))}

    out = []
    for sc in summary:
        a = mean(sc, "mope-mono", "ate_sim3_m")
        if sc == "static":
            b = mean(sc, "mope-rgbd", "ate_sim3_m")
            out.append(check("ATE mope-mono / mope RGB-D <= 2", sc,
                             None if a is None or not b else a / b, 2.0,
                             lambda v, lim: v <= lim, "x"))
        if sc in DYNAMIC:
            b = mean(sc, "memoryless-mono", "ate_sim3_m")
            out.append(check("ATE mope-mono / memoryless-mono <= 0.85", sc,
                             None if a is None or not b else a / b, 0.85,
                             lambda v, lim: v <= lim, "x"))
        d = mean(sc, "mope-mono", "scale_drift")
        out.append(check(f"scale drift mope-mono <= 5 % (over {TARGET_FRAMES} frames"
                         + ("" if frames == TARGET_FRAMES else f"; this run: {frames}") + ")",
                         sc, None if d is None else 100 * d, 5.0, lambda v, lim: v <= lim, "%"))
        if sc in DYNAMIC:
            g, h = mean(sc, "mope-mono", "ghost_psnr_db"), mean(sc, "memoryless-mono",
                                                                "ghost_psnr_db")
            out.append(check("ghost PSNR mope-mono - memoryless-mono >= +1 dB", sc,
                             None if g is None or h is None else g - h, 1.0,
                             lambda v, lim: v >= lim, "dB"))
    return out


def targets_table(tg: list[dict]) -> str:
    lines = []
    for t in tg:
        verdict = {True: "PASS", False: "FAIL", None: "n/a"}[t["passed"]]
        v = "n/a" if t["value"] is None else f"{t['value']:.2f} {t['unit']}"
        lines.append(f"{verdict:<5} {t['scenario']:<12} {t['target']:<64} {v}")
    return "\n".join(lines)


def figure(summary: dict, results: dict, path: Path, subtitle: str) -> None:
    """Four panels (ATE Sim(3), scale drift, ghost PSNR, ms per frame): per scenario one bar per
    run at the mean over the seeds, each seed as a dot; the targets' limits where they are
    absolute (scale drift 5 %)."""
    import matplotlib

    matplotlib.use("Agg")  # headless
    import matplotlib.pyplot as plt
    import numpy as np

    panels = [("ate_sim3_m", 100, "ATE after Sim(3) alignment (cm)"),
              ("scale_drift", 100, "scale drift |s_last / s_first - 1| (%)"),
              ("ghost_psnr_db", 1, "ghost-region PSNR (dB)"),
              ("ms_per_frame", 1, "time per frame (ms)")]
    scenarios = list(summary)
    colors = {"mope-mono": "tab:red", "memoryless-mono": "tab:blue", "mope-rgbd": "tab:gray",
              **PEER_COLORS}
    names = run_names({n: None for sc in scenarios for n in [*RUNS, *summary[sc]]})
    fig, axes = plt.subplots(1, 4, figsize=(17, 4.2))
    x = np.arange(len(scenarios))
    w = 0.8 / len(names)
    for ax, (k, scale, label) in zip(axes, panels):
        for j, name in enumerate(names):
            none = {"mean": None, "values": []}  # a run left out (--rgbd-scenarios)
            means = [summary[sc].get(name, {}).get(k, none)["mean"] for sc in scenarios]
            pos = x + (j - (len(names) - 1) / 2) * w
            ax.bar(pos, [np.nan if m is None else m * scale for m in means], w,
                   color=colors.get(name, "tab:cyan"), alpha=0.8, label=name)
            for p, sc, m in zip(pos, scenarios, means):
                vals = [v * scale for v in summary[sc].get(name, {}).get(k, none)["values"]
                        if v is not None]
                ax.plot([p] * len(vals), vals, "k.", ms=4)
                if m is None and name in summary[sc]:  # e.g. ghost PSNR without people
                    ax.text(p, 0, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
        if k == "scale_drift":
            ax.axhline(5.0, color="k", ls="--", lw=1, label="target mope-mono <= 5 %")
        ax.set_xticks(x, scenarios)
        ax.set_ylabel(label)
        ax.set_title(label.split(" (")[0])
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[1].legend(fontsize=8, handles=[h for h in axes[1].get_legend_handles_labels()[0]
                                        if h.get_label().startswith("target")])
    peers = " and the OpenCV peer" if any(n not in RUNS for n in names) else ""
    fig.suptitle(f"monocular depth: mope-mono vs memoryless-mono vs mope RGB-D{peers} "
                 f"({subtitle}; "
                 f"bars: mean over seeds, dots: seeds)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cli() -> int:
    """main() with the user's mistakes (bad data, config value, path) as one line, exit 2."""
    from mope.errors import describe, user_errors

    try:
        return main()
    except user_errors() as e:
        print(f"benchmarks/mono.py: {describe(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
