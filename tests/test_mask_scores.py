"""Per-vertex precision, recall and IoU of contact masks."""

import numpy as np
import pytest

from perception.metrics import mask_scores


def test_mask_scores_on_a_known_case():
    truth = np.array([True, True, False, False, True])
    predicted = np.array([True, False, True, False, True])
    scores = mask_scores(predicted, truth)
    assert scores["precision"] == pytest.approx(2 / 3)
    assert scores["recall"] == pytest.approx(2 / 3)
    assert scores["iou"] == pytest.approx(2 / 4)


def test_mask_scores_of_empty_masks_are_zero():
    empty = np.zeros(4, bool)
    assert mask_scores(empty, empty) == {"precision": 0.0, "recall": 0.0, "iou": 0.0}
