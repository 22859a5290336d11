"""The planner: samplers, the planner registry, the target library, the planner service (in the Harness,
with a fake model behind "model/score") and its command-line swap."""
from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from scipy.spatial import ConvexHull, cKDTree

from sculptbot.interfaces import ErrorReply, PlannerChoice, PlanReply, PlanRequest, ScoreReply
from sculptbot.runtime.service import Harness
from services.planner import samplers, targets
from services.planner.planners import GROUP, Searched, installed_planners, load_planner
from services.planner.service import PlannerService
from tests.test_recorder import wait_live

LOW, HIGH = samplers.ACTION_LOW, samplers.ACTION_HIGH
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cylinder(n=2048, seed=0):
    """The start cylinder's surface (sides and caps), robot frame."""
    rng = np.random.default_rng(seed)
    th = rng.uniform(0, 2 * np.pi, n)
    r = np.where(rng.random(n) < 0.6, 0.03, 0.03 * np.sqrt(rng.random(n)))
    z = np.where(r == 0.03, 0.2275 + 0.025 * rng.random(n), 0.2275 + 0.025 * (rng.random(n) < 0.5))
    return np.column_stack([0.6 + r * np.cos(th), r * np.sin(th), z]).astype(np.float32)


def pinched(state, x_max=0.615):
    """The state with everything beyond x_max pushed back to it: the shapes differ only at +x."""
    t = state.copy()
    t[t[:, 0] > x_max, 0] = x_max
    return t


# ---------------------------------------------------------------------------------------- samplers

SAMPLERS = {
    "geometric": lambda s, t, rng: samplers.geometric(s, t, rng, 35),
    "geometric-code": lambda s, t, rng: samplers.geometric_code(s, t, rng, 35),
    "random": lambda s, t, rng: samplers.random_shooting(rng, 2500),
    "rim": lambda s, t, rng: samplers.rim(s, rng, 35),
    "extent": lambda s, t, rng: samplers.extent(s, t, rng, 35),
    "widths": lambda s, t, rng: samplers.widths(s, t, rng, 35),
}


@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_samplers_are_deterministic_per_seed_and_in_range(name):
    state = cylinder()
    target = pinched(state)
    a = SAMPLERS[name](state, target, np.random.default_rng(3))
    b = SAMPLERS[name](state, target, np.random.default_rng(3))
    c = SAMPLERS[name](state, target, np.random.default_rng(4))
    assert a.shape == (35 if name != "random" else 2500, 5)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(a >= LOW) and np.all(a <= HIGH) and np.all(a[:, 3] < 90.0)


def test_clip_wraps_yaw_and_clips_every_dimension():
    a = samplers.clip_actions([[0.7, -0.1, 0.1, 135.0, 0.2], [0.5, 0.1, 0.3, -90.0, 0.0]])
    np.testing.assert_allclose(a, [[0.63, -0.035, 0.19, -45.0, 0.05], [0.55, 0.035, 0.25, -90.0, 0.005]])


@pytest.mark.parametrize("fn", [samplers.geometric, samplers.geometric_code])
def test_geometric_samplers_grasp_where_the_shapes_differ(fn):
    """Target = state pinched at +x: most grasps land there, closing along x (rz near 0)."""
    state = cylinder()
    a = fn(state, pinched(state, 0.61), np.random.default_rng(2), 200)
    near = a[:, 0] > 0.605
    assert near.mean() > (state[:, 0] > 0.605).mean() + 0.12
    assert np.median(np.abs(a[near, 3])) < 30.0


def test_rim_sampler_grasps_on_the_outline_and_half_along_it():
    """On the 3 cm cylinder every grasp centre lies 1-3 cm from its axis (outline minus up to RIM_DEPTH);
    half close along the rim (yaw perpendicular to the radial direction); on a clay moved +1 cm in x the
    grasps follow it."""
    state = cylinder()
    for shift in (0.0, 0.01):
        moved = state + np.float32([shift, 0, 0])
        a = samplers.rim(moved, np.random.default_rng(5), 2000)
        centre = moved[:, :2].astype(np.float64).mean(0)
        rel = a[:, :2] - centre
        r = np.hypot(rel[:, 0], rel[:, 1])
        inside = a[:, 0] < HIGH[0] - 1e-9          # the x range ends at 0.63: a moved clay's far rim is clipped
        assert np.all(r[inside] > 0.03 - samplers.RIM_DEPTH - 1e-3) and np.all(r[inside] < 0.03 + 1e-3)
        radial = np.degrees(np.arctan2(rel[:, 1], rel[:, 0]))
        off = np.abs(samplers.wrap_deg(a[:, 3] - radial - 90.0))
        assert 0.45 < (off[inside] < 0.01).mean() < 0.6
        assert np.all(a >= LOW) and np.all(a <= HIGH)


