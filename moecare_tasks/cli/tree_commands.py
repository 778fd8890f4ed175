"""Tree files and skills: `tree validate|show|export`, `skills`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from moecare_tasks.cli.common import EXIT_BAD_INPUT
from moecare_tasks.errors import InputError


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add this module's commands to the `moecare` parser."""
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
    from moecare_tasks.btcpp_writer import export_btcpp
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
