"""The output folder of one ``mope run``: which folder may hold a run, what a run writes there,
``run.json`` (what ran, and whether it finished), and stopping cleanly on SIGINT / SIGTERM.

A run folder is identified by its ``run.json``, the first file a run writes. A run goes only into
an empty (or new) folder or one holding an earlier run of the same input; anything else needs
``overwrite``, and replacing a run removes only the files a run writes (RUN_FILES, and the
known image names under ``images/``, and the checkpoint files under ``checkpoint/``), never
anything else.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
from datetime import datetime, timezone
from pathlib import Path

#: every file a run writes at the top of its folder (run.json first, so it is listed first)
RUN_FILES = ("run.json", "config.json", "traj_est.txt", "frames.csv", "map.ply", "metrics.json",
             "timing.json")
IMAGES = "images"
#: the files a run writes under images/ (mope.slam.outputs)
IMAGE_NAMES = re.compile(r"(posterior|uncertainty|render)_\d+\.png|trajectory\.png")
#: images/panels/: the 8-bit panels of each render_<i>.png (mope.slam.outputs)
PANELS, PANEL_NAMES = "panels", re.compile(r"(render|input)_\d+\.png")

STATES = ("running", "completed", "interrupted", "failed")


class RunInterrupted(KeyboardInterrupt):
    """The run stopped after a frame because of SIGINT / SIGTERM; its partial outputs are
    written. ``exit_code`` is the shell's 128 + signal number (130 / 143)."""

    def __init__(self, signum: int, frames: int) -> None:
        self.signum = signum
        self.frames = frames
        self.exit_code = 128 + signum
        super().__init__(f"{signal.Signals(signum).name}: stopped after {frames} frames")


def _is_inside(child: Path, parent: Path) -> bool:
    try:
        child.relative_to(parent)
        return True
    except ValueError:
        return False


def prepare_out(out: Path, data: Path, overwrite: bool, flag: str = "--overwrite") -> None:
    """Check that ``out`` may take a run of ``data`` and remove what an earlier run left there.
    ``flag``: how the message spells the overwrite option of the command.

    Raises FileExistsError / NotADirectoryError (OSError: a user path problem) naming the folder,
    with a one-line reason."""
    out, data = Path(out), Path(data)
    if out.is_symlink() and not out.exists():
        raise FileExistsError(f"--out {out}: a dangling symbolic link; choose another folder")
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"--out {out}: exists and is not a folder")
    ro, rd = out.resolve(), data.resolve()
    if ro == rd or _is_inside(ro, rd):
        from mope.data import DataError

        raise DataError(f"--out {out} is inside the input --data {data}: write the run "
                         f"elsewhere (it would mix outputs with the sequence's files)")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not overwrite:
        info = read_run_json(out)
        if info is None:
            raise FileExistsError(f"--out {out}: not empty and holds no mope run (no run.json); "
                                  f"choose another folder, or pass {flag} to replace the "
                                  f"files a run writes there")
        if info.get("data") != str(rd):
            raise FileExistsError(f"--out {out}: holds a run of another input "
                                  f"({info.get('data')}); choose another folder, or pass "
                                  f"{flag} to replace it")
        from mope.slam.checkpoint import STATE, folder

        if info.get("state") != "completed" and (folder(out) / STATE).is_file():
            raise FileExistsError(f"--out {out}: holds an unfinished run with a checkpoint; "
                                  f"continue it with --resume, or pass {flag} to start again")
    remove_run_files(out)


def remove_run_files(out: Path) -> None:
    """Remove the files, the images and the checkpoint a run writes (by their names); nothing
    else. A folder of that name that is not a plain folder, or files of other names in it,
    stay."""
    from mope.slam import checkpoint

    checkpoint.remove(out)
    for name in RUN_FILES:
        for p in (out / name, out / (name + ".tmp")):  # .tmp: left by a run killed mid-write
            if p.is_file() or p.is_symlink():
                p.unlink()
    img = out / IMAGES
    if img.is_dir() and not img.is_symlink():
        _remove_named(img / PANELS, PANEL_NAMES)  # first: an emptied images/ goes too
        _remove_named(img, IMAGE_NAMES)


def _remove_named(folder: Path, names: re.Pattern) -> None:
    """The files of ``folder`` whose names match, and the folder when that empties it."""
    if folder.is_dir() and not folder.is_symlink():
        for p in folder.iterdir():
            if names.fullmatch(p.name) and p.is_file():
                p.unlink()
        if not any(folder.iterdir()):
            folder.rmdir()


def read_run_json(out: Path) -> dict | None:
    p = Path(out) / "run.json"
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) else None


def write_atomic(path: Path, text: str) -> None:
    """Write to a temporary name in the same folder, then rename: a reader (or a run killed
    midway) never sees half a file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _git_revision() -> str | None:
    try:
        r = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "rev-parse",
                            "HEAD"], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return (r.stdout.strip() or None) if r.returncode == 0 else None


class RunRecord:
    """``run.json``: command line, input, versions, device and state, rewritten atomically at
    every change of state."""

    def __init__(self, out: Path, data: Path, command: list[str] | None, device: str) -> None:
        import torch

        import mope

        self.path = Path(out) / "run.json"
        self.info = {
            "state": "running",
            "command": list(command) if command is not None else list(sys.argv),
            "data": str(Path(data).resolve()),
            "out": str(Path(out).resolve()),
            "mope_version": getattr(mope, "__version__", None),
            "git_revision": _git_revision(),
            "torch_version": torch.__version__,
            "device": device,
            "started_utc": _now(),
        }
        self.write()

    def update(self, **kw) -> None:
        self.info.update(kw)
        self.write()

    def write(self) -> None:
        write_atomic(self.path, json.dumps(self.info, indent=2) + "\n")


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class StopOnSignal:
    """Context manager: the first SIGINT / SIGTERM sets ``signum`` (the run stops after the
    current frame and writes its partial outputs); a second one exits at once with 128 + signal
    (every JSON and the PLY are written atomically, so nothing is left half-written). Only in
    the main thread (signal handlers cannot be installed elsewhere); elsewhere it does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict = {}

    def _handle(self, signum, _frame) -> None:
        if self.signum is not None:
            print(f"mope: {signal.Signals(signum).name} again: exiting now",
                  file=sys.stderr, flush=True)
            os._exit(128 + signum)
        self.signum = signum  # the one line is printed by the command once outputs are written

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}
