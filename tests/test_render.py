"""mope.render: cpu (C++) backend against the dense pure-PyTorch reference, finite differences of
the reference (pose included), analytic single-Gaussian values, and input validation.

The cpu backend (float32) is compared with the reference run in float64 on the same inputs, so
the tolerances measure the cpu kernel's own float32 error:
  * colour / alpha: atol 1e-4; depth: atol 1e-4 * max depth. Typical errors are 1e-6; the worst
    (3e-5) come from very thin, elongated splats whose 2D covariance is nearly singular
    (det = ac - b^2 cancels), which the float32 reference shows just as much.
  * gradients: |cpu - ref| <= 2e-3 * |ref| + 5e-4 * max|ref| per parameter tensor. Measured worst
    case 1.7e-4 of the largest entry (the same thin splats; the float32 reference: 1.4e-4).
  * radii, visibility and pixel counts are integers from float32 decisions (ceil, the 1/255 and
    1e-4 thresholds), compared exactly with the float32 reference.
"""

from __future__ import annotations

import math

import pytest
import torch

from mope.geometry import se3_exp
from mope.render import RenderOutput, available_backends, rasterize

W, H = 64, 48
BG = (0.1, 0.2, 0.3)


def _scene(kind: str, n: int = 150, dtype=torch.float32, seed: int = 0):
    """Random Gaussians in front of a camera at the origin (viewmat = a small pose)."""
    g = torch.Generator().manual_seed(seed)
    f = 50.0
    K = torch.tensor([[f, 0, W / 2 + 1.3], [0, f * 1.1, H / 2 - 0.7], [0, 0, 1]], dtype=dtype)
    z = 1.0 + 4.0 * torch.rand(n, generator=g, dtype=dtype)
    u = (torch.rand(n, generator=g, dtype=dtype) * 1.2 - 0.1) * W   # some partly off-screen
    v = (torch.rand(n, generator=g, dtype=dtype) * 1.2 - 0.1) * H
    means = torch.stack([(u - W / 2) / f * z, (v - H / 2) / f * z, z], -1)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    log_scales = torch.log(0.01 + 0.08 * torch.rand(n, 3, generator=g, dtype=dtype))
    logits = torch.randn(n, generator=g, dtype=dtype) * 1.5
    colors = torch.rand(n, 3, generator=g, dtype=dtype)
    if kind == "mixed":
        k = n // 10
        means[:k, 2] *= -1                                   # behind the camera
        means[k:2 * k, 0] += 3.0 * means[k:2 * k, 2]          # far off to the side (fov clamp)
        log_scales[k:2 * k] = math.log(1.5)                   # ... but huge, so still visible
        log_scales[2 * k:3 * k] = math.log(1e-4)              # tiny: the 0.3 px dilation dominates
        log_scales[3 * k:4 * k, 0] = math.log(2.0)            # very elongated
        logits[4 * k:5 * k] = -9.0                            # near-zero opacity (< 1/255: culled)
        logits[5 * k:6 * k] = 9.0                             # nearly opaque (alpha clamp 0.999)
        means[6 * k, 2] = 0.005                               # in front of the near plane
    elif kind == "dense":
        log_scales += 1.0                                     # large overlapping splats: early stop
        logits = logits.abs() + 2.0
    elif kind == "empty":
        means, quats, log_scales = means[:0], quats[:0], log_scales[:0]
        logits, colors = logits[:0], colors[:0]
    viewmat = se3_exp(torch.tensor([0.03, -0.02, 0.05, 0.01, -0.02, 0.015], dtype=dtype))
    return [means, quats, log_scales, logits, colors, viewmat], K


