"""Compute per-frame work of upcoming frames (the person prior, the monocular depth network) on
one worker thread while a keyframe is mapped.

Why: on a CPU the mapping's optimisation loop is Python-bound small-tensor work that leaves a
core idle, and MediaPipe's TFLite runtime (or onnxruntime) can use it (measured at 320x240 on 2
cores: 10 frames of the prior beside 10 mapping iterations, 103 of its 104 ms hidden). Beside
tracking and the uncertainty features it only competes for the same cores (no gain, measured),
so the worker computes only while the system opens the gate around keyframe mapping, or while
the main thread waits for a result it needs now. The worker (and the threads the segmenter and
the depth network start, lowered where the System makes them) run at a lower priority
(``SemanticConfig.prior_nice``), so beside mapping they take only the CPU it leaves idle.

Each kind of work is a named task (``"prior"``, ``"depth"``): a function of the frame. Jobs are
keyed by (task, frame count) and run in the order they are submitted; the system submits and
takes them in the same order (per frame: its depth, then its prior).

Guarantees (the prior keeps state across calls, e.g. its pose-check cadence):
* every job is computed once, and jobs are computed in the order they are submitted (or, if
  taken before the worker reached them, in line, in the order they are taken);
* at most one job runs at a time, and the worker computes only while the gate is open or while
  the main thread waits for that very job; closing the gate and ``settle`` wait for a job in
  flight, so all of it lies inside the system's timed spans;
* an error of a job is raised by the ``take`` of that job (its frame), not earlier.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
from concurrent.futures import Future
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Callable

from mope.data import Frame

HOW = ("ahead", "waited", "in_line")


def thread_ids() -> set[int]:
    """Native ids of this process's threads (Linux /proc; an empty set elsewhere)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def lower_priority(tids, nice: int) -> int:
    """Set the niceness of the threads ``tids`` to the calling thread's plus ``nice`` (at most
    19), so they run only on CPU the other threads leave idle. Returns how many were changed;
    a thread that ended meanwhile is skipped, and off Linux nothing is changed."""
    # Linux only: there setpriority(PRIO_PROCESS, tid) addresses one thread; elsewhere the id of
    # a thread is no process id, and the call could reach another process
    if nice <= 0 or not sys.platform.startswith("linux"):
        return 0
    target = min(os.getpriority(os.PRIO_PROCESS, 0) + nice, 19)
    done = 0
    for t in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, int(t), target)
            done += 1
        except (OSError, OverflowError):
            pass
    return done


@dataclass(frozen=True)
class Taken:
    """A job's result: ``value``; ``ms``, the wall time of the computation on the thread that ran
    it; ``how``: "ahead" (the worker had computed it before it was taken), "waited" (the worker
    computed it while the main thread waited) or "in_line" (computed in the calling thread)."""

    value: Any
    ms: float
    how: str


