"""Scene graphs and global alignment on synthetic pairwise pointmaps with known cameras."""

from __future__ import annotations

import numpy as np
import pytest

from wildsplat.errors import WildsplatError
from wildsplat.metrics import pose_metrics
from wildsplat.pointmap.align import AlignConfig, global_align
from wildsplat.pointmap.graph import make_pairs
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
    assert result.losses[-1] < 0.8 * result.losses[0]  # measured 0.60: the spanning-tree start is already close
    assert rec.dense is not None and len(rec.dense) == 6 * 64 * 48 - 12 * 64


def test_known_focal_stays_fixed_and_disconnected_graphs_are_refused(small_scene: SyntheticScene) -> None:
    pairs, _ = synthetic_pointmaps(small_scene, make_pairs(6, "oneref"), noise=0.0)
    result = global_align(pairs, 6, AlignConfig(iterations=20, focal=52.5, threads=1), progress=False)
    assert np.allclose(result.focals, 52.5)
    broken, _ = synthetic_pointmaps(small_scene, [(0, 1), (1, 0), (2, 3), (3, 2), (4, 5), (5, 4)], noise=0.0)
    with pytest.raises(WildsplatError, match="does not connect"):
        global_align(broken, 6, AlignConfig(iterations=1), progress=False)
