"""End-to-end: run_slam / mope run on tiny synthetic sequences (mope.synth), outputs and errors."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from mope.slam.api import run_slam
from mope.slam.config import SlamConfig, apply_overrides, load_config, preset_config

# small and fast: a few mapping iterations, no person segmenter (tested with it in one run)
FAST = {"semantic.kind": "none", "mapping.first_iterations": 30, "mapping.iterations": 8,
        "mapping.final_max_iterations": 20, "eval_every": 3}


def _synth(folder: Path, scenario: str, frames: int, w: int = 160, h: int = 120) -> Path:
    from mope.synth import SynthConfig, generate

    generate(SynthConfig(out=folder, scenario=scenario, frames=frames, width=w, height=h, seed=1,
                         progress=False))
    return folder


@pytest.fixture(scope="module")
def static_seq(tmp_path_factory):
    return _synth(tmp_path_factory.mktemp("static"), "static", 8)


@pytest.fixture(scope="module")
def dynamic_seq(tmp_path_factory):
    return _synth(tmp_path_factory.mktemp("sg"), "stop_and_go", 8)


def test_run_static_writes_everything(static_seq, tmp_path):
    from mope.data.io import read_tum_trajectory
    from mope.slam.gaussians import GaussianMap

    out = tmp_path / "run"
    seen = {}
    res = run_slam(static_seq, out, apply_overrides(SlamConfig(), FAST), progress=False,
                   on_frame=lambda i, r: seen.__setitem__(i, r))
    for name in ("config.json", "traj_est.txt", "frames.csv", "map.ply", "metrics.json",
                 "timing.json"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    t = json.loads((out / "timing.json").read_text())
    for key in ("ate_rmse_m", "ghost_psnr_db", "bg_psnr_db", "num_gaussians", "psnr_db", "ssim",
                "lpips", "bg_mae", "tail_bg_psnr_db", "tail_bg_mae"):
        assert key in m, key
    assert set(t["ms_per_frame"]) >= {"uncertainty", "filter", "tracking", "mapping", "total"}
    assert t["peak_rss_mb"] > 0 and t["frames"] == 8 and t["num_gaussians"] == m["num_gaussians"]
    # CPU time of all threads: some work per frame, and no more than every core busy for the
    # frame's wall time (a physical bound that load on the machine cannot break: load only adds
    # wall time; a sum over a wider span than the timed one, or ms for s, breaks it)
    ms = t["ms_per_frame"]["total"]
    assert 0 < t["cpu_ms_per_frame"] <= (os.cpu_count() or 1) * ms * 1.05 + 1.0
    assert m["completed"] and m["ate_align"] == "se3"
    # sane tracking: a few cm at most on 8 static frames at 160x120 (the camera moves ~7 cm)
    assert m["ate_rmse_m"] is not None and m["ate_rmse_m"] < 0.05
    assert m["psnr_db"] > 12
    if m["lpips"] is None:
        assert m["lpips_unavailable"]
    ts, poses = read_tum_trajectory(out / "traj_est.txt")
    assert len(ts) == 8 and np.allclose(poses[0], np.eye(4), atol=1e-6)
    rec = json.loads((out / "config.json").read_text())
    assert rec["preset"] == "mope" and rec["resolved"]["permanence"]["memoryless"] is False
    assert len(GaussianMap.from_ply(out / "map.ply")) == m["num_gaussians"]
    imgs = {p.name.split("_")[0] for p in (out / "images").iterdir()}
    assert {"posterior", "uncertainty", "render", "trajectory.png"} <= imgs
    assert res["metrics"]["ate_rmse_m"] == m["ate_rmse_m"]
    _check_frame_log(out, seen, ts, m, t)


def _check_frame_log(out: Path, seen: dict, ts, m: dict, t: dict) -> None:
    """frames.csv: one row per frame, as the run's FrameResults say, and its columns agree with
    the trajectory, metrics.json and timing.json."""
    from mope.slam.outputs import FRAME_LOG_COLUMNS, read_frame_log

    rows = read_frame_log(out / "frames.csv")
    assert tuple(rows[0]) == FRAME_LOG_COLUMNS
    assert [int(r["frame"]) for r in rows] == sorted(seen) == list(range(len(ts)))
    assert np.allclose([float(r["timestamp"]) for r in rows], ts, atol=1e-6)
    assert rows[0]["state"] == "first" and {r["state"] for r in rows[1:]} <= {"ok", "suspect"}
    assert sum(int(r["keyframe"]) for r in rows) == m["keyframes"] and rows[0]["keyframe"] == "1"
    for r in rows[1:]:
        res = seen[int(r["frame"])]
        assert float(r["residual"]) == pytest.approx(res.info["residual"], rel=1e-5)
        assert int(r["iterations"]) == res.info["iterations"] > 0
        a, b = res.info["exposure"]
        assert (float(r["exposure_a"]), float(r["exposure_b"])) == pytest.approx((a, b), abs=1e-5)
        assert 0 <= float(r["jump_cm"]) < 5 and int(r["gaussians"]) > 0
        assert r["depth_s"] == "" and r["keyframe_reason"] == res.info["keyframe_reason"]
    # timing.json's ms per frame is the mean of the rows' (6 significant digits each)
    for stage in ("tracking", "mapping", "total"):
        mean = np.mean([float(r[f"{stage}_ms"]) for r in rows])
        assert mean == pytest.approx(t["ms_per_frame"][stage], rel=1e-4)


def test_person_prior_coverage_is_logged_per_frame_and_counted(dynamic_seq, tmp_path):
    """With the ground-truth masks as the person prior, frames.csv's person_fraction is each
    mask's share of the frame and metrics.json counts the frames it marked someone on."""
    import imageio.v3 as iio

    from mope.slam.outputs import read_frame_log

    masks = sorted((dynamic_seq / "mask").glob("*.png"))
    share = [float((iio.imread(f) > 127).mean()) for f in masks]
    assert 0 < sum(x > 0 for x in share) < len(share)  # someone in view on some frames only
    cfg = apply_overrides(SlamConfig(), {**FAST, "semantic.kind": "folder",
                                         "semantic.folder": str(dynamic_seq / "mask")})
    m = run_slam(dynamic_seq, tmp_path / "run", cfg, progress=False)["metrics"]
    rows = read_frame_log(tmp_path / "run" / "frames.csv")
    assert [float(r["person_fraction"]) for r in rows] == pytest.approx(share, abs=1e-6)
    assert m["person_prior_frames"] == {"ran": len(masks), "marked": sum(x > 0 for x in share)}
    off = run_slam(dynamic_seq, tmp_path / "off", apply_overrides(SlamConfig(), FAST),
                   progress=False)["metrics"]
    assert "person_prior_frames" not in off and off["person_prior"] == "off"
    assert {r["person_fraction"] for r in read_frame_log(tmp_path / "off" / "frames.csv")} == {""}


