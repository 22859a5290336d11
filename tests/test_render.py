"""The simulated cameras: depth is where the geometry is, the clay is where its particles are, the noise
looks like the model, renders are reproducible, the calibration object shows up where it was placed."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from services.world import render as rd
from services.world import scene as sc


def deproject(depth_mm, K, pose):
    """World points (H, W, 3) of a depth image, with the convention render.py documents."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(float)
    z = depth_mm / 1000.0
    pc = np.stack([(u - K.cx) * z / K.fx, (v - K.cy) * z / K.fy, z], -1)
    return pc @ pose[:3, :3].T + pose[:3, 3]


def rays_world(K, pose):
    v, u = np.mgrid[0:K.height, 0:K.width].astype(float)
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)  # camera z = 1
    return d @ pose[:3, :3].T, pose[:3, 3]


def plane_depth(K, pose, height):
    """Analytic depth (m) of the horizontal plane z = height per pixel, and where the ray meets it."""
    d, o = rays_world(K, pose)
    t = (height - o[2]) / d[..., 2]
    return t, o + t[..., None] * d


def srgb_to_lab_a(rgb):
    """CIE a* of sRGB colours (D65), the channel fusion thresholds (clay: a* < -5)."""
    c = rgb.astype(float) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    x = lin @ np.array([0.4124, 0.3576, 0.1805]) / 0.95047
    y = lin @ np.array([0.2126, 0.7152, 0.0722])
    f = lambda t: np.where(t > (6 / 29) ** 3, np.cbrt(t), t / (3 * (6 / 29) ** 2) + 4 / 29)  # noqa: E731
    return 500 * (f(x) - f(y))


@pytest.fixture(scope="module")
def clay():
    particles, spacing = sc.cylinder_particles(15000, seed=0)
    return sc.SceneState(particles=particles, particle_radius=spacing / 2)


CAMS = sc.default_cameras()


