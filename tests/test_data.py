"""TUM-format loading against the real TUM RGB-D files in ../shared/data/tum.

Expectations come from outside the loader: TUM associate.py's output, the raw PNG values read by
imageio, the ground-truth rows themselves, evo's trajectory reader, and a literal re-statement of
associate.py's all-pairs algorithm.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from mope.data import (DataError, associate, open_sequence, read_tum_trajectory,
                       write_tum_trajectory)

TUM = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tum"
ASSOC = sorted((TUM / "associations").glob("fr3_*.txt"))
FR3 = (535.4, 539.2, 320.1, 247.6)


def reference_associate(first: dict, second: dict, offset=0.0, max_difference=0.02):
    """TUM associate.py's ``associate`` (all pairs, sort, greedy), restated literally."""
    first_keys, second_keys = list(first), list(second)
    potential = [(abs(a - (b + offset)), a, b) for a in first_keys for b in second_keys
                 if abs(a - (b + offset)) < max_difference]
    potential.sort()
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    matches.sort()
    return matches


def _read_assoc(path: Path):
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    return rows


def _write_list(path: Path, ts, names):
    path.write_text("# timestamp filename\n" + "".join(f"{t} {n}\n" for t, n in zip(ts, names)))


def test_real_association_lists_exist():
    assert len(ASSOC) == 8, f"expected the 8 fr3 association lists in {TUM / 'associations'}"


@pytest.mark.parametrize("path", ASSOC, ids=[p.stem for p in ASSOC])
def test_association_reproduces_tum_lists(path, tmp_path):
    """Rebuild rgb.txt/depth.txt from associate.py's output; the loader must pair them the same."""
    rows = _read_assoc(path)
    rgb_t = [r[0] for r in rows]
    dep_t = [r[2] for r in rows]
    # perturb: extra depth entries a little later than each depth stamp but farther from the rgb
    # stamp than the true partner, and some entries out of tolerance; none may change the pairs
    rng = np.random.default_rng(len(rows))
    extra = []
    for r, d in zip(rgb_t, dep_t):
        gap = abs(float(d) - float(r))
        if rng.random() < 0.3 and gap < 0.004:
            extra.append(f"{float(r) + gap + 0.005:.6f}")
    dep_all = sorted(set(dep_t) | set(extra), key=float)
    root = tmp_path / "seq"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    _write_list(root / "rgb.txt", rgb_t, [f"rgb/{t}.png" for t in rgb_t])
    _write_list(root / "depth.txt", dep_all, [f"depth/{t}.png" for t in dep_all])
    for t in rgb_t:
        (root / "rgb" / f"{t}.png").touch()   # never read: only listed files must exist
    for t in dep_all:
        (root / "depth" / f"{t}.png").touch()
    seq = open_sequence(root, intrinsics="fr3")
    assert len(seq) == len(rows)
    for i in range(len(rows)):
        p = seq.paths(i)
        assert Path(p["rgb"]).name == Path(rows[i][1]).name
        assert Path(p["depth"]).name == Path(rows[i][3]).name
    np.testing.assert_array_equal(seq.timestamps, np.array(rgb_t, dtype=float))


def test_association_matches_associate_py_under_shifts():
    """On real stamps shifted against each other (ambiguous pairs), same result as associate.py."""
    rows = _read_assoc(TUM / "associations" / "fr3_walking_xyz.txt")[:300]
    a = np.array([float(r[0]) for r in rows])
    b0 = np.array([float(r[2]) for r in rows])
    rng = np.random.default_rng(0)
    for shift, jitter in ((0.0, 0.0), (0.014, 0.0), (0.017, 0.004), (-0.01, 0.008)):
        b = np.sort(b0 + shift + rng.uniform(-jitter, jitter, len(b0)))
        ours = [(a[i], b[j]) for i, j in associate(a, b, 0.02)]
        ref = reference_associate({t: None for t in a}, {t: None for t in b}, 0.0, 0.02)
        assert ours == ref, f"shift {shift}"
        assert len(ref) > 200   # the cases really associate


