"""Gaussian-level post-cleanup on a synthetic scene whose answer is known by construction."""

import pytest
import torch

from mope.permanence import (PermanenceConfig, cleanup_candidates, decay_opacity, dynamic_ratio,
                             gaussian_dynamic_evidence)
from mope.permanence.cleanup import select_for_decay

H, W = 40, 50
FX, CX, CY = 40.0, 25.0, 20.0
K = torch.tensor([[FX, 0.0, CX], [0.0, FX, CY], [0.0, 0.0, 1.0]])
NK = 5


def _pose_x(x):
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = x
    return T


def _pix(p, k):
    """pixel (row, col) of world point p in keyframe k (camera at x = 0.1 k, no rotation)."""
    x, y, z = p
    u = FX * (x - 0.1 * k) / z + CX
    v = FX * y / z + CY
    return int(v // 1), int(u // 1)


def _scene():
    """A wall at z = 3 seen by 5 keyframes moving along x; a person at z = 1.5 in keyframes 0-2."""
    poses = torch.stack([_pose_x(0.1 * k) for k in range(NK)])
    depths = torch.full((NK, H, W), 3.0)
    post = torch.zeros(NK, H, W)
    ghost = (0.0, 0.0, 1.5)
    for k in range(3):  # the person stands where the ghost is, seen as dynamic
        r, c = _pix(ghost, k)
        depths[k, r - 3: r + 4, c - 3: c + 4] = 1.5
        post[k, r - 3: r + 4, c - 3: c + 4] = 0.9
    pts = {
        "static": (0.2, 0.4, 3.0),          # on the wall, always seen, never dynamic
        "ghost": ghost,                      # the person's Gaussian, left behind
        "ghost_faint": (0.01, 0.01, 1.5),    # same evidence but already faded
        "behind_ghost": (0.0, 0.0, 3.0),     # wall behind the person: hidden in kf 0-2
        "behind_wall": (0.3, -0.2, 4.0),     # never depth-consistent
        "out_of_frame": (10.0, 0.0, 3.0),
        "behind_camera": (0.0, 0.0, -1.0),
        "tol_in": (0.2, -0.5, 3.1),          # |3.1 - 3| <= max(5 % of 3, 8 cm)
        "tol_out": (-0.2, -0.1, 3.2),        # 0.2 > 0.15
        "partial": (0.35, 0.45, 3.0),        # dynamic in one keyframe only
        "at_threshold": (-0.3, 0.6, 3.0),    # p == 0.45 is not a dynamic hit (strictly above)
    }
    r, c = _pix(pts["partial"], 4)
    post[4, r, c] = 0.5
    for k in range(NK):
        r, c = _pix(pts["at_threshold"], k)
        post[k, r, c] = 0.45
    names = list(pts)
    means = torch.tensor([pts[n] for n in names])
    return names, means, poses, depths, post


EXPECT = {  # (observations, dynamic hits), by construction
    "static": (5, 0), "ghost": (3, 3), "ghost_faint": (3, 3), "behind_ghost": (2, 0),
    "behind_wall": (0, 0), "out_of_frame": (0, 0), "behind_camera": (0, 0), "tol_in": (5, 0),
    "tol_out": (0, 0), "partial": (5, 1), "at_threshold": (5, 0),
}


@pytest.mark.parametrize("chunk", [1, 2, 8])
def test_evidence_counts_known_by_construction(chunk):
    names, means, poses, depths, post = _scene()
    obs, dyn = gaussian_dynamic_evidence(means, poses, depths, post, K, chunk=chunk)
    assert obs.shape == dyn.shape == (len(names),)
    got = {n: (int(o), int(d)) for n, o, d in zip(names, obs, dyn)}
    assert got == EXPECT


def test_candidates_and_decay_remove_only_the_ghost():
    names, means, poses, depths, post = _scene()
    cfg = PermanenceConfig()
    opacity = torch.full((len(names),), 0.6)
    opacity[names.index("ghost_faint")] = 0.05
    obs, dyn = gaussian_dynamic_evidence(means, poses, depths, post, K)
    r = dynamic_ratio(obs, dyn)
    assert float(r[names.index("partial")]) == pytest.approx(0.2)
    assert float(r[names.index("out_of_frame")]) == 0.0
    cand = cleanup_candidates(obs, dyn, opacity, min_obs=cfg.cleanup_min_obs,
                              min_dyn=cfg.cleanup_min_dyn, min_ratio=cfg.cleanup_min_ratio,
                              min_opacity=cfg.cleanup_min_opacity)
    assert [n for n, c in zip(names, cand) if c] == ["ghost"]
    # max_fraction 1 so the tiny scene is not capped; the cap is tested below
    new = decay_opacity(opacity, cand, cfg.rho, cfg.alpha_min, max_fraction=1.0, ratio=r)
    g = names.index("ghost")
    assert float(new[g]) == pytest.approx(0.6 * 0.45)
    others = torch.ones(len(names), dtype=torch.bool)
    others[g] = False
    assert torch.equal(new[others], opacity[others])
    # repeated passes: 0.6 -> 0.27 -> 0.1215 -> 0.0547, then it is no longer a candidate
    alpha = opacity
    history = []
    for _ in range(5):
        cand = cleanup_candidates(obs, dyn, alpha)
        alpha = decay_opacity(alpha, cand, 0.45, 0.03, 1.0, r)
        history.append(float(alpha[g]))
    assert history[:3] == pytest.approx([0.27, 0.1215, 0.054675])
    assert history[3] == history[2] == history[4]


def test_candidate_rule_thresholds():
    obs = torch.tensor([2, 2, 4, 4, 1, 3, 2])
    dyn = torch.tensor([2, 1, 2, 3, 1, 2, 2])
    op = torch.tensor([0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.08])
    c = cleanup_candidates(obs, dyn, op, min_obs=2, min_dyn=2, min_ratio=0.55, min_opacity=0.08)
    # ratio 1 ok | dyn < 2 | ratio 0.5 < 0.55 | 0.75 ok | obs < 2 | 0.667 ok | opacity not > 0.08
    assert c.tolist() == [True, False, False, True, False, True, False]


def test_decay_floor_and_never_raises():
    op = torch.tensor([0.8, 0.05, 0.02, 0.5])
    cand = torch.tensor([True, True, True, False])
    new = decay_opacity(op, cand, rho=0.45, alpha_min=0.03, max_fraction=1.0)
    assert new.tolist() == pytest.approx([0.36, 0.03, 0.02, 0.5])


def test_decay_cap_prefers_highest_ratio():
    N = 100
    op = torch.full((N,), 0.5)
    cand = torch.zeros(N, dtype=torch.bool)
    cand[10:20] = True
    ratio = torch.zeros(N)
    ratio[10:20] = torch.tensor([0.6, 0.9, 0.7, 1.0, 0.65, 0.95, 0.8, 0.56, 0.85, 0.75])
    ratio[50] = 1.0  # a non-candidate with a high ratio is never chosen
    new = decay_opacity(op, cand, 0.45, 0.03, max_fraction=0.05, ratio=ratio)
    decayed = torch.nonzero(new < 0.5)[:, 0].tolist()
    assert len(decayed) == 5  # 5 % of all 100 Gaussians
    assert sorted(decayed) == sorted([13, 15, 11, 18, 16])  # ratios 1.0, 0.95, 0.9, 0.85, 0.8
    # equal ratios: the more opaque goes first
    op2 = op.clone()
    op2[10:20] = torch.linspace(0.2, 0.65, 10)
    sel = select_for_decay(cand, 0.03, torch.where(cand, 1.0, 0.0), op2)
    assert torch.nonzero(sel)[:, 0].tolist() == [17, 18, 19]
    # fewer candidates than the cap: all of them
    assert torch.equal(select_for_decay(cand, 0.5, ratio, op), cand)


def test_shape_errors():
    names, means, poses, depths, post = _scene()
    with pytest.raises(ValueError, match="means"):
        gaussian_dynamic_evidence(means[:, :2], poses, depths, post, K)
    with pytest.raises(ValueError, match="depths"):
        gaussian_dynamic_evidence(means, poses, depths[:2], post[:2], K)
    with pytest.raises(ValueError, match="posteriors"):
        gaussian_dynamic_evidence(means, poses, depths, post[..., :10], K)
    with pytest.raises(ValueError, match="opacity"):
        cleanup_candidates(torch.zeros(3, dtype=torch.long), torch.zeros(3, dtype=torch.long),
                           torch.zeros(4))
    with pytest.raises(ValueError, match="candidates"):
        decay_opacity(torch.zeros(3), torch.zeros(4, dtype=torch.bool))
