"""A user's target file that loads but would mislead: strays kept, a mesh without its base, separate pieces,
a hole; and the messages for files that are not what their name says (services/planner/targets.py)."""
from __future__ import annotations

import re

import numpy as np
import pytest

from sculptbot.interfaces.shape_metrics import shape_scores
from services.planner import targets
from services.planner.targets import NAMES, load_reachable_file, load_target, solid_cloud, warn_shape
from tests.test_planner import cylinder


def _ring_mesh(outer=0.038, inner=0.02, height=0.02, sides=64):
    """An annulus standing on the stage: top, base, outer and inner walls (open3d mesh)."""
    import open3d as o3d
    th = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    rings = [np.column_stack([0.6 + r * np.cos(th), r * np.sin(th), np.full(sides, z)])
             for r, z in ((outer, 0.2275), (outer, 0.2275 + height), (inner, 0.2275 + height), (inner, 0.2275))]
    v = np.vstack(rings)
    faces = []
    for k in range(4):   # each band between ring k and ring k+1 (the last back to the first)
        a, b = k * sides, ((k + 1) % 4) * sides
        for i in range(sides):
            j = (i + 1) % sides
            faces += [[a + i, a + j, b + j], [a + i, b + j, b + i]]
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(np.array(faces)))


def test_strays_in_a_target_file_are_left_out_saying_how_many(tmp_path, caplog):
    pts = cylinder().astype(np.float64)
    strays = np.vstack([pts[:60] + [0.8, 0, 0], pts[:10] + [0, 0, 0.3]])   # a metre away, 30 cm up: 3 %
    np.save(tmp_path / "scan.npy", np.vstack([pts, strays]))
    with caplog.at_level("WARNING"):
        loaded = load_target(str(tmp_path / "scan.npy"))
    assert "left out 70 of its 2118 points, strays outside where the clay can be shaped" in caplog.text
    assert np.abs(loaded[:, 0] - 0.6).max() < 0.06 and loaded[:, 2].max() < 0.26
    assert shape_scores(pts, loaded)["iou"] > 0.99


def test_library_and_reachable_targets_raise_no_shape_warning(caplog):
    with caplog.at_level("WARNING"):
        for name in NAMES:
            warn_shape(load_target(name).astype(np.float64), name)
        for name, stored in load_reachable_file().items():   # fused clouds: their base floats a little
            warn_shape(stored["cloud"].astype(np.float64), f"reachable/{name}")
    assert not caplog.records, caplog.text


def test_a_mesh_without_its_base_is_warned_of(tmp_path, caplog):
    import open3d as o3d
    side = 0.06
    box = o3d.geometry.TriangleMesh.create_box(side, side, 0.0196).translate((0.6 - side / 2, -side / 2, 0.2275))
    tris = np.asarray(box.triangles)
    centres = np.asarray(box.vertices)[tris].mean(axis=1)
    open_box = o3d.geometry.TriangleMesh(box.vertices, o3d.utility.Vector3iVector(tris[centres[:, 2] > 0.2276]))
    assert o3d.io.write_triangle_mesh(str(tmp_path / "whole.obj"), box)
    assert o3d.io.write_triangle_mesh(str(tmp_path / "open.obj"), open_box)
    with caplog.at_level("WARNING"):
        load_target(str(tmp_path / "whole.obj"))
    assert "its base" not in caplog.text
    with caplog.at_level("WARNING"):
        load_target(str(tmp_path / "open.obj"))
    assert "its base (points within 3 mm of its lowest) covers" in caplog.text and "base included" in caplog.text


def test_two_pieces_and_a_hole_are_warned_of_and_the_iou_sees_the_hole(tmp_path, caplog):
    import open3d as o3d
    ring = _ring_mesh()
    assert o3d.io.write_triangle_mesh(str(tmp_path / "ring.ply"), ring)
    with caplog.at_level("WARNING"):
        ring_pts = load_target(str(tmp_path / "ring.ply"))
    assert "a hole of" in caplog.text and "they do not open a hole" in caplog.text
    # A disc of the ring's outline is not the ring: the hole (11 cm^2 of 45) is the IoU's.
    th = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    disc = solid_cloud("prism", 0.038 * np.column_stack([np.cos(th), np.sin(th)]), 0.02, seed=0)
    assert shape_scores(disc, ring_pts)["iou"] < 0.8
    halves = cylinder().astype(np.float64)
    halves = np.vstack([halves * [0.6, 0.6, 1] + [0.6 * 0.4 - 0.025, 0, 0], halves * [0.6, 0.6, 1] + [0.24 + 0.025, 0, 0]])
    np.save(tmp_path / "two.npy", halves)
    caplog.clear()
    with caplog.at_level("WARNING"):
        load_target(str(tmp_path / "two.npy"))
    assert "it is 2 separate pieces" in caplog.text


