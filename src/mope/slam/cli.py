"""``mope run`` and ``mope demo``.

``mope run --data DIR --out DIR [--preset NAME] [--config FILE] [overrides]``: the preset
(``mope.slam.config.PRESETS``: mope, memoryless, the ablation rows) is the complete config the
rest overrides; ``--config FILE`` (JSON, or YAML with pyyaml; a run's config.json too) overrides
the preset, and tyro's nested flags of SlamConfig override both, e.g.
``--permanence.tau-ins 0.5``, ``--mapping.iterations 30``, ``--ablation.opacity-decay False``.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

from mope.slam.config import SlamConfig, load_config, preset_config


@dataclass
class RunArgs:
    """Run the SLAM system on a sequence and write trajectory, map, metrics and images.

    Switches of the run are flags (--no-progress, --verbose); settings of the system take a
    value, as in a config file (--ablation.opacity-decay False)."""

    data: Path
    """Sequence folder (TUM format, Bonn, Wild-SLAM, image folder) or video."""
    out: Path
    """Output folder."""
    config: Path | None = None
    """Config file (JSON / YAML, or a run's config.json) between the preset and the flags."""
    progress: bool = True
    """Show a progress bar."""
    intrinsics: str | None = None
    """Camera of an image folder or video without intrinsics.txt (or to override it)."""
    fps: float | None = None
    """Frame rate of an image folder or video (timestamps = index / fps)."""
    verbose: bool = False
    """Show the native log lines of the person prior's runtime (TFLite / absl), hidden by default."""
    overwrite: bool = False
    """Replace what an earlier run wrote in --out (only the files a run writes), whatever input
    it ran on, or write into a non-empty folder that holds no run."""
    resume: bool = False
    """Continue the unfinished run in --out from its checkpoint (its --data and config.json
    are the defaults)."""
    slam: SlamConfig = field(default_factory=SlamConfig)
    """The system's configuration (flags without a prefix, e.g. --preset, --permanence.tau-ins)."""


def _parse_run(argv: list[str]) -> RunArgs:
    import tyro

    from mope.errors import deferred_checks, recheck

    base = _base_config(argv)
    data_default = None
    if "--resume" in argv:  # the run's own input and configuration are the defaults
        data_default, run_cfg = _resume_defaults(_flag_value(argv, "--out"))
        if _flag_value(argv, "--config") is None and _flag_value(argv, "--preset") is None:
            base = run_cfg
    # the config's booleans take an explicit value (--ablation.opacity-decay False), as in its
    # config files; the run's own switches are flags (--no-progress, --verbose), as elsewhere
    spec = Annotated[SlamConfig, tyro.conf.arg(name=""), tyro.conf.FlagConversionOff]
    data = ("data", Annotated[Path, tyro.conf.arg(help=_doc("data"))])
    if data_default is not None:
        data = (*data, field(default=data_default))
    Args = dataclasses.make_dataclass("RunArgs", [
        *([data] if data_default is None else []),
        ("out", Annotated[Path, tyro.conf.arg(help=_doc("out"))]),
        *([data] if data_default is not None else []),
        ("config", Annotated[Path | None, tyro.conf.arg(help=_doc("config"))], None),
        ("progress", Annotated[bool, tyro.conf.arg(help=_doc("progress"))], True),
        ("intrinsics", Annotated[str | None, tyro.conf.arg(help=_doc("intrinsics"),
                                                          metavar="FILE|PRESET|'FX FY CX CY W H'")],
         None),
        ("fps", Annotated[float | None, tyro.conf.arg(help=_doc("fps"))], None),
        ("verbose", Annotated[bool, tyro.conf.arg(help=_doc("verbose"))], False),
        ("overwrite", Annotated[bool, tyro.conf.arg(help=_doc("overwrite"))], False),
        ("resume", Annotated[bool, tyro.conf.arg(help=_doc("resume"))], False),
        ("slam", spec, field(default_factory=lambda: base)),
    ])
    Args.__doc__ = RunArgs.__doc__
    if "--help-all" in argv:
        argv = ["--help" if x == "--help-all" else x for x in argv]
    elif "-h" in argv or "--help" in argv:
        _short_help(lambda: tyro.cli(Args, args=["--help"], prog="mope run"))
    # values are range-checked after parsing, so a bad one is a one-line ConfigError
    with deferred_checks():
        a = tyro.cli(Args, args=argv, prog="mope run")
    recheck(a.slam)
    return RunArgs(a.data, a.out, a.config, a.progress, a.intrinsics, a.fps, a.verbose,
                   a.overwrite, a.resume, a.slam)


def _flag_value(argv: list[str], flag: str) -> str | None:
    for i, a in enumerate(argv):
        if a == flag and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(flag + "="):
            return a.split("=", 1)[1]
    return None


def _resume_defaults(out: str | None) -> tuple[Path | None, SlamConfig]:
    """``--resume``: the input of the run in --out (its run.json) and its configuration (its
    config.json); DataError when --out holds no run."""
    from mope.data import DataError
    from mope.slam.runfolder import read_run_json

    if out is None:
        return None, SlamConfig()  # the parser reports the missing --out
    info = read_run_json(Path(out))
    if info is None or not isinstance(info.get("data"), str):
        raise DataError(f"--out {out}: holds no mope run to resume (no run.json)")
    cfg = Path(out) / "config.json"
    return Path(info["data"]), load_config(cfg) if cfg.is_file() else SlamConfig()


def _base_config(argv: list[str]) -> SlamConfig:
    """The config the flags of ``mope run`` override: the preset (``--preset``, else the one
    that ``--config FILE`` names, else mope) with the file's values on top. Read by a parser of
    these two options alone, before the full parser, whose defaults they are."""
    import argparse

    from mope.errors import ConfigError

    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False, exit_on_error=False)
    for name in ("--preset", "--config", "--method"):
        pre.add_argument(name)
    try:
        known, _ = pre.parse_known_args(argv)
    except argparse.ArgumentError as e:
        raise ConfigError(f"{e}") from None
    if known.method is not None:
        raise ConfigError("--method is now --preset (mope, memoryless or an ablation row: "
                          "`mope run --help` lists them)")
    if known.config is not None:
        return load_config(Path(known.config), preset=known.preset)
    return preset_config(known.preset) if known.preset is not None else SlamConfig()


