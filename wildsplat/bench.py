"""``wildsplat bench``: every camera method on every dataset and view count, side by side.

Each case (a dataset, a view count, a method) is one ``wildsplat run`` process, so that its peak
memory is its own and a crash or a timeout ends that case alone; its result goes to
``cases/<case>.json`` as soon as it ends, and a rerun of the bench (the same code and
command) reuses it, so an interrupted bench resumes where it stopped. Views are evenly spaced in
name order. A dataset without a reference is measured against COLMAP on all its images, as a
user would, and the table says so. The datasets are read by ``bench_datasets``, the table
written by ``bench_table``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import platform
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from wildsplat.bench_datasets import Dataset
from wildsplat.bench_table import markdown
from wildsplat.errors import WildsplatError, check_range
from wildsplat.io.atomic import atomic_dir, write_text
from wildsplat.runfolder import RunFolder, library_versions, open_run

log = logging.getLogger("wildsplat")

METHODS = ("own", "global", "colmap", "colmap-global", "pointmap", "hybrid", "auto")
"""The camera methods of ``wildsplat run --method``, in the order the bench runs them."""


@dataclass(frozen=True)
class BenchConfig:
    views: tuple[int | None, ...] = (3, 5, 10, None)
    """View counts to run, evenly spaced in name order; None: all the images."""
    methods: tuple[str, ...] = METHODS
    """Camera methods compared (``wildsplat run --method``), in table order."""
    until: Literal["cameras", "dense", "train"] = "dense"
    """The last stage of every run: cameras, dense (the dense cloud's points) or train (the CPU
    preset's held-out PSNR and SSIM)."""
    timeout: float = 1800.0
    """Seconds one method run may take before it is stopped (a row with the time it had)."""
    threads: int = -1
    """Threads of every run (-1: all cores). COLMAP's mappers repeat their results exactly only on
    one thread (measured: 10 dtu24 views, COLMAP global, 3 and 6 registered in two runs on two
    threads, 6 and 6 at the same ATE on one)."""
    feature_size: int | None = None
    """``wildsplat run --feature-size`` of every run (None: the run's default)."""

    def __post_init__(self) -> None:
        unknown = sorted(set(self.methods) - set(METHODS))
        if unknown or not self.methods:
            raise WildsplatError(f"--methods: {unknown[0] if unknown else 'none given'} is not one of {', '.join(METHODS)}")
        for v in self.views:
            check_range("views", v, 1)
        check_range("timeout", self.timeout, 0, low_open=True)
        if self.feature_size is not None:
            check_range("feature_size", self.feature_size, 0)
        if self.threads == 0 or self.threads < -1:
            raise WildsplatError(f"--workers must be -1 (every core) or at least 1, not {self.threads}")


@dataclass(frozen=True)
class Case:
    dataset: Dataset
    views: int
    of: int
    method: str
    until: str
    threads: int = -1
    feature_size: int | None = None

    @property
    def label(self) -> str:
        return "all" if self.views == self.of else str(self.views)

    @property
    def key(self) -> str:
        return f"{self.dataset.name}-{self.label}-{self.method}"


def select_views(names: list[str], count: int) -> list[str]:
    """``count`` of ``names`` evenly spaced in their order, first and last included."""
    idx = np.round(np.linspace(0, len(names) - 1, count)).astype(int) if count > 1 else np.array([0])
    return [names[i] for i in idx]


def cases(datasets: list[Dataset], cfg: BenchConfig) -> list[Case]:
    """Every dataset, view count and method; a count at or above a dataset's images is its "all"
    (once). With ``until=cameras`` the hybrid is left out: its cameras are the pointmap's."""
    methods = [m for m in cfg.methods if not (cfg.until == "cameras" and m == "hybrid")]
    out: list[Case] = []
    for dataset in datasets:
        n = len(dataset.image_names())
        counts = sorted({n if v is None else min(v, n) for v in cfg.views})
        out += [Case(dataset, k, n, m, cfg.until, cfg.threads, cfg.feature_size) for k in counts for m in methods]
    return out


@dataclass
class Measured:
    exit: int
    seconds: float
    peak_gb: float
    timed_out: bool
    last_line: str


def measure(args: list[str], timeout: float, log_path: Path) -> Measured:
    """Run ``args`` in its own process group with stdout and stderr into ``log_path``: its exit
    code, wall time and peak resident memory (``wait4``'s, which covers the children it waited
    for); the group is stopped after ``timeout`` seconds and on an interrupt."""
    t0 = time.perf_counter()
    with open(log_path, "w") as logfile:
        proc = subprocess.Popen(args, stdout=logfile, stderr=subprocess.STDOUT, start_new_session=True)
        timed_out = False
        try:
            while True:
                pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    break
                if time.perf_counter() - t0 > timeout and not timed_out:
                    timed_out = True
                    _stop(proc.pid)
                time.sleep(0.2)
        except BaseException:
            _stop(proc.pid)
            os.wait4(proc.pid, 0)
            raise
    proc.returncode = os.waitstatus_to_exitcode(status)
    lines = [ln for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
    return Measured(proc.returncode, time.perf_counter() - t0, usage.ru_maxrss / 2**20, timed_out, lines[-1] if lines else "")


def _stop(pid: int) -> None:
    """SIGTERM to the group, SIGKILL after 10 s (a run stopped by SIGTERM keeps its finished stages)."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 0.0)):
        try:
            os.killpg(pid, sig)
        except ProcessLookupError:
            return
        deadline = time.perf_counter() + wait
        while time.perf_counter() < deadline:
            if os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
                return
            time.sleep(0.1)


def stage_seconds(timings: dict[str, float]) -> dict[str, float]:
    """Seconds per stage from a summary's timings: ``<stage>.total`` or ``<stage>`` where recorded,
    else the sum of ``<stage>.<part>``."""
    stages: dict[str, float] = {}
    for key in timings:
        stage = key.split(".")[0]
        if stage in stages:
            continue
        if stage in timings or f"{stage}.total" in timings:
            stages[stage] = float(timings.get(f"{stage}.total", timings.get(stage, 0.0)))
        else:
            stages[stage] = float(sum(v for k, v in timings.items() if k.startswith(stage + ".")))
    return stages


def result_of(case: Case, measured: Measured, summary: dict[str, Any], args: list[str], reference: str) -> dict[str, Any]:
    """One case's row: what its run registered and measured, from its summary.json."""
    cams = summary.get("cameras", {})
    counts = summary.get("counts", {})
    poses = summary.get("metrics", {}).get("poses") or {}
    test = summary.get("train", {}).get("test", {})
    error = None
    if measured.timed_out:
        error = f"stopped after {measured.seconds:.0f} s (--timeout)"
    elif measured.exit != 0:
        error = measured.last_line.removeprefix("wildsplat: ").removeprefix("error: ")

    return {
        "case": case.key,
        "dataset": case.dataset.name,
        "views": case.views,
        "of": case.of,
        "method": case.method,
        "until": case.until,
        "args": args,
        "reference": reference,
        "exit": measured.exit,
        "error": error,
        "no_ate": (summary.get("evaluation") or {}).get("skipped"),
        "seconds": measured.seconds,
        "peak_gb": measured.peak_gb,
        "registered": counts.get("images_registered"),
        "kept": cams.get("method"),
        "why": cams.get("why"),
        "check": cams.get("check") or None,
        "ate_pct": poses.get("ate_rmse_pct"),
        "rotation_deg": poses.get("rot_error_mean_deg"),
        "rotation_offset_removed_deg": poses.get("rot_error_offset_removed_mean_deg"),
        "sparse_points": counts.get("sparse_points"),
        "dense_points": counts.get("dense_points"),
        "points_cleaned": counts.get("points_cleaned"),
        "psnr": test.get("psnr"),
        "ssim": test.get("ssim"),
        "stages": stage_seconds(summary.get("timings", {})),
    }


def commit() -> str | None:
    """The checkout's commit (``+`` when it has changes), or None outside a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
        )
    except OSError:
        return None
    if head.returncode != 0:
        return None
    return head.stdout.strip() + ("+" if dirty.stdout.strip() else "")


def machine() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(
            ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("model name")
        )
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gb": round(memory, 1), "system": platform.platform()}


@dataclass
class Bench:
    """The bench folder: inputs (the view subsets, as links), runs (one run folder per case),
    cases (one result per case), bench.json and bench.md."""

    root: Path
    run: RunFolder = field(init=False)

    def __post_init__(self) -> None:
        self.run = RunFolder(self.root)

    def case_path(self, key: str) -> Path:
        return self.root / "cases" / f"{key}.json"

    def input_for(self, dataset: Dataset, count: int) -> Path:
        """The dataset's images, or a folder of links to ``count`` of them."""
        names = dataset.image_names()
        if count >= len(names):
            return dataset.images
        folder = self.root / "inputs" / f"{dataset.name}-{count}"
        chosen = select_views(names, count)
        if not folder.is_dir() or sorted(p.name for p in folder.iterdir()) != chosen:
            with self.run.writing(folder), atomic_dir(folder) as tmp:
                for name in chosen:
                    (tmp / name).symlink_to((dataset.images / name).resolve())
        return folder

    def fresh_run_folder(self, key: str) -> None:
        """Empty ``runs/<key>`` of what an unfinished try left (only the files wildsplat wrote)."""
        path = self.root / "runs" / key
        if RunFolder(path).is_run_folder:
            RunFolder(path).remove_own()
            with contextlib.suppress(OSError):  # it holds a file of someone else's: the run will refuse it and say so
                path.rmdir()

    def save(self, key: str, result: dict[str, Any]) -> None:
        path = self.case_path(key)
        with self.run.writing(path):
            path.parent.mkdir(exist_ok=True)
            write_text(path, json.dumps(result, indent=1))

    def load(self, key: str, args: list[str], timeout: float) -> dict[str, Any] | None:
        """A finished case's result, when it was run with the same arguments by the same code (and,
        when it was stopped, with no shorter a timeout than ``timeout``)."""
        path = self.case_path(key)
        if not path.exists():
            return None
        result: dict[str, Any] = json.loads(path.read_text())
        if result.get("args") != args or result.get("commit") != commit():
            return None
        return None if result["timed_out"] and result["timeout"] < timeout else result


def _case_args(case: Case, input_path: Path, run_dir: Path, reference: list[str]) -> list[str]:
    masks = ["--masks", str(case.dataset.masks)] if case.dataset.masks is not None else []
    threads = ["--workers", str(case.threads)] if case.threads != -1 else []
    large = [] if case.feature_size is None else ["--feature-size", str(case.feature_size)]
    return [
        "run",
        str(input_path),
        "-o",
        str(run_dir),
        "--method",
        case.method,
        "--until",
        case.until,
        "--quiet",
        *masks,
        *threads,
        *large,
        *reference,
    ]


def run_case(
    bench: Bench, case: Case, reference: list[str], reference_label: str, timeout: float, key: str | None = None
) -> dict[str, Any]:
    """The result of ``case`` (in ``runs/<key>``, ``case.key`` by default): reused when finished
    before, else run in its own process."""
    key = key or case.key
    input_path = bench.input_for(case.dataset, case.views)
    run_dir = bench.root / "runs" / key
    args = _case_args(case, input_path, run_dir, reference)
    done = bench.load(key, args, timeout)
    if done is not None:
        return done
    bench.fresh_run_folder(key)
    run_dir.parent.mkdir(exist_ok=True)
    log_path = bench.root / "runs" / f"{key}.log"
    with bench.run.writing(log_path):
        measured = measure([sys.executable, "-m", "wildsplat", *args], timeout, log_path)
    summary_path = RunFolder(run_dir).summary_path
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    result = {
        **result_of(case, measured, summary, args, reference_label),
        "commit": commit(),
        "timeout": timeout,
        "timed_out": measured.timed_out,
    }
    bench.save(key, result)
    return result


def colmap_reference(bench: Bench, dataset: Dataset, timeout: float, threads: int) -> tuple[list[str], str]:
    """For a dataset without a reference: COLMAP on all its images (``runs/<name>-reference``), as
    the reference of its cases; no reference when that run fails."""
    n = len(dataset.image_names())
    key = f"{dataset.name}-reference"
    result = run_case(bench, Case(dataset, n, n, "colmap", "cameras", threads), [], "-", timeout, key)
    model = bench.root / "runs" / key / "cameras"
    if result["error"] or not (model / "images.bin").exists() or result["registered"] < 3:
        why = result["error"] or f"it registered {result['registered']}"
        log.warning("bench: %s: COLMAP on all %d images gives no reference (%s): its cases have no ATE", dataset.name, n, why)
        return [], f"none: COLMAP on all {n} images ({why})"
    return ["--reference", str(model)], f"COLMAP on all {n} images ({result['registered']} registered)"


def run_bench(datasets: list[Dataset], out: Path, cfg: BenchConfig, command: str) -> dict[str, Any]:
    """Run every case of ``cfg`` on ``datasets`` into the bench folder ``out``; returns bench.json
    (also written, with bench.md, after every case)."""
    todo = cases(datasets, cfg)
    inputs = [p for d in datasets for p in d.inputs()]
    with open_run(out, inputs) as run:
        bench = Bench(run.root)
        header = {
            "command": command,
            "commit": commit(),
            "date": time.strftime("%Y-%m-%d %H:%M"),
            "machine": machine(),
            "versions": library_versions(),
            "config": asdict(cfg),
        }
        results: list[dict[str, Any]] = []
        references: dict[str, tuple[list[str], str]] = {}
        for i, case in enumerate(todo, 1):
            name = case.dataset.name
            if name not in references:
                given = case.dataset.reference
                references[name] = (
                    (given.options(), "given")
                    if given is not None
                    else colmap_reference(bench, case.dataset, cfg.timeout, cfg.threads)
                )
            result = run_case(bench, case, *references[name], cfg.timeout)
            results.append(result)
            log.info("bench: [%d/%d] %s", i, len(todo), _one_line(result))
            write_outputs(bench, {**header, "cases": results})
        return {**header, "cases": results}


def _one_line(r: dict[str, Any]) -> str:
    what = f"{r['dataset']}, {r['views']} of {r['of']} views, {r['method']}: "
    if r["error"]:
        return what + f"error: {r['error']} ({r['seconds']:.0f} s)"
    ate = "" if r["ate_pct"] is None else f", ATE {r['ate_pct']:.3g}%"
    return what + f"{r['registered']}/{r['views']} registered{ate} ({r['seconds']:.0f} s)"


def write_outputs(bench: Bench, report: dict[str, Any]) -> None:
    json_path, md_path = bench.root / "bench.json", bench.root / "bench.md"
    with bench.run.writing(json_path, md_path):
        write_text(json_path, json.dumps(report, indent=1))
        write_text(md_path, markdown(report))


def parse_views(text: str) -> tuple[int | None, ...]:
    """``3,5,10,all`` as view counts (None: all)."""
    out: list[int | None] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        if part == "all":
            out.append(None)
        elif part.isdigit() and int(part) > 0:
            out.append(int(part))
        else:
            raise WildsplatError(f"--views: {part!r} is neither a positive number nor 'all' (e.g. --views 3,5,10,all)")
    if not out:
        raise WildsplatError("--views: no view count given (e.g. --views 3,5,10,all)")
    return tuple(out)


def command_line(argv: list[str]) -> str:
    return "wildsplat " + " ".join(shlex.quote(a) for a in argv)
