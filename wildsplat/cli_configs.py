"""How the command line reads the config dataclasses: tyro makes a flag of every field, with the
field's docstring as its help, so that a setting is declared, documented and validated once, in
its config (``__post_init__``), and reachable from Python and the shell alike.

tyro's own dataclass rule keeps the line breaks of an indented multi-line docstring, which
breaks a flag's help mid-sentence; this rule joins each docstring into one paragraph, hides the
fields that a command sets from a flag of its own (the thread counts, from ``--workers``), and
lifts a nested config's fields to its parent's level where the command line always had them so.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import re
import textwrap
import typing
from typing import Annotated, Any

import tyro
from tyro.constructors import ConstructorRegistry, StructConstructorSpec, StructFieldSpec, StructTypeInfo

from wildsplat.cameras import CamerasConfig
from wildsplat.dense import DenseConfig
from wildsplat.hybrid import HybridConfig
from wildsplat.ingest import IngestConfig
from wildsplat.pointmap import AlignConfig
from wildsplat.pointmap.refine import RefineConfig
from wildsplat.pointmap.stereo import StereoConfig
from wildsplat.posecheck import PoseCheckConfig
from wildsplat.sfm.colmap import ColmapConfig
from wildsplat.sfm.features import FeatureConfig
from wildsplat.sfm.mapper import MapperConfig
from wildsplat.splat.config import TrainConfig
from wildsplat.splat.mesh import MeshConfig
from wildsplat.triangulate import TriangulateConfig

Config = typing.TypeVar("Config")


def recast(cfg: object, cls: type[Config]) -> Config:
    """``cfg``'s settings as a ``cls``: between a config and a command's subclass of it (below),
    which adds no field."""
    return cls(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls)})  # type: ignore[arg-type]


@dataclasses.dataclass(frozen=True)
class RunTrainConfig(TrainConfig):
    """``TrainConfig`` as ``run`` reads it (``--train.*``): its model and iterations are ``run``'s
    ``--model`` and ``--iterations``, which the command had before the group, so the group hides
    them (the struct rule hides fields by class)."""


@dataclasses.dataclass(frozen=True)
class SfmFeatureConfig(FeatureConfig):
    """``FeatureConfig`` as ``run`` and ``sfm`` read it for our SfM (``--extraction.*``): its kind
    is ``--features``; the stereo source's ``--stereo.features.*`` keep theirs."""


SET_BY_COMMAND: dict[type, frozenset[str]] = {
    TrainConfig: frozenset({"threads"}),
    RunTrainConfig: frozenset({"threads", "model", "iterations"}),
    TriangulateConfig: frozenset({"num_threads"}),
    DenseConfig: frozenset({"threads", "executor"}),
    StereoConfig: frozenset({"threads", "executor"}),
    MapperConfig: frozenset({"camera_mode", "camera_model", "engine"}),
    AlignConfig: frozenset({"iterations", "focal", "threads"}),
    CamerasConfig: frozenset({"method", "poses", "triangulate", "own", "pointmap"}),
    ColmapConfig: frozenset({"mapper", "camera_model", "camera_mode", "num_threads"}),
    PoseCheckConfig: frozenset({"threads"}),
    IngestConfig: frozenset({"max_size", "feature_size", "fps"}),
    SfmFeatureConfig: frozenset({"kind"}),
    RefineConfig: frozenset({"enabled"}),
    MeshConfig: frozenset({"voxels"}),
}
"""Fields a command sets from its own flags (``--workers`` and ``--executor``; ``--camera-mode``, ``--camera-model``
and ``--method``, which set COLMAP's too; ``--max-size``, ``--feature-size`` and ``--fps``; the
pointmap command's ``--iterations`` and ``--focal``; ``--features``, ``--refine`` and
``--mesh-voxels``, which stand beside the groups of their configs; ``run``'s ``--model`` and
``--iterations``) or from a group of its own (``--mapper.*``) rather than showing them twice."""
FLATTENED: dict[type, frozenset[str]] = {HybridConfig: frozenset({"triangulate"})}
"""Nested configs whose fields are flags of the config's own level: the hybrid's triangulation
(``wildsplat hybrid --triangulator colmap``, as ``wildsplat triangulate``)."""


@functools.cache
def field_help(cls: type) -> dict[str, str]:
    """The docstring under each field of the dataclass ``cls`` (or of the dataclass it extends),
    as one paragraph without the reStructuredText quotes, the fields it names spelt as flags
    (``sh_up_every`` as sh-up-every: a nested config's flags carry its prefix, which the rule does
    not know)."""
    helps = {}
    for base in reversed([c for c in cls.__mro__ if dataclasses.is_dataclass(c)]):
        body = ast.parse(textwrap.dedent(inspect.getsource(base))).body[0].body  # type: ignore[attr-defined]
        for stmt, after in itertools.pairwise(body):
            if (
                isinstance(stmt, ast.AnnAssign)
                and isinstance(stmt.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                helps[stmt.target.id] = " ".join(after.value.value.split())
    names = {f.name for f in dataclasses.fields(cls)}

    def flag(match: re.Match[str]) -> str:
        name = match.group(1)
        return name.replace("_", "-") if name in names else name

    return {field: re.sub(r"``([^`]+)``", flag, text) for field, text in helps.items()}


def _config_rule(info: StructTypeInfo) -> StructConstructorSpec | None:
    cls = info.type
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__.startswith("wildsplat.")):
        return None
    types = typing.get_type_hints(cls, include_extras=True)
    helps = field_help(cls)
    hidden = SET_BY_COMMAND.get(cls, frozenset())
    fields = []
    for field in dataclasses.fields(cls):
        default: Any = tyro.constructors.MISSING_NONPROP
        if isinstance(info.default, cls):
            default = getattr(info.default, field.name)
        elif field.default is not dataclasses.MISSING:
            default = field.default
        elif field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        kind: Any = types[field.name]
        if field.name in hidden:
            kind = Annotated[kind, tyro.conf.Suppress]
        elif field.name in FLATTENED.get(cls, ()):
            kind = Annotated[kind, tyro.conf.arg(name="")]
        fields.append(
            StructFieldSpec(
                name=field.name,
                type=kind,
                default=default,
                helptext=helps.get(field.name),
            )
        )
    return StructConstructorSpec(instantiate=cls, fields=tuple(fields))


REGISTRY = ConstructorRegistry()
"""The registry ``cli.main`` hands tyro."""
REGISTRY.struct_rule(_config_rule)
