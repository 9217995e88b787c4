"""Global alignment of pairwise pointmaps (DUSt3R's, Wang et al. 2024), our own, in PyTorch.

Unknowns: per image a depth map (log), a camera-to-world pose (quaternion, centre) and a focal
length (log; the principal point stays at the image centre); per pair a similarity (quaternion,
translation, log scale) that carries the pair's pointmaps into the world. The loss is the
confidence-weighted distance between every image's world points and each pair's transformed
pointmaps of it. Pair scales are normalised to a geometric mean of 1, so the scene cannot
shrink to a point. The start comes from a maximum spanning tree over pair confidences: the
pairs of the tree chain the cameras together by their poses within each pair (PnP of a pair's
pointmap of its second image; the scale from comparing depths), which is most of the answer;
Adam with a cosine schedule then makes every pair agree.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree
from tqdm import tqdm

from wildsplat.errors import WildsplatError
from wildsplat.geometry import rotmat_to_qvec, umeyama
from wildsplat.pointmap import AlignConfig, PairPointmaps
from wildsplat.reconstruction import Camera, DenseCloud, Image, Reconstruction
from wildsplat.splat.render import quat_to_rotmat

log = logging.getLogger(__name__)


@dataclass
class Alignment:
    R: NDArray[np.float64]
    """``(N, 3, 3)`` world-to-camera rotations."""
    t: NDArray[np.float64]
    focals: NDArray[np.float64]
    depths: NDArray[np.float32]
    """``(N, H, W)``."""
    points: NDArray[np.float32]
    """``(N, H, W, 3)`` world points."""
    confidence: NDArray[np.float32]
    """``(N, H, W)``: each pixel's highest confidence over the pairs that contain its image."""
    edges: list[tuple[float, NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=list)
    """Per pair, the similarity ``(s, R, t)`` that carries its pointmaps into the world."""
    losses: list[float] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    own: list[int] = field(default_factory=list)
    """Per image, its own-frame pair: of the pairs that have it first, the most confident."""

    def reconstruction(
        self, names: list[str], colors: NDArray[np.uint8] | None = None, min_confidence: float = 0.0
    ) -> Reconstruction:
        """Cameras (PINHOLE, principal point at the centre), poses and the dense cloud of the pixels
        whose best confidence exceeds ``min_confidence``."""
        n, h, w = self.depths.shape
        rec = Reconstruction()
        for k in range(n):
            rec.cameras[k + 1] = Camera(k + 1, "PINHOLE", w, h, np.array([self.focals[k], self.focals[k], w / 2, h / 2]))
            rec.images[k + 1] = Image.from_Rt(k + 1, names[k], k + 1, self.R[k], self.t[k])
        keep = self.confidence > min_confidence
        rgb = np.full((n, h, w, 3), 128, np.uint8) if colors is None else colors
        rec.dense = DenseCloud(self.points[keep].astype(np.float32), rgb[keep], self.confidence[keep].astype(np.float32))
        return rec


def _rays(h: int, w: int) -> torch.Tensor:
    """Pixel offsets from the image centre ``(H*W, 2)``, COLMAP pixel centres."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
    return torch.stack([xs.reshape(-1) - w / 2, ys.reshape(-1) - h / 2], -1)


def focal_from_pointmap(pts: NDArray[np.float64], conf: NDArray[np.float64], h: int, w: int) -> float:
    """Least-squares focal that projects a camera-frame pointmap onto its pixels (centred principal point)."""
    uv = _rays(h, w).numpy()
    z = pts[:, 2]
    ok = (z > 1e-9) & (conf > 0)
    proj = pts[ok, :2] / z[ok, None]
    wgt = conf[ok][:, None]
    return float((wgt * uv[ok] * proj).sum() / max((wgt * proj * proj).sum(), 1e-12))


def _procrustes(
    src: NDArray[np.float64], dst: NDArray[np.float64], weight: NDArray[np.float64]
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Scale, rotation and translation with ``dst ~ s R src + t`` from the best-weighted points."""
    finite = np.isfinite(src).all(1) & np.isfinite(dst).all(1) & (weight > 0)
    if finite.sum() < 3:
        raise WildsplatError("a pair has fewer than 3 confident points: its pointmaps cannot be aligned")
    keep = finite & (weight >= np.quantile(weight[finite], 0.5))  # the more confident half
    sim = umeyama(src[keep], dst[keep], with_scale=True)
    for _ in range(3):  # trimmed refits: gross depth outliers would tilt a least-squares rotation
        res = np.linalg.norm(sim.scale * src @ sim.R.T + sim.t - dst, axis=1)
        inliers = keep & (res <= 3.0 * np.median(res[keep]))
        if inliers.sum() < 3:
            break
        sim = umeyama(src[inliers], dst[inliers], with_scale=True)
    return float(sim.scale), sim.R, sim.t


def _pnp(
    points: NDArray[np.float64], weight: NDArray[np.float64], focal: float, h: int, w: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """Camera-to-frame rotation and centre of the camera whose pixels see ``points`` (a pointmap
    in some frame), by RANSAC PnP and Levenberg-Marquardt on its more confident half; None when
    too few points agree."""
    ok = np.isfinite(points).all(1) & (weight > 0)
    if ok.sum() < 12:
        return None
    ok &= weight >= np.quantile(weight[ok], 0.5)
    idx = np.flatnonzero(ok)
    idx = idx[np.linspace(0, len(idx) - 1, min(len(idx), 4000)).astype(np.int64)]
    obj, img = points[idx], _rays(h, w).numpy()[idx]
    K = np.array([[focal, 0.0, 0.0], [0.0, focal, 0.0], [0.0, 0.0, 1.0]])
    threshold = max(1.0, 0.005 * max(h, w))
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, K, None, iterationsCount=300, reprojectionError=threshold, flags=cv2.SOLVEPNP_EPNP
    )
    if not found or inliers is None or len(inliers) < 12:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj[inliers[:, 0]], img[inliers[:, 0]], K, None, rvec, tvec)
    R = np.asarray(cv2.Rodrigues(rvec)[0], np.float64)
    return R.T, -R.T @ np.asarray(tvec, np.float64).ravel()


