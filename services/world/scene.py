"""The static cell the simulated cameras see: table, stage, calibration object, and the four default cameras.

Everything is in the robot base frame, metres (DEVELOPERS.md "Cell geometry"). Camera poses are
pose_world_camera 4x4 matrices with the OpenCV camera frame (x right, y down, z forward).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sculptbot.interfaces import CameraIntrinsics  # noqa: F401
from sculptbot.interfaces.cell import *  # noqa: F401,F403  (stage, clay, cameras: the cell's shared geometry)
from sculptbot.interfaces.cell import CLAY_CENTER, CLAY_HEIGHT, CLAY_RADIUS, STAGE_CENTER, STAGE_TOP  # noqa: F401
from sculptbot.interfaces.world import CALIBRATION_YAW_DEG

# Surface colours (sRGB). Clay green is far below LAB a* = -5 even in shadow; the rest is not green.
CLAY_RGB = (70, 150, 80)
TABLE_RGB = (150, 125, 100)
STAGE_RGB = (190, 190, 195)
CALIB_BLOCK_RGB = (225, 220, 210)
CALIB_CYLINDER_RGB = (215, 95, 55)

# The calibration object: an L-shaped step block with a post standing off-centre on its lower step.
# Object frame: origin at the centre of the 6 x 4 cm footprint, on its bottom face, z up. The step on the
# (+x, -y) quarter and the post on the (-x, +y) one leave no symmetry, so registration has one right answer.
CALIB_BOXES = (  # (min corner, max corner)
    ((-0.030, -0.020, 0.000), (0.030, 0.020, 0.015)),  # base slab 6 x 4 x 1.5 cm
    ((0.000, -0.020, 0.015), (0.030, 0.006, 0.035)),  # upper step 3 x 2.6 x 2 cm, on the -y side
)
CALIB_POST = ((-0.015, 0.010), 0.007, 0.015, 0.040)  # centre xy, radius, z bottom, z top
CALIB_YAW_DEG = CALIBRATION_YAW_DEG  # the default yaw when placed (CalibrationObjectPlace's)


@dataclass
class SceneState:
    """What the renderer needs from the world, per render.

    particles: (N, 3) clay particle centres (robot frame, m), or None for no clay.
    particle_radius: half the particle spacing (m); None estimates it from the particles.
    calibration_pose: 4x4 pose of the calibration object (calibration_object_pose()) when placed, else None.
    extra_meshes: further (open3d.geometry.TriangleMesh, rgb) pairs, e.g. gripper fingers, in the robot frame.
    """
    particles: np.ndarray | None = None
    particle_radius: float | None = None
    calibration_pose: np.ndarray | None = None
    extra_meshes: tuple = ()


# ------------------------------------------------------------------------------------------- geometry

def _o3d():
    import open3d as o3d  # heavy import: only when geometry is actually built
    return o3d


def _box(lo, hi):
    o3d = _o3d()
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    mesh = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
    return mesh.translate(lo)


def _cylinder(center_xy, radius, z0, z1, resolution=48):
    o3d = _o3d()
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius, z1 - z0, resolution=resolution, split=1)
    return mesh.translate((center_xy[0], center_xy[1], (z0 + z1) / 2))  # created centred on the origin


def static_meshes() -> list[tuple[object, tuple]]:
    """(mesh, rgb) of the table and the stage."""
    (x0, x1), (y0, y1) = TABLE_XY
    table = _box((x0, y0, TABLE_Z - 0.03), (x1, y1, TABLE_Z))
    stage = _cylinder(STAGE_CENTER, STAGE_RADIUS, TABLE_Z, STAGE_TOP, resolution=96)
    return [(table, TABLE_RGB), (stage, STAGE_RGB)]


def calibration_object_parts() -> list[tuple[object, tuple]]:
    """(mesh, rgb) per part, object frame."""
    parts = [(_box(lo, hi), CALIB_BLOCK_RGB) for lo, hi in CALIB_BOXES]
    parts.append((_cylinder(*CALIB_POST), CALIB_CYLINDER_RGB))
    return parts


def calibration_object_mesh():
    """The calibration object as one open3d TriangleMesh in its object frame (parts touch; for registration
    prefer calibration_object_points(), which has no faces hidden inside the solid)."""
    mesh = _o3d().geometry.TriangleMesh()
    for part, _ in calibration_object_parts():
        mesh += part
    return mesh.compute_vertex_normals()


def calibration_object_points(n: int = 5000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 3), normals (n, 3)) on the visible outer surface of the calibration object, object frame,
    bottom face excluded (it rests on the stage and no camera sees it). Uniform by area, seeded."""
    rng = np.random.default_rng(seed)
    parts = [mesh for mesh, _ in calibration_object_parts()]
    tris, normals = [], []
    for mesh in parts:
        mesh.compute_triangle_normals()
        tris.append(np.asarray(mesh.vertices)[np.asarray(mesh.triangles)])
        normals.append(np.asarray(mesh.triangle_normals))
    tris, normals = np.concatenate(tris), np.concatenate(normals)
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    pick = rng.choice(len(tris), size=6 * n, p=area / area.sum())
    a, b = rng.random((2, 6 * n, 1))
    flip = (a + b) > 1  # fold the unit square onto the triangle
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tris[pick]
    p = t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])
    q = normals[pick]
    hidden = p[:, 2] < 1e-4  # the bottom face
    for part in parts:  # faces where parts touch lie inside the solid; a point on a part's own face
        inside = _covered_by(p, part)  # is "covered" by that part too, so compare against the others only
        own = _on_part(pick, parts, part)
        hidden |= inside & ~own
    p, q = p[~hidden], q[~hidden]
    keep = rng.choice(len(p), size=min(n, len(p)), replace=False)
    return p[keep], q[keep]