def test_run_dynamic_both_methods_ghost_metrics(dynamic_seq, tmp_path):
    """stop_and_go has masks and clean backgrounds: ghost and background metrics are computed;
    the memoryless run is the WildGS-SLAM-like baseline (p_t = m_t, no gate)."""
    out = {}
    for method in ("mope", "memoryless"):
        cfg = preset_config(method,
                            {**FAST, "semantic.kind": "mediapipe" if method == "mope" else "none"})
        out[method] = run_slam(dynamic_seq, tmp_path / method, cfg, progress=False)["metrics"]
        m = out[method]
        assert m["bg_psnr_db"] is not None and m["ghost_psnr_db"] is not None, m
        assert m["ghost_pixels"] > 0
    c = json.loads((tmp_path / "memoryless" / "config.json").read_text())
    assert c["preset"] == "memoryless" and c["overrides"] == {**FAST, "semantic.kind": "none"}
    assert c["resolved"]["permanence"]["memoryless"] is True
    assert c["resolved"]["ablation"]["insertion_gating"] is False
    assert load_config(tmp_path / "memoryless" / "config.json") == cfg  # reusable as it ran


def test_monocular_is_refused(tmp_path):
    import imageio.v3 as iio

    folder = tmp_path / "mono"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        iio.imwrite(folder / f"{i:04d}.png", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    (folder / "intrinsics.txt").write_text("50 50 32 24 64 48\n")
    with pytest.raises(ValueError, match="needs a depth prior"):
        run_slam(folder, tmp_path / "out", SlamConfig(), progress=False)
    from mope.slam.cli import run_main

    assert run_main(["--data", str(folder), "--out", str(tmp_path / "o2")]) == 2


def test_interrupted_run_keeps_trajectory(static_seq, tmp_path):
    out = tmp_path / "int"

    def stop(i, res):
        if i == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_slam(static_seq, out, apply_overrides(SlamConfig(), FAST), progress=False,
                 on_frame=stop)
    lines = [ln for ln in (out / "traj_est.txt").read_text().splitlines()
             if not ln.startswith("#")]
    assert len(lines) == 3
    t = json.loads((out / "timing.json").read_text())
    assert t["completed"] is False and t["frames"] == 3
    m = json.loads((out / "metrics.json").read_text())
    assert m["completed"] is False


def test_cli_run_and_bad_key(static_seq, tmp_path, capsys):
    from mope.slam.cli import run_main

    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"mapping": {"bogus": 1}}))
    assert run_main(["--data", str(static_seq), "--out", str(tmp_path / "x"),
                     "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "mapping.bogus" in err and "iterations" in err
    assert run_main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "y")]) == 2


