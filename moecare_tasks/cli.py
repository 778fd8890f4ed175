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
    moecare bench pipeline [--json FILE] [--presses N]
    moecare train contact --data DIR [--data DIR ...] --out FILE [--backend local|ray] [--address A]
    moecare calibrate template [--config FILE] [--set k=v ...] [--out FILE]
    moecare record --out DIR [--config FILE] [--set k=v ...] [--frames N]
    moecare results [--from DIR] [--out FILE] [--check]

Exit codes: 0 success, 1 the tree (or a bench goal) failed, 2 bad input.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from moecare_tasks.errors import InputError

EXIT_BAD_INPUT = 2


def _run(args: argparse.Namespace) -> int:
    from moecare_tasks.progress import ProbeProgress
    from moecare_tasks.runner import run_task

    assignments = list(args.set or [])
    if args.rig:
        assignments.append(f"rig.backend={args.rig}")
        if args.rig == "mock" and not args.config:
            args.config = Path(__file__).resolve().parent.parent / "configs" / "mock.yaml"
    if args.check:
        return _run_check(args, assignments)
    bar = ProbeProgress()
    observers: list = [bar]
    if args.rerun:
        from moecare_tasks.viz import require_rerun

        require_rerun("--rerun")
        from moecare_tasks.viz.live import RerunRecorder

        observers.append(RerunRecorder(args.rerun))
    outcome = run_task(
        args.tree,
        args.config,
        assignments,
        args.out,
        bar.line,
        observers,
        overwrite=args.overwrite,
    )
    metrics = outcome.metrics
    print(
        f"{metrics['tree']}: {outcome.status} — {metrics['n_probes']} probes "
        f"({metrics['n_probes_failed']} failed), max force {metrics['max_force_n']:.2f} N, "
        f"{metrics['wall_time_s']:.1f} s wall, {metrics['sim_time_s']:.1f} s rig time "
        f"(real-time factor {metrics['real_time_factor']:.2f})"
    )
    if metrics.get("message"):
        label = "cause" if outcome.status != "success" else "note"
        print(f"  {label}: {metrics['message']}")
    print(f"  run folder: {outcome.folder}")
    if args.rerun:
        print(f"  recording: {args.rerun} (open it with: rerun {args.rerun})")
    return outcome.exit_code


def _view(args: argparse.Namespace) -> int:
    from moecare_tasks.viz import require_rerun

    require_rerun("moecare view")
    from moecare_tasks.viz.from_folder import record_folder

    out = Path(args.out) if args.out else Path(args.run_dir) / "recording.rrd"
    record_folder(args.run_dir, out)
    print(f"wrote {out} (open it with: rerun {out})")
    return 0


def _run_check(args: argparse.Namespace, assignments: list[str]) -> int:
    """`moecare run TREE --check`: validate everything a run would use; build nothing."""
    from moecare_tasks.run_folder import check_run_folder
    from moecare_tasks.runner import check_task

    spec, config = check_task(args.tree, args.config, assignments)
    if args.out:
        check_run_folder(Path(args.out), args.overwrite)
    limits = config.rig.limits
    print(
        f"{spec.name} ({spec.file}): valid on the {config.rig.backend} rig; force ceiling "
        f"{limits.force_ceiling_n} N, speed {limits.speed_mps} m/s; subject {config.subject.kind}"
        f"{f' ({config.subject.mesh})' if config.subject.mesh else ''}; perception "
        f"{config.perception.backend}"
    )
    return 0


def _calibrate_contact_offset(args: argparse.Namespace) -> int:
    from moecare_tasks.calibration import calibrate_contact_offset
    from moecare_tasks.runner import print_progress

    assignments = [f"n_probes={args.probes}", *(args.set or [])]
    fit, folder = calibrate_contact_offset(
        args.tree, args.config, assignments, args.out, print_progress, args.save
    )
    per_probe = ", ".join(f"{1e3 * v:.2f}" for v in fit.per_probe_m)
    print(
        f"contact offset {1e3 * fit.offset_m:.2f} mm (spread {1e3 * fit.spread_m:.2f} mm over "
        f"{len(fit.per_probe_m)} probes, {fit.n_contacts} contacts); per probe: {per_probe} mm"
    )
    saved = args.save or folder / "contact_offset.json"
    print(f"  use it: --set perception.contact_offset={saved} (or name it in the config)")
    print(f"  run folder: {folder}")
    return 0


