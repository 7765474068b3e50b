"""``mope config dump``: a complete, commented config file of a preset.

    mope config dump [--preset NAME] [--out FILE.yaml]

Every field of :class:`mope.slam.config.SlamConfig`, nested as ``mope run --config FILE`` reads
it, each with its one line of help as a comment. The help is the attribute docstring written
under each field in the source; Python keeps no such docstrings at run time, so they are read
from the source with ``ast`` (tyro does the same for ``--help``).
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import sys
import textwrap
from dataclasses import fields, is_dataclass
from functools import lru_cache
from pathlib import Path

from mope.slam.config import PRESETS, preset_config


@lru_cache(maxsize=None)
def field_help(cls) -> dict[str, str]:
    """{field: its attribute docstring on one line} of a dataclass (absent where it has none)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body
    out = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and \
                isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and \
                isinstance(nxt.value.value, str):
            out[node.target.id] = " ".join(nxt.value.value.split())
    return out


def _yaml_value(v) -> str:
    """JSON spelling, which YAML reads as the same value, except floats in exponent form: YAML
    1.1 (PyYAML) reads ``1e-15`` as a string, ``1.0e-15`` as a float."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        s = repr(v)
        mant, e, exp = s.partition("e")
        return f"{mant}.0e{exp}" if e and "." not in mant else s
    if isinstance(v, list):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    return json.dumps(v)


def dump(cfg, indent: int = 0) -> list[str]:
    """The YAML lines of a config dataclass: ``key: value  # help`` (JSON-style values, which
    YAML reads as they are), sections as nested mappings."""
    pad = "  " * indent
    helps = field_help(type(cfg))
    lines = []
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        h = helps.get(f.name, "")
        if is_dataclass(v):
            h = h or " ".join((type(v).__doc__ or "").split("\n\n")[0].split())
            lines.append(f"{pad}{f.name}:" + (f"  # {h}" if h else ""))
            lines += dump(v, indent + 1)
            continue
        if isinstance(v, tuple):
            v = list(v)
        lines.append(f"{pad}{f.name}: {_yaml_value(v)}" + (f"  # {h}" if h else ""))
    return lines


def dump_text(preset: str) -> str:
    """Every field of preset ``preset``, as ``mope run --config FILE`` reads it back."""
    cfg = preset_config(preset)
    head = [f"# mope configuration, preset {preset!r} (mope config dump --preset {preset}).",
            "# Read by `mope run --config FILE`; flags given after it override its values.",
            "# Every field is spelled out: editing one changes that field alone."]
    return "\n".join(head + dump(cfg)) + "\n"


def main(argv: list[str] | None = None) -> int:
    import tyro

    from mope.errors import describe, user_errors

    @dataclasses.dataclass
    class Dump:
        """Write a complete, commented config file of a preset (stdout without --out)."""

        preset: str = "mope"
        """The preset: mope, memoryless or an ablation row (temporal_fusion, tf_semantic, ...)."""
        out: Path | None = None
        """File to write (YAML); stdout when absent."""

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "dump":
        print("usage: mope config dump [--preset NAME] [--out FILE.yaml]\n\n"
              f"Presets: {', '.join(PRESETS)}. "
              "Every setting with its help: `mope run --help-all`.", file=sys.stderr
              if argv and argv[0] not in ("-h", "--help") else sys.stdout)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    a = tyro.cli(Dump, args=argv[1:], prog="mope config dump")
    try:
        if a.preset not in PRESETS:
            raise ValueError(f"--preset must be one of {list(PRESETS)}, got {a.preset!r}")
        text = dump_text(a.preset)
        if a.out is None:
            sys.stdout.write(text)
        else:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(text)
            print(f"wrote {a.out}")
    except (ValueError, *user_errors()) as e:
        print(f"mope config: error: {describe(e)}", file=sys.stderr)
        return 2
    return 0
