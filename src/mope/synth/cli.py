"""``mope synth``: command-line front end of :func:`mope.synth.generate.generate`."""

from __future__ import annotations

import sys

import tyro

from mope.synth.generate import SynthConfig, generate


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (without the subcommand name) into a :class:`SynthConfig` and generate."""
    argv = list(sys.argv[1:] if argv is None else argv)
    cfg = tyro.cli(SynthConfig, args=argv, prog="mope synth")
    try:
        generate(cfg)
    except ValueError as e:  # bad input: one clear line, no traceback
        print(f"mope synth: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
