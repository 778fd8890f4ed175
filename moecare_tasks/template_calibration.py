"""`moecare calibrate template`: fit the finger template to what the wrist camera sees of the
free fingers, so that perception fits the MOE that was moulded, not the one that was drawn.

The rig holds the fingers free of any contact at several tendon postures and wrist tilts (so
gravity sags them differently); each view is the servos' tendon state, gravity in the MOE
frame (from the arm's pose) and the red markers the camera found (camera frame). The model of
a view is the finger model's free shape for that tendon state and gravity, with each marker at
a point of the finger surface offset from its template vertex (a triangle and barycentric
weights, so it follows the skin as the finger bends and stretches), seen through the
camera-to-MOE transform; the depth points of the fingers' skin lie on the model's surface. The
fit finds

- each marker's offset (two directions on the surface per marker),
- the camera-to-MOE transform (T_moe_cam),
- a finger length scale and a stiffness (Young's modulus) scale,
- each servo's tendon zero (what the tendons really are when the servos read zero; the
  hand-set zero of bring-up is off by some tenths of a millimetre, which bends the fingers
  otherwise than the model and would pull the other parameters),

that bring the model's markers onto the seen ones and its surface onto the seen skin: offsets
and transform by Gauss-Newton on the markers and the skin for given free shapes; length,
stiffness and tendon zeros by Gauss-Newton on that fit's residual (finite differences, each a
set of free solves warm-started from the last). The result is a
JSON file (`TEMPLATE_FORMAT`) that `perception.template: FILE` loads; it records the nominal
template it was made for, and a file made for another template is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from moecare_tasks.errors import InputError
from moecare_tasks.moe.markers import MarkerPoints
from moecare_tasks.moe.moe_model import MoeModel, SolveState
from moecare_tasks.moe.params import MoeParams
from moecare_tasks.run_folder import write_atomic
from perception import poses

TEMPLATE_FORMAT = "moecare-template-calibration/1"
NOISE_M = 1e-4
"""Noise of a seen marker centre (depth noise, disc fitting), m."""
OFFSET_PRIOR_M = 7e-4
"""Spread of a marker's placement by hand about its template vertex, m (the prior)."""
SKIN_NOISE_M = 3e-4
"""Misfit of a finger depth point to the model's surface: the depth noise at the fingers and
the surface's facets between vertices, m."""
ROBUST_M = 1.5e-3
"""A depth point's misfit saturates about here (a pixel of something else), m."""
GRAVITY_BASE_M_S2 = np.array([0.0, 0.0, -9.81])


@dataclass(frozen=True)
class TemplateView:
    """One view of the free fingers.

    Attributes:
        tendon_m: (4,) tendon displacements the servos read, m.
        gravity_moe_m_s2: (3,) gravity in the MOE frame, m/s^2.
        markers_cam_m: (M, 3) each template marker's seen centre, camera frame, m (NaN: unseen).
        surface_cam_m: (N, 3) depth points of the fingers' skin, camera frame, m (may be empty).
    """

    tendon_m: np.ndarray
    gravity_moe_m_s2: np.ndarray
    markers_cam_m: np.ndarray
    surface_cam_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))


def template_fingerprint(params: MoeParams) -> dict:
    """What a calibration was made for: the nominal finger template's defining numbers and a
    digest of them."""
    f = params.finger
    values = {
        "length_m": f.length_m,
        "width_m": f.width_m,
        "roundness": f.roundness,
        "n_markers": f.n_markers,
        "marker_span": list(f.marker_span),
        "fine_cells": [f.fine_cells_across, f.fine_cells_along],
        "youngs_modulus_pa": f.youngs_modulus_pa,
        "finger_spacing_m": params.finger_spacing_m,
    }
    digest = hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()[:16]
    return {**values, "digest": digest}


