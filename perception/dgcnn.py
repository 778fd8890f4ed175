"""A Dynamic Graph CNN (Wang et al. 2019) for per-vertex contact segmentation of the MOE fingers.

Plain torch, no torch-geometric. The fitted finger surface (both fingers, V vertices, MOE frame)
is subsampled to a fixed set of template vertices (farthest-point sampling on the rest shape, so
the set is the same for every shape); each point carries its position and, optionally, its
displacement from the free (contact-free) shape for the same tendon state and, optionally, how
far it lies behind the fingers' extreme along the approach (the direction the fingers move
toward the subject, MOE frame) with that direction itself: a press touches first where the
fingers reach furthest along it, which the shape alone does not tell. EdgeConv layers
build a k-nearest-neighbour graph in their input feature space (recomputed per layer: the first
on positions and displacements, later ones on learned features), apply a shared linear map,
batch norm and leaky ReLU to the edge features [x_j - x_i, x_i] and max-pool over the k
neighbours. The layer outputs are concatenated, lifted
and max-pooled into a global feature; a per-point head gives contact logits, which are
interpolated back to every template vertex (inverse-distance weights over its three nearest
sampled vertices on the rest shape), and a global head regresses the net contact force on the
fingers (N, MOE frame).
"""

from __future__ import annotations

import dataclasses
import pickle
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn


@dataclass(frozen=True)
class DgcnnConfig:
    """Network settings.

    Attributes:
        n_points: template vertices the network runs on (subsampled by farthest points).
        k: neighbours per point in each EdgeConv graph (the point itself included).
        edge_channels: output channels of the EdgeConv layers.
        global_channels: channels of the global (max-pooled) feature.
        head_channels: hidden channels of the segmentation and force heads.
        use_free_shape: add each vertex's displacement from the free shape as input.
        use_approach: add each vertex's distance behind the fingers' extreme along the approach
            direction and the direction (4 channels); the network then needs the direction.
        position_scale_m: positions are divided by this, m.
        displacement_scale_m: displacements from the free shape are divided by this, m.
        approach_scale_m: distances behind the extreme along the approach are divided by this, m.
        force_scale_n: the force head predicts force / force_scale_n, N.
    """

    n_points: int = 384
    k: int = 12
    edge_channels: tuple[int, ...] = (32, 32, 64)
    global_channels: int = 128
    head_channels: int = 64
    use_free_shape: bool = True
    use_approach: bool = True
    position_scale_m: float = 0.05
    displacement_scale_m: float = 0.005
    approach_scale_m: float = 0.01
    force_scale_n: float = 1.0

    def __post_init__(self) -> None:
        if self.n_points < 2 or self.k < 1 or not self.edge_channels:
            raise ValueError("need n_points >= 2, k >= 1 and at least one EdgeConv layer")
        if self.k > self.n_points:
            raise ValueError(f"k ({self.k}) must not exceed n_points ({self.n_points})")
        scales = (self.position_scale_m, self.displacement_scale_m, self.approach_scale_m)
        if min(*scales, self.force_scale_n) <= 0:
            raise ValueError("the scales must be > 0")


def farthest_point_ids(points: np.ndarray, n: int) -> np.ndarray:
    """(n,) indices of a farthest-point sample of (V, 3) points, starting from point 0."""
    points = np.asarray(points, dtype=float)
    if not 1 <= n <= len(points):
        raise ValueError(f"n must be in [1, {len(points)}], got {n}")
    ids = np.zeros(n, dtype=np.int64)
    distance = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, n):
        ids[i] = int(np.argmax(distance))
        distance = np.minimum(distance, np.linalg.norm(points - points[ids[i]], axis=1))
    return ids


def knn_indices(x: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, k) indices of the k nearest points (the point itself first) of (B, C, N) features,
    by squared Euclidean distance in feature space."""
    inner = torch.bmm(x.transpose(1, 2), x)
    square = (x * x).sum(dim=1)
    distance = square.unsqueeze(2) - 2.0 * inner + square.unsqueeze(1)
    return distance.topk(k, dim=-1, largest=False).indices


def gather_neighbours(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, C, N, k) features of each point's neighbours: x[b, :, idx[b, n, j]]."""
    B, C, N = x.shape
    k = idx.shape[-1]
    flat = (idx + (torch.arange(B, device=x.device) * N).view(B, 1, 1)).reshape(-1)
    picked = x.transpose(1, 2).reshape(B * N, C)[flat]
    return picked.reshape(B, N, k, C).permute(0, 3, 1, 2)


