"""How far the tracker sits from the truth against a map built at the true keyframe poses.

Runs the System on a synthetic sequence (any folder with groundtruth.txt) with every keyframe
stored at its ground-truth pose, so the map holds no pose error of its own. For each tracked
frame it then reports, in mm from the true position:

* ``pred``     the constant-velocity prediction,
* ``tracked``  the tracker's result from that prediction (what the run uses),
* ``from_gt``  the tracker's result when started at the true pose against the map rendered there
  (and the recent keyframes, as in a run),
* ``kf_only``  the tracker's result against the recent keyframes' own images and depth alone
  (the tracker's further references, ``tracking.keyframe_weight`` and ``keyframe_count``): the
  last keyframe takes the map's place, the ones before it stay further references; started at
  the last keyframe's pose.

``from_gt`` far from zero means the alignment's optimum itself lies off the truth (the map's
rendering, the resolution, the residual model), not its convergence; ``tracked`` ~ ``from_gt``
means starting closer would not help. It also prints where ``from_gt`` lies: its mean offset in
the camera's axes and along the direction of motion (negative: behind the truth), and the shift
of the map rendered at the true pose against the frame (OpenCV's ECC alignment, pixels at
tracking resolution), which tells an offset of the map's image from one of the alignment, once
for its colour and once for its depth (a colour offset without a depth offset: the map's texture
has moved on its surface).
docs/decisions.md has the measurements.

    python scripts/tracking_bias.py DATA [--frames 60] [--set mapping.resolution_scale=0.75 ...]

It subclasses ``System`` and overrides two of its steps (``_make_keyframe``, ``_track``), so it
follows them when they change.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> int:
    from mope.slam.api import open_for_slam
    from mope.slam.config import parse_overrides, preset_config
    from mope.slam.gaussians import render_map
    from mope.slam.system import System, _resize, keyframe_reference
    from mope.slam.tracker import to_gray

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides, e.g. mapping.resolution_scale=0.75")
    a = ap.parse_args(argv)
    cfg = preset_config("mope", {"semantic.kind": "none", **parse_overrides(a.set)})
    seq = open_for_slam(a.data, cfg)
    frames = [seq[i] for i in range(min(a.frames, len(seq)))]
    if frames[0].pose_c2w is None:
        raise SystemExit(f"{a.data}: no ground truth for frame 0")
    # the run starts at the identity: the truth expressed relative to the first frame
    first_inv = np.linalg.inv(frames[0].pose_c2w)
    truth = {f.index: torch.tensor(first_inv @ f.pose_c2w, dtype=torch.float64) for f in frames}
    rows = []

    class TruthKeyframes(System):
        def _make_keyframe(self, index, pose, *rest):
            return super()._make_keyframe(index, truth[index].to(pose.device), *rest)

        def _track(self, s):
            super()._track(s)
            if s.first or s.state.lost:
                return
            g = truth[self._index]
            gd = g.to(self.device)
            c = self.cam.track
            r = render_map(self.map, gd.float(), c.K, c.w, c.h, self.backend)
            refs = self._keyframe_references(gd)
            from_gt = self.tracker.track(s.rgb_t, s.depth_t, _resize(s.weight, c.hw), r.color,
                                         r.depth, r.alpha, c.K, gd.float(), refs)

            def mm(pose):
                d = torch.linalg.inv(g) @ pose.detach().cpu().to(torch.float64)
                return 1000 * float(d[:3, 3].norm())
            # from_gt's offset in the true camera's axes and along the true motion
            off_w = from_gt.pose_c2w.detach().cpu().to(torch.float64)[:3, 3] - g[:3, 3]
            v = g[:3, 3] - truth[self._index - 1][:3, 3]
            along = float(off_w @ v) / max(float(v.norm()), 1e-12)
            *before, kf = self.keyframes.recent(cfg.tracking.keyframe_count)
            if not refs:  # the run's rule: the keyframe term is off
                before = []
            g_kf = truth[kf.index].to(kf.pose_c2w.device)
            ref = keyframe_reference(kf, g_kf, c.hw, cfg.permanence.tau_ins)
            kf_only = self.tracker.track(s.rgb_t, s.depth_t, _resize(s.weight, c.hw),
                                         ref.gray[..., None].expand(-1, -1, 3),
                                         ref.depth, ref.valid.float(), c.K, g_kf.float(),
                                         [keyframe_reference(k, g_kf, c.hw,
                                                             cfg.permanence.tau_ins)
                                          for k in before])
            shift = _image_shift(to_gray(s.rgb_t), r, cfg.tracking.alpha_valid)
            dshift = _depth_shift(s.depth_t, r, cfg.tracking.alpha_valid)
            kf_mm = float("nan") if kf_only.lost else mm(kf_only.pose_c2w)
            rows.append((self._index, mm(s.pose_pred), mm(s.track.pose_c2w),
                         mm(from_gt.pose_c2w), *(1000 * (g[:3, :3].T @ off_w)).tolist(),
                         1000 * along, *shift, *dshift, kf_mm))

    system = TruthKeyframes(cfg, seq.intrinsics)
    try:
        for f in frames:
            system._index = f.index
            system.process(f)
    finally:
        system.close()
    r = np.array(rows)
    print(f"{a.data}: {len(r)} tracked frames, keyframes at their true poses"
          + (f", {' '.join(a.set)}" if a.set else ""))
    print("error from the true position, mm: pred / tracked / from_gt")
    print(f"  mean {r[:, 1].mean():.2f} / {r[:, 2].mean():.2f} / {r[:, 3].mean():.2f}"
          f"   median {np.median(r[:, 1]):.2f} / {np.median(r[:, 2]):.2f} / "
          f"{np.median(r[:, 3]):.2f}")
    x, y, z = r[:, 4:7].mean(0)
    print(f"from_gt's mean offset, mm: camera x {x:+.2f}  y {y:+.2f}  z {z:+.2f}; "
          f"along the motion {r[:, 7].mean():+.2f}")
    n = len(r)
    thirds = [r[i * n // 3:(i + 1) * n // 3, 8] for i in range(3)]
    print(f"map at the true pose against the frame, px: x {np.nanmean(r[:, 8]):+.3f} "
          f"y {np.nanmean(r[:, 9]):+.3f} (x by thirds of the frames: "
          + " / ".join(f"{np.nanmean(t):+.3f}" for t in thirds) + ")")
    print(f"its depth against the frame's, px: x {np.nanmean(r[:, 10]):+.3f} "
          f"y {np.nanmean(r[:, 11]):+.3f}")
    print(f"against the recent keyframes' images alone (kf_only, {cfg.tracking.keyframe_count}),"
          f" mm: mean {np.nanmean(r[:, 12]):.2f}"
          f"   median {np.nanmedian(r[:, 12]):.2f}")
    return 0


def _image_shift(gray, render, alpha_min: float) -> tuple[float, float]:
    """Translation (x, y) in pixels by which the render's image content sits from the frame's
    gray (H,W), over the render's pixels more opaque than ``alpha_min`` (the tracker's own
    validity rule: an un-mapped border, whose un-premultiplied colour is noise, would otherwise
    pull the shift)."""
    from mope.slam.tracker import to_gray

    a = render.alpha.detach().clamp_min(1e-3)[..., None]
    rg = to_gray((render.color.detach() / a).clamp(0, 1)).cpu().numpy().astype(np.float32)
    fg = gray.detach().cpu().numpy().astype(np.float32)
    return _ecc_shift(fg, rg, render.alpha.detach().cpu().numpy() > alpha_min)


def _depth_shift(depth, render, alpha_min: float) -> tuple[float, float]:
    """As ``_image_shift`` for the render's depth against the frame's depth (H,W), 0 = hole.
    The frame's holes take the render's value: that pulls the shift toward zero by about the
    holes' share of the pixels (a few % on the sensor's edge bands), where leaving them at 0
    makes them the strongest edges in the image, and filling them from their neighbours moves
    the depth edges they lie on."""
    rd = render.depth.detach().cpu().numpy().astype(np.float32)
    fd = depth.detach().cpu().numpy().astype(np.float32)
    return _ecc_shift(np.where(fd > 0, fd, rd), rd, render.alpha.detach().cpu().numpy() > alpha_min)


def _ecc_shift(template: np.ndarray, image: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """Translation (x, y) in pixels of ``image``'s content from ``template``'s (both (H,W)
    float32) over ``image``'s ``valid`` pixels: OpenCV's ECC alignment with a translation-only
    model (iterative, sub-pixel; phase correlation's peak centroid overstates shifts below a
    pixel). NaN when it does not converge (a blank render)."""
    import cv2

    # eroded: the image gradients at the mask's edge see what lies beyond it
    mask = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8))
    warp = np.eye(2, 3, dtype=np.float32)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
    try:
        _, warp = cv2.findTransformECC(template, image, warp, cv2.MOTION_TRANSLATION, crit, mask, 1)
    except cv2.error:
        return float("nan"), float("nan")
    return float(warp[0, 2]), float(warp[1, 2])


if __name__ == "__main__":
    raise SystemExit(main())
