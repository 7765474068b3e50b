"""mope._native: the shared kernel headers are part of every build's cache key and ship with the
package."""

import fnmatch
import shutil
import tomllib
from pathlib import Path

from mope import _native
from mope.permanence import warp as warp_mod
from mope.render import _cpu

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "mope"


def test_the_kernels_include_the_shared_headers():
    names = {p.name for p in _native.headers()}
    assert {"simd.h", "thread_pool.h", "mat3.h"} <= names
    for src in (*_cpu._SOURCES, *warp_mod._SOURCES):
        assert '#include "mope/simd.h"' in Path(src).read_text()


def test_a_header_change_gives_a_new_build(tmp_path, monkeypatch):
    inc = tmp_path / "include"
    shutil.copytree(_native.INCLUDE_DIR, inc)
    monkeypatch.setattr(_native, "INCLUDE_DIR", inc)
    flags = _cpu._cflags()
    before = _native.build_dir(_cpu._SOURCES, flags)
    assert _native.build_dir(_cpu._SOURCES, flags) == before  # deterministic
    hdr = inc / "mope" / "simd.h"
    hdr.write_text(hdr.read_text() + "\n// changed\n")
    changed = _native.build_dir(_cpu._SOURCES, flags)
    assert changed != before
    # a header renamed with the same content is a different build too
    hdr.write_text(hdr.read_text().removesuffix("\n// changed\n"))
    assert _native.build_dir(_cpu._SOURCES, flags) == before
    hdr.rename(inc / "mope" / "simd2.h")
    assert _native.build_dir(_cpu._SOURCES, flags) not in (before, changed)


def test_package_data_ships_every_kernel_source_and_header():
    patterns = tomllib.loads((ROOT / "pyproject.toml").read_text()
                             )["tool"]["setuptools"]["package-data"]["mope"]
    files = [*_native.headers(), *_cpu._SOURCES, *warp_mod._SOURCES]
    assert len(files) >= 5
    for f in files:
        rel = Path(f).resolve().relative_to(PACKAGE).as_posix()
        assert any(fnmatch.fnmatch(rel, p) for p in patterns), f"{rel} is not package data"
