"""Accuracy metrics: poses, reprojection, clouds and images.

Pose metrics compare images by name. Absolute errors come after a Sim(3) Umeyama alignment of
the estimated camera centres onto the reference ones; relative metrics (RRA, RTA, AUC) compare
every pair of images and need no alignment.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.spatial import cKDTree

from wildsplat.errors import WildsplatError
from wildsplat.geometry import Sim3, rotation_angle_deg, umeyama
from wildsplat.reconstruction import Reconstruction

Array = NDArray[np.float64]


@dataclass
class PoseMetrics:
    num_reference: int
    num_matched: int
    missing: list[str]
    trajectory_diameter: float
    ate_rmse: float
    ate_mean: float
    ate_max: float
    ate_rmse_pct: float
    ate_mean_pct: float
    ate_max_pct: float
    rot_error_mean_deg: float
    rot_error_median_deg: float
    rot_error_max_deg: float
    rot_error_offset_removed_mean_deg: float
    rra15: float
    rta15: float
    auc30: float
    sim3_scale: float

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


def trajectory_diameter(centers: Array) -> float:
    """Largest distance between two camera centres."""
    c = np.asarray(centers)
    if len(c) < 2:
        return 0.0
    return float(np.max(np.linalg.norm(c[:, None] - c[None], axis=-1)))


def relative_pose_errors(R_est: Array, C_est: Array, R_ref: Array, C_ref: Array) -> tuple[Array, Array]:
    """Per image pair: rotation error and angle between relative translation directions (deg)."""
    rot, trans = [], []
    for i, j in itertools.combinations(range(len(R_est)), 2):
        dR_est, dR_ref = R_est[j] @ R_est[i].T, R_ref[j] @ R_ref[i].T
        rot.append(rotation_angle_deg(dR_est.T @ dR_ref))
        # Direction of camera j's centre seen from camera i, in camera i's frame.
        t_est, t_ref = R_est[i] @ (C_est[j] - C_est[i]), R_ref[i] @ (C_ref[j] - C_ref[i])
        cos = t_est @ t_ref / max(np.linalg.norm(t_est) * np.linalg.norm(t_ref), 1e-12)
        trans.append(float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
    return np.array(rot), np.array(trans)


def pose_auc(errors_deg: Array, max_threshold: float = 30.0) -> float:
    """Area under the recall-vs-threshold curve on [0, max_threshold], normalised to [0, 1].

    As SuperGlue defines it (and LoFTR and others report it): the curve runs through (0, 0) and
    each sorted error and is interpolated linearly.
    """
    e = np.sort(np.asarray(errors_deg, dtype=np.float64))
    if len(e) == 0:
        return 0.0
    recall = np.arange(1, len(e) + 1) / len(e)
    e, recall = np.r_[0.0, e], np.r_[0.0, recall]
    last = np.searchsorted(e, max_threshold)
    x = np.r_[e[:last], max_threshold]
    y = np.r_[recall[:last], recall[last - 1]]
    return float(np.trapezoid(y, x) / max_threshold)


def _mean_rotation(Rs: Array) -> Array:
    """Chordal L2 mean of rotation matrices."""
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt


def align_reconstruction(est: Reconstruction, ref: Reconstruction) -> tuple[Sim3, list[str]]:
    """Sim(3) that maps estimated world coordinates onto the reference's, and the shared names."""
    ref_by_name = ref.image_by_name()
    est_by_name = est.image_by_name()
    names = sorted(set(ref_by_name) & set(est_by_name))
    if len(names) < 3:
        shared = "1 image name is" if len(names) == 1 else f"{len(names)} image names are"
        raise WildsplatError(f"only {shared} shared with the reference; at least 3 are needed")
    C_est = np.stack([est_by_name[n].center for n in names])
    C_ref = np.stack([ref_by_name[n].center for n in names])
    return umeyama(C_est, C_ref), names