def test_extent_sampler_squeezes_the_clay_to_the_targets_width():
    """From the 6 cm cylinder toward the 4.9 cm square: every grasp closes at the stage, across the clay's
    middle (the draws scatter by 2-3 mm), along a direction where the square is narrower than the clay
    (within about 15 degrees of a side; across its 6.9 cm diagonals it is wider, so never there), most
    near a side, to about the square's width. Toward the X, whose arms make it wider than the clay in every
    direction, there is nothing to squeeze to: the draws are random shooting's, most of them commanded below
    the stage (z from 0.19 m)."""
    state = cylinder()
    a = samplers.extent(state, targets.load_target("square"), np.random.default_rng(0), 500)
    assert np.all(a[:, 2] <= targets.STAGE_TOP + 0.0071)
    assert np.percentile(np.hypot(a[:, 0] - 0.6, a[:, 1]), 90) < 0.01
    off_side = np.abs((a[:, 3] + 45.0) % 90.0 - 45.0)
    assert off_side.max() < 17.0 and np.median(off_side) < 10.0
    square_on = off_side < 3.0
    assert square_on.sum() > 20 and np.all(np.abs(a[square_on, 4] - 0.048) < 0.006)
    wide = samplers.extent(state, targets.load_target("X"), np.random.default_rng(0), 500)
    assert (wide[:, 2] < targets.STAGE_TOP).mean() > 0.4 and np.all(wide >= LOW) and np.all(wide <= HIGH)


def bar(widths, n=2048, seed=0):
    """A 2.5 cm tall bar along x on the stage, 6 cm long: its two halves (x below / above the stage centre)
    `widths` (m) across, in y."""
    rng = np.random.default_rng(seed)
    p = rng.uniform([0.57, -0.5, 0.2275], [0.63, 0.5, 0.2525], (n, 3))
    p[:, 1] *= np.where(p[:, 0] < 0.6, widths[0], widths[1])
    return p.astype(np.float32)


def test_widths_sampler_pinches_the_clay_to_the_targets_width_where_it_grasps():
    """From the 6 cm cylinder toward a bar 1.6 cm wide on one half and 3 cm on the other: grasps closing
    across the bar (yaw within 5 degrees of 90) at full height close to that half's width, x 0.9-1.05 (a tilted line
    crosses a little more), centred on the bar's axis; hardly any closes along the bar's 6 cm length,
    which the 6 cm clay already matches. Toward a target wider than the clay everywhere, random
    shooting's draws."""
    state = cylinder()
    a = samplers.widths(state, bar((0.016, 0.030)), np.random.default_rng(0), 1000)
    assert np.all(a >= LOW) and np.all(a <= HIGH)
    assert (np.abs(a[:, 3]) < 10.0).mean() < 0.05 and np.abs(a[:, 3]).mean() > 50.0
    across = (np.abs(np.abs(a[:, 3]) - 90.0) < 5.0) & (a[:, 2] < targets.STAGE_TOP + 0.0071)  # full height
    narrow, wide = across & (a[:, 0] < 0.595), across & (a[:, 0] > 0.605)
    assert narrow.sum() > 5 and wide.sum() > 5
    assert np.all((a[narrow, 4] > 0.9 * 0.016 - 0.001) & (a[narrow, 4] < 1.05 * 0.016 + 0.0005))
    assert np.all((a[wide, 4] > 0.9 * 0.030 - 0.001) & (a[wide, 4] < 1.05 * 0.030 + 0.0005))
    assert np.all(np.abs(a[across, 1]) < 0.005)
    big = samplers.widths(state, cylinder() * np.float32([1.5, 1.5, 1]) - np.float32([0.3, 0, 0]),
                          np.random.default_rng(0), 200)
    assert (big[:, 2] < targets.STAGE_TOP).mean() > 0.4 and np.all(big >= LOW) and np.all(big <= HIGH)
    assert abs(big[:, 4].mean() - (LOW[4] + HIGH[4]) / 2) < 0.004       # uniform d, not a target's widths


def test_geometric_sampler_follows_algorithm_1_on_a_shifted_target():
    """Target = state moved +5 mm in y: every pair's delta is (0, 5 mm, 0), so rz = atan2(5, 0) = 90 deg,
    wrapped to -90; the grasp sits half a finger width (9 mm) from its state cluster toward +y; d = 1/2 |4 mm|
    clipped up to 5 mm. The code variant grasps at the cluster centre, rz in degrees once (not 5156 deg)."""
    state = cylinder()
    target = state + np.float32([0, 0.005, 0])
    seed = samplers._seed(np.random.default_rng(1))
    centres, _ = samplers.kmeans(state, 45, seed)
    for fn, offset in ((samplers.geometric, 0.009), (samplers.geometric_code, 0.0)):
        a = fn(state, target, np.random.default_rng(1), 40)
        np.testing.assert_allclose(a[:, 3], -90.0)
        np.testing.assert_allclose(a[:, 4], 0.005, atol=1e-6)
        want = centres + [0, offset, 0]
        dist = np.linalg.norm(a[:, None, :3] - np.clip(want, LOW[:3], HIGH[:3])[None], axis=-1).min(axis=1)
        assert dist.max() < 1e-4


# ---------------------------------------------------------------------------------------- registry

