"""Named presets are complete configs; overrides go on top; a run's config.json records the
preset, the overrides and every field, and reading it back refuses a preset that changed."""

from __future__ import annotations

import json

import pytest

from mope.errors import ConfigError
from mope.slam import config as C
from mope.slam.config import (ABLATION_ROWS, PRESETS, SlamConfig, apply_overrides,
                              config_overrides, config_record, load_config, preset_config,
                              mapping_settings, tracking_settings)

# (p_t = m_t, semantic prior, insertion gate, opacity decay) of each preset, written out from
# the paper's comparison and its ablation table
EXPECTED = {
    "mope": (False, True, True, True),
    "memoryless": (True, False, False, False),
    "temporal_fusion": (False, False, False, False),
    "tf_semantic": (False, True, False, False),
    "tf_gating": (False, False, True, False),
    "tf_decay": (False, False, False, True),
    "no_memory": (True, True, True, True),
}


def _switches(cfg: SlamConfig) -> tuple:
    a = cfg.ablation
    return (cfg.permanence.memoryless, a.semantic_prior, a.insertion_gating, a.opacity_decay)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_each_preset_is_complete_and_named(name):
    cfg = preset_config(name)
    assert _switches(cfg) == EXPECTED[name]
    assert cfg.preset == name and config_overrides(cfg) == {}
    # nothing else differs from the full system: a preset is its method's switches only
    diff = C._dotted_diff(C.config_to_dict(cfg), C.config_to_dict(SlamConfig()))
    assert set(diff) <= {"permanence.memoryless", "ablation.semantic_prior",
                         "ablation.insertion_gating", "ablation.opacity_decay"}


def test_every_preset_is_listed_and_the_ablation_rows_run_presets():
    assert set(PRESETS) == set(EXPECTED)
    assert list(ABLATION_ROWS) == ["temporal_fusion", "tf_semantic", "tf_gating", "tf_decay",
                                   "full", "no_memory"]
    assert ABLATION_ROWS["full"] == "mope"
    assert all(p in PRESETS for p in ABLATION_ROWS.values())
    assert SlamConfig() == preset_config("mope")


def test_overrides_go_on_top_of_the_preset_and_the_preset_is_not_a_setting():
    cfg = preset_config("memoryless", {"ablation.insertion_gating": True, "seed": 4})
    assert _switches(cfg) == (True, False, True, False) and cfg.seed == 4
    assert cfg.preset == "memoryless"
    assert config_overrides(cfg) == {"ablation.insertion_gating": True, "seed": 4}
    with pytest.raises(ConfigError, match="preset 'mope' differs.*'memoryless'"):
        apply_overrides(cfg, {"preset": "mope"})
    with pytest.raises(ConfigError, match="unknown preset 'wild'.*'memoryless'"):
        preset_config("wild")


@pytest.mark.parametrize("key,hint", [("method", "preset"),
                                      ("ablation.temporal_fusion", "permanence.memoryless"),
                                      ("semantic.sem_floor", "permanence.sem_floor")])
def test_keys_of_earlier_versions_say_what_replaced_them(key, hint):
    with pytest.raises(ConfigError, match=rf"unknown key {key}; it is now {hint}"):
        apply_overrides(SlamConfig(), {key: 1})


def test_a_run_record_reads_back_as_the_config_it_recorded(tmp_path):
    cfg = preset_config("no_memory", {"mapping.iterations": 3, "tracking.iterations": [2, 1]})
    rec = config_record(cfg)
    assert rec["preset"] == "no_memory"
    assert rec["overrides"] == {"mapping.iterations": 3, "tracking.iterations": [2, 1]}
    assert rec["resolved"]["permanence"]["memoryless"] is True
    f = tmp_path / "config.json"
    f.write_text(json.dumps(rec))
    assert load_config(f) == cfg
    assert load_config(f, preset="no_memory") == cfg
    with pytest.raises(ConfigError, match="its preset is 'no_memory', not 'mope'"):
        load_config(f, preset="mope")
    # its "resolved" mapping alone is a settings file of the same config
    g = tmp_path / "resolved.json"
    g.write_text(json.dumps(rec["resolved"]))
    assert load_config(g) == cfg


def test_a_record_whose_preset_changed_meaning_is_refused(tmp_path, monkeypatch):
    f = tmp_path / "config.json"
    f.write_text(json.dumps(config_record(preset_config("memoryless"))))
    # the code's memoryless preset now keeps the insertion gate on
    changed = dict(PRESETS, memoryless=lambda: C._preset(
        "memoryless", semantic_prior=False, opacity_decay=False, memoryless=True))
    monkeypatch.setattr(C, "PRESETS", changed)
    with pytest.raises(ConfigError) as e:
        load_config(f)
    msg = str(e.value)
    assert "config.json" in msg and "ablation.insertion_gating = True" in msg
    assert "recorded False" in msg and "\n" not in msg


