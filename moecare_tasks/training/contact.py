"""Training the contact DGCNN (and fitting the KNN baseline) on the simulator's contact dataset.

At run time the network only sees ARAP fits to tracked markers, so it is trained on those
(prepared first when missing, see moecare_tasks.training.arap_inputs).
`train_contact` splits the presses into training and held-out sets, trains with class-weighted
BCE (or focal loss) on the per-vertex labels plus a Huber loss on the net contact force, keeps
the epoch with the best held-out IoU, sets the contact points' threshold to the one whose
points lie nearest the pressed objects in the held-out shapes, and writes the checkpoint,
a JSON of its config and metrics, and the learning curve (JSON and PNG).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch.nn import functional

from moecare_tasks.training.arap_inputs import (
    ArapInputConfig,
    DataDirs,
    arap_path,
    dataset_dirs,
    dataset_shards,
    prepare_arap_inputs,
)
from perception.dgcnn import ContactDgcnn, DgcnnConfig, load_checkpoint, save_checkpoint
from perception.knn_baseline import KnnContactBaseline, contact_class, segment_classes
from perception.metrics import mask_scores

Progress = Callable[[str], None]


@dataclass(frozen=True)
class TrainConfig:
    """Training settings.

    Attributes:
        network: the DGCNN.
        arap: the ARAP inputs (used when use_arap_inputs).
        use_arap_inputs: train on ARAP fits to perturbed markers (else the exact meshes).
        held_out_fraction: share of presses kept out of training for validation.
        epochs: passes over the training set (training also stops at max_minutes).
        max_minutes: wall-clock budget for the epochs, min.
        batch_size: shapes per step.
        learning_rate: Adam's initial step size (cosine decay to 5% over the epochs).
        weight_decay: Adam weight decay.
        loss: 'weighted_bce' (positives weighted by pos_weight) or 'focal' (gamma 2).
        pos_weight: weight of contact vertices in the BCE; 0 sets sqrt(negatives / positives).
        force_weight: weight of the force Huber loss (force in N) beside the segmentation loss.
        knn_fraction: share of the training samples the KNN baseline is fitted on.
        knn_k: the baseline's neighbours.
        seed: split, initialisation and batch order.
        device: 'auto' (CUDA when available), 'cpu' or 'cuda'.
        threads: CPU threads for torch (0: torch's default; one thread did more per CPU second
            than two on the 2-core machine).
    """

    network: DgcnnConfig = field(default_factory=DgcnnConfig)
    arap: ArapInputConfig = field(default_factory=ArapInputConfig)
    use_arap_inputs: bool = True
    held_out_fraction: float = 0.15
    epochs: int = 16
    max_minutes: float = 55.0
    batch_size: int = 16
    learning_rate: float = 2e-3
    weight_decay: float = 1e-5
    loss: Literal["weighted_bce", "focal"] = "weighted_bce"
    pos_weight: float = 0.0
    force_weight: float = 0.5
    knn_fraction: float = 0.5
    knn_k: int = 5
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    threads: int = 1

    def __post_init__(self) -> None:
        if not 0.0 < self.held_out_fraction < 1.0 or not 0.0 < self.knn_fraction <= 1.0:
            raise ValueError("held_out_fraction must be in (0, 1) and knn_fraction in (0, 1]")
        if self.epochs < 1 or self.batch_size < 1 or self.max_minutes <= 0:
            raise ValueError("need epochs >= 1, batch_size >= 1 and max_minutes > 0")


@dataclass
class ContactData:
    """Training arrays (S samples, V vertices, MOE frame): shapes the network sees, free shapes,
    approach directions (unit, the fingers' motion toward the object: the press direction
    reversed), labels, net forces (N), press ids (for the split), per-vertex contact forces (N),
    each simulated vertex's distance to the object (m) and the mesh."""

    vertices_m: np.ndarray
    free_m: np.ndarray
    approach: np.ndarray
    label: np.ndarray
    force_n: np.ndarray
    press_id: np.ndarray
    contact_force_n: np.ndarray
    object_distance_m: np.ndarray
    rest_m: np.ndarray
    marker_vertex_ids: np.ndarray
    finger_of_vertex: np.ndarray


