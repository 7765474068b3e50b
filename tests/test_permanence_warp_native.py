"""The fused C++ warp kernel (backend="cpu") against the torch reference (backend="torch")."""

import math
import os
import time
import warnings

import pytest
import torch

from mope import _native
from mope.slam.outputs import current_rss_mb
from mope.geometry import se3_exp
from mope.permanence import warp as warp_mod
from mope.permanence import warp_log_odds

EYE = torch.eye(4, dtype=torch.float64)


def _K(W: int, H: int, f: float = 0.9) -> torch.Tensor:
    return torch.tensor([[f * W, 0.0, W / 2 + 0.3], [0.0, f * W * 1.02, H / 2 - 0.2],
                         [0.0, 0.0, 1.0]])


def _pose(*xi: float) -> torch.Tensor:
    return se3_exp(torch.tensor(xi, dtype=torch.float64))


def _depth(H: int, W: int, g: torch.Generator, near: tuple[slice, slice]) -> torch.Tensor:
    """A wall at 1.5-3.5 m, a nearer block, and sensor holes of every kind (0, NaN, +-inf, < 0)."""
    D = 1.5 + 2.0 * torch.rand(H, W, generator=g)
    D[near] = 0.8 + 0.1 * torch.rand(1, generator=g)
    u = torch.rand(H, W, generator=g)
    D[u < 0.04] = 0.0
    D[(u >= 0.04) & (u < 0.07)] = float("nan")
    D[(u >= 0.07) & (u < 0.09)] = float("inf")
    D[(u >= 0.09) & (u < 0.095)] = -1.0
    D[(u >= 0.095) & (u < 0.10)] = float("-inf")
    D[2:6, 3:9] = 0.0  # a whole hole region: cells of holes only
    return D


