"""The orchestrator: one call of ``System.process`` is one iteration of the paper's Algorithm 1,
one named step per line:

    _read             the frame (depth made metric first by _monocular_depth when configured)
    _predict          pose (constant velocity), the map rendered there
    _uncertainty      beta_t (uncertainty model), the person prior (d_sem, M_sem)
    _fuse             m_t; warp + fuse at the predicted pose; tracking weight (1 - p_t) w_t
    _track            align to the render (or: first frame, no valid depth, retry from the
                      last pose)
    _refuse           re-fuse with the tracked pose, commit the posterior
    _decide_keyframe  keyframes.decide_keyframe
    _map              exposure compensation, uncertainty training, keyframe creation, mapping,
                      heap trim

Each step is timed into one stage of ``FrameResult.timings`` (``_stage``).
"""

from __future__ import annotations

import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from mope._native import trim_heap
from mope.data import DataError, Frame, Intrinsics
from mope.depth import make_depth_source
from mope.errors import ConfigError
from mope.permanence import (PosteriorState, measurement, semantic_evidence, tracking_weight)
from mope.slam.config import SlamConfig, mapping_settings, tracking_settings
from mope.render import RenderOutput
from mope.slam.gaussians import EmptyRender, GaussianMap, render_map
from mope.slam.keyframes import Keyframe, KeyframeDecision, KeyframeManager, decide_keyframe
from mope.slam.mapper import Mapper
from mope.slam.prefetch import Prefetch, lower_priority, thread_ids
from mope.slam.tracker import KeyframeReference, Tracker, TrackingState, TrackResult, to_gray

STAGES = ("depth", "uncertainty", "filter", "tracking", "mapping", "total")


def pick_device(name: str) -> torch.device:
    """auto -> cuda when available, else cpu; cuda without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("config: device is 'cuda' but torch.cuda.is_available() is False")
    return torch.device(name)


@dataclass
class FrameResult:
    index: int
    pose_c2w: np.ndarray
    """(4,4) float64 estimated camera-to-world pose."""
    p: Tensor
    """(H,W) dynamic posterior p_t."""
    beta: Tensor
    """(H,W) uncertainty beta_t."""
    lost: bool
    is_keyframe: bool
    timings: dict = field(default_factory=dict)
    """ms per stage (depth, uncertainty, filter, tracking, mapping, total)."""
    info: dict = field(default_factory=dict)


class ConstantVelocity:
    """Pose prediction T_t = T_{t-1} (T_{t-2}^-1 T_{t-1}) (identity before two poses exist).

    Only reliably tracked poses move it. A lost frame drops the velocity and the prediction
    stays at the last tracked pose: extrapolating an untracked pose compounds -- each lost frame
    moves the prediction further from where the map can be rendered, until nothing overlaps. The
    first tracked frame after a loss starts again from zero velocity (its displacement spans
    several frames)."""

    def __init__(self) -> None:
        self.prev: Tensor | None = None
        self.last: Tensor | None = None
        self._after_loss = False

    def predict(self) -> Tensor:
        if self.last is None:
            return torch.eye(4, dtype=torch.float64)
        if self.prev is None:
            return self.last.clone()
        return self.last @ (torch.linalg.inv(self.prev) @ self.last)

    def update(self, pose: Tensor, tracked: bool = True) -> None:
        if not tracked:
            self.prev = None
            self._after_loss = True
            return
        pose = pose.detach().to(torch.float64).cpu().clone()
        self.prev = None if self._after_loss else self.last
        self.last = pose
        self._after_loss = False

    def state_dict(self) -> dict:
        return {"prev": self.prev, "last": self.last, "after_loss": self._after_loss}

    def load_state_dict(self, d: dict) -> None:
        self.prev, self.last = d["prev"], d["last"]
        self._after_loss = bool(d["after_loss"])


MIN_SCALED_PX = 8  # smallest mapping / tracking image side: a dense alignment needs pixels


def _resize(x: Tensor, hw: tuple[int, int]) -> Tensor:
    """Area-resize (H,W) or (H,W,C) to hw."""
    if tuple(x.shape[:2]) == tuple(hw):
        return x
    t = x[None, None] if x.dim() == 2 else x.permute(2, 0, 1)[None]
    y = F.interpolate(t.float(), size=hw, mode="area")[0]
    return y[0] if x.dim() == 2 else y.permute(1, 2, 0)


def _upsample(x: Tensor, hw: tuple[int, int]) -> Tensor:
    """Bilinear resize of an (h,w) map to hw (identity when the size already matches)."""
    if tuple(x.shape) == tuple(hw):
        return x
    return F.interpolate(x[None, None].float(), size=hw, mode="bilinear",
                         align_corners=False)[0, 0]


def to_map_brightness(rgb: Tensor, exposure: tuple[float, float]) -> Tensor:
    """The frame in the map's brightness: a I + b with the tracker's affine exposure (a, b),
    which maps the frame's intensities onto the rendered map's. (H,W,3) -> (H,W,3). Keyframes
    are stored this way, so the map holds one radiance and not each keyframe's exposure."""
    a, b = exposure
    return rgb if (a, b) == (1.0, 0.0) else rgb * a + b


