"""The run folder: its layout, ownership, lock, ``summary.json`` and the bookkeeping that lets
reruns skip finished stages.

Layout (see docs/ARCHITECTURE.md)::

    OUT/
      .wildsplat-run.json  the marker: version, input, finished stages, every file wildsplat wrote
      input/           working-resolution images and ingest.json (the ingest stage)
      cameras/         the camera solver's own model, distortion included (COLMAP binary), and
                       dense.ply when the method makes a dense cloud (pointmaps)
      cameras-failed-check/  --method auto when no model passed the pose check: the best one
      images/          undistorted images that sparse/0 describes
      input_masks/     optional object masks of input/, <image name>.png (the masks stage)
      masks/           the same masks for images/, undistorted like them (the export)
      sparse/0/        PINHOLE model for 3DGS / 2DGS / gsplat, and its points3D.ply
      dense/points.ply the dense stage's cloud (stereo along the cameras, or the method's own)
      points3D.ply     the cloud that initialises the splats
      points3D.raw.ply after `clean`: the exported cloud before cleaning (removed by a new export)
      transforms.json  the same cameras for nerfstudio
      summary.json     parameters, versions, timings, counts, metrics
      report.md, report.html, report/

Ownership: wildsplat writes, replaces and deletes only files it made. A folder without the marker
is a run folder only while it is empty; every stage declares the paths it writes
(``RunFolder.writing``), which are checked before and recorded after. Inputs (photos, masks,
references) are never written: an output that would land on one is refused before any work.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import functools
import hashlib
import json
import logging
import os
import platform
import shutil
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, is_dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from wildsplat import interrupt
from wildsplat.errors import ResultKept, WildsplatError
from wildsplat.ingest import FEATURE_DIR
from wildsplat.io.atomic import file_mode, is_temporary, write_text

log = logging.getLogger(__name__)

MARKER = ".wildsplat-run.json"
LOCK = ".wildsplat.lock"
OUTPUTS = (
    "input",
    "input_masks",
    "cameras",
    "cameras-failed-check",
    "dense",
    "images",
    "masks",
    "masks_auto",
    "sparse",
    "splats",
    "points3D.ply",
    "points3D.raw.ply",
    "transforms.json",
    "summary.json",
    "report.md",
    "report.html",
    "report",
)
"""Top-level names of a run folder's outputs: an input found there would be overwritten."""