def _render(backend, params, K, w=W, h=H, bg=BG):
    ps = [p.detach().clone().requires_grad_(True) for p in params]
    out = rasterize(*ps, K, w, h, background=torch.tensor(bg, dtype=K.dtype), backend=backend)
    g = torch.Generator().manual_seed(7)
    dt = K.dtype
    rnd = lambda t: torch.randn(t.shape, generator=g).to(dt)  # noqa: E731 (same weights in f32/f64)
    loss = (out.color * rnd(out.color)).sum() + (out.depth * rnd(out.depth)).sum() + \
        (out.alpha * rnd(out.alpha)).sum()
    grads = [None] * len(ps)
    if loss.requires_grad:
        loss.backward()
        grads = [p.grad for p in ps]
    return out, grads


NAMES = ["means", "quats", "log_scales", "opacity_logits", "colors", "viewmat"]


@pytest.mark.parametrize("kind,size", [("mixed", (W, H)), ("dense", (W, H)), ("plain", (W, H)),
                                       ("plain", (37, 21)), ("mixed", (1, 1)), ("empty", (W, H))])
def test_cpu_matches_reference(kind, size):
    w, h = size
    params, K = _scene(kind)
    if size == (1, 1):  # keep a few Gaussians over the single pixel
        K = torch.tensor([[50.0, 0, 0.5], [0, 50.0, 0.5], [0, 0, 1]])
    ref32, _ = _render("reference", params, K, w, h)
    ref, gref = _render("reference", [p.double() for p in params], K.double(), w, h)
    cpu, gcpu = _render("cpu", params, K, w, h)
    assert isinstance(cpu, RenderOutput) and cpu.backend == "cpu" and ref.backend == "reference"
    assert cpu.color.shape == (h, w, 3) and cpu.depth.shape == (h, w) and cpu.alpha.shape == (h, w)
    assert cpu.radii.dtype == torch.int32
    torch.testing.assert_close(cpu.color.double(), ref.color, atol=1e-4, rtol=0)
    torch.testing.assert_close(cpu.alpha.double(), ref.alpha, atol=1e-4, rtol=0)
    zmax = float(params[0][:, 2].abs().max()) + 1 if params[0].numel() else 1.0
    torch.testing.assert_close(cpu.depth.double(), ref.depth, atol=1e-4 * zmax, rtol=0)
    assert torch.equal(cpu.radii, ref32.radii)
    assert torch.equal(cpu.visible, ref32.visible)
    assert torch.equal(cpu.alpha > 0, ref32.alpha > 0)  # the same pixels covered, exactly
    if kind == "empty":
        torch.testing.assert_close(cpu.color, torch.tensor(BG).expand(h, w, 3), atol=0, rtol=0)
        return
    assert (ref.alpha > 0).any()  # the scene really renders something
    for name, a, b in zip(NAMES, gcpu, gref):
        assert a is not None and b is not None, name
        scale = float(b.abs().max())
        assert scale > 0, f"{name}: zero reference gradient, the test would be vacuous"
        err = (a.double() - b).abs()
        bound = 2e-3 * b.abs() + 5e-4 * scale
        assert bool((err <= bound).all()), (
            f"{name}: max err {float(err.max()):.3g} (largest entry {scale:.3g})")


def test_mixed_scene_exercises_the_edge_cases():
    """The 'mixed' scene really contains culled, clamped and off-screen Gaussians."""
    params, K = _scene("mixed")
    out, _ = _render("reference", params, K)
    n, k = params[0].shape[0], params[0].shape[0] // 10
    assert not out.visible[:k].any()                     # behind the camera
    assert out.visible[k:2 * k].any()                    # off to the side but huge
    assert not out.visible[4 * k:5 * k].any()            # opacity below 1/255
    assert not out.visible[6 * k]                        # in front of the near plane
    assert (out.radii[2 * k:3 * k][out.visible[2 * k:3 * k]] <= 3).all()   # tiny: ~dilation only
    assert out.alpha.max() > 0.99 and out.alpha.min() < 0.5
    assert n == 150


