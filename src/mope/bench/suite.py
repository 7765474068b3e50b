"""What a bench run contains: sequences x methods x seeds, and which runs each paper table needs.

A *run* is one method on one sequence with one seed; it owns the folder
``RUN_DIR/runs/<sequence>/<method>/seed<k>/`` (the layout that makes the bench resumable).

Seeds: on the synthetic suite the seed is both the generator's seed (other people, other camera
noise: a different sequence of the same scenario) and the SLAM seed, so the spread over seeds
covers data and method randomness. On real data only the SLAM seed changes; the OpenCV peer is
deterministic there and runs once.

Sharing: the paper's ablation row "full" and the sweep value tau_ins equal to the default are the
same configuration as the plain MoPe run; :func:`build_suite` then points those table cells at
the ``mope`` run instead of computing it twice (decided by comparing the complete SlamConfigs).
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from mope.errors import ConfigError

SCENARIOS = ("static", "walk_through", "stop_and_go", "crowd", "reappear", "linger")
"""Every scenario of ``mope synth``: the default synthetic suite."""
ABLATION_SCENARIOS = ("stop_and_go", "linger")
"""Our closest analogues of the paper's iphone_wandering (people who stop, linger, go)."""
TAU_VALUES = (0.1, 0.3, 0.5, 0.7, 0.9)
"""The paper's tau_ins sensitivity sweep (Table VI)."""
TABLES = ("I", "II", "III", "IV", "V", "VI")
ODOMETRY_VARIANTS = ("fasticp", "icp", "rgbd")
"""The OpenCV peers in every tracking table (each also with ground-truth masks, the oracle)."""
ABLATION_LABELS = {
    "temporal_fusion": "Temporal fusion",
    "tf_semantic": "+ Semantic prior",
    "tf_gating": "+ Insertion gating",
    "tf_decay": "+ Opacity decay",
    "full": "MoPe (full)",
    "no_memory": "MoPe (full) without temporal fusion",
}
"""Table V rows, in the paper's order, keyed by the rows of mope.slam.config.ABLATION_ROWS; the
last row (not in the paper) switches only the memory off, to isolate Motion Permanence."""


@dataclass(frozen=True)
class Profile:
    """Size of the runs. ``quick`` is sized for a full default suite on 2 CPU cores."""

    name: str
    frames: int
    """Frames of each synthetic sequence."""
    width: int
    """Synthetic image width (px)."""
    height: int
    """Synthetic image height (px)."""
    real_max_frames: int | None
    """Cap on the frames used of a real sequence (None: all)."""
    real_resize: float | None
    """Resize factor of real images (None: as recorded)."""
    ablation_seeds: int = 3
    """Seeds of the ablation (V) and sweep (VI) runs unless --ablation-seeds says otherwise."""


