"""Our SfM's per-image and per-pair jobs on Ray against the local threads: time and poses.

    .venv/bin/python benchmarks/bench_ray.py IMAGES [--workers 2] [--out DIR]

Runs `wildsplat sfm IMAGES --method own` three times, one after the other, each in a process of
its own: on local threads; on Ray, with a cluster that the process starts; and on Ray, joined at
the address of a cluster that `ray start --head --num-cpus N` made here beforehand (stopped
afterwards), as on a real cluster. Prints each run's wall time and stage timings (summary.json)
and whether its registered images and poses equal the local run's, bit for bit.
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
STAGES = ("ingest", "cameras.features", "cameras.matching", "cameras.verification", "cameras.mapping")


def sfm(images: Path, out: Path, threads: int, extra: list[str]) -> float:
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    cmd = [
        sys.executable,
        "-m",
        "wildsplat",
        "sfm",
        str(images),
        "-o",
        str(out),
        "--method",
        "own",
        "--workers",
        str(threads),
        "--quiet",
        *extra,
    ]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def poses(out: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {im.name: (im.qvec, im.tvec) for im in read_model(out / "cameras").images.values()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("images", type=Path)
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
            walls[name] = sfm(args.images, folder, args.workers, extra)
        finally:
            if joins:
                subprocess.run([str(ray), "stop"], check=False, capture_output=True)
    local = poses(runs["local threads"][0])
    print(f"{'run':<32} {'wall s':>7} " + " ".join(f"{s.split('.')[-1]:>12}" for s in STAGES) + "  registered  same poses")
    for name, (folder, _) in runs.items():
        timings = json.loads((folder / "summary.json").read_text())["timings"]
        found = poses(folder)
        same = found.keys() == local.keys() and all(
            np.array_equal(q, local[n][0]) and np.array_equal(t, local[n][1]) for n, (q, t) in found.items()
        )
        cells = " ".join(f"{timings.get(s, float('nan')):>12.2f}" for s in STAGES)
        print(f"{name:<32} {walls[name]:>7.1f} {cells}  {len(found):>10}  {same}")


if __name__ == "__main__":
    main()
