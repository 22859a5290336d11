"""Camera extrinsics from a known 3D calibration object (the paper's method, docs/NOTES.md §1).

Per camera, with the object standing on the stage: the depth image is deprojected; the table (the dominant
plane in every view) gives "up", and the known stage height then leaves only the stage top and the object,
with no pose guess and no colour assumption, so hardware works the same. These points are registered to
the known model (the object, placed in the robot frame, plus the stage top around it) by FPFH features +
RANSAC, restarted with new seeds until the fit is good, then refined by point-to-plane ICP. The result
maps camera to robot coordinates: the camera's pose in the robot frame. Several capture rounds can be
pooled (depth noise averages out). An optional camera-to-camera refinement then aligns each camera's
points to the model plus the other cameras' points (their views overlap on the object and the stage).

Determinism: the table plane is found by a seeded RANSAC of our own, open3d's registration RANSAC is
seeded, and the rest is a function of its input (open3d's ICP sums in parallel: poses agree to ~1e-15,
and the file keeps 9 decimals).
"""
from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import numpy as np
import yaml
from scipy.spatial import cKDTree

from sculptbot.runtime.files import atomic_write
from sculptbot.runtime.mesh_files import MeshFileError, read_mesh
from services.fusion.pipeline import FusionError, check_intrinsics, deproject, transform, voxel_mean


MESH_EXTENSIONS = (".ply", ".stl", ".obj", ".off", ".gltf", ".glb")  # what open3d reads a triangle mesh from
MAX_OBJECT_M, MIN_OBJECT_M = 0.3, 0.005  # a calibration object standing on the 8 cm stage, in a camera's view
MAX_SAMPLES = 2_000_000


def load_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (m), triangles) of the calibration object's mesh file, in its object frame (origin at the
    centre of its footprint, on its bottom face, z up: how it stands on the stage), checked before anything is
    captured: a FusionError starting with the path says what is wrong with it."""
    if not os.path.isfile(path):
        raise FusionError(f"{path}: no such mesh file")
    ext = os.path.splitext(path)[1].lower()
    if ext not in MESH_EXTENSIONS:
        raise FusionError(f"{path}: not a mesh file (its name should end in one of {', '.join(MESH_EXTENSIONS)}, "
                          "the formats a mesh is read from)")
    try:
        v, t = read_mesh(path)
    except MeshFileError as exc:
        raise FusionError(str(exc)) from None
    if len(t) == 0:
        raise FusionError(f"{path}: no triangles in it (is it a {ext} mesh? a point cloud, a text file or an "
                          "empty one has none)")
    if not np.all(np.isfinite(v)):
        raise FusionError(f"{path}: {int((~np.isfinite(v)).any(1).sum())} vertices are not finite numbers")
    used = v[np.unique(t)]
    size = used.max(0) - used.min(0)
    span = " x ".join(f"{x:.4g}" for x in size)
    if size.max() > MAX_OBJECT_M:
        hint = ("; millimetres? scale it by 0.001" if MIN_OBJECT_M <= size.max() * 0.001 <= MAX_OBJECT_M
                else "")
        raise FusionError(f"{path}: the mesh spans {span} (read as metres): too large for a calibration object "
                          f"on the stage (at most {MAX_OBJECT_M} m){hint}")
    if size.max() < MIN_OBJECT_M:
        raise FusionError(f"{path}: the mesh spans {span} (read as metres): smaller than {MIN_OBJECT_M * 1000:.0f} "
                          "mm; is it in metres?")
    tri = v[t]
    if not np.any(np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) > 0):
        raise FusionError(f"{path}: every triangle has zero area")
    z0 = used[:, 2].min()
    if abs(z0) > 0.005:
        raise FusionError(f"{path}: its lowest point is at z = {z0 * 1000:.1f} mm; the object frame has its "
                          "origin on the object's bottom face (z = 0, z up), where it stands on the stage")
    return v, t


def sample_mesh(vertices: np.ndarray, triangles: np.ndarray, spacing: float, seed: int,
                min_normal_z: float = -0.5) -> tuple[np.ndarray, np.ndarray]:
    """Points (and their face normals) spread over the mesh surface, about one per spacing^2. Faces whose
    normal points down more than `min_normal_z` are skipped: the object rests on them, no camera sees them."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(triangles)]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = cross / np.maximum(2 * area, 1e-30)[:, None]
    keep = (area > 0) & (normal[:, 2] >= min_normal_z)
    tri, area, normal = tri[keep], area[keep], normal[keep]
    if not len(area) or not np.isfinite(area.sum()):
        raise FusionError("the mesh has no face a camera could see (none of finite, non-zero area facing up "
                          "or sideways)")
    if area.sum() / spacing ** 2 > MAX_SAMPLES:
        raise FusionError(f"the mesh's surface is {area.sum():.4g} m^2: far more than a calibration object's "
                          "(millimetres? scale it by 0.001)")
    rng = np.random.default_rng(seed)
    n = max(int(area.sum() / spacing ** 2), 100)
    face = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform over each triangle
    t = tri[face]
    pts = (1 - s)[:, None] * t[:, 0] + (s * (1 - r2))[:, None] * t[:, 1] + (s * r2)[:, None] * t[:, 2]
    return pts, normal[face]


