"""Keyframe storage (``keyframes.storage``): compact keeps rgb as uint8 and depth, p, beta as
float16, reads them back as float32 within the precision of those types; float32 keeps the
tensors given, untouched."""

from __future__ import annotations

import pytest
import torch

from mope.errors import ConfigError
from mope.slam.config import KeyframeConfig, SlamConfig, apply_overrides
from mope.slam.keyframes import Keyframe, KeyframeManager

H, W = 12, 16


def _images(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(H, W, 3, generator=g)
    depth = 0.3 + 7.7 * torch.rand(H, W, generator=g)
    depth[0, :4] = 0.0  # invalid pixels must stay exactly 0
    p = torch.rand(H, W, generator=g)
    beta = 0.05 + 2.0 * torch.rand(H, W, generator=g)
    m_sem = torch.rand(H, W, generator=g) > 0.5
    return rgb, depth, p, beta, m_sem


def _keyframe(storage: str = "float32", seed: int = 0) -> Keyframe:
    rgb, depth, p, beta, m_sem = _images(seed)
    return Keyframe(index=7, pose_c2w=torch.eye(4, dtype=torch.float64), rgb=rgb, depth=depth,
                    p=p, beta=beta, feats=torch.ones(2, 3, 4), m_sem=m_sem, storage=storage)


def test_compact_reads_back_within_uint8_and_float16_precision():
    rgb, depth, p, beta, _ = _images()
    kf = _keyframe("compact")
    for name in ("rgb", "depth", "p", "beta"):
        assert getattr(kf, name).dtype == torch.float32
    # uint8: half a step of 1/255; float16: 11 significant bits, relative error <= 2^-11
    assert (kf.rgb - rgb).abs().max() <= 0.5 / 255 + 1e-6
    assert (kf.rgb * 255 - (kf.rgb * 255).round()).abs().max() < 1e-4  # on the 8-bit grid
    for got, want in ((kf.depth, depth), (kf.p, p), (kf.beta, beta)):
        assert ((got - want).abs() <= want.abs() * 2.0**-11 + 1e-7).all()
        assert not torch.equal(got, want)  # it is reduced, not kept as given
    assert torch.equal(kf.depth[0, :4], torch.zeros(4))


def test_compact_keeps_10_bytes_a_pixel_against_25_for_float32():
    # rgb 3 x 1 B, depth, p, beta 3 x 2 B, mask 1 B = 10; float32: 3 x 4 + 3 x 4 + 1 = 25
    assert _keyframe("compact").nbytes() == H * W * 10
    assert _keyframe("float32").nbytes() == H * W * 25
    kf = _keyframe("compact")
    kf.m_sem = None
    assert kf.nbytes() == H * W * 9


def test_float32_keeps_the_tensors_given():
    rgb, depth, p, beta, m_sem = _images()
    kf = Keyframe(index=0, pose_c2w=torch.eye(4, dtype=torch.float64), rgb=rgb, depth=depth,
                  p=p, beta=beta, feats=None, m_sem=m_sem)
    assert kf.rgb is rgb and kf.depth is depth and kf.p is p and kf.beta is beta


def test_beta_set_later_follows_the_storage():
    kf = _keyframe("compact")
    new = torch.full((H, W), 0.1234567)
    kf.beta = new
    assert kf.__dict__["_beta"].dtype == torch.float16
    assert kf.beta.dtype == torch.float32
    assert torch.allclose(kf.beta, new, rtol=2.0**-11, atol=0)
    assert not torch.equal(kf.beta, new)


def test_manager_stores_each_keyframe_as_configured():
    compact = KeyframeManager(KeyframeConfig(storage="compact"))
    kf = _keyframe("float32")
    compact.add(kf)
    assert kf.storage == "compact" and kf.nbytes() == H * W * 10
    want = _keyframe("compact")
    for name in ("rgb", "depth", "p", "beta"):
        assert torch.equal(getattr(kf, name), getattr(want, name))
    plain = KeyframeManager(KeyframeConfig())
    rgb = _images()[0]
    kf2 = _keyframe("float32")
    plain.add(kf2)
    assert kf2.storage == "float32" and torch.equal(kf2.rgb, rgb)


def test_storage_is_checked_by_name():
    assert apply_overrides(SlamConfig(), {"keyframes.storage": "compact"}).keyframes.storage \
        == "compact"
    for bad in ("half", "float16", 16, None):
        with pytest.raises(ConfigError, match=r"keyframes\.storage"):
            apply_overrides(SlamConfig(), {"keyframes.storage": bad})


def test_a_checkpointed_keyframe_keeps_its_storage_and_values():
    from mope.slam.keyframes import keyframe_from_state, keyframe_state

    for storage, nbytes in (("compact", H * W * 10), ("float32", H * W * 25)):
        kf = _keyframe(storage)
        state = keyframe_state(kf)
        assert state["storage"] == storage
        # the compact images go into the checkpoint as kept, not decoded to float32
        assert sum(state[k].nbytes for k in ("rgb", "depth", "p", "beta", "m_sem")) == nbytes
        back = keyframe_from_state(state)
        assert back.storage == storage and back.nbytes() == nbytes
        for name in ("rgb", "depth", "p", "beta", "m_sem", "feats", "pose_c2w"):
            assert torch.equal(getattr(back, name), getattr(kf, name)), name