@dataclass(frozen=True)
class TemplateCalibration:
    """A calibrated finger template.

    Attributes:
        length_scale, youngs_scale: the fingers' length and Young's modulus over the nominal.
        marker_offsets_m: (M, 3) each marker's offset from its template vertex on the rest
            surface (MOE frame), m.
        T_moe_cam: the camera's pose on the MOE.
        made_for: `template_fingerprint` of the nominal template.
        residual_mm: RMS distance of the seen markers from the calibrated model's, mm.
        n_views: views fitted.
        tendon_zero_m: (4,) the tendons' true displacement when the servos read zero, m (the
            free shapes are the model's at the read displacement plus this).
    """

    length_scale: float
    youngs_scale: float
    marker_offsets_m: np.ndarray
    T_moe_cam: np.ndarray
    made_for: dict
    residual_mm: float = float("nan")
    n_views: int = 0
    tendon_zero_m: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(4))

    def moe_params(self, nominal: MoeParams) -> MoeParams:
        """The finger model with the calibrated length and stiffness."""
        f = nominal.finger
        finger = dataclasses.replace(
            f,
            length_m=f.length_m * self.length_scale,
            tendon_anchor_m=f.tendon_anchor_m * self.length_scale,
            youngs_modulus_pa=f.youngs_modulus_pa * self.youngs_scale,
        )
        return dataclasses.replace(nominal, finger=finger)

    def as_dict(self) -> dict:
        return {
            "format": TEMPLATE_FORMAT,
            "made_for": self.made_for,
            "length_scale": self.length_scale,
            "youngs_scale": self.youngs_scale,
            "marker_offsets_m": np.round(self.marker_offsets_m, 7).tolist(),
            "T_moe_cam": np.round(self.T_moe_cam, 9).tolist(),
            "tendon_zero_m": np.round(self.tendon_zero_m, 7).tolist(),
            "residual_mm": self.residual_mm,
            "n_views": self.n_views,
        }

    def save(self, path: str | Path) -> None:
        write_atomic(Path(path), json.dumps(self.as_dict(), indent=2) + "\n")


def load_template_calibration(path: str | Path, nominal: MoeParams) -> TemplateCalibration:
    """A calibration file for the nominal template `nominal`.

    Raises:
        InputError: the file is missing, not a template calibration, malformed, or made for
            another template (its markers, size or mesh differ).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"perception.template: no calibration file {path}",
            hint="make one with `moecare calibrate template --out FILE`",
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a JSON template calibration ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != TEMPLATE_FORMAT:
        found = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise InputError(
            f"{path}: not a template calibration (format {found!r}, expected {TEMPLATE_FORMAT!r})"
        )
    expected = template_fingerprint(nominal)
    made_for = data.get("made_for", {})
    if not isinstance(made_for, dict) or made_for.get("digest") != expected["digest"]:
        differ = [
            f"{k} {made_for.get(k)!r} (this template: {v!r})"
            for k, v in expected.items()
            if k != "digest" and (not isinstance(made_for, dict) or made_for.get(k) != v)
        ]
        raise InputError(
            f"{path}: made for another finger template: {'; '.join(differ) or 'digest differs'}",
            hint="calibrate this MOE again with `moecare calibrate template`",
        )
    n_markers = 2 * nominal.finger.n_markers
    try:
        offsets = np.asarray(data["marker_offsets_m"], dtype=float)
        T = np.asarray(data["T_moe_cam"], dtype=float)
        length, youngs = float(data["length_scale"]), float(data["youngs_scale"])
        zero = np.asarray(data.get("tendon_zero_m", [0.0] * 4), dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: malformed template calibration ({exc!r})") from None
    if offsets.shape != (n_markers, 3) or not np.all(np.isfinite(offsets)):
        raise InputError(f"{path}: marker_offsets_m must be {n_markers} finite [x, y, z] rows")
    if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
        raise InputError(f"{path}: T_moe_cam must be a 4x4 rigid transform")
    if zero.shape != (4,) or not np.all(np.abs(zero) < 0.005):
        raise InputError(f"{path}: tendon_zero_m must be 4 displacements under 5 mm")
    if not (0.5 < length < 1.5 and 0.2 < youngs < 5.0):
        raise InputError(f"{path}: length_scale {length} or youngs_scale {youngs} out of range")
    return TemplateCalibration(
        length, youngs, offsets, T, made_for, float(data.get("residual_mm", "nan")),
        int(data.get("n_views", 0)), zero,
    )  # fmt: skip


class MarkerFrames:
    """Where markers sit on the template: each an offset from its marker vertex across and
    along the finger face, as a point on the surface (a triangle and barycentric weights), so
    it follows the skin as the finger bends and stretches."""

    def __init__(self, rest_m: np.ndarray, faces: np.ndarray, vertex_ids: np.ndarray):
        self.ids = np.asarray(vertex_ids, dtype=np.int64)
        self.rest = np.asarray(rest_m, float)
        self.faces = np.asarray(faces, dtype=np.int64)
        normals = []
        for v in self.ids:
            ring = np.unique(self.faces[np.any(self.faces == v, axis=1)])
            spread = self.rest[ring] - self.rest[ring].mean(axis=0)
            normal = np.linalg.svd(spread)[2][-1]
            normals.append(normal if normal[1] <= 0 else -normal)  # markers face -y
        self.normals = np.array(normals)
        # Two tangent directions per marker: across (nearest MOE x) and along (nearest MOE z).
        along = np.array([0.0, 0.0, 1.0]) - self.normals[:, 2:3] * self.normals
        along /= np.linalg.norm(along, axis=1, keepdims=True)
        across = np.cross(along, self.normals)
        self.tangents = np.stack([across, along], axis=2)  # (M, 3, 2)

    def offsets(self, coefficients: np.ndarray) -> np.ndarray:
        """(M, 3) rest-frame offsets of (M, 2) coefficients across and along the face, m."""
        return np.einsum("mik,mk->mi", self.tangents, coefficients)

    def points(self, offsets_m: np.ndarray) -> MarkerPoints:
        """The markers at `offsets_m` (M, 3) from their vertices, on the rest surface."""
        return MarkerPoints.nearest(self.rest, self.faces, self.rest[self.ids] + offsets_m)

    def triangle_maps(self, points: MarkerPoints, surface_m: np.ndarray) -> np.ndarray:
        """(M, 3, 3) each marker triangle's map of rest in-plane vectors to `surface_m`."""
        rest = self.rest[points.faces]
        now = np.asarray(surface_m)[points.faces]
        E_rest = np.stack([rest[:, 1] - rest[:, 0], rest[:, 2] - rest[:, 0]], axis=2)
        E_now = np.stack([now[:, 1] - now[:, 0], now[:, 2] - now[:, 0]], axis=2)
        return E_now @ np.linalg.pinv(E_rest)


