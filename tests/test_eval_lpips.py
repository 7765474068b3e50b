"""LPIPS plumbing: unavailable without weights (with the reason), runs with weight files.

Random weights test the network and the loading, not LPIPS' calibrated values: those need the
real AlexNet ImageNet weights, which are not shipped (no download is ever attempted).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mope.eval import lpips
from mope.eval.lpips import _alexnet_features, default_heads_path, load_lpips

CH = (64, 192, 384, 256, 256)


@pytest.fixture()
def weights(tmp_path):
    """Random torchvision-layout AlexNet weights and random non-negative LPIPS heads, as files."""
    torch.manual_seed(0)
    feats = _alexnet_features()
    state = {f"features.{k}": v for k, v in feats.state_dict().items()}
    state["classifier.1.weight"] = torch.zeros(4, 9216)  # present in torchvision's file, ignored
    bb = tmp_path / "alexnet-owt-7be5be79.pth"
    torch.save(state, bb)
    heads = {f"lin{k}.model.1.weight": torch.rand(1, c, 1, 1) for k, c in enumerate(CH)}
    hd = tmp_path / "alex.pth"
    torch.save(heads, hd)
    return bb, hd, state, heads


def _reference_lpips(x, y, state, heads):
    """LPIPS written out with torch.nn.functional from the raw state dicts."""
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def feats(im):
        h = ((2 * im - 1) - shift) / scale
        out = []
        h = F.relu(F.conv2d(h, state["features.0.weight"], state["features.0.bias"], stride=4, padding=2))
        out.append(h)
        h = F.relu(F.conv2d(F.max_pool2d(h, 3, 2), state["features.3.weight"], state["features.3.bias"], padding=2))
        out.append(h)
        h = F.relu(F.conv2d(F.max_pool2d(h, 3, 2), state["features.6.weight"], state["features.6.bias"], padding=1))
        out.append(h)
        h = F.relu(F.conv2d(h, state["features.8.weight"], state["features.8.bias"], padding=1))
        out.append(h)
        h = F.relu(F.conv2d(h, state["features.10.weight"], state["features.10.bias"], padding=1))
        out.append(h)
        return out

    total = 0.0
    for k, (a, b) in enumerate(zip(feats(x), feats(y))):
        a = a / (a.norm(dim=1, keepdim=True) + 1e-10)
        b = b / (b.norm(dim=1, keepdim=True) + 1e-10)
        total += float((((a - b) ** 2) * heads[f"lin{k}.model.1.weight"].view(1, -1, 1, 1)).sum(1).mean())
    return total


def test_unavailable_without_backbone_gives_reason_not_a_number(tmp_path):
    img = np.random.default_rng(0).random((64, 64, 3))
    value, reason = lpips(img, img, backbone=tmp_path / "missing.pth")
    assert value is None
    assert "AlexNet backbone weights not found at" in reason and "missing.pth" in reason
    assert "LPIPS not computed" in reason


def test_unavailable_without_heads(tmp_path, weights):
    bb, _, _, _ = weights
    img = np.zeros((64, 64, 3))
    value, reason = lpips(img, img, backbone=bb, heads=tmp_path / "no_heads.pth")
    assert value is None and "linear-head weights not found" in reason and "no_heads.pth" in reason


def test_runs_with_weight_files(weights):
    bb, hd, state, heads = weights
    rng = np.random.default_rng(1)
    a = rng.random((64, 80, 3))
    b = np.clip(a + 0.2 * rng.standard_normal(a.shape), 0, 1)
    same, reason = lpips(a, a, backbone=bb, heads=hd)
    assert reason is None and same == 0.0
    diff, _ = lpips(a, b, backbone=bb, heads=hd)
    assert diff > 0
    x = torch.from_numpy(a).float().permute(2, 0, 1)[None]
    y = torch.from_numpy(b).float().permute(2, 0, 1)[None]
    ref = _reference_lpips(x, y, state, heads)
    assert abs(diff - ref) <= 1e-5 * max(1.0, ref)


def test_bad_weight_files_are_named(tmp_path, weights):
    bb, hd, _, _ = weights
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pth: cannot read AlexNet backbone"):
        load_lpips(junk, hd)
    wrong = tmp_path / "wrong_heads.pth"
    torch.save({"lin0.model.1.weight": torch.zeros(1, 3, 1, 1)}, wrong)
    with pytest.raises(ValueError, match="wrong_heads.pth: missing or misshaped 'lin0"):
        load_lpips(bb, wrong)


def test_heads_of_installed_lpips_wheel_load(weights):
    path = default_heads_path()
    # the test environment installs the wheel (requirements/setup-nodeps.txt): absence is a failure
    assert path is not None, "the lpips wheel (linear-head weights) is not installed: run make test"
    bb, _, _, _ = weights
    model, reason = load_lpips(bb, path)
    assert reason is None
    w = model.lins[0].weight
    assert w.shape == (1, 64, 1, 1) and float(w.abs().sum()) > 0
