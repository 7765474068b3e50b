"""``run_slam``: open a sequence, run the System frame by frame, write every output.

Used by ``mope run``, ``mope demo`` and the benchmark suite.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np

from mope.slam.config import SlamConfig, config_record
from mope.slam.outputs import (MONOCULAR_MESSAGE, FrameLogWriter, TrajectoryWriter,
                               compute_metrics, timing_summary, write_json, write_overlays)
from mope.slam.result import RunResult


def open_for_slam(data: Path, cfg: SlamConfig, intrinsics=None, fps: float | None = None):
    """The sequence ``cfg`` asks for (selection, resize, depth source). ``intrinsics`` (a preset,
    a file, or values ``"fx fy cx cy width height"``) and ``fps`` (image folders and videos:
    timestamps are index / fps) are passed to ``open_sequence``."""
    from mope.data import DataError
    from mope.data.sequence import open_sequence

    kw = dict(stride=cfg.stride, start=cfg.start, max_frames=cfg.max_frames,
              depth_prior=cfg.depth_prior, resize=cfg.resize, intrinsics=intrinsics)
    if cfg.depth_source == "prior" and cfg.depth_prior is None:
        kw["depth_source"] = "prior"
    if fps is not None:
        if (Path(data) / "rgb.txt").is_file():
            raise DataError(f"{data}: --fps applies to image folders and videos; this folder has "
                            f"timestamps (rgb.txt)")
        kw["fps"] = fps
    return open_sequence(Path(data), **kw)


_warned_prior_off = False


def _without_missing_prior(cfg: SlamConfig) -> tuple[SlamConfig, str | None]:
    """``cfg`` with the person prior switched off when it asks for MediaPipe and MediaPipe does
    not import here, and the reason (None: unchanged). The run goes on without the prior; one
    warning line per process says how to install it."""
    global _warned_prior_off
    from mope.uncertainty.semantic import MEDIAPIPE_INSTALL, mediapipe_missing

    if not (cfg.ablation.semantic_prior and cfg.semantic.kind == "mediapipe"):
        return cfg, None
    why = mediapipe_missing()
    if why is None:
        return cfg, None
    if not _warned_prior_off:
        print(f"mope: warning: running without the MediaPipe person prior ({why}); to install "
              f"it: {MEDIAPIPE_INSTALL}", file=sys.stderr)
        _warned_prior_off = True
    off = dataclasses.replace(cfg, ablation=dataclasses.replace(cfg.ablation,
                                                                semantic_prior=False))
    return off, f"mediapipe is not installed ({why})"


def warm_up(data: Path, out: Path, cfgs: list[SlamConfig], frames: int = 8,
            overwrite: bool = False) -> None:
    """Run each config once on the first ``frames`` frames of ``data``, untimed, into
    ``out/<i>``. For timing several methods one after the other in one process: the first run
    pays one-time costs (allocator growth, lazy imports, kernel caches in torch/kornia) that
    the later ones do not. Measured at 320x240 (mope without a segmenter, run first, against
    memoryless): 1.07x the baseline's ms/frame without the warm-up, 0.99x with it."""
    if frames <= 0:
        return
    for i, cfg in enumerate(cfgs):
        run_slam(data, Path(out) / str(i), dataclasses.replace(cfg, max_frames=frames),
                 progress=False, overwrite=overwrite)


