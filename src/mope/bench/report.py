"""``mope report RUN_DIR``: one HTML page with everything a bench run produced.

RUN_DIR/report/index.html plus RUN_DIR/report/index_assets/*.png (``<page stem>_assets/``,
relative links; the folder is self-contained and can be copied as a whole), or, with
``embed=True``, a single HTML file with the images inlined as base64 data URIs. The assets folder
holds a manifest of the files the report wrote; a later report removes only those, and refuses an
assets folder it did not make. Also (re)writes the tables to RUN_DIR/tables/.

Sections: run status; the claims and the paper's tables; trajectory plots (ground truth and
every method, aligned as for the ATE); side-by-side images (input / MoPe / memoryless / clean
background) at the frames where people pause (meta.json ``pause_frames``): each run's *final*
map (``map.ply``) rendered at its estimated pose of that frame (``traj_est.txt``), where a
paused person baked into the map shows as a ghost; without a map, the renders the run saved
(the render panel ``images/panels/render_<i>.png`` of ``images/render_<i>.png``, nearest saved
frame); posterior overlays (``images/posterior_<i>.png``)
of MoPe and memoryless at the saved frames nearest the pauses; the timing breakdown per stage.
Anything a run did not save is said so on the page, never invented.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from mope.bench.tables import Table, average_over, build_tables, cell_stat, load_records, write_tables

STAGE_KEYS = ("uncertainty", "filter", "tracking", "mapping")
TRAJ_METHODS = ("mope", "memoryless")


# --------------------------------------------------------------------------- helpers


class _Assets:
    """Image files of the page: written under ``<page stem>_assets/`` next to the page and linked
    relatively, or (embed) written to a temporary folder and inlined.

    The folder's manifest (MANIFEST) lists every file the report wrote there; a new report
    removes exactly those before writing, so files someone else put there are never touched.
    A non-empty folder without a manifest was not made by a report: FileExistsError."""

    MANIFEST = ".mope-report-assets.json"

    def __init__(self, folder: Path, embed: bool) -> None:
        self.embed = embed
        self.written: list[str] = []
        self._tmp = None
        if embed:
            import tempfile

            self._tmp = tempfile.TemporaryDirectory(prefix="mope-report-")
            self.folder = Path(self._tmp.name)
            return
        self.folder = folder
        if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
            raise FileExistsError(f"{folder}: exists and is not a folder; the report writes its "
                                  f"images there: choose another --out")
        if folder.is_dir():
            self._remove_own_files()
        folder.mkdir(parents=True, exist_ok=True)

    def _remove_own_files(self) -> None:
        manifest = self.folder / self.MANIFEST
        if not manifest.is_file():
            if any(self.folder.iterdir()):
                raise FileExistsError(f"{self.folder}: holds files that mope report did not "
                                      f"write (no {self.MANIFEST}); it is left alone: choose "
                                      f"another --out")
            return
        try:
            names = json.loads(manifest.read_text()).get("files", [])
        except (OSError, ValueError, AttributeError):
            raise FileExistsError(f"{manifest}: unreadable manifest; remove the folder yourself "
                                  f"or choose another --out") from None
        for name in names:
            p = self.folder / str(name)
            # only plain names the report writes (no paths): a tampered manifest cannot reach out
            if Path(str(name)).name == str(name) and p.is_file() and not p.is_symlink():
                p.unlink()
        manifest.unlink()

    def path(self, name: str) -> Path:
        self._note(name)
        return self.folder / name

    def _note(self, name: str) -> None:
        if name not in self.written:
            self.written.append(name)
            if not self.embed:  # the manifest is current after every file: a crash leaves it right
                tmp = self.folder / (self.MANIFEST + ".tmp")
                tmp.write_text(json.dumps({"files": self.written}, indent=1) + "\n")
                tmp.replace(self.folder / self.MANIFEST)

    def src(self, name: str) -> str:
        p = self.folder / name
        if self.embed:
            return "data:image/png;base64," + base64.b64encode(p.read_bytes()).decode("ascii")
        return f"{self.folder.name}/{name}"

    def save(self, name: str, img_u8: np.ndarray) -> str:
        import imageio.v3 as iio

        iio.imwrite(self.path(name), img_u8)
        return self.src(name)

    def close(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _read_u8(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    img = np.asarray(iio.imread(path))
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    return img[..., :3].astype(np.uint8)


def _table_html(t: Table) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in [t.group_header] + t.columns)
    body = []
    for label, cells in t.rows:
        tds = []
        for c in cells:
            txt = html.escape(c.fmt(markdown=False))
            if c.best and c.text is None:
                txt = f"<b>{txt}</b>"
            title = "" if c.p is None else f' title="p = {c.p:.3g}"'
            tds.append(f"<td{title}>{txt}</td>")
        body.append(f"<tr><th>{html.escape(label)}</th>{''.join(tds)}</tr>")
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in t.notes)
    return (f'<section class="table" id="table-{t.id}"><h3>{html.escape(t.heading)}</h3>'
            f"<table class=t-{t.id}><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
            f"<ul class=notes>{notes}</ul></section>")


def _figure(src: str, caption: str) -> str:
    return (f'<figure><img src="{src}" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _missing(caption: str, why: str) -> str:
    return f'<figure class="missing"><div>{html.escape(why)}</div><figcaption>{html.escape(caption)}</figcaption></figure>'


# --------------------------------------------------------------------------- sections


def _suite(run_dir: Path) -> dict:
    from mope.bench.tables import read_suite_json

    f = run_dir / "suite.json"
    if not f.is_file():
        raise FileNotFoundError(f"{f}: neither a bench folder (`mope bench --out {run_dir}`) nor a "
                                f"run folder (`mope run --out {run_dir}`, with metrics.json)")
    return read_suite_json(run_dir)


def _status_html(run_dir: Path, suite: dict) -> str:
    ok = failed = missing = 0
    fails = []
    for r in suite["runs"]:
        d = Path(r["out_dir"])
        if not d.is_absolute():
            d = run_dir / d
        if (d / "done.json").is_file():
            ok += 1
        elif (d / "failed.json").is_file():
            failed += 1
            try:
                err = json.loads((d / "failed.json").read_text()).get("error", "")
            except json.JSONDecodeError:
                err = "unreadable failed.json"
            fails.append(f"<li><code>{html.escape(r['label'])}</code>: {html.escape(str(err))}</li>")
        else:
            missing += 1
    prof = suite.get("profile", {})
    s = (f"<p>Profile <b>{html.escape(str(prof.get('name')))}</b> "
         f"({prof.get('frames')} synthetic frames at {prof.get('width')}x{prof.get('height')}). "
         f"Runs: {ok} finished, {failed} failed, {missing} not run.</p>")
    if fails:
        s += "<ul class=failed>" + "".join(fails) + "</ul>"
    return s


def _data_dir(run_dir: Path, suite: dict, name: str, seed: int) -> Path | None:
    d = next((r["data_dir"] for r in suite["runs"] if r["sequence"] == name and r["seed"] == seed), None)
    if d is None:
        return None
    return Path(d) if Path(d).is_absolute() else run_dir / d


def _open(seq_d: dict, data_dir: Path, depth_source: str = "sensor"):
    """The input sequence of a run (as the runs opened it)."""
    from mope.bench.runner import open_run_sequence
    from mope.bench.suite import MOPE, RunSpec, SequenceSpec

    spec = RunSpec(SequenceSpec(**seq_d), MOPE, 0, str(data_dir), "", depth_source=depth_source)
    return open_run_sequence(spec)


def _first_seed(records: dict, seq: str, methods) -> int | None:
    seeds = sorted({k for (s, m, k) in records if s == seq and m in methods})
    return seeds[0] if seeds else None


def _trajectory_section(run_dir: Path, suite: dict, records: dict, assets: _Assets) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mope.eval.traj import evaluate_trajectory

    main = suite["layout"].get("main")
    if not main:
        return "<p>No tracking runs in this bench.</p>"
    seqs = {s["name"]: s for s in suite["sequences"]}
    methods = [r[0] for r in main["rows"]]
    labels = {r[0]: r[1] for r in main["rows"]}
    served = {r[0]: r[2] for r in main["rows"]}
    parts = []
    for name in main["sequences"]:
        seed = _first_seed(records, name, methods)
        if seed is None:
            parts.append(_missing(name, "no finished run"))
            continue
        data_dir = _data_dir(run_dir, suite, name, seed)
        try:
            seq = _open(seqs[name], data_dir)
        except Exception as e:  # data moved or removed: say so on the page
            parts.append(_missing(name, f"cannot open the data ({e})"))
            continue
        poses = seq.gt_poses()
        keep = [i for i, p in enumerate(poses) if p is not None]
        if len(keep) < 3:
            parts.append(_missing(name, "the sequence has no ground-truth trajectory"))
            continue
        gt = (seq.timestamps[keep], np.stack([poses[i] for i in keep]))
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
        drawn_gt = False
        # the SLAM methods and the first classical peer (more lines would hide each other)
        show = [m for m in methods if m in TRAJ_METHODS] + [m for m in methods if m.startswith("cv-")][:1]
        for m in show:
            rec = records.get((name, served[m].get(name, ""), seed))
            if rec is None or not (rec["dir"] / "traj_est.txt").is_file():
                continue
            try:
                res = evaluate_trajectory(rec["dir"] / "traj_est.txt", gt, align="se3", max_diff=0.02)
            except ValueError:
                continue
            est, g = res["aligned"]["est_xyz"], res["aligned"]["gt_xyz"]
            for ax, (a, b) in zip(axes, ((0, 1), (0, 2))):
                if not drawn_gt:
                    ax.plot(g[:, a], g[:, b], "-", color="0.2", lw=2.0, label="ground truth")
                ax.plot(est[:, a], est[:, b], "-", lw=1.1,
                        label=f"{labels[m]} ({100 * res['ate_rmse_m']:.2f} cm)")
            drawn_gt = True
        for ax, (la, lb) in zip(axes, (("x [m]", "y [m]"), ("x [m]", "z [m]"))):
            ax.set_xlabel(la)
            ax.set_ylabel(lb)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(True, lw=0.3)
        axes[0].legend(fontsize=7, loc="best")
        fig.suptitle(f"{name} (seed {seed}), SE(3)-aligned")
        fig.tight_layout()
        fname = f"traj_{_safe(name)}.png"
        fig.savefig(assets.path(fname), dpi=90)
        plt.close(fig)
        parts.append(_figure(assets.src(fname), f"{name}: trajectories (seed {seed})"))
    return '<div class="grid">' + "".join(parts) + "</div>"


def _saved_frames(run: Path, prefix: str) -> dict[int, Path]:
    out = {}
    for p in (run / "images").glob(f"{prefix}_*.png"):
        try:
            out[int(p.stem.split("_")[-1])] = p
        except ValueError:
            continue
    return out


class _FinalMap:
    """The final map of a run (map.ply) rendered at the run's estimated pose of a frame: what a
    person sees in the map afterwards at the moment someone paused (ghosts show here)."""

    def __init__(self, run: Path, intrinsics) -> None:
        import torch

        from mope.data.io import read_tum_trajectory
        from mope.slam.gaussians import GaussianMap

        self.map = GaussianMap.from_ply(run / "map.ply")
        self.stamps, self.poses = read_tum_trajectory(run / "traj_est.txt")
        self.K = torch.as_tensor(intrinsics.K, dtype=torch.float32)
        self.W, self.H = intrinsics.width, intrinsics.height

    def render(self, timestamp: float) -> np.ndarray | None:
        import torch

        from mope.slam.gaussians import render_map

        j = int(np.argmin(np.abs(self.stamps - timestamp)))
        if abs(self.stamps[j] - timestamp) > 1e-3:
            return None  # the run has no pose for this frame
        pose = torch.as_tensor(self.poses[j], dtype=torch.float64)
        with torch.no_grad():
            col = render_map(self.map, pose, self.K, self.W, self.H).color
        return np.clip(np.rint(col.clamp(0, 1).cpu().numpy() * 255), 0, 255).astype(np.uint8)


def _pick_frames(pause: list[int], available: list[int], k: int) -> list[tuple[int, int | None]]:
    """Up to k (frame, pause_frame) pairs: for pause frames spread over the sequence, the nearest
    frame both runs saved; without pause frames, saved frames from the middle."""
    if not available:
        return []
    if not pause:
        mid = available[len(available) // 2:] + available[:len(available) // 2]
        return [(f, None) for f in sorted(mid[:k])]
    picks = []
    chosen = [pause[int(round(x))] for x in np.linspace(0, len(pause) - 1, min(k, len(pause)))]
    for pf in chosen:
        f = min(available, key=lambda a: abs(a - pf))
        if f not in [p[0] for p in picks]:
            picks.append((f, pf))
    return picks


def _renders_section(run_dir: Path, suite: dict, records: dict, assets: _Assets, k: int) -> str:
    from mope.slam.outputs import render_panels

    main = suite["layout"].get("main")
    if not main:
        return "<p>No MoPe / memoryless runs in this bench.</p>"
    seqs = {s["name"]: s for s in suite["sequences"]}
    served = {r[0]: r[2] for r in main["rows"]}
    blocks_r, blocks_p = [], []
    for name in main["sequences"]:
        seed = _first_seed(records, name, ("mope", "memoryless"))
        recs = {m: records.get((name, served.get(m, {}).get(name, ""), seed)) for m in TRAJ_METHODS}
        if seed is None or any(r is None for r in recs.values()):
            blocks_r.append(f"<h4>{html.escape(name)}</h4><p>MoPe and memoryless runs are not both finished.</p>")
            continue
        data_dir = _data_dir(run_dir, suite, name, seed)
        meta_f = Path(data_dir) / "meta.json"
        pause = sorted(json.loads(meta_f.read_text()).get("pause_frames", [])) if meta_f.is_file() else []
        try:
            seq = _open(seqs[name], data_dir)
        except Exception as e:
            blocks_r.append(f"<h4>{html.escape(name)}</h4><p>cannot open the data ({html.escape(str(e))}).</p>")
            continue
        # the render panel of each images/render_<i>.png (the figure itself is for people)
        rend = {m: {i: r for i, (r, _) in render_panels(recs[m]["dir"]).items()}
                for m in TRAJ_METHODS}
        post = {m: _saved_frames(recs[m]["dir"], "posterior") for m in TRAJ_METHODS}
        common_p = sorted(set(post["mope"]) & set(post["memoryless"]))
        ptxt = f"pause frames {pause[:8]}{'...' if len(pause) > 8 else ''}" if pause else "no pause frames (no one stops)"
        # side by side: the final maps rendered at the pause frames (map.ply + estimated pose);
        # without a map, the renders the runs saved during the run, at the nearest saved frame
        try:
            final = {m: _FinalMap(recs[m]["dir"], seq.intrinsics) for m in TRAJ_METHODS}
            frames = _pick_frames(pause, list(range(len(seq))), k)
            how = "final map rendered at the run's estimated pose"
        except (ImportError, OSError, ValueError) as e:
            final = None
            frames = _pick_frames(pause, sorted(set(rend["mope"]) & set(rend["memoryless"])), k)
            how = f"render saved during the run (no final map: {e})"
        rows = []
        for f, pf in frames:
            if f >= len(seq):
                continue
            figs = []
            paths = seq.paths(f)
            tag = f"{_safe(name)}_{f:05d}"
            figs.append(_figure(assets.save(f"in_{tag}.png", _read_u8(Path(paths["rgb"]))), f"input, frame {f}"))
            for m, lab in (("mope", "MoPe"), ("memoryless", "memoryless")):
                img = final[m].render(float(seq.timestamps[f])) if final else _read_u8(rend[m][f])
                if img is None:
                    figs.append(_missing(f"{lab}", "no estimated pose for this frame"))
                else:
                    figs.append(_figure(assets.save(f"{m}_{tag}.png", img), f"{lab}: {how}"))
            if "background_rgb" in paths:
                figs.append(_figure(assets.save(f"bg_{tag}.png", _read_u8(Path(paths["background_rgb"]))),
                                    "clean background"))
            else:
                figs.append(_missing("clean background", "the data has no clean background"))
            when = f"frame {f}" + (f" (pause frame {pf})" if pf is not None and pf != f
                                   else " (a pause frame)" if pf is not None else "")
            rows.append(f'<div class="row"><p>{html.escape(when)}</p><div class="grid4">{"".join(figs)}</div></div>')
        if not rows:
            rows.append("<p>No frames to show: the runs saved neither a final map nor renders.</p>")
        blocks_r.append(f"<h4>{html.escape(name)} (seed {seed}; {html.escape(ptxt)})</h4>" + "".join(rows))
        # posterior overlays
        prow = []
        for f, pf in _pick_frames(pause, common_p, k):
            tag = f"{_safe(name)}_{f:05d}"
            figs = [_figure(assets.save(f"post_{m}_{tag}.png", _read_u8(post[m][f])),
                            f"{lab}, frame {f}") for m, lab in
                    (("mope", "MoPe posterior p_t"), ("memoryless", "memoryless p_t = m_t"))]
            prow.append('<div class="grid4">' + "".join(figs) + "</div>")
        if not prow:
            prow.append("<p>The runs saved no posterior overlays (images/posterior_*.png) at common frames.</p>")
        blocks_p.append(f"<h4>{html.escape(name)} (seed {seed})</h4>" + "".join(prow))
    return ("<h2 id=renders>The final maps at the frames where people pause</h2>" + "".join(blocks_r)
            + "<h2 id=posteriors>Posterior overlays</h2><p>Dynamic probability over the input "
            "(bright = dynamic).</p>" + "".join(blocks_p))


def _timing_section(suite: dict, records: dict, assets: _Assets) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    main = suite["layout"].get("main")
    if not main:
        return "<p>No runs with timing.</p>"
    bars = []
    for key, label, cells in main["rows"]:
        stages = []
        for st in STAGE_KEYS + ("total",):
            s = average_over([cell_stat(records, q, cells.get(q), f"timing:ms_per_frame.{st}", main["seeds"])
                              for q in main["sequences"] if cells.get(q)])
            stages.append(None if s is None else s.mean)
        if stages[-1] is not None:
            bars.append((label, stages))
    if not bars:
        return "<p>No timing.json in the finished runs.</p>"
    fig, ax = plt.subplots(figsize=(9, 0.5 * len(bars) + 1.5))
    colors = ["tab:purple", "tab:red", "tab:blue", "tab:green", "0.7"]
    for i, (label, st) in enumerate(bars):
        left = 0.0
        for j, name in enumerate(STAGE_KEYS):
            v = st[j] or 0.0
            ax.barh(i, v, left=left, color=colors[j], label=name if i == 0 else None)
            left += v
        other = max(0.0, st[-1] - left)
        ax.barh(i, other, left=left, color=colors[-1], label="other" if i == 0 else None)
        ax.text(st[-1], i, f" {st[-1]:.1f} ms", va="center", fontsize=8)
    ax.set_yticks(range(len(bars)), [b[0] for b in bars], fontsize=8)
    ax.set_xlabel("ms per frame (mean over sequences and seeds)")
    ax.legend(fontsize=8, loc="lower right")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(assets.path("timing.png"), dpi=90)
    plt.close(fig)
    return '<div class="narrow">' + _figure(assets.src("timing.png"), "Per-stage time per frame") + "</div>"


CSS = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1400px;color:#222}
table{border-collapse:collapse;margin:.5em 0;font-size:13px}td,th{border:1px solid #ccc;padding:3px 7px;text-align:right}
th:first-child{text-align:left}thead th{background:#f0f0f0}ul.notes{font-size:12px;color:#555}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(460px,1fr));gap:10px}
.grid4{display:grid;grid-template-columns:repeat(4,1fr);gap:6px}figure{margin:0}
figure img{width:100%;image-rendering:pixelated;border:1px solid #ddd}figcaption{font-size:12px;color:#555}
figure.missing div{border:1px dashed #bbb;padding:2em 1em;color:#888;font-size:12px;text-align:center}
ul.failed{color:#a00;font-size:12px}.narrow{max-width:900px}
table.t-claims td{text-align:left}"""


