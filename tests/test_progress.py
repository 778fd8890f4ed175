"""Progress: a bar on a terminal, plain lines otherwise; the run's probe bar and lines."""

from __future__ import annotations

import io

from tqdm import tqdm

from moecare_tasks.progress import LineProgress, ProbeProgress, format_duration, progress_bar


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_plain_lines_off_a_terminal_and_a_bar_on_one():
    stream = io.StringIO()
    bar = progress_bar(4, "bench", "press", stream)
    assert isinstance(bar, LineProgress)
    bar.every_s = 0.0
    for _ in range(4):
        bar.update(1)
        bar.set_postfix_str("1 without contact")
    bar.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 4
    assert lines[0].startswith("bench: 1/4 press") and "ETA" in lines[0]
    assert lines[-1].startswith("bench: 4/4 press (1 without contact)") and "ETA" not in lines[-1]
    assert "\r" not in stream.getvalue()
    assert isinstance(progress_bar(4, "bench", stream=Terminal()), tqdm)


def test_durations_read_as_hours_minutes_seconds():
    assert [format_duration(s) for s in (42, 185, 3720)] == ["42s", "3m05s", "1h02m"]


def test_a_run_shows_its_probes_force_and_rig_time(mock_session):
    terminal = Terminal()
    display = ProbeProgress(terminal)
    lines: list[str] = []
    session = mock_session("haircare", "n_probes=2", "max_strokes=1", progress=lines.append)
    session.observers.append(display)
    display.started(session)
    session.run()
    assert len(lines) == 2
    assert lines[0].startswith("probe 1/2 ok") and " rig " in lines[0] and "ETA" in lines[0]
    shown = terminal.getvalue()
    assert "2/2" in shown and " N, rig " in shown and "probe 2/2" in shown


def test_a_run_off_a_terminal_shows_no_bar(mock_session):
    stream = io.StringIO()
    display = ProbeProgress(stream)
    session = mock_session("haircare", "n_probes=1", "max_strokes=1")
    display.started(session)
    assert display.bar is None
    display.line("probe 1/1 ok")
    assert stream.getvalue() == "probe 1/1 ok\n"
