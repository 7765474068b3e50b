"""`mope bench` end to end on a tiny suite, then `mope report`, checked in a real headless
browser (Debian's chromium): the page loads, shows the tables, and every image it references
exists (and is a PNG)."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from mope.bench.cli import bench_main, report_main

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium not found: the report test needs Debian's chromium "
                    "(apt-get install chromium; scripts/bootstrap.sh --test does it as root)")
    return exe


def dump_dom(html: Path, profile: Path) -> str:
    out = subprocess.run([chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--dump-dom",
                          html.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


class _Imgs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.srcs: list[str] = []
        self.tables = 0

    def handle_starttag(self, tag, attrs):
        if tag == "img":
            self.srcs.append(dict(attrs).get("src", ""))
        if tag == "table":
            self.tables += 1


# A tiny but complete bench: real MoPe and memoryless runs (fast settings: no person segmenter,
# hand-crafted features) plus the OpenCV RGB-D peer, 2 seeds, on stop_and_go (people pause).
BENCH_ARGS = ["--scenarios", "stop_and_go", "--frames", "12", "--width", "96", "--height", "72",
              "--seeds", "2", "--tables", "I,II,III,IV", "--odometry", "rgbd", "--no-progress",
              "--slam-set", "semantic.kind=none", "uncertainty.extractor=handcrafted"]


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("bench") / "run"
    rc = bench_main(["--out", str(run), "--jobs", "2", *BENCH_ARGS])
    errors = [json.loads(f.read_text())["error"] for f in run.glob("runs/*/*/seed*/failed.json")]
    assert rc == 0 and not errors, errors
    return run


def _metric(run: Path, method: str, key: str) -> list[float]:
    return [json.loads((run / "runs" / "stop_and_go" / method / f"seed{k}" / "metrics.json").read_text())[key]
            for k in (0, 1)]


def test_bench_writes_tables_and_is_resumable(bench_dir):
    t1 = json.loads((bench_dir / "tables" / "table_I.json").read_text())
    rows = {r["label"]: r["cells"] for r in t1["rows"]}
    assert t1["columns"] == ["stop_and_go", "Avg synthetic"]
    for label, method in (("OpenCV RGB-D", "cv-rgbd"), ("OpenCV RGB-D + GT masks (oracle)", "cv-rgbd-gtmask"),
                          ("Memoryless baseline", "memoryless"), ("MoPe", "mope")):
        vals = [100 * v for v in _metric(bench_dir, method, "ate_rmse_m")]
        assert rows[label][0]["mean"] == pytest.approx(np.mean(vals))
        assert rows[label][0]["std"] == pytest.approx(np.std(vals, ddof=1))
    t2 = json.loads((bench_dir / "tables" / "table_II.json").read_text())
    cells = {c: v for c, v in zip(t2["columns"], t2["rows"][0]["cells"])}
    assert cells["MoPe PSNR ↑"]["mean"] == pytest.approx(np.mean(_metric(bench_dir, "mope", "psnr_db")))
    assert cells["Baseline PSNR ↑"]["values"] == pytest.approx(_metric(bench_dir, "memoryless", "psnr_db"))
    t4 = json.loads((bench_dir / "tables" / "table_IV.json").read_text())
    mope = {c: v for c, v in zip(t4["columns"], next(r for r in t4["rows"] if r["label"] == "MoPe")["cells"])}
    filt = [json.loads((bench_dir / "runs/stop_and_go/mope" / f"seed{k}" / "timing.json").read_text())
            ["ms_per_frame"]["filter"] for k in (0, 1)]
    assert mope["Filter [ms]"]["mean"] == pytest.approx(np.mean(filt))
    stamp = {p: p.stat().st_mtime_ns for p in bench_dir.glob("runs/*/*/seed*/done.json")}
    assert len(stamp) == 8  # (mope, memoryless, cv-rgbd, cv-rgbd-gtmask) x 2 seeds
    assert bench_main(["--out", str(bench_dir), *BENCH_ARGS]) == 0  # everything done: skipped
    assert {p: p.stat().st_mtime_ns for p in bench_dir.glob("runs/*/*/seed*/done.json")} == stamp


def _check_images(html: Path, srcs: list[str]) -> None:
    for src in srcs:
        f = html.parent / src
        assert not src.startswith(("/", "http", "file:")) and f.is_file(), src
        img = iio.imread(f)
        assert img.ndim == 3 and min(img.shape[:2]) >= 16, (src, img.shape)


def test_report_loads_in_chromium_and_images_exist(bench_dir, tmp_path):
    assert report_main([str(bench_dir)]) == 0
    html = bench_dir / "report" / "index.html"
    dom = dump_dom(html, tmp_path / "chromium-profile")
    for title in ("Do the paper's claims hold here?", "Table I: Tracking ATE RMSE",
                  "Table II: Per-sequence tracking", "Table III: Background-only",
                  "Table IV: Runtime per frame"):
        assert title in dom
    p = _Imgs()
    p.feed(dom)
    assert p.tables == 5
    _check_images(html, p.srcs)
    # the browser itself decoded every image (the page counts them after its load event)
    n = len(p.srcs)
    assert f'data-images-loaded="{n}/{n}"' in dom
    names = [Path(s).name for s in p.srcs]
    assert "traj_stop_and_go.png" in names and "timing.png" in names
    # side by side (input / MoPe / memoryless / clean background) and posterior overlays
    frames = sorted({n.split("_")[-1] for n in names if n.startswith("mope_stop_and_go_")})
    assert frames, names
    for f in frames:
        for prefix in ("in", "mope", "memoryless", "bg"):
            assert f"{prefix}_stop_and_go_{f}" in names
    assert any(n.startswith("post_mope_") for n in names) and any(n.startswith("post_memoryless_") for n in names)
    # the MoPe image shown is the run's final map rendered at its estimated pose of that frame
    from mope.data.io import read_tum_trajectory
    from mope.data.sequence import open_sequence
    from mope.slam.gaussians import GaussianMap, render_map
    import torch

    f0 = int(frames[0].split(".")[0])
    run = bench_dir / "runs/stop_and_go/mope/seed0"
    seq = open_sequence(bench_dir / "data" / "stop_and_go-96x72-f12-s0")
    ts, poses = read_tum_trajectory(run / "traj_est.txt")
    j = int(np.argmin(np.abs(ts - seq.timestamps[f0])))
    with torch.no_grad():
        col = render_map(GaussianMap.from_ply(run / "map.ply"), torch.as_tensor(poses[j]),
                         torch.as_tensor(seq.intrinsics.K, dtype=torch.float32), 96, 72).color
    expect = np.clip(np.rint(col.clamp(0, 1).numpy() * 255), 0, 255).astype(np.uint8)
    shown = iio.imread(html.parent / "index_assets" / f"mope_stop_and_go_{f0:05d}.png")
    assert np.abs(shown.astype(int) - expect.astype(int)).max() <= 1
    # the frames shown are pause frames of the sequence
    pause = json.loads((bench_dir / "data" / "stop_and_go-96x72-f12-s0" / "meta.json").read_text())["pause_frames"]
    if pause:
        assert all(int(f.split(".")[0]) in pause for f in frames)


def test_without_a_map_the_report_shows_the_saved_render_panel(bench_dir, tmp_path):
    """No map.ply: the renders the runs saved are shown, read from their panels (the titled
    images/render_<i>.png figure is never cropped), pixel for pixel."""
    copy = tmp_path / "bench"
    shutil.copytree(bench_dir, copy, symlinks=True)
    suite = copy / "suite.json"  # the runs' folders may be recorded absolute
    suite.write_text(suite.read_text().replace(str(bench_dir), str(copy)))
    for m in ("mope", "memoryless"):
        for ply in (copy / "runs" / "stop_and_go" / m).glob("seed*/map.ply"):
            ply.unlink()
    assert report_main([str(copy)]) == 0
    assets = copy / "report" / "index_assets"
    shown = sorted(assets.glob("mope_stop_and_go_*.png"))
    assert shown
    for f in shown:
        panel = copy / "runs/stop_and_go/mope/seed0/images/panels" / f"render_{f.stem.split('_')[-1]}.png"
        assert np.array_equal(iio.imread(f), iio.imread(panel)[..., :3])
    page = (copy / "report" / "index.html").read_text()
    assert "render saved during the run" in page


def test_embedded_report_is_one_file(bench_dir, tmp_path):
    out = tmp_path / "one" / "report.html"
    assert report_main([str(bench_dir), "--out", str(out), "--embed"]) == 0
    assert sorted(p.name for p in out.parent.iterdir()) == ["report.html"]  # no assets folder
    dom = dump_dom(out, tmp_path / "chromium-profile")
    p = _Imgs()
    p.feed(dom)
    assert len(p.srcs) >= 3
    assert f'data-images-loaded="{len(p.srcs)}/{len(p.srcs)}"' in dom
    for src in p.srcs:
        m = re.match(r"data:image/png;base64,(.+)", src)
        assert m, src[:40]
        img = iio.imread(io.BytesIO(base64.b64decode(m.group(1))), extension=".png")
        assert img.ndim == 3 and min(img.shape[:2]) >= 16


def test_report_of_a_non_bench_folder_is_a_clear_error(tmp_path, capsys):
    assert report_main([str(tmp_path)]) == 2
    assert "suite.json" in capsys.readouterr().err
