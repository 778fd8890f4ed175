"""Simulated RealSense D405 on the wrist: colour and depth by ray casting (open3d).

The D405's colour comes from its left imager, so colour and depth share one pinhole model
(OpenCV convention: x right, y down, z forward; pixel centres at integer coordinates). Depth
noise follows stereo geometry, sigma_z = z^2 * subpixel / (fx * baseline) (about 0.1 mm at
10 cm for the D405's 18 mm baseline); depth is 0 (invalid) where nothing is hit or the hit lies
outside [min_range_m, max_range_m]. Red markers are discs of `marker_radius_m` around the
marker centres, painted on the finger surface in its rest shape, so they deform with it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from moecare_tasks.sim.settings import CameraConfig
from perception import poses
from perception.open3d_pool import o3d


@dataclass(frozen=True)
class SceneMesh:
    """A coloured triangle mesh for the renderer.

    Attributes:
        vertices_m: (N, 3) vertex positions, m (frame stated by the caller).
        faces: (M, 3) vertex indices.
        colors: (N, 3) vertex colours, RGB in [0, 1].
        rest_vertices_m: (N, 3) rest positions for painting markers, or None.
        marker_centres_rest_m: (K, 3) marker centres in the rest frame, or None; points whose
            rest position is within the camera's marker radius of one are painted red.
    """

    vertices_m: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    rest_vertices_m: np.ndarray | None = None
    marker_centres_rest_m: np.ndarray | None = None

    def transformed(self, T_a_b: np.ndarray) -> SceneMesh:
        """This mesh with vertices mapped from frame b to frame a."""
        v = poses.apply(T_a_b, self.vertices_m)
        return replace(self, vertices_m=v)


@dataclass(frozen=True)
class HairStrands:
    """Loose hair strands for the renderer: polylines drawn as thin triangular tubes.

    Attributes:
        centrelines_m: (S, P, 3) strand centrelines, m.
        radius_m: tube radius, m.
        colors: (S, 3) strand colours, RGB in [0, 1].
    """

    centrelines_m: np.ndarray
    radius_m: float
    colors: np.ndarray

    def transformed(self, T_a_b: np.ndarray) -> HairStrands:
        """These strands mapped from frame b to frame a."""
        c = poses.apply(T_a_b, self.centrelines_m)
        return replace(self, centrelines_m=c)

    def near(self, obstacle: SceneMesh) -> np.ndarray:
        """(S,) bool: the strands `draped_over(obstacle)` may move (a centreline point within
        the obstacle's box grown by two radii); the others it leaves as they are."""
        lo = obstacle.vertices_m.min(axis=0) - 2 * self.radius_m
        hi = obstacle.vertices_m.max(axis=0) + 2 * self.radius_m
        inside = np.all((self.centrelines_m >= lo) & (self.centrelines_m <= hi), axis=2)
        return inside.any(axis=1)

    def subset(self, keep: np.ndarray) -> HairStrands:
        """The strands where `keep` (S,) is True."""
        return replace(self, centrelines_m=self.centrelines_m[keep], colors=self.colors[keep])

    def draped_over(self, obstacle: SceneMesh) -> HairStrands:
        """The strands pushed out of a closed mesh (the fingers pressing into the hair): every
        centreline point inside or within a radius of it moves onto its surface, so the strands
        wrap around it (same frame as the mesh)."""
        points = self.centrelines_m.reshape(-1, 3)
        lo = obstacle.vertices_m.min(axis=0) - 2 * self.radius_m
        hi = obstacle.vertices_m.max(axis=0) + 2 * self.radius_m
        near = np.all((points >= lo) & (points <= hi), axis=1)
        if not np.any(near):
            return self
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(obstacle.vertices_m.astype(np.float32)),
            o3d.core.Tensor(obstacle.faces.astype(np.uint32)),
        )
        query = o3d.core.Tensor(points[near].astype(np.float32))
        signed = scene.compute_signed_distance(query, nthreads=1).numpy()
        closest = scene.compute_closest_points(query, nthreads=1)
        clearance = 1.5 * self.radius_m
        hit = signed < clearance
        if not np.any(hit):
            return self
        moved = points.copy()
        ids = np.flatnonzero(near)[hit]
        surface = closest["points"].numpy()[hit].astype(np.float64)
        normal = closest["primitive_normals"].numpy()[hit].astype(np.float64)
        moved[ids] = surface + clearance * normal
        return replace(self, centrelines_m=moved.reshape(self.centrelines_m.shape))

    def mesh(self) -> SceneMesh:
        """Triangular tubes along the centrelines."""
        S, P, _ = self.centrelines_m.shape
        curves = self.centrelines_m
        tangent = np.gradient(curves, axis=1)
        tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True) + 1e-12
        ref = np.where(np.abs(tangent[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        u = np.cross(tangent, ref)
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        w = np.cross(tangent, u)
        angles = 2 * np.pi * np.arange(3) / 3
        ring = (
            np.cos(angles)[None, None, :, None] * u[:, :, None]
            + np.sin(angles)[None, None, :, None] * w[:, :, None]
        )
        vertices = (curves[:, :, None, :] + self.radius_m * ring).reshape(-1, 3)
        a = (np.arange(P - 1)[:, None] * 3 + np.arange(3)[None, :]).ravel()
        b = (np.arange(P - 1)[:, None] * 3 + (np.arange(3)[None, :] + 1) % 3).ravel()
        one = np.concatenate([np.stack([a, b, a + 3], 1), np.stack([b, b + 3, a + 3], 1)])
        faces = (one[None] + (np.arange(S) * P * 3)[:, None, None]).reshape(-1, 3)
        colors = np.repeat(self.colors, P * 3, axis=0)
        return SceneMesh(vertices, faces, colors)


LOCK_STRANDS = 5


def strands_around_fingers(
    rng: np.random.Generator,
    finger_x_m: tuple[float, ...],
    tip_z_m: float,
    finger_radius_m: float,
    max_per_finger: int,
    max_height_m: float,
    radius_m: float,
    rgb: np.ndarray,
) -> HairStrands | None:
    """Locks of hair caught around fingers pushed into hair (MOE frame, m): each lock is
    `LOCK_STRANDS` strands 1 mm apart that cross the camera-facing (-y) side of a finger at a
    random height up to `max_height_m` above the tip and run down into the hair on both sides.
    Drape them over the deformed fingers to render.
    """
    curves = []
    for x in finger_x_m:
        for _ in range(int(rng.integers(0, max_per_finger + 1))):
            z_lock = tip_z_m - rng.uniform(0.002, max_height_m)
            start, end = rng.uniform(-3.5, -2.4), rng.uniform(-0.7, 0.35)
            for k in range(LOCK_STRANDS):
                theta = np.linspace(start, end, 8) + rng.normal(0.0, 0.05)
                r = 0.8 * finger_radius_m
                arc = np.stack([x + r * np.cos(theta), r * np.sin(theta)], axis=1)
                out_a = arc[0] + 0.01 * np.array([np.cos(theta[0]), np.sin(theta[0])])
                out_b = arc[-1] + 0.01 * np.array([np.cos(theta[-1]), np.sin(theta[-1])])
                xy = np.vstack([out_a, arc, out_b])
                z = z_lock - 0.001 * k
                zs = np.concatenate([[tip_z_m + 0.003], np.full(8, z), [tip_z_m + 0.003]])
                curves.append(np.column_stack([xy, zs]))
    if not curves:
        return None
    colors = np.broadcast_to(np.asarray(rgb, float), (len(curves), 3)).copy()
    return HairStrands(np.asarray(curves), radius_m, colors)


FINGER_RGB = np.array([0.90, 0.88, 0.82])
BACKGROUND_RGB = np.array([0.30, 0.30, 0.33])


def finger_mesh(
    surface_m: np.ndarray,
    faces: np.ndarray,
    rest_surface_m: np.ndarray,
    marker_rest_m: np.ndarray,
) -> SceneMesh:
    """The MOE fingers for the renderer: silicone-coloured, red marker discs painted around
    the marker centres of the rest shape (all in the MOE frame, m)."""
    colors = np.broadcast_to(FINGER_RGB, surface_m.shape)
    return SceneMesh(surface_m, faces, colors, rest_surface_m, marker_rest_m)


def project(K: np.ndarray, points_cam_m: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) (u right, v down) of camera-frame points (N, 3)."""
    uvw = points_cam_m @ K.T
    return uvw[:, :2] / uvw[:, 2:3]


def depth_noise_std_m(config: CameraConfig, depth_m: np.ndarray) -> np.ndarray:
    """Stereo depth noise standard deviation at depth `depth_m`, m."""
    return depth_m**2 * config.subpixel_rms_px / (config.fx_px * config.baseline_m)


@functools.lru_cache(maxsize=8)
def _pixel_rays(config: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ray directions in the camera frame with z = 1 (HxWx3), and their unit
    versions, float32."""
    j, i = np.meshgrid(
        np.arange(config.width_px, dtype=np.float32), np.arange(config.height_px, dtype=np.float32)
    )
    dirs = np.stack(
        [(j - config.cx_px) / config.fx_px, (i - config.cy_px) / config.fy_px, np.ones_like(i)],
        axis=-1,
    ).astype(np.float32)
    unit = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    dirs.flags.writeable = unit.flags.writeable = False
    return dirs, unit


_WORLD_RAYS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
"""Pixel rays turned into the world frame per (camera, rotation): the wrist holds its
orientation while it moves along a press, so the rays change only by their origin."""


def _world_rays(config: CameraConfig, R_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel ray directions in the world frame (HxWx3, float32): with camera z = 1 (the
    hit parameter is the depth) and unit length (for shading)."""
    R = np.asarray(R_world_cam, dtype=np.float32)
    key = (config, R.tobytes())
    cached = _WORLD_RAYS.get(key)
    if cached is None:
        dirs_cam, unit_cam = _pixel_rays(config)
        dirs, unit = dirs_cam @ R.T, unit_cam @ R.T
        dirs.flags.writeable = unit.flags.writeable = False
        if len(_WORLD_RAYS) >= 4:  # a few MB each at 848x480
            _WORLD_RAYS.clear()
        cached = _WORLD_RAYS[key] = (dirs, unit)
    return cached


_MARKER_FACES: dict[tuple, tuple] = {}
"""Marked faces per (rest vertices, faces, marker centres, radius): the rest shape of a marked
mesh is the same in every frame. Keyed by the arrays' ids, which the entry keeps alive."""


def _marker_faces(
    mesh: SceneMesh, radius_m: float, face_sizes: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Over all the scene's faces (mesh k's at `face_sizes[k]` on), at rest: whether a marker
    disc may reach the face (bool), the marker nearest the face (int), and whether more than
    one may reach it (bool)."""
    arrays = (mesh.rest_vertices_m, mesh.faces, mesh.marker_centres_rest_m)
    key = (*map(id, arrays), radius_m)
    cached = _MARKER_FACES.get(key)
    if cached is None or any(a is not b for a, b in zip(cached[0], arrays, strict=True)):
        rest = mesh.rest_vertices_m[mesh.faces]  # (F, 3 corners, 3)
        centre = rest.mean(axis=1)
        reach = radius_m + np.linalg.norm(rest - centre[:, None], axis=2).max(axis=1)
        d2 = ((centre[:, None, :] - mesh.marker_centres_rest_m[None]) ** 2).sum(-1)
        # A slack on the second test: a face left out of it is one no other disc can reach.
        within = (d2 < ((reach + MARKER_SLACK_M) ** 2)[:, None]).sum(axis=1)
        if len(_MARKER_FACES) >= 8:
            _MARKER_FACES.clear()
        faces = (d2.min(axis=1) < reach**2, d2.argmin(axis=1), within > 1)
        cached = _MARKER_FACES[key] = (arrays, faces)
    out = (
        np.zeros(face_sizes[-1], bool),
        np.zeros(face_sizes[-1], int),
        np.zeros(face_sizes[-1], bool),
    )
    for whole, part in zip(out, cached[1], strict=True):
        whole[face_sizes[k] : face_sizes[k + 1]] = part
    return out


MARKER_SLACK_M = 1e-6
"""Faces this much beyond a second marker's reach still test that marker's disc, m."""


class StaticScene:
    """Meshes that stay put from frame to frame (the subject, the table), with their
    ray-casting scene and face colours built once, and the layer of the last camera pose
    (cast and shaded; the wrist camera often holds still between frames). Markers are
    painted on moving meshes only.

    Args:
        meshes: the static part of the scene (one frame for all of them).
    """

    def __init__(self, meshes: list[SceneMesh]) -> None:
        if any(m.marker_centres_rest_m is not None for m in meshes):
            raise ValueError("static meshes carry no markers: give marked meshes per frame")
        sizes = np.cumsum([0] + [len(m.vertices_m) for m in meshes])
        vertices = np.concatenate([m.vertices_m for m in meshes]).astype(np.float32)
        faces = np.concatenate([m.faces + sizes[k] for k, m in enumerate(meshes)])
        colors = np.concatenate([m.colors for m in meshes]).astype(np.float32)
        self.face_rgb = colors[faces].mean(axis=1)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(vertices), o3d.core.Tensor(faces.astype(np.uint32))
        )
        self._layer_key: tuple | None = None
        self._layer: tuple[np.ndarray, np.ndarray] | None = None

    def layer(
        self,
        config: CameraConfig,
        T_world_cam: np.ndarray,
        sharp: tuple[int, int, int, int] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Depth (HxW, float32, m; inf: no hit) and noiseless colour (HxWx3 float32, 0..255)
        of the static scene seen from `T_world_cam`; the last pose's is kept. Exact inside
        `sharp` (v0, v1, u0, u1; None: the whole image); outside it cast on every
        `config.coarse_step_px`-th pixel of every such row, each cast filling its block."""
        H, W, step = config.height_px, config.width_px, config.coarse_step_px
        if sharp is None or step == 1:
            sharp = (0, H, 0, W)
        key = (config, np.asarray(T_world_cam, float).tobytes(), sharp)
        if self._layer is None or key != self._layer_key:
            v0, v1, u0, u1 = sharp
            if sharp == (0, H, 0, W):
                depth, color = self._cast_shaded(config, T_world_cam, np.s_[:, :])
            else:
                rows = np.minimum(np.arange(0, H, step) + step // 2, H - 1)
                cols = np.minimum(np.arange(0, W, step) + step // 2, W - 1)
                coarse = self._cast_shaded(config, T_world_cam, np.ix_(rows, cols))
                depth, color = (
                    np.repeat(np.repeat(a, step, axis=0), step, axis=1)[:H, :W].copy()
                    for a in coarse
                )
                if v1 > v0 and u1 > u0:
                    box = np.s_[v0:v1, u0:u1]
                    depth[box], color[box] = self._cast_shaded(config, T_world_cam, box)
            depth.flags.writeable = color.flags.writeable = False
            self._layer_key, self._layer = key, (depth, color)
        return self._layer

    def _cast_shaded(
        self, config: CameraConfig, T_world_cam: np.ndarray, pixels: tuple
    ) -> tuple[np.ndarray, np.ndarray]:
        """Depth and colour (as `layer`) of the pixels that `pixels` indexes in an HxW image
        (a box of slices or an `np.ix_` grid); each pixel's values are those of the whole
        image's cast."""
        hit = _cast(self.scene, _rays(config, T_world_cam, pixels))
        depth = hit["t_hit"]
        valid = np.isfinite(depth)
        # Shaded everywhere (cheaper than gathering the hits), the misses then cleared.
        rgb = self.face_rgb[np.where(valid, hit["primitive_ids"], 0)]
        unit = _world_rays(config, T_world_cam[:3, :3])[1][pixels]
        shaded = _shade(config, hit["primitive_normals"], unit, rgb)
        background = (BACKGROUND_RGB * 255.0).astype(np.float32)
        return depth, np.where(valid[..., None], shaded, background)


def _rays(config: CameraConfig, T_world_cam: np.ndarray, pixels: tuple) -> np.ndarray:
    """(h, w, 6) rays (origin, direction with z = 1 in the camera, so the hit parameter is the
    depth) of the pixels that `pixels` indexes in an HxW image (slices or an `np.ix_` grid)."""
    dirs = _world_rays(config, T_world_cam[:3, :3])[0][pixels]
    rays = np.empty((*dirs.shape[:2], 6), dtype=np.float32)
    rays[..., :3] = T_world_cam[:3, 3]
    rays[..., 3:] = dirs
    return rays


def _cast(scene, rays: np.ndarray) -> dict[str, np.ndarray]:
    """Ray-cast (..., 6) rays; t_hit (inf: no hit), primitive ids, uvs and normals."""
    hit = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))
    keys = ("t_hit", "primitive_ids", "primitive_uvs", "primitive_normals")
    return {k: hit[k].numpy() for k in keys}


def _shade(
    config: CameraConfig, normals: np.ndarray, unit: np.ndarray, rgb: np.ndarray
) -> np.ndarray:
    """Two-sided Lambert shading with the light at the camera: colours (..., 3) in 0..255 of
    surfaces with normals `normals` (..., 3) and colours `rgb` (..., 3) seen along unit rays
    `unit` (..., 3), both in the world frame. Elementwise, so each pixel gets the same value
    whichever pixels it is shaded with."""
    dot = normals[..., 0] * unit[..., 0] + normals[..., 1] * unit[..., 1]
    cos = np.abs(dot + normals[..., 2] * unit[..., 2])[..., None]
    return rgb * (config.ambient + (1.0 - config.ambient) * cos) * (config.light_gain * 255.0)


def _sharp_box(
    config: CameraConfig, T_world_cam: np.ndarray, points_m: np.ndarray
) -> tuple[int, int, int, int]:
    """Rows and columns (v0, v1, u0, u1) holding every point within `config.sharp_margin_m`
    of these points (world frame; empty for none, the whole image when one is that near the
    camera plane). Bounded as `perception.keypoints.marker_regions` bounds its rectangles."""
    H, W, margin = config.height_px, config.width_px, config.sharp_margin_m
    x, y, z = poses.apply(poses.invert(T_world_cam), np.reshape(points_m, (-1, 3))).T
    if len(z) == 0:
        return 0, 0, 0, 0
    if z.min() <= margin + 1e-6:
        return 0, H, 0, W
    # Within `margin` of a point at depth z, X/Z stays within margin (1 + |x/z|) / (z - margin)
    # of x/z (the same for y).
    reach = margin / (z - margin)
    u, v = config.fx_px * x / z + config.cx_px, config.fy_px * y / z + config.cy_px
    du, dv = config.fx_px * reach * (1 + np.abs(x / z)), config.fy_px * reach * (1 + np.abs(y / z))
    v0, v1 = np.clip([np.floor((v - dv).min()) - 1, np.ceil((v + dv).max()) + 2], 0, H)
    u0, u1 = np.clip([np.floor((u - du).min()) - 1, np.ceil((u + du).max()) + 2], 0, W)
    return int(v0), int(v1), int(u0), int(u1)


def _image_box(config: CameraConfig, T_world_cam: np.ndarray, vertices_m: np.ndarray):
    """Rows and columns (v0, v1, u0, u1) that the meshes with these vertices can cover in the
    image (the whole image when a vertex lies at or behind the camera plane)."""
    H, W = config.height_px, config.width_px
    cam = poses.apply(poses.invert(T_world_cam), vertices_m)
    if len(cam) == 0 or cam[:, 2].min() <= 1e-6:
        return 0, H, 0, W
    u = config.fx_px * cam[:, 0] / cam[:, 2] + config.cx_px
    v = config.fy_px * cam[:, 1] / cam[:, 2] + config.cy_px
    v0, v1 = int(np.clip(np.floor(v.min()) - 1, 0, H)), int(np.clip(np.ceil(v.max()) + 2, 0, H))
    u0, u1 = int(np.clip(np.floor(u.min()) - 1, 0, W)), int(np.clip(np.ceil(u.max()) + 2, 0, W))
    return v0, v1, u0, u1


def render(
    config: CameraConfig,
    T_world_cam: np.ndarray,
    meshes: list[SceneMesh],
    rng: np.random.Generator | None = None,
    static: StaticScene | None = None,
    sharp_points_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Render colour (HxWx3 uint8) and depth (HxW float32, m, 0 = invalid).

    Args:
        config: camera model.
        T_world_cam: camera pose in the frame the meshes are given in.
        meshes: the scene (with `static`, its moving part); nearest hit wins (occlusion).
        rng: noise source; None renders without noise.
        static: the scene's static part, built once; `meshes` are then cast and shaded only
            on the pixels they can cover and laid over its layer where nearer. The frame is
            the one the whole scene would give.
        sharp_points_m: with `static`, the points (the markers, world frame) around which the
            frame must be exact: the static layer is then exact only within
            `config.sharp_margin_m` of them, and cast on a `config.coarse_step_px` grid
            elsewhere (None: exact everywhere).
    """
    H, W = config.height_px, config.width_px
    sizes = np.cumsum([0] + [len(m.vertices_m) for m in meshes])
    face_sizes = np.cumsum([0] + [len(m.faces) for m in meshes])
    vertices = np.concatenate([m.vertices_m for m in meshes]).astype(np.float32)
    faces = np.concatenate([m.faces + sizes[k] for k, m in enumerate(meshes)])
    colors = np.concatenate([m.colors for m in meshes]).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(faces.astype(np.uint32)))
    if static is None:
        box = (0, H, 0, W)
        depth = np.full((H, W), np.inf, dtype=np.float32)
        color = np.empty((H, W, 3), dtype=np.float32)
        color[:] = BACKGROUND_RGB * 255.0
    else:
        box = _image_box(config, T_world_cam, vertices)
        sharp = None if sharp_points_m is None else _sharp_box(config, T_world_cam, sharp_points_m)
        static_depth, static_color = static.layer(config, T_world_cam, sharp)
        depth, color = static_depth.copy(), static_color.copy()
    v0, v1, u0, u1 = box
    near = _cast(scene, _rays(config, T_world_cam, np.s_[v0:v1, u0:u1]))
    mine = near["t_hit"] < depth[v0:v1, u0:u1]  # pixels where `meshes` are nearest

    prim = near["primitive_ids"][mine].astype(np.int64)
    # Flat colour per face (the meshes are fine; marker discs are painted per pixel below).
    rgb = colors[faces].mean(axis=1)[prim]
    hit_pixels = np.flatnonzero(mine)
    for k, mesh in enumerate(meshes):
        if mesh.marker_centres_rest_m is None or mesh.rest_vertices_m is None:
            continue
        near_marker, nearest, several = _marker_faces(mesh, config.marker_radius_m, face_sizes, k)
        on = np.flatnonzero(near_marker[prim])
        uv = near["primitive_uvs"].reshape(-1, 2)[hit_pixels[on]]
        u, v = uv[:, 0:1], uv[:, 1:2]
        local = faces[prim[on]] - sizes[k]
        rest_v = mesh.rest_vertices_m
        rest = (
            (1.0 - u - v) * rest_v[local[:, 0]] + u * rest_v[local[:, 1]] + v * rest_v[local[:, 2]]
        )
        # Each pixel against the one disc that can reach its face, all of them where several can.
        centres = mesh.marker_centres_rest_m
        d2 = ((rest - centres[nearest[prim[on]]]) ** 2).sum(-1)
        many = np.flatnonzero(several[prim[on]])
        d2[many] = ((rest[many][:, None, :] - centres[None]) ** 2).sum(-1).min(axis=1)
        rgb[on[d2 < config.marker_radius_m**2]] = config.marker_rgb
    depth[v0:v1, u0:u1][mine] = near["t_hit"][mine]
    unit = _world_rays(config, T_world_cam[:3, :3])[1][v0:v1, u0:u1][mine]
    normals = near["primitive_normals"][mine]
    color[v0:v1, u0:u1][mine] = _shade(config, normals, unit, rgb)
    valid = np.isfinite(depth)

    in_range = valid & (depth >= config.min_range_m) & (depth <= config.max_range_m)
    if rng is not None:
        noise = rng.standard_normal(depth.shape, dtype=np.float32)
        depth = depth + noise * depth_noise_std_m(config, np.where(valid, depth, 0.0))
        noise = rng.standard_normal(color.shape, dtype=np.float32)
        noise *= config.color_noise_std
        color += noise
        if config.depth_holes_per_m2 > 0:
            hole = rng.random(depth.shape, dtype=np.float32) < config.depth_holes_per_m2 * depth**2
            in_range &= ~hole
    depth_out = np.where(in_range, depth, 0.0).astype(np.float32)
    np.rint(color, out=color)
    return np.clip(color, 0, 255, out=color).astype(np.uint8), depth_out
