"""Every focal hypothesis of our SfM on a sparse set: the model each start converges to, against the reference.

    .venv/bin/python benchmarks/bench_focal_hypotheses.py ../shared/data dtu24 5 --engine global

Sets of up to ``focal_search_max_images`` images without EXIF are mapped once per focal
hypothesis and ``best_hypothesis`` keeps one model; this prints, per start, the focal and radial
term it ends at, how far that moves the image corners, the images and points, how many starts reach
the same model, the ATE and rotation error against the reference, and which model is kept. Views
are evenly spaced in name order, as in ``wildsplat bench``; the images are ingested at 512 px.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from wildsplat.bench import select_views
from wildsplat.bench_datasets import find_datasets
from wildsplat.ingest import IngestConfig, ingest_folder
from wildsplat.metrics import pose_metrics
from wildsplat.sfm import focal_search, mapper, model
from wildsplat.sfm.features import FeatureConfig, MatchConfig, extract_features, match_pairs, select_pairs
from wildsplat.sfm.tracks import build_tracks
from wildsplat.sfm.verify import VerifyConfig, verify_pairs

ROOT = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("dataset")
    ap.add_argument("views", type=int)
    ap.add_argument("--engine", choices=["incremental", "global"], default="incremental")
    ap.add_argument("--features", choices=["sift", "asift"], default="asift")
    args = ap.parse_args()
    dataset = next(d for d in find_datasets([args.data], ROOT / "datasets.toml") if d.name == args.dataset)
    assert dataset.reference is not None, f"{dataset.name} has no reference"
    names = select_views(dataset.image_names(), args.views)
    with tempfile.TemporaryDirectory() as tmp:
        src, work = Path(tmp) / "src", Path(tmp) / "input"
        src.mkdir()
        work.mkdir()
        for n in names:
            (src / n).symlink_to(dataset.images.resolve() / n)
        ingest_folder(src, work, IngestConfig(), progress=False)
        features = extract_features(work, names, FeatureConfig(kind=args.features), 2, False, None)
    geometries = verify_pairs(
        features, match_pairs(features, select_pairs(features, MatchConfig()), MatchConfig(), 2, False), VerifyConfig(), 2
    )
    tracks = build_tracks([len(f.keypoints) for f in features], geometries)
    cfg = mapper.MapperConfig(engine=args.engine)
    camera_of = model.camera_groups([f.size for f in features], cfg.camera_mode, np.full(len(names), np.nan))
    seen = model.on_camera_centres(features, camera_of)
    intrinsics, _ = focal_search.initial_intrinsics(seen, camera_of, geometries, np.full(len(names), np.nan))
    reference = dataset.reference.load()
    starts, models = [], []
    for h in [intrinsics, *focal_search.focal_hypotheses(seen, camera_of, intrinsics, np.ones(len(intrinsics), bool))]:
        if args.engine == "global":
            found = focal_search.global_models(seen, tracks, geometries, camera_of, [h], cfg, False, 2)[0]
        else:
            found = focal_search.map_hypotheses(seen, tracks, geometries, camera_of, [h], cfg, False)
        if found:
            starts.append(float(h[0, 0]))
            models.append(found[0])
    kept = focal_search.best_hypothesis(models, seen, camera_of, cfg) if models else -1
    print(f"{dataset.name}, {args.views} views, {args.engine}, {args.features}: {len(models)} starts gave a model")
    print("| start f | f | k | corners moved | images | points | starts reaching it | ATE (% diam.) | rotation (deg) | kept |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for i, (start, m) in enumerate(zip(starts, models, strict=True)):
        rec = model.to_reconstruction(m, features, tracks, camera_of, names, cfg.camera_model)
        same = sum(focal_search.same_model(m, o) for o in models)
        if len(m.registered) >= 3:
            pm = pose_metrics(rec, reference)
            ate, rot = f"{pm.ate_rmse_pct:.3g}", f"{pm.rot_error_mean_deg:.3g}"
        else:
            ate = rot = "-"
        corner = 100 * float(np.abs(focal_search.corner_distortion(m, seen, camera_of)).max())
        print(
            f"| {start:.0f} | {m.intrinsics[0, 0]:.0f} | {m.intrinsics[0, 3]:+.3f} | {corner:.1f}% | {len(m.registered)} | "
            f"{int(m.valid.sum())} | {same} | {ate} | {rot} | {'yes' if i == kept else ''} |"
        )


if __name__ == "__main__":
    main()
