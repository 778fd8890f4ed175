"""Where a run's wall time goes: seconds per part of the control loop, each part's own time
(a part timed inside another is not counted in the outer one), in all and per label (the
phase the run is in)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager


class WallSplit:
    """Wall seconds per named part, exclusive: while a part is timed inside another, the
    outer one's clock stands still. Time is also kept per `label` (set it as the run moves
    on: the phase).

    Args:
        clock: monotonic seconds (time.perf_counter; a fake one in tests).
    """

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self.clock = clock
        self.seconds: dict[str, float] = {}
        self._label = ""
        self.by_label: dict[str, dict[str, float]] = {}
        self._open: list[str] = []
        self._since = 0.0

    def _charge(self, now: float) -> None:
        if self._open:
            part, spent = self._open[-1], now - self._since
            self.seconds[part] = self.seconds.get(part, 0.0) + spent
            labelled = self.by_label.setdefault(self._label, {})
            labelled[part] = labelled.get(part, 0.0) + spent
        self._since = now

    @property
    def label(self) -> str:
        return self._label

    @label.setter
    def label(self, value: str) -> None:
        """From now on, time counts towards `value` as well (what ran so far, to the last)."""
        self._charge(self.clock())
        self._label = value

    @contextmanager
    def timing(self, part: str) -> Iterator[None]:
        """Time the block as `part`."""
        self._charge(self.clock())
        self._open.append(part)
        try:
            yield
        finally:
            self._charge(self.clock())
            self._open.pop()

    def timed(self, part: str, fn: Callable[[], None]) -> Callable[[], None]:
        """`fn` timed as `part` whenever it is called."""

        def run() -> None:
            with self.timing(part):
                fn()

        return run

    def with_rest(self, total_s: float, rest: str = "other") -> dict[str, float]:
        """The parts' seconds (rounded to ms) and `rest`: what `total_s` leaves over."""
        out = {part: round(s, 3) for part, s in self.seconds.items()}
        out[rest] = round(max(0.0, total_s - sum(self.seconds.values())), 3)
        return out

    def labelled(self) -> dict[str, dict[str, float]]:
        """Each label's parts' seconds (rounded to ms)."""
        return {
            label: {part: round(s, 3) for part, s in parts.items()}
            for label, parts in self.by_label.items()
        }