def scene_points(depth: np.ndarray, intr, scale_m: float, min_height: float, seed: int = 0,
                 voxel: float = 0.002) -> np.ndarray:
    """Camera-frame points at least `min_height` above the table: the whole image is deprojected and
    voxel-averaged, the dominant plane (the table fills most of every view) gives the table and its
    normal, and the known stage height then leaves the stage top and the object on it: no pose needed."""
    check_intrinsics(intr, depth.shape)
    if not np.isfinite(scale_m) or scale_m <= 0:
        raise FusionError(f"depth scale {scale_m} is not a positive number")
    if not np.any(depth):
        raise FusionError("depth image is all zero")
    pts, _ = deproject(depth, intr, scale_m)
    n, d = fit_plane(voxel_mean(pts, voxel), 0.004, seed)
    if d < 0:  # make the camera (the origin) lie on the positive side
        n, d = -n, -d
    above = pts[pts @ n + d > min_height]  # full resolution for ICP; the camera is above the table
    if len(above) < 50:
        raise FusionError(f"does not see the stage or the object on it: only {len(above)} points more than "
                          f"{min_height * 1000:.0f} mm above the table plane (50 needed); is the stage in its view?")
    return above


def fit_plane(points: np.ndarray, tol: float, seed: int, iterations: int = 300) -> tuple[np.ndarray, float]:
    """The plane (unit normal n, offset d: n.p + d = 0) with the most points within `tol`: seeded RANSAC
    (open3d's segment_plane is multithreaded and not repeatable), refined by least squares on its inliers."""
    rng = np.random.default_rng(seed)
    tri = points[rng.integers(len(points), size=(iterations, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12
    if not ok.any():   # a view of a few depth pixels (a covered lens), or all on one line: no plane in it
        raise FusionError(f"no table plane in view: {len(points)} depth point(s) after voxel averaging, none "
                          f"spanning a plane; is the lens covered, or the camera not looking at the table?")
    n, tri = n[ok] / norm[ok, None], tri[ok]
    d = -(n * tri[:, 0]).sum(1)
    sample = points[rng.permutation(len(points))[:5000]]  # scoring on a subset is as good and 10x faster
    score = (np.abs(sample @ n.T + d) < tol).sum(0)
    best = int(np.argmax(score))
    inl = points[np.abs(points @ n[best] + d[best]) < tol]
    centre = inl.mean(0)
    normal = np.linalg.svd(inl - centre, full_matrices=False)[2][2]
    return normal, float(-normal @ centre)


def calibration_model(object_pts: np.ndarray, object_normals: np.ndarray, stage_xy=(0.6, 0.0),
                      stage_radius: float = 0.04, stage_top: float = 0.2275, spacing: float = 0.0015):
    """The known geometry a camera sees during calibration, robot frame: the object (already placed)
    plus the stage top it stands on where the object does not cover it, and the top of the stage's side.
    The disc around the object adds a large plane at a known height: a stronger fit than the object alone."""
    g = np.arange(-stage_radius, stage_radius + 1e-9, spacing)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    disc = np.column_stack([gx.ravel(), gy.ravel()])
    disc = disc[(disc ** 2).sum(1) <= stage_radius ** 2] + stage_xy
    covered = cKDTree(object_pts[:, :2]).query(disc, k=1)[0] < 1.5 * spacing
    top = np.column_stack([disc[~covered], np.full((~covered).sum(), stage_top)])
    # The top centimetre of the stage's side: scene_points keeps a few mm of it (the table plane is only
    # known to a few mm), and points with no model surface nearby would pull ICP.
    na = max(int(2 * np.pi * stage_radius / spacing), 16)
    ang, zs = np.arange(na) * 2 * np.pi / na, stage_top - spacing * np.arange(1, 8)
    A, Z = np.meshgrid(ang, zs, indexing="ij")
    side_n = np.column_stack([np.cos(A.ravel()), np.sin(A.ravel()), np.zeros(A.size)])
    side = np.column_stack([stage_xy[0] + stage_radius * side_n[:, 0],
                            stage_xy[1] + stage_radius * side_n[:, 1], Z.ravel()])
    pts = np.concatenate([object_pts, top, side])
    normals = np.concatenate([object_normals, np.tile([0.0, 0.0, 1.0], (len(top), 1)), side_n])
    return pts, normals


def import_open3d():
    """open3d, imported on first use (it takes a second or two). A Ctrl-C or SIGTERM during that import
    comes out of pybind11's module initialisation as ImportError("initialization failed"): the command said
    `failed: initialization failed (ImportError)` to a person who had pressed Ctrl-C. Re-raised as what it was."""
    try:
        import open3d
    except ImportError as exc:
        if isinstance(exc.__cause__, KeyboardInterrupt):
            raise exc.__cause__ from None
        raise
    return open3d


def _o3d_cloud(points, normals=None):
    o3d = import_open3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pcd


def _fpfh(pcd, voxel, viewpoint=None):
    """Voxel-downsampled cloud and its FPFH features. FPFH depends on the normals' signs: a camera's view
    gets normals estimated and turned towards the camera; the model keeps its outward mesh normals."""
    o3d = import_open3d()
    down = pcd.voxel_down_sample(voxel)
    if viewpoint is not None:
        down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
        down.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))
    else:
        down.normalize_normals()
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
    return down, feat


@dataclass
class Registration:
    pose_robot_camera: np.ndarray
    fitness: float  # fraction of the camera's object points with a model point within 2 mm after ICP
    rmse_m: float  # RMS distance of those inliers
    points: int  # the camera's points used
    object_points: int = 0  # of them, on the calibration object (not the stage) after the fit
    # The device that took the views (CameraFrame.serial; "" unknown). Saved, so fusion can tell a camera
    # swapped or replaced since: its frames would be fused at another camera's pose (services/fusion/service.py).
    serial: str = ""


class Model:
    """The registration target: points with outward normals, and its FPFH features (computed once)."""

    def __init__(self, points: np.ndarray, normals: np.ndarray, n_object: int, voxel: float = 0.003):
        self.points, self.normals, self.n_object, self.voxel = points, normals, n_object, voxel
        self.cloud = _o3d_cloud(points, normals)
        self.down, self.features = _fpfh(self.cloud, voxel)
        self.object_tree = cKDTree(points[:n_object])


def register(view_cam: np.ndarray, model: Model, seed: int = 0, tries: int = 8,
             good_fitness: float = 0.9) -> Registration:
    """Pose of the camera in the model's frame (the robot frame) from what the camera saw (camera frame).
    Global: FPFH + RANSAC; local: point-to-plane ICP to the exact model normals. A partial view of a blocky
    object can match a turned copy of itself, so RANSAC is restarted with the seeds seed, seed+1, ...;
    each result is refined by a cheap ICP on the downsampled view and scored, stopping at a good fit,
    and only the best gets the full-resolution ICP."""
    o3d = import_open3d()
    reg = o3d.pipelines.registration
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # "too few correspondences" spam
    if len(view_cam) < 50:
        raise FusionError(f"only {len(view_cam)} points on the stage")
    v = model.voxel
    src = _o3d_cloud(view_cam)
    src_d, src_f = _fpfh(src, v, viewpoint=(0.0, 0.0, 0.0))
    plane = reg.TransformationEstimationPointToPlane()
    best_T, best_fit = None, -1.0
    for attempt in range(tries):
        o3d.utility.random.seed(seed + attempt)
        coarse = reg.registration_ransac_based_on_feature_matching(
            src_d, model.down, src_f, model.features, True, 1.5 * v,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * v)],
            reg.RANSACConvergenceCriteria(100000, 0.999))
        T = coarse.transformation
        for dist in (2.0 * v, v):  # RANSAC lands within a voxel or so
            T = reg.registration_icp(src_d, model.cloud, dist, T, plane,
                                     reg.ICPConvergenceCriteria(1e-9, 1e-9, 40)).transformation
        fit = reg.evaluate_registration(src_d, model.cloud, v, T).fitness
        if fit > best_fit:
            best_T, best_fit = T, fit
        if fit >= good_fitness:
            break
    T = reg.registration_icp(src, model.cloud, 0.002, best_T, plane,
                             reg.ICPConvergenceCriteria(1e-9, 1e-9, 60)).transformation
    fine = reg.evaluate_registration(src, model.cloud, 0.002, T)
    on_object = int((model.object_tree.query(transform(view_cam, np.asarray(T)), k=1)[0] < 0.002).sum())
    return Registration(np.asarray(T).copy(), float(fine.fitness), float(fine.inlier_rmse), len(view_cam),
                        on_object)