def test_uncertainty_model_trains_on_every_tracked_frame(static_seq):
    """mapping.frame_uncertainty_steps Adam steps per tracked frame (also between keyframes);
    0 trains on keyframes only."""
    from mope.slam.api import open_for_slam
    from mope.slam.system import System

    for steps in (2, 0):
        cfg = apply_overrides(SlamConfig(), {**FAST, "mapping.frame_uncertainty_steps": steps})
        seq = open_for_slam(static_seq, cfg)
        system = System(cfg, seq.intrinsics)
        seen = []
        for i in range(4):
            before = system.uncertainty.steps
            res = system.process(seq[i])
            seen.append((res.is_keyframe, res.lost, system.uncertainty.steps - before))
        tracked_non_kf = [d for kf, lost, d in seen[1:] if not kf and not lost]
        assert tracked_non_kf, seen
        assert all(d == steps for d in tracked_non_kf), seen


@pytest.mark.parametrize("support_alpha,track_scale", [(0.9, 1.0), (0.0, 1.0), (0.9, None)])
def test_uncertainty_evidence_counts_only_where_the_map_renders(static_seq, support_alpha,
                                                                track_scale):
    """m_t = d_unc only where the map rendered at the predicted pose is opaque
    (permanence.unc_support_alpha); 0 restores the paper's form. Read off the memoryless system,
    whose posterior is its measurement, with the uncertainty model pinned at beta = 3
    (d_unc = 1 - 0.5 / 9 everywhere). With full-resolution tracking the support is the
    full-resolution render's alpha; by default (tracking at the map's resolution) it is the
    map-resolution render's alpha, bilinearly upsampled."""
    import torch.nn.functional as F

    from mope.slam.api import open_for_slam
    from mope.slam.system import System

    cfg = preset_config("memoryless",
                        {**FAST, "permanence.unc_support_alpha": support_alpha,
                           "tracking.resolution_scale": track_scale})
    seq = open_for_slam(static_seq, cfg)
    system = System(cfg, seq.intrinsics)
    system.process(seq[0])
    dev = system.device
    system.uncertainty.predict = lambda feats, hw: torch.full(hw, 3.0, device=dev)
    alpha = system.render(system.motion.predict().numpy(),
                          full_resolution=track_scale == 1.0).alpha
    if track_scale is None:
        assert alpha.shape == system.cam.map.hw and system.cam.track.hw == system.cam.map.hw
        alpha = F.interpolate(alpha[None, None], size=system.cam.input.hw, mode="bilinear",
                              align_corners=False)[0, 0]
    unmapped = (alpha <= 0.9).cpu()
    p = system.process(seq[1]).p.cpu()
    assert 0 < int(unmapped.sum()) < unmapped.numel() // 2
    d_unc = 1 - 0.5 / 9
    assert torch.allclose(p[~unmapped], torch.tensor(d_unc), atol=1e-6)
    want = 0.0 if support_alpha > 0 else d_unc
    assert torch.allclose(p[unmapped], torch.tensor(want), atol=1e-6)


