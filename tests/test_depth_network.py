"""mope.depth.network.DepthNetwork on real ONNX files built at test time: layout, fixed and
dynamic sizes, the normalisation (checked exactly), the output resize, every error; and the
network inside a run (its own timed stage ``depth``)."""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np
import pytest

pytest.importorskip("onnxruntime", reason="onnxruntime is part of the test environment "
                    "(requirements/setup-rest.txt)")

from _depth_models import B, W, Lambda, Linear, LinearNHWC, Positive, export  # noqa: E402
from mope.data import DataError  # noqa: E402
from mope.depth.network import DepthNetwork, dynamic_size  # noqa: E402

MEAN = np.array([0.485, 0.456, 0.406], np.float32)
STD = np.array([0.229, 0.224, 0.225], np.float32)


def _expected(rgb, mean=MEAN, std=STD):
    x = (rgb.astype(np.float64) - mean) / std
    return x @ np.array(W) + B


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
def test_fixed_size_model_gets_the_imagenet_normalised_frame(tmp_path, layout):
    if layout == "NCHW":
        path = export(Linear(), tmp_path / "m.onnx", (1, 3, 24, 32))
    else:
        path = export(LinearNHWC(), tmp_path / "m.onnx", (1, 24, 32, 3))
    net = DepthNetwork(path)
    assert net.layout == layout and net.fixed_hw == (24, 32) and net.input_name == "image"
    rgb = np.random.default_rng(0).random((24, 32, 3), dtype=np.float32)
    y = net.predict(rgb)
    assert y.shape == (24, 32) and y.dtype == np.float32
    np.testing.assert_allclose(y, _expected(rgb), rtol=1e-5, atol=1e-5)
    # the config override of mean / std reaches the input
    mean, std = (0.1, 0.2, 0.3), (0.5, 1.0, 2.0)
    y2 = DepthNetwork(path, mean=mean, std=std).predict(rgb)
    np.testing.assert_allclose(y2, _expected(rgb, np.array(mean), np.array(std)), rtol=1e-5,
                               atol=1e-5)


def test_fixed_size_model_is_fed_its_size_and_output_resized_to_the_frame(tmp_path):
    net = DepthNetwork(export(Linear(), tmp_path / "m.onnx", (1, 3, 24, 32)))
    rgb = np.full((60, 80, 3), (0.2, 0.5, 0.9), np.float32)   # any resize keeps a constant
    assert net.preprocess(rgb).shape == (1, 3, 24, 32)
    y = net.predict(rgb)
    assert y.shape == (60, 80)
    np.testing.assert_allclose(y, _expected(rgb[:1, :1])[0, 0], rtol=1e-5)
    # a horizontal ramp stays a ramp after the network's bilinear output resize
    ramp = np.repeat(np.linspace(0, 1, 80, dtype=np.float32)[None, :, None], 60, 0)
    ramp = np.repeat(ramp, 3, 2)
    yr = net.predict(ramp)
    assert np.all(np.diff(yr[30]) * np.sign(sum(W)) >= -1e-5)


def test_dynamic_model_uses_the_configured_size_rounded_to_the_patch(tmp_path):
    path = export(Linear(), tmp_path / "m.onnx", (1, 3, 28, 28), dynamic=True)
    net = DepthNetwork(path, input_size=28, multiple_of=14)
    assert net.fixed_hw is None
    # shorter side 120 -> 28, longer 160 -> 37.3 -> 42 (nearest multiple of 14)
    assert net.network_size(120, 160) == (28, 42) == dynamic_size(120, 160, 28, 14)
    assert dynamic_size(240, 320, 518, 14) == (518, 686)
    rgb = np.full((120, 160, 3), 0.3, np.float32)
    assert net.preprocess(rgb).shape == (1, 3, 28, 42)
    y = net.predict(rgb)
    assert y.shape == (120, 160)
    np.testing.assert_allclose(y, _expected(rgb[:1, :1])[0, 0], rtol=1e-5)


def test_checksum_is_checked(tmp_path):
    path = export(Linear(), tmp_path / "m.onnx", (1, 3, 24, 32))
    good = hashlib.sha256(path.read_bytes()).hexdigest()
    DepthNetwork(path, sha256=good.upper())
    with pytest.raises(DataError, match=rf"{path}.*sha256.*does not match"):
        DepthNetwork(path, sha256="0" * 64)