def _score(view_cam: np.ndarray, model: "Model", T: np.ndarray):
    """open3d's evaluation of pose T: fitness (the fraction of the view within 2 mm of the model) and rmse."""
    reg = import_open3d().pipelines.registration
    return reg.evaluate_registration(_o3d_cloud(view_cam), model.cloud, 0.002, np.asarray(T, dtype=np.float64))


def refine_jointly(views_cam: dict[str, np.ndarray], poses: dict[str, np.ndarray], model_pts: np.ndarray,
                   model_normals: np.ndarray, rounds: int = 2, dist: float = 0.002,
                   voxel: float = 0.0015) -> dict[str, np.ndarray]:
    """Camera-to-camera refinement: each camera's object points are aligned (point-to-plane ICP) to the
    model plus the other cameras' points, in turns. The model in the target anchors the robot frame; the
    neighbours' points add the surface patches two views share, so the cameras agree with each other.
    Views are voxel-averaged first: raw depth noise in the target would pull the fit towards it."""
    o3d = import_open3d()
    reg = o3d.pipelines.registration
    poses = {k: np.asarray(v, dtype=np.float64).copy() for k, v in poses.items()}
    names = sorted(views_cam)
    down = {}
    for name in names:
        pcd = _o3d_cloud(views_cam[name]).voxel_down_sample(voxel)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        pcd.orient_normals_towards_camera_location(np.zeros(3))
        down[name] = pcd
    for _ in range(rounds):
        for name in names:
            tgt = _o3d_cloud(model_pts, model_normals)
            for other in names:
                if other != name:
                    tgt += _o3d_cloud(np.asarray(down[other].points), np.asarray(down[other].normals)) \
                        .transform(poses[other])
            poses[name] = np.asarray(reg.registration_icp(
                down[name], tgt, dist, poses[name], reg.TransformationEstimationPointToPlane(),
                reg.ICPConvergenceCriteria(1e-9, 1e-9, 30)).transformation).copy()
    return poses


