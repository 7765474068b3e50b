"""Render the benchmark JSON files in docs/benchmarks/*.json into docs/benchmarks.md.

    python scripts/benchmarks_doc.py           # rewrite the generated section
    python scripts/benchmarks_doc.py --check   # exit 1 when the section is out of date

Four kinds of file. What ``python benchmarks/slam.py ... --json docs/benchmarks/NAME.json``
writes: one seed ``{scenario: {method: {"metrics", "timing", "runs"}}}``, or several seeds
``{"seeds": {seed: {...}}, "summary": {scenario: {...}}}`` (``benchmarks.slam.summarize``); each
becomes a table under its name. What ``python benchmarks/memory.py ... --json`` writes
(``{"memory": {"command", "date", ..., "runs": {frames: {...}}}}``, optionally with
``"keyframe_storage_effect": {"command", "date", "runs": [...]}``, the ATE and PSNR of runs with
each ``keyframes.storage``): its command and date and a table of its runs, under its name. What
``python benchmarks/mono.py ... --json`` writes (``{"command"?, "results", "summary",
"targets"}``): the means over the seeds per scenario and run, and its targets. And earlier
measurements whose run left no JSON, transcribed with the values as they were recorded:
``{"earlier_measurement": {"what", "command", "date", "results": [{"quantity", "value",
"decimals", "unit"}], "note"?}}``; together they become one table, "Earlier measurements".
All of it goes between the ``<!-- generated:begin -->`` and
``<!-- generated:end -->`` lines of docs/benchmarks.md; the rest of the page is left alone.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
JSON_DIR = ROOT / "docs" / "benchmarks"
BEGIN, END = "<!-- generated:begin -->", "<!-- generated:end -->"


def _f(x, scale: float = 1.0, nd: int = 2) -> str:
    return "n/a" if x is None else f"{x * scale:.{nd}f}"


def _one_seed(doc: dict) -> list[str]:
    rows = ["| scenario | method | ATE cm | ghost PSNR dB | bg PSNR dB | Gaussians | ms/frame | "
            "frames/s | peak RSS MB |", "|---|---|---|---|---|---|---|---|---|"]
    for sc, per in doc.items():
        for method, r in per.items():
            m, t = r["metrics"], r["timing"]
            ms = t["ms_per_frame"]["total"]
            rows.append(f"| {sc} | {method} | {_f(m.get('ate_rmse_m'), 100)} | "
                        f"{_f(m.get('ghost_psnr_db'))} | {_f(m.get('bg_psnr_db'))} | "
                        f"{m.get('num_gaussians', 0):.0f} | {_f(ms, 1, 0)} | "
                        f"{_f(1000 / ms if ms else None)} | {_f(t.get('peak_rss_mb'), 1, 0)} |")
    return rows


def _seeds(doc: dict) -> list[str]:
    summary = doc["summary"]
    # the classical peers on the same frames (OpenCV odometry; "+gt": ground-truth person masks)
    peers = sorted({k for s in summary.values() for k in s.get("peers_ate_cm", {})})
    # mope with the ground-truth person masks as its prior (benchmarks/slam.py --oracle)
    oracle = any(s.get("oracle") for s in summary.values())
    oracle_head = " mope+gt ATE cm | mope+gt / memoryless | mope+gt ghost diff dB |"
    rows = ["| scenario | seeds | ATE mope cm | ATE memoryless cm | ATE ratio | per-seed ratios | "
            "ghost diff dB | Gaussians ratio | time ratio | mope frames/s |"
            + (oracle_head if oracle else "") + "".join(f" {p} ATE cm |" for p in peers),
            "|---|---|---|---|---|---|---|---|---|---|" + "---|" * (3 * oracle + len(peers))]
    for sc, s in summary.items():
        g = s.get("ghost_diff_db")
        o = s.get("oracle") or {}
        og = o.get("ghost_diff_db")
        rows.append(f"| {sc} | {len(s['seeds'])} | {_f(s['ate_cm']['mope'])} | "
                    f"{_f(s['ate_cm']['memoryless'])} | {_f(s['ate_ratio'])} | "
                    f"{' '.join(_f(x) for x in s['ate_ratio_per_seed'])} | "
                    f"{'n/a' if g is None else f'{g[0]:+.2f} ± {g[1]:.2f}'} | "
                    f"{_f(s['gaussians_ratio'])} | {_f(s['time_ratio'])} | {_f(s['mope_fps'])} |"
                    + (f" {_f(o.get('ate_cm'))} | {_f(o.get('ate_ratio'))} | "
                       f"{'n/a' if og is None else f'{og[0]:+.2f} ± {og[1]:.2f}'} |"
                       if oracle else "")
                    + "".join(f" {_f(s.get('peers_ate_cm', {}).get(p))} |" for p in peers))
    return rows


def _memory(doc: dict) -> list[str]:
    m = doc["memory"]
    what = f"{m['width']}x{m['height']}, {m['scenario']}, {m['method']}"
    if m.get("pingpong"):
        what += f", a {m['pingpong']}-frame sequence played forward and back"
    rows = [f"`{m['command']}` ({m['date']}; {what})", "",
            "| frames | keyframes | Gaussians | peak RSS MB | with eval MB | map MB | "
            "keyframes MB | keyframe storage | rest MB first / half / last | "
            "rest slope, 2nd half, MB per 100 frames |", "|---" * 10 + "|"]
    for n, r in m["runs"].items():
        slope = r["rest_slope_mb_per_100"]
        rest = " / ".join(f"{r[k]:.0f}" for k in ("rest_first_mb", "rest_half_mb", "rest_last_mb"))
        n = f"{n}, stopped early" if r.get("stopped_early") else n  # memory.py --samples
        rows.append(f"| {n} | {r['keyframes']} | {r['gaussians']} | {_f(r['peak_rss_mb'], 1, 0)} | "
                    f"{_f(r['peak_rss_eval_mb'], 1, 0)} | {_f(r['map_mb'], 1, 1)} | "
                    f"{_f(r['keyframes_mb'], 1, 1)} | {r['keyframe_storage']} | {rest} | "
                    f"{'n/a' if slope is None else f'{slope:+.1f}'} |")
    effect = m.get("keyframe_storage_effect")
    if effect:  # ATE and PSNR of the same runs with the keyframes kept float32 and compact
        rows += ["", f"`{effect['command']}` ({effect['date']})", "",
                 "| scenario | keyframe storage | keyframes | keyframes MB | ATE cm | PSNR dB | "
                 "ghost PSNR dB | bg PSNR dB |", "|---" * 8 + "|"]
        for r in effect["runs"]:
            rows.append(f"| {r['scenario']} | {r['storage']} | {r['keyframes']} | "
                        f"{_f(r['keyframes_mb'], 1, 1)} | {_f(r['ate_m'], 100)} | "
                        f"{_f(r['psnr_db'])} | {_f(r.get('ghost_psnr_db'))} | "
                        f"{_f(r.get('bg_psnr_db'))} |")
    return rows


def _mono(doc: dict) -> list[str]:
    """What ``benchmarks/mono.py --json`` writes: the means over the seeds per scenario and run,
    then its targets with their verdicts."""
    rows = ([f"`{doc['command']}`", ""] if doc.get("command") else []) + [
        "| scenario | run | seeds | ATE Sim(3) cm | scale drift % | ghost PSNR dB | ms/frame | "
        "depth ms/frame |", "|---" * 8 + "|"]
    for sc, runs in doc["summary"].items():
        for name, d in runs.items():
            rows.append(f"| {sc} | {name} | {d['ate_sim3_m']['n']} | "
                        f"{_f(d['ate_sim3_m']['mean'], 100)} | "
                        f"{_f(d['scale_drift']['mean'], 100, 1)} | "
                        f"{_f(d['ghost_psnr_db']['mean'])} | {_f(d['ms_per_frame']['mean'], 1, 0)} | "
                        f"{_f(d['depth_ms_per_frame']['mean'], 1, 1)} |")
    rows += ["", "| target | scenario | measured | met |", "|---|---|---|---|"]
    for t in doc["targets"]:
        v = "n/a" if t["value"] is None else f"{t['value']:.2f} {t['unit']}"
        rows.append(f"| {t['target']} | {t['scenario']} | {v} | "
                    f"{ {True: 'yes', False: 'no', None: 'n/a'}[t['passed']] } |")
    return rows


def _earlier(docs: list[tuple[Path, dict]]) -> list[str]:
    rows = ["| what | command | measured | result |", "|---|---|---|---|"]
    for path, doc in docs:
        e = doc["earlier_measurement"]
        # each value with the decimals it was recorded with: never rounded another way here
        res = ", ".join(f"{r['quantity']} {r['value']:.{int(r['decimals'])}f} {r['unit']}"
                        for r in e["results"])
        if e.get("note"):
            res += f" ({e['note']})"
        rows.append(f"| {e['what']} | `{e['command']}` | {e['date']} (`{Path(path).name}`) | "
                    f"{res} |")
    return rows


def render(files: list[Path]) -> str:
    """The generated section (without the marker lines) for these JSON files, in name order."""
    parts, earlier = [], []
    for path in sorted(files, key=lambda p: p.name):
        try:
            doc = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"{path}: not a benchmark JSON file ({e})") from None
        try:
            if isinstance(doc, dict) and "earlier_measurement" in doc:
                _earlier([(path, doc)])  # a malformed file fails here, named
                earlier.append((path, doc))
                continue
            if isinstance(doc, dict) and "memory" in doc:
                rows = _memory(doc)
            elif isinstance(doc, dict) and "targets" in doc and "results" in doc:
                rows = _mono(doc)
            elif "summary" in doc and "seeds" in doc:
                rows = _seeds(doc)
            else:
                rows = _one_seed(doc)
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            raise SystemExit(f"{path}: not the format benchmarks/slam.py or memory.py --json "
                             f"writes or an earlier measurement's (missing or bad {e})") from None
        parts.append("\n".join([f"### {Path(path).stem}", "", *rows]))
    if earlier:
        parts.append("\n".join([
            "### Earlier measurements", "",
            "Measured on the date given and not re-run since; each file says why the code it "
            "measured still stands (`still_describes`) and where the values were first recorded.",
            "", *_earlier(earlier)]))
    return "\n\n".join(parts) if parts else "(no docs/benchmarks/*.json files)"


def replace_section(text: str, generated: str, where: str = "docs/benchmarks.md") -> str:
    """``text`` with the lines between BEGIN and END replaced by ``generated``."""
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise SystemExit(f"{where}: needs exactly one '{BEGIN}' line followed by one '{END}' line")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{generated}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true",
                    help="do not write; exit 1 when docs/benchmarks.md is out of date")
    a = ap.parse_args(argv)
    text = DOC.read_text()
    new = replace_section(text, render(sorted(JSON_DIR.glob("*.json"))))
    if a.check:
        if new != text:
            print(f"{DOC.relative_to(ROOT)} is out of date: run python scripts/benchmarks_doc.py",
                  file=sys.stderr)
            return 1
        return 0
    if new != text:
        DOC.write_text(new)
        print(f"wrote {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