def calibrated_surface(
    frames: MarkerFrames, surface_m: np.ndarray, offsets_m: np.ndarray
) -> np.ndarray:
    """The surface with each marker vertex moved onto its calibrated marker, so that the
    template's handle vertices are where the markers are."""
    out = np.array(surface_m, dtype=float)
    out[frames.ids] = frames.points(offsets_m).at(surface_m)
    return out


@dataclass
class _Fit:
    T_moe_cam: np.ndarray
    coefficients: np.ndarray  # (M, 2) tangent offsets
    residual: np.ndarray  # stacked residuals in units of the markers' noise, m
    marker_residual: np.ndarray  # the seen markers' model misfits, m


class _SkinPlanes:
    """Point-to-plane distances of the views' finger depth points to the model's free
    surfaces (each point against the plane of the facet whose centre is nearest), robust: a
    misfit far beyond the depth noise (a pixel of something else) saturates near `ROBUST_M`."""

    def __init__(self, views: Sequence[TemplateView], surfaces: Sequence[np.ndarray], faces):
        self.clouds = [np.asarray(v.surface_cam_m, float).reshape(-1, 3) for v in views]
        self.planes = []
        for surface in surfaces:
            corners = np.asarray(surface, float)[faces]  # (F, 3, 3)
            normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            centres = corners.mean(axis=1)
            self.planes.append((cKDTree(centres), centres, normals))

    def rows(self, T_moe_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Residuals (N,) and their Jacobian (N, 6) in the turn and shift of T_moe_cam, m."""
        residuals, jacobians = [], []
        for cloud, (tree, centres, normals) in zip(self.clouds, self.planes, strict=True):
            if len(cloud) == 0:
                continue
            y = poses.apply(T_moe_cam, cloud)
            nearest = tree.query(y)[1]
            n = normals[nearest]
            d = np.einsum("ij,ij->i", n, y - centres[nearest])
            gain = 1.0 / np.cosh(d / ROBUST_M) ** 2
            residuals.append(ROBUST_M * np.tanh(d / ROBUST_M))
            jacobians.append(gain[:, None] * np.hstack([np.cross(y, n), n]))
        if not residuals:
            return np.zeros(0), np.zeros((0, 6))
        return np.concatenate(residuals), np.vstack(jacobians)


def fit_markers_and_mount(
    frames: MarkerFrames,
    free_surfaces: Sequence[np.ndarray],
    views: Sequence[TemplateView],
    T_moe_cam0: np.ndarray,
    iterations: int = 8,
    noise_m: float = NOISE_M,
    offset_prior_m: float = OFFSET_PRIOR_M,
    skin_noise_m: float = SKIN_NOISE_M,
) -> _Fit:
    """Marker offsets (on the surface) and T_moe_cam for given free shapes, by Gauss-Newton:
    seen marker (camera) mapped to the MOE frame = marker vertex + turned offset, and each
    view's finger depth points on the free surface. The offsets have a zero-mean prior of
    `offset_prior_m` against seen markers' `noise_m` (a shift of all markers together is
    otherwise told from a shift of the camera only by how the markers turn as the fingers
    bend); the skin's depth points (noise `skin_noise_m`) place the camera on the fingers by
    their shape, apart from the markers. A marker never seen keeps its template place."""
    M = len(frames.ids)
    surfaces = [np.asarray(x, float) for x in free_surfaces]
    Y = np.array([view.markers_cam_m for view in views])
    seen = ~np.isnan(Y).any(axis=2)
    if seen.sum() < 6:
        raise ValueError("too few markers seen to calibrate (need 6 sightings at least)")
    skin = _SkinPlanes(views, surfaces, frames.faces)
    T = np.array(T_moe_cam0, dtype=float)
    c = np.zeros((M, 2))
    view_ids, marker_ids = np.nonzero(seen)
    n = len(view_ids)
    prior = noise_m / offset_prior_m
    skin_weight = noise_m / skin_noise_m

    def model_of(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = frames.points(frames.offsets(c))
        at = np.array([points.at(x) for x in surfaces])  # (V, M, 3)
        F = np.array([frames.triangle_maps(points, x) for x in surfaces])  # (V, M, 3, 3)
        B = np.einsum("vmij,mjk->vmik", F, frames.tangents)  # (V, M, 3, 2)
        return at[view_ids, marker_ids], B[view_ids, marker_ids]

    for _ in range(iterations):
        y = poses.apply(T, Y[view_ids, marker_ids])
        model, B = model_of(c)
        skin_r, skin_J = skin.rows(T)
        r = np.concatenate([(y - model).ravel(), prior * c.ravel(), skin_weight * skin_r])
        J = np.zeros((3 * n + 2 * M + len(skin_r), 6 + 2 * M))
        J[3 * n : 3 * n + 2 * M, 6:] = prior * np.eye(2 * M)
        J[3 * n + 2 * M :, :6] = skin_weight * skin_J
        for k in range(n):
            rows = slice(3 * k, 3 * k + 3)
            J[rows, 0:3] = -_skew(y[k])
            J[rows, 3:6] = np.eye(3)
            m = marker_ids[k]
            J[rows, 6 + 2 * m : 8 + 2 * m] = -B[k]
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        dT = np.eye(4)
        dT[:3, :3] = Rotation.from_rotvec(step[0:3]).as_matrix()
        dT[:3, 3] = step[3:6]
        T = dT @ T
        c = c + step[6:].reshape(M, 2)
        if np.abs(step).max() < 1e-9:
            break
    model, _ = model_of(c)
    markers = (poses.apply(T, Y[view_ids, marker_ids]) - model).ravel()
    return _Fit(T, c, np.concatenate([markers, skin_weight * skin.rows(T)[0]]), markers)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class _FreeSurfaces:
    """Free shapes of the views for calibration parameters [length scale, stiffness scale,
    4 tendon zeros (m)], each solve warm-started from the last parameters'."""

    def __init__(self, nominal: MoeParams, views: Sequence[TemplateView]):
        self.nominal, self.views = nominal, views
        self._warm: list[SolveState | None] = [None] * len(views)
        self._models: dict[tuple[float, float], MoeModel] = {}

    def __call__(self, p: np.ndarray) -> tuple[MoeModel, list]:
        key = (float(p[0]), float(p[1]))
        if key not in self._models:
            params = TemplateCalibration(key[0], key[1], np.zeros((0, 3)), np.eye(4), {})
            self._models = {key: MoeModel(params.moe_params(self.nominal)), **self._models}
            while len(self._models) > 3:
                self._models.pop(next(reversed(self._models)))
        model = self._models[key]
        surfaces = []
        for k, view in enumerate(self.views):
            u = view.tendon_m + p[2:6]
            g = view.gravity_moe_m_s2
            result = model.solve(u, warm=self._warm[k], gravity_m_s2=g)
            if not result.converged:
                result = model.solve(u, gravity_m_s2=g)
            self._warm[k] = result.state
            surfaces.append(result.surface_m)
        return model, surfaces


