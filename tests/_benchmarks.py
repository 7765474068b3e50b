"""The benchmark scripts (benchmarks/*.py, not a package) loaded as modules, for the tests of their
pure functions."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "benchmarks"


def load_benchmark(name: str):
    """benchmarks/<name>.py as a module (its main() does not run)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
