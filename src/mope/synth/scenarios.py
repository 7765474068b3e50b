"""Named scenario presets: who walks where, and when they pause, hide and leave.

Each plan is written in seconds for a nominal, comfortable sequence (walking speeds 1-1.5 m/s,
pauses ~2 s). A sequence shorter than the plan compresses it: every duration is scaled by the same
factor ``k = usable / nominal`` (pauses keep at least ``min_pause_frames`` frames), so the *order*
of events is kept and walking gets faster. A longer sequence keeps the plan's real-time durations
and the room simply stays empty afterwards. The last ``TAIL_FRACTION`` of every sequence is kept
free of people, so that background revealed when people leave is observed (the ghost test).
``linger``'s long stand fills whatever time the rest of its plan leaves ("most of the sequence").

Paths avoid the furniture of :mod:`mope.synth.scene` (coordinates in that room's world frame) and
start / end beyond the camera's field of view; the walls hide anyone who walks out through them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from mope.synth.people import Person, build_schedule

TAIL_FRACTION = 0.1  # final part of each sequence with nobody in the room

# palettes to draw appearance from (RGB in [0, 1])
_SHIRTS = [(0.75, 0.18, 0.15), (0.15, 0.45, 0.75), (0.2, 0.6, 0.3), (0.85, 0.65, 0.1),
           (0.55, 0.25, 0.6), (0.9, 0.45, 0.2)]
_TROUSERS = [(0.12, 0.15, 0.3), (0.25, 0.22, 0.2), (0.1, 0.1, 0.1), (0.35, 0.3, 0.22)]
_SKIN = [(0.92, 0.74, 0.62), (0.78, 0.57, 0.42), (0.55, 0.38, 0.27), (0.4, 0.27, 0.2)]
_HAIR = [(0.1, 0.07, 0.05), (0.35, 0.22, 0.1), (0.7, 0.55, 0.3), (0.25, 0.25, 0.25)]


@dataclass(frozen=True)
class Plan:
    """One person's plan: floor waypoints (K, 2) and ops (see :func:`people.build_schedule`)."""

    path: tuple
    ops: tuple


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    plans: Callable[[np.random.Generator], list[Plan]]
    fill_nominal_s: float = 0.0  # nominal length of a ("pause", None) fill, for the scale factor


def _static(rng):
    return []


def _walk_through(rng):
    v = 1.2 * rng.uniform(0.9, 1.1)
    path = ((-2.3, 1.8), (-0.3, 1.6), (0.0, 0.5), (2.3, 0.3))
    # continuous motion with speed changes, no stop
    return [Plan(path, (("walk", 1, v), ("walk", 2, 0.7 * v), ("walk", 3, 1.2 * v)))]


def _stop_and_go(rng):
    p = 2.0 * rng.uniform(0.9, 1.1)  # two pauses of ~2 s
    path = ((-2.3, 1.35), (-0.9, 1.35), (0.1, 1.0), (0.2, 0.5), (2.3, 0.35))
    return [Plan(path, (("walk", 1, 1.3), ("pause", p), ("walk", 2, 0.9),
                        ("pause", p * rng.uniform(0.9, 1.1)), ("walk", 3, 0.8), ("walk", 4, 1.4)))]


def _crowd(rng):
    # four lanes; the two back lanes (y = 1.67 and 2.08) cross in opposite directions, so the
    # two walkers may brush shoulders for a few frames (the room is small)
    templates = [
        Plan(((-2.3, 1.67), (-0.3, 1.67), (2.3, 1.67)),
             (("gone", 0.0), ("walk", 1, 1.3), ("pause", 1.5), ("walk", 2, 1.1))),
        Plan(((2.3, -0.15), (0.5, -0.15), (-2.3, -0.1)),
             (("gone", 0.8), ("walk", 1, 1.2), ("pause", 1.2), ("walk", 2, 1.4))),
        Plan(((2.3, 2.08), (0.1, 2.08), (0.1, 1.15), (0.15, 0.6), (2.3, 0.5)),
             (("gone", 1.8), ("walk", 1, 1.0), ("pause", 1.8), ("walk", 2, 1.0), ("pause", 0.8),
              ("walk", 3, 1.0), ("walk", 4, 1.3))),
        Plan(((2.3, 0.45), (0.0, 0.45), (-0.4, 1.3), (-2.3, 1.35)),
             (("gone", 3.0), ("walk", 1, 1.2), ("walk", 2, 0.8), ("pause", 1.4), ("walk", 3, 1.2))),
    ]
    n = int(rng.integers(3, 5))
    out = []
    for plan in templates[:n]:
        ops = []
        for op in plan.ops:
            if op[0] == "walk":
                ops.append(("walk", op[1], op[2] * rng.uniform(0.9, 1.1)))
            elif op[0] == "gone":
                ops.append(("gone", max(0.0, op[1] + rng.uniform(-0.3, 0.3))))
            else:
                ops.append((op[0], op[1] * rng.uniform(0.8, 1.2)))
        out.append(Plan(plan.path, tuple(ops)))
    return out


