"""The mapper's persistent Adam (``mapping.keep_optimizer_state``): its moment rows follow the
map's Gaussians through insertion, pruning and densification (new rows start at zero), its
parameters are the map's current leaves, and over keyframes without map edits it is the same
optimiser as one torch Adam run by hand."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from mope.data import Intrinsics
from mope.errors import ConfigError
from mope.permanence import PermanenceConfig
from mope.slam.config import AblationConfig, MappingConfig, SlamConfig, apply_overrides
from mope.slam.gaussians import PARAMS, GaussianMap
from mope.slam.keyframes import Keyframe
from mope.slam.mapper import Mapper

from test_slam_scene import render_room

INTR = Intrinsics(40.0, 40.0, 16.0, 12.0, 32, 24)
K = torch.tensor(INTR.K, dtype=torch.float32)
LR = {"means": 1e-3, "log_scales": 5e-3, "quats": 1e-3, "opacity_logits": 5e-2, "colors": 5e-3}


def _mapper(gmap: GaussianMap, keep: bool = True, **cfg) -> Mapper:
    return Mapper(gmap, None, K, INTR.width, INTR.height,
                  MappingConfig(keep_optimizer_state=keep, **cfg), PermanenceConfig(),
                  AblationConfig(), backend="reference", seed=3)


def _random_map(n: int, scales=None) -> GaussianMap:
    """n Gaussians in the given order (``add`` would shuffle them)."""
    g = GaussianMap()
    s = torch.full((n,), 0.01) if scales is None else torch.as_tensor(scales, dtype=torch.float32)
    g.append_params({"means": torch.rand(n, 3), "quats": torch.nn.functional.normalize(
        torch.randn(n, 4), dim=1), "log_scales": s.log()[:, None].repeat(1, 3),
        "opacity_logits": torch.randn(n), "colors": torch.rand(n, 3)})
    return g


def _fill_state(m: Mapper, steps: int = 3) -> None:
    """A few Adam steps on random gradients: every moment row non-zero and distinct."""
    m.sync_optimizer()
    for _ in range(steps):
        for group in m.opt.param_groups:
            p = group["params"][0]
            p.grad = torch.randn_like(p)
        m.opt.step()


def _snapshot(m: Mapper) -> dict:
    return {g["name"]: {k: v.clone() for k, v in m.opt.state[g["params"][0]].items()}
            for g in m.opt.param_groups}


def _check_leaves(m: Mapper) -> None:
    """The optimiser holds the map's current leaves, and state for nothing else."""
    leaves = [getattr(m.map, g["name"]) for g in m.opt.param_groups]
    assert all(g["params"][0] is getattr(m.map, g["name"]) for g in m.opt.param_groups)
    assert all(any(k is leaf for leaf in leaves) for k in m.opt.state)
    assert sorted(g["name"] for g in m.opt.param_groups) == sorted(PARAMS)


def _check_rows(m: Mapper, old: dict, survivors: torch.Tensor, n_new: int) -> None:
    """Rows [:len(survivors)] are the old rows ``survivors`` exactly, the n_new after them 0."""
    k = len(survivors)
    assert len(m.map) == k + n_new
    for group in m.opt.param_groups:
        st = m.opt.state[group["params"][0]]
        was = old[group["name"]]
        assert torch.equal(st["step"], was["step"])  # the count of steps taken stays
        for key in ("exp_avg", "exp_avg_sq"):
            assert st[key].shape[0] == k + n_new
            assert torch.equal(st[key][:k], was[key][survivors])
            assert torch.equal(st[key][k:], torch.zeros_like(st[key][k:]))


def test_added_gaussians_get_zero_rows_and_the_old_rows_stay():
    m = _mapper(_random_map(6))
    _fill_state(m)
    old = _snapshot(m)
    m.map.add(torch.rand(4, 3), torch.rand(4, 3), torch.full((4,), 0.02), 0.5)
    m.sync_optimizer()
    _check_rows(m, old, torch.arange(6), 4)
    _check_leaves(m)


def test_pruned_gaussians_take_their_rows_with_them():
    m = _mapper(_random_map(7))
    _fill_state(m)
    old = _snapshot(m)
    gone = torch.tensor([False, True, False, False, True, True, False])
    m.map.remove(gone)
    m.sync_optimizer()
    _check_rows(m, old, torch.tensor([0, 2, 3, 6]), 0)
    _check_leaves(m)


def test_densification_keeps_the_survivors_rows_and_zeros_clones_and_children():
    # rows 1 and 4 are large (split: the parent goes, two children come), 0 and 2 small (cloned:
    # the original stays, a copy comes); 3 and 5 are cold
    m = _mapper(_random_map(6, scales=[0.01, 0.2, 0.01, 0.01, 0.3, 0.2]))
    _fill_state(m)
    old = _snapshot(m)
    grad = torch.tensor([1.0, 1.0, 1.0, 0.0, 1.0, 0.0])
    assert m.map.densify(grad, 0.5, 0.05, 100) == 4  # (counts each split once)
    m.sync_optimizer()
    _check_rows(m, old, torch.tensor([0, 2, 3, 5]), 2 * 2 + 2)
    _check_leaves(m)


