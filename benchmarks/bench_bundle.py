"""Bundle adjustment solvers on one problem: our Schur-complement LM against scipy's least_squares.

    taskset -c 0 .venv/bin/python benchmarks/bench_bundle.py

A synthetic problem the size of a dtu24 global adjustment (49 cameras on an arc, 3,300 points
seen by 5 neighbouring cameras each, 0.3 px noise, poses and points perturbed, focal 5% off).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial.transform import Rotation

from wildsplat.geometry import look_at
from wildsplat.sfm.bundle import BundleConfig, BundleProblem, bundle_adjust, residuals


def problem(num_images: int = 49, num_points: int = 3300, per_point: int = 4, seed: int = 0) -> BundleProblem:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1, 1, (num_points, 3))
    R, t = [], []
    for a in np.linspace(0, np.pi, num_images):
        Ri, ti = look_at(np.array([4 * np.sin(a), -1.0, -4 * np.cos(a)]), np.zeros(3), np.array([0, -1.0, 0]))
        R.append(Ri)
        t.append(ti)
    # Each point is seen by a run of neighbouring cameras, as tracks are.
    first = rng.integers(0, num_images - per_point, num_points)
    obs_image = (first[:, None] + np.arange(per_point + 1)).ravel()
    obs_point = np.repeat(np.arange(num_points), per_point + 1)
    intr = np.array([[900.0, 192.0, 192.0, 0.01]])
    truth = BundleProblem(
        np.array(R),
        np.array(t),
        np.zeros(num_images, np.int64),
        intr,
        points,
        obs_image,
        obs_point,
        np.zeros((len(obs_image), 2)),
    )
    xy = residuals(truth) + rng.normal(0, 0.3, (len(obs_image), 2))
    Rp = np.array([Rotation.from_rotvec(rng.normal(0, 0.003, 3)).as_matrix() @ r for r in R])
    fixed = np.zeros(num_images, bool)
    fixed[0] = True
    Rp[0] = R[0]
    tp = np.array(t) + rng.normal(0, 0.01, (num_images, 3)) * ~fixed[:, None]
    return BundleProblem(
        Rp, tp, truth.camera, intr * [1.05, 1, 1, 1], points + rng.normal(0, 0.005, points.shape), obs_image, obs_point, xy, fixed
    )


def main() -> None:
    p = problem()
    print(f"{len(p.R)} cameras, {len(p.points)} points, {len(p.obs_xy)} observations")
    print("| solver | loss | time (s) | iterations / evaluations | final RMS (px) | focal |")
    print("|---|---|---|---|---|---|")
    for solver, loss in (("schur", "cauchy"), ("schur", "linear"), ("scipy", "linear")):
        cfg = BundleConfig(solver=solver, loss=loss, max_iterations=50 if solver == "schur" else 200, function_tolerance=1e-6)  # type: ignore[arg-type]
        t0 = time.perf_counter()
        out, rep = bundle_adjust(p, cfg)
        dt = time.perf_counter() - t0
        rms = float(np.sqrt(np.mean(rep.residuals**2)))
        print(f"| {solver} | {loss} | {dt:.2f} | {rep.iterations} | {rms:.3f} | {out.intrinsics[0, 0]:.1f} |", flush=True)


if __name__ == "__main__":
    main()
