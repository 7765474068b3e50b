"""Lazy frame sequences and the loaders of every supported layout, behind ``open_sequence``.

A sequence holds only file lists (and ground-truth poses); each frame's files are read when it is
accessed, so a 2000-frame sequence costs a few kilobytes until it is iterated.

Layouts (``open_sequence`` detects them in this order):

* a video file (``.mp4 .avi .mov .mkv .webm .m4v``): frames decoded on access by seeking
  ``cv2.VideoCapture``; timestamps = index / fps of the file. Intrinsics from ``intrinsics=``,
  ``<video>.intrinsics.txt`` or ``intrinsics.txt`` next to it.
* TUM-like (``rgb.txt`` in the folder): TUM RGB-D, Bonn, Wild-SLAM MoCap and ``mope synth`` output.
* Wild-SLAM iPhone (``rgb/frame*.png``, no ground truth).
* a plain image folder (``*.png`` / ``*.jpg`` / ``*.jpeg``), images in natural sort order.
For the last two, timestamps are index / ``fps`` and intrinsics come from ``intrinsics=`` or an
``intrinsics.txt`` in the folder (``fx fy cx cy width height [k1 k2 p1 p2 [k3]]``).

Per-frame side files (depth prior, dynamic mask) from a folder are matched to the colour frames by
file stem (``rgb/<stem>.png`` <-> ``<folder>/<stem>.png|.npy``); if not every selected frame has a
stem match, by sorted (natural) order when the folder holds exactly one file per frame, of the whole
sequence or of the selected frames; anything else is an error.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from mope.data.camera import CameraModel, ImageTransform, resolve_camera
from mope.data.frame import DataError, Frame, Intrinsics
from mope.data.io import (TUM_DEPTH_SCALE, check_size, read_depth, read_mask, read_rgb_u8,
                          read_tum_list, read_tum_trajectory, to_rgb_uint8)
from mope.data.tum import TUM_MAX_DIFF, associate, bonn_correct_pose, nearest_in_span

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}
DEPTH_SUFFIXES = {".png", ".npy"}
DEFAULT_FPS = 30.0


def natural_key(s: str):
    """Sort key that orders ``frame2`` before ``frame10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def select_indices(n: int, *, start: int = 0, stride: int = 1, max_frames: int | None = None,
                   where: str = "sequence") -> np.ndarray:
    """Indices ``start, start + stride, ...`` of ``n`` frames, at most ``max_frames`` of them."""
    for name, v in (("stride", stride), ("start", start)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
            raise DataError(f"{name} must be an integer, got {v!r}")
    if stride < 1:
        raise DataError(f"stride must be >= 1, got {stride}")
    if start < 0:
        raise DataError(f"start must be >= 0, got {start}")
    if max_frames is not None and (not isinstance(max_frames, (int, np.integer)) or max_frames < 1):
        raise DataError(f"max_frames must be a positive integer or None, got {max_frames!r}")
    idx = np.arange(start, n, stride)
    if max_frames is not None:
        idx = idx[:max_frames]
    if len(idx) == 0:
        raise DataError(f"{where}: empty sequence ({n} frames, start={start}, stride={stride}, "
                        f"max_frames={max_frames})")
    return idx


def match_folder(folder: Path, stems: list[str], selected: np.ndarray, what: str,
                 suffixes=DEPTH_SUFFIXES, allow_order: bool = True) -> list[Path]:
    """The file of ``folder`` for each selected frame (see the module docstring for the rule).

    Args:
        folder: folder of per-frame files.
        stems: (N,) stems of all frames of the sequence; selected: (K,) indices into them.
    Returns:
        K paths, one per selected frame.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: {what} folder not found")
    by_stem: dict[str, Path] = {}
    for p in folder.iterdir():
        if p.suffix.lower() not in suffixes or not p.is_file():
            continue
        if p.stem in by_stem:
            raise DataError(f"{folder}: two {what} files for stem {p.stem!r}: "
                            f"{by_stem[p.stem].name} and {p.name}")
        by_stem[p.stem] = p
    wanted = [stems[i] for i in selected]
    missing = [s for s in wanted if s not in by_stem]
    if not missing:
        return [by_stem[s] for s in wanted]
    if allow_order:
        files = sorted(by_stem.values(), key=lambda p: natural_key(p.name))
        if len(files) == len(stems):
            return [files[i] for i in selected]
        if len(files) == len(selected):
            return files
    raise DataError(f"{folder}: no {what} file for frame {missing[0]!r} ({len(missing)} of "
                    f"{len(wanted)} frames unmatched by file stem"
                    + (f"; the folder holds {len(by_stem)} {'/'.join(sorted(suffixes))} files, "
                       f"not one per frame ({len(stems)} in the sequence, {len(selected)} "
                       f"selected), so sorted-order matching does not apply either)"
                       if allow_order else ")"))


# ---- colour frame sources -----------------------------------------------------------------------

class ImageFiles:
    """Colour frames from image files; keys are paths."""

    def read(self, key: Path) -> np.ndarray:
        return read_rgb_u8(key)

    def describe(self, key: Path) -> str:
        return str(key)

    def check(self, key: Path) -> None:
        if not Path(key).is_file():
            raise DataError(f"{key}: file not found")


class VideoFrames:
    """Colour frames decoded from a video file on demand; keys are frame indices.

    The capture is opened lazily (and not pickled), and only seeks when the requested frame is not
    the next one, so sequential iteration decodes each frame once.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        cap = self._open()
        self.fps = float(cap.get(cv2.CAP_PROP_FPS)) or DEFAULT_FPS
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if n <= 0:  # some containers do not store a count: count by grabbing (no decoding)
            n = 0
            while cap.grab():
                n += 1
        cap.release()
        if n <= 0:
            raise DataError(f"{self.path}: video holds no frames")
        self.num_frames = n
        self._cap = None
        self._next = -1

    def _open(self) -> cv2.VideoCapture:
        if not self.path.is_file():
            raise DataError(f"{self.path}: file not found")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise DataError(f"{self.path}: unreadable video (OpenCV cannot open it)")
        return cap

    def read(self, key: int) -> np.ndarray:
        if self._cap is None:
            self._cap, self._next = self._open(), 0
        if key != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, int(key))
        ok, img = self._cap.read()
        if not ok or img is None:
            self._next = -1
            raise DataError(f"{self.path}: cannot decode frame {key} of {self.num_frames}")
        self._next = int(key) + 1
        return to_rgb_uint8(img, f"{self.path} frame {key}")

    def describe(self, key: int) -> str:
        return f"{self.path} frame {key}"

    def check(self, key: int) -> None:
        pass

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_cap"], state["_next"] = None, -1
        return state


