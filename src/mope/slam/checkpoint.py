"""Checkpoints of ``mope run`` and resuming from them (``mope run --resume --out DIR``).

Every ``checkpoint_every`` keyframes (and when SIGINT / SIGTERM stop the run) the frame loop
writes everything it needs to go on into ``DIR/checkpoint/``: the System's state
(``System.state_dict``: map, mapper with its random generator and any persistent optimiser,
posterior, keyframes, tracker, motion model, uncertainty model with its optimiser, monocular
depth alignment, the process's random generators, frame counters and stage times) and the
loop's (the next frame, the poses gathered so far, the text of ``traj_est.txt``). A resumed run
loads it, rewrites ``traj_est.txt`` as it was at the checkpoint (frames written after it are
dropped; they are processed again) and goes on from the next frame: on CPU with the same
thread count it ends with the same ``traj_est.txt`` and ``map.ply``, byte for byte, as a run
that was never stopped.

Files: ``state.pt`` (rewritten at each checkpoint) and ``keyframes_<a>_<b>.pt``, the keyframes
a..b-1 that no longer change (before the mapping window, ``KeyframeManager.final``), each
written once, so that a checkpoint does not rewrite the whole keyframe store. Every file is
written to a temporary name, synced and renamed; the chunks a ``state.pt`` names are written
before it. The folder is removed when the run completes.
"""

from __future__ import annotations

import os
import random
import re
from pathlib import Path

import numpy as np
import torch

FOLDER = "checkpoint"
STATE = "state.pt"
FORMAT = 1
"""Version of the checkpoint layout; a checkpoint of another version is refused."""
CHUNK = re.compile(r"keyframes_\d{6}_\d{6}\.pt")
FILES = re.compile(r"(state\.pt|keyframes_\d{6}_\d{6}\.pt)(\.tmp)?")
"""Every name a checkpoint writes in its folder (temporary names included)."""


# ------------------------------------------------------------------ state of the parts


def _cpu(t: torch.Tensor) -> torch.Tensor:
    """A detached CPU tensor holding only its own elements (torch.save writes a view's whole
    storage)."""
    t = t.detach().cpu()
    return t.clone() if t.untyped_storage().nbytes() != t.nbytes else t


def rng_state(device: torch.device) -> dict:
    """The process's random generators: Python's, NumPy's and torch's (and CUDA's on a GPU)."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    d = {"python": random.getstate(), "torch": torch.get_rng_state(),
         "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss),
                   float(gauss))}
    if device.type == "cuda":
        d["cuda"] = torch.cuda.get_rng_state_all()
    return d


def set_rng_state(d: dict) -> None:
    random.setstate(_tuples(d["python"]))
    torch.set_rng_state(d["torch"])
    kind, keys, pos, has_gauss, gauss = d["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    if "cuda" in d and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(d["cuda"])


def _tuples(x):
    """random.setstate wants tuples where the state had them (a loaded state may hold lists)."""
    return tuple(_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


def map_state(gmap) -> dict:
    """The Gaussian map's parameters (CPU tensors)."""
    from mope.slam.gaussians import PARAMS

    return {name: _cpu(getattr(gmap, name)) for name in PARAMS}


def load_map_state(gmap, d: dict) -> None:
    from mope.slam.gaussians import PARAMS

    for name in PARAMS:
        setattr(gmap, name, d[name].to(gmap.device).detach().requires_grad_(True))


def mapper_state(mapper) -> dict:
    """Counters, statistics, the keyframe sampler's generator and, when the mapper keeps one
    across keyframes (``mapper.opt``), the map optimiser's state."""
    opt = getattr(mapper, "opt", None)
    return {"stats": dict(mapper.stats), "num_keyframes_mapped": mapper.num_keyframes_mapped,
            "rng": mapper.rng.getstate(),
            "optimizer": None if opt is None else opt.state_dict()}