def _calibrate_template(args: argparse.Namespace) -> int:
    from moecare_tasks.runner import print_progress
    from moecare_tasks.template_calibration import calibrate_template

    cal = calibrate_template(args.config, args.set or [], args.out, print_progress)
    moved_mm = 1e3 * max(sum(v * v for v in row) ** 0.5 for row in cal.marker_offsets_m)
    print(
        f"template: length x{cal.length_scale:.4f}, stiffness x{cal.youngs_scale:.3f}, markers "
        f"moved {moved_mm:.2f} mm at most; "
        f"{cal.residual_mm:.3f} mm RMS over {cal.n_views} views"
    )
    print(f"  use it: --set perception.template={args.out}")
    return 0


def _tree_validate(args: argparse.Namespace) -> int:
    from moecare_tasks.tree_files import resolve_tree
    from moecare_tasks.tree_language import validate_files

    errors, files = [], []
    for name in args.files:  # paths, or names in trees/ as `run` and `show` take them
        try:
            files.append(str(resolve_tree(name)))
        except InputError as exc:
            errors.append(exc)
    errors += validate_files(files)
    for error in errors:
        print(error.format(), file=sys.stderr)
    if not errors:
        print(f"{len(args.files)} tree file(s) valid")
    return EXIT_BAD_INPUT if errors else 0


def _tree_show(args: argparse.Namespace) -> int:
    from moecare_tasks.tree_files import resolve_tree
    from moecare_tasks.tree_language import load_tree
    from moecare_tasks.tree_render import render_dot, render_png, render_text

    spec = load_tree(resolve_tree(args.file))
    if args.format == "text":
        text = render_text(spec)
    elif args.format == "dot":
        text = render_dot(spec)
    else:
        out = Path(args.out or f"{spec.name}.png")
        render_png(spec, out)
        print(f"wrote {out}")
        return 0
    if args.out:
        Path(args.out).write_text(text, encoding="utf-8")
        print(f"wrote {args.out}")
    else:
        print(text)
    return 0


def _tree_export(args: argparse.Namespace) -> int:
    from moecare_tasks.btcpp_xml import export_btcpp
    from moecare_tasks.tree_files import resolve_tree
    from moecare_tasks.tree_language import dump_resolved, load_tree

    path = resolve_tree(args.file)
    spec = load_tree(path)  # only a valid tree is exported
    out = Path(args.out) if args.out else None
    if args.format == "yaml":
        text = dump_resolved(spec)
    else:
        if path.suffix.lower() == ".xml":
            raise InputError(f"{path} is BT.CPP XML already", hint="--format yaml writes YAML")
        text = export_btcpp(path, out.parent if out else None)
    if out:
        out.write_text(text, encoding="utf-8")
        print(f"wrote {out}")
    else:
        print(text, end="")
    return 0


def _skills(args: argparse.Namespace) -> int:
    from moecare_tasks.skill_catalogue import catalogue, format_catalogue, node_kinds

    if args.json:
        print(json.dumps({"skills": catalogue(), "node_kinds": node_kinds()}, indent=2))
    else:
        print(format_catalogue())
    return 0


