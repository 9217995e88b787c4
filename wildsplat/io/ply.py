"""Binary little-endian PLY: point clouds (xyz, normals, rgb, confidence) and any vertex table.

The reader accepts any PLY with a ``vertex`` element of scalar properties (ASCII or binary of
either endianness), which covers clouds from COLMAP, Open3D and 3DGS models.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from wildsplat.errors import WildsplatError
from wildsplat.io.atomic import atomic_file
from wildsplat.reconstruction import DenseCloud

_PLY_TYPES = {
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
_NUMPY_TO_PLY = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}


def write_vertices(path: str | Path, table: dict[str, NDArray[np.generic]], faces: NDArray[np.integer] | None = None) -> None:
    """Write columns of equal length as a binary little-endian PLY vertex element, atomically;
    ``faces`` ``(F, 3)`` vertex indices add a triangle ``face`` element (a mesh)."""
    names = list(table)
    n = len(next(iter(table.values()))) if table else 0
    if any(len(v) != n for v in table.values()):
        raise ValueError("PLY columns differ in length")
    dtype = np.dtype([(k, np.asarray(table[k]).dtype.newbyteorder("<")) for k in names])
    rows = np.empty(n, dtype=dtype)
    for k in names:
        rows[k] = table[k]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_NUMPY_TO_PLY[dtype[k].str[1:]]} {k}" for k in names]
    tris = b""
    if faces is not None:
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
        packed = np.empty(len(faces), np.dtype([("n", "u1"), ("v", "<i4", (3,))]))
        packed["n"], packed["v"] = 3, faces
        tris = packed.tobytes()
    header.append("end_header\n")
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        f.write("\n".join(header).encode("ascii"))
        f.write(rows.tobytes())
        f.write(tris)


def read_vertices(path: str | Path) -> dict[str, NDArray[np.generic]]:
    """Columns of the ``vertex`` element of a PLY file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            if f.readline().strip() != b"ply":
                raise WildsplatError(f"{path} is not a PLY file")
            fmt = ""
            elements: list[tuple[str, int, list[tuple[str, str]]]] = []
            while True:
                line = f.readline()
                if not line:
                    raise WildsplatError(f"{path}: PLY header has no end_header")
                words = line.decode("ascii").split()
                if not words or words[0] in ("comment", "obj_info"):
                    continue
                if words[0] == "end_header":
                    break
                if words[0] == "format":
                    fmt = words[1]
                elif words[0] == "element":
                    elements.append((words[1], int(words[2]), []))
                elif words[0] == "property":
                    if words[1] == "list":
                        if elements[-1][0] == "vertex":
                            raise WildsplatError(f"{path}: list properties on vertices are not supported")
                        elements[-1][2].append((words[-1], "list"))
                    else:
                        elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            if not elements or elements[0][0] != "vertex":
                raise WildsplatError(f"{path}: the first PLY element must be 'vertex'")
            _, n, props = elements[0]
            if fmt == "ascii":
                data = np.loadtxt(f, max_rows=n, ndmin=2)
                return {name: data[:, i].astype(dt) for i, (name, dt) in enumerate(props)}
            order = {"binary_little_endian": "<", "binary_big_endian": ">"}[fmt]
            dtype = np.dtype([(name, order + dt) for name, dt in props])
            raw = f.read(dtype.itemsize * n)
            if len(raw) != dtype.itemsize * n:
                raise WildsplatError(f"{path}: PLY file is truncated")
            rows = np.frombuffer(raw, dtype=dtype)
            return {name: rows[name].astype(rows[name].dtype.newbyteorder("=")) for name, _ in props}
    except (KeyError, ValueError, UnicodeDecodeError, IndexError) as exc:
        raise WildsplatError(f"{path}: unreadable PLY header ({exc})") from None


def write_cloud(path: str | Path, cloud: DenseCloud) -> None:
    """``x y z [nx ny nz] red green blue [confidence] [views]`` as float32 / uint8."""
    xyz = np.asarray(cloud.xyz, dtype=np.float32)
    table: dict[str, NDArray[np.generic]] = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}
    if cloud.normals is not None:
        nrm = np.asarray(cloud.normals, dtype=np.float32)
        table |= {"nx": nrm[:, 0], "ny": nrm[:, 1], "nz": nrm[:, 2]}
    rgb = np.asarray(cloud.rgb, dtype=np.uint8)
    table |= {"red": rgb[:, 0], "green": rgb[:, 1], "blue": rgb[:, 2]}
    if cloud.confidence is not None:
        table["confidence"] = np.asarray(cloud.confidence, dtype=np.float32)
    if cloud.views is not None:
        table["views"] = np.asarray(cloud.views, dtype=np.uint8)
    write_vertices(path, table)


def read_cloud(path: str | Path) -> DenseCloud:
    v = read_vertices(path)
    if not all(k in v for k in ("x", "y", "z")):
        raise WildsplatError(f"{path}: PLY vertices have no x, y, z")
    xyz = np.stack([v["x"], v["y"], v["z"]], axis=1).astype(np.float32)
    if all(k in v for k in ("red", "green", "blue")):
        rgb = np.stack([v["red"], v["green"], v["blue"]], axis=1).astype(np.uint8)
    else:
        rgb = np.full((len(xyz), 3), 128, dtype=np.uint8)
    normals = None
    if all(k in v for k in ("nx", "ny", "nz")):
        normals = np.stack([v["nx"], v["ny"], v["nz"]], axis=1).astype(np.float32)
    conf = v["confidence"].astype(np.float32) if "confidence" in v else None
    views = v["views"].astype(np.uint8) if "views" in v else None
    return DenseCloud(xyz, rgb, conf, normals, views)