def load_mapper_state(mapper, d: dict) -> None:
    """Restore ``mapper_state`` onto a mapper whose map is already restored (a persistent
    optimiser is rebuilt on the map's parameters, then its state loaded)."""
    mapper.stats.update(d["stats"])  # a counter added since the checkpoint keeps its 0
    mapper.num_keyframes_mapped = int(d["num_keyframes_mapped"])
    mapper.rng.setstate(_tuples(d["rng"]))
    if d["optimizer"] is not None:
        if not hasattr(mapper, "opt"):
            raise ValueError("the checkpoint holds a map optimiser state; this mapper keeps none")
        mapper.opt = mapper._optimizer()
        mapper.opt.load_state_dict(d["optimizer"])
    elif getattr(mapper, "opt", None) is not None:
        raise ValueError("the checkpoint holds no map optimiser state; this mapper keeps one")


def depth_source_state(source) -> dict | None:
    """The monocular depth alignment's memory: the last (s, t) and its per-frame history."""
    if source is None:
        return None
    return {"prev": None if source.prev is None else [float(x) for x in source.prev],
            "history": [{k: (v.item() if isinstance(v, np.generic) else v) for k, v in e.items()}
                        for e in source.history]}


def load_depth_source_state(source, d: dict | None) -> None:
    if (source is None) != (d is None):
        raise ValueError("the checkpoint and this configuration differ in the depth source")
    if source is not None:
        source.prev = None if d["prev"] is None else tuple(d["prev"])
        source.history = [dict(e) for e in d["history"]]


# ------------------------------------------------------------------ files


def folder(out: Path) -> Path:
    return Path(out) / FOLDER


def _save(obj, path: Path) -> None:
    """torch.save to a temporary name, synced, renamed, the folder synced: after a crash or
    power loss the file is the old one or the new one, whole."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _sync_folder(path.parent)


def _sync_folder(p: Path) -> None:
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems cannot sync a folder; the rename itself is atomic
    finally:
        os.close(fd)


def _load(path: Path) -> dict:
    from mope.data import DataError

    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a damaged file
        raise DataError(f"{path}: the checkpoint cannot be read ({type(e).__name__}: "
                        f"{' '.join(str(e).split())[:200]})") from e
    if not isinstance(d, dict):
        raise DataError(f"{path}: not a mope checkpoint")
    return d


class Checkpointer:
    """Writes the checkpoints of one run into ``out/checkpoint/``, every ``every`` keyframes
    (0: never)."""

    def __init__(self, out: Path, every: int, chunks: list[str] | None = None) -> None:
        self.dir = folder(out)
        self.every = int(every)
        self.chunks = list(chunks or [])  # the keyframe files written so far, in order
        self.final = _chunk_end(self.chunks[-1]) if self.chunks else 0

    def due(self, is_keyframe: bool, keyframes: int) -> bool:
        """After a frame: is a checkpoint due (it added keyframe number k * every)?"""
        return self.every > 0 and is_keyframe and keyframes % self.every == 0

    def write(self, system, loop: dict) -> Path:
        """Write the checkpoint of ``system`` after a frame; ``loop``: what the frame loop
        needs to go on (``run_slam``). Returns the path of ``state.pt``."""
        self.dir.mkdir(parents=True, exist_ok=True)
        final = system.keyframes.final
        if final > self.final:
            name = f"keyframes_{self.final:06d}_{final:06d}.pt"
            _save(system.keyframes.state_dict(self.final, final), self.dir / name)
            self.chunks.append(name)
            self.final = final
        state = {"format": FORMAT, "system": system.state_dict(keyframes_from=self.final),
                 "keyframe_chunks": list(self.chunks), "loop": loop}
        path = self.dir / STATE
        _save(state, path)
        return path


def _chunk_end(name: str) -> int:
    return int(name[:-3].split("_")[2])


def read_checkpoint(out: Path) -> dict | None:
    """The checkpoint in ``out`` (its ``state.pt``, with ``keyframes_before``: the keyframes of
    its chunk files, as dicts), or None when there is none. DataError (one line naming the file)
    when it is damaged or of another format."""
    from mope.data import DataError

    d = folder(out)
    path = d / STATE
    if not path.is_file():
        return None
    state = _load(path)
    if state.get("format") != FORMAT:
        raise DataError(f"{path}: a checkpoint of format {state.get('format')!r}; this mope "
                        f"reads format {FORMAT}")
    before: list = []
    for name in state["keyframe_chunks"]:
        p = d / name
        if not CHUNK.fullmatch(name) or not p.is_file():
            raise DataError(f"{p}: missing (the checkpoint {path} needs it)")
        chunk = _load(p)
        if chunk.get("start") != len(before):
            raise DataError(f"{p}: holds keyframes from {chunk.get('start')}, expected from "
                            f"{len(before)}")
        before += chunk["keyframes"]
    state["keyframes_before"] = before
    return state


def remove_stale(out: Path, keep: list[str]) -> None:
    """Remove what a run killed after its last checkpoint left in the folder: temporary files
    and keyframe chunks that ``state.pt`` does not name."""
    d = folder(out)
    if not d.is_dir():
        return
    for p in d.iterdir():
        if p.is_file() and FILES.fullmatch(p.name) and p.name != STATE and p.name not in keep:
            p.unlink()


def remove(out: Path) -> None:
    """Remove the checkpoint folder's files (by their names) and the folder when that leaves
    it empty."""
    d = folder(out)
    if not d.is_dir() or d.is_symlink():
        return
    for p in d.iterdir():
        if FILES.fullmatch(p.name) and (p.is_file() or p.is_symlink()):
            p.unlink()
    if not any(d.iterdir()):
        d.rmdir()


# ------------------------------------------------------------------ resuming (run_slam)


def run_inputs(cfg, seq, intrinsics, fps, device: str) -> dict:
    """What a resumed run must share with the run it continues: the resolved configuration,
    the sequence's camera and length, how it was opened (``intrinsics`` / ``fps`` of
    ``run_slam``, when given as text or a number), the device and torch's thread count."""
    from mope.slam.config import config_to_dict
    from mope.slam.runfolder import _git_revision

    if isinstance(intrinsics, (str, os.PathLike)):
        p = Path(intrinsics)
        intrinsics = str(p.resolve()) if p.is_file() else str(intrinsics)
    elif intrinsics is not None:
        intrinsics = None  # an object: the caller passes it again when resuming
    k = seq.intrinsics
    return {"config": config_to_dict(cfg),
            "camera": [float(k.fx), float(k.fy), float(k.cx), float(k.cy), int(k.width),
                       int(k.height)],
            "frames": len(seq), "open": {"intrinsics": intrinsics,
                                         "fps": None if fps is None else float(fps)},
            "device": device, "threads": torch.get_num_threads(), "git_revision": _git_revision()}


