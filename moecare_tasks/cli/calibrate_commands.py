"""`calibrate`: calibrations on a known object."""

from __future__ import annotations

import argparse


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the `moecare` parser."""
    calibrate = sub.add_parser("calibrate", help="calibrations on a known object").add_subparsers(
        dest="calibrate_command", required=True
    )
    offset = calibrate.add_parser(
        "contact-offset",
        help="how far contacts lie outside the surface (hair), on the canonical head form",
    )
    offset.add_argument(
        "tree", nargs="?", default="map_scalp", help="probing tree (map_scalp: the head, no care)"
    )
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
