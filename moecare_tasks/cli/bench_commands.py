"""`bench shape|pipeline|solver|contact|dressing|faults|haircare|surface` (the paper's evaluations,
in simulation) and `results` (the results page from their JSON)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from moecare_tasks.cli.common import report_goals, write_rows
from moecare_tasks.errors import InputError


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the `moecare` parser."""
    results_cmd = sub.add_parser("results", help="docs/RESULTS.md from the benches' JSON")
    results_cmd.add_argument(
        "--from", dest="source", help="folder of results JSON (default docs/results)"
    )
    results_cmd.add_argument("--out", help="page to write (default docs/RESULTS.md)")
    results_cmd.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 if the page is stale"
    )
    results_cmd.set_defaults(func=_results)

    benches = sub.add_parser("bench", help="the paper's evaluations, in simulation").add_subparsers(
        dest="bench_command", required=True
    )
    shape = benches.add_parser("shape", help="Table I: finger shape estimation (ARAP) vs open3d")
    shape.add_argument("--json", help="write the table's rows to this JSON file")
    shape.add_argument("--frames", type=int, help="pressing frames per row (default: the bench's)")
    add_variation_arguments(shape)
    shape.set_defaults(func=_bench_shape)
    pipeline_bench = benches.add_parser(
        "pipeline", help="the per-frame perception chain on one core, reference vs fast path"
    )
    pipeline_bench.add_argument("--json", help="write the rows to this JSON file")
    pipeline_bench.add_argument("--presses", type=int, help="recorded presses (default 4)")
    pipeline_bench.set_defaults(func=_bench_pipeline)
    solver_bench = benches.add_parser(
        "solver", help="the simulated rig's finger solves of a run, replayed, ours vs a peer"
    )
    solver_bench.add_argument("--json", help="write the rows to this JSON file")
    solver_bench.add_argument("--tree", default="haircare", help="the task whose run is logged")
    solver_bench.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override for the run (default: n_probes=3 and max_strokes=1 when none is given)",
    )
    solver_bench.add_argument(
        "--against",
        action="append",
        metavar="KEY=VALUE",
        help="the peer's override (default: moe.newton.linear_solver=splu)",
    )
    solver_bench.set_defaults(func=_bench_solver)
    contact_bench = benches.add_parser(
        "contact", help="Table II: contact localisation, ours vs KNN and the geometric extreme"
    )
    contact_bench.add_argument("--json", help="write the table's rows to this JSON file")
    contact_bench.add_argument(
        "--checkpoint",
        help="contact DGCNN checkpoint (default: the shipped one; the KNN baseline beside it)",
    )
    contact_bench.add_argument(
        "--conditions",
        type=_row_counts,
        default=(30, 30, 15),
        help="contact conditions per row: bald,wig,arm (default 30,30,15)",
    )
    contact_bench.add_argument(
        "--head-seed", type=int, default=7001, help="seed of the head (bald and wig rows)"
    )
    contact_bench.add_argument("--arm-seed", type=int, default=7002, help="seed of the arm")
    add_variation_arguments(contact_bench)
    contact_bench.set_defaults(func=_bench_contact)

    dressing_bench = benches.add_parser(
        "dressing", help="the sleeve's path on the mapped arm, on the prior alone, on the gown"
    )
    dressing_bench.add_argument("--json", help="write the rows to this JSON file")
    dressing_bench.add_argument(
        "--seeds",
        type=lambda text: tuple(int(v) for v in text.split(",")),
        help="arm seeds, e.g. 101,102,103 (default the bench's)",
    )
    dressing_bench.add_argument(
        "--mesh-arms",
        type=lambda text: tuple(
            (int(seed), float(elbow))
            for seed, elbow in (item.split(":") for item in text.split(",") if item)
        ),
        help="sculpted arm meshes as SEED:ELBOW_RAD, e.g. 201:0.87 ('' for none)",
    )
    dressing_bench.add_argument("--probes", type=int, help="probes of the mapped arm (default 10)")
    dressing_bench.set_defaults(func=_bench_dressing)

    faults_bench = benches.add_parser(
        "faults", help="the fault campaign: faults injected into runs, the safety promise checked"
    )
    faults_bench.add_argument(
        "--runs", type=int, default=220, help="injections in all, one per run (default 220)"
    )
    faults_bench.add_argument(
        "--sim-runs", type=int, help="of them on the simulated rig (default a tenth; the rest mock)"
    )
    faults_bench.add_argument("--seed", type=int, default=0)
    faults_bench.add_argument("--json", help="write the table's rows to this JSON file")
    faults_bench.set_defaults(func=_bench_faults)

    haircare_bench = benches.add_parser(
        "haircare", help="comb strokes on seeded heads: on the map, the prior alone, the hair"
    )
    haircare_bench.add_argument("--json", help="write the table's rows to this JSON file")
    haircare_bench.add_argument("--heads", type=int, default=2, help="seeded heads (default 2)")
    haircare_bench.add_argument("--seed", type=int, default=101, help="first head's seed")
    haircare_bench.add_argument("--probes", type=int, default=6, help="probes of the map rows")
    haircare_bench.add_argument("--strokes", type=int, default=2, help="strokes per run")
    haircare_bench.add_argument(
        "--variants", default="mapped,prior,hair", help="rows per head (default all three)"
    )
    haircare_bench.add_argument("--out", help="folder for the runs (default runs/bench-haircare-*)")
    haircare_bench.set_defaults(func=_bench_haircare)

    surface_bench = benches.add_parser(
        "surface", help="Table III: surface reconstruction, three methods, active vs fixed"
    )
    surface_bench.add_argument("--json", help="write all rows (table and curves) to this file")
    surface_bench.add_argument("--out", help="bench folder (runs kept; rerun to resume)")
    surface_bench.add_argument("--subjects", default="bald,wig,arm", help="comma-separated")
    surface_bench.add_argument("--strategies", default="active,fixed", help="comma-separated")
    surface_bench.add_argument("--probes", type=int, default=30, help="probe budget per run")
    surface_bench.add_argument(
        "--fixed-probes", type=int, default=0, help="probe budget of the fixed runs (0: --probes)"
    )
    surface_bench.add_argument("--workers", type=int, default=1, help="runs in parallel")
    surface_bench.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="override for every run"
    )
    surface_bench.add_argument(
        "--perf", action="store_true", help="time the GP update and scoring vs an exact refit"
    )
    surface_bench.add_argument("--threads", type=int, default=2, help="torch threads (--perf)")
    add_variation_arguments(surface_bench)
    surface_bench.add_argument(
        "--calibrated",
        action="store_true",
        help="calibrate the template on the (varied) rig first, and the wig's offset with it",
    )
    surface_bench.set_defaults(func=_bench_surface)


