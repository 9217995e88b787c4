"""Scene graphs, global alignment on synthetic pairwise pointmaps, the stereo source and the
pointmap pipeline, on scenes with known cameras and depths."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import dataset
from scipy.spatial.transform import Rotation

from wildsplat.errors import WildsplatError
from wildsplat.io.reference import read_reference
from wildsplat.metrics import pose_metrics
from wildsplat.pointmap import AlignConfig
from wildsplat.pointmap.align import global_align
from wildsplat.pointmap.graph import make_pairs, pairs_by_matches
from wildsplat.pointmap.pipeline import PointmapConfig, parse_graph, resolve_graph, run_pointmaps
from wildsplat.pointmap.refine import refine_poses
from wildsplat.pointmap.stereo import NOT_POSED, StereoConfig, StereoSource
from wildsplat.reconstruction import Image, Reconstruction
from wildsplat.sfm.features import read_image
from wildsplat.synthetic import SceneConfig, SyntheticScene, synthetic_pointmaps


def test_scene_graphs() -> None:
    assert len(make_pairs(10, "complete")) == 90
    swin = make_pairs(10, "swin", k=2)
    assert len(swin) == 40 and (9, 0) in swin and (0, 9) in swin and (0, 2) in swin and (0, 3) not in swin
    log = make_pairs(10, "logwin", k=3)
    assert {(0, 1), (0, 2), (0, 4)} <= set(log) and (0, 3) not in log and len(log) == 60
    assert make_pairs(4, "oneref", ref=2) == [(0, 2), (1, 2), (2, 0), (2, 1), (2, 3), (3, 2)]
    with pytest.raises(WildsplatError):
        make_pairs(1)


@pytest.fixture(scope="module")
def small_scene() -> SyntheticScene:
    return SyntheticScene(SceneConfig(num_views=6, width=64, height=48, focal=52.5))


@pytest.mark.slow
def test_global_alignment_recovers_poses_and_focal(small_scene: SyntheticScene) -> None:
    pairs, images = synthetic_pointmaps(small_scene, make_pairs(6), noise=0.01)
    for p in pairs:  # image 0's top rows are never trusted: they must stay out of the cloud
        if p.i == 0:
            p.conf_i[:12] = 0
        if p.j == 0:
            p.conf_j[:12] = 0
    result = global_align(pairs, 6, AlignConfig(iterations=300, threads=1), progress=False)
    names = [small_scene.reconstruction.images[i].name for i in sorted(small_scene.reconstruction.images)]
    rec = result.reconstruction(names, images)
    metrics = pose_metrics(rec, small_scene.reconstruction)
    assert metrics.ate_rmse_pct < 0.2 and metrics.rot_error_mean_deg < 0.2
    assert np.all(np.abs(result.focals / 52.5 - 1) < 0.01)
    assert result.losses[-1] < 0.95 * result.losses[0]  # measured 0.86: the spanning-tree start is already close
    assert rec.dense is not None and len(rec.dense) == 6 * 64 * 48 - 12 * 64


def test_global_alignment_on_two_threads_repeats_exactly_and_agrees_with_one_thread() -> None:
    """Two runs on two threads give the same poses and depths (advanced indexing's backward
    accumulated in a varying order: 4 runs of 5 dtu24 views gave 4 different alignments)."""
    scene = SyntheticScene(SceneConfig(num_views=8, width=96, height=72, focal=80.0))
    pairs, _ = synthetic_pointmaps(scene, make_pairs(8), noise=0.02, seed=3)
    runs = [global_align(pairs, 8, AlignConfig(iterations=60, threads=2), progress=False) for _ in range(3)]
    for r in runs[1:]:
        assert r.losses == runs[0].losses
        assert np.array_equal(r.R, runs[0].R) and np.array_equal(r.depths, runs[0].depths)
    # One thread sums the loss in another order (its last digits differ); the solution may move by
    # that much only (measured: poses and depths identical, the final loss 1e-7 relative apart).
    one = global_align(pairs, 8, AlignConfig(iterations=60, threads=1), progress=False)
    np.testing.assert_allclose(one.losses, runs[0].losses, rtol=1e-5)
    np.testing.assert_allclose(one.R, runs[0].R, atol=1e-5)
    np.testing.assert_allclose(one.depths, runs[0].depths, rtol=1e-5)


def test_known_focal_stays_fixed_and_disconnected_graphs_are_refused(small_scene: SyntheticScene) -> None:
    pairs, _ = synthetic_pointmaps(small_scene, make_pairs(6, "oneref"), noise=0.0)
    result = global_align(pairs, 6, AlignConfig(iterations=20, focal=52.5, threads=1), progress=False)
    assert np.allclose(result.focals, 52.5)
    broken, _ = synthetic_pointmaps(small_scene, [(0, 1), (1, 0), (2, 3), (3, 2), (4, 5), (5, 4)], noise=0.0)
    with pytest.raises(WildsplatError, match="does not connect"):
        global_align(broken, 6, AlignConfig(iterations=1), progress=False)


@pytest.fixture(scope="module")
def arc_views() -> tuple[SyntheticScene, list[np.ndarray]]:
    scene = SyntheticScene(SceneConfig(num_views=6, arc_degrees=100.0))
    return scene, [scene.render(i)[0] for i in sorted(scene.reconstruction.images)]


@pytest.mark.slow
def test_stereo_source_gives_true_depths_in_the_first_camera(arc_views):
    scene, rgbs = arc_views
    src = StereoSource(StereoConfig(), focal_prior=scene.config.focal)
    pairs = [(0, 1), (1, 0), (2, 4)]
    out = src.predict(rgbs, pairs, progress=False)
    assert [(p.i, p.j) for p in out] == pairs
    rec = scene.reconstruction
    ids = sorted(rec.images)
    for p in out:
        _, depth, _ = scene.render(ids[p.i])
        ok = (p.conf_i > 0) & (depth > 0)
        assert ok.mean() > 0.1  # measured 0.18-0.74 over pairs and runs (RANSAC poses vary)
        scale = np.median(depth[ok] / p.pts_i[..., 2][ok])
        rel = np.abs(scale * p.pts_i[..., 2][ok] - depth[ok]) / depth[ok]
        assert np.median(rel) < 0.01
        # pts_j: image j's points in camera i's frame lie on camera j's rays after the true motion
        a, b = rec.images[ids[p.i]], rec.images[ids[p.j]]
        okj = np.isfinite(p.pts_j[..., 2]) & (p.conf_j > 0)
        world = (scale * p.pts_j[okj].astype(np.float64) - a.tvec) @ a.R
        _, zj = b.project(rec.cameras[1], world)
        _, true_j, _ = scene.render(ids[p.j])
        assert np.median(np.abs(zj - true_j[okj]) / true_j[okj]) < 0.01
    assert src.predict(rgbs, [(0, 5), (5, 0)], progress=False) == [] and (0, 5) in src.dropped


@pytest.mark.slow
def test_pointmap_pipeline_with_stereo_recovers_the_cameras(arc_views):
    scene, rgbs = arc_views
    rec = scene.reconstruction
    names = [rec.images[i].name for i in sorted(rec.images)]
    cfg = PointmapConfig(align=AlignConfig(iterations=150), focal=scene.config.focal)
    result = run_pointmaps(rgbs, names, cfg, progress=False)
    m = pose_metrics(result.reconstruction, rec)
    assert m.num_matched == 6 and m.ate_rmse_pct < 0.5 and m.rot_error_mean_deg < 0.5
    assert result.counts["dense_points"] > 100_000 and not result.unconnected
    assert result.details["refine"]["reprojection_px_median"] < 0.5  # the bundle adjustment ran (measured 0.16 px)
    cam = next(iter(result.reconstruction.cameras.values()))
    assert (cam.width, cam.height) == (512, 384) and cam.params[0] == pytest.approx(scene.config.focal, rel=1e-3)


def test_graph_specs_and_memory_refusal():
    assert parse_graph("swin-2", 10) == make_pairs(10, "swin", k=2)
    assert parse_graph("oneref-3", 5) == make_pairs(5, "oneref", ref=3)
    with pytest.raises(WildsplatError, match="unknown scene graph"):
        parse_graph("ring", 5)
    rgbs = [np.zeros((384, 512, 3), np.uint8)] * 40
    with pytest.raises(WildsplatError, match="sparser graph"):
        run_pointmaps(rgbs, [f"{k}.png" for k in range(40)], PointmapConfig(graph="complete", max_memory_gb=1.0), progress=False)


def _true_poses(scene: SyntheticScene) -> tuple[np.ndarray, np.ndarray]:
    ims = [scene.reconstruction.images[i] for i in sorted(scene.reconstruction.images)]
    return np.stack([im.R for im in ims]), np.stack([im.tvec for im in ims])


@pytest.mark.slow
def test_stereo_along_given_poses_and_refined_poses(arc_views):
    """Stereo along given poses gives true depths; the bundle adjustment pulls a camera started
    20 degrees and a fifth of the trajectory off back onto the truth (plain adjustment from that
    start settles 20 degrees off: its re-registration by PnP is what gets it out) and registers
    an image given without a pose."""
    scene, rgbs = arc_views
    rec = scene.reconstruction
    ids = sorted(rec.images)
    R, t = _true_poses(scene)
    src = StereoSource(StereoConfig(), focal_prior=scene.config.focal)
    src.match(rgbs, make_pairs(6, "complete"), progress=False)
    out = src.predict(rgbs, [(1, 2), (2, 1), (3, 4)], progress=False, poses={k: (R[k], t[k]) for k in (1, 2, 3)})
    assert [(p.i, p.j) for p in out] == [(1, 2), (2, 1)] and src.dropped[(3, 4)] == NOT_POSED
    _, depth, _ = scene.render(ids[1])
    ok = (out[0].conf_i > 0) & (depth > 0)
    scale = np.median(depth[ok] / out[0].pts_i[..., 2][ok])
    assert np.median(np.abs(scale * out[0].pts_i[..., 2][ok] - depth[ok]) / depth[ok]) < 0.01
    centers = -np.einsum("nji,nj->ni", R, t)
    diameter = np.max(np.linalg.norm(centers[:, None] - centers[None], axis=-1))
    R0, t0 = R.copy(), t.copy()
    R0[2] = Rotation.from_rotvec(np.radians(20.0) * np.array([0.6, 0.8, 0.0])).as_matrix() @ R[2]
    t0[2] = -R0[2] @ (centers[2] + 0.2 * diameter * np.array([1.0, 0.0, 0.0]))
    given = {k: (R0[k], t0[k]) for k in range(5)}  # image 5 unposed: PnP registers it
    refined = refine_poses(src.features, src.geometries, given, scene.config.focal, False)
    assert sorted(refined.poses) == list(range(6)) and refined.stats["images_added"] == 1
    est = Reconstruction(cameras=dict(rec.cameras))
    for k, i in enumerate(ids):
        est.images[i] = Image.from_Rt(i, rec.images[i].name, rec.images[i].camera_id, *refined.poses[k])
    m = pose_metrics(est, rec)
    assert m.rot_error_max_deg < 0.5 and m.ate_max_pct < 0.5, (m.rot_error_max_deg, m.ate_max_pct)  # measured 0.16, 0.05%
    assert refined.stats["reprojection_px_median"] < 0.5


@pytest.mark.slow
def test_stereo_focal_search_calibrates_the_camera(arc_views):
    scene, rgbs = arc_views
    src = StereoSource(StereoConfig(threads=2))
    src.match(rgbs, make_pairs(6, "complete"), progress=False)
    assert src.focal_source == "focal search"
    assert src.focal == pytest.approx(scene.config.focal, rel=0.02)


@pytest.mark.slow
def test_stereo_pipeline_poses_ten_sparse_dtu_views():
    """The issue's target: 10 evenly spaced dtu24 views, every one posed, ATE < 3% of the
    trajectory diameter, at least 200k dense points (measured 10/10, 0.52%, 690k points)."""
    image_dir = dataset("dtu24") / "image"
    names = sorted(p.name for p in image_dir.iterdir())
    sel = [names[round(k)] for k in np.linspace(0, len(names) - 1, 10)]
    ref = read_reference(image_dir.parent / "cameras.npz", image_dir, (200.0, 0.0), 0.32)
    focal = float(next(iter(ref.cameras.values())).params[0])
    cfg = PointmapConfig(focal=focal, stereo=StereoConfig(threads=2))
    result = run_pointmaps([read_image(image_dir / n) for n in sel], sel, cfg, progress=False)
    m = pose_metrics(result.reconstruction, ref)
    assert m.num_matched == 10 and m.ate_rmse_pct < 3.0, m.ate_rmse_pct
    assert result.counts["dense_points"] >= 200_000


def test_images_posed_only_by_the_refinement_are_carried_into_the_aligned_frame(small_scene: SyntheticScene):
    from wildsplat.geometry import Sim3
    from wildsplat.pointmap.align import Alignment
    from wildsplat.pointmap.pipeline import _carry_over

    R, t = _true_poses(small_scene)
    names = [f"{k}.png" for k in range(len(R))]
    S = Sim3(2.5, Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix(), np.array([1.0, -2.0, 0.5]))
    refined = {}
    for k in range(len(R)):  # the refinement's frame: the true world mapped by S^-1
        C = S.inverse().apply((-R[k].T @ t[k])[None])[0]
        Rk = R[k] @ S.R
        refined[names[k]] = (Rk, -Rk @ C)
    aligned = names[:-1]
    zeros = np.zeros((len(aligned), 1, 1), np.float32)
    al = Alignment(R[:-1], t[:-1], np.ones(len(aligned)), zeros, zeros[..., None].repeat(3, -1), zeros)
    out = _carry_over(refined, aligned, al)
    assert list(out) == [names[-1]]
    Rc, tc = out[names[-1]]
    assert np.allclose(Rc, R[-1], atol=1e-9) and np.allclose(tc, t[-1], atol=1e-9)


@pytest.mark.slow
def test_graph_by_matches_picks_the_overlapping_views(arc_views):
    """Shuffled views of an arc: each image's best-matched partners are its arc neighbours, and
    the spanning tree joins a weakly matched image that no one ranks first."""
    counts = {(0, 1): 500, (1, 2): 400, (0, 2): 300, (2, 3): 20, (1, 3): 10}
    assert pairs_by_matches(4, counts, 1) == sorted({(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)})
    scene, rgbs = arc_views
    order = [3, 0, 5, 1, 4, 2]  # file order says nothing about which views overlap
    src = StereoSource(StereoConfig(threads=2), focal_prior=scene.config.focal)
    src.match([rgbs[k] for k in order], make_pairs(6, "complete"), progress=False)
    pairs = pairs_by_matches(6, {p: g.num_inliers for p, g in src.geometries.items()}, 2)
    steps = {abs(order[i] - order[j]) for i, j in pairs}
    assert steps <= {1, 2} and len(pairs) >= 2 * 5  # measured: 7 pairs, all 5 neighbours and 2 next-but-one
    with pytest.raises(WildsplatError, match="needs --source stereo"):
        run_pointmaps(rgbs, [f"{k}.png" for k in range(6)], PointmapConfig(source="dust3r", graph="matches-3"), progress=False)


def test_the_auto_graph_is_complete_for_few_images_and_sparse_beyond() -> None:
    assert resolve_graph(PointmapConfig(), 20) == "complete"
    assert resolve_graph(PointmapConfig(), 21) == "matches-5"  # fox's 50 frames: 12.8 GB with the complete graph
    assert resolve_graph(PointmapConfig(source="dust3r"), 50) == "swin-5"  # matches-K needs the stereo matches
    assert resolve_graph(PointmapConfig(graph="logwin-3"), 50) == "logwin-3"
    assert len(parse_graph(resolve_graph(PointmapConfig(source="dust3r"), 50), 50)) < 50 * 49 / 4