def write_report(run_dir: Path, out: Path | None = None, *, embed: bool = False,
                 frames_per_sequence: int = 3) -> Path:
    """Write the report page of a bench folder; returns the HTML path.

    Args:
        run_dir: the bench folder (``mope bench --out RUN_DIR``), or one ``mope run --out DIR``
            folder (then :func:`write_run_report`).
        out: the HTML file (default RUN_DIR/report/index.html); its images go to
            ``<stem>_assets/`` next to it.
        embed: inline the images (one self-contained file) instead of linking them.
        frames_per_sequence: side-by-side frames shown per sequence.
    """
    run_dir = Path(run_dir)
    if not (run_dir / "suite.json").is_file() and (run_dir / "metrics.json").is_file():
        return write_run_report(run_dir, out, embed=embed)  # one `mope run` folder
    suite = _suite(run_dir)
    out = Path(out) if out is not None else run_dir / "report" / "index.html"
    out.parent.mkdir(parents=True, exist_ok=True)
    tables = build_tables(run_dir)
    write_tables(tables, run_dir / "tables")
    records = load_records(run_dir)
    if out.is_dir():
        raise IsADirectoryError(f"{out}: is a folder; --out names the HTML file to write")
    assets = _Assets(out.parent / f"{out.stem}_assets", embed)
    try:
        page = _page(run_dir, suite, tables, records, assets, frames_per_sequence)
    finally:
        assets.close()
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(page)
    tmp.replace(out)
    return out


