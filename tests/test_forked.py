"""Forked plays: results in order, a child's changes stay in the child."""

from __future__ import annotations

import os

import pytest

from gantry_sb3.learning.forked import available_jobs, can_fork, fork_map

needs_fork = pytest.mark.skipif(not can_fork(), reason="fork_map needs the fork start method")


@needs_fork
def test_fork_map_returns_results_in_order_from_other_processes() -> None:
    results = fork_map(lambda x: (x * x, os.getpid()), list(range(6)), jobs=2)
    assert [r for r, _ in results] == [0, 1, 4, 9, 16, 25]
    assert os.getpid() not in {pid for _, pid in results}


@needs_fork
def test_what_a_child_changes_stays_in_the_child() -> None:
    state = {"calls": 0}

    def bump(x: int) -> int:
        state["calls"] += 1
        return state["calls"]

    counts = fork_map(bump, [1, 2, 3, 4], jobs=2)
    assert sum(c == 1 for c in counts) >= 1  # a worker counts from the parent's 0 ...
    assert state["calls"] == 0  # ... and the parent's count is untouched


def test_available_jobs_is_at_least_one() -> None:
    assert available_jobs() >= 1


@needs_fork
def test_fork_map_returns_under_a_parent_that_turns_sigterm_into_a_stop_request() -> None:
    # `train` handles SIGTERM as a graceful stop; inherited by the workers, it once kept a
    # terminated worker alive and the pool's join hung after the rule guard's calibration
    import subprocess
    import sys

    code = (  # a handler that blocks, as `train`'s may on locks of threads a fork left behind
        "import signal, threading\n"
        "from gantry_sb3.learning.forked import fork_map\n"
        "held = threading.Lock()\n"
        "held.acquire()\n"
        "signal.signal(signal.SIGTERM, lambda *a: held.acquire())\n"
        "for _ in range(5):\n"
        "    assert fork_map(lambda x: x + 1, [1, 2, 3], jobs=2) == [2, 3, 4]\n"
        "print('done')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    assert out.stdout.strip() == "done"
