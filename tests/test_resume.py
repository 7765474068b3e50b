"""Checkpoints and ``mope run --resume``: a run killed (SIGKILL) or stopped (SIGINT) after a
checkpoint and resumed ends with the same traj_est.txt and map.ply, byte for byte, as a run that
was never stopped (CPU, one torch thread); resuming what cannot be resumed is refused in one
line."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from mope.cli import main
from mope.slam.api import run_slam
from mope.slam.checkpoint import STATE, folder, read_checkpoint
from mope.slam.config import SlamConfig, apply_overrides
from mope.slam.runfolder import RunInterrupted

SRC = Path(__file__).resolve().parents[1] / "src"
FRAMES = 16
# small and fast; a keyframe at least every 3rd frame and a window of 2, so that a checkpoint
# every 2 keyframes comes early and keyframes leave the window (their own checkpoint files)
FAST = {"semantic.kind": "none", "uncertainty.extractor": "handcrafted",
        "mapping.first_iterations": 10, "mapping.iterations": 3,
        "mapping.final_max_iterations": 5, "eval_every": 4, "keyframes.max_interval": 3,
        "keyframes.window": 2, "checkpoint_every": 2}
FLAGS = ["--no-progress", *[x for k, v in FAST.items()
                            for x in (f"--{k.replace('_', '-')}", str(v))]]


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Every test here compares runs bit for bit."""


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    from mope.synth import SynthConfig, generate

    out = tmp_path_factory.mktemp("seq") / "walk"
    generate(SynthConfig(out=out, scenario="walk_through", frames=FRAMES, width=160, height=120,
                         seed=2, progress=False))
    return out


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(SRC), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _mope(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "import sys, mope.cli; sys.exit(mope.cli.main())",
                             *argv], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


@pytest.fixture(scope="module")
def reference(seq, tmp_path_factory):
    """The uncontrolled run, without checkpoints (writing them must not change the result)."""
    out = tmp_path_factory.mktemp("ref") / "run"
    proc = _mope("run", "--data", str(seq), "--out", str(out), *FLAGS, "--checkpoint-every", "0")
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return out


def _poses(out: Path) -> int:
    return sum(1 for ln in (out / "traj_est.txt").read_text().splitlines() if ln[0] != "#")


def _same_outputs(a: Path, b: Path) -> None:
    from mope.slam.outputs import read_frame_log

    assert (a / "traj_est.txt").read_bytes() == (b / "traj_est.txt").read_bytes()
    # frames.csv: every frame once, in order, as the uninterrupted run logged it (times aside)
    ra, rb = (read_frame_log(x / "frames.csv") for x in (a, b))
    assert [int(r["frame"]) for r in rb] == list(range(FRAMES))
    assert [{k: v for k, v in r.items() if not k.endswith("_ms")} for r in ra] == \
        [{k: v for k, v in r.items() if not k.endswith("_ms")} for r in rb]
    assert (a / "map.ply").read_bytes() == (b / "map.ply").read_bytes()
    ma, mb = (json.loads((x / "metrics.json").read_text()) for x in (a, b))
    for key in ("ate_rmse_m", "psnr_db", "num_gaussians", "keyframes", "mapping_stats"):
        assert ma[key] == mb[key], key


def _cli(argv, capsys) -> tuple[int, str]:
    rc = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return rc, err


def test_a_run_killed_after_a_checkpoint_resumes_to_the_same_trajectory_and_map(seq, reference,
                                                                                tmp_path):
    out = tmp_path / "killed"
    proc = _mope("run", "--data", str(seq), "--out", str(out), *FLAGS)
    state = folder(out) / STATE
    ckpt = None
    try:
        for _ in range(6000):
            assert proc.poll() is None, proc.communicate()
            if state.is_file():
                # frozen, the run cannot move on while we look: kill it once its checkpoint
                # has keyframes in files of their own and frames were written after it
                proc.send_signal(signal.SIGSTOP)
                ckpt = read_checkpoint(out)
                if ckpt["keyframe_chunks"] and _poses(out) > ckpt["loop"]["next"]:
                    proc.kill()
                    break
                proc.send_signal(signal.SIGCONT)
            time.sleep(0.02)
        else:
            raise AssertionError("no checkpoint with frames after it")
    finally:
        proc.kill()
        proc.communicate(timeout=60)
    assert json.loads((out / "run.json").read_text())["state"] == "running"
    assert not (out / "map.ply").exists()
    frames_at_kill, next_frame = _poses(out), ckpt["loop"]["next"]
    assert 0 < next_frame < frames_at_kill < FRAMES

    proc = _mope("run", "--resume", "--out", str(out), "--no-progress")  # data and config: the run's
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    _same_outputs(reference, out)
    info = json.loads((out / "run.json").read_text())
    assert info["state"] == "completed" and info["frames"] == FRAMES
    assert info["resumed"][0]["after_frames"] == next_frame
    assert not folder(out).exists()  # a completed run needs no checkpoint