def test_semantic_every_runs_the_person_prior_on_every_kth_frame(static_seq):
    from mope.slam.api import open_for_slam
    from mope.slam.system import System
    from mope.uncertainty import SemanticConfig

    class Counting:
        def __init__(self):
            self.frames = []

        def person_probability(self, rgb, frame_index=None, name=None):
            self.frames.append(frame_index)
            return np.zeros(rgb.shape[:2], np.float32)

        def close(self):
            pass

    cfg = apply_overrides(SlamConfig(), {**FAST, "semantic.every": 3})
    seq = open_for_slam(static_seq, cfg)
    system = System(cfg, seq.intrinsics)
    system.semantic = Counting()
    for i in range(7):
        system.process(seq[i])
    assert system.semantic.frames == [seq[0].index, seq[3].index, seq[6].index]
    with pytest.raises(ValueError, match="every"):
        SemanticConfig(every=0)


@pytest.mark.parametrize("ahead", [8, 0])
def test_person_prior_prefetch_runs_in_order_during_mapping_and_feeds_the_right_frame(static_seq,
                                                                                     ahead):
    """semantic.prefetch_frames: the priors of the next frames are computed on the worker thread
    only while a keyframe is mapped (or in line when a frame needs one the worker has not
    reached); each due frame (semantic.every = 2) is computed exactly once and in order; and
    frame t's filter gets frame t's prior: the stub returns q = index / 10, so d_sem is known.
    With 0 every call runs in line."""
    import threading

    from mope.permanence import semantic_evidence
    from mope.slam.api import open_for_slam
    from mope.slam.system import System

    cfg = apply_overrides(SlamConfig(), {**FAST, "semantic.every": 2,
                                         "semantic.prefetch_frames": ahead})
    seq = open_for_slam(static_seq, cfg)
    system = System(cfg, seq.intrinsics)
    calls, used, mapping = [], [], [False]
    main = threading.current_thread().name

    class Stub:
        closed = False

        def person_probability(self, rgb, frame_index=None, name=None):
            gate_open = system.prefetch is not None and system.prefetch._open
            calls.append((frame_index, threading.current_thread().name, mapping[0], gate_open))
            return np.full(np.shape(rgb)[:2], frame_index / 10, np.float32)

        def close(self):
            Stub.closed = True

    system.semantic = Stub()
    semantic, map_keyframe = system._semantic, system.mapper.map_keyframe
    system._semantic = lambda frame: used.append((frame.index, semantic(frame))) or used[-1][1]

    def flagged(*a, **k):
        mapping[0] = True
        try:
            return map_keyframe(*a, **k)
        finally:
            mapping[0] = False

    system.mapper.map_keyframe = flagged
    n = len(seq)
    frames = [seq[i] for i in range(n)]
    for i in range(n):
        system.process(frames[i], upcoming=frames[i + 1:])
    due = [i for i in range(n) if i % 2 == 0]
    assert [c[0] for c in calls] == [seq[i].index for i in due]
    on_worker = [c for c in calls if c[1] != main]
    # the gate opens only around map_keyframe (set just before the flag, so check both)
    assert all(c[1] == "mope-prefetch" and c[3] for c in on_worker)
    assert all(not c[2] for c in calls if c[1] == main)
    if ahead:  # frame 0 is a keyframe: its mapping computes the next due frames' priors
        pf = system.prefetch
        assert pf.ahead >= 1 and pf.ahead + pf.waited == len(on_worker)
        assert pf.in_line + pf.ahead + pf.waited == len(due)
    else:
        assert not on_worker and system.prefetch is None
    pc = system.cfg.permanence
    for i, (index, (d_sem, m_sem)) in enumerate(used):
        assert index == seq[i].index
        if i % 2:
            assert d_sem is None and m_sem is None
        else:
            want = semantic_evidence(torch.full(system.cam.input.hw, index / 10), pc.sem_floor,
                                     pc.sem_threshold)
            assert torch.equal(d_sem.cpu(), want) and bool(m_sem.any()) == (index / 10 > 0.5)
    system.close()
    assert Stub.closed and system.prefetch is None
    system.close()  # idempotent


