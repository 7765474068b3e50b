"""mope.slam: the Gaussian map, tracker, keyframes, mapper and the orchestrator ``System`` of the
paper's Algorithm 1, plus ``run_slam`` (``mope run``) and ``mope demo``.

Where each line of Algorithm 1 lives:
  * measurement m_t, warp + fusion, weights, gate, cleanup rules -> mope.permanence
  * beta_t and its training                                      -> mope.uncertainty
  * predict / render / track                                     -> system.ConstantVelocity,
                                                                    gaussians.render_map, tracker
  * keyframe decision and window                                 -> keyframes
  * the window keyframes' joint pose alignment                   -> tracker.align_window
                                                                    (run by mapper)
  * insertion, window optimisation, cleanup, final refinement    -> mapper
  * the per-frame order                                          -> system.System.process
"""

from mope.slam.config import (ABLATION_ROWS, PRESETS, AblationConfig, KeyframeConfig,
                              MappingConfig, SlamConfig, TrackingConfig, apply_overrides,
                              config_from_dict, config_record, config_to_dict, load_config,
                              preset_config)

__all__ = [
    "ABLATION_ROWS", "PRESETS", "AblationConfig", "KeyframeConfig", "MappingConfig",
    "SlamConfig", "TrackingConfig", "apply_overrides", "config_from_dict", "config_record",
    "config_to_dict", "load_config", "preset_config", "System", "FrameResult", "GaussianMap",
    "run_slam",
]


def __getattr__(name):
    # heavy parts load on first use (mope.slam.config stays import-light for the CLI)
    if name in ("System", "FrameResult"):
        from mope.slam import system
        return getattr(system, name)
    if name == "GaussianMap":
        from mope.slam.gaussians import GaussianMap
        return GaussianMap
    if name == "run_slam":
        from mope.slam.api import run_slam
        return run_slam
    raise AttributeError(f"module 'mope.slam' has no attribute {name!r}")