def test_single_gaussian_analytic():
    """One isotropic Gaussian on the optical axis: colour = bg + a (c - bg), a = op exp(-d^2/2s^2)."""
    f, z, s = 40.0, 2.0, 0.05
    K = torch.tensor([[f, 0, 16.0], [0, f, 16.0], [0, 0, 1]])
    means = torch.tensor([[0.0, 0.0, z]])
    quats = torch.tensor([[1.0, 0, 0, 0]])
    log_scales = torch.full((1, 3), math.log(s))
    logit = torch.tensor([0.5])
    col = torch.tensor([[0.9, 0.4, 0.1]])
    bg = torch.tensor([0.0, 0.5, 1.0])
    var = (f * s / z) ** 2 + 0.3                           # EWA variance in px^2 plus dilation
    op = 1 / (1 + math.exp(-0.5))
    uv = torch.stack(torch.meshgrid(torch.arange(32) + 0.5, torch.arange(32) + 0.5, indexing="xy"), -1)
    d2 = ((uv - 16.0) ** 2).sum(-1)
    a = op * torch.exp(-0.5 * d2 / var)
    a = torch.where(a >= 1 / 255, a, torch.zeros_like(a))
    for backend in ("cpu", "reference"):
        out = rasterize(means, quats, log_scales, logit, col, torch.eye(4), K, 32, 32,
                        background=bg, backend=backend)
        torch.testing.assert_close(out.alpha, a, atol=1e-5, rtol=0)
        torch.testing.assert_close(out.color, bg + a[..., None] * (col[0] - bg), atol=1e-5, rtol=0)
        torch.testing.assert_close(out.depth, torch.where(a > 0, z, 0.0).float(), atol=1e-5, rtol=0)
        assert torch.equal(out.alpha > 0, a > 0)  # composited exactly where a >= 1/255
        # opacity-aware extent: ceil(sqrt(2 ln(255 op)) * sqrt(var))
        assert int(out.radii[0]) == math.ceil(math.sqrt(2 * math.log(255 * op)) * math.sqrt(var))


def test_auto_backend_and_listing():
    params, K = _scene("plain", n=5)
    out = rasterize(*params, K, W, H)
    assert out.backend == "cpu"
    assert {"cpu", "reference"} <= set(available_backends())


# ----------------------------------------------------------------------------- finite differences

def _fd_scene():
    params, K = _scene("mixed", n=20, dtype=torch.float64, seed=3)
    return params, K


@pytest.mark.parametrize("wrt", ["gaussians", "viewmat", "se3"])
def test_reference_gradients_match_finite_differences(wrt):
    """float64 gradcheck of the reference backend: colour, depth and alpha w.r.t. every Gaussian
    parameter and the pose (both the raw matrix and an se(3) tangent, left-multiplied)."""
    params, K = _fd_scene()
    w, h = 24, 18
    K = K.clone()
    K[0, 2], K[1, 2] = w / 2, h / 2
    K[:2] *= 0.5
    K[2, 2] = 1.0
    base = [p.detach() for p in params]

    def render(*ps):
        out = rasterize(*ps, K, w, h, background=torch.tensor(BG, dtype=torch.float64),
                        backend="reference")
        return out.color, out.depth, out.alpha

    if wrt == "gaussians":
        inputs = [p.clone().requires_grad_(True) for p in base[:5]]
        fn = lambda *gs: render(*gs, base[5])  # noqa: E731
    elif wrt == "viewmat":
        inputs = [base[5].clone().requires_grad_(True)]
        fn = lambda vm: render(*base[:5], vm)  # noqa: E731
    else:
        inputs = [torch.zeros(6, dtype=torch.float64, requires_grad=True)]
        fn = lambda xi: render(*base[:5], se3_exp(xi) @ base[5])  # noqa: E731
    out = fn(*inputs)
    assert float(out[2].detach().max()) > 0.5  # something is rendered
    # fast_mode: compares u^T J v for random u, v (analytic vs central differences), not every entry
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


# ------------------------------------------------------------------------------------ validation

