"""Progress on long work: a tqdm bar on a terminal, plain lines when output is not one.

`progress_bar` gives the benches a bar (or its line-printing stand-in, same calls);
`ProbeProgress` is the runner observer that shows a run's probes (probe i of n, the force
now, rig time and the time left).
"""

from __future__ import annotations

import sys
import time
from typing import TYPE_CHECKING, Any, TextIO

if TYPE_CHECKING:
    from moecare_tasks.runner import Session

REFRESH_S = 0.25
"""The run's bar is redrawn at most this often (wall time), s."""


def is_terminal(stream: TextIO) -> bool:
    """Whether `stream` is an interactive terminal."""
    return bool(getattr(stream, "isatty", None) and stream.isatty())


def format_duration(seconds: float) -> str:
    """`1h02m`, `3m05s` or `42s`."""
    seconds = max(0, round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


class LineProgress:
    """tqdm's `update`, `set_postfix_str`, `write` and `close`, printing one plain line per
    step (at most one every `every_s` of wall time, and the last), for logs and pipes.

    Args:
        total: steps expected (None if unknown).
        desc: what is counted, first on the line.
        unit: the steps' name.
        stream: where lines go.
        every_s: least wall time between lines, s.
    """

    def __init__(
        self,
        total: int | None,
        desc: str,
        unit: str = "it",
        stream: TextIO | None = None,
        every_s: float = 5.0,
    ):
        self.total, self.desc, self.unit = total, desc, unit
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self.n = 0
        self.postfix = ""
        self.started_s = time.monotonic()
        self.printed_s = -float("inf")

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.printed_s >= self.every_s or (self.total and self.n >= self.total):
            self.printed_s = now
            self.write(self._line(now))

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self.postfix = text

    def write(self, line: str) -> None:
        print(line, file=self.stream, flush=True)

    def close(self) -> None:
        return None

    def _line(self, now: float) -> str:
        elapsed = now - self.started_s
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        eta = ""
        if self.total and 0 < self.n < self.total:
            eta = f", ETA {format_duration(elapsed / self.n * (self.total - self.n))}"
        postfix = f" ({self.postfix})" if self.postfix else ""
        return f"{self.desc}: {count} {self.unit}{postfix}, {format_duration(elapsed)}{eta}"


def progress_bar(
    total: int | None, desc: str, unit: str = "it", stream: TextIO | None = None
) -> Any:
    """A tqdm bar on a terminal, else a `LineProgress`; both take `update(n)`,
    `set_postfix_str(text)`, `write(line)` and `close()`."""
    stream = stream or sys.stderr
    if not is_terminal(stream):
        return LineProgress(total, desc, unit, stream)
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, file=stream, dynamic_ncols=True, leave=True)


class ProbeProgress:
    """Runner observer: a bar of the run's probes on a terminal (probe i of n, the force now,
    rig time, ETA); off a terminal, or with `run.progress: false`, it shows nothing and the
    run folder's per-probe lines (passed through `line`) are the progress.

    Args:
        stream: where the bar and the lines go.
    """

    def __init__(self, stream: TextIO | None = None):
        self.stream = stream or sys.stderr
        self.bar: Any = None
        self.closed = 0
        self.drawn_s = -float("inf")

    def line(self, text: str) -> None:
        """Print one line of progress (above the bar while there is one)."""
        if self.bar is not None:
            self.bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def started(self, session: Session) -> None:
        if not (session.config.run.progress and is_terminal(self.stream)):
            return
        from tqdm import tqdm

        self.bar = tqdm(
            total=session.folder.n_probes_planned,
            desc=session.spec.name,
            unit="probe",
            file=self.stream,
            dynamic_ncols=True,
        )

    def ticked(self, session: Session) -> None:
        now = time.monotonic()
        if self.bar is None or now - self.drawn_s < REFRESH_S:
            return
        self.drawn_s = now
        probes = session.folder.probes
        closed = sum(p["ok"] is not None for p in probes)
        if closed > self.closed:
            self.bar.update(closed - self.closed)
            self.closed = closed
        total = session.folder.n_probes_planned
        force = session.rig.arm.wrench().force_magnitude_n
        self.bar.set_postfix_str(
            f"probe {max(len(probes), 1)}{f'/{total}' if total else ''}, {force:.2f} N, "
            f"rig {session.rig.clock.now():.1f} s"
        )

    def finished(self, session: Session) -> None:
        if self.bar is not None:
            closed = sum(p["ok"] is not None for p in session.folder.probes)
            self.bar.update(max(0, closed - self.closed))
            self.bar.close()
            self.bar = None
