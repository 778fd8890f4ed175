"""Contact estimation from a fitted finger shape with a trained contact DGCNN checkpoint.

The network (perception.dgcnn) gives a contact probability per surface vertex and the net
contact force on the fingers; the contact points are the fitted positions of the vertices whose
probability reaches the threshold (the checkpoint's, chosen on its held-out split, unless the
config sets one), topped up with the most probable vertices to `min_points`. Device 'auto' (the
default) runs on CUDA when torch sees a GPU, else on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from perception.dgcnn import load_checkpoint
from perception.service import PRESS_APPROACH_MOE, ContactEstimate

MODELS_DIR = Path(__file__).parent / "models"
DEFAULT_CHECKPOINT = MODELS_DIR / "contact_dgcnn.pt"


@dataclass(frozen=True)
class ContactModelConfig:
    """Contact estimation settings.

    Attributes:
        checkpoint: path of a contact DGCNN checkpoint; empty: the shipped one
            (perception/models/contact_dgcnn.pt).
        device: 'cpu', 'cuda', or 'auto' (CUDA when available, else CPU).
        threshold: contact probability a vertex needs to count as a contact point, in (0, 1);
            0 uses the checkpoint's threshold (tuned on its held-out split).
        threads: CPU threads torch may use for inference (0: torch's default). One keeps a
            frame's inference on one core, beside the camera and the simulator, rather than
            contending with them for the machine's cores.
        min_points: when fewer vertices reach the threshold, the most probable ones up to this
            many are the contact points (call it on shapes known to be in contact, e.g. after
            the press saw the deflection; 0 allows an empty answer). Keep it small: the
            topped-up vertices are the less probable ones, further from the subject.
        approach_moe: the direction the fingers move toward the subject while pressing, MOE
            frame, for networks that take it (the probe cycle presses along the fingers, +z).
    """

    checkpoint: str = ""
    device: Literal["cpu", "cuda", "auto"] = "auto"
    threshold: float = 0.0
    threads: int = 1
    min_points: int = 1
    approach_moe: tuple[float, float, float] = PRESS_APPROACH_MOE

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold < 1.0:
            raise ValueError(
                f"threshold must be in [0, 1) (0: the checkpoint's), got {self.threshold}"
            )
        if self.threads < 0 or self.min_points < 0:
            raise ValueError("threads and min_points must be >= 0")
        if len(self.approach_moe) != 3 or not np.linalg.norm(self.approach_moe) > 0:
            raise ValueError(f"approach_moe must be a non-zero 3-vector, got {self.approach_moe}")


def _device(choice: str) -> torch.device:
    if choice == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if choice == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "device 'cuda' asked for but torch sees no CUDA device; use 'cpu' or 'auto'"
        )
    if choice not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'auto', got {choice!r}")
    return torch.device(choice)


class ContactEstimator:
    """Per-vertex contact probabilities, contact points and net force from fitted shapes."""

    def __init__(self, config: ContactModelConfig = ContactModelConfig()) -> None:
        path = Path(config.checkpoint) if config.checkpoint else DEFAULT_CHECKPOINT
        if not path.is_file():
            raise ValueError(
                f"no contact checkpoint at {path}; train one with `moecare train contact` or set "
                "checkpoint to an existing file"
            )
        if config.threads:
            torch.set_num_threads(config.threads)
        self.device = _device(config.device)
        self.model, self.info = load_checkpoint(path, self.device)
        self.threshold = config.threshold or float(self.info["threshold"])
        self.min_points = config.min_points
        self.approach_moe = np.asarray(config.approach_moe, dtype=float)
        self.path = path

    @property
    def n_vertices(self) -> int:
        """V, the template vertex count the model expects (both fingers)."""
        return self.model.n_vertices

    def estimate(
        self,
        vertices_moe_m: np.ndarray,
        free_vertices_moe_m: np.ndarray,
        approach_moe: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(probabilities (V,), force_moe_n (3,)) for one fitted shape and its free shape
        (both (V, 3), MOE frame, m), pressed along `approach_moe` (default: the config's). The
        force is the net force the subject applies to the fingers, N."""
        probabilities, force = self.estimate_batch(
            np.asarray(vertices_moe_m)[None],
            np.asarray(free_vertices_moe_m)[None],
            None if approach_moe is None else np.asarray(approach_moe, dtype=float)[None],
        )
        return probabilities[0], force[0]

    def estimate_batch(
        self,
        vertices_moe_m: np.ndarray,
        free_vertices_moe_m: np.ndarray,
        approach_moe: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The same for (B, V, 3) shapes and (B, 3) approach directions (default: the
        config's): probabilities (B, V), forces (B, 3)."""
        shape = (self.n_vertices, 3)
        for name, array in (("vertices_moe_m", vertices_moe_m), ("free", free_vertices_moe_m)):
            if np.ndim(array) != 3 or np.shape(array)[1:] != shape:
                raise ValueError(f"{name} must be (B, {shape[0]}, 3), got {np.shape(array)}")
        batch = len(vertices_moe_m)
        if approach_moe is None:
            approach_moe = np.tile(self.approach_moe, (batch, 1))
        if np.shape(approach_moe) != (batch, 3):
            raise ValueError(f"approach_moe must be ({batch}, 3), got {np.shape(approach_moe)}")
        x, free, approach = (
            torch.as_tensor(np.asarray(a, np.float32), device=self.device)
            for a in (vertices_moe_m, free_vertices_moe_m, approach_moe)
        )
        with torch.inference_mode():
            logits, force = self.model(x, free, approach)
        return (
            torch.sigmoid(logits).cpu().numpy().astype(np.float64),
            force.cpu().numpy().astype(np.float64),
        )

    def contact_mask(self, probabilities: np.ndarray) -> np.ndarray:
        """(V,) bool, the contact-point vertices: at or above the threshold, topped up with the
        most probable vertices to `min_points`."""
        mask = probabilities >= self.threshold
        missing = self.min_points - int(mask.sum())
        if missing > 0:
            order = np.argsort(-probabilities)
            mask[order[~mask[order]][:missing]] = True
        return mask

    def contact_points(self, vertices_moe_m: np.ndarray, probabilities: np.ndarray) -> np.ndarray:
        """(N, 3) contact points, MOE frame: the fitted positions of `contact_mask`."""
        return np.asarray(vertices_moe_m, dtype=float)[self.contact_mask(probabilities)]

    def estimate_contact(
        self,
        vertices_moe_m: np.ndarray,
        free_vertices_moe_m: np.ndarray,
        approach_moe: np.ndarray | None = None,
    ) -> ContactEstimate:
        """Contact points and net force (MOE frame) for one fitted shape and its free shape,
        pressed along `approach_moe` (default: the config's)."""
        probabilities, force = self.estimate(vertices_moe_m, free_vertices_moe_m, approach_moe)
        return ContactEstimate(self.contact_points(vertices_moe_m, probabilities), force)