def split_slam_flags(argv: list[str]) -> tuple[list[str], dict]:
    """Take the system's settings out of another command's arguments, in ``mope run``'s syntax:
    every ``--section.field VALUE`` (a dotted flag, e.g. ``--mapping.iterations 10``,
    ``--ablation.opacity-decay False``) is parsed by the same parser as ``mope run`` and becomes
    a dotted override ``{"mapping.iterations": 10}`` (every field a flag names).
    Returns (the other arguments, overrides)."""
    import tyro

    from mope.errors import deferred_checks, recheck
    from mope.slam.config import config_to_dict

    rest, mine, i = [], [], 0
    while i < len(argv):
        a = argv[i]
        name = a[2:].split("=", 1)[0] if a.startswith("--") else ""
        if "." in name:
            mine.append(a)
            if "=" not in a:  # the values follow up to the next flag (tuples take several)
                while i + 1 < len(argv) and not argv[i + 1].startswith("--"):
                    i += 1
                    mine.append(argv[i])
        else:
            rest.append(a)
        i += 1
    if not mine:
        return rest, {}
    spec = Annotated[SlamConfig, tyro.conf.arg(name=""), tyro.conf.FlagConversionOff]
    with deferred_checks():
        cfg = tyro.cli(spec, args=mine, prog="mope (settings of the system)")
    recheck(cfg)
    # every flag given counts, also one set to the default: the overrides go on top of presets
    # whose values differ from the defaults
    values = config_to_dict(cfg)
    out: dict = {}
    for a in mine:
        if a.startswith("--"):
            key = a[2:].split("=", 1)[0].replace("-", "_")
            node = values
            for part in key.split("."):
                node = node[part]
            out[key] = node
    return rest, out


