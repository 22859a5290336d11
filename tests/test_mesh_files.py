"""A user's mesh or point file that open3d would hang on, read gigabytes for, or half-read is refused, naming
the file and why (sculptbot/runtime/mesh_files.py), for targets and the calibration object alike."""
from __future__ import annotations

import os

import numpy as np
import pytest

from sculptbot.runtime.mesh_files import MeshFileError, declared_counts, read_mesh, read_points


@pytest.fixture(scope="module")
def cube_ply(tmp_path_factory):
    import open3d as o3d
    path = tmp_path_factory.mktemp("mesh") / "cube.ply"
    box = o3d.geometry.TriangleMesh.create_box(0.04, 0.04, 0.03)
    assert o3d.io.write_triangle_mesh(str(path), box, write_ascii=False)
    return path


def test_a_good_mesh_reads_and_its_header_counts_are_known(cube_ply):
    v, t = read_mesh(str(cube_ply))
    assert v.shape == (8, 3) and t.shape == (12, 3)
    assert declared_counts(str(cube_ply)) == {"vertex": 8, "face": 12}


def test_a_mesh_cut_short_is_refused_not_half_read(cube_ply, tmp_path):
    cut = tmp_path / "cut.ply"
    cut.write_bytes(cube_ply.read_bytes()[:-20])
    with pytest.raises(MeshFileError, match=r"cut.ply: its header declares 8 vertices and 12 faces, but only 8 and "
                                            r"\d+ could be read: cut short"):
        read_mesh(str(cut))


@pytest.mark.parametrize("name, text", [
    ("huge.ply", "ply\nformat ascii 1.0\nelement vertex 1000000000\nproperty float x\nproperty float y\n"
                 "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n"),
    ("huge.pcd", "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000000\nHEIGHT 1\n"
                 "POINTS 1000000000\nDATA ascii\n0 0 0\n"),
    ("huge.off", "OFF\n2000000000 1 0\n0 0 0\n")])
def test_a_header_declaring_more_than_the_file_holds_is_refused_before_any_allocation(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    read = read_points if name.endswith(".pcd") else read_mesh
    with pytest.raises(MeshFileError, match=f"{name}: its header declares .* elements in a file of {len(text)} bytes"):
        read(str(tmp_path / name))


def test_a_face_naming_a_vertex_the_file_lacks_is_named(tmp_path):
    (tmp_path / "bad.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 500000000\n")
    with pytest.raises(MeshFileError, match="bad.off: a face names vertex 500000000, but the file has 3 vertices"):
        read_mesh(str(tmp_path / "bad.off"))


def test_a_pipe_or_a_device_is_refused_rather_than_read_for_ever(tmp_path):
    from services.planner.targets import load_target
    os.mkfifo(tmp_path / "pipe.xyz")
    os.symlink("/dev/zero", tmp_path / "zero.obj")
    for name in ("pipe.xyz", "zero.obj"):
        with pytest.raises(ValueError, match=f"target file .*{name}: not a regular file"):
            load_target(str(tmp_path / name))


def test_the_calibration_objects_mesh_is_read_with_the_same_guards(cube_ply, tmp_path):
    from services.fusion.calibrate import load_mesh
    from services.fusion.pipeline import FusionError
    cut = tmp_path / "cut.ply"
    cut.write_bytes(cube_ply.read_bytes()[:-20])
    with pytest.raises(FusionError, match="cut.ply: its header declares 8 vertices"):
        load_mesh(str(cut))
    v, t = load_mesh(str(cube_ply))
    assert np.allclose(v.min(0), 0) and len(t) == 12


def test_a_compressed_organised_cloud_is_not_mistaken_for_a_damaged_header(tmp_path):
    """LZF packs a mostly-NaN 640 x 480 camera cloud into far fewer bytes than it has points."""
    import open3d as o3d
    pts = np.full((640 * 480, 3), np.nan)
    pts[:2048] = np.random.default_rng(0).uniform([0.57, -0.03, 0.23], [0.63, 0.03, 0.25], (2048, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    assert o3d.io.write_point_cloud(str(tmp_path / "cam.pcd"), cloud, compressed=True)
    assert os.path.getsize(tmp_path / "cam.pcd") < len(pts)
    assert len(read_points(str(tmp_path / "cam.pcd"))) == len(pts)


def _text_clouds(tmp_path, points: np.ndarray, bad: int | None) -> list:
    """The same points as a text PLY and a text PCD (written by open3d), value 1 of point `bad` made a word."""
    import open3d as o3d
    paths = []
    for name in ("c.ply", "c.pcd"):
        path = tmp_path / name
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=True)
        if bad is not None:
            head, _, body = path.read_text().partition("end_header\n" if name.endswith(".ply") else "DATA ascii\n")
            rows = body.splitlines()
            rows[bad] = "abc " + rows[bad].split(" ", 1)[1]
            path.write_text(head + ("end_header\n" if name.endswith(".ply") else "DATA ascii\n") + "\n".join(rows) + "\n")
        paths.append(path)
    return paths


def test_a_text_cloud_with_a_word_for_a_value_is_refused_naming_the_point(tmp_path):
    """open3d read it as 0, and for a PLY every point after it too (the RPly error only on stderr): a target
    half at the robot's base, refused as 'not on the stage'."""
    points = np.random.default_rng(0).uniform([0.57, -0.03, 0.23], [0.63, 0.03, 0.25], (300, 3))
    for path in _text_clouds(tmp_path, points, bad=None):
        assert np.allclose(read_points(str(path)), points)      # a good one reads as it was written
    for path in _text_clouds(tmp_path, points, bad=150):
        with pytest.raises(MeshFileError, match=rf"{path.name}: point 150 \(value 1 of its 3\) is 'abc', not a number"):
            read_points(str(path))


@pytest.mark.parametrize("ext", ["off", "obj"])
def test_a_text_mesh_with_a_word_for_a_value_is_refused_naming_it(tmp_path, ext):
    """open3d then read no faces at all, and the file was refused as 'no triangles could be read'."""
    import open3d as o3d
    good = tmp_path / f"box.{ext}"
    assert o3d.io.write_triangle_mesh(str(good), o3d.geometry.TriangleMesh.create_box(0.04, 0.04, 0.03),
                                      write_ascii=True)
    assert [a.shape for a in read_mesh(str(good))] == [(8, 3), (12, 3)]
    text = good.read_text().splitlines()
    first = next(i for i, line in enumerate(text) if line.startswith("v ")) if ext == "obj" else 2
    text[first + 3] = ("v " if ext == "obj" else "") + "abc 0.04 0"
    bad = tmp_path / f"bad.{ext}"
    bad.write_text("\n".join(text) + "\n")
    match = (rf"bad\.off: point 3 \(value 1 of its 3\) is 'abc'" if ext == "off" else
             rf"bad\.obj: line {first + 4}: vertex 'v abc 0.04 0' is not three numbers")
    with pytest.raises(MeshFileError, match=match):
        read_mesh(str(bad))
