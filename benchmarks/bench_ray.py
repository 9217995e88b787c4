"""Our SfM's or the dense stage's per-image and per-pair jobs on Ray against the local threads:
time, and whether the result is the same.

    .venv/bin/python benchmarks/bench_ray.py IMAGES [--stage sfm|dense] [--workers 2] [--out DIR]

``--stage sfm`` (default) runs `wildsplat sfm IMAGES --method own` three times, one after the
other, each in a process of its own: on local threads; on Ray, with a cluster that the process
starts; and on Ray, joined at the address of a cluster that `ray start --head --num-cpus N` made
here beforehand (stopped afterwards), as on a real cluster. Prints each run's wall time and stage
timings (summary.json) and whether its registered images and poses equal the local run's, bit
for bit. ``--stage dense`` solves the cameras once (`wildsplat sfm`, not timed), then runs
`wildsplat dense` on three copies of that run folder the same three ways, and says whether each
fused cloud (dense/points.ply) is the local run's byte for byte.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from wildsplat.io.colmap import read_model

PORT = 6390
STAGES = {
    "sfm": ("ingest", "cameras.features", "cameras.matching", "cameras.verification", "cameras.mapping"),
    "dense": ("dense.depth_maps", "dense.fusion", "dense.total"),
}


def wildsplat(*args: str) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "wildsplat", *args, "--quiet"], check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def sfm(images: Path, out: Path, threads: int, extra: list[str]) -> float:
    shutil.rmtree(out, ignore_errors=True)
    return wildsplat("sfm", str(images), "-o", str(out), "--method", "own", "--workers", str(threads), *extra)


def dense(base: Path, out: Path, threads: int, extra: list[str]) -> float:
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(base, out, symlinks=True)
    return wildsplat("dense", str(out), "--workers", str(threads), *extra)


def poses(out: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {im.name: (im.qvec, im.tvec) for im in read_model(out / "cameras").images.values()}


def same_as(stage: str, folder: Path, local: Path) -> bool:
    if stage == "dense":
        return (folder / "dense" / "points.ply").read_bytes() == (local / "dense" / "points.ply").read_bytes()
    found, want = poses(folder), poses(local)
    return found.keys() == want.keys() and all(
        np.array_equal(q, want[n][0]) and np.array_equal(t, want[n][1]) for n, (q, t) in found.items()
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("images", type=Path)
    parser.add_argument("--stage", choices=sorted(STAGES), default="sfm")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("/tmp/bench_ray"))
    args = parser.parse_args()
    ray = Path(sys.executable).with_name("ray")
    address = f"127.0.0.1:{PORT}"
    runs = {  # label: (run folder, executor options)
        "local threads": (args.out / "local_threads", ["--executor", "local"]),
        "ray, its own cluster": (args.out / "ray", ["--executor", "ray"]),
        f"ray, joined at {address}": (args.out / "ray_joined", ["--executor", "ray", "--ray-address", address]),
    }
    base = args.out / "cameras"
    if args.stage == "dense":
        sfm(args.images, base, args.workers, [])
    walls: dict[str, float] = {}
    for name, (folder, extra) in runs.items():
        joins = "--ray-address" in extra
        if joins:
            subprocess.run(
                [
                    str(ray),
                    "start",
                    "--head",
                    f"--port={PORT}",
                    "--node-ip-address=127.0.0.1",
                    f"--num-cpus={args.workers}",
                    "--include-dashboard=false",
                    "--disable-usage-stats",
                ],
                check=True,
                capture_output=True,
            )
        try:
            if args.stage == "dense":
                walls[name] = dense(base, folder, args.workers, extra)
            else:
                walls[name] = sfm(args.images, folder, args.workers, extra)
        finally:
            if joins:
                subprocess.run([str(ray), "stop"], check=False, capture_output=True)
    local = runs["local threads"][0]
    stages = STAGES[args.stage]
    print(f"{'run':<32} {'wall s':>7} " + " ".join(f"{s.split('.')[-1]:>12}" for s in stages) + "  registered  same result")
    for name, (folder, _) in runs.items():
        timings = json.loads((folder / "summary.json").read_text())["timings"]
        cells = " ".join(f"{timings.get(s, float('nan')):>12.2f}" for s in stages)
        print(f"{name:<32} {walls[name]:>7.1f} {cells}  {len(poses(folder)):>10}  {same_as(args.stage, folder, local)}")


if __name__ == "__main__":
    main()