def _short_help(show_full_help) -> None:
    """Print the help of the run's own flags and the top-level settings (tyro's first group),
    and one line naming the groups of the system's configuration; exits 0."""
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.suppress(SystemExit):
        show_full_help()
    lines = buf.getvalue().splitlines()
    groups, keep = [], []
    for ln in lines:
        # a group's title line: "ablation options", boxed or plain (tyro draws boxes on a tty)
        m = re.fullmatch(r"[\s─╭╮│]*(\w+) options[\s─╭╮│]*", ln)
        if m:
            groups.append(f"--{m.group(1)}.*")
        elif not groups:
            keep.append(ln)
    print("\n".join(keep))
    if groups:
        print(f"More settings of the system, in groups: {', '.join(groups)} (also in --config "
              f"FILE).\n`mope run --help-all` lists every option.")
    raise SystemExit(0)


def _doc(name: str) -> str:
    return {"data": "Sequence folder (TUM format, Bonn, Wild-SLAM MoCap or iPhone, image folder) "
                    "or video file.",
            "out": "Output folder.",
            "config": "Config file (JSON / YAML, or a run's config.json): its values override "
                      "the preset's, the other flags override both.",
            "progress": "Show a progress bar.",
            "intrinsics": "Camera of an image folder or video (or to override a folder's): an "
                          "intrinsics file ('fx fy cx cy width height [k1 k2 p1 p2 [k3]]'), a "
                          "preset (fr1 fr2 fr3 bonn mocap), the values, e.g. "
                          "--intrinsics '525 525 319.5 239.5 640 480', or, for footage nobody "
                          "calibrated, a horizontal field of view: --intrinsics 'fov 70'.",
            "fps": "Frame rate of an image folder or video, for its timestamps "
                   "(default: the video's own, 30 for image folders).",
            "verbose": "Show the native log lines of the person prior's runtime (TFLite / absl), "
                       "hidden by default.",
            "overwrite": "Replace what an earlier run wrote in --out (only the files a run "
                         "writes), whatever input it ran on.",
            "resume": "Continue the unfinished run in --out from its last checkpoint (its "
                      "--data and config.json are the defaults; others are refused)."}[name]


#: exit status of a run that lost more than half of its frames (outputs are written)
EXIT_TRACKING_LOST = 3


def run_main(argv: list[str] | None = None) -> int:
    """``mope run``. Returns the exit status: 2 on bad input (one line naming the file or field),
    3 when more than half of the frames were lost, 130 / 143 on SIGINT / SIGTERM."""
    from mope.errors import describe, user_errors
    from mope.slam.api import run_slam
    from mope.slam.runfolder import RunInterrupted

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = _parse_run(argv)
        from mope.uncertainty import semantic

        semantic.QUIET_NATIVE_LOGS = not args.verbose
        res = run_slam(args.data, args.out, args.slam, progress=args.progress,
                       intrinsics=args.intrinsics, fps=args.fps, overwrite=args.overwrite,
                       command=["mope", "run", *argv], resume=args.resume)
    except RunInterrupted as e:
        from mope.slam.checkpoint import STATE, folder

        more = (f"; continue with: mope run --resume --out {args.out}"
                if (folder(args.out) / STATE).is_file() else "")
        print(f"mope run: interrupted ({e}); partial outputs in {args.out} "
              f"(run.json: interrupted){more}", file=sys.stderr)
        return e.exit_code
    except user_errors() as e:
        print(f"mope run: error: {describe(e)}", file=sys.stderr)
        return 2
    m, t = res["metrics"], res["timing"]
    print(_summary(args.slam.preset, m, t))
    print(f"outputs in {args.out} (images in {Path(args.out) / 'images'})")
    quiet = _silent_prior_note(m, args.slam)
    if quiet:
        print(quiet, file=sys.stderr)
    lost, frames = t.get("lost_frames", 0), t.get("frames", 0)
    if frames and lost * 2 > frames:
        print(f"mope run: error: tracking lost {lost} of {frames} frames (more than half): the "
              f"trajectory and map are not usable (frames without valid depth count as lost)",
              file=sys.stderr)
        return EXIT_TRACKING_LOST
    return 0


