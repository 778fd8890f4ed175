"""The contact-region baseline after Zöller et al. (as the paper's Table II uses it).

A k-nearest-neighbour classifier says which region of which finger touches: (finger, segment)
with segments base, middle and tip (thirds of the finger length on the rest shape), six classes.
Its features are the keypoint (marker) positions as the shape stage gives them: the fitted
shape's marker vertices (the observed markers where seen, ARAP's estimate where missing), minus
the free shape's, flattened, so that the tendon state's own bending does not dominate. The single
contact point lies on the fitted finger's surface, as a contact does: the predicted segment's
vertex furthest along the direction MOE moved (the side of the segment that leads the press).
The segment's centroid would lie inside the finger, half a finger width from any contact.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

SEGMENTS = ("base", "middle", "tip")


def segment_classes(
    rest_vertices_m: np.ndarray, finger_of_vertex: np.ndarray, length_m: float
) -> np.ndarray:
    """(V,) class per vertex, finger * 3 + segment (0 base, 1 middle, 2 tip), from the rest
    height z (m) in thirds of the finger length `length_m`."""
    z = np.asarray(rest_vertices_m, dtype=float)[:, 2]
    if length_m <= 0:
        raise ValueError(f"length_m must be > 0, got {length_m}")
    segment = np.clip((3.0 * z / length_m).astype(int), 0, 2)
    return np.asarray(finger_of_vertex, dtype=int) * 3 + segment


def contact_class(
    vertex_classes: np.ndarray, contact_force_n: np.ndarray, label: np.ndarray
) -> int:
    """The class holding the largest share of a sample's contact: summed force magnitude over
    its labelled vertices (vertex count breaks ties, e.g. all forces zero)."""
    label = np.asarray(label, dtype=bool)
    if not label.any():
        raise ValueError("the sample has no contact vertex: no contact class")
    n_classes = int(vertex_classes.max()) + 1
    force = np.linalg.norm(contact_force_n, axis=1) * label
    score = np.bincount(vertex_classes, force, n_classes)
    count = np.bincount(vertex_classes[label], minlength=n_classes)
    return int(np.lexsort((count, score))[-1])


def segment_point(
    vertices_moe_m: np.ndarray, segment_mask: np.ndarray, approach_moe: np.ndarray
) -> np.ndarray:
    """(3,) the vertex of a segment (`segment_mask`, (V,) bool) furthest along `approach_moe`."""
    ids = np.flatnonzero(segment_mask)
    if not len(ids):
        raise ValueError("the segment has no vertex")
    return vertices_moe_m[ids[np.argmax(vertices_moe_m[ids] @ approach_moe)]].copy()


class KnnContactBaseline:
    """k-NN classifier of the contact region from marker displacements.

    Args:
        vertex_classes: (V,) class per template vertex (see `segment_classes`).
        marker_vertex_ids: (M,) template vertex of each marker.
        k: neighbours that vote.
    """

    def __init__(self, vertex_classes: np.ndarray, marker_vertex_ids: np.ndarray, k: int = 5):
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.vertex_classes = np.asarray(vertex_classes, dtype=int)
        self.marker_vertex_ids = np.asarray(marker_vertex_ids, dtype=int)
        self.k = int(k)
        self.n_classes = int(self.vertex_classes.max()) + 1
        self._tree: cKDTree | None = None
        self._features = np.empty((0, 3 * len(self.marker_vertex_ids)))
        self._classes = np.empty(0, dtype=int)

    def features(self, vertices_moe_m: np.ndarray, free_vertices_moe_m: np.ndarray) -> np.ndarray:
        """(..., 3M) marker displacements from the free shape, m, for (..., V, 3) shapes."""
        ids = self.marker_vertex_ids
        moved = (
            np.asarray(vertices_moe_m)[..., ids, :] - np.asarray(free_vertices_moe_m)[..., ids, :]
        )
        return moved.reshape(*moved.shape[:-2], -1)

    def fit(self, features: np.ndarray, classes: np.ndarray) -> KnnContactBaseline:
        """Store (S, 3M) training features and their (S,) classes."""
        features = np.asarray(features, dtype=float)
        classes = np.asarray(classes, dtype=int)
        if features.ndim != 2 or features.shape[1] != self._features.shape[1]:
            raise ValueError(
                f"features must be (S, {self._features.shape[1]}), got {features.shape}"
            )
        if len(classes) != len(features) or len(features) < self.k:
            raise ValueError(f"need one class per sample and at least k={self.k} samples")
        if classes.min() < 0 or classes.max() >= self.n_classes:
            raise ValueError(f"classes must be in [0, {self.n_classes})")
        self._features, self._classes = features, classes
        self._tree = cKDTree(features)
        return self

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(S,) majority class of the k nearest training samples (nearest breaks ties)."""
        if self._tree is None:
            raise ValueError("the baseline is not fitted: call fit() or load() first")
        features = np.atleast_2d(np.asarray(features, dtype=float))
        _, idx = self._tree.query(features, k=self.k)
        idx = idx.reshape(len(features), self.k)
        votes = self._classes[idx]
        out = np.empty(len(features), dtype=int)
        for i, row in enumerate(votes):
            counts = np.bincount(row, minlength=self.n_classes)
            best = np.flatnonzero(counts == counts.max())
            out[i] = next(c for c in row if c in best)  # neighbours come nearest first
        return out

    def contact_point(
        self,
        vertices_moe_m: np.ndarray,
        free_vertices_moe_m: np.ndarray,
        approach_moe: np.ndarray,
    ) -> np.ndarray:
        """(3,) the single contact point, MOE frame: the predicted segment's vertex on the
        fitted shape furthest along `approach_moe` (the direction MOE moved, any length)."""
        approach = np.asarray(approach_moe, dtype=float).reshape(3)
        if not np.linalg.norm(approach) > 0:
            raise ValueError(f"approach_moe must be a non-zero 3-vector, got {approach_moe}")
        c = int(self.predict(self.features(vertices_moe_m, free_vertices_moe_m))[0])
        return segment_point(np.asarray(vertices_moe_m, float), self.vertex_classes == c, approach)

    def save(self, path: Path) -> None:
        """Write the fitted baseline (npz)."""
        if self._tree is None:
            raise ValueError("nothing to save: the baseline is not fitted")
        np.savez_compressed(
            path,
            vertex_classes=self.vertex_classes,
            marker_vertex_ids=self.marker_vertex_ids,
            k=self.k,
            features=self._features.astype(np.float32),
            classes=self._classes,
        )

    @classmethod
    def load(cls, path: Path) -> KnnContactBaseline:
        """A fitted baseline from `save`'s file."""
        with np.load(path) as data:
            model = cls(data["vertex_classes"], data["marker_vertex_ids"], int(data["k"]))
            return model.fit(data["features"].astype(float), data["classes"])
