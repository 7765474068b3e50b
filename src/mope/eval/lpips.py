"""LPIPS (Zhang et al. 2018, v0.1, AlexNet trunk), only from weight files that exist locally.

The network is written out here (torchvision is not a dependency): AlexNet's convolutional
``features`` in torchvision's layout (so ``alexnet-owt-7be5be79.pth`` loads as is), the LPIPS input
scaling layer, unit-normalised features of relu1..relu5, and the five 1x1 linear heads of the
``lpips`` package (``lpips/weights/v0.1/alex.pth``). Nothing is ever downloaded: when either file
is missing, :func:`lpips` returns ``(None, reason)``, never a substitute number.

Backbone file: the ``backbone`` argument, else ``$MOPE_ALEXNET_WEIGHTS``, else torch's hub cache
``$TORCH_HOME/hub/checkpoints/alexnet-owt-7be5be79.pth``. Linear heads: the ``heads`` argument,
else ``$MOPE_LPIPS_HEADS``, else the file shipped in the installed ``lpips`` wheel (found
without importing it, since it imports torchvision).
"""

from __future__ import annotations

import importlib.util
import os
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

ALEXNET_FILE = "alexnet-owt-7be5be79.pth"
# LPIPS v0.1 input scaling (lpips.ScalingLayer): x in [-1, 1] -> (x - shift) / scale
_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)
_CHANNELS = (64, 192, 384, 256, 256)
# indices into torchvision's alexnet.features after which relu1..relu5 are taken
_TAPS = (1, 4, 7, 9, 11)


def _alexnet_features() -> nn.Sequential:
    """torchvision.models.alexnet().features, same layer indices (so the state-dict keys match)."""
    return nn.Sequential(
        nn.Conv2d(3, 64, kernel_size=11, stride=4, padding=2), nn.ReLU(),
        nn.MaxPool2d(kernel_size=3, stride=2),
        nn.Conv2d(64, 192, kernel_size=5, padding=2), nn.ReLU(),
        nn.MaxPool2d(kernel_size=3, stride=2),
        nn.Conv2d(192, 384, kernel_size=3, padding=1), nn.ReLU(),
        nn.Conv2d(384, 256, kernel_size=3, padding=1), nn.ReLU(),
        nn.Conv2d(256, 256, kernel_size=3, padding=1), nn.ReLU(),
        nn.MaxPool2d(kernel_size=3, stride=2),
    )