def _silent_prior_note(m: dict, cfg) -> str | None:
    """A note when the person prior ran but marked no one on any frame: with people in view
    that means it did not see them, and the posterior had the uncertainty model alone."""
    pf = m.get("person_prior_frames")
    if not pf or pf.get("ran", 0) == 0 or pf.get("marked", 0) > 0:
        return None
    sem = cfg.semantic
    why = (f" (its pose check, semantic.person_check {sem.person_check}, found no person; "
           f"--semantic.person-check off uses the segmentation alone)"
           if sem.kind == "mediapipe" and sem.person_check != "off" else "")
    return (f"mope run: note: the person prior ({sem.kind}) ran on {pf['ran']} frames and marked "
            f"no one on any{why}; if people are in view, they were found by the uncertainty "
            f"model alone")


def _fmt(x, scale: float = 1.0, nd: int = 2) -> str:
    return "n/a" if x is None else f"{x * scale:.{nd}f}"


def _summary(preset: str, m: dict, t: dict) -> str:
    return (f"{preset}: ATE {_fmt(m.get('ate_rmse_m'), 100)} cm, ghost PSNR "
            f"{_fmt(m.get('ghost_psnr_db'))} dB, bg PSNR {_fmt(m.get('bg_psnr_db'))} dB, "
            f"{m.get('num_gaussians')} Gaussians, {t.get('lost_frames', 0)} of "
            f"{t.get('frames', 0)} frames lost, {_fmt(t['ms_per_frame']['total'], 1, 0)} ms/frame")


# ------------------------------------------------------------------ demo


@dataclass
class DemoArgs:
    """Generate a small stop_and_go sequence, run mope and memoryless on it, compare."""

    out: Path = Path("mope_demo")
    """Output folder (sequence in OUT/data, runs in OUT/mope and OUT/memoryless)."""
    frames: int = 40
    """Frames of the generated sequence."""
    width: int = 320
    """Image width. 320x240 is the resolution of the SLAM benchmarks; at 160x120 the
    person covers a few hundred pixels and the ghost-PSNR difference is within the run-to-run
    spread of the map (40 frames, mope against the baseline: seed 0 -0.4 dB at 160x120, seeds
    1-3 +0.8 to +2.0 dB as last measured there with the Huber tracker; seeds 0-3 at 320x240
    +0.8 to +4.0 dB). ~40 s for both methods on 2 cores."""
    height: int = 240
    """Image height."""
    seed: int = 0
    """Generator seed."""
    scenario: str = "stop_and_go"
    """Synthetic scenario."""
    warmup_frames: int = 4
    """Untimed run of each method on this many frames before the timed runs."""
    progress: bool = True
    """Show progress bars."""
    overwrite: bool = False
    """Replace what is in OUT/mope, OUT/memoryless and OUT/warmup (only the files a run writes)
    even when it is not a run of this demo's data."""


def _demo_data_matches(data: Path, a: DemoArgs) -> bool:
    """True when ``data`` already holds the sequence these arguments ask for (reused); False
    when it is absent or was generated with other arguments or another generator version (it is
    generated anew). A folder that the generator did not make is never overwritten: DataError."""
    from mope.synth import GENERATOR_VERSION

    from mope.data import DataError

    if data.exists() and not data.is_dir():
        raise DataError(f"{data} is a file, not a folder: choose another --out")
    if not data.exists() or not any(data.iterdir()):
        return False
    try:
        meta = json.loads((data / "meta.json").read_text())
    except (OSError, ValueError):
        meta = {}
    if not str(meta.get("generator_version", "")).startswith("mope-synth"):
        raise DataError(f"{data} holds data that mope synth did not generate; mope demo does not "
                         f"overwrite it: choose another --out")
    want = {"generator_version": GENERATOR_VERSION, "scenario": a.scenario, "frames": a.frames,
            "width": a.width, "height": a.height, "seed": a.seed}
    return (data / "rgb.txt").is_file() and all(meta.get(k) == v for k, v in want.items())