def _good():
    params, K = _scene("plain", n=4)
    return params, K


@pytest.mark.parametrize("idx,bad,msg", [
    (0, torch.zeros(4, 2), "means"),
    (1, torch.zeros(4, 3), "quats"),
    (2, torch.zeros(3, 3), "log_scales"),
    (3, torch.zeros(4, 1), "opacity_logits"),
    (4, torch.zeros(4, 4), "colors"),
    (5, torch.eye(3), "viewmat"),
])
def test_wrong_shapes_raise(idx, bad, msg):
    params, K = _good()
    params[idx] = bad
    with pytest.raises(ValueError, match=msg):
        rasterize(*params, K, W, H, backend="cpu")


@pytest.mark.parametrize("idx,name", list(enumerate(NAMES)))
@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_inputs_raise(idx, name, value):
    params, K = _good()
    params[idx] = params[idx].clone()
    params[idx].view(-1)[0] = value
    with pytest.raises(ValueError, match=f"{name} contains NaN or inf"):
        rasterize(*params, K, W, H, backend="cpu")


def test_other_bad_inputs_raise():
    params, K = _good()
    with pytest.raises(ValueError, match="K must have shape"):
        rasterize(*params, K[:2], W, H)
    bad_k = K.clone()
    bad_k[0, 0] = -1
    with pytest.raises(ValueError, match="positive focal"):
        rasterize(*params, bad_k, W, H)
    for w, h in ((0, H), (W, -1), (W, 2.5)):
        with pytest.raises(ValueError, match="width|height"):
            rasterize(*params, K, w, h)
    with pytest.raises(ValueError, match="dtype"):
        rasterize(*params[:4], params[4].double(), params[5], K, W, H)
    with pytest.raises(ValueError, match="float32"):
        rasterize(*[p.double() for p in params], K.double(), W, H, backend="cpu")
    with pytest.raises(ValueError, match="background"):
        rasterize(*params, K, W, H, background=torch.zeros(4))
    with pytest.raises(ValueError, match="backend"):
        rasterize(*params, K, W, H, backend="vulkan")
    with pytest.raises(ValueError, match="zero-norm"):
        q = params[1].clone()
        q[0] = 0
        rasterize(params[0], q, *params[2:], K, W, H)
    with pytest.raises(ValueError, match="near_plane"):
        rasterize(*params, K, W, H, near_plane=0.0)


# ------------------------------------------------------------------------------- the extension

def test_extension_is_cached_and_missing_compiler_is_explained(monkeypatch, tmp_path):
    from mope import _native
    from mope.render import _cpu, available_backends

    mod = _cpu.load_extension()
    assert _cpu.load_extension() is mod                       # loaded once per process
    d = _cpu.build_dir()
    assert d == _cpu.build_dir() and any(d.glob("*.so"))      # one cached build, reused
    # no compiler: the cached build still loads, and the backend is listed
    monkeypatch.setattr(_cpu, "_module", None)
    monkeypatch.setattr(_native, "_modules", {})
    monkeypatch.setattr(_native, "compiler", lambda: None)
    assert "cpu" in available_backends()
    assert hasattr(_cpu.load_extension(), "forward")
    # no compiler and no build: not listed, and using it says what to install
    monkeypatch.setattr(_cpu, "_module", None)
    monkeypatch.setattr(_native, "_modules", {})
    monkeypatch.setenv("MOPE_CACHE", str(tmp_path))
    assert "cpu" not in available_backends()
    with pytest.raises(RuntimeError, match="needs a C.. compiler: apt-get install g"):
        _cpu.load_extension()


