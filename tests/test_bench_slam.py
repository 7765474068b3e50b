"""benchmarks/slam.py's summary over seeds, against values worked out by hand."""

import math

import pytest

from _benchmarks import load_benchmark


@pytest.fixture(scope="module")
def slam_bench():
    return load_benchmark("slam")


def _run(ate_m, ghost, gaussians, total_ms):
    return {"metrics": {"ate_rmse_m": ate_m, "ghost_psnr_db": ghost, "num_gaussians": gaussians},
            "timing": {"ms_per_frame": {"total": total_ms}}}


def test_summary_over_seeds_is_the_ratio_of_means_with_per_seed_ratios(slam_bench):
    by_seed = {
        3: {"linger": {"mope": _run(0.002, 25.0, 90, 110.0), "memoryless": _run(0.004, 24.0, 100, 100.0)},
            "static": {"mope": _run(0.001, None, 50, 100.0)}},
        4: {"linger": {"mope": _run(0.004, 27.0, 80, 90.0), "memoryless": _run(0.004, 24.0, 100, 100.0)},
            "static": {"mope": _run(0.001, None, 50, 100.0), "memoryless": _run(0.001, None, 50, 100.0)}},
    }
    s = slam_bench.summarize(by_seed)
    assert set(s) == {"linger"}  # static lacks the baseline in seed 3: no summary for it
    lg = s["linger"]
    assert lg["seeds"] == [3, 4]
    assert lg["ate_cm"] == pytest.approx({"mope": 0.3, "memoryless": 0.4})
    assert lg["ate_ratio"] == pytest.approx(0.75)  # 0.3 / 0.4, not the mean of 0.5 and 1.0
    assert lg["ate_ratio_per_seed"] == pytest.approx([0.5, 1.0])
    assert lg["ghost_diff_db"] == pytest.approx((2.0, math.sqrt(2.0)))
    assert lg["gaussians_ratio"] == pytest.approx(0.85)
    assert lg["time_ratio"] == pytest.approx(1.0)
    assert lg["mope_fps"] == pytest.approx((1000 / 110 + 1000 / 90) / 2)
    text = slam_bench.summary_table(s)
    assert "ratio 0.75 [0.50 1.00]" in text and "+2.00 +- 1.41 dB" in text


def test_summary_without_ghost_metrics_says_so(slam_bench):
    by_seed = {0: {"static": {"mope": _run(0.001, None, 50, 100.0),
                              "memoryless": _run(0.002, None, 50, 100.0)}}}
    s = slam_bench.summarize(by_seed)
    assert s["static"]["ghost_diff_db"] is None and s["static"]["ate_ratio"] == pytest.approx(0.5)
    assert "ghost diff n/a" in slam_bench.summary_table(s)


def test_peers_are_summarised_and_tabled_beside_the_methods(slam_bench):
    peer = {"metrics": {"ate_rmse_m": 0.01}, "timing": {"ms_per_frame": {"total": 5.0}}}
    peer2 = {"metrics": {"ate_rmse_m": 0.03}, "timing": {"ms_per_frame": {"total": 5.0}}}
    by_seed = {
        0: {"static": {"mope": _run(0.002, None, 50, 100.0), "memoryless": _run(0.002, None, 50, 100.0),
                       "cv-fasticp": peer, "cv-fasticp+gt": peer}},
        1: {"static": {"mope": _run(0.002, None, 50, 100.0), "memoryless": _run(0.002, None, 50, 100.0),
                       "cv-fasticp": peer2}},
    }
    s = slam_bench.summarize(by_seed)
    # the mean over the seeds that ran the peer; a peer missing in one seed is left out
    assert s["static"]["peers_ate_cm"] == pytest.approx({"cv-fasticp": 2.0})
    assert "cv-fasticp 2.00" in slam_bench.summary_table(s)
    for r in by_seed[0]["static"].values():
        r["timing"]["ms_per_frame"].setdefault("filter", 1.0)
    rows = slam_bench.table(by_seed[0]).splitlines()
    peer_rows = [r for r in rows if "cv-fasticp" in r]
    assert len(peer_rows) == 2 and all("1.00" in r for r in peer_rows)  # 0.01 m = 1.00 cm


def test_the_oracle_row_is_summarised_against_memoryless(slam_bench):
    oracle = slam_bench.ORACLE
    by_seed = {
        0: {"linger": {"mope": _run(0.003, 25.0, 90, 100.0), "memoryless": _run(0.004, 24.0, 100, 100.0),
                       oracle: _run(0.002, 26.0, 90, 100.0)}},
        1: {"linger": {"mope": _run(0.003, 25.0, 90, 100.0), "memoryless": _run(0.006, 23.0, 100, 100.0),
                       oracle: _run(0.004, 23.5, 90, 100.0)}},
    }
    o = slam_bench.summarize(by_seed)["linger"]["oracle"]
    assert o["ate_cm"] == pytest.approx(0.3) and o["ate_ratio"] == pytest.approx(0.6)  # 0.3 / 0.5
    # +2.0 and +0.5: mean 1.25, sample sd 1.5 / sqrt(2)
    assert o["ghost_diff_db"] == pytest.approx((1.25, 1.5 / math.sqrt(2)))
    text = slam_bench.summary_table(slam_bench.summarize(by_seed))
    assert f"{oracle} ATE 0.30 (ratio 0.60, ghost diff +1.25 +- 1.06 dB)" in text
    for seed in by_seed.values():  # a scene without ghost metrics says so
        seed["linger"][oracle]["metrics"]["ghost_psnr_db"] = None
    assert slam_bench.summarize(by_seed)["linger"]["oracle"]["ghost_diff_db"] is None
    assert f"{oracle} ATE 0.30 (ratio 0.60, ghost diff n/a)" in \
        slam_bench.summary_table(slam_bench.summarize(by_seed))
    del by_seed[1]["linger"][oracle]  # a seed without it: no oracle summary
    assert slam_bench.summarize(by_seed)["linger"]["oracle"] is None
    assert oracle not in slam_bench.summary_table(slam_bench.summarize(by_seed))


def test_the_oracle_config_reads_the_sequence_masks_from_the_first_frame(slam_bench, tmp_path):
    from mope.slam.config import preset_config

    cfg = preset_config("mope", slam_bench.oracle_overrides(tmp_path))
    assert cfg.semantic.kind == "folder" and cfg.semantic.folder == str((tmp_path / "mask").resolve())
    assert cfg.permanence.semantic_needs_motion is False
    assert cfg.ablation.semantic_prior  # the prior the masks replace is on in mope's preset


def test_the_oracle_needs_memoryless_among_the_methods(slam_bench, capsys):
    with pytest.raises(SystemExit):
        slam_bench.main(["--oracle", "--methods", "mope", "--out", "unused"])
    assert "--oracle is summarised against memoryless" in capsys.readouterr().err