def demo_main(argv: list[str] | None = None) -> int:
    """``mope demo``: prints a side-by-side table of mope vs memoryless. Exit status 2 on bad
    arguments or an unusable --out (one line), 130 / 143 on SIGINT / SIGTERM."""
    import tyro

    from mope.errors import ConfigError, describe, user_errors
    from mope.slam.runfolder import RunInterrupted

    argv = list(sys.argv[1:] if argv is None else argv)
    a = tyro.cli(DemoArgs, args=argv, prog="mope demo")
    try:
        for name, low in (("frames", 2), ("width", 32), ("height", 32), ("warmup_frames", 0)):
            if getattr(a, name) < low:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= {low}, got "
                                  f"{getattr(a, name)}")
        if a.out.exists() and not a.out.is_dir():
            raise FileExistsError(f"--out {a.out}: exists and is not a folder")
        return _demo(a, argv)
    except RunInterrupted as e:
        print(f"mope demo: interrupted ({e}); partial outputs in {a.out}", file=sys.stderr)
        return e.exit_code
    except user_errors() as e:
        print(f"mope demo: error: {describe(e)}", file=sys.stderr)
        return 2


def _demo(a: DemoArgs, argv: list[str]) -> int:
    from mope.slam.api import run_slam, warm_up

    data = a.out / "data"
    t0 = time.perf_counter()
    reuse = _demo_data_matches(data, a)
    if not reuse:
        from mope.synth import SynthConfig, generate

        generate(SynthConfig(out=data, scenario=a.scenario, frames=a.frames, width=a.width,
                             height=a.height, seed=a.seed, overwrite=True, progress=a.progress))
    rows = {}
    methods = ("mope", "memoryless")
    # no checkpoints: a stopped demo is run again, not resumed (mope run --resume)
    cfgs = [preset_config(m, {"checkpoint_every": 0}) for m in methods]
    # both run in this process, one after the other: a short untimed run of each first, so
    # that the ms/frame column compares the methods and not who ran first
    warm_up(data, a.out / "warmup", cfgs, a.warmup_frames, overwrite=a.overwrite)
    for method, cfg in zip(methods, cfgs):
        res = run_slam(data, a.out / method, cfg, progress=a.progress,
                       overwrite=a.overwrite, command=["mope", "demo", *argv],
                       overwrite_flag="--overwrite")
        rows[method] = (res["metrics"], res["timing"])
    print()
    print(demo_table(rows))
    print(f"\nimages: {a.out / 'mope' / 'images'} and {a.out / 'memoryless' / 'images'}")
    print(f"demo took {time.perf_counter() - t0:.0f} s")
    (a.out / "summary.json").write_text(json.dumps(
        {k: {"metrics": {kk: v[0].get(kk) for kk in ("ate_rmse_m", "ghost_psnr_db", "bg_psnr_db",
                                                     "num_gaussians")},
             "ms_per_frame": v[1]["ms_per_frame"]} for k, v in rows.items()}, indent=2))
    return 0


def demo_table(rows: dict) -> str:
    """Side-by-side text table: ATE (cm), ghost PSNR (dB), bg PSNR, Gaussians, ms/frame."""
    head = f"{'method':<12} {'ATE cm':>8} {'ghost PSNR':>11} {'bg PSNR':>8} {'Gaussians':>10} {'ms/frame':>9}"
    lines = [head, "-" * len(head)]
    for name, (m, t) in rows.items():
        lines.append(f"{name:<12} {_fmt(m.get('ate_rmse_m'), 100):>8} "
                     f"{_fmt(m.get('ghost_psnr_db')):>11} {_fmt(m.get('bg_psnr_db')):>8} "
                     f"{m.get('num_gaussians', 0):>10} {_fmt(t['ms_per_frame']['total'], 1, 0):>9}")
    return "\n".join(lines)
