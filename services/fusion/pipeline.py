"""The fusion pipeline as pure functions: frames in, one 2048-point clay cloud (robot frame, metres) out.

Steps (the paper's, docs/NOTES.md §1): deproject each depth image with its intrinsics, transform to the robot
frame, crop to the stage volume, keep the clay by colour in LAB space, remove statistical outliers, voxel
average, close the shell with a base plane from the footprint outline at the stage height, and reduce to
exactly 2048 points by seeded farthest point sampling (never with replacement: no duplicated points).
For speed, only pixels inside the stage volume's image rectangle and depth range are looked at, the colour
mask is applied to pixels before they are deprojected (per-point masks commute), and voxel averaging
comes before outlier removal (see fuse()). benchmarks/bench_fusion.py times it against the paper's order.

Every step is deterministic: no global random state, voxel and grid outputs are in sorted key order, and
the only seed (the FPS start point) is an argument.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


FOOT_PERCENTILE = 1.0  # of the clay points' heights: the foot, not pulled down by depth noise


class FusionError(ValueError):
    """Input the pipeline cannot make a cloud from; the message says what was wrong."""


@dataclass(frozen=True)
class Stage:
    """The volume the clay can occupy: a vertical cylinder over the stage (DEVELOPERS.md, Cell geometry)."""
    centre_xy: tuple[float, float] = (0.6, 0.0)
    top_z: float = 0.2275
    radius: float = 0.075  # the clay spreads beyond the 4 cm stage after grasps
    height: float = 0.09  # above the stage top; the observation pose keeps the fingers higher
    below: float = 0.002  # keep points this far under the top (depth noise), drop the stage's side


@dataclass(frozen=True)
class Params:
    stage: Stage = field(default_factory=Stage)
    # Clay colour box in CIE LAB (L 0..100, a/b about -128..127). None = no bound on that side.
    lab_min: tuple[float | None, float | None, float | None] = (None, None, None)
    lab_max: tuple[float | None, float | None, float | None] = (None, -5.0, None)  # paper: green, a* < -5
    outlier_k: int = 20
    outlier_std: float = 2.0
    voxel: float = 0.0015  # 2.5 mm (the paper's) leaves fewer than 2048 voxels on the 6 cm cylinder
    # Points this close above the clay's foot give the footprint outline. The paper used a few mm; seen at
    # 45 deg that ring is sparse and a finger's notch leaves gaps in it, so the lower 1.5 cm is used.
    base_band: float = 0.015
    base_lift: float = 0.004  # the foot may sit up to this far above the stage top (see clay_foot)
    base_spacing: float = 0.002  # grid pitch of the base plane
    n_points: int = 2048
    seed: int = 0


def pose_inverse(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def check_intrinsics(intr, shape: tuple[int, int]) -> None:
    vals = np.array([intr.fx, intr.fy, intr.cx, intr.cy], dtype=np.float64)
    if not np.all(np.isfinite(vals)):
        raise FusionError(f"intrinsics are not finite: fx={intr.fx} fy={intr.fy} cx={intr.cx} cy={intr.cy}")
    if intr.fx <= 0 or intr.fy <= 0:
        raise FusionError(f"focal lengths must be positive: fx={intr.fx} fy={intr.fy}")
    if (intr.height, intr.width) != tuple(shape):
        raise FusionError(f"intrinsics are {intr.width}x{intr.height} but the image is {shape[1]}x{shape[0]}")


def stage_roi(intr, pose_robot_camera: np.ndarray, stage: Stage):
    """((v0, v1, u0, u1), (z_near, z_far)): the pixel rectangle and the depth range holding the stage
    volume, or None if it is not in view. A linear function's extremes over a cylinder lie on its rim
    circles, so projecting the two rims bounds both exactly (to the 64-gon) without cutting any clay."""
    cx, cy = stage.centre_xy
    a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    r = stage.radius / np.cos(np.pi / 64)  # the 64-gon's edges touch the circle from outside
    rim = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])
    pts = np.concatenate([np.column_stack([rim, np.full(64, z)])
                          for z in (stage.top_z - stage.below, stage.top_z + stage.height)])
    pc = transform(pts, pose_inverse(pose_robot_camera))
    if np.any(pc[:, 2] <= 1e-3):  # part of the volume behind the camera: the whole image, any depth
        return (0, intr.height, 0, intr.width), (0.0, np.inf)
    u = intr.fx * pc[:, 0] / pc[:, 2] + intr.cx
    v = intr.fy * pc[:, 1] / pc[:, 2] + intr.cy
    u0, u1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, intr.width)
    v0, v1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, intr.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return (v0, v1, u0, u1), (float(pc[:, 2].min()), float(pc[:, 2].max()))


def pixels_in_range(depth: np.ndarray, roi, z_range, scale_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of the pixels inside `roi` whose depth lies in `z_range` (m): a test on the
    raw uint16 values, before any pixel is deprojected."""
    v0, v1, u0, u1 = roi
    lo = max(1, int(np.floor(z_range[0] / scale_m)))
    hi = int(min(np.ceil(z_range[1] / scale_m), np.iinfo(np.uint16).max))
    sub = depth[v0:v1, u0:u1]
    vv, uu = np.nonzero((sub >= lo) & (sub <= hi))
    return vv + v0, uu + u0


