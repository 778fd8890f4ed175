"""Subjects the fingers touch: a head under hair, an arm under a gown, or a user's mesh.

Each subject gives three things, kept apart:
- contact: a signed distance field in the subject frame and a compliant layer thickness (hair or
  gown compressed by the fingers), for the finger solver;
- appearance: coloured meshes for the camera (hair surface and strands, gown, skin);
- ground truth: the bald surface and the task region (`GroundTruth`), read only by evaluation.

Subject frames. Head: x towards the nose, y towards the left ear, z up, origin near the centre
of the head, the neck 0.164 m below it (the fsaverage frame turned -90 degrees about z). Arm:
origin at the elbow centre, upper arm along -x, forearm in the x-y plane at the elbow flexion
angle, z up. Mesh: the file's own frame, which must be the head frame for a mesh under hair
and the arm frame for a mesh under a gown (metres). `SubjectConfig.pose` places the subject
frame in the robot base frame.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from moecare_tasks.canonical_head import (
    R_SUBJECT_FSAVERAGE,
    canonical_head_arrays,
    head_hair_weight,
)
from moecare_tasks.errors import InputError
from moecare_tasks.moe.fem import SdfFunction
from moecare_tasks.sim import shapes
from moecare_tasks.sim.camera import HairStrands, SceneMesh, strands_around_fingers
from perception.open3d_pool import o3d

if TYPE_CHECKING:
    from moecare_tasks.moe.params import MoeParams
from moecare_tasks.sim.settings import ArmShapeConfig, HeadShapeConfig, SubjectConfig, SubjectPose
from moecare_tasks.sim.subject_types import GroundTruth, Subject


def canonical_head() -> trimesh.Trimesh:
    """The fsaverage adult scalp (about 2,000 vertices, closed, m, head frame)."""
    vertices, faces = canonical_head_arrays()
    return trimesh.Trimesh(vertices.copy(), faces.copy(), process=False)


@functools.lru_cache(maxsize=1)
def _smooth_head_arrays() -> tuple[np.ndarray, np.ndarray]:
    """The canonical head after one Loop subdivision (~8,000 vertices, ~5 mm edges), in the
    head subject frame (x to the nose, y to the left ear, z up)."""
    vertices, faces = canonical_head_arrays()
    vertices, faces = trimesh.remesh.subdivide_loop(vertices, faces, iterations=1)
    return vertices @ R_SUBJECT_FSAVERAGE.T, faces


def mesh_hair_weight(vertices_m: np.ndarray) -> np.ndarray:
    """Where hair grows on a user's head mesh (head subject frame, m), 0..1 per vertex: the
    canonical head's hairline (`head_hair_weight`) with the mesh's bounding box mapped onto
    the canonical head's, so that a head of another size or origin has hair above its
    forehead, ears and nape, and none on an upward-facing brow, nose or chin."""
    canonical, _ = _smooth_head_arrays()
    lo, hi = canonical.min(axis=0), canonical.max(axis=0)
    mesh_lo, mesh_hi = vertices_m.min(axis=0), vertices_m.max(axis=0)
    scale = (hi - lo) / np.maximum(mesh_hi - mesh_lo, 1e-9)
    return head_hair_weight((vertices_m - 0.5 * (mesh_lo + mesh_hi)) * scale + 0.5 * (lo + hi))


# ---------------------------------------------------------------------------------------------
# Builders


def build_subject(config: SubjectConfig) -> Subject:
    """Build the configured subject (deterministic in `config.seed`)."""
    if config.kind == "head":
        return _build_head(config)
    if config.kind == "arm":
        return _build_arm(config)
    if config.kind == "mesh":
        return _build_mesh(config)
    raise ValueError(f"unknown subject kind {config.kind!r}; valid: head, arm, mesh")


def random_head(config: HeadShapeConfig, rng: np.random.Generator):
    """A random head in the head frame: (vertices (V, 3) m, faces, extra pose 4x4, params).

    Per-axis scale, then `n_bumps` Gaussian bumps along the vertex normals; the extra pose
    (roll, pitch, yaw and offset) is applied on top of the configured placement.
    """
    vertices, faces = _smooth_head_arrays()
    if not config.randomize:
        return vertices.copy(), faces, np.eye(4), {"scale": [1.0, 1.0, 1.0]}
    lo, hi = config.scale_range
    scale = rng.uniform(lo, hi, 3)
    v = vertices * scale
    normals = trimesh.Trimesh(v, faces, process=False).vertex_normals
    centres = v[rng.integers(0, len(v), config.n_bumps)]
    amplitudes = rng.uniform(-config.bump_amplitude_m, config.bump_amplitude_m, config.n_bumps)
    widths = rng.uniform(*config.bump_width_m, config.n_bumps)
    d2 = ((v[:, None, :] - centres[None]) ** 2).sum(-1)
    bump = (amplitudes * np.exp(-0.5 * d2 / widths**2)).sum(axis=1)
    v = v + normals * bump[:, None]
    jitter = SubjectPose(
        tuple(rng.uniform(-config.pose_jitter_m, config.pose_jitter_m, 3)),
        tuple(rng.uniform(-1.0, 1.0, 3) * np.asarray(config.pose_jitter_rad)),
    )
    params = {
        "scale": scale.tolist(),
        "bump_amplitude_m": amplitudes.tolist(),
        "bump_width_m": widths.tolist(),
        "jitter_position_m": list(jitter.position_m),
        "jitter_rpy_rad": list(jitter.rpy_rad),
    }
    return v, faces, jitter.matrix(), params


def _build_head(config: SubjectConfig) -> Subject:
    rng = np.random.default_rng(config.seed)
    vertices, faces, T_jitter, params = random_head(config.head, rng)
    canonical, _ = _smooth_head_arrays()
    hair = head_hair_weight(canonical)
    surface = trimesh.Trimesh(vertices, faces, process=False)
    region = hair > 0.5
    return _finish_haired(config, surface, hair, region, config.pose.matrix() @ T_jitter, params)


def _build_mesh(config: SubjectConfig) -> Subject:
    surface = load_subject_mesh(config.mesh)
    if config.resolved_cover == "gown":
        return _build_mesh_arm(config, surface)
    hair = mesh_hair_weight(np.asarray(surface.vertices))
    region = hair > 0.5
    return _finish_haired(config, surface, hair, region, config.pose.matrix(), {})


def load_subject_mesh(path: str) -> trimesh.Trimesh:
    """Load a closed mesh file (PLY, OBJ, STL; metres) as a subject surface.

    Raises:
        InputError: the file is missing, unreadable, not a closed (watertight) mesh, or its
            size suggests it is not in metres.
    """
    if not path:
        raise InputError(
            "subject.kind is 'mesh' but subject.mesh is empty",
            hint="set subject.mesh=PATH to a closed PLY/OBJ/STL mesh in metres",
        )
    file = Path(path).expanduser()
    if not file.is_file():
        raise InputError(
            f"subject mesh file not found: {file}",
            hint="give the path of a closed PLY, OBJ or STL mesh in metres",
        )
    try:
        mesh = trimesh.load(file, force="mesh")
    except Exception as error:  # trimesh raises many kinds for bad files
        raise InputError(
            f"cannot read subject mesh {file}: {error}", hint="valid: PLY, OBJ, STL"
        ) from error
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"subject mesh {file} has no triangles", hint="valid: PLY, OBJ, STL")
    mesh.merge_vertices()
    if not mesh.is_watertight:
        raise InputError(
            f"subject mesh {file} is not closed (watertight): the fingers need an inside",
            hint="close the holes (e.g. Poisson reconstruction or trimesh.repair.fill_holes)",
        )
    extent = float(np.max(mesh.extents))
    if not 0.01 <= extent <= 3.0:
        raise InputError(
            f"subject mesh {file} is {extent:g} units across; it must be in metres",
            hint="scale it to metres (a head is about 0.2 m across, an arm about 0.6 m long)",
        )
    return _wound_outward(mesh)


def _wound_outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The closed mesh with its faces wound consistently and facing out (in place): the
    fingers' distance to it takes its sign from the faces' orientation."""
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _finish_haired(
    config: SubjectConfig,
    surface: trimesh.Trimesh,
    hair_weight: np.ndarray,
    region: np.ndarray,
    T_base_subject: np.ndarray,
    params: dict,
) -> Subject:
    """Subject from a bald surface and where hair grows on it."""
    rng = np.random.default_rng([config.seed, 1])
    t = config.hair_thickness_m if config.resolved_cover == "hair" else 0.0
    skin, hair_rgb = np.asarray(config.skin_rgb), np.asarray(config.hair_rgb)
    weight = hair_weight if t > 0 else np.zeros(len(surface.vertices))
    outer = surface.vertices + surface.vertex_normals * (t * weight)[:, None]
    colors = skin * (1 - weight[:, None]) + hair_rgb * weight[:, None]
    visuals = [SceneMesh(outer, np.asarray(surface.faces), colors)]
    strands = None
    if t > 0 and config.n_hair_strands > 0:
        strands = _hair_strands(config, outer, np.asarray(surface.faces), weight, rng)
    ground_truth = GroundTruth(config.kind, T_base_subject, surface, region, params)
    sdf = shapes.MeshSdf(surface.vertices, surface.faces)
    return Subject(sdf, t, visuals, T_base_subject, ground_truth, strands)


