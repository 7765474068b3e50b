"""Shared fixtures."""

import signal

import pytest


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
