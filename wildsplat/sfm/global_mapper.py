"""Our own global Structure-from-Motion, in the manner of GLOMAP (Pan et al. 2024).

Where the incremental mapper grows a model from one seed pair, this engine poses every image
of the view graph at once, so it needs no seed pair that meets thresholds:

1. **View graph**: every verified pair that is not a pure rotation gets a relative pose from its
   essential matrix at the current focal; the largest connected component is kept. Without an
   EXIF focal, small sets are solved once per focal hypothesis (as the incremental engine
   does), larger ones at the focal where the strongest pairs' relative rotations agree best
   around the graph's cycles (``search_focal``).
2. **Rotation averaging**: a start chained along the spanning tree of the pairs with the most
   inliers, then iteratively reweighted least squares on the rotations' tangent space (L1-like
   weights first, Cauchy weights after); pairs still off by more than ``max_rotation_error``
   are dropped and the rest averaged again.
3. **Global positioning** from the track rays, not from pairwise translations: with the
   rotations known, every observation is a world ray from its camera's centre that its track's
   point lies on, at an unknown depth. Eliminating the depths leaves a linear problem in the
   centres and the points whose scale a single constraint (the depths sum to their number) fixes
   (as in BATA, Zhuang et al. 2018); the points are eliminated by their 3x3 blocks (Schur), and
   reweighting turns the distance to the ray into the angle to it, robustly.
4. **Bundle adjustment** by the incremental mapper's ``adjust_given``: every track
   triangulated afresh, global adjustment with the Cauchy loss at an outlier threshold that
   tightens round by round, PnP re-registration of images whose position settled wrong and of
   images outside the component.

Over 400 lines: the steps are plain functions over one view graph and one config, in the order
they run, read top to bottom; the config with its documented fields and its validation is 60 of
the lines.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.sparse.linalg import spsolve
from scipy.spatial.transform import Rotation

from wildsplat.errors import check_range
from wildsplat.interrupt import thread_map
from wildsplat.sfm.bundle import unproject
from wildsplat.sfm.features import Features, camera_sizes, seed_opencv
from wildsplat.sfm.tracks import Tracks
from wildsplat.sfm.verify import TwoView, refine_relative_pose, relative_pose

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class GlobalMapperConfig:
    min_pair_inliers: int = 30
    """Essential-matrix inliers (with points in front of both cameras) a pair needs to join the view graph."""
    refine_pairs: bool = False
    """Refine every pair's relative pose on the Sampson error (``verify.refine_relative_pose``).
    Off: it brings the averaged rotations closer (fox at the true focal: 0.58 degrees median and
    2.1 at worst, against 0.89 and 7.8) but the adjusted models come out the same (fox 0.138%
    ATE, dtu24 0.123%, 10 dtu24 views 0.556%, 5 fox views 0.460%), and it takes 44 ms a pair,
    half of fox's mapping time."""
    l1_iterations: int = 10
    """Rotation averaging: iterations with weights 1 / residual (an L1 fit, forgiving of a poor start)."""
    cauchy_iterations: int = 10
    """Rotation averaging: iterations with Cauchy weights after the L1 ones."""
    rotation_loss_deg: float = 2.0
    """Scale of the Cauchy weights of rotation averaging, degrees."""
    max_rotation_error: float = 10.0
    """Pairs whose relative rotation the averaged rotations miss by more degrees leave the view graph."""
    min_track_angle: float = 1.5
    """Tracks whose world rays (known once the rotations are) span a smaller angle, degrees, do
    not position cameras: their depth is barely observable."""
    positioning_iterations: int = 8
    """Rounds of global positioning, each reweighting the observations by their angle to the ray (Cauchy)."""
    positioning_loss_deg: float = 3.0
    """Scale of the Cauchy weights of global positioning on the angle between ray and point, degrees."""
    max_positioning_tracks: int = 30_000
    """The longest tracks position the cameras; every track is triangulated afterwards."""
    focal_search: bool = True
    """Without an EXIF focal, for sets above the mapper's ``focal_search_max_images`` (smaller ones
    are adjusted once per focal hypothesis, as the incremental engine does): pick the focal (0.5
    to 4 times the long side) at which the relative rotations of the strongest pairs agree best
    around cycles, before averaging them: a wrong focal bends every relative rotation, and no
    later adjustment repairs rotations averaged from them (dtu24: the fundamental matrices'
    estimate, 396 px against 925, left 8.7% ATE). On 10 dtu24 views it picks 359 px (their
    pairs are too few and too wide to agree at any focal), hence the hypotheses there."""
    focal_search_pairs: int = 200
    """The pairs with the most verified matches that the focal search uses."""
    max_errors: tuple[float, ...] = (16.0, 8.0)
    """Outlier thresholds (pixels) of the adjustment rounds before the mapper's own ``max_error``:
    the positions from rays are degrees, not pixels, off."""

    def __post_init__(self) -> None:
        check_range("min_pair_inliers", self.min_pair_inliers, 5)
        check_range("l1_iterations", self.l1_iterations, 0)
        check_range("cauchy_iterations", self.cauchy_iterations, 0)
        check_range("rotation_loss_deg", self.rotation_loss_deg, 0, low_open=True)
        check_range("max_rotation_error", self.max_rotation_error, 0, low_open=True)
        check_range("min_track_angle", self.min_track_angle, 0)
        check_range("positioning_iterations", self.positioning_iterations, 1)
        check_range("positioning_loss_deg", self.positioning_loss_deg, 0, low_open=True)
        check_range("max_positioning_tracks", self.max_positioning_tracks, 1)
        check_range("focal_search_pairs", self.focal_search_pairs, 1)
        for error in self.max_errors:
            check_range("max_errors", error, 0, low_open=True)


