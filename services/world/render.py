"""Colour + depth images of the simulated cell, as a RealSense D415 would see them.

The stage, the calibration object and any extra meshes are ray cast with open3d's RaycastingScene (the
table is a plane, intersected analytically); the clay particles are splatted as small spheres into a
z-buffer in numpy (cheaper than meshing 15k particles every frame, and exactly reproducible). The two are
merged by nearest depth, shaded with one fixed light plus a weak headlight, and the depth gets a D415-like
noise model from a seeded RNG. The cameras of the cell do not move, so the shaded static scene is kept per
camera pose and only the clay is drawn per frame.

Conventions (the same as a RealSense colour stream, and what fusion must use to deproject):
pixel (row, col) has its centre at u = col, v = row; depth is z along the optical axis, not ray length:
x = (u - cx) * z / fx, y = (v - cy) * z / fy in the OpenCV camera frame; depth 0 means no measurement.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from services.world import scene as sc

# Pixel labels of render_layers() (not sent on the bus; for tests and debugging).
NOTHING, TABLE, STAGE, CALIBRATION, CLAY, EXTRA = range(6)

BACKGROUND_RGB = (35, 35, 40)
LIGHT_DIR = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])  # towards the light, world frame
SPHERE_SCALE = 1.4  # drawn sphere radius / particle radius: neighbours overlap, so the surface closes
CLAY_NORMAL_SMOOTHING_PX = 5


@dataclass(frozen=True)
class DepthNoise:
    """D415-like depth errors at 0.3-0.6 m. Stereo depth error grows with z^2 (disparity error is constant)."""
    sigma_at_half_metre: float = 0.001  # std of the depth error (m) at z = 0.5 m
    random_dropout: float = 0.015  # fraction of pixels lost at random
    edge_jump: float = 0.008  # a neighbour nearer by this much (m) makes a pixel a depth edge ...
    edge_dropout: float = 0.8  # ... lost with this probability, in a band 3 px wide (stereo occlusion)
    grazing_deg: tuple = (70.0, 85.0)  # dropout rises from 0 to 1 between these view angles to the normal
    holes_per_image: float = 2.0  # mean number of invalid blobs (glare, no texture)
    hole_radius_px: tuple = (3, 10)
    z_range: tuple = (0.2, 3.0)  # no depth outside (D415 minimum range at 640x480 is about 0.2 m)
    color_sigma: float = 1.5  # sensor noise on colour values


DEFAULT_NOISE = DepthNoise()


class Layers(NamedTuple):
    """Noise-free per-pixel results: z (m, inf where nothing), cosine between the surface normal and the
    line of sight, shading factor, base colour (uint8 RGB), label."""
    z: np.ndarray
    cos_view: np.ndarray
    shade: np.ndarray
    albedo: np.ndarray
    label: np.ndarray


# ------------------------------------------------------------------------------------------ public API

def render(state: sc.SceneState, camera, seed: int = 0,
           noise: DepthNoise | None = DEFAULT_NOISE) -> tuple[np.ndarray, np.ndarray]:
    """(color uint8 HxWx3 RGB, depth_mm uint16 HxW aligned to it) for `camera` (anything with
    .intrinsics and .pose_world_camera: a scene.Camera or a RenderRequest). noise=None renders ideal
    depth (rounded to mm, nothing missing). Same state, camera and seed give the same images."""
    layers = render_layers(state, camera.intrinsics, np.asarray(camera.pose_world_camera, float))
    rng = np.random.default_rng(seed)
    color = _color(layers, rng, noise)
    depth = _depth_mm(layers, rng, noise)
    return color, depth


def frame_for(state: sc.SceneState, request, capture_ns: int):
    """A CameraFrame answering a RenderRequest: what the world's "world/render" queryable returns."""
    from sculptbot.interfaces import CameraFrame
    color, depth = render(state, request, seed=request.seed)
    return CameraFrame(camera=request.camera, frame=request.frame, capture_ns=capture_ns,
                       intrinsics=request.intrinsics, color=color, depth_mm=depth, depth_scale_m=0.001,
                       serial="sim")