def _interrupt_at(position: int):
    def hook(i, res):
        if i == position:
            os.kill(os.getpid(), signal.SIGINT)
    return hook


def test_a_stopped_run_resumes_and_refuses_other_inputs(seq, reference, tmp_path, capsys):
    out = tmp_path / "stopped"
    with pytest.raises(RunInterrupted):
        run_slam(seq, out, apply_overrides(SlamConfig(), FAST), progress=False,
                 on_frame=_interrupt_at(4))
    # the checkpoint written on the signal: after the frame it stopped at, keyframe or not
    assert read_checkpoint(out)["loop"]["next"] == 5
    before = (folder(out) / STATE).read_bytes()
    other = tmp_path / "other"
    shutil.copytree(seq, other)
    refusals = [(["--mapping.iterations", "4"], "mapping.iterations"),
                (["--data", str(other)], "another input"),
                (["--overwrite"], "--overwrite")]
    for extra, what in refusals:
        rc, err = _cli(["run", "--resume", "--out", str(out), "--no-progress", *extra], capsys)
        assert rc == 2 and what in err and len(err.strip().splitlines()) == 1, err
    assert (folder(out) / STATE).read_bytes() == before
    assert json.loads((out / "run.json").read_text())["state"] == "interrupted"
    # as after a power loss: the trajectory lost its last lines, the partial map is gone
    traj = out / "traj_est.txt"
    traj.write_text("".join(traj.read_text().splitlines(keepends=True)[:3]))
    (out / "map.ply").unlink()
    rc, err = _cli(["run", "--resume", "--out", str(out), "--no-progress"], capsys)
    assert rc == 0, err
    _same_outputs(reference, out)
    rc, err = _cli(["run", "--resume", "--out", str(out), "--no-progress"], capsys)
    assert rc == 2 and "completed" in err and len(err.strip().splitlines()) == 1, err


def test_nothing_to_resume_is_refused_in_one_line(seq, tmp_path, capsys):
    rc, err = _cli(["run", "--resume", "--out", str(tmp_path / "none"), "--no-progress"], capsys)
    assert rc == 2 and "no mope run" in err and len(err.strip().splitlines()) == 1, err
    out = tmp_path / "off"
    with pytest.raises(RunInterrupted):  # checkpoints off: the signal writes none either
        run_slam(seq, out, apply_overrides(SlamConfig(), {**FAST, "checkpoint_every": 0,
                                                          "max_frames": 3}),
                 progress=False, on_frame=_interrupt_at(0))
    assert not folder(out).exists()
    rc, err = _cli(["run", "--resume", "--out", str(out), "--no-progress"], capsys)
    assert rc == 2 and "no checkpoint" in err and len(err.strip().splitlines()) == 1, err
    out = tmp_path / "damaged"
    with pytest.raises(RunInterrupted):
        run_slam(seq, out, apply_overrides(SlamConfig(), {**FAST, "max_frames": 3}),
                 progress=False, on_frame=_interrupt_at(0))
    (folder(out) / STATE).write_bytes(b"not a checkpoint")
    rc, err = _cli(["run", "--resume", "--out", str(out), "--no-progress"], capsys)
    assert rc == 2 and str(folder(out) / STATE) in err and len(err.strip().splitlines()) == 1, err


def test_a_new_run_needs_overwrite_to_replace_a_resumable_one(seq, tmp_path):
    out = tmp_path / "r"
    with pytest.raises(RunInterrupted):
        run_slam(seq, out, apply_overrides(SlamConfig(), {**FAST, "max_frames": 3}),
                 progress=False, on_frame=_interrupt_at(0))
    (folder(out) / "notes.txt").write_text("mine")
    small = apply_overrides(SlamConfig(), {**FAST, "max_frames": 2})
    with pytest.raises(FileExistsError, match="--resume"):
        run_slam(seq, out, small, progress=False)
    assert (folder(out) / STATE).is_file()
    run_slam(seq, out, small, progress=False, overwrite=True)
    # the checkpoint's own files are gone, nothing else
    assert sorted(p.name for p in folder(out).iterdir()) == ["notes.txt"]


