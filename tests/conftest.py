"""Shared test set-up."""

from __future__ import annotations

import signal
from collections.abc import Iterator

import pytest


@pytest.fixture(autouse=True)
def ctrl_c_raises() -> Iterator[None]:
    """Ctrl-C raises KeyboardInterrupt, as in a terminal, even when the test run was started in
    the background of a non-interactive shell (`... &`), which starts it with SIGINT ignored:
    the Ctrl-C tests then saw their signals vanish (train finished with exit 0, run_threads
    waited for its timeout)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