def render_layers(state: sc.SceneState, K, pose_world_camera: np.ndarray) -> Layers:
    pose = np.asarray(pose_world_camera, float)
    if state.extra_meshes:  # moving parts (fingers): nothing to keep
        static = _static_layers(state, K, pose)
    else:
        static = _cached_static_layers(_key(K), pose.tobytes(), _pose_key(state.calibration_pose))
    z, cos_view, shade, albedo, label = (a.copy() for a in static)
    if state.particles is not None and len(state.particles):
        radius = state.particle_radius or _estimate_radius(state.particles)
        zbuf, idx, n_cam = _splat_spheres(np.asarray(state.particles, float), SPHERE_SCALE * radius, K, pose)
        near = zbuf[idx] < z.ravel()[idx]
        idx, n_cam = idx[near], _smooth_normals(idx[near], n_cam[near], K.width)
        x, y, inv_len = _ray_grid(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
        row, col = np.divmod(idx, K.width)
        cos = -(n_cam[:, 0] * x[col] + n_cam[:, 1] * y[row] + n_cam[:, 2]) * inv_len[row, col]
        light = (LIGHT_DIR @ pose[:3, :3]).astype(np.float32)  # world -> camera frame
        for img, val in ((z, zbuf[idx]), (cos_view, cos), (shade, _shading(n_cam @ light, cos)),
                         (albedo, sc.CLAY_RGB), (label, CLAY)):
            img.reshape(-1, *img.shape[2:])[idx] = val
    return Layers(z, cos_view, shade, albedo, label)


def _smooth_normals(idx, n_cam, width, size=CLAY_NORMAL_SMOOTHING_PX):
    """Clay normals averaged over size x size pixels: the spheres' own normals are bumpy at the particle
    scale, which would shade the clay as gravel and drop the sphere rims as grazing views; the average is the
    normal of the surface the particles sample (finger imprints, centimetres wide, remain)."""
    from scipy.ndimage import uniform_filter
    if len(idx) == 0:
        return n_cam
    row, col = np.divmod(idx, width)
    r0, c0 = row.min(), col.min()
    grid = np.zeros((row.max() - r0 + 1, col.max() - c0 + 1, 3), np.float32)  # the clay's bounding box only
    grid[row - r0, col - c0] = n_cam
    n = uniform_filter(grid, size=(size, size, 1), mode="constant")[row - r0, col - c0]
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _shading(n_dot_light, cos_view):
    return (0.3 + 0.5 * np.clip(n_dot_light, 0, None) + 0.25 * np.clip(cos_view, 0, None)).astype(np.float32)


def _key(K) -> tuple:
    return (K.width, K.height, K.fx, K.fy, K.cx, K.cy)


def _pose_key(pose) -> bytes | None:
    return None if pose is None else np.asarray(pose, float).tobytes()


@lru_cache(maxsize=8)
def _cached_static_layers(k: tuple, pose_bytes: bytes, calibration_key: bytes | None) -> Layers:
    from sculptbot.interfaces import CameraIntrinsics
    state = sc.SceneState(calibration_pose=None if calibration_key is None
                          else np.frombuffer(calibration_key).reshape(4, 4))
    layers = _static_layers(state, CameraIntrinsics(*k), np.frombuffer(pose_bytes).reshape(4, 4))
    for a in layers:
        a.setflags(write=False)  # shared between renders: copied before drawing the clay
    return layers


def _static_layers(state, K, pose) -> Layers:
    dirs, inv_len = _world_rays(K, pose)
    z, normal, albedo, label = _cast_meshes(state, dirs, K, pose)
    cos_view = -np.einsum("hwc,hwc->hw", normal, dirs) * inv_len  # normals face the camera: cos >= 0
    n_dot_light = normal[..., 0] * LIGHT_DIR[0] + normal[..., 1] * LIGHT_DIR[1] + normal[..., 2] * LIGHT_DIR[2]
    shade = _shading(n_dot_light, cos_view)
    shade[label == NOTHING] = 1.0
    return Layers(z, cos_view.astype(np.float32), shade, albedo.astype(np.uint8), label)


# ------------------------------------------------------------------------------------------ meshes

@lru_cache(maxsize=8)
def _ray_grid(w: int, h: int, fx: float, fy: float, cx: float, cy: float):
    """Per-column x and per-row y of camera-frame rays with z = 1 (so a hit distance along them is the
    depth), and 1 / ray length per pixel."""
    x = (np.arange(w, dtype=np.float32) - cx) / fx
    y = (np.arange(h, dtype=np.float32) - cy) / fy
    inv_len = 1.0 / np.sqrt(x[None, :] ** 2 + y[:, None] ** 2 + 1.0)
    return x, y, inv_len


def _world_rays(K, pose):
    """World-frame ray directions (H, W, 3), float32: R @ (x, y, 1) is separable in row and column, so it
    is two broadcast adds instead of a big matrix product."""
    x, y, inv_len = _ray_grid(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
    R = pose[:3, :3].astype(np.float32)
    dirs = (x[None, :, None] * R[:, 0]) + (y[:, None, None] * R[:, 1] + R[:, 2])
    return dirs, inv_len


def _scene_meshes(state: sc.SceneState) -> list[tuple[object, tuple, int]]:
    """Everything but the table (which is a plane, intersected analytically)."""
    meshes = [(m, rgb, STAGE) for m, rgb in sc.static_meshes()[1:]]
    if state.calibration_pose is not None:
        pose = np.asarray(state.calibration_pose, float)
        meshes += [(m.transform(pose), rgb, CALIBRATION) for m, rgb in sc.calibration_object_parts()]
    meshes += [(m, rgb, EXTRA) for m, rgb in state.extra_meshes]
    return meshes


@lru_cache(maxsize=4)
def _raycasting_scene(calibration_pose_key: bytes | None):
    """The stage (+ calibration object) scene, built once per calibration pose."""
    state = sc.SceneState(calibration_pose=None if calibration_pose_key is None
                          else np.frombuffer(calibration_pose_key).reshape(4, 4))
    return _build_scene(_scene_meshes(state))


def _build_scene(meshes):
    """(RaycastingScene, albedo per geometry id, label per geometry id, AABB corners (8, 3))."""
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    albedo = np.zeros((len(meshes) + 1, 3), np.float32)  # the last slot: nothing hit
    label = np.zeros(len(meshes) + 1, np.uint8)
    for mesh, rgb, lab in meshes:
        gid = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        albedo[gid], label[gid] = rgb, lab
    v = np.concatenate([np.asarray(m.vertices) for m, _, _ in meshes])
    lo, hi = v.min(0), v.max(0)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return scene, albedo, label, corners


def _cast_meshes(state, dirs, K, pose):
    """Table by ray-plane intersection everywhere; the meshes by ray casting only inside the image
    rectangle their bounding box projects to (the stage covers under a tenth of the image)."""
    import open3d as o3d
    if state.extra_meshes:
        scene, albedo_lut, label_lut, corners = _build_scene(_scene_meshes(state))
    else:
        key = None if state.calibration_pose is None else np.asarray(state.calibration_pose, float).tobytes()
        scene, albedo_lut, label_lut, corners = _raycasting_scene(key)
    h, w = dirs.shape[:2]
    origin = pose[:3, 3]
    z, normal, albedo, label = _table(dirs, origin)
    rows, cols = _projected_rect(corners, K, pose)
    sub = np.ascontiguousarray(dirs[rows, cols])
    rays = np.empty(sub.shape[:2] + (6,), np.float32)
    rays[..., :3], rays[..., 3:] = origin, sub
    hit = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)), nthreads=0)
    t = hit["t_hit"].numpy().reshape(sub.shape[:2])
    near = t < z[rows, cols]  # inf (no hit) is never nearer
    gid = hit["geometry_ids"].numpy().reshape(sub.shape[:2]).astype(np.intp)[near]
    n = hit["primitive_normals"].numpy().reshape(sub.shape)[near]
    n *= np.where(np.einsum("nc,nc->n", n, sub[near]) > 0, -1.0, 1.0).astype(np.float32)[:, None]
    for img, val in ((z, t[near]), (normal, n), (albedo, albedo_lut[gid]), (label, label_lut[gid])):
        img[rows, cols][near] = val  # a basic-slice view, so this writes into img
    return z, normal, albedo, label


