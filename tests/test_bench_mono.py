"""benchmarks/mono.py: the summary over seeds, the targets and their verdicts against values
worked out by hand, and the figure."""

import pytest

from _benchmarks import load_benchmark


@pytest.fixture(scope="module")
def mono():
    return load_benchmark("mono")


def _r(ate_m, drift, ghost, ms=100.0, depth=10.0):
    return {"ate_sim3_m": ate_m, "scale_drift": drift, "ghost_psnr_db": ghost,
            "ms_per_frame": ms, "depth_ms_per_frame": depth, "num_gaussians": 10}


RESULTS = {
    # static: mope-mono ATE 1.5 / 1.0 cm (mean 1.25) against RGB-D 0.5 / 0.75 (mean 0.625):
    # ratio 2.0 -> passes (<= 2); drift 4 % / 7 % -> mean 5.5 % fails
    "static/seed0": {"mope-mono": _r(0.015, 0.04, None), "memoryless-mono": _r(0.02, 0.1, None),
                     "mope-rgbd": _r(0.005, 0.01, None)},
    "static/seed1": {"mope-mono": _r(0.010, 0.07, None), "memoryless-mono": _r(0.02, 0.1, None),
                     "mope-rgbd": _r(0.0075, 0.01, None)},
    # linger: ATE 0.9 / 1.0 cm -> 0.9x, fails (> 0.85); drift 2 % passes; ghost 25.0 vs 23.5
    # (+1.5 dB, passes); one seed lacks the ghost metric of memoryless: the mean of the other
    "linger/seed0": {"mope-mono": _r(0.009, 0.02, 25.0), "memoryless-mono": _r(0.010, 0.3, 23.5),
                     "mope-rgbd": _r(0.004, 0.01, 26.0)},
    "linger/seed1": {"mope-mono": _r(0.009, 0.02, 25.0), "memoryless-mono": _r(0.010, 0.3, None),
                     "mope-rgbd": _r(0.004, 0.01, 26.0)},
}


def test_summary_and_targets(mono):
    s = mono.summarize(RESULTS)
    assert s["static"]["mope-mono"]["ate_sim3_m"]["mean"] == pytest.approx(0.0125)
    assert s["static"]["mope-mono"]["ate_sim3_m"]["values"] == [0.015, 0.010]
    assert s["linger"]["memoryless-mono"]["ghost_psnr_db"] == {"mean": 23.5, "n": 1,
                                                                "values": [23.5, None]}
    assert s["static"]["mope-mono"]["ghost_psnr_db"]["mean"] is None
    tg = {(t["scenario"], t["target"].split(" (")[0]): t for t in mono.targets(s, 240)}
    assert set(tg) == {("static", "ATE mope-mono / mope RGB-D <= 2"),
                       ("static", "scale drift mope-mono <= 5 %"),
                       ("linger", "ATE mope-mono / memoryless-mono <= 0.85"),
                       ("linger", "scale drift mope-mono <= 5 %"),
                       ("linger", "ghost PSNR mope-mono - memoryless-mono >= +1 dB")}
    st = tg["static", "ATE mope-mono / mope RGB-D <= 2"]
    assert st["value"] == pytest.approx(2.0) and st["passed"] is True
    dr = tg["static", "scale drift mope-mono <= 5 %"]
    assert dr["value"] == pytest.approx(5.5) and dr["passed"] is False
    lg = tg["linger", "ATE mope-mono / memoryless-mono <= 0.85"]
    assert lg["value"] == pytest.approx(0.9) and lg["passed"] is False
    assert tg["linger", "scale drift mope-mono <= 5 %"]["passed"] is True
    gh = tg["linger", "ghost PSNR mope-mono - memoryless-mono >= +1 dB"]
    assert gh["value"] == pytest.approx(1.5) and gh["passed"] is True
    text = mono.targets_table(mono.targets(s, 240))
    assert "FAIL  static       scale drift mope-mono <= 5 % (over 240 frames)" in text
    assert "PASS  linger       ghost PSNR" in text and "1.50 dB" in text
    # a shorter run says that the drift target is stated for 240 frames
    short = [t for t in mono.targets(s, 20) if t["target"].startswith("scale drift")]
    assert all("this run: 20" in t["target"] for t in short)
    table = mono.summary_table(s)
    assert "static mope-mono" in table and "1.25" in table and "5.5 %" in table


