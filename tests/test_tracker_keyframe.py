"""The tracker's second reference, the last keyframe's own image: on a textured plane seen
from three poses (the frame, the map's render at a predicted pose, the keyframe elsewhere), the
alignment must stay at the frame's true pose when both references agree, and the keyframe must
pull a biased map's optimum back toward the truth, the more the heavier it weighs."""

from __future__ import annotations

import torch

from mope.geometry import se3_exp
from mope.slam.config import TrackingConfig
from mope.slam.tracker import KeyframeReference, Tracker, align

H, W = 96, 128
K = torch.tensor([[110.0, 0, 64.0], [0, 110.0, 48.0], [0, 0, 1.0]], dtype=torch.float64)
N = torch.tensor([0.2, -0.15, -1.0], dtype=torch.float64)
N = N / N.norm()   # plane n . X = d in the world (the frame-0 camera), facing the cameras
D_PLANE = -2.0


def _view(c2w: torch.Tensor, shift_x: float = 0.0):
    """Gray (H,W) and depth (H,W) of the plane from camera pose c2w; its texture is fixed on
    the plane in world x, y (``shift_x`` moves the texture on the surface: a biased map)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5,
                          torch.arange(W, dtype=torch.float64) + 0.5, indexing="ij")
    ray = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)
    R, o = c2w[:3, :3], c2w[:3, 3]
    dirs = ray @ R.T
    lam = (D_PLANE - N @ o) / (dirs @ N)       # depth along the camera's z (ray z = 1)
    X = o + lam[..., None] * dirs
    x, y = X[..., 0] - shift_x, X[..., 1]
    gray = 0.5 + 0.15 * torch.sin(9 * x) * torch.cos(7 * y) + 0.1 * torch.sin(4 * x + 5 * y)
    return gray.float(), lam.float()


def _track(keyframe_weight: float, map_shift: float, keyframe_levels: int = 1,
           keyframes: int = 1) -> float:
    """Position error (mm) of the tracked frame, with 1 or 2 keyframes as references."""
    cur = se3_exp(torch.tensor([0.02, -0.01, 0.015, 0.01, -0.02, 0.005], dtype=torch.float64))
    ref = se3_exp(torch.tensor([0.024, -0.006, 0.01, 0.012, -0.017, 0.004], dtype=torch.float64))
    poses = [se3_exp(torch.tensor([-0.03, 0.02, -0.01, -0.01, 0.015, -0.01], dtype=torch.float64)),
             se3_exp(torch.tensor([0.05, 0.01, 0.02, 0.01, -0.01, 0.02], dtype=torch.float64))]
    g, d = _view(cur)
    rg, rd = _view(ref, map_shift)
    cfg = TrackingConfig(keyframe_weight=keyframe_weight, keyframe_levels=keyframe_levels,
                         iterations=(30, 20, 20), convergence_eps=1e-9)
    refs = []
    for kf in poses[:keyframes]:
        kg, kd = _view(kf)
        refs.append(KeyframeReference(kg, kd, kd > 0, torch.linalg.inv(kf) @ ref))
    T, _, _ = align(g, d, torch.ones(H, W), rg, rd, torch.ones(H, W), K.float(), cfg, refs)
    est = ref @ T
    return 1000 * float((est[:3, 3] - cur[:3, 3]).norm())


def test_the_keyframe_term_recovers_the_pose_and_corrects_a_biased_map():
    exact_map = _track(0.0, 0.0)
    assert exact_map < 0.3    # the map alone, unbiased: at the truth
    assert _track(1.0, 0.0) < 0.3   # both references consistent: still at the truth
    biased_map = _track(0.0, 0.01)   # the map's texture 1 cm off on its surface
    assert biased_map > 2.0
    both = _track(1.0, 0.01)
    keyframe_led = _track(20.0, 0.01)
    # the keyframe, at its own pose, pulls toward the truth; the more weight, the closer
    assert keyframe_led < both < 0.8 * biased_map
    assert keyframe_led < 0.25 * biased_map
    # on both pyramid levels (128 and 64 px wide here) as well
    assert _track(1.0, 0.0, keyframe_levels=2) < 0.3
    assert _track(20.0, 0.01, keyframe_levels=2) < 0.25 * biased_map


def test_two_keyframes_pull_harder_than_one_against_a_biased_map():
    """Each keyframe adds its own residuals: with two, the biased map's share of the normal
    equations falls from a half to a third, so the estimate lies closer to the truth."""
    biased_map = _track(0.0, 0.01)
    one, two = _track(1.0, 0.01), _track(1.0, 0.01, keyframes=2)
    assert two < 0.9 * one < 0.9 * biased_map
    assert _track(1.0, 0.0, keyframes=2) < 0.3  # consistent references: at the truth


def test_the_tracker_builds_a_keyframes_maps_once_and_drops_them_with_the_keyframe(monkeypatch):
    """A keyframe reference with a key has its maps built on the first frame it serves and
    reused after (the same pose to the bit as maps built afresh); a keyframe no longer among
    the references is forgotten."""
    from mope.slam import tracker as tracker_mod

    built = []
    real = tracker_mod.keyframe_maps
    monkeypatch.setattr(tracker_mod, "keyframe_maps",
                        lambda kref, *a: built.append(kref.key) or real(kref, *a))
    cur = se3_exp(torch.tensor([0.02, -0.01, 0.015, 0.01, -0.02, 0.005], dtype=torch.float64))
    ref = se3_exp(torch.tensor([0.024, -0.006, 0.01, 0.012, -0.017, 0.004], dtype=torch.float64))
    kfs = [se3_exp(torch.tensor(x, dtype=torch.float64)) for x in
           ([-0.03, 0.02, -0.01, -0.01, 0.015, -0.01], [0.05, 0.01, 0.02, 0.01, -0.01, 0.02])]
    g, d = _view(cur)
    rg, rd = _view(ref, 0.01)
    rgb = g[..., None].expand(H, W, 3)

    pose_of = {None: kfs, 3: kfs[0], 7: kfs[1], 9: kfs[0]}

    def refs(keys):
        out = []
        for i, key in enumerate(keys):
            kf = kfs[i] if key is None else pose_of[key]
            kg, kd = _view(kf)
            out.append(KeyframeReference(kg, kd, kd > 0, torch.linalg.inv(kf) @ ref, key))
        return out

    def track(tr, keys):
        return tr.track(rgb, d, torch.ones(H, W), rg[..., None].expand(H, W, 3), rd,
                        torch.ones(H, W), K.float(), ref, refs(keys)).pose_c2w

    fresh = track(Tracker(TrackingConfig()), [None, None])
    assert built == [None, None]   # no key: built in align, every call
    built.clear()
    tr = Tracker(TrackingConfig())
    first, again = track(tr, [3, 7]), track(tr, [3, 7])
    assert built == [3, 7]         # once per keyframe
    assert torch.equal(first, fresh) and torch.equal(again, fresh)
    built.clear()
    track(tr, [7, 9])              # keyframe 3 left, 9 came: only 9 is built
    assert built == [9] and sorted(tr._kf_maps) == [7, 9]


def _far(jumps: list[float], **cfg) -> tuple[bool, float, str]:
    """Track the plane frame from a prediction 2-3 cm away after committing results whose
    distances from their predictions were ``jumps`` (m); the flag, the distance, the reason."""
    from dataclasses import replace

    from mope.slam.tracker import TrackResult

    cur = se3_exp(torch.tensor([0.02, -0.01, 0.015, 0.01, -0.02, 0.005], dtype=torch.float64))
    pred = se3_exp(torch.tensor([0.035, -0.02, 0.02, 0.012, -0.017, 0.004], dtype=torch.float64))
    g, d = _view(cur)
    rg, rd = _view(pred)
    tracker = Tracker(TrackingConfig(keyframe_weight=0.0, **{"max_jump_ratio": 2.5, **cfg}))
    done = TrackResult(torch.eye(4, dtype=torch.float64), False, "", 1.0, 1.0, (1.0, 0.0), 5)
    for j in jumps:
        tracker.commit(replace(done, info={"jump_t": j}))
    rgb, r_rgb = (x[..., None].expand(H, W, 3) for x in (g, rg))
    res = tracker.track(rgb, d, torch.ones(H, W), r_rgb, rd, torch.ones(H, W), K.float(), pred)
    assert not res.lost and 1000 * float((res.pose_c2w[:3, 3] - cur[:3, 3]).norm()) < 1.0
    return res.far_from_prediction, res.info["jump_t"], res.reason


def test_a_pose_far_beyond_the_recent_distances_from_the_prediction_is_flagged():
    """``tracking.max_jump_ratio``: a pose this many times further from its prediction than the
    median of the last committed frames is flagged for a second alignment; not with fewer than
    five frames behind it, not when the recent frames moved as far, not when off."""
    far, jump, reason = _far([0.004] * 5)
    assert 0.015 < jump < 0.025  # the prediction is ~2 cm off the truth
    assert far and "from the prediction > 2.5 x median 0.40 cm" in reason
    assert not _far([0.004] * 4)[0]                 # too little history
    assert not _far([jump / 2.4] * 5)[0]            # within 2.5 x the median
    assert _far([jump / 2.6] * 5)[0]
    assert not _far([0.004] * 5, max_jump_ratio=0.0)[0]    # the default with sensor depth
    # the median, not the mean: one large distance among small ones does not hide a jump
    assert _far([0.004, 0.004, 0.2, 0.004, 0.004])[0]
