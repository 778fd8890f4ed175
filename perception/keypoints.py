"""Red marker keypoints from one RGB-D frame: colour segmentation, back-projection, DBSCAN.

The markers are red discs on the fingers. Red pixels (hue near 0, which wraps around, so two
hue ranges) are cleaned by a morphological opening and closing, back-projected to 3D in the
camera frame where depth is valid (depth holes contribute no points), and clustered by DBSCAN
(open3d, run on voxel centroids for speed). A cluster is kept as a marker when its metric area
(pixel footprints at their depth, red pixels without depth around it included, corrected for
the slant of the disc) and its spread fit a disc of the marker radius; its centre is the mean of
its points near their per-axis median. Specks of red elsewhere are too small or too large.
Detections are unordered; `marker_tracking` gives them identities.

Only a small part of the image can hold the markers: given where they are expected
(`marker_regions`), detection looks only inside rectangles around them, which the colour
conversion, masks and pixel lists then cover instead of the whole frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.open3d_pool import o3d


@dataclass(frozen=True)
class KeypointConfig:
    """Marker detection settings.

    Attributes:
        hue_max_deg: red is hue within this angle of 0 on either side, deg (0..180).
        saturation_min: least HSV saturation of a marker pixel, 0..1.
        value_min: least HSV value (brightness) of a marker pixel, 0..1.
        open_px: radius of the opening that removes specks from the mask, px (0: none).
        close_px: radius of the closing that fills pinholes in the mask, px (0: none).
        marker_radius_m: radius of the marker discs, m.
        voxel_m: points are merged into voxels this size before DBSCAN (speed), m (0: none).
        cluster_eps_m: DBSCAN neighbourhood radius, m.
        cluster_min_points: DBSCAN core-point neighbour count (voxels when voxel_m > 0).
        min_points: fewest valid-depth points of a marker cluster.
        min_area_fraction: least cluster area as a fraction of the disc area (smaller clusters
            are specks or markers mostly hidden, whose centre would be biased).
        max_area_fraction: largest cluster area as a fraction of the disc area.
        max_spread_fraction: largest RMS spread along the main axis as a fraction of the marker
            radius (a disc has 0.5).
        min_depth_m, max_depth_m: depth range of marker points, m.
        roi_margin_m: a tracker that knows where the markers should be looks only within this
            distance of them (`marker_regions`; it keeps the marker gate, the disc and the
            cleaning inside), m; 0 searches the whole frame.
    """

    hue_max_deg: float = 12.0
    saturation_min: float = 0.6
    value_min: float = 0.12
    open_px: int = 1
    close_px: int = 1
    marker_radius_m: float = 0.0025
    voxel_m: float = 0.0005
    cluster_eps_m: float = 0.002
    cluster_min_points: int = 4
    min_points: int = 12
    min_area_fraction: float = 0.55
    max_area_fraction: float = 2.0
    max_spread_fraction: float = 0.8
    min_depth_m: float = 0.02
    max_depth_m: float = 0.6
    roi_margin_m: float = 0.012

    def __post_init__(self) -> None:
        if self.roi_margin_m < 0:
            raise ValueError(
                f"roi_margin_m must be >= 0 (0: the whole frame), got {self.roi_margin_m}"
            )


Region = tuple[int, int, int, int]
"""An image rectangle (v0, v1, u0, u1): rows v0..v1-1, columns u0..u1-1, px."""


def marker_regions(
    expected_cam_m: np.ndarray, K: np.ndarray, image_shape: tuple[int, int], margin_m: float
) -> list[Region]:
    """Rectangles that hold every point within `margin_m` of the expected marker centres
    (M, 3) (camera frame, m; NaN rows ignored) in an image of `image_shape` (H, W), merged where
    they overlap. Empty when no centre lies in front of the camera."""
    H, W = image_shape
    centres = np.asarray(expected_cam_m, dtype=float).reshape(-1, 3)
    centres = centres[np.all(np.isfinite(centres), axis=1) & (centres[:, 2] > margin_m)]
    x, y, z = centres.T
    # Within margin_m of a centre at depth z, X/Z stays within margin_m (1 + |x/z|) / (z -
    # margin_m) of x/z (the same for y).
    reach = margin_m / (z - margin_m)
    u, v = K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]
    du, dv = K[0, 0] * reach * (1 + np.abs(x / z)), K[1, 1] * reach * (1 + np.abs(y / z))
    v_range = np.clip([np.floor(v - dv), np.ceil(v + dv) + 1], 0, H).astype(int)
    u_range = np.clip([np.floor(u - du), np.ceil(u + du) + 1], 0, W).astype(int)
    boxes = [
        [v0, v1, u0, u1]
        for v0, v1, u0, u1 in zip(*v_range, *u_range, strict=True)
        if v1 > v0 and u1 > u0
    ]
    merged = True
    while merged:  # merge overlapping rectangles until none overlap
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                if a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]:
                    boxes[i] = [min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])]
                    del boxes[j]
                    merged = True
                    break
            if merged:
                break
    return [tuple(b) for b in boxes]


def red_mask(color: np.ndarray, config: KeypointConfig = KeypointConfig()) -> np.ndarray:
    """Cleaned boolean mask (H, W) of red pixels in an RGB uint8 image (H, W, 3)."""
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"color must be an HxWx3 uint8 RGB image, got {color.shape} {color.dtype}")
    hsv = cv2.cvtColor(color, cv2.COLOR_RGB2HSV)  # H in [0, 180), S and V in [0, 255]
    h_max = int(np.floor(config.hue_max_deg / 2.0))
    s_min = int(np.ceil(config.saturation_min * 255))
    v_min = int(np.ceil(config.value_min * 255))
    low = cv2.inRange(hsv, (0, s_min, v_min), (h_max, 255, 255))
    high = cv2.inRange(hsv, (180 - h_max, s_min, v_min), (179, 255, 255))
    mask = cv2.bitwise_or(low, high)
    for radius, op in ((config.open_px, cv2.MORPH_OPEN), (config.close_px, cv2.MORPH_CLOSE)):
        if radius > 0:
            kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2)
            mask = cv2.morphologyEx(mask, op, kernel)
    return mask > 0


def back_project(pixels_vu: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) of pixels (N, 2) as (row v, column u) with depths (N,)."""
    v, u = pixels_vu[:, 0].astype(float), pixels_vu[:, 1].astype(float)
    z = depth_m.astype(float)
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)