def _row_counts(text: str) -> tuple[int, int, int]:
    """`--conditions`: three counts >= 0, for the bald, wig and arm rows."""
    try:
        counts = tuple(int(n) for n in text.split(","))
    except ValueError:
        counts = ()
    if len(counts) != 3 or min(counts) < 0:
        raise argparse.ArgumentTypeError(
            f"{text!r}: needs three counts >= 0 for bald,wig,arm, e.g. 30,30,15"
        )
    return counts


def _bench_shape(args: argparse.Namespace) -> int:
    import dataclasses

    from moecare_tasks.benches import shape
    from moecare_tasks.sim.settings import VariationConfig

    config = shape.ShapeBenchConfig()
    if args.frames:
        config = dataclasses.replace(config, frames=args.frames)
    plan = [(row, VariationConfig(), False) for row in (*shape.DEFAULT_ROWS, shape.HAIR_ROW)]
    if check_variation(args) is not None:
        plan = shape.variation_rows(args.variation, args.factor)
    rows: list[dict] = []
    for (condition, markers, hair), variation, calibrated in plan:
        rows.append(shape.run_row(condition, markers, hair, config, None, variation, calibrated))
        varied = "" if variation.seed is None else f", varied {variation.factor or 'all'}"
        print(
            f"  {condition}, {markers} markers/finger{', hair' if hair else ''}{varied}"
            f"{', calibrated' if calibrated else ''}: {rows[-1]['avg_cd_mm']:.2f} mm avg",
            file=sys.stderr,
            flush=True,
        )
        write_rows(args, rows, "Shape estimation (the paper's Table I)")
    print(shape.format_table(rows))
    return report_goals(shape.goals(rows))