def visible_table(K, pose, margin=0.01):
    """Pixels whose table point the stage cannot hide: the ray's ground track passes the stage by more
    than its radius (plus a margin)."""
    t, p = plane_depth(K, pose, sc.TABLE_Z)
    a, b = pose[:2, 3], p[..., :2]
    ab = b - a
    s = np.clip(((sc.STAGE_CENTER - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    miss = np.linalg.norm(a + s[..., None] * ab - sc.STAGE_CENTER, axis=-1)
    (x0, x1), (y0, y1) = sc.TABLE_XY
    on = (p[..., 0] > x0) & (p[..., 0] < x1) & (p[..., 1] > y0) & (p[..., 1] < y1)
    return (t > 0) & on & (miss > sc.STAGE_RADIUS + margin), t


def stage_top(K, pose, inset=0.006):
    t, p = plane_depth(K, pose, sc.STAGE_TOP)
    return (t > 0) & (np.hypot(*(p[..., :2] - sc.STAGE_CENTER).T).T < sc.STAGE_RADIUS - inset), t


def test_default_cameras_look_at_the_clay_from_four_sides():
    assert [c.name for c in CAMS] == ["cam0", "cam1", "cam2", "cam3"]
    azimuths = []
    for cam in CAMS:
        K, pose = cam.intrinsics, cam.pose_world_camera
        R = pose[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
        offset = pose[:3, 3] - sc.CLAY_CENTER
        assert 0.3 <= np.linalg.norm(offset) <= 0.6
        elevation = np.degrees(np.arcsin(offset[2] / np.linalg.norm(offset)))
        assert 40 <= elevation <= 50
        azimuths.append(np.degrees(np.arctan2(offset[1], offset[0])) % 360)
        pc = (sc.CLAY_CENTER - pose[:3, 3]) @ R  # the clay centre is at the image centre
        assert abs(K.fx * pc[0] / pc[2] + K.cx - K.width / 2) < 3
        assert abs(K.fy * pc[1] / pc[2] + K.cy - K.height / 2) < 3
        assert R[2, 1] < -0.5  # image down is world down: y axis points at the table
        assert (K.width, K.height) == (640, 480) and 600 < K.fx < 630
    gaps = np.diff(sorted(azimuths) + [sorted(azimuths)[0] + 360])
    assert np.all(np.abs(gaps - 90) < 1)


@pytest.mark.parametrize("cam", CAMS[:2], ids=lambda c: c.name)
def test_noise_free_depth_is_the_true_distance_of_table_and_stage(cam):
    K, pose = cam.intrinsics, cam.pose_world_camera
    _, depth = rd.render(sc.SceneState(), cam, seed=0, noise=None)
    for mask, t in (visible_table(K, pose), stage_top(K, pose)):
        assert mask.sum() > 2000
        err = depth[mask] / 1000.0 - t[mask]
        assert np.abs(err).max() <= 0.0005 + 1e-6  # rounding to whole millimetres only


def test_depth_noise_follows_the_z_squared_model():
    cam = CAMS[0]
    K, pose = cam.intrinsics, cam.pose_world_camera
    noise = rd.DEFAULT_NOISE
    stds = []
    for seed in range(3):
        _, depth = rd.render(sc.SceneState(), cam, seed=seed)
        for mask, t in (stage_top(K, pose), visible_table(K, pose)):
            got = mask & (depth > 0)
            err_mm = depth[got] - t[got] * 1000
            assert abs(err_mm.mean()) < 0.15  # unbiased
            model = noise.sigma_at_half_metre * 1000 * (t[got] / 0.5) ** 2
            # The measured spread is the model's plus the 1 mm quantisation's (variance 1/12 mm^2).
            expect = np.sqrt(np.mean(model ** 2) + 1 / 12)
            stds.append((err_mm.std() / expect, np.median(t[got])))
    for ratio, _ in stds:
        assert 0.9 < ratio < 1.1
    near, far = min(z for _, z in stds), max(z for _, z in stds)
    assert far > 1.4 * near  # the two surfaces test the model at clearly different depths


def test_dropout_is_random_sparse_and_concentrated_at_depth_edges(clay):
    cam = CAMS[0]
    _, ideal = rd.render(clay, cam, seed=0, noise=None)
    _, depth = rd.render(clay, cam, seed=0)
    seen = ideal > 0
    lost = seen & (depth == 0)
    edge = rd._edge_band(np.where(seen, ideal / 1000.0, 1e3), rd.DEFAULT_NOISE.edge_jump)
    frac_edge = lost[edge & seen].mean()
    frac_flat = lost[seen & ~edge].mean()
    assert frac_edge > 0.7  # the model drops 80 % there
    assert 0.005 < frac_flat < 0.06  # the random dropout plus a few invalid blobs and grazing pixels
    assert (edge & seen).sum() > 200  # the clay and the stage have silhouettes


def test_same_seed_same_images_other_seed_other_noise(clay):
    a = rd.render(clay, CAMS[1], seed=7)
    b = rd.render(clay, CAMS[1], seed=7)
    c = rd.render(clay, CAMS[1], seed=8)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[1], c[1])
    assert a[0].dtype == np.uint8 and a[0].shape == (480, 640, 3)
    assert a[1].dtype == np.uint16 and a[1].shape == (480, 640)


def test_clay_pixels_found_by_colour_deproject_onto_the_particles(clay):
    tree = cKDTree(clay.particles)
    for cam in CAMS:
        K, pose = cam.intrinsics, cam.pose_world_camera
        color, depth = rd.render(clay, cam, seed=0, noise=None)
        mask = (srgb_to_lab_a(color) < -5) & (depth > 0)
        label = rd.render_layers(clay, K, pose).label == rd.CLAY
        assert mask.sum() > 3000
        assert (mask & label).sum() / mask.sum() > 0.999  # nothing else is that green
        assert (mask & label).sum() / label.sum() > 0.99  # and all of the clay is
        points = deproject(depth, K, pose)[mask]
        dist, _ = tree.query(points)
        assert dist.mean() < 0.002, cam.name
        assert np.percentile(dist, 99) < 0.003, cam.name
        # The other surfaces are clearly not green.
        assert np.all(srgb_to_lab_a(color[~label & (depth > 0)]) > 0)


def test_clay_surface_covers_the_whole_cylinder_top(clay):
    """The spheres close the surface: the clay top deprojects onto the top plane without holes."""
    cam = CAMS[2]
    K, pose = cam.intrinsics, cam.pose_world_camera
    _, depth = rd.render(clay, cam, seed=0, noise=None)
    top = sc.STAGE_TOP + sc.CLAY_HEIGHT
    t, p = plane_depth(K, pose, top)
    inside = np.hypot(*(p[..., :2] - sc.STAGE_CENTER).T).T < sc.CLAY_RADIUS - 0.006
    assert inside.sum() > 1500
    err = depth[inside] / 1000.0 - t[inside]
    assert np.all(depth[inside] > 0)
    assert np.abs(err).mean() < 0.0015  # spheres stand a little proud of the outer particle centres


def test_calibration_object_is_visible_where_it_was_placed():
    pose_obj = sc.calibration_object_pose()
    placed = sc.SceneState(calibration_pose=pose_obj)
    model, _ = sc.calibration_object_points(6000)
    tree = cKDTree(model @ pose_obj[:3, :3].T + pose_obj[:3, 3])
    for cam in CAMS:
        K, pose = cam.intrinsics, cam.pose_world_camera
        _, before = rd.render(sc.SceneState(), cam, seed=0, noise=None)
        color, after = rd.render(placed, cam, seed=0, noise=None)
        changed = (after > 0) & (after.astype(int) < before.astype(int) - 3)
        assert changed.sum() > 1500, cam.name
        points = deproject(after, K, pose)[changed]
        dist, _ = tree.query(points)
        assert np.median(dist) < 0.0008 and np.percentile(dist, 95) < 0.002, cam.name
        assert np.all(srgb_to_lab_a(color[changed]) > -5)  # never mistaken for clay


def test_calibration_model_points_are_on_the_outer_surface_and_not_symmetric():
    import open3d as o3d
    points, normals = sc.calibration_object_points(4000, seed=1)
    assert points.shape == (4000, 3) and normals.shape == (4000, 3)
    assert np.all(points[:, 2] > 1e-4)  # no bottom face
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(sc.calibration_object_mesh()))
    gap = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert gap.max() < 1e-5
    # No point on a face where parts touch: 1 mm out along the normal is outside every part.
    probe = points + 0.001 * normals
    inside = np.zeros(len(probe), bool)
    for lo, hi in sc.CALIB_BOXES:
        inside |= np.all((probe > np.add(lo, 5e-4)) & (probe < np.add(hi, -5e-4)), axis=1)
    (cx, cy), r, z0, z1 = sc.CALIB_POST
    inside |= (np.hypot(probe[:, 0] - cx, probe[:, 1] - cy) < r - 5e-4) & (probe[:, 2] > z0 + 5e-4) & (
        probe[:, 2] < z1 - 5e-4)
    assert not inside.any()
    extent = points.max(0) - points.min(0)
    assert 0.05 <= extent.max() <= 0.08
    tree = cKDTree(points)
    for flip in (np.diag([-1, 1, 1]), np.diag([1, -1, 1]), np.diag([-1, -1, 1])):  # mirrors, 180 deg turn
        d, _ = tree.query(points @ flip.T)
        assert (d > 0.002).mean() > 0.3  # a large part of the surface lands where there is none


def test_extra_meshes_occlude_the_clay_at_their_true_distance(clay):
    """Moving parts (gripper fingers) come as extra meshes: drawn in front of the clay where nearer."""
    import open3d as o3d
    cam = CAMS[0]
    K, pose = cam.intrinsics, cam.pose_world_camera
    # A 1 cm thick plate facing the camera, halfway between it and the clay.
    centre = (pose[:3, 3] + sc.CLAY_CENTER) / 2
    plate = o3d.geometry.TriangleMesh.create_box(0.04, 0.04, 0.01).translate((-0.02, -0.02, -0.005))
    R_plate = pose[:3, :3]  # plate z along the optical axis
    plate = plate.rotate(R_plate, center=(0, 0, 0)).translate(centre)
    state = sc.SceneState(particles=clay.particles, particle_radius=clay.particle_radius,
                          extra_meshes=((plate, (200, 40, 40)),))
    _, depth = rd.render(state, cam, seed=0, noise=None)
    labels = rd.render_layers(state, K, pose).label
    centre_px = (K.height // 2, K.width // 2)
    assert labels[centre_px] == rd.EXTRA
    expected = (centre - pose[:3, 3]) @ pose[:3, 2] - 0.005  # the plate's near face, along the axis
    assert abs(depth[centre_px] / 1000 - expected) <= 0.0006
    assert (labels == rd.CLAY).sum() < (rd.render_layers(clay, K, pose).label == rd.CLAY).sum() / 2
