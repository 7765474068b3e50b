"""Execute the runs of a suite: resumable, in parallel local processes or on a Ray cluster.

Resumability: a run's folder gets ``done.json`` last, holding the run's key (RunSpec.key); a run
whose done.json matches is skipped. A run that raises writes ``failed.json`` (with the
traceback) instead and is retried by the next invocation.

The *run function* (``RunFn = Callable[[RunSpec], dict]``) does the work of one run and writes
the run folder (``traj_est.txt``, ``metrics.json``, ``timing.json``, ``images/`` ...); the
default :func:`run_one` dispatches to mope.slam or the OpenCV peer. It is injectable so other
methods can be benchmarked the same way; it must be a picklable module-level callable for the
process and Ray backends.

Backends:

* ``inline``  -- in this process, one after the other (tests, debugging);
* ``process`` -- ``concurrent.futures.ProcessPoolExecutor`` with ``jobs`` workers: one fresh
  (spawned) process per SLAM run so that its peak-memory figure is its own, reused workers for
  the (short) OpenCV runs, which reset the kernel's peak counter themselves;
* ``ray``     -- the same runs as Ray tasks (``pip install 'mope[ray]'``). A task runs into a
  temporary folder on its node and returns the folder packed as a tar archive, which the driver
  unpacks into RUN_DIR: only the driver needs RUN_DIR. Synthetic data is generated on the node
  when it is missing there; real data must exist at the same path on every node.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
import sys
import tarfile
import tempfile
import time
import traceback
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterable, Iterator

from mope.bench.suite import RunSpec, ensure_data

RunFn = Callable[[RunSpec], dict]


# --------------------------------------------------------------------------- the default run


def open_run_sequence(spec: RunSpec):
    """The run's input sequence, opened as the SLAM system opens it (same frames, same depth)."""
    from mope.data import open_sequence

    seq = spec.sequence
    data = Path(spec.data_dir)
    kwargs: dict = {"max_frames": seq.max_frames}
    if (data / "rgb.txt").is_file():
        kwargs["depth_source"] = spec.depth_source
    elif spec.depth_source == "prior":
        kwargs["depth_prior"] = data / "depth_prior"
    if seq.resize is not None and seq.resize != 1.0:
        native = open_sequence(data, **kwargs).intrinsics  # open_sequence resizes to (W, H)
        kwargs["resize"] = (int(round(native.width * seq.resize)),
                            int(round(native.height * seq.resize)))
    return open_sequence(data, **kwargs)


def run_one(spec: RunSpec) -> dict:
    """The default run function: MoPe / memoryless / ablation / sweep runs through
    ``mope.slam.run_slam``, the OpenCV peers through :mod:`mope.bench.odometry_cv`."""
    ensure_data(spec)
    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    m = spec.method
    threads = os.environ.get("OMP_NUM_THREADS")
    if m.kind == "slam" and threads:
        import torch
        torch.set_num_threads(int(threads))
    if m.kind == "opencv":
        from mope.bench.odometry_cv import CvOdometryConfig, run_cv_odometry

        cfg = CvOdometryConfig(variant=m.odometry, gt_masks=m.gt_masks)
        return run_cv_odometry(open_run_sequence(spec), out, cfg)
    if m.kind == "slam":
        from mope.bench.suite import slam_api, slam_config_for

        run_slam = slam_api()[2]

        # the runner owns the folder: a retry replaces what an earlier attempt wrote
        return run_slam(Path(spec.data_dir), out, slam_config_for(spec), progress=False,
                        overwrite=True)
    raise ValueError(f"{spec.label}: unknown method kind {m.kind!r}")


# --------------------------------------------------------------------------- one run, safely


def done_path(spec: RunSpec) -> Path:
    return Path(spec.out_dir) / "done.json"


def is_done(spec: RunSpec) -> bool:
    """True when the run folder has a done.json for exactly this run."""
    p = done_path(spec)
    if not p.is_file():
        return False
    try:
        d = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return d.get("status") == "ok" and d.get("key") == spec.key()


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    os.replace(tmp, path)  # atomic: a reader never sees half a done.json


