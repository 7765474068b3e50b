"""The depth network of upcoming frames runs on the prefetch worker (``semantic.prefetch_frames``)
while a keyframe is mapped: the run is bit-identical to running it in line, with the person prior
off or on; the ``depth`` stage still holds the network's time when it ran ahead; a network error
is raised at the frame it belongs to and stops the worker."""

from __future__ import annotations

import json
import threading
import time

import pytest

pytest.importorskip("onnxruntime", reason="onnxruntime is part of the test environment "
                    "(requirements/setup-rest.txt)")

from _depth_models import Positive, export  # noqa: E402
from mope.data import DataError  # noqa: E402
from mope.slam.api import open_for_slam, run_slam  # noqa: E402
from mope.slam.config import SlamConfig, apply_overrides  # noqa: E402

FAST = {"mapping.first_iterations": 30, "mapping.iterations": 4,
        "mapping.final_max_iterations": 4, "mono.input_size": 28, "mono.threads": 1}


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from mope.synth import SynthConfig, generate

    return generate(SynthConfig(out=tmp_path_factory.mktemp("dpf"), scenario="stop_and_go",
                                frames=12, width=64, height=48, seed=3, progress=False))


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return export(Positive(), tmp_path_factory.mktemp("m") / "m.onnx", (1, 3, 28, 28),
                  dynamic=True)


@pytest.fixture
def patient_mapping(monkeypatch):
    """Keyframe mapping that returns only once the worker has computed every queued job (the
    gate is open meanwhile), so which frames ran ahead does not depend on the machine's load."""
    from mope.slam.mapper import Mapper
    from mope.slam.system import System

    systems: list = []
    init, mk = System.__init__, Mapper.map_keyframe

    def remember(self, *a, **k):
        init(self, *a, **k)
        self.mapper._system = self
        systems.append(self)

    def patient(self, *a, **k):
        out = mk(self, *a, **k)
        pf = self._system.prefetch
        deadline = time.time() + 60
        while pf is not None and not all(j.done() for j, _ in pf._jobs.values()) \
                and time.time() < deadline:
            time.sleep(0.005)
        return out

    monkeypatch.setattr(System, "__init__", remember)
    monkeypatch.setattr(Mapper, "map_keyframe", patient)
    return systems


def _cfg(model, seq, prior: str, ahead: int) -> SlamConfig:
    sem = {"semantic.kind": "none"} if prior == "none" else \
        {"semantic.kind": "folder", "semantic.folder": str(seq / "mask")}
    return apply_overrides(SlamConfig(depth_model=str(model)),
                           {**FAST, **sem, "semantic.prefetch_frames": ahead})


@pytest.mark.parametrize("prior", ["none", "folder"])
def test_depth_ahead_gives_the_same_run_as_in_line(seq, model, tmp_path, prior,
                                                   patient_mapping):
    runs = {}
    for ahead in (8, 0):
        out = tmp_path / f"ahead{ahead}"
        res = run_slam(seq, out, _cfg(model, seq, prior, ahead), progress=False)
        assert res["metrics"]["completed"]
        runs[ahead] = (out, res["metrics"]["depth_alignment"], res["timing"])
    (a_out, a_al, a_t), (b_out, b_al, b_t) = runs[8], runs[0]
    # frame 0 is a keyframe: during its mapping the worker computes the next frames' depth
    assert a_al["network_ran"]["ahead"] >= 8
    assert sum(a_al["network_ran"].values()) == a_al["frames"] == 12
    assert b_al["network_ran"] == {"ahead": 0, "waited": 0, "in_line": 12}
    assert (a_out / "traj_est.txt").read_bytes() == (b_out / "traj_est.txt").read_bytes()
    assert (a_out / "map.ply").read_bytes() == (b_out / "map.ply").read_bytes()
    assert a_al["s"] == b_al["s"] and a_al["t"] == b_al["t"]
    for t, al in ((a_t, a_al), (b_t, b_al)):
        # the stage holds the inference of every frame (and the alignment besides)
        assert t["ms_per_frame"]["depth"] >= al["network_ms_mean"] > 0


