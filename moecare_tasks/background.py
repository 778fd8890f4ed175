"""Where a skill's background work runs (`RunConfig.background`): at once, in a worker thread
(real rigs), or during the next control step (pipelined simulated rigs)."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future
from typing import Any


def inline_submit(fn: Callable[..., Any], *args: Any) -> Future:
    """Run `fn` now and return its settled Future (deterministic, for simulated rigs)."""
    future: Future = Future()
    _settle(future, fn, args)
    return future


class NextStepWork:
    """Work submitted during a tick, run during the next control step (`run`, which the
    runner hands the rig as the step's `beside`): a simulated rig that solves its fingers in
    a process of their own runs both at once, on two cores. Each result is ready one control
    period after it was asked for, whatever the machine's speed, so a pipelined run is as
    deterministic as an inline one; the period is the perception latency it models (a real
    rig's perception takes time too; inline, it takes none)."""

    def __init__(self) -> None:
        self._queue: list[tuple[Future, Callable[..., Any], tuple]] = []

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        """Queue `fn(*args)` for the next step; its Future, pending until then."""
        future: Future = Future()
        self._queue.append((future, fn, args))
        return future

    def run(self) -> None:
        """Run the queued work in order (skipping any cancelled since); work these submit
        waits for the next step."""
        queue, self._queue = self._queue, []
        for future, fn, args in queue:
            if future.set_running_or_notify_cancel():
                _settle(future, fn, args)

    def cancel(self) -> None:
        """Drop the queued work (the run has ended)."""
        for future, _, _ in self._queue:
            future.cancel()
        self._queue = []


def _settle(future: Future, fn: Callable[..., Any], args: tuple) -> None:
    """Run `fn(*args)` into `future` (its result or its exception)."""
    try:
        future.set_result(fn(*args))
    except Exception as exc:
        future.set_exception(exc)