@functools.cache
def library_versions() -> dict[str, str]:
    """Versions of the libraries that shape the results; they cannot change within a process."""
    versions = {"python": platform.python_version()}
    for dist in ("wildsplat", "numpy", "scipy", "opencv-python-headless", "pycolmap", "torch", "av", "pillow"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return versions


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and callable(obj.item):
        return obj.item()
    return obj


PLACEMENT_FIELDS = frozenset({"threads", "num_threads", "executor"})
"""The config fields that say how many threads a stage runs on (``--workers``) and where its jobs
run (``--executor``). No stage's key holds them, so a rerun with other workers or on Ray reuses
what finished: our SfM, the check, the dense stage and the training compute the same on any number
and on Ray's workers (tests/test_executor.py, tests/test_dense.py), the pointmap alignment the same
to 1e-7 (tests/test_pointmap.py), and COLMAP's mappers on several threads a model as good, not the
same one."""


def _without_placement(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _without_placement(v) for k, v in obj.items() if k not in PLACEMENT_FIELDS}
    if isinstance(obj, list):
        return [_without_placement(v) for v in obj]
    return obj


def params_key(params: Any) -> str:
    """The hash of a stage's settings, without where and on how many threads it runs (``PLACEMENT_FIELDS``)."""
    return hashlib.sha1(json.dumps(_without_placement(_jsonable(params)), sort_keys=True).encode()).hexdigest()


def input_fingerprint(path: Path) -> list[Any]:
    """Cheap identity of the input: names, sizes and modification times."""
    files = sorted(path.iterdir()) if path.is_dir() else [path]
    return [[p.name, p.stat().st_size, int(p.stat().st_mtime)] for p in files if p.is_file()]


def _files_under(path: Path) -> Iterator[Path]:
    """``path`` itself when it is a file (or a link), else every file below it."""
    if path.is_symlink() or path.is_file():
        yield path
    elif path.is_dir():
        for p in sorted(path.rglob("*")):
            if p.is_symlink() or not p.is_dir():
                yield p


class RunFolder:
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    input = property(lambda self: self.root / "input")
    cameras = property(lambda self: self.root / "cameras")
    images = property(lambda self: self.root / "images")
    input_masks = property(lambda self: self.root / "input_masks")
    input_features = property(lambda self: self.input / FEATURE_DIR)
    masks = property(lambda self: self.root / "masks")
    masks_auto = property(lambda self: self.root / "masks_auto")
    failed_cameras = property(lambda self: self.root / "cameras-failed-check")
    dense = property(lambda self: self.root / "dense")
    dense_ply = property(lambda self: self.root / "dense" / "points.ply")
    sparse = property(lambda self: self.root / "sparse" / "0")
    splats = property(lambda self: self.root / "splats")
    ply = property(lambda self: self.root / "points3D.ply")
    raw_ply = property(lambda self: self.root / "points3D.raw.ply")
    transforms = property(lambda self: self.root / "transforms.json")
    summary_path = property(lambda self: self.root / "summary.json")
    marker = property(lambda self: self.root / MARKER)

    @property
    def is_run_folder(self) -> bool:
        return self.marker.is_file()

    # ------------------------------------------------------------------ the marker

    def _state(self) -> dict[str, Any]:
        if not self.marker.exists():
            return {"wildsplat": library_versions().get("wildsplat", "?"), "input": None, "stages": {}, "files": []}
        try:
            state: dict[str, Any] = json.loads(self.marker.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            damaged = f"{self.marker} is damaged: remove it only if the folder holds wildsplat's outputs alone"
            raise WildsplatError(damaged) from None
        return state

    def _save_state(self, state: dict[str, Any]) -> None:
        state["wildsplat"] = library_versions().get("wildsplat", "?")
        write_text(self.marker, json.dumps(state, indent=1))

    def claim(self, source: Path | None = None, force: bool = False) -> None:
        """Write the marker (the folder must be this process's, see ``open_run``); refuse a run
        folder of another input unless ``force``."""
        state = self._state()
        if source is not None:
            new = str(source.resolve())
            if state["input"] not in (None, new) and not force:
                raise WildsplatError(
                    f"{self.root} is the run folder of {state['input']}: pass --force to replace its outputs "
                    f"with a run of {new}, or choose another output folder"
                )
            state["input"] = new
        self._save_state(state)

    # ------------------------------------------------------------------ ownership

    def owned(self) -> set[str]:
        return set(self._state()["files"])

    def _rel(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()

    def check_writable(self, *paths: Path) -> None:
        """Refuse, naming the file, when any of ``paths`` holds a file wildsplat did not write."""
        owned = self.owned()
        for path in paths:
            for f in _files_under(path):
                rel = self._rel(f)
                if rel not in owned and not any(is_temporary(part) for part in Path(rel).parts):
                    raise WildsplatError(
                        f"{f} is in the way: wildsplat did not write it and never replaces a file it did "
                        f"not make; move it out of {self.root}, or choose another output folder"
                    )

    def record(self, *paths: Path) -> None:
        """Record the files now under ``paths`` as wildsplat's (and forget those that are gone)."""
        state = self._state()
        files = set(state["files"])
        for path in paths:
            rel = self._rel(path)
            files = {f for f in files if f != rel and not f.startswith(rel + "/")}
            files.update(self._rel(f) for f in _files_under(path))
        state["files"] = sorted(files)
        self._save_state(state)

    @contextlib.contextmanager
    def writing(self, *paths: Path) -> Iterator[None]:
        """The block writes ``paths`` (files or folders): checked before, recorded after, also
        when the block fails (its atomic writes leave only whole files)."""
        self.check_writable(*paths)
        try:
            yield
        finally:
            self.record(*paths)

    def remove_own(self) -> None:
        """Delete every file wildsplat wrote here, the folders that leaves empty, and the marker."""
        owned = self.owned()
        folders: set[Path] = set()
        for rel in owned:
            path = self.root / rel
            path.unlink(missing_ok=True)
            folders.update(p for p in path.parents if p != self.root and self.root in p.parents)
        for entry in self.root.iterdir():
            if is_temporary(entry.name):
                shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
        for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
            with contextlib.suppress(OSError):  # not empty: it holds something that is not ours
                folder.rmdir()
        self.marker.unlink(missing_ok=True)

    # ------------------------------------------------------------------ stage bookkeeping

    @staticmethod
    def _key(state: dict[str, Any], params: Any, after: Sequence[str]) -> str:
        """A stage's key covers its parameters and the stamps of the stages it reads from, so a
        changed early parameter, or an early stage run again, can never leave a later stage
        marked finished. (A stage this folder has no stamp of, such as cameras written by a
        benchmark, counts as unchanged.)"""
        return params_key({"params": params, "after": [state["stages"].get(d, "") for d in after]})

    def is_done(self, stage: str, params: Any, outputs: list[Path], after: Sequence[str] = ()) -> bool:
        """True when ``stage`` finished before with the same parameters and inputs (the stages
        ``after`` names, as they last ran) and its outputs exist."""
        state = self._state()
        stamp = state["stages"].get(stage, "")
        return bool(stamp.split(".")[0] == self._key(state, params, after) and all(p.exists() for p in outputs))

    def stamp(self, stage: str) -> str:
        """The stamp of ``stage``'s last finished run ('' if none): it changes whenever the stage runs."""
        return str(self._state()["stages"].get(stage, ""))

    def finished(self, stage: str) -> bool:
        """``stage`` has run to its end here (with whatever parameters)."""
        return stage in self._state()["stages"]

    def mark_done(self, stage: str, params: Any, after: Sequence[str] = ()) -> None:
        """Record ``stage`` as finished: its stamp is its key and when it ran, which the stages
        after it read. Not after an interrupt (``interrupt.check``)."""
        interrupt.check()
        state = self._state()
        state["stages"][stage] = f"{self._key(state, params, after)}.{time.time_ns()}"
        self._save_state(state)

    # ------------------------------------------------------------------ summary.json

    def summary(self) -> dict[str, Any]:
        return json.loads(self.summary_path.read_text()) if self.summary_path.exists() else {}

    def update_summary(self, **sections: Any) -> dict[str, Any]:
        """Merge ``sections`` (dicts are merged one level deep) into ``summary.json``."""
        summary = self.summary()
        summary["versions"] = dict(library_versions())
        for key, value in _jsonable(sections).items():
            if isinstance(value, dict) and isinstance(summary.get(key), dict):
                summary[key].update(value)
            else:
                summary[key] = value
        with self.writing(self.summary_path):
            write_text(self.summary_path, json.dumps(summary, indent=2))
        return summary


# ---------------------------------------------------------------------- opening a run folder

_HELD: set[str] = set()
"""Run folders (resolved paths) this process holds the lock of."""


def guard_inputs(root: Path, inputs: Iterable[Path]) -> None:
    """Refuse an output folder that would write on an input: the input itself, a folder inside
    it, or a run folder whose outputs would land on it (``-o scene`` for ``scene/images``)."""
    out = root.resolve()
    for given in inputs:
        path = given.resolve()
        if out == path or path in out.parents:
            where = "is" if out == path else "is inside"
            raise WildsplatError(f"the output folder {root} {where} the input {given}: choose an output folder outside it")
        if out in path.parents:
            top = path.relative_to(out).parts[0]
            if top in OUTPUTS:
                raise WildsplatError(
                    f"the input {given} is where the run folder {root} writes its {top}: wildsplat never "
                    f"writes on its inputs; choose another output folder such as {root / 'wildsplat'}"
                )


def _check_claimable(root: Path) -> None:
    if root.exists() and not root.is_dir():
        raise WildsplatError(f"the output {root} is a file, not a folder: choose a folder")
    if root.is_dir() and not (root / MARKER).exists():
        if (root / ".wildsplat-stages.json").exists():
            raise WildsplatError(
                f"{root} was made by a wildsplat before 0.2, which kept no list of the files it wrote: "
                f"move out what you want to keep and delete it, or choose another output folder"
            )
        entries = sorted(p.name for p in root.iterdir() if p.name != LOCK)
        if entries:
            more = f" and {len(entries) - 1} more" if len(entries) > 1 else ""
            raise WildsplatError(
                f"{root} is not a wildsplat run folder and holds {entries[0]}{more}: wildsplat writes only "
                f"into a new or empty folder or one it made; choose another output folder"
            )


def _lock_holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text())
        started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(info["started"]))
        return f"process {info['pid']} on {info['host']} ({info['command']}, since {started})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


@contextlib.contextmanager
def _locked(root: Path) -> Iterator[None]:
    """An exclusive lock on ``root`` for this process (flock on ``.wildsplat.lock``: the kernel
    drops it when a process dies, so a lock file left behind is stale by definition)."""
    path = root / LOCK
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, file_mode())
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            raise WildsplatError(
                f"{root} is in use by wildsplat {_lock_holder(path)}: wait for it to finish, or stop it"
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder released and removed the file between our open and our lock
    left = os.read(fd, 4096)
    if left.strip():
        log.warning("taking over the lock of %s: it ended without releasing it", _lock_holder(path))
    info = {"pid": os.getpid(), "host": platform.node(), "started": time.time(), "command": " ".join(sys.argv[:3])}
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(info).encode(), 0)
    key = str(root.resolve())
    _HELD.add(key)
    try:
        yield
    finally:
        _HELD.discard(key)
        path.unlink(missing_ok=True)  # before unlocking: a waiter then sees the file is gone
        os.close(fd)


