"""The hand-off of turns between the threads of views that share one line.

Each view (of one loader) is driven by one thread. :class:`Turns` records whose turn it is, and
the line's owner (:class:`~gantry_sb3.wrappers.shared.SharedLine`) runs the line only in the
thread holding it:

* the request of the calling view's own loader ends the caller's ``reset``/``step``;
* the request of *another* view's loader hands the turn to that view (:meth:`Turns.hand_over`):
  the caller records whose turn it is, notifies, and blocks on a ``threading.Condition`` until it
  is its own turn again.

So with one thread per view exactly one thread runs at a time, in the order the line's requests
dictate. With a single view no lock or condition is touched on the way.

Episodes end together (:meth:`Turns.end`): every waiting view wakes. Reset is a barrier
(:meth:`Turns.reset`): the episode starts when every view has asked for it, and each view's
``reset`` returns at its own turn.

Stopping: :meth:`Turns.close` makes every waiting and later ``reset``/``step`` return promptly;
:meth:`Turns.abort` makes them raise :class:`SharedLineAbortedError`. A view's thread that ends
without ``close()`` (say, after an exception in the agent's code) would leave the others waiting
forever: a waiting view notices within :data:`STRANDED_POLL_SECONDS`, aborts and raises a
RuntimeError naming that view, so every thread stops with an error instead of hanging.
:func:`run_threads` runs one target per view, each in its own thread.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol, TypeVar

T = TypeVar("T")

STRANDED_POLL_SECONDS = 0.25  # how often a waiting view checks that the others can still act
_WAIT_POLL_SECONDS = 0.1  # how often run_threads' caller wakes (for Ctrl-C and its timeout)


class SharedLineAbortedError(RuntimeError):
    """The shared line was aborted (another thread failed); the cause is ``__cause__``."""


class Turns:
    """Whose turn it is among the views of a shared line; the reset barrier; stopping.

    ``views`` holds the loaders that have a view. ``turn`` is the loader whose view runs the
    line (-1: none); ``over`` says that no episode is running.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.views: set[int] = set()
        self.multi = False  # more than one view: threads take turns
        self.turn = -1
        self.over = True
        self.started = False  # a view has reset: no more views may register
        self._asked: set[int] = set()  # views waiting at the reset barrier
        self._generation = 0  # episodes started
        self.stopped = False  # closed or aborted
        self._error: BaseException | None = None
        self._threads: dict[int, threading.Thread] = {}  # the thread that last drove each view

    # ------------------------------------------------------------------ views
    def register(self, loader: int) -> None:
        with self._cond:
            if loader in self.views:
                raise ValueError(f"loader {loader} already has a view on this line")
            if self.started:
                raise RuntimeError("register every view before the first reset")
            self.views.add(loader)
            self.multi = len(self.views) > 1

    def release(self, loader: int, answer: Callable[[], None], start: Callable[[], None]) -> bool:
        """Drop ``loader``'s view (its loader has gone to a co-player); True: run on to the next
        view's turn.

        If its request is open, ``answer()`` answers it; if every other view waits at the reset
        barrier, ``start()`` starts their episode.
        """
        with self._cond:
            if loader not in self.views:
                return False
            self.views.discard(loader)
            self.multi = len(self.views) > 1
            self._asked.discard(loader)
            if self.stopped:
                return False
            if not self.over and self.turn == loader:
                answer()
                return True
            if self.over and self.views and self._asked == self.views:
                self._asked.clear()
                self._begin(start)
                return True
            return False

    # ------------------------------------------------------------------ stopping
    @property
    def closed(self) -> bool:
        return self.stopped and self._error is None

    def close(self) -> None:
        """Stop: waiting and later ``reset``/``step`` calls return promptly (truncated)."""
        with self._cond:
            self.stopped = True
            self._cond.notify_all()

    def abort(self, exc: BaseException) -> None:
        """Stop with an error: waiting and later ``reset``/``step`` calls raise."""
        with self._cond:
            if self._error is None:
                self._error = exc
            self.stopped = True
            self._cond.notify_all()

    def raise_if_aborted(self) -> None:
        if self._error is not None:
            raise SharedLineAbortedError("the shared line was aborted") from self._error

    # ------------------------------------------------------------------ turns
    def reset(self, loader: int, start: Callable[[], None], run: Callable[[int], bool]) -> bool:
        """``loader``'s view asks for a new episode; True when it returns holding the turn.

        The last view to ask calls ``start()`` (the new episode) and ``run(loader)``, which runs
        the line to that view's first turn (or hands the turn to the view whose it is). The
        others wait. A reset in the middle of an episode ends it for every view.
        """
        self.started = True
        if not self.multi:
            self._begin(start)
            return run(loader)
        with self._cond:
            self._threads[loader] = threading.current_thread()
            if not self.over:
                self.end()
            self._asked.add(loader)
            if self._asked != self.views:
                gen = self._generation
                cond = self._cond
                while not self.stopped and (
                    self._generation == gen or (self.turn != loader and not self.over)
                ):
                    if not cond.wait(STRANDED_POLL_SECONDS):
                        awaited = (
                            self.views - self._asked if self._generation == gen else {self.turn}
                        )
                        self._check_stranded(loader, awaited)
                self.raise_if_aborted()
                return not self.stopped and self.turn == loader and not self.over
            self._asked.clear()
            self._begin(start)
        return run(loader)

    def stepping(self, loader: int) -> None:
        """``loader``'s view steps now, in this thread."""
        if self.multi:
            self._threads[loader] = threading.current_thread()

    def end(self) -> None:
        """The episode is over: wake every view that waits."""
        self.over = True
        self.turn = -1
        if self.multi or self._asked:
            with self._cond:
                self._cond.notify_all()

    def hand_over(self, loader: int, to: int) -> bool:
        """Give the turn to view ``to``; block until it is ``loader``'s turn again (False: the
        episode ended or the line stopped). ``loader`` -1 (a released view) returns at once."""
        with self._cond:
            self.turn = to
            self._cond.notify_all()
            if loader < 0:
                return False
            while self.turn != loader and not self.over and not self.stopped:
                if not self._cond.wait(STRANDED_POLL_SECONDS):
                    self._check_stranded(loader, {self.turn})
            self.raise_if_aborted()
            return self.turn == loader and not self.over and not self.stopped

    def _begin(self, start: Callable[[], None]) -> None:
        start()
        self._generation += 1
        self.over = False

    def _check_stranded(self, loader: int, awaited: set[int]) -> None:
        """Abort and raise if a view that ``loader``'s view waits for can never act: its thread
        ended without ``close()``, or it is this very thread (one thread driving two views)."""
        me = threading.current_thread()
        for j in sorted(awaited):
            t = self._threads.get(j)
            if t is None or j == loader or (t.is_alive() and t is not me):
                continue
            why = "is this same thread" if t is me else f"({t.name}) ended without close()"
            exc = RuntimeError(
                f"loader {loader}'s view would wait forever: the thread driving loader {j}'s "
                f"view {why}"
            )
            self.abort(exc)
            raise exc