@dataclass
class ViewGraph:
    pairs: list[tuple[int, int]]
    R: Array
    """``(E, 3, 3)`` relative rotations: camera j's world-to-camera times camera i's inverse."""
    inliers: NDArray[np.int64]
    """Essential-matrix inliers, the pair's weight. Tried and left: less weight for pairs that a homography
    explains, whose essential matrices are more often wrong (off by more than 5 degrees: fox 48%
    against 19%, the synthetic scene 50% against 0%): a tenth of it left fox's rotations at
    33.6 degrees off at worst before adjustment (2.3 without), as some images hang on such pairs."""


def _rays(kp: Array, intr: Array) -> Array:
    return unproject(kp, np.broadcast_to(intr, (len(kp), 4)))


def view_graph(
    features: list[Features],
    geometries: dict[tuple[int, int], TwoView],
    camera_of: NDArray[np.int64],
    intrinsics: Array,
    cfg: GlobalMapperConfig,
    refine: bool,
    threads: int = 1,
) -> ViewGraph:
    """Relative rotations of the verified pairs at the given intrinsics (their essential matrices'
    poses, ``refine``d on the Sampson error); pure rotations and pairs with fewer than
    ``min_pair_inliers`` essential-matrix inliers are left out."""
    candidates = [p for p, g in geometries.items() if not g.rotation_only and g.num_inliers >= cfg.min_pair_inliers]

    def one(p: tuple[int, int]) -> tuple[Array, int] | None:
        i, j = p
        g = geometries[p]
        seed_opencv(i, j)
        ki, kj = intrinsics[camera_of[i]], intrinsics[camera_of[j]]
        r1 = _rays(features[i].keypoints[g.matches[:, 0]], ki)
        r2 = _rays(features[j].keypoints[g.matches[:, 1]], kj)
        pose = relative_pose(r1, r2, 2.0 / ki[0])
        if pose is None or pose[2].sum() < cfg.min_pair_inliers:
            return None
        R, t, inl = pose
        if refine:
            R, _ = refine_relative_pose(R, t, r1[inl], r2[inl], 1.0 / ki[0])
        return R, int(inl.sum())

    found = [(p, r) for p, r in zip(candidates, thread_map(one, candidates, threads), strict=True) if r is not None]
    return ViewGraph(
        [p for p, _ in found], np.array([r[0] for _, r in found]).reshape(-1, 3, 3), np.array([r[1] for _, r in found], np.int64)
    )


