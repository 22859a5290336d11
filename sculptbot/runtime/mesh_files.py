"""Reading a user's mesh or point-cloud file without letting a bad one hang, exhaust memory or pass half-read.

Shared by the planner's targets (services/planner/targets.py) and the calibration object's mesh
(services/fusion/calibrate.py). open3d reads the formats; what it does not guard against is checked here:
- a named pipe or device (`/dev/zero`) given as the file: open3d blocks reading it for ever;
- a header that declares more elements than the file has bytes (a PLY's `element vertex 1000000000`, a PCD's
  `POINTS`, an OFF's counts): open3d allocates for the declared count first, gigabytes for a 200-byte file;
- a file cut short: open3d says so only on its own log and returns what it read (10 of 12 triangles);
- a face that names a vertex the file does not have;
- in a text (ASCII) PLY or PCD, a value that is not a number: open3d reads it, and for a PLY every vertex after
  it, as 0 (a point at the robot's base), saying so only on stderr if at all; in an OFF or OBJ, open3d then
  reads no faces at all, and the file would be refused for that, not for the value.
Each is a MeshFileError whose text starts with the path.
"""
from __future__ import annotations

import os
import stat

import numpy as np


class MeshFileError(ValueError):
    """A mesh or point file that cannot be used; the text starts with its path and says why."""


