"""mope.slam.prefetch.Prefetch: per-frame work of upcoming frames (the person prior, the depth
network) on a worker thread, computed only while the gate is open, once per job, in order, one
call at a time; errors reach the take of their own job."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from mope.data import Frame
from mope.slam.prefetch import Prefetch


def _frame(i: int) -> Frame:
    return Frame(index=i, timestamp=float(i), rgb=np.zeros((4, 6, 3), np.float32), depth=None)


class Recorder:
    """A prior that logs (frame index, thread name, the frame the test is taking) and checks
    that no two calls overlap."""

    def __init__(self, delay: float = 0.0, fail_on: int | None = None) -> None:
        self.calls: list[tuple[int, str, int | None]] = []
        self.taking: int | None = None
        self.delay, self.fail_on = delay, fail_on
        self._busy = threading.Lock()

    def person_probability(self, rgb, frame_index=None, name=None):
        assert self._busy.acquire(blocking=False), "two calls of the prior at once"
        try:
            self.calls.append((frame_index, threading.current_thread().name, self.taking))
            time.sleep(self.delay)
            if frame_index == self.fail_on:
                raise OSError(f"mask of frame {frame_index} unreadable")
            return np.full(np.shape(rgb)[:2], frame_index, np.float32)
        finally:
            self._busy.release()


def PriorPrefetch(prior, nice: int = 0) -> Prefetch:
    """A prefetch of the person prior alone, with the System's call of it."""
    return Prefetch({"prior": lambda f: prior.person_probability(f.rgb, frame_index=f.index)},
                    nice)


def test_nothing_runs_while_the_gate_is_closed_and_all_runs_while_open():
    rec = Recorder()
    pf = PriorPrefetch(rec)
    for i in range(1, 5):
        pf.submit("prior", i, _frame(i))
    time.sleep(0.2)
    assert rec.calls == []  # closed gate: the worker is parked
    with pf.open():
        deadline = time.time() + 10
        while len(rec.calls) < 4 and time.time() < deadline:
            time.sleep(0.01)
    pf.settle()
    assert [c[0] for c in rec.calls] == [1, 2, 3, 4]
    assert all(c[1] == "mope-prefetch" for c in rec.calls)
    for i in range(1, 5):
        assert pf.take("prior", i, _frame(i)).value.max() == i
    assert (pf.ahead, pf.in_line, pf.waited) == (4, 0, 0)
    assert all(taking is None for _, _, taking in rec.calls)
    pf.shutdown()
    assert not pf._worker.is_alive()


def test_with_the_gate_closed_each_frame_is_computed_only_while_it_is_taken():
    """Gate never opened: a job the worker has picked up is let through alone when its frame is
    taken, one it has not is computed in line; either way no prior runs ahead of its frame (the
    worker must not slip into the next job while the main thread waits), and the order holds."""
    rec = Recorder(delay=0.01)
    pf = PriorPrefetch(rec)
    for i in range(5):
        pf.submit("prior", i, _frame(i))
    deadline = time.time() + 10  # the worker picks job 0 and parks at the gate
    while not pf._jobs["prior", 0][0].running() and time.time() < deadline:
        time.sleep(0.01)
    got = []
    for i in range(5):
        rec.taking = i
        got.append(float(pf.take("prior", i, _frame(i)).value.max()))
        rec.taking = None
        time.sleep(0.05)  # room for the worker to run ahead, which it must not
    pf.settle()
    assert got == [0, 1, 2, 3, 4]
    assert [c[0] for c in rec.calls] == [0, 1, 2, 3, 4]
    assert all(index == taking for index, _, taking in rec.calls)
    assert pf.ahead == 0 and pf.in_line + pf.waited == 5 and pf.waited >= 1
    assert sum(c[1] == threading.current_thread().name for c in rec.calls) == pf.in_line
    assert pf.take("prior", 7, _frame(7)).value.max() == 7  # never submitted: in line
    pf.submit("prior", 8, _frame(8))
    with pytest.raises(ValueError,
                       match=r"prefetch \(prior\): frame 8 was queued as index 8 but "
                             r"processed as 9"):
        pf.take("prior", 8, _frame(9))
    pf.shutdown()


def test_an_error_of_the_prior_reaches_the_frame_that_takes_it():
    rec = Recorder(fail_on=2)
    pf = PriorPrefetch(rec)
    for i in range(1, 4):
        pf.submit("prior", i, _frame(i))
    with pf.open():
        deadline = time.time() + 10
        while not all(job.done() for job, _ in pf._jobs.values()) and time.time() < deadline:
            time.sleep(0.01)
    assert pf.take("prior", 1, _frame(1)).value.max() == 1
    with pytest.raises(OSError, match="frame 2"):
        pf.take("prior", 2, _frame(2))
    assert pf.take("prior", 3, _frame(3)).value.max() == 3
    assert pf.ahead == 3  # the error too was computed ahead, and raised when taken
    pf.shutdown()


