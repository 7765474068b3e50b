"""SLAM targets side by side: mope vs memoryless vs classical OpenCV odometry on the same frames.

    python benchmarks/slam.py [--frames 60] [--width 320] [--height 240] [--scenarios ...]
                              [--out DIR] [--json OUT] [--set key=value ...] [--repeat R]
                              [--peers fasticp rgbd] [--synth key=value ...]

Prints, per scenario: ATE (cm) of both methods and their ratio (target: <= 0.85 on dynamic
scenarios, mope within 5 % of memoryless and < 1 cm on static), ghost-region PSNR and its
difference (target >= +1 dB), Gaussians, ms/frame (target: mope <= memoryless, >= 1 frame/s),
the CPU time of all threads per frame (cpu ms: the work; against ms/frame it shows how busy the
cores are, e.g. ~2x on 2 saturated cores, where any work a method adds costs wall time too),
the filter's share of the frame time (target <= 2 %), and peak RSS. Below the two methods, the
classical peers on the same frames (``--peers``, default OpenCV FastICP and RgbdICP, chained frame
to frame, no map): each unmasked and with the ground-truth person masks (``+gt``, an oracle
bound of perfect dynamic segmentation), with their ATE. With ``--oracle`` mope also runs with
the ground-truth person masks as its person prior (``mope+gt``: the posterior's oracle bound,
what perfect segmentation would give the same tracker and mapper). With ``--repeat R`` each
method runs R times, in alternating order (A B, B A, ...) so that a slow drift of the machine
falls on both, and every number is the mean over the runs (``runs`` in the JSON holds each).

With ``--seeds S1 S2 ...`` the whole comparison runs once per seed (a new synthetic sequence
each) and a summary over the seeds follows: mean ATE of each method and the ratio of the means,
the per-seed ratios, the ghost difference as mean +- standard deviation, and the mean per-seed
Gaussians and time ratios. Several seeds matter: at 60 frames a seed's ATE ratio moves by
+-30 % under perturbations as small as running the person prior on every 2nd frame, so one
seed's ratio says little (measured on seeds 0-9, stop_and_go and linger).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--seeds", type=int, nargs="+", default=None,
                    help="run every seed in turn and summarise over them (overrides --seed)")
    ap.add_argument("--scenarios", nargs="+", default=["static", "stop_and_go", "linger"])
    ap.add_argument("--methods", nargs="+", default=["mope", "memoryless"],
                    help="presets to compare (mope.slam.config.PRESETS)")
    ap.add_argument("--out", type=Path, default=Path("bench_out/slam"))
    ap.add_argument("--json", type=Path, default=None, help="write all numbers here")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides for both methods, e.g. mapping.iterations=10 (or as "
                         "mope run takes them: --mapping.iterations 10)")
    ap.add_argument("--warmup-frames", type=int, default=8,
                    help="untimed run of each method on this many frames first (0: none)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs per method, in alternating order; numbers are means over runs")
    ap.add_argument("--peers", nargs="*", default=["fasticp", "rgbd"],
                    help="OpenCV odometry variants run on the same frames, unmasked and with the "
                         "ground-truth person masks (none: --peers with no value)")
    ap.add_argument("--oracle", action="store_true",
                    help="also run mope with the ground-truth person masks as its person prior "
                         "(mope+gt, an oracle bound of the posterior; summarised against "
                         "memoryless, so only with memoryless among --methods)")
    ap.add_argument("--synth", nargs="*", default=[], metavar="KEY=VALUE",
                    help="generator settings (SynthConfig fields, JSON values), e.g. "
                         "realism_preset=none")
    ap.add_argument("--keep-finished", action="store_true",
                    help="reuse a run folder that holds a completed run of the same data and "
                         "config instead of running it again (an interrupted sweep goes on)")
    ap.add_argument("--no-progress", action="store_true")
    from mope.slam.cli import split_slam_flags
    from mope.slam.config import parse_overrides

    # the system's settings also as mope run takes them (--mapping.iterations 10)
    argv, slam_flags = split_slam_flags(list(sys.argv[1:] if argv is None else argv))
    a = ap.parse_args(argv)
    if a.oracle and "memoryless" not in a.methods:
        ap.error("--oracle is summarised against memoryless: keep it among --methods")
    overrides = {**parse_overrides(a.set), **slam_flags}
    seeds = a.seeds if a.seeds else [a.seed]
    by_seed: dict = {}
    for seed in seeds:
        runs_dir = a.out if len(seeds) == 1 else a.out / f"s{seed}"
        by_seed[seed] = run_seed(a, seed, overrides, runs_dir, warm=not by_seed)
        if len(seeds) > 1:
            print(f"seed {seed}")
        print(table(by_seed[seed]), flush=True)
    summary = summarize(by_seed) if len(seeds) > 1 else None
    if summary:
        print(summary_table(summary))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        doc = by_seed[seeds[0]] if len(seeds) == 1 else {"seeds": by_seed, "summary": summary}
        a.json.write_text(json.dumps(doc, indent=2, default=str))
    return 0


def run_seed(a, seed: int, overrides: dict, runs_dir: Path, warm: bool) -> dict:
    """The methods (and with ``a.oracle`` mope+gt) on every scenario of one seed (data in
    ``a.out``, runs in ``runs_dir``), then the OpenCV peers -> {scenario: {method: mean + runs}}."""
    from mope.slam.api import finished_run, run_slam, warm_up
    from mope.slam.config import parse_overrides, preset_config
    from mope.synth import SynthConfig, generate

    synth = parse_overrides(a.synth)
    tag = "".join(f"_{k}-{v}" for k, v in sorted(synth.items()))
    results: dict = {}
    for sc in a.scenarios:
        data = a.out / f"data_{sc}_{a.width}x{a.height}_{a.frames}_s{seed}{tag}"
        if not (data / "rgb.txt").is_file():
            generate(SynthConfig(out=data, scenario=sc, frames=a.frames, width=a.width,
                                 height=a.height, seed=seed, overwrite=True,
                                 progress=not a.no_progress, **synth))
        configs = {m: preset_config(m, overrides) for m in a.methods}
        if a.oracle:
            configs[ORACLE] = preset_config("mope", {**overrides, **oracle_overrides(data)})
        if warm and a.warmup_frames > 0 and not results:  # the methods run one after the other
            warm_up(data, a.out / "_warmup" / data.name, list(configs.values()),
                    a.warmup_frames, overwrite=True)
        runs: dict = {m: [] for m in configs}
        for rep in range(max(1, a.repeat)):
            for method in (list(configs) if rep % 2 == 0 else list(configs)[::-1]):
                cfg = configs[method]
                out = runs_dir / (f"{sc}_{method}" if a.repeat <= 1 else f"{sc}_{method}_r{rep}")
                # overwrite: the script owns these folders (a rerun replaces its runs)
                r = ((finished_run(data, out, cfg) if a.keep_finished else None)
                     or run_slam(data, out, cfg, progress=not a.no_progress, overwrite=True))
                runs[method].append({"metrics": r["metrics"], "timing": r["timing"]})
        results[sc] = {m: {**mean_runs(rs), "runs": rs} for m, rs in runs.items()}
        for variant in a.peers:
            for gt in (False, True):
                results[sc][peer_name(variant, gt)] = run_peer(data, runs_dir, sc, variant, gt)
    return results


ORACLE = "mope+gt"


def oracle_overrides(data: Path) -> dict:
    """mope's settings for the oracle row: the sequence's ground-truth person masks (its mask/
    folder) as the person prior, counted from the first frame (no motion history needed)."""
    return {"semantic.kind": "folder", "semantic.folder": str((data / "mask").resolve()),
            "permanence.semantic_needs_motion": False}


def peer_name(variant: str, gt_masks: bool) -> str:
    return f"cv-{variant}" + ("+gt" if gt_masks else "")


def run_peer(data: Path, runs_dir: Path, scenario: str, variant: str, gt_masks: bool) -> dict:
    """One OpenCV odometry run on the frames the SLAM runs read -> {"metrics", "timing"}."""
    from mope.bench.odometry_cv import CvOdometryConfig, run_cv_odometry
    from mope.data import open_sequence

    out = runs_dir / f"{scenario}_{peer_name(variant, gt_masks)}"
    metrics = run_cv_odometry(open_sequence(data), out,
                              CvOdometryConfig(variant=variant, gt_masks=gt_masks))
    timing = json.loads((out / "timing.json").read_text())
    return {"metrics": metrics, "timing": timing}


def mean_runs(runs: list, key: str = ""):
    """The mean of every number found at the same place in all ``runs`` (nested dicts); the
    maximum for ``peak_*`` keys (a process's running peak: only the largest means anything);
    all() for flags; other values (and numbers missing or None in some run) from the first."""
    first = runs[0]
    if isinstance(first, dict):
        return {k: mean_runs([r[k] for r in runs], k) if all(isinstance(r, dict) and k in r
                                                             for r in runs) else v
                for k, v in first.items()}
    if all(isinstance(r, bool) for r in runs):
        return all(runs)
    nums = [r for r in runs if isinstance(r, (int, float)) and not isinstance(r, bool)]
    if len(nums) != len(runs):
        return first
    return max(nums) if key.startswith("peak_") else sum(nums) / len(nums)


def _f(x, scale=1.0, nd=2):
    return "n/a" if x is None else f"{x * scale:.{nd}f}"


def table(results: dict) -> str:
    head = (f"{'scenario':<12} {'method':<11} {'ATE cm':>7} {'ghost dB':>9} {'bg dB':>7} "
            f"{'Gauss':>7} {'ms/fr':>7} {'cpu ms':>7} {'fps':>5} {'filter%':>8} {'RSS MB':>7}")
    lines = [head, "-" * len(head)]
    for sc, per in results.items():
        for method, r in per.items():
            m, t = r["metrics"], r["timing"]
            ms = t["ms_per_frame"]
            if method.startswith("cv-"):  # a classical peer: trajectory only, no map
                lines.append(f"{sc:<12} {method:<11} {_f(m.get('ate_rmse_m'), 100):>7} "
                             f"{'':>9} {'':>7} {'':>7} {_f(ms['total'], 1, 0):>7}")
                continue
            lines.append(
                f"{sc:<12} {method:<11} {_f(m.get('ate_rmse_m'), 100):>7} "
                f"{_f(m.get('ghost_psnr_db')):>9} {_f(m.get('bg_psnr_db')):>7} "
                f"{m.get('num_gaussians', 0):>7.0f} {_f(ms['total'], 1, 0):>7} "
                f"{_f(t.get('cpu_ms_per_frame'), 1, 0):>7} "
                f"{_f(1000 / ms['total'] if ms['total'] else None, 1, 2):>5} "
                f"{_f(ms['filter'] / ms['total'] if ms['total'] else None, 100, 2):>8} "
                f"{_f(t.get('peak_rss_mb'), 1, 0):>7}")
        if "mope" in per and "memoryless" in per:
            a, b = per["mope"], per["memoryless"]
            ea, eb = a["metrics"].get("ate_rmse_m"), b["metrics"].get("ate_rmse_m")
            ga, gb = a["metrics"].get("ghost_psnr_db"), b["metrics"].get("ghost_psnr_db")
            ta, tb = a["timing"]["ms_per_frame"]["total"], b["timing"]["ms_per_frame"]["total"]
            ca, cb = a["timing"].get("cpu_ms_per_frame"), b["timing"].get("cpu_ms_per_frame")
            lines.append(
                f"{'':<12} {'mope/memo':<11} ATE ratio {_f(ea / eb if ea and eb else None)}"
                f"  ghost diff {_f(ga - gb if ga is not None and gb is not None else None)} dB"
                f"  Gaussians ratio {_f(a['metrics']['num_gaussians'] / max(b['metrics']['num_gaussians'], 1))}"
                f"  time ratio {_f(ta / tb if tb else None)}"
                f"  CPU-time ratio {_f(ca / cb if ca and cb else None)}")
    return "\n".join(lines)


def summarize(by_seed: dict) -> dict:
    """Over seeds, per scenario that every seed ran with both methods.

    ``by_seed``: {seed: {scenario: {"mope"|"memoryless": {"metrics", "timing"}}}}. Returns
    {scenario: {"seeds", "ate_cm": {method: mean}, "ate_ratio" (of the means),
    "ate_ratio_per_seed", "ghost_diff_db": (mean, sd) or None, "gaussians_ratio",
    "time_ratio" (means of the per-seed ratios), "mope_fps", "oracle" (``_oracle_summary``),
    "peers_ate_cm": {peer: mean ATE} for the OpenCV peers every seed ran}}. sd is the sample
    standard deviation (0 for one seed)."""
    from statistics import mean

    runs = list(by_seed.values())
    out: dict = {}
    for sc in runs[0]:
        per = [r[sc] for r in runs if sc in r and {"mope", "memoryless"} <= set(r[sc])]
        if len(per) != len(runs):
            continue
        ate = {m: [p[m]["metrics"]["ate_rmse_m"] * 100 for p in per] for m in ("mope", "memoryless")}
        total = [(p["mope"]["timing"]["ms_per_frame"]["total"],
                  p["memoryless"]["timing"]["ms_per_frame"]["total"]) for p in per]
        out[sc] = {
            "seeds": list(by_seed),
            "ate_cm": {m: mean(v) for m, v in ate.items()},
            "ate_ratio": mean(ate["mope"]) / mean(ate["memoryless"]),
            "ate_ratio_per_seed": [x / y for x, y in zip(ate["mope"], ate["memoryless"])],
            "ghost_diff_db": _ghost_diff(per, "mope"),
            "gaussians_ratio": mean(p["mope"]["metrics"]["num_gaussians"]
                                    / max(p["memoryless"]["metrics"]["num_gaussians"], 1)
                                    for p in per),
            "time_ratio": mean(x / y for x, y in total),
            "mope_fps": mean(1000 / x for x, _ in total),
            "oracle": _oracle_summary(per),
            "peers_ate_cm": {name: mean(p[name]["metrics"]["ate_rmse_m"] * 100 for p in per)
                             for name in per[0] if name.startswith("cv-")
                             and all(p.get(name, {}).get("metrics", {}).get("ate_rmse_m")
                                     is not None for p in per)},
        }
    return out


def _ghost_diff(per: list, method: str) -> tuple[float, float] | None:
    """(mean, sample sd; 0 for one seed) over the seeds of ``method``'s ghost PSNR minus
    memoryless's, from the seeds where both have one; None where none has."""
    from statistics import mean, stdev

    ghost = [(p[method]["metrics"].get("ghost_psnr_db"), p["memoryless"]["metrics"].get("ghost_psnr_db"))
             for p in per]
    diffs = [g - h for g, h in ghost if g is not None and h is not None]
    return (mean(diffs), stdev(diffs) if len(diffs) > 1 else 0.0) if diffs else None


def _oracle_summary(per: list) -> dict | None:
    """The oracle row over the seeds (None unless every seed ran it): {"ate_cm" (mean),
    "ate_ratio" (to memoryless's mean), "ghost_diff_db": (mean, sd) of the per-seed differences
    to memoryless, or None without ghost metrics}."""
    from statistics import mean

    if not all(ORACLE in p for p in per):
        return None
    ate = mean(p[ORACLE]["metrics"]["ate_rmse_m"] * 100 for p in per)
    base = mean(p["memoryless"]["metrics"]["ate_rmse_m"] * 100 for p in per)
    return {"ate_cm": ate, "ate_ratio": ate / base, "ghost_diff_db": _ghost_diff(per, ORACLE)}


def summary_table(summary: dict) -> str:
    lines = ["summary over seeds: ATE mean (cm), ratio of the means, per-seed ratios; "
             "ghost diff mean +- sd; per-seed means of the other ratios"]
    for sc, s in summary.items():
        g = s["ghost_diff_db"]
        lines.append(
            f"{sc:<12} n={len(s['seeds'])}  ATE {s['ate_cm']['mope']:.2f} vs "
            f"{s['ate_cm']['memoryless']:.2f}  ratio {s['ate_ratio']:.2f} "
            f"[{' '.join(f'{x:.2f}' for x in s['ate_ratio_per_seed'])}]  ghost diff "
            f"{'n/a' if g is None else f'{g[0]:+.2f} +- {g[1]:.2f} dB'}  Gaussians ratio "
            f"{s['gaussians_ratio']:.2f}  time ratio {s['time_ratio']:.2f}  mope fps "
            f"{s['mope_fps']:.2f}"
            + _oracle_text(s.get("oracle"))
            + "".join(f"  {k} {v:.2f}" for k, v in s.get("peers_ate_cm", {}).items()))
    return "\n".join(lines)


def _oracle_text(o: dict | None) -> str:
    if not o:
        return ""
    g = o["ghost_diff_db"]
    return (f"  {ORACLE} ATE {o['ate_cm']:.2f} (ratio {o['ate_ratio']:.2f}, ghost diff "
            f"{'n/a' if g is None else f'{g[0]:+.2f} +- {g[1]:.2f} dB'})")


def cli() -> int:
    """main() with the user's mistakes (bad data, config value, path) as one line, exit 2."""
    from mope.errors import describe, user_errors

    try:
        return main()
    except user_errors() as e:
        print(f"benchmarks/slam.py: {describe(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
