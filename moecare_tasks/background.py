"""Where a skill's background work runs (`RunConfig.background`): at once, in a worker thread
(real rigs), or during a later control step (pipelined simulated rigs)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any


def inline_submit(fn: Callable[..., Any], *args: Any) -> Future:
    """Run `fn` now and return its settled Future (deterministic, for simulated rigs)."""
    future: Future = Future()
    _settle(future, fn, args)
    return future


class PipelinedWork:
    """Work submitted during a tick, run during a later control step (`run`, which the
    runner hands the rig as the step's `beside`): a simulated rig that solves its fingers in
    a process of their own runs both at once, on two cores. Each result is ready
    `latency_steps` control periods after it was asked for, whatever the machine's speed, so
    a pipelined run is as deterministic as an inline one; the latency is the perception's it
    models (a real rig's perception takes time too; inline, it takes none). Over more than
    one period, what the work reads can be prepared in between (a simulated frame's render,
    `RgbdFrame.prefetch`).

    Args:
        latency_steps: the control step that runs work, counted from the tick that asked for it
            (1: the next step).
    """

    def __init__(self, latency_steps: int = 1) -> None:
        if latency_steps < 1:
            raise ValueError(f"latency_steps must be >= 1, not {latency_steps}")
        self._due: deque[list[tuple[Future, Callable[..., Any], tuple]]] = deque(
            [] for _ in range(latency_steps)
        )

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        """Queue `fn(*args)` for the step `latency_steps` from now; its Future, pending until
        then."""
        future: Future = Future()
        self._due[-1].append((future, fn, args))
        return future

    def run(self) -> None:
        """Run the work due at this step in order (skipping any cancelled since); work these
        submit waits its own latency."""
        queue = self._due.popleft()
        self._due.append([])
        for future, fn, args in queue:
            if future.set_running_or_notify_cancel():
                _settle(future, fn, args)

    def cancel(self) -> None:
        """Drop the queued work (the run has ended)."""
        for queue in self._due:
            for future, _, _ in queue:
                future.cancel()
            queue.clear()


def _settle(future: Future, fn: Callable[..., Any], args: tuple) -> None:
    """Run `fn(*args)` into `future` (its result or its exception)."""
    try:
        future.set_result(fn(*args))
    except Exception as exc:
        future.set_exception(exc)