def _scene(seed: int, H: int, W: int):
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    # log-odds with a moderate gradient (the float32 rounding of a sampling position, ~1e-5 px
    # at these sizes, then moves the sample by far less than the 1e-5 tolerance)
    L = 3.0 * torch.sin(xx / 7.0) * torch.cos(yy / 5.0) + 0.2 * torch.randn(H, W, generator=g)
    D = _depth(H, W, g, (slice(H // 4, H // 2), slice(W // 3, W // 2)))
    Dp = _depth(H, W, g, (slice(H // 4 + 2, H // 2 + 3), slice(W // 3 - 4, W // 2 - 2)))
    return L, D, Dp, _K(W, H)


POSES = {
    "small": (_pose(0.02, -0.01, 0.01, 0.01, 0.02, -0.005), EYE),
    "leaves_frame": (_pose(0.4, 0.1, 0.0, 0.0, 0.3, 0.1), EYE),  # many points project outside
    "behind_camera": (_pose(0.0, 0.0, 2.5, 0.0, 0.0, 0.0), EYE),  # previous camera moved past them
    "rotated_both": (_pose(0.1, 0.2, -0.3, 0.5, -0.4, 0.2),
                     _pose(0.12, 0.18, -0.25, 0.52, -0.38, 0.21)),
}


def _borderline(args: tuple, kw: dict, flips: torch.Tensor) -> torch.Tensor:
    """Which of the pixels ``flips`` the torch path itself decides differently when the current
    depth moves by 1e-5 (relative) or the pose by 1e-5 rad / m: those within ~1e-5 of a margin."""
    L, D, Tp, Tc, K, Dp = args
    _, v0 = warp_log_odds(*args, backend="torch", **kw)
    unstable = torch.zeros_like(flips)
    for eps in (1e-5, -1e-5):
        dT = [_pose(*(eps if j == i else 0.0 for j in range(6))) for i in range(6)]
        for Dx, Tx in [(D * (1 + eps), Tc)] + [(D, Tc @ d) for d in dT]:
            _, v = warp_log_odds(L, Dx, Tp, Tx, K, Dp, backend="torch", **kw)
            unstable |= v != v0
    return flips & unstable


def _compare(args: tuple, kw: dict, max_mismatch: int = 3) -> tuple:
    """Run both backends on ``warp_log_odds(*args, **kw)`` and check they agree."""
    Lt, vt = warp_log_odds(*args, backend="torch", **kw)
    Lc, vc = warp_log_odds(*args, backend="cpu", **kw)
    assert vc.dtype == torch.bool and vc.shape == vt.shape and Lc.shape == Lt.shape
    # the kernel does torch's float32 arithmetic: a pixel may only flip where a margin is ~0
    flips = vt != vc
    assert int(flips.sum()) <= max_mismatch
    if bool(flips.any()):
        assert torch.equal(_borderline(args, kw, flips), flips)
    both = vt & vc
    torch.testing.assert_close(Lc[both], Lt[both], atol=1e-5, rtol=0)
    assert bool((Lc[~vc] == 0).all()) and bool(torch.isfinite(Lc).all())
    return Lt, vt


@pytest.mark.parametrize("scale", [1.0, 0.5])
@pytest.mark.parametrize("size", [(48, 64), (37, 53)])  # 53: rows end in a partial 8-pixel chunk
@pytest.mark.parametrize("pose", list(POSES))
def test_cpu_kernel_matches_torch_unbatched(scale, size, pose):
    H, W = size
    L, D, Dp, K = _scene(sum(map(ord, pose)) + H + int(10 * scale), H, W)
    Tp, Tc = POSES[pose]
    for depth_prev in (Dp, None):
        kw = dict(occlusion_rel=0.05, occlusion_abs=0.05, scale=scale)
        _, valid = _compare((L, D, Tp, Tc, K, depth_prev), kw)
        # the scene exercises what it claims: some valid, some not
        assert 0 < int(valid.sum()) < valid.numel()


def test_scene_has_occlusions_and_out_of_frame_and_behind():
    """The cases above really contain each kind of invalid pixel (else they test little)."""
    H, W = 48, 64
    L, D, Dp, K = _scene(0, H, W)
    finite = torch.isfinite(D) & (D > 0)
    _, v_no = warp_log_odds(L, D, *POSES["small"], K, None, backend="cpu")
    _, v_occ = warp_log_odds(L, D, *POSES["small"], K, Dp, backend="cpu")
    assert int((v_no & ~v_occ).sum()) > 20  # occluded by the previous frame's nearer block
    _, v_out = warp_log_odds(L, D, *POSES["leaves_frame"], K, None, backend="cpu")
    assert int((finite & ~v_out).sum()) > 0.2 * int(finite.sum())
    _, v_behind = warp_log_odds(L, D, *POSES["behind_camera"], K, None, backend="cpu")
    near = finite & (D < 2.5)
    assert int((near & v_behind).sum()) == 0 and int(near.sum()) > 100


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_cpu_kernel_matches_torch_batched(scale):
    H, W, B = 40, 56, 3
    scenes = [_scene(10 + i, H, W) for i in range(B)]
    L = torch.stack([s[0] for s in scenes])
    D = torch.stack([s[1] for s in scenes])
    Dp = torch.stack([s[2] for s in scenes])
    Kb = torch.stack([_K(W, H, f) for f in (0.8, 0.9, 1.1)])
    Tp = torch.stack([POSES[p][0] for p in ("small", "leaves_frame", "rotated_both")])
    Tc = torch.stack([POSES[p][1] for p in ("small", "leaves_frame", "rotated_both")])
    _compare((L, D, Tp, Tc, Kb, Dp), dict(scale=scale), max_mismatch=3 * B)
    out = warp_log_odds(L, D, Tp, Tc, Kb, Dp, scale=scale, backend="cpu")
    # each batch element is the unbatched warp of its own inputs; a shared K/pose broadcasts
    for i in range(B):
        Li, vi = warp_log_odds(L[i], D[i], Tp[i], Tc[i], Kb[i], Dp[i], scale=scale, backend="cpu")
        assert torch.equal(vi, out[1][i]) and torch.equal(Li, out[0][i])
    _compare((L, D[0], Tp[0], Tc[0], Kb[0], None), {})


def test_identity_pose_returns_input():
    H, W = 48, 64
    L, _, _, K = _scene(3, H, W)
    D = torch.full((H, W), 2.0)
    T = _pose(0.3, -0.2, 0.1, 1.0, 2.0, -0.5)  # same pose twice: no motion
    for backend in ("cpu", "torch"):
        Lw, valid = warp_log_odds(L, D, T, T, K, D, backend=backend)
        assert bool(valid.all())
        torch.testing.assert_close(Lw, L, atol=1e-5, rtol=0)
    # holes in the current depth: exactly those pixels are invalid
    D2 = D.clone()
    D2[5:9, 10:20] = 0.0
    Lw, valid = warp_log_odds(L, D2, T, T, K, D, backend="cpu")
    assert torch.equal(valid, D2 > 0)
    assert bool((Lw[~valid] == 0).all())


def test_auto_uses_the_kernel_for_cpu_float32_and_torch_otherwise(monkeypatch):
    H, W = 32, 40
    L, D, Dp, K = _scene(4, H, W)
    Tp, Tc = POSES["small"]
    kernel = warp_mod.load_kernel()
    calls = []

    class Spy:
        def warp(self, *args):
            calls.append(1)
            return kernel.warp(*args)

    monkeypatch.setattr(warp_mod, "_kernel", Spy())
    auto = warp_log_odds(L, D, Tp, Tc, K, Dp)
    assert len(calls) == 1
    cpu = warp_log_odds(L, D, Tp, Tc, K, Dp, backend="cpu")
    assert torch.equal(auto[0], cpu[0]) and torch.equal(auto[1], cpu[1])
    # float64 goes to torch (and backend="cpu" refuses it with a clear message)
    warp_log_odds(L.double(), D, Tp, Tc, K, Dp)
    assert len(calls) == 2  # only the backend="cpu" call above
    with pytest.raises(ValueError, match="backend='cpu' needs float32"):
        warp_log_odds(L.double(), D, Tp, Tc, K, Dp, backend="cpu")
    # gradients need the torch path (the kernel has no backward)
    Lg = L.clone().requires_grad_(True)
    Lw, _ = warp_log_odds(Lg, D, Tp, Tc, K, Dp)
    assert len(calls) == 2 and Lw.requires_grad
    with pytest.raises(ValueError, match="requiring grad"):
        warp_log_odds(Lg, D, Tp, Tc, K, Dp, backend="cpu")
    with torch.no_grad():
        warp_log_odds(Lg, D, Tp, Tc, K, Dp)
    assert len(calls) == 3


def test_bad_backend_is_a_clear_error():
    L, D, Dp, K = _scene(5, 16, 16)
    with pytest.raises(ValueError, match="backend must be one of .*'gpu'"):
        warp_log_odds(L, D, EYE, EYE, K, Dp, backend="gpu")


def test_without_compiler_auto_falls_back_to_torch_and_cpu_explains(monkeypatch, tmp_path):
    L, D, Dp, K = _scene(6, 24, 32)
    Tp, Tc = POSES["small"]
    monkeypatch.setenv("MOPE_CACHE", str(tmp_path))  # no finished build to import either
    monkeypatch.setattr(warp_mod, "_kernel", None)
    monkeypatch.setattr(warp_mod, "_kernel_error", None)
    monkeypatch.setattr(_native, "_modules", {})
    monkeypatch.setattr(_native, "compiler", lambda: None)
    with pytest.raises(RuntimeError, match="needs a C.. compiler: apt-get install g"):
        warp_log_odds(L, D, Tp, Tc, K, Dp, backend="cpu")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out = warp_log_odds(L, D, Tp, Tc, K, Dp)
        out2 = warp_log_odds(L, D, Tp, Tc, K, Dp)
    assert sum("using the torch path" in str(x.message) for x in w) == 1  # warned once
    ref = warp_log_odds(L, D, Tp, Tc, K, Dp, backend="torch")
    for o in (out, out2):
        assert torch.equal(o[0], ref[0]) and torch.equal(o[1], ref[1])


def test_kernel_is_built_once_and_cached_on_disk():
    mod = warp_mod.load_kernel()
    assert warp_mod.load_kernel() is mod
    d = _native.build_dir(warp_mod._SOURCES, warp_mod._kernel_cflags())
    assert any(d.glob("*.so"))
    assert math.isfinite(float(mod.warp(*_kernel_args())[0].sum()))


def test_a_lock_left_by_a_killed_process_does_not_block_loading_a_finished_build(tmp_path):
    """torch's builder waits forever on a lock file nobody holds any more: a finished build is
    imported without it (a fresh process, the real build copied into a fresh cache beside a
    fresh lock; it used to hang there)."""
    import shutil
    import subprocess
    import sys

    warp_mod.load_kernel()
    d = _native.build_dir(warp_mod._SOURCES, warp_mod._kernel_cflags())
    copy = tmp_path / "torch_extensions" / d.name
    shutil.copytree(d, copy)
    (copy / "lock").touch()
    code = "from mope.permanence import warp; print(warp.load_kernel().__file__)"
    env = {**os.environ, "MOPE_CACHE": str(tmp_path)}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert str(copy) in r.stdout  # the copy was imported, not rebuilt elsewhere
    assert (copy / "lock").exists()  # a fresh lock is not touched: a build may hold it


def test_a_stale_build_lock_is_removed_at_once(tmp_path):
    old = tmp_path / "old"
    old.touch()
    t = time.time() - _native.STALE_LOCK_S - 10
    os.utime(old, (t, t))
    with pytest.warns(RuntimeWarning, match="left by a killed process"):
        _native._wait_for_build_lock(old, poll_s=0.01)
    assert not old.exists()
    _native._wait_for_build_lock(tmp_path / "none")  # no lock: nothing to do


def test_a_fresh_build_lock_is_waited_for_and_said(tmp_path, capfd):
    """A lock another process holds: the wait says so once and ends when the lock goes."""
    import threading

    import warnings

    fresh = tmp_path / "lock"
    fresh.touch()
    threading.Timer(0.3, fresh.unlink).start()  # the other process finishes its build
    t0 = time.monotonic()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a fresh lock must not be removed as stale
        _native._wait_for_build_lock(fresh, poll_s=0.02)
    assert time.monotonic() - t0 >= 0.25  # it waited for the holder
    err = capfd.readouterr().err
    assert err.count("waiting for the build lock") == 1 and str(fresh) in err


def test_a_fresh_lock_left_by_a_killed_build_is_removed_once_stale(tmp_path, monkeypatch):
    """A lock nobody releases: waited for until it is STALE_LOCK_S old, then removed (torch's own
    wait for it would never end)."""
    monkeypatch.setattr(_native, "STALE_LOCK_S", 0.3)
    fresh = tmp_path / "lock"
    fresh.touch()
    t0 = time.monotonic()
    with pytest.warns(RuntimeWarning, match="left by a killed process"):
        _native._wait_for_build_lock(fresh, poll_s=0.02)
    assert time.monotonic() - t0 >= 0.25 and not fresh.exists()


def test_a_stale_lock_replaced_meanwhile_is_left_alone(tmp_path):
    """Two waiters on one stale lock: the first removes it and takes a fresh one; the second,
    holding the stale lock's stat, must not remove the fresh one."""
    lock = tmp_path / "lock"
    lock.touch()
    t = time.time() - _native.STALE_LOCK_S - 10
    os.utime(lock, (t, t))
    seen = lock.stat()
    lock.unlink()
    lock.touch()  # the first waiter's build holds it now
    _native._remove_if_unchanged(lock, seen)
    assert lock.exists()
    _native._remove_if_unchanged(lock, lock.stat())
    assert not lock.exists()


def test_trim_heap_gives_freed_heap_pages_back(monkeypatch):
    """400 blocks of 100 kB (below glibc's mmap threshold: on the heap), every other one freed:
    the blocks kept pin the holes, so free() returns none of the ~20 MB and the pages stay
    resident until trim_heap gives them back. Without malloc_trim (another C library) it says
    so."""
    blocks = [bytearray(100_000) for _ in range(400)]  # zero-filled: resident
    before = current_rss_mb()
    del blocks[::2]
    freed = current_rss_mb()
    assert _native.trim_heap() is True
    after = current_rss_mb()
    assert before - freed < 5  # free() alone kept the holes resident
    assert freed - after > 12, (before, freed, after)
    assert len(blocks) == 200
    monkeypatch.setattr(_native, "_malloc_trim", lambda: None)
    assert _native.trim_heap() is False


def _kernel_args():
    L, D, Dp, K = _scene(7, 16, 16)
    A = torch.eye(3)[None]
    return (L[None].contiguous(), D[None].contiguous(), Dp[None].contiguous(), K[None], A,
            torch.zeros(1, 3), 0.05, 0.05)


def test_posterior_state_uses_the_configured_warp_backend():
    """PermanenceConfig.warp_backend reaches the warp: a two-frame filter run gives the same
    posterior on both backends, and a bad value names the field."""
    from mope.permanence import PermanenceConfig, PosteriorState

    L, D, Dp, K = _scene(3, 30, 40)
    m0 = torch.sigmoid(L)  # any measurement in [0, 1]
    m1 = torch.sigmoid(-L)
    T1 = _pose(0.02, -0.01, 0.01, 0.01, 0.02, -0.005)
    out = {}
    for backend in ("torch", "cpu"):
        st = PosteriorState(PermanenceConfig(warp_backend=backend), K, 30, 40)
        st.fuse(m0, Dp.nan_to_num(0.0).clamp_min(0.0), EYE)
        st.commit()
        out[backend] = (st.fuse(m1, D.nan_to_num(0.0).clamp_min(0.0), T1), st.last_valid)
    assert out["torch"][1].any() and not out["torch"][1].all()
    assert torch.equal(out["torch"][1], out["cpu"][1])
    assert torch.allclose(out["torch"][0], out["cpu"][0], atol=1e-5)
    with pytest.raises(ValueError, match="warp_backend"):
        PermanenceConfig(warp_backend="gpu")
