"""Synthetic dynamic-scene benchmark generator (``mope synth``) with its own analytic ray caster.

It never imports mope.render or mope.slam: it grades them. Entry points: :class:`SynthConfig`,
:func:`generate` (writes a TUM-format folder, see :mod:`mope.synth.generate`) and the
:data:`SCENARIOS` registry.
"""

from mope.synth.generate import GENERATOR_VERSION, SynthConfig, generate
from mope.synth.scenarios import SCENARIOS

__all__ = ["GENERATOR_VERSION", "SCENARIOS", "SynthConfig", "generate"]
