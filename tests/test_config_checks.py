"""Every config field is range-checked by one helper: NaN / inf refused by field name, counts
bounded, the same checks for files, overrides and flags."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from mope.depth.config import MonoDepthConfig
from mope.errors import ConfigError
from mope.permanence.config import PermanenceConfig
from mope.slam.config import (AblationConfig, KeyframeConfig, MappingConfig, SlamConfig,
                              TrackingConfig, apply_overrides, load_config)
from mope.uncertainty.config import SemanticConfig, UncertaintyConfig

SECTIONS = {"tracking": TrackingConfig, "keyframes": KeyframeConfig, "mapping": MappingConfig,
            "permanence": PermanenceConfig, "uncertainty": UncertaintyConfig,
            "semantic": SemanticConfig, "ablation": AblationConfig, "mono": MonoDepthConfig}


def _numeric_fields():
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            v = getattr(cls(), f.name)
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                yield section, f.name, v


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_every_numeric_field_refuses_nan_and_inf_by_name(bad):
    n = 0
    for section, name, _ in _numeric_fields():
        with pytest.raises(ConfigError, match=rf"{section}\.{name} must be"):
            apply_overrides(SlamConfig(), {f"{section}.{name}": bad})
        n += 1
    assert n > 80  # every section's numbers were tried


def test_the_defaults_pass_and_every_field_has_a_rule():
    SlamConfig()  # a field without a rule raises TypeError in check_fields
    for cls in SECTIONS.values():
        cls()


@pytest.mark.parametrize("key,value", [
    ("mapping.iterations", 10001), ("mapping.first_iterations", -1), ("keyframes.window", 0),
    ("mapping.densify_every", 0), ("mapping.cleanup_every", 0), ("mapping.insert_stride", 0),
    ("mapping.max_gaussians", 0), ("keyframes.max_interval", 0), ("mapping.lr_means", 0.0),
    ("mapping.lr_colors", -1e-3), ("mapping.color_depth_mix", 1.5), ("mapping.ssim_weight", -0.1),
    ("uncertainty.lr", 0.0), ("uncertainty.dropout", 1.0), ("permanence.tau_ins", 0.0),
    ("semantic.every", 0), ("tracking.iterations", [5, 20000]), ("stride", 0),
    ("eval_every", 0), ("resize", [0, 10]), ("keyframes.min_overlap", 2.0),
    ("mapping.iterations", 2.5), ("mapping.max_mapping_weight", 0.05),
    # zero where it would mean "nothing" or "all" rather than a setting
    ("tracking.iterations", [0, 0, 0]), ("mapping.insert_alpha", 0.0), ("num_overlay_frames", 0),
    ("keyframes.translation", 0.0), ("tracking.max_rotation_jump_deg", 0.0),
    ("tracking.residual_history", 0), ("uncertainty.train_iters", 0), ("mono.iterations", 0),
    ("semantic.person_check_every", 0), ("semantic.every", -1), ("depth_scale", 0.0),
    ("permanence.cleanup_min_obs", 0), ("permanence.rho", 1.0), ("mapping.lr_opacity", -0.01),
    ("mono.std", [0.2, 0.0, 0.2]), ("permanence.c", 0.0), ("uncertainty.beta_min", 0.0),
])
def test_out_of_range_values_are_refused_by_name(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        apply_overrides(SlamConfig(), {key: value})


def test_config_files_go_through_the_same_checks(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"keyframes": {"window": 0}}))
    with pytest.raises(ConfigError, match=r"c\.json.*keyframes\.window"):
        load_config(p)


@pytest.mark.parametrize("name,text,what", [
    ("c.yaml", "mapping: [unclosed", "invalid YAML"),
    ("c.yaml", "mapping: !!python/object/apply:os.system ['true']", "invalid YAML"),
    ("c.json", "{nope", "invalid JSON"),
    ("c.json", b"\xff\xfe{}", "not UTF-8"),
])
def test_broken_config_files_are_one_line_errors_naming_the_file(tmp_path, name, text, what):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert str(p) in msg and what in msg and "\n" not in msg
