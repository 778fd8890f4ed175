"""Running trees and what surrounds a run: `run` (and `run --check`), `view`, `record`."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the `moecare` parser."""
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

    rec = sub.add_parser("record", help="record wrist-camera frames to a folder (for replay)")
    rec.add_argument("--out", required=True, help="folder to write")
    rec.add_argument("--config", help="config file (default configs/sim.yaml)")
    rec.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key")
    rec.add_argument("--frames", type=int, default=30, help="frames to record")
    rec.set_defaults(func=_record)


def _run(args: argparse.Namespace) -> int:
    from moecare_tasks.progress import ProbeProgress
    from moecare_tasks.runner import run_task

    assignments = list(args.set or [])
    if args.rig:
        assignments.append(f"rig.backend={args.rig}")
        if args.rig == "mock" and not args.config:
            args.config = Path(__file__).resolve().parents[2] / "configs" / "mock.yaml"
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
        f"(real-time factor {metrics['real_time_factor']:.2f}; "
        f"{metrics['cpu_real_time_factor']:.2f} over {metrics['cpu_time_s']:.1f} CPU s)"
    )
    split = metrics.get("wall_split_s")
    if split and metrics["wall_time_s"] > 0:
        shares = sorted(split.items(), key=lambda item: -item[1])
        parts = ", ".join(
            f"{part.replace('_', ' ')} {100 * s / metrics['wall_time_s']:.0f}%"
            for part, s in shares
        )
        print(f"  wall time: {parts}")
    factors = metrics.get("real_time_factor_by_phase")
    if factors:
        listed = ", ".join(f"{phase} {f:.2f}" for phase, f in factors.items())
        print(f"  real-time factor by phase: {listed}")
    if metrics.get("message"):
        label = "cause" if outcome.status != "success" else "note"
        print(f"  {label}: {metrics['message']}")
    print(f"  run folder: {outcome.folder}")
    if args.rerun:
        print(f"  recording: {args.rerun} (open it with: rerun {args.rerun})")
    return outcome.exit_code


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


def _view(args: argparse.Namespace) -> int:
    from moecare_tasks.viz import require_rerun

    require_rerun("moecare view")
    from moecare_tasks.viz.from_folder import record_folder

    out = Path(args.out) if args.out else Path(args.run_dir) / "recording.rrd"
    record_folder(args.run_dir, out)
    print(f"wrote {out} (open it with: rerun {out})")
    return 0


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
