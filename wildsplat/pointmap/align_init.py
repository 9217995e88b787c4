"""The start of the global alignment (``align.global_align``): a maximum spanning tree over the
pairs' confidences chains the cameras together by their poses within each pair (PnP of a pair's
pointmap of its second image; the scale from comparing depths), which is most of the answer;
each pixel's depth starts from the most confident pair that sees it.
"""

from __future__ import annotations

import math
from collections import deque

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import minimum_spanning_tree

from wildsplat.errors import WildsplatError
from wildsplat.geometry import rotmat_to_qvec, umeyama
from wildsplat.pointmap import PairPointmaps


def pixel_offsets(h: int, w: int) -> torch.Tensor:
    """Pixel offsets from the image centre ``(H*W, 2)``, COLMAP pixel centres."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5, indexing="ij")
    return torch.stack([xs.reshape(-1) - w / 2, ys.reshape(-1) - h / 2], -1)


def focal_from_pointmap(pts: NDArray[np.float64], conf: NDArray[np.float64], h: int, w: int) -> float:
    """Least-squares focal that projects a camera-frame pointmap onto its pixels (centred principal point)."""
    uv = pixel_offsets(h, w).numpy()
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
    obj, img = points[idx], pixel_offsets(h, w).numpy()[idx]
    K = np.array([[focal, 0.0, 0.0], [0.0, focal, 0.0], [0.0, 0.0, 1.0]])
    threshold = max(1.0, 0.005 * max(h, w))
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        obj, img, K, None, iterationsCount=300, reprojectionError=threshold, flags=cv2.SOLVEPNP_EPNP
    )
    if not found or inliers is None or len(inliers) < 12:
        return None
    keep = np.asarray(inliers, np.intp)[:, 0]
    rvec, tvec = cv2.solvePnPRefineLM(obj[keep], img[keep], K, None, rvec, tvec)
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


def initial_parameters(
    pairs: list[PairPointmaps], pts: torch.Tensor, conf: torch.Tensor, num_images: int, h: int, w: int, focal: float | None
) -> tuple[dict[str, torch.Tensor], dict[int, int]]:
    """The alignment's unknowns (``align.global_align``'s ``params``, float32) at the tree's start,
    from the pairs' pointmaps ``pts`` ``(E, 2, H*W, 3)`` and confidences ``conf`` ``(E, 2, H*W)``
    (float64; ``focal``: every image's, None: each from its own pointmap); and per image its
    own-frame pair: of the pairs that have it first, the most confident."""
    ft = torch.float32  # as ``global_align`` optimises them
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
        focal if focal is not None else focal_from_pointmap(pts[own[k], 0].numpy(), conf[own[k], 0].numpy(), h, w)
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
    return params, own
