"""Shared fixtures."""

import importlib.util
import signal
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def load_script():
    """A loader of the files under scripts/ as modules: ``load_script("benchmarks_doc")``
    (scripts/ is not a package; each script is run by path)."""
    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return load


@pytest.fixture
def one_thread():
    """One torch intra-op thread for the test: results that must repeat bit for bit (a resumed
    run, a seeded training) are compared at one fixed thread count."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@pytest.fixture
def default_sigint():
    """Python's own SIGINT handler (KeyboardInterrupt) for the test. A process started in the
    background by a non-interactive shell inherits SIGINT ignored, and Python then installs no
    handler: tests that send themselves SIGINT would see nothing."""
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