def test_system_state_round_trip_gives_the_same_next_frame(seq):
    """Every part restored: a System loaded from another's state processes the next frame to
    the same pose, posterior, uncertainty and map; a persistent map optimiser (``Mapper.opt``)
    is rebuilt on the loaded map's parameters with its moments."""
    from mope.data.sequence import open_sequence
    from mope.slam.keyframes import keyframe_state
    from mope.slam.system import System

    cfg = apply_overrides(SlamConfig(), FAST)
    s = open_sequence(seq)
    a = System(cfg, s.intrinsics, "cpu")
    for i in range(7):
        a.process(s[i])
    a.mapper.opt = a.mapper._optimizer()  # as a mapper that keeps its optimiser would
    (a.map.means.sum() + a.map.colors.square().sum()).backward()
    a.mapper.opt.step()
    a.mapper.opt.zero_grad(set_to_none=True)
    final = a.keyframes.final
    assert final >= 1  # some keyframes left the window: they go in apart
    # through the file format (the state holds the live tensors until it is written)
    buf = io.BytesIO()
    torch.save((a.state_dict(keyframes_from=final),
                [keyframe_state(kf) for kf in a.keyframes.keyframes[:final]]), buf)
    buf.seek(0)
    state, before = torch.load(buf, weights_only=True)
    ra = a.process(s[7])

    b = System(cfg, s.intrinsics, "cpu")
    b.mapper.opt = None
    b.load_state_dict(state, before)
    assert b.mapper.opt.param_groups[0]["params"][0] is b.map.means
    assert torch.equal(b.mapper.opt.state[b.map.means]["exp_avg"],
                       state["mapper"]["optimizer"]["state"][0]["exp_avg"])
    assert b.frames == 7 and len(b.keyframes) == final + len(state["keyframes"]["keyframes"])
    rb = b.process(s[7])
    assert (ra.pose_c2w == rb.pose_c2w).all() and ra.is_keyframe == rb.is_keyframe
    assert torch.equal(ra.p, rb.p) and torch.equal(ra.beta, rb.beta)
    for name in ("means", "quats", "log_scales", "opacity_logits", "colors"):
        assert torch.equal(getattr(a.map, name), getattr(b.map, name)), name


@pytest.mark.parametrize("removed_from", ["checkpoint", "this version"])
def test_a_checkpoint_of_another_version_s_settings_is_refused_without_a_futile_hint(
        removed_from, tmp_path):
    """A setting added since the checkpoint was written (or removed): no --config reproduces
    the run's settings, so the refusal says so instead of suggesting the run's config.json."""
    from mope.errors import ConfigError
    from mope.slam.checkpoint import check_inputs
    from mope.slam.config import config_to_dict

    def inputs(config):
        return {"config": config, "camera": [100.0, 100.0, 80.0, 60.0, 160, 120], "frames": 16}

    full = config_to_dict(SlamConfig())
    lacking = json.loads(json.dumps(full))
    del lacking["tracking"]["keyframe_weight"]
    was, now = (lacking, full) if removed_from == "checkpoint" else (full, lacking)
    check_inputs({"loop": {"inputs": inputs(full)}}, tmp_path, inputs(full))  # the same: passes
    with pytest.raises(ConfigError) as e:
        check_inputs({"loop": {"inputs": inputs(was)}}, tmp_path, inputs(now))
    msg = str(e.value)
    assert "tracking.keyframe_weight" in msg and "version" in msg, msg
    assert "config.json" not in msg and "\n" not in msg, msg
    # a whole section missing is named, not printed
    no_section = json.loads(json.dumps(full))
    del no_section["tracking"]
    with pytest.raises(ConfigError, match="a section") as e:
        check_inputs({"loop": {"inputs": inputs(no_section)}}, tmp_path, inputs(full))
    assert len(str(e.value)) < 400, str(e.value)
    # an ordinary difference still gets the hint to resume with the run's settings
    other = json.loads(json.dumps(full))
    other["tracking"]["keyframe_weight"] = 0.5
    with pytest.raises(ConfigError, match="config.json"):
        check_inputs({"loop": {"inputs": inputs(full)}}, tmp_path, inputs(other))
