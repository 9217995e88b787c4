"""Bundle adjustment of poses, points and intrinsics (SIMPLE_RADIAL cameras).

Two solvers minimise the same robust reprojection cost:

* ``schur`` (default): Levenberg-Marquardt on the normal equations, with the point blocks
  eliminated by the Schur complement, so each step solves a system whose size is the number of
  camera parameters. Analytic Jacobians; rotations are updated on the left,
  ``R <- exp(dw) R``, so the derivative is exact at every step. The blocks and the reduced
  system are summed by numba kernels (``bundle_kernels.py``), observation by observation, over the
  free parameters only.
* ``scipy``: ``scipy.optimize.least_squares`` (trust region, ``jac_sparsity`` with finite
  differences): the reference the Schur solver is checked against and benchmarked with.

Residuals are in COLMAP pixels; the robust loss (Cauchy or Huber with scale ``loss_scale`` px)
enters the Schur solver by iteratively reweighted least squares. A camera with a focal prior
(EXIF) adds one residual, its relative focal deviation in units of ``focal_prior_sigma``: it
holds a camera that its observations barely constrain near the prior and moves a well-observed
one by a negligible amount. Images marked fixed fix the gauge (the first image of a model); the
remaining scale freedom is held by the damping.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from wildsplat.errors import WildsplatError, check_range

Array = NDArray[np.float64]

#: SIMPLE_RADIAL parameter order: f, cx, cy, k.
INTRINSICS = ("f", "cx", "cy", "k")


@dataclass(frozen=True)
class BundleConfig:
    solver: Literal["schur", "scipy"] = "schur"
    """schur: Levenberg-Marquardt with the points eliminated by the Schur complement; scipy:
    ``scipy.optimize.least_squares``, the reference it is checked against."""
    loss: Literal["cauchy", "huber", "linear"] = "cauchy"
    """Robust loss on the reprojection errors."""
    loss_scale: float = 1.0
    """Pixels at which the robust loss starts to down-weight a residual."""
    max_iterations: int = 50
    """Levenberg-Marquardt iterations at most."""
    function_tolerance: float = 1e-4
    """Stop when an accepted step lowers the cost by less than this fraction."""
    refine: tuple[str, ...] = ("f", "k")
    """Intrinsics refined (of f, cx, cy, k); empty to keep the cameras fixed."""
    focal_prior_sigma: float = 0.1
    """Relative deviation from a camera's focal prior that costs as much as one observation off by
    one pixel (unweighted by the loss). EXIF focals are within a few percent of the truth: a
    looser prior lets a weakly observed camera wander, a tighter one overrides the photos."""

    def __post_init__(self) -> None:
        check_range("loss_scale", self.loss_scale, 0, low_open=True)
        check_range("max_iterations", self.max_iterations, 1)
        check_range("function_tolerance", self.function_tolerance, 0, low_open=True)
        check_range("focal_prior_sigma", self.focal_prior_sigma, 0, low_open=True)
        if unknown := set(self.refine) - {"f", "cx", "cy", "k"}:
            raise WildsplatError(f"--refine takes f, cx, cy and k, not {', '.join(sorted(unknown))}")


@dataclass
class BundleProblem:
    R: Array
    """``(I, 3, 3)`` world-to-camera rotations."""
    t: Array
    """``(I, 3)``."""
    camera: NDArray[np.int64]
    """``(I,)`` camera index of every image."""
    intrinsics: Array
    """``(C, 4)`` SIMPLE_RADIAL parameters."""
    points: Array
    """``(P, 3)``."""
    obs_image: NDArray[np.int64]
    obs_point: NDArray[np.int64]
    obs_xy: Array
    image_fixed: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    camera_fixed: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    focal_prior: Array = field(default_factory=lambda: np.zeros(0))
    """``(C,)`` prior focal of every camera in pixels, NaN where it has none."""

    def __post_init__(self) -> None:
        if len(self.image_fixed) != len(self.R):
            self.image_fixed = np.zeros(len(self.R), bool)
        if len(self.camera_fixed) != len(self.intrinsics):
            self.camera_fixed = np.zeros(len(self.intrinsics), bool)
        if len(self.focal_prior) != len(self.intrinsics):
            self.focal_prior = np.full(len(self.intrinsics), np.nan)


@dataclass
class BundleReport:
    initial_cost: float
    final_cost: float
    iterations: int
    residuals: Array
    """``(N,)`` final reprojection error of every observation in pixels."""


def project(R: Array, t: Array, intr: Array, X: Array) -> tuple[Array, Array]:
    """SIMPLE_RADIAL pixels ``(N, 2)`` and camera depths ``(N,)`` of points ``X`` with per-row
    ``R``, ``t``, ``intr``."""
    Xc = np.einsum("nij,nj->ni", R, X) + t
    z = Xc[:, 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)  # a point in the camera plane: callers test the depth
    u, v = Xc[:, 0] / safe, Xc[:, 1] / safe
    d = 1 + intr[:, 3] * (u * u + v * v)
    return np.stack([intr[:, 0] * d * u + intr[:, 1], intr[:, 0] * d * v + intr[:, 2]], axis=1), z


def unproject(xy: Array, intr: Array, iterations: int = 10) -> Array:
    """Normalised rays ``(N, 3)`` (z = 1) of SIMPLE_RADIAL pixels, ``intr`` per row ``(N, 4)``: the inverse of ``project``."""
    ud = (xy[:, 0] - intr[:, 1]) / intr[:, 0]
    vd = (xy[:, 1] - intr[:, 2]) / intr[:, 0]
    u, v = ud.copy(), vd.copy()
    for _ in range(iterations):
        d = 1 + intr[:, 3] * (u * u + v * v)
        u, v = ud / d, vd / d
    return np.stack([u, v, np.ones_like(u)], axis=1)


def residuals(p: BundleProblem) -> Array:
    """``(N, 2)`` projected minus observed pixels (``project``'s, in a kernel: the adjustment's cost)."""
    from wildsplat.sfm import bundle_kernels as kernels

    return kernels.reprojection(p.R, p.t, p.camera, p.intrinsics, p.points, p.obs_image, p.obs_point, p.obs_xy)  # type: ignore[no-any-return]


def _prior_residuals(p: BundleProblem, cfg: BundleConfig) -> tuple[NDArray[np.int64], Array, Array]:
    """The cameras with a focal prior, their prior residuals and the residuals' derivative by the focal."""
    has = np.flatnonzero(np.isfinite(p.focal_prior))
    scale = 1.0 / (cfg.focal_prior_sigma * p.focal_prior[has])
    return has, (p.intrinsics[has, 0] - p.focal_prior[has]) * scale, scale