def test_missing_file_and_not_onnx(tmp_path):
    with pytest.raises(DataError, match=rf"{tmp_path / 'nope.onnx'}: depth model file not found"):
        DepthNetwork(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is not a protobuf" * 10)
    with pytest.raises(DataError, match=rf"{junk}: not a loadable ONNX model"):
        DepthNetwork(junk)


def test_unexpected_inputs_are_refused(tmp_path):
    rank3 = export(Lambda(lambda x: x.sum(0)), tmp_path / "r3.onnx", (3, 24, 32))
    with pytest.raises(DataError, match=rf"{rank3}: input 'image' has rank 3"):
        DepthNetwork(rank3)
    gray = export(Lambda(lambda x: x[:, 0]), tmp_path / "g.onnx", (1, 1, 24, 32))
    with pytest.raises(DataError, match=rf"{gray}: .*no dimension of 3 channels"):
        DepthNetwork(gray)


def test_bad_outputs_are_refused(tmp_path):
    rgb = np.full((24, 32, 3), 0.5, np.float32)
    two = export(Lambda(lambda x: x[:, :2]), tmp_path / "two.onnx", (1, 3, 24, 32))
    with pytest.raises(DataError, match=rf"{two}: output of shape \(1, 2, 24, 32\)"):
        DepthNetwork(two).predict(rgb)
    half = export(Lambda(lambda x: x[:, 0, :, :16]), tmp_path / "half.onnx", (1, 3, 24, 32))
    with pytest.raises(DataError, match=rf"{half}: output is 16x24 for an input of 32x24"):
        DepthNetwork(half).predict(rgb)
    # half the resolution in both directions is a depth map of the input (resized up)
    down = export(Lambda(lambda x: x[:, :1, ::2, ::2]), tmp_path / "down.onnx", (1, 3, 24, 32))
    assert DepthNetwork(down).predict(rgb).shape == (24, 32)


def test_missing_onnxruntime_names_the_install_line(tmp_path, monkeypatch):
    path = export(Linear(), tmp_path / "m.onnx", (1, 3, 24, 32))
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    with pytest.raises(DataError, match=r"needs onnxruntime: pip install onnxruntime .*\[mono\]"):
        DepthNetwork(path)


def test_a_run_with_a_depth_network_times_its_own_stage(tmp_path):
    """Monocular image folder (no depth at all) + a small network: the run completes, the
    network's time is the ``depth`` stage, ATE is Sim(3)-aligned and the alignment summarised;
    an RGB-D run of the same frames spends nothing in ``depth``."""
    from mope.slam.api import run_slam
    from mope.slam.config import SlamConfig, apply_overrides
    from mope.synth import SynthConfig, generate

    seq = generate(SynthConfig(out=tmp_path / "seq", scenario="static", frames=5, width=64,
                               height=48, seed=0, progress=False))
    model = export(Positive(), tmp_path / "m.onnx", (1, 3, 28, 28), dynamic=True)
    fast = {"semantic.kind": "none", "mapping.first_iterations": 5, "mapping.iterations": 2,
            "mapping.final_max_iterations": 2, "mono.input_size": 28, "mono.threads": 1}
    cfg = apply_overrides(SlamConfig(depth_model=str(model), depth_source="sensor"), fast)
    res = run_slam(seq, tmp_path / "run", cfg, progress=False)
    t = json.loads((tmp_path / "run" / "timing.json").read_text())
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert t["ms_per_frame"]["depth"] > 0 and m["completed"]
    assert m["ate_align"] == "sim3" and m["depth_alignment"]["frames"] == 5
    assert m["depth_alignment"]["network"] == str(model)
    cfgj = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfgj["resolved"]["mono"]["tracking_depth_weight"] == 0.0  # the tracker's weight
    # first frame: t = 0 and s gives the median depth depth_scale = 2 m (1 / D = s * pred)
    from mope.data import open_sequence

    pred0 = DepthNetwork(model, input_size=28).predict(open_sequence(seq)[0].rgb)
    s0, t0 = m["depth_alignment"]["first"]
    assert t0 == 0.0 and s0 == pytest.approx(1 / (2.0 * float(np.median(pred0))), rel=1e-5)
    assert res["timing"]["ms_per_frame"]["depth"] == t["ms_per_frame"]["depth"]
    # frames.csv holds each frame's (s, t) of metrics.json and its depth stage time
    from mope.slam.outputs import read_frame_log

    rows = read_frame_log(tmp_path / "run" / "frames.csv")
    assert [float(r["depth_s"]) for r in rows] == pytest.approx(m["depth_alignment"]["s"], rel=1e-5)
    assert [float(r["depth_t"]) for r in rows] == pytest.approx(m["depth_alignment"]["t"],
                                                                rel=1e-5, abs=1e-9)
    assert all(float(r["depth_ms"]) > 0 for r in rows)
    rgbd = run_slam(seq, tmp_path / "rgbd", apply_overrides(SlamConfig(), fast), progress=False)
    assert rgbd["timing"]["ms_per_frame"]["depth"] == 0.0
    assert rgbd["metrics"]["ate_align"] == "se3" and "depth_alignment" not in rgbd["metrics"]


def test_an_image_folder_without_depth_runs_with_a_network_and_is_refused_without(tmp_path):
    import shutil

    from mope.slam.api import run_slam
    from mope.slam.config import SlamConfig, apply_overrides
    from mope.synth import SynthConfig, generate

    seq = generate(SynthConfig(out=tmp_path / "seq", scenario="static", frames=3, width=64,
                               height=48, seed=0, progress=False))
    folder = tmp_path / "images"
    folder.mkdir()
    for i, p in enumerate(sorted((seq / "rgb").iterdir())):
        shutil.copy(p, folder / f"{i:04d}.png")
    shutil.copy(seq / "intrinsics.txt", folder / "intrinsics.txt")
    fast = {"semantic.kind": "none", "mapping.first_iterations": 5, "mapping.iterations": 2,
            "mapping.final_max_iterations": 2}
    with pytest.raises(ValueError, match="--depth-model FILE.onnx"):
        run_slam(folder, tmp_path / "no", apply_overrides(SlamConfig(), fast), progress=False)
    model = export(Positive(), tmp_path / "m.onnx", (1, 3, 24, 32))   # fixed size
    res = run_slam(folder, tmp_path / "run", apply_overrides(
        SlamConfig(depth_model=str(model)), {**fast, "mono.threads": 1}), progress=False)
    assert res["metrics"]["completed"] and res["metrics"]["ate_error"] == "no ground truth"
    assert res["metrics"]["depth_alignment"]["frames"] == 3


def test_a_video_runs_with_a_network(tmp_path):
    """A phone video (here an MJPG .avi with its intrinsics beside it) and a depth network: the
    frames come from the video, the depth from the network, every frame aligned and timed."""
    import cv2

    from mope.slam.api import run_slam
    from mope.slam.config import SlamConfig, apply_overrides
    from mope.synth import SynthConfig, generate

    seq = generate(SynthConfig(out=tmp_path / "seq", scenario="static", frames=4, width=64,
                               height=48, seed=0, progress=False))
    video = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    assert wr.isOpened()
    for p in sorted((seq / "rgb").iterdir()):
        wr.write(cv2.imread(str(p)))
    wr.release()
    (tmp_path / "clip.avi.intrinsics.txt").write_text((seq / "intrinsics.txt").read_text())
    model = export(Positive(), tmp_path / "m.onnx", (1, 3, 24, 32))
    fast = {"semantic.kind": "none", "mapping.first_iterations": 5, "mapping.iterations": 2,
            "mapping.final_max_iterations": 2, "mono.threads": 1}
    res = run_slam(video, tmp_path / "run", apply_overrides(SlamConfig(depth_model=str(model)),
                                                            fast), progress=False)
    m, t = res["metrics"], res["timing"]
    assert m["completed"] and m["frames"] == 4 and m["ate_error"] == "no ground truth"
    assert m["depth_alignment"]["frames"] == 4 and m["depth_alignment"]["fallback_frames"] == 0
    assert m["depth_alignment"]["network_ms_mean"] > 0 and t["ms_per_frame"]["depth"] > 0
    assert len([ln for ln in (tmp_path / "run" / "traj_est.txt").read_text().splitlines()
                if not ln.startswith("#")]) == 4
