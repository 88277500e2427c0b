"""MeshLab project (.mlp) reading: the scan files of the ground truth and their scanner-to-global transforms."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import EvalError


@dataclass(frozen=True)
class MeshEntry:
    """One `MLMesh`: its label, its file (resolved against the .mlp folder) and `global_T_mesh` (4x4 float32)."""

    label: str
    path: Path
    global_T_mesh: np.ndarray


def read_mlp(path: str | os.PathLike) -> list[MeshEntry]:
    """The meshes of the first `MeshGroup`, each with its row-major `MLMatrix44` (last row must be 0 0 0 1)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise EvalError(f"{path}: no such file") from None
    except ET.ParseError as err:
        raise EvalError(f"{path}: not a valid MeshLab project (XML error: {err})") from None
    except OSError as err:
        raise EvalError(f"{path}: cannot read ({err.strerror})") from None
    if root.tag != "MeshLabProject":
        raise EvalError(
            f"{path}: not a MeshLab project (root element <{root.tag}>, expected <MeshLabProject>)"
        )
    group = root.find("MeshGroup")
    if group is None:
        raise EvalError(f"{path}: no <MeshGroup> in the MeshLab project")
    meshes = group.findall("MLMesh")
    if not meshes:
        raise EvalError(f"{path}: no <MLMesh> in the first <MeshGroup>")
    return [_mesh_entry(mesh, number, path) for number, mesh in enumerate(meshes, start=1)]


def _mesh_entry(mesh: ET.Element, number: int, path: Path) -> MeshEntry:
    filename = mesh.get("filename")
    if not filename:
        raise EvalError(f"{path}: <MLMesh> number {number} has no filename attribute")
    matrix_element = mesh.find("MLMatrix44")
    if matrix_element is None:
        raise EvalError(f"{path}: <MLMesh> {filename!r} has no <MLMatrix44>")
    tokens = (matrix_element.text or "").split()
    if len(tokens) != 16:
        raise EvalError(f"{path}: <MLMatrix44> of {filename!r} has {len(tokens)} numbers, expected 16")
    try:
        matrix = np.array([float(token) for token in tokens], np.float32).reshape(4, 4)
    except ValueError:
        raise EvalError(f"{path}: <MLMatrix44> of {filename!r} contains a non-number") from None
    if not np.isfinite(matrix).all():
        raise EvalError(f"{path}: <MLMatrix44> of {filename!r} contains a non-finite number")
    if not np.array_equal(matrix[3], np.float32([0, 0, 0, 1])):
        last_row = " ".join(tokens[12:])
        raise EvalError(f"{path}: <MLMatrix44> of {filename!r} has last row '{last_row}', expected '0 0 0 1'")
    mesh_path = Path(filename)
    if not mesh_path.is_absolute():
        mesh_path = path.parent / mesh_path
    return MeshEntry(mesh.get("label") or filename, mesh_path, matrix)
