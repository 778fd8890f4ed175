"""What the command modules share: exit codes, argument types, bench output."""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator
from pathlib import Path

from moecare_tasks.errors import InputError

EXIT_BAD_INPUT = 2


def positive_int(text: str) -> int:
    """A count >= 1 (samples, workers, shard size)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: needs a whole number >= 1")
    return value


@contextlib.contextmanager
def shard_backend(args: argparse.Namespace) -> Iterator[dict]:
    """The shard executor's settings from --backend/--address, checked first; a backend that
    is missing or cannot start (Ray absent, its cluster unreachable) is bad input: exit 2."""
    from moecare_tasks.sim.executors import BackendUnavailable, make_executor

    try:
        make_executor(args.backend, max(args.workers, 1), args.address)
    except (BackendUnavailable, ValueError) as error:
        raise InputError(str(error)) from error
    try:
        yield {"backend": args.backend, "address": args.address}
    except BackendUnavailable as error:
        raise InputError(str(error)) from error


def write_rows(args: argparse.Namespace, rows: list[dict], title: str) -> None:
    """Write a bench's rows to `--json` (atomically, so an interrupted bench keeps what it
    measured) as a results document (`moecare_tasks.results`): its title, the provenance of
    this run (the command line, the date, the machine) and the rows. Written over a results
    document already there, it keeps that one's title, order, columns and notes."""
    if not args.json:
        return
    from moecare_tasks.results import results_document
    from moecare_tasks.run_folder import write_atomic

    path = Path(args.json)
    document = results_document(title, args.command_line, rows, previous=path)
    write_atomic(path, json.dumps(document, indent=2) + "\n")


def report_goals(goals: dict[str, bool]) -> int:
    for name, met in goals.items():
        print(f"goal {name}: {'met' if met else 'NOT met'}")
    return 0 if all(goals.values()) else 1


def add_backend_arguments(command: argparse.ArgumentParser, what: str) -> None:
    command.add_argument(
        "--backend",
        choices=["local", "ray"],
        default="local",
        help=f"where {what} are made: local processes (default) or Ray tasks (pip install "
        "'moecare-tasks[cluster]'); a local Ray of --workers CPUs unless --address is given",
    )
    command.add_argument(
        "--address", help="a running Ray cluster: HOST:PORT of its head, or 'auto' (with ray)"
    )
