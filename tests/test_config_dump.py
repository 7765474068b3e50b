"""`mope config dump` writes every setting with its help, and reads back as the same config;
the example configs under configs/ load."""

from __future__ import annotations

from pathlib import Path

import pytest

from mope.cli import main
from mope.slam.config import PRESETS, SlamConfig, config_to_dict, load_config, preset_config
from mope.slam.config_cli import dump_text

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("preset", list(PRESETS))
def test_dump_reads_back_as_the_preset(tmp_path, preset):
    out = tmp_path / "c.yaml"
    assert main(["config", "dump", "--preset", preset, "--out", str(out)]) == 0
    assert load_config(out) == preset_config(preset)


def test_every_setting_has_its_help():
    body = [ln for ln in dump_text("mope").splitlines() if not ln.startswith("#")]
    assert len(body) > 150
    missing = [ln for ln in body if "  # " not in ln]
    assert not missing, missing[:5]


def test_every_field_help_is_one_line():
    """Meaning, unit and symbol in one line; the reasons and measurements are in
    docs/decisions.md, not in the help."""
    import ast
    import dataclasses
    import inspect
    import textwrap

    from mope.depth.config import MonoDepthConfig
    from mope.permanence.config import PermanenceConfig
    from mope.slam import config as C
    from mope.uncertainty.config import SemanticConfig, UncertaintyConfig

    classes = [SlamConfig, C.AblationConfig, C.TrackingConfig, C.KeyframeConfig,
               C.MappingConfig, PermanenceConfig, UncertaintyConfig, SemanticConfig,
               MonoDepthConfig]
    checked = 0
    for cls in classes:
        body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
        docs = {node.target.id: nxt for node, nxt in zip(body, body[1:])
                if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)}
        for f in dataclasses.fields(cls):
            where = f"{cls.__name__}.{f.name}"
            assert f.name in docs, f"{where} has no help"
            text = docs[f.name].value.value
            assert "\n" not in text and len(text) <= 100, where
            assert "measured" not in text.lower(), where
            checked += 1
    assert checked > 180


def test_bad_preset_is_one_line(capsys):
    assert main(["config", "dump", "--preset", "wild"]) == 2
    assert "--preset must be one of" in capsys.readouterr().err


def test_example_configs_load():
    assert load_config(ROOT / "configs" / "tum.yaml").mapping.color_depth_mix == 0.8
    assert config_to_dict(load_config(ROOT / "configs" / "bonn.yaml")) == \
        config_to_dict(SlamConfig())  # the defaults, spelled out


def test_bench_takes_the_settings_as_mope_run_does():
    """One syntax for the system's settings: `mope run`'s dotted flags, also in `mope bench`."""
    from mope.slam.cli import split_slam_flags

    rest, over = split_slam_flags(["--out", "B", "--mapping.iterations", "7", "--quick",
                                   "--ablation.opacity-decay", "False", "--tracking.iterations",
                                   "4", "3", "--semantic.kind=none"])
    assert rest == ["--out", "B", "--quick"]
    assert over == {"mapping.iterations": 7, "ablation.opacity_decay": False,
                    "tracking.iterations": [4, 3], "semantic.kind": "none"}
    assert split_slam_flags(["--out", "B"]) == (["--out", "B"], {})
    # a flag set to the full system's value still counts: the presets differ there
    assert split_slam_flags(["--ablation.semantic-prior", "True"])[1] == \
        {"ablation.semantic_prior": True}


def test_bench_refuses_a_bad_setting_in_one_line(tmp_path, capsys):
    assert main(["bench", "--out", str(tmp_path / "b"), "--mapping.iterations", "-3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mapping.iterations" in err[0]
