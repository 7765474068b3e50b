"""Which pixels get a new Gaussian (``insertion_candidates``): the gate, valid depth, the grid,
and an empty map or a map lying behind the observed surface by more than max(rel D, abs)."""

from __future__ import annotations

import torch

from mope.slam.config import MappingConfig
from mope.slam.mapper import insertion_candidates


def _case(ratio: float, alpha: float = 1.0, **cfg) -> bool:
    """One pixel observed at 2 m, the map rendered at ``ratio`` * 2 m with opacity ``alpha``."""
    depth = torch.full((1, 1), 2.0)
    sel = insertion_candidates(depth, torch.ones(1, 1, dtype=torch.bool),
                               torch.full((1, 1), alpha), torch.full((1, 1), 2.0 * ratio),
                               MappingConfig(**cfg))
    return bool(sel.item())


def test_behind_tolerance_is_relative_with_an_absolute_floor():
    # rel 0.05 of 2 m = 0.10 m, above the 0.05 m floor: behind beyond 2.10 m
    assert not _case(1.04) and _case(1.06)
    # a wider relative tolerance (monocular depth): beyond 2.30 m
    assert not _case(1.14, insert_behind_rel=0.15) and _case(1.16, insert_behind_rel=0.15)
    # the absolute floor wins when it is the larger: 0.4 m -> beyond 2.40 m
    assert not _case(1.19, insert_behind_abs=0.4) and _case(1.21, insert_behind_abs=0.4)
    # a map in front of the observation never triggers insertion
    assert not _case(0.5)


def test_empty_map_gate_depth_and_grid():
    assert _case(1.0, alpha=0.4) and not _case(1.0, alpha=0.6)
    depth = torch.full((4, 4), 2.0)
    depth[0, 0] = 0.0  # no depth: never
    keep = torch.ones(4, 4, dtype=torch.bool)
    keep[1, 1] = False  # gated: never
    empty = torch.zeros(4, 4)
    sel = insertion_candidates(depth, keep, empty, torch.zeros(4, 4), MappingConfig())
    expect = torch.ones(4, 4, dtype=torch.bool)
    expect[0, 0] = expect[1, 1] = False
    assert torch.equal(sel, expect)
    # stride 2: the grid's pixels are (1, 1), (1, 3), (3, 1), (3, 3); (1, 1) is gated
    sel = insertion_candidates(depth, keep, empty, torch.zeros(4, 4),
                               MappingConfig(insert_stride=2))
    assert sel.nonzero().tolist() == [[1, 3], [3, 1], [3, 3]]