def _positive_int(text: str) -> int:
    """A count >= 1 (samples, workers, shard size)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: needs a whole number >= 1")
    return value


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


@contextlib.contextmanager
def _backend(args: argparse.Namespace) -> Iterator[dict]:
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


def _sim_dataset(args: argparse.Namespace) -> int:
    from moecare_tasks.sim.dataset import generate_dataset

    def show(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    with _backend(args) as backend:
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


def _write_rows(path: str | None, rows: list[dict]) -> None:
    """Write bench rows as JSON (atomically), so an interrupted bench keeps what it measured."""
    if path:
        from moecare_tasks.run_folder import write_atomic

        write_atomic(Path(path), json.dumps(rows, indent=2))


def _results(args: argparse.Namespace) -> int:
    from moecare_tasks import results

    source = Path(args.source) if args.source else results.RESULTS_DIR
    out = Path(args.out) if args.out else results.RESULTS_PAGE
    return results.write_or_check(source, out, args.check)


def _bench_shape(args: argparse.Namespace) -> int:
    import dataclasses

    from moecare_tasks.benches import shape
    from moecare_tasks.sim.variation import VariationConfig

    config = shape.ShapeBenchConfig()
    if args.frames:
        config = dataclasses.replace(config, frames=args.frames)
    plan = [(row, VariationConfig(), False) for row in (*shape.DEFAULT_ROWS, shape.HAIR_ROW)]
    if args.variation is not None:
        plan = shape.variation_rows(args.variation, args.factor)
    elif args.factor:
        raise InputError("--factor needs --variation SEED")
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
        _write_rows(args.json, rows)
    print(shape.format_table(rows))
    return _report_goals(shape.goals(rows))


def _bench_pipeline(args: argparse.Namespace) -> int:
    import dataclasses

    from moecare_tasks.benches import pipeline

    config = pipeline.PipelineBenchConfig()
    if args.presses:
        config = dataclasses.replace(config, presses=args.presses)

    def show(line: str) -> None:
        print(f"  {line}", file=sys.stderr, flush=True)

    rows, agreement = pipeline.run_pipeline_bench(config, show)
    _write_rows(args.json, rows)
    print(pipeline.format_table(rows))
    print(f"fast vs reference: {json.dumps(agreement)}")
    return _report_goals(pipeline.goals(rows, agreement))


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
    if args.variation is not None:
        plan = variation_plan(args.variation, args.factor)
    elif args.factor:
        raise InputError("--factor needs --variation SEED")
    rows: list[dict] = []
    for variation, calibrated in plan:
        varied = dataclasses.replace(config, variation=variation, calibrated=calibrated)
        rows.extend(contact.run_contact_bench(varied))
        _write_rows(args.json, rows)
    print(contact.format_table(rows))
    return _report_goals(contact.goals(rows))


def _bench_faults(args: argparse.Namespace) -> int:
    from moecare_tasks.benches import faults

    def show(line: str) -> None:
        print(f"  {line}", file=sys.stderr, flush=True)

    sim_runs = args.runs // 10 if args.sim_runs is None else args.sim_runs
    if not 0 <= sim_runs <= args.runs:
        raise InputError(f"--sim-runs {sim_runs} must be within 0..--runs ({args.runs})")
    table, _ = faults.run_campaign(args.runs - sim_runs, sim_runs, args.seed, show)
    _write_rows(args.json, table)
    print(faults.format_table(table))
    return _report_goals(faults.goals(table))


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
        variation=args.variation,
        factor=args.factor,
        calibrated=args.calibrated,
    )
    if args.factor and args.variation is None:
        raise InputError("--factor needs --variation SEED")
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path("runs") / f"bench-surface-{stamp}"
    print(f"bench folder: {out} (rerun with --out {out} to resume)", file=sys.stderr)
    rows = surface.run_surface_bench(config, out)
    _write_rows(args.json, rows)
    print(surface.format_table(rows))
    return _report_goals(surface.goals(rows))


def _surface_perf(args: argparse.Namespace) -> int:
    import torch

    from perception.gp_surface import perf_report

    torch.set_num_threads(args.threads)
    report = perf_report()
    rows = [report]
    _write_rows(args.json, rows)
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
    return _report_goals(goals)


def _train_contact(args: argparse.Namespace) -> int:
    import dataclasses

    from moecare_tasks.training.contact import TrainConfig, train_contact

    def show(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    config = TrainConfig()
    changes = {"epochs": args.epochs, "max_minutes": args.minutes, "threads": args.threads}
    config = dataclasses.replace(config, **{k: v for k, v in changes.items() if v is not None})
    data = [Path(d) for d in args.data]
    with _backend(args) as backend:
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


def _report_goals(goals: dict[str, bool]) -> int:
    for name, met in goals.items():
        print(f"goal {name}: {'met' if met else 'NOT met'}")
    return 0 if all(goals.values()) else 1


def _record(args: argparse.Namespace) -> int:
    from moecare_tasks.config import load_config
    from moecare_tasks.rigs.recording import record
    from moecare_tasks.typed_yaml import parse_assignments
    from moecare_tasks.wiring import make_rig

    config = load_config(args.config, parse_assignments(args.set or []))
    rig = make_rig(config)
    try:
        n = record(
            rig.camera,
            Path(args.out),
            step=lambda: rig.step(1.0 / config.rig.tick_hz),
            clock=rig.clock,
            n_frames=args.frames,
        )
    finally:
        rig.close()
    print(f"recorded {n} frames to {args.out}")
    return 0


def _add_variation_arguments(command: argparse.ArgumentParser) -> None:
    from moecare_tasks.sim.variation import FACTORS

    command.add_argument(
        "--variation",
        type=int,
        metavar="SEED",
        help="simulate a MOE that differs from its template (this seed): rows uncalibrated, "
        "calibrated, and per factor alone",
    )
    command.add_argument(
        "--factor", choices=FACTORS, help="with --variation: vary only this factor"
    )


def _add_backend_arguments(command: argparse.ArgumentParser, what: str) -> None:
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="moecare", description="MOE-Care task application")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run a tree on a rig (default: the simulated rig)")
    run.add_argument("tree", help="tree file, or a name in trees/ (haircare, dressing)")
    run.add_argument("--config", help="config file (default configs/sim.yaml)")
    run.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a tree parameter (n_probes=10) or a config key (rig.tick_hz=100)",
    )
    run.add_argument("--out", help="run folder (default runs/<tree>-<time>)")
    run.add_argument(
        "--overwrite", action="store_true", help="replace the run already in the --out folder"
    )
    run.add_argument(
        "--check",
        action="store_true",
        help="validate the tree, config, the files they name and the limits; run nothing "
        "(exit 0 or 2)",
    )
    run.add_argument(
        "--rig", choices=["sim", "mock", "real"], help="shortcut for --set rig.backend=NAME"
    )
    run.add_argument(
        "--rerun", metavar="FILE.rrd", help="record the run for the rerun viewer (extra [viz])"
    )
    run.set_defaults(func=_run)

    view = sub.add_parser("view", help="a finished run folder as a rerun recording (extra [viz])")
    view.add_argument("run_dir", help="the run folder")
    view.add_argument("--out", help="recording to write (default RUN_DIR/recording.rrd)")
    view.set_defaults(func=_view)

    results_cmd = sub.add_parser("results", help="docs/RESULTS.md from the benches' JSON")
    results_cmd.add_argument(
        "--from", dest="source", help="folder of results JSON (default docs/results)"
    )
    results_cmd.add_argument("--out", help="page to write (default docs/RESULTS.md)")
    results_cmd.add_argument(
        "--check", action="store_true", help="write nothing; exit 1 if the page is stale"
    )
    results_cmd.set_defaults(func=_results)

    tree = sub.add_parser("tree", help="validate or draw tree files").add_subparsers(
        dest="tree_command", required=True
    )
    validate = tree.add_parser("validate", help="check tree files; exit 0 if valid, 2 if not")
    validate.add_argument("files", nargs="+", help="tree files, or names in trees/")
    validate.set_defaults(func=_tree_validate)
    show = tree.add_parser("show", help="print or draw a tree")
    show.add_argument("file", help="tree file, or a name in trees/")
    show.add_argument("--format", choices=["text", "dot", "png"], default="text")
    show.add_argument("--out", help="write to this file")
    show.set_defaults(func=_tree_show)
    export = tree.add_parser("export", help="write a tree as BT.CPP v4 XML (Groot2) or YAML")
    export.add_argument("file", help="tree file (YAML or BT.CPP XML), or a name in trees/")
    export.add_argument(
        "--format",
        choices=["btcpp", "yaml"],
        default="btcpp",
        help="btcpp: BT.CPP v4 XML with its TreeNodesModel; yaml: the tree as run (inlined)",
    )
    export.add_argument("--out", help="write to this file (default: stdout)")
    export.set_defaults(func=_tree_export)

    skills = sub.add_parser(
        "skills", help="list every skill with its parameters and blackboard keys"
    )
    skills.add_argument("--json", action="store_true", help="machine-readable catalogue")
    skills.set_defaults(func=_skills)

    sim = sub.add_parser("sim", help="the simulator's dataset and benchmark").add_subparsers(
        dest="sim_command", required=True
    )
    dataset = sim.add_parser("dataset", help="generate the contact dataset (resumable)")
    dataset.add_argument("--n", type=_positive_int, required=True, help="number of samples")
    dataset.add_argument("--out", required=True, help="dataset folder")
    dataset.add_argument("--workers", type=_positive_int, default=1)
    dataset.add_argument("--seed", type=int, default=0)
    dataset.add_argument(
        "--shard-size", type=_positive_int, default=500, help="samples per shard, the unit of work"
    )
    _add_backend_arguments(dataset, "shards")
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

    benches = sub.add_parser("bench", help="the paper's evaluations, in simulation").add_subparsers(
        dest="bench_command", required=True
    )
    shape = benches.add_parser("shape", help="Table I: finger shape estimation (ARAP) vs open3d")
    shape.add_argument("--json", help="write the table's rows to this JSON file")
    shape.add_argument("--frames", type=int, help="pressing frames per row (default: the bench's)")
    _add_variation_arguments(shape)
    shape.set_defaults(func=_bench_shape)
    pipeline_bench = benches.add_parser(
        "pipeline", help="the per-frame perception chain on one core, reference vs fast path"
    )
    pipeline_bench.add_argument("--json", help="write the rows to this JSON file")
    pipeline_bench.add_argument("--presses", type=int, help="recorded presses (default 4)")
    pipeline_bench.set_defaults(func=_bench_pipeline)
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
    _add_variation_arguments(contact_bench)
    contact_bench.set_defaults(func=_bench_contact)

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
    _add_variation_arguments(surface_bench)
    surface_bench.add_argument(
        "--calibrated",
        action="store_true",
        help="calibrate the template on the (varied) rig first, and the wig's offset with it",
    )
    surface_bench.set_defaults(func=_bench_surface)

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
    _add_backend_arguments(train_contact, "the ARAP inputs' shards")
    train_contact.set_defaults(func=_train_contact)

    calibrate = sub.add_parser("calibrate", help="calibrations on a known object").add_subparsers(
        dest="calibrate_command", required=True
    )
    offset = calibrate.add_parser(
        "contact-offset",
        help="how far contacts lie outside the surface (hair), on the canonical head form",
    )
    offset.add_argument("tree", nargs="?", default="haircare", help="probing tree (haircare)")
    offset.add_argument("--config", help="config file (default: the tree's, or configs/sim.yaml)")
    offset.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override (subject.hair_thickness_m=...)",
    )
    offset.add_argument("--probes", type=int, default=8, help="probes on the form")
    offset.add_argument("--out", help="run folder (default runs/<tree>-<time>)")
    offset.add_argument(
        "--save", help="also write the calibration file here (e.g. calibrations/NAME.json)"
    )
    offset.set_defaults(func=_calibrate_contact_offset)
    template = calibrate.add_parser(
        "template",
        help="fit the finger template (markers, length, stiffness, camera mount) to the free "
        "fingers as the camera sees them: the bring-up step before the first press",
    )
    template.add_argument("--config", help="config file (default configs/sim.yaml)")
    template.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a key")
    template.add_argument("--out", default="template.json", help="calibration file to write")
    template.set_defaults(func=_calibrate_template)

    rec = sub.add_parser("record", help="record wrist-camera frames to a folder (for replay)")
    rec.add_argument("--out", required=True, help="folder to write")
    rec.add_argument("--config", help="config file (default configs/sim.yaml)")
    rec.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key")
    rec.add_argument("--frames", type=int, default=30, help="frames to record")
    rec.set_defaults(func=_record)
    return parser


def _one_thread_per_pool() -> None:
    """Keep BLAS and OpenMP pools (numpy, scipy, open3d, torch) to one thread unless the
    environment says otherwise: the simulator's and perception's matrices are small, and
    threads that wait for each other on a busy 2-core machine cost more than they give.
    Set before those libraries load (the commands import them lazily)."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, "1")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _one_thread_per_pool()
    try:
        return args.func(args)
    except InputError as error:
        print(error.format(), file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
