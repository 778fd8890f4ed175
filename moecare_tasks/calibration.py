"""`moecare calibrate contact-offset`: measure how far the contacts lie outside the surface,
on a head form of known shape at a known pose, wearing the hair to calibrate for.

The head form has the haircare prior's shape (the canonical fsaverage head) and sits at the
config's `subject.pose`; in the simulator that is `subject.head.randomize=false`, which this
command sets. The haircare tree probes it with the surface model's offset at 0, and the
offset is the median over probes of the contacts' signed distance to the known surface
(`perception/offset_calibration.py`). The run folder's `contact_offset.json` (and `--save
FILE`) is a calibration file recording the contact estimator, hair and finger template it was
made for; later runs on people with that hair name it as `perception.contact_offset: FILE`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from moecare_tasks.contact_offset_file import save_contact_offset
from moecare_tasks.errors import InputError
from moecare_tasks.perception_setup import task_prior
from perception.offset_calibration import ContactOffsetFit, fit_contact_offset
from perception.priors import PlacedPrior

RESULT_FILE = "contact_offset.json"


def calibration_assignments(assignments: list[str], backend: str) -> list[str]:
    """The run's overrides: the user's, then the surface model's offset at 0 and, on the
    simulated rig, the canonical head form (later assignments win)."""
    forced = ["perception.surface.contact_offset_m=0.0", "perception.contact_offset=null"]
    if backend == "sim":
        forced.append("subject.head.randomize=false")
    return [*assignments, *forced]


def calibrate_contact_offset(
    tree: str,
    config_path: str | Path | None,
    assignments: list[str],
    out_dir: str | Path | None,
    progress: Callable[[str], None] | None = None,
    save: str | Path | None = None,
) -> tuple[ContactOffsetFit, Path]:
    """Probe the head form with `tree` and fit the contact offset; returns it and the run
    folder (which keeps the run's files and the calibration file `contact_offset.json`, also
    written to `save` when given).

    Raises:
        InputError: the tree or config is invalid, or the task is not haircare.
        RuntimeError: the run ended without any contact to calibrate on.
    """
    from moecare_tasks.config import load_config
    from moecare_tasks.runner import Session, split_overrides
    from moecare_tasks.tree_files import resolve_tree
    from moecare_tasks.tree_language import load_tree

    tree_overrides, config_overrides = split_overrides(assignments)
    spec = load_tree(resolve_tree(tree), tree_overrides)
    config = load_config(config_path or spec.config, config_overrides)
    if config.perception.task != "haircare":
        raise InputError(
            f"calibrate contact-offset needs the haircare task (its prior is the head form's "
            f"shape); the config's perception.task is {config.perception.task!r}"
        )
    forced = calibration_assignments(assignments, config.rig.backend)
    session = Session(tree, config_path, forced, out_dir, progress)
    config = session.config
    outcome = session.run()
    contacts = outcome.folder / "probe_contacts.npz"
    if not contacts.exists():
        raise RuntimeError(f"the calibration run recorded no contacts ({outcome.folder})")
    data = np.load(contacts)
    known = PlacedPrior(task_prior("haircare"), config.subject.pose.matrix())
    fit = fit_contact_offset(data["points_m"], data["probe_index"], known.sdf)
    result = {**fit.as_dict(), "run_status": outcome.status, "tree": tree}
    for path in (outcome.folder / RESULT_FILE, *([save] if save else [])):
        save_contact_offset(path, fit.offset_m, config, result)
    return fit, outcome.folder