def _depth_ratio(world: NDArray[np.float64], local: NDArray[np.float64], mask: NDArray[np.bool_]) -> float:
    """Median ratio of distances from the camera (world over pair frame) of the pixels in ``mask``."""
    a, b = np.linalg.norm(world, axis=1), np.linalg.norm(local, axis=1)
    ok = mask & np.isfinite(a) & np.isfinite(b) & (b > 1e-12)
    if ok.sum() < 3:
        raise WildsplatError("a pair has fewer than 3 confident points: its pointmaps cannot be aligned")
    return float(np.median(a[ok] / b[ok]))


def _mst_order(n: int, scores: dict[tuple[int, int], float]) -> list[tuple[int, int]]:
    """Tree edges (parent, child) of a maximum spanning tree, in breadth-first order from the best-connected image."""
    rows, cols, vals = [], [], []
    for (i, j), s in scores.items():
        rows.append(i)
        cols.append(j)
        vals.append(-s - 1.0)  # negative: scipy finds minimum trees; the offset keeps weights non-zero
    tree = minimum_spanning_tree(coo_matrix((vals, (rows, cols)), shape=(n, n))).tocoo()
    adj: dict[int, list[int]] = {k: [] for k in range(n)}
    for i, j in zip(tree.row, tree.col, strict=True):
        adj[int(i)].append(int(j))
        adj[int(j)].append(int(i))
    total = np.zeros(n)
    for (i, j), s in scores.items():
        total[[i, j]] += s
    root = int(np.argmax(total))
    order, seen, queue = [], {root}, deque([root])
    while queue:
        a = queue.popleft()
        for b in sorted(adj[a], key=lambda b: -scores.get((min(a, b), max(a, b)), 0.0)):
            if b not in seen:
                seen.add(b)
                order.append((a, b))
                queue.append(b)
    if len(seen) < n:
        missing = sorted(set(range(n)) - seen)
        raise WildsplatError(f"the pair graph does not connect every image: images {missing} are in no pair with the rest")
    return [(root, root), *order]


