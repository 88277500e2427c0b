"""Writers (and readers for our own files) of the ETH3D scene format.

- COLMAP text calibration (cameras.txt, images.txt with empty POINTS2D lines, empty points3D.txt), with
  floats written in Python's shortest round-trip form so reading them back gives the exact values.
- Binary little-endian PLY point clouds with only `float x, y, z` (the scans) and PLY triangle meshes.
- The MeshLab project (scan_alignment.mlp) holding each scan's row-major global_T_scan matrix.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import XRefineError
from .cameras import PinholeCamera, Pose

CAMERA_ID = 0  # ETH3D numbers cameras (and images) from 0


def write_calibration(directory: Path, camera: PinholeCamera, poses: list[Pose], names: list[str]) -> None:
    """Write cameras.txt, images.txt and points3D.txt as ETH3D's dslr_calibration_undistorted holds them;
    image k (from 0) is the k-th pose and name."""
    directory.mkdir(parents=True, exist_ok=True)
    params = " ".join(repr(float(p)) for p in camera.params)
    (directory / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        "# Number of cameras: 1\n"
        f"{CAMERA_ID} PINHOLE {camera.width} {camera.height} {params}\n"
    )
    lines = [
        "# Image list with two lines of data per image:\n",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n",
        f"# Number of images: {len(poses)}, mean observations per image: 0\n",
    ]
    for k, (pose, name) in enumerate(zip(poses, names)):
        values = " ".join(repr(float(v)) for v in (*pose.qvec, *pose.tvec))
        lines.append(f"{k} {values} {CAMERA_ID} {name}\n\n")
    (directory / "images.txt").write_text("".join(lines))
    (directory / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n"
    )


def write_points_ply(path: Path, points: np.ndarray) -> None:
    """A binary little-endian PLY with only `float x, y, z` per vertex."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(points, "<f4").tobytes())


def write_mesh_ply(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """A binary little-endian PLY triangle mesh (float vertices, exact for float32-representable input)."""
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(triangles)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    faces = np.empty(len(triangles), dtype=[("n", "u1"), ("v", "<i4", 3)])
    faces["n"], faces["v"] = 3, triangles
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(np.ascontiguousarray(vertices, "<f4").tobytes())
        f.write(faces.tobytes())


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a PLY written by the writers above: vertices (N, 3) float64 and triangles (T, 3) or None."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise XRefineError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii")
    counts = dict(re.findall(r"element (\w+) (\d+)", header))
    if "binary_little_endian" not in header or "vertex" not in counts:
        raise XRefineError(f"{path}: expected a binary little-endian PLY with vertices")
    n = int(counts["vertex"])
    body = data[end + len(b"end_header\n") :]
    vertices = np.frombuffer(body, "<f4", count=3 * n).reshape(n, 3).astype(np.float64)
    if "face" not in counts:
        return vertices, None
    faces = np.frombuffer(
        body, dtype=[("n", "u1"), ("v", "<i4", 3)], count=int(counts["face"]), offset=12 * n
    )
    return vertices, faces["v"].astype(np.int64)


def write_mlp(path: Path, filenames: list[str], matrices: list[np.ndarray]) -> None:
    """A MeshLab project listing each scan with its row-major 4x4 global_T_scan."""
    lines = ["<!DOCTYPE MeshLabDocument>\n", "<MeshLabProject>\n", " <MeshGroup>\n"]
    for filename, matrix in zip(filenames, matrices):
        label = Path(filename).stem
        rows = "".join(" ".join(repr(float(v)) for v in row) + " \n" for row in np.asarray(matrix))
        lines += [
            f'  <MLMesh label="{label}" filename="{filename}">\n',
            "   <MLMatrix44>\n",
            rows,
            "</MLMatrix44>\n",
            "  </MLMesh>\n",
        ]
    lines += [" </MeshGroup>\n", " <RasterGroup/>\n", "</MeshLabProject>\n"]
    Path(path).write_text("".join(lines))


def read_mlp(path: Path) -> list[tuple[Path, np.ndarray]]:
    """(scan file, global_T_scan) pairs of the first MeshGroup; file names resolve against the .mlp's folder."""
    text = Path(path).read_text()
    group = re.search(r"<MeshGroup>(.*?)</MeshGroup>", text, re.S)
    if group is None:
        raise XRefineError(f"{path}: no <MeshGroup> in the MeshLab project")
    scans = []
    for filename, numbers in re.findall(
        r'<MLMesh[^>]*filename="([^"]+)"[^>]*>\s*<MLMatrix44>(.*?)</MLMatrix44>', group.group(1), re.S
    ):
        values = [float(v) for v in numbers.split()]
        if len(values) != 16:
            raise XRefineError(f"{path}: the matrix of {filename} has {len(values)} numbers, not 16")
        matrix = np.array(values).reshape(4, 4)
        if not np.array_equal(matrix[3], [0, 0, 0, 1]):
            raise XRefineError(f"{path}: the matrix of {filename} does not end with the row 0 0 0 1")
        scans.append((Path(path).parent / filename, matrix))
    return scans
