"""The bench runner (resumable, local processes, the Ray task body) and the OpenCV odometry peer,
on tiny real synthetic sequences from ``mope synth``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mope.bench import runner as R
from mope.bench.odometry_cv import CvOdometryConfig, _odometry_frame, run_cv_odometry
from mope.bench.suite import RunSpec, SequenceSpec, generate_synthetic, opencv_method
from mope.data.sequence import open_sequence
from mope.eval.traj import evaluate_trajectory

FRAMES, W, H = 20, 160, 120


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench_data")
    for sc in ("static", "stop_and_go"):
        generate_synthetic(sc, FRAMES, W, H, 0, root / f"{sc}-{W}x{H}-f{FRAMES}-s0")
    return root


def _spec(data: Path, out: Path, scenario: str, variant: str, gt_masks=False, seed=0) -> RunSpec:
    seq = SequenceSpec(name=scenario, dataset="synthetic", scenario=scenario, frames=FRAMES, width=W, height=H)
    m = opencv_method(variant, gt_masks)
    return RunSpec(seq, m, seed, str(seq.data_dir(seed, data)), str(out / "runs" / scenario / m.name / f"seed{seed}"))


def _gt_positions(seq) -> np.ndarray:
    return np.stack([p[:3, 3] for p in seq.gt_poses()])


class CountingRunFn:
    """The real run function, counting its invocations in a file (works across processes)."""

    def __init__(self, log: Path, fail_on: str | None = None):
        self.log, self.fail_on = log, fail_on

    def __call__(self, spec: RunSpec) -> dict:
        with open(self.log, "a") as f:
            f.write(spec.label + "\n")
        if self.fail_on is not None and self.fail_on in spec.label:
            raise RuntimeError("boom")
        return R.run_one(spec)

    def calls(self) -> list[str]:
        return self.log.read_text().split() if self.log.exists() else []


def test_opencv_icp_with_clean_depth_is_accurate(data, tmp_path):
    """With the generator's noise-free depth as input, frame-to-frame ICP on a static scene must
    follow the camera to millimetres (the camera moves tens of cm): this pins the pose chaining
    direction and the units."""
    d = data / f"static-{W}x{H}-f{FRAMES}-s0"
    seq = open_sequence(d, depth_prior=d / "background_depth")
    m = run_cv_odometry(seq, tmp_path / "icp", CvOdometryConfig(variant="icp"))
    extent = np.ptp(_gt_positions(seq), axis=0).max()
    assert extent > 0.1
    assert m["ate_rmse_m"] < 0.005
    assert m["odometry_failures"] == 0
    lines = [l for l in (tmp_path / "icp" / "traj_est.txt").read_text().splitlines() if not l.startswith("#")]
    assert len(lines) == FRAMES
    t = json.loads((tmp_path / "icp" / "timing.json").read_text())
    assert t["frames"] == FRAMES and t["ms_per_frame"]["tracking"] > 0 and t["peak_rss_mb"] > 0


def test_opencv_rgbd_on_sensor_depth_beats_standing_still(data, tmp_path):
    """Noisy sensor depth: the peer must still beat the trivial estimate 'the camera never moved',
    whose ATE after SE(3) alignment is the RMS distance of the true positions from their mean."""
    d = data / f"static-{W}x{H}-f{FRAMES}-s0"
    seq = open_sequence(d)
    m = run_cv_odometry(seq, tmp_path / "rgbd", CvOdometryConfig(variant="rgbd"))
    p = _gt_positions(seq)
    still = float(np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, axis=1))))
    assert m["ate_rmse_m"] < 0.5 * still
    # the file on disk gives the same ATE through mope.eval
    gt = (seq.timestamps, np.stack(seq.gt_poses()))
    assert evaluate_trajectory(tmp_path / "rgbd" / "traj_est.txt", gt)["ate_rmse_m"] == pytest.approx(m["ate_rmse_m"])


def test_opencv_fasticp_repeats_to_the_bit_and_keeps_the_thread_setting(data, tmp_path):
    """FastICP's parallel reduction is order-dependent: the peer runs OpenCV on one thread, so
    the same frames give the same trajectory twice, and the caller's thread count is restored.
    Without the fix, four runs on two threads here gave four different trajectories (on a
    machine with one core they would agree anyway)."""
    import cv2

    seq = open_sequence(data / f"stop_and_go-{W}x{H}-f{FRAMES}-s0")
    before = cv2.getNumThreads()
    cv2.setNumThreads(2)
    try:
        for k in range(2):
            run_cv_odometry(seq, tmp_path / f"f{k}", CvOdometryConfig(variant="fasticp",
                                                                      gt_masks=True))
            assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)
    a, b = ((tmp_path / f"f{k}" / "traj_est.txt").read_text() for k in range(2))
    assert a == b and len(a.splitlines()) == FRAMES + 1
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="threads must be an integer >= 0"):
            CvOdometryConfig(threads=bad)


def test_gt_masks_remove_dynamic_pixels(data):
    seq = open_sequence(data / f"stop_and_go-{W}x{H}-f{FRAMES}-s0")
    fr = next(seq[i] for i in range(len(seq)) if seq[i].dynamic_mask.any())
    of = _odometry_frame(fr, CvOdometryConfig(gt_masks=True), "test")
    depth, mask = np.asarray(of.getDepth()), np.asarray(of.getMask())
    dyn = fr.dynamic_mask
    assert (depth[dyn] == 0).all() and (mask[dyn] == 0).all()
    keep = ~dyn & (fr.depth > 0)
    assert np.allclose(depth[keep], fr.depth[keep]) and (mask[keep] == 255).all()
    plain = _odometry_frame(fr, CvOdometryConfig(gt_masks=False), "test")
    assert (np.asarray(plain.getDepth())[dyn & (fr.depth > 0)] > 0).all()


def test_resumable_skips_done_runs_and_retries_failures(data, tmp_path):
    specs = [_spec(data, tmp_path, "static", "rgbd"), _spec(data, tmp_path, "static", "icp"),
             _spec(data, tmp_path, "stop_and_go", "rgbd", gt_masks=True)]
    fn = CountingRunFn(tmp_path / "calls.txt", fail_on="static/cv-icp/")
    s1 = R.run_suite(specs, fn, backend="inline", progress=False)
    assert len(fn.calls()) == 3 and len(s1["ok"]) == 2 and len(s1["failed"]) == 1
    failed = Path(specs[1].out_dir)
    assert (failed / "failed.json").is_file() and not (failed / "done.json").exists()
    assert "boom" in json.loads((failed / "failed.json").read_text())["error"]
    # second invocation: the two finished runs are skipped, the failed one is retried
    fn2 = CountingRunFn(tmp_path / "calls2.txt")
    s2 = R.run_suite(specs, fn2, backend="inline", progress=False)
    assert fn2.calls() == [specs[1].label]
    assert sorted(s2["skipped"]) == sorted([specs[0].label, specs[2].label])
    assert (failed / "done.json").is_file() and not (failed / "failed.json").exists()
    # third: nothing to do
    fn3 = CountingRunFn(tmp_path / "calls3.txt")
    s3 = R.run_suite(specs, fn3, backend="inline", progress=False)
    assert fn3.calls() == [] and len(s3["skipped"]) == 3
    # a done.json from a different run (other settings) does not count as done
    d = json.loads(R.done_path(specs[0]).read_text())
    d["key"]["seed"] = 99
    R.done_path(specs[0]).write_text(json.dumps(d))
    R.run_suite(specs, fn3, backend="inline", progress=False)
    assert fn3.calls() == [specs[0].label]


def test_packed_task_body_reproduces_the_direct_run(data, tmp_path):
    """The Ray backend's task body (run in a temporary folder, return it packed) unpacked by the
    driver gives the same run folder as a direct run."""
    direct = _spec(data, tmp_path / "a", "stop_and_go", "rgbd")
    packed = _spec(data, tmp_path / "b", "stop_and_go", "rgbd")
    assert R.execute_one(direct)["status"] == "ok"
    rec, blob = R.execute_packed(packed)
    assert not Path(packed.out_dir).exists()  # the node never writes the driver's folder
    R.unpack_into(packed, rec, blob)
    assert R.is_done(packed)
    for name in ("traj_est.txt", "metrics.json"):
        assert (Path(packed.out_dir) / name).read_text() == (Path(direct.out_dir) / name).read_text()


def test_ray_backend_local_cluster(data, tmp_path):
    # the test environment installs Ray (requirements/setup-rest.txt): a missing Ray fails here
    import ray
    specs = [_spec(data, tmp_path, "static", v) for v in ("rgbd", "icp")]
    try:
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
        s = R.run_suite(specs, backend="ray", ray_address="local", progress=False)
    finally:
        ray.shutdown()
    assert sorted(s["ok"]) == sorted(x.label for x in specs)
    direct = _spec(data, tmp_path / "direct", "static", "icp")
    R.execute_one(direct)
    assert (Path(specs[1].out_dir) / "traj_est.txt").read_text() == (Path(direct.out_dir) / "traj_est.txt").read_text()


class SlowRunFn:
    """Records each run it starts, sleeps, then succeeds (no real work). The sleep is the
    window in which the test's Ctrl-C must land: long enough for a loaded machine to schedule
    the interrupting thread."""

    def __init__(self, log: Path):
        self.log = log

    def __call__(self, spec: RunSpec) -> dict:
        import time

        with open(self.log, "a") as f:
            f.write(spec.label + "\n")
        time.sleep(5.0)
        return {}


def test_ctrl_c_cancels_the_queued_runs(data, tmp_path, default_sigint):
    import os
    import signal
    import threading

    specs = [_spec(data, tmp_path, sc, v) for sc in ("static", "stop_and_go")
             for v in ("rgbd", "icp")]
    fn = SlowRunFn(tmp_path / "started.txt")
    # Ctrl-C at the driver once the first run has started (its worker process ignores it)
    def interrupt():
        while not fn.log.exists():
            threading.Event().wait(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    threading.Thread(target=interrupt, daemon=True).start()
    with pytest.raises(KeyboardInterrupt):
        R.run_suite(specs, fn, jobs=1, backend="process", progress=False)
    started = fn.log.read_text().split()
    assert len(started) == 1 and started[0] == specs[0].label
    assert [R.is_done(s) for s in specs] == [True, False, False, False]