def _record(spec: RunSpec, status: str, wall_s: float, **extra) -> dict:
    return {"status": status, "label": spec.label, "key": spec.key(), "wall_s": wall_s,
            "finished_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "host": socket.gethostname(), **extra}


def _call(spec: RunSpec, run_fn: RunFn) -> dict:
    """Run ``run_fn`` on spec and return the record (status ok/failed); writes nothing."""
    t0 = time.perf_counter()
    try:
        run_fn(spec)
    except Exception as e:  # a failed run must not stop the suite: record it and go on
        return _record(spec, "failed", time.perf_counter() - t0, error=f"{type(e).__name__}: {e}",
                       traceback=traceback.format_exc())
    return _record(spec, "ok", time.perf_counter() - t0)


def _finish(spec: RunSpec, rec: dict) -> dict:
    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if rec["status"] == "ok":
        (out / "failed.json").unlink(missing_ok=True)
        _write_json(out / "done.json", rec)  # last: marks the run finished
    else:
        _write_json(out / "failed.json", rec)
    return rec


def execute_one(spec: RunSpec, run_fn: RunFn = run_one) -> dict:
    """Run one spec into its folder and mark it done (or failed). The local worker body."""
    done_path(spec).unlink(missing_ok=True)
    return _finish(spec, _call(spec, run_fn))


def execute_packed(spec: RunSpec, run_fn: RunFn = run_one) -> tuple[dict, bytes]:
    """Run one spec into a temporary folder and return (record, tar.gz of the folder).
    The Ray task body: nothing is written to the driver's RUN_DIR from the node."""
    with tempfile.TemporaryDirectory(prefix="mope-bench-") as tmp:
        local = replace(spec, out_dir=str(Path(tmp) / "run"))
        if local.sequence.synthetic and not Path(local.data_dir).is_dir():
            # the node has no copy of the cached synthetic data: generate it (deterministic)
            cache = Path(os.environ.get("MOPE_BENCH_NODE_CACHE",
                                        Path.home() / ".cache" / "mope" / "bench-data"))
            local = replace(local, data_dir=str(cache / Path(spec.data_dir).name))
        Path(local.out_dir).mkdir(parents=True)
        rec = _call(local, run_fn)
        rec["key"] = spec.key()
        rec["label"] = spec.label
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz") as tar:
            tar.add(local.out_dir, arcname=".")
        return rec, buf.getvalue()


def unpack_into(spec: RunSpec, rec: dict, packed: bytes) -> dict:
    """Driver side of :func:`execute_packed`: unpack the run folder into spec.out_dir, mark it."""
    out = Path(spec.out_dir)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(packed), mode="r:gz") as tar:
        tar.extractall(out, filter="data")
    return _finish(spec, rec)


# --------------------------------------------------------------------------- backends


