"""Table shaping of mope.bench.tables from records with known values.

Means and standard deviations are recomputed here with numpy from the values the test wrote;
the noise rule is checked against Welch's formula written out by hand (a second implementation).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from mope.bench import tables as T
from mope.bench.suite import PROFILES, SuiteOptions, build_suite

SEEDS = [0, 1, 2]
SEQS = ["static", "stop_and_go"]
# ATE in metres per (sequence, method) and seed: mope clearly better on stop_and_go, equal
# within noise on static.
ATE = {
    ("static", "memoryless"): [0.010, 0.012, 0.014],
    ("static", "mope"): [0.011, 0.013, 0.0125],
    ("stop_and_go", "memoryless"): [0.050, 0.052, 0.054],
    ("stop_and_go", "mope"): [0.020, 0.021, 0.022],
    ("static", "cv-rgbd"): [0.030, 0.031, 0.035],
    ("stop_and_go", "cv-rgbd"): [0.080, 0.090, 0.070],
}


def welch_by_hand(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    t = (a.mean() - b.mean()) / math.sqrt(va + vb)
    dof = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    return float(2 * stats.t.sf(abs(t), dof))


def _layout():
    rows = [[m, lab, {s: m for s in SEQS}] for m, lab in
            (("mope", "MoPe"), ("memoryless", "Memoryless baseline"), ("cv-rgbd", "OpenCV RGB-D"))]
    return {"sequences": SEQS, "rows": rows, "seeds": SEEDS,
            "datasets": {s: "synthetic" for s in SEQS}}


def _records():
    recs = {}
    for (s, m), vals in ATE.items():
        for k, v in zip(SEEDS, vals):
            recs[(s, m, k)] = {"metrics": {"ate_rmse_m": v, "psnr_db": 20.0 + k + (m == "mope"),
                                           "lpips": None, "lpips_unavailable": "no weights"},
                               "timing": {"ms_per_frame": {"tracking": 10.0 + k, "filter": 0.1,
                                                           "total": 50.0 + 2 * k}}}
    return recs


def test_welch_matches_hand_formula():
    a = T.Stat([1.0, 1.2, 1.4, 1.1], [0, 1, 2, 3])
    b = T.Stat([1.5, 1.9, 1.6], [0, 1, 2])
    assert T.welch_p(a, b) == pytest.approx(welch_by_hand(a.values, b.values), rel=1e-10)
    assert T.welch_p(a, T.Stat([2.0], [0])) is None  # one seed: no claim
    z = T.Stat([3.0, 3.0], [0, 1])
    assert T.welch_p(z, T.Stat([3.0, 3.0], [0, 1])) == 1.0
    assert T.welch_p(z, T.Stat([4.0, 4.0], [0, 1])) == 0.0


def test_table_I_values_marks_and_average():
    tab = T.table_tracking(_layout(), _records())
    rows = dict(tab.rows)
    assert tab.columns == SEQS + ["Avg synthetic"]
    for (s, m), vals in ATE.items():
        label = {"mope": "MoPe", "memoryless": "Memoryless baseline", "cv-rgbd": "OpenCV RGB-D"}[m]
        c = rows[label][SEQS.index(s)]
        assert c.stat.mean == pytest.approx(100 * np.mean(vals))
        assert c.stat.std == pytest.approx(100 * np.std(vals, ddof=1))
    # average: per seed over the sequences, then mean/std over seeds
    per_seed = [100 * np.mean([ATE[(s, "mope")][k] for s in SEQS]) for k in range(3)]
    avg = rows["MoPe"][2]
    assert avg.stat.mean == pytest.approx(np.mean(per_seed))
    assert avg.stat.std == pytest.approx(np.std(per_seed, ddof=1))
    # noise marks on MoPe vs memoryless, checked against the hand-written Welch test
    p_static = welch_by_hand(ATE[("static", "memoryless")], ATE[("static", "mope")])
    p_sng = welch_by_hand(ATE[("stop_and_go", "memoryless")], ATE[("stop_and_go", "mope")])
    assert p_static >= 0.05 and p_sng < 0.05
    assert rows["MoPe"][0].within_noise is True
    assert rows["MoPe"][1].within_noise is False
    assert rows["MoPe"][1].p == pytest.approx(p_sng, rel=1e-8)
    # bold = lowest mean per column among non-oracle rows
    assert rows["MoPe"][1].best and not rows["Memoryless baseline"][1].best
    assert rows["Memoryless baseline"][0].best  # 1.20 cm < 1.22 cm
    md = tab.to_markdown()
    sd = 100 * np.std(ATE[("static", "mope")], ddof=1)
    assert f"| MoPe | {100 * np.mean(ATE[('static', 'mope')]):.2f} ± {sd:.2f} ≈ |" in md
    rel = 100 * (np.mean(ATE[("stop_and_go", "mope")]) - np.mean(ATE[("stop_and_go", "memoryless")])) \
        / np.mean(ATE[("stop_and_go", "memoryless")])
    assert f"{rel:+.1f}%" in rows["MoPe vs memoryless"][1].text


def test_pair_table_II_and_runtime_IV():
    lay, recs = _layout(), _records()
    t2 = T.table_rendering(lay, recs)
    rows = dict(t2.rows)
    assert t2.columns[:4] == ["Baseline ATE [cm] ↓", "MoPe ATE [cm] ↓", "Baseline PSNR ↑", "MoPe PSNR ↑"]
    base, new = rows["stop_and_go"][0], rows["stop_and_go"][1]
    assert new.stat.mean == pytest.approx(100 * np.mean(ATE[("stop_and_go", "mope")]))
    assert new.best and not base.best and new.within_noise is False
    # PSNR differs by exactly 1 dB with identical spread: a real difference for Welch
    assert rows["static"][3].stat.mean - rows["static"][2].stat.mean == pytest.approx(1.0)
    assert rows["static"][5].stat is None  # LPIPS unavailable -> "—", with the reason in the notes
    assert any("no weights" in n for n in t2.notes)
    t4 = T.table_runtime(lay, recs)
    r4 = dict(t4.rows)
    total = t4.columns.index("Total [ms]")
    assert r4["MoPe"][total].stat.mean == pytest.approx(np.mean([50.0, 52.0, 54.0]))
    assert r4["MoPe / memoryless"][total].text.startswith("1.000")
    share = 100 * 0.1 / np.mean([10.0, 11.0, 12.0])  # filter / tracking of MoPe
    assert any(f"synthetic: {share:.1f}%" in n for n in t4.notes)


def _write_run(root: Path, seq: str, method: str, seed: int, metrics: dict, status="ok"):
    d = root / "runs" / seq / method / f"seed{seed}"
    d.mkdir(parents=True)
    (d / "metrics.json").write_text(json.dumps(metrics))
    (d / "timing.json").write_text(json.dumps({"ms_per_frame": {"total": 1.0}}))
    (d / "done.json").write_text(json.dumps({"status": status}))


def test_tables_from_folder_written_as_csv_json_md(tmp_path):
    """build_tables reads suite.json + the run folders; the CSV round-trips the numbers."""
    opts = SuiteOptions(profile=PROFILES["quick"], seeds=2, ablation_seeds=2, scenarios=("stop_and_go", "linger"),
                        tables=("I", "V", "VI"), odometry=("rgbd",))
    suite = build_suite(tmp_path, opts)
    (tmp_path / "suite.json").write_text(json.dumps(suite.to_json()))
    vals = {}
    rng = np.random.default_rng(0)
    for r in suite.runs:
        m = {"ate_rmse_m": float(rng.uniform(0.01, 0.05)), "bg_psnr_db": float(rng.uniform(15, 25)),
             "ghost_psnr_db": float(rng.uniform(10, 20))}
        vals[(r.sequence.name, r.method.name, r.seed)] = m
        _write_run(tmp_path, r.sequence.name, r.method.name, r.seed, m)
    # a failed run is not a record
    _write_run(tmp_path, "linger", "not-a-method", 0, {"ate_rmse_m": 9.0}, status="failed")
    tabs = T.build_tables(tmp_path)
    assert [t.id for t in tabs] == ["I", "V", "VI", "claims"]
    T.write_tables(tabs, tmp_path / "tables")
    for name in ("tables.md", "tables.csv", "tables.json", "table_I.md", "table_V.csv", "table_VI.json"):
        assert (tmp_path / "tables" / name).is_file()
    rows = list(csv.DictReader(open(tmp_path / "tables" / "table_V.csv")))
    # Table V's "full" row is served by the plain mope run (same resolved config)
    full = next(r for r in rows if r["row"] == "linger: MoPe (full)" and r["column"] == "Mean BG PSNR ↑")
    expect = [vals[("linger", "mope", k)]["bg_psnr_db"] for k in (0, 1)]
    assert float(full["mean"]) == pytest.approx(np.mean(expect))
    assert float(full["std"]) == pytest.approx(np.std(expect, ddof=1))
    # Table VI: one column per tau; the default tau_ins (0.3) shares the mope run too
    six = json.loads((tmp_path / "tables" / "table_VI.json").read_text())
    assert six["columns"] == [f"tau_ins = {t}" for t in ("0.1", "0.3", "0.5", "0.7", "0.9")]
    ghost = next(r for r in six["rows"] if r["label"] == "stop_and_go: Ghost PSNR ↑ (ours)")
    assert ghost["cells"][1]["values"] == [vals[("stop_and_go", "mope", k)]["ghost_psnr_db"] for k in (0, 1)]
    t05 = [vals[("stop_and_go", "tau0.5", k)]["ghost_psnr_db"] for k in (0, 1)]
    assert ghost["cells"][2]["mean"] == pytest.approx(np.mean(t05))


def test_suite_shape_and_sharing(tmp_path):
    opts = SuiteOptions(profile=PROFILES["quick"], seeds=3, ablation_seeds=2, odometry=("fasticp", "icp", "rgbd"))
    suite = build_suite(tmp_path, opts)
    by = {}
    for r in suite.runs:
        by.setdefault(r.method.name, []).append(r)
    # main: 6 scenarios x 3 seeds for mope, memoryless and each of 3 peers x (plain, GT masks)
    assert len(by["mope"]) == 6 * 3 and len(by["memoryless"]) == 6 * 3
    for v in ("fasticp", "icp", "rgbd"):
        assert len(by[f"cv-{v}"]) == 18 and len(by[f"cv-{v}-gtmask"]) == 18
    # ablation + sweep on stop_and_go and linger, 2 seeds; "full" and tau 0.3 share the mope run
    assert "abl-full" not in by and "tau0.3" not in by
    for m in ("abl-temporal_fusion", "abl-tf_semantic", "abl-tf_gating", "abl-tf_decay",
              "abl-no_memory", "tau0.1", "tau0.5", "tau0.7", "tau0.9"):
        assert sorted((r.sequence.name, r.seed) for r in by[m]) == \
            [("linger", 0), ("linger", 1), ("stop_and_go", 0), ("stop_and_go", 1)]
    assert len({r.out_dir for r in suite.runs}) == len(suite.runs)
    v = {row[0]: row[2] for row in suite.layout["V"]["rows"]}
    assert v["full"] == {"stop_and_go": "mope", "linger": "mope"}
    six = {row[0]: row[2] for row in suite.layout["VI"]["rows"]}
    assert six["0.3"]["linger"] == "mope" and six["0.5"]["linger"] == "tau0.5"
    # seeds: synthetic data per seed
    d = {r.seed: r.data_dir for r in by["mope"] if r.sequence.name == "crowd"}
    assert len(set(d.values())) == 3 and d[1].endswith("crowd-128x96-f48-s1")


def test_real_suite_runs_deterministic_peer_once(tmp_path):
    seq = tmp_path / "tum" / "rgbd_dataset_freiburg3_walking_xyz"
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    mono = tmp_path / "wild" / "iphone_wandering"
    (mono / "rgb").mkdir(parents=True)
    opts = SuiteOptions(profile=PROFILES["quick"], seeds=3, tables=("I",), synthetic=False,
                        real={"tum": [str(tmp_path / "tum")], "wild": [str(mono)]}, odometry=("rgbd",))
    suite = build_suite(tmp_path / "run", opts)
    names = sorted((r.method.name, r.seed) for r in suite.runs if r.sequence.dataset == "tum")
    # a monocular folder gets the SLAM runs but no RGB-D peer
    assert sorted({r.method.name for r in suite.runs if r.sequence.dataset == "wild"}) == ["memoryless", "mope"]
    # SLAM seeds change the run; the OpenCV peer is deterministic on fixed data; no masks -> no oracle
    assert names == [("cv-rgbd", 0), ("memoryless", 0), ("memoryless", 1), ("memoryless", 2),
                     ("mope", 0), ("mope", 1), ("mope", 2)]
    assert suite.sequences[0].name == "tum-rgbd_dataset_freiburg3_walking_xyz"


def test_bad_options_are_clear(tmp_path):
    with pytest.raises(ValueError, match="unknown table"):
        build_suite(tmp_path, SuiteOptions(profile=PROFILES["quick"], tables=("VII",)))
    with pytest.raises(ValueError, match="unknown synthetic scenario"):
        build_suite(tmp_path, SuiteOptions(profile=PROFILES["quick"], scenarios=("beach",)))
    from mope.data import DataError
    with pytest.raises(DataError, match="--bonn"):
        build_suite(tmp_path, SuiteOptions(profile=PROFILES["quick"], real={"bonn": [str(tmp_path / "nope")]}))
    with pytest.raises(FileNotFoundError, match="suite.json"):
        T.build_tables(tmp_path)


def test_report_frame_choice_nearest_saved_frame_to_each_pause():
    from mope.bench.report import _pick_frames

    saved = [0, 10, 20, 30, 40, 50]
    pause = list(range(12, 19)) + list(range(41, 47))  # two pauses
    picks = _pick_frames(pause, saved, 3)
    # pause frames spread over the list: first, middle, last -> 12, 18 (index 6 of 13), 46
    assert picks == [(10, 12), (20, 18), (50, 46)]
    assert _pick_frames(pause, [], 3) == []
    assert [f for f, _ in _pick_frames([], saved, 2)] == [30, 40]  # no pause: from the middle


def test_claims_verdicts_follow_the_noise_rule():
    tab = T.table_claims({"main": _layout()}, _records())
    rows = {label: [c.text for c in cells] for label, cells in tab.rows}
    track = rows["MoPe tracks better than memoryless (I) [synthetic]"]
    ml = [100 * np.mean([ATE[(s, "memoryless")][k] for s in SEQS]) for k in range(3)]
    mp = [100 * np.mean([ATE[(s, "mope")][k] for s in SEQS]) for k in range(3)]
    assert welch_by_hand(ml, mp) < 0.05 and np.mean(mp) < np.mean(ml)
    assert track[2] == "holds"
    assert "better on 1, within noise on 1, worse on 0 of 2" in track[1]
    # +1 dB PSNR on every seed, but the seeds spread by 1 dB too: Welch (unpaired) calls it noise
    psnr_ml, psnr_mp = [20.0, 21.0, 22.0], [21.0, 22.0, 23.0]
    assert welch_by_hand(psnr_ml, psnr_mp) >= 0.05
    assert rows["MoPe renders better: PSNR (II) [synthetic]"][2] == "within noise"
    assert rows["The filter is cheap (IV) [synthetic]"][2] == "holds"
    # equal totals (same timing for both): no significant difference
    assert rows["MoPe is faster overall (IV) [synthetic]"][2] == "within noise"
    assert len(rows) == len(tab.rows)  # claim labels are unique


def test_ablation_claim_and_ties():
    rows = [[k, k, {"linger": f"abl-{k}"}] for k in ("temporal_fusion", "tf_gating", "full")]
    lay = {"sequences": ["linger"], "rows": rows, "seeds": [0, 1, 2]}
    bg = {"temporal_fusion": [18.0, 18.1, 18.2], "tf_gating": [18.0, 18.1, 18.2], "full": [18.5, 18.6, 18.7]}
    recs = {("linger", f"abl-{k}", s): {"metrics": {"bg_psnr_db": v[s], "bg_mae": 10.0}, "timing": {}}
            for k, v in bg.items() for s in range(3)}
    tab = T.table_claims({"V": lay}, recs)
    got = {label: cells[2].text for label, cells in tab.rows}
    assert welch_by_hand(bg["full"], bg["tf_gating"]) < 0.05
    assert got["Full pipeline best (V): Mean BG PSNR ↑"] == "holds"
    assert got["Full pipeline best (V): Mean BG MAE ↓"] == "no difference (all rows equal)"
    t5 = T.table_ablation(lay, recs)
    mae = t5.columns.index("Mean BG MAE ↓")
    assert all(cells[mae].best for _, cells in t5.rows)  # ties are all bold
    psnr = t5.columns.index("Mean BG PSNR ↑")
    assert [cells[psnr].best for _, cells in t5.rows] == [False, False, True]
    assert [cells[psnr].within_noise for _, cells in t5.rows][:2] == [False, False]
