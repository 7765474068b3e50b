"""benchmarks/memory.py's accounting, against values worked out by hand."""

import json

import pytest

from _benchmarks import load_benchmark


@pytest.fixture(scope="module")
def mem_bench():
    return load_benchmark("memory")


def test_keyframe_bytes_follow_the_mapping_resolution(mem_bench):
    from mope.slam.config import SlamConfig

    cfg = SlamConfig()
    cfg.mapping.resolution_scale = 0.5
    # 160 x 120 pixels: rgb + depth + p + beta float32 (24 B) + the bool person mask (1 B)
    assert mem_bench.keyframe_bytes(cfg, 320, 240) == 160 * 120 * 25
    cfg.mapping.resolution_scale = 1.0
    assert mem_bench.keyframe_bytes(cfg, 64, 48) == 64 * 48 * 25
    # compact: rgb uint8 (3 B), depth, p, beta float16 (6 B), the mask (1 B)
    cfg.keyframes.storage = "compact"
    assert mem_bench.keyframe_bytes(cfg, 64, 48) == 64 * 48 * 10
    cfg.mapping.resolution_scale = 0.5
    assert mem_bench.keyframe_bytes(cfg, 640, 480) == 320 * 240 * 10


def test_slope_is_that_of_rss_minus_state_over_the_second_half(mem_bench):
    # first half: a start-up ramp that must not count; second half: rest grows 0.5 MB / frame
    samples = [(i, 100.0 + 10 * i, 1.0) for i in range(10)]
    samples += [(i, 300.0 + 0.5 * i + 0.25 * i, 1.0 + 0.25 * i) for i in range(10, 20)]
    assert mem_bench.slope_per_100(samples) == pytest.approx(50.0)
    flat = [(i, 500.0 + 2.0 * i, 2.0 * i) for i in range(40)]  # RSS grows only with the state
    assert mem_bench.slope_per_100(flat) == pytest.approx(0.0, abs=1e-9)
    assert mem_bench.slope_per_100([(0, 1.0, 0.0)]) is None


def test_table_compares_each_length_with_the_shortest(mem_bench):
    res = {
        60: {"keyframes": 10, "gaussians": 1000, "peak_rss_mb": 800.0, "peak_rss_eval_mb": 805.0,
             "samples": [(0, 700.0, 1.0), (59, 790.0, 10.0)]},
        240: {"keyframes": 40, "gaussians": 4000, "peak_rss_mb": 880.0, "peak_rss_eval_mb": 890.4,
              "samples": [(0, 700.0, 1.0), (120, 820.0, 25.0), (239, 830.0, 40.0)]},
    }
    text = mem_bench.table(res)
    rows = {ln.split()[0]: ln.split() for ln in text.splitlines()[2:4]}
    assert rows["60"][3:] == ["800", "1.00", "10.0", "780", "+0", "805"]
    assert rows["240"][3:] == ["880", "1.10", "40.0", "790", "+10", "890"]
    # second half of the 240-frame run: rest 795 at frame 120, 790 at 239 -> -4.2 MB / 100 frames
    assert "240 frames): RSS - state over its second half -4.2 MB per 100 frames" in text


def test_table_splits_the_state_and_json_drops_the_samples(mem_bench):
    import argparse

    run = {"keyframes": 3, "gaussians": 500, "peak_rss_mb": 900.0, "peak_rss_eval_mb": 910.0,
           "map_mb": 2.5, "keyframes_mb": 5.75, "keyframe_storage": "compact",
           "samples": [(0, 700.0, 1.0), (1, 720.0, 2.0), (2, 745.0, 3.0), (3, 746.0, 8.25)]}
    assert "its state at the last frame: map 2.5 MB, keyframes 5.8 MB (compact)" in \
        mem_bench.table({4: run})
    a = argparse.Namespace(scenario="static", method="mope", width=640, height=480, seed=0,
                           pingpong=60, set=["mapping.iterations=5"])
    doc = mem_bench.record({4: run}, "python benchmarks/memory.py --frames 4", a)["memory"]
    assert doc["command"] == "python benchmarks/memory.py --frames 4"
    assert (doc["width"], doc["pingpong"], doc["overrides"]) == (640, 60, ["mapping.iterations=5"])
    r = doc["runs"]["4"]
    assert "samples" not in r and r["peak_rss_mb"] == 900.0
    # rest = RSS - state per frame: 699, 718, 742, 737.75
    assert (r["rest_first_mb"], r["rest_half_mb"], r["rest_last_mb"], r["rest_max_mb"]) == \
        (699.0, 742.0, 737.75, 742.0)
    assert r["state_mb"] == 8.25