PARAMETER_STEPS = np.array([0.01, 0.05, 1e-4, 1e-4, 1e-4, 1e-4])
"""Finite-difference steps of [length scale, stiffness scale, tendon zeros (m)]."""
PARAMETER_MOVES = np.array([0.06, 0.4, 1e-3, 1e-3, 1e-3, 1e-3])
"""The largest change of each parameter in one Gauss-Newton step."""
PARAMETER_BOUNDS = (
    np.array([0.8, 0.3, -2e-3, -2e-3, -2e-3, -2e-3]),
    np.array([1.2, 3.0, 2e-3, 2e-3, 2e-3, 2e-3]),
)


def fit_template(
    views: Sequence[TemplateView],
    nominal: MoeParams,
    T_moe_cam_nominal: np.ndarray,
    fit_size: bool = True,
    iterations: int = 6,
    progress: Callable[[str], None] | None = None,
) -> TemplateCalibration:
    """Fit marker offsets, T_moe_cam and (with `fit_size`) the length and stiffness scales
    and the servos' tendon zeros to the views (see the module docstring)."""
    if len(views) < 3:
        raise ValueError(f"need at least 3 views of the free fingers, got {len(views)}")
    free = _FreeSurfaces(nominal, views)

    def inner(p: np.ndarray, T0: np.ndarray) -> tuple[MarkerFrames, _Fit]:
        model, surfaces = free(p)
        frames = MarkerFrames(model.rest_surface_m, model.surface_faces, model.marker_vertex_ids)
        return frames, fit_markers_and_mount(frames, surfaces, views, T0)

    p = np.array([1.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    frames, fit = inner(p, T_moe_cam_nominal)
    for it in range(iterations if fit_size else 0):
        columns = []
        for j, step in enumerate(PARAMETER_STEPS):
            probe = p.copy()
            probe[j] += step
            columns.append((inner(probe, fit.T_moe_cam)[1].residual - fit.residual) / step)
        J = np.column_stack(columns)
        delta = np.linalg.lstsq(J, -fit.residual, rcond=None)[0]
        delta = np.clip(delta, -PARAMETER_MOVES, PARAMETER_MOVES)
        p = np.clip(p + delta, *PARAMETER_BOUNDS)
        frames, fit = inner(p, fit.T_moe_cam)
        if progress:
            rms = 1e3 * np.sqrt(np.mean(fit.marker_residual**2) * 3)
            zeros = ", ".join(f"{1e3 * z:+.2f}" for z in p[2:])
            progress(
                f"template fit {it + 1}: length x{p[0]:.4f}, stiffness x{p[1]:.3f}, "
                f"tendon zeros {zeros} mm; {rms:.3f} mm RMS"
            )
        if np.all(np.abs(delta) < 0.02 * PARAMETER_STEPS):
            break
    return TemplateCalibration(
        float(p[0]),
        float(p[1]),
        frames.offsets(fit.coefficients),
        fit.T_moe_cam,
        template_fingerprint(nominal),
        float(1e3 * np.sqrt(np.mean(fit.marker_residual**2) * 3)),
        len(views),
        p[2:6].copy(),
    )


def identify_markers(
    detections_cam_m: np.ndarray, expected_cam_m: np.ndarray, gate_m: float
) -> np.ndarray:
    """(M, 3) the detections assigned to the expected markers (Hungarian on distance, at most
    `gate_m` apart), NaN where none."""
    out = np.full_like(np.asarray(expected_cam_m, float), np.nan)
    if len(detections_cam_m) == 0:
        return out
    d = np.linalg.norm(expected_cam_m[:, None] - detections_cam_m[None], axis=2)
    rows, cols = linear_sum_assignment(d)
    keep = d[rows, cols] <= gate_m
    out[rows[keep]] = detections_cam_m[cols[keep]]
    return out


POSTURES_M = (
    (0.0, 0.0, 0.0, 0.0),
    (0.002, 0.0, -0.002, 0.0),
    (0.0, 0.002, 0.0, -0.002),
    (-0.002, 0.001, 0.002, 0.001),
)
"""Tendon postures the free fingers are seen in, m (bending both ways in both planes)."""
TILTS_RAD = ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0))
"""Wrist tilts from the home pose about the TCP's x and y axes, rad (gravity sags the fingers
differently in each, which tells the stiffness)."""


