"""scripts/tracking_bias.py: the image shift it reports has the sign and size of a known shift."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

def _shifted_pair(dx: float, dy: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random field in [0, 1] (120, 160) and the same field moved by (dx, dy) pixels,
    exactly, by a Fourier phase ramp (an interpolating warp such as cv2.warpAffine rounds
    positions to 1/32 pixel); both cropped from the interior, so the wrap-around does not enter."""
    H, W = 160, 200
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    spectrum = np.fft.fft2(rng.random((H, W))) * np.exp(-8 * np.pi ** 2 * (fx ** 2 + fy ** 2))
    big = np.real(np.fft.ifft2(spectrum))
    moved = np.real(np.fft.ifft2(spectrum * np.exp(-2j * np.pi * (fx * dx + fy * dy))))
    lo, hi = big.min(), big.max()
    return (((big - lo) / (hi - lo))[20:140, 20:180].astype(np.float32),
            ((moved - lo) / (hi - lo))[20:140, 20:180].astype(np.float32))


@pytest.mark.parametrize("dx, dy", [(0.3, 0.0), (-0.25, 0.15)])
def test_image_shift_recovers_a_known_subpixel_translation(dx, dy, load_script):
    rng = np.random.default_rng(0)
    img, moved = _shifted_pair(dx, dy, rng)
    gray = torch.from_numpy(img)
    rgb = torch.from_numpy(np.repeat(moved[..., None], 3, axis=2))
    # a render with alpha 0.5 (the script un-premultiplies its colour first), and an un-mapped
    # strip on the left: alpha 0.001 over noise, which the opacity rule must leave out
    alpha = torch.full((120, 160), 0.5)
    alpha[:, :30] = 1e-3
    color = alpha[..., None] * rgb
    color[:, :30] = 1e-3 * torch.from_numpy(rng.random((120, 30, 3)).astype(np.float32))
    render = SimpleNamespace(color=color, alpha=alpha)
    sx, sy = load_script("tracking_bias")._image_shift(gray, render, 0.4)
    assert sx == pytest.approx(dx, abs=0.02) and sy == pytest.approx(dy, abs=0.02)


@pytest.mark.parametrize("dx, dy", [(0.2, -0.1), (-0.3, 0.0)])
def test_depth_shift_recovers_a_known_subpixel_translation_through_holes(dx, dy, load_script):
    rng = np.random.default_rng(1)
    field, moved = _shifted_pair(dx, dy, rng)
    depth = 2.0 + field  # metres: a smooth surface 2-3 m away
    # the sensor's holes: bands, as at depth edges, and a blob
    depth[:, 70:73] = depth[50:53, :] = depth[80:95, 20:40] = 0.0
    render = SimpleNamespace(depth=torch.from_numpy(2.0 + moved), alpha=torch.ones(120, 160))
    sx, sy = load_script("tracking_bias")._depth_shift(torch.from_numpy(depth), render, 0.95)
    assert sx == pytest.approx(dx, abs=0.02) and sy == pytest.approx(dy, abs=0.02)