PROFILES = {
    # measured on the 2-core CPU machine (shared, loaded): one 48-frame 128x96 SLAM run takes
    # ~32 s wall with two runs in parallel, so the quick suite (68 SLAM runs + 108 OpenCV runs)
    # takes ~20-25 min with --jobs 2
    "quick": Profile("quick", frames=48, width=128, height=96, real_max_frames=150,
                     real_resize=0.25, ablation_seeds=2),
    "default": Profile("default", frames=120, width=320, height=240, real_max_frames=None,
                       real_resize=0.5),
}


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of the suite: synthetic (generated on demand, one per seed) or a real folder."""

    name: str
    """Unique, filesystem-safe name (also the folder under runs/)."""
    dataset: str
    """"synthetic", "tum", "bonn" or "wild" (the table groups averages by it)."""
    scenario: str | None = None
    path: str | None = None
    """Real data: the sequence folder (rgb.txt/depth.txt/groundtruth.txt, or rgb/)."""
    frames: int = 0
    width: int = 0
    height: int = 0
    max_frames: int | None = None
    resize: float | None = None

    @property
    def synthetic(self) -> bool:
        return self.dataset == "synthetic"

    def data_dir(self, seed: int, cache: Path) -> Path:
        if not self.synthetic:
            return Path(self.path)
        return Path(cache) / f"{self.scenario}-{self.width}x{self.height}-f{self.frames}-s{seed}"

    def has_depth(self, depth_source: str = "sensor") -> bool:
        """Depth for the RGB-D peers: synthetic always; real with depth.txt/depth/ (sensor) or a
        depth_prior/ folder (prior). Monocular folders (Wild-SLAM iPhone) have none."""
        if self.synthetic:
            return True
        p = Path(self.path)
        if depth_source == "prior":
            return (p / "depth_prior").is_dir()
        return (p / "depth.txt").is_file() or (p / "depth").is_dir()

    def has_masks(self) -> bool:
        """Ground-truth dynamic masks exist (synthetic always; real only with a mask/ folder)."""
        return self.synthetic or (Path(self.path) / "mask").is_dir()


@dataclass(frozen=True)
class MethodSpec:
    """A method variant: its folder name, its label in the tables, and how to run it."""

    name: str
    label: str
    kind: str
    """"slam" (mope.slam.run_slam) or "opencv" (odometry_cv.run_cv_odometry)."""
    preset: str = "mope"
    """The SlamConfig preset of a slam run (mope.slam.config.PRESETS)."""
    overrides: tuple = ()
    """Dotted SlamConfig overrides as ((key, value), ...), e.g. (("permanence.tau_ins", 0.5),)."""
    odometry: str | None = None
    gt_masks: bool = False

    @property
    def deterministic(self) -> bool:
        return self.kind == "opencv"


def opencv_method(variant: str, gt_masks: bool = False) -> MethodSpec:
    label = {"fasticp": "FastICP", "icp": "ICP", "rgbd": "RGB-D", "rgb": "RGB"}[variant]
    return MethodSpec(name=f"cv-{variant}" + ("-gtmask" if gt_masks else ""),
                      label=f"OpenCV {label}" + (" + GT masks (oracle)" if gt_masks else ""),
                      kind="opencv", odometry=variant, gt_masks=gt_masks)


MEMORYLESS = MethodSpec("memoryless", "Memoryless baseline", "slam", preset="memoryless")
MOPE = MethodSpec("mope", "MoPe", "slam", preset="mope")


def ablation_method(row: str) -> MethodSpec:
    from mope.slam.config import ABLATION_ROWS

    return MethodSpec(f"abl-{row}", ABLATION_LABELS[row], "slam", preset=ABLATION_ROWS[row])


def tau_method(tau: float) -> MethodSpec:
    return MethodSpec(f"tau{tau:g}", f"tau_ins = {tau:g}", "slam",
                      overrides=(("permanence.tau_ins", float(tau)),))


@dataclass(frozen=True)
class RunSpec:
    """One run: everything a worker needs (plain values only: it is pickled to other processes
    and Ray nodes)."""

    sequence: SequenceSpec
    method: MethodSpec
    seed: int
    data_dir: str
    out_dir: str
    device: str = "auto"
    depth_source: str = "sensor"
    slam_overrides: tuple = ()
    """Dotted SlamConfig overrides applied to every SLAM run of the bench (before the method's)."""

    def key(self) -> dict:
        """Identity of the run for resumability: a finished run is reused only when it matches."""
        d = asdict(self)
        d.pop("out_dir")
        d.pop("data_dir")  # the cache may move; the sequence spec identifies the data
        return json.loads(json.dumps(d))

    @property
    def label(self) -> str:
        return f"{self.sequence.name}/{self.method.name}/seed{self.seed}"


@dataclass
class Suite:
    """The runs of a bench invocation plus the table layout that says which run fills which cell.

    ``layout[table]`` maps table row keys to method folder names per sequence (after sharing):
    ``{"sequences": [...], "rows": [[row_key, label, {sequence: method_dir}], ...], "seeds": [...]}``.
    """

    runs: list[RunSpec]
    layout: dict
    sequences: list[SequenceSpec]
    profile: Profile
    run_dir: Path

    def to_json(self) -> dict:
        """RUN_DIR/suite.json: run folders relative to RUN_DIR (the folder may be moved)."""
        def rel(p: str) -> str:
            try:
                return str(Path(p).relative_to(self.run_dir))
            except ValueError:
                return p
        return {"profile": asdict(self.profile), "layout": self.layout,
                "sequences": [asdict(s) for s in self.sequences],
                "runs": [{"label": r.label, "sequence": r.sequence.name, "method": r.method.name,
                          "seed": r.seed, "out_dir": rel(r.out_dir), "data_dir": rel(r.data_dir)}
                         for r in self.runs]}


# --------------------------------------------------------------------------- sequences


def synthetic_sequences(profile: Profile, scenarios=SCENARIOS) -> list[SequenceSpec]:
    out = []
    for sc in scenarios:
        if sc not in SCENARIOS:
            raise ConfigError(f"unknown synthetic scenario {sc!r}; valid: {list(SCENARIOS)}")
        out.append(SequenceSpec(name=sc, dataset="synthetic", scenario=sc, frames=profile.frames,
                                width=profile.width, height=profile.height))
    return out


def _is_sequence_folder(p: Path) -> bool:
    return (p / "rgb.txt").is_file() or (p / "rgb").is_dir()


def real_sequences(dataset: str, paths, profile: Profile) -> list[SequenceSpec]:
    """Sequences of a real dataset. Each path is a sequence folder (rgb.txt or rgb/) or a folder
    whose sub-folders are sequences (e.g. the extracted TUM / Bonn archive)."""
    from mope.data import DataError

    if dataset not in ("tum", "bonn", "wild"):
        raise ConfigError(f"unknown dataset {dataset!r}; valid: tum, bonn, wild")
    out = []
    for raw in paths:
        p = Path(raw).expanduser().resolve()
        if not p.is_dir():
            raise DataError(f"--{dataset} {raw}: folder not found")
        found = [p] if _is_sequence_folder(p) else sorted(
            c for c in p.iterdir() if c.is_dir() and _is_sequence_folder(c))
        if not found:
            raise DataError(f"--{dataset} {raw}: neither a sequence folder (rgb.txt or rgb/) nor a "
                            "folder of sequence folders")
        for f in found:
            out.append(SequenceSpec(name=f"{dataset}-{f.name}", dataset=dataset, path=str(f),
                                    max_frames=profile.real_max_frames, resize=profile.real_resize))
    return out


# --------------------------------------------------------------------------- sharing


def slam_api():
    """(preset_config, apply_overrides, run_slam) from mope.slam (its package exports, or the
    modules that define them)."""
    try:
        from mope.slam import apply_overrides, preset_config, run_slam
    except ImportError:
        from mope.slam.api import run_slam
        from mope.slam.config import apply_overrides, preset_config
    return preset_config, apply_overrides, run_slam


def _resize_pixels(spec: RunSpec) -> tuple[int, int] | None:
    """The sequence's resize factor as the (W, H) that SlamConfig.resize takes (the size the
    OpenCV peers' ``open_run_sequence`` uses too)."""
    f = spec.sequence.resize
    if f is None or f == 1.0:
        return None
    from mope.data import open_sequence

    native = open_sequence(Path(spec.data_dir), max_frames=1).intrinsics
    return int(round(native.width * f)), int(round(native.height * f))


def slam_config_for(spec: RunSpec, pixels: bool = True):
    """The SlamConfig a slam run uses: the method's preset with the run's seed and data options,
    the bench-wide overrides, then the method's own. ``pixels=False``: without the resize in
    pixels, which needs the data's native size (for comparing configs before the data is read;
    the resize factor is part of the sequence)."""
    preset_config, apply_overrides, _ = slam_api()

    m = spec.method
    cfg = replace(preset_config(m.preset), device=spec.device, seed=spec.seed,
                  depth_source=spec.depth_source, max_frames=spec.sequence.max_frames,
                  resize=_resize_pixels(spec) if pixels else None)
    if spec.slam_overrides:
        cfg = apply_overrides(cfg, dict(spec.slam_overrides))
    if m.overrides:
        cfg = apply_overrides(cfg, dict(m.overrides))
    return cfg


def _config_json(spec: RunSpec) -> str | None:
    """JSON of the run's complete SlamConfig without its preset's name (the same settings under
    two names are one run), or None when mope.slam is not importable (then nothing is shared
    and every variant runs)."""
    try:
        from mope.slam.config import config_to_dict
    except ImportError:
        return None
    d = config_to_dict(slam_config_for(spec, pixels=False))
    d.pop("preset")
    return json.dumps(d, sort_keys=True)


# --------------------------------------------------------------------------- the suite


@dataclass
class SuiteOptions:
    profile: Profile
    seeds: int = 3
    ablation_seeds: int = 3
    tables: tuple = TABLES
    scenarios: tuple = SCENARIOS
    ablation_sequences: tuple = ABLATION_SCENARIOS
    real: dict = field(default_factory=dict)
    """{"tum": [paths], "bonn": [...], "wild": [...]}."""
    synthetic: bool = True
    odometry: tuple = ODOMETRY_VARIANTS
    slam_methods: tuple = ("mope", "memoryless")
    """The SLAM rows of Tables I-IV (both by default: the baseline runs side by side every time)."""
    device: str = "auto"
    depth_source: str = "sensor"
    slam_overrides: tuple = ()
    """((dotted key, value), ...) applied to every SLAM run on top of its preset (before the
    method's own overrides), e.g. (("mapping.iterations", 10),)."""


def build_suite(run_dir: Path, opts: SuiteOptions, data_cache: Path | None = None) -> Suite:
    """All runs the selected tables need, deduplicated, with the table layout."""
    bad = [m for m in opts.slam_methods if m not in ("mope", "memoryless")]
    if bad:
        raise ConfigError(f"unknown SLAM method(s) {bad}; valid: mope, memoryless")
    if opts.slam_overrides:
        try:
            preset_config, apply_overrides, _ = slam_api()
            apply_overrides(preset_config("mope"), dict(opts.slam_overrides))
        except ImportError:
            pass  # mope.slam absent: the SLAM runs will fail and say so
    bad = [t for t in opts.tables if t not in TABLES]
    if bad:
        raise ConfigError(f"unknown table(s) {bad}; valid: {list(TABLES)}")
    if opts.seeds < 1 or opts.ablation_seeds < 1:
        raise ConfigError("seeds and ablation seeds must be >= 1")
    run_dir = Path(run_dir)
    cache = Path(data_cache) if data_cache is not None else run_dir / "data"
    seqs: list[SequenceSpec] = synthetic_sequences(opts.profile, opts.scenarios) if opts.synthetic else []
    for ds, paths in opts.real.items():
        seqs += real_sequences(ds, paths, opts.profile)
    if not seqs:
        raise ConfigError("empty suite: no synthetic scenarios and no real sequences given")
    names = [s.name for s in seqs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"two sequences share the name(s) {dup}; give distinct folders")
    by_name = {s.name: s for s in seqs}
    abl_seqs = [by_name[n] for n in opts.ablation_sequences if n in by_name]
    if any(t in opts.tables for t in ("V", "VI")) and not abl_seqs:
        raise ConfigError(f"tables V/VI need the ablation sequences "
                          f"{list(opts.ablation_sequences)} "
                         f"in the suite (have {names})")

    main_seeds = list(range(opts.seeds))
    abl_seeds = list(range(opts.ablation_seeds))
    runs: dict[str, RunSpec] = {}
    layout: dict = {}
    cv_methods = [opencv_method(v) for v in opts.odometry] + [opencv_method(v, True) for v in opts.odometry]

    cfg_json: dict[str, str | None] = {}  # out_dir -> its SlamConfig as JSON (cached)

    def add(seq: SequenceSpec, method: MethodSpec, seeds) -> str:
        """Add the runs of (seq, method) over seeds; returns the method folder that serves them:
        an earlier method whose config is identical on every seed, else this one."""
        use_seeds = [seeds[0]] if (method.deterministic and not seq.synthetic) else seeds
        specs = [RunSpec(seq, method, seed, str(seq.data_dir(seed, cache)),
                         str(run_dir / "runs" / seq.name / method.name / f"seed{seed}"),
                         opts.device, opts.depth_source,
                         tuple(opts.slam_overrides) if method.kind == "slam" else ())
                 for seed in use_seeds]
        if method.kind == "slam":
            twins = set()
            for spec in specs:
                cj = cfg_json.setdefault(spec.out_dir, _config_json(spec))
                twin = next((r.method.name for r in runs.values() if cj is not None and r.sequence == seq
                             and r.seed == spec.seed and cfg_json.get(r.out_dir) == cj), None)
                twins.add(twin)
            if len(twins) == 1 and None not in twins:
                return twins.pop()
        for spec in specs:
            runs.setdefault(spec.out_dir, spec)
        return method.name

    main_tables = [t for t in ("I", "II", "III", "IV") if t in opts.tables]
    if main_tables:
        rows = []
        for m in [MOPE, MEMORYLESS]:
            if m.name not in opts.slam_methods:
                continue
            rows.append([m.name, m.label, {s.name: add(s, m, main_seeds) for s in seqs}])
        if "I" in opts.tables or "IV" in opts.tables:
            for m in cv_methods:
                cells = {s.name: add(s, m, main_seeds) for s in seqs
                         if s.has_depth(opts.depth_source) and (not m.gt_masks or s.has_masks())}
                rows.append([m.name, m.label, cells])
        layout["main"] = {"sequences": [s.name for s in seqs], "rows": rows, "seeds": main_seeds,
                          "datasets": {s.name: s.dataset for s in seqs}}
    if "V" in opts.tables:
        rows = [[row, ABLATION_LABELS[row], {s.name: add(s, ablation_method(row), abl_seeds)
                                             for s in abl_seqs}] for row in ABLATION_LABELS]
        layout["V"] = {"sequences": [s.name for s in abl_seqs], "rows": rows, "seeds": abl_seeds}
    if "VI" in opts.tables:
        rows = [[f"{tau:g}", f"{tau:g}", {s.name: add(s, tau_method(tau), abl_seeds) for s in abl_seqs}]
                for tau in TAU_VALUES]
        layout["VI"] = {"sequences": [s.name for s in abl_seqs], "rows": rows, "seeds": abl_seeds}
    layout["tables"] = list(opts.tables)
    # slam runs first: they are the long ones, so a pool finishes them in parallel
    order = sorted(runs.values(), key=lambda r: (r.method.kind != "slam", r.sequence.name,
                                                 r.method.name, r.seed))
    return Suite(order, layout, seqs, opts.profile, run_dir)


# --------------------------------------------------------------------------- data


def ensure_data(spec: RunSpec) -> Path:
    """The run's data folder, generating a synthetic sequence on first use (cached).

    Generation writes into a temporary sibling and renames it into place, so concurrent workers
    (local processes or Ray tasks) never see a half-written sequence."""
    from mope.data import DataError

    d = Path(spec.data_dir)
    seq = spec.sequence
    if not seq.synthetic:
        if not d.is_dir():
            raise DataError(f"{seq.name}: data folder {d} not found (on a Ray cluster real data "
                            "must be at the same path on every node)")
        return d
    if d.is_dir():
        return d
    d.parent.mkdir(parents=True, exist_ok=True)
    tmp = d.parent / f".{d.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    generate_synthetic(seq.scenario, seq.frames, seq.width, seq.height, spec.seed, tmp)
    try:
        os.rename(tmp, d)
    except OSError:
        if not d.is_dir():
            raise
        shutil.rmtree(tmp, ignore_errors=True)  # another worker finished first
    return d


def generate_synthetic(scenario: str, frames: int, width: int, height: int, seed: int, out: Path) -> None:
    """Generate one synthetic sequence with ``mope.synth.generate`` into ``out``: the documented
    options of ``mope synth`` (scenario, frames, width, height, seed, out), quietly."""
    from dataclasses import fields

    from mope.synth.generate import SynthConfig, generate

    quiet = {"progress": False} if "progress" in {f.name for f in fields(SynthConfig)} else {}
    generate(SynthConfig(out=Path(out), scenario=scenario, frames=frames, width=width,
                         height=height, seed=seed, **quiet))