def run_slam(data: Path, out: Path, cfg: SlamConfig, progress: bool = True,
             on_frame: Callable | None = None, *, intrinsics=None, fps: float | None = None,
             overwrite: bool = False, command: list[str] | None = None,
             overwrite_flag: str = "--overwrite", resume: bool = False
             ) -> dict:
    """Run the system on the sequence at ``data`` and write all outputs into ``out``.

    ``out`` must be new, empty or hold an earlier run of the same ``data`` (its files are
    replaced); anything else needs ``overwrite``, which removes only the files a run writes
    (``mope.slam.runfolder``). ``run.json`` is written first (state ``running``) and ends as
    ``completed``, ``interrupted`` or ``failed``; ``command`` is the command line it records
    (default ``sys.argv``); ``overwrite_flag`` how the refusal spells the overwrite option.
    ``on_frame(position, FrameResult)`` is called after each frame (tests use it to interrupt).
    ``intrinsics`` / ``fps``: see :func:`open_for_slam` (``mope run --intrinsics`` / ``--fps``).
    Returns ``{"metrics": ..., "timing": ..., "out": out}``. A run that fails midway keeps
    ``traj_est.txt`` and ``frames.csv`` (flushed per frame) and writes ``timing.json`` /
    partial ``metrics.json``.
    SIGINT / SIGTERM (main thread only) stop the run after the current frame: the partial
    outputs are written and RunInterrupted (a KeyboardInterrupt) is raised.
    Every ``cfg.checkpoint_every`` keyframes, and when stopped by a signal, a checkpoint goes
    into ``out/checkpoint/`` (``mope.slam.checkpoint``; removed when the run completes).
    ``resume``: continue the unfinished run in ``out`` from its checkpoint (same ``data`` and
    configuration; ``intrinsics`` / ``fps`` default to the run's); DataError / ConfigError when
    there is nothing to resume or the inputs differ.
    Raises DataError (with MONOCULAR_MESSAGE) when the sequence has no depth prior and no
    depth network is configured (``depth_model``).
    """
    from mope.data import DataError
    from mope.slam import checkpoint
    from mope.slam.runfolder import RunInterrupted, RunRecord, StopOnSignal, prepare_out
    from mope.slam.system import System, pick_device

    cfg, prior_off = _without_missing_prior(cfg)
    out = Path(out)
    ckpt, previous = None, None
    if resume:
        ckpt, previous = checkpoint.for_resume(out, Path(data), overwrite)
        opened = ckpt["loop"]["inputs"]["open"]
        intrinsics = opened["intrinsics"] if intrinsics is None else intrinsics
        fps = opened["fps"] if fps is None else fps
    seq = open_for_slam(Path(data), cfg, intrinsics, fps)
    if not seq.has_depth and cfg.depth_model is None:
        raise DataError(f"{data}: {MONOCULAR_MESSAGE}")
    if len(seq) == 0:
        raise DataError(f"{data}: the selection holds no frames")
    device = str(pick_device(cfg.device))
    inputs = checkpoint.run_inputs(cfg, seq, intrinsics, fps, device)
    if ckpt is not None:
        checkpoint.check_inputs(ckpt, out, inputs)
    else:
        prepare_out(out, Path(data), overwrite, overwrite_flag)
    out.mkdir(parents=True, exist_ok=True)
    record = RunRecord(out, Path(data), command, device)
    if previous is not None:
        record.update(started_utc=previous.get("started_utc"),
                      resumed=[*previous.get("resumed", []),
                               {"utc": _now(), "after_frames": ckpt["loop"]["next"]}])
    (out / "images").mkdir(exist_ok=True)
    write_json(out / "config.json", config_record(cfg))
    t_load = time.perf_counter()
    if progress:  # a first run builds the C++ kernels here (~1 min), later ones load them
        print(f"mope run ({cfg.preset}): loading models and kernels ...", file=sys.stderr,
              flush=True)
    try:
        system = System(cfg, seq.intrinsics)
        if ckpt is not None:
            system.load_state_dict(ckpt["system"], ckpt["keyframes_before"])
    except BaseException as e:
        record.update(state="failed", error=f"{type(e).__name__}: {e}")
        raise
    if progress:
        print(f"mope run ({cfg.preset}): ready in {time.perf_counter() - t_load:.1f} s",
              file=sys.stderr, flush=True)
    n = len(seq)
    k = max(1, cfg.num_overlay_frames)
    sample = sorted({int(round(x)) for x in np.linspace(0, n - 1, min(k, n))})
    start, est, gt, ts, traj, wall_before = 0, {}, {}, {}, None, 0.0
    if ckpt is not None:
        start, est, gt, ts, traj, wall_before = checkpoint.loop_from_state(ckpt["loop"])
        checkpoint.remove_stale(out, ckpt["keyframe_chunks"])
        if progress:
            print(f"mope run ({cfg.preset}): resuming after frame {start} of {n}",
                  file=sys.stderr, flush=True)
    saver = checkpoint.Checkpointer(out, cfg.checkpoint_every,
                                    ckpt["keyframe_chunks"] if ckpt is not None else None)
    writer = TrajectoryWriter(out / "traj_est.txt", traj)
    frame_log = FrameLogWriter(out / "frames.csv", _frame_log_start(out, start, ckpt is not None))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n, initial=start, unit="frame", desc=f"mope run ({cfg.preset})",
                   dynamic_ncols=True)
    finish_ms = None
    t_start = time.perf_counter()
    metrics: dict = {}
    timing: dict = {}
    completed = False
    state = "failed"
    stop = StopOnSignal()
    # read ahead so the person prior and the depth network of the next frames can run during
    # keyframe mapping; a frame that fails to read is kept as its error and raised when the run
    # reaches it
    ahead = system.reads_ahead
    buf: deque = deque()
    read = start
    try:
        with stop:
            for i in range(start, n):
                while read < n and read <= i + ahead and \
                        not (buf and isinstance(buf[-1], Exception)):
                    try:
                        buf.append(seq[read])
                    except Exception as e:
                        buf.append(e)
                    read += 1
                frame = buf.popleft()
                if isinstance(frame, Exception):
                    raise frame
                res = system.process(frame,
                                     upcoming=[f for f in buf if not isinstance(f, Exception)])
                writer.write(frame.timestamp, res.pose_c2w)
                frame_log.write(i, frame.timestamp, res)
                est[i], ts[i] = res.pose_c2w, frame.timestamp
                if frame.pose_c2w is not None:
                    gt[i] = frame.pose_c2w
                if i in sample:
                    write_overlays(out / "images", i, frame.rgb, res.p.cpu().numpy(),
                                   res.beta.cpu().numpy())
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(gaussians=len(system.map), kf=len(system.keyframes),
                                    lost=system.lost_frames, refresh=False)
                if on_frame is not None:
                    on_frame(i, res)
                if saver.due(res.is_keyframe, len(system.keyframes)) or \
                        (stop.signum is not None and saver.every > 0):
                    saver.write(system, checkpoint.loop_state(
                        i + 1, est, gt, ts, writer.path.read_text(),
                        wall_before + time.perf_counter() - t_start, inputs))
                if stop.signum is not None:  # SIGINT / SIGTERM: stop after this frame
                    break
            if stop.signum is None:
                if bar is not None:
                    bar.set_description(f"mope run ({cfg.preset}): final refinement")
                finish_ms = system.finish()["ms"]
                completed = True
                state = "completed"
            else:
                state = "interrupted"
    except KeyboardInterrupt:
        state = "interrupted"
        raise
    except Exception as e:
        record.info["error"] = f"{type(e).__name__}: {e}"
        raise
    finally:
        system.close()
        writer.close()
        frame_log.close()
        if bar is not None:
            bar.close()
        wall = wall_before + time.perf_counter() - t_start
        # evaluation reads this record of the ended run, not the live system
        result = RunResult.from_system(system, est, ts, gt, finish_ms=finish_ms, wall_s=wall)
        timing = timing_summary(result)
        timing["completed"] = completed
        write_json(out / "timing.json", timing)
        try:
            _write_ply(result.final_map.gaussians, out / "map.ply")
            metrics = compute_metrics(result, seq, out, cfg, sample, progress=progress)
        except Exception as e:  # keep what we have; the original error (if any) propagates
            metrics = {"error": f"{type(e).__name__}: {e}", "num_gaussians": result.num_gaussians}
            if completed:
                write_json(out / "metrics.json", {**metrics, "completed": False})
                record.update(state="failed", error=metrics["error"], finished_utc=_now())
                raise
        metrics["completed"] = completed
        k = seq.intrinsics
        metrics["intrinsics"] = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
                                 "width": k.width, "height": k.height}
        metrics["person_prior"] = result.person_prior
        if result.person_prior_frames is not None:
            metrics["person_prior_frames"] = dict(result.person_prior_frames)
        if prior_off is not None:
            metrics["person_prior_off"] = prior_off
        write_json(out / "metrics.json", metrics)
        record.update(state=state, frames=len(est), frames_in_sequence=n,
                      lost_frames=result.lost_frames, finished_utc=_now())
        if completed:
            checkpoint.remove(out)
    if stop.signum is not None:
        raise RunInterrupted(stop.signum, len(est))
    return {"metrics": metrics, "timing": timing, "out": out}


