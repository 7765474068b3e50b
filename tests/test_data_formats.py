"""Loaders on constructed inputs: image pipeline geometry, layouts, laziness, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

import mope.data.sequence as seqmod
from mope.data import (PRESETS, CameraModel, DataError, ImageTransform, Intrinsics,
                       bonn_correct_pose, open_sequence, read_tum_trajectory)
from mope.data.tum import BONN_T_M, BONN_T_ROS


def _png(path: Path, arr: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if arr.ndim == 3:
        arr = arr[..., ::-1]  # RGB -> BGR for OpenCV
    assert cv2.imwrite(str(path), np.ascontiguousarray(arr))
    return path


def _blob(h, w, centres, sigma=1.5):
    """uint8 image with Gaussian blobs; centres in continuous coords, pixel (0,0) centre at 0.5."""
    v, u = np.mgrid[0:h, 0:w] + 0.5
    img = np.zeros((h, w))
    for cu, cv in centres:
        img += np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * sigma ** 2))
    return np.clip(img * 250, 0, 255).astype(np.uint8)


def _centroid(img, cu, cv, r=6):
    """Intensity centroid (continuous coords, pixel centres at +0.5) in a window around (cu, cv)."""
    h, w = img.shape[:2]
    u0, u1 = max(int(cu) - r, 0), min(int(cu) + r + 1, w)
    v0, v1 = max(int(cv) - r, 0), min(int(cv) + r + 1, h)
    win = img[v0:v1, u0:u1].astype(float)
    if win.ndim == 3:
        win = win.mean(-1)
    vv, uu = np.mgrid[v0:v1, u0:u1] + 0.5
    return (win * uu).sum() / win.sum(), (win * vv).sum() / win.sum()


# ---- image pipeline geometry ------------------------------------------------------------------

def test_resize_crop_intrinsics_follow_the_image():
    """Blobs at projected 3D points land where the resized+cropped intrinsics project them."""
    cam = CameraModel(Intrinsics(500.0, 480.0, 322.3, 241.7, 640, 480))
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, 8), rng.uniform(-0.4, 0.4, 8),
                           rng.uniform(1.5, 3.0, 8)])

    def proj(k, p):
        return k.fx * p[:, 0] / p[:, 2] + k.cx, k.fy * p[:, 1] / p[:, 2] + k.cy

    u, v = proj(cam.intrinsics, pts)
    img = _blob(480, 640, list(zip(u, v)), sigma=3.0)
    for resize, crop in (((320, 240), 8), ((512, 384), (6, 10)), ((640, 480), 12), (None, 5)):
        tf = ImageTransform(cam, resize=resize, crop=crop)
        out = tf.color(img)
        k = tf.intrinsics
        assert out.shape == (k.height, k.width)
        uo, vo = proj(k, pts)
        for a, b in zip(uo, vo):
            cu, cv = _centroid(out, a, b, r=8)
            assert abs(cu - a) < 0.05 and abs(cv - b) < 0.05, (resize, crop)
        # and the same pixel mapping for nearest-resized depth: value = source column index
        cols = np.tile(np.arange(640, dtype=np.float32), (480, 1))
        d = tf.nearest(cols)
        sx = (resize or (640, 480))[0] / 640
        cx_crop = crop if isinstance(crop, int) else crop[0]
        expect = np.floor((np.arange(d.shape[1]) + cx_crop + 0.5) / sx)
        np.testing.assert_array_equal(d[0], expect)


def test_undistortion_matches_cv2_undistort_points():
    cam = CameraModel(Intrinsics(520.0, 515.0, 318.0, 245.0, 640, 480),
                      (0.18, -0.45, 0.002, -0.001, 0.25))
    rng = np.random.default_rng(1)
    dist_pts = np.column_stack([rng.uniform(60, 580, 10), rng.uniform(60, 420, 10)])
    # blobs drawn at distorted positions; OpenCV's pixel-index convention on both sides
    img = _blob(480, 640, [(x + 0.5, y + 0.5) for x, y in dist_pts], sigma=1.2)
    tf = ImageTransform(cam)
    out = tf.color(img)
    expect = cv2.undistortPoints(dist_pts.reshape(-1, 1, 2), cam.intrinsics.K,
                                 np.array(cam.distortion), P=cam.intrinsics.K).reshape(-1, 2)
    for x, y in expect:
        cu, cv = _centroid(out, x + 0.5, y + 0.5, r=5)
        assert abs(cu - 0.5 - x) < 0.1 and abs(cv - 0.5 - y) < 0.1
    assert np.abs(expect - dist_pts).max() > 2.0      # the distortion is not negligible
    # depth follows with nearest: only values of the input appear
    depth = (rng.integers(1, 5, (480, 640)) * 0.5).astype(np.float32)
    out_d = tf.nearest(depth)
    assert set(np.unique(out_d)) <= set(np.unique(depth)) | {0.0}
    # undistort=False leaves the image untouched
    np.testing.assert_array_equal(ImageTransform(cam, undistort=False).color(img), img)


def test_presets_and_intrinsics_names():
    assert (PRESETS["fr1"].intrinsics.fx, PRESETS["fr1"].distortion[0]) == (517.3, 0.2624)
    assert PRESETS["fr3"].distortion is None
    assert (PRESETS["mocap"].intrinsics.width, PRESETS["mocap"].intrinsics.height) == (1280, 720)
    assert PRESETS["bonn"].is_distorted and PRESETS["fr2"].is_distorted


# ---- layouts ----------------------------------------------------------------------------------

def _synthetic_folder(root: Path, n=4, w=64, h=48) -> Path:
    """The layout of docs/ARCHITECTURE.md 'Synthetic sequence folder', written by hand."""
    rng = np.random.default_rng(2)
    ts = [f"{1.0 + i / 30:.6f}" for i in range(n)]
    lines = {"rgb": [], "depth": []}
    gt = ["# timestamp tx ty tz qx qy qz qw"]
    for i, t in enumerate(ts):
        _png(root / "rgb" / f"{t}.png", rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
        _png(root / "depth" / f"{t}.png", np.full((h, w), 5000 + 100 * i, np.uint16))
        _png(root / "depth_prior" / f"{t}.png", np.full((h, w), 7000 + 100 * i, np.uint16))
        m = np.zeros((h, w), np.uint8)
        m[10:20, 5 + i:15 + i] = 255
        _png(root / "mask" / f"{t}.png", m)
        _png(root / "background_rgb" / f"{t}.png", np.full((h, w, 3), (10, 20, 30), np.uint8))
        _png(root / "background_depth" / f"{t}.png", np.full((h, w), 10000, np.uint16))
        lines["rgb"].append(f"{t} rgb/{t}.png")
        lines["depth"].append(f"{t} depth/{t}.png")
        gt.append(f"{t} {0.1 * i} 0 0 0 0 0 1")
    (root / "rgb.txt").write_text("\n".join(lines["rgb"]) + "\n")
    (root / "depth.txt").write_text("\n".join(lines["depth"]) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt) + "\n")
    (root / "intrinsics.txt").write_text(f"60 60 {w / 2} {h / 2} {w} {h}\n")
    (root / "meta.json").write_text(json.dumps({"scenario": "stop_and_go", "seed": 3,
                                                "pause_frames": [1, 2]}))
    return root


def test_synthetic_layout(tmp_path):
    root = _synthetic_folder(tmp_path / "synth")
    seq = open_sequence(root)
    assert seq.meta["scenario"] == "stop_and_go" and seq.has_mask and seq.has_gt
    k = seq.intrinsics
    assert (k.fx, k.cx, k.width, k.height) == (60.0, 32.0, 64, 48)
    f = seq[2]
    assert f.depth[0, 0] == pytest.approx(5200 / 5000)
    assert f.dynamic_mask.dtype == bool and f.dynamic_mask.sum() == 100
    assert f.dynamic_mask[10, 7] and not f.dynamic_mask[10, 6]
    np.testing.assert_allclose(f.extras["background_rgb"][0, 0], np.array([10, 20, 30]) / 255,
                               atol=1e-6)
    assert f.extras["background_rgb"].dtype == np.float32
    assert f.extras["background_depth"][5, 5] == pytest.approx(2.0)
    np.testing.assert_allclose(f.pose_c2w[:3, 3], [0.2, 0, 0])
    prior = open_sequence(root, depth_source="prior")
    assert prior[2].depth[0, 0] == pytest.approx(7200 / 5000)
    # resize applies to every per-frame array alike
    small = open_sequence(root, resize=(32, 24), crop=2)
    g = small[2]
    assert g.rgb.shape == (20, 28, 3) and g.depth.shape == (20, 28)
    assert g.dynamic_mask.shape == (20, 28) and g.extras["background_depth"].shape == (20, 28)
    assert small.intrinsics.fx == 30.0 and small.intrinsics.cx == 14.0


def test_iphone_layout_with_depth_prior_folder(tmp_path):
    root = tmp_path / "parking"
    for i in (0, 1, 2, 10):   # natural order: frame_10 after frame_2
        _png(root / "rgb" / f"frame_{i}.png", np.full((30, 40, 3), i * 20, np.uint8))
    (root / "intrinsics.txt").write_text("# iPhone\n50 50 20 15 40 30\n")
    seq = open_sequence(root, fps=10)
    assert seq.kind == "iphone" and not seq.has_gt and not seq.has_depth and len(seq) == 4
    np.testing.assert_allclose(seq.timestamps, [0, 0.1, 0.2, 0.3])
    assert seq[3].rgb[0, 0, 0] == pytest.approx(200 / 255)
    # .npy prior by stem
    pri = tmp_path / "prior"
    pri.mkdir()
    for i in (0, 1, 2, 10):
        np.save(pri / f"frame_{i}.npy", np.full((30, 40), 1.0 + i, np.float32))
    s2 = open_sequence(root, depth_prior=pri)
    assert s2.has_depth and s2[3].depth[0, 0] == 11.0
    # 16-bit prior matched by sorted order (different names, one file per frame), custom scale
    pri2 = tmp_path / "prior2"
    for i in range(4):
        _png(pri2 / f"d{i:03d}.png", np.full((30, 40), 1000 * (i + 1), np.uint16))
    s3 = open_sequence(root, depth_prior=pri2, depth_scale=1000.0, stride=2)
    assert [s3[j].depth[0, 0] for j in range(2)] == [1.0, 3.0]
    # a prior folder that fits neither rule
    (pri2 / "d004.png").write_bytes((pri2 / "d000.png").read_bytes())
    with pytest.raises(DataError, match="prior2.*frame_0"):
        open_sequence(root, depth_prior=pri2)


def test_plain_image_folder_and_mask_folder(tmp_path):
    root = tmp_path / "imgs"
    for i in range(3):
        _png(root / f"{i:04d}.jpg", np.full((20, 30, 3), 100, np.uint8))
    with pytest.raises(DataError, match="no intrinsics"):
        open_sequence(root)
    seq = open_sequence(root, intrinsics=[40, 40, 15, 10, 30, 20])
    assert seq.kind == "images" and len(seq) == 3
    assert abs(seq[0].rgb.mean() - 100 / 255) < 0.02   # JPEG
    masks = tmp_path / "masks"
    for i in range(3):
        _png(masks / f"{i:04d}.png", np.full((20, 30), 255 * (i % 2), np.uint8))
    s2 = open_sequence(root, intrinsics=[40, 40, 15, 10, 30, 20], mask=masks)
    assert [bool(s2[i].dynamic_mask.all()) for i in range(3)] == [False, True, False]


def test_video_file_lazy_seek(tmp_path):
    path = tmp_path / "clip.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (32, 24))
    assert wr.isOpened()
    for i in range(6):
        wr.write(np.full((24, 32, 3), 30 * i + 20, np.uint8))
    wr.release()
    (tmp_path / "clip.avi.intrinsics.txt").write_text("30 30 16 12 32 24")
    seq = open_sequence(path)
    assert seq.kind == "video" and len(seq) == 6
    np.testing.assert_allclose(seq.timestamps, np.arange(6) / 15)
    for i in (4, 1, 2, 5, 0):   # random access seeks
        assert abs(seq[i].rgb.mean() * 255 - (30 * i + 20)) < 3
    s2 = open_sequence(path, start=1, stride=2)
    assert [round(f.rgb.mean() * 255 / 30) for f in s2] == [round((30 * i + 20) / 30)
                                                             for i in (1, 3, 5)]


def test_bonn_correction(tmp_path):
    rng = np.random.default_rng(4)
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    # WildGS-SLAM's form T_ROS.T @ T @ T_ROS @ Tm with the published T_m
    np.testing.assert_allclose(bonn_correct_pose(T, rigid=False),
                               BONN_T_ROS.T @ T @ BONN_T_ROS @ BONN_T_M, atol=1e-12)
    C = bonn_correct_pose(T)
    R = C[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(C[:3, 3], bonn_correct_pose(T, rigid=False)[:3, 3], atol=1e-12)
    # applied by the loader for a folder named like the dataset
    root = tmp_path / "rgbd_bonn_crowd"
    _png(root / "rgb" / "1.000000.png", np.zeros((480, 640, 3), np.uint8))
    (root / "rgb.txt").write_text("1.000000 rgb/1.000000.png\n")
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    (root / "groundtruth.txt").write_text("0.99 " + " ".join(map(str, [*T[:3, 3], *q])) + "\n"
                                          "1.01 " + " ".join(map(str, [*T[:3, 3], *q])) + "\n")
    seq = open_sequence(root)
    assert seq.camera.name == "bonn"
    np.testing.assert_allclose(seq.gt_poses()[0], C, atol=1e-9)
    raw = open_sequence(root, bonn_correction=False)
    np.testing.assert_allclose(raw.gt_poses()[0], T, atol=1e-9)


# ---- laziness ---------------------------------------------------------------------------------

def test_lazy_loading_2000_frames(tmp_path, monkeypatch):
    root = tmp_path / "fr3_long"
    (root / "rgb").mkdir(parents=True)
    names = [f"{1000 + i / 30:.6f}" for i in range(2000)]
    for t in names:
        (root / "rgb" / f"{t}.png").touch()
    (root / "rgb.txt").write_text("".join(f"{t} rgb/{t}.png\n" for t in names))
    calls = []

    def fake_read(path):
        calls.append(Path(path).name)
        return np.zeros((480, 640, 3), np.uint8)

    monkeypatch.setattr(seqmod, "read_rgb_u8", fake_read)
    seq = open_sequence(root)
    assert len(seq) == 2000 and calls == []
    f = seq[1500]
    assert calls == [f"{names[1500]}.png"] and f.index == 1500
    seq[1500]
    assert len(calls) == 2          # nothing cached either
    s2 = open_sequence(root, stride=10, max_frames=5)
    assert [g.index for g in s2] == list(range(5)) and len(calls) == 7
    assert calls[-1] == f"{names[40]}.png"


# ---- bad input --------------------------------------------------------------------------------

def _small_tum(root: Path, n=3, w=32, h=24) -> Path:
    ts = [f"{10 + i * 0.1:.6f}" for i in range(n)]
    for t in ts:
        _png(root / "rgb" / f"{t}.png", np.zeros((h, w, 3), np.uint8))
        _png(root / "depth" / f"{t}.png", np.full((h, w), 5000, np.uint16))
    (root / "rgb.txt").write_text("".join(f"{t} rgb/{t}.png\n" for t in ts))
    (root / "depth.txt").write_text("".join(f"{t} depth/{t}.png\n" for t in ts))
    (root / "intrinsics.txt").write_text(f"30 30 16 12 {w} {h}\n")
    return root


def test_bad_missing_file(tmp_path):
    root = _small_tum(tmp_path / "s")
    (root / "rgb" / "10.100000.png").unlink()
    with pytest.raises(DataError, match=r"10\.100000\.png: file not found"):
        open_sequence(root)
    with pytest.raises(DataError, match="no such file"):
        open_sequence(tmp_path / "nope")


def test_bad_unreadable_and_wrong_size_images(tmp_path):
    root = _small_tum(tmp_path / "s")
    (root / "rgb" / "10.100000.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    _png(root / "depth" / "10.200000.png", np.zeros((24, 30), np.uint16))
    seq = open_sequence(root)
    seq[0]
    with pytest.raises(DataError, match=r"10\.100000\.png: unreadable image"):
        seq[1]
    with pytest.raises(DataError, match=r"depth/10\.200000\.png: image is 30x24, expected 32x24"):
        seq[2]


def test_bad_depth_not_16bit(tmp_path):
    root = _small_tum(tmp_path / "s")
    _png(root / "depth" / "10.000000.png", np.zeros((24, 32), np.uint8))
    with pytest.raises(DataError, match=r"10\.000000\.png: depth image is not 16-bit"):
        open_sequence(root)[0]


@pytest.mark.parametrize("which,problem", [("rgb.txt", "not sorted"), ("depth.txt", "duplicate"),
                                           ("groundtruth.txt", "not sorted")])
def test_bad_timestamps(tmp_path, which, problem):
    root = _small_tum(tmp_path / "s")
    if which == "groundtruth.txt":
        rows = ["10.0 0 0 0 0 0 0 1", "10.2 0 0 0 0 0 0 1"]
        rows.insert(1, "10.1 0 0 0 0 0 0 1" if problem == "not sorted" else rows[1])
        if problem == "not sorted":
            rows = [rows[0], rows[2], rows[1]]
        (root / which).write_text("\n".join(rows) + "\n")
    else:
        lines = (root / which).read_text().splitlines()
        lines = [lines[1], lines[0], lines[2]] if problem == "not sorted" else \
            [lines[0], lines[1], lines[1], lines[2]]
        (root / which).write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=rf"{which}:\d+: .*{problem}"):
        open_sequence(root)


def test_bad_empty_sequences(tmp_path):
    root = _small_tum(tmp_path / "s")
    with pytest.raises(DataError, match="empty sequence"):
        open_sequence(root, start=5)
    (root / "depth.txt").write_text("99.0 depth/x.png\n")
    with pytest.raises(DataError, match=r"empty sequence: no rgb\.txt entry"):
        open_sequence(root)
    (root / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(DataError, match=r"rgb\.txt: empty sequence"):
        open_sequence(root)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="not a recognised sequence"):
        open_sequence(tmp_path / "empty")


def test_bad_intrinsics(tmp_path):
    root = _small_tum(tmp_path / "s")
    (root / "intrinsics.txt").write_text("-30 30 16 12 32 24\n")
    with pytest.raises(DataError, match=r"intrinsics\.txt.*fx must be positive"):
        open_sequence(root)
    (root / "intrinsics.txt").write_text("30 30 16 12 0 24\n")
    with pytest.raises(DataError, match=r"intrinsics\.txt.*width must be positive"):
        open_sequence(root)
    (root / "intrinsics.txt").unlink()
    with pytest.raises(DataError, match="no intrinsics.*--intrinsics"):
        open_sequence(root)                      # folder name 's' matches no preset
    with pytest.raises(DataError, match="intrinsics"):
        open_sequence(root, intrinsics=[30, 0, 16, 12, 32, 24])


def test_depth_nan_prior_is_error_and_zero_depth_is_allowed(tmp_path):
    root = _small_tum(tmp_path / "s")
    pri = tmp_path / "prior"
    pri.mkdir()
    for i, t in enumerate(["10.000000", "10.100000", "10.200000"]):
        d = np.zeros((24, 32), np.float32)
        if i == 1:
            d[3, 4] = np.nan
        np.save(pri / f"{t}.npy", d)
    seq = open_sequence(root, depth_prior=pri)
    assert (seq[0].depth == 0).all()
    with pytest.raises(DataError, match=r"10\.100000\.npy.*NaN"):
        seq[1]


def test_bad_trajectory_rows(tmp_path):
    p = tmp_path / "traj.txt"
    p.write_text("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0\n")
    with pytest.raises(DataError, match=r"traj\.txt:2: expected 8 values"):
        read_tum_trajectory(p)
    p.write_text("1.0 0 0 0 0 0 0 0\n")
    with pytest.raises(DataError, match=r"traj\.txt.*zero quaternion"):
        read_tum_trajectory(p)


def test_bad_options(tmp_path):
    root = _small_tum(tmp_path / "s")
    with pytest.raises(DataError, match="stride"):
        open_sequence(root, stride=0)
    with pytest.raises(DataError, match="crop"):
        open_sequence(root, crop=16)
    with pytest.raises(DataError, match="depth_source"):
        open_sequence(root, depth_source="lidar")
    with pytest.raises(TypeError, match="unknown option"):
        open_sequence(root, strde=2)


def test_field_of_view_camera(tmp_path):
    """'fov DEGREES': fx = fy = (w / 2) / tan(hfov / 2) for the first frame's size, centre
    principal point; a 90 degree lens on 32 px is f = 16 exactly, and a pixel at the image's
    edge column then sees 45 degrees off axis."""
    from mope.data.camera import camera_from_fov, parse_fov
    assert parse_fov("fov 90") == parse_fov("HFOV=90") == parse_fov("fov:90deg") == 90.0
    assert parse_fov("fr3") is None and parse_fov("525 525 319.5 239.5 640 480") is None
    k = camera_from_fov(60.0, 640, 480).intrinsics
    assert abs(k.fx - 320 / np.tan(np.pi / 6)) < 1e-9 and k.fy == k.fx
    assert (k.cx, k.cy, k.width, k.height) == (320.0, 240.0, 640, 480)
    u_edge = k.fx * np.tan(np.radians(30.0)) + k.cx   # a ray 30 degrees right of the axis
    assert abs(u_edge - 640) < 1e-9
    for bad in ("fov 10", "fov 179", "fov -5"):
        with pytest.raises(DataError, match="field of view"):
            parse_fov(bad)

    path = tmp_path / "clip.avi"   # a video: the size comes from its first frame
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 15, (32, 24))
    for i in range(3):
        wr.write(np.full((24, 32, 3), 40 * i + 20, np.uint8))
    wr.release()
    seq = open_sequence(path, intrinsics="fov 90")
    k = seq.camera.intrinsics
    np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [16, 16, 16, 12], atol=1e-12)
    assert (k.width, k.height) == (32, 24)
    assert seq.camera.distortion is None
    assert abs(seq[2].rgb.mean() * 255 - 100) < 3   # frame 0 read for the size; later ones intact
    assert abs(seq[0].rgb.mean() * 255 - 20) < 3

    root = tmp_path / "imgs"   # an image folder: the size of its first image
    for i in range(2):
        _png(root / f"{i:04d}.png", np.full((20, 30, 3), 100, np.uint8))
    k = open_sequence(root, intrinsics="fov 90").camera.intrinsics
    np.testing.assert_allclose([k.fx, k.cx, k.cy], [15, 15, 10], atol=1e-12)
    assert (k.width, k.height) == (30, 20)
    with pytest.raises(DataError, match="fov DEGREES"):
        open_sequence(root)   # the hint of the no-intrinsics error names the new form
