"""Bundle adjustment on synthetic problems with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from wildsplat.geometry import look_at
from wildsplat.sfm import bundle_kernels as kernels
from wildsplat.sfm.bundle import (
    BundleConfig,
    BundleProblem,
    _apply,
    _camera_columns,
    _cost,
    _jacobians,
    _observation_layout,
    bundle_adjust,
    project,
    residuals,
)


def make_problem(num_images: int = 8, num_points: int = 300, seed: int = 0) -> BundleProblem:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1, 1, (num_points, 3))
    R, t = [], []
    for a in np.linspace(0, np.pi / 2, num_images):
        center = np.array([4 * np.sin(a), -1.0, -4 * np.cos(a)])
        Ri, ti = look_at(center, np.zeros(3), np.array([0, -1.0, 0]))
        R.append(Ri)
        t.append(ti)
    intr = np.array([[500.0, 256.0, 192.0, -0.05]])
    obs_image = np.repeat(np.arange(num_images), num_points)
    obs_point = np.tile(np.arange(num_points), num_images)
    p = BundleProblem(
        np.array(R),
        np.array(t),
        np.zeros(num_images, np.int64),
        intr,
        points,
        obs_image,
        obs_point,
        np.zeros((len(obs_image), 2)),
    )
    p.obs_xy = residuals(p) + rng.normal(0, 0.3, (len(obs_image), 2))
    return p


def perturb(p: BundleProblem, seed: int = 1) -> BundleProblem:
    rng = np.random.default_rng(seed)
    points = p.points + rng.normal(0, 0.02, p.points.shape)
    q = BundleProblem(
        p.R.copy(),
        p.t.copy(),
        p.camera,
        p.intrinsics * [1.05, 1, 1, 0],
        points,
        p.obs_image,
        p.obs_point,
        p.obs_xy,
        p.image_fixed.copy(),
    )
    for i in range(1, len(q.R)):
        q.R[i] = Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix() @ q.R[i]
        q.t[i] += rng.normal(0, 0.03, 3)
    q.image_fixed[0] = True
    return q


def test_jacobian_matches_finite_differences() -> None:
    p = perturb(make_problem(3, 20))
    p.image_fixed[:] = False
    cfg = BundleConfig(refine=("f", "cx", "cy", "k"))
    pose_col, intr_col, nc = _camera_columns(p, cfg)
    res, J_pose, J_intr, J_pt = _jacobians(p)
    i = p.obs_image
    pixels = project(p.R[i], p.t[i], p.intrinsics[p.camera[i]], p.points[p.obs_point])[0]
    np.testing.assert_allclose(res, pixels - p.obs_xy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(residuals(p), res, rtol=0, atol=1e-9)
    eps = 1e-6
    obs = 5
    for col in range(6):
        dc = np.zeros(nc)
        dc[pose_col[p.obs_image[obs], col]] = eps
        num = (residuals(_apply(p, pose_col, intr_col, dc, np.zeros(3 * len(p.points))))[obs] - res[obs]) / eps
        np.testing.assert_allclose(num, J_pose[obs, :, col], rtol=1e-4, atol=1e-3)
    for col in range(4):
        dc = np.zeros(nc)
        dc[intr_col[0, col]] = eps
        num = (residuals(_apply(p, pose_col, intr_col, dc, np.zeros(3 * len(p.points))))[obs] - res[obs]) / eps
        np.testing.assert_allclose(num, J_intr[obs, :, col], rtol=1e-4, atol=1e-3)
    for col in range(3):
        dp = np.zeros(3 * len(p.points))
        dp[3 * p.obs_point[obs] + col] = eps
        num = (residuals(_apply(p, pose_col, intr_col, np.zeros(nc), dp))[obs] - res[obs]) / eps
        np.testing.assert_allclose(num, J_pt[obs, :, col], rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("loss", ["cauchy", "huber", "linear"])
def test_schur_recovers_cameras_and_focal(loss: str) -> None:
    truth = make_problem()
    start = perturb(truth)
    cfg = BundleConfig(loss=loss)
    out, report = bundle_adjust(start, cfg)
    assert report.final_cost <= _cost(truth, cfg)  # at least as good as the true cameras
    # 0.3 px noise: the optimum sits at ~0.3 px RMS per coordinate.
    assert np.sqrt(np.mean(report.residuals**2) / 2) < 0.35
    assert abs(out.intrinsics[0, 0] / 500.0 - 1) < 0.01
    assert abs(out.intrinsics[0, 3] + 0.05) < 0.01
    np.testing.assert_array_equal(out.R[0], start.R[0])  # the gauge image stays put


def test_schur_and_scipy_reach_the_same_cost() -> None:
    start = perturb(make_problem(5, 80))
    # Least squares proper: scipy's trust region stalls early under the non-convex Cauchy loss.
    _, a = bundle_adjust(start, BundleConfig(loss="linear", max_iterations=100))
    _, b = bundle_adjust(start, BundleConfig(solver="scipy", loss="linear", max_iterations=200, function_tolerance=1e-10))
    assert a.final_cost == pytest.approx(b.final_cost, rel=1e-3)


def test_robust_loss_survives_gross_outliers() -> None:
    truth = make_problem()
    start = perturb(truth)
    bad = np.random.default_rng(3).choice(len(start.obs_xy), len(start.obs_xy) // 10, replace=False)
    start.obs_xy = start.obs_xy.copy()
    start.obs_xy[bad] += np.random.default_rng(4).uniform(-40, 40, (len(bad), 2))
    out, report = bundle_adjust(start)
    good = np.setdiff1d(np.arange(len(start.obs_xy)), bad)
    assert np.median(report.residuals[good]) < 0.5
    assert abs(out.intrinsics[0, 0] / 500.0 - 1) < 0.01


def test_a_focal_prior_holds_a_weakly_observed_camera() -> None:
    """Three narrow views (a 1500 px focal at 20 times the object's size): the focal barely moves
    the reprojection error, so an adjustment started 25% off ends 12% off with the same error; with
    the true focal as prior it ends at it, at the same error, in both solvers."""
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (200, 3)) * [1, 1, 0.3]
    poses = [
        look_at(np.array([20 * np.sin(a), 0.5 * k, -20 * np.cos(a)]), np.zeros(3), np.array([0, -1.0, 0]))
        for k, a in enumerate([-0.08, 0.0, 0.08])
    ]
    R, t = np.array([p[0] for p in poses]), np.array([p[1] for p in poses])
    obs_image, obs_point = np.repeat(np.arange(3), 200), np.tile(np.arange(200), 3)
    true = BundleProblem(
        R, t, np.zeros(3, np.int64), np.array([[1500.0, 512, 384, 0]]), points, obs_image, obs_point, np.zeros((600, 2))
    )
    xy = residuals(true) + rng.normal(0, 0.5, (600, 2))
    noisy = points + rng.normal(0, 0.01, points.shape)

    def adjusted(prior: float, solver: str) -> tuple[float, float]:
        start = BundleProblem(
            R.copy(),
            t.copy(),
            true.camera,
            np.array([[1875.0, 512, 384, 0]]),
            noisy,
            obs_image,
            obs_point,
            xy,
            np.array([True, False, False]),
            focal_prior=np.array([prior]),
        )
        out, report = bundle_adjust(start, BundleConfig(solver=solver, loss="linear", max_iterations=100))  # type: ignore[arg-type]
        return float(out.intrinsics[0, 0] / 1500.0), float(report.residuals.mean())

    free, free_error = adjusted(np.nan, "schur")
    assert abs(free - 1) > 0.05
    for solver in ("schur", "scipy"):
        held, error = adjusted(1500.0, solver)
        assert abs(held - 1) < 0.01 and error == pytest.approx(free_error, rel=0.01), solver


def test_reduced_camera_system_matches_the_dense_schur_complement() -> None:
    """The kernels' camera system ``U - W V^-1 W^T`` and right-hand side against the Schur
    complement of the dense normal equations ``J^T J``, with a fixed image and fixed principal
    points (columns the kernels skip)."""
    p = perturb(make_problem(4, 30))
    pose_col, intr_col, nc = _camera_columns(p, BundleConfig())
    cols, slots, by_point, starts = _observation_layout(p, pose_col, intr_col)
    res, J_pose, J_intr, J_pt = _jacobians(p)
    Jc = np.ascontiguousarray(np.concatenate([J_pose, J_intr], axis=2))
    U, gc, W, V, gp = kernels.normal_equations(Jc, J_pt, res, cols, slots, p.obs_point, len(p.points), nc)
    damped = V + (0.3 * np.einsum("nii->ni", V) + 1e-12)[:, :, None] * np.eye(3)
    np.testing.assert_allclose(kernels.damped_inverses(V, 0.3), np.linalg.inv(damped), rtol=1e-9)
    Vinv = np.linalg.inv(V)
    Z, z = kernels.schur_terms(W, Vinv, gp, cols, slots, by_point, starts, nc)
    n_obs, n_pts = len(res), len(p.points)
    J = np.zeros((2 * n_obs, nc + 3 * n_pts))
    for o in range(n_obs):
        for s in range(10):
            if cols[o, s] >= 0:
                J[2 * o : 2 * o + 2, cols[o, s]] += Jc[o, :, s]
        J[2 * o : 2 * o + 2, nc + 3 * p.obs_point[o] : nc + 3 * p.obs_point[o] + 3] = J_pt[o]
    H, g = J.T @ J, J.T @ res.ravel()
    Hpp_inv = np.linalg.inv(H[nc:, nc:])
    S = H[:nc, :nc] - H[:nc, nc:] @ Hpp_inv @ H[nc:, :nc]
    np.testing.assert_allclose(U - Z, S, rtol=1e-8, atol=1e-8 * np.abs(S).max())
    np.testing.assert_allclose(z - gc, -(g[:nc] - H[:nc, nc:] @ Hpp_inv @ g[nc:]), rtol=1e-8, atol=1e-8 * np.abs(g).max())
    # Scale is free (one fixed image), so the system is singular: any camera step will do.
    dc = np.random.default_rng(0).normal(0, 1e-3, nc)
    dp = kernels.point_steps(W, Vinv, gp, cols, slots, p.obs_point, dc)
    np.testing.assert_allclose(dp.ravel(), Hpp_inv @ (-g[nc:] - H[nc:, :nc] @ dc), rtol=1e-8, atol=1e-12)