def test_files_that_are_not_what_they_say_are_named_for_it(tmp_path):
    pts = cylinder().astype(np.float64)
    (tmp_path / "empty.stl").write_bytes(b"")
    (tmp_path / "points.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in pts))
    (tmp_path / "binary.xyz").write_bytes(bytes(range(256)) * 8)
    centred = (pts - [0.6, 0, 0.2275]) * 1000   # a CAD part in millimetres at the origin
    np.save(tmp_path / "cad_mm.npy", centred)
    for name, match in (("empty.stl", r"is empty \(0 bytes\)"),
                        ("points.obj", "2048 vertices and no faces"),
                        ("binary.xyz", "line 1 is binary data, not x y z text"),
                        ("cad_mm.npy", r"millimetres\? divide by 1000")):
        with pytest.raises(ValueError, match=match):
            load_target(str(tmp_path / name))


def test_targets_library_rebuilds_the_shipped_file_exactly(tmp_path):
    targets.build_library(str(tmp_path / "targets.npz"))
    with np.load(tmp_path / "targets.npz") as made, np.load(targets.LIBRARY) as shipped:
        assert sorted(made.files) == sorted(shipped.files)
        for name in shipped.files:
            np.testing.assert_array_equal(made[name], shipped[name], err_msg=name)


def test_runs_toward_different_files_of_one_name_write_different_pngs(tmp_path):
    from sculptbot.apps.commands.sculpt import run_name
    for name in ("L.obj", "L.npy", "X.npy"):
        (tmp_path / name).write_bytes(b"x")
    names = {run_name(str(tmp_path / n)) for n in ("L.obj", "L.npy", "X.npy")} | {run_name("X"), run_name("reachable/X")}
    assert names == {"L-obj", "L-npy", "X-npy", "X", "reachable_X"}


def test_a_text_cloud_with_a_column_header_reads(tmp_path):
    pts = cylinder().astype(np.float64)
    (tmp_path / "sheet.xyz").write_text("x,y,z\n" + "".join(f"{x:.7f},{y:.7f},{z:.7f}\n" for x, y, z in pts))
    np.testing.assert_allclose(load_target(str(tmp_path / "sheet.xyz")), pts, atol=1e-6)
    (tmp_path / "twice.xyz").write_text("x,y,z\nx,y,z\n" + "".join(f"{x} {y} {z}\n" for x, y, z in pts))
    with pytest.raises(ValueError, match="line 2 is not x y z numbers: 'x,y,z'"):
        load_target(str(tmp_path / "twice.xyz"))


def test_a_target_mostly_out_of_reach_is_refused_and_one_stray_does_not_set_the_unit(tmp_path):
    pts = cylinder().astype(np.float64)
    tall = np.vstack([pts, pts[:200] + [0, 0, 0.2]])   # 9 % of its points 20 cm up
    np.save(tmp_path / "tall.npy", tall)
    with pytest.raises(ValueError, match="9% of its points lie outside where the clay can be shaped"):
        load_target(str(tmp_path / "tall.npy"))
    at_origin = np.vstack([(pts - [0.6, 0, 0.2275]) * [20, 20, 20], [[3.0, 0, 0]]])   # 1.2 m across, one stray
    np.save(tmp_path / "origin.npy", at_origin)
    with pytest.raises(ValueError, match=r"robot frame, metres expected$"):   # no unit guessed from the stray
        load_target(str(tmp_path / "origin.npy"))


def test_a_shape_exported_with_y_up_or_made_about_the_origin_is_refused_saying_which(tmp_path):
    """Blender's OBJ and glTF export (and most CAD tools) put y up; a part is often modelled about the
    origin. Both were refused as "not on the stage" with no hint of either."""
    pts = cylinder().astype(np.float64)
    np.save(tmp_path / "y_up.npy", pts[:, [0, 2, 1]] * [1, 1, -1])   # Blender's (x, z, -y)
    np.save(tmp_path / "origin.npy", pts - [0.6, 0, 0.2275])
    np.save(tmp_path / "far.npy", pts + [0.3, 0, 0])
    with pytest.raises(ValueError, match=r"y up\? the robot frame has z up: swap y and z\)$"):
        load_target(str(tmp_path / "y_up.npy"))
    with pytest.raises(ValueError, match=r"made about the origin\? move it by \(0.6, 0.0, 0.2275\)"):
        load_target(str(tmp_path / "origin.npy"))
    with pytest.raises(ValueError, match=r"robot frame, metres expected$"):   # elsewhere: no guess
        load_target(str(tmp_path / "far.npy"))


def test_a_mesh_with_holes_in_its_surface_is_warned_of_and_a_closed_stl_is_not(tmp_path, caplog):
    import open3d as o3d
    side = 0.06
    box = o3d.geometry.TriangleMesh.create_box(side, side, 0.0196).translate((0.6 - side / 2, -side / 2, 0.2275))
    box.compute_triangle_normals()
    assert o3d.io.write_triangle_mesh(str(tmp_path / "box.stl"), box)   # each triangle its own vertices
    tris = np.asarray(box.triangles)
    holed = o3d.geometry.TriangleMesh(box.vertices, o3d.utility.Vector3iVector(tris[1:]))   # one side half open
    assert o3d.io.write_triangle_mesh(str(tmp_path / "holed.obj"), holed)
    with caplog.at_level("WARNING"):
        load_target(str(tmp_path / "box.stl"))
    assert "not closed" not in caplog.text, caplog.text
    with caplog.at_level("WARNING"):
        load_target(str(tmp_path / "holed.obj"))
    assert "its mesh is not closed (3 edges belong to one triangle only: holes in its surface)" in caplog.text


def test_a_huge_cloud_of_few_distinct_points_is_still_counted_exactly(tmp_path, caplog):
    """The distinct points of a large file are counted on a sample first (sorting millions of rows took
    seconds); a sample can only show fewer, so the refusal and the warning below stay exact."""
    pts = cylinder().astype(np.float64)
    np.save(tmp_path / "few.npy", np.repeat(pts[:50], 400, axis=0))   # 20000 rows, 50 distinct
    with pytest.raises(ValueError, match="50 distinct points; at least 64 needed"):
        load_target(str(tmp_path / "few.npy"))
    np.save(tmp_path / "sparse.npy", np.repeat(pts[::4], 40, axis=0))   # 20480 rows, 512 distinct
    with caplog.at_level("WARNING"):
        load_target(str(tmp_path / "sparse.npy"))
    assert "512 distinct points, fewer than 1024" in caplog.text


def test_an_array_of_the_wrong_shape_is_refused_saying_how_to_save_it(tmp_path):
    pts = cylinder().astype(np.float64)
    for name, array, fix in (("transposed.npy", pts.T, "(transposed? save points.T)"),
                             ("xyzi.npy", np.column_stack([pts, np.ones(len(pts))]),
                              "(extra columns, colour or intensity? save points[:, :3])"),
                             ("batch.npy", pts[None], "(a batch of one cloud? save points[0])"),
                             ("flat.npy", pts.ravel(), "(flattened? save points.reshape(-1, 3))")):
        np.save(tmp_path / name, array)
        with pytest.raises(ValueError, match=re.escape(f"got shape {array.shape} dtype float64 {fix}") + "$"):
            load_target(str(tmp_path / name))


def test_a_huge_file_is_checked_on_a_sample_of_its_points(tmp_path, caplog, monkeypatch):
    """5 million points took 12 s to check whole (20 million: most of a minute), and memory grew with them;
    a sample stands for them, drawn from the mapped file, and says so. (MAX_POINTS is lowered here to keep
    the file small.)"""
    kind, poly, height = targets.shape_spec("square")
    dense = targets.sample_prism(poly, height, 30000, np.random.default_rng(1)) + [0.6, 0.0, targets.STAGE_TOP]
    np.save(tmp_path / "scan.npy", dense)
    monkeypatch.setattr(targets, "MAX_POINTS", 5000)
    with caplog.at_level("WARNING"):
        loaded = load_target(str(tmp_path / "scan.npy"))
    assert "30000 points; a random 5000 of them stand for it (it is thinned to 2048 anyway)" in caplog.text
    assert loaded.shape == (2048, 3) and shape_scores(loaded, load_target("square"))["iou"] > 0.95
    np.testing.assert_array_equal(loaded, load_target(str(tmp_path / "scan.npy")))   # the same sample each time


def test_text_point_files_read_by_numpy_give_what_the_line_by_line_reader_gives(tmp_path):
    """numpy's loadtxt reads a text cloud's points after its header (5x faster); the same files, read line by
    line, give the same points: columns after x y z, a .pts count, a header, comments, blank and CRLF lines."""
    from services.planner.targets import _read_text_points, _read_text_points_by_line
    pts = cylinder().astype(np.float64)[:500]
    files = {
        "colour.xyz": "".join(f"{x:.7f} {y:.7f} {z:.7f} 255 128 0\n" for x, y, z in pts),
        "count.pts": f"{len(pts)}\n" + "".join(f"{x:.7f} {y:.7f} {z:.7f} 7\n" for x, y, z in pts),
        "sheet.xyz": "# scanner export\nX,Y,Z,intensity\n" + "".join(f"{x:.7f}, {y:.7f}, {z:.7f},3\n" for x, y, z in pts),
        "crlf.xyz": "\r\n".join(f"{x:.7f}\t{y:.7f}\t{z:.7f}" for x, y, z in pts) + "\r\n\r\n// end\r\n",
        "gaps.xyz": "\n".join(f"{x} {y} {z}" + ("\n" if i % 50 == 0 else "") for i, (x, y, z) in enumerate(pts)),
    }
    for name, text in files.items():
        path = tmp_path / name
        path.write_text(text)
        fast, by_line = _read_text_points(str(path), path.suffix), _read_text_points_by_line(str(path), path.suffix)
        np.testing.assert_array_equal(fast, by_line, err_msg=name)
        np.testing.assert_allclose(fast, pts, atol=1e-6, err_msg=name)
    (tmp_path / "mixed.xyz").write_text("".join(f"{x} {y} {z}\n" for x, y, z in pts[:5]) + "1 2\n")
    with pytest.raises(ValueError, match=r"line 6 is not x y z numbers: '1 2'"):   # numpy fails, the lines say why
        _read_text_points(str(tmp_path / "mixed.xyz"), ".xyz")


def test_mesh_vertex_copies_one_float32_step_apart_are_one_vertex():
    """An STL repeats each vertex per triangle; two copies one float32 step apart (0.6 m: 6e-8) were merged
    on a 1e-7 grid, which a cell boundary between them split: a closed surface warned "not closed"."""
    from services.planner.targets import _open_edges
    corners = np.array([[0.6, 0, 0.23], [0.61, 0, 0.23], [0.6, 0.01, 0.23], [0.6, 0, 0.24]], np.float32)
    faces = [(0, 1, 2), (0, 1, 3), (1, 2, 3), (0, 2, 3)]
    vertices = corners[np.array(faces).reshape(-1)].copy()   # three copies of each corner, as an STL has
    vertices[3, 0] = np.nextafter(vertices[3, 0], np.float32(1))
    triangles = np.arange(len(vertices)).reshape(-1, 3)
    assert _open_edges(vertices.astype(np.float64), triangles) == 0
    assert _open_edges(vertices.astype(np.float64), triangles[:3]) == 3   # a face missing: a hole


def test_an_empty_or_all_nan_array_is_refused_saying_which(tmp_path):
    """An empty (0, 3) array read as "none of its 0 points is finite (all NaN or inf)"."""
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"empty\.npy: holds no points \(an empty \(0, 3\) array\)$"):
        load_target(str(tmp_path / "empty.npy"))
    np.save(tmp_path / "one.npy", np.full((1, 3), np.nan))
    with pytest.raises(ValueError, match=r"one\.npy: none of its 1 point is finite \(all NaN or inf\)$"):
        load_target(str(tmp_path / "one.npy"))