def test_registry_finds_the_builtins_through_entry_points():
    from importlib.metadata import entry_points
    assert {"geometric", "geometric-code", "random", "oracle"} <= {ep.name for ep in entry_points(group=GROUP)}
    assert {"geometric", "geometric-code", "random", "oracle"} <= set(installed_planners())
    assert load_planner("random").resolve_options(None)["samples"] == 2500
    assert load_planner("geometric").resolve_options({"samples": 10}) == {
        "samples": 10, "clusters": 45, "ee_width": 0.018, "z_reading": "cluster", "d_reading": "half-distance"}


def test_geometric_readings_change_only_z_and_d():
    from services.planner.targets import make_target
    state, target = make_target("cylinder"), make_target("X")
    literal, hand, ranges = (load_planner(n) for n in ("geometric", "geometric-hand", "geometric-ranges"))
    a = literal.propose(state, target, np.random.default_rng(3), literal.resolve_options(None))
    b = hand.propose(state, target, np.random.default_rng(3), hand.resolve_options(None))
    c = ranges.propose(state, target, np.random.default_rng(3), ranges.resolve_options(None))
    np.testing.assert_array_equal(a[:, [0, 1, 3, 4]], b[:, [0, 1, 3, 4]])
    np.testing.assert_allclose(b[:, 2], np.maximum(a[:, 2] - 0.035, 0.19))       # the hand frame, clipped
    np.testing.assert_array_equal(a[:, [0, 1, 3]], c[:, [0, 1, 3]])
    assert c[:, 4].std() > 0.005 and np.all((c[:, 2] >= 0.19) & (c[:, 2] <= 0.25))
    with pytest.raises(ValueError, match="z_reading"):
        literal.resolve_options({"z_reading": "sideways"})


def test_registry_rejects_unknown_names_and_options():
    with pytest.raises(KeyError, match="installed planners: .*geometric.*oracle.*random"):
        load_planner("no-such-planner")
    with pytest.raises(ValueError, match="unknown options"):
        load_planner("random").resolve_options({"clusters": 3})
    with pytest.raises(ValueError, match="samples must be"):
        load_planner("random").resolve_options({"samples": 0})


# ---------------------------------------------------------------------------------------- targets

def footprint_volume(pts, cell=0.001):
    """Area of the points' xy projection (rasterised, closed, filled) times their height: for prisms."""
    from scipy import ndimage
    ij = np.floor((pts[:, :2] - pts[:, :2].min(0)) / cell).astype(int) + 3
    grid = np.zeros(ij.max(0) + 4, bool)
    grid[ij[:, 0], ij[:, 1]] = True
    grid = ndimage.binary_fill_holes(ndimage.binary_closing(grid, np.ones((5, 5)), border_value=0))
    return grid.sum() * cell * cell * np.ptp(pts[:, 2])


@pytest.mark.parametrize("name", targets.NAMES)
def test_targets_are_2048_points_on_the_stage_and_volume_matched(name):
    pts = targets.load_target(name)
    assert pts.shape == (2048, 3) and pts.dtype == np.float32
    assert len(np.unique(pts, axis=0)) == 2048
    assert abs(pts[:, 2].min() - 0.2275) < 1e-4                 # stands on the stage
    assert (np.abs(pts[:, 2] - 0.2275) < 1e-4).sum() > 50       # the bottom face is there
    np.testing.assert_allclose(pts[:, :2].mean(0), [0.6, 0.0], atol=0.006)
    volume = footprint_volume(pts) if name in ("X", "T") else ConvexHull(pts).volume
    assert abs(volume / targets.START_VOLUME - 1) < 0.10, volume


def test_stored_library_is_what_the_generator_makes():
    np.testing.assert_array_equal(targets.make_target("pyramid"), targets.load_target("pyramid"))


def test_unseen_targets_are_the_start_clays_volume_and_what_their_script_makes(tmp_path):
    """reports/unseen's user-file targets (scripts/unseen_targets.py): each solid holds the start clay's
    volume, and the committed files are what the script writes."""
    from scripts.unseen_targets import main, shapes
    for name, (kind, poly, h) in shapes().items():
        assert kind == "prism" and abs(targets.polygon_area_centroid(poly)[0] * h / targets.START_VOLUME - 1) < 1e-6
    main(str(tmp_path))
    for name in shapes():
        made = targets.load_target(str(tmp_path / f"{name}.npy"))
        assert made.shape == (2048, 3) and abs(made[:, 2].min() - 0.2275) < 1e-4, name
        np.testing.assert_array_equal(made, targets.load_target(os.path.join(REPO, "reports", "unseen", "targets", f"{name}.npy")))