def _page(run_dir: Path, suite: dict, tables, records, assets: _Assets,
          frames_per_sequence: int) -> str:
    body = [f"<h1>MoPe bench report</h1><p>{html.escape(str(run_dir.resolve()))} — generated "
            f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}</p>",
            "<nav><a href=#tables>tables</a> · <a href=#trajectories>trajectories</a> · "
            "<a href=#renders>renders</a> · <a href=#posteriors>posteriors</a> · "
            "<a href=#timing>timing</a></nav>",
            "<h2 id=status>Runs</h2>", _status_html(run_dir, suite),
            "<h2 id=tables>Tables</h2>"] + [_table_html(t) for t in sorted(tables, key=lambda t: t.id != "claims")]
    body += ["<h2 id=trajectories>Trajectories</h2>", _trajectory_section(run_dir, suite, records, assets)]
    body += [_renders_section(run_dir, suite, records, assets, frames_per_sequence)]
    body += ["<h2 id=timing>Timing breakdown</h2>", _timing_section(suite, records, assets)]
    # after load, the page records how many of its images the browser decoded (a check for
    # headless tests, harmless for people)
    script = ("<script>window.addEventListener('load',function(){var im=document.images,n=0;"
              "for(var i=0;i<im.length;i++){if(im[i].complete&&im[i].naturalWidth>0)n++;}"
              "document.body.setAttribute('data-images-loaded',n+'/'+im.length);});</script>")
    page = ("<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>MoPe bench report</title>"
            f"<style>{CSS}</style>{script}</head><body>" + "\n".join(body) + "</body></html>\n")
    return page