def _on_part(pick, parts, part):
    counts = np.cumsum([0] + [len(m.triangles) for m in parts])
    i = next(k for k, m in enumerate(parts) if m is part)
    return (pick >= counts[i]) & (pick < counts[i + 1])


def _covered_by(p: np.ndarray, mesh, eps: float = 2e-4) -> np.ndarray:
    """Points inside or on the boundary of one part: a box (8 vertices) or an upright cylinder."""
    v = np.asarray(mesh.vertices)
    lo, hi = v.min(0), v.max(0)
    in_box = np.all((p > lo - eps) & (p < hi + eps), axis=1)
    if len(v) <= 8:  # a box
        return in_box
    centre = (lo + hi) / 2
    r = (hi[0] - lo[0]) / 2
    return in_box & (np.hypot(p[:, 0] - centre[0], p[:, 1] - centre[1]) < r + eps)


def calibration_object_pose(yaw_deg: float = CALIB_YAW_DEG, xy=(0.6, 0.0)) -> np.ndarray:
    """pose_world_object of the calibration object standing on the stage top."""
    a = np.radians(yaw_deg)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    pose[:3, 3] = (xy[0], xy[1], STAGE_TOP)
    return pose


# ------------------------------------------------------------------------------------------- clay helpers

def cylinder_particles(n: int = 15000, seed: int = 0) -> tuple[np.ndarray, float]:
    """The start shape as about n particles on a jittered grid filling the clay cylinder:
    (particles, spacing). For tests and benchmarks; the world's clay model owns the real particles."""
    volume = np.pi * CLAY_RADIUS ** 2 * CLAY_HEIGHT
    s = (volume / n) ** (1 / 3)
    p = _grid_in_cylinder(s)
    s *= (len(p) / n) ** (1 / 3)  # the grid misses the rim: one correction brings the count near n
    p = _grid_in_cylinder(s)
    rng = np.random.default_rng(seed)
    p = p + rng.uniform(-0.15 * s, 0.15 * s, p.shape)
    p += (CLAY_CENTER[0], CLAY_CENTER[1], STAGE_TOP)
    return p, float(s)


def _grid_in_cylinder(s: float) -> np.ndarray:
    ax = np.arange(-CLAY_RADIUS + s / 2, CLAY_RADIUS, s)
    az = np.arange(s / 2, CLAY_HEIGHT, s)
    x, y, z = np.meshgrid(ax, ax, az, indexing="ij")
    p = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    return p[np.hypot(p[:, 0], p[:, 1]) <= CLAY_RADIUS - s / 2]