def test_load_target_reads_user_files_and_explains_bad_ones(tmp_path):
    good = tmp_path / "mine.npy"
    np.save(good, cylinder().astype(np.float64))
    assert targets.load_target(str(good)).shape == (2048, 3)
    np.save(tmp_path / "flat.npy", np.zeros((100, 2)))
    np.save(tmp_path / "mm.npy", cylinder() * 1000)
    np.save(tmp_path / "few.npy", cylinder()[:10])
    (tmp_path / "x.txt").write_text("1 2 3")
    (tmp_path / "junk.ply").write_text("not a ply")
    pts = cylinder()
    with open(tmp_path / "mine.ply", "w") as fh:
        fh.write(f"ply\nformat ascii 1.0\nelement vertex {len(pts)}\nproperty float x\nproperty float y\n"
                 "property float z\nend_header\n")
        np.savetxt(fh, pts)
    np.testing.assert_allclose(targets.load_target(str(tmp_path / "mine.ply")), pts, atol=1e-6)
    import open3d as o3d
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    for name in ("mine.pcd", "mine.xyz", "OTHER.PLY"):   # what else a scanner writes, any case
        assert o3d.io.write_point_cloud(str(tmp_path / name), cloud)
        np.testing.assert_allclose(targets.load_target(str(tmp_path / name)), pts, atol=1e-5, err_msg=name)
    holes = np.vstack([pts, np.full((5, 3), np.nan)])   # an organised scan: NaN where the sensor saw nothing
    assert o3d.io.write_point_cloud(str(tmp_path / "scan.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(holes)))
    np.testing.assert_allclose(targets.load_target(str(tmp_path / "scan.pcd")), pts, atol=1e-5)
    centre = np.array([0.6, 0.0, 0.0])
    np.save(tmp_path / "wide.npy", (pts - centre) * [30, 30, 1] + centre)   # scaled wrong: 1.8 m across
    np.save(tmp_path / "sunk.npy", pts - [0, 0, 0.02])                     # most of it below the stage top
    np.save(tmp_path / "dot.npy", np.repeat(pts[:1], 100, axis=0))          # one point, 100 times
    np.save(tmp_path / "complex.npy", pts.astype(np.complex64))
    for bad, match in (("flat.npy", r"\(N, 3\)"), ("mm.npy", r"metres expected \(millimetres\? divide by 1000\)"),
                       ("few.npy", "at least 64"), ("wide.npy", "more than 6 cm from the stage centre"),
                       ("sunk.npy", "below the stage top"), ("dot.npy", "span 0.0 mm"), ("complex.npy", "real numeric"),
                       ("x.txt", "expected a .npy array, a point cloud"), ("junk.ply", "no points could be read"),
                       ("missing.npy", "neither a library target")):
        with pytest.raises(ValueError, match=match):
            targets.load_target(str(tmp_path / bad))


def _box_mesh(height=0.0196):
    """A 6 cm square block of the clay's volume on the stage, as an open3d mesh (8 vertices, 12 faces)."""
    import open3d as o3d
    side = 0.06 * np.sqrt(0.0196 / height)
    return o3d.geometry.TriangleMesh.create_box(side, side, height).translate((0.6 - side / 2, -side / 2, 0.2275))


def test_a_mesh_target_is_its_surface_sampled_evenly(tmp_path):
    """A mesh's vertices are no sample of its surface (a box has 8, a UV sphere's bunch at its poles)."""
    import open3d as o3d
    for name in ("box.ply", "box.obj", "box.stl"):
        mesh = _box_mesh()
        mesh.compute_triangle_normals()   # STL needs them
        assert o3d.io.write_triangle_mesh(str(tmp_path / name), mesh)
        pts = targets.load_target(str(tmp_path / name))
        assert pts.shape == (2048, 3), name
        np.testing.assert_allclose(pts.min(0), [0.57, -0.03, 0.2275], atol=2e-3, err_msg=name)
        np.testing.assert_allclose(pts.max(0), [0.63, 0.03, 0.2471], atol=2e-3, err_msg=name)
        assert (np.abs(pts[:, 2] - 0.2275) < 1e-6).sum() > 300, name   # the base face is sampled too
    (tmp_path / "empty.obj").write_text("# no faces\nv 0.6 0 0.23\n")
    with pytest.raises(ValueError, match="1 vertices and no faces: a mesh target needs its faces"):
        targets.load_target(str(tmp_path / "empty.obj"))


def test_user_targets_that_no_sculpture_can_match_are_refused_by_name(tmp_path, caplog):
    pts = cylinder()
    base = np.array([0.6, 0.0, 0.2275])
    cases = {
        "floating.npy": (pts + [0, 0, 0.10], "base is at z = 0.3275, 100 mm above the stage top"),
        "tall.npy": ((pts - base) * [1, 1, 5] + base, r"holds about 5.0. x the clay.s volume \(71 cm\^3"),
        "tiny.npy": ((pts - base) * 0.3 + base, "holds about 0.0. x the clay's"),
        "flat.npy": (np.column_stack([pts[:, :2], np.full(len(pts), 0.2275)]), "holds about 0.00 x"),
        "dups.npy": (np.repeat(pts[:40], 50, axis=0), "40 distinct points; at least 64 needed"),
        "cm.npy": (pts * 100, r"centimetres\? divide by 100"),
        "moved.npy": (pts + [0.05, 0, 0], "moved 5.0 cm off the stage centre"),
    }
    for name, (cloud, _) in cases.items():
        np.save(tmp_path / name, cloud)
    with open(tmp_path / "archive.npy", "wb") as fh:   # an .npz renamed (numpy.savez adds .npz to a path)
        np.savez(fh, a=pts)
    np.save(tmp_path / "objects.npy", np.array([{"x": 1}], dtype=object))
    (tmp_path / "folder.npy").mkdir()
    cases.update({"archive.npy": (None, "an .npz archive"), "objects.npy": (None, "holds Python objects"),
                  "folder.npy": (None, "is a folder")})
    for name, (_, match) in cases.items():
        with pytest.raises(ValueError, match=match):
            targets.load_target(str(tmp_path / name))
    np.save(tmp_path / "wide.npy", (pts - base) * [1.25, 1.25, 1] + base)   # 1.56 x the volume: a warning
    np.save(tmp_path / "sparse.npy", pts[:300])                            # sculpted, measured coarser
    with caplog.at_level("WARNING"):
        assert targets.load_target(str(tmp_path / "wide.npy")).shape == (2048, 3)
        assert targets.load_target(str(tmp_path / "sparse.npy")).shape == (300, 3)
    assert "holds about 1.5" in caplog.text and "scale it by 0.8" in caplog.text and "300 distinct points, fewer than 1024" in caplog.text


def test_text_point_files_are_read_whole_or_refused_at_the_bad_line(tmp_path, caplog):
    pts = cylinder().astype(np.float64)
    with open(tmp_path / "scan.pts", "w") as fh:   # count line, then x y z intensity r g b
        fh.write(f"{len(pts)}\n")
        np.savetxt(fh, np.column_stack([pts, np.full((len(pts), 4), 7)]), fmt="%.7f")
    np.testing.assert_allclose(targets.load_target(str(tmp_path / "scan.pts")), pts, atol=1e-6)
    lines = [" ".join(f"{v:.7f}" for v in p) for p in pts]
    lines[5] = "hello world foo"
    (tmp_path / "mixed.xyz").write_text("\n".join(lines))
    with pytest.raises(ValueError, match="line 6 is not x y z numbers: 'hello world foo'"):
        targets.load_target(str(tmp_path / "mixed.xyz"))
    lines[5] = "nan nan nan"
    (tmp_path / "holes.xyz").write_text("\n".join(lines))
    with caplog.at_level("WARNING"):
        assert len(targets.load_target(str(tmp_path / "holes.xyz"))) == len(pts) - 1
    assert "left out 1 of its 2048 points, which are NaN or inf" in caplog.text


def test_a_dense_user_target_is_thinned_evenly_to_the_librarys_2048(tmp_path):
    dense = np.vstack([cylinder(20_000, seed=s) for s in range(3)])   # 60,000 points
    np.save(tmp_path / "dense.npy", dense)
    pts = targets.load_target(str(tmp_path / "dense.npy"))
    assert pts.shape == (2048, 3) and len(np.unique(pts, axis=0)) == 2048
    np.testing.assert_array_equal(pts, targets.load_target(str(tmp_path / "dense.npy")))   # deterministic
    # evenly spread: no point's nearest neighbour is much farther than the typical spacing
    spacing = cKDTree(pts).query(pts, k=2)[0][:, 1]
    assert spacing.max() < 2.5 * np.median(spacing)


# ---------------------------------------------------------------------------------------- service

def chamfer(a, b):
    """Squared NN distances, mean each way, summed, in the scaled frame (the model service's variant)."""
    a, b = (a - [0.6, 0, 0.24]) * 10, (b - [0.6, 0, 0.24]) * 10
    return float((cKDTree(b).query(a)[0] ** 2).mean() + (cKDTree(a).query(b)[0] ** 2).mean())


class FakeModel:
    """Stands in for "model/score": a grasp snaps the points within 1 cm (xy) of its position onto their
    nearest target points; the CD of that next state to the target is the action's score."""

    def __init__(self):
        self.calls = []

    def __call__(self, req):
        self.calls.append(req)
        state, target = np.asarray(req.state, np.float64), np.asarray(req.target, np.float64)
        nearest = target[cKDTree(target).query(state)[1]]
        cd = []
        for a in req.actions:
            nxt = state.copy()
            hit = np.linalg.norm(state[:, :2] - a[:2], axis=1) < 0.01
            nxt[hit] = nearest[hit]
            cd.append(chamfer(nxt, target))
        cd = np.array(cd)
        return ScoreReply(cd=cd, best=int(np.argmin(cd)), best_cd=float(cd.min()),
                          current_cd=chamfer(state, target), points=req.points)


    def snapped(self, state, target, actions):
        nearest = target[cKDTree(target).query(state)[1]]
        out = np.repeat(state[None], len(actions), axis=0)
        for i, a in enumerate(actions):
            hit = np.linalg.norm(state[:, :2] - a[:2], axis=1) < 0.01
            out[i][hit] = nearest[hit]
        return out


def harness(config=None, model=None):
    model = model or FakeModel()
    return Harness(PlannerService(PlannerService.Config(**(config or {}))), {"model/score": model}), model


def plan(h, state, target, step=0, seed=0):
    return h.query("plan", PlanRequest(state=state, target=target, step=step, seed=seed))


def test_service_plans_the_best_candidate_toward_the_target():
    h, model = harness()
    state = cylinder()
    reply = plan(h, state, pinched(state))
    assert isinstance(reply, PlanReply), reply
    assert reply.planner == "geometric" and reply.candidates == 35 and reply.options["samples"] == 35
    scored = model.calls[0]
    assert scored.actions.shape == (35, 5)
    cd = model(scored).cd
    np.testing.assert_array_equal(reply.action, scored.actions[int(np.argmin(cd))])
    assert reply.predicted_cd == pytest.approx(cd.min()) and reply.predicted_cd < reply.current_cd
    assert not reply.stop and reply.reason == ""
    assert reply.action[0] > 0.6                                   # the pinch is at +x
    assert "chamfer" in reply.variant and "scaled" in reply.frame
    again, _ = harness()
    np.testing.assert_array_equal(plan(again, state, pinched(state)).action, reply.action)   # replayable


def test_cem_rim_sends_its_views_and_height_weight_to_the_model():
    """cem-rim's options reach the model: every ScoreRequest carries z_weight, the re-scoring the turned
    views, and a string or overflowing option is refused with the old planner kept."""
    h, model = harness({"planner": "cem-rim", "options": {"samples": 40, "initial": 40, "iterations": 0, "rim": 20,
                                                           "rerank": 5, "views": 3, "z_weight": 0.3}})
    reply = plan(h, cylinder(), pinched(cylinder()))
    assert isinstance(reply, PlanReply), reply
    assert [len(c.actions) for c in model.calls] == [40, 5]
    assert all(c.z_weight == pytest.approx(0.3) for c in model.calls)
    assert model.calls[0].views is None and list(model.calls[1].views) == [90.0, 180.0, 270.0]
    for bad, why in (({"z_weight": "heavy"}, "z_weight must be a finite number, got 'heavy'"),
                     ({"rim": float("inf")}, "rim must be a finite number, got inf"),
                     ({"views": 17}, "views must be in 1..16, got 17")):
        h.send("use", PlannerChoice(planner="cem-rim", options=bad))
        assert "refused" in h.service.rejected and h.service.options["z_weight"] == 0.3, bad
        assert why in h.service.rejected, h.service.rejected


def test_cem_rim_outline_band_picks_the_best_silhouette_among_equal_cds():
    """outline_band: the re-scored candidates within that fraction of the best CD count as equals, and the one
    whose predicted cloud (model/predict) overlaps the target's silhouette most is replied; the stop decision
    is the best CD's, and a step that stops predicts nothing. Band 0 replies the best CD."""
    from sculptbot.interfaces import PredictReply
    from sculptbot.interfaces.shape_metrics import silhouette, silhouette_iou
    state, target = cylinder(), targets.load_target("T")
    model = FakeModel()

    predicted = []

    def predict(req):
        predicted.append(len(req.actions))
        clouds = model.snapped(np.asarray(req.state, np.float64), target, req.actions).astype(np.float32)
        return PredictReply(clouds=clouds, centroids=np.zeros((len(clouds), 64, 3), np.float32))

    opts = {"samples": 60, "initial": 60, "iterations": 0, "rim": 40, "rerank": 12, "views": 1}
    replies = {}
    for band in (0.0, 1.0):
        model.calls = []
        h = Harness(PlannerService(PlannerService.Config(planner="cem-rim", options={**opts, "outline_band": band})),
                    {"model/score": model, "model/predict": predict})
        replies[band] = plan(h, state, target)
        assert isinstance(replies[band], PlanReply), replies[band]
    rescored = model.calls[-1]
    cd = model(rescored).cd
    assert replies[0.0].predicted_cd == pytest.approx(cd.min())
    band = cd <= min(2 * cd.min(), chamfer(state, target) * 0.99)       # 1 % stop margin, the best passes
    iou = np.array([silhouette_iou(silhouette(c), silhouette(target))
                    for c in model.snapped(state.astype(np.float64), target, rescored.actions[band])])
    chosen = rescored.actions[band][int(np.argmax(iou))]
    np.testing.assert_array_equal(replies[1.0].action, chosen)
    assert not np.array_equal(replies[1.0].action, replies[0.0].action)   # the band changed the pick here
    assert replies[1.0].stop == replies[0.0].stop is False and predicted == [int(band.sum())]
    home = plan(h, state, state)                   # a step that stops asks for no predicted clouds
    assert home.stop and predicted == [int(band.sum())]
    with pytest.raises(ValueError, match="outline_band must be in"):
        load_planner("cem-rim").resolve_options({"outline_band": 2})


def test_candidates_depend_on_request_seed_and_step_only():
    h, model = harness({"planner": "random", "samples": 20})
    state = cylinder()
    target = pinched(state)
    for seed, step in ((0, 0), (0, 0), (1, 0), (0, 1)):
        plan(h, state, target, step, seed)
    acts = [c.actions for c in model.calls]
    np.testing.assert_array_equal(acts[0], acts[1])
    assert not np.array_equal(acts[0], acts[2]) and not np.array_equal(acts[0], acts[3])


def test_stop_rules():
    h, model = harness({"max_grasps": 3, "samples": 8})
    state = cylinder()
    same = plan(h, state, state)                # nothing can improve on the target itself
    assert same.stop and same.reason == "no_improvement" and same.candidates == 8
    calls = len(model.calls)
    done = plan(h, state, pinched(state), step=3)
    assert done.stop and done.reason == "max_grasps" and done.candidates == 0 and np.isnan(done.action).all()
    assert len(model.calls) == calls           # nothing scored
    strict, _ = harness({"min_improvement": 1.0})
    assert plan(strict, state, pinched(state)).reason == "no_improvement"


def test_live_swap_through_the_input_keeps_the_old_planner_on_bad_choices():
    h, model = harness()
    state = cylinder()
    target = pinched(state)
    h.send("use", PlannerChoice(planner="random", options={"samples": 50}))
    reply = plan(h, state, target)
    assert reply.planner == "random" and reply.candidates == 50 and model.calls[-1].actions.shape == (50, 5)
    assert h.service.health()[1]["planner"] == "random"
    h.send("use", PlannerChoice(planner="no-such-planner"))
    h.send("use", PlannerChoice(planner="geometric", options={"bogus": 1}))
    details = h.service.health()[1]
    assert details["planner"] == "random" and "bogus" in details["rejected"]
    assert plan(h, state, target).planner == "random"
    h.send("use", PlannerChoice(planner="geometric-code"))
    reply = plan(h, state, target)
    assert reply.planner == "geometric-code" and reply.candidates == 35
    assert "rejected" not in h.service.health()[1]


def test_bad_requests_are_refused():
    h, _ = harness()
    state = cylinder()
    for req in (PlanRequest(state=state[:10], target=state),
                PlanRequest(state=state, target=np.full((100, 3), np.nan, np.float32)),
                PlanRequest(state=state, target=state, step=-1)):
        reply = h.query("plan", req)
        assert isinstance(reply, ErrorReply) and reply.kind == "bad_request"
    failing = Harness(PlannerService(), {"model/score": lambda req: ErrorReply(error="points must be", kind="bad_request")})
    reply = failing.query("plan", PlanRequest(state=state, target=pinched(state)))
    assert isinstance(reply, ErrorReply) and "model/score failed" in reply.error
    with pytest.raises(ValueError, match="unknown planner 'nope'; installed planners"):   # where the config is built
        PlannerService(PlannerService.Config(planner="nope"))


def test_a_plan_is_refused_for_a_bad_resolution_or_a_cloud_outside_the_cell():
    h, model = harness()
    state = cylinder()
    for req, said in ((PlanRequest(state=state, target=pinched(state), points=600), "points must be one of"),
                      (PlanRequest(state=state * 1000, target=pinched(state) * 1000), "outside the cell"),
                      (PlanRequest(state=np.zeros((2048, 3), np.float32), target=state), "not a clay cloud")):
        reply = h.query("plan", req)
        assert isinstance(reply, ErrorReply) and reply.kind == "bad_request" and said in reply.error, reply
    assert not model.calls   # refused before the model was asked


@pytest.mark.parametrize("cds, said", [(lambda n: np.ones(1), "returned 1 CDs for 35 actions"),
                                       (lambda n: np.ones(n + 10), "returned 45 CDs for 35 actions"),
                                       (lambda n: np.zeros(0), "returned 0 CDs"),
                                       (lambda n: np.full(n, np.nan), "35 of them NaN")])
def test_a_scorer_reply_that_does_not_fit_the_candidates_fails_the_plan(cds, said):
    """Before: one CD for 35 actions picked candidate 0; 45 raised IndexError; NaN CDs stopped quietly."""
    def scorer(req):
        return ScoreReply(cd=cds(len(req.actions)), best=0, best_cd=0.0, current_cd=1.0)
    h = Harness(PlannerService(PlannerService.Config(planner="geometric")), {"model/score": scorer})
    state = cylinder()
    reply = h.query("plan", PlanRequest(state=state, target=pinched(state)))
    assert isinstance(reply, ErrorReply) and reply.kind == "failed" and said in reply.error, reply


def test_a_choice_with_an_oracle_keep_the_world_cannot_simulate_is_refused_and_the_old_kept():
    """keep 1e30 used to be adopted (then no reply or heartbeat could be encoded, and the live planner
    died); keep 1000 failed every plan at world/score's 64 per query."""
    h, _ = harness()
    for options, said in (({"keep": "1e30"}, "within +-2147483647"), ({"keep": 1000}, "keep must be in 0..64"),
                          ({"keep": -1}, "keep must be in 0..64"), ({"keep": 0}, "keep 0 simulates the whole pool"),
                          ({"samples": 10**12}, "within +-2147483647")):
        h.send("use", PlannerChoice(planner="oracle", options=options))
        details = h.service.health()[1]
        assert details["planner"] == "geometric" and said in details["rejected"], (options, details)
    h.send("use", PlannerChoice(planner="oracle", options={"keep": 0, "samples": 20, "geometric": 10}))
    assert h.service.health()[1]["planner"] == "oracle"


def test_the_codes_sampler_stays_linear_in_memory_on_big_clusters():
    """One cluster of 100,000 points each side: the all-pairs block was (100000, 100000, 3), 224 GB."""
    rng = np.random.default_rng(0)
    state = np.concatenate([cylinder(2048, seed) for seed in range(49)])[:100_000]
    actions = samplers.geometric_code(state, pinched(state), rng, 35, clusters=1)
    assert actions.shape == (35, 5) and np.isfinite(actions).all()


@pytest.fixture
def live_planner(router):
    """A PlannerService served on the test router from a thread (heartbeats every 0.2 s), stopped after."""
    from sculptbot.runtime.live import run_live
    svc = PlannerService()
    svc.heartbeat_period_s = 0.2
    stop = threading.Event()
    th = threading.Thread(target=run_live, args=(svc, router, stop, False), daemon=True)
    th.start()
    wait_live(router, "planner", timeout=60)   # before a test's main(): it closes the sessions opened meanwhile
    yield svc
    stop.set()
    th.join(10)


def test_cli_swaps_the_planner_of_a_live_service(router, live_planner, capsys):
    """`sculptbot planner use random --set samples=40` over the bus; the heartbeat confirms it."""
    from sculptbot.apps.cli import main
    svc = live_planner
    rc = main(["planner", "use", "random", "--set", "samples=40", "--wait", "10", *router.to_args()])
    assert rc == 0 and svc.planner.name == "random" and svc.options["samples"] == 40
    # Confirmed by the heartbeat that answers this message: the same planner with new options used to be
    # confirmed by any beat naming it, sent before the change was made (it printed the old options).
    assert main(["planner", "use", "random", "--set", "samples=50", "--wait", "10", *router.to_args()]) == 0
    assert "now uses random with {" in capsys.readouterr().out and svc.options["samples"] == 50
    # Refused by the service (a planner this machine lacks is sent anyway): said at once, with its reason.
    t0 = time.monotonic()
    assert main(["planner", "use", "nosuch", "--wait", "20", *router.to_args()]) == 1
    err = capsys.readouterr().err
    assert time.monotonic() - t0 < 10 and "refused: planner/use 'nosuch' refused" in err
    assert err.splitlines()[-1].startswith("sculptbot planner use: failed: ")   # the form every command fails in
    # Nothing on the namespace given: the namespace is named.
    assert main(["planner", "use", "random", "--wait", "1", *router.to_args()[2:], "--robot", "nobody-here"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("sculptbot planner use: failed: ") and "no planner service is live on robot 'nobody-here'" in err


def test_a_cell_switching_to_a_planner_the_service_refuses_fails_at_once_with_its_reason(router, live_planner):
    """`sculpt --planner cemm` on a running cell re-sent its choice each second for 30 s after the planner had
    refused it, then failed; the refusal, matched to the cell's own messages, now ends it at once."""
    from sculptbot.apps.cell import Cell
    with Cell(router) as cell:
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match=r"the planner refused 'cemm': planner/use 'cemm' refused"):
            cell.use_planner("cemm", timeout=30)
        assert time.monotonic() - t0 < 10
        assert cell.use_planner("random", {"samples": 30}).options["samples"] == 30   # and it still switches


def test_kmeans_is_the_same_whatever_the_thread_count():
    """The geometric sampler's clusters must not depend on how many OpenMP threads the process has (a
    planner replayed after torch set one thread diverged from the live one: samplers.kmeans)."""
    from threadpoolctl import threadpool_limits
    pts = targets.load_target("triangle").astype(np.float64)  # its centres differed between 1 and 2 threads
    out = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads):
            out.append(samplers.kmeans(pts, 45, 3))
    np.testing.assert_array_equal(out[0][0], out[1][0])
    np.testing.assert_array_equal(out[0][1], out[1][1])


def test_searches_join_in_order_with_a_grasp_after_each_where_one_was_planned():
    a = Searched(actions=np.zeros((2, 5)), cd=np.array([1.0, 2.0]), value=np.array([1.0, 1.5]), baseline_cd=3.0,
                 scored=10)
    b = Searched(actions=np.ones((1, 5)), cd=np.array([0.5]), value=np.array([0.4]), baseline_cd=9.0, scored=4,
                 then=np.full((1, 5), 7.0))
    both = a.joined(b)
    np.testing.assert_array_equal(both.actions, [[0] * 5, [0] * 5, [1] * 5])
    np.testing.assert_array_equal(both.value, [1.0, 1.5, 0.4])
    assert both.baseline_cd == 3.0 and both.scored == 14
    assert np.isnan(both.then[:2]).all() and (both.then[2] == 7.0).all()
    assert a.joined(a).then is None
    assert np.isnan(b.joined(a).then[1:]).all() and (b.joined(a).then[0] == 7.0).all()
