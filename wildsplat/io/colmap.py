"""COLMAP sparse models (``cameras``, ``images``, ``points3D``) in text and binary.

The byte layout is COLMAP's (src/colmap/scene/reconstruction_io.cc). COLMAP 4 also writes
``rigs`` and ``frames``; for single-camera rigs those add nothing, and COLMAP, pycolmap and the
3DGS/2DGS/gsplat/nerfstudio loaders all read a model without them, so we write the three
classic files only and refuse models whose rigs are not trivial.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

import numpy as np

from wildsplat.errors import WildsplatError
from wildsplat.io.atomic import atomic_dir
from wildsplat.reconstruction import Camera, Image, Point3D, Reconstruction, camera_model

INVALID_POINT3D_ID = -1


def detect_format(folder: Path) -> str:
    if all((folder / f"{n}.bin").exists() for n in ("cameras", "images", "points3D")):
        return "bin"
    if all((folder / f"{n}.txt").exists() for n in ("cameras", "images", "points3D")):
        return "txt"
    raise WildsplatError(f"{folder} holds no COLMAP model (cameras, images and points3D as .bin or .txt)")


def find_model(path: Path) -> Path | None:
    """Where the model of ``path`` lies: a run folder's ``sparse/0``, or ``path`` itself when it
    is a COLMAP model folder; None when neither holds one."""
    for candidate in (path / "sparse" / "0", path):
        if (candidate / "images.bin").exists() or (candidate / "images.txt").exists():
            return candidate
    return None


def read_model(folder: str | Path) -> Reconstruction:
    """Read a COLMAP sparse model folder, binary preferred over text."""
    folder = Path(folder)
    if not folder.is_dir():
        raise WildsplatError(f"{folder} is not a folder")
    fmt = detect_format(folder)
    try:
        rec = _read_binary(folder) if fmt == "bin" else _read_text(folder)
    except (struct.error, ValueError, IndexError, UnicodeDecodeError) as exc:
        raise WildsplatError(f"{folder}: corrupt COLMAP {fmt} model ({exc})") from None
    _check_rigs(folder, fmt)
    return rec


def write_model(rec: Reconstruction, folder: str | Path, fmt: str = "bin") -> None:
    """Write ``rec`` to ``folder`` atomically (the folder is replaced as a whole).

    ``fmt`` is ``bin``, ``txt`` or ``both``.
    """
    if fmt not in ("bin", "txt", "both"):
        raise WildsplatError(f"unknown COLMAP format {fmt!r} (use bin, txt or both)")
    rec.validate()
    with atomic_dir(folder) as tmp:
        if fmt in ("bin", "both"):
            _write_binary(rec, tmp)
        if fmt in ("txt", "both"):
            _write_text(rec, tmp)


def _check_rigs(folder: Path, fmt: str) -> None:
    rigs = folder / f"rigs.{fmt}"
    if not rigs.exists():
        return
    if fmt == "txt":
        lines = [ln for ln in rigs.read_text().splitlines() if ln and not ln.startswith("#")]
        multi = any(int(ln.split()[1]) > 1 for ln in lines)
    else:
        with open(rigs, "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            multi = False
            for _ in range(n):
                _rig_id, num_sensors = struct.unpack("<II", f.read(8))
                if num_sensors > 1:
                    multi = True
                    break
                f.read(8)  # reference sensor (type, id)
    if multi:
        raise WildsplatError(f"{folder}: multi-sensor rigs are not supported")


# ----------------------------------------------------------------------------- text


def _data_lines(path: Path) -> list[str]:
    return [ln.strip() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def _read_text(folder: Path) -> Reconstruction:
    rec = Reconstruction()
    for ln in _data_lines(folder / "cameras.txt"):
        el = ln.split()
        cid = int(el[0])
        rec.cameras[cid] = Camera(cid, el[1], int(el[2]), int(el[3]), np.array(el[4:], dtype=np.float64))
    # images.txt has two lines an image; the second may be empty, so don't drop blank lines.
    lines = [ln for ln in (folder / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    for head, pts in zip(lines[0::2], lines[1::2], strict=False):
        el = head.split(maxsplit=9)
        if len(el) < 10:
            continue
        iid = int(el[0])
        obs = np.array(pts.split(), dtype=np.float64).reshape(-1, 3)
        rec.images[iid] = Image(
            iid,
            el[9],
            int(el[8]),
            np.array(el[1:5], dtype=np.float64),
            np.array(el[5:8], dtype=np.float64),
            obs[:, :2],
            obs[:, 2].astype(np.int64),
        )
    for ln in _data_lines(folder / "points3D.txt"):
        el = ln.split()
        pid = int(el[0])
        rec.points3D[pid] = Point3D(
            np.array(el[1:4], dtype=np.float64),
            np.array(el[4:7], dtype=np.uint8),
            float(el[7]),
            np.array(el[8:], dtype=np.int64).reshape(-1, 2),
        )
    return rec


def _write_text(rec: Reconstruction, folder: Path) -> None:
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(rec.cameras)}",
    ]
    for cam in rec.cameras.values():
        lines.append(" ".join([str(cam.id), cam.model, str(cam.width), str(cam.height), *map(repr, cam.params.tolist())]))
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")

    lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {len(rec.images)}",
    ]
    for im in rec.images.values():
        pose = map(repr, [*im.qvec.tolist(), *im.tvec.tolist()])
        lines.append(" ".join([str(im.id), *pose, str(im.camera_id), im.name]))
        lines.append(" ".join(f"{x!r} {y!r} {int(p)}" for (x, y), p in zip(im.keypoints.tolist(), im.point3D_ids, strict=True)))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")

    lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {len(rec.points3D)}",
    ]
    for pid, pt in rec.points3D.items():
        lines.append(
            " ".join(
                [str(pid), *map(repr, pt.xyz.tolist()), *map(str, pt.rgb.tolist()), repr(float(pt.error))]
                + [str(int(v)) for v in pt.track.reshape(-1)]
            )
        )
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- binary


def _read(f: BinaryIO, fmt: str) -> tuple[int | float, ...]:
    size = struct.calcsize(fmt)
    data = f.read(size)
    if len(data) != size:
        raise ValueError("unexpected end of file")
    return struct.unpack(fmt, data)


def _read_binary(folder: Path) -> Reconstruction:
    rec = Reconstruction()
    with open(folder / "cameras.bin", "rb") as f:
        (n,) = _read(f, "<Q")
        for _ in range(int(n)):
            cid, mid, w, h = _read(f, "<IiQQ")
            model = camera_model(int(mid))
            params = _read(f, f"<{len(model.params)}d")
            rec.cameras[int(cid)] = Camera(int(cid), model.name, int(w), int(h), np.array(params))
    with open(folder / "images.bin", "rb") as f:
        (n,) = _read(f, "<Q")
        for _ in range(int(n)):
            iid, qw, qx, qy, qz, tx, ty, tz, cid = _read(f, "<I7dI")
            name = bytearray()
            while (c := f.read(1)) != b"\x00":
                if not c:
                    raise ValueError("unterminated image name")
                name += c
            (npts,) = _read(f, "<Q")
            raw = f.read(24 * int(npts))
            if len(raw) != 24 * int(npts):
                raise ValueError("unexpected end of file")
            obs = np.frombuffer(raw, dtype=np.dtype([("xy", "<f8", 2), ("id", "<i8")]))
            rec.images[int(iid)] = Image(
                int(iid),
                name.decode("utf-8"),
                int(cid),
                np.array([qw, qx, qy, qz]),
                np.array([tx, ty, tz]),
                obs["xy"].copy(),
                obs["id"].astype(np.int64),
            )
    with open(folder / "points3D.bin", "rb") as f:
        (n,) = _read(f, "<Q")
        for _ in range(int(n)):
            pid, x, y, z, r, g, b, err, tlen = _read(f, "<Q3d3BdQ")
            raw = f.read(8 * int(tlen))
            if len(raw) != 8 * int(tlen):
                raise ValueError("unexpected end of file")
            track = np.frombuffer(raw, dtype="<u4").reshape(-1, 2).astype(np.int64)
            rec.points3D[int(pid)] = Point3D(np.array([x, y, z]), np.array([r, g, b], dtype=np.uint8), float(err), track)
    return rec


def _write_binary(rec: Reconstruction, folder: Path) -> None:
    with open(folder / "cameras.bin", "wb") as f:
        f.write(struct.pack("<Q", len(rec.cameras)))
        for cam in rec.cameras.values():
            f.write(struct.pack("<IiQQ", cam.id, camera_model(cam.model).model_id, cam.width, cam.height))
            f.write(cam.params.astype("<f8").tobytes())
    with open(folder / "images.bin", "wb") as f:
        f.write(struct.pack("<Q", len(rec.images)))
        for im in rec.images.values():
            f.write(struct.pack("<I7dI", im.id, *im.qvec.tolist(), *im.tvec.tolist(), im.camera_id))
            f.write(im.name.encode("utf-8") + b"\x00")
            f.write(struct.pack("<Q", len(im.keypoints)))
            obs = np.empty(len(im.keypoints), dtype=np.dtype([("xy", "<f8", 2), ("id", "<i8")]))
            obs["xy"], obs["id"] = im.keypoints, im.point3D_ids
            f.write(obs.tobytes())
    with open(folder / "points3D.bin", "wb") as f:
        f.write(struct.pack("<Q", len(rec.points3D)))
        for pid, pt in rec.points3D.items():
            f.write(struct.pack("<Q3d3BdQ", pid, *pt.xyz.tolist(), *pt.rgb.tolist(), float(pt.error), len(pt.track)))
            f.write(pt.track.astype("<u4").tobytes())