def test_depth_stage_counts_the_inference_that_ran_ahead_on_the_worker(seq, model,
                                                                       patient_mapping):
    """A network that takes 60 ms a frame (a sleep around the real one): frames whose output the
    worker computed during an earlier keyframe's mapping still show >= 60 ms of ``depth`` (the
    alignment alone takes a few ms here)."""
    from mope.slam.system import System

    cfg = _cfg(model, seq, "none", 8)
    sq = open_for_slam(seq, cfg)
    system = System(cfg, sq.intrinsics)
    net = system.depth_source.network
    real, thread = net.predict, {}
    frames = [sq[i] for i in range(6)]

    def slow(rgb):
        thread[[f.index for f in frames if f.rgb is rgb][0]] = threading.current_thread().name
        time.sleep(0.06)
        return real(rgb)

    net.predict = slow
    results = [system.process(f, upcoming=frames[i + 1:]) for i, f in enumerate(frames)]
    system.close()
    hist = system.depth_source.history
    assert [e["ran"] for e in hist] == ["in_line"] + ["ahead"] * 5
    assert [thread[f.index] for f in frames] == [threading.current_thread().name] + \
        ["mope-prefetch"] * 5
    for r, e in zip(results, hist):
        assert e["network_ms"] >= 59.0
        assert r.timings["depth"] >= e["network_ms"]


def test_a_network_error_is_raised_at_its_frame_and_stops_the_worker(seq, model, tmp_path,
                                                                     patient_mapping):
    from mope.slam.system import System

    cfg = _cfg(model, seq, "none", 8)
    sq = open_for_slam(seq, cfg)
    system = System(cfg, sq.intrinsics)
    net = system.depth_source.network
    real, failed_on = net.predict, []
    bad = sq[4].index

    def predict(rgb):
        i = [f.index for f in frames if f.rgb is rgb][0]
        if i == bad:
            failed_on.append(threading.current_thread().name)
            raise DataError(f"model.onnx: output holds 3 NaN/inf values (frame {i})")
        return real(rgb)

    frames = [sq[i] for i in range(8)]
    net.predict = predict
    for i in range(4):
        system.process(frames[i], upcoming=frames[i + 1:])
    assert failed_on == ["mope-prefetch"]  # computed ahead, during frame 0's mapping ...
    worker = system.prefetch._worker
    with pytest.raises(DataError, match=rf"NaN/inf values \(frame {bad}\)"):
        system.process(frames[4], upcoming=frames[5:])  # ... and raised at its own frame
    assert system.frames == 4 and system.prefetch is None and not worker.is_alive()
    system.close()

    # through run_slam: the frames before it are kept, the error names the file
    cfg2 = _cfg(model, seq, "none", 8)
    from mope.depth import network as netmod

    orig = netmod.DepthNetwork.predict
    calls = [0]

    def counting(self, rgb):
        calls[0] += 1
        if calls[0] == 5:  # the fifth call: frame 4 (calls run in frame order)
            raise DataError(f"{self.path}: output holds 3 NaN/inf values")
        return orig(self, rgb)

    netmod.DepthNetwork.predict = counting
    try:
        with pytest.raises(DataError, match=rf"{model}: output holds"):
            run_slam(seq, tmp_path / "run", cfg2, progress=False)
    finally:
        netmod.DepthNetwork.predict = orig
    lines = [ln for ln in (tmp_path / "run" / "traj_est.txt").read_text().splitlines()
             if not ln.startswith("#")]
    assert len(lines) == 4
    assert json.loads((tmp_path / "run" / "timing.json").read_text())["frames"] == 4
    assert not any(t.name == "mope-prefetch" for t in threading.enumerate())


def test_reads_ahead_follows_the_prior_and_the_network(seq, model):
    from mope.slam.system import System

    sq = open_for_slam(seq, SlamConfig())
    cases = {("none", True): 8, ("folder", True): 8, ("folder", False): 8, ("none", False): 0}
    for (prior, net), want in cases.items():
        cfg = _cfg(model, seq, prior, 8)
        if not net:
            cfg = apply_overrides(cfg, {"depth_model": None})
        system = System(cfg, sq.intrinsics)
        assert system.reads_ahead == want, (prior, net)
        system.close()
    off = System(_cfg(model, seq, "none", 0), sq.intrinsics)
    assert off.reads_ahead == 0
    off.close()