def _frame_log_start(out: Path, start: int, resumed: bool) -> str | None:
    """The text a resumed run's frames.csv continues from: its rows before ``start`` (the
    frames after the checkpoint run again); None (a new file) for a new run or a missing log."""
    from mope.slam.outputs import frame_log_before

    path = out / "frames.csv"
    if not resumed or not path.is_file():
        return None
    return frame_log_before(path.read_text(), start)


def finished_run(data: Path, out: Path, cfg: SlamConfig) -> dict | None:
    """The result of a completed run of ``cfg`` on ``data`` left in ``out``, as ``run_slam``
    returns it (``{"metrics", "timing", "out"}``), or None: no run there, not completed, other
    data, or a configuration whose resolved fields differ. Benchmarks use it to keep the runs an
    interrupted sweep already finished (``--keep-finished``) instead of running them again."""
    import json

    from mope.slam.outputs import json_safe

    out = Path(out)
    try:
        info = json.loads((out / "run.json").read_text())
        config = json.loads((out / "config.json").read_text())
        metrics = json.loads((out / "metrics.json").read_text())
        timing = json.loads((out / "timing.json").read_text())
    except (OSError, ValueError):
        return None
    now = json.loads(json.dumps(json_safe(config_record(cfg))))
    # the preset and every resolved field, not the overrides: those are relative to the defaults
    # of the day, so an override that a later default equals would refuse the same config
    same = (isinstance(config, dict) and isinstance(info, dict) and isinstance(metrics, dict)
            and info.get("state") == "completed" and metrics.get("completed") is True
            and info.get("data") == str(Path(data).resolve())
            and {k: config.get(k) for k in ("preset", "resolved")}
            == {k: now[k] for k in ("preset", "resolved")})
    return {"metrics": metrics, "timing": timing, "out": out} if same else None


def _now() -> str:
    from mope.slam.runfolder import _now as now

    return now()


def _write_ply(gmap, path: Path) -> None:
    """The map's PLY under a temporary name, renamed when complete (atomic)."""
    tmp = path.with_name(path.name + ".tmp")
    gmap.to_ply(tmp)
    os.replace(tmp, path)
