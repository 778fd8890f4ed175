"""Contact-offset calibrations as files the config names: applied, and refused when made for
another contact estimator, hair (thickness, friction) or finger template; a file that names no
friction was measured frictionless."""

from __future__ import annotations

import json

import pytest

from moecare_tasks.config import load_config
from moecare_tasks.contact_offset_file import load_contact_offset, made_for, save_contact_offset
from moecare_tasks.errors import InputError
from moecare_tasks.perception_setup import surface_settings


def _config(**overrides):
    return load_config(overrides={"perception.contact_offset": "null", **overrides})


def test_the_named_file_sets_the_surface_models_offset(tmp_path):
    config = _config(**{"subject.hair_thickness_m": "0.005"})
    path = tmp_path / "hair.json"
    save_contact_offset(path, 0.0025, config, {"n_probes": 8})
    named = load_config(overrides={"perception.contact_offset": str(path)})
    assert surface_settings(named).contact_offset_m == pytest.approx(0.0025)
    assert surface_settings(_config()).contact_offset_m == 0.0  # none named: the key's own
    recorded = json.loads(path.read_text())["made_for"]
    assert recorded["estimator"]["contact"] == "dgcnn" and recorded["template"] is None
    assert recorded["estimator"]["checkpoint_digest"]


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"subject.hair_thickness_m": "0.0"}, "hair 0.005 m"),
        ({"perception.contact": "tip"}, "estimator"),
        ({"subject.friction_coefficient": "0.0"}, r"friction 0\.3"),
    ],
)
def test_a_calibration_for_another_setup_is_refused(tmp_path, overrides, message):
    path = tmp_path / "hair.json"
    save_contact_offset(path, 0.0025, _config(**{"subject.hair_thickness_m": "0.005"}), {})
    other = _config(**overrides)
    with pytest.raises(InputError, match=message) as info:
        load_contact_offset(path, other)
    assert "made for another setup" in str(info.value)


def test_a_file_without_friction_holds_for_frictionless_hair_only(tmp_path):
    path = tmp_path / "hair.json"
    frictionless = _config(**{"subject.friction_coefficient": "0.0"})
    save_contact_offset(path, 0.0025, frictionless, {})
    data = json.loads(path.read_text())
    del data["made_for"]["friction_coefficient"]
    path.write_text(json.dumps(data))
    assert load_contact_offset(path, frictionless) == pytest.approx(0.0025)
    with pytest.raises(InputError, match=r"friction 0\.0"):
        load_contact_offset(path, _config(**{"subject.friction_coefficient": "0.3"}))


def test_a_calibration_for_another_template_is_refused(tmp_path):
    template = tmp_path / "template.json"
    template.write_text("{}")
    path = tmp_path / "hair.json"
    save_contact_offset(path, 0.002, _config(), {})
    with pytest.raises(InputError, match="finger template nominal"):
        load_contact_offset(path, _config(**{"perception.template": str(template)}))
    assert made_for(_config(**{"perception.template": str(template)}))["template"]


def test_missing_and_foreign_files_are_refused(tmp_path):
    with pytest.raises(InputError, match="no calibration file"):
        load_contact_offset(tmp_path / "none.json", _config())
    (tmp_path / "t.json").write_text(json.dumps({"format": "moecare-template-calibration/1"}))
    with pytest.raises(InputError, match="not a contact-offset calibration"):
        load_contact_offset(tmp_path / "t.json", _config())
