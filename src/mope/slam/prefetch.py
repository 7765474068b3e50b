"""Run the person prior of upcoming frames on a worker thread while a keyframe is mapped.

Why: on a CPU the mapping's optimisation loop is Python-bound small-tensor work that leaves a
core idle, and MediaPipe's TFLite runtime can use it (measured at 320x240 on 2 cores: 10 frames
of the prior beside 10 mapping iterations, 103 of its 104 ms hidden). Beside tracking and the
uncertainty features it only competes for the same cores (no gain, measured), so the worker
computes only while the system opens the gate around keyframe mapping, or while the main thread
waits for a result it needs now. The worker (and the segmenter's own threads, lowered where
the System makes the prior) run at a lower priority (``SemanticConfig.prior_nice``), so beside
mapping they take only the CPU it leaves idle.

Guarantees (the prior keeps state across calls, e.g. its pose-check cadence):
* every frame's prior is computed once, and frames are computed in the order they are taken;
* at most one call of the prior runs at a time, and the worker computes only while the gate is
  open or while the main thread waits for that very job; closing the gate and ``settle`` wait
  for a call in flight, so all of it lies inside the system's timed spans.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
from concurrent.futures import Future
from contextlib import contextmanager

import numpy as np

from mope.data import Frame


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


class PriorPrefetch:
    """``prior``: a ``SemanticPrior``. Counts are the system's frame counters (0, 1, ...).
    ``nice``: niceness added to the worker thread (``SemanticConfig.prior_nice``)."""

    def __init__(self, prior, nice: int = 0) -> None:
        self.prior = prior
        self.nice = nice
        self._jobs: dict[int, tuple[Future, int]] = {}  # count -> (job, frame index)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        # one condition guards the gate state, and its lock is held while the prior computes
        self._cond = threading.Condition()
        self._open = False  # keyframe mapping runs: the worker may compute any queued job
        self._urgent: Future | None = None  # the main thread waits for this job
        self._stopping = False
        self.ahead = 0   # results the worker had computed before they were needed
        self.in_line = 0  # results computed in the main thread (the worker had not started)
        self.waited = 0  # results the main thread waited for (the worker had started)
        # a daemon thread, not a ThreadPoolExecutor: the executor's exit hook joins its workers,
        # and one parked at the closed gate of a System nobody closed would hang the exit
        self._worker = threading.Thread(target=self._run, name="mope-person-prior", daemon=True)
        self._worker.start()

    def _run(self) -> None:
        lower_priority({threading.get_native_id()}, self.nice)
        while True:
            item = self._queue.get()
            if item is None:
                return
            job, frame = item
            if not job.set_running_or_notify_cancel():  # cancelled: taken in line
                continue
            try:
                job.set_result(self._job(job, frame))
            except BaseException as e:  # handed to whoever takes the result
                job.set_exception(e)

    def _compute(self, frame: Frame) -> np.ndarray:
        return self.prior.person_probability(frame.rgb, frame_index=frame.index)

    def _job(self, job: Future, frame: Frame) -> np.ndarray | None:
        with self._cond:
            self._cond.wait_for(lambda: self._open or self._urgent is job or self._stopping)
            if self._stopping:
                return None
            return self._compute(frame)

    def submit(self, count: int, frame: Frame) -> None:
        """Queue ``frame`` (the ``count``-th frame) unless it is queued already. Submit counts
        in increasing order: the worker runs its queue in that order."""
        if count not in self._jobs:
            job: Future = Future()
            self._jobs[count] = (job, frame.index)
            self._queue.put((job, frame))

    def take(self, count: int, frame: Frame) -> np.ndarray:
        """The prior of ``frame``: the worker's result, or computed now. Call with the gate
        closed, for counts in increasing order."""
        job, index = self._jobs.pop(count, (None, None))
        if job is not None and index != frame.index:
            raise ValueError(f"person prior prefetch: frame {count} was queued as index {index} "
                             f"but processed as {frame.index} (upcoming frames must be the "
                             f"frames that are processed next)")
        if job is None or job.cancel():  # not started: compute in line (the worker is parked)
            with self._cond:
                self.in_line += 1
                return self._compute(frame)
        if job.done():
            self.ahead += 1
            return job.result()
        self.waited += 1
        with self._cond:  # started and parked: let this job (only) through
            self._urgent = job
            self._cond.notify_all()
        try:
            return job.result()
        finally:
            with self._cond:
                self._urgent = None

    @contextmanager
    def open(self):
        """Let the worker compute while the body runs (keyframe mapping). Closing waits for a
        call in flight."""
        with self._cond:
            self._open = True
            self._cond.notify_all()
        try:
            yield
        finally:
            with self._cond:
                self._open = False

    def settle(self) -> None:
        """Wait for a call of the prior in flight."""
        with self._cond:
            pass

    def shutdown(self) -> None:
        """Drop the queued jobs and stop the worker (a job parked at the gate returns None)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        for job, _ in self._jobs.values():
            job.cancel()
        self._jobs.clear()
        self._queue.put(None)
        self._worker.join()