class _WeightedDistance(torch.autograd.Function):
    """``sum(w * |a - b|)`` with its gradient written out: autograd's generic norm backward
    (masking zero norms, several temporaries) was a third of every alignment step."""

    @staticmethod
    def forward(ctx, a, b, w):  # type: ignore[no-untyped-def, override]
        diff = a - b
        dist = torch.linalg.vector_norm(diff, dim=-1)
        ctx.save_for_backward(diff, dist, w)
        return (w * dist).sum()

    @staticmethod
    def backward(ctx, grad):  # type: ignore[no-untyped-def, override]
        diff, dist, w = ctx.saved_tensors
        g = diff * (grad * w / dist.clamp(min=1e-12))[..., None]
        return g, -g, None


def global_align(pairs: list[PairPointmaps], num_images: int, cfg: AlignConfig | None = None, progress: bool = True) -> Alignment:
    """Poses, focals and depth maps of ``num_images`` images from their pairwise pointmaps
    (``cfg`` None: the defaults of ``AlignConfig``)."""
    cfg = cfg or AlignConfig()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    if not pairs:
        raise WildsplatError("global alignment needs at least one pair of pointmaps")
    h, w = pairs[0].pts_i.shape[:2]
    t0 = time.perf_counter()
    f64 = torch.float64
    ei = torch.tensor([p.i for p in pairs])
    ej = torch.tensor([p.j for p in pairs])
    pts = torch.stack(
        [torch.stack([torch.from_numpy(p.pts_i.reshape(-1, 3)), torch.from_numpy(p.pts_j.reshape(-1, 3))]) for p in pairs]
    ).to(f64)
    conf = torch.stack(
        [torch.stack([torch.from_numpy(p.conf_i.reshape(-1)), torch.from_numpy(p.conf_j.reshape(-1))]) for p in pairs]
    ).to(f64)
    pts = torch.nan_to_num(pts)
    ft = torch.float32  # the optimisation runs in float32: twice as fast, and ample for pixel-level fits
    # ---- initialisation along a maximum spanning tree
    scores: dict[tuple[int, int], float] = {}
    best_edge: dict[tuple[int, int], int] = {}
    for e, p in enumerate(pairs):
        key = (min(p.i, p.j), max(p.i, p.j))
        s = float(conf[e, 0].mean() * conf[e, 1].mean())
        if s > scores.get(key, -1.0):
            scores[key], best_edge[key] = s, e
    own: dict[int, int] = {}
    for e, p in enumerate(pairs):  # each image's own-frame pointmap: its most confident pair where it comes first
        if p.i not in own or conf[e, 0].mean() > conf[own[p.i], 0].mean():
            own[p.i] = e
    for k in range(num_images):
        if k not in own:
            raise WildsplatError(f"image {k} is never the first image of a pair: use a symmetric pair graph")
    order = _mst_order(num_images, scores)
    focals = [
        cfg.focal if cfg.focal is not None else focal_from_pointmap(pts[own[k], 0].numpy(), conf[own[k], 0].numpy(), h, w)
        for k in range(num_images)
    ]
    log_f = [math.log(max(f, 1e-3)) for f in focals]

    def pose_in_pair(e: int, v: int, k: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Camera ``k``'s camera-to-pair rotation and centre: the pair's frame is its first camera's."""
        if v == 0:
            return np.eye(3), np.zeros(3)
        found = _pnp(pts[e, v].numpy(), conf[e, v].numpy(), focals[k], h, w)
        if found is not None:
            return found
        _, R, t = _procrustes(pts[own[k], 0].numpy(), pts[e, v].numpy(), conf[e, v].numpy() * conf[own[k], 0].numpy())
        return R, t

    # The tree chains the cameras by their poses within each pair (PnP of a pair's pointmap of
    # its second image); only the scale between two pairs comes from comparing depths. 3D
    # Procrustes of two depth maps of one image instead turns their depth errors into rotation
    # on narrow lenses (dtu24, 10 views: 20% ATE in one run of four). ``world`` holds each
    # image's world points as the tree reaches it, ``seen`` which of them are known.
    world: dict[int, NDArray[np.float64]] = {}
    seen: dict[int, NDArray[np.bool_]] = {}
    pose: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = {}
    root = order[0][0]
    world[root], seen[root] = pts[own[root], 0].numpy(), conf[own[root], 0].numpy() > 0
    pose[root] = (np.eye(3), np.zeros(3))
    for a, b in order[1:]:
        e = best_edge[(min(a, b), max(a, b))]
        va, vb = (0, 1) if pairs[e].i == a else (1, 0)
        (Ra, Ca), (Rpa, Cpa), (Rpb, Cpb) = pose[a], pose_in_pair(e, va, a), pose_in_pair(e, vb, b)
        s = _depth_ratio(world[a] - Ca, pts[e, va].numpy() - Cpa, seen[a] & (conf[e, va].numpy() > 0))
        R_pair, t_pair = Ra @ Rpa.T, Ca - s * Ra @ Rpa.T @ Cpa  # pair frame -> world
        world[b], seen[b] = s * pts[e, vb].numpy() @ R_pair.T + t_pair, conf[e, vb].numpy() > 0
        pose[b] = (R_pair @ Rpb, s * R_pair @ Cpb + t_pair)
    cam_R = [pose[k][0] for k in range(num_images)]
    cam_c = [pose[k][1] for k in range(num_images)]
    cam_q = [rotmat_to_qvec(R) for R in cam_R]
    edge_q, edge_t, edge_s = [], [], []
    # Each pixel's depth starts from the most confident pair that sees it, in its camera's frame:
    # a pixel its own pair missed would otherwise start at the camera centre, far out of reach.
    depth = np.full((num_images, h * w), np.nan)
    best = np.zeros((num_images, h * w))
    for e, p in enumerate(pairs):
        # A pair's frame is its first camera's: its similarity is that camera's pose, scaled.
        R, t = cam_R[p.i], cam_c[p.i]
        s = _depth_ratio(world[p.i] - t, pts[e, 0].numpy(), seen[p.i] & (conf[e, 0].numpy() > 0))
        edge_q.append(rotmat_to_qvec(R))
        edge_t.append(t)
        edge_s.append(math.log(s))
        for v, k in ((0, p.i), (1, p.j)):
            z = ((s * pts[e, v].numpy() @ R.T + t - cam_c[k]) @ cam_R[k])[:, 2]
            better = (conf[e, v].numpy() > best[k]) & (z > 0)
            depth[k, better], best[k, better] = z[better], conf[e, v].numpy()[better]
    for k in range(num_images):
        known = np.isfinite(depth[k])
        depth[k, ~known] = np.median(depth[k, known]) if known.any() else 1.0
    # The loss normalises pair scales to a geometric mean of 1; rescale the world to match, so
    # that the start is a solution of the objective and not a tug of war with it.
    g = math.exp(float(np.mean(edge_s)))
    edge_s = [x - math.log(g) for x in edge_s]
    edge_t = [x / g for x in edge_t]
    cam_c = [x / g for x in cam_c]
    log_depth = np.log(np.clip(depth / g, 1e-6, None))
    params = {
        "cam_q": torch.tensor(np.array(cam_q), dtype=ft),
        "cam_c": torch.tensor(np.array(cam_c), dtype=ft),
        "log_depth": torch.tensor(np.array(log_depth), dtype=ft),
        "log_f": torch.tensor(log_f, dtype=ft),
        "edge_q": torch.tensor(np.array(edge_q), dtype=ft),
        "edge_t": torch.tensor(np.array(edge_t), dtype=ft),
        "edge_s": torch.tensor(edge_s, dtype=ft),
    }
    timings = {"init": time.perf_counter() - t0}
    # ---- optimisation
    trainable = [name for name in params if not (name == "log_f" and cfg.focal is not None)]
    for name in trainable:
        params[name].requires_grad_(True)
    opt = torch.optim.Adam([params[name] for name in trainable], lr=cfg.lr, betas=(0.9, 0.9))
    uv = _rays(h, w).to(ft)
    pts_t, conf_t = pts.to(ft), conf.to(ft)
    wsum = conf_t.sum()

    def world_points() -> torch.Tensor:
        f = torch.exp(params["log_f"])[:, None, None]
        rays = torch.cat([uv[None] / f, torch.ones(num_images, h * w, 1, dtype=ft)], -1)
        local = rays * torch.exp(params["log_depth"])[:, :, None]
        return local @ quat_to_rotmat(params["cam_q"]).transpose(1, 2) + params["cam_c"][:, None]

    pair_images = torch.stack([ei, ej], 1)  # (E, 2)
    weights = (conf_t / wsum).reshape(len(pairs), 2 * h * w)
    flat = pts_t.reshape(len(pairs), 2 * h * w, 3)

    def loss_fn() -> torch.Tensor:
        # Few large tensor operations per step: one gather, one batched affine map, one norm.
        X = world_points()[pair_images].reshape(len(pairs), 2 * h * w, 3)
        s = torch.exp(params["edge_s"] - params["edge_s"].mean())
        A = (s[:, None, None] * quat_to_rotmat(params["edge_q"])).transpose(1, 2)
        mapped = torch.baddbmm(params["edge_t"][:, None, :], flat, A)
        return _WeightedDistance.apply(X, mapped, weights)

    losses = []
    t0 = time.perf_counter()
    for it in tqdm(range(cfg.iterations), desc="global alignment", disable=not progress, leave=False):
        frac = it / max(cfg.iterations - 1, 1)
        scale = 0.5 * (1 + math.cos(math.pi * frac)) if cfg.schedule == "cosine" else 1 - frac
        for group in opt.param_groups:
            group["lr"] = 1e-6 + (cfg.lr - 1e-6) * scale
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    timings["optimise"] = time.perf_counter() - t0
    with torch.no_grad():
        X = world_points().reshape(num_images, h, w, 3).numpy()
        R_cw = quat_to_rotmat(params["cam_q"]).numpy()
        centers = params["cam_c"].numpy()
        R = R_cw.transpose(0, 2, 1)
        t = -np.einsum("nij,nj->ni", R, centers)
        best_conf = np.zeros((num_images, h * w))
        for e, p in enumerate(pairs):
            best_conf[p.i] = np.maximum(best_conf[p.i], conf[e, 0].numpy())
            best_conf[p.j] = np.maximum(best_conf[p.j], conf[e, 1].numpy())
        focals = np.exp(params["log_f"].numpy())
        depths = np.exp(params["log_depth"].numpy()).reshape(num_images, h, w)
        scales = torch.exp(params["edge_s"] - params["edge_s"].mean()).numpy()
        Re = quat_to_rotmat(params["edge_q"]).numpy()
        te = params["edge_t"].numpy().astype(np.float64)
        edges = [(float(scales[e]), Re[e].astype(np.float64), te[e]) for e in range(len(pairs))]
    return Alignment(
        R,
        t,
        focals,
        depths.astype(np.float32),
        X.astype(np.float32),
        best_conf.reshape(num_images, h, w).astype(np.float32),
        edges,
        losses,
        timings,
        [own[k] for k in range(num_images)],
    )