def _hair_strands(
    config: SubjectConfig,
    vertices: np.ndarray,
    faces: np.ndarray,
    weight: np.ndarray,
    rng: np.random.Generator,
) -> HairStrands:
    """Strands arching over the hair surface along quadratic curves."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    face_weight = weight[faces].min(axis=1) * mesh.area_faces
    n = config.n_hair_strands
    face_ids = rng.choice(len(faces), size=n, p=face_weight / face_weight.sum())
    bary = rng.dirichlet(np.ones(3), size=n)
    roots = np.einsum("nk,nkc->nc", bary, vertices[faces[face_ids]])
    normals = mesh.face_normals[face_ids]
    # Combed mostly downhill (gravity along -z of the subject), with random spread.
    down = np.array([0.0, 0.0, -1.0]) + rng.normal(0.0, 0.8, (n, 3))
    direction = down - (down * normals).sum(1, keepdims=True) * normals
    direction /= np.linalg.norm(direction, axis=1, keepdims=True) + 1e-12
    length = rng.uniform(*config.hair_strand_length_m, n)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    ends_guess = roots + direction * length[:, None]
    ends = scene.compute_closest_points(o3d.core.Tensor(ends_guess.astype(np.float32)))
    ends = ends["points"].numpy().astype(np.float64)
    mid = 0.5 * (roots + ends)
    mid_normal = scene.compute_closest_points(o3d.core.Tensor(mid.astype(np.float32)))
    mid_normal = mid_normal["primitive_normals"].numpy().astype(np.float64)
    apex = mid + mid_normal * rng.uniform(*config.hair_strand_height_m, n)[:, None]
    control = 2.0 * apex - mid
    s = np.linspace(0.0, 1.0, 12)[None, :, None]
    curves = (
        (1 - s) ** 2 * roots[:, None] + 2 * (1 - s) * s * control[:, None] + s**2 * ends[:, None]
    )
    shade = np.clip(rng.uniform(0.8, 1.2, (n, 1)) * np.asarray(config.hair_rgb), 0.0, 1.0)
    return HairStrands(curves, config.hair_strand_radius_m, shade)


def random_arm(config: ArmShapeConfig, rng: np.random.Generator) -> dict[str, float]:
    """Arm dimensions drawn from the configured adult ranges (m, rad)."""
    return {name: float(rng.uniform(*getattr(config, name))) for name in ARM_FIELDS}


ARM_FIELDS = (
    # The parametric arm's dimensions, in the order the dataset's shape parameters keep them.
    "upper_length_m",
    "shoulder_radius_m",
    "elbow_radius_m",
    "forearm_length_m",
    "wrist_radius_m",
    "elbow_flexion_rad",
)


def arm_axis_points(params: dict[str, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shoulder, elbow and wrist centres in the arm frame, m."""
    angle = params["elbow_flexion_rad"]
    shoulder = np.array([-params["upper_length_m"], 0.0, 0.0])
    wrist = params["forearm_length_m"] * np.array([np.cos(angle), np.sin(angle), 0.0])
    return shoulder, np.zeros(3), wrist