def test_two_tasks_run_in_the_submitted_order_and_each_error_reaches_its_own_take():
    """The System's order per frame: depth, then the prior (due on even counts). Interleaved
    jobs run one at a time in that order on the worker; a failing depth job of frame 3 is raised
    only by its own take, the jobs around it still give their results; the counts and the
    per-job wall time (the work sleeps 20 ms) are reported per task."""
    log: list[tuple[str, int, str]] = []
    busy = threading.Lock()

    def work(task):
        def fn(frame):
            assert busy.acquire(blocking=False), "two jobs at once"
            try:
                log.append((task, frame.index, threading.current_thread().name))
                time.sleep(0.02)
                if task == "depth" and frame.index == 3:
                    raise ValueError(f"frame {frame.index}: bad depth output")
                return (task, frame.index)
            finally:
                busy.release()
        return fn

    pf = Prefetch({"depth": work("depth"), "prior": work("prior")})
    order = []
    for i in range(1, 5):
        order.append(("depth", i))
        if i % 2 == 0:
            order.append(("prior", i))
        for task, count in order[-2:]:
            pf.submit(task, count, _frame(count))  # re-submitting a queued job is a no-op
    with pf.open():
        deadline = time.time() + 10
        while len(log) < len(order) and time.time() < deadline:
            time.sleep(0.01)
    pf.settle()
    assert [(t, i) for t, i, _ in log] == order
    assert all(name == "mope-prefetch" for _, _, name in log)
    for task, i in order:
        if (task, i) == ("depth", 3):
            with pytest.raises(ValueError, match="frame 3: bad depth output"):
                pf.take(task, i, _frame(i))
            continue
        r = pf.take(task, i, _frame(i))
        assert r.value == (task, i) and r.how == "ahead" and r.ms >= 19.0
    assert pf.counts == {"depth": {"ahead": 4, "waited": 0, "in_line": 0},
                         "prior": {"ahead": 2, "waited": 0, "in_line": 0}}
    assert (pf.ahead, pf.waited, pf.in_line) == (6, 0, 0)
    r = pf.take("depth", 5, _frame(5))  # never submitted: in line, in this thread
    assert r.how == "in_line" and log[-1] == ("depth", 5, threading.current_thread().name)
    with pytest.raises(ValueError, match="unknown task 'mask'"):
        pf.submit("mask", 6, _frame(6))
    pf.shutdown()
    pf.shutdown()  # idempotent
    assert not pf._worker.is_alive()
    with pytest.raises(ValueError, match="no task"):
        Prefetch({})


def test_shutdown_drops_jobs_parked_at_the_closed_gate():
    calls = []
    pf = Prefetch({"depth": lambda f: calls.append(f.index)})
    for i in range(3):
        pf.submit("depth", i, _frame(i))
    deadline = time.time() + 10  # the worker picks job 0 and parks at the gate
    while not pf._jobs["depth", 0][0].running() and time.time() < deadline:
        time.sleep(0.01)
    pf.shutdown()
    assert calls == [] and not pf._worker.is_alive() and pf._jobs == {}


def test_an_unclosed_prefetch_does_not_hang_the_interpreter_at_exit():
    """Regression guard: a worker parked at the closed gate must not block the exit (the thread
    pool of concurrent.futures joins its workers at exit; ours is a daemon)."""
    code = ("import numpy as np\n"
            "from mope.data import Frame\n"
            "from mope.slam.prefetch import Prefetch\n"
            "class P:\n"
            "    def person_probability(self, rgb, frame_index=None, name=None):\n"
            "        return np.zeros(rgb.shape[:2], np.float32)\n"
            "pf = Prefetch({'prior': lambda f: P().person_probability(f.rgb)})\n"
            "for i in range(3):\n"
            "    pf.submit('prior', i, Frame(index=i, timestamp=0.0, rgb=np.zeros((2, 2, 3)),\n"
            "                                depth=None))\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_the_worker_and_the_threads_a_prior_starts_run_at_lower_priority():
    import os

    from mope.slam.prefetch import lower_priority, thread_ids

    base = os.getpriority(os.PRIO_PROCESS, 0)
    probe_ok = []

    def probe():  # a sandbox may refuse even raising a thread's niceness
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), min(base + 1, 19))
            probe_ok.append(True)
        except OSError:
            pass

    th = threading.Thread(target=probe)
    th.start()
    th.join()
    if not probe_ok:
        pytest.skip("this machine refuses setpriority on a thread")
    seen = {}

    class NicePrior(Recorder):
        def person_probability(self, rgb, frame_index=None, name=None):
            seen[frame_index] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
            return super().person_probability(rgb, frame_index, name)

    pf = PriorPrefetch(NicePrior(), nice=7)
    pf.submit("prior", 1, _frame(1))
    with pf.open():
        deadline = time.time() + 10
        while 1 not in seen and time.time() < deadline:
            time.sleep(0.01)
    pf.settle()
    assert seen[1] == min(base + 7, 19)       # computed on the worker
    assert pf.take("prior", 2, _frame(2)).how == "in_line"  # in line: the caller's priority
    assert seen[2] == base
    pf.shutdown()

    # threads started by a segmenter (MediaPipe's graph executors) are lowered by their ids
    stop = threading.Event()
    ids: list[int] = []
    before = thread_ids()
    t = threading.Thread(target=lambda: (ids.append(threading.get_native_id()), stop.wait()))
    t.start()
    while not ids:
        time.sleep(0.001)
    assert lower_priority(thread_ids() - before, 3) >= 1
    assert os.getpriority(os.PRIO_PROCESS, ids[0]) == min(base + 3, 19)
    assert os.getpriority(os.PRIO_PROCESS, 0) == base  # the caller keeps its priority
    assert lower_priority({ids[0]}, 0) == 0
    stop.set()
    t.join()