def _resize_depth(d: Tensor, hw: tuple[int, int]) -> Tensor:
    """Area-resize a depth map averaging only valid (> 0) pixels."""
    if tuple(d.shape) == tuple(hw):
        return d
    v = (d > 0).float()
    s = _resize(d * v, hw)
    n = _resize(v, hw)
    return torch.where(n > 0.5, s / n.clamp_min(1e-6), torch.zeros_like(s))


def _resized(rgb: Tensor, depth: Tensor, hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """rgb (H,W,3) and depth (H,W) area-resized to hw (depth over its valid pixels)."""
    return _resize(rgb, hw), _resize_depth(depth, hw)


def keyframe_reference(kf: Keyframe, pose_ref: Tensor, hw: tuple[int, int],
                       tau_ins: float) -> KeyframeReference:
    """A keyframe as a further reference of the tracker at resolution hw: its image, its depth
    where its posterior p is below tau_ins (the pixels the map could have taken from it), and
    the transform from the render at pose_ref (4,4) c2w to the keyframe's camera."""
    rgb, depth = (kf.rgb, kf.depth) if tuple(kf.depth.shape) == tuple(hw) else \
        _resized(kf.rgb, kf.depth, hw)
    valid = (depth > 0) & (_resize(kf.p, hw) < tau_ins)
    ref_to_kf = torch.linalg.inv(kf.pose_c2w.to(torch.float64)) @ pose_ref.to(torch.float64)
    return KeyframeReference(to_gray(rgb), depth, valid, ref_to_kf.to(depth.device), kf.index)


@dataclass(frozen=True)
class Camera:
    """One image resolution: size (h, w) and the (3,3) float32 intrinsics K for it."""

    hw: tuple[int, int]
    K: Tensor

    @property
    def h(self) -> int:
        return self.hw[0]

    @property
    def w(self) -> int:
        return self.hw[1]


@dataclass(frozen=True)
class Resolutions:
    """The three resolutions of a run: the input, tracking and mapping (keyframes, map)."""

    input: Camera
    track: Camera
    map: Camera


@dataclass
class _FrameState:
    """One frame's values as the steps of ``System.process`` fill them in. Image-sized tensors
    are at input resolution (H,W) unless named ``_t`` (tracking) or ``_map`` (mapping)."""

    first: bool
    """The map is empty (the first frame with depth starts it)."""
    pose_pred: Tensor
    """(4,4) constant-velocity prediction."""
    render: RenderOutput | EmptyRender
    """The map rendered at ``pose_pred`` at tracking resolution."""
    rgb: Tensor | None = None
    depth: Tensor | None = None
    """(H,W) D_t, 0 = invalid."""
    rgb_t: Tensor | None = None
    depth_t: Tensor | None = None
    feats: Tensor | None = None
    """Uncertainty features of the frame."""
    beta: Tensor | None = None
    d_sem: Tensor | None = None
    m_sem: Tensor | None = None
    """(H,W) bool person mask, or None (prior off or not run on this frame)."""
    person_fraction: float | None = None
    """The share of the frame the person prior's mask covers (before the motion gate), or None."""
    m: Tensor | None = None
    w: Tensor | None = None
    weight: Tensor | None = None
    """(H,W) tracking weight (1 - p_t) w_t with p_t fused at the prediction."""
    track: TrackResult | None = None
    state: TrackingState | None = None
    pose: Tensor | None = None
    """(4,4) tracked pose; after mapping the keyframe's (refined) pose."""
    p: Tensor | None = None
    """(H,W) committed posterior p_t (re-fused at the tracked pose)."""
    overlap: float = 0.0
    keyframe: KeyframeDecision | None = None
    map_info: dict = field(default_factory=dict)


class System:
    """MoPe SLAM (or the memoryless baseline) on one sequence."""

    def __init__(self, cfg: SlamConfig, intrinsics: Intrinsics,
                 device: torch.device | str | None = None) -> None:
        from mope.uncertainty import (UncertaintyModel, make_extractor, make_semantic_prior)

        self.cfg = cfg
        self.device = torch.device(device) if device is not None else pick_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.intr = intrinsics
        s = cfg.mapping.resolution_scale
        cam_map = self._scaled_camera(s, "mapping.resolution_scale")
        st = s if cfg.tracking.resolution_scale is None else cfg.tracking.resolution_scale
        self.cam = Resolutions(
            input=Camera((intrinsics.height, intrinsics.width),
                         torch.tensor(intrinsics.K, dtype=torch.float32, device=self.device)),
            track=self._scaled_camera(st, "tracking.resolution_scale"), map=cam_map)
        self.backend = cfg.render_backend
        self.map = GaussianMap(self.device)
        self.extractor = make_extractor(cfg.uncertainty, self.device)
        self.uncertainty = UncertaintyModel(cfg.uncertainty, self.device)
        use_sem = cfg.ablation.semantic_prior and cfg.semantic.kind != "none"
        before = thread_ids()
        self.semantic = (make_semantic_prior(cfg.semantic.kind, cfg.semantic.folder,
                                             cfg=cfg.semantic) if use_sem else None)
        if cfg.semantic.prefetch_frames > 0:  # the segmenter's own threads (MediaPipe starts its
            # graph executors here) do the worker's computing: they yield to mapping as it does
            lower_priority(thread_ids() - before, cfg.semantic.prior_nice)
        self.posterior = PosteriorState(cfg.permanence, self.cam.input.K, self.cam.input.h,
                                        self.cam.input.w, self.device)
        self.motion = ConstantVelocity()
        tracking = tracking_settings(cfg)  # monocular depth: the mono.tracking_* weights
        self.tracker = Tracker(tracking)
        self.keyframes = KeyframeManager(cfg.keyframes)
        self.mapper = Mapper(self.map, self.uncertainty, self.cam.map.K, self.cam.map.w,
                             self.cam.map.h, mapping_settings(cfg), cfg.permanence, cfg.ablation,
                             self.backend, cfg.seed, tracking)
        self.frames = 0
        self.lost_frames = 0
        # frames the person prior ran on / marked someone on (before the motion gate): a prior
        # that never marks anyone (e.g. its pose check finds no one) is then visible in metrics
        self.prior_frames = {"ran": 0, "marked": 0}
        self.deferred_in_a_row = 0  # suspect frames in a row not made keyframes (defer_suspect)
        self.totals = {k: 0.0 for k in STAGES}
        self.cpu_ms = 0.0  # process CPU time (all threads) spent inside process(), summed
        self._sync = self.device.type == "cuda"
        self._ms: dict[str, float] = {k: 0.0 for k in STAGES}  # this frame's stage times
        self.prefetch: Prefetch | None = None  # made at the first frame it is used for
        # monocular depth (mope.depth): metric D_t from a network or a relative prior, or None
        before = thread_ids()
        self.depth_source = make_depth_source(cfg, self.device)
        if self._network_depth and cfg.semantic.prefetch_frames > 0:  # onnxruntime's intra-op
            # threads, started with the session, compute the worker's jobs too: they yield alike
            lower_priority(thread_ids() - before, cfg.semantic.prior_nice)
        self._warm_up_kernels()

    def _scaled_camera(self, s: float, name: str) -> Camera:
        """The input camera scaled by s (rounded size; K with the exact scale factors of the
        rounded size, pixel-centre convention). ``name``: the config field, for the error when
        s is out of (0, 1] or leaves fewer than MIN_SCALED_PX pixels a side."""
        W, H = self.intr.width, self.intr.height
        if not (0.0 < s <= 1.0):
            raise ConfigError(f"config: {name} must be in (0, 1], got {s}")
        if min(W * s, H * s) < MIN_SCALED_PX:
            raise ConfigError(f"config: {name} = {s} scales the {W}x{H} input below "
                              f"{MIN_SCALED_PX} pixels a side")
        mi = self.intr.scaled(s, s)
        K = torch.tensor(self.intr.scaled(mi.width / W, mi.height / H).K,
                         dtype=torch.float32, device=self.device)
        return Camera((mi.height, mi.width), K)

    def _warm_up_kernels(self) -> None:
        """Build or load the C++ CPU kernels now, so a first build (~30 s each, then cached on
        disk) is not timed as a stage of frame 0. Where no compiler exists the parts fall back
        (the warp to its torch path, with a warning) or fail with their own clear error later."""
        if self.device.type != "cpu":
            return
        from mope.permanence import warp as _warp
        from mope.render import _cpu as _raster

        if self.backend in ("auto", "cpu"):
            try:
                _raster.load_extension()
            except RuntimeError:
                pass  # rasterize() raises the same error with its own message at first use
        if not self.cfg.permanence.memoryless and self.cfg.permanence.warp_backend in ("auto", "cpu"):
            try:
                _warp.load_kernel()
            except RuntimeError:
                pass  # "auto" falls back to the torch path; "cpu" raises at first use

    # ------------------------------------------------------------------ per frame
    def process(self, frame: Frame, upcoming=()) -> FrameResult:
        """One iteration of Algorithm 1. ``upcoming``: the frames that follow, in order, as far
        as the caller has read them (``run_slam`` reads ``reads_ahead`` frames ahead); their
        person prior and depth network output are computed while this frame's keyframe is
        mapped. An error stops the prefetch worker (its queued jobs are dropped) and is raised."""
        try:
            return self._process(frame, upcoming)
        except BaseException:
            self._stop_prefetch()
            raise

    def _process(self, frame: Frame, upcoming) -> FrameResult:
        self._ms = {k: 0.0 for k in STAGES}
        if self._sync:
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        with torch.no_grad():
            with self._stage("tracking"):
                self._queue_ahead(upcoming)
                s = self._predict()
            if self.depth_source is not None:
                with self._stage("depth"):
                    frame = self._monocular_depth(frame, s)
            with self._stage("tracking"):
                s.rgb, s.depth = self._read(frame)
                s.rgb_t, s.depth_t = _resized(s.rgb, s.depth, self.cam.track.hw)
            with self._stage("uncertainty"):
                self._uncertainty(frame, s)
            with self._stage("filter"):
                self._fuse(s)
            with self._stage("tracking"):
                self._track(s)
            with self._stage("filter"):
                self._refuse(s)
            with self._stage("uncertainty"):  # with the training in _map: the small steps
                self._decide_keyframe(frame.index, s)  # between tracking and mapping count here
        self._map(frame.index, s)
        self.motion.update(s.pose, tracked=not s.state.lost)
        return self._result(frame.index, s, t0, c0)

    @contextmanager
    def _stage(self, name: str):
        """Add the wall time of the block (ms) to this frame's stage ``name``. On a GPU the
        queued kernels are waited for at both ends, so a stage holds its own work."""
        if self._sync:
            torch.cuda.synchronize()
        t = time.perf_counter()
        yield
        if self._sync:
            torch.cuda.synchronize()
        self._ms[name] += (time.perf_counter() - t) * 1000

    def _read(self, frame: Frame) -> tuple[Tensor, Tensor]:
        """The frame's rgb (H,W,3) and depth (H,W) (0 where invalid) on the device."""
        H, W = self.cam.input.hw
        if frame.depth is None:
            raise DataError(f"frame {frame.index}: no depth prior (sensor depth or a depth-prior "
                            f"folder is required)")
        if frame.rgb.shape[:2] != (H, W):
            raise DataError(f"frame {frame.index}: image {frame.rgb.shape[1]}x"
                            f"{frame.rgb.shape[0]} != intrinsics {W}x{H}")
        rgb = torch.from_numpy(np.ascontiguousarray(frame.rgb, dtype=np.float32)).to(self.device)
        d = torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32)).to(self.device)
        d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))
        return rgb, d

    def _predict(self) -> _FrameState:
        """The constant-velocity pose and the map rendered there, at tracking resolution."""
        first = len(self.map) == 0
        pose_pred = self.motion.predict().to(self.device)
        c = self.cam.track
        render = render_map(self.map, pose_pred, c.K, c.w, c.h, self.backend)
        return _FrameState(first=first, pose_pred=pose_pred, render=render)

    def _monocular_depth(self, frame: Frame, s: _FrameState) -> Frame:
        """The frame with metric D_t from mope.depth, aligned to the render at the prediction
        (before anything reads depth). With a network its output may come from the prefetch
        worker; the ``depth`` stage then still counts the inference (its wall time on the
        worker) besides the alignment, so it holds the network's cost per frame either way."""
        if not self._network_depth:
            return self.depth_source.metric_frame(frame, s.render, self.posterior)
        if self.prefetch is not None:
            r = self.prefetch.take("depth", self.frames, frame)
            pred, ms, how = r.value, r.ms, r.how
        else:
            t = time.perf_counter()
            pred = self.depth_source.prediction(frame)
            ms, how = (time.perf_counter() - t) * 1000, "in_line"
        if how == "ahead":  # computed outside this frame's span (in an earlier frame's mapping)
            self._ms["depth"] += ms
        return self.depth_source.metric_frame(frame, s.render, self.posterior, prediction=pred,
                                              network_ms=ms, ran=how)

    def _uncertainty(self, frame: Frame, s: _FrameState) -> None:
        """beta_t from the uncertainty model; d_sem, M_sem from the person prior."""
        s.feats = self.extractor(s.rgb)
        s.beta = self.uncertainty.predict(s.feats, self.cam.input.hw)
        s.d_sem, s.m_sem = self._semantic(frame)
        s.person_fraction = None if s.m_sem is None else float(s.m_sem.float().mean())
        if s.person_fraction is not None:
            self.prior_frames["ran"] += 1
            self.prior_frames["marked"] += int(s.person_fraction > 0)
        if s.d_sem is not None and self.cfg.permanence.semantic_needs_motion:
            moved = self.posterior.motion_history(s.depth, s.pose_pred)  # a poster never moved
            s.d_sem, s.m_sem = s.d_sem * moved, s.m_sem & moved

    def _fuse(self, s: _FrameState) -> None:
        """m_t; the posterior warped and fused at the predicted pose; the tracking weight."""
        pc = self.cfg.permanence
        support = (_upsample(s.render.alpha, self.cam.input.hw) > pc.unc_support_alpha
                   if pc.unc_support_alpha > 0 and not s.first else None)
        s.m, s.w = measurement(s.beta, s.d_sem, pc.w_min, support)
        p_pred = self.posterior.fuse(s.m, s.depth, s.pose_pred)
        s.weight = tracking_weight(p_pred, s.w)

    def _track(self, s: _FrameState) -> None:
        """The pose: aligned to the render at the prediction (retried from the last pose when
        the residual is high or the pose far from the prediction), or the prediction for the
        first frame and a frame without depth."""
        if not bool(((s.depth > 0) & (s.depth <= self.cfg.tracking.depth_max)).any()):
            # nothing to track or map with (no depth within the working range): a lost
            # frame, also as the first one (the map starts at the next frame with depth)
            s.track = TrackResult(s.pose_pred.to(torch.float64), True, "no valid depth", 0.0,
                                  0.0, (1.0, 0.0), 0)
            s.state = TrackingState.NO_DEPTH
        elif s.first:
            s.track = TrackResult(s.pose_pred.to(torch.float64), False, "first frame", 0.0, 1.0,
                                  (1.0, 0.0), 0)
            s.state = TrackingState.FIRST
        else:
            c, r = self.cam.track, s.render
            weight_t = _resize(s.weight, c.hw)
            track = self.tracker.track(s.rgb_t, s.depth_t, weight_t, r.color, r.depth, r.alpha,
                                       c.K, s.pose_pred, self._keyframe_references(s.pose_pred))
            if (track.high_residual or track.far_from_prediction) and \
                    self.motion.last is not None:
                track = self._retry_from_last_pose(s.rgb_t, s.depth_t, weight_t, track)
            self.tracker.commit(track)
            s.track = track
            s.state = (TrackingState.LOST if track.lost else
                       TrackingState.SUSPECT if track.high_residual else TrackingState.OK)
        s.pose = s.track.pose_c2w.to(self.device)

    def _refuse(self, s: _FrameState) -> None:
        """p_t: the measurement fused again with the tracked pose, and committed."""
        s.p = self.posterior.fuse(s.m, s.depth, s.pose)
        self.posterior.commit()

    def _decide_keyframe(self, index: int, s: _FrameState) -> None:
        """The map overlap and ``keyframes.decide_keyframe``; keeps its deferral count."""
        # map overlap over the pixels that could be mapped (depth holes never fill)
        valid = s.depth_t > 0
        s.overlap = 0.0 if s.first or not bool(valid.any()) else \
            float((s.render.alpha[valid] > 0.5).float().mean())
        last = self.keyframes.last
        s.keyframe = decide_keyframe(
            None if last is None else last.index, None if last is None else last.pose_c2w,
            index, s.pose, s.overlap, s.state.lost, s.state is TrackingState.SUSPECT,
            self.deferred_in_a_row, self.cfg.keyframes)
        self.deferred_in_a_row = s.keyframe.deferred_in_a_row

    def _map(self, index: int, s: _FrameState) -> None:
        """The frame at mapping resolution in the map's brightness trains the uncertainty model
        (tracked frames); a keyframe is stored and mapped, its pose refined in the window."""
        cfg = self.cfg
        with self._stage("uncertainty"):
            rgb_map, depth_map = (s.rgb_t, s.depth_t) if self.cam.map.hw == self.cam.track.hw \
                else _resized(s.rgb, s.depth, self.cam.map.hw)
            if cfg.mapping.exposure_compensation and not s.state.lost:
                rgb_map = to_map_brightness(rgb_map, s.track.exposure)
            if not s.first and not s.state.lost:
                self.mapper.train_uncertainty(s.feats, s.pose, rgb_map, depth_map)
        with self._stage("mapping"):
            if s.keyframe.is_keyframe:
                kf = self._make_keyframe(index, s.pose, rgb_map, depth_map, s.p, s.beta, s.feats,
                                         s.m_sem)
                self.keyframes.add(kf)
                with self.prefetch.open() if self.prefetch is not None else nullcontext():
                    s.map_info = self.mapper.map_keyframe(kf, self.keyframes.window(),
                                                          self.keyframes.evidence_set())
                s.pose = kf.pose_c2w.to(self.device)  # refined with the window (pose_refine)
                if cfg.trim_heap_every > 0 and \
                        self.mapper.num_keyframes_mapped % cfg.trim_heap_every == 0:
                    trim_heap()  # keeps the RSS from growing with the run (allocator fragmentation)
            if self.prefetch is not None:
                self.prefetch.settle()  # a prior call in flight ends inside the timed span

    def _result(self, index: int, s: _FrameState, t0: float, c0: float) -> FrameResult:
        """Close the frame's timing and counters; its FrameResult."""
        self._ms["total"] = (time.perf_counter() - t0) * 1000
        self.cpu_ms += (time.process_time() - c0) * 1000
        self.frames += 1
        self.lost_frames += int(s.state.lost)
        for k in STAGES:
            self.totals[k] += self._ms[k]
        t = s.track
        info = {"state": s.state.value, "track_reason": t.reason, "residual": t.residual,
                "valid_fraction": t.valid_fraction, "iterations": t.iterations,
                "exposure": t.exposure, "jump_t_m": t.info.get("jump_t"),
                "jump_r_deg": t.info.get("jump_r_deg"), "keyframe_reason": s.keyframe.text,
                "overlap": s.overlap, "num_gaussians": len(self.map),
                "person_fraction": s.person_fraction, **s.map_info}
        if self.depth_source is not None and self.depth_source.history and \
                self.depth_source.history[-1]["frame"] == index:
            info["depth_alignment"] = self.depth_source.history[-1]
        return FrameResult(index, s.pose.detach().cpu().numpy().astype(np.float64), s.p, s.beta,
                           s.state.lost, s.keyframe.is_keyframe, dict(self._ms), info)

    def _wants_prior(self, count: int) -> bool:
        return self.semantic is not None and count % self.cfg.semantic.every == 0

    @property
    def _network_depth(self) -> bool:
        return self.depth_source is not None and self.depth_source.network is not None

    @property
    def reads_ahead(self) -> int:
        """How many upcoming frames ``process`` uses (``run_slam`` reads that many ahead):
        ``semantic.prefetch_frames`` when the person prior or a depth network runs, else 0."""
        if self.semantic is None and not self._network_depth:
            return 0
        return self.cfg.semantic.prefetch_frames

    def _prefetcher(self) -> Prefetch:
        if self.prefetch is None:
            tasks = {}
            if self._network_depth:
                tasks["depth"] = self.depth_source.prediction
            if self.semantic is not None:
                sem = self.semantic
                tasks["prior"] = lambda f: sem.person_probability(f.rgb, frame_index=f.index)
            self.prefetch = Prefetch(tasks, self.cfg.semantic.prior_nice)
        return self.prefetch

    def _queue_ahead(self, upcoming) -> None:
        """Queue the depth network and the person prior of the frames after this one
        (``reads_ahead``), per frame in the order ``process`` takes them: depth, then prior."""
        n = self.reads_ahead
        if n <= 0:
            return
        for j, f in enumerate(list(upcoming)[:n]):
            count = self.frames + 1 + j
            if self._network_depth:
                self._prefetcher().submit("depth", count, f)
            if self._wants_prior(count):
                self._prefetcher().submit("prior", count, f)

    def _semantic(self, frame: Frame) -> tuple[Tensor | None, Tensor | None]:
        """(d_sem, M_sem) from the person prior, or (None, None) when it is off."""
        if not self._wants_prior(self.frames):
            return None, None
        from mope.uncertainty import person_mask

        q = self.prefetch.take("prior", self.frames, frame).value if self.prefetch is not None \
            else self.semantic.person_probability(frame.rgb, frame_index=frame.index)
        q = torch.as_tensor(q, dtype=torch.float32, device=self.device)
        pc = self.cfg.permanence
        return (semantic_evidence(q, pc.sem_floor, pc.sem_threshold),
                person_mask(q, self.cfg.semantic.mask_threshold))

    def _keyframe_references(self, pose_ref: Tensor) -> list[KeyframeReference]:
        """The last ``tracking.keyframe_count`` keyframes as the tracker's further references
        (``tracking.keyframe_weight``): their images, their depth where their posterior says
        static, at the tracking resolution; none when the term is off."""
        tc = self.tracker.cfg
        # the tracker's one (a, b) maps the frame onto every reference, so the keyframes must
        # hold the map's brightness (stored exposure-compensated)
        if tc.keyframe_weight <= 0 or not self.cfg.mapping.exposure_compensation:
            return []
        return [keyframe_reference(kf, pose_ref, self.cam.track.hw, self.cfg.permanence.tau_ins)
                for kf in self.keyframes.recent(tc.keyframe_count)]

    def _retry_from_last_pose(self, rgb: Tensor, depth: Tensor, weight: Tensor,
                              first: TrackResult) -> TrackResult:
        """Divergence check by a second hypothesis: align again from the last pose (zero motion
        instead of constant velocity) and keep the lower residual. The weight stays the one
        fused at the prediction (re-fusing costs more than it changes). All inputs at the
        tracking resolution."""
        last = self.motion.last.to(self.device)
        c = self.cam.track
        r = render_map(self.map, last, c.K, c.w, c.h, self.backend)
        second = self.tracker.track(rgb, depth, weight, r.color, r.depth, r.alpha, c.K, last,
                                    self._keyframe_references(last))
        if not second.lost and second.residual < first.residual:
            second.reason = f"retried from the last pose ({first.reason})"
            return second
        return first

    def _make_keyframe(self, index, pose, rgb_map, depth_map, p, beta, feats, m_sem) -> Keyframe:
        """rgb_map, depth_map already at mapping resolution; p, beta, m_sem at input resolution."""
        hw = self.cam.map.hw
        return Keyframe(index=index, pose_c2w=pose.to(torch.float64).clone(),
                        rgb=rgb_map.contiguous(), depth=depth_map,
                        p=_resize(p, hw), beta=_resize(beta, hw), feats=feats,
                        m_sem=None if m_sem is None else _resize(m_sem.float(), hw) > 0.5)

    def finish(self) -> dict:
        """Global refinement over all keyframes (poses fixed) and the final cleanup."""
        t0 = time.perf_counter()
        info = self.mapper.refine(self.keyframes.keyframes, self.keyframes.evidence_set())
        info["ms"] = (time.perf_counter() - t0) * 1000
        self.close()
        return info

    def _stop_prefetch(self) -> None:
        if self.prefetch is not None:
            self.prefetch.shutdown()
            self.prefetch = None

    def close(self) -> None:
        """Stop the prefetch worker thread and close the prior (idempotent; ``finish`` calls it,
        ``run_slam`` also on failure)."""
        self._stop_prefetch()
        if self.semantic is not None:
            self.semantic.close()

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self, keyframes_from: int = 0) -> dict:
        """Everything that carries over from one frame to the next (``mope.slam.checkpoint``),
        as CPU tensors and plain values; between frames only. The keyframes before
        ``keyframes_from`` are left out (a checkpoint writes those once, apart). It holds the
        live tensors on CPU: write it (torch.save) before the next frame. The person
        prior is not in it: the folder prior keeps no state, MediaPipe's tracking state cannot
        be saved (a resumed run with it is not bit-identical)."""
        from mope.slam.checkpoint import (depth_source_state, map_state, mapper_state,
                                          rng_state)

        return {"frames": self.frames, "lost_frames": self.lost_frames,
                "prior_frames": dict(self.prior_frames),
                "deferred_in_a_row": self.deferred_in_a_row, "totals": dict(self.totals),
                "cpu_ms": self.cpu_ms, "map": map_state(self.map),
                "mapper": mapper_state(self.mapper), "posterior": self.posterior.state_dict(),
                "keyframes": self.keyframes.state_dict(keyframes_from),
                "tracker": self.tracker.state_dict(), "motion": self.motion.state_dict(),
                "uncertainty": self.uncertainty.state_dict(),
                "depth_source": depth_source_state(self.depth_source),
                "rng": rng_state(self.device)}

    def load_state_dict(self, d: dict, keyframes_before: list[dict] = ()) -> None:
        """Restore ``state_dict(keyframes_from)`` into a System made with the same config and
        camera; ``keyframes_before``: the keyframes it left out (``keyframe_state`` dicts)."""
        from mope.slam.checkpoint import (load_depth_source_state, load_map_state,
                                          load_mapper_state, set_rng_state)

        dev = self.device
        self.frames, self.lost_frames = int(d["frames"]), int(d["lost_frames"])
        self.prior_frames = {k: int(v) for k, v in d.get("prior_frames", self.prior_frames).items()}
        self.deferred_in_a_row = int(d["deferred_in_a_row"])
        self.totals = {k: float(d["totals"].get(k, 0.0)) for k in STAGES}
        self.cpu_ms = float(d["cpu_ms"])
        load_map_state(self.map, d["map"])
        load_mapper_state(self.mapper, d["mapper"])
        self.posterior.load_state_dict(d["posterior"])
        self.keyframes.load_state_dict(d["keyframes"], keyframes_before, dev)
        self.tracker.load_state_dict(d["tracker"])
        self.motion.load_state_dict(d["motion"])
        self.uncertainty.load_state_dict(d["uncertainty"])
        load_depth_source_state(self.depth_source, d["depth_source"])
        set_rng_state(d["rng"])

    # ------------------------------------------------------------------ helpers for outputs
    def render(self, pose_c2w, full_resolution: bool = True):
        """Render the current map (no grad) at a pose (4,4) at input (or mapping) resolution."""
        pose = torch.as_tensor(np.asarray(pose_c2w), dtype=torch.float64, device=self.device)
        with torch.no_grad():
            c = self.cam.input if full_resolution else self.cam.map
            return render_map(self.map, pose, c.K, c.w, c.h, self.backend)