def _robust(s: Array, cfg: BundleConfig) -> tuple[Array, Array]:
    """Cost ``rho(s)`` and IRLS weight ``rho'(s)`` of squared residual norms ``s``."""
    c2 = cfg.loss_scale**2
    if cfg.loss == "cauchy":
        return c2 * np.log1p(s / c2), 1 / (1 + s / c2)
    if cfg.loss == "huber":
        big = s > c2
        root = np.sqrt(np.maximum(s, 1e-300))
        return np.where(big, 2 * cfg.loss_scale * root - c2, s), np.where(big, cfg.loss_scale / root, 1.0)
    return s, np.ones_like(s)


def _jacobians(p: BundleProblem) -> tuple[Array, Array, Array, Array]:
    """Residuals ``(N, 2)`` and the Jacobians per observation w.r.t. the pose ``(N, 2, 6)``
    (left rotation increment, then translation), the intrinsics ``(N, 2, 4)`` and the point
    ``(N, 2, 3)``."""
    from wildsplat.sfm import bundle_kernels as kernels

    return kernels.linearize(p.R, p.t, p.camera, p.intrinsics, p.points, p.obs_image, p.obs_point, p.obs_xy)  # type: ignore[no-any-return]


def _camera_columns(p: BundleProblem, cfg: BundleConfig) -> tuple[NDArray[np.int64], NDArray[np.int64], int]:
    """Column of every pose parameter ``(I, 6)`` and intrinsic ``(C, 4)``; -1 where fixed."""
    pose_col = -np.ones((len(p.R), 6), np.int64)
    var = np.flatnonzero(~p.image_fixed)
    pose_col[var] = np.arange(6 * len(var)).reshape(-1, 6)
    n = 6 * len(var)
    intr_col = -np.ones((len(p.intrinsics), 4), np.int64)
    refine = [INTRINSICS.index(name) for name in cfg.refine]
    for c in np.flatnonzero(~p.camera_fixed):
        intr_col[c, refine] = n + np.arange(len(refine))
        n += len(refine)
    return pose_col, intr_col, n


