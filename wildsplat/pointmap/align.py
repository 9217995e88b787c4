"""Global alignment of pairwise pointmaps (DUSt3R's, Wang et al. 2024), our own, in PyTorch.

Unknowns: per image a depth map (log), a camera-to-world pose (quaternion, centre) and a focal
length (log; the principal point stays at the image centre); per pair a similarity (quaternion,
translation, log scale) that carries the pair's pointmaps into the world. The loss is the
confidence-weighted distance between every image's world points and each pair's transformed
pointmaps of it. Pair scales are normalised to a geometric mean of 1, so the scene cannot
shrink to a point. The start comes from a maximum spanning tree over pair confidences
(``align_init``): the pairs of the tree chain the cameras together by their poses within each
pair (PnP of a pair's pointmap of its second image; the scale from comparing depths), which is
most of the answer; Adam with a cosine schedule then makes every pair agree.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from wildsplat.errors import WildsplatError
from wildsplat.pointmap import AlignConfig, PairPointmaps
from wildsplat.pointmap.align_init import initial_parameters, pixel_offsets
from wildsplat.reconstruction import Camera, DenseCloud, Image, Reconstruction
from wildsplat.splat.core import quat_to_rotmat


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
    params, own = initial_parameters(pairs, pts, conf, num_images, h, w, cfg.focal)
    timings = {"init": time.perf_counter() - t0}
    # ---- optimisation
    trainable = [name for name in params if not (name == "log_f" and cfg.focal is not None)]
    for name in trainable:
        params[name].requires_grad_(True)
    opt = torch.optim.Adam([params[name] for name in trainable], lr=cfg.lr, betas=(0.9, 0.9))
    uv = pixel_offsets(h, w).to(ft)
    pts_t, conf_t = pts.to(ft), conf.to(ft)
    wsum = conf_t.sum()

    def world_points() -> torch.Tensor:
        f = torch.exp(params["log_f"])[:, None, None]
        rays = torch.cat([uv[None] / f, torch.ones(num_images, h * w, 1, dtype=ft)], -1)
        local = rays * torch.exp(params["log_depth"])[:, :, None]
        return local @ quat_to_rotmat(params["cam_q"]).transpose(1, 2) + params["cam_c"][:, None]

    # index_select, not ``[pairs]``: the backward of advanced indexing accumulates in an order
    # that varies between runs on more than one thread (PyTorch's reproducibility notes), so
    # two runs of one alignment gave other poses; index_add's order is fixed.
    pair_index = torch.stack([ei, ej], 1).reshape(-1)  # (2E,): i0, j0, i1, j1, ...
    weights = (conf_t / wsum).reshape(len(pairs), 2 * h * w)
    flat = pts_t.reshape(len(pairs), 2 * h * w, 3)

    def loss_fn() -> torch.Tensor:
        # Few large tensor operations per step: one gather, one batched affine map, one norm.
        X = world_points().index_select(0, pair_index).reshape(len(pairs), 2 * h * w, 3)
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
