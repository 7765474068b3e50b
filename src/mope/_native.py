"""Builds (once, cached) and loads mope's small torch C++ CPU extensions.

Used by the rasteriser (``mope.render._cpu``) and the permanence warp (``mope.permanence.warp``).
The build directory is ``$MOPE_CACHE/torch_extensions/<hash>`` (``MOPE_CACHE`` defaults to
``~/.cache/mope``) where the hash covers the sources, the torch version and the compiler flags, so
every process (pytest included) reuses one build per kernel; torch's ``cpp_extension.load`` takes a
file lock in that directory, so concurrent first builds do not clash.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import threading
from collections.abc import Sequence
from pathlib import Path

import torch

_lock = threading.Lock()
_modules: dict[str, object] = {}

NO_COMPILER = "{what} needs a C++ compiler: apt-get install g++ (or build-essential)"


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


def build_dir(sources: Sequence[Path], extra_cflags: Sequence[str]) -> Path:
    """Cache directory of the build of ``sources`` with ``extra_cflags`` under this torch."""
    h = hashlib.sha256()
    for src in sources:
        h.update(Path(src).read_bytes())
    h.update(torch.__version__.encode())
    h.update(" ".join(extra_cflags).encode())
    root = Path(os.environ.get("MOPE_CACHE", Path.home() / ".cache" / "mope")) / "torch_extensions"
    return root / h.hexdigest()[:16]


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
        if compiler() is None:
            raise RuntimeError(NO_COMPILER.format(what=what or f"mope extension {name!r}"))
        from torch.utils.cpp_extension import load  # heavy import, only when building/loading

        d = build_dir(sources, extra_cflags)
        d.mkdir(parents=True, exist_ok=True)
        mod = load(name=f"{name}_{d.name}", sources=[str(s) for s in sources],
                   extra_cflags=list(extra_cflags), build_directory=str(d), verbose=False)
        _modules[name] = mod
        return mod
