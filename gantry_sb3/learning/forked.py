"""Plays of episodes spread over forked worker processes.

Evaluating a guard's candidate thresholds plays the same loaded models on many independent
episodes: CPU-bound Python, so threads do not help, and the models (with their guards) are
costly to pickle. A forked child inherits them as they are; only the items to play and the
results cross the pipe. The children only play episodes and take no lock that the parent's
other threads (TensorBoard's writer) may hold, so forking is safe here. Without fork (not
Linux) or with one processor the callers play in-process.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")

# The function the forked workers call: set just before the pool forks, so the children inherit
# it (a closure over loaded models cannot be pickled, and need not be).
_TASK: Callable[[Any], Any] | None = None


def _call(item: Any) -> Any:
    assert _TASK is not None, "called outside fork_map"
    return _TASK(item)


def _child_signals() -> None:
    # A forked worker inherits the parent's handlers: `train` turns SIGTERM into a graceful
    # stop request, so a terminated worker would live on and the pool's join would hang. A
    # worker dies on SIGTERM; Ctrl-C (sent to the whole group) is for the parent to handle.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def available_jobs() -> int:
    """Processors this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def can_fork() -> bool:
    """Whether :func:`fork_map` may fork here (Linux with the fork start method)."""
    return sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()


def fork_map(fn: Callable[[T], R], items: Sequence[T], jobs: int) -> list[R]:
    """``[fn(x) for x in items]``, each call in one of ``jobs`` forked workers (results in
    order). What ``fn`` changes in its process stays there, and a worker may take several
    items: ``fn`` should return what the caller needs of one call (e.g. counts it added).

    Needs :func:`can_fork`; ``jobs`` is capped at ``len(items)``.
    """
    if not can_fork():
        raise RuntimeError("fork_map needs the fork start method (Linux)")
    global _TASK
    _TASK = fn
    try:
        with warnings.catch_warnings():
            # Python 3.12 warns on fork in a process with threads: see the module's doc
            warnings.simplefilter("ignore", DeprecationWarning)
            pool = multiprocessing.get_context("fork").Pool(
                max(1, min(jobs, len(items))), initializer=_child_signals
            )
        try:
            results = pool.map(_call, items, chunksize=1)
        except BaseException:
            pool.terminate()
            raise
        else:
            pool.close()  # the workers finish their queue and exit
        finally:
            pool.join()
        return results
    finally:
        _TASK = None


__all__ = ["available_jobs", "can_fork", "fork_map"]
