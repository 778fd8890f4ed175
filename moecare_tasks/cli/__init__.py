"""The `moecare` command line.

    moecare run TREE [--config FILE] [--set k=v ...] [--out DIR [--overwrite]] [--rig NAME]
        [--rerun FILE]
    moecare run TREE --check [...]
    moecare view RUN_DIR [--out FILE]
    moecare tree validate TREE...
    moecare tree show FILE [--format text|dot|png] [--out FILE]
    moecare tree export FILE [--format btcpp|yaml] [--out FILE]
    moecare skills [--json]
    moecare sim dataset --n N --out DIR [--workers W] [--seed S] [--shard-size K]
                        [--backend local|ray] [--address A]
    moecare sim bench [--n N] [--seed S]
    moecare bench shape [--json FILE] [--frames N] [--variation SEED [--factor NAME]]
    moecare bench contact [--json FILE] [--variation SEED [--factor NAME]]
    moecare bench faults [--runs N] [--sim-runs M] [--seed S] [--json FILE]
    moecare bench dressing [--json FILE] [--seeds S,S,...] [--probes N]
    moecare bench haircare [--heads N] [--probes P] [--strokes S] [--json FILE]
    moecare bench pipeline [--json FILE] [--presses N]
    moecare train contact --data DIR [--data DIR ...] --out FILE [--backend local|ray] [--address A]
    moecare calibrate template [--config FILE] [--set k=v ...] [--out FILE]
    moecare record --out DIR [--config FILE] [--set k=v ...] [--frames N]
    moecare results [--from DIR] [--out FILE] [--check]

Exit codes: 0 success, 1 the tree (or a bench goal) failed, 2 bad input.

One module per command group (`run_commands`, `tree_commands`, `bench_commands`,
`sim_commands`, `calibrate_commands`), each adding its parsers; the heavy libraries load
inside the commands, so light commands answer at once.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

from moecare_tasks.cli import (
    bench_commands,
    calibrate_commands,
    run_commands,
    sim_commands,
    tree_commands,
)
from moecare_tasks.cli.common import EXIT_BAD_INPUT
from moecare_tasks.errors import InputError

COMMAND_GROUPS = (run_commands, tree_commands, sim_commands, bench_commands, calibrate_commands)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="moecare", description="MOE-Care task application")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in COMMAND_GROUPS:
        group.add_parsers(sub)
    return parser


def _one_thread_per_pool() -> None:
    """Keep BLAS and OpenMP pools (numpy, scipy, torch) to one thread unless the environment
    says otherwise: the simulator's and perception's matrices are small, and threads that
    wait for each other on a busy 2-core machine cost more than they give. open3d's TBB pool
    follows OMP_NUM_THREADS (`perception.open3d_pool`). Set before those libraries load (the
    commands import them lazily)."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    args.command_line = shlex.join(["moecare", *argv])
    _one_thread_per_pool()
    try:
        return args.func(args)
    except InputError as error:
        print(error.format(), file=sys.stderr)
        return EXIT_BAD_INPUT