def deproject_pixels(depth: np.ndarray, vv: np.ndarray, uu: np.ndarray, intr, scale_m: float) -> np.ndarray:
    """Camera-frame points (OpenCV axes) of pixels (vv, uu). Pixel (u, v) is at its integer coordinate, as
    in the RealSense SDK's rs2_deproject_pixel_to_point and the simulated renderer."""
    z = depth[vv, uu].astype(np.float64) * scale_m
    return np.column_stack([(uu - intr.cx) * z / intr.fx, (vv - intr.cy) * z / intr.fy, z])


def deproject(depth: np.ndarray, intr, scale_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points of every valid (non-zero) depth pixel, and their flat pixel indices."""
    vv, uu = np.nonzero(depth)
    return deproject_pixels(depth, vv, uu, intr, scale_m), vv * depth.shape[1] + uu


def transform(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def crop_mask(points: np.ndarray, stage: Stage) -> np.ndarray:
    d = points[:, :2] - np.asarray(stage.centre_xy)
    z = points[:, 2]
    return ((d * d).sum(1) <= stage.radius ** 2) & (z >= stage.top_z - stage.below) & \
        (z <= stage.top_z + stage.height)


def rgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB uint8 (N, 3) -> CIE L*a*b* (D65), as float64."""
    c = rgb.astype(np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    m = np.array([[0.4124564, 0.3575761, 0.1804375],
                  [0.2126729, 0.7151522, 0.0721750],
                  [0.0193339, 0.1191920, 0.9503041]])
    xyz = lin @ m.T / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[:, 1] - 16, 500 * (f[:, 0] - f[:, 1]), 200 * (f[:, 1] - f[:, 2])], axis=1)


def lab_mask(lab: np.ndarray, lo, hi) -> np.ndarray:
    keep = np.ones(len(lab), dtype=bool)
    for ch in range(3):
        if lo[ch] is not None:
            keep &= lab[:, ch] >= lo[ch]
        if hi[ch] is not None:
            keep &= lab[:, ch] <= hi[ch]
    return keep


def outlier_mask(points: np.ndarray, k: int, std: float) -> np.ndarray:
    """Statistical outlier removal (as open3d's): drop points whose mean distance to their k nearest
    neighbours exceeds the mean of that over all points by `std` standard deviations."""
    if len(points) <= k:
        return np.ones(len(points), dtype=bool)
    d, _ = cKDTree(points).query(points, k=k + 1)  # the first neighbour is the point itself
    mean_d = d[:, 1:].mean(1)
    return mean_d <= mean_d.mean() + std * mean_d.std()


