"""The simulator's dataset and solver bench (`sim dataset|bench`) and training (`train
contact`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from moecare_tasks.cli.common import add_backend_arguments, positive_int, shard_backend


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the `moecare` parser."""
    sim = sub.add_parser("sim", help="the simulator's dataset and benchmark").add_subparsers(
        dest="sim_command", required=True
    )
    dataset = sim.add_parser("dataset", help="generate the contact dataset (resumable)")
    dataset.add_argument("--n", type=positive_int, required=True, help="number of samples")
    dataset.add_argument("--out", required=True, help="dataset folder")
    dataset.add_argument("--workers", type=positive_int, default=1)
    dataset.add_argument("--seed", type=int, default=0)
    dataset.add_argument(
        "--shard-size", type=positive_int, default=100, help="samples per shard, the unit of work"
    )
    add_backend_arguments(dataset, "shards")
    dataset.set_defaults(func=_sim_dataset)
    bench = sim.add_parser("bench", help="solver speed and statistics")
    bench.add_argument("--n", type=int, default=50, help="samples to solve")
    bench.add_argument("--seed", type=int, default=0)
    bench.set_defaults(func=_sim_bench)
    for command in (dataset, bench):
        command.add_argument(
            "--friction",
            type=_friction_range,
            default=(0.0, 0.0),
            metavar="MU[,MU_MAX]",
            help="the fingers' friction coefficient on the objects, or a range drawn per press "
            "(default 0: frictionless)",
        )

    train = sub.add_parser("train", help="train the learned models").add_subparsers(
        dest="train_command", required=True
    )
    train_contact = train.add_parser("contact", help="the contact DGCNN (and the KNN baseline)")
    train_contact.add_argument("--data", action="append", required=True, help="dataset folder(s)")
    train_contact.add_argument("--out", required=True, help="checkpoint file (.pt)")
    train_contact.add_argument("--epochs", type=int, help="passes over the data (default 16)")
    train_contact.add_argument("--minutes", type=float, help="wall-clock budget (default 55)")
    train_contact.add_argument("--threads", type=int, help="torch CPU threads (default 1)")
    train_contact.add_argument(
        "--workers", type=int, default=1, help="processes preparing the ARAP inputs"
    )
    add_backend_arguments(train_contact, "the ARAP inputs' shards")
    train_contact.set_defaults(func=_train_contact)


def _friction_range(text: str) -> tuple[float, float]:
    """`--friction`: one coefficient, or a range LOW,HIGH drawn per press, all >= 0."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or not 0.0 <= values[0] <= values[1]:
        raise argparse.ArgumentTypeError(
            f"{text!r}: needs a coefficient or a range LOW,HIGH with 0 <= LOW <= HIGH, e.g. 0.3,0.8"
        )
    return values


def _dataset_params(args: argparse.Namespace):
    from moecare_tasks.sim.dataset import DatasetParams

    return DatasetParams(friction_coefficient=args.friction)


def _sim_dataset(args: argparse.Namespace) -> int:
    from moecare_tasks.sim.dataset import generate_dataset

    def show(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    with shard_backend(args) as backend:
        report = generate_dataset(
            args.n,
            Path(args.out),
            workers=args.workers,
            seed=args.seed,
            shard_size=args.shard_size,
            progress=show,
            params=_dataset_params(args),
            **backend,
        )
    print(report)
    return 0


def _sim_bench(args: argparse.Namespace) -> int:
    from moecare_tasks.sim.bench import bench

    result = bench(n_samples=args.n, seed=args.seed, params=_dataset_params(args))
    print(json.dumps(result, indent=2))
    return 0


def _train_contact(args: argparse.Namespace) -> int:
    import dataclasses

    from moecare_tasks.training.contact import TrainConfig, train_contact

    def show(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    config = TrainConfig()
    changes = {"epochs": args.epochs, "max_minutes": args.minutes, "threads": args.threads}
    config = dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})
    data = [Path(d) for d in args.data]
    with shard_backend(args) as backend:
        metrics = train_contact(
            data if len(data) > 1 else data[0],
            Path(args.out),
            config,
            show,
            args.workers,
            **backend,
        )
    print(json.dumps(metrics, indent=2))
    return 0
