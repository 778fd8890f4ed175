"""A forked process that answers requests one at a time, for the simulated rig's solves that
run beside other work (`SolverProcess`)."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from moecare_tasks.rigs.interfaces import RigFault

CLOSE_WAIT_S = 2.0
"""How long `close()` waits for the process to end by itself before ending it, s."""


class ForkedServer:
    """A process forked from this one that answers each request with `handler(request)`:
    `start()` sends a request and returns at once, `result()` waits for the answer and
    raises the handler's error. The process owns a copy of everything this one had at the
    fork, so a handler with state gives the answers it would give here, in order. Its end of
    the connection may be used from a process forked later (one at a time).

    Args:
        handler: answers a request (picklable in, picklable out).
        name: the process's name (for ps and the errors), e.g. "moecare-finger-solver".

    Attributes:
        cpu_time_s: the process's CPU time as of its last answer, s.
    """

    def __init__(self, handler: Callable[[Any], Any], name: str) -> None:
        context = multiprocessing.get_context("fork")
        self.name = name
        self._connection, child_end = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(handler, child_end), name=name, daemon=True
        )
        self._process.start()
        self._owner_pid = os.getpid()
        child_end.close()
        self._waiting = False
        self.cpu_time_s = 0.0

    @property
    def alive(self) -> bool:
        """Whether the process still runs (asked from the process that forked it)."""
        return os.getpid() == self._owner_pid and self._process.is_alive()

    def start(self, request: Any) -> None:
        """Send a request; the answer to one that was never collected (a step cut short by
        Ctrl-C) is read and dropped first."""
        if self._waiting:
            self._receive()
        try:
            self._connection.send(request)
        except (BrokenPipeError, OSError) as exc:
            raise RigFault(f"the simulator's {self.name} process has ended ({exc})") from exc
        self._waiting = True

    def result(self) -> Any:
        """The answer to the last request (waits for it); the handler's error is raised here."""
        if not self._waiting:
            raise RuntimeError("result() without start()")
        return self._receive()

    def _receive(self) -> Any:
        try:
            reply, self.cpu_time_s = self._connection.recv()
        except (EOFError, OSError) as exc:
            raise RigFault(f"the simulator's {self.name} process has ended") from exc
        self._waiting = False
        if isinstance(reply, BaseException):
            raise reply
        return reply

    def close(self) -> None:
        """End the process (asked to; ended after `CLOSE_WAIT_S` if it does not)."""
        if self._connection.closed:
            return
        with contextlib.suppress(BrokenPipeError, OSError):
            self._connection.send(None)
        self._connection.close()
        if os.getpid() != self._owner_pid:
            return
        self._process.join(CLOSE_WAIT_S)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(CLOSE_WAIT_S)


def _serve(handler: Callable[[Any], Any], connection: Connection) -> None:
    """The process: answer each request with the handler's answer, or its error, and the
    process's CPU time so far, until asked to stop (None) or every other end has closed.
    Ctrl-C is the parent's to handle: it closes this process when it has stopped the arm."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            request = connection.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        try:
            reply = handler(request)
        except Exception as exc:  # handed to the caller, which raises it in result()
            reply = exc
        try:
            connection.send((reply, time.process_time()))
        except (BrokenPipeError, OSError):
            return
        except Exception as exc:  # an answer that does not pickle: its words instead
            connection.send((RuntimeError(f"{reply!r} ({exc})"), time.process_time()))
