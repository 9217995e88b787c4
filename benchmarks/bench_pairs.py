"""Retrieval pairs against all pairs for our SfM: pairs matched, images registered, ATE, time.

    .venv/bin/python benchmarks/bench_pairs.py [--views 50,100,200] [--neighbours 20]
        [--modes exhaustive,retrieval] [--exhaustive-up-to 200] [--workers 2] [--work DIR] [--plot FILE]

The synthetic scene (ground truth; an orbit of any number of views at 512x384) is rendered at each
view count into ``--work`` (kept for reruns), then our incremental SfM (SIFT) solves it once per
pair mode, in this process, one after the other (all pairs only up to ``--exhaustive-up-to`` views:
400 views would be 79,800 pairs). Prints one row per run and, with ``--plot``, the
camera stage's time against the view count for each mode (log-log) as a PNG.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from wildsplat.io.reference import read_reference, sorted_image_names
from wildsplat.metrics import pose_metrics
from wildsplat.sfm.features import FeatureConfig, MatchConfig
from wildsplat.sfm.own import OwnSfmConfig, run_own
from wildsplat.synthetic import SceneConfig, write_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", default="50,100,200")
    parser.add_argument("--neighbours", type=int, default=MatchConfig().retrieval_neighbours)
    parser.add_argument("--modes", default="exhaustive,retrieval")
    parser.add_argument("--exhaustive-up-to", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_pairs"))
    parser.add_argument("--plot", type=Path)
    args = parser.parse_args()
    rows: list[tuple[int, str, float]] = []
    print(
        f"{'views':>5} {'mode':<10} {'pairs':>6} {'verified':>8} {'registered':>10} {'ATE %':>7} "
        f"{'features':>8} {'matching':>8} {'verify':>7} {'mapping':>8} {'total s':>8}"
    )
    for n in [int(v) for v in args.views.split(",")]:
        scene = args.work / f"scene-{n}"
        if not (scene / "transforms.json").exists():
            write_scene(scene, SceneConfig(num_views=n), progress=False)
        names = sorted_image_names(scene / "images")
        reference = read_reference(scene / "transforms.json")
        for mode in args.modes.split(","):
            if mode == "exhaustive" and n > args.exhaustive_up_to:
                continue
            cfg = OwnSfmConfig(
                features=FeatureConfig(kind="sift"),
                num_threads=args.workers,
                matching=MatchConfig(pairs=mode, retrieval_neighbours=args.neighbours),  # type: ignore[arg-type]
            )
            t0 = time.perf_counter()
            result = run_own(scene / "images", names, cfg, progress=False, check=None)
            total = time.perf_counter() - t0
            ate = pose_metrics(result.reconstruction, reference).ate_rmse_pct
            t = result.timings
            print(
                f"{n:>5} {mode:<10} {result.details['pairs_matched']:>6} {result.details['pairs_verified']:>8} "
                f"{len(result.reconstruction.images):>6}/{n:<3} {ate:>7.3f} {t['features']:>8.1f} {t['matching']:>8.1f} "
                f"{t['verification']:>7.1f} {t['mapping']:>8.1f} {total:>8.1f}",
                flush=True,
            )
            rows.append((n, mode, total))
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.5))
        for mode in args.modes.split(","):
            xs = [n for n, m, _ in rows if m == mode]
            ax.loglog(xs, [s for _, m, s in rows if m == mode], "o-", label=mode)
        ax.set_xlabel("views")
        ax.set_ylabel("camera stage (s)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.plot, dpi=120)


if __name__ == "__main__":
    main()