def components(n: int, pairs: list[tuple[int, int]]) -> NDArray[np.int64]:
    """The connected component of each of ``n`` images in the view graph of ``pairs`` (an image
    in no pair is a component of its own)."""
    a, b = np.array(pairs, np.int64).reshape(-1, 2).T
    _, label = connected_components(sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    return np.asarray(label, np.int64)


def largest_component(n: int, pairs: list[tuple[int, int]]) -> NDArray[np.int64]:
    """The images of the view graph's largest connected component (empty without pairs)."""
    if not pairs:
        return np.zeros(0, np.int64)
    a, b = np.array(pairs).T
    label = components(n, pairs)
    in_graph = np.zeros(n, bool)
    in_graph[a] = in_graph[b] = True
    sizes = np.bincount(label[in_graph], minlength=label.max() + 1)
    return np.flatnonzero(in_graph & (label == np.argmax(sizes)))


def _difference_matrix(pairs: NDArray[np.int64], n: int, w: Array) -> sp.csr_matrix:
    """Sparse ``(3E, 3n)`` matrix of ``w[e] * (x_j - x_i)`` for every pair ``e = (i, j)`` of 3-vectors."""
    e = len(pairs)
    rows = np.repeat(np.arange(3 * e), 2)
    cols = (3 * pairs[:, None, :] + np.arange(3)[None, :, None]).reshape(-1)
    vals = np.repeat(w, 3)[:, None] * np.array([-1.0, 1.0])[None, :]
    return sp.csr_matrix((vals.ravel(), (rows, cols)), shape=(3 * e, 3 * n))


def _solve_fixed(A: sp.csr_matrix, b: Array, fixed: int) -> Array:
    """Least squares ``A x = b`` with the 3 unknowns of node ``fixed`` held at zero, and those of
    nodes that no row constrains."""
    keep = np.asarray(abs(A).sum(axis=0)).ravel() > 0
    keep[3 * fixed : 3 * fixed + 3] = False
    Ak = A[:, keep]
    x = np.zeros(A.shape[1])
    x[keep] = spsolve((Ak.T @ Ak).tocsc(), Ak.T @ b)
    return x


def rotation_residuals(R: Array, graph: ViewGraph) -> Array:
    """Degrees by which the absolute rotations ``R`` (world to camera) miss each relative rotation."""
    i, j = np.array(graph.pairs).T
    D = np.einsum("eji,ejk,ekl->eil", R[j], graph.R, R[i])
    return np.degrees(np.linalg.norm(Rotation.from_matrix(D).as_rotvec(), axis=1))


def _spanning_tree_rotations(n: int, graph: ViewGraph, root: int) -> Array:
    """Rotations chained from ``root`` along the spanning tree of the pairs with the most
    inliers: pairs with few inliers are often wrong (fox: 87% of those under 50 are off by more
    than 5 degrees, 1% of those above 150), and a least-squares start over all of them inherits
    their errors, which the tree avoids."""
    pairs = np.array(graph.pairs)
    cost = sp.coo_matrix((1.0 / graph.inliers, (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()
    tree = minimum_spanning_tree(cost)
    order, parent = breadth_first_order(tree, root, directed=False)
    edge = {p: k for k, p in enumerate(graph.pairs)}
    R = np.tile(np.eye(3), (n, 1, 1))
    for node in order[1:]:
        p = int(parent[node])
        if (p, node) in edge:
            R[node] = graph.R[edge[p, node]] @ R[p]
        else:
            R[node] = graph.R[edge[node, p]].T @ R[p]
    return R


def average_rotations(n: int, graph: ViewGraph, root: int, cfg: GlobalMapperConfig) -> Array:
    """World-to-camera rotations ``(n, 3, 3)`` of the graph's images (``root`` is the identity)."""
    pairs = np.array(graph.pairs)
    R = _spanning_tree_rotations(n, graph, root)
    # Tangent-space refinement: Q_j R_ij Q_i^T = exp(d) -> omega_j - omega_i = -d (world frame).
    for it in range(cfg.l1_iterations + cfg.cauchy_iterations):
        D = np.einsum("eji,ejk,ekl->eil", R[pairs[:, 1]], graph.R, R[pairs[:, 0]])
        d = Rotation.from_matrix(D).as_rotvec()
        r = np.degrees(np.linalg.norm(d, axis=1))
        l1 = it < cfg.l1_iterations
        weight = 1.0 / np.sqrt(r**2 + 0.01) if l1 else 1.0 / (1.0 + (r / cfg.rotation_loss_deg) ** 2)
        w = np.sqrt(weight * graph.inliers)
        omega = _solve_fixed(_difference_matrix(pairs, n, w), -(d * w[:, None]).ravel(), root).reshape(n, 3)
        if not np.isfinite(omega).all():  # a singular system (a graph that hangs on one pair): keep the last rotations
            break
        R = np.einsum("nij,njk->nik", R, Rotation.from_rotvec(omega).as_matrix().transpose(0, 2, 1))
        if np.degrees(np.abs(omega).max()) < 1e-4:
            break
    return R


def _cycle_residual(
    features: list[Features],
    geometries: dict[tuple[int, int], TwoView],
    camera_of: NDArray[np.int64],
    intrinsics: Array,
    cfg: GlobalMapperConfig,
    threads: int,
) -> float:
    """Mean degrees, each capped at ``max_rotation_error``, by which the averaged rotations miss
    the pairs' relative rotations; a pair that gives no relative pose at these intrinsics or lies
    outside the largest component counts as the cap, so that a focal cannot win by leaving only
    a tree of pairs, whose rotations fit any way."""
    n, cap = len(features), cfg.max_rotation_error
    # Unrefined: the search compares focals, and refining every pair at each would triple its time.
    graph, images = _largest_subgraph(n, view_graph(features, geometries, camera_of, intrinsics, cfg, False, threads))
    if len(images) < 3:
        return cap
    residual = np.minimum(rotation_residuals(average_rotations(n, graph, _root(n, graph), cfg), graph), cap)
    return float((residual.sum() + cap * (len(geometries) - len(residual))) / len(geometries))


def search_focal(
    features: list[Features],
    geometries: dict[tuple[int, int], TwoView],
    camera_of: NDArray[np.int64],
    intrinsics: Array,
    free: NDArray[np.bool_],
    cfg: GlobalMapperConfig,
    threads: int = 1,
) -> tuple[Array, float]:
    """``intrinsics`` with every ``free`` camera's focal set to the ratio of its long side whose
    averaged rotations best agree with the strongest pairs' (a grid, then a golden-section search
    around its best), and its residual (``_cycle_residual``, degrees)."""
    strongest = sorted(geometries, key=lambda p: -geometries[p].num_inliers)[: cfg.focal_search_pairs]
    subset = {p: geometries[p] for p in strongest}
    long_side = camera_sizes(features, camera_of).max(axis=1)

    def at(log_ratio: float) -> Array:
        h = intrinsics.copy()
        h[free, 0] = np.exp(log_ratio) * long_side[free]
        return h

    cache: dict[float, float] = {}

    def cost(log_ratio: float) -> float:
        if log_ratio not in cache:
            cache[log_ratio] = _cycle_residual(features, subset, camera_of, at(log_ratio), cfg, threads)
        return cache[log_ratio]

    grid = np.log(np.geomspace(0.5, 4.0, 9))
    best = int(np.argmin([cost(float(g)) for g in grid]))
    lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    golden = (np.sqrt(5) - 1) / 2
    for _ in range(6):
        a, b = hi - golden * (hi - lo), lo + golden * (hi - lo)
        lo, hi = (lo, b) if cost(float(a)) < cost(float(b)) else (a, hi)
    log_ratio = min(cache, key=cache.__getitem__)
    log.debug("focal search: %.2f x the long side, cycle residual %.2f deg", np.exp(log_ratio), cache[log_ratio])
    return at(log_ratio), cache[log_ratio]


def _world_rays(
    tracks: Tracks, obs: NDArray[np.int64], features: list[Features], camera_of: NDArray[np.int64], intrinsics: Array, R: Array
) -> Array:
    img = tracks.image[obs]
    xy = np.stack([features[int(i)].keypoints[int(k)] for i, k in zip(img, tracks.keypoint[obs], strict=True)])
    rays = unproject(xy, intrinsics[camera_of[img]])
    v = np.einsum("nji,nj->ni", R[img], rays)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def position_cameras(
    n: int,
    images: NDArray[np.int64],
    tracks: Tracks,
    features: list[Features],
    camera_of: NDArray[np.int64],
    intrinsics: Array,
    R: Array,
    cfg: GlobalMapperConfig,
) -> Array | None:
    """Camera centres ``(n, 3)`` of ``images`` from the track rays at known rotations ``R``; None
    when no track is seen from directions ``min_track_angle`` apart (nothing fixes a distance)."""
    in_set = np.zeros(n, bool)
    in_set[images] = True
    obs = np.flatnonzero(in_set[tracks.image])
    counts = np.bincount(tracks.track[obs], minlength=tracks.num_tracks)
    obs = obs[counts[tracks.track[obs]] >= 2]
    v = _world_rays(tracks, obs, features, camera_of, intrinsics, R)
    # A track's triangulation angle is known from its rays alone: leave out the ones that cannot fix a depth.
    trk = tracks.track[obs]
    mean = np.zeros((tracks.num_tracks, 3))
    np.add.at(mean, trk, v)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
    spread = np.zeros(tracks.num_tracks)
    np.maximum.at(spread, trk, 2 * np.degrees(np.arccos(np.clip((v * mean[trk]).sum(1), -1, 1))))
    good = spread >= cfg.min_track_angle
    length = np.bincount(trk, minlength=tracks.num_tracks) * good
    chosen = np.argsort(-length, kind="stable")[: cfg.max_positioning_tracks]
    chosen = chosen[length[chosen] >= 2]
    if len(chosen) == 0:
        return None
    keep = np.isin(trk, chosen)
    obs, v, trk = obs[keep], v[keep], trk[keep]
    point_of = -np.ones(tracks.num_tracks, np.int64)
    point_of[chosen] = np.arange(len(chosen))
    pt = point_of[trk]
    cam = tracks.image[obs]
    m = len(chosen)
    P = np.eye(3)[None] - v[:, :, None] * v[:, None, :]  # projector off the ray
    weight = np.ones(len(obs))
    root = int(images[0])
    C = np.zeros((n, 3))
    for _ in range(cfg.positioning_iterations):
        C, X = _positions_step(n, m, cam, pt, P, v, weight, root)
        u = X[pt] - C[cam]
        dist = np.linalg.norm(u, axis=1)
        angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(v, u), axis=1), (v * u).sum(1)))
        # The distance to the ray becomes the angle to it (1 / |u|^2), robustly (Cauchy).
        weight = 1.0 / np.maximum(dist, 1e-9 * np.median(dist)) ** 2 / (1.0 + (angle / cfg.positioning_loss_deg) ** 2)
        weight /= np.median(weight)
    log.debug("positioning: %d tracks, %d rays, median angle to the ray %.2f deg", m, len(obs), float(np.median(angle)))
    return C


def _positions_step(
    n: int, m: int, cam: NDArray[np.int64], pt: NDArray[np.int64], P: Array, v: Array, weight: Array, root: int
) -> tuple[Array, Array]:
    """Minimise sum w |P_k (X_pt - C_cam)|^2 subject to sum v_k . (X_pt - C_cam) = number of rays, C_root = 0."""
    wP = P * weight[:, None, None]
    Hcc = np.zeros((n, 3, 3))
    np.add.at(Hcc, cam, wP)
    Hxx = np.zeros((m, 3, 3))
    np.add.at(Hxx, pt, wP)
    Hxx += 1e-9 * np.trace(Hxx, axis1=1, axis2=2).mean() * np.eye(3)
    Vinv = np.linalg.inv(Hxx)
    gc = np.zeros((n, 3))
    np.add.at(gc, cam, -v)
    gx = np.zeros((m, 3))
    np.add.at(gx, pt, v)
    rows = 3 * cam[:, None, None] + np.arange(3)[None, :, None]
    cols = 3 * pt[:, None, None] + np.arange(3)[None, None, :]
    B = sp.csr_matrix(
        ((-wP).ravel(), (np.broadcast_to(rows, wP.shape).ravel(), np.broadcast_to(cols, wP.shape).ravel())), shape=(3 * n, 3 * m)
    )
    Vblk = sp.block_diag(list(Vinv), format="csr")
    S = sp.block_diag(list(Hcc), format="csr") - B @ Vblk @ B.T
    rhs = gc.ravel() - B @ (Vblk @ gx.ravel())
    keep = np.ones(3 * n, bool)
    keep[3 * root : 3 * root + 3] = False
    used = np.zeros(n, bool)
    used[cam] = True
    keep &= np.repeat(used, 3)
    yc = np.zeros(3 * n)
    yc[keep] = spsolve(S[keep][:, keep].tocsc(), rhs[keep])
    yx = np.einsum("mij,mj->mi", Vinv, (gx.ravel() - B.T @ yc).reshape(m, 3))
    scale = (gc.ravel() @ yc + gx.ravel() @ yx.ravel()) / len(v)
    return yc.reshape(n, 3) / scale, yx / scale


@dataclass
class GlobalPoses:
    R: Array
    t: Array
    posed: NDArray[np.bool_]
    pairs_used: int
    pairs_dropped: int


def global_poses(
    features: list[Features],
    tracks: Tracks,
    geometries: dict[tuple[int, int], TwoView],
    camera_of: NDArray[np.int64],
    intrinsics: Array,
    cfg: GlobalMapperConfig,
    threads: int = 1,
) -> GlobalPoses | None:
    """Rotation averaging then global positioning of the view graph's largest component; None
    when it has fewer than two images or no track to position them by."""
    n = len(features)
    graph = view_graph(features, geometries, camera_of, intrinsics, cfg, cfg.refine_pairs, threads)
    total = len(graph.pairs)
    for attempt in range(3):
        graph, images = _largest_subgraph(n, graph)
        if len(images) < 2:
            return None
        R = average_rotations(n, graph, _root(n, graph), cfg)
        bad = rotation_residuals(R, graph) > cfg.max_rotation_error
        if not bad.any() or attempt == 2:
            break
        graph = _subgraph(graph, ~bad)
    C = position_cameras(n, images, tracks, features, camera_of, intrinsics, R, cfg)
    if C is None:
        return None
    posed = np.zeros(n, bool)
    posed[images] = True
    t = -np.einsum("nij,nj->ni", R, C)
    return GlobalPoses(R, t, posed, len(graph.pairs), total - len(graph.pairs))


def _largest_subgraph(n: int, graph: ViewGraph) -> tuple[ViewGraph, NDArray[np.int64]]:
    """The pairs of the graph's largest connected component, and its images."""
    images = largest_component(n, graph.pairs)
    return _subgraph(graph, np.asarray(np.isin(np.array(graph.pairs).reshape(-1, 2), images).all(axis=1))), images


def _root(n: int, graph: ViewGraph) -> int:
    """The image with the most inliers over its pairs: the gauge of rotation averaging."""
    return int(np.argmax(np.bincount(np.array(graph.pairs).ravel(), weights=np.repeat(graph.inliers, 2), minlength=n)))


def _subgraph(graph: ViewGraph, keep: NDArray[np.bool_]) -> ViewGraph:
    return ViewGraph([p for p, k in zip(graph.pairs, keep, strict=True) if k], graph.R[keep], graph.inliers[keep])