def test_run_keeps_the_frames_before_an_unreadable_one(static_seq, tmp_path):
    """With a person prior run_slam reads semantic.prefetch_frames ahead (a folder prior on the
    sequence's masks here), so frame 4 is read while frame 0 runs; the unreadable frame still
    stops the run at that frame, with the frames before it processed and kept, and an error
    that names the file."""
    import shutil

    from mope.data import DataError

    data = tmp_path / "seq"
    shutil.copytree(static_seq, data)
    bad = sorted((data / "rgb").glob("*.png"))[4]
    bad.write_bytes(b"not a png")
    out = tmp_path / "run"
    cfg = apply_overrides(SlamConfig(), {**FAST, "semantic.kind": "folder",
                                         "semantic.folder": str(data / "mask")})
    assert cfg.semantic.prefetch_frames >= 4
    with pytest.raises(DataError, match=bad.name):
        run_slam(data, out, cfg, progress=False)
    lines = [ln for ln in (out / "traj_est.txt").read_text().splitlines()
             if not ln.startswith("#")]
    assert len(lines) == 4
    assert json.loads((out / "timing.json").read_text())["frames"] == 4


def test_frame_aligns_to_its_own_map_without_bias(tmp_path):
    """Frame 0 tracked against the map built from it must come back at the identity. The
    tracker works at the map's resolution by default (tracking.resolution_scale = None): at
    320x240 with a half-resolution map, full-resolution tracking is pulled ~8 mm / 0.13 deg
    along the translation/rotation ambiguity by the blurrier render, and that offset is what
    frame-to-model tracking accumulates as drift."""
    from mope.slam.api import open_for_slam
    from mope.slam.gaussians import render_map
    from mope.slam.system import System, _resize, _resize_depth

    seq_dir = _synth(tmp_path / "seq", "static", 2, 320, 240)
    cfg = apply_overrides(SlamConfig(), FAST)
    seq = open_for_slam(seq_dir, cfg)
    system = System(cfg, seq.intrinsics)
    assert system.cam.track.hw == system.cam.map.hw == (120, 160)
    system.process(seq[0])
    rgb, depth = system._read(seq[0])
    rgb, depth = _resize(rgb, system.cam.track.hw), _resize_depth(depth, system.cam.track.hw)
    eye = torch.eye(4, dtype=torch.float64, device=system.device)
    with torch.no_grad():
        r = render_map(system.map, eye, system.cam.track.K, 160, 120, system.backend)
    res = system.tracker.track(rgb, depth, torch.ones_like(depth), r.color, r.depth, r.alpha,
                               system.cam.track.K, eye)
    T = res.pose_c2w.cpu().numpy()
    angle = np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))
    assert not res.lost
    assert np.linalg.norm(T[:3, 3]) < 3e-3 and angle < 0.05, (T[:3, 3], angle)


def test_resolution_scales_are_validated(static_seq):
    from mope.slam.api import open_for_slam
    from mope.slam.system import System

    seq = open_for_slam(static_seq, SlamConfig())
    for key in ("tracking.resolution_scale", "mapping.resolution_scale"):
        for bad in (1.5, 0.0, 0.02):  # 0.02 of 160x120 is 3x2 pixels
            with pytest.raises(ValueError, match=key.replace(".", r"\.")):
                System(apply_overrides(SlamConfig(), {**FAST, key: bad}), seq.intrinsics)


def test_warm_up_runs_each_config_on_the_first_frames(static_seq, tmp_path):
    from mope.slam.api import warm_up

    cfgs = [preset_config(m, FAST) for m in ("mope", "memoryless")]
    warm_up(static_seq, tmp_path / "w", cfgs, frames=3)
    for i, method in enumerate(("mope", "memoryless")):
        t = json.loads((tmp_path / "w" / str(i) / "timing.json").read_text())
        c = json.loads((tmp_path / "w" / str(i) / "config.json").read_text())
        assert t["frames"] == 3 and t["completed"] and c["preset"] == method
    warm_up(static_seq, tmp_path / "none", cfgs, frames=0)
    assert not (tmp_path / "none").exists()


