"""scripts/benchmarks_doc.py: the generated section of docs/benchmarks.md matches its JSON."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_generated_section_matches_its_json(load_script):
    bd = load_script("benchmarks_doc")
    files = sorted((ROOT / "docs" / "benchmarks").glob("*.json"))
    assert files, "docs/benchmarks/ holds no benchmark JSON"
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    assert bd.replace_section(text, bd.render(files)) == text, \
        "docs/benchmarks.md is out of date: run python scripts/benchmarks_doc.py"
    assert bd.main(["--check"]) == 0


def _run(ate_m, ghost, gauss, ms):
    return {"metrics": {"ate_rmse_m": ate_m, "ghost_psnr_db": ghost, "bg_psnr_db": 21.0,
                        "num_gaussians": gauss},
            "timing": {"ms_per_frame": {"total": ms}, "peak_rss_mb": 700.4}, "runs": []}


def test_one_seed_table(tmp_path, load_script):
    bd = load_script("benchmarks_doc")
    f = tmp_path / "one.json"
    f.write_text(json.dumps({"linger": {"mope": _run(0.0021, 20.5, 1000, 250.0),
                                        "memoryless": _run(0.0030, None, 1200, 500.0)}}))
    lines = bd.render([f]).splitlines()
    assert lines[0] == "### one"
    assert lines[4] == "| linger | mope | 0.21 | 20.50 | 21.00 | 1000 | 250 | 4.00 | 700 |"
    assert lines[5] == "| linger | memoryless | 0.30 | n/a | 21.00 | 1200 | 500 | 2.00 | 700 |"


def test_seeds_table_and_section_replacement(tmp_path, load_script):
    bd = load_script("benchmarks_doc")
    f = tmp_path / "many.json"
    f.write_text(json.dumps({"seeds": {"0": {}, "1": {}}, "summary": {"stop_and_go": {
        "seeds": [0, 1], "ate_cm": {"mope": 0.22, "memoryless": 0.26}, "ate_ratio": 0.8461,
        "ate_ratio_per_seed": [0.7, 1.1], "ghost_diff_db": [1.72, 1.09],
        "gaussians_ratio": 0.86, "time_ratio": 1.0, "mope_fps": 3.1}}}))
    table = bd.render([f])
    assert "| stop_and_go | 2 | 0.22 | 0.26 | 0.85 | 0.70 1.10 | +1.72 ± 1.09 | 0.86 | 1.00 | 3.10 |" \
        in table
    doc = f"intro\n{bd.BEGIN}\nold\n{bd.END}\nafter\n"
    assert bd.replace_section(doc, table) == f"intro\n{bd.BEGIN}\n{table}\n{bd.END}\nafter\n"
    with pytest.raises(SystemExit, match="needs exactly one"):
        bd.replace_section("no markers", table)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"static": {"mope": {"metrics": {}}}}))
    with pytest.raises(SystemExit, match="bad.json: not the format"):
        bd.render([bad])


def test_memory_table(tmp_path, load_script):
    bd = load_script("benchmarks_doc")
    run = {"frames": 1000, "keyframes": 140, "gaussians": 91234, "peak_rss_mb": 1234.4,
           "peak_rss_eval_mb": 1240.6, "map_mb": 4.873, "keyframes_mb": 262.5,
           "keyframe_storage": "float32", "rest_slope_mb_per_100": -0.04, "state_mb": 267.4,
           "rest_first_mb": 798.6, "rest_half_mb": 901.2, "rest_last_mb": 899.7,
           "rest_max_mb": 950.0}
    f = tmp_path / "memory_soak.json"
    f.write_text(json.dumps({"memory": {
        "command": "python benchmarks/memory.py --frames 1000", "date": "2026-12-17",
        "scenario": "static", "method": "mope", "width": 640, "height": 480, "seed": 0,
        "pingpong": 60, "overrides": [], "runs": {"1000": run}}}))
    lines = bd.render([f]).splitlines()
    assert lines[0] == "### memory_soak"
    assert lines[2] == ("`python benchmarks/memory.py --frames 1000` (2026-12-17; 640x480, "
                        "static, mope, a 60-frame sequence played forward and back)")
    assert lines[6] == "| 1000 | 140 | 91234 | 1234 | 1241 | 4.9 | 262.5 | float32 | " \
                       "799 / 901 / 900 | -0.0 |"
    effect = {"command": "python benchmarks/slam.py --frames 240", "date": "2026-12-17",
              "runs": [{"scenario": "static", "storage": "compact", "keyframes": 40,
                        "keyframes_mb": 0.73, "ate_m": 0.00651, "psnr_db": 27.456,
                        "ghost_psnr_db": None, "bg_psnr_db": 26.0}]}
    f.write_text(json.dumps({"memory": {**json.loads(f.read_text())["memory"],
                                        "keyframe_storage_effect": effect}}))
    lines = bd.render([f]).splitlines()
    assert lines[8] == "`python benchmarks/slam.py --frames 240` (2026-12-17)"
    assert lines[12] == "| static | compact | 40 | 0.7 | 0.65 | 27.46 | n/a | 26.00 |"
    run.update(stopped_early=True, peak_rss_eval_mb=None)  # memory.py --samples
    doc = json.loads(f.read_text())
    doc["memory"]["runs"] = {"1000": run}
    f.write_text(json.dumps(doc))
    lines = bd.render([f]).splitlines()
    assert lines[6].startswith("| 1000, stopped early | 140 | 91234 | 1234 | n/a | 4.9 |")
    del run["map_mb"]
    f.write_text(json.dumps({"memory": {"command": "c", "date": "d", "scenario": "static",
                                        "method": "mope", "width": 1, "height": 1,
                                        "runs": {"1": run}}}))
    with pytest.raises(SystemExit, match="memory_soak.json: not the format"):
        bd.render([f])


#: one scenario's summary over seeds as benchmarks/slam.py writes it, without peers or oracle
_SCENARIO_SUMMARY = {"seeds": [0], "ate_cm": {"mope": 0.4, "memoryless": 0.5}, "ate_ratio": 0.8,
                     "ate_ratio_per_seed": [0.8], "ghost_diff_db": None, "gaussians_ratio": 0.9,
                     "time_ratio": 1.0, "mope_fps": 2.0}


def test_seeds_table_has_the_peers_columns(tmp_path, load_script):
    bd = load_script("benchmarks_doc")
    f = tmp_path / "peers.json"
    base = _SCENARIO_SUMMARY
    f.write_text(json.dumps({"seeds": {"0": {}}, "summary": {
        "static": {**base, "peers_ate_cm": {"cv-fasticp": 7.1, "cv-fasticp+gt": 7.0}},
        "linger": base}}))
    lines = bd.render([f]).splitlines()
    assert lines[2].endswith(" cv-fasticp ATE cm | cv-fasticp+gt ATE cm |")
    assert lines[4].endswith("| 2.00 | 7.10 | 7.00 |")
    assert lines[5].endswith("| 2.00 | n/a | n/a |")  # a scenario without peers says so


def test_seeds_table_has_the_oracle_columns_when_a_scenario_ran_it(tmp_path, load_script):
    bd = load_script("benchmarks_doc")
    f = tmp_path / "oracle.json"
    base = _SCENARIO_SUMMARY
    f.write_text(json.dumps({"seeds": {"0": {}}, "summary": {
        "stop_and_go": {**base, "oracle": {"ate_cm": 0.45, "ate_ratio": 0.9, "ghost_diff_db": [0.25, 0.05]},
                        "peers_ate_cm": {"cv-rgbd": 4.2}},
        "static": {**base, "oracle": None, "peers_ate_cm": {"cv-rgbd": 4.0}}}}))
    lines = bd.render([f]).splitlines()
    assert " mope+gt ATE cm | mope+gt / memoryless | mope+gt ghost diff dB | cv-rgbd ATE cm |" \
        in lines[2]
    assert lines[3].count("|") == lines[2].count("|")
    assert lines[4].endswith("| 2.00 | 0.45 | 0.90 | +0.25 ± 0.05 | 4.20 |")
    assert lines[5].endswith("| 2.00 | n/a | n/a | n/a | 4.00 |")


def test_a_hand_edit_of_a_generated_table_fails_the_check(tmp_path, monkeypatch, load_script):
    bd = load_script("benchmarks_doc")
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    block = text[text.index(bd.BEGIN):text.index(bd.END)]
    rows = [ln for ln in block.splitlines()
            if ln.startswith("| ") and re.search(r" \d+\.\d+ ", ln)]  # not a header
    assert rows
    for row in (rows[0], rows[-1]):  # the first measured row and an earlier measurement's
        value = next(t for t in row.split() if re.fullmatch(r"\d+\.\d+", t))
        edited = row.replace(f" {value} ", f" {float(value) + 0.01:.2f} ", 1)
        assert edited != row
        doc = tmp_path / "benchmarks.md"
        doc.write_text(text.replace(row, edited))
        monkeypatch.setattr(bd, "DOC", doc)
        monkeypatch.setattr(bd, "ROOT", tmp_path)
        assert bd.main(["--check"]) == 1
        assert bd.main([]) == 0 and doc.read_text() == text  # the script writes it back


def test_the_page_has_no_hand_kept_table(load_script):
    bd = load_script("benchmarks_doc")
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    outside = text[:text.index(bd.BEGIN)] + text[text.index(bd.END):]
    assert not [ln for ln in outside.splitlines() if ln.lstrip().startswith("|")], \
        "a table outside the generated section: give it a JSON in docs/benchmarks/"


def _earlier(results, note=None):
    e = {"what": "rasteriser", "command": "python benchmarks/rasterizer.py", "date": "2026-12-13",
         "results": results}
    return {"earlier_measurement": e if note is None else {**e, "note": note}}


def test_earlier_measurements_keep_their_recorded_decimals(tmp_path, load_script):
    bd = load_script("benchmarks_doc")
    (tmp_path / "b.json").write_text(json.dumps(_earlier(
        [{"quantity": "forward", "value": 54.0, "decimals": 1, "unit": "ms"},
         {"quantity": "backward", "value": 0.97, "decimals": 3, "unit": "ms"}], note="2 threads")))
    (tmp_path / "a.json").write_text(json.dumps(_earlier(
        [{"quantity": "fps", "value": 30, "decimals": 0, "unit": "frames/s"}])))
    lines = bd.render(sorted(tmp_path.glob("*.json"))).splitlines()
    assert lines[0] == "### Earlier measurements"
    rows = [ln for ln in lines if ln.startswith("| rasteriser")]
    assert rows == [
        "| rasteriser | `python benchmarks/rasterizer.py` | 2026-12-13 (`a.json`) | fps 30 frames/s |",
        "| rasteriser | `python benchmarks/rasterizer.py` | 2026-12-13 (`b.json`) | "
        "forward 54.0 ms, backward 0.970 ms (2 threads) |"]
    (tmp_path / "c.json").write_text(json.dumps(_earlier([{"quantity": "x", "value": 1.0}])))
    with pytest.raises(SystemExit, match="c.json: not the format"):
        bd.render(sorted(tmp_path.glob("*.json")))


def test_the_earlier_measurements_say_what_they_are():
    files = sorted((ROOT / "docs" / "benchmarks").glob("earlier_*.json"))
    assert files
    for f in files:
        e = json.loads(f.read_text())["earlier_measurement"]
        assert e["date"] and e["command"].startswith("python benchmarks/")
        assert e["source"] and e["still_describes"]


def test_mono_table_and_targets(tmp_path, load_script):
    bd = load_script("benchmarks_doc")

    def m(mean, n=3):
        return {"mean": mean, "n": n, "values": [mean] * n}

    run = {"ate_sim3_m": m(0.006), "scale_drift": m(0.034), "ghost_psnr_db": m(None, 0),
           "ms_per_frame": m(575.4), "depth_ms_per_frame": m(22.25)}
    f = tmp_path / "mono_x.json"
    f.write_text(json.dumps({"command": "python benchmarks/mono.py", "results": {},
                             "summary": {"static": {"mope-mono": run}},
                             "targets": [{"target": "ATE mope-mono / mope RGB-D <= 2",
                                          "scenario": "static", "value": 2.04, "limit": 2.0,
                                          "unit": "x", "passed": False}]}))
    lines = bd.render([f]).splitlines()
    assert lines[0] == "### mono_x" and lines[2] == "`python benchmarks/mono.py`"
    assert "| static | mope-mono | 3 | 0.60 | 3.4 | n/a | 575 | 22.2 |" in lines
    assert "| ATE mope-mono / mope RGB-D <= 2 | static | 2.04 x | no |" in lines
