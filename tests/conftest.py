"""Shared fixtures."""

import signal

import pytest
import torch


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