def load_contact_data(data_dir: DataDirs, use_arap_inputs: bool = True) -> ContactData:
    """All samples of one or more dataset directories (ARAP caches needed if use_arap_inputs)."""
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("x", "free", "a", "y", "f", "p", "cf", "d")
    }
    mesh = None
    for n, shard in enumerate(dataset_shards(data_dir)):
        with np.load(shard) as data:
            if use_arap_inputs:
                if not arap_path(shard).is_file():
                    raise ValueError(f"no ARAP inputs for {shard.name}: run prepare_arap_inputs")
                with np.load(arap_path(shard)) as cached:
                    fitted = cached["fitted_m"]
                copies = len(fitted)
                parts["x"].append(fitted.reshape(-1, *fitted.shape[2:]))
            else:
                copies = 1
                parts["x"].append(data["surface_m"])
            press_id = n * 100_000 + data["press_index"].astype(np.int64)
            for key, array in (
                ("free", data["free_surface_m"][data["press_index"]]),
                ("a", -data["press_direction"]),
                ("y", data["contact_label"]),
                ("f", data["net_force_n"]),
                ("p", press_id),
                ("cf", data["contact_force_n"]),
                ("d", data["surface_distance_m"]),
            ):
                parts[key].append(np.concatenate([array] * copies))
            if mesh is None:
                mesh = (data["rest_surface_m"], data["marker_vertex_ids"], data["finger_of_vertex"])
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return ContactData(
        cat["x"].astype(np.float32),
        cat["free"].astype(np.float32),
        cat["a"].astype(np.float32),
        cat["y"].astype(bool),
        cat["f"].astype(np.float32),
        cat["p"],
        cat["cf"].astype(np.float32),
        cat["d"].astype(np.float32),
        *mesh,
    )


def split_presses(press_id: np.ndarray, held_out_fraction: float, seed: int) -> np.ndarray:
    """(S,) bool, True for held-out samples: whole presses, so no trajectory is on both sides."""
    presses = np.unique(press_id)
    rng = np.random.default_rng(seed)
    n_out = max(1, round(held_out_fraction * len(presses)))
    held = rng.choice(presses, size=min(n_out, len(presses) - 1), replace=False)
    return np.isin(press_id, held)


def segmentation_loss(
    logits: torch.Tensor, label: torch.Tensor, loss: str, pos_weight: float
) -> torch.Tensor:
    """Mean per-vertex loss: BCE with positives weighted by `pos_weight`, or focal (gamma 2,
    positives weighted alike)."""
    weight = torch.where(label > 0.5, pos_weight, 1.0)
    bce = functional.binary_cross_entropy_with_logits(logits, label, reduction="none")
    if loss == "focal":
        p = torch.sigmoid(logits)
        p_true = torch.where(label > 0.5, p, 1.0 - p)
        bce = (1.0 - p_true) ** 2 * bce
    elif loss != "weighted_bce":
        raise ValueError(f"loss must be 'weighted_bce' or 'focal', got {loss!r}")
    return (weight * bce).sum() / weight.sum()


def segmentation_scores(probabilities: np.ndarray, label: np.ndarray, threshold: float) -> dict:
    """Per-vertex precision, recall and IoU of `probabilities >= threshold` (pooled)."""
    return mask_scores(probabilities >= threshold, label)


def _device(choice: str) -> torch.device:
    if choice == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(choice)


def _predict(
    model: ContactDgcnn, data: ContactData, ids: np.ndarray, device, batch: int
) -> tuple[np.ndarray, np.ndarray]:
    """Contact probabilities (len(ids), V) and net forces (len(ids), 3) of samples `ids`."""
    model.eval()
    probs, forces = [], []
    with torch.inference_mode():
        for s in range(0, len(ids), batch):
            chunk = ids[s : s + batch]
            logits, force = model(
                *(
                    torch.as_tensor(array[chunk], device=device)
                    for array in (data.vertices_m, data.free_m, data.approach)
                )
            )
            probs.append(torch.sigmoid(logits).cpu().numpy())
            forces.append(force.cpu().numpy())
    return np.concatenate(probs), np.concatenate(forces)


def force_errors(predicted_n: np.ndarray, true_n: np.ndarray) -> dict[str, float]:
    """Mean and 95th percentile of the force vector error, N."""
    error = np.linalg.norm(predicted_n - true_n, axis=1)
    return {
        "force_error_mean_n": float(error.mean()),
        "force_error_p95_n": float(np.percentile(error, 95)),
    }


