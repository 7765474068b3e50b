"""One run per output folder: run.json, refusing folders mope did not write, --overwrite that
removes only a run's own files, atomic outputs, and SIGINT / SIGTERM / SIGKILL mid-run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mope.cli import main
from mope.slam.api import run_slam
from mope.slam.config import SlamConfig, apply_overrides
from mope.slam.runfolder import RUN_FILES, RunInterrupted

SRC = Path(__file__).resolve().parents[1] / "src"
FAST = {"semantic.kind": "none", "uncertainty.extractor": "handcrafted",
        "mapping.first_iterations": 10, "mapping.iterations": 3,
        "mapping.final_max_iterations": 5, "eval_every": 4}
FAST_FLAGS = ["--semantic.kind", "none", "--uncertainty.extractor", "handcrafted",
              "--mapping.first-iterations", "10", "--mapping.iterations", "3",
              "--mapping.final-max-iterations", "5", "--eval-every", "4", "--no-progress"]


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from mope.synth import SynthConfig, generate

    folder = tmp_path_factory.mktemp("seq") / "static"
    generate(SynthConfig(out=folder, scenario="static", frames=20, width=160, height=120,
                         seed=2, progress=False))
    return folder


def _cfg(**over) -> SlamConfig:
    return apply_overrides(SlamConfig(), {**FAST, **over})


def _run_cli(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return rc, cap.err


def test_run_json_records_the_run(seq, tmp_path):
    out = tmp_path / "r"
    run_slam(seq, out, _cfg(max_frames=4), progress=False, command=["mope", "run", "x"])
    info = json.loads((out / "run.json").read_text())
    import torch

    import mope
    assert info["state"] == "completed" and info["command"] == ["mope", "run", "x"]
    assert info["data"] == str(seq.resolve()) and info["torch_version"] == torch.__version__
    assert info["mope_version"] == mope.__version__ and info["device"] in ("cpu", "cuda")
    assert info["frames"] == 4 and info["lost_frames"] == 0
    assert not list(out.glob("*.tmp"))


def test_finished_run_is_reused_only_for_the_same_data_config_and_a_completed_state(seq, tmp_path):
    from mope.slam.api import finished_run

    out = tmp_path / "done"
    cfg = _cfg(max_frames=3)
    ran = run_slam(seq, out, cfg, progress=False)
    kept = finished_run(seq, out, cfg)
    assert kept is not None and kept["out"] == out
    assert kept["metrics"]["ate_rmse_m"] == ran["metrics"]["ate_rmse_m"]
    assert kept["timing"]["ms_per_frame"] == ran["timing"]["ms_per_frame"]
    assert finished_run(seq, out, _cfg(max_frames=3, **{"mapping.iterations": 4})) is None
    assert finished_run(seq, out, _cfg(max_frames=4)) is None
    assert finished_run(tmp_path, out, cfg) is None  # other data
    assert finished_run(seq, tmp_path / "nothing", cfg) is None
    info = json.loads((out / "run.json").read_text())
    (out / "run.json").write_text(json.dumps({**info, "state": "interrupted"}))
    assert finished_run(seq, out, cfg) is None
    # a run recorded with an override that a later default equals: the same config, reused
    record = json.loads((out / "config.json").read_text())
    (out / "run.json").write_text(json.dumps(info))
    (out / "config.json").write_text(json.dumps(
        {**record, "overrides": {**record["overrides"],
                                 "mapping.scale_factor": SlamConfig().mapping.scale_factor}}))
    assert finished_run(seq, out, cfg) is not None
    (out / "config.json").write_text(json.dumps(
        {**record, "resolved": {**record["resolved"], "mapping": {
            **record["resolved"]["mapping"],
            "scale_factor": SlamConfig().mapping.scale_factor + 0.1}}}))
    assert finished_run(seq, out, cfg) is None  # a resolved field differs
    (out / "config.json").write_text("[]")  # valid JSON, not a record
    assert finished_run(seq, out, cfg) is None


def test_a_foreign_folder_is_refused_and_overwrite_keeps_foreign_files(seq, tmp_path, capsys):
    out = tmp_path / "mine"
    (out / "images").mkdir(parents=True)
    (out / "notes.txt").write_text("keep")
    (out / "images" / "holiday.png").write_bytes(b"keep")
    argv = ["run", "--data", str(seq), "--out", str(out), "--max-frames", "3", *FAST_FLAGS]
    rc, err = _run_cli(argv, capsys)
    assert rc == 2 and "--overwrite" in err and str(out) in err and len(err.splitlines()) == 1
    assert not (out / "run.json").exists()
    rc, err = _run_cli([*argv, "--overwrite"], capsys)
    assert rc == 0, err
    assert (out / "notes.txt").read_text() == "keep"
    assert (out / "images" / "holiday.png").read_bytes() == b"keep"
    assert json.loads((out / "run.json").read_text())["state"] == "completed"


def test_a_run_of_other_input_is_refused_same_input_replaced(seq, tmp_path, capsys):
    out = tmp_path / "o"
    run_slam(seq, out, _cfg(max_frames=3), progress=False)
    other = tmp_path / "other"
    other.mkdir()
    (out / "run.json").write_text(json.dumps({**json.loads((out / "run.json").read_text()),
                                              "data": str(other.resolve())}))
    rc, err = _run_cli(["run", "--data", str(seq), "--out", str(out), "--max-frames", "3",
                        *FAST_FLAGS], capsys)
    assert rc == 2 and "another input" in err and str(other.resolve()) in err
    (out / "stale.txt").write_text("not a run file")
    (out / "run.json").write_text(json.dumps({"state": "completed", "data": str(seq.resolve())}))
    (out / "metrics.json").write_text('{"old": true}')
    run_slam(seq, out, _cfg(max_frames=2), progress=False)
    assert "old" not in json.loads((out / "metrics.json").read_text())
    assert (out / "stale.txt").is_file()


@pytest.mark.parametrize("where", ["same", "inside"])
def test_out_inside_data_is_refused(seq, where, capsys):
    out = seq if where == "same" else seq / "results"
    before = sorted(p.name for p in seq.iterdir())
    rc, err = _run_cli(["run", "--data", str(seq), "--out", str(out), "--overwrite",
                        *FAST_FLAGS], capsys)
    assert rc == 2 and "inside the input" in err
    assert sorted(p.name for p in seq.iterdir()) == before


def test_sigint_stops_after_the_frame_and_writes_partial_outputs(seq, tmp_path, default_sigint):
    out = tmp_path / "int"

    def interrupt(i, res):
        if i == 2:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(RunInterrupted) as ei:
        run_slam(seq, out, _cfg(), progress=False, on_frame=interrupt)
    assert ei.value.exit_code == 130 and ei.value.frames == 3
    lines = [ln for ln in (out / "traj_est.txt").read_text().splitlines() if ln[0] != "#"]
    assert len(lines) == 3
    assert json.loads((out / "run.json").read_text())["state"] == "interrupted"
    assert json.loads((out / "metrics.json").read_text())["completed"] is False
    assert json.loads((out / "timing.json").read_text())["frames"] == 3
    assert (out / "map.ply").is_file()
    # the handler is gone again: the next SIGINT is Python's KeyboardInterrupt
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def _start(seq: Path, out: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-c", "import sys, mope.cli; sys.exit(mope.cli.main())", "run",
         "--data", str(seq), "--out", str(out), *FAST_FLAGS],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_frames(proc: subprocess.Popen, out: Path, k: int) -> None:
    """Until the trajectory has k poses (the run is past its start-up)."""
    traj = out / "traj_est.txt"
    for _ in range(1200):
        if traj.is_file() and sum(1 for ln in traj.read_text().splitlines()
                                  if ln and ln[0] != "#") >= k:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the run never wrote its first poses")


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_to_mope_run_gives_one_line_and_its_exit_code(seq, tmp_path, sig, code):
    out = tmp_path / "sig"
    proc = _start(seq, out)
    _wait_for_frames(proc, out, 1)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "interrupted" in err and signal.Signals(sig).name in err
    info = json.loads((out / "run.json").read_text())
    assert info["state"] == "interrupted" and info["frames"] < 20
    assert json.loads((out / "metrics.json").read_text())["completed"] is False


def test_sigkill_into_a_finished_run_does_not_leave_it_looking_finished(seq, tmp_path):
    out = tmp_path / "k"
    out.mkdir()
    # a finished run of the same input (as an earlier mope run leaves it)
    (out / "run.json").write_text(json.dumps({"state": "completed", "data": str(seq.resolve())}))
    (out / "metrics.json").write_text(json.dumps({"completed": True, "ate_rmse_m": 0.001}))
    (out / "map.ply").write_bytes(b"ply\nold")
    (out / "timing.json").write_text("{}")
    proc = _start(seq, out)
    _wait_for_frames(proc, out, 1)
    proc.kill()
    proc.communicate(timeout=60)
    assert json.loads((out / "run.json").read_text())["state"] == "running"
    assert not (out / "metrics.json").exists() and not (out / "map.ply").exists()
    assert not (out / "timing.json").exists()


def test_a_second_signal_exits_at_once_and_leaves_valid_json(seq, tmp_path):
    out = tmp_path / "twice"
    proc = _start(seq, out)
    _wait_for_frames(proc, out, 1)
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err
    assert json.loads((out / "run.json").read_text())["state"] in ("running", "interrupted")
    for name in RUN_FILES:
        if name.endswith(".json") and (out / name).exists():
            json.loads((out / name).read_text())