def test_missing_numbers_give_no_verdict(mono):
    res = {"stop_and_go/seed0": {"mope-mono": _r(0.01, None, None),
                                 "memoryless-mono": _r(0.0, 0.1, 20.0),
                                 "mope-rgbd": _r(0.01, 0.1, 20.0)}}
    tg = mono.targets(mono.summarize(res), 240)
    assert [t["passed"] for t in tg] == [None, None, None]  # ATE ratio over 0, no drift, no ghost
    assert mono.targets_table(tg).count("n/a") == 6


def test_a_run_not_made_gives_no_verdict(mono):
    """``--rgbd-scenarios`` with no scenario: static has no RGB-D run to compare with."""
    res = {"static/seed0": {"mope-mono": _r(0.01, 0.02, None),
                            "memoryless-mono": _r(0.01, 0.02, None)}}
    tg = {t["target"].split(" (")[0]: t for t in mono.targets(mono.summarize(res), 240)}
    assert tg["ATE mope-mono / mope RGB-D <= 2"]["passed"] is None
    assert tg["scale drift mope-mono <= 5 %"]["passed"] is True


def test_figure_is_written(mono, tmp_path):
    path = tmp_path / "f" / "mono.png"
    mono.figure(mono.summarize(RESULTS), RESULTS, path, "test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_peer_rows_sit_beside_the_runs_without_changing_the_targets(mono, tmp_path):
    peer = {"ate_sim3_m": 0.02, "scale_drift": 0.05, "ghost_psnr_db": None, "ms_per_frame": 20.0,
            "depth_ms_per_frame": None, "num_gaussians": None}
    with_peer = {k: {**runs, "cv-rgbd": peer} for k, runs in RESULTS.items()}
    s = mono.summarize(with_peer)
    assert s["static"]["cv-rgbd"]["ate_sim3_m"]["mean"] == pytest.approx(0.02)
    assert s["linger"]["cv-rgbd"]["ghost_psnr_db"] == {"mean": None, "n": 0,
                                                        "values": [None, None]}
    assert mono.targets(s, 240) == mono.targets(mono.summarize(RESULTS), 240)
    # the peer after mope's runs, its missing ghost / depth / map size as n/a
    rows = mono.table({"linger/seed0": with_peer["linger/seed0"]}).splitlines()[2:]
    assert [r.split()[1] for r in rows] == ["mope-mono", "memoryless-mono", "mope-rgbd",
                                            "cv-rgbd"]
    assert rows[-1].split()[2:] == ["2.00", "5.0", "%", "n/a", "20", "n/a", "n/a"]
    assert mono.summary_table(s).splitlines()[-1].split()[:3] == ["linger", "cv-rgbd", "2.00"]
    path = tmp_path / "mono.png"
    mono.figure(s, with_peer, path, "test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_peer_row_measures_the_opencv_trajectory_with_sim3(mono, tmp_path):
    """The peer's row is its trajectory under Sim(3) alignment: below its SE(3) ATE, which the
    OpenCV run reports itself (Sim(3) has one more degree of freedom, the scale, which a drifting
    odometry never fits at exactly 1)."""
    import json

    from mope.synth import SynthConfig, generate

    data = generate(SynthConfig(out=tmp_path / "seq", scenario="static", frames=12, width=160,
                                height=120, seed=0, progress=False))
    row = mono.peer_row(data, tmp_path / "cv", "rgbd")
    se3 = json.loads((tmp_path / "cv" / "metrics.json").read_text())["ate_rmse_m"]
    assert 0 < row["ate_sim3_m"] < se3 and row["sim3_scale"] != 1.0
    assert row["ghost_psnr_db"] is None and row["ms_per_frame"] > 0
    assert row["scale_drift"] >= 0 and (tmp_path / "cv" / "traj_est.txt").is_file()