# ---- the sequence -------------------------------------------------------------------------------

class FrameSequence:
    """A lazy, already-selected list of frames (every loader returns one).

    Attributes:
        name: sequence name (folder or file stem).
        root: the sequence folder (or the video file).
        kind: ``"tum"``, ``"iphone"``, ``"images"`` or ``"video"``.
        camera: raw camera of the stored images (with distortion).
        intrinsics: intrinsics of the frames as yielded (after undistortion, resize and crop).
        timestamps: (N,) float64 seconds of the selected frames.
        meta: parsed ``meta.json`` of a synthetic sequence, else None.
        source_indices: (N,) index of each frame in the full (associated) frame list.
    """

    def __init__(self, *, name: str, root: Path, kind: str, camera: CameraModel, source,
                 keys: list, timestamps: np.ndarray, source_indices: np.ndarray,
                 depth: list[Path] | None = None, depth_scale: float = TUM_DEPTH_SCALE,
                 poses: list[np.ndarray | None] | None = None, masks: list[Path] | None = None,
                 extras: dict[str, tuple[list[Path], str]] | None = None,
                 transform: ImageTransform | None = None, meta: dict | None = None) -> None:
        n = len(keys)
        if n == 0:
            raise DataError(f"{root}: empty sequence (no frames)")
        for label, lst in (("timestamps", timestamps), ("depth", depth), ("poses", poses),
                           ("masks", masks), *((k, v[0]) for k, v in (extras or {}).items())):
            if lst is not None and len(lst) != n:
                raise ValueError(f"FrameSequence: {label} has {len(lst)} entries for {n} frames")
        self.name = name
        self.root = Path(root)
        self.kind = kind
        self.camera = camera
        self.transform = transform or ImageTransform(camera)
        self.intrinsics: Intrinsics = self.transform.intrinsics
        self.timestamps = np.asarray(timestamps, dtype=np.float64)
        self.source_indices = np.asarray(source_indices, dtype=np.int64)
        self.meta = meta
        #: why the sequence has no ground truth (None when it has some), for messages
        self.gt_note: str | None = None if poses is not None else "no ground truth"
        self._source = source
        self._keys = list(keys)
        self._depth = depth
        self._depth_scale = float(depth_scale)
        self._poses = poses
        self._masks = masks
        self._extras = dict(extras or {})
        # fail early on files that are listed but absent (cheap: no image is read)
        for k in self._keys:
            source.check(k)
        for lst in (depth, masks, *(v[0] for v in self._extras.values())):
            for p in lst or ():
                if not Path(p).is_file():
                    raise DataError(f"{p}: file not found")

    # ---- contract --------------------------------------------------------------------------------
    @property
    def has_depth(self) -> bool:
        return self._depth is not None

    @property
    def has_gt(self) -> bool:
        return self._poses is not None and any(p is not None for p in self._poses)

    @property
    def has_mask(self) -> bool:
        return self._masks is not None

    def __len__(self) -> int:
        return len(self._keys)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def __getitem__(self, i) -> Frame:
        if isinstance(i, slice):
            raise TypeError("FrameSequence does not support slices; use stride/start/max_frames")
        n = len(self)
        i = int(i)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        return self._read(i)

    def gt_poses(self) -> list[np.ndarray | None]:
        """Ground-truth camera-to-world pose per frame (None where there is none); reads no image."""
        return list(self._poses) if self._poses is not None else [None] * len(self)

    def paths(self, i: int) -> dict[str, str]:
        """Where frame ``i`` comes from (for messages and debugging)."""
        out = {"rgb": self._source.describe(self._keys[i])}
        if self._depth is not None:
            out["depth"] = str(self._depth[i])
        if self._masks is not None:
            out["mask"] = str(self._masks[i])
        for k, (lst, _) in self._extras.items():
            out[k] = str(lst[i])
        return out

    def __repr__(self) -> str:
        k = self.intrinsics
        return (f"FrameSequence({self.kind} {self.name!r}, {len(self)} frames, {k.width}x{k.height}, "
                f"depth={self.has_depth}, gt={self.has_gt}, mask={self.has_mask})")

    # ---- reading ---------------------------------------------------------------------------------
    def _raw_size(self) -> tuple[int, int]:
        k = self.camera.intrinsics
        return k.width, k.height

    def _read(self, i: int) -> Frame:
        w, h = self._raw_size()
        key = self._keys[i]
        rgb = self._source.read(key)
        check_size(rgb, self._source.describe(key), w, h)
        rgb = self.transform.color(rgb).astype(np.float32) * np.float32(1.0 / 255.0)
        depth = None
        if self._depth is not None:
            depth = read_depth(self._depth[i], self._depth_scale)
            check_size(depth, self._depth[i], w, h)
            depth = self.transform.nearest(depth)
        mask = None
        if self._masks is not None:
            mask = read_mask(self._masks[i])
            check_size(mask, self._masks[i], w, h)
            mask = self.transform.nearest(mask)
        extras = None
        if self._extras:
            extras = {}
            for name, (lst, kind) in self._extras.items():
                p = lst[i]
                if kind == "rgb":
                    img = read_rgb_u8(p)
                    check_size(img, p, w, h)
                    extras[name] = (self.transform.color(img).astype(np.float32)
                                    * np.float32(1.0 / 255.0))
                else:
                    d = read_depth(p, self._depth_scale)
                    check_size(d, p, w, h)
                    extras[name] = self.transform.nearest(d)
        pose = None
        if self._poses is not None and self._poses[i] is not None:
            pose = np.array(self._poses[i], dtype=np.float64)
        return Frame(index=i, timestamp=float(self.timestamps[i]), rgb=rgb, depth=depth,
                     pose_c2w=pose, dynamic_mask=mask, extras=extras)