def test_a_stopped_run_is_read_back_from_its_streamed_samples(mem_bench, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    # 3 frames; the last: 2 keyframes, 10000 Gaussians = 0.534 MB of map in a 4.5 MB state
    (run / "memory_samples.tsv").write_text(
        "frame\trss_mb\tstate_mb\tkeyframes\tgaussians\n"
        "0\t800.0\t2.00\t1\t9000\n1\t850.5\t2.00\t1\t9000\n2\t840.0\t4.50\t2\t10000\n")
    (run / "config.json").write_text('{"resolved": {"keyframes": {"storage": "compact"}}}')
    (run / "run.json").write_text(json.dumps({"command": [
        "memory.py", "--child", "D", "O", "--method", "mope", "--width", "640", "--height", "480",
        "--set", "mapping.iterations=3", "eval_every=50"]}))
    r = mem_bench.from_samples(run)
    assert (r.pop("width"), r.pop("height"), r.pop("overrides")) == \
        (640, 480, ["mapping.iterations=3", "eval_every=50"])
    assert (r["frames"], r["keyframes"], r["gaussians"]) == (3, 2, 10000)
    assert r["peak_rss_mb"] == 850.5 and r["peak_rss_eval_mb"] is None and r["stopped_early"]
    assert r["map_mb"] == pytest.approx(10000 * 56 / 2**20)
    assert r["keyframes_mb"] == pytest.approx(4.5 - 10000 * 56 / 2**20)
    assert r["keyframe_storage"] == "compact"
    assert r["samples"][1] == (1, 850.5, 2.0)
    # second half: frames 1, 2 with rest 848.5, 835.5 -> -13 MB per frame
    assert r["rest_slope_mb_per_100"] == pytest.approx(-1300.0)
    assert "   3    2   10000          850" in mem_bench.table({3: r})
    (run / "memory_samples.tsv").write_text("frame\trss_mb\tstate_mb\tkeyframes\tgaussians\n")
    with pytest.raises(SystemExit, match="holds no samples"):
        mem_bench.from_samples(run)


def test_pingpong_plays_the_base_forward_and_back(mem_bench, tmp_path):
    assert [mem_bench.pingpong_index(k, 4) for k in range(10)] == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3]
    assert [mem_bench.pingpong_index(k, 1) for k in range(3)] == [0, 0, 0]

    import numpy as np

    from mope.data.sequence import open_sequence
    from mope.synth import SynthConfig, generate

    base = generate(SynthConfig(out=tmp_path / "base", scenario="static", frames=3, width=32,
                                height=24, progress=False))
    pp = mem_bench.write_pingpong(base, tmp_path / "pp", 5)
    b, s = open_sequence(base), open_sequence(pp)
    assert len(s) == 5
    ts = [s[k].timestamp for k in range(5)]
    assert np.all(np.diff(ts) > 0)  # time runs on
    for k, i in enumerate([0, 1, 2, 1, 0]):
        assert np.array_equal(s[k].rgb, b[i].rgb) and np.array_equal(s[k].depth, b[i].depth)
        assert np.allclose(s[k].pose_c2w, b[i].pose_c2w, atol=1e-6)


def test_plot_writes_an_image_of_every_run(mem_bench, tmp_path):
    import imageio.v3 as iio

    res = {60: {"samples": [(0, 700.0, 1.0), (59, 790.0, 10.0)]},
           240: {"samples": [(0, 700.0, 1.0), (239, 830.0, 40.0)]}}
    png = mem_bench.plot(res, tmp_path / "sub" / "memory.png")
    img = iio.imread(png)
    assert img.shape[:2] == (600, 800) and img.std() > 0  # 8 x 6 in at 100 dpi, not blank
