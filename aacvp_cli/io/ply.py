"""Binary little-endian PLY point clouds in the layout of COLMAP's ``fused.ply``.

Vertex properties: ``x y z nx ny nz`` (float) and ``red green blue`` (uchar), 27 bytes a point.
:class:`PlyWriter` streams chunks to a temporary file and patches the vertex count into the
header at :meth:`PlyWriter.close`, then renames the file into place; so a cloud of any size is
written without holding it in memory, and an interrupted run leaves no truncated PLY behind.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aacvp_cli.errors import InputError
from aacvp_cli.io.atomic import AtomicStream

VERTEX_DTYPE = np.dtype([
    ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
    ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
    ("red", "u1"), ("green", "u1"), ("blue", "u1"),
])
#: Width reserved for the vertex count in the header (patched in place at close).
_COUNT_WIDTH = 20
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2",
    "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}


@dataclass
class PointCloud:
    """A coloured point cloud: xyz (N, 3) float32, normals (N, 3) float32, colors (N, 3) uint8."""

    xyz: np.ndarray
    normals: np.ndarray
    colors: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)


def _header(count_field: str) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {count_field}"]
    lines += [f"property float {n}" for n in ("x", "y", "z", "nx", "ny", "nz")]
    lines += [f"property uchar {n}" for n in ("red", "green", "blue")]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def pack_vertices(xyz, normals=None, colors=None) -> np.ndarray:
    """(N,) structured ``VERTEX_DTYPE`` array; missing normals and colours are zeros."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    out = np.zeros(len(xyz), dtype=VERTEX_DTYPE)
    out["x"], out["y"], out["z"] = xyz.T
    if normals is not None:
        out["nx"], out["ny"], out["nz"] = np.asarray(normals, np.float32).reshape(-1, 3).T
    if colors is not None:
        out["red"], out["green"], out["blue"] = np.asarray(colors, np.uint8).reshape(-1, 3).T
    return out


class PlyWriter(AtomicStream):
    """Stream points into a PLY file; use as a context manager or call :meth:`close`.

    >>> with PlyWriter("scene.ply") as ply:          # doctest: +SKIP
    ...     ply.write(xyz, normals, colors)            # any number of chunks
    """

    def __init__(self, path: str | os.PathLike) -> None:
        super().__init__(path)
        head = _header("0".ljust(_COUNT_WIDTH))
        self._count_offset = head.index(b"element vertex ") + len(b"element vertex ")
        self._handle.write(head)

    def write(self, xyz, normals=None, colors=None) -> None:
        """Append points: xyz (N, 3), normals (N, 3) or None, colors (N, 3) uint8 or None."""
        self._check_open()
        vertices = pack_vertices(xyz, normals, colors)
        self._handle.write(vertices.tobytes())
        self.count += len(vertices)

    def close(self) -> int:
        """Patch the vertex count, move the file into place; returns the number of points."""
        count = str(self.count).ljust(_COUNT_WIDTH).encode("ascii")
        return self._finish([(self._count_offset, count)])


def write_ply(path: str | os.PathLike, xyz, normals=None, colors=None) -> None:
    """Write one cloud to ``path`` atomically (see :class:`PlyWriter` for streaming)."""
    with PlyWriter(path) as ply:
        ply.write(xyz, normals, colors)


def _parse_header(path: Path, raw: bytes) -> tuple[int, np.dtype, int]:
    """(vertex count, vertex dtype, byte offset of the vertex data) of a binary LE PLY."""
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise InputError(f"{path} is not a PLY file (no ply header).")
    offset = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    if "format binary_little_endian 1.0" not in [" ".join(line.split()) for line in lines]:
        raise InputError(f"{path} is not a binary little-endian PLY; convert it first.")
    count, fields, element = 0, [], None
    for words in (line.split() for line in lines):
        if words[:1] == ["element"]:
            if element == "vertex":
                break  # elements after the vertices are not needed
            element, count = words[1], int(words[2])
            if element != "vertex" and count:
                raise InputError(f"{path} stores '{element}' before its vertices; unsupported.")
        elif words[:1] == ["property"] and element == "vertex":
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                raise InputError(f"{path} has an unsupported vertex property: {' '.join(words)}.")
            fields.append((words[2], _PLY_TYPES[words[1]]))
    return count, np.dtype(fields), offset


def read_ply(path: str | os.PathLike) -> PointCloud:
    """Read the vertices of a binary little-endian PLY (normals/colours zero when absent)."""
    path = Path(path)
    try:
        with open(path, "rb") as handle:
            head = handle.read(1 << 16)
    except OSError as exc:
        raise InputError(f"Cannot read the PLY file {path}: {exc.strerror or exc}.") from exc
    count, dtype, offset = _parse_header(path, head)
    data = np.fromfile(path, dtype=dtype, count=count, offset=offset)
    if len(data) != count:
        raise InputError(f"{path} is truncated: expected {count} vertices, found {len(data)}.")
    names = dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise InputError(f"{path} has no x, y, z vertex properties.")

    def stack(keys, out_type):
        if set(keys) <= set(names):
            return np.stack([data[k] for k in keys], axis=1).astype(out_type)
        return np.zeros((count, 3), dtype=out_type)

    return PointCloud(xyz=stack(("x", "y", "z"), np.float32),
                      normals=stack(("nx", "ny", "nz"), np.float32),
                      colors=stack(("red", "green", "blue"), np.uint8))