def test_background_gradient_matches_reference():
    params, K = _scene("plain", n=60)
    grads = {}
    for backend in ("cpu", "reference"):
        bg = torch.tensor(BG, requires_grad=True)
        out = rasterize(*params, K, W, H, background=bg, backend=backend)
        (out.color * torch.tensor([-1.0, 0.5, 2.0])).sum().backward()
        grads[backend] = bg.grad
    # d colour / d background = T_final, summed over pixels: a large, well-conditioned number
    torch.testing.assert_close(grads["cpu"], grads["reference"], rtol=1e-4, atol=1e-3)
    assert float(grads["reference"].abs().min()) > 1.0


def test_cpu_backend_is_deterministic_across_thread_counts():
    """Tiles run in parallel, but every pair of (tile, Gaussian) writes its own slot and the
    reductions run in a fixed order: 1 and 2 threads give bit-identical images and gradients."""
    g = torch.Generator().manual_seed(5)
    n, w, h = 3000, 160, 120
    z = 1 + 3 * torch.rand(n, generator=g)
    means = torch.stack([(torch.rand(n, generator=g) - 0.5) * z * 1.6,
                         (torch.rand(n, generator=g) - 0.5) * z * 1.2, z], -1)
    params = [means, torch.randn(n, 4, generator=g), torch.log(0.01 + 0.05 * torch.rand(n, 3, generator=g)),
              torch.randn(n, generator=g), torch.rand(n, 3, generator=g),
              se3_exp(torch.tensor([0.01, 0.02, -0.03, 0.01, 0.0, 0.02]))]
    K = torch.tensor([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]])
    results = []
    old = torch.get_num_threads()
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append(_render("cpu", params, K, w, h))
    finally:
        torch.set_num_threads(old)
    (o1, g1), (o2, g2) = results
    # big enough for the parallel tile loops: the kernel uses threads from 4096 (tile, Gaussian)
    # pairs (counted here from the reference projection's extents, gsplat's tile rectangles)
    from mope.render.reference import project_gaussians

    with torch.no_grad():
        mean2d, _, _, ext, _ = project_gaussians(means, params[1], params[2],
                                                 torch.sigmoid(params[3]), params[5], K, w, h,
                                                 0.01, 1e10)
    lo = ((mean2d - ext) / 16).floor().clamp(min=0)
    hi = torch.minimum(((mean2d + ext) / 16).ceil(), torch.tensor([(w + 15) // 16, (h + 15) // 16]))
    pairs = int(((hi - lo).clamp(min=0).prod(-1) * (ext.max(-1).values > 0)).sum())
    assert pairs > 2 * 4096, pairs
    for a, b in zip((o1.color, o1.depth, o1.alpha, *g1), (o2.color, o2.depth, o2.alpha, *g2)):
        assert torch.equal(a, b)


def test_equal_depths_composite_in_id_order():
    """Gaussians at exactly the same depth composite in index order (gsplat's stable sort): the
    cpu backend's global depth sort must be stable, across tile boundaries too."""
    g = torch.Generator().manual_seed(3)
    n, w, h = 40, W, H
    f = 50.0
    K = torch.tensor([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    z = torch.full((n,), 2.0)  # exactly representable; the identity pose keeps it exact
    u, v = torch.rand(n, generator=g) * w, torch.rand(n, generator=g) * h
    means = torch.stack([(u - w / 2) / f * z, (v - h / 2) / f * z, z], -1)
    params = [means, torch.randn(n, 4, generator=g), torch.log(0.05 + 0.1 * torch.rand(n, 3, generator=g)),
              torch.full((n,), 3.0), torch.rand(n, 3, generator=g), torch.eye(4)]
    cpu, _ = _render("cpu", params, K)
    ref, _ = _render("reference", [p.double() for p in params], K.double())
    torch.testing.assert_close(cpu.color.double(), ref.color, atol=1e-4, rtol=0)
    # non-vacuous: the reverse order renders a clearly different image
    rev = [p.flip(0) if p.dim() and p.shape[0] == n else p for p in params[:5]] + [params[5]]
    flipped, _ = _render("reference", [p.double() for p in rev], K.double())
    assert float((flipped.color - ref.color).detach().abs().max()) > 0.05