def voxel_mean(points: np.ndarray, voxel: float) -> np.ndarray:
    """Average of the points in each occupied voxel, in sorted voxel order (deterministic)."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    span = keys.max(0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one int per voxel: a fast 1-D unique
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inv, weights=points[:, i], minlength=len(counts)) for i in range(3)], 1)
    return sums / counts[:, None]


def clay_foot(points: np.ndarray, top_z: float, max_lift: float) -> float:
    """Height of the clay's underside: the stage top, unless the lowest clay points say it is higher.
    Real clay rests on the stage; simulated clay can float a grid cell above it (MPM boundary layer), and
    a base plane put at the nominal height would then be off by that much. A low percentile, not the
    minimum, so depth noise does not pull it down (FOOT_PERCENTILE)."""
    return float(np.clip(np.percentile(points[:, 2], FOOT_PERCENTILE), top_z, top_z + max_lift))


def base_plane(points: np.ndarray, top_z: float, band: float, spacing: float, gap: float = 0.012) -> np.ndarray:
    """Grid points at the stage height inside the clay's footprint. The footprint outline is the points
    within `band` of the stage top (the cameras see the clay's foot from the side, never its underside).
    The outline is sparse (foreshortened at 45 deg), so it is rasterised, dilated until gaps up to `gap`
    close, filled, and eroded back by as much: dilate-fill-erode, not closing-then-fill, which needs a
    ring with no gap left after the erosion."""
    foot = points[points[:, 2] <= top_z + band, :2]
    if len(foot) < 3:
        raise FusionError(f"no footprint: {len(foot)} clay points within {band * 1000:.1f} mm of the stage top")
    k = max(1, int(np.ceil(gap / 2 / spacing)))
    origin = foot.min(0) - (k + 2) * spacing
    ij = np.floor((foot - origin) / spacing).astype(np.int64)
    grid = np.zeros(tuple(ij.max(0) + k + 3), dtype=bool)
    grid[ij[:, 0], ij[:, 1]] = True
    disc = np.hypot(*np.mgrid[-1:2, -1:2]) <= 1.0  # a cross: k steps of it make a diamond of radius k
    grid = ndimage.binary_dilation(grid, disc, iterations=k)
    grid = ndimage.binary_fill_holes(grid)
    grid = ndimage.binary_erosion(grid, disc, iterations=k, border_value=0)
    gi, gj = np.nonzero(grid)
    xy = origin + (np.stack([gi, gj], 1) + 0.5) * spacing
    return np.column_stack([xy, np.full(len(xy), top_z)])


def fps(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Indices of `n` distinct points by farthest point sampling from a seeded start point. Uses open3d's
    legacy implementation (the tensor one is 100x slower, docs/NOTES.md §4); indices are recovered by lookup."""
    if len(points) < n:
        raise FusionError(f"only {len(points)} clay points, {n} needed")
    import open3d as o3d
    start = int(np.random.default_rng(seed).integers(len(points)))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    out = np.asarray(pcd.farthest_point_down_sample(n, start).points)
    _, idx = cKDTree(points).query(out, k=1)
    return idx


@dataclass
class View:
    """One camera's input: a frame's images with the calibrated pose of that camera in the robot frame."""
    camera: str
    color: np.ndarray
    depth: np.ndarray
    intrinsics: object
    depth_scale_m: float
    pose_robot_camera: np.ndarray


@dataclass
class Fused:
    points: np.ndarray  # (n_points, 3) float32, robot frame
    scene: np.ndarray  # cropped fused scene before the colour mask, float32
    scene_colors: np.ndarray  # uint8
    counts: dict  # points left after each step, and clay points per camera (0: it contributed nothing)


def view_problem(v: View) -> str | None:
    """Why this view cannot be fused, or None if it can. Separate from check_view so that the service can
    leave one bad view out of a round and fuse the others (services/fusion/service.py)."""
    depth, color = np.asarray(v.depth), np.asarray(v.color)
    if depth.ndim != 2 or color.shape[:2] != depth.shape:
        return f"colour {color.shape} and depth {depth.shape} are not aligned"
    try:
        check_intrinsics(v.intrinsics, depth.shape)
    except FusionError as exc:
        return str(exc)
    if not np.isfinite(v.depth_scale_m) or v.depth_scale_m <= 0:
        return f"depth scale {v.depth_scale_m} is not a positive number"
    if not np.any(depth):
        return "depth image is all zero (no depth)"
    return None


def check_view(v: View) -> None:
    problem = view_problem(v)
    if problem:
        raise FusionError(f"{v.camera}: {problem}")


def fuse(views: list[View], p: Params, with_scene: bool = False) -> Fused:
    """The clay cloud from one round's views. The colour mask is applied per pixel before deprojecting
    (masks commute): only clay pixels are turned into points. with_scene also returns the cropped scene."""
    if not views:
        raise FusionError("no camera frames to fuse")
    clay_all, scene_all, rgb_all, counts = [], [], [], {"in_range": 0}
    for v in views:
        check_view(v)
        depth, color = np.asarray(v.depth), np.asarray(v.color)
        found = stage_roi(v.intrinsics, v.pose_robot_camera, p.stage)
        if found is None:
            counts[v.camera] = 0
            continue
        vv, uu = pixels_in_range(depth, *found, v.depth_scale_m)
        counts["in_range"] += len(vv)
        rgb = color[vv, uu]
        is_clay = lab_mask(rgb_to_lab(rgb), p.lab_min, p.lab_max)
        pw = transform(deproject_pixels(depth, vv[is_clay], uu[is_clay], v.intrinsics, v.depth_scale_m),
                       v.pose_robot_camera)
        clay_all.append(pw[crop_mask(pw, p.stage)])
        counts[v.camera] = len(clay_all[-1])
        if with_scene:
            pw = transform(deproject_pixels(depth, vv, uu, v.intrinsics, v.depth_scale_m), v.pose_robot_camera)
            keep = crop_mask(pw, p.stage)
            scene_all.append(pw[keep])
            rgb_all.append(rgb[keep])
    if counts["in_range"] == 0:
        raise FusionError("the stage crop is empty: no depth inside the stage volume in any camera")
    clay = np.concatenate(clay_all) if clay_all else np.empty((0, 3))
    counts["clay"] = len(clay)
    if len(clay) == 0:
        raise FusionError(f"the colour threshold selects nothing (LAB min {p.lab_min}, max {p.lab_max}) "
                          f"among {counts['in_range']} pixels with depth in the stage volume's range")
    # Voxel averaging before (not after, as the paper) outlier removal: 4x fewer points to search, and a
    # stray point stays alone in its voxel, so it is still an outlier.
    surface = voxel_mean(clay, p.voxel)
    counts["voxel"] = len(surface)
    surface = surface[outlier_mask(surface, p.outlier_k, p.outlier_std)]
    counts["outliers"] = len(surface)
    foot_z = clay_foot(surface, p.stage.top_z, p.base_lift)
    base = base_plane(surface, foot_z, p.base_band, p.base_spacing)
    counts["base"] = len(base)
    closed = np.concatenate([surface, base])
    idx = fps(closed, p.n_points, p.seed)
    scene = np.concatenate(scene_all) if scene_all else np.empty((0, 3))
    colors = np.concatenate(rgb_all) if rgb_all else np.empty((0, 3), np.uint8)
    return Fused(points=closed[idx].astype(np.float32), scene=scene.astype(np.float32),
                 scene_colors=colors.astype(np.uint8), counts=counts)
