"""`wildsplat run` with its defaults on the development datasets, one process per run.

    .venv/bin/python benchmarks/bench_run.py [--out /tmp/wildsplat-run] [--datasets fox ethiopian_head ...]
        [--until train] [--methods own colmap colmap-global pointmap]

For each dataset: the wall time and the peak memory (resident set of the process and its
children, from /usr/bin/time), the method `--method auto` kept and why, its pose check, ATE
against the reference, dense and cleaned points and the held-out PSNR. With ``--methods`` each
method also runs alone (`wildsplat sfm --method M`), for the "auto within 20% of the best ATE"
comparison. Prints a Markdown table (docs/BENCHMARKS.md keeps the latest one).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
WILDSPLAT = str(ROOT / ".venv" / "bin" / "wildsplat")

DATASETS = {
    "sceaux": "sceaux/images",
    "fox": "fox/images --reference fox/transforms.json",
    "dtu24": "dtu24/image --reference dtu24/cameras.npz --reference-images dtu24/image --reference-crop 200 0 "
    "--reference-scale 0.32",
    "ethiopian_head": "ethiopian_head/images --masks ethiopian_head/masks --reference ethiopian_head/poses_bounds.npy "
    "--reference-images ethiopian_head/images --reference-scale 0.4",
}
"""The input and the options of each dataset, paths relative to ../shared/data."""


def timed(args: list[str]) -> tuple[int, float, float, str]:
    """Exit code, seconds, peak resident memory (GB) and stderr of ``args``."""
    t0 = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-v", *args], capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    peak = re.search(r"Maximum resident set size \(kbytes\): (\d+)", proc.stderr)
    return proc.returncode, seconds, int(peak.group(1)) / 2**20 if peak else float("nan"), proc.stderr


def dataset_args(name: str) -> list[str]:
    return [a if a.startswith("-") or "/" not in a else str(DATA / a) for a in DATASETS[name].split()]


def options(given: list[str], prefix: str) -> list[str]:
    """The options of ``given`` (after the input) whose names start with ``prefix``, with their values."""
    out: list[str] = []
    keep = False
    for a in given[1:]:
        if a.startswith("--"):
            keep = a.startswith(prefix)
        if keep:
            out.append(a)
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, default=Path("/tmp/wildsplat-run"))
    parser.add_argument("--datasets", nargs="+", default=list(DATASETS))
    parser.add_argument("--until", default="train")
    parser.add_argument("--methods", nargs="*", default=[])
    args = parser.parse_args()
    header = "dataset | exit | time (min) | peak memory (GB) | kept | pose check | ATE (% diam.) | dense / cleaned points"
    print(f"| {header} | held-out PSNR (dB) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.datasets:
        out = args.out / name
        given = dataset_args(name)
        code, seconds, peak, err = timed(
            [WILDSPLAT, "run", given[0], "-o", str(out), "--quiet", "--until", args.until, *given[1:]]
        )
        summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
        cams = summary.get("cameras", {})
        check = (cams.get("check") or {}).get("reason", "-")
        ate = summary.get("metrics", {}).get("poses", {}).get("ate_rmse_pct")
        counts = summary.get("counts", {})
        psnr = summary.get("train", {}).get("test", {}).get("psnr")
        last = err.strip().splitlines()[-1] if code and err.strip() else ""
        points = f"{counts.get('dense_points', '-')} / {counts.get('points_cleaned', '-')}"
        print(
            f"| {name} | {code} {last[:120]} | {seconds / 60:.1f} | {peak:.2f} | {cams.get('method', '-')} | {check} | "
            f"{'-' if ate is None else f'{ate:.3f}%'} | {points} | {'-' if psnr is None else f'{psnr:.2f}'} |",
            flush=True,
        )
        for method in args.methods:
            m_out = args.out / f"{name}-{method}"
            code, seconds, peak, _ = timed(
                [WILDSPLAT, "sfm", given[0], "-o", str(m_out), "--quiet", "--method", method, *options(given, "--masks")]
            )
            ev = subprocess.run(
                [WILDSPLAT, "eval", str(m_out), *options(given, "--reference"), "--json"], capture_output=True, text=True
            )
            ate_m = json.loads(ev.stdout)["poses"]["ate_rmse_pct"] if ev.returncode == 0 else None
            s = json.loads((m_out / "summary.json").read_text()) if (m_out / "summary.json").exists() else {}
            chk = s.get("cameras", {}).get("check") or {}
            print(
                f"| {name}: sfm --method {method} | {code} | {seconds / 60:.1f} | {peak:.2f} | {method} | "
                f"{'passed' if chk.get('passed') else 'failed'}: {chk.get('reason', '-')} | "
                f"{'-' if ate_m is None else f'{ate_m:.3f}%'} | - | - |",
                flush=True,
            )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
