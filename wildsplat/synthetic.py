"""A deterministic synthetic scene with ground truth: the embedded default of ``wildsplat demo``.

A textured box with a sphere on top (the object) stands on a textured floor inside a textured
cylindrical wall (the background). Textures are real photographs shipped with scikit-image, so
SIFT finds features; every surface gets its own images, so there are no repeated patterns to
mismatch. Rendering is analytic ray casting: exact depth maps and object masks come with it.
World frame: z up, object near the origin, units of about a metre.

Over 400 lines: the scene (mesh, texture, cameras, renders, masks) and the inputs made from it
for tests and benchmarks (a run folder to train, pairwise pointmaps) share its geometry.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from wildsplat.geometry import look_at
from wildsplat.io.atomic import atomic_dir
from wildsplat.io.colmap import write_model
from wildsplat.io.ply import write_cloud
from wildsplat.io.transforms import write_transforms
from wildsplat.pointmap import PairPointmaps
from wildsplat.reconstruction import Camera, DenseCloud, Image, Point3D, Reconstruction
from wildsplat.runfolder import open_run

Array = NDArray[np.float64]


@dataclass(frozen=True)
class SceneConfig:
    num_views: int = 16
    """Cameras evenly spaced on a full orbit around the object. COLMAP registers all 16 (22.5
    degrees apart) and all 20, but only 4 of 10 (36 degrees): SIFT stops matching the box faces."""
    width: int = 512
    """Image width in pixels."""
    height: int = 384
    """Image height in pixels."""
    focal: float = 420.0
    """Focal length in pixels (a 63 degree horizontal field of view at 512 px)."""
    orbit_radius: float = 3.2
    """Distance of the cameras from the vertical axis through the object."""
    orbit_height: float = 1.7
    """Mean height of the cameras above the ground."""
    height_wobble: float = 0.25
    """Camera heights vary by this much along the orbit, so the cameras are not coplanar."""
    arc_degrees: float = 360.0
    """Length of the orbit; views are spread over it (a full circle by default)."""
    box_size: float = 1.0
    """Side of the textured box standing at the origin (the object)."""
    sphere_radius: float = 0.35
    """Radius of the sphere on top of the box."""
    wall_radius: float = 6.0
    """Radius of the cylindrical wall around the scene (the background)."""
    wall_height: float = 4.0
    """Height of that wall."""


_LIGHT = np.array([0.4, 0.3, 1.0]) / np.linalg.norm([0.4, 0.3, 1.0])
_SKY = np.array([200.0, 220.0, 240.0])


def _rgb(img: NDArray[np.generic], tint: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> NDArray[np.float32]:
    a = np.asarray(img)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    return np.asarray((a[..., :3].astype(np.float32) * np.array(tint, dtype=np.float32)).clip(0, 255), dtype=np.float32)


def _fit(img: NDArray[np.float32], width: int, height: int) -> NDArray[np.float32]:
    return np.asarray(cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA), dtype=np.float32)


def _textures() -> dict[str, NDArray[np.float32]]:
    from skimage import data

    retina, hubble = data.retina(), data.hubble_deep_field()
    wall_parts = [data.astronaut(), data.coffee(), data.rocket(), hubble[:436], retina[:705, :705]]
    wall = np.concatenate([_fit(_rgb(p), round(p.shape[1] * 256 / p.shape[0]), 256) for p in wall_parts], axis=1)
    tints = [
        (1.0, 0.8, 0.6),
        (0.7, 1.0, 0.7),
        (1.0, 0.6, 0.6),
        (0.8, 0.8, 1.0),
        (1.0, 1.0, 0.6),
        (0.6, 1.0, 1.0),
        (1.0, 0.7, 1.0),
        (0.9, 0.9, 0.9),
        (0.7, 0.8, 1.0),
    ]
    ground_parts = [
        data.gravel(),
        data.grass(),
        data.brick(),
        data.moon(),
        data.coins(),
        data.cell(),
        data.camera(),
        data.clock(),
        data.page(),
    ]
    tiles = [_fit(_rgb(p, t), 256, 256) for p, t in zip(ground_parts, tints, strict=True)]
    ground = np.concatenate([np.concatenate(tiles[r * 3 : r * 3 + 3], axis=1) for r in range(3)], axis=0)
    face = [data.chelsea(), data.immunohistochemistry(), retina[705:, :705], retina[705:, 705:], hubble[436:, 500:]]
    return {
        "wall": wall,
        "ground": ground,
        **{f"face{i}": _fit(_rgb(f), 192, 192) for i, f in enumerate(face)},
        "sphere": _fit(_rgb(retina[:705, 705:]), 256, 128),
    }


def _sample(tex: NDArray[np.float32], u: Array, v: Array, wrap: bool = False) -> NDArray[np.float32]:
    """Bilinear lookup at texture coordinates in [0, 1] (u right, v down)."""
    h, w = tex.shape[:2]
    n = len(u)
    if n == 0:
        return np.zeros((0, 3), dtype=np.float32)
    cols = 1024
    rows = (n + cols - 1) // cols
    mx = np.zeros(rows * cols, dtype=np.float32)
    my = np.zeros(rows * cols, dtype=np.float32)
    mx[:n], my[:n] = u * w - 0.5, v * h - 0.5
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REFLECT
    out = cv2.remap(tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
    return np.asarray(out, dtype=np.float32).reshape(-1, 3)[:n]


class SyntheticScene:
    """Geometry, textures and cameras of the scene; ``render`` gives image, depth and mask."""

    def __init__(self, config: SceneConfig = SceneConfig()) -> None:
        self.config = config
        self.textures = _textures()
        c = config
        self.box_min = np.array([-c.box_size / 2, -c.box_size / 2, 0.0])
        self.box_max = np.array([c.box_size / 2, c.box_size / 2, c.box_size])
        self.sphere_center = np.array([0.0, 0.0, c.box_size + 0.8 * c.sphere_radius])
        self.reconstruction = self._cameras()

    def _cameras(self) -> Reconstruction:
        c = self.config
        rec = Reconstruction()
        rec.cameras[1] = Camera(1, "PINHOLE", c.width, c.height, np.array([c.focal, c.focal, c.width / 2, c.height / 2]))
        step = c.arc_degrees / (c.num_views if c.arc_degrees >= 360.0 else max(c.num_views - 1, 1))
        target = np.array([0.0, 0.0, 0.6 * c.box_size])
        for i in range(c.num_views):
            a = np.radians(i * step)
            center = np.array(
                [c.orbit_radius * np.cos(a), c.orbit_radius * np.sin(a), c.orbit_height + c.height_wobble * np.sin(3 * a)]
            )
            R, t = look_at(center, target, up=np.array([0.0, 0.0, 1.0]))
            rec.images[i + 1] = Image.from_Rt(i + 1, f"view_{i:03d}.png", 1, R, t)
        return rec

    # ------------------------------------------------------------------ ray casting

    def _intersections(self, o: Array, d: Array) -> tuple[Array, NDArray[np.int64]]:
        """Nearest hit distance (in units of ``d``) and surface id (0 floor, 1 wall, 2 box, 3 sphere)."""
        c = self.config
        n = len(d)
        ts = np.full((4, n), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[:, 2]
            ts[0] = np.where((d[:, 2] < 0) & (t > 0), t, np.inf)
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = 2 * (o[0] * d[:, 0] + o[1] * d[:, 1])
            cc = o[0] ** 2 + o[1] ** 2 - c.wall_radius**2
            t = (-b + np.sqrt(np.maximum(b * b - 4 * a * cc, 0))) / (2 * a)
            z = o[2] + t * d[:, 2]
            ts[1] = np.where((t > 0) & (z >= 0) & (z <= c.wall_height), t, np.inf)
            t0 = (self.box_min - o) / d
            t1 = (self.box_max - o) / d
            tnear = np.minimum(t0, t1).max(axis=1)
            tfar = np.maximum(t0, t1).min(axis=1)
            ts[2] = np.where((tnear <= tfar) & (tnear > 0), tnear, np.inf)
            oc = o - self.sphere_center
            bb = d @ oc
            aa = (d * d).sum(1)
            disc = bb * bb - aa * (oc @ oc - c.sphere_radius**2)
            t = (-bb - np.sqrt(np.maximum(disc, 0))) / aa
            ts[3] = np.where((disc > 0) & (t > 0), t, np.inf)
        surf = np.argmin(ts, axis=0)
        tbest = ts[surf, np.arange(n)]
        surf[~np.isfinite(tbest)] = -1
        return tbest, surf

    def _shade(self, p: Array, surf: NDArray[np.int64]) -> NDArray[np.float32]:
        c = self.config
        tex = self.textures
        col = np.zeros((len(p), 3), dtype=np.float32)
        normal = np.zeros((len(p), 3))
        m = surf == 0
        col[m] = _sample(
            tex["ground"], (p[m, 0] + c.wall_radius) / (2 * c.wall_radius), (c.wall_radius - p[m, 1]) / (2 * c.wall_radius)
        )
        normal[m] = [0, 0, 1]
        m = surf == 1
        ang = np.arctan2(p[m, 1], p[m, 0])
        col[m] = _sample(tex["wall"], (ang + np.pi) / (2 * np.pi), 1 - p[m, 2] / c.wall_height, wrap=True)
        normal[m] = -np.stack([p[m, 0], p[m, 1], np.zeros(m.sum())], 1) / c.wall_radius
        m = np.flatnonzero(surf == 2)
        if len(m):
            local = (p[m] - (self.box_min + self.box_max) / 2) / (self.box_max - self.box_min) * 2
            axis = np.argmax(np.abs(local), axis=1)
            sign = np.sign(local[np.arange(len(m)), axis])
            normal[m, axis] = sign
            q = (local + 1) / 2
            faces = {
                0: (axis == 0) & (sign > 0),
                1: (axis == 1) & (sign > 0),
                2: (axis == 0) & (sign < 0),
                3: (axis == 1) & (sign < 0),
                4: axis == 2,
            }
            uv = {
                0: (q[:, 1], 1 - q[:, 2]),
                1: (1 - q[:, 0], 1 - q[:, 2]),
                2: (1 - q[:, 1], 1 - q[:, 2]),
                3: (q[:, 0], 1 - q[:, 2]),
                4: (q[:, 0], 1 - q[:, 1]),
            }
            for f, sel in faces.items():
                u, v = uv[f]
                col[m[sel]] = _sample(tex[f"face{f}"], u[sel], v[sel])
        m = surf == 3
        nrm = (p[m] - self.sphere_center) / c.sphere_radius
        normal[m] = nrm
        col[m] = _sample(
            tex["sphere"],
            (np.arctan2(nrm[:, 1], nrm[:, 0]) + np.pi) / (2 * np.pi),
            np.arccos(np.clip(nrm[:, 2], -1, 1)) / np.pi,
            wrap=True,
        )
        shade = 0.55 + 0.45 * np.clip(normal @ _LIGHT, 0, 1)
        col *= shade[:, None].astype(np.float32)
        col[surf < 0] = _SKY
        return col

    def render(self, image_id: int) -> tuple[NDArray[np.uint8], NDArray[np.float32], NDArray[np.bool_]]:
        """RGB image, z-depth map (scene units) and object mask of one camera."""
        im = self.reconstruction.images[image_id]
        cam = self.reconstruction.cameras[im.camera_id]
        w, h = cam.width, cam.height
        xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        rays = cam.pixels_to_rays(np.stack([xs.ravel(), ys.ravel()], 1))
        R = im.R
        d = rays @ R  # R.T @ ray for each row; z_cam = 1, so the hit distance is the z-depth
        o = im.center
        t, surf = self._intersections(o, d)
        p = o + t[:, None] * d
        col = self._shade(np.where(np.isfinite(t)[:, None], p, 0.0), surf)
        rgb = np.clip(np.round(col), 0, 255).astype(np.uint8).reshape(h, w, 3)
        depth = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(h, w)
        mask = (surf >= 2).reshape(h, w)
        return rgb, depth, mask

    # ------------------------------------------------------------------ ground-truth surface

    def sample_surface(self, n: int, seed: int = 0) -> NDArray[np.float64]:
        """``n`` points spread uniformly by area over the visible object surface."""
        rng = np.random.default_rng(seed)
        c = self.config
        s, r = c.box_size, c.sphere_radius
        box_area, sphere_area = 5 * s * s, 4 * np.pi * r * r
        pts = []
        count = 0
        while count < n:
            m = max(n, 1000)
            k = rng.random(m) < box_area / (box_area + sphere_area)
            face = rng.integers(0, 5, m)
            uv = rng.random((m, 2)) * s - s / 2
            box = np.zeros((m, 3))
            for f, (axis, val) in enumerate([(0, s / 2), (1, s / 2), (0, -s / 2), (1, -s / 2), (2, s)]):
                sel = face == f
                others = [a for a in range(3) if a != axis]
                box[sel, axis] = val
                box[sel, others[0]] = uv[sel, 0]
                box[sel, others[1]] = uv[sel, 1] + (s / 2 if others[1] == 2 else 0)
            sph = rng.normal(size=(m, 3))
            sph = self.sphere_center + r * sph / np.linalg.norm(sph, axis=1, keepdims=True)
            p = np.where(k[:, None], box, sph)
            inside_sphere = np.linalg.norm(p - self.sphere_center, axis=1) < r - 1e-9
            inside_box = np.all((p > self.box_min + 1e-9) & (p < self.box_max - 1e-9), axis=1)
            p = p[~np.where(k, inside_sphere, inside_box)]
            pts.append(p)
            count += len(p)
        return np.concatenate(pts)[:n]

    def surface_distance(self, points: Array) -> Array:
        """Distance of each point ``(N, 3)`` to the nearest surface of the scene (floor, wall,
        box, sphere); exact away from where the sphere enters the box."""
        c = self.config
        p = np.asarray(points, dtype=np.float64)
        floor = np.abs(p[:, 2])
        wall = np.hypot(np.abs(np.hypot(p[:, 0], p[:, 1]) - c.wall_radius), np.clip(p[:, 2] - c.wall_height, 0, None))
        centre, half = (self.box_min + self.box_max) / 2, (self.box_max - self.box_min) / 2
        q = np.abs(p - centre) - half
        box = np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0))
        sphere = np.abs(np.linalg.norm(p - self.sphere_center, axis=1) - c.sphere_radius)
        return np.minimum.reduce([floor, wall, box, sphere])

    @property
    def object_size(self) -> float:
        """The object's (box and sphere) largest extent: the box's side or its height with the sphere."""
        c = self.config
        return float(max(c.box_size, self.sphere_center[2] + c.sphere_radius))

    def sparse_model(self, per_view: int = 300, seed: int = 0) -> Reconstruction:
        """The true cameras with sparse points as a perfect SfM would give them: ``per_view``
        surface points back-projected from each view's true depth, tracked in every view that sees
        them unoccluded. For the stages after the cameras measured free of camera errors."""
        rng = np.random.default_rng(seed)
        rec = Reconstruction(self.reconstruction.cameras, {})
        renders = {iid: self.render(iid)[1] for iid in self.reconstruction.images}
        xyz = []
        for iid, im in self.reconstruction.images.items():
            cam = rec.cameras[im.camera_id]
            rows, cols = np.nonzero(renders[iid] > 0)
            pick = rng.choice(len(rows), size=min(per_view, len(rows)), replace=False)
            px = np.stack([cols[pick] + 0.5, rows[pick] + 0.5], 1)
            xyz.append(im.backproject(cam, px, renders[iid][rows[pick], cols[pick]]))
        pts = np.concatenate(xyz)
        tracks: list[list[tuple[int, int]]] = [[] for _ in pts]
        seen_by: dict[int, NDArray[np.int64]] = {}
        for iid, im in self.reconstruction.images.items():
            cam = rec.cameras[im.camera_id]
            uv, z = im.project(cam, pts)
            cols, rows = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
            inside = (z > 0) & (cols >= 0) & (cols < cam.width) & (rows >= 0) & (rows < cam.height)
            true = np.zeros(len(pts))
            true[inside] = renders[iid][rows[inside], cols[inside]]
            seen_by[iid] = np.flatnonzero(inside & (np.abs(true - z) < 0.01 * z))
            rec.images[iid] = Image(iid, im.name, im.camera_id, im.qvec, im.tvec, uv[seen_by[iid]], seen_by[iid] + 1)
            for k, pid in enumerate(seen_by[iid]):
                tracks[pid].append((iid, k))
        for pid, track in enumerate(tracks):
            if len(track) >= 2:
                rec.points3D[pid + 1] = Point3D(pts[pid], np.full(3, 128, np.uint8), 0.0, np.array(track, np.int64))
        for iid, im in rec.images.items():
            im.point3D_ids = np.where([len(tracks[p]) >= 2 for p in seen_by[iid]], seen_by[iid] + 1, -1).astype(np.int64)
        return rec


def noisy_dense_cloud(
    scene: SyntheticScene,
    num_surface: int = 1_500_000,
    num_background: int = 750_000,
    floater_fraction: float = 0.10,
    noise: float = 0.003,
    seed: int = 0,
) -> tuple[DenseCloud, NDArray[np.int8]]:
    """A dense cloud like a pointmap method gives, with labels: 0 object surface, 1 background
    (floor and wall points back-projected from the depth maps), 2 floaters (uniform in a box
    around the object). ``floater_fraction`` is relative to the other points; every point gets
    Gaussian noise of ``noise`` scene units."""
    rng = np.random.default_rng(seed)
    surface = scene.sample_surface(num_surface, seed=seed)
    rec = scene.reconstruction
    background = []
    per_view = num_background // len(rec.images) + 1
    for iid, im in rec.images.items():
        cam = rec.cameras[im.camera_id]
        _, depth, mask = scene.render(iid)
        rows, cols = np.nonzero(~mask & (depth > 0))
        pick = rng.choice(len(rows), size=min(per_view, len(rows)), replace=False)
        px = np.stack([cols[pick] + rng.random(len(pick)), rows[pick] + rng.random(len(pick))], 1)
        background.append(im.backproject(cam, px, depth[rows[pick], cols[pick]]))
    bg = np.concatenate(background)[:num_background]
    c = scene.config
    lo = np.array([-1.5 * c.box_size, -1.5 * c.box_size, 0.0])
    hi = np.array([1.5 * c.box_size, 1.5 * c.box_size, 2.5 * c.box_size])
    floaters = rng.uniform(lo, hi, (int(floater_fraction * (len(surface) + len(bg))), 3))
    xyz = np.concatenate([surface, bg, floaters])
    xyz += rng.normal(0, noise, xyz.shape)
    labels = np.concatenate([np.zeros(len(surface)), np.ones(len(bg)), np.full(len(floaters), 2)]).astype(np.int8)
    rgb = np.full((len(xyz), 3), 128, dtype=np.uint8)
    return DenseCloud(xyz.astype(np.float32), rgb), labels


def write_scene(out: str | Path, config: SceneConfig = SceneConfig(), progress: bool = True) -> SyntheticScene:
    """Render every view into ``out``: ``images/``, ``masks/`` (COLMAP naming), ``depths/`` and
    the ground truth as ``transforms.json`` (nerfstudio layout) plus ``scene.json``."""
    scene = SyntheticScene(config)
    out = Path(out)
    with atomic_dir(out) as tmp:
        for sub in ("images", "masks", "depths"):
            (tmp / sub).mkdir()
        for iid, im in tqdm(scene.reconstruction.images.items(), desc="render synthetic views", disable=not progress):
            rgb, depth, mask = scene.render(iid)
            cv2.imwrite(str(tmp / "images" / im.name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            cv2.imwrite(str(tmp / "masks" / f"{im.name}.png"), mask.astype(np.uint8) * 255)
            np.save(tmp / "depths" / f"{Path(im.name).stem}.npy", depth)
        write_transforms(scene.reconstruction, tmp / "transforms.json", ply_file_path=None, mask_dir="masks", depth_dir="depths")
        (tmp / "scene.json").write_text(json.dumps({"generator": "wildsplat.synthetic", **asdict(config)}, indent=2))
    return scene


def write_training_run(
    out: str | Path, config: SceneConfig = SceneConfig(), num_points: int = 200_000, seed: int = 0
) -> SyntheticScene:
    """A run folder with the true cameras, as ``wildsplat export`` writes it: ``images/``,
    ``sparse/0`` (PINHOLE) and ``points3D.ply`` (coloured points back-projected from the true
    depth maps). Splat training on it measures the trainer alone, free of camera errors."""
    scene = SyntheticScene(config)
    rec = scene.reconstruction
    rng = np.random.default_rng(seed)
    with open_run(out) as run, run.writing(run.images, run.sparse, run.ply), atomic_dir(run.images) as images:
        xyz, rgb = [], []
        per_view = num_points // len(rec.images) + 1
        for iid, im in rec.images.items():
            cam = rec.cameras[im.camera_id]
            image, depth, _ = scene.render(iid)
            cv2.imwrite(str(images / im.name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            rows, cols = np.nonzero(depth > 0)
            pick = rng.choice(len(rows), size=min(per_view, len(rows)), replace=False)
            px = np.stack([cols[pick] + 0.5, rows[pick] + 0.5], 1)
            xyz.append(im.backproject(cam, px, depth[rows[pick], cols[pick]]))
            rgb.append(image[rows[pick], cols[pick]])
        write_model(rec, run.sparse)
        write_cloud(run.ply, DenseCloud(np.concatenate(xyz).astype(np.float32), np.concatenate(rgb)))
    return scene


def synthetic_pointmaps(
    scene: SyntheticScene, pairs: list[tuple[int, int]], noise: float = 0.01, seed: int = 0
) -> tuple[list[PairPointmaps], NDArray[np.uint8]]:
    """Pairwise pointmaps as a perfect pointmap network would predict them, for image indices
    ``pairs`` (0-based, in image-id order): both images' true points in camera i's frame, times a
    random scale per pair (0.5 to 2), with Gaussian noise of ``noise`` times each point's distance;
    confidence 1 where a surface was hit, 0 on the sky. Also returns the images ``(N, H, W, 3)``."""
    rng = np.random.default_rng(seed)
    rec = scene.reconstruction
    ids = sorted(rec.images)
    cam = rec.cameras[rec.images[ids[0]].camera_id]
    h, w = cam.height, cam.width
    xs, ys = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    pixels = np.stack([xs.ravel(), ys.ravel()], 1)
    world, valid, images = [], [], []
    for iid in ids:
        rgb, depth, _ = scene.render(iid)
        world.append(rec.images[iid].backproject(cam, pixels, depth.ravel()))
        valid.append(depth.reshape(-1) > 0)
        images.append(rgb)
    out = []
    for i, j in pairs:
        im = rec.images[ids[i]]
        s = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
        maps = []
        for k in (i, j):
            p = world[k] @ im.R.T + im.tvec
            p = p + rng.normal(0, 1, p.shape) * noise * np.linalg.norm(p, axis=1, keepdims=True)
            maps.append((s * p).reshape(h, w, 3).astype(np.float32))
        out.append(
            PairPointmaps(
                i, j, maps[0], maps[1], valid[i].reshape(h, w).astype(np.float32), valid[j].reshape(h, w).astype(np.float32)
            )
        )
    return out, np.stack(images)