def check_regular_file(path: str) -> None:
    """The path is a readable regular file (not a folder, pipe or device), else MeshFileError."""
    try:
        mode = os.stat(path).st_mode
    except OSError as exc:
        raise MeshFileError(f"{path}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(mode):
        raise MeshFileError(f"{path}: is a folder; give a file")
    if not stat.S_ISREG(mode):
        raise MeshFileError(f"{path}: not a regular file (a pipe or a device?): it could be read for ever")
    if not os.access(path, os.R_OK):
        raise MeshFileError(f"{path}: cannot be read (permission denied)")
    if os.stat(path).st_size == 0:
        raise MeshFileError(f"{path}: is empty (0 bytes)")


def declared_counts(path: str) -> dict[str, int]:
    """The element counts a file's text header declares: PLY ({"vertex", "face"}), OFF ({"vertex", "face"}),
    PCD ({"vertex"}); {} for a format without one or a header that does not parse (open3d then decides)."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    lines = [line.split(b"#")[0].split() for line in head.split(b"\n")]
    ext = os.path.splitext(path)[1].lower()
    counts: dict[str, int] = {}
    if ext == ".ply":
        for words in lines:
            if words[:1] == [b"element"] and len(words) == 3 and words[1] in (b"vertex", b"face") and words[2].isdigit():
                counts[words[1].decode()] = int(words[2])
            if words[:1] == [b"end_header"]:
                break
    elif ext == ".pcd":
        for words in lines:
            if words[:1] == [b"POINTS"] and len(words) == 2 and words[1].isdigit():
                counts["vertex"] = int(words[1])
            if words[:1] == [b"DATA"]:
                break
    elif ext == ".off":
        words = [w for line in lines for w in line]
        if words[:1] and words[0].upper().endswith(b"OFF"):   # OFF, COFF, NOFF, ...: then the counts
            numbers = [w.decode(errors="replace") for w in words[1:3]]
            if len(numbers) == 2 and all(n.isdigit() for n in numbers):
                counts = {"vertex": int(numbers[0]), "face": int(numbers[1])}
    return counts


def _check_declared(path: str) -> dict[str, int]:
    counts = declared_counts(path)
    size = os.path.getsize(path)
    if _compressed_pcd(path):   # LZF: a mostly-NaN organised cloud takes well under a byte a point
        return counts
    for what, n in counts.items():
        if n > size:   # every element takes at least one byte, in any encoding
            raise MeshFileError(f"{path}: its header declares {n} {what} elements in a file of {size} bytes: a "
                                "damaged header, or a file cut short")
    return counts


def _ascii_layout(path: str) -> tuple[int, int, int] | None:
    """(byte offset where the points' values begin, points, values per point) of a text PLY whose first
    element is its vertices with scalar properties, or of a text PCD; None for anything else."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    ext = os.path.splitext(path)[1].lower()
    offset, lines = 0, []
    for raw in head.split(b"\n"):
        offset += len(raw) + 1
        words = raw.split(b"#")[0].split() if ext == ".pcd" else raw.split()
        lines.append(words)
        if words[:1] in ([b"end_header"], [b"DATA"]) or (ext == ".off" and len(lines) > 1 and words):
            break
    else:
        return None
    if ext == ".ply":
        if [b"format", b"ascii", b"1.0"] not in lines:
            return None
        elements = [i for i, w in enumerate(lines) if w[:1] == [b"element"]]
        if not elements or lines[elements[0]][1:2] != [b"vertex"] or not lines[elements[0]][2:3] or \
                not lines[elements[0]][2].isdigit():
            return None
        end = elements[1] if len(elements) > 1 else len(lines)
        props = [w for w in lines[elements[0] + 1:end] if w[:1] == [b"property"]]
        if any(w[1:2] == [b"list"] for w in props):
            return None
        return offset, int(lines[elements[0]][2]), len(props)
    if ext == ".off" and lines and lines[0] == [b"OFF"]:   # plain OFF: "V F E" on the next line
        counts = next((i for i, w in enumerate(lines[1:], 1) if w), None)
        words = lines[counts] if counts is not None else []
        if len(words) != 3 or not all(w.isdigit() for w in words):
            return None
        return sum(len(raw) + 1 for raw in head.split(b"\n")[:counts + 1]), int(words[0]), 3
    if ext == ".pcd" and lines[-1][:2] == [b"DATA", b"ascii"]:
        fields = next((w[1:] for w in lines if w[:1] == [b"FIELDS"]), [])
        count = next((w[1:] for w in lines if w[:1] == [b"COUNT"]), [b"1"] * len(fields))
        points = next((w[1] for w in lines if w[:1] == [b"POINTS"] and len(w) == 2 and w[1].isdigit()), None)
        if points is None or not all(c.isdigit() for c in count):
            return None
        return offset, int(points), sum(int(c) for c in count)
    return None


def _check_obj_vertices(path: str) -> None:
    """Every `v x y z` line of an OBJ gives three numbers."""
    with open(path, "rb") as fh:
        for number, line in enumerate(fh, 1):
            words = line.split()
            if words[:1] != [b"v"]:
                continue
            for token in words[1:4] if len(words) >= 4 else [b"(missing)"]:
                try:
                    float(token)
                except ValueError:
                    raise MeshFileError(f"{path}: line {number}: vertex {line.strip().decode(errors='replace')!r} "
                                        "is not three numbers") from None


def _check_ascii_values(path: str) -> None:
    """Every value of a text PLY's, PCD's or OFF's points is a number (NaN and inf are: the callers count
    them), and every vertex of an OBJ."""
    if os.path.splitext(path)[1].lower() == ".obj":
        _check_obj_vertices(path)
        return
    layout = _ascii_layout(path)
    if layout is None:
        return
    offset, points, per_point = layout
    wanted, seen = points * per_point, 0
    with open(path, "rb") as fh:
        fh.seek(offset)
        for line in fh:
            for token in line.split():
                if seen == wanted:
                    return
                try:
                    float(token)
                except ValueError:
                    raise MeshFileError(f"{path}: point {seen // per_point} (value {seen % per_point + 1} of its "
                                        f"{per_point}) is {token.decode(errors='replace')!r}, not a number") from None
                seen += 1
    if seen < wanted:
        raise MeshFileError(f"{path}: its header declares {points} points of {per_point} values, but the file holds "
                            f"{seen // per_point}: cut short?")


def _compressed_pcd(path: str) -> bool:
    if os.path.splitext(path)[1].lower() != ".pcd":
        return False
    with open(path, "rb") as fh:
        return any(line.split()[:2] == [b"DATA", b"binary_compressed"] for line in fh.read(1 << 16).split(b"\n"))


def read_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, triangles (T, 3) int) of a mesh file open3d reads; MeshFileError when the
    file cannot be one (see the module docstring). A mesh with no triangles is returned as such: the callers
    say what that means for them."""
    check_regular_file(path)
    counts = _check_declared(path)
    _check_ascii_values(path)
    import open3d as o3d
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):   # our errors say what failed
        mesh = o3d.io.read_triangle_mesh(path)
    if not len(mesh.triangles):   # read again, letting open3d's reader (assimp for glTF) say why, above our error
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Warning):
            mesh = o3d.io.read_triangle_mesh(path)
    v, t = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.triangles)
    if len(t) and (t.min() < 0 or t.max() >= len(v)):
        raise MeshFileError(f"{path}: a face names vertex {int(t.max() if t.max() >= len(v) else t.min())}, but the "
                            f"file has {len(v)} vertices")
    if len(t) and ("vertex" in counts and len(v) < counts["vertex"] or "face" in counts and len(t) < counts["face"]):
        raise MeshFileError(f"{path}: its header declares {counts.get('vertex', '?')} vertices and "
                            f"{counts.get('face', '?')} faces, but only {len(v)} and {len(t)} could be read: cut short, or "
                            "a face open3d could not read?")
    return v, t


def read_points(path: str) -> np.ndarray:
    """(N, 3) points of a point-cloud file open3d reads (.ply without faces, .pcd), NaN and inf kept (the
    caller counts them); MeshFileError when the file cannot be one."""
    check_regular_file(path)
    counts = _check_declared(path)
    _check_ascii_values(path)
    import open3d as o3d
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        cloud = o3d.io.read_point_cloud(path, format=os.path.splitext(path)[1][1:].lower(),
                                        remove_nan_points=False, remove_infinite_points=False)
    pts = np.asarray(cloud.points)
    if len(pts) and "vertex" in counts and len(pts) < counts["vertex"]:
        raise MeshFileError(f"{path}: its header declares {counts['vertex']} points, but only {len(pts)} could be "
                            "read: cut short?")
    return pts