def test_edits_between_two_syncs_compose():
    """Insert, prune, densify, insert again, then one sync (as a keyframe does it)."""
    m = _mapper(_random_map(5, scales=[0.01, 0.2, 0.01, 0.01, 0.01]))
    _fill_state(m)
    old = _snapshot(m)
    m.map.add(torch.rand(2, 3), torch.rand(2, 3), torch.full((2,), 0.01), 0.5)  # rows 5, 6: new
    m.map.remove(torch.tensor([False, False, True, False, False, True, False]))  # 0 1 3 4 6
    m.map.densify(torch.tensor([0.0, 1.0, 0.0, 0.0, 0.0]), 0.5, 0.05, 100)  # split old row 1
    m.map.add(torch.rand(1, 3), torch.rand(1, 3), torch.full((1,), 0.01), 0.5)
    m.sync_optimizer()
    # map now: old 0, 3, 4, the new one inserted first (zero), two children, the last insert
    assert len(m.map) == 3 + 1 + 2 + 1
    _check_rows(m, old, torch.tensor([0, 3, 4]), 4)
    _check_leaves(m)


def test_mapper_densify_and_prune_then_optimise_leaves_no_stale_tensors():
    """Through the mapper: optimise() densifies and prunes mid-call; after it the optimiser's
    parameters are the map's leaves and every state row belongs to a Gaussian of the map."""
    rgb, depth = render_room(np.eye(4), INTR)
    kf = _keyframe(rgb, depth)
    m = _mapper(GaussianMap(), densify_every=2, densify_grad=0.0, densify_max_fraction=0.1,
                densify_total_fraction=None)
    m.insert(kf)
    m.optimise([kf], 7, train_uncertainty=False)
    assert m.stats["densified"] > 0
    _check_leaves(m)
    for group in m.opt.param_groups:
        st = m.opt.state[group["params"][0]]
        assert st["exp_avg"].shape == group["params"][0].shape
        assert int(st["step"]) == 7


def test_opacity_decay_zeroes_only_the_decayed_rows_first_moment():
    m = _mapper(_random_map(5))
    _fill_state(m)
    old = _snapshot(m)
    decayed = torch.tensor([False, True, False, True, False])
    op = m.map.opacity
    m.map.set_opacity(torch.where(decayed, op * 0.5, op))
    m._reset_momentum("opacity_logits", decayed)
    _check_leaves(m)
    st = m.opt.state[m.map.opacity_logits]
    want = old["opacity_logits"]["exp_avg"].clone()
    want[1] = want[3] = 0
    assert torch.equal(st["exp_avg"], want)
    assert torch.equal(st["exp_avg_sq"], old["opacity_logits"]["exp_avg_sq"])
    for name in ("means", "colors"):  # the other parameters of those rows keep theirs
        assert torch.equal(m.opt.state[getattr(m.map, name)]["exp_avg"], old[name]["exp_avg"])


def _keyframe(rgb, depth, pose=None) -> Keyframe:
    pose = torch.eye(4, dtype=torch.float64) if pose is None else pose
    return Keyframe(index=0, pose_c2w=pose, rgb=torch.from_numpy(rgb),
                    depth=torch.from_numpy(depth), p=torch.zeros(24, 32),
                    beta=torch.full((24, 32), 0.3), feats=None, m_sem=None)


def _copy(g: GaussianMap) -> GaussianMap:
    h = GaussianMap()
    h.append_params(g.select(torch.arange(len(g))))
    return h


@pytest.mark.parametrize("keep", [True, False])
def test_two_keyframes_equal_one_hand_run_adam_when_the_map_does_not_change(keep):
    """Two optimise() calls (two keyframes, no insertion, no densification) against torch Adam
    stepped by hand over the same losses: with the state kept it is one Adam over both calls,
    without it a fresh Adam per call; each setting matches its own and not the other's."""
    from mope.geometry import se3_exp

    torch.manual_seed(0)
    P1 = se3_exp(torch.tensor([0.05, 0.0, 0.02, 0.0, 0.05, 0.0], dtype=torch.float64))
    kfs = [_keyframe(*render_room(np.eye(4), INTR)),
           _keyframe(*render_room(P1.numpy(), INTR), P1)]
    g = GaussianMap()
    m = _mapper(g, keep=keep)
    m.insert(kfs[0])
    start = _copy(g)
    calls = [([kfs[0]], 5), (kfs, 6)]
    for window, iters in calls:
        m.optimise(window, iters, train_uncertainty=False, densify=False)

    def by_hand(one_adam: bool) -> GaussianMap:
        h = _copy(start)
        loss_of = _mapper(h, keep=False)  # only its loss
        rng = random.Random(3)
        opt = None
        for window, iters in calls:
            if opt is None or not one_adam:
                opt = torch.optim.Adam([{"params": [getattr(h, n)], "lr": LR[n]} for n in LR],
                                       eps=1e-15)
            for it in range(iters):
                kf = window[-1] if it == 0 else rng.choice(window)
                opt.zero_grad()
                loss_of._frame_loss(kf, False).backward()
                opt.step()
                with torch.no_grad():
                    h.quats.data = torch.nn.functional.normalize(h.quats.data, dim=1)
        return h

    same, other = by_hand(keep), by_hand(not keep)
    for name in PARAMS:
        torch.testing.assert_close(getattr(g, name), getattr(same, name), rtol=0, atol=1e-7)
    assert max(float((getattr(g, n) - getattr(other, n)).detach().abs().max()) for n in PARAMS) \
        > 1e-4
    if keep:
        assert int(m.opt.state[g.means]["step"]) == 11
    else:
        assert m.opt is None


def test_the_switch_is_a_flag():
    assert apply_overrides(SlamConfig(), {"mapping.keep_optimizer_state": False}) \
        .mapping.keep_optimizer_state is False
    with pytest.raises(ConfigError, match=r"mapping\.keep_optimizer_state"):
        apply_overrides(SlamConfig(), {"mapping.keep_optimizer_state": 1})