class EdgeConv(nn.Module):
    """One EdgeConv layer: kNN graph in the input feature space, an MLP on the edge features
    [x_j - x_i, x_i], max over the edges.

    The linear map of the edge features splits as W [x_j - x_i; x_i] = W_a x_j + (W_b - W_a) x_i,
    so it is applied per point and only its output is gathered along the edges (the same
    function as applying it per edge, k times cheaper). In eval mode batch norm is a fixed
    affine map per channel and leaky ReLU is increasing, so the max over the edges of
    act(norm(e)) is act(norm(max e)) where the channel's scale is positive and act(norm(min e))
    where it is negative: inference pools the gathered features first and normalises N points
    instead of N k edges (`pool_first`; training always takes the edge-wise path).
    """

    pool_first = True
    """Eval-mode inference pools before normalising (False: the edge-wise reference)."""

    def __init__(self, in_channels: int, out_channels: int, k: int) -> None:
        super().__init__()
        self.k = k
        self.neighbour = nn.Conv1d(in_channels, out_channels, 1, bias=False)
        self.centre = nn.Conv1d(in_channels, out_channels, 1, bias=False)
        self.norm = nn.BatchNorm2d(out_channels)
        self.act = nn.LeakyReLU(0.2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, N) -> (B, out_channels, N)."""
        idx = knn_indices(x, self.k)
        a = self.neighbour(x)
        centre = self.centre(x) - a
        if self.training or not self.pool_first:
            edges = gather_neighbours(a, idx) + centre.unsqueeze(3)
            return self.act(self.norm(edges)).max(dim=-1).values
        B, C, N = a.shape
        flat = (idx + (torch.arange(B, device=a.device) * N).view(B, 1, 1)).reshape(-1)
        picked = a.transpose(1, 2).reshape(B * N, C)[flat].view(B, N, self.k, C)
        norm = self.norm
        scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
        # (B, N, C), channels contiguous (amax and amin run much faster than aminmax here).
        pooled = torch.where(scale >= 0, picked.amax(dim=2), picked.amin(dim=2))
        pooled = pooled.transpose(1, 2) + centre
        shift = norm.bias - norm.running_mean * scale
        return self.act(pooled * scale.view(1, -1, 1) + shift.view(1, -1, 1))


class ContactDgcnn(nn.Module):
    """Per-vertex contact logits and net contact force from fitted finger shapes.

    Args:
        rest_vertices_m: (V, 3) template rest surface (both fingers, MOE frame); fixes which
            vertices the network runs on and how its outputs reach every vertex.
        config: network settings.
    """

    def __init__(self, rest_vertices_m: np.ndarray, config: DgcnnConfig = DgcnnConfig()) -> None:
        super().__init__()
        rest = np.asarray(rest_vertices_m, dtype=float)
        if rest.ndim != 2 or rest.shape[1] != 3 or len(rest) < config.n_points:
            raise ValueError(
                f"rest_vertices_m must be (V, 3) with V >= n_points ({config.n_points}), "
                f"got {rest.shape}"
            )
        self.config = config
        sample = farthest_point_ids(rest, config.n_points)
        distance, nearest = cKDTree(rest[sample]).query(rest, k=3)
        weight = 1.0 / np.maximum(distance, 1e-6)
        weight /= weight.sum(axis=1, keepdims=True)
        self.register_buffer("rest_vertices_m", torch.tensor(rest, dtype=torch.float32))
        self.register_buffer("sample_ids", torch.tensor(sample, dtype=torch.long))
        self.register_buffer("interp_ids", torch.tensor(nearest, dtype=torch.long))
        self.register_buffer("interp_weights", torch.tensor(weight, dtype=torch.float32))
        in_channels = 3 + 3 * config.use_free_shape + 4 * config.use_approach
        layers, channels = [], in_channels
        for out in config.edge_channels:
            layers.append(EdgeConv(channels, out, config.k))
            channels = out
        self.edge_convs = nn.ModuleList(layers)
        stacked = sum(config.edge_channels)
        g, h = config.global_channels, config.head_channels
        self.lift = nn.Sequential(
            nn.Conv1d(stacked, g, 1, bias=False), nn.BatchNorm1d(g), nn.LeakyReLU(0.2)
        )
        self.segment = nn.Sequential(
            nn.Conv1d(stacked + g, h, 1, bias=False),
            nn.BatchNorm1d(h),
            nn.LeakyReLU(0.2),
            nn.Conv1d(h, 1, 1),
        )
        self.force = nn.Sequential(nn.Linear(2 * g, h), nn.LeakyReLU(0.2), nn.Linear(h, 3))

    @property
    def n_vertices(self) -> int:
        """V, the template's vertex count."""
        return len(self.rest_vertices_m)

    def features(
        self,
        vertices_m: torch.Tensor,
        free_vertices_m: torch.Tensor,
        approach: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, C, n_points) network input from (B, V, 3) fitted and free shapes and (B, 3)
        approach directions."""
        c = self.config
        x = vertices_m[:, self.sample_ids]
        parts = [x / c.position_scale_m]
        if c.use_free_shape:
            parts.append((x - free_vertices_m[:, self.sample_ids]) / c.displacement_scale_m)
        if c.use_approach:
            if approach is None or approach.shape != (len(x), 3):
                raise ValueError(
                    f"this network needs the approach direction, ({len(x)}, 3), got "
                    f"{None if approach is None else tuple(approach.shape)}"
                )
            unit = approach / approach.norm(dim=1, keepdim=True).clamp_min(1e-9)
            reach = (x * unit[:, None, :]).sum(dim=2)
            behind = reach.max(dim=1, keepdim=True).values - reach
            parts.append((behind / c.approach_scale_m).unsqueeze(2))
            parts.append(unit[:, None, :].expand(-1, x.shape[1], -1))
        return torch.cat(parts, dim=2).transpose(1, 2)

    def forward(
        self,
        vertices_m: torch.Tensor,
        free_vertices_m: torch.Tensor,
        approach: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Contact logits (B, V) for every template vertex and net force (B, 3), N.

        Args:
            vertices_m: (B, V, 3) fitted shapes, MOE frame.
            free_vertices_m: (B, V, 3) free shapes for the same tendon states (ignored when the
                config does not use them).
            approach: (B, 3) directions the fingers moved toward the subject, MOE frame (needed
                when the config uses them).
        """
        if vertices_m.ndim != 3 or vertices_m.shape[1:] != (self.n_vertices, 3):
            raise ValueError(
                f"vertices_m must be (B, {self.n_vertices}, 3), got {tuple(vertices_m.shape)}"
            )
        if free_vertices_m.shape != vertices_m.shape:
            raise ValueError("free_vertices_m must have the shape of vertices_m")
        x = self.features(vertices_m, free_vertices_m, approach)
        outputs = []
        for layer in self.edge_convs:
            x = layer(x)
            outputs.append(x)
        stacked = torch.cat(outputs, dim=1)
        lifted = self.lift(stacked)
        pooled = torch.cat([lifted.max(dim=2).values, lifted.mean(dim=2)], dim=1)
        n = stacked.shape[2]
        per_point = torch.cat(
            [stacked, lifted.max(dim=2, keepdim=True).values.expand(-1, -1, n)], 1
        )
        logits = self.segment(per_point).squeeze(1)  # (B, n_points)
        full = (logits[:, self.interp_ids] * self.interp_weights).sum(dim=2)
        return full, self.force(pooled) * self.config.force_scale_n