def _bench_pipeline(args: argparse.Namespace) -> int:
    import dataclasses

    from moecare_tasks.benches import pipeline

    config = pipeline.PipelineBenchConfig()
    if args.presses:
        config = dataclasses.replace(config, presses=args.presses)

    def show(line: str) -> None:
        print(f"  {line}", file=sys.stderr, flush=True)

    rows, agreement = pipeline.run_pipeline_bench(config, show)
    write_rows(args, rows, "Per-frame perception on one core")
    print(pipeline.format_table(rows))
    print(f"fast vs reference: {json.dumps(agreement)}")
    return report_goals(pipeline.goals(rows, agreement))


def _bench_solver(args: argparse.Namespace) -> int:
    from moecare_tasks.benches import solver

    default = solver.SolverBenchConfig()
    config = solver.SolverBenchConfig(
        tree=args.tree,
        assignments=tuple(args.set) if args.set else default.assignments,
        against=tuple(args.against) if args.against else default.against,
    )

    def show(line: str) -> None:
        print(f"  {line}", file=sys.stderr, flush=True)

    rows = solver.run_solver_bench(config, show)
    write_rows(args, rows, "The simulated rig's finger solves, replayed")
    print(solver.format_table(rows))
    return report_goals(solver.goals(rows))


def _bench_contact(args: argparse.Namespace) -> int:
    import dataclasses

    from moecare_tasks.benches import contact
    from moecare_tasks.benches.varied import variation_plan

    config = contact.ContactBenchConfig(
        conditions=args.conditions,
        head_seed=args.head_seed,
        arm_seed=args.arm_seed,
        checkpoint=args.checkpoint or "",
    )
    plan = [(config.variation, False)]
    if check_variation(args) is not None:
        plan = variation_plan(args.variation, args.factor)
    rows: list[dict] = []
    for variation, calibrated in plan:
        varied = dataclasses.replace(config, variation=variation, calibrated=calibrated)
        rows.extend(contact.run_contact_bench(varied))
        write_rows(args, rows, "Contact estimation (the paper's Table II)")
    print(contact.format_table(rows))
    return report_goals(contact.goals(rows))


def _bench_dressing(args: argparse.Namespace) -> int:
    import dataclasses

    from moecare_tasks.benches import dressing

    config = dressing.DressingBenchConfig()
    if args.seeds:
        config = dataclasses.replace(config, seeds=args.seeds)
    if args.mesh_arms is not None:
        config = dataclasses.replace(config, mesh_arms=args.mesh_arms)
    if args.probes:
        config = dataclasses.replace(config, n_probes=args.probes)
    rows = dressing.run_dressing_bench(config, lambda line: print(line, file=sys.stderr))
    write_rows(args, rows, "Dressing: the sleeve's path on the mapped arm, the prior, the gown")
    print(dressing.format_table(rows))
    return report_goals(dressing.goals(rows))


def _bench_faults(args: argparse.Namespace) -> int:
    from moecare_tasks.benches import faults

    def show(line: str) -> None:
        print(f"  {line}", file=sys.stderr, flush=True)

    sim_runs = args.runs // 10 if args.sim_runs is None else args.sim_runs
    if not 0 <= sim_runs <= args.runs:
        raise InputError(f"--sim-runs {sim_runs} must be within 0..--runs ({args.runs})")
    table, _ = faults.run_campaign(args.runs - sim_runs, sim_runs, args.seed, show)
    write_rows(args, table, "Fault campaign")
    print(faults.format_table(table))
    return report_goals(faults.goals(table))


