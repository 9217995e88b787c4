"""The run folder: its layout, ``summary.json`` and the bookkeeping that lets reruns skip
finished stages.

Layout (see docs/ARCHITECTURE.md)::

    OUT/
      input/           working-resolution images and ingest.json (the ingest stage)
      cameras/         the camera solver's own model, distortion included (COLMAP binary)
      images/          undistorted images that sparse/0 describes
      masks/           optional object masks, <image name>.png
      sparse/0/        PINHOLE model for 3DGS / 2DGS / gsplat, and its points3D.ply
      points3D.ply     the cloud that initialises the splats
      points3D.raw.ply after `clean`: the exported cloud before cleaning (removed by a new export)
      transforms.json  the same cameras for nerfstudio
      summary.json     parameters, versions, timings, counts, metrics
      report.md, report.html, report/
"""

from __future__ import annotations

import functools
import hashlib
import json
import platform
from dataclasses import asdict, is_dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from wildsplat.io.atomic import write_text

_STATE = ".wildsplat-stages.json"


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


def params_key(params: Any) -> str:
    return hashlib.sha1(json.dumps(_jsonable(params), sort_keys=True).encode()).hexdigest()


class RunFolder:
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    input = property(lambda self: self.root / "input")
    cameras = property(lambda self: self.root / "cameras")
    images = property(lambda self: self.root / "images")
    masks = property(lambda self: self.root / "masks")
    sparse = property(lambda self: self.root / "sparse" / "0")
    ply = property(lambda self: self.root / "points3D.ply")
    raw_ply = property(lambda self: self.root / "points3D.raw.ply")
    transforms = property(lambda self: self.root / "transforms.json")
    summary_path = property(lambda self: self.root / "summary.json")

    # ------------------------------------------------------------------ stage bookkeeping

    def _state(self) -> dict[str, Any]:
        path = self.root / _STATE
        return json.loads(path.read_text()) if path.exists() else {}

    def is_done(self, stage: str, params: Any, outputs: list[Path]) -> bool:
        """True when ``stage`` finished before with the same parameters and its outputs exist."""
        entry = self._state().get(stage)
        if entry is None:
            return False
        return bool(entry["params"] == params_key(params)) and all(p.exists() for p in outputs)

    def mark_done(self, stage: str, params: Any) -> None:
        state = self._state()
        state[stage] = {"params": params_key(params)}
        # Later stages depend on this one's output: their cached results no longer hold.
        order = list(state)
        for later in order[order.index(stage) + 1 :]:
            del state[later]
        write_text(self.root / _STATE, json.dumps(state, indent=2))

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
        write_text(self.summary_path, json.dumps(summary, indent=2))
        return summary