def save_checkpoint(
    path, model: ContactDgcnn, threshold: float, metrics: dict, train_config: dict
) -> None:
    """Write the weights, the network config, the decision threshold and training figures."""
    torch.save(
        {
            "format": "moecare-contact-dgcnn-1",
            "config": dataclasses.asdict(model.config),
            "state_dict": {k: v.cpu() for k, v in model.state_dict().items()},
            "threshold": float(threshold),
            "metrics": _plain(metrics),
            "train_config": _plain(train_config),
        },
        path,
    )


def _plain(value):
    """`value` with numpy scalars and arrays as Python numbers and lists, tuples as lists, so
    that the checkpoint loads with `weights_only=True`."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    return value


def load_checkpoint(path, device: str | torch.device = "cpu") -> tuple[ContactDgcnn, dict]:
    """(model in eval mode on `device`, the checkpoint's other entries).

    Only tensors and plain containers are read (`torch.load(weights_only=True)`): a file that
    pickles anything else, which loading would execute, is refused.

    Raises:
        ValueError: the file is not a weights-only contact DGCNN checkpoint (names the file).
    """
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(
            f"refusing to load {path}: it pickles more than tensors and plain values, and "
            "loading it would run code from the file; use a checkpoint written by "
            "`moecare train contact`"
        ) from None
    except (RuntimeError, EOFError, OSError) as exc:
        raise ValueError(f"cannot read the checkpoint {path}: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != "moecare-contact-dgcnn-1":
        raise ValueError(f"{path} is not a contact DGCNN checkpoint (moecare-contact-dgcnn-1)")
    raw = dict(data["config"])
    raw["edge_channels"] = tuple(raw["edge_channels"])
    raw.setdefault("use_approach", False)  # checkpoints from before the approach input
    config = DgcnnConfig(**raw)
    rest = data["state_dict"]["rest_vertices_m"].numpy()
    model = ContactDgcnn(rest, config)
    model.load_state_dict(data["state_dict"])
    model.to(device).eval()
    return model, {k: v for k, v in data.items() if k not in ("state_dict",)}