def contact_points_mask(probabilities: np.ndarray, threshold: float) -> np.ndarray:
    """(V,) the vertices taken as contact points: those at or above the threshold, else the
    most probable one (as ContactEstimator with min_points=1)."""
    mask = probabilities >= threshold
    if not mask.any():
        mask[int(np.argmax(probabilities))] = True
    return mask


def object_distance_mm(
    probabilities: np.ndarray, data: ContactData, ids: np.ndarray, threshold: float
) -> float:
    """Mean distance (mm) from the contact points of shapes `ids` (pooled) to the pressed
    object's rigid surface, read off the simulated distance of the same vertices: the held-out
    stand-in for the bench's Chamfer distance to the subject."""
    pooled = [
        np.abs(data.object_distance_m[i][contact_points_mask(p, threshold)])
        for p, i in zip(probabilities, ids, strict=True)
    ]
    return 1e3 * float(np.concatenate(pooled).mean())


def select_points_threshold(
    checkpoint: Path, data: ContactData, held_ids: np.ndarray, device, batch: int
) -> tuple[float, dict[str, float]]:
    """The contact points' threshold with the least held-out `object_distance_mm`, and the
    held-out figures at it."""
    model, _ = load_checkpoint(checkpoint, device)
    probs, _ = _predict(model, data, held_ids, device, batch)
    candidates = np.linspace(0.3, 0.95, 14)
    distances = [object_distance_mm(probs, data, held_ids, t) for t in candidates]
    threshold = float(candidates[int(np.argmin(distances))])
    scores = segmentation_scores(probs, data.label[held_ids], threshold)
    return threshold, {
        "points_threshold": threshold,
        "held_out_object_distance_mm": float(min(distances)),
        **{f"held_out_{k}_at_points_threshold": v for k, v in scores.items()},
    }


def fit_knn_baseline(
    data: ContactData, train: np.ndarray, config: TrainConfig, length_m: float
) -> tuple[KnnContactBaseline, dict[str, float]]:
    """The KNN baseline fitted on a random `knn_fraction` of the training samples, and its
    held-out class accuracy."""
    classes = segment_classes(data.rest_m, data.finger_of_vertex, length_m)
    knn = KnnContactBaseline(classes, data.marker_vertex_ids, config.knn_k)
    target = np.array(
        [
            contact_class(classes, cf, y)
            for cf, y in zip(data.contact_force_n, data.label, strict=True)
        ]
    )
    rng = np.random.default_rng(config.seed + 1)
    pool = np.flatnonzero(train)
    subset = rng.choice(
        pool, size=max(config.knn_k, int(config.knn_fraction * len(pool))), replace=False
    )
    features = knn.features(data.vertices_m, data.free_m)
    knn.fit(features[subset], target[subset])
    held = ~train
    accuracy = float(np.mean(knn.predict(features[held]) == target[held]))
    return knn, {"knn_fit_samples": len(subset), "knn_held_out_accuracy": accuracy}