def _bench_haircare(args: argparse.Namespace) -> int:
    import time

    from moecare_tasks.benches import haircare
    from moecare_tasks.cli.common import EXIT_BAD_INPUT
    from moecare_tasks.runner import print_progress

    try:
        config = haircare.HaircareBenchConfig(
            heads=args.heads,
            first_seed=args.seed,
            n_probes=args.probes,
            max_strokes=args.strokes,
            variants=tuple(args.variants.split(",")),
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path("runs") / f"bench-haircare-{stamp}"
    rows = haircare.run_haircare_bench(config, out, print_progress)
    write_rows(args, rows, "Haircare: comb strokes on the map, on the prior alone and on the hair")
    print(haircare.format_table(rows))
    return report_goals(haircare.goals(rows))


def _bench_surface(args: argparse.Namespace) -> int:
    from datetime import datetime

    from moecare_tasks.benches import surface

    if args.perf:
        return _surface_perf(args)
    config = surface.SurfaceBenchConfig(
        subjects=tuple(args.subjects.split(",")),
        strategies=tuple(args.strategies.split(",")),
        n_probes=args.probes,
        fixed_probes=args.fixed_probes,
        workers=args.workers,
        settings=tuple(args.set or ()),
        variation=check_variation(args),
        factor=args.factor,
        calibrated=args.calibrated,
    )
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path("runs") / f"bench-surface-{stamp}"
    print(f"bench folder: {out} (rerun with --out {out} to resume)", file=sys.stderr)
    rows = surface.run_surface_bench(config, out)
    write_rows(args, rows, "Surface reconstruction (the paper's Table III)")
    print(surface.format_table(rows))
    return report_goals(surface.goals(rows))


def _surface_perf(args: argparse.Namespace) -> int:
    import torch

    from perception.gp_surface import perf_report

    torch.set_num_threads(args.threads)
    report = perf_report()
    rows = [report]
    write_rows(args, rows, "GP update and scoring")
    print(
        f"GP surface speed, {report['n_points']} contacts in {report['n_probes']} probes, "
        f"{report['n_candidates']} candidates, {report['torch_threads']} torch threads, "
        f"{report['device']}:"
    )
    print(f"{'model':8} {'obs':>6} {'update ms':>10} {'exact refit ms':>15} {'variance ms':>12}")
    for label in ("raw", "merged", "coarse"):
        print(
            f"{label:8} {report[f'{label}_observations']:6d} {report[f'{label}_update_ms']:10.1f} "
            f"{report[f'{label}_refit_ms']:15.1f} {report[f'{label}_variance_ms']:12.1f}"
        )
    goals = {
        # The surface service merges contacts per voxel before they reach the GP ('merged').
        "update <= 50 ms at 3,000 contacts (merged)": report["merged_update_ms"] <= 50.0,
        "update faster than the exact refit": report["merged_update_ms"]
        < report["merged_refit_ms"],
        "candidate scoring <= 100 ms (coarse twin)": report["coarse_variance_ms"] <= 100.0,
    }
    return report_goals(goals)


def _results(args: argparse.Namespace) -> int:
    from moecare_tasks import results

    source = Path(args.source) if args.source else results.RESULTS_DIR
    out = Path(args.out) if args.out else results.RESULTS_PAGE
    return results.write_or_check(source, out, args.check)


def add_variation_arguments(command: argparse.ArgumentParser) -> None:
    command.add_argument(
        "--variation",
        type=int,
        metavar="SEED",
        help="simulate a MOE that differs from its template (this seed): rows uncalibrated, "
        "calibrated, and per factor alone",
    )
    command.add_argument("--factor", metavar="NAME", help="with --variation: vary only this factor")


def check_variation(args: argparse.Namespace) -> int | None:
    """The --variation seed (None without it), once --factor is checked against it and
    against the factors the simulator varies."""
    if args.factor is None:
        return args.variation
    if args.variation is None:
        raise InputError("--factor needs --variation SEED")
    from moecare_tasks.sim.settings import FACTORS

    if args.factor not in FACTORS:
        raise InputError(
            f"--factor {args.factor!r} is not a variation factor",
            hint=f"one of {', '.join(FACTORS)}",
        )
    return args.variation
