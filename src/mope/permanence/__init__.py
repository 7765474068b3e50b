"""mope.permanence: the paper's contribution (Motion Permanence), as pure tensor functions plus the
small ``PosteriorState`` that carries the log-odds from frame to frame.

Per frame (paper Algorithm 1): ``measurement`` -> ``PosteriorState.fuse`` (``warp_log_odds`` +
``fuse``) -> ``tracking_weight`` / ``mapping_beta`` -> ``insertion_gate`` + ``skip_insertion`` ->
on keyframes ``gaussian_dynamic_evidence`` -> ``cleanup_candidates`` -> ``decay_opacity``.
"""

from .cleanup import (cleanup_candidates, decay_opacity, dynamic_ratio, gaussian_dynamic_evidence,
                      select_for_decay)
from .config import PermanenceConfig
from .filter import (bounded_logit, bounded_probability, confidence_weight, fuse, insertion_gate,
                     insertion_score, mapping_beta, measurement, posterior_from_log_odds,
                     prior_log_odds, semantic_evidence, skip_insertion, tracking_weight)
from .state import PosteriorState
from .warp import filter_size, scale_intrinsics, warp_log_odds

__all__ = [
    "PermanenceConfig", "PosteriorState",
    "confidence_weight", "semantic_evidence", "measurement", "bounded_probability", "bounded_logit",
    "posterior_from_log_odds", "prior_log_odds", "fuse", "warp_log_odds", "scale_intrinsics",
    "filter_size", "tracking_weight", "mapping_beta", "insertion_score", "insertion_gate",
    "skip_insertion", "gaussian_dynamic_evidence", "dynamic_ratio", "cleanup_candidates",
    "select_for_decay", "decay_opacity",
]