def _build_arm(config: SubjectConfig) -> Subject:
    rng = np.random.default_rng(config.seed)
    params = random_arm(config.arm, rng)
    shoulder, elbow, wrist = arm_axis_points(params)
    sdf = shapes.Union(
        [
            _segment_capsule(
                shoulder, elbow, params["shoulder_radius_m"], params["elbow_radius_m"]
            ),
            _segment_capsule(elbow, wrist, params["elbow_radius_m"], params["wrist_radius_m"]),
        ]
    )
    margin = params["shoulder_radius_m"] + config.gown_gap_m + config.gown_fold_amplitude_m
    lo = np.minimum.reduce([shoulder, elbow, wrist]) - margin
    hi = np.maximum.reduce([shoulder, elbow, wrist]) + margin
    surface = _mesh_of_sdf(sdf, lo, hi, 0.004)
    axis = np.stack([wrist, elbow, shoulder])
    return _finish_gowned(config, surface, sdf, axis, (lo, hi), params, rng)


def _build_mesh_arm(config: SubjectConfig, surface: trimesh.Trimesh) -> Subject:
    """A user's arm mesh (arm frame) under a gown."""
    axis = mesh_arm_axis(surface, config.mesh)
    sdf = shapes.MeshSdf(surface.vertices, surface.faces)
    params = {
        "forearm_length_m": float(np.linalg.norm(axis[0])),
        "upper_length_m": float(np.linalg.norm(axis[2])),
        "elbow_flexion_rad": float(np.arctan2(axis[0, 1], axis[0, 0])),
    }
    margin = config.gown_gap_m + config.gown_fold_amplitude_m
    box = (surface.bounds[0] - margin, surface.bounds[1] + margin)
    rng = np.random.default_rng(config.seed)
    return _finish_gowned(config, surface, sdf, axis, box, params, rng)