def for_resume(out: Path, data: Path, overwrite: bool = False) -> tuple[dict, dict]:
    """The checkpoint to resume the run in ``out`` from, and the run's ``run.json``. DataError
    (one line) when there is none: no run, a run of another input, a completed run, no
    checkpoint (or a damaged one)."""
    from mope.data import DataError
    from mope.errors import ConfigError
    from mope.slam.runfolder import read_run_json

    out = Path(out)
    if overwrite:
        raise ConfigError("--resume continues the run in --out; --overwrite would replace it: "
                          "pass one of them")
    info = read_run_json(out)
    if info is None:
        raise DataError(f"--out {out}: holds no mope run to resume (no run.json)")
    if info.get("data") != str(Path(data).resolve()):
        raise DataError(f"--out {out}: holds a run of another input ({info.get('data')}); "
                        f"resume it with --data {info.get('data')}")
    if info.get("state") == "completed":
        raise DataError(f"--out {out}: the run is completed; there is nothing to resume")
    ckpt = read_checkpoint(out)
    if ckpt is None:
        raise DataError(f"--out {out}: no checkpoint to resume from ({folder(out) / STATE}; "
                        f"a run writes one every checkpoint_every keyframes and when stopped)")
    return ckpt, info


def check_inputs(ckpt: dict, out: Path, now: dict) -> None:
    """ConfigError / DataError (one line) when the resumed run's inputs differ from the
    checkpoint's; a warning line where the result would only stop being bit-identical (other
    device, thread count or code)."""
    import sys

    from mope.data import DataError
    from mope.errors import ConfigError

    was = ckpt["loop"]["inputs"]
    # how often checkpoints are written changes nothing else: a resumed run may change it
    diff = _first_difference({**was["config"], "checkpoint_every": None},
                             {**now["config"], "checkpoint_every": None}, "")
    if diff is not None:
        key, a, b = diff
        if a is _ABSENT or b is _ABSENT:
            # a setting added or removed since the checkpoint was written: no config given to
            # this version can reproduce the run's, so the hint below would not help
            def shown(v):  # a whole section would not fit the one line
                return "a section" if isinstance(v, dict) else repr(v)
            what = (f"without the setting {key} (this version has {shown(b)})" if a is _ABSENT
                    else f"with the setting {key} = {shown(a)}, which this version does not have")
            raise ConfigError(f"--resume: the run in {out} was checkpointed by a version of "
                              f"mope {what}; this version cannot continue it: start it again "
                              f"without --resume (with --overwrite), or finish it with the "
                              f"version that wrote it")
        raise ConfigError(f"--resume: the configuration differs from the run's in {out}: {key} "
                          f"is {b!r}, the run has {a!r} (resume with the run's settings, e.g. "
                          f"--config {Path(out) / 'config.json'})")
    if was["camera"] != now["camera"] or was["frames"] != now["frames"]:
        raise DataError(f"--resume: the sequence differs from the run's in {out}: camera "
                        f"{now['camera']} and {now['frames']} frames, the run had "
                        f"{was['camera']} and {was['frames']} frames")
    cfg = now["config"]
    if cfg["ablation"]["semantic_prior"] and cfg["semantic"]["kind"] == "mediapipe":
        print("mope: warning: --resume with the MediaPipe person prior: its tracking state is "
              "not in the checkpoint, so the result will not be bit-identical to an "
              "uninterrupted run", file=sys.stderr)
    for key, what in (("device", "device"), ("threads", "torch thread count"),
                      ("git_revision", "code revision")):
        if was.get(key) is not None and now.get(key) is not None and was[key] != now[key]:
            print(f"mope: warning: --resume on another {what} ({now[key]}; the run had "
                  f"{was[key]}): the result will not be bit-identical to an uninterrupted run",
                  file=sys.stderr)