# ---- loaders ------------------------------------------------------------------------------------

def _transform(camera, resize, crop, undistort, undistort_depth) -> ImageTransform:
    return ImageTransform(camera, resize=resize, crop=crop, undistort=undistort,
                          undistort_depth=undistort_depth)


def _image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a colour image file (decoded: OpenCV reads no header alone)."""
    h, w = read_rgb_u8(path).shape[:2]
    return w, h


def _attach_depth_prior(depth_prior, stems, selected):
    """Depth-prior files for the selected frames, or None."""
    if depth_prior is None:
        return None
    return match_folder(Path(depth_prior), stems, selected, "depth prior")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: unreadable JSON ({e})") from None


def open_tum(root: Path, *, stride: int = 1, start: int = 0, max_frames: int | None = None,
             depth_prior=None, intrinsics=None, resize=None, crop=0, distortion=None,
             undistort: bool = True, undistort_depth: bool = True, depth_source: str = "sensor",
             depth_scale: float = TUM_DEPTH_SCALE, mask=None,
             assoc_max_diff: float = TUM_MAX_DIFF, gt_max_diff: float = TUM_MAX_DIFF,
             bonn_correction: bool | None = None) -> FrameSequence:
    """A TUM-format sequence (TUM RGB-D, Bonn, Wild-SLAM MoCap, ``mope synth`` output).

    * ``rgb.txt`` lists the frames. With ``depth.txt`` (and no depth prior), frames are the
      ``rgb``/``depth`` pairs of TUM's greedy one-to-one association within ``assoc_max_diff``
      (0.02 s, like ``associate.py``); rgb frames without a partner are dropped.
    * ``depth_source="prior"`` takes depth from ``depth_prior/<rgb stem>.png`` (synthetic
      sequences); ``depth_prior=FOLDER`` from any folder (see the module docstring for matching).
      With a depth prior all rgb.txt frames are kept.
    * ``groundtruth.txt`` (or ``pose.txt``): each frame gets the pose of the nearest ground-truth row if the frame
      time lies inside the ground-truth time span and the row is less than ``gt_max_diff`` away
      (the TUM evaluation's nearest-timestamp rule; no interpolation or extrapolation), else None.
      Bonn poses get :func:`bonn_correct_pose` (``bonn_correction=None``: when the camera is the
      ``bonn`` preset).
    * ``mask/`` (or ``mask=FOLDER``): ``Frame.dynamic_mask`` (value > 127 = dynamic);
      ``background_rgb/`` and ``background_depth/``: ``Frame.extras``; ``meta.json``: ``.meta``.
    """
    root = Path(root)
    rgb_ts, rgb_rows = read_tum_list(root / "rgb.txt")
    if len(rgb_ts) == 0:
        raise DataError(f"{root / 'rgb.txt'}: empty sequence (no frames listed)")
    camera = resolve_camera(intrinsics, folder=root, distortion=distortion,
                            image_size=lambda: _image_size(root / rgb_rows[0][0]))
    if depth_source not in ("sensor", "prior"):
        raise DataError(f"depth_source must be 'sensor' or 'prior', got {depth_source!r}")
    if depth_source == "prior":
        if depth_prior is not None:
            raise DataError("give either depth_source='prior' (the sequence's depth_prior/ folder) "
                            "or depth_prior=FOLDER, not both")
        depth_prior = root / "depth_prior"
        if not depth_prior.is_dir():
            raise DataError(f"{depth_prior}: depth_source='prior' but the folder does not exist")

    rgb_paths = [root / r[0] for r in rgb_rows]
    _refuse_one_file_for_all(root / "rgb.txt", rgb_rows)
    stems = [p.stem for p in rgb_paths]
    frame_ids = np.arange(len(rgb_ts))       # rgb.txt rows that are frames
    depth_rows = None
    if depth_prior is None and (root / "depth.txt").is_file():
        d_ts, d_rows = read_tum_list(root / "depth.txt")
        pairs = associate(rgb_ts, d_ts, assoc_max_diff)
        if not pairs:
            raise DataError(f"{root}: empty sequence: no rgb.txt entry ({len(rgb_ts)}) has a "
                            f"depth.txt entry ({len(d_ts)}) within {assoc_max_diff} s")
        frame_ids = np.array([i for i, _ in pairs])
        depth_rows = [root / d_rows[j][0] for _, j in pairs]
        _refuse_one_file_for_all(root / "depth.txt", d_rows)

    sel = select_indices(len(frame_ids), start=start, stride=stride, max_frames=max_frames,
                         where=str(root))
    ids = frame_ids[sel]
    for i in ids:  # before the side folders are matched to these names
        if not rgb_paths[i].is_file():
            raise DataError(f"{rgb_paths[i]}: file not found (listed in {root / 'rgb.txt'})")
    all_stems = [stems[i] for i in frame_ids]
    timestamps = rgb_ts[ids]

    depth = None
    if depth_prior is not None:
        strict = Path(depth_prior) == root / "depth_prior"
        depth = match_folder(Path(depth_prior), all_stems, sel, "depth prior",
                             allow_order=not strict)
    elif depth_rows is not None:
        depth = [depth_rows[k] for k in sel]

    masks = None
    if mask is not None:
        masks = match_folder(Path(mask), all_stems, sel, "mask", suffixes={".png"})
    elif (root / "mask").is_dir():
        masks = match_folder(root / "mask", all_stems, sel, "mask", suffixes={".png"},
                             allow_order=False)
    extras = {}
    for name, kind in (("background_rgb", "rgb"), ("background_depth", "depth")):
        if (root / name).is_dir():
            extras[name] = (match_folder(root / name, all_stems, sel, name, suffixes={".png"},
                                         allow_order=False), kind)

    poses = None
    gt_path = root / "groundtruth.txt"
    if not gt_path.is_file() and (root / "pose.txt").is_file():
        gt_path = root / "pose.txt"   # same format; WildGS-SLAM's TUM loader accepts it too
    gt_note = f"no ground truth: {root} has no groundtruth.txt (or pose.txt)"
    if gt_path.is_file() and not _has_rows(gt_path):
        gt_note = f"no ground truth: {gt_path} is empty (no pose rows)"
    elif gt_path.is_file():
        gt_ts, gt_T = read_tum_trajectory(gt_path)
        if bonn_correction is None:
            bonn_correction = camera.name == "bonn"
        if bonn_correction:
            gt_T = bonn_correct_pose(gt_T)
        k = nearest_in_span(timestamps, gt_ts, gt_max_diff)
        poses = [gt_T[j] if j >= 0 else None for j in k]
        if len(gt_ts) == 0:
            gt_note = f"no ground truth: {gt_path} is empty (no pose rows)"
        elif (k < 0).all():
            gt_note = (f"no ground truth: no pose of {gt_path} (t = {gt_ts[0]:.3f} .. "
                       f"{gt_ts[-1]:.3f}) lies within {gt_max_diff:g} s of a selected frame "
                       f"(t = {timestamps[0]:.3f} .. {timestamps[-1]:.3f}): no time overlap")
        else:
            gt_note = None

    meta = _read_json(root / "meta.json") if (root / "meta.json").is_file() else None
    seq = FrameSequence(
        name=root.name, root=root, kind="tum", camera=camera, source=ImageFiles(),
        keys=[rgb_paths[i] for i in ids], timestamps=timestamps, source_indices=sel,
        depth=depth, depth_scale=depth_scale, poses=poses, masks=masks, extras=extras,
        transform=_transform(camera, resize, crop, undistort, undistort_depth), meta=meta)
    seq.gt_note = gt_note
    return seq


def _refuse_one_file_for_all(list_path: Path, rows: list[list[str]]) -> None:
    """A list whose every row names the same image is a broken list (a copy-paste, a script
    that wrote one name): the SLAM would see one image as a frozen camera."""
    if len(rows) > 1 and len({r[0] for r in rows}) == 1:
        raise DataError(f"{list_path}: all {len(rows)} rows name the same file {rows[0][0]!r}")


def open_image_folder(folder: Path, *, pattern: str | None = None, kind: str = "images",
                      stride: int = 1, start: int = 0, max_frames: int | None = None,
                      depth_prior=None, intrinsics=None, resize=None, crop=0, distortion=None,
                      undistort: bool = True, undistort_depth: bool = True,
                      depth_scale: float = TUM_DEPTH_SCALE, mask=None, fps: float | None = None,
                      root: Path | None = None) -> FrameSequence:
    """Colour images of a folder (``pattern`` glob, else every png/jpg), natural sort order.

    Intrinsics from ``intrinsics=`` or ``intrinsics.txt`` in ``root`` (default: the folder);
    timestamps = index / ``fps`` (default 30).
    """
    folder = Path(folder)
    root = Path(root) if root is not None else folder
    if not folder.is_dir():
        raise DataError(f"{folder}: folder not found")
    files = (folder.glob(pattern) if pattern else
             (p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES))
    files = sorted((p for p in files if p.is_file()), key=lambda p: natural_key(p.name))
    if not files:
        raise DataError(f"{folder}: empty sequence (no {pattern or 'png/jpg'} images)")
    camera = resolve_camera(intrinsics, folder=root, distortion=distortion, guess_from_name=False,
                            image_size=lambda: _image_size(files[0]))
    fps = DEFAULT_FPS if fps is None else float(fps)
    if not fps > 0:
        raise DataError(f"fps must be positive, got {fps}")
    sel = select_indices(len(files), start=start, stride=stride, max_frames=max_frames,
                         where=str(folder))
    stems = [p.stem for p in files]
    depth = _attach_depth_prior(depth_prior, stems, sel)
    masks = match_folder(Path(mask), stems, sel, "mask", {".png"}) if mask is not None else None
    return FrameSequence(
        name=root.name, root=root, kind=kind, camera=camera, source=ImageFiles(),
        keys=[files[i] for i in sel], timestamps=sel / fps, source_indices=sel, depth=depth,
        depth_scale=depth_scale, masks=masks,
        transform=_transform(camera, resize, crop, undistort, undistort_depth))


def open_video(path: Path, *, stride: int = 1, start: int = 0, max_frames: int | None = None,
               depth_prior=None, intrinsics=None, resize=None, crop=0, distortion=None,
               undistort: bool = True, undistort_depth: bool = True,
               depth_scale: float = TUM_DEPTH_SCALE, mask=None, fps: float | None = None
               ) -> FrameSequence:
    """A video file, decoded lazily. Side-file stems for matching are ``000000``, ``000001``, ..."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    if intrinsics is None:
        for cand in (path.with_name(path.name + ".intrinsics.txt"),
                     path.with_name(path.stem + ".intrinsics.txt"),
                     path.parent / "intrinsics.txt"):
            if cand.is_file():
                intrinsics = cand
                break
    if intrinsics is None:
        raise DataError(f"no intrinsics for {path}: give them with mope run --intrinsics "
                        f"FILE | PRESET | 'fx fy cx cy width height' | 'fov DEGREES' (intrinsics= "
                        f"in Python), or write {path.name}.intrinsics.txt or intrinsics.txt next "
                        f"to the video ('fx fy cx cy width height [k1 k2 p1 p2 [k3]]')")
    source = VideoFrames(path)
    camera = resolve_camera(intrinsics, distortion=distortion,
                            image_size=lambda: source.read(0).shape[1::-1])
    fps = source.fps if fps is None else float(fps)
    if not fps > 0:
        raise DataError(f"fps must be positive, got {fps}")
    sel = select_indices(source.num_frames, start=start, stride=stride, max_frames=max_frames,
                         where=str(path))
    stems = [f"{i:06d}" for i in range(source.num_frames)]
    depth = _attach_depth_prior(depth_prior, stems, sel)
    masks = match_folder(Path(mask), stems, sel, "mask", {".png"}) if mask is not None else None
    return FrameSequence(
        name=path.stem, root=path, kind="video", camera=camera, source=source,
        keys=[int(i) for i in sel], timestamps=sel / fps, source_indices=sel, depth=depth,
        depth_scale=depth_scale, masks=masks,
        transform=_transform(camera, resize, crop, undistort, undistort_depth))


def _has_rows(path: Path) -> bool:
    """Whether a list file has a line that is neither blank nor a # comment."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return True  # let the reader name the problem
    return any(ln.strip() and not ln.lstrip().startswith("#") for ln in lines)


def open_sequence(path, *, stride: int = 1, start: int = 0, max_frames: int | None = None,
                  depth_prior=None, intrinsics=None, resize=None, crop=0, **opts
                  ) -> FrameSequence:
    """Open a sequence of any supported layout (see the module docstring for detection).

    Args:
        path: sequence folder or video file.
        stride, start, max_frames: frame selection, applied to the (associated) frame list.
        depth_prior: folder of per-frame depth (16-bit PNG, ``depth_scale`` units per metre, or
            ``.npy`` float metres) that replaces/provides ``Frame.depth``.
        intrinsics: preset name (fr1 fr2 fr3 bonn mocap), intrinsics file, Intrinsics,
            CameraModel or ``[fx, fy, cx, cy, w, h, *dist]``; default from the folder.
        resize: (W, H) output size before cropping; crop: pixels cut off each edge after resizing
            (int or (x, y)). The sequence's ``intrinsics`` match the output frames.
        **opts: ``distortion``, ``undistort``, ``undistort_depth``, ``depth_scale``, ``mask``
            (folder of dynamic masks), ``fps`` (image folders/video); TUM-like only:
            ``depth_source`` ("sensor" | "prior"), ``assoc_max_diff``, ``gt_max_diff``,
            ``bonn_correction``.
    """
    p = Path(path)
    common = dict(stride=stride, start=start, max_frames=max_frames, depth_prior=depth_prior,
                  intrinsics=intrinsics, resize=resize, crop=crop)
    tum_only = {"depth_source", "assoc_max_diff", "gt_max_diff", "bonn_correction"}
    known = {"distortion", "undistort", "undistort_depth", "depth_scale", "mask", "fps"} | tum_only
    unknown = set(opts) - known
    if unknown:
        raise TypeError(f"open_sequence: unknown option(s) {sorted(unknown)}; known: "
                        f"{sorted(known)}")
    if not p.exists():
        raise DataError(f"{p}: no such file or folder")
    if p.is_file():
        if p.suffix.lower() not in VIDEO_SUFFIXES:
            raise DataError(f"{p}: not a video file ({', '.join(sorted(VIDEO_SUFFIXES))}) and "
                            f"not a sequence folder")
        _no_tum_opts(p, opts, tum_only)
        return open_video(p, **common, **opts)
    if (p / "rgb.txt").is_file():
        opts.pop("fps", None)
        return open_tum(p, **common, **opts)
    _no_tum_opts(p, opts, tum_only)
    if (p / "rgb").is_dir() and any((p / "rgb").glob("frame*.png")):
        return open_image_folder(p / "rgb", pattern="frame*.png", kind="iphone", root=p,
                                 **common, **opts)
    if any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.iterdir()):
        return open_image_folder(p, **common, **opts)
    raise DataError(f"{p}: not a recognised sequence: expected rgb.txt (TUM format), "
                    f"rgb/frame*.png (Wild-SLAM iPhone), png/jpg images, or a video file")


def _no_tum_opts(p: Path, opts: dict, tum_only: set) -> None:
    bad = sorted(set(opts) & tum_only)
    if bad:
        raise DataError(f"{p}: option(s) {bad} apply to TUM-format sequences only")