def test_two_runs_of_one_seed_are_identical(tmp_path):
    """Same data, same config, same result to the bit, with the threads torch uses: trajectory
    and map. At 320x240 the uncertainty regulariser sees ~300 cells, where its former gather
    backward summed in a thread-timing order and the two maps differed from the first keyframe
    on (160x120 was too small to show it)."""
    seq = _synth(tmp_path / "seq", "static", 4, 320, 240)
    outs = [tmp_path / f"run{i}" for i in (0, 1)]
    for out in outs:
        run_slam(seq, out, apply_overrides(SlamConfig(), FAST), progress=False)
    for name in ("traj_est.txt", "map.ply"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes(), name


def test_a_crowd_entering_close_does_not_drag_the_pose(tmp_path):
    """Regression (crowd, 320x240, seed 0, default config): at frames 10-12 people enter close
    to the camera, covering 9-17 % of the image before the posterior holds them. With the Huber
    kernel their residuals kept a linear pull and the tracked pose went 10 cm off at frame 11
    (then 20 cm at frame 12, lost). The redescending Cauchy kernel (the default) keeps every
    frame within 1.5 cm of the ground truth, relative to frame 0 (no alignment: 14 frames).
    This test fails with tracking.robust_kernel=huber, tracking.robust_scale=1.5 (19.6 cm)."""
    from mope.slam.api import open_for_slam
    from mope.slam.system import System
    from mope.synth import SynthConfig, generate

    data = tmp_path / "crowd"
    generate(SynthConfig(out=data, scenario="crowd", frames=60, width=320, height=240, seed=0,
                         progress=False))
    cfg = apply_overrides(SlamConfig(), {"max_frames": 14})
    seq = open_for_slam(data, cfg)
    system = System(cfg, seq.intrinsics)
    errs = []
    try:
        for i in range(len(seq)):
            f = seq[i]
            res = system.process(f)
            if i == 0:
                E0, G0 = np.linalg.inv(res.pose_c2w), np.linalg.inv(f.pose_c2w)
            errs.append(np.linalg.norm((E0 @ res.pose_c2w)[:3, 3] - (G0 @ f.pose_c2w)[:3, 3]))
    finally:
        system.close()
    assert len(errs) == 14
    assert max(errs) < 0.015, np.round(np.array(errs) * 100, 2)


@pytest.mark.parametrize("defer", [True, False])
def test_a_frame_whose_residual_stays_high_is_not_made_a_keyframe(static_seq, defer,
                                                                   monkeypatch):
    """With a keyframe on every frame (max_interval 1), a frame whose tracking stays flagged
    high-residual through the retry is skipped as a keyframe (keyframes.defer_suspect), but at
    most max_interval (here 1) of them in a row: suspect frames 2-5 give keyframes at 3 and 5."""
    import mope.slam.tracker as tracker_mod
    from mope.slam.api import open_for_slam
    from mope.slam.system import System

    cfg = apply_overrides(SlamConfig(), {**FAST, "keyframes.max_interval": 1,
                                         "keyframes.defer_suspect": defer})
    seq = open_for_slam(static_seq, cfg)
    system = System(cfg, seq.intrinsics)
    real_track = tracker_mod.Tracker.track
    calls = []

    def flag_frames_2_to_5(self, *args):
        res = real_track(self, *args)
        calls.append(system.frames)
        if 2 <= system.frames <= 5:
            res.high_residual, res.reason = True, "forced high residual"
        return res

    monkeypatch.setattr(tracker_mod.Tracker, "track", flag_frames_2_to_5)
    try:
        res = [system.process(seq[i]) for i in range(7)]
    finally:
        system.close()
    assert all(calls.count(i) == 2 for i in range(2, 6))  # each was retried from the last pose
    assert calls.count(6) == 1
    assert [r.is_keyframe for r in res] == ([True, True, False, True, False, True, True] if defer
                                            else [True] * 7)
    assert [("suspect" in r.info["keyframe_reason"]) for r in res] == \
        [False, False, defer, False, defer, False, False]


def test_demo_prints_the_table_and_regenerates_data_made_with_other_arguments(tmp_path, capsys,
                                                                             monkeypatch):
    """``mope demo`` end to end at a tiny size: both methods run, the table and summary.json
    hold both rows; a second call with the same arguments reuses the sequence, one with another
    size makes it anew (an old default's data is not silently reused)."""
    import mope.synth as synth
    from mope.slam.cli import demo_main

    out = tmp_path / "demo"
    args = ["--out", str(out), "--frames", "6", "--width", "96", "--height", "72",
            "--warmup-frames", "0", "--no-progress"]
    assert demo_main(args) == 0
    text = capsys.readouterr().out
    assert "mope " in text and "memoryless" in text and "ghost PSNR" in text
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"mope", "memoryless"}
    for row in summary.values():
        assert row["metrics"]["ate_rmse_m"] is not None and row["metrics"]["num_gaussians"] > 0
    made = []
    real = synth.generate
    monkeypatch.setattr(synth, "generate", lambda cfg: made.append(cfg) or real(cfg))
    assert demo_main(args) == 0
    assert made == []
    assert demo_main(args[:6] + ["--height", "64", "--warmup-frames", "0", "--no-progress"]) == 0
    assert len(made) == 1 and made[0].height == 64
    assert json.loads((out / "data" / "meta.json").read_text())["height"] == 64
    # a data folder the generator did not make (say a real sequence) is never overwritten
    mine = tmp_path / "mine"
    (mine / "data").mkdir(parents=True)
    (mine / "data" / "rgb.txt").write_text("# my own sequence\n")
    assert demo_main(["--out", str(mine), "--no-progress"]) == 2
    assert "did not generate" in capsys.readouterr().err
    assert (mine / "data" / "rgb.txt").read_text() == "# my own sequence\n" and made[1:] == []