def _tum_folder(tmp_path: Path, name: str, pairs, gt: Path | None = None) -> Path:
    """A TUM folder with real files copied in. pairs: [(rgb file, depth file or None)]."""
    root = tmp_path / name
    (root / "rgb").mkdir(parents=True)
    rgb_lines, depth_lines = [], []
    for rgb, depth in pairs:
        shutil.copy(rgb, root / "rgb" / rgb.name)
        rgb_lines.append(f"{rgb.stem} rgb/{rgb.name}")
        if depth is not None:
            (root / "depth").mkdir(exist_ok=True)
            shutil.copy(depth, root / "depth" / depth.name)
            depth_lines.append(f"{depth.stem} depth/{depth.name}")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    if depth_lines:
        (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if gt is not None:
        shutil.copy(gt, root / "groundtruth.txt")
    return root


def test_real_walking_xyz_rgb_depth_pair(tmp_path):
    fr = TUM / "frames" / "walking_xyz"
    rgb_f = fr / "rgb" / "1341846313.592026.png"
    dep_f = fr / "depth" / "1341846313.592088.png"
    # second pair: DynaSLAM blacked out the people in this rgb, but its stamps are original
    rgb2, dep2 = fr / "rgb" / "1341846316.570121.png", fr / "depth" / "1341846316.570146.png"
    root = _tum_folder(tmp_path, "rgbd_dataset_freiburg3_walking_xyz",
                       [(rgb_f, dep_f), (rgb2, dep2)], gt=TUM / "groundtruth" / "fr3_walking_xyz.txt")
    seq = open_sequence(root)                      # fr3 preset from the folder name
    k = seq.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (*FR3, 640, 480)
    assert seq.has_depth and len(seq) == 2
    f = seq[0]
    raw_d = iio.imread(dep_f)
    raw_rgb = iio.imread(rgb_f)
    assert raw_d.dtype == np.uint16
    assert f.depth.dtype == np.float32 and f.depth.shape == (480, 640)
    ys, xs = np.nonzero(raw_d)
    pick = np.random.default_rng(1).choice(len(ys), 50, replace=False)
    for y, x in zip(ys[pick], xs[pick]):
        assert f.depth[y, x] == pytest.approx(raw_d[y, x] / 5000.0, rel=1e-6)
    assert (f.depth[raw_d == 0] == 0).all()
    assert 0.5 < np.median(f.depth[raw_d > 0]) < 6.0   # metres, an office scene
    np.testing.assert_allclose(f.rgb, raw_rgb[..., :3] / 255.0, atol=1e-6)
    assert f.timestamp == pytest.approx(1341846313.592026)
    # ground truth: this first frame precedes the first ground-truth row (by 0.046 s) -> None;
    # the second gets the nearest row
    gt = np.loadtxt(TUM / "groundtruth" / "fr3_walking_xyz.txt")
    assert f.timestamp < gt[0, 0] and f.pose_c2w is None
    f2 = seq[1]
    assert Path(seq.paths(1)["depth"]).name == dep2.name
    j = np.argmin(np.abs(gt[:, 0] - f2.timestamp))
    assert abs(gt[j, 0] - f2.timestamp) < 0.02
    np.testing.assert_allclose(f2.pose_c2w, _tum_row_to_matrix(gt[j, 1:]), atol=1e-9)
    np.testing.assert_allclose(f2.depth, iio.imread(dep2) / 5000.0, rtol=1e-6)


def test_real_8bit_mask_as_depth_is_rejected(tmp_path):
    fr = TUM / "frames" / "walking_xyz"
    root = _tum_folder(tmp_path, "fr3_bad", [(fr / "rgb" / "1341846325.417931.png",
                                              fr / "depth" / "1341846325.417931.png")])
    seq = open_sequence(root)
    with pytest.raises(DataError, match=r"1341846325\.417931\.png.*not 16-bit"):
        seq[0]


def _tum_row_to_matrix(v):
    """tx ty tz qx qy qz qw -> 4x4, the textbook unit-quaternion formula (independent of scipy)."""
    t, (x, y, z, w) = v[:3], v[3:7] / np.linalg.norm(v[3:7])
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def test_real_walking_halfsphere_ground_truth_span(tmp_path):
    frames = sorted((TUM / "frames" / "walking_halfsphere" / "rgb").glob("*.png"))
    assert len(frames) == 10
    gt_file = TUM / "groundtruth" / "fr3_walking_halfsphere.txt"
    root = _tum_folder(tmp_path, "rgbd_dataset_freiburg3_walking_halfsphere",
                       [(p, None) for p in frames], gt=gt_file)
    seq = open_sequence(root)
    assert len(seq) == 10 and not seq.has_depth and seq.has_gt
    gt = np.loadtxt(gt_file)
    got = [f.pose_c2w for f in seq]
    assert all(f.depth is None for f in seq)
    assert [p is not None for p in got] == [False] * 4 + [True] * 6
    for f, p in zip(seq, got):
        inside = gt[0, 0] <= f.timestamp <= gt[-1, 0]
        assert inside == (p is not None)
        if p is not None:
            j = np.argmin(np.abs(gt[:, 0] - f.timestamp))
            np.testing.assert_allclose(p, _tum_row_to_matrix(gt[j, 1:]), atol=1e-9)
    # poses are available without reading any image
    assert [p is not None for p in seq.gt_poses()] == [False] * 4 + [True] * 6
    # stride/start/max_frames apply to the frame list
    sub = open_sequence(root, start=3, stride=2, max_frames=3)
    np.testing.assert_array_equal(sub.timestamps, seq.timestamps[[3, 5, 7]])
    assert [f.index for f in sub] == [0, 1, 2]
    assert [p is not None for p in sub.gt_poses()] == [False, True, True]


def test_tum_trajectory_roundtrip_and_evo(tmp_path):
    from evo.tools import file_interface

    src = TUM / "groundtruth" / "fr3_walking_xyz.txt"
    ts, poses = read_tum_trajectory(src)
    ev = file_interface.read_tum_trajectory_file(str(src))
    np.testing.assert_allclose(ts, ev.timestamps)
    np.testing.assert_allclose(poses, np.stack(ev.poses_se3), atol=1e-9)
    out = tmp_path / "traj.txt"
    write_tum_trajectory(out, ts, poses)
    ts2, poses2 = read_tum_trajectory(out)
    np.testing.assert_allclose(ts2, ts, atol=5e-7)
    np.testing.assert_allclose(poses2, poses, atol=1e-8)
    ev2 = file_interface.read_tum_trajectory_file(str(out))
    np.testing.assert_allclose(np.stack(ev2.poses_se3), poses, atol=1e-8)
