"""Builds (once, cached) and loads mope's small torch C++ CPU extensions; ``trim_heap`` gives the
C heap's free pages back to the OS.

Used by the rasteriser (``mope.render._cpu``) and the permanence warp (``mope.permanence.warp``).
The kernels include the shared headers under ``INCLUDE_DIR`` (``mope/csrc/include``: SIMD
helpers, the thread pool, small matrix operations) as ``"mope/<name>.h"``.
The build directory is ``$MOPE_CACHE/torch_extensions/<hash>`` (``MOPE_CACHE`` defaults to
``~/.cache/mope``) where the hash covers the sources, the shared headers, the torch version and
the compiler flags, so
every process (pytest included) reuses one build per kernel; torch's ``cpp_extension.load`` takes a
file lock in that directory, so concurrent first builds do not clash.

A finished build is imported directly, without torch's builder: its lock is a bare file that a
process killed while holding it leaves behind, and every later ``load`` would wait for it forever
(measured: a run killed while loading the kernel hung the next run with no output). The hash
covers everything the build depends on, so a finished build in the directory is the right one.
Before building, a lock in the way is waited for, with a message (another process may be building
the same kernel), and removed once it is older than ``STALE_LOCK_S`` (a build takes ~1 min).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import shutil
import sys
import threading
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch

#: The kernels' shared headers (on every build's include path, and part of every cache key).
INCLUDE_DIR = Path(__file__).parent / "csrc" / "include"

_lock = threading.Lock()
_modules: dict[str, object] = {}

NO_COMPILER = "{what} needs a C++ compiler: apt-get install g++ (or build-essential)"
STALE_LOCK_S = 600.0  # a build lock older than this was left by a killed process


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str]:
    """The instruction-set flags of this CPU (from /proc/cpuinfo, read once; empty when unknown)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


#: Flags every mope kernel builds with: no -ffast-math (NaN inputs must fail comparisons) and
#: -ffp-contract=off (the compiler fuses no multiply-add on its own, so the same expression rounds
#: the same way everywhere; a kernel uses FMA only where it says so).
STRICT_CFLAGS = ("-O3", "-ffp-contract=off", "-fno-math-errno")


def simd_cflags() -> list[str]:
    """``-mavx2 -mfma`` where this CPU has them, else nothing. No -march=native: a cached build must
    stay portable across the machines that share the cache (the flags are part of the cache key)."""
    return ["-mavx2", "-mfma"] if {"avx2", "fma"} <= cpu_flags() else []


def compiler() -> str | None:
    """The C++ compiler torch's extension builder will find ($CXX, c++, g++, clang++), or None."""
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return name
    return None


def headers() -> list[Path]:
    """The shared header files under ``INCLUDE_DIR``, sorted."""
    return sorted(p for p in INCLUDE_DIR.rglob("*.h") if p.is_file())


def build_dir(sources: Sequence[Path], extra_cflags: Sequence[str]) -> Path:
    """Cache directory of the build of ``sources`` with ``extra_cflags`` (and the shared headers)
    under this torch and this Python."""
    h = hashlib.sha256()
    for src in sources:
        h.update(Path(src).read_bytes())
    for hdr in headers():  # a kernel may include any of them: each one's name and content
        h.update(hdr.relative_to(INCLUDE_DIR).as_posix().encode() + b"\0")
        h.update(hdr.read_bytes())
    h.update(torch.__version__.encode())
    h.update(sys.implementation.cache_tag.encode())  # a build imports only in its own Python
    h.update(" ".join(extra_cflags).encode())
    root = Path(os.environ.get("MOPE_CACHE", Path.home() / ".cache" / "mope")) / "torch_extensions"
    return root / h.hexdigest()[:16]


def is_built(name: str, sources: Sequence[Path], extra_cflags: Sequence[str]) -> bool:
    """A finished build of the extension ``name`` exists in its cache directory."""
    d = build_dir(sources, extra_cflags)
    return (d / f"{name}_{d.name}.so").is_file()