class Prefetch:
    """``tasks``: name -> function of a ``Frame`` (e.g. ``{"prior": ..., "depth": ...}``).
    Counts are the system's frame counters (0, 1, ...). ``nice``: niceness added to the worker
    thread (``SemanticConfig.prior_nice``)."""

    def __init__(self, tasks: dict[str, Callable[[Frame], Any]], nice: int = 0) -> None:
        if not tasks:
            raise ValueError("prefetch: no task to compute")
        self.tasks = dict(tasks)
        self.nice = nice
        self._jobs: dict[tuple[str, int], tuple[Future, int]] = {}  # (task, count) -> (job, index)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        # one condition guards the gate state, and its lock is held while a job computes
        self._cond = threading.Condition()
        self._open = False  # keyframe mapping runs: the worker may compute any queued job
        self._urgent: Future | None = None  # the main thread waits for this job
        self._stopping = False
        # per task: results computed ahead / waited for / computed in the main thread
        self.counts = {t: dict.fromkeys(HOW, 0) for t in self.tasks}
        # a daemon thread, not a ThreadPoolExecutor: the executor's exit hook joins its workers,
        # and one parked at the closed gate of a System nobody closed would hang the exit
        self._worker = threading.Thread(target=self._run, name="mope-prefetch", daemon=True)
        self._worker.start()

    @property
    def ahead(self) -> int:
        """Results (all tasks) the worker had computed before they were needed."""
        return sum(c["ahead"] for c in self.counts.values())

    @property
    def waited(self) -> int:
        """Results the main thread waited for (the worker had started them)."""
        return sum(c["waited"] for c in self.counts.values())

    @property
    def in_line(self) -> int:
        """Results computed in the main thread (the worker had not started them)."""
        return sum(c["in_line"] for c in self.counts.values())

    def _run(self) -> None:
        lower_priority({threading.get_native_id()}, self.nice)
        while True:
            item = self._queue.get()
            if item is None:
                return
            job, task, frame = item
            if not job.set_running_or_notify_cancel():  # cancelled: taken in line
                continue
            try:
                job.set_result(self._job(job, task, frame))
            except BaseException as e:  # handed to whoever takes the result
                job.set_exception(e)

    def _compute(self, task: str, frame: Frame) -> tuple[Any, float]:
        t = time.perf_counter()
        value = self.tasks[task](frame)
        return value, (time.perf_counter() - t) * 1000

    def _job(self, job: Future, task: str, frame: Frame) -> tuple[Any, float] | None:
        with self._cond:
            self._cond.wait_for(lambda: self._open or self._urgent is job or self._stopping)
            if self._stopping:
                return None
            return self._compute(task, frame)

    def submit(self, task: str, count: int, frame: Frame) -> None:
        """Queue ``task`` for ``frame`` (the ``count``-th frame) unless it is queued already.
        Submit in the order the jobs will be taken: the worker runs its queue in that order."""
        if task not in self.tasks:
            raise ValueError(f"prefetch: unknown task {task!r} (known: {sorted(self.tasks)})")
        if (task, count) not in self._jobs:
            job: Future = Future()
            self._jobs[task, count] = (job, frame.index)
            self._queue.put((job, task, frame))

    def take(self, task: str, count: int, frame: Frame) -> Taken:
        """``task``'s result for ``frame``: the worker's, or computed now. Call with the gate
        closed, in the order the jobs were submitted. A job's error is raised here."""
        job, index = self._jobs.pop((task, count), (None, None))
        if job is not None and index != frame.index:
            raise ValueError(f"prefetch ({task}): frame {count} was queued as index {index} "
                             f"but processed as {frame.index} (upcoming frames must be the "
                             f"frames that are processed next)")
        counts = self.counts[task]
        if job is None or job.cancel():  # not started: compute in line (the worker is parked)
            with self._cond:
                counts["in_line"] += 1
                return Taken(*self._compute(task, frame), "in_line")
        if job.done():
            counts["ahead"] += 1
            return Taken(*job.result(), "ahead")
        counts["waited"] += 1
        with self._cond:  # started and parked: let this job (only) through
            self._urgent = job
            self._cond.notify_all()
        try:
            return Taken(*job.result(), "waited")
        finally:
            with self._cond:
                self._urgent = None

    @contextmanager
    def open(self):
        """Let the worker compute while the body runs (keyframe mapping). Closing waits for a
        job in flight."""
        with self._cond:
            self._open = True
            self._cond.notify_all()
        try:
            yield
        finally:
            with self._cond:
                self._open = False

    def settle(self) -> None:
        """Wait for a job in flight."""
        with self._cond:
            pass

    def shutdown(self) -> None:
        """Drop the queued jobs and stop the worker (a job parked at the gate returns None).
        Idempotent."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        for job, _ in self._jobs.values():
            job.cancel()
        self._jobs.clear()
        if self._worker.is_alive():
            self._queue.put(None)
            self._worker.join()
