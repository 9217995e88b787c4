"""The datasets of ``wildsplat bench``: described by TOML tables (``benchmarks/datasets.toml``
holds the project's, with paths relative to a data root); a folder of one's own is described by a
``dataset.toml`` in it with the same keys, or found as it is: images in ``images/`` or ``image/``
(or the folder itself), a reference ``transforms.json``, ``poses_bounds.npy`` or ``sparse/0``,
masks in ``masks/``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from PIL import Image

from wildsplat.errors import WildsplatError
from wildsplat.io.reference import ReferenceSpec

PROJECT_DATASETS = Path(__file__).resolve().parents[1] / "benchmarks" / "datasets.toml"
"""The project's datasets (present in a clone of the repository)."""


@dataclass(frozen=True)
class Dataset:
    """Images, and the reference and masks that ``wildsplat run`` takes for them."""

    name: str
    images: Path
    reference: ReferenceSpec | None = None
    """Reference cameras (COLMAP model folder, transforms.json, cameras.npz, poses_bounds.npy);
    None: COLMAP on all the images is the reference."""
    masks: Path | None = None
    """Object masks, ``<image name>.png`` or ``<image stem>.png``."""

    def image_names(self) -> list[str]:
        suffixes = Image.registered_extensions()
        names = sorted(p.name for p in self.images.iterdir() if p.suffix.lower() in suffixes and not p.name.startswith("."))
        if not names:
            raise WildsplatError(f"dataset {self.name}: {self.images} holds no images")
        return names

    def inputs(self) -> list[Path]:
        """The folders and files the bench reads and never writes."""
        return [self.images, *(self.reference.paths() if self.reference else []), *([self.masks] if self.masks else [])]


_PATH_KEYS = ("images", "reference", "reference_images", "masks")

_REFERENCE_KEYS = {"reference_images": "image_dir", "reference_crop": "crop", "reference_scale": "scale"}


def dataset_from_table(name: str, table: dict[str, Any], root: Path, where: str) -> Dataset:
    """A ``Dataset`` from a TOML table whose paths are relative to ``root``."""
    known = {"images", "masks", "reference", *_REFERENCE_KEYS}
    unknown = sorted(set(table) - known)
    if unknown:
        raise WildsplatError(f"{where}: unknown key {unknown[0]!r} in dataset {name} (known: {', '.join(sorted(known))})")
    if "images" not in table:
        raise WildsplatError(f'{where}: dataset {name} names no images folder (images = "...")')
    values: dict[str, Any] = {k: (root / v if k in _PATH_KEYS else v) for k, v in table.items()}
    for key, path in values.items():
        if key in _PATH_KEYS and not path.exists():
            raise WildsplatError(f"{where}: {key} of dataset {name}, {path}, does not exist")
    if "reference_crop" in values:
        crop = values["reference_crop"]
        if not (isinstance(crop, list) and len(crop) == 2):
            raise WildsplatError(f"{where}: reference_crop of dataset {name} must be [left, top]")
        values["reference_crop"] = (float(crop[0]), float(crop[1]))
    if "reference_scale" in values:
        values["reference_scale"] = float(values["reference_scale"])
    details = {_REFERENCE_KEYS[k]: values.pop(k) for k in list(values) if k in _REFERENCE_KEYS}
    if "reference" not in values:
        if details:
            raise WildsplatError(
                f"{where}: dataset {name} gives {', '.join(sorted(table.keys() & _REFERENCE_KEYS.keys()))} but no reference"
            )
        return Dataset(name=name, **values)
    return Dataset(name=name, **{**values, "reference": ReferenceSpec(values["reference"], **details)})


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise WildsplatError(f"{path} is not valid TOML: {exc}") from None


def _found(folder: Path) -> Dataset:
    """A dataset folder as it is (see the module docstring)."""
    images = next((folder / d for d in ("images", "image") if (folder / d).is_dir()), folder)
    reference: Path | None = None
    for candidate in ("transforms.json", "poses_bounds.npy", "sparse/0", "cameras.npz"):
        if (folder / candidate).exists():
            reference = folder / candidate
            break
    masks = folder / "masks" if (folder / "masks").is_dir() else None
    if reference is None:
        return Dataset(folder.name, images, masks=masks)
    numbered = reference.suffix in (".npy", ".npz")
    return Dataset(folder.name, images, ReferenceSpec(reference, images if numbered else None), masks)


def find_datasets(paths: list[Path], config: Path | None) -> list[Dataset]:
    """The datasets at ``paths``: a folder with a ``dataset.toml``; a data root holding datasets of
    ``config`` (those present); a folder that ``config`` names; or a dataset folder as it is."""
    if not paths:
        raise WildsplatError("no dataset given: name a data root (such as ../shared/data) or dataset folders")
    described = _read_toml(config) if config is not None else {}
    out: list[Dataset] = []
    for path in paths:
        if not path.is_dir():
            raise WildsplatError(f"{path} is not a folder (a dataset folder or a data root)")
        own = path / "dataset.toml"
        if own.exists():
            out.append(dataset_from_table(path.name, _read_toml(own), path, str(own)))
            continue
        present = [name for name, table in described.items() if (path / str(table.get("images", ""))).is_dir()]
        if present:
            out += [dataset_from_table(name, described[name], path, str(config)) for name in present]
        elif path.name in described and (path.parent / str(described[path.name].get("images", ""))).is_dir():
            out.append(dataset_from_table(path.name, described[path.name], path.parent, str(config)))
        else:
            out.append(_found(path))
    names = [d.name for d in out]
    if len(set(names)) < len(names):
        raise WildsplatError(f"two datasets are named {next(n for n in names if names.count(n) > 1)}: give each once")
    return out
