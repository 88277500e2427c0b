"""PLY reading and writing for point clouds: the vertex x, y, z (and red, green, blue) of any PLY file.

Reads ASCII, binary little-endian and binary big-endian files with any extra vertex properties and any
other elements (faces, lists), because reconstructions come from many tools; writes binary little-endian
`float x, y, z` (+ `uchar red, green, blue`), the layout pycolmap's `export_PLY` and PCL use.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from .errors import EvalError

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
_BYTE_ORDERS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_COLOUR = ("red", "green", "blue")


@dataclass(frozen=True)
class _Property:
    name: str
    dtype: str  # numpy type code without byte order; for a list, the item type
    count_dtype: str | None = None  # the list length type; None for a scalar property


@dataclass(frozen=True)
class _Element:
    name: str
    count: int
    properties: tuple[_Property, ...]

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype is not None for p in self.properties)


@dataclass(frozen=True)
class PlyPoints:
    """The vertices of a PLY file: `xyz` (N, 3) float32 and `colour` (N, 3) uint8 or None."""

    xyz: np.ndarray
    colour: np.ndarray | None


def read_ply(path: str | os.PathLike) -> PlyPoints:
    """Read the vertex positions (and colours, if the file has red/green/blue) of a PLY file."""
    path = Path(path)
    try:
        handle = path.open("rb")
    except FileNotFoundError:
        raise EvalError(f"{path}: no such file") from None
    except OSError as err:
        raise EvalError(f"{path}: cannot open ({err.strerror})") from None
    with handle:
        byte_order, elements = _read_header(handle, path)
        vertex = next((e for e in elements if e.name == "vertex"), None)
        if vertex is None:
            raise EvalError(f"{path}: no 'vertex' element in the PLY header")
        scalars = {p.name for p in vertex.properties if p.count_dtype is None}
        missing = [axis for axis in "xyz" if axis not in scalars]
        if missing:
            raise EvalError(f"{path}: the PLY vertex element has no {'/'.join(missing)} property")
        if byte_order is None:
            columns = _read_ascii(handle, elements, vertex, path)
        else:
            columns = _read_binary(handle, elements, vertex, byte_order, path)
    xyz = np.empty((vertex.count, 3), np.float32)
    for i, axis in enumerate("xyz"):
        xyz[:, i] = columns[axis]
    colour = None
    if all(name in scalars for name in _COLOUR):
        colour = np.stack([np.clip(columns[name], 0, 255) for name in _COLOUR], axis=1).astype(np.uint8)
    return PlyPoints(xyz, colour)


def write_ply(path: str | os.PathLike, xyz: np.ndarray, colour: np.ndarray | None = None) -> None:
    """Write points (and uint8 colours) as a binary little-endian PLY."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colour is not None:
        fields += [(name, "u1") for name in _COLOUR]
    data = np.empty(len(xyz), fields)
    for i, axis in enumerate("xyz"):
        data[axis] = xyz[:, i]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}"]
    header += [f"property float {axis}" for axis in "xyz"]
    if colour is not None:
        for i, name in enumerate(_COLOUR):
            data[name] = colour[:, i]
        header += [f"property uchar {name}" for name in _COLOUR]
    header.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        data.tofile(f)


def _read_header(handle: BinaryIO, path: Path) -> tuple[str | None, list[_Element]]:
    """Parse the header up to `end_header`; returns the byte order ('<', '>' or None for ASCII) and elements."""
    if handle.readline().strip() != b"ply":
        raise EvalError(f"{path}: not a PLY file (it does not start with 'ply')")
    byte_order: str | None = None
    have_format = False
    elements: list[tuple[str, int, list[_Property]]] = []
    while True:
        raw = handle.readline()
        if not raw:
            raise EvalError(f"{path}: PLY header has no 'end_header' line")
        words = raw.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        keyword = words[0]
        if keyword == "end_header":
            break
        if keyword == "format":
            if len(words) < 2 or words[1] not in _BYTE_ORDERS:
                raise EvalError(f"{path}: unknown PLY format line {raw.strip()!r}")
            byte_order, have_format = _BYTE_ORDERS[words[1]], True
        elif keyword == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise EvalError(f"{path}: bad PLY element line {raw.strip()!r}")
            elements.append((words[1], int(words[2]), []))
        elif keyword == "property":
            if not elements:
                raise EvalError(f"{path}: PLY property before any element")
            prop = _parse_property(words, raw, path)
            if any(p.name == prop.name for p in elements[-1][2]):
                raise EvalError(
                    f"{path}: PLY element '{elements[-1][0]}' has two properties named '{prop.name}'"
                )
            elements[-1][2].append(prop)
        else:
            raise EvalError(f"{path}: unknown PLY header line {raw.strip()!r}")
    if not have_format:
        raise EvalError(f"{path}: PLY header has no 'format' line")
    return byte_order, [_Element(name, count, tuple(props)) for name, count, props in elements]


