"""How far the tracker sits from the truth against a map built at the true keyframe poses.

Runs the System on a synthetic sequence (any folder with groundtruth.txt) with every keyframe
stored at its ground-truth pose, so the map holds no pose error of its own. For each tracked
frame it then reports, in mm from the true position:

* ``pred``     the constant-velocity prediction,
* ``tracked``  the tracker's result from that prediction (what the run uses),
* ``from_gt``  the tracker's result when started at the true pose against the map rendered there.

``from_gt`` far from zero means the alignment's optimum itself lies off the truth (the map's
rendering, the resolution, the residual model), not its convergence; ``tracked`` ~ ``from_gt``
means starting closer would not help. docs/decisions.md has the measurements.

    python scripts/tracking_bias.py DATA [--frames 60] [--set mapping.resolution_scale=0.75 ...]

It subclasses ``System`` and overrides two of its steps (``_make_keyframe``, ``_track``), so it
follows them when they change.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> int:
    from mope.slam.api import open_for_slam
    from mope.slam.config import parse_overrides, preset_config
    from mope.slam.gaussians import render_map
    from mope.slam.system import System, _resize

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides, e.g. mapping.resolution_scale=0.75")
    a = ap.parse_args(argv)
    cfg = preset_config("mope", {"semantic.kind": "none", **parse_overrides(a.set)})
    seq = open_for_slam(a.data, cfg)
    frames = [seq[i] for i in range(min(a.frames, len(seq)))]
    if frames[0].pose_c2w is None:
        raise SystemExit(f"{a.data}: no ground truth for frame 0")
    # the run starts at the identity: the truth expressed relative to the first frame
    first_inv = np.linalg.inv(frames[0].pose_c2w)
    truth = {f.index: torch.tensor(first_inv @ f.pose_c2w, dtype=torch.float64) for f in frames}
    rows = []

    class TruthKeyframes(System):
        def _make_keyframe(self, index, pose, *rest):
            return super()._make_keyframe(index, truth[index].to(pose.device), *rest)

        def _track(self, s):
            super()._track(s)
            if s.first or s.state.lost:
                return
            g = truth[self._index]
            c = self.cam.track
            r = render_map(self.map, g.float(), c.K, c.w, c.h, self.backend)
            from_gt = self.tracker.track(s.rgb_t, s.depth_t, _resize(s.weight, c.hw), r.color,
                                         r.depth, r.alpha, c.K, g.float())

            def mm(pose):
                d = torch.linalg.inv(g) @ pose.detach().cpu().to(torch.float64)
                return 1000 * float(d[:3, 3].norm())
            rows.append((self._index, mm(s.pose_pred), mm(s.track.pose_c2w),
                         mm(from_gt.pose_c2w)))

    system = TruthKeyframes(cfg, seq.intrinsics)
    try:
        for f in frames:
            system._index = f.index
            system.process(f)
    finally:
        system.close()
    r = np.array(rows)
    print(f"{a.data}: {len(r)} tracked frames, keyframes at their true poses"
          + (f", {' '.join(a.set)}" if a.set else ""))
    print("error from the true position, mm: pred / tracked / from_gt")
    print(f"  mean {r[:, 1].mean():.2f} / {r[:, 2].mean():.2f} / {r[:, 3].mean():.2f}"
          f"   median {np.median(r[:, 1]):.2f} / {np.median(r[:, 2]):.2f} / "
          f"{np.median(r[:, 3]):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
