"""PLY and MeshLab project reading of eval_eth3d, on files written byte by byte in the tests."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from eval_eth3d import EvalError, load_scans, read_mlp, read_ply, write_ply

XYZ = [(1.5, -2.25, 3.0), (0.125, 4.0, -0.5), (7.0, 8.5, 9.75)]
RGB = [(10, 20, 30), (40, 50, 60), (70, 80, 255)]


def header(fmt: str, *lines: str) -> bytes:
    return (
        "\n".join(["ply", f"format {fmt} 1.0", "comment made by hand", *lines, "end_header"]) + "\n"
    ).encode()


def test_binary_little_endian_with_extra_properties_and_a_face_element(tmp_path):
    path = tmp_path / "le.ply"
    head = header(
        "binary_little_endian",
        "obj_info scanner test",
        "element vertex 3",
        "property double nx",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "property int flags",
        "element face 1",
        "property list uchar int vertex_indices",
    )
    body = b"".join(struct.pack("<dfffBBBi", 0.5, *p, *c, -7) for p, c in zip(XYZ, RGB))
    body += struct.pack("<Biii", 3, 0, 1, 2)
    path.write_bytes(head + body)
    points = read_ply(path)
    assert points.xyz.dtype == np.float32 and points.xyz.tolist() == [list(p) for p in XYZ]
    assert points.colour.tolist() == [list(c) for c in RGB]


def test_binary_big_endian_with_elements_before_the_vertices(tmp_path):
    """A list element (faces) and a scalar element before the vertices; doubles for x, y, z; no colour."""
    path = tmp_path / "be.ply"
    head = header(
        "binary_big_endian",
        "element face 2",
        "property list uchar int vertex_indices",
        "element camera 1",
        "property float fx",
        "property short id",
        "element vertex 3",
        "property double x",
        "property double y",
        "property double z",
        "property short quality",
    )
    body = (
        struct.pack(">Biii", 3, 0, 1, 2) + struct.pack(">Biiii", 4, 0, 1, 2, 0) + struct.pack(">fh", 500.0, 2)
    )
    body += b"".join(struct.pack(">dddh", *p, 9) for p in XYZ)
    path.write_bytes(head + body)
    points = read_ply(path)
    assert points.xyz.tolist() == [list(p) for p in XYZ]
    assert points.colour is None


def test_ascii_with_comments_crlf_other_order_and_lists(tmp_path):
    path = tmp_path / "ascii.ply"
    lines = [
        "ply",
        "format ascii 1.0",
        "comment z first",
        "element face 1",
        "property list uchar int vertex_indices",
        "element vertex 3",
        "property float z",
        "property float confidence",
        "property float x",
        "property float y",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "end_header",
        "3 0 1 2",
    ]
    lines += [f"{z} 0.9 {x} {y} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(XYZ, RGB)]
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())
    points = read_ply(path)
    assert points.xyz.tolist() == [list(p) for p in XYZ]
    assert points.colour.tolist() == [list(c) for c in RGB]


def test_ascii_and_binary_list_properties_inside_the_vertex_element(tmp_path):
    props = [
        "element vertex 2",
        "property float x",
        "property list uchar float extra",
        "property float y",
        "property float z",
    ]
    ascii_path = tmp_path / "a.ply"
    ascii_path.write_bytes(header("ascii", *props) + b"1 2 0.5 0.25 2 3\n4 0 5 6\n")
    binary_path = tmp_path / "b.ply"
    body = struct.pack("<fBffff", 1, 2, 0.5, 0.25, 2, 3) + struct.pack("<fBff", 4, 0, 5, 6)
    binary_path.write_bytes(header("binary_little_endian", *props) + body)
    assert read_ply(ascii_path).xyz.tolist() == [[1, 2, 3], [4, 5, 6]]
    assert read_ply(binary_path).xyz.tolist() == [[1, 2, 3], [4, 5, 6]]


def test_written_ply_is_binary_float_xyz_uchar_rgb(tmp_path):
    path = tmp_path / "out.ply"
    write_ply(path, np.array(XYZ, np.float32), np.array(RGB, np.uint8))
    data = path.read_bytes()
    head, body = data.split(b"end_header\n")
    assert head.decode().splitlines() == [
        "ply",
        "format binary_little_endian 1.0",
        "element vertex 3",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
    ]
    assert [struct.unpack_from("<fffBBB", body, 15 * i) for i in range(3)] == [
        p + c for p, c in zip(XYZ, RGB)
    ]
    assert len(body) == 45


@pytest.mark.parametrize(
    "content, message",
    [
        (b"PNG\x89 not a ply", "not a PLY file"),
        (b"ply\nformat binary_middle_endian 1.0\nend_header\n", "unknown PLY format"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no 'end_header'"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", "bad PLY property line"),
        (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no 'vertex' element"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nproperty float v\nend_header\n1 2\n",
            "vertex element has no x/y/z property",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
            "vertex element has no z property",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
            b"1 2 3\n",
            "truncated: 2 vertices declared, 1 found",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
            b"1 two 3\n",
            "bad ASCII vertex data",
        ),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
            b"property float z\nend_header\n" + struct.pack("<fff", 1, 2, 3),
            "truncated: 2 vertices declared, 1 found",
        ),
    ],
)
def test_bad_ply_files_give_one_line_naming_the_file(tmp_path, content, message):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(EvalError) as info:
        read_ply(path)
    assert str(info.value).startswith(f"{path}: ") and message in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_ply_file(tmp_path):
    with pytest.raises(EvalError, match=f"{tmp_path / 'nope.ply'}: no such file"):
        read_ply(tmp_path / "nope.ply")


def mlp_text(*meshes: tuple[str, str], extra_group: str = "") -> str:
    body = "".join(
        f'  <MLMesh label="{Path(name).stem}" filename="{name}">\n   <MLMatrix44>\n{matrix}</MLMatrix44>\n'
        f"  </MLMesh>\n"
        for name, matrix in meshes
    )
    return (
        f"<!DOCTYPE MeshLabDocument>\n<MeshLabProject>\n <MeshGroup>\n{body} </MeshGroup>\n{extra_group}"
        f" <RasterGroup/>\n</MeshLabProject>\n"
    )


IDENTITY = "1 0 0 0 \n0 1 0 0 \n0 0 1 0 \n0 0 0 1 \n"
SHIFTED = "0 -1 0 10.5 \n1 0 0 -2 \n0 0 1 0.25 \n0 0 0 1 \n"  # 90 deg about z, then (10.5, -2, 0.25)


def test_mlp_meshes_relative_paths_and_row_major_matrices(tmp_path):
    (tmp_path / "sub").mkdir()
    absolute = tmp_path / "abs.ply"
    other_group = (
        f' <MeshGroup>\n  <MLMesh label="x" filename="ignored.ply">\n   <MLMatrix44>\n{IDENTITY}'
        f"</MLMatrix44>\n  </MLMesh>\n </MeshGroup>\n"
    )
    path = tmp_path / "scan_alignment.mlp"
    path.write_text(
        mlp_text(
            ("scan1.ply", IDENTITY),
            ("sub/scan2.ply", SHIFTED),
            (str(absolute), IDENTITY),
            extra_group=other_group,
        )
    )
    meshes = read_mlp(path)
    assert [m.path for m in meshes] == [tmp_path / "scan1.ply", tmp_path / "sub" / "scan2.ply", absolute]
    assert [m.label for m in meshes] == ["scan1", "scan2", "abs"]
    assert meshes[1].global_T_mesh.dtype == np.float32
    assert meshes[1].global_T_mesh.tolist() == [
        [0, -1, 0, 10.5],
        [1, 0, 0, -2],
        [0, 0, 1, 0.25],
        [0, 0, 0, 1],
    ]


def test_load_scans_keeps_scanner_frame_points_and_their_transform(tmp_path):
    (tmp_path / "sub").mkdir()
    write_ply(tmp_path / "sub" / "scan2.ply", np.array([[1.0, 2.0, 3.0]], np.float32))
    path = tmp_path / "gt.mlp"
    path.write_text(mlp_text(("sub/scan2.ply", SHIFTED)))
    (scan,) = load_scans(path)
    assert scan.points.tolist() == [[1, 2, 3]]
    assert scan.global_points().tolist() == [[10.5 - 2, 1 - 2, 3.25]]
    assert scan.name == str(tmp_path / "sub" / "scan2.ply")


@pytest.mark.parametrize(
    "text, message",
    [
        (
            mlp_text(("s.ply", "1 0 0 0 0 1 0 0 0 0 1 0 0 0 1 1")),
            "has last row '0 0 1 1', expected '0 0 0 1'",
        ),
        (mlp_text(("s.ply", "1 0 0 0 0 1 0 0 0 0 1 0 0.5 0 0 1")), "has last row '0.5 0 0 1'"),
        (mlp_text(("s.ply", "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0")), "has 15 numbers, expected 16"),
        (mlp_text(("s.ply", "1 0 0 0 0 1 0 0 0 0 1 0 0 0 zero 1")), "contains a non-number"),
        (
            "<MeshLabProject><MeshGroup><MLMesh filename='s.ply'/></MeshGroup></MeshLabProject>",
            "has no <MLMatrix44>",
        ),
        ("<MeshLabProject><MeshGroup><MLMesh/></MeshGroup></MeshLabProject>", "has no filename"),
        ("<MeshLabProject><MeshGroup/></MeshLabProject>", "no <MLMesh> in the first <MeshGroup>"),
        ("<MeshLabProject></MeshLabProject>", "no <MeshGroup>"),
        ("<Project><MeshGroup/></Project>", "not a MeshLab project"),
        ("<MeshLabProject><MeshGroup>", "not a valid MeshLab project (XML error"),
    ],
)
def test_bad_mlp_files_give_one_line_naming_the_file(tmp_path, text, message):
    path = tmp_path / "bad.mlp"
    path.write_text(text)
    with pytest.raises(EvalError) as info:
        read_mlp(path)
    assert str(info.value).startswith(f"{path}: ") and message in str(info.value)
    assert "\n" not in str(info.value)


def test_missing_mlp_and_missing_scan_file(tmp_path):
    with pytest.raises(EvalError, match=f"{tmp_path / 'none.mlp'}: no such file"):
        read_mlp(tmp_path / "none.mlp")
    path = tmp_path / "gt.mlp"
    path.write_text(mlp_text(("scan1.ply", IDENTITY)))
    with pytest.raises(EvalError, match=f"{tmp_path / 'scan1.ply'}: no such file"):
        load_scans(path)