class Stoppable(Protocol):
    """What :func:`run_threads` stops: a :class:`~gantry_sb3.wrappers.shared.SharedLine`."""

    def abort(self, exc: BaseException) -> None: ...

    def close(self) -> None: ...


def run_threads(
    shared: Stoppable,
    targets: Sequence[Callable[[], T]],
    timeout: float | None = None,
    *,
    names: Sequence[str] | None = None,
    on_interrupt: Callable[[], None] | None = None,
) -> list[T]:
    """Run each target (one per view, e.g. an agent's ``learn``) in its own thread.

    The first target that raises aborts the line, so the others stop promptly; once every
    thread has ended its exception is re-raised here. A target that returns normally should
    ``close()`` its view first, handing its loader to a co-player (else the others would wait
    for it forever). ``names`` names the threads (default ``view-<k>``).

    Ctrl-C (KeyboardInterrupt in the calling thread) closes the line and waits for every thread;
    then, with ``on_interrupt`` (called first, say to tell the agents to stop), the results so
    far are returned (None for a target that did not return), else the KeyboardInterrupt is
    re-raised. A target's exception still comes first.
    """
    results: list[Any] = [None] * len(targets)
    errors: list[BaseException] = []
    # Ended targets are awaited through events, not Thread.join: a Ctrl-C that interrupts
    # join(timeout) marks the thread as ended although it still runs (CPython 3.11).
    ended = [threading.Event() for _ in targets]

    def work(k: int) -> None:
        try:
            results[k] = targets[k]()
        except BaseException as exc:
            errors.append(exc)
            shared.abort(exc)
        finally:
            ended[k].set()

    def wait(until: float | None) -> bool:
        """Wait until every target has ended (True) or ``until`` has passed (False)."""
        for event in ended:
            while not event.wait(_WAIT_POLL_SECONDS):
                if until is not None and time.monotonic() >= until:
                    return False
        return True

    threads = [
        threading.Thread(
            target=work, args=(k,), name=names[k] if names else f"view-{k}", daemon=True
        )
        for k in range(len(targets))
    ]
    for t in threads:
        t.start()
    try:
        if not wait(None if timeout is None else time.monotonic() + timeout):
            shared.abort(TimeoutError(f"run_threads: still running after {timeout} s"))
            wait(time.monotonic() + 5.0)
            raise TimeoutError(f"run_threads: targets still running after {timeout} s")
    except KeyboardInterrupt:
        if on_interrupt is not None:
            on_interrupt()
        shared.close()
        wait(None)
        if on_interrupt is None and not errors:
            raise
    for t in threads:
        t.join()  # each has set its event: it is about to end
    if errors:
        first = next((e for e in errors if not isinstance(e, SharedLineAbortedError)), errors[0])
        raise first
    return results