def test_metrics_are_scored_frame_by_frame_at_the_estimated_poses(dynamic_seq, tmp_path):
    """compute_metrics scores one frame at a time (renders at the estimated poses, the covered
    surface from the true background and poses); its background and ghost numbers must equal a
    direct computation (a set of voxels, pooled errors) on the same renders."""
    import math
    from types import SimpleNamespace

    from mope.data.sequence import open_sequence
    from mope.slam.outputs import compute_metrics
    from mope.slam.result import RunResult

    seq = open_sequence(dynamic_seq)
    n = len(seq)
    frames = [seq[i] for i in range(n)]
    K = seq.intrinsics.K
    rng = np.random.default_rng(0)
    # a render per frame: its clean background plus noise that differs per frame, so every
    # metric depends on which frame was rendered for which position
    renders = [np.clip(f.extras["background_rgb"] + rng.normal(0, 0.02 * (1 + i), f.rgb.shape),
                       0, 1).astype(np.float64) for i, f in enumerate(frames)]
    # estimated poses 5 cm off the truth: the map is rendered at these, never at the truth
    est = {}
    for i, f in enumerate(frames):
        T = f.pose_c2w.copy()
        T[0, 3] += 0.05
        est[i] = T
    by_pose = {est[i].tobytes(): r for i, r in enumerate(renders)}

    class FakeMap:  # the final map: its size and renders looked up by pose
        def __len__(self):
            return 5

        def render(self, pose):
            return SimpleNamespace(color=torch.from_numpy(by_pose[np.asarray(pose).tobytes()]))

    gt = {i: f.pose_c2w for i, f in enumerate(frames)}
    ts = {i: f.timestamp for i, f in enumerate(frames)}
    result = RunResult(preset="mope", estimated=est, timestamps=ts, ground_truth=gt,
                       final_map=FakeMap(), keyframe_positions=(4,), lost_frames=0,
                       mapping_stats={}, stage_ms={}, cpu_ms=0.0, device=torch.device("cpu"))
    (tmp_path / "images").mkdir()
    cfg = apply_overrides(SlamConfig(), {"eval_every": 3})
    m = compute_metrics(result, seq, tmp_path, cfg, [0, n - 1])
    assert (m["num_gaussians"], m["frames"], m["keyframes"]) == (5, n, 1)
    pos = sorted({0, 3, 6, 4, n - 1})  # every 3rd, the keyframe, the sampled frames
    assert m["render_frames"] == len(pos)

    def voxels(f):  # (H, W, 3) int voxel index of each pixel's true background point
        d = f.extras["background_depth"].astype(np.float64)
        v, u = np.mgrid[0:d.shape[0], 0:d.shape[1]] + 0.5
        X = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)
        P = X @ f.pose_c2w[:3, :3].T + f.pose_c2w[:3, 3]
        return np.floor(P / 0.02).astype(np.int64), d > 0

    covered = set()
    for i in pos:
        vox, ok = voxels(frames[i])
        covered |= set(map(tuple, vox[ok & frames[i].dynamic_mask]))
    se = count = 0
    bg_psnr = []
    for i in pos:
        f, r = frames[i], renders[i]
        vox, ok = voxels(f)
        cov = np.array([[ok[y, x] and tuple(vox[y, x]) in covered for x in range(vox.shape[1])]
                        for y in range(vox.shape[0])])
        se += float(((r - f.extras["background_rgb"]) ** 2)[cov].sum())
        count += int(cov.sum())
        bg = ~f.dynamic_mask
        bg_psnr.append(-10 * math.log10(float(((r - f.rgb) ** 2)[bg].mean())))
    assert count > 0
    assert m["ghost_pixels"] == count
    assert m["ghost_psnr_db"] == pytest.approx(-10 * math.log10(se / (3 * count)), rel=1e-9)
    assert m["bg_psnr_db"] == pytest.approx(np.mean(bg_psnr), rel=1e-9)
    assert m["tail_bg_psnr_db"] == pytest.approx(np.mean(bg_psnr[-2:]), rel=1e-9)  # ceil(5 / 4)
    assert (tmp_path / "images" / f"render_{n - 1:05d}.png").is_file()
    # the panels `mope eval images --run-dir` scores: exactly the 8-bit render and input (the
    # pixels the halves of the untitled side-by-side image held before it had a title)
    import imageio.v3 as iio

    def u8(x):
        return np.clip(np.rint(np.asarray(x, np.float32) * 255), 0, 255).astype(np.uint8)

    for i in (0, n - 1):
        panels = tmp_path / "images" / "panels"
        assert np.array_equal(iio.imread(panels / f"render_{i:05d}.png"), u8(renders[i]))
        assert np.array_equal(iio.imread(panels / f"input_{i:05d}.png"), u8(frames[i].rgb))
    assert sorted(p.name for p in (tmp_path / "images" / "panels").iterdir()) == sorted(
        f"{k}_{i:05d}.png" for k in ("input", "render") for i in (0, n - 1))