@contextlib.contextmanager
def open_run(
    root: str | Path,
    inputs: Iterable[Path | None] = (),
    source: Path | None = None,
    force: bool = False,
    existing: bool = False,
) -> Iterator[RunFolder]:
    """Open ``root`` for writing: check that no output lands on ``inputs``, that the folder is new,
    empty or a run folder (``existing``: must already be one), take its lock, write the marker.

    ``source`` is the input of the run: a run folder of another input is refused unless
    ``force``. When the block fails (not when it is interrupted) in a folder this call created,
    everything written there is removed again; an interrupted run keeps its finished stages.
    Reentrant: a block inside another for the same folder shares its lock.
    """
    root = Path(root)
    guard_inputs(root, [p for p in inputs if p is not None])
    run = RunFolder(root)
    if str(root.resolve()) in _HELD:
        run.claim(source, force)
        yield run
        return
    if existing and not run.is_run_folder:
        what = "does not exist" if not root.exists() else "is not a wildsplat run folder"
        raise WildsplatError(f"{root} {what}: make one with 'wildsplat run' or 'wildsplat sfm' first")
    _check_claimable(root)
    created = not root.exists()
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise WildsplatError(f"cannot create the output folder {root}: {exc.strerror}") from None
    failed = False
    try:
        with _locked(root):
            _check_claimable(root)  # again, now that no other wildsplat can write here
            run.claim(source, force)
            try:
                yield run
            except (KeyboardInterrupt, ResultKept):
                raise
            except BaseException:
                failed = True
                if created:
                    run.remove_own()
                raise
    finally:
        if created and failed:
            with contextlib.suppress(OSError):
                root.rmdir()
