"""Targets a new user makes by hand (services/planner/targets.py): meshes in each format, point files, and the
ones that cannot be sculpted, each refused in one line naming what is wrong and what to do, or warned of."""
from __future__ import annotations

import numpy as np
import pytest

from services.planner import targets
from services.planner.targets import START_VOLUME, STAGE_TOP, load_target


def _extruded(poly: np.ndarray, height: float, at=(0.6, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A closed mesh of a convex polygon (V, 2) extruded from the stage top: vertices, triangles."""
    n = len(poly)
    v = np.vstack([np.column_stack([poly + at, np.full(n, STAGE_TOP)]),
                   np.column_stack([poly + at, np.full(n, STAGE_TOP + height)])])
    fan = np.array([[0, i, i + 1] for i in range(1, n - 1)])
    walls = [[i, (i + 1) % n, (i + 1) % n + n] for i in range(n)] + [[i, (i + 1) % n + n, i + n] for i in range(n)]
    return v, np.vstack([fan + n, fan[:, ::-1], walls])


def _disc(radius: float, sides: int = 48) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    return radius * np.column_stack([np.cos(t), np.sin(t)])


def _write(path, v, t) -> str:
    import open3d as o3d
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(t))
    mesh.compute_triangle_normals()   # STL needs them
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return str(path)


def _cylinder_mesh(height: float = 0.025, radius: float = 0.03, at=(0.6, 0.0)):
    return _extruded(_disc(radius), height, at)


def test_flat_a_line_and_a_wall_are_refused_as_no_solid_not_told_to_scale(tmp_path):
    """Before: 'holds about 0.00 x the clay's volume', and a flat mesh or a wall was told 'scale it by 144'."""
    rng = np.random.default_rng(0)
    u = rng.random((3000, 2))
    square = np.array([[0.57, -0.03, STAGE_TOP], [0.63, -0.03, STAGE_TOP], [0.63, 0.03, STAGE_TOP], [0.57, 0.03, STAGE_TOP]])
    files = {
        "flat.obj": (_write(tmp_path / "flat.obj", square, np.array([[0, 1, 2], [0, 2, 3]])), "it is flat: its points lie "
                     r"within 0.0 mm of z = 0.2275, it holds about 0.00 x the clay's volume: a target is a solid's"),
        "wall.npy": (np.column_stack([0.57 + 0.06 * u[:, 0], np.zeros(3000), STAGE_TOP + 0.03 * u[:, 1]]),
                     r"within 0.0 mm of one plane \(a wall, 59 x 29 mm\)"),
        "line.xyz": (np.column_stack([np.linspace(0.56, 0.64, 3000), np.zeros(3000), np.full(3000, STAGE_TOP)]),
                     r"its points lie along one line \(78 mm long\)"),
    }
    for name, (data, match) in files.items():
        path = tmp_path / name
        if name.endswith(".npy"):
            np.save(path, data)
        elif name.endswith(".xyz"):
            np.savetxt(path, data)
        with pytest.raises(ValueError, match=match) as caught:
            load_target(str(path))
        assert "scale it" not in str(caught.value), name


def test_a_tower_is_refused_for_its_height_not_its_unit(tmp_path):
    """Before: 'centred at [0.6, 0.0, 0.38] ...: robot frame, metres expected', as if in the wrong unit."""
    side = 0.015
    square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2
    path = _write(tmp_path / "tower.stl", *_extruded(square, START_VOLUME / side ** 2))
    with pytest.raises(ValueError, match=r"it stands 31 cm tall \(its top at z = 0.54.\); the clay can be shaped up "
                                         r"to 15 cm above the stage top \(0.2275\): make it lower and wider"):
        load_target(path)


def test_a_millimetre_cad_part_about_the_origin_is_told_both_fixes(tmp_path):
    """Before: only 'divide by 1000', after which it was refused again, as made about the origin."""
    v, t = _cylinder_mesh()
    v = (v - [0.6, 0.0, STAGE_TOP]) * 1000
    with pytest.raises(ValueError, match=r"\(millimetres\? divide by 1000; then, made about the origin too, move it by "
                                         r"\(0.6, 0.0, 0.2275\), its base on z = 0 first\)"):
        load_target(_write(tmp_path / "part.stl", v, t))
    v, t = _cylinder_mesh()   # on the stage, in millimetres: the unit is the one fix
    with pytest.raises(ValueError, match=r"\(millimetres\? divide by 1000\)$"):
        load_target(_write(tmp_path / "staged.obj", v * 1000, t))


def test_a_mesh_with_a_nan_vertex_leaves_its_triangles_out_saying_so(tmp_path, caplog):
    """Before: 'its mesh has no area (degenerate or non-finite triangles)', of a mesh with area."""
    v, t = _cylinder_mesh()
    v[5] = np.nan
    with caplog.at_level("WARNING"):
        pts = load_target(_write(tmp_path / "nan.ply", v, t))
    assert np.isfinite(pts).all() and len(pts) == 2048
    used = int(np.isin(t, 5).any(axis=1).sum())
    assert f"left out {used} of its {len(t)} triangles, which have a NaN or inf vertex (1 of its {len(v)}" in caplog.text
    assert "its mesh is not closed" in caplog.text   # the hole they leave
    v[:] = np.nan
    with pytest.raises(ValueError, match="every triangle of its mesh has a NaN or inf vertex"):
        load_target(_write(tmp_path / "allnan.ply", v, t))


def test_a_mesh_without_its_top_is_told_to_close_it_first(tmp_path, caplog):
    """Its volume reads low (no top: no height), so a scale alone would make a bigger open box: it is told to
    close the holes first. A mesh open only at its base reads its volume right: its scale hint stays."""
    v, t = _cylinder_mesh()
    n = len(v) // 2
    no_top = t[~(t >= n).all(axis=1)]
    with pytest.raises(ValueError, match=r"its mesh is not closed: if its top has holes, its volume reads low "
                                         "there, so close them first"):
        load_target(_write(tmp_path / "open.obj", v, no_top))
    big = v.copy()
    big[:, :2] = (big[:, :2] - [0.6, 0.0]) * 1.8 + [0.6, 0.0]   # 3.2 x the clay's volume, still within reach
    no_base = t[~(t < n).all(axis=1)]
    with pytest.raises(ValueError, match=r"scale it by 0\.\d+ about its base; its mesh is not closed"):
        load_target(_write(tmp_path / "no_base.obj", big, no_base))


def test_a_wide_thin_target_is_told_to_grow_taller_not_wider(tmp_path):
    """Scaled whole by 1.4 a 10 cm disc 3 mm tall would not fit the 12 cm the clay can be shaped in."""
    v, t = _extruded(_disc(0.05), 0.003)
    with pytest.raises(ValueError, match=r"holds about 0.34 x .*make it 2.95 x as tall \(scaled whole by 1.43 it would "
                                         r"be wider than the 12 cm"):
        load_target(_write(tmp_path / "wide.off", v, t))
    v, t = _extruded(_disc(0.02), 0.01)   # small: scaled whole, it fits
    with pytest.raises(ValueError, match=r"scale it by 1.75 about its base$"):
        load_target(_write(tmp_path / "small.off", v, t))


def test_a_mesh_cut_at_the_edge_of_reach_is_not_called_strays_and_a_far_one_is_told_to_centre(tmp_path, caplog):
    v, t = _cylinder_mesh(at=(0.6 + 0.031, 0.0))   # reaches 6.1 cm out: a sliver beyond where clay is shaped
    with caplog.at_level("WARNING"):
        load_target(_write(tmp_path / "moved.obj", v, t))
    assert "of its surface, which lies outside where the clay can be shaped" in caplog.text
    assert "strays" not in caplog.text
    v, t = _cylinder_mesh(at=(0.6 + 0.05, 0.0))
    with pytest.raises(ValueError, match=r"moved 5.0 cm off the stage centre\? centre it on \(0.6, 0.0\)"):
        load_target(_write(tmp_path / "far.obj", v, t))


@pytest.mark.parametrize("ext", [".obj", ".stl", ".off", ".ply", ".gltf", ".glb"])
def test_every_mesh_format_the_manual_names_reads_a_closed_solid_the_same(tmp_path, caplog, ext):
    v, t = _cylinder_mesh()
    # open3d writes a GLB (its buffer a data URI) that its own reader refuses: this one is as exporters write it
    path = _glb(tmp_path / "disc.glb", v, t) if ext == ".glb" else _write(tmp_path / f"disc{ext}", v, t)
    with caplog.at_level("WARNING"):
        pts = load_target(path)
    assert not caplog.records, caplog.text
    assert pts.shape == (2048, 3)
    np.testing.assert_allclose(pts.min(0), [0.57, -0.03, STAGE_TOP], atol=2e-3)
    np.testing.assert_allclose(pts.max(0), [0.63, 0.03, STAGE_TOP + 0.025], atol=2e-3)


def _glb(path, v, t) -> str:
    import json
    import struct
    index, vertex = np.asarray(t, np.uint32).tobytes(), np.asarray(v, np.float32).tobytes()
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 1}, "indices": 0}]}],
           "buffers": [{"byteLength": len(index) + len(vertex)}],
           "bufferViews": [{"buffer": 0, "byteLength": len(index), "target": 34963},
                           {"buffer": 0, "byteOffset": len(index), "byteLength": len(vertex), "target": 34962}],
           "accessors": [{"bufferView": 0, "componentType": 5125, "count": int(np.size(t)), "type": "SCALAR"},
                         {"bufferView": 1, "componentType": 5126, "count": len(v), "type": "VEC3",
                          "min": np.min(v, 0).tolist(), "max": np.max(v, 0).tolist()}]}
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    data = index + vertex
    with open(path, "wb") as fh:
        fh.write(struct.pack("<III", 0x46546C67, 2, 28 + len(text) + len(data)))
        fh.write(struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(data), 0x004E4942) + data)
    return str(path)


def test_the_library_the_reachable_and_the_unseen_targets_pass_the_new_checks(caplog):
    """No library, reachable or shipped user target is refused or warned of by the new checks."""
    import glob
    import os
    root = os.path.dirname(os.path.dirname(os.path.abspath(targets.__file__)))
    with caplog.at_level("WARNING"):
        for name in list(targets.NAMES) + targets.reachable_names():
            pts = load_target(name).astype(np.float64)
            targets.check_solid(pts, name)
            targets.warn_shape(pts, name)
        for path in sorted(glob.glob(os.path.join(os.path.dirname(root), "reports", "unseen", "targets", "*.npy"))):
            load_target(path)
    assert not caplog.records, caplog.text