MIN_ARM_SEGMENT_M = 0.12
"""A mesh arm's upper arm and forearm are each at least this long, m."""


def mesh_arm_axis(surface: trimesh.Trimesh, name: str = "the mesh") -> np.ndarray:
    """An arm mesh's axis in the arm frame, (wrist end, elbow, shoulder end) (3, 3) m: the
    upper arm is the part within 45 degrees of -x, the forearm the rest beyond 6 cm of the
    elbow, its direction their mean direction in the x-y plane; each ends where the mesh does.

    Raises:
        InputError: the mesh has no upper arm or no forearm (each at least
            MIN_ARM_SEGMENT_M long) where the arm frame puts them.
    """
    v = np.asarray(surface.vertices, float)
    r = np.linalg.norm(v, axis=1)
    unit = v / np.maximum(r, 1e-9)[:, None]
    upper = unit[:, 0] < -np.cos(np.pi / 4)
    fore = ~upper & (r > 0.06)
    long_enough = upper.sum() >= 10 and fore.sum() >= 10
    if long_enough:
        direction = unit[fore].mean(axis=0)
        direction[2] = 0.0
        direction /= np.linalg.norm(direction)
        forearm_m, upper_m = float((v[fore] @ direction).max()), float(-v[upper, 0].min())
        long_enough = min(forearm_m, upper_m) >= MIN_ARM_SEGMENT_M
    if not long_enough:
        raise InputError(
            f"subject mesh {name} does not look like an arm in the arm frame",
            hint="under a gown a mesh must be an arm with the elbow at the origin, the "
            "shoulder along -x and the forearm in the x-y plane, in metres, the upper arm "
            f"and the forearm each at least {MIN_ARM_SEGMENT_M} m long",
        )
    return np.stack([forearm_m * direction, np.zeros(3), np.array([-upper_m, 0.0, 0.0])])


def _finish_gowned(
    config: SubjectConfig,
    surface: trimesh.Trimesh,
    sdf,
    axis_m: np.ndarray,
    box: tuple[np.ndarray, np.ndarray],
    params: dict,
    rng: np.random.Generator,
) -> Subject:
    """Subject from an arm's skin (mesh and field) and its axis (wrist, elbow, shoulder),
    under a gown (meshed within `box`, m) unless the cover is 'none'."""
    wrist, elbow = axis_m[0], axis_m[1]
    forearm_m = float(np.linalg.norm(wrist - elbow))
    along = _forearm_coordinate(surface.vertices, elbow, wrist)
    covered = along < forearm_m - config.gown_sleeve_end_m
    skin = np.broadcast_to(np.asarray(config.skin_rgb), surface.vertices.shape)
    visuals = [SceneMesh(np.asarray(surface.vertices), np.asarray(surface.faces), skin.copy())]
    layer = 0.0
    if config.resolved_cover == "gown":
        visuals.append(_gown(config, sdf, box, elbow, wrist, forearm_m, rng, axis_m[2]))
        layer = config.gown_thickness_m
    T_base_subject = config.pose.matrix()
    ground_truth = GroundTruth("arm", T_base_subject, surface, covered, params)
    return Subject(sdf, layer, visuals, T_base_subject, ground_truth, axis_m=axis_m)


def _segment_capsule(
    start: np.ndarray, end: np.ndarray, radius_start_m: float, radius_end_m: float
) -> shapes.TaperedCapsule:
    """A tapered capsule from `start` to `end` (arm frame, m)."""
    axis = end - start
    length = float(np.linalg.norm(axis))
    pose = np.eye(4)
    pose[:3, :3] = Rotation.align_vectors([axis / length], [[0.0, 0.0, 1.0]])[0].as_matrix()
    pose[:3, 3] = start
    return shapes.TaperedCapsule(
        pose=pose, radius_0_m=radius_start_m, radius_1_m=radius_end_m, length_m=length
    )