class LPIPSAlex(nn.Module):
    """LPIPS distance with an AlexNet trunk. forward(x (B,3,H,W), y (B,3,H,W) in [0, 1]) -> (B,)."""

    def __init__(self) -> None:
        super().__init__()
        self.features = _alexnet_features()
        self.lins = nn.ModuleList(nn.Conv2d(c, 1, kernel_size=1, bias=False) for c in _CHANNELS)
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1))

    def load_backbone(self, state: dict[str, torch.Tensor], source: str) -> None:
        """Load torchvision AlexNet weights (``features.*`` keys; ``classifier.*`` ignored)."""
        feats = {k[len("features."):]: v for k, v in state.items() if k.startswith("features.")}
        missing, unexpected = self.features.load_state_dict(feats, strict=False)
        if missing or unexpected:
            raise ValueError(f"{source}: not a torchvision AlexNet state dict (missing "
                             f"{['features.' + k for k in missing]}, unexpected {unexpected})")

    def load_heads(self, state: dict[str, torch.Tensor], source: str) -> None:
        """Load the lpips package's linear heads (``lin{k}.model.1.weight``, (1, C_k, 1, 1))."""
        for k, lin in enumerate(self.lins):
            key = f"lin{k}.model.1.weight"
            if key not in state or tuple(state[key].shape) != tuple(lin.weight.shape):
                raise ValueError(f"{source}: missing or misshaped {key!r} (expected "
                                 f"{tuple(lin.weight.shape)}); not an lpips v0.1 alex.pth")
            lin.weight.data.copy_(state[key])

    def taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for i, layer in enumerate(self.features):
            x = layer(x)
            if i in _TAPS:
                out.append(x)
            if i == _TAPS[-1]:
                break
        return out

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        x = ((2 * x - 1) - self.shift) / self.scale
        y = ((2 * y - 1) - self.shift) / self.scale
        d = 0.0
        for lin, fx, fy in zip(self.lins, self.taps(x), self.taps(y)):
            # unit-normalise along channels (eps as lpips.normalize_tensor)
            fx = fx / (fx.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            fy = fy / (fy.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
            d = d + lin((fx - fy) ** 2).mean(dim=(2, 3))
        return d[:, 0]


def default_backbone_path() -> Path:
    if os.environ.get("MOPE_ALEXNET_WEIGHTS"):
        return Path(os.environ["MOPE_ALEXNET_WEIGHTS"])
    torch_home = Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch"))
    return torch_home / "hub" / "checkpoints" / ALEXNET_FILE


def default_heads_path() -> Path | None:
    if os.environ.get("MOPE_LPIPS_HEADS"):
        return Path(os.environ["MOPE_LPIPS_HEADS"])
    spec = importlib.util.find_spec("lpips")  # locates the package without importing it
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(list(spec.submodule_search_locations)[0]) / "weights" / "v0.1" / "alex.pth"


def _load_state(path: Path, what: str) -> dict[str, torch.Tensor]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # corrupt file, wrong format: say which file
        raise ValueError(f"{path}: cannot read {what} weights ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: {what} weights are not a state dict")
    return state


@lru_cache(maxsize=4)
def _cached_model(backbone: str, heads: str, mtime: tuple[float, float]) -> LPIPSAlex:
    model = LPIPSAlex()
    model.load_backbone(_load_state(Path(backbone), "AlexNet backbone"), backbone)
    model.load_heads(_load_state(Path(heads), "LPIPS linear-head"), heads)
    return model.eval().requires_grad_(False)


def load_lpips(backbone: str | Path | None = None,
               heads: str | Path | None = None) -> tuple[LPIPSAlex | None, str | None]:
    """(model, None) when both weight files exist locally, else (None, reason)."""
    bb = Path(backbone) if backbone is not None else default_backbone_path()
    hd = Path(heads) if heads is not None else default_heads_path()
    if not bb.is_file():
        return None, (f"AlexNet backbone weights not found at {bb} (set MOPE_ALEXNET_WEIGHTS to "
                      f"torchvision's {ALEXNET_FILE}); LPIPS not computed")
    if hd is None or not hd.is_file():
        where = hd if hd is not None else "the lpips package (not installed)"
        return None, (f"LPIPS linear-head weights not found at {where} (set MOPE_LPIPS_HEADS to "
                      f"lpips' weights/v0.1/alex.pth); LPIPS not computed")
    model = _cached_model(str(bb), str(hd), (bb.stat().st_mtime, hd.stat().st_mtime))
    return model, None


def _nchw(x: Any, name: str) -> torch.Tensor:
    t = x.detach() if isinstance(x, torch.Tensor) else torch.from_numpy(np.asarray(x))
    if t.ndim != 3 or t.shape[-1] != 3:
        raise ValueError(f"{name}: expected an (H, W, 3) image, got shape {tuple(t.shape)}")
    return t.to(torch.float32).clamp(0, 1).permute(2, 0, 1)[None]


def lpips(pred: Any, gt: Any, *, backbone: str | Path | None = None,
          heads: str | Path | None = None) -> tuple[float | None, str | None]:
    """LPIPS (AlexNet, v0.1) between two (H, W, 3) images in [0, 1].

    Returns ``(value, None)``, or ``(None, reason)`` when a weight file is not available locally.
    """
    model, reason = load_lpips(backbone, heads)
    if model is None:
        return None, reason
    x, y = _nchw(pred, "pred"), _nchw(gt, "gt")
    if x.shape != y.shape:
        raise ValueError(f"pred shape {tuple(x.shape)} != gt shape {tuple(y.shape)}")
    if min(x.shape[-2:]) < 32:
        raise ValueError(f"LPIPS needs images of at least 32x32 pixels, got {tuple(x.shape[-2:])}")
    with torch.no_grad():
        return float(model(x, y)[0]), None