def _parse_property(words: list[str], raw: bytes, path: Path) -> _Property:
    if len(words) == 5 and words[1] == "list" and words[2] in _TYPES and words[3] in _TYPES:
        return _Property(words[4], _TYPES[words[3]], _TYPES[words[2]])
    if len(words) == 3 and words[1] in _TYPES:
        return _Property(words[2], _TYPES[words[1]])
    raise EvalError(f"{path}: bad PLY property line {raw.strip()!r}")


def _read_ascii(
    handle: BinaryIO, elements: list[_Element], vertex: _Element, path: Path
) -> dict[str, np.ndarray]:
    """ASCII PLY: one element row per line; rows of elements before the vertices are skipped."""
    lines = [line for line in handle.read().decode("ascii", errors="replace").splitlines() if line.strip()]
    start = sum(e.count for e in elements[: elements.index(vertex)])
    rows = lines[start : start + vertex.count]
    if len(rows) < vertex.count:
        raise EvalError(f"{path}: truncated: {vertex.count} vertices declared, {len(rows)} found")
    names = [p.name for p in vertex.properties]
    try:
        if vertex.has_lists:
            table = [_ascii_row(row, vertex.properties) for row in rows]
            return {
                p.name: np.array([r[i] for r in table], np.float64)
                for i, p in enumerate(vertex.properties)
                if p.count_dtype is None
            }
        values = np.loadtxt(rows, dtype=np.float64, ndmin=2) if rows else np.empty((0, len(names)))
    except (ValueError, IndexError) as err:
        raise EvalError(f"{path}: bad ASCII vertex data ({err})") from None
    if values.shape[1] != len(names):
        raise EvalError(
            f"{path}: ASCII vertex rows have {values.shape[1]} values, the header declares {len(names)}"
        )
    return {name: values[:, i] for i, name in enumerate(names)}


def _ascii_row(row: str, properties: tuple[_Property, ...]) -> list[float | None]:
    """One ASCII row with list properties: scalar values in property order, None for each list."""
    tokens, pos, out = row.split(), 0, []
    for prop in properties:
        if prop.count_dtype is None:
            out.append(float(tokens[pos]))
            pos += 1
        else:
            pos += 1 + int(tokens[pos])
            out.append(None)
    if pos != len(tokens):
        raise ValueError(f"row {row!r} does not match the header")
    return out


def _read_binary(
    handle: BinaryIO, elements: list[_Element], vertex: _Element, byte_order: str, path: Path
) -> dict[str, np.ndarray]:
    """Binary PLY: skip the elements before the vertices, then read the vertex table in one go."""
    offset = handle.tell()
    for element in elements[: elements.index(vertex)]:
        if element.has_lists:
            handle.seek(offset)
            _binary_rows(handle, element, byte_order, path)
            offset = handle.tell()
        else:
            offset += element.count * _table_dtype(element, byte_order).itemsize
    if vertex.has_lists:
        handle.seek(offset)
        return _binary_rows(handle, vertex, byte_order, path)
    table = np.fromfile(path, dtype=_table_dtype(vertex, byte_order), count=vertex.count, offset=offset)
    if len(table) < vertex.count:
        raise EvalError(f"{path}: truncated: {vertex.count} vertices declared, {len(table)} found")
    return {p.name: table[p.name] for p in vertex.properties}


def _table_dtype(element: _Element, byte_order: str) -> np.dtype:
    """The structured dtype of one row of an element without list properties."""
    return np.dtype([(p.name, byte_order + p.dtype) for p in element.properties])


def _binary_rows(handle: BinaryIO, element: _Element, byte_order: str, path: Path) -> dict[str, np.ndarray]:
    """Row-by-row read of an element with list properties (only faces before vertices or lists in vertices)."""
    columns = {p.name: np.empty(element.count, p.dtype) for p in element.properties if p.count_dtype is None}

    def read(dtype: str, count: int = 1) -> np.ndarray:
        size = np.dtype(dtype).itemsize * count
        data = handle.read(size)
        if len(data) < size:
            raise EvalError(f"{path}: truncated in element '{element.name}'")
        return np.frombuffer(data, byte_order + dtype, count)

    for row in range(element.count):
        for prop in element.properties:
            if prop.count_dtype is None:
                columns[prop.name][row] = read(prop.dtype)[0]
            else:
                read(prop.dtype, int(read(prop.count_dtype)[0]))
    return columns