def _apply(p: BundleProblem, pose_col: NDArray[np.int64], intr_col: NDArray[np.int64], dc: Array, dp: Array) -> BundleProblem:
    var = np.flatnonzero(~p.image_fixed)
    R, t, intr = p.R.copy(), p.t.copy(), p.intrinsics.copy()
    if len(var):
        d = dc[pose_col[var]]
        R[var] = Rotation.from_rotvec(d[:, :3]).as_matrix() @ R[var]
        t[var] += d[:, 3:]
    has = intr_col >= 0
    intr[has] += dc[intr_col[has]]
    return BundleProblem(
        R,
        t,
        p.camera,
        intr,
        p.points + dp.reshape(-1, 3),
        p.obs_image,
        p.obs_point,
        p.obs_xy,
        p.image_fixed,
        p.camera_fixed,
        p.focal_prior,
    )


def _cost(p: BundleProblem, cfg: BundleConfig) -> float:
    res = residuals(p)
    return float(_robust((res**2).sum(1), cfg)[0].sum() + (_prior_residuals(p, cfg)[1] ** 2).sum())


def _observation_layout(
    p: BundleProblem, pose_col: NDArray[np.int64], intr_col: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """What the kernels index by: the column of each observation's 10 camera parameters ``(N, 10)``
    (-1 where fixed), its free ones' slots first ``(N, 10)`` (then -1), and the observations with a
    free parameter sorted by point with each point's offsets ``(P + 1,)``."""
    cols = np.concatenate([pose_col[p.obs_image], intr_col[p.camera[p.obs_image]]], axis=1)
    free = cols >= 0
    slots = np.where(np.sort(~free, axis=1, kind="stable"), -1, np.argsort(~free, axis=1, kind="stable"))
    by_point = np.flatnonzero(free.any(1))
    by_point = by_point[np.argsort(p.obs_point[by_point], kind="stable")]
    return cols, slots, by_point, np.searchsorted(p.obs_point[by_point], np.arange(len(p.points) + 1))


def _solve_schur(p: BundleProblem, cfg: BundleConfig) -> tuple[BundleProblem, float, int]:
    from wildsplat.sfm import bundle_kernels as kernels

    pose_col, intr_col, nc = _camera_columns(p, cfg)
    n_pts = len(p.points)
    cols, slots, by_point, starts = _observation_layout(p, pose_col, intr_col)
    cost = _cost(p, cfg)
    lam, improvement, it = 1e-4, 0.0, 0
    for it in range(1, cfg.max_iterations + 1):
        res, J_pose, J_intr, J_pt = _jacobians(p)
        sw = np.sqrt(_robust((res**2).sum(1), cfg)[1])[:, None]
        Jc = np.concatenate([J_pose, J_intr], axis=2) * sw[..., None]  # (N, 2, 10)
        # Normal equations in blocks: U (cameras), W (cameras x points, per observation), V (3x3
        # per point).
        U, gc, W, V, gp = kernels.normal_equations(Jc, J_pt * sw[..., None], res * sw, cols, slots, p.obs_point, n_pts, nc)
        cams, prior_res, prior_jac = _prior_residuals(p, cfg)
        free = intr_col[cams, 0] >= 0
        f_cols = intr_col[cams[free], 0]
        U[f_cols, f_cols] += prior_jac[free] ** 2
        gc[f_cols] += prior_jac[free] * prior_res[free]
        while True:
            Vinv = kernels.damped_inverses(V, lam)
            S, z = kernels.schur_terms(W, Vinv, gp, cols, slots, by_point, starts, nc)
            # S = U + diag(lam U_ii + 1e-12) - Z in Z's place, the diagonal summed in that order: the
            # system is nc x nc, 11 MB at 200 images, and a copy of U per damping try is not needed.
            diagonal = np.diag(U) + (lam * np.diag(U) + 1e-12) - np.diag(S)
            np.subtract(U, S, out=S)
            S.flat[:: nc + 1] = diagonal
            rhs = z - gc
            try:
                dc = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S, overwrite_a=True), rhs) if nc else np.zeros(0)
            except np.linalg.LinAlgError:
                lam *= 10
                if lam > 1e10:
                    return p, cost, it
                continue
            dp = kernels.point_steps(W, Vinv, gp, cols, slots, p.obs_point, dc)
            trial = _apply(p, pose_col, intr_col, dc, dp.ravel())
            new = _cost(trial, cfg)
            if np.isfinite(new) and new < cost:
                p, improvement, cost = trial, (cost - new) / max(cost, 1e-300), new
                lam = max(lam / 3, 1e-9)
                break
            lam *= 4
            if lam > 1e10:
                return p, cost, it
        if improvement < cfg.function_tolerance:
            break
    return p, cost, it