def _plot_curve(curve: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [c["epoch"] for c in curve]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    a.plot(epochs, [c["train_loss"] for c in curve], label="train")
    a.plot(epochs, [c["held_out_loss"] for c in curve], label="held out")
    a.set_xlabel("epoch")
    a.set_ylabel("loss")
    a.legend()
    b.plot(epochs, [c["held_out_iou"] for c in curve], label="IoU (best threshold)")
    b.plot(epochs, [c["held_out_force_error_mean_n"] for c in curve], label="force error, N")
    b.set_xlabel("epoch")
    b.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


@dataclass
class _Split:
    """The training data and how it is used: the held-out presses, the fraction of contact
    vertices in training, the positive-class weight and the device."""

    data: ContactData
    train: np.ndarray
    held: np.ndarray
    positives: float
    pos_weight: float
    device: torch.device

    @property
    def train_ids(self) -> np.ndarray:
        return np.flatnonzero(self.train)

    @property
    def held_ids(self) -> np.ndarray:
        return np.flatnonzero(self.held)


def _prepare(
    data_dir: DataDirs,
    config: TrainConfig,
    say: Progress,
    workers: int,
    backend: str,
    address: str | None,
) -> _Split:
    """Seed, prepare the ARAP inputs when missing, load the data and hold presses out."""
    torch.manual_seed(config.seed)
    if config.threads:
        torch.set_num_threads(config.threads)
    if config.use_arap_inputs:
        prepare_arap_inputs(data_dir, config.arap, say, workers, backend, address)
    data = load_contact_data(data_dir, config.use_arap_inputs)
    held = split_presses(data.press_id, config.held_out_fraction, config.seed)
    train = ~held
    positives = float(data.label[train].mean())
    pos_weight = config.pos_weight or math.sqrt((1.0 - positives) / max(positives, 1e-6))
    device = _device(config.device)
    say(
        f"{len(data.label)} samples ({int(train.sum())} train, {int(held.sum())} held out, "
        f"{len(np.unique(data.press_id))} presses), {data.label.shape[1]} vertices, "
        f"{100 * positives:.2f}% contact vertices, pos_weight {pos_weight:.1f}, device {device}"
    )
    return _Split(data, train, held, positives, pos_weight, device)


def _tensors(data: ContactData) -> dict[str, torch.Tensor]:
    """The network's inputs and targets as tensors: shapes, free shapes, approach, labels,
    forces."""
    return {
        name: torch.as_tensor(array)
        for name, array in (
            ("x", data.vertices_m),
            ("free", data.free_m),
            ("a", data.approach),
            ("y", data.label.astype(np.float32)),
            ("f", data.force_n),
        )
    }


def _train_epoch(
    model: ContactDgcnn,
    optimiser: torch.optim.Optimizer,
    tensors: dict[str, torch.Tensor],
    order: np.ndarray,
    config: TrainConfig,
    split: _Split,
) -> float:
    """One pass over the training samples in `order`; the mean training loss."""
    model.train()
    total, steps = 0.0, 0
    for s in range(0, len(order), config.batch_size):
        batch = order[s : s + config.batch_size]
        if len(batch) < 2:  # batch norm needs two shapes
            continue
        x, free, a, y, f = (
            tensors[k][batch].to(split.device) for k in ("x", "free", "a", "y", "f")
        )
        logits, force = model(x, free, a)
        loss = segmentation_loss(logits, y, config.loss, split.pos_weight)
        loss = loss + config.force_weight * functional.huber_loss(force, f)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        total, steps = total + loss.item(), steps + 1
    return total / max(steps, 1)


EPOCH_THRESHOLDS = np.linspace(0.1, 0.9, 17)
"""The segmentation thresholds scored on the held-out presses after each epoch."""


def _evaluate_epoch(model: ContactDgcnn, config: TrainConfig, split: _Split) -> dict:
    """The held-out figures after an epoch: loss, the best threshold's precision, recall and
    IoU, the IoU at 0.5 and the force errors."""
    data, held_ids = split.data, split.held_ids
    probs, forces = _predict(model, data, held_ids, split.device, 4 * config.batch_size)
    labels = data.label[held_ids]
    scores = [segmentation_scores(probs, labels, t) for t in EPOCH_THRESHOLDS]
    pick = int(np.argmax([s["iou"] for s in scores]))
    with torch.inference_mode():
        p_t = torch.as_tensor(probs).clamp(1e-6, 1 - 1e-6)
        held_loss = float(
            segmentation_loss(
                torch.logit(p_t),
                torch.as_tensor(labels, dtype=torch.float32),
                config.loss,
                split.pos_weight,
            )
        )
    errors = force_errors(forces, data.force_n[held_ids])
    return {
        "held_out_loss": held_loss,
        "threshold": float(EPOCH_THRESHOLDS[pick]),
        "held_out_precision": scores[pick]["precision"],
        "held_out_recall": scores[pick]["recall"],
        "held_out_iou": scores[pick]["iou"],
        "held_out_iou_at_0.5": segmentation_scores(probs, labels, 0.5)["iou"],
        "held_out_force_error_mean_n": errors["force_error_mean_n"],
        "held_out_force_error_p95_n": errors["force_error_p95_n"],
    }


def _epochs(
    out_file: Path, config: TrainConfig, split: _Split, say: Progress
) -> tuple[list[dict], dict]:
    """Train epoch by epoch within the time budget, checkpointing the best held-out IoU;
    the learning curve and the best epoch's row."""
    model = ContactDgcnn(split.data.rest_m, config.network).to(split.device)
    optimiser = torch.optim.Adam(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimiser, T_max=config.epochs, eta_min=0.05 * config.learning_rate
    )
    tensors = _tensors(split.data)
    train_ids = split.train_ids
    rng = np.random.default_rng(config.seed)
    curve: list[dict] = []
    best: dict | None = None
    start = time.monotonic()
    for epoch in range(1, config.epochs + 1):
        train_loss = _train_epoch(
            model, optimiser, tensors, rng.permutation(train_ids), config, split
        )
        schedule.step()
        figures = _evaluate_epoch(model, config, split)
        row = {
            "epoch": epoch,
            "seconds": time.monotonic() - start,
            "train_loss": train_loss,
            **figures,
        }
        curve.append(row)
        say(
            f"epoch {epoch}/{config.epochs} ({row['seconds']:.0f} s): train loss "
            f"{row['train_loss']:.4f}, held-out loss {row['held_out_loss']:.4f}, "
            f"IoU {row['held_out_iou']:.3f} "
            f"(P {row['held_out_precision']:.2f} R {row['held_out_recall']:.2f} at "
            f"{row['threshold']:.2f}), force error {row['held_out_force_error_mean_n']:.3f} N mean"
        )
        if best is None or row["held_out_iou"] > best["held_out_iou"]:
            best = row
            save_checkpoint(out_file, model, row["threshold"], row, dataclasses.asdict(config))
        if row["seconds"] > 60.0 * config.max_minutes:
            say(f"stopping after epoch {epoch}: the {config.max_minutes} min budget is spent")
            break
    assert best is not None
    return curve, best


def _points_threshold(
    out_file: Path, config: TrainConfig, split: _Split, best: dict, say: Progress
) -> dict:
    """Re-save the best checkpoint with the threshold that places contact points best; the
    best row with its figures."""
    threshold, figures = select_points_threshold(
        out_file, split.data, split.held_ids, split.device, 4 * config.batch_size
    )
    best = {**best, **figures}
    best_model, _ = load_checkpoint(out_file, split.device)
    save_checkpoint(out_file, best_model, threshold, best, dataclasses.asdict(config))
    say(
        f"points threshold {threshold:.2f}: held-out distance of the points to the object "
        f"{figures['held_out_object_distance_mm']:.2f} mm"
    )
    return best


def _write_outputs(out_file: Path, config: TrainConfig, metrics: dict, curve: list[dict]) -> None:
    """`<stem>.json` (config and metrics), `<stem>_curve.json` and `<stem>_curve.png`."""
    body = {"checkpoint": out_file.name, "config": dataclasses.asdict(config), "metrics": metrics}
    out_file.with_suffix(".json").write_text(json.dumps(body, indent=2))
    curve_path = out_file.with_name(f"{out_file.stem}_curve.json")
    curve_path.write_text(json.dumps(curve, indent=2))
    _plot_curve(curve, out_file.with_name(f"{out_file.stem}_curve.png"))


def train_contact(
    data_dir: DataDirs,
    out_file: Path,
    config: TrainConfig = TrainConfig(),
    progress: Progress | None = None,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
) -> dict:
    """Train the contact DGCNN on one or more dataset directories and write, beside `out_file` (the
    checkpoint, .pt): `<stem>.json` (config and metrics), `<stem>_curve.json` and
    `<stem>_curve.png` (learning curve), `<stem>_knn.npz` (the KNN baseline). Returns the
    metrics. ARAP inputs are prepared first when missing (on `backend`: see
    `prepare_arap_inputs`)."""
    say = progress or print
    out_file = Path(out_file)
    out_file.parent.mkdir(parents=True, exist_ok=True)
    split = _prepare(data_dir, config, say, workers, backend, address)
    curve, best = _epochs(out_file, config, split, say)
    best = _points_threshold(out_file, config, split, best, say)
    data, train = split.data, split.train
    length_m = float(data.rest_m[:, 2].max())
    knn, knn_metrics = fit_knn_baseline(data, train, config, length_m)
    knn.save(out_file.with_name(f"{out_file.stem}_knn.npz"))
    metrics = {
        **{k: v for k, v in best.items() if k != "seconds"},
        "best_epoch": best["epoch"],
        "epochs_run": len(curve),
        "train_seconds": curve[-1]["seconds"],
        "samples": len(data.label),
        "train_samples": int(train.sum()),
        "held_out_samples": int(split.held.sum()),
        "contact_vertex_fraction": split.positives,
        "pos_weight": split.pos_weight,
        "device": str(split.device),
        "data_dirs": [str(d) for d in dataset_dirs(data_dir)],
        **knn_metrics,
    }
    _write_outputs(out_file, config, metrics, curve)
    say(f"best epoch {best['epoch']}: held-out IoU {best['held_out_iou']:.3f}; wrote {out_file}")
    return metrics