def pose_error(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) between two 4x4 poses."""
    dR = estimate[:3, :3].T @ truth[:3, :3]
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
    return float(angle), float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))


class CalibrationFailed(FusionError):
    """Some cameras could not be registered: `failed` camera -> why; `registered` holds the others' results,
    good to keep (each camera's pose is found from its own view)."""

    def __init__(self, failed: dict[str, str], registered: dict[str, "Registration"]):
        super().__init__("; ".join(f"{name}: {why}" for name, why in sorted(failed.items())))
        self.failed, self.registered = failed, registered


def calibrate(captures: dict, model_pts: np.ndarray, model_normals: np.ndarray, seed: int = 0,
              refine: bool = False, stage_xy=(0.6, 0.0), stage_radius: float = 0.04,
              stage_top: float = 0.2275, min_fitness: float = 0.8,
              min_object_points: int = 500) -> dict[str, Registration]:
    """captures: camera -> (depth image with the object on the stage, or a list of them from several
    rounds, whose points are pooled: depth noise averages out; intrinsics; depth scale).
    model_pts/model_normals: the object's visible surface, already placed in the robot frame (see
    sample_mesh for a mesh). The stage geometry is the cell's (DEVELOPERS.md). Returns camera -> Registration.
    Every camera is tried: if any fails, CalibrationFailed names each failed one and why, and carries the
    registrations of the others (refined among themselves with `refine`)."""
    pts, normals = calibration_model(np.asarray(model_pts, float), np.asarray(model_normals, float), stage_xy,
                                     stage_radius, stage_top)
    model = Model(pts, normals, len(model_pts))
    views, out, failed = {}, {}, {}
    for name in sorted(captures):
        depth, intr, scale = captures[name]
        depths = [depth] if isinstance(depth, np.ndarray) and depth.ndim == 2 else list(depth)
        try:
            view = np.concatenate([scene_points(np.asarray(d), intr, scale, stage_top - 0.004, seed)
                                   for d in depths])
            r = register(view, model, seed)
        except FusionError as exc:
            failed[name] = str(exc)
            continue
        # A view of the bare stage fits the disc in any yaw: the object itself must be matched.
        if r.fitness < min_fitness or r.object_points < min_object_points:
            failed[name] = (f"registration failed (fitness {r.fitness:.2f}, {r.object_points} points on the "
                            f"object; need {min_fitness} and {min_object_points}): is the object on the stage "
                            "and in view?")
            continue
        views[name], out[name] = view, r
    if refine and len(views) > 1:
        poses = refine_jointly(views, {k: r.pose_robot_camera for k, r in out.items()}, pts, normals)
        for name, T in poses.items():
            # The refined pose is scored as the registered one was, so the file's fitness and rmse are the
            # pose's own; one the refinement pulled off the model (below min_fitness) keeps its registered pose.
            fit = _score(views[name], model, T)
            if fit.fitness >= min_fitness:
                out[name].pose_robot_camera, out[name].fitness, out[name].rmse_m = T, fit.fitness, fit.inlier_rmse
    if failed:
        raise CalibrationFailed(failed, out)
    return out


# ------------------------------------------------------------------------------------------ file

def save(path: str, regs: dict[str, Registration], note: str = "", kept: dict[str, dict] | None = None) -> None:
    """Write the registrations; `kept`: camera -> its entry from a previous file (previous_entries), written
    as it was, for cameras not calibrated this time."""
    cameras = {name: {"pose_robot_camera": np.round(r.pose_robot_camera, 9).tolist(),
                      "fitness": round(r.fitness, 4), "rmse_mm": round(r.rmse_m * 1000, 3),
                      "points": r.points, "object_points": r.object_points,
                      **({"serial": r.serial} if r.serial else {})}
               for name, r in regs.items()}
    cameras.update({name: entry for name, entry in (kept or {}).items() if name not in regs})
    doc = {"created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "note": note, "frame": "robot", "cameras": dict(sorted(cameras.items()))}
    def write(tmp: str) -> None:
        with open(tmp, "w") as f:
            yaml.safe_dump(doc, f, sort_keys=False, default_flow_style=None)
    atomic_write(path, write)   # an interrupted save keeps the previous calibration whole


def is_calibration(path: str) -> bool:
    """Whether `path` reads as a calibration file save() wrote (a mapping with `cameras`)."""
    try:
        with open(path) as f:
            doc = yaml.safe_load(f)
    except (OSError, yaml.YAMLError, UnicodeDecodeError):
        return False
    return isinstance(doc, dict) and isinstance(doc.get("cameras"), dict)


def previous_entries(path: str, names=None) -> dict[str, dict]:
    """The entries of `names` (None: all) in an existing calibration file that hold a valid pose, each marked
    with when it was calibrated ("kept_from"); {} when there is no such file or it does not read."""
    try:
        with open(path) as f:
            doc = yaml.safe_load(f) or {}
        entries = doc.get("cameras") or {}
        out = {}
        for name in (entries if names is None else names):
            entry = entries.get(name)
            T = np.asarray((entry or {}).get("pose_robot_camera"), dtype=np.float64)
            if T.shape == (4, 4) and np.all(np.isfinite(T)):
                out[name] = {**entry, "kept_from": entry.get("kept_from") or str(doc.get("created", "?"))}
        return out
    except (OSError, yaml.YAMLError, AttributeError, TypeError, ValueError):
        return {}


# A camera pose is a rigid transform: a rotation (orthonormal, det +1) and a translation. Rounded to 9
# decimals in the file (save above), a calibrated pose is orthonormal to ~1e-9; 1e-3 only lets a pose
# typed by hand to 4 decimals through. A scaled or sheared "pose" (diag(2, 2, 2, 1)) used to be accepted and
# fused every camera's points to the wrong size.
RIGID_TOLERANCE = 1e-3
# Farther than this from the robot base, a camera is not in this cell: a translation in millimetres (825
# for 0.825) or a typo. Generous: the cell's cameras stand about 1 m from the base (sim.yaml here).
MAX_CAMERA_DISTANCE_M = 5.0


def matrix_problem(value) -> str | None:
    """Why `value` (nested lists or an array) is not a 4x4 matrix of finite numbers, or None."""
    rows = value.tolist() if isinstance(value, np.ndarray) else value
    if (not isinstance(rows, (list, tuple)) or len(rows) != 4
            or not all(isinstance(r, (list, tuple)) and len(r) == 4 for r in rows)
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for r in rows for v in r)):
        return f"it must be 4 rows of 4 numbers, got {value!r}"
    if not np.all(np.isfinite(np.asarray(rows, dtype=np.float64))):
        return f"it holds NaN or infinity: {rows}"
    return None


def pose_problem(value) -> str | None:
    """Why `value` is not a camera's 4x4 rigid pose in metres (a rotation and a translation within
    MAX_CAMERA_DISTANCE_M of the robot base), or None. The fusion service checks the poses it fuses with this
    (services/fusion/service.py); load() checks only matrix_problem, so a file's other entries load as kept."""
    problem = matrix_problem(value)
    if problem:
        return problem
    T = np.asarray(value, dtype=np.float64)
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        return f"its last row must be [0, 0, 0, 1], got {T[3].tolist()}"
    R = T[:3, :3]
    error = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if error > RIGID_TOLERANCE or abs(det - 1.0) > RIGID_TOLERANCE:
        return (f"its rotation is not a rotation (orthonormal with determinant +1, to {RIGID_TOLERANCE:g}): "
                f"R^T R is off the identity by {error:.3g}, det {det:.6g}; a pose is rigid, never scaled, "
                f"sheared or mirrored")
    distance = float(np.linalg.norm(T[:3, 3]))
    if distance > MAX_CAMERA_DISTANCE_M:
        return (f"its camera stands {distance:.3g} m from the robot base, beyond {MAX_CAMERA_DISTANCE_M:g} m: "
                f"a translation in millimetres? (poses are in metres, the robot frame)")
    return None


def load(path: str) -> dict[str, np.ndarray]:
    """camera -> 4x4 pose in the robot frame; a FusionError (a ValueError) naming the file, the camera and
    the key for a file that is not there, does not parse, or is not what save() writes. Fusion's Config
    calls it, so `up --dry-run` refuses such a file before anything starts (services/fusion/service.py)."""
    return {name: np.asarray(entry["pose_robot_camera"], dtype=np.float64)
            for name, entry in _entries(path).items()}


def load_serials(path: str) -> dict[str, str]:
    """camera -> the serial it was calibrated with, for the cameras whose entry records one (files written
    before serials were saved record none); a FusionError as load()'s, or for a serial that is not text."""
    out = {}
    for name, entry in _entries(path).items():
        serial = entry.get("serial")
        if serial is None or serial == "":
            continue
        if not isinstance(serial, str):
            raise FusionError(f"calibration {path}: camera {name!r}: serial must be text (quote it), got "
                              f"{serial!r}")
        out[name] = serial
    return out


def _entries(path: str) -> dict[str, dict]:
    """camera -> its entry, each with a valid 4x4 pose_robot_camera; load()'s refusals."""
    if not os.path.exists(path):
        raise FusionError(f"calibration {path}: no such file (`sculptbot calibrate` writes one)")
    if not os.path.isfile(path):   # a folder; a pipe would be read for ever
        raise FusionError(f"calibration {path} is not a file")
    try:
        with open(path, encoding="utf-8") as f:
            doc = yaml.safe_load(f)
    except (OSError, UnicodeDecodeError) as exc:
        raise FusionError(f"calibration {path} cannot be read: {exc}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        what = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise FusionError(f"calibration {path} is not valid YAML{where}: {what}") from None
    if not isinstance(doc, dict):
        raise FusionError(f"calibration {path} must be a mapping with `cameras:` (as `sculptbot calibrate` "
                          f"writes), got {type(doc).__name__}")
    entries = doc.get("cameras")
    if entries is not None and not isinstance(entries, dict):
        raise FusionError(f"calibration {path}: `cameras` must map each camera's name to its entry, got "
                          f"{type(entries).__name__}")
    valid = {}
    for name, entry in (entries or {}).items():
        if not isinstance(name, str):
            raise FusionError(f"calibration {path}: camera names are text, got {name!r}")
        if not isinstance(entry, dict) or "pose_robot_camera" not in entry:
            raise FusionError(f"calibration {path}: camera {name!r} has no valid 4x4 pose: its entry has no "
                              f"pose_robot_camera")
        problem = matrix_problem(entry["pose_robot_camera"])
        if problem:
            raise FusionError(f"calibration {path}: camera {name!r} has no valid 4x4 pose: pose_robot_camera: "
                              f"{problem}")
        valid[name] = entry
    if not valid:
        raise FusionError(f"calibration {path}: no cameras")
    return valid