def _init_worker(threads: int) -> None:
    """Process-pool initialiser: share the cores between the workers. Environment only (torch
    reads it when a run imports it): importing torch here would cost every worker seconds.
    Ctrl-C reaches every process of the terminal's group: an idle worker ignores it (the driver
    cancels the queue), a SLAM run in a worker stops after its frame (``run_slam``'s handler)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    try:
        import cv2
        cv2.setNumThreads(threads)
    except ImportError:
        pass


def worker_threads(jobs: int) -> int:
    """Threads per worker: the machine's cores shared by the jobs (at least 1)."""
    return max(1, (os.cpu_count() or 1) // max(1, jobs))


def _inline(specs: list[RunSpec], run_fn: RunFn) -> Iterator[dict]:
    for s in specs:
        yield execute_one(s, run_fn)


def _process(specs: list[RunSpec], run_fn: RunFn, jobs: int) -> Iterator[dict]:
    """SLAM runs first, each in a fresh process (their timing.json peak RSS is the process's
    ru_maxrss, so a process must not be reused); then the OpenCV runs in reused workers (they
    reset the kernel's peak-RSS counter per run, and a fresh process would cost more than the run)."""
    slam = [s for s in specs if s.method.kind != "opencv"]
    light = [s for s in specs if s.method.kind == "opencv"]
    yield from _pool(slam, run_fn, jobs, fresh=True)
    yield from _pool(light, run_fn, jobs, fresh=False)


def _pool(specs: list[RunSpec], run_fn: RunFn, jobs: int, fresh: bool) -> Iterator[dict]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    if not specs:
        return
    # spawn (not fork): torch and OpenMP are not fork-safe.
    with ProcessPoolExecutor(max_workers=min(jobs, len(specs)), mp_context=mp.get_context("spawn"),
                             initializer=_init_worker, initargs=(worker_threads(jobs),),
                             max_tasks_per_child=1 if fresh else None) as ex:
        # at most one run per worker is handed to the pool at a time, so that on Ctrl-C no
        # queued run has been passed on yet (a run the pool holds cannot be cancelled)
        queue = list(specs)
        running: dict = {}
        try:
            while queue or running:
                while queue and len(running) < jobs:
                    s = queue.pop(0)
                    running[ex.submit(execute_one, s, run_fn)] = s
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    s = running.pop(f)
                    try:
                        yield f.result()
                    except Exception as e:  # the worker process itself died (killed for memory)
                        yield _finish(s, _record(s, "failed", 0.0,
                                                 error=f"worker died: {type(e).__name__}: {e}"))
        except KeyboardInterrupt:
            # Ctrl-C: no queued run starts; the running ones stop after their current frame
            # (they got the SIGINT too), and the pool waits for them; all are retried next time
            queue.clear()
            raise


def _ray(specs: list[RunSpec], run_fn: RunFn, address: str) -> Iterator[dict]:
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs Ray: pip install 'mope[ray]' (or pip install ray)") from None
    if not ray.is_initialized():
        if address == "local":
            ray.init(include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    # max_calls=1: a fresh worker process per SLAM run, as in the process backend
    fresh = ray.remote(num_cpus=1, max_calls=1)(execute_packed)
    reused = ray.remote(num_cpus=1)(execute_packed)
    pending = {(reused if s.method.kind == "opencv" else fresh).remote(s, run_fn): s for s in specs}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            s = pending.pop(ref)
            try:
                rec, packed = ray.get(ref)
            except Exception as e:  # task or node failure
                yield _finish(s, _record(s, "failed", 0.0, error=f"ray task failed: {type(e).__name__}: {e}"))
                continue
            yield unpack_into(s, rec, packed)


def run_suite(specs: Iterable[RunSpec], run_fn: RunFn = run_one, *, jobs: int = 1,
              backend: str = "process", ray_address: str | None = None,
              progress: bool = True) -> dict:
    """Run every spec that is not done yet.

    Args:
        specs: the runs (Suite.runs).
        run_fn: the run function (see the module docstring).
        jobs: parallel local processes (process backend).
        backend: "inline", "process" or "ray" (needs ``ray_address``: "auto", "ray://HOST:PORT",
            or "local" to start a local Ray instance).
    Returns:
        ``{"skipped": [labels], "ok": [labels], "failed": [{label, error}]}``.
    """
    specs = list(specs)
    todo = [s for s in specs if not is_done(s)]
    summary: dict = {"skipped": [s.label for s in specs if s not in todo], "ok": [], "failed": []}
    if not todo:
        return summary
    if backend == "inline":
        results = _inline(todo, run_fn)
    elif backend == "process":
        if jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {jobs}")
        results = _process(todo, run_fn, jobs)
    elif backend == "ray":
        if not ray_address:
            raise ValueError("backend 'ray' needs an address (--ray ADDRESS, or 'local')")
        results = _ray(todo, run_fn, ray_address)
    else:
        raise ValueError(f"unknown backend {backend!r}; valid: inline, process, ray")
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(todo), desc="bench", unit="run", file=sys.stderr)
    for rec in results:
        if rec["status"] == "ok":
            summary["ok"].append(rec["label"])
        else:
            summary["failed"].append({"label": rec["label"], "error": rec.get("error")})
        if bar is not None:
            bar.set_postfix_str(f"{rec['label']} {rec['status']}", refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    return summary
