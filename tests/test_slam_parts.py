"""Unit tests of the SLAM parts: tracker, config, Gaussian map PLY, insertion gating."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mope.data import Intrinsics
from mope.geometry import project, se3_exp, transform_points, invert_pose
from mope.slam.config import (SlamConfig, apply_overrides, config_from_dict, config_to_dict,
                              load_config)
from mope.slam.gaussians import SH_C0, GaussianMap
from mope.slam.tracker import Tracker
from mope.slam.config import TrackingConfig

from test_slam_scene import render_room

INTR = Intrinsics(200.0, 200.0, 80.0, 60.0, 160, 120)
K = torch.tensor(INTR.K, dtype=torch.float32)


def _t(a):
    return torch.from_numpy(np.ascontiguousarray(a))


# ------------------------------------------------------------------ tracker


def test_tracker_recovers_known_pose_offset():
    """Frame rendered at P0 (analytic ray cast) is the 'map render'; frame at P1 = P0 exp(xi) is
    the current frame: the tracker must return P1 from the prediction P0."""
    P0 = np.eye(4)
    P0[:3, 3] = [0.1, -0.05, 0.2]
    xi = torch.tensor([0.015, -0.01, 0.02, 0.01, -0.012, 0.006], dtype=torch.float64)
    P1 = (torch.from_numpy(P0) @ se3_exp(xi)).numpy()
    rgb0, d0 = render_room(P0, INTR)
    rgb1, d1 = render_room(P1, INTR)
    res = Tracker(TrackingConfig()).track(_t(rgb1), _t(d1), torch.ones(120, 160), _t(rgb0), _t(d0),
                                          torch.ones(120, 160), K, torch.from_numpy(P0))
    assert not res.lost, res.reason
    err_t = np.linalg.norm(res.pose_c2w.numpy()[:3, 3] - P1[:3, 3])
    R_err = res.pose_c2w.numpy()[:3, :3].T @ P1[:3, :3]
    err_r = math.degrees(math.acos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)))
    start_t = np.linalg.norm(P0[:3, 3] - P1[:3, 3])
    assert err_t < 1e-3 < start_t  # < 1 mm from a 2.7 cm offset
    assert err_r < 0.05


def test_tracker_exposure_compensation():
    """A global gain/offset on the current image is absorbed by (a, b)."""
    P0 = np.eye(4)
    xi = torch.tensor([0.01, 0.005, -0.01, 0.0, 0.01, 0.0], dtype=torch.float64)
    P1 = se3_exp(xi).numpy()
    rgb0, d0 = render_room(P0, INTR)
    rgb1, d1 = render_room(P1, INTR)
    dark = rgb1 * 0.8 + 0.05
    res = Tracker(TrackingConfig(exposure_prior=1e-2)).track(
        _t(dark), _t(d1), torch.ones(120, 160), _t(rgb0), _t(d0), torch.ones(120, 160), K,
        torch.from_numpy(P0))
    assert np.linalg.norm(res.pose_c2w.numpy()[:3, 3] - P1[:3, 3]) < 2e-3
    a, b = res.exposure
    # I_render = a I_t + b with I_t = 0.8 I + 0.05  =>  a = 1.25, b = -0.0625
    assert a == pytest.approx(1.25, abs=0.03) and b == pytest.approx(-0.0625, abs=0.02)


def test_tracker_ignores_high_posterior_region():
    """A 'person' (a textured box near the camera that moved between the frames) covers a third
    of the current frame. With weight 0 there ((1 - p) w, p = 1) the pose is recovered exactly;
    counting it (p = 0) gives a clearly worse pose."""
    P0 = np.eye(4)
    xi = torch.tensor([0.02, 0.0, 0.01, 0.0, 0.01, 0.0], dtype=torch.float64)
    P1 = se3_exp(xi).numpy()
    rgb0, d0 = render_room(P0, INTR)
    rgb1, d1 = render_room(P1, INTR)
    # the blob: a fronto-parallel patch 1.2 m in front of the camera with its own texture
    blob = np.zeros((120, 160), bool)
    blob[20:100, 20:75] = True
    yy, xx = np.mgrid[0:120, 0:160]
    rgb1 = rgb1.copy()
    d1 = d1.copy()
    rgb1[blob] = np.stack([0.5 + 0.4 * np.sin(xx[blob] / 3.0), 0.3 + 0.2 * np.cos(yy[blob] / 4.0),
                           0.5 + 0.3 * np.sin((xx[blob] + yy[blob]) / 5.0)], -1)
    d1[blob] = 1.2
    cfg = TrackingConfig()
    errs = {}
    for name, p in (("weighted", blob.astype(np.float32)), ("unweighted", np.zeros_like(d1))):
        res = Tracker(cfg).track(_t(rgb1), _t(d1), _t(1 - p), _t(rgb0), _t(d0),
                                 torch.ones(120, 160), K, torch.from_numpy(P0))
        errs[name] = np.linalg.norm(res.pose_c2w.numpy()[:3, 3] - P1[:3, 3])
    assert errs["weighted"] < 1.5e-3
    assert errs["unweighted"] > 2 * errs["weighted"]


def test_tracker_flags_divergence_when_nothing_overlaps():
    rgb0, d0 = render_room(np.eye(4), INTR)
    res = Tracker(TrackingConfig()).track(_t(rgb0), _t(d0), torch.ones(120, 160), _t(rgb0),
                                          _t(d0), torch.zeros(120, 160), K,
                                          torch.eye(4, dtype=torch.float64))
    assert res.lost and "valid pixels" in res.reason
    assert torch.equal(res.pose_c2w, torch.eye(4, dtype=torch.float64))


def _offset_pair():
    """(current rgb, depth, render rgb, depth, P0, P1): the current frame is 2.7 cm / 0.9 deg
    from the render pose P0."""
    P0 = np.eye(4)
    xi = torch.tensor([0.015, -0.01, 0.02, 0.01, -0.012, 0.006], dtype=torch.float64)
    P1 = (torch.from_numpy(P0) @ se3_exp(xi)).numpy()
    rgb0, d0 = render_room(P0, INTR)
    rgb1, d1 = render_room(P1, INTR)
    return _t(rgb1), _t(d1), _t(rgb0), _t(d0), P0, P1


def test_tracker_high_residual_is_flagged_not_lost_and_the_median_follows():
    """A residual far above the running median marks the frame, but does not refuse it (a scene
    change raises the residual too); once committed, such residuals move the median."""
    rgb1, d1, rgb0, d0, P0, P1 = _offset_pair()
    ones = torch.ones(120, 160)
    tr = Tracker(TrackingConfig())
    clean = tr.track(rgb1, d1, ones, rgb0, d0, ones, K, torch.from_numpy(P0))
    assert not clean.lost and not clean.high_residual
    # history of residuals 10x below this frame's -> flagged; pose still the tracked one
    tr.history = [clean.residual / 10] * 5
    noisy_rgb = rgb1 + 0.1 * torch.from_numpy(np.random.default_rng(0).standard_normal(
        rgb1.shape)).float()
    res = tr.track(noisy_rgb, d1, ones, rgb0, d0, ones, K, torch.from_numpy(P0))
    assert res.high_residual and not res.lost, res.reason
    assert np.linalg.norm(res.pose_c2w.numpy()[:3, 3] - P1[:3, 3]) < 3e-3
    for _ in range(TrackingConfig().residual_history):
        tr.commit(res)
    again = tr.track(noisy_rgb, d1, ones, rgb0, d0, ones, K, torch.from_numpy(P0))
    assert not again.high_residual  # the median now holds such residuals


def test_tracker_recovers_after_consecutive_lost_frames():
    """With a pose-jump limit below the true motion every frame is 'lost' (the prediction is
    returned); after max_lost_frames of them the alignment is accepted again (re-anchoring)."""
    rgb1, d1, rgb0, d0, P0, P1 = _offset_pair()
    ones = torch.ones(120, 160)
    cfg = TrackingConfig(max_translation_jump=0.01, max_lost_frames=3)
    tr = Tracker(cfg)
    for _ in range(cfg.max_lost_frames):
        res = tr.track(rgb1, d1, ones, rgb0, d0, ones, K, torch.from_numpy(P0))
        assert res.lost and "pose jump" in res.reason
        assert np.allclose(res.pose_c2w.numpy(), P0)
        tr.commit(res)
    res = tr.track(rgb1, d1, ones, rgb0, d0, ones, K, torch.from_numpy(P0))
    assert not res.lost and "recovered" in res.reason
    assert np.linalg.norm(res.pose_c2w.numpy()[:3, 3] - P1[:3, 3]) < 1e-3
    tr.commit(res)
    assert tr.consecutive_lost == 0
    # a failure that is not a pose jump is never waived
    tr.consecutive_lost = 10
    empty = tr.track(rgb1, d1, ones, rgb0, d0, torch.zeros(120, 160), K, torch.from_numpy(P0))
    assert empty.lost and "valid pixels" in empty.reason


def test_robust_weight_is_the_irls_weight_of_its_loss():
    """w(r) = rho'(r) / r for the textbook losses (written out here, differentiated by autograd):
    Cauchy rho = k^2/2 log(1 + (r/k)^2), Huber rho = r^2/2 inside k, k|r| - k^2/2 outside."""
    from mope.slam.tracker import robust_weight

    k = 2.5
    r = torch.linspace(-20, 20, 401, dtype=torch.float64)
    r = r[r.abs() > 1e-3].requires_grad_(True)
    losses = {"cauchy": 0.5 * k * k * torch.log1p((r / k) ** 2),
              "huber": torch.where(r.abs() <= k, 0.5 * r * r, k * r.abs() - 0.5 * k * k)}
    for name, rho in losses.items():
        (psi,) = torch.autograd.grad(rho.sum(), r)
        w = robust_weight(r.detach(), k, name)
        assert torch.allclose(w, psi / r.detach(), rtol=1e-9, atol=1e-12), name
        assert float(w.max()) <= 1.0 and float(w.min()) > 0.0
    # Cauchy redescends: a 20-sigma residual keeps 1.5 % of its weight (Huber: 12.5 %), and its
    # pull w r falls with |r| beyond k (Huber's stays at k)
    big = torch.tensor([20.0], dtype=torch.float64)
    assert float(robust_weight(big, k, "cauchy")) == pytest.approx(1 / (1 + 64))
    assert float(robust_weight(big, k, "huber")) == pytest.approx(k / 20)
    with pytest.raises(ValueError, match="robust_kernel"):
        robust_weight(big, k, "tukey")


# ------------------------------------------------------------------ config


def test_config_overrides_and_unknown_key():
    cfg = apply_overrides(SlamConfig(), {"permanence.tau_ins": 0.5, "mapping.iterations": 7,
                                         "tracking.iterations": [3, 2]})
    assert cfg.permanence.tau_ins == 0.5 and cfg.mapping.iterations == 7
    assert cfg.tracking.iterations == (3, 2)
    with pytest.raises(ValueError) as e:
        apply_overrides(SlamConfig(), {"permanence.tau_inss": 0.5})
    msg = str(e.value)
    assert "permanence.tau_inss" in msg and "tau_ins" in msg and "rho" in msg
    with pytest.raises(ValueError, match="mapping.iterations"):
        apply_overrides(SlamConfig(), {"mapping.iterations": "many"})
    with pytest.raises(ValueError, match="method.*it is now preset"):
        apply_overrides(SlamConfig(), {"method": "memoryless"})
    # values: the error names the field
    for key, bad in (("tracking.robust_kernel", "tukey"), ("tracking.robust_scale", 0.0),
                     ("tracking.sigma_depth", -1.0), ("tracking.iterations", []),
                     ("tracking.max_residual_ratio", 1.0)):
        with pytest.raises(ValueError, match=key.split(".")[1]):
            apply_overrides(SlamConfig(), {key: bad})
    for kw in ({"robust_kernel": "tukey"}, {"pyramid_levels": True}, {"robust_scale": "2"},
               {"iterations": (3, -1)}):
        with pytest.raises(ValueError, match=f"tracking.{next(iter(kw))}"):
            TrackingConfig(**kw)
    assert TrackingConfig(max_lost_frames=0, iterations=[4]).max_lost_frames == 0
    # a key of an earlier version says what replaced it
    with pytest.raises(ValueError, match="tracking.huber.*robust_scale"):
        apply_overrides(SlamConfig(), {"tracking.huber": 1.5})


def test_parse_overrides_reads_json_values_and_names_a_bad_item():
    from mope.slam.config import parse_overrides

    got = parse_overrides(["mapping.iterations=10", "semantic.kind=none", "x.flag=false",
                           "tracking.iterations=[3, 2]", "a.b=1e9", "s.t=a=b"])
    assert got == {"mapping.iterations": 10, "semantic.kind": "none", "x.flag": False,
                   "tracking.iterations": [3, 2], "a.b": 1e9, "s.t": "a=b"}
    cfg = apply_overrides(SlamConfig(), parse_overrides(["mapping.densify_grad=1e9"]))
    assert cfg.mapping.densify_grad == 1e9
    for bad in ("mapping.iterations", "=3"):
        with pytest.raises(ValueError, match=f"override '{bad}' is not KEY=VALUE"):
            parse_overrides([bad])


def test_config_roundtrip_and_file(tmp_path):
    cfg = apply_overrides(SlamConfig(), {"keyframes.window": 3, "ablation.opacity_decay": False})
    d = config_to_dict(cfg)
    assert config_from_dict(d) == cfg
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"permanence": {"rho": 0.3}}))
    loaded = load_config(f)
    assert loaded.permanence.rho == 0.3 and loaded.keyframes.window == SlamConfig().keyframes.window
    f.write_text(json.dumps({"bogus": 1}))
    with pytest.raises(ValueError, match="c.json.*bogus"):
        load_config(f)


# ------------------------------------------------------------------ Gaussian map


def test_gaussian_map_ply_roundtrip(tmp_path):
    from plyfile import PlyData

    g = GaussianMap()
    gen = torch.Generator().manual_seed(0)
    n = 50
    q = torch.randn(n, 4, generator=gen)
    g.add(torch.randn(n, 3, generator=gen), torch.rand(n, 3, generator=gen),
          torch.rand(n, 3, generator=gen) * 0.1 + 0.01, torch.rand(n, generator=gen) * 0.8 + 0.1,
          q / q.norm(dim=1, keepdim=True))
    path = tmp_path / "map.ply"
    g.to_ply(path)
    v = PlyData.read(str(path))["vertex"]
    names = v.data.dtype.names
    assert names[:9] == ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2")
    assert "f_rest_44" in names and names[-8:] == ("opacity", "scale_0", "scale_1", "scale_2",
                                                   "rot_0", "rot_1", "rot_2", "rot_3")
    # the 3DGS convention, checked on the raw file values
    np.testing.assert_allclose(v["f_dc_1"], (g.colors[:, 1].detach().numpy() - 0.5) / SH_C0,
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(1 / (1 + np.exp(-v["opacity"])), g.opacity.numpy(), atol=1e-5)
    h = GaussianMap.from_ply(path)
    for name in ("means", "colors", "log_scales", "opacity_logits"):
        torch.testing.assert_close(getattr(h, name).detach(), getattr(g, name).detach(),
                                   atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(h.quats.detach().abs(), g.quats.detach().abs(), atol=1e-5,
                               rtol=1e-5)
    bad = tmp_path / "bad.ply"
    bad.write_text("not a ply")
    with pytest.raises(ValueError, match="bad.ply"):
        GaussianMap.from_ply(bad)


def test_densification_adds_at_most_its_total_fraction_of_the_inserted_gaussians():
    """densify_total_fraction bounds what densification adds over the whole run: 0.5 of 40
    inserted is 20, so after 15 added only 5 more come, then none, however hot the gradients;
    None leaves only max_gaussians (and the per-call fraction)."""
    from mope.permanence import PermanenceConfig
    from mope.slam.config import AblationConfig, MappingConfig
    from mope.slam.mapper import Mapper

    def mapper(total, max_gaussians=200_000):
        g = GaussianMap()
        g.add(torch.rand(40, 3), torch.full((40, 3), 0.5), torch.full((40,), 0.01), 0.9)
        cfg = MappingConfig(densify_total_fraction=total, densify_max_fraction=1.0,
                            max_gaussians=max_gaussians, prune_opacity=0.0)
        m = Mapper(g, None, K, 160, 120, cfg, PermanenceConfig(), AblationConfig())
        m.stats["inserted"] = 40
        return m

    m = mapper(0.5)
    m.stats["densified"] = 15
    assert m.densify_budget() == 5
    m.densify_and_prune(torch.ones(40))
    assert len(m.map) == 45 and m.stats["densified"] == 20 and m.densify_budget() == 0
    m.densify_and_prune(torch.ones(45))
    assert len(m.map) == 45
    m.stats["inserted"] = 50  # new surface inserted: 5 more may come
    assert m.densify_budget() == 5
    free = mapper(None)
    free.densify_and_prune(torch.ones(40))
    assert len(free.map) == 80  # every hot Gaussian cloned (per-call fraction 1.0)
    capped = mapper(None, max_gaussians=50)
    assert capped.densify_budget() == 10
    capped.densify_and_prune(torch.ones(40))
    assert len(capped.map) == 50


def test_gaussian_map_prune_and_densify():
    g = GaussianMap()
    g.add(torch.zeros(4, 3), torch.full((4, 3), 0.5), torch.tensor([0.01, 0.01, 0.2, 1.0]),
          torch.tensor([0.9, 0.001, 0.9, 0.9]))
    assert g.prune(min_opacity=0.01, max_scale=0.5) == 2  # the faint one and the huge one
    assert len(g) == 2
    # clone the small hot one, split the large hot one into two children
    big = g.log_scales.detach().exp().max(1).values > 0.05
    added = g.densify(torch.tensor([1.0, 1.0]), 0.5, 0.05, 100)
    assert added == 2 and len(g) == 4
    scales = sorted(g.log_scales.detach().exp()[:, 0].tolist())
    assert scales[0] == pytest.approx(0.01) and scales[1] == pytest.approx(0.01)
    assert scales[2] == pytest.approx(0.2 / 1.6) and scales[3] == pytest.approx(0.2 / 1.6)
    assert big.sum() == 1


# ------------------------------------------------------------------ insertion gate


def test_insertion_respects_keep_mask():
    """No Gaussian is created from pixels the gate rejects (high posterior, dilated)."""
    from mope.permanence import PermanenceConfig
    from mope.slam.config import AblationConfig, MappingConfig
    from mope.slam.keyframes import Keyframe
    from mope.slam.mapper import Mapper

    intr = Intrinsics(40.0, 40.0, 16.0, 12.0, 32, 24)
    Km = torch.tensor(intr.K, dtype=torch.float32)
    rgb, depth = render_room(np.eye(4), intr)
    g = GaussianMap()
    g.add(torch.tensor([[0.0, 0.0, -5.0]]), torch.ones(1, 3), torch.tensor([0.01]), 0.9)  # behind
    perm = PermanenceConfig(skip_keep_fraction=0.0, skip_dynamic_fraction=1.0)
    mapper = Mapper(g, None, Km, 32, 24, MappingConfig(), perm, AblationConfig(),
                    backend="reference")
    p = torch.zeros(24, 32)
    p[:, :12] = 1.0  # the left part is dynamic
    kf = Keyframe(index=3, pose_c2w=torch.eye(4, dtype=torch.float64), rgb=_t(rgb),
                  depth=_t(depth), p=p, beta=torch.full((24, 32), 0.3), feats=None, m_sem=None)
    info = mapper.insert(kf)
    assert not info["skipped"] and info["inserted"] > 0
    new = g.means.detach()[1:]
    uv, z = project(new, Km)
    assert (z > 0).all()
    # gate dilation 2 px: nothing from columns < 12 + 2
    assert float(uv[:, 0].min()) >= 14.0
    assert info["inserted"] == len(g) - 1
    # gating off: the left part is inserted too (the map is now non-empty everywhere right)
    g2 = GaussianMap()
    g2.add(torch.tensor([[0.0, 0.0, -5.0]]), torch.ones(1, 3), torch.tensor([0.01]), 0.9)
    m2 = Mapper(g2, None, Km, 32, 24, MappingConfig(), perm,
                AblationConfig(insertion_gating=False), backend="reference")
    m2.insert(kf)
    uv2, _ = project(g2.means.detach()[1:], Km)
    assert float(uv2[:, 0].min()) < 2.0


def test_depth_loss_is_minimised_at_the_observed_depth_for_any_opacity():
    """argmin over D^ of L_depth is D whatever alpha is (the accumulated form |alpha D^ - D|
    would put it at D / alpha), it falls as alpha rises where the depth agrees, and holes are 0."""
    from mope.slam.mapper import depth_loss

    D = torch.tensor([2.5])
    cand = torch.linspace(2.0, 3.5, 1501)
    for a in (0.3, 0.7, 0.95):
        alpha = torch.full_like(cand, a)
        best = cand[depth_loss(cand, alpha, D.expand_as(cand)).argmin()]
        assert float(best) == pytest.approx(2.5, abs=1e-3)
        if a == 0.95:  # (D / alpha lies outside the candidates for the others)
            acc = cand[(alpha * cand - D).abs().argmin()]
            assert float(acc) == pytest.approx(2.5 / a, abs=2e-3)
    a = torch.tensor([0.2, 0.6, 1.0], requires_grad=True)
    loss = depth_loss(torch.full((3,), 2.5), a, torch.full((3,), 2.5))
    assert torch.allclose(loss, torch.tensor([2.0, 1.0, 0.0]))
    loss.sum().backward()
    assert (a.grad < 0).all()  # more opacity, less loss
    assert depth_loss(torch.ones(2), torch.ones(2) * 0.5, torch.tensor([0.0, -1.0])).eq(0).all()


def test_constant_velocity_holds_the_last_tracked_pose_through_losses():
    """Tracked poses extrapolate; a lost frame drops the velocity (the prediction stays at the
    last tracked pose instead of running away); the first tracked pose after a loss starts from
    zero velocity."""
    from mope.slam.system import ConstantVelocity

    step = se3_exp(torch.tensor([0.01, 0.0, 0.0, 0.0, 0.02, 0.0], dtype=torch.float64))
    cv = ConstantVelocity()
    P0 = torch.eye(4, dtype=torch.float64)
    cv.update(P0)
    cv.update(P0 @ step)
    assert torch.allclose(cv.predict(), P0 @ step @ step)
    for _ in range(3):  # lost frames: their (predicted) pose is reported but does not move it
        cv.update(cv.predict(), tracked=False)
        assert torch.allclose(cv.predict(), P0 @ step)
    P_rec = P0 @ step @ step @ step @ step
    cv.update(P_rec)
    assert torch.allclose(cv.predict(), P_rec)  # zero velocity right after the loss
    cv.update(P_rec @ step)
    assert torch.allclose(cv.predict(), P_rec @ step @ step)