def tilt_rotation(rx: float, ry: float) -> np.ndarray:
    """The wrist's turn for a tilt of TILTS_RAD (about x, then the turned y)."""
    return Rotation.from_euler("xy", [rx, ry]).as_matrix()


IDENTIFY_GATE_M = 0.006
"""A detection is a template marker's when within this of where the nominal template puts it,
m (the markers are about 10 mm apart; a varied MOE's tip markers sit up to 4 mm off)."""
SETTLE_S = 0.6
"""Wait after the servos reach a posture before a frame is taken, s."""
FINGER_GATE_M = 0.004
"""A depth point is the fingers' when within this of the nominal template's free skin, m
(a varied MOE's tip sits up to about 3 mm off)."""
CLOUD_POINTS = 200
"""Depth points of the skin kept per view."""


def _wait(rig, dt_s: float, seconds: float, until: Callable[[], bool] = lambda: False) -> None:
    """Step the rig for `seconds` of rig time or until `until()` holds."""
    end = rig.clock.now() + seconds
    while rig.clock.now() < end and not until():
        rig.step(dt_s)


def finger_cloud(
    depth_m: np.ndarray,
    K: np.ndarray,
    expected_surface_cam_m: np.ndarray,
    gate_m: float = FINGER_GATE_M,
    max_points: int = CLOUD_POINTS,
) -> np.ndarray:
    """(N, 3) depth points of a frame within `gate_m` of where the nominal template puts the
    free fingers' skin (camera frame), at most `max_points` of them spread evenly over the
    image, m."""
    from perception.keypoints import back_project  # cv2 and open3d: only when calibrating

    pixels = np.argwhere(depth_m > 0)
    points = back_project(pixels, depth_m[pixels[:, 0], pixels[:, 1]], K)
    near = cKDTree(expected_surface_cam_m).query(points, distance_upper_bound=gate_m)[0]
    points = points[np.isfinite(near)]
    if len(points) > max_points:
        points = points[np.linspace(0, len(points) - 1, max_points).astype(int)]
    return points


