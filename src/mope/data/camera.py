"""Camera models of the supported datasets and the image pipeline undistort -> resize -> edge crop.

Intrinsics values are used exactly as published by each dataset (the convention of every TUM-based
Gaussian-splatting SLAM code); see :class:`mope.data.frame.Intrinsics` for the projection model.

Sources of the presets:

* TUM RGB-D fr1/fr2/fr3: the TUM "file formats" page (intrinsic calibration of the Kinect); the
  distortion coefficients of fr1/fr2 are the ones of that page, as also used by WildGS-SLAM's configs
  (``configs/Static/TUM_RGBD/freiburg1_desk.yaml``, ``configs/Dynamic/TUM_RGBD/freiburg2_*.yaml``).
  fr3 images are already undistorted by the recording software (no distortion).
* Bonn RGB-D Dynamic: WildGS-SLAM ``configs/Dynamic/Bonn/bonn_dynamic.yaml``.
* Wild-SLAM MoCap: WildGS-SLAM ``configs/Dynamic/Wild_SLAM_Mocap/wild_slam_mocap.yaml`` (its comment:
  "intrinsic is slightly different per seq"; pass ``intrinsics=`` / ``distortion=`` to override).

Distortion follows OpenCV's model ``(k1, k2, p1, p2[, k3 ...])``.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from mope.data.frame import DataError, Intrinsics


@dataclass(frozen=True)
class CameraModel:
    """Raw camera of a dataset: pinhole intrinsics of the stored images plus lens distortion.

    Attributes:
        intrinsics: intrinsics of the stored (distorted) image, at its stored size.
        distortion: OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...]), or None.
        name: preset name or source description (for messages).
    """

    intrinsics: Intrinsics
    distortion: tuple[float, ...] | None = None
    name: str = ""

    def __post_init__(self) -> None:
        if self.distortion is not None:
            d = tuple(float(v) for v in self.distortion)
            if len(d) not in (4, 5, 8, 12, 14):
                raise DataError(f"camera {self.name or ''}: distortion needs 4, 5, 8, 12 or 14 "
                                f"coefficients (OpenCV model), got {len(d)}")
            if not all(np.isfinite(d)):
                raise DataError(f"camera {self.name or ''}: distortion coefficients must be finite")
            _check_distortion(d, self.name)
            # all-zero coefficients mean "no distortion": skip the remap entirely
            object.__setattr__(self, "distortion", d if any(v != 0.0 for v in d) else None)

    @property
    def is_distorted(self) -> bool:
        return self.distortion is not None


#: largest plausible |k1|, |k2|, |k3| of OpenCV's polynomial model (real calibrations: |k| < ~3)
MAX_RADIAL = 10.0
#: largest plausible |p1|, |p2| (tangential; real lenses: ~1e-3)
MAX_TANGENTIAL = 1.0
#: largest plausible coefficient of the rational / thin-prism models (8, 12, 14 coefficients),
#: whose numerator and denominator terms grow together (calibrations reach tens to hundreds)
MAX_RATIONAL = 1000.0


def _check_distortion(d: tuple[float, ...], name: str) -> None:
    """DataError naming the coefficient when it is beyond what a calibration produces."""
    names = ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tx", "ty"]
    for i, v in enumerate(d):
        n = names[i]
        limit = (MAX_TANGENTIAL if n in ("p1", "p2") else
                 MAX_RATIONAL if len(d) > 5 else MAX_RADIAL)
        if abs(v) > limit:
            raise DataError(f"camera {name or ''}: distortion {n} = {v:g} is implausible "
                            f"(|{n}| <= {limit:g} for OpenCV's model; coefficients in order "
                            f"k1 k2 p1 p2 [k3 ...])")


def _preset(name: str, fx, fy, cx, cy, w, h, dist=None) -> CameraModel:
    return CameraModel(Intrinsics(fx, fy, cx, cy, w, h), None if dist is None else tuple(dist), name)


#: Camera presets by name (see the module docstring for sources).
PRESETS: dict[str, CameraModel] = {
    "fr1": _preset("fr1", 517.3, 516.5, 318.6, 255.3, 640, 480,
                   (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": _preset("fr2", 520.9, 521.0, 325.1, 249.7, 640, 480,
                   (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": _preset("fr3", 535.4, 539.2, 320.1, 247.6, 640, 480),
    "bonn": _preset("bonn", 542.822841, 542.576870, 315.593520, 237.756098, 640, 480,
                    (0.039903, -0.099343, -0.000730, -0.000144, 0.0)),
    "mocap": _preset("mocap", 647.2167358398438, 646.4154663085938, 643.1209716796875,
                     365.55963134765625, 1280, 720,
                     (-0.0550149604678154, 0.06560786068439484, -0.0005061274860054255,
                      0.0004771310486830771, -0.021717390045523643)),
}

# Folder-name patterns -> preset, checked on the sequence folder's own name only: a parent's name
# says nothing reliable about the camera (a folder of Bonn results holding any sequence).
_NAME_PATTERNS: list[tuple[re.Pattern, str]] = [
    (re.compile(r"freiburg1|(^|[^a-z0-9])fr1([^0-9]|$)"), "fr1"),
    (re.compile(r"freiburg2|(^|[^a-z0-9])fr2([^0-9]|$)"), "fr2"),
    (re.compile(r"freiburg3|(^|[^a-z0-9])fr3([^0-9]|$)"), "fr3"),
    (re.compile(r"rgbd_bonn|bonn"), "bonn"),
    (re.compile(r"mocap"), "mocap"),
]


def preset_for_path(path: Path) -> str | None:
    """Preset name guessed from the sequence folder's own name (not its parents'), or None."""
    low = Path(path).absolute().name.lower()
    for pattern, name in _NAME_PATTERNS:
        if pattern.search(low):
            return name
    return None


def read_intrinsics_file(path: Path) -> CameraModel:
    """Parse an intrinsics file: one line ``fx fy cx cy width height [k1 k2 p1 p2 [k3 ...]]``.

    ``#`` starts a comment; commas are accepted as separators. Raises DataError naming the file.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DataError(f"{path}: intrinsics file is not text (not UTF-8: byte {e.start})"
                        ) from None
    except OSError as e:
        raise DataError(f"{path}: cannot read intrinsics file ({e.strerror or e})") from None
    lines = [ln.split("#", 1)[0].replace(",", " ").strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if len(lines) != 1:
        raise DataError(f"{path}: intrinsics file must hold exactly one line "
                        f"'fx fy cx cy width height [distortion...]', found {len(lines)}")
    try:
        vals = [float(v) for v in lines[0].split()]
    except ValueError:
        raise DataError(f"{path}: intrinsics line is not numeric: {lines[0]!r}") from None
    if len(vals) < 6:
        raise DataError(f"{path}: intrinsics line needs 'fx fy cx cy width height', got "
                        f"{len(vals)} numbers")
    return camera_from_values(vals, source=str(path))


def camera_from_values(vals: Sequence[float], source: str = "intrinsics") -> CameraModel:
    """CameraModel from ``[fx, fy, cx, cy, width, height, *distortion]``; errors name ``source``."""
    vals = [float(v) for v in vals]
    if len(vals) < 6:
        raise DataError(f"{source}: need fx fy cx cy width height, got {len(vals)} values")
    w, h = vals[4], vals[5]
    if w != int(w) or h != int(h):
        raise DataError(f"{source}: width and height must be integers, got {w} x {h}")
    try:
        return CameraModel(Intrinsics(vals[0], vals[1], vals[2], vals[3], int(w), int(h)),
                           tuple(vals[6:]) or None, source)
    except DataError as e:
        raise DataError(f"{source}: {e}") from None


#: How to give a camera (the message of every "no intrinsics" error).
INTRINSICS_HINT = ("give them with mope run --intrinsics FILE | PRESET | 'fx fy cx cy width height' "
                   f"| 'fov DEGREES' (presets: {', '.join(PRESETS)}; intrinsics= in Python), or "
                   "put an intrinsics.txt holding the line 'fx fy cx cy width height [k1 k2 p1 p2 "
                   "[k3]]' in the folder")

#: Horizontal fields of view (degrees) that ``'fov DEGREES'`` accepts: a pinhole model without
#: distortion is a poor description of wider lenses, and narrower ones are telephoto.
FOV_RANGE = (20.0, 150.0)
_FOV = re.compile(r"^\s*h?fov\s*[=:]?\s*([-+0-9.eE]+)\s*(?:deg|degrees?)?\s*$", re.IGNORECASE)


def parse_fov(text: str) -> float | None:
    """The degrees of ``'fov 70'`` / ``'hfov=70'`` / ``'fov:70deg'``, or None when ``text`` is
    not a field of view. A number outside :data:`FOV_RANGE` raises DataError."""
    m = _FOV.match(text)
    if m is None:
        return None
    try:
        deg = float(m.group(1))
    except ValueError:
        raise DataError(f"intrinsics {text!r}: the field of view is not a number") from None
    lo, hi = FOV_RANGE
    if not lo <= deg <= hi:
        raise DataError(f"intrinsics {text!r}: a horizontal field of view of {deg:g} degrees is "
                        f"outside {lo:g}..{hi:g} (a phone's main camera films at about 60-70)")
    return deg


def camera_from_fov(hfov_deg: float, width: int, height: int, source: str = "") -> CameraModel:
    """Pinhole camera of a horizontal field of view: fx = fy = (width / 2) / tan(hfov / 2),
    the principal point at the image centre (width / 2, height / 2), square pixels, no
    distortion. A stand-in for a calibration, for footage whose camera nobody measured."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return CameraModel(Intrinsics(float(f), float(f), width / 2, height / 2, int(width),
                                  int(height)), None, source or f"fov {hfov_deg:g}")


def _numbers(text: str) -> list[float] | None:
    """The numbers of ``text`` when it is 6 or more of them (commas or spaces), else None."""
    parts = text.replace(",", " ").split()
    try:
        vals = [float(v) for v in parts]
    except ValueError:
        return None
    return vals if len(vals) >= 6 else None


def resolve_camera(intrinsics, *, folder: Path | None = None, distortion=None,
                   guess_from_name: bool = True,
                   image_size: Callable[[], tuple[int, int]] | None = None) -> CameraModel:
    """The camera of a sequence.

    Order: the ``intrinsics`` argument (a preset name, a path to an intrinsics file, an
    :class:`Intrinsics`, a :class:`CameraModel`, ``[fx, fy, cx, cy, w, h, *dist]``, or
    ``'fov DEGREES'``, a horizontal field of view, see :func:`camera_from_fov`), else
    ``folder/intrinsics.txt``, else a preset guessed from the folder name (TUM-like sequences only).
    ``distortion`` (if given) replaces the distortion coefficients. ``image_size`` returns the
    stored images' (width, height); only a field of view needs it. Raises DataError if none
    applies.
    """
    cam: CameraModel | None = None
    fov = parse_fov(intrinsics) if isinstance(intrinsics, str) else None
    if fov is not None:
        if image_size is None:
            raise DataError(f"intrinsics {intrinsics!r}: a field of view needs the image size, "
                            f"which this input does not give; give 'fx fy cx cy width height'")
        w, h = image_size()
        cam = camera_from_fov(fov, w, h)
        k = cam.intrinsics
        print(f"mope: camera from a {fov:g} degree horizontal field of view: fx = fy = "
              f"{k.fx:.1f} px, principal point at the centre of the {w}x{h} images, no "
              f"distortion (a calibration is better)", file=sys.stderr)
    elif intrinsics is not None:
        if isinstance(intrinsics, CameraModel):
            cam = intrinsics
        elif isinstance(intrinsics, Intrinsics):
            cam = CameraModel(intrinsics, None, "intrinsics argument")
        elif isinstance(intrinsics, str) and intrinsics.lower() in PRESETS:
            cam = PRESETS[intrinsics.lower()]
        elif isinstance(intrinsics, str) and _numbers(intrinsics) is not None:
            # "fx fy cx cy width height [dist...]" as one string (mope run --intrinsics)
            cam = camera_from_values(_numbers(intrinsics), source=f"intrinsics {intrinsics!r}")
        elif isinstance(intrinsics, (str, Path)):
            p = Path(intrinsics)
            if not p.is_file():
                raise DataError(f"intrinsics {str(intrinsics)!r}: neither a preset "
                                f"({', '.join(PRESETS)}), nor an existing file, nor the values "
                                f"'fx fy cx cy width height', nor 'fov DEGREES'")
            cam = read_intrinsics_file(p)
        else:
            try:
                vals = list(intrinsics)
            except TypeError:
                raise DataError(f"intrinsics: unsupported value {intrinsics!r}") from None
            cam = camera_from_values(vals, source="intrinsics argument")
    elif folder is not None and (Path(folder) / "intrinsics.txt").is_file():
        cam = read_intrinsics_file(Path(folder) / "intrinsics.txt")
    elif folder is not None and guess_from_name:
        name = preset_for_path(Path(folder))
        if name is not None:
            cam = PRESETS[name]
            print(f"mope: camera preset {name!r} (from the folder name {Path(folder).name!r}; "
                  f"an intrinsics.txt in the folder overrides it)", file=sys.stderr)
    if cam is None:
        where = f" for {folder}" if folder is not None else ""
        raise DataError(f"no intrinsics{where}: {INTRINSICS_HINT}")
    if distortion is not None:
        cam = CameraModel(cam.intrinsics, tuple(distortion) or None, cam.name)
    return cam


def _as_pair(value, what: str) -> tuple[int, int]:
    if isinstance(value, (int, np.integer)):
        return int(value), int(value)
    try:
        a, b = value
    except (TypeError, ValueError):
        raise DataError(f"{what}: expected an int or a pair (x, y), got {value!r}") from None
    return int(a), int(b)


@dataclass
class ImageTransform:
    """Undistort (optional) -> resize to ``resize`` (W, H) -> crop ``crop`` pixels off each edge.

    Cropping after resizing removes the black/invalid border that undistortion and resizing leave
    (as WildGS-SLAM does with its ``H_edge``/``W_edge``). ``crop`` is an int (same on all edges) or
    ``(x, y)``: x columns off the left and right, y rows off the top and bottom.
    Colour uses bilinear (area when shrinking); depth and masks use nearest so depth is never
    blended across edges.

    Attributes:
        camera: raw camera of the stored images.
        resize: output size (W, H) before cropping, or None for the stored size.
        crop: edge border to remove after resizing.
        undistort: remove lens distortion (only if the camera has distortion).
        undistort_depth: remap depth/masks with the same undistortion map (nearest). TUM/Bonn depth
            is registered to the raw colour image, so it must follow the colour image to stay
            pixel-aligned; WildGS-SLAM leaves depth untouched (set False to reproduce that).
    """

    camera: CameraModel
    resize: tuple[int, int] | None = None
    crop: int | tuple[int, int] = 0
    undistort: bool = True
    undistort_depth: bool = True
    intrinsics: Intrinsics = field(init=False)

    def __post_init__(self) -> None:
        src = self.camera.intrinsics
        if self.resize is not None:
            rw, rh = _as_pair(self.resize, "resize")
            if rw <= 0 or rh <= 0:
                raise DataError(f"resize: width and height must be positive, got {rw} x {rh}")
            self.resize = (rw, rh)
        cx, cy = _as_pair(self.crop, "crop")
        if cx < 0 or cy < 0:
            raise DataError(f"crop: must be >= 0, got {self.crop!r}")
        self._crop = (cx, cy)
        w, h = self.resize if self.resize is not None else (src.width, src.height)
        if w - 2 * cx <= 0 or h - 2 * cy <= 0:
            raise DataError(f"crop: {self.crop!r} px per edge leaves nothing of a {w} x {h} image")
        k = src.scaled(w / src.width, h / src.height) if (w, h) != (src.width, src.height) else src
        # Intrinsics.scaled rounds the size; force the exact requested size
        k = Intrinsics(k.fx, k.fy, k.cx, k.cy, w, h)
        self.intrinsics = k.cropped(cx, cy, w - 2 * cx, h - 2 * cy) if (cx or cy) else k
        self._maps = None
        if self.undistort and self.camera.is_distorted:
            K = src.K
            # new camera matrix = K: the undistorted image keeps the published intrinsics
            self._maps = cv2.initUndistortRectifyMap(
                K, np.asarray(self.camera.distortion, np.float64), None, K,
                (src.width, src.height), cv2.CV_32FC1)

    # ---- per image kind -------------------------------------------------------------------------
    def color(self, img: np.ndarray) -> np.ndarray:
        """(H0, W0, C) stored image -> (H, W, C) output image (same dtype)."""
        if self._maps is not None:
            img = cv2.remap(img, *self._maps, interpolation=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if self.resize is not None and (img.shape[1], img.shape[0]) != self.resize:
            shrink = self.resize[0] < img.shape[1] and self.resize[1] < img.shape[0]
            img = cv2.resize(img, self.resize,
                             interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return self._cropped(img)

    def nearest(self, img: np.ndarray) -> np.ndarray:
        """(H0, W0[, C]) depth / mask -> output size, nearest-neighbour only (bool kept)."""
        is_bool = img.dtype == bool
        if is_bool:
            img = img.astype(np.uint8)
        if self._maps is not None and self.undistort_depth:
            img = cv2.remap(img, *self._maps, interpolation=cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if self.resize is not None and (img.shape[1], img.shape[0]) != self.resize:
            # NEAREST_EXACT samples the source pixel under the output pixel centre (plain NEAREST
            # is shifted by half a pixel); keeps depth aligned with the area-resized colour
            img = cv2.resize(img, self.resize, interpolation=cv2.INTER_NEAREST_EXACT)
        img = self._cropped(img)
        return img.astype(bool) if is_bool else img

    def _cropped(self, img: np.ndarray) -> np.ndarray:
        cx, cy = self._crop
        if cx or cy:
            img = img[cy:img.shape[0] - cy, cx:img.shape[1] - cx]
        return np.ascontiguousarray(img)