# --------------------------------------------------------------------------- one run


def write_run_report(run_dir: Path, out: Path | None = None, *, embed: bool = False) -> Path:
    """The page of one ``mope run --out DIR`` folder: what ran, its metrics.json and
    timing.json, and the images it saved (trajectory, posterior / uncertainty overlays,
    input | map render). Images are linked where they are (``DIR/images``), or inlined with
    ``embed``; nothing is copied. Returns the HTML path (default DIR/report/index.html)."""
    run_dir = Path(run_dir)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    timing = (json.loads((run_dir / "timing.json").read_text())
              if (run_dir / "timing.json").is_file() else {})
    out = Path(out) if out is not None else run_dir / "report" / "index.html"
    out.parent.mkdir(parents=True, exist_ok=True)

    def src(p: Path) -> str:
        if embed:
            return "data:image/png;base64," + base64.b64encode(p.read_bytes()).decode("ascii")
        return Path(os.path.relpath(p.resolve(), out.parent.resolve())).as_posix()

    def table(rows: dict) -> str:
        cells = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt_value(v))}</td></tr>"
                        for k, v in rows.items() if not isinstance(v, (dict, list)))
        return f"<table>{cells}</table>"

    images = run_dir / "images"
    body = [f"<h1>mope run: {html.escape(str(metrics.get('method', '?')))}</h1>"
            f"<p>{html.escape(str(run_dir.resolve()))} — generated "
            f"{datetime.now(timezone.utc).isoformat(timespec='seconds')}</p>",
            "<h2 id=metrics>Metrics (metrics.json)</h2>", table(metrics)]
    if timing:
        body += ["<h2 id=timing>Timing (timing.json)</h2>",
                 table({f"ms_per_frame.{k}": v for k, v in timing.get("ms_per_frame", {}).items()}
                       | {k: v for k, v in timing.items() if k != "ms_per_frame"})]
    figs = []
    if (images / "trajectory.png").is_file():
        figs.append(_figure(src(images / "trajectory.png"), "trajectory"))
    else:
        figs.append(_missing("trajectory", "the run saved no images/trajectory.png"))
    body += ["<h2 id=trajectory>Trajectory</h2>", '<div class="grid">' + "".join(figs) + "</div>"]
    for prefix, heading in (("posterior", "Dynamic posterior p_t"),
                            ("uncertainty", "Uncertainty beta_t"),
                            ("render", "Input | final map rendered at the estimated pose")):
        saved = _saved_frames(run_dir, prefix)
        figs = [_figure(src(saved[f]), f"{prefix}, frame {f}") for f in sorted(saved)]
        body += [f"<h2 id={prefix}>{heading}</h2>",
                 '<div class="grid">' + "".join(figs) + "</div>" if figs else
                 f"<p>The run saved no images/{prefix}_*.png.</p>"]
    page = ("<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>mope run report</title>"
            f"<style>{CSS}</style></head><body>" + "\n".join(body) + "</body></html>\n")
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(page)
    tmp.replace(out)
    return out


def _fmt_value(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "n/a" if v is None else str(v)