def _solve_scipy(p: BundleProblem, cfg: BundleConfig) -> tuple[BundleProblem, float, int]:
    from scipy.optimize import least_squares  # 0.12 s to load: not at the command line's start

    pose_col, intr_col, nc = _camera_columns(p, cfg)
    n_obs, n_pts = len(p.obs_xy), len(p.points)

    def unpack(x: Array) -> BundleProblem:
        return _apply(p, pose_col, intr_col, x[:nc], x[nc:])

    # The focal priors' rows go through scipy's loss like the observations' (the Schur solver's
    # do not): the same minimum while they stay under loss_scale.
    cams = _prior_residuals(p, cfg)[0]

    def fun(x: Array) -> Array:
        q = unpack(x)
        return np.concatenate([residuals(q).ravel(), _prior_residuals(q, cfg)[1]])

    cols = np.concatenate(
        [pose_col[p.obs_image], intr_col[p.camera[p.obs_image]], nc + 3 * p.obs_point[:, None] + np.arange(3)], 1
    )
    rows = np.repeat(np.arange(n_obs), cols.shape[1])
    keep = cols.ravel() >= 0
    pattern = sp.coo_matrix((np.ones(keep.sum()), (rows[keep], cols.ravel()[keep])), shape=(n_obs, nc + 3 * n_pts)).tocsr()
    sparsity = sp.vstack([pattern, pattern]).tocsr()[np.argsort(np.concatenate([2 * np.arange(n_obs), 2 * np.arange(n_obs) + 1]))]
    f_cols = intr_col[cams, 0]
    prior_rows = sp.coo_matrix(
        (np.ones(int((f_cols >= 0).sum())), (np.flatnonzero(f_cols >= 0), f_cols[f_cols >= 0])), shape=(len(cams), nc + 3 * n_pts)
    )
    sparsity = sp.vstack([sparsity, prior_rows]).tocsr()
    loss = "linear" if cfg.loss == "linear" else cfg.loss
    x0 = np.zeros(nc + 3 * n_pts)
    sol = least_squares(
        fun,
        x0,
        jac_sparsity=sparsity,
        method="trf",
        loss=loss,
        f_scale=cfg.loss_scale,
        x_scale="jac",
        ftol=cfg.function_tolerance,
        max_nfev=cfg.max_iterations,
    )
    out = unpack(sol.x)
    return out, _cost(out, cfg), int(sol.nfev)


def bundle_adjust(p: BundleProblem, cfg: BundleConfig = BundleConfig()) -> tuple[BundleProblem, BundleReport]:
    """Minimise the robust reprojection cost; returns the refined problem and a report."""
    initial = _cost(p, cfg)
    if len(p.obs_xy) == 0:
        return p, BundleReport(initial, initial, 0, np.zeros(0))
    out, final, iterations = (_solve_schur if cfg.solver == "schur" else _solve_scipy)(p, cfg)
    return out, BundleReport(initial, final, iterations, np.linalg.norm(residuals(out), axis=1))