_ABSENT = object()
"""A key one of the two dicts ``_first_difference`` compares lacks."""


def _first_difference(a, b, prefix: str):
    """(dotted key, a's value, b's value) of the first difference of two nested dicts; a value
    is ``_ABSENT`` where its dict lacks the key."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            d = _first_difference(a.get(key, _ABSENT), b.get(key, _ABSENT), f"{prefix}{key}.")
            if d is not None:
                return d
        return None
    return None if a == b else (prefix[:-1], a, b)


def _poses(d: dict) -> dict:
    keys = sorted(d)
    return {"keys": keys,
            "poses": torch.from_numpy(np.stack([np.asarray(d[k]) for k in keys])) if keys else None}


def _unposes(d: dict) -> dict:
    if not d["keys"]:
        return {}
    p = d["poses"].numpy()
    return {int(k): p[j].copy() for j, k in enumerate(d["keys"])}


def loop_state(next_position: int, est: dict, gt: dict, ts: dict, traj: str, wall_s: float,
               inputs: dict) -> dict:
    """The frame loop's part of a checkpoint: the next position, the estimated and ground-truth
    poses and timestamps so far (by position), the text of ``traj_est.txt``, the wall time so
    far, and the run's inputs (``run_inputs``)."""
    return {"next": int(next_position), "est": _poses(est), "gt": _poses(gt),
            "ts": {int(k): float(v) for k, v in ts.items()}, "traj": traj,
            "wall_s": float(wall_s), "inputs": inputs}


def loop_from_state(d: dict) -> tuple[int, dict, dict, dict, str, float]:
    """(next position, est, gt, timestamps, trajectory text, wall time) of ``loop_state``."""
    return (int(d["next"]), _unposes(d["est"]), _unposes(d["gt"]),
            {int(k): float(v) for k, v in d["ts"].items()}, d["traj"], float(d["wall_s"]))