def test_run_result_is_a_fixed_record_of_the_system(static_seq):
    """RunResult.from_system copies what evaluation reads when the loop ends (later changes to
    the system do not reach it) and its map renders exactly as the system's own render."""
    from mope.slam.api import open_for_slam
    from mope.slam.result import RunResult
    from mope.slam.system import System

    cfg = apply_overrides(SlamConfig(), FAST)
    seq = open_for_slam(static_seq, cfg)
    system = System(cfg, seq.intrinsics)
    est, ts, gt = {}, {}, {}
    for i in range(3):
        res = system.process(seq[i])
        est[i], ts[i], gt[i] = res.pose_c2w, seq[i].timestamp, seq[i].pose_c2w
    result = RunResult.from_system(system, est, ts, gt, finish_ms=1.5, wall_s=2.0)
    assert len(system.map) > 0 and result.num_gaussians == len(system.map)
    assert result.keyframe_positions == tuple(k.index for k in system.keyframes.keyframes)
    assert result.keyframes == len(system.keyframes) >= 1
    assert (result.frames, result.lost_frames, result.preset) == (3, system.lost_frames, "mope")
    assert dict(result.stage_ms) == system.totals and result.cpu_ms == system.cpu_ms > 0
    assert dict(result.mapping_stats) == system.mapper.stats
    assert result.person_prior == "off" and result.depth_alignment is None
    for i in range(3):
        a = result.final_map.render(est[i])
        b = system.render(est[i])
        assert torch.equal(a.color, b.color) and torch.equal(a.depth, b.depth)
        assert float(a.alpha.mean()) > 0.5  # the map covers the view
    # the record does not follow the system
    totals, stats = dict(system.totals), dict(system.mapper.stats)
    system.totals["total"] += 1e6
    system.mapper.stats["inserted"] += 1
    est[3] = est[0]
    assert dict(result.stage_ms) == totals and dict(result.mapping_stats) == stats
    assert result.frames == 3
    with pytest.raises(TypeError):
        result.stage_ms["total"] = 0.0  # read-only


def test_a_person_prior_that_marked_no_one_is_noted():
    from mope.slam.cli import _silent_prior_note

    mp = apply_overrides(SlamConfig(), {"semantic.kind": "mediapipe"})
    note = _silent_prior_note({"person_prior_frames": {"ran": 40, "marked": 0}}, mp)
    assert "ran on 40 frames and marked no one" in note and "person_check frame" in note
    assert _silent_prior_note({"person_prior_frames": {"ran": 40, "marked": 1}}, mp) is None
    assert _silent_prior_note({"person_prior": "off"}, mp) is None
    folder = apply_overrides(SlamConfig(), {"semantic.kind": "folder", "semantic.folder": "m"})
    note = _silent_prior_note({"person_prior_frames": {"ran": 3, "marked": 0}}, folder)
    assert "(folder) ran on 3 frames" in note and "person_check" not in note
