"""The contact-offset calibration as a file the config names (`perception.contact_offset`).

A contact offset holds for the contact estimator, the hair (its thickness and its friction on
the fingers) and the finger template it was measured with: the network's points lie elsewhere
than the tip rule's, 5 mm of hair leaves more under a finger than none, fingers that stick to
the hair press it deeper, and a calibrated template moves the fitted fingers. So the file
records what it was made for, and a config that differs in any of them is refused.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from moecare_tasks.config import REPO_ROOT, AppConfig
from moecare_tasks.errors import InputError
from moecare_tasks.run_folder import write_atomic

CONTACT_OFFSET_FORMAT = "moecare-contact-offset/1"
HAIR_TOLERANCE_M = 1e-4
"""Hair thicknesses closer than this are the same hair, m."""
FRICTION_TOLERANCE = 0.01
"""Friction coefficients closer than this are the same friction (a file without one was
measured frictionless)."""


def resolve(path: str | Path) -> Path:
    """A calibration path as given, or relative to the repository (where `calibrations/` and
    `configs/` are) when it is relative and not found from the working directory."""
    path = Path(path)
    if path.is_absolute() or path.exists() or not (REPO_ROOT / path).exists():
        return path
    return REPO_ROOT / path


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def made_for(config: AppConfig) -> dict:
    """What a contact offset measured under `config` holds for: the estimator (and the
    network's checkpoint), the hair, and the finger template."""
    from perception.contact_model import DEFAULT_CHECKPOINT

    perception = config.perception
    estimator: dict = {"contact": perception.contact}
    if perception.contact == "dgcnn":
        checkpoint = Path(perception.contact_model.checkpoint or DEFAULT_CHECKPOINT)
        estimator["checkpoint"] = checkpoint.name
        estimator["checkpoint_digest"] = _digest(checkpoint) if checkpoint.is_file() else None
    template = perception.template
    return {
        "estimator": estimator,
        "hair_thickness_m": config.subject.hair_thickness_m,
        "friction_coefficient": config.subject.friction_coefficient,
        "template": None if template is None else _digest(resolve(template)),
    }


def save_contact_offset(path: str | Path, offset_m: float, config: AppConfig, fit: dict) -> None:
    """Write a contact-offset calibration measured under `config` (`fit`: its figures)."""
    data = {
        "format": CONTACT_OFFSET_FORMAT,
        "contact_offset_m": float(offset_m),
        "made_for": made_for(config),
        "fit": fit,
    }
    write_atomic(Path(path), json.dumps(data, indent=2) + "\n")


def _mismatches(recorded: dict, wanted: dict) -> list[str]:
    out = []
    if recorded.get("estimator") != wanted["estimator"]:
        out.append(f"estimator {recorded.get('estimator')} (this config: {wanted['estimator']})")
    hair = recorded.get("hair_thickness_m")
    if not isinstance(hair, int | float) or abs(hair - wanted["hair_thickness_m"]) > (
        HAIR_TOLERANCE_M
    ):
        out.append(f"hair {hair} m (this config: {wanted['hair_thickness_m']} m)")
    friction = recorded.get("friction_coefficient", 0.0)
    if not isinstance(friction, int | float) or abs(friction - wanted["friction_coefficient"]) > (
        FRICTION_TOLERANCE
    ):
        out.append(f"friction {friction} (this config: {wanted['friction_coefficient']})")
    if recorded.get("template") != wanted["template"]:
        out.append(
            f"finger template {recorded.get('template') or 'nominal'} "
            f"(this config: {wanted['template'] or 'nominal'})"
        )
    return out


def load_contact_offset(path: str | Path, config: AppConfig) -> float:
    """The offset (m) of the calibration file `path`, checked against `config`.

    Raises:
        InputError: the file is missing or malformed, or was made for another estimator, hair
            friction or finger template.
    """
    key = "perception.contact_offset"
    file = resolve(path)
    if not file.is_file():
        raise InputError(
            f"{key}: no calibration file {path}",
            hint="make one with `moecare calibrate contact-offset --save FILE`, or set it to "
            "null (no offset)",
        )
    try:
        data = json.loads(file.read_text())
        if data.get("format") != CONTACT_OFFSET_FORMAT:
            raise ValueError(f"format {data.get('format')!r}, expected {CONTACT_OFFSET_FORMAT!r}")
        offset = float(data["contact_offset_m"])
        recorded = data["made_for"]
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise InputError(f"{key}: {file} is not a contact-offset calibration ({exc})") from None
    wrong = _mismatches(recorded if isinstance(recorded, dict) else {}, made_for(config))
    if wrong:
        raise InputError(
            f"{key}: {file} was made for another setup: {'; '.join(wrong)}",
            hint="calibrate this one with `moecare calibrate contact-offset --save FILE` "
            "(the hair on the head form), or set perception.contact_offset to null",
        )
    if not -0.02 < offset < 0.02:
        raise InputError(f"{key}: {file}: contact_offset_m {offset} m is out of range")
    return offset