def record_template_views(
    rig,
    home_T_base_tcp: np.ndarray,
    T_tcp_moe: np.ndarray,
    template: MoeModel,
    T_moe_cam: np.ndarray,
    detect: Callable[[object], np.ndarray],
    dt_s: float,
    speed_mps: float = 0.05,
    progress: Callable[[str], None] | None = None,
) -> list[TemplateView]:
    """The free fingers at every posture (POSTURES_M) under every wrist tilt (TILTS_RAD), seen
    through the rig's camera; only the rig's interfaces (arm, tendons, camera, step).

    Args:
        rig: the rig, with the fingers clear of everything around the home pose.
        home_T_base_tcp: the pose the tilts turn about.
        T_tcp_moe: the MOE mount.
        template, T_moe_cam: the nominal finger model and camera mount, to tell which
            detection is which marker and which depth points are the fingers'.
        detect: `frame -> (N, 3)` marker centres found in a frame, camera frame.
        dt_s: the rig's control period, s.
    """
    T_cam_moe = poses.invert(T_moe_cam)
    views = []
    for rx, ry in TILTS_RAD:
        T = home_T_base_tcp.copy()
        T[:3, :3] = T[:3, :3] @ tilt_rotation(rx, ry)
        rig.arm.move_linear(T, speed_mps, 0.5)
        _wait(rig, dt_s, 30.0, lambda: not rig.arm.state().moving)
        for posture in POSTURES_M:
            goal = np.asarray(posture, dtype=float)
            rig.tendons.set_goal(goal)
            _wait(
                rig,
                dt_s,
                5.0,
                lambda g=goal: np.abs(rig.tendons.state().displacement_m - g).max() < 2e-5,
            )
            _wait(rig, dt_s, SETTLE_S)
            tendon = rig.tendons.state().displacement_m.copy()
            T_base_moe = rig.arm.state().T_base_tcp @ T_tcp_moe
            gravity = T_base_moe[:3, :3].T @ GRAVITY_BASE_M_S2
            frame = rig.camera.latest()
            views.append(template_view(frame, detect, template, T_cam_moe, tendon, gravity))
            if progress:
                found = int((~np.isnan(views[-1].markers_cam_m[:, 0])).sum())
                progress(
                    f"view {len(views)}/{len(TILTS_RAD) * len(POSTURES_M)}: tilt "
                    f"({rx:.1f}, {ry:.1f}) rad, {found}/{template.marker_vertex_ids.size} "
                    f"markers, {len(views[-1].surface_cam_m)} skin points"
                )
    rig.tendons.set_goal(np.zeros(4))
    rig.arm.move_linear(home_T_base_tcp, speed_mps, 0.5)
    _wait(rig, dt_s, 30.0, lambda: not rig.arm.state().moving)
    return views