def _dbscan_labels(points: np.ndarray, config: KeypointConfig) -> np.ndarray:
    """DBSCAN cluster label of each point (-1: noise), run on voxel centroids for speed."""
    if config.voxel_m <= 0:
        seeds, inverse = points, np.arange(len(points))
    else:
        cells = np.floor((points - points.min(axis=0)) / config.voxel_m).astype(np.int64)
        extent = cells.max(axis=0) + 1
        key = (cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2]
        _, inverse = np.unique(key, return_inverse=True)
        counts = np.bincount(inverse)
        seeds = (
            np.stack([np.bincount(inverse, weights=points[:, a]) for a in range(3)], axis=1)
            / counts[:, None]
        )
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(seeds))
    labels = cloud.cluster_dbscan(config.cluster_eps_m, config.cluster_min_points, False)
    return np.asarray(labels)[inverse]


def _marker_masks(
    color: np.ndarray,
    depth_m: np.ndarray,
    config: KeypointConfig,
    regions: list[Region] | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(red mask, red-with-depth mask (both HxW), their pixels (N, 2) as (v, u), depths (N,))
    over the whole image (regions None) or inside the given rectangles only."""
    if regions is None:
        red = red_mask(color, config)
        mask = red & (depth_m > config.min_depth_m) & (depth_m < config.max_depth_m)
        return red, mask, np.argwhere(mask), depth_m[mask]
    red = np.zeros(depth_m.shape, dtype=bool)
    mask = np.zeros(depth_m.shape, dtype=bool)
    pixels, depths = [np.empty((0, 2), np.int64)], [np.empty(0, depth_m.dtype)]
    for v0, v1, u0, u1 in regions:
        r = red[v0:v1, u0:u1] = red_mask(np.ascontiguousarray(color[v0:v1, u0:u1]), config)
        d = depth_m[v0:v1, u0:u1]
        m = mask[v0:v1, u0:u1] = r & (d > config.min_depth_m) & (d < config.max_depth_m)
        pixels.append(np.argwhere(m) + np.array([v0, u0]))
        depths.append(d[m])
    return red, mask, np.concatenate(pixels), np.concatenate(depths)


def detect_markers(
    color: np.ndarray,
    depth_m: np.ndarray,
    K: np.ndarray,
    config: KeypointConfig = KeypointConfig(),
    regions: list[Region] | None = None,
) -> np.ndarray:
    """Centres (N, 3) of the red markers seen in one frame, camera frame, m (unordered).

    Args:
        color: HxWx3 uint8 RGB image.
        depth_m: HxW depth aligned with `color`, m, 0 where there is no reading.
        K: 3x3 pinhole intrinsics, px.
        config: detection settings.
        regions: look only inside these rectangles (`marker_regions`, not overlapping); None:
            the whole image.
    """
    if depth_m.shape != color.shape[:2]:
        raise ValueError(f"depth_m {depth_m.shape} must match the colour image {color.shape[:2]}")
    red, mask, pixels, z = _marker_masks(color, depth_m, config, regions)
    if len(pixels) < config.min_points:
        return np.empty((0, 3))
    z = z.astype(float)
    points = back_project(pixels, z, K)
    labels = _dbscan_labels(points, config)
    footprint_m2 = z**2 / (K[0, 0] * K[1, 1])  # area a pixel covers facing the camera
    disc_area_m2 = np.pi * config.marker_radius_m**2
    centres = []
    for label in range(labels.max() + 1):
        members = labels == label
        if members.sum() < config.min_points:
            continue
        cluster = points[members]
        # Robust centre: the mean of the points near the median. The median alone jumps across
        # a gap (a row of depth holes through the disc); the mean alone follows stray points.
        centre = np.median(cluster, axis=0)
        near = np.sum((cluster - centre) ** 2, axis=1) <= (1.5 * config.marker_radius_m) ** 2
        centre = cluster[near].mean(axis=0)
        eigenvalues, eigenvectors = np.linalg.eigh(np.cov(cluster.T))
        normal = eigenvectors[:, 0]
        cos_slant = abs(normal @ centre) / np.linalg.norm(centre)
        # Red pixels without depth inside the cluster's box still count towards its area.
        (v0, u0), (v1, u1) = pixels[members].min(axis=0), pixels[members].max(axis=0) + 1
        holes = red[v0:v1, u0:u1].sum() / mask[v0:v1, u0:u1].sum()
        area = footprint_m2[members].sum() * holes / max(cos_slant, 0.25)
        spread = np.sqrt(max(eigenvalues[-1], 0.0))
        if not (
            config.min_area_fraction * disc_area_m2
            <= area
            <= config.max_area_fraction * disc_area_m2
        ):
            continue
        if spread > config.max_spread_fraction * config.marker_radius_m:
            continue
        centres.append(centre)
    return np.array(centres).reshape(-1, 3)