def load_extension(name: str, sources: Sequence[Path], extra_cflags: Sequence[str], *,
                   what: str | None = None):
    """Build (first call per cache key only, up to ~1 min) or load the extension ``name``; the
    module is cached per ``name`` for the process. ``what`` names the caller in the error raised
    when no C++ compiler is installed (RuntimeError)."""
    mod = _modules.get(name)
    if mod is not None:
        return mod
    with _lock:
        mod = _modules.get(name)
        if mod is not None:
            return mod
        d = build_dir(sources, extra_cflags)
        mod = _import_built(f"{name}_{d.name}", d)
        if mod is None:
            if compiler() is None:
                raise RuntimeError(NO_COMPILER.format(what=what or f"mope extension {name!r}"))
            from torch.utils.cpp_extension import load  # heavy import, only when building

            d.mkdir(parents=True, exist_ok=True)
            _wait_for_build_lock(d / "lock")
            # the process that held the lock may have finished this very build
            mod = _import_built(f"{name}_{d.name}", d) or load(
                name=f"{name}_{d.name}", sources=[str(s) for s in sources],
                extra_cflags=list(extra_cflags), extra_include_paths=[str(INCLUDE_DIR)],
                build_directory=str(d), verbose=False)
        _modules[name] = mod
        return mod


def _import_built(module_name: str, d: Path):
    """The finished build ``d/module_name.so`` imported as a module, or None when there is none
    (or it does not import: then it is rebuilt)."""
    path = d / f"{module_name}.so"
    if not path.is_file():
        return None
    try:
        spec = importlib.util.spec_from_file_location(module_name, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    except (ImportError, OSError):
        return None


def _wait_for_build_lock(lock: Path, poll_s: float = 1.0) -> None:
    """Return once ``lock`` is gone: wait while it is younger than ``STALE_LOCK_S`` (another
    process is building; said once on stderr), remove it once older (a killed process left it,
    and torch's own wait for it would never end). A process that takes the lock between this
    return and torch's own ``load`` and is then killed still hangs that ``load``; the window is
    the few milliseconds between the two."""
    told = False
    while True:
        try:
            st = lock.stat()
        except FileNotFoundError:
            return
        age = time.time() - st.st_mtime
        if age > STALE_LOCK_S:
            _remove_if_unchanged(lock, st)
            warnings.warn(f"removing the build lock {lock} ({age:.0f} s old: left by a killed "
                          f"process)", RuntimeWarning, stacklevel=3)
            return
        if not told:
            print(f"mope: waiting for the build lock {lock}: another process is building this "
                  f"kernel, or one was killed while building (then the lock is removed when it "
                  f"is {STALE_LOCK_S:.0f} s old; remove it yourself if no other mope runs)",
                  file=sys.stderr, flush=True)
            told = True
        time.sleep(poll_s)


def _remove_if_unchanged(lock: Path, seen: os.stat_result) -> None:
    """Remove ``lock`` only if it is still the file ``seen`` (same inode and mtime): another
    process waiting on the same stale lock may have removed it and taken a fresh one since."""
    try:
        st = lock.stat()
    except FileNotFoundError:
        return
    if (st.st_ino, st.st_mtime_ns) == (seen.st_ino, seen.st_mtime_ns):
        lock.unlink(missing_ok=True)


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim`` through ctypes, or None (another C library, another OS)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        fn = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


def trim_heap() -> bool:
    """Give the C heap's free pages back to the OS (glibc ``malloc_trim(0)``; ~9 ms on a 600 MB
    process). Returns False where the C library has no such call.

    Why: glibc serves the keyframes' and the mapping's 100 kB-1 MB tensors from its heap once
    its dynamic mmap threshold has grown, and long-lived keyframe tensors between freed ones
    pin pages it never returns: over a static room played 8 times (480 frames, map constant)
    the RSS beyond map and keyframes grew +6.4 MB per 100 frames; trimming after every mapped
    keyframe: -1.5 (flat), but the pages given back fault in again (7 % of the frame time), so
    the system trims every ``SlamConfig.trim_heap_every`` keyframes. Forcing mmap for every
    tensor instead (MALLOC_MMAP_THRESHOLD_=65536) was also flat but took 2x the time."""
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True