def _table(dirs, origin):
    (x0, x1), (y0, y1) = sc.TABLE_XY
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.float32(sc.TABLE_Z - origin[2]) / dirs[..., 2]
    x, y = origin[0] + t * dirs[..., 0], origin[1] + t * dirs[..., 1]
    on = (t > 0) & (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    z = np.where(on, t, np.inf).astype(np.float32)
    normal = np.zeros(dirs.shape, np.float32)
    normal[..., 2] = 1.0  # the camera is above the table
    albedo = np.where(on[..., None], np.float32(sc.TABLE_RGB), np.float32(BACKGROUND_RGB))
    label = np.where(on, TABLE, NOTHING).astype(np.uint8)
    return z, normal, albedo, label


def _projected_rect(corners, K, pose):
    """Row and column slices of the image that the box with these corners can cover (whole image if the
    box reaches behind the camera)."""
    pc = (corners - pose[:3, 3]) @ pose[:3, :3]
    if np.any(pc[:, 2] < 0.01):
        return slice(0, K.height), slice(0, K.width)
    u, v = K.fx * pc[:, 0] / pc[:, 2] + K.cx, K.fy * pc[:, 1] / pc[:, 2] + K.cy
    c0, c1 = int(np.clip(np.floor(u.min()) - 1, 0, K.width)), int(np.clip(np.ceil(u.max()) + 2, 0, K.width))
    r0, r1 = int(np.clip(np.floor(v.min()) - 1, 0, K.height)), int(np.clip(np.ceil(v.max()) + 2, 0, K.height))
    return slice(r0, r1), slice(c0, c1)


# ------------------------------------------------------------------------------------------ clay

def _estimate_radius(particles: np.ndarray) -> float:
    from scipy.spatial import cKDTree
    d, _ = cKDTree(particles).query(particles, k=2)
    return float(np.median(d[:, 1]) / 2)


def _splat_spheres(p_world, radius, K, pose):
    """Z-buffer of spheres of `radius` at p_world: (z per pixel (H*W,), inf where none; the flat indices of
    the pixels covered; their camera-frame unit normals (n, 3)).

    Each sphere covers the pixels within its projected radius; its depth there is the front of the
    sphere, z_c - sqrt(r^2 - rho^2) (exact to first order in r / z)."""
    R, t = pose[:3, :3], pose[:3, 3]
    pc = np.einsum("nc,cd->nd", p_world - t, R).astype(np.float32)  # camera frame
    pc = pc[pc[:, 2] > 0.05]
    zc = pc[:, 2]
    u, v = K.fx * pc[:, 0] / zc + K.cx, K.fy * pc[:, 1] / zc + K.cy
    inv_r_px = zc / np.float32(K.fx * radius)
    k = int(np.ceil(1.0 / inv_r_px.min())) if len(zc) else 0
    off = np.arange(-k, k + 1, dtype=np.int32)
    ox, oy = (a.ravel() for a in np.meshgrid(off, off))
    ui, vi = np.rint(u).astype(np.int32), np.rint(v).astype(np.int32)
    px, py = ui[:, None] + ox, vi[:, None] + oy
    # Offsets from the projected centre, kept in float32 (int32 - float32 would promote to float64).
    du = ((ui - u).astype(np.float32)[:, None] + ox.astype(np.float32)) * inv_r_px[:, None]
    dv = ((vi - v).astype(np.float32)[:, None] + oy.astype(np.float32)) * inv_r_px[:, None]
    q = du * du + dv * dv
    ok = (q < 1.0) & (px >= 0) & (px < K.width) & (py >= 0) & (py < K.height)
    part = np.nonzero(ok)[0]  # which particle each covered pixel sample belongs to
    du, dv, q = du[ok], dv[ok], q[ok]
    idx = py[ok] * K.width + px[ok]
    front = np.sqrt(1.0 - q)
    depth = zc[part] - np.float32(radius) * front
    zbuf = np.full(K.width * K.height, np.inf, np.float32)
    np.minimum.at(zbuf, idx, depth)
    win = np.nonzero(depth == zbuf[idx])[0]  # the nearest sample(s) per pixel
    pixels, first = np.unique(idx[win], return_index=True)  # exact ties: the first sample, always the same
    win = win[first]
    return zbuf, pixels, np.stack([du[win], dv[win], -front[win]], axis=1)


# ------------------------------------------------------------------------------------------ sensor

def _color(layers: Layers, rng, noise):
    color = layers.albedo * layers.shade[..., None]
    if noise is not None and noise.color_sigma > 0:  # grey sensor noise: one draw per pixel, not per channel
        color += (noise.color_sigma * rng.standard_normal(layers.shade.shape, dtype=np.float32))[..., None]
    return np.clip(color + 0.5, 0, 255).astype(np.uint8)  # +0.5 then truncation rounds


def _depth_mm(layers: Layers, rng, noise):
    z = layers.z
    valid = np.isfinite(z)
    zf = np.where(valid, z, np.float32(0))
    if noise is None:
        return np.rint(zf * 1000).astype(np.uint16)
    h, w = z.shape
    sigma = np.float32(noise.sigma_at_half_metre / 0.25) * zf * zf
    zn = zf + sigma * rng.standard_normal((h, w), dtype=np.float32)
    # Independent losses (random, behind a depth edge, grazing view) drawn with one uniform per pixel:
    # kept only if all three spare it.
    c0, c1 = np.cos(np.radians(noise.grazing_deg))  # grazing dropout rises linearly in cos(view angle)
    keep = (1 - noise.random_dropout) * (1 - np.clip((c0 - layers.cos_view) / (c0 - c1), 0, 1))
    keep[_edge_band(np.where(valid, zf, np.float32(1e3)), noise.edge_jump)] *= 1 - noise.edge_dropout
    lost = rng.random((h, w), dtype=np.float32) >= keep
    lost |= ~valid | (zf < noise.z_range[0]) | (zf > noise.z_range[1])
    lost |= _holes(rng, h, w, noise)
    mm = np.clip(zn * 1000 + 0.5, 0, 65535).astype(np.uint16)  # +0.5 then truncation rounds
    mm[lost] = 0
    return mm


def _edge_band(z, jump):
    """Pixels behind a depth edge (a 4-neighbour is nearer by more than `jump`), widened to a horizontal
    band 3 px wide like the occlusion shadow of a horizontal-baseline stereo pair."""
    edge = np.zeros(z.shape, bool)
    edge[:, 1:] |= z[:, 1:] - z[:, :-1] > jump
    edge[:, :-1] |= z[:, :-1] - z[:, 1:] > jump
    edge[1:, :] |= z[1:, :] - z[:-1, :] > jump
    edge[:-1, :] |= z[:-1, :] - z[1:, :] > jump
    band = edge.copy()
    band[:, 1:] |= edge[:, :-1]
    band[:, :-1] |= edge[:, 1:]
    return band


def _holes(rng, h, w, noise):
    mask = np.zeros((h, w), bool)
    count = rng.poisson(noise.holes_per_image)
    centres = rng.uniform((0, 0), (h, w), size=(count, 2))
    radii = rng.uniform(*noise.hole_radius_px, size=count)
    for (cy, cx), r in zip(centres, radii):
        y0, y1 = max(int(cy - r), 0), min(int(cy + r) + 1, h)
        x0, x1 = max(int(cx - r), 0), min(int(cx + r) + 1, w)
        yy, xx = np.ogrid[y0:y1, x0:x1]
        mask[y0:y1, x0:x1] |= (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r
    return mask
