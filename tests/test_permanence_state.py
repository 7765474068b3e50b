"""PosteriorState: pending/commit semantics, the pinned sequences through the full path, reset and
save/load resume."""

import pytest
import torch

from mope.geometry import se3_exp
from mope.permanence import PermanenceConfig, PosteriorState, fuse, warp_log_odds

H, W = 24, 32
K = torch.tensor([[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]])
EYE = torch.eye(4, dtype=torch.float64)
DEPTH = torch.full((H, W), 2.0)


def test_first_frame_has_no_prior_and_sequences_through_the_state():
    st = PosteriorState(PermanenceConfig(), K, H, W)
    assert st.log_odds is None and not st.has_prior
    m = torch.zeros(H, W)
    m[:, W // 2:] = 0.7  # right half dynamic-looking
    p = st.fuse(m, DEPTH, EYE)
    assert not st.last_valid.any()
    assert torch.equal(p, fuse(m, None, None, st.cfg)[1])
    # without a prior the re-normalised posterior is the measurement itself (gain 1)
    assert torch.allclose(p, m, atol=1e-6)
    assert st.log_odds is None  # fuse() does not change the stored state
    st.commit()
    # static camera: the right half follows 1.0 -> 0.987-ish sequence from a no-prior start
    p2 = st.fuse(m, DEPTH, EYE)
    assert st.last_valid.all()
    expect = fuse(m, st.log_odds, None, st.cfg)[1]
    assert torch.allclose(p2, expect, atol=1e-6)
    assert float(p2[0, -1]) > float(p[0, -1])
    assert float(p2[0, 0]) == 0.0


def test_pinned_numbers_through_state_with_a_static_then_dynamic_pixel():
    st = PosteriorState(PermanenceConfig(), K, H, W)
    st.fuse(torch.zeros(H, W), DEPTH, EYE)  # first frame static: p = 0
    st.commit()
    assert torch.all(st.posterior == 0)
    p1 = st.fuse(torch.ones(H, W), DEPTH, EYE)
    st.commit()
    p2 = st.fuse(torch.ones(H, W), DEPTH, EYE)
    st.commit()
    assert torch.allclose(p1, torch.tensor(0.5), atol=1e-5)
    assert round(float(p2[5, 5]), 3) == 0.987
    for _ in range(4):  # saturate: p = 1
        p = st.fuse(torch.ones(H, W), DEPTH, EYE)
        st.commit()
    assert torch.all(p == 1)
    q1 = st.fuse(torch.zeros(H, W), DEPTH, EYE)
    st.commit()
    q2 = st.fuse(torch.zeros(H, W), DEPTH, EYE)
    assert round(float(q1[3, 7]), 3) == 0.411  # one static-looking frame does not erase it
    assert torch.all(q2 == 0)


def test_pending_and_refuse_with_tracked_pose():
    st = PosteriorState(PermanenceConfig(), K, H, W)
    g = torch.Generator().manual_seed(0)
    m0 = torch.rand(H, W, generator=g)
    st.fuse(m0, DEPTH, EYE)
    st.commit()
    L_before = st.log_odds.clone()
    m1 = torch.rand(H, W, generator=g)
    predicted = se3_exp(torch.tensor([0.2, 0, 0, 0, 0, 0], dtype=torch.float64))
    tracked = se3_exp(torch.tensor([0.03, 0.01, 0, 0, 0.01, 0], dtype=torch.float64))
    p_pred = st.fuse(m1, DEPTH, predicted)
    valid_pred = st.last_valid.clone()
    p_trk = st.fuse(m1, DEPTH, tracked)
    assert torch.equal(st.log_odds, L_before)  # neither fuse changed the previous frame
    assert not torch.equal(p_pred, p_trk)
    assert not torch.equal(valid_pred, st.last_valid)
    # the second fuse equals the pure functions applied to the stored frame
    Lw, valid = warp_log_odds(L_before, DEPTH, EYE, tracked, K, DEPTH)
    L_exp, p_exp = fuse(m1, Lw, valid, st.cfg)
    assert torch.allclose(p_trk, p_exp, atol=1e-6)
    st.commit()  # commits the last (tracked) result
    assert torch.allclose(st.log_odds, L_exp, atol=1e-6)
    with pytest.raises(RuntimeError, match="pending"):
        st.commit()


def test_reset_memoryless_and_reduced_resolution():
    st = PosteriorState(PermanenceConfig(memoryless=True), K, H, W)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        m = torch.rand(H, W, generator=g)
        assert torch.equal(st.fuse(m, DEPTH, EYE), m)
        st.commit()
    st2 = PosteriorState(PermanenceConfig(filter_scale=0.5), K, H, W)
    st2.fuse(torch.ones(H, W), DEPTH, EYE)
    st2.commit()
    p = st2.fuse(torch.ones(H, W), DEPTH, EYE)
    assert p.shape == (H, W) and st2.last_valid.shape == (H, W) and st2.last_valid.all()
    st2.commit()
    st2.reset()
    assert st2.log_odds is None
    p_again = st2.fuse(torch.full((H, W), 0.6), DEPTH, EYE)
    assert torch.allclose(p_again, torch.tensor(0.6), atol=1e-5)  # no prior after reset: p = m


def test_save_load_resume(tmp_path):
    cfg = PermanenceConfig(tau_ins=0.5)
    st = PosteriorState(cfg, K, H, W)
    g = torch.Generator().manual_seed(2)
    T = EYE
    step = se3_exp(torch.tensor([0.02, 0, 0.01, 0, 0.01, 0], dtype=torch.float64))
    for _ in range(3):
        st.fuse(torch.rand(H, W, generator=g), DEPTH, T)
        st.commit()
        T = T @ step
    path = tmp_path / "posterior.pt"
    st.save(path)
    st2 = PosteriorState(PermanenceConfig(), K, H, W)
    st2.load(path)
    assert st2.cfg == cfg
    m = torch.rand(H, W, generator=g)
    assert torch.equal(st.fuse(m, DEPTH, T), st2.fuse(m, DEPTH, T))
    # an empty state round-trips too
    empty = PosteriorState(cfg, K, H, W)
    st2.load_state_dict(empty.state_dict())
    assert st2.log_odds is None
    with pytest.raises(FileNotFoundError):
        st2.load(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="bad.pt"):
        st2.load(bad)
    other = PosteriorState(cfg, K, H + 1, W)
    with pytest.raises(ValueError, match="size"):
        other.load(path)


def test_shape_errors():
    st = PosteriorState(PermanenceConfig(), K, H, W)
    with pytest.raises(ValueError, match="m must be"):
        st.fuse(torch.zeros(H, W + 1), DEPTH, EYE)
    with pytest.raises(ValueError, match="pose_c2w"):
        st.fuse(torch.zeros(H, W), DEPTH, torch.eye(3))
    with pytest.raises(ValueError, match="K must be"):
        PosteriorState(PermanenceConfig(), torch.eye(4), H, W)
    with pytest.raises(ValueError, match="cfg"):
        PosteriorState({"f": 0.1}, K, H, W)