def _reappear(rng):
    # walk behind the tall cabinet, stay hidden there, come out and leave
    path = ((-2.3, 1.75), (1.0, 1.75), (1.9, 1.75), (1.9, 0.55), (-0.3, 0.4), (-0.5, -0.1),
            (-2.3, -0.15))
    return [Plan(path, (("walk", 1, 1.2), ("hidden", 2.5 * rng.uniform(0.9, 1.1)),
                        ("walk", 2, 0.9), ("walk", 3, 1.0), ("walk", 4, 1.2), ("pause", 1.0),
                        ("walk", 5, 1.0), ("walk", 6, 1.4)))]


def _linger(rng):
    # arrives early, stands in front of the textured far wall and sofa, then leaves
    x = rng.uniform(-0.35, -0.05)
    path = ((-2.3, 1.55), (x, 1.55), (0.15, 0.6), (2.3, 0.4))
    return [Plan(path, (("walk", 1, 1.2), ("pause", None), ("walk", 2, 1.0), ("walk", 3, 1.4)))]


SCENARIOS: dict[str, Scenario] = {s.name: s for s in [
    Scenario("static", "an empty room (no people)", _static),
    Scenario("walk_through", "one person crosses the room without stopping, changing speed",
             _walk_through),
    Scenario("stop_and_go", "one person walks, pauses ~2 s twice, then leaves", _stop_and_go),
    Scenario("crowd", "3-4 people on different paths with staggered pauses", _crowd),
    Scenario("reappear", "a person hides behind the tall cabinet, comes out and leaves", _reappear),
    Scenario("linger", "a person stands still for most of the sequence, then leaves", _linger,
             fill_nominal_s=8.0),
]}


def _nominal_duration(plan: Plan) -> float:
    path = np.asarray(plan.path, np.float64)
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    t, s = 0.0, 0.0
    for op in plan.ops:
        if op[0] == "walk":
            t += abs(cum[op[1]] - s) / op[2]
            s = cum[op[1]]
        elif op[1] is not None:
            t += op[1]
    return t


def build_people(name: str, rng: np.random.Generator, frames: int, fps: float,
                 min_pause_frames: int = 4, sway_m: float = 0.003) -> tuple[list[Person], float]:
    """The people of scenario ``name`` scheduled on ``frames`` frames at ``fps``.

    Returns (people, time_scale k) where k <= 1 is the compression applied to the plans.
    """
    if name not in SCENARIOS:
        raise ValueError(f"scenario: unknown {name!r}; choose one of {sorted(SCENARIOS)}")
    sc = SCENARIOS[name]
    plans = sc.plans(rng)
    usable = max((frames - 1) / fps * (1.0 - TAIL_FRACTION), 1.0 / fps)
    nominal = max([_nominal_duration(p) + sc.fill_nominal_s for p in plans], default=1.0)
    k = min(1.0, usable / nominal)
    people = []
    for i, plan in enumerate(plans):
        path = np.asarray(plan.path, np.float64)
        fill = max(usable - k * _nominal_duration(plan), k * sc.fill_nominal_s)
        segs = build_schedule(list(plan.ops), path, fps, frames, k, fill, min_pause_frames)
        people.append(Person(
            pid=i, path=path, segments=segs, height=float(rng.uniform(1.62, 1.88)),
            shirt=_SHIRTS[int(rng.integers(len(_SHIRTS)))],
            trousers=_TROUSERS[int(rng.integers(len(_TROUSERS)))],
            skin_tone=_SKIN[int(rng.integers(len(_SKIN)))],
            hair=_HAIR[int(rng.integers(len(_HAIR)))], sway_m=sway_m, fps=fps))
    return people, k
