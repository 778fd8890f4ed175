"""The KNN contact-region baseline: segment assignment, classification, contact point."""

from __future__ import annotations

import numpy as np
import pytest

from perception.knn_baseline import KnnContactBaseline, contact_class, segment_classes

LENGTH_M = 0.09


def _mesh():
    """Two fingers of 10 vertices each along z, markers on vertices 2, 5, 8 of each."""
    z = np.linspace(0.0, LENGTH_M, 10)
    rest = np.vstack([np.column_stack([np.full(10, x), np.zeros(10), z]) for x in (-0.015, 0.015)])
    finger = np.repeat([0, 1], 10)
    markers = np.array([2, 5, 8, 12, 15, 18])
    return rest, finger, markers


def test_segments_are_thirds_of_each_finger():
    rest, finger, _ = _mesh()
    classes = segment_classes(rest, finger, LENGTH_M)
    z = rest[:, 2]
    expected_segment = np.where(z < LENGTH_M / 3, 0, np.where(z < 2 * LENGTH_M / 3, 1, 2))
    assert np.array_equal(classes, finger * 3 + expected_segment)
    assert classes[9] == 2 and classes[10] == 3 and classes[19] == 5
    with pytest.raises(ValueError):
        segment_classes(rest, finger, 0.0)


def test_contact_class_follows_the_force():
    rest, finger, _ = _mesh()
    classes = segment_classes(rest, finger, LENGTH_M)
    label = np.zeros(20, bool)
    force = np.zeros((20, 3))
    label[[1, 2, 18]] = True  # two base vertices of finger 0, one tip vertex of finger 1
    force[18] = [0.0, 2.0, 0.0]
    force[[1, 2]] = [0.0, 0.5, 0.0]
    assert contact_class(classes, force, label) == 5
    assert contact_class(classes, np.zeros((20, 3)), label) == 0  # no force: most vertices
    with pytest.raises(ValueError):
        contact_class(classes, force, np.zeros(20, bool))


def test_knn_assigns_the_segment_of_similar_deformations_and_a_point_on_its_surface():
    rest, finger, markers = _mesh()
    classes = segment_classes(rest, finger, LENGTH_M)
    knn = KnnContactBaseline(classes, markers, k=3)
    rng = np.random.default_rng(0)
    features, targets = [], []
    for c in range(6):  # class c moves marker c along y, plus noise
        for _ in range(5):
            f = rng.normal(0.0, 1e-4, (6, 3))
            f[c, 1] += 0.003
            features.append(f.ravel())
            targets.append(c)
    knn.fit(np.array(features), np.array(targets))
    free = rest.copy()
    pressed = rest.copy()
    pressed[markers[4], 1] += 0.003  # finger 1's middle marker moved
    assert np.array_equal(knn.features(pressed, free), (pressed - free)[markers].ravel())
    assert knn.predict(knn.features(pressed, free))[0] == 4
    point = knn.contact_point(pressed, free, np.array([0.0, 1.0, 0.0]))
    assert np.allclose(point, pressed[markers[4]])  # the segment's vertex furthest along +y
    lowest = knn.contact_point(pressed, free, np.array([0.0, 0.0, -2.0]))
    segment = pressed[classes == 4]
    assert np.allclose(lowest, segment[np.argmin(segment[:, 2])])
    with pytest.raises(ValueError, match="non-zero"):
        knn.contact_point(pressed, free, np.zeros(3))


def test_save_and_load_round_trip(tmp_path):
    rest, finger, markers = _mesh()
    classes = segment_classes(rest, finger, LENGTH_M)
    rng = np.random.default_rng(1)
    features, targets = rng.normal(size=(20, 18)), rng.integers(0, 6, 20)
    knn = KnnContactBaseline(classes, markers, k=3).fit(features, targets)
    knn.save(tmp_path / "knn.npz")
    loaded = KnnContactBaseline.load(tmp_path / "knn.npz")
    query = rng.normal(size=(7, 18))
    assert np.array_equal(loaded.predict(query), knn.predict(query))
    with pytest.raises(ValueError, match="not fitted"):
        KnnContactBaseline(classes, markers).predict(query)