def _forearm_coordinate(points: np.ndarray, elbow: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """Distance along the forearm axis from the elbow (negative on the upper-arm side), m."""
    axis = (wrist - elbow) / np.linalg.norm(wrist - elbow)
    return (points - elbow) @ axis


def _gown(
    config: SubjectConfig,
    sdf: SdfFunction,
    box: tuple[np.ndarray, np.ndarray],
    elbow: np.ndarray,
    wrist: np.ndarray,
    forearm_m: float,
    rng: np.random.Generator,
    shoulder: np.ndarray,
) -> SceneMesh:
    """A loose gown over the arm, as a camera sees it: the arm's offset surface with smooth
    folds; the fabric spans the inside of the elbow's bend (a sheet does not follow the skin
    into a concave corner) and, with a negative `gown_sleeve_end_m`, runs on past the wrist,
    drooping, over the hand; open at its end."""
    k = rng.uniform(20.0, 60.0, (4, 3)) * rng.choice([-1, 1], (4, 3))
    phase = rng.uniform(0, 2 * np.pi, 4)
    elbow_radius = float(max(-sdf(elbow[None])[0][0], 0.01))
    wrist_radius = float(max(-sdf(wrist[None])[0][0], 0.01))
    forearm = (wrist - elbow) / forearm_m
    upper = (shoulder - elbow) / np.linalg.norm(shoulder - elbow)
    span = min(0.4 * forearm_m, 0.4 * float(np.linalg.norm(shoulder - elbow)))
    bridge = _segment_capsule(
        elbow + span * upper, elbow + span * forearm, elbow_radius, elbow_radius
    )
    covers = [bridge]
    lo, hi = box
    overhang = -config.gown_sleeve_end_m
    if overhang > 0:  # it droops beyond the wrist by half as much as it runs on
        end = wrist + overhang * forearm - 0.5 * overhang * np.array([0.0, 0.0, 1.0])
        covers.append(_segment_capsule(wrist, end, wrist_radius, 0.7 * wrist_radius))
        margin = wrist_radius + config.gown_gap_m + config.gown_fold_amplitude_m
        lo, hi = np.minimum(lo, end - margin), np.maximum(hi, end + margin)

    def offset(points: np.ndarray) -> np.ndarray:
        folds = np.sin(points @ k.T + phase).mean(axis=1)
        return config.gown_gap_m + config.gown_fold_amplitude_m * folds

    def gown_sdf(points: np.ndarray):
        distance, normal = sdf(points)
        for cover in covers:  # smooth union: the fabric eases from the arm onto the covers
            other = cover(points)[0]
            h = np.clip(0.5 + 0.5 * (other - distance) / DRAPE_BLEND_M, 0.0, 1.0)
            distance = other + (distance - other) * h - DRAPE_BLEND_M * h * (1.0 - h)
        return distance - offset(points), normal

    mesh = _mesh_of_sdf(gown_sdf, lo, hi, 0.005)
    centres = mesh.triangles_center
    keep = _forearm_coordinate(centres, elbow, wrist) < forearm_m - config.gown_sleeve_end_m
    faces = np.asarray(mesh.faces)[keep]
    colors = np.broadcast_to(np.asarray(config.gown_rgb), mesh.vertices.shape).copy()
    return SceneMesh(np.asarray(mesh.vertices), faces, colors)


DRAPE_BLEND_M = 0.02
"""How far the gown eases from the arm onto its covers (the smooth union's width), m."""


def _mesh_of_sdf(
    sdf: SdfFunction, lo: np.ndarray, hi: np.ndarray, spacing_m: float
) -> trimesh.Trimesh:
    """Closed mesh of an SDF's zero level set inside the box lo..hi (m), by marching cubes on
    a grid of `spacing_m`."""
    from skimage.measure import marching_cubes

    lo, hi = lo - 3 * spacing_m, hi + 3 * spacing_m
    axes = [np.arange(lo[i], hi[i] + spacing_m, spacing_m) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    values = sdf(grid.reshape(-1, 3))[0].reshape(grid.shape[:3])
    verts, faces, _, _ = marching_cubes(values, level=0.0, spacing=(spacing_m,) * 3)
    mesh = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    return _wound_outward(mesh)


def caught_hair_locks(
    rng: np.random.Generator, subject: SubjectConfig, moe: MoeParams
) -> HairStrands | None:
    """Locks of the subject's hair caught around both fingers once they are pushed into the
    hair (MOE frame; drape them over the deformed fingers to render)."""
    half = 0.5 * moe.finger_spacing_m
    return strands_around_fingers(
        rng,
        (-half, half),
        moe.finger.length_m,
        0.5 * moe.finger.width_m,
        subject.hair_tip_strands,
        subject.hair_tip_height_m,
        subject.hair_strand_radius_m,
        np.asarray(subject.hair_rgb),
    )