def pose_metrics(est: Reconstruction, ref: Reconstruction, threshold_deg: float = 15.0) -> PoseMetrics:
    """Compare estimated poses against reference poses (see the module docstring)."""
    sim, names = align_reconstruction(est, ref)
    ref_by_name, est_by_name = ref.image_by_name(), est.image_by_name()
    C_est = np.stack([est_by_name[n].center for n in names])
    C_ref = np.stack([ref_by_name[n].center for n in names])
    R_est = np.stack([est_by_name[n].R for n in names])
    R_ref = np.stack([ref_by_name[n].R for n in names])
    err = np.linalg.norm(sim.apply(C_est) - C_ref, axis=1)
    diameter = trajectory_diameter(np.stack([im.center for im in ref.images.values()]))
    # A world rotation R_s turns the camera rotation R into R @ R_s.T.
    R_aligned = R_est @ sim.R.T
    rot_err = np.array([rotation_angle_deg(Ra @ Rr.T) for Ra, Rr in zip(R_aligned, R_ref, strict=True)])
    offset = _mean_rotation(R_ref @ np.transpose(R_aligned, (0, 2, 1)))
    rot_err_offset = np.array([rotation_angle_deg(offset @ Ra @ Rr.T) for Ra, Rr in zip(R_aligned, R_ref, strict=True)])
    rel_rot, rel_trans = relative_pose_errors(R_est, C_est, R_ref, C_ref)
    pct = 100.0 / diameter if diameter > 0 else float("nan")
    return PoseMetrics(
        num_reference=len(ref.images),
        num_matched=len(names),
        missing=sorted(set(ref_by_name) - set(est_by_name)),
        trajectory_diameter=diameter,
        ate_rmse=float(np.sqrt(np.mean(err**2))),
        ate_mean=float(err.mean()),
        ate_max=float(err.max()),
        ate_rmse_pct=float(np.sqrt(np.mean(err**2)) * pct),
        ate_mean_pct=float(err.mean() * pct),
        ate_max_pct=float(err.max() * pct),
        rot_error_mean_deg=float(rot_err.mean()),
        rot_error_median_deg=float(np.median(rot_err)),
        rot_error_max_deg=float(rot_err.max()),
        rot_error_offset_removed_mean_deg=float(rot_err_offset.mean()),
        rra15=float(np.mean(rel_rot < threshold_deg)),
        rta15=float(np.mean(rel_trans < threshold_deg)),
        auc30=pose_auc(np.maximum(rel_rot, rel_trans), 30.0),
        sim3_scale=sim.scale,
    )


def reprojection_stats(errors: Array, bins: int = 20, max_px: float = 4.0) -> dict[str, object]:
    """Summary statistics and a histogram on ``[0, max_px]`` (the last bin takes the overflow)."""
    e = np.asarray(errors, dtype=np.float64)
    if len(e) == 0:
        return {"count": 0}
    counts, edges = np.histogram(np.minimum(e, max_px), bins=bins, range=(0.0, max_px))
    return {
        "count": len(e),
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "p90": float(np.percentile(e, 90)),
        "max": float(e.max()),
        "histogram": {"edges": edges.tolist(), "counts": counts.tolist()},
    }


def chamfer(est: Array, ref: Array, max_dist: float | None = None) -> dict[str, float]:
    """Accuracy (est -> ref), completeness (ref -> est) and their mean, in scene units.

    ``max_dist`` clips each nearest-neighbour distance, as the DTU evaluation does, so that a
    few far outliers do not dominate.
    """
    est = np.asarray(est, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if len(est) == 0 or len(ref) == 0:
        raise WildsplatError("chamfer distance needs two non-empty clouds")
    d_acc = cKDTree(ref).query(est, workers=-1)[0]
    d_comp = cKDTree(est).query(ref, workers=-1)[0]
    if max_dist is not None:
        d_acc, d_comp = np.minimum(d_acc, max_dist), np.minimum(d_comp, max_dist)
    acc, comp = float(d_acc.mean()), float(d_comp.mean())
    return {"accuracy": acc, "completeness": comp, "chamfer": (acc + comp) / 2}


def psnr(img: Array, ref: Array, data_range: float = 1.0) -> float:
    mse = float(np.mean((np.asarray(img, dtype=np.float64) - np.asarray(ref, dtype=np.float64)) ** 2))
    return float("inf") if mse == 0 else float(10 * np.log10(data_range**2 / mse))


def ssim(img: Array, ref: Array, data_range: float = 1.0) -> float:
    """Mean SSIM with an 11x11 Gaussian window (sigma 1.5), per channel then averaged.

    The window is cut at radius 5 like the reference implementation (Wang et al. 2004), and
    only positions where it lies fully inside the image count.
    """
    x = np.asarray(img, dtype=np.float64)
    y = np.asarray(ref, dtype=np.float64)
    if x.shape != y.shape:
        raise WildsplatError(f"ssim: shapes differ {x.shape} vs {y.shape}")
    if x.ndim == 2:
        x, y = x[..., None], y[..., None]
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    sigma, radius = 1.5, 5

    def blur(a: Array) -> Array:
        return ndimage.gaussian_filter(a, sigma, truncate=radius / sigma, mode="reflect")

    values = []
    for ch in range(x.shape[-1]):
        a, b = x[..., ch], y[..., ch]
        mu_a, mu_b = blur(a), blur(b)
        var_a = blur(a * a) - mu_a**2
        var_b = blur(b * b) - mu_b**2
        cov = blur(a * b) - mu_a * mu_b
        s = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2))
        values.append(s[radius:-radius, radius:-radius].mean())
    return float(np.mean(values))