def test_a_settings_file_may_name_its_preset(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("preset: memoryless\nmapping:\n  iterations: 6\n")
    cfg = load_config(f)
    assert cfg.preset == "memoryless" and _switches(cfg) == EXPECTED["memoryless"]
    assert cfg.mapping.iterations == 6
    with pytest.raises(ConfigError, match="c.yaml: its preset is 'memoryless', not 'tf_decay'"):
        load_config(f, preset="tf_decay")
    g = tmp_path / "d.yaml"
    g.write_text("mapping:\n  iterations: 6\n")
    assert _switches(load_config(g, preset="tf_decay")) == EXPECTED["tf_decay"]


def test_monocular_runs_track_with_the_mono_depth_weight():
    rgbd = preset_config("mope", {"tracking.depth_weight": 0.7})
    assert tracking_settings(rgbd).depth_weight == 0.7
    mono = apply_overrides(rgbd, {"depth_prior_kind": "relative"})
    assert tracking_settings(mono).depth_weight == mono.mono.tracking_depth_weight == 0.0
    assert mono.tracking.depth_weight == 0.7  # the config keeps what was given
    keep = apply_overrides(mono, {"mono.tracking_depth_weight": None})
    assert tracking_settings(keep).depth_weight == 0.7


def test_monocular_runs_track_with_the_mono_keyframe_weight():
    rgbd = preset_config("mope", {"tracking.keyframe_weight": 0.6})
    assert tracking_settings(rgbd) is rgbd.tracking
    mono = apply_overrides(rgbd, {"depth_prior_kind": "relative"})
    assert tracking_settings(mono).keyframe_weight == mono.mono.tracking_keyframe_weight == 0.0
    assert mono.tracking.keyframe_weight == 0.6  # the config keeps what was given
    keep = apply_overrides(mono, {"mono.tracking_keyframe_weight": None})
    assert tracking_settings(keep).keyframe_weight == 0.6
    assert tracking_settings(keep).depth_weight == 0.0   # the other mono field still applies


def test_monocular_runs_retry_far_poses_and_sensor_runs_do_not():
    rgbd = preset_config("mope")
    assert tracking_settings(rgbd).max_jump_ratio == 0.0   # off with sensor depth
    mono = apply_overrides(rgbd, {"depth_prior_kind": "relative"})
    assert tracking_settings(mono).max_jump_ratio == mono.mono.tracking_max_jump_ratio == 2.5
    keep = apply_overrides(mono, {"mono.tracking_max_jump_ratio": None,
                                  "tracking.max_jump_ratio": 3.0})
    assert tracking_settings(keep).max_jump_ratio == 3.0


def test_monocular_runs_insert_with_the_mono_behind_tolerance():
    rgbd = preset_config("mope", {"mapping.insert_behind_rel": 0.04})
    assert mapping_settings(rgbd).insert_behind_rel == 0.04
    assert mapping_settings(rgbd) is rgbd.mapping
    mono = apply_overrides(rgbd, {"depth_prior_kind": "relative", "mono.insert_behind_rel": 0.2})
    assert mapping_settings(mono).insert_behind_rel == 0.2
    assert mono.mapping.insert_behind_rel == 0.04  # the config keeps what was given
    assert mapping_settings(mono).iterations == mono.mapping.iterations
    keep = apply_overrides(mono, {"mono.insert_behind_rel": None})
    assert mapping_settings(keep).insert_behind_rel == 0.04


def test_monocular_runs_map_with_the_mono_colour_share():
    rgbd = preset_config("mope", {"mapping.color_depth_mix": 0.6})
    assert mapping_settings(rgbd).color_depth_mix == 0.6
    mono = apply_overrides(rgbd, {"depth_prior_kind": "relative"})
    assert mapping_settings(mono).color_depth_mix == mono.mono.color_depth_mix == 0.8
    assert mono.mapping.color_depth_mix == 0.6  # the config keeps what was given
    assert mapping_settings(mono).insert_behind_rel == mono.mono.insert_behind_rel
    keep = apply_overrides(mono, {"mono.color_depth_mix": None, "mono.insert_behind_rel": None,
                                  "mono.window_align": None})
    assert mapping_settings(keep) == keep.mapping
    with pytest.raises(ConfigError, match="color_depth_mix"):
        apply_overrides(mono, {"mono.color_depth_mix": 1.5})


def test_monocular_runs_keep_their_keyframe_poses_unless_asked():
    """The joint window alignment is on with a depth sensor and off on monocular depth (its
    pairwise residuals warp with each keyframe's own aligned prior); None follows mapping's."""
    rgbd = preset_config("mope")
    assert mapping_settings(rgbd).window_align is True
    mono = apply_overrides(rgbd, {"depth_prior_kind": "relative"})
    assert mapping_settings(mono).window_align is False and mono.mapping.window_align is True
    on = apply_overrides(mono, {"mono.window_align": True})
    assert mapping_settings(on).window_align is True
    follow = apply_overrides(mono, {"mono.window_align": None, "mapping.window_align": False})
    assert mapping_settings(follow).window_align is False
    with pytest.raises(ConfigError, match="mono.window_align"):
        apply_overrides(mono, {"mono.window_align": 1})


def test_mope_run_starts_from_the_preset_then_the_file_then_the_flags(tmp_path):
    from mope.slam.cli import _parse_run

    f = tmp_path / "c.yaml"
    f.write_text("mapping:\n  iterations: 6\n  first_iterations: 9\n")
    a = _parse_run(["--data", "d", "--out", "o", "--preset", "tf_gating", "--config", str(f),
                    "--mapping.iterations", "2"])
    assert a.slam.preset == "tf_gating" and _switches(a.slam) == EXPECTED["tf_gating"]
    assert (a.slam.mapping.iterations, a.slam.mapping.first_iterations) == (2, 9)
    # a flag back to the full system's value still counts (the preset's is another)
    a = _parse_run(["--data", "d", "--out", "o", "--preset=memoryless",
                    "--ablation.semantic-prior", "True"])
    assert _switches(a.slam) == (True, True, False, False)


@pytest.mark.parametrize("argv,what", [
    (["--method", "memoryless"], "--method is now --preset"),
    (["--preset", "wild"], "unknown preset 'wild'"),
    (["--preset"], "--preset: expected one argument"),
])
def test_mope_run_refuses_a_bad_preset_in_one_line(tmp_path, capsys, argv, what):
    from mope.slam.cli import run_main

    assert run_main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and what in err[0], err


def test_the_bench_runs_each_row_from_its_preset():
    from mope.bench.suite import (PROFILES, MEMORYLESS, RunSpec, ablation_method,
                                  slam_config_for, synthetic_sequences, tau_method)

    seq = synthetic_sequences(PROFILES["quick"], ("linger",))[0]

    def cfg(method, overrides=()):
        return slam_config_for(RunSpec(seq, method, 2, "d", "o", "cpu", "sensor", overrides),
                               pixels=False)

    for row, preset in ABLATION_ROWS.items():
        c = cfg(ablation_method(row))
        assert c.preset == preset and _switches(c) == EXPECTED[preset], row
        assert c.seed == 2 and c.device == "cpu"
    # bench-wide overrides apply on top of every preset, the method's own after them
    c = cfg(MEMORYLESS, (("mapping.iterations", 4),))
    assert c.mapping.iterations == 4 and _switches(c) == EXPECTED["memoryless"]
    c = cfg(tau_method(0.7), (("permanence.tau_ins", 0.1),))
    assert c.permanence.tau_ins == 0.7


def test_the_system_tracks_and_maps_with_the_mono_settings_and_keeps_the_config_as_given():
    from mope.data.frame import Intrinsics
    from mope.slam.system import System

    cfg = preset_config("memoryless", {"depth_prior_kind": "relative", "semantic.kind": "none",
                                       "uncertainty.extractor": "handcrafted",
                                       "mono.tracking_depth_weight": 0.25,
                                       "mono.insert_behind_rel": 0.3,
                                       "mono.color_depth_mix": 0.7})
    system = System(cfg, Intrinsics(60.0, 60.0, 32.0, 24.0, 64, 48), device="cpu")
    try:
        assert system.tracker.cfg.depth_weight == 0.25
        assert system.mapper.cfg.insert_behind_rel == 0.3
        assert system.cfg.mapping.insert_behind_rel == 0.05
        assert system.mapper.cfg.color_depth_mix == 0.7 and system.cfg.mapping.color_depth_mix == 0.5
        assert system.mapper.tracking.depth_weight == 0.25  # pose refinement aligns the same way
        assert system.cfg == cfg and system.cfg.tracking.depth_weight == 1.0
        assert system.cfg.permanence.memoryless and system.semantic is None
    finally:
        system.close()
