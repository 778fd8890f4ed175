"""One press of the contact dataset: a random object pressed against the MOE.

`PressSampler` draws a random tendon state, solves the free (contact-free) shape, picks a
point on one finger's free surface and a press direction within a cone around its inward
normal, places a random object (sphere, ellipsoid, capsule, box, head, arm) in a random
orientation so that its leading point just touches that point (or the outside of its compliant
layer), then moves the object along the press direction in steps of ``press_step_m`` up to a
random deepest depth; each step is one warm-started solve (with a linear predictor) and one
sample (`moecare_tasks.sim.dataset` writes them in shards).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from moecare_tasks.moe.contact_terms import may_come_within
from moecare_tasks.moe.finger_mesh import vertex_normals
from moecare_tasks.moe.moe_model import ContactSpec, MoeModel, SolveResult
from moecare_tasks.sim import shapes

if TYPE_CHECKING:
    from moecare_tasks.sim.dataset import DatasetParams

OBJECT_KINDS = ("sphere", "ellipsoid", "capsule", "box", "head", "arm")
REJECTION_REASONS = ("no_convergence", "hits_wrist", "no_contact", "penetration", "object_error")
TOUCH_TOLERANCE_M = 1e-7
"""How far past the first touch the bisection of `_first_touch` may leave the object, m."""


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def _draw_object(kind: str, object_seed: int, p: DatasetParams):
    """(sdf in the object frame, params (8,), layer thickness m) for one object."""
    rng = np.random.default_rng(object_seed)
    params = np.zeros(8)
    layer = 0.0
    if kind == "sphere":
        params[0] = rng.uniform(*p.sphere_radius_m)
        sdf = shapes.Sphere(radius_m=params[0])
    elif kind == "ellipsoid":
        params[:3] = rng.uniform(*p.ellipsoid_radius_m, 3)
        sdf = shapes.Ellipsoid(radii_m=tuple(params[:3]))
    elif kind == "capsule":
        params[:2] = rng.uniform(*p.capsule_radius_m), rng.uniform(*p.capsule_half_length_m)
        sdf = shapes.Capsule(radius_m=params[0], half_length_m=params[1])
    elif kind == "box":
        params[:3] = rng.uniform(*p.box_half_extent_m, 3)
        sdf = shapes.Box(half_extents_m=tuple(params[:3]))
    elif kind == "head":
        from moecare_tasks.sim import subjects
        from moecare_tasks.sim.settings import HeadShapeConfig

        vertices, faces, _, head = subjects.random_head(HeadShapeConfig(), rng)
        params[:3] = head["scale"]
        sdf = shapes.MeshSdf(vertices, faces)
        if rng.uniform() < p.layered_fraction:
            layer = rng.uniform(*p.hair_thickness_m)
    elif kind == "arm":
        from moecare_tasks.sim import subjects
        from moecare_tasks.sim.settings import ArmShapeConfig

        arm = subjects.random_arm(ArmShapeConfig(), rng)
        shoulder, elbow, wrist = subjects.arm_axis_points(arm)
        params[:6] = [arm[k] for k in subjects.ARM_FIELDS]
        sdf = shapes.Union(
            [
                _tapered(shoulder, elbow, params[1], params[2]),
                _tapered(elbow, wrist, params[2], params[4]),
            ]
        )
        if rng.uniform() < p.layered_fraction:
            layer = rng.uniform(*p.gown_thickness_m)
    else:
        raise ValueError(f"unknown object kind {kind!r}; valid: {', '.join(OBJECT_KINDS)}")
    return sdf, params, layer


def _tapered(start: np.ndarray, end: np.ndarray, r0: float, r1: float) -> shapes.TaperedCapsule:
    axis = end - start
    length = float(np.linalg.norm(axis))
    pose = np.eye(4)
    pose[:3, :3] = Rotation.align_vectors([axis / length], [[0.0, 0.0, 1.0]])[0].as_matrix()
    pose[:3, 3] = start
    return shapes.TaperedCapsule(pose=pose, radius_0_m=r0, radius_1_m=r1, length_m=length)


def _available_kinds() -> tuple[bool, ...]:
    """Heads and arms need the subjects module (another part of the simulator)."""
    try:
        from moecare_tasks.sim import subjects  # noqa: F401
    except ImportError:
        return (True, True, True, True, False, False)
    return (True,) * len(OBJECT_KINDS)


def _wrist_points(p: DatasetParams, spacing_m: float = 0.005) -> np.ndarray:
    """A grid filling the wrist box, faces included (MOE frame, m)."""
    h, c = np.asarray(p.wrist_half_extents_m), np.asarray(p.wrist_centre_m)
    axes = [np.linspace(-h[i], h[i], max(2, int(2 * h[i] / spacing_m) + 1)) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3) + c


def _cone_direction(axis: np.ndarray, half_angle: float, rng: np.random.Generator) -> np.ndarray:
    """A unit vector uniformly distributed in the cone of `half_angle` around `axis`."""
    cos_t = rng.uniform(np.cos(half_angle), 1.0)
    phi = rng.uniform(0.0, 2.0 * np.pi)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    sin_t = np.sqrt(1.0 - cos_t**2)
    return cos_t * axis + sin_t * (np.cos(phi) * e1 + np.sin(phi) * e2)


def _leading_point(sdf, direction: np.ndarray, far_m: float = 1.0) -> np.ndarray:
    """The object's surface point nearest to a point far along `direction` (its leading point
    when it moves that way), by repeated projection along the SDF gradient."""
    point = direction[None, :] * far_m
    for _ in range(8):
        d, n = sdf(point)
        point = point - d[:, None] * n
        if abs(d[0]) < 1e-7:
            break
    return point[0]


def _first_touch(
    local,
    T: np.ndarray,
    centre: np.ndarray,
    direction: np.ndarray,
    surface_m: np.ndarray,
    layer_m: float,
) -> np.ndarray:
    """Object position on its trajectory (moving along `direction`) where it first touches the
    free surface: backs it off from `centre` until no vertex is closer than `layer_m` (the
    aimed vertex touches unless another part of the fingers is in the way), by bisection to
    TOUCH_TOLERANCE_M.

    The bisection looks only at the vertices that can touch within its bracket: backed off by
    b, a vertex d > 0 away at `centre` is at least d - b away where the field is exact outside
    the object, and d - SDF_LIPSCHITZ b away by assumption elsewhere. There the answer is
    checked on every vertex, and searched on every vertex where that check fails (a field
    steeper than the bound)."""

    def distances_at(back_m: float, vertices: np.ndarray | slice) -> np.ndarray:
        T_try = T.copy()
        T_try[:3, 3] = centre - direction * back_m
        return local.moved(T_try)(surface_m[vertices])[0]

    def clear(back_m: float, vertices: np.ndarray | slice) -> bool:
        d = distances_at(back_m, vertices)
        return len(d) == 0 or bool(np.min(d) >= layer_m - 1e-7)

    distances = distances_at(0.0, slice(None))
    if np.min(distances) >= layer_m - 1e-7:
        return centre

    def near(back_m: float) -> np.ndarray:
        """The vertices that may be closer than the layer when backed off by up to back_m."""
        return may_come_within(distances, back_m, layer_m)

    def search(pruned: bool) -> float:
        lo, hi = 0.0, 0.002
        vertices = near(hi) if pruned else slice(None)
        while not clear(hi, vertices):
            lo, hi = hi, 2.0 * hi
            if hi > 1.0:
                return hi
            vertices = near(hi) if pruned else vertices
        while hi - lo > TOUCH_TOLERANCE_M:
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if clear(mid, vertices) else (mid, hi)
        return hi

    back = search(pruned=True)
    exact = getattr(local, "exact_outside", False)
    if not exact and back <= 1.0 and not clear(back, slice(None)):
        back = search(pruned=False)
    return centre - direction * back


class _WristCheck:
    """Whether an object moving along a press reaches into the wrist box (a wrist point inside
    it). Where the field is exact outside the object, a point d away stays outside until the
    object has moved d, so after the first depth only the points that may have come inside
    (`may_come_within`) are looked at; elsewhere every point at every depth."""

    def __init__(self, points: np.ndarray, exact_outside: bool):
        self.points, self.exact = points, exact_outside
        self._first: tuple[float, np.ndarray] | None = None  # depth m, distances m there

    def reached(self, sdf, depth_m: float) -> bool:
        if self._first is None or not self.exact:
            d = sdf(self.points)[0]
            self._first = (depth_m, d)
            return bool(np.min(d) < 0.0)
        first_depth, first_d = self._first
        near = may_come_within(first_d, depth_m - first_depth, 0.0)
        return len(near) > 0 and bool(np.min(sdf(self.points[near])[0]) < 0.0)


@dataclass
class Press:
    free: SolveResult
    samples: list[tuple[SolveResult, dict]]
    rejected: Counter


class PressSampler:
    """Draws presses and their samples for one random stream (one shard or one bench run)."""

    def __init__(self, model: MoeModel, params: DatasetParams):
        self.model, self.p = model, params
        self.wrist = _wrist_points(params)
        weights = np.asarray(params.object_weights) * np.asarray(_available_kinds())
        if weights.sum() <= 0:
            raise ValueError("object_weights leave no available object kind")
        self.kind_prob = weights / weights.sum()
        rest = model.rest_surface_m
        fp = params.model.finger
        high = rest[:, 2] >= params.min_aim_height_m
        self.tip_vertices = np.flatnonzero(rest[:, 2] >= fp.length_m - fp.width_m)
        self.side_vertices = np.flatnonzero(high & (rest[:, 2] < fp.length_m - fp.width_m))

    def press(self, rng: np.random.Generator) -> Press:
        p, model = self.p, self.model
        rejected: Counter = Counter()
        u = rng.uniform(-p.max_tendon_m, p.max_tendon_m, 4)
        free = model.solve(u)
        kind = OBJECT_KINDS[rng.choice(len(OBJECT_KINDS), p=self.kind_prob)]
        object_seed = int(rng.integers(2**62))
        pool = self.tip_vertices if rng.uniform() < p.tip_fraction else self.side_vertices
        vertex = int(rng.choice(pool))
        direction = _cone_direction(
            -vertex_normals(free.surface_m, model.surface_faces)[vertex], p.press_cone_rad, rng
        )
        R = _random_rotation(rng)
        deepest = rng.uniform(*p.press_depth_m)
        n_steps = int(np.ceil(deepest / p.press_step_m - 1e-9))
        depths = deepest * np.arange(1, n_steps + 1) / n_steps
        if not free.converged:
            rejected["no_convergence"] += n_steps
            return Press(free, [], rejected)
        try:
            local, obj_params, layer = _draw_object(kind, object_seed, p)
        except (ImportError, OSError, ValueError):
            rejected["object_error"] += n_steps
            return Press(free, [], rejected)
        T = np.eye(4)
        T[:3, :3] = R
        rotated = local.moved(T)
        touch = free.surface_m[vertex] - _leading_point(rotated, direction)
        touch = _first_touch(local, T, touch, direction, free.surface_m, layer)
        mu = float(np.random.default_rng([object_seed, 1]).uniform(*p.friction_coefficient))
        samples = []
        state, previous, last_depth, last_step = free.state, None, 0.0, 0.0
        wrist = _WristCheck(self.wrist, getattr(local, "exact_outside", False))
        for j, depth in enumerate(depths):
            T[:3, 3] = touch + direction * depth
            sdf = local.moved(T)
            if wrist.reached(sdf, depth):
                rejected["hits_wrist"] += n_steps - j
                break
            warm = state
            if previous is not None:
                warm = state.extrapolated(previous, (depth - last_depth) / last_step)
            motion = np.eye(4)
            motion[:3, 3] = direction * (depth - last_depth)  # the object since `state`
            spec = ContactSpec(sdf, layer_thickness_m=layer, friction_coefficient=mu)
            result = model.solve(u, spec, warm=warm, object_motion=motion)
            if not result.converged:
                rejected["no_convergence"] += n_steps - j
                break
            previous, state = state, result.state
            last_step, last_depth = depth - last_depth, depth
            if result.max_penetration_m > p.max_penetration_m:
                rejected["penetration"] += 1
                continue
            if p.require_contact and not result.contact_label.any():
                rejected["no_contact"] += 1
                continue
            info = dict(
                kind=OBJECT_KINDS.index(kind),
                params=obj_params,
                seed=object_seed,
                T=T.copy(),
                layer=layer,
                friction=mu,
                direction=direction,
                depth=depth,
                finger=int(model.finger_of_vertex[vertex]),
                vertex=vertex,
            )
            samples.append((result, info))
        return Press(free, samples, rejected)

    def stream(self, rng: np.random.Generator) -> Iterator[Press]:
        while True:
            yield self.press(rng)
