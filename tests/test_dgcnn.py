"""The contact DGCNN: graph construction, shapes and devices, learning, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from perception.dgcnn import (
    ContactDgcnn,
    DgcnnConfig,
    EdgeConv,
    farthest_point_ids,
    gather_neighbours,
    knn_indices,
    load_checkpoint,
    save_checkpoint,
)

SMALL = DgcnnConfig(n_points=48, k=6, edge_channels=(16, 16), global_channels=32, head_channels=16)
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _rest(n: int = 120, seed: int = 0) -> np.ndarray:
    """Two finger-like rods of points, 30 mm apart, MOE frame (m)."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.0, 0.08, n)
    angle = rng.uniform(0.0, 2 * np.pi, n)
    x = np.where(np.arange(n) < n // 2, -0.015, 0.015) + 0.009 * np.cos(angle)
    return np.column_stack([x, 0.009 * np.sin(angle), z])


def test_knn_matches_brute_force():
    x = torch.randn(3, 5, 40, generator=torch.Generator().manual_seed(1))
    idx = knn_indices(x, 7)
    points = x.transpose(1, 2).numpy()
    for b in range(3):
        d = np.linalg.norm(points[b][:, None] - points[b][None], axis=2)
        reference = np.argsort(d, axis=1)[:, :7]
        assert np.array_equal(np.sort(idx[b].numpy(), axis=1), np.sort(reference, axis=1))
        assert np.array_equal(idx[b, :, 0].numpy(), np.arange(40))  # each point is its nearest


def test_gather_neighbours_picks_the_indexed_points():
    x = torch.randn(2, 4, 10)
    idx = torch.randint(0, 10, (2, 10, 3))
    out = gather_neighbours(x, idx)
    assert out.shape == (2, 4, 10, 3)
    for b, n, j in [(0, 3, 1), (1, 9, 2), (1, 0, 0)]:
        assert torch.equal(out[b, :, n, j], x[b, :, idx[b, n, j]])


def test_edge_conv_is_the_mlp_on_edge_features():
    torch.manual_seed(0)
    layer = EdgeConv(3, 8, 5).eval()
    x = torch.randn(2, 3, 30)
    idx = knn_indices(x, 5)
    neighbours = gather_neighbours(x, idx)
    centre = x.unsqueeze(3).expand_as(neighbours)
    edges = torch.cat([neighbours - centre, centre], dim=1)  # (B, 2C, N, k)
    Wa, Wc = layer.neighbour.weight[:, :, 0], layer.centre.weight[:, :, 0]
    W = torch.cat([Wa, Wc], dim=1)  # W [x_j - x_i; x_i] = Wa x_j + (Wc - Wa) x_i
    reference = torch.einsum("oc,bcnk->bonk", W, edges)
    expected = layer.act(layer.norm(reference)).max(dim=-1).values
    assert torch.allclose(layer(x), expected, atol=1e-5)


def test_farthest_points_are_distinct_and_spread():
    rest = _rest()
    ids = farthest_point_ids(rest, 40)
    assert len(np.unique(ids)) == 40
    both = np.sign(rest[ids, 0])
    assert (both < 0).sum() >= 10 and (both > 0).sum() >= 10
    with pytest.raises(ValueError):
        farthest_point_ids(rest, 0)


@pytest.mark.parametrize("device", DEVICES)
def test_output_shapes_on_each_device(device):
    model = ContactDgcnn(_rest(), SMALL).to(device).eval()
    x = torch.tensor(_rest(), dtype=torch.float32, device=device).expand(3, -1, -1)
    up = torch.tensor([[0.0, 0.0, 1.0]], device=device).expand(3, -1)
    logits, force = model(x, x, up)
    assert logits.shape == (3, 120) and force.shape == (3, 3)
    assert logits.device.type == device and torch.all(torch.isfinite(logits))
    with pytest.raises(ValueError):
        model(x[:, :100], x[:, :100], up)
    with pytest.raises(ValueError, match="needs the approach direction"):
        model(x, x)


def test_the_approach_input_is_the_distance_behind_the_extreme():
    model = ContactDgcnn(_rest(), SMALL)
    x = torch.tensor(_rest(), dtype=torch.float32)[None]
    sampled = x[0, model.sample_ids].numpy()
    for direction in ([0.0, 0.0, 1.0], [0.0, -2.0, 0.0]):
        a = torch.tensor([direction])
        features = model.features(x, x, a)[0].numpy()  # (C, n): pos, displacement, behind, dir
        unit = np.asarray(direction) / np.linalg.norm(direction)
        reach = sampled @ unit
        expected = (reach.max() - reach) / SMALL.approach_scale_m
        assert np.allclose(features[6], expected, atol=1e-4)
        assert np.allclose(features[7:10], unit[:, None], atol=1e-6)
    assert features.shape[0] == 10
    without = ContactDgcnn(_rest(), DgcnnConfig(**{**SMALL.__dict__, "use_approach": False}))
    assert without.features(x, x).shape[1] == 6


def _tiny_set(n: int = 12, seed: int = 0):
    """Shapes with a dent pushed into one random spot; label: the dented vertices."""
    rng = np.random.default_rng(seed)
    rest = _rest()
    xs, labels, forces = [], [], []
    for _ in range(n):
        centre = rest[rng.integers(len(rest))]
        d = np.linalg.norm(rest - centre, axis=1)
        dent = np.exp(-((d / 0.01) ** 2))
        x = rest.copy()
        x[:, 1] -= 0.004 * dent
        xs.append(x)
        labels.append(dent > 0.5)
        forces.append([0.0, -dent.sum() / 10.0, 0.0])
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    free = torch.tensor(rest, dtype=torch.float32).expand(n, -1, -1)
    approach = torch.tensor([[0.0, -1.0, 0.0]]).expand(n, -1)
    return rest, t(xs), free, approach, t(labels), t(forces)


def test_training_steps_lower_the_loss():
    torch.manual_seed(0)
    rest, x, free, a, y, f = _tiny_set()
    model = ContactDgcnn(rest, SMALL)
    optimiser = torch.optim.Adam(model.parameters(), lr=5e-3)
    pos_weight = torch.tensor(float((1 - y.mean()) / y.mean()))

    def loss_now() -> float:
        model.eval()
        with torch.no_grad():
            logits, force = model(x, free, a)
        model.train()
        bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, y, pos_weight=pos_weight)
        return float(bce + torch.nn.functional.mse_loss(force, f))

    before = loss_now()
    for _ in range(40):
        logits, force = model(x, free, a)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(
            logits, y, pos_weight=pos_weight
        ) + torch.nn.functional.mse_loss(force, f)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    assert loss_now() < 0.7 * before


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    rest, x, free, approach, _, _ = _tiny_set(3)
    model = ContactDgcnn(rest, SMALL).eval()
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, 0.42, {"held_out_iou": 0.5}, {"epochs": 1})
    loaded, info = load_checkpoint(path)
    assert info["threshold"] == pytest.approx(0.42) and info["metrics"]["held_out_iou"] == 0.5
    assert loaded.config == SMALL
    with torch.no_grad():
        a, fa = model(x, free, approach)
        b, fb = loaded(x, free, approach)
    assert torch.allclose(a, b) and torch.allclose(fa, fb)
    # A checkpoint from before the approach input has neither key and loads without it.
    shape_only = DgcnnConfig(**{**SMALL.__dict__, "use_approach": False})
    save_checkpoint(path, ContactDgcnn(rest, shape_only), 0.5, {}, {})
    older = torch.load(path, weights_only=False)
    del older["config"]["use_approach"], older["config"]["approach_scale_m"]
    torch.save(older, path)
    assert load_checkpoint(path)[0].config == shape_only
    torch.save({"format": "other"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a contact DGCNN checkpoint"):
        load_checkpoint(tmp_path / "bad.pt")
