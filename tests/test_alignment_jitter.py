"""scripts/alignment_jitter.py: a known per-frame error of the aligned scale or shift is reported
as its analytic frame-to-frame change, and an exact alignment as none."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest


def _scene(rng, n=12, hw=(30, 40)):
    """n true depth maps in [1, 4] m and relative predictions g_f / D + u_f of them."""
    truth = rng.uniform(1.0, 4.0, (n, *hw))
    g = rng.uniform(0.5, 2.0, n)
    u = rng.uniform(-0.05, 0.05, n)
    pred = g[:, None, None] / truth + u[:, None, None]
    return truth, pred, g, u


def test_exact_scale_and_shift_errors(load_script):
    aj = load_script("alignment_jitter")
    rng = np.random.default_rng(0)
    truth, pred, g, u = _scene(rng)
    c = 1.7  # the map's scale: aligned inverse depth = c / D in every frame
    x_far, x_near = 0.3, 0.9

    def changes(s, t):
        ab = np.array([aj.affine_vs_true(s[i], t[i], pred[i], truth[i]) for i in range(len(s))])
        return aj.scale_changes(ab, x_far, x_near)

    exact = changes(c / g, -c * u / g)
    for end in ("far", "near"):
        assert exact[end]["max"] < 1e-9

    # a scale error e_f: the ratio is c (1 + e_f) at every depth
    e = rng.normal(0.0, 0.01, len(g))
    r = changes(c * (1 + e) / g, -c * (1 + e) * u / g)
    want = 100 * np.abs(np.diff((1 + e) / np.median(1 + e)))
    for end in ("far", "near"):
        assert r[end]["median"] == pytest.approx(np.median(want), rel=1e-6)
        assert r[end]["max"] == pytest.approx(want.max(), rel=1e-6)

    # a shift error d_f: aligned = c (1 / D + d_f), the ratio c (1 + d_f / x) moves more far away
    d = rng.normal(0.0, 0.005, len(g))
    r = changes(c / g, c * (d - u / g))
    for end, x in (("far", x_far), ("near", x_near)):
        q = 1 + d / x
        assert r[end]["p90"] == pytest.approx(
            np.percentile(100 * np.abs(np.diff(q / np.median(q))), 90), rel=1e-6)
    assert r["far"]["median"] > 2 * r["near"]["median"]


def test_reads_a_run_and_its_sequence(load_script, tmp_path):
    aj = load_script("alignment_jitter")
    rng = np.random.default_rng(1)
    n = 8
    truth, _, _, _ = _scene(rng, n)
    truth = np.round(truth * 5000) / 5000  # as the 16-bit PNG holds it
    prior_png = np.round(9000.0 / truth).astype(np.uint16)  # relative: 1.8 / D in PNG units
    (tmp_path / "prior").mkdir()
    (tmp_path / "truth").mkdir()
    lines = ["# timestamp filename"]
    for i in range(n):
        stem = f"{1000 + i / 30:.6f}"
        lines.append(f"{stem} rgb/{stem}.png")
        cv2.imwrite(str(tmp_path / "prior" / f"{stem}.png"), prior_png[i])
        cv2.imwrite(str(tmp_path / "truth" / f"{stem}.png"),
                    np.round(truth[i] * 5000).astype(np.uint16))
    (tmp_path / "rgb.txt").write_text("\n".join(lines) + "\n")
    run = tmp_path / "run"
    run.mkdir()
    e = np.array([0.0, 0.01, -0.01, 0.02, 0.0, 0.0, 0.01, 0.0])  # the scale's error per frame
    # read_depth gives the prior as png / 5000 = 1.8 / D; s maps it to 1.2 (1 + e_f) / D
    s = 1.2 / 1.8 * (1 + e)
    (run / "metrics.json").write_text(json.dumps(
        {"depth_alignment": {"s": s.tolist(), "t": [0.0] * n}}))
    r = aj.alignment_jitter(tmp_path, run, tmp_path / "prior", tmp_path / "truth")
    want = 100 * np.abs(np.diff((1 + e) / np.median(1 + e)))
    for end in ("far", "near"):  # the PNGs' rounding is the only difference
        assert r[end]["max"] == pytest.approx(want.max(), abs=0.01)
        assert r[end]["median"] == pytest.approx(np.median(want), abs=0.01)

    # a shift error d_f instead: aligned = 1.2 (1 / D + d_f) moves the far end more (the 10th
    # percentile of the true inverse depth is "far")
    d = np.array([0.0, 0.004, -0.004, 0.008, 0.0, 0.0, 0.004, 0.0])
    (run / "metrics.json").write_text(json.dumps(
        {"depth_alignment": {"s": [1.2 / 1.8] * n, "t": (1.2 * d).tolist()}}))
    r = aj.alignment_jitter(tmp_path, run, tmp_path / "prior", tmp_path / "truth")
    assert r["far"]["max"] > 1.5 * r["near"]["max"]

    (run / "metrics.json").write_text(json.dumps({"ate_rmse_m": 0.01}))
    with pytest.raises(SystemExit, match="no per-frame depth_alignment"):
        aj.alignment_jitter(tmp_path, run, tmp_path / "prior", tmp_path / "truth")