def template_view(
    frame,
    detect: Callable[[object], np.ndarray],
    template: MoeModel,
    T_cam_moe: np.ndarray,
    tendon_m: np.ndarray,
    gravity_moe_m_s2: np.ndarray,
) -> TemplateView:
    """A frame of the free fingers (`color`, `depth_m`, `K`) as a view: its markers identified
    against where the nominal `template` seen from `T_cam_moe` puts them, and its skin."""
    free = poses.apply(T_cam_moe, template.solve(tendon_m, gravity_m_s2=gravity_moe_m_s2).surface_m)
    seen = identify_markers(detect(frame), free[template.marker_vertex_ids], IDENTIFY_GATE_M)
    skin = finger_cloud(frame.depth_m, frame.K, free)
    return TemplateView(tendon_m, gravity_moe_m_s2, seen, skin)


def calibrate_template(
    config_path: str | Path | None,
    assignments: list[str],
    out: str | Path,
    progress: Callable[[str], None] | None = None,
) -> TemplateCalibration:
    """`moecare calibrate template`: record the views on the configured rig, fit, write `out`.

    On the simulated rig the fingers are solved at most every 0.2 s (`sim.solve_period_s`),
    enough for free fingers held still.

    Raises:
        InputError: the config is invalid, or the rig cannot make the views.
    """
    from moecare_tasks.config import load_config
    from moecare_tasks.perception_setup import camera_on_moe
    from moecare_tasks.rigs.interfaces import MotionRefused
    from moecare_tasks.typed_yaml import parse_assignments
    from moecare_tasks.wiring import make_rig
    from perception.keypoints import detect_markers

    overrides = parse_assignments(assignments)
    config = load_config(config_path, overrides)
    if config.rig.backend == "sim" and "sim.solve_period_s" not in overrides:
        config = load_config(config_path, {**overrides, "sim.solve_period_s": "0.2"})
    if config.rig.backend == "mock":
        raise InputError("calibrate template needs a rig with fingers and a camera: sim or real")
    nominal = config.moe
    T_moe_cam = camera_on_moe(config)

    def detect(frame) -> np.ndarray:
        return detect_markers(frame.color, frame.depth_m, frame.K, config.perception.keypoints)

    rig = make_rig(config)
    try:
        views = record_template_views(
            rig,
            config.rig.home_T_base_tcp,
            config.rig.mount.T_tcp_moe,
            MoeModel(nominal),
            T_moe_cam,
            detect,
            1.0 / config.rig.tick_hz,
            progress=progress,
        )
    except MotionRefused as exc:
        raise InputError(
            f"calibrate template: the wrist cannot tilt at the home pose ({exc})"
        ) from None
    finally:
        rig.close()
    unseen = np.isnan(np.array([v.markers_cam_m[:, 0] for v in views])).all(axis=0)
    if unseen.sum() > len(unseen) // 2:
        raise InputError(
            f"calibrate template: markers {np.flatnonzero(unseen).tolist()} were never seen; "
            "check the camera's view of the fingers and perception.keypoints"
        )
    if unseen.any() and progress:
        ids = np.flatnonzero(unseen).tolist()
        progress(f"markers {ids} never seen: kept where the template puts them")
    calibration = fit_template(views, nominal, T_moe_cam, progress=progress)
    calibration.save(out)
    return calibration
