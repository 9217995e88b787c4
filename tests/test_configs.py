"""The config dataclasses are the one home of every setting: each field documented, shown by the
commands that read the config with that text on one line, settable there, and validated by the
config itself, so that Python callers get the same checks as the command line."""

import ast
import contextlib
import dataclasses
import importlib
import re
from pathlib import Path

import pytest

import wildsplat
import wildsplat.cli as cli
from wildsplat.cameras import CamerasConfig
from wildsplat.clean import CleanConfig
from wildsplat.cli_configs import SET_BY_COMMAND, field_help
from wildsplat.dense import DenseConfig
from wildsplat.errors import WildsplatError
from wildsplat.hybrid import HybridConfig
from wildsplat.ingest import IngestConfig
from wildsplat.masks import TurntableConfig
from wildsplat.pointmap import AlignConfig
from wildsplat.pointmap.pipeline import PointmapConfig
from wildsplat.pointmap.refine import RefineConfig
from wildsplat.pointmap.stereo import StereoConfig
from wildsplat.posecheck import PoseCheckConfig
from wildsplat.sfm.bundle import BundleConfig
from wildsplat.sfm.colmap import ColmapConfig
from wildsplat.sfm.features import FeatureConfig, MatchConfig
from wildsplat.sfm.global_mapper import GlobalMapperConfig
from wildsplat.sfm.mapper import MapperConfig
from wildsplat.sfm.verify import VerifyConfig
from wildsplat.splat.config import PRESETS, TrainConfig
from wildsplat.splat.mesh import MeshConfig
from wildsplat.triangulate import TriangulateConfig
from wildsplat.view import ViewConfig

PACKAGE = Path(wildsplat.__file__).parent


def config_classes() -> list[type]:
    """Every dataclass named ``...Config`` in the package."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        names = [
            n.name for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef) and n.name.endswith("Config")
        ]
        if names:
            module = importlib.import_module(".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts))
            found += [getattr(module, name) for name in names if dataclasses.is_dataclass(getattr(module, name))]
    return found


def test_every_field_of_every_config_has_a_docstring() -> None:
    classes = config_classes()
    assert len(classes) >= 30 and TrainConfig in classes and MapperConfig in classes
    missing = [f"{cls.__name__}.{f.name}" for cls in classes for f in dataclasses.fields(cls) if f.name not in field_help(cls)]
    assert missing == []


def help_of(command: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert cli.main([*command, "--help"]) == 0
    return capsys.readouterr().out


@pytest.mark.parametrize(
    ("command", "cls", "prefix"),
    [
        (["train"], TrainConfig, "--"),
        (["clean"], CleanConfig, "--"),
        (["dense"], DenseConfig, "--"),
        (["dense"], StereoConfig, "--stereo."),
        (["sfm"], MapperConfig, "--mapper."),
        (["run"], MapperConfig, "--mapper."),
        (["sfm"], MatchConfig, "--matching."),
        (["run"], VerifyConfig, "--verify."),
        (["sfm"], CamerasConfig, "--cameras."),
        (["run"], PoseCheckConfig, "--cameras.check."),
        (["sfm"], ColmapConfig, "--cameras.colmap."),
        (["run"], IngestConfig, "--ingest."),
        (["run"], DenseConfig, "--dense."),
        (["run"], CleanConfig, "--clean."),
        (["pointmap"], StereoConfig, "--stereo."),
        (["triangulate"], TriangulateConfig, "--"),
        (["hybrid"], HybridConfig, "--"),
        (["hybrid"], TriangulateConfig, "--"),
        (["view"], ViewConfig, "--"),
        (["pointmap"], AlignConfig, "--align."),
    ],
)
def test_a_command_shows_each_field_of_its_configs_with_its_docstring_on_one_line(
    command: list[str], cls: type, prefix: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("COLUMNS", "1000")
    lines = help_of(command, capsys).splitlines()
    hidden = SET_BY_COMMAND.get(cls, frozenset())
    for field in dataclasses.fields(cls):
        flag = prefix + field.name.replace("_", "-")
        if dataclasses.is_dataclass(getattr(cls(), field.name)):
            continue  # a nested config: a group of its own
        shown = [ln for ln in lines if re.search(rf"{re.escape(flag)}[ ,]", ln)]
        if field.name in hidden:
            assert all(f"{flag} INT, --workers INT" in ln for ln in shown), flag  # only as --workers' old name
            continue
        assert shown, flag
        text = field_help(cls)[field.name]
        assert "``" not in text and "\n" not in text
        # Wide terminals lay the groups out in columns, which wrap a long help: its start is on one line.
        assert any(text[:40] in ln for ln in lines), (flag, text)


def test_the_flags_of_a_config_reach_the_stage(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A nested flag sets the field it names and nothing else; a field a command sets itself
    (the mapper's camera model, from --camera-model) keeps that command's value."""
    seen = []

    def capture(*args: object, **kwargs: object) -> dict[str, object]:
        seen.append(args[2])
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_pipeline", capture)
    argv = ["sfm", str(tmp_path), "-o", str(tmp_path / "out"), "--camera-model", "SIMPLE_PINHOLE"]
    assert cli.main([*argv, "--mapper.init-min-inliers", "40", "--mapper.bundle.loss", "huber", "--matching.ratio", "0.8"]) == 130
    assert (seen[0].cameras.own.matching.ratio, seen[0].cameras.own.verify) == (0.8, VerifyConfig())
    assert (
        cli.main([*argv, "--cameras.no-run-check", "--cameras.check.max-disagreeing", "0.02", "--ingest.max-frames", "90"]) == 130
    )
    given = seen.pop()
    assert (given.cameras.run_check, given.cameras.check.max_disagreeing, given.ingest.max_frames) == (False, 0.02, 90)
    assert given.cameras.colmap.camera_model == "SIMPLE_PINHOLE" and given.ingest.max_size == 512
    mapper = seen[0].cameras.own.mapper
    assert (mapper.init_min_inliers, mapper.bundle.loss, mapper.camera_model) == (40, "huber", "SIMPLE_PINHOLE")
    assert dataclasses.replace(mapper, init_min_inliers=50, bundle=MapperConfig().bundle) == MapperConfig(
        camera_model="SIMPLE_PINHOLE"
    )
    assert cli.main([*argv[:4], "--mapper.camera-model", "SIMPLE_PINHOLE"]) == 2  # hidden: --camera-model sets it
    assert cli.main(["run", *argv[1:4], "--clean.sor-k", "12", "--dense.min-views", "3", "--workers", "1"]) == 130
    assert (seen[1].clean.sor_k, seen[1].dense.min_views, seen[1].dense.threads) == (12, 3, 1)
    assert dataclasses.replace(seen[1].clean, sor_k=30) == CleanConfig()
    seen.clear()
    pointmap = ["pointmap", *argv[1:4], "--iterations", "50", "--align.lr", "0.02", "--stereo.block-size", "7", "--workers", "1"]
    assert cli.main(pointmap) == 130
    given = seen[0].cameras.pointmap
    assert (given.align.iterations, given.align.lr, given.align.threads) == (50, 0.02, 1)
    assert (given.stereo.block_size, given.stereo.threads, given.stereo.uniqueness) == (7, 1, StereoConfig().uniqueness)


def test_the_groups_beside_a_flag_of_the_same_config_reach_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--extraction.*`` beside ``--features``, ``--refinement.*`` beside ``--refine``, ``--tsdf.*``
    beside ``--mesh-voxels``: the group sets the rest of the config the flag has a field of; the
    stage gets the config itself (not the command's subclass); the stereo's own feature kind stays."""
    seen: list[object] = []

    def capture(*args: object, **kwargs: object) -> dict[str, object]:
        seen.append(args[2] if len(args) < 6 else args[5])  # run_pipeline's config, stage_train's mesh
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_pipeline", capture)
    io = [str(tmp_path), "-o", str(tmp_path / "out")]
    assert cli.main(["sfm", *io, "--features", "sift", "--extraction.max-features", "4000"]) == 130
    run_flags = ["--dense.stereo.features.kind", "orb", "--extraction.contrast-threshold", "0.03", "--turntable.reach", "0.05"]
    assert cli.main(["run", *io, *run_flags]) == 130
    assert cli.main(["pointmap", *io, "--no-refine", "--refinement.min-points", "80"]) == 130
    assert cli.main(["sfm", *io, "--extraction.kind", "orb"]) == 2  # hidden: --features sets it
    sfm, run, pointmap = seen
    assert sfm.cameras.own.features == FeatureConfig(kind="sift", max_features=4000)  # type: ignore[attr-defined]
    assert type(sfm.cameras.own.features) is FeatureConfig  # type: ignore[attr-defined]
    assert run.cameras.own.features == FeatureConfig(contrast_threshold=0.03)  # type: ignore[attr-defined]
    assert run.dense.stereo.features.kind == "orb" and run.turntable == TurntableConfig(reach=0.05)  # type: ignore[attr-defined]
    assert pointmap.cameras.pointmap.refine == RefineConfig(enabled=False, min_points=80)  # type: ignore[attr-defined]
    for name in ("open_run", "recording_warnings"):
        monkeypatch.setattr(cli, name, lambda *a, **k: contextlib.nullcontext())
    monkeypatch.setattr(cli, "stage_train", capture)
    assert cli.main(["train", str(tmp_path), "--mesh", "--mesh-voxels", "64", "--tsdf.keep-clusters", "3"]) == 130
    assert seen[-1] == MeshConfig(voxels=64, keep_clusters=3)
    assert cli.main(["train", str(tmp_path), "--tsdf.sdf-trunc", "0"]) == 2


def test_a_preset_is_the_config_the_train_flags_start_from(capsys: pytest.CaptureFixture[str], monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "1000")
    assert "--iterations INT" in (shown := help_of(["train", "--preset", "cpu"], capsys))
    assert re.search(r"--iterations INT .*\(default: 3000\)", shown) and re.search(r"--resolution INT .*\(default: 256\)", shown)
    assert re.search(r"--iterations INT .*\(default: 30000\)", help_of(["train"], capsys))
    assert cli.preset_defaults(["train", "x", "--preset=cpu"]) == {"train": {"cfg": PRESETS["cpu"]}}
    run_help = help_of(["run", "--preset", "quality"], capsys)
    assert re.search(r"--train.resolution INT[^\n]*\n[^\n]*images\. \(default: 0\)", run_help)


def test_run_trains_with_its_preset_and_the_train_flags_given_with_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``run``'s ``--train.*`` start from ``--preset``'s settings wherever it stands; ``--model``
    and ``--iterations`` stay ``run``'s own flags (``--train.model`` is not one); the chain gets a
    ``TrainConfig``, as from Python."""
    seen = []

    def capture(*args: object, **kwargs: object) -> dict[str, object]:
        seen.append(args[2].train)  # type: ignore[attr-defined]
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "run_pipeline", capture)
    argv = ["run", str(tmp_path), "-o", str(tmp_path / "out"), "--workers", "1"]
    assert cli.main([*argv, "--train.lr-means", "0.0005", "--model", "2dgs", "--preset", "quality", "--iterations", "7"]) == 130
    assert cli.main([*argv, "--train.max-gaussians", "5000"]) == 130
    assert cli.main([*argv, "--train.model", "2dgs"]) == 2
    quality, cpu = seen
    assert type(quality) is TrainConfig and type(cpu) is TrainConfig
    assert quality == dataclasses.replace(PRESETS["quality"], lr_means=0.0005, model="2dgs", iterations=7, threads=1)
    assert cpu == dataclasses.replace(PRESETS["cpu"], max_gaussians=5000, threads=1)


@pytest.mark.parametrize(
    ("make", "flag"),
    [
        (lambda: MeshConfig(voxels=8), "--mesh-voxels"),
        (lambda: StereoConfig(block_size=4), "--block-size must be odd"),
        (lambda: StereoConfig(min_valid=2.0), "--min-valid"),
        (lambda: AlignConfig(iterations=0), "--iterations"),
        (lambda: AlignConfig(lr=0.0), "--lr"),
        (lambda: PointmapConfig(align_size=8), "--align-size"),
        (lambda: PointmapConfig(focal=-1.0), "--focal"),
        (lambda: TrainConfig(sh_degree=4), "--sh-degree"),
        (lambda: CleanConfig(sor_std=0.0), "--sor-std"),
        (lambda: MapperConfig(pnp_min_inliers=3), "--pnp-min-inliers"),
        (lambda: GlobalMapperConfig(max_errors=(16.0, -1.0)), "--max-errors"),
        (lambda: BundleConfig(refine=("f", "z")), "--refine takes f, cx, cy and k, not z"),
        (lambda: FeatureConfig(max_features=0), "--max-features"),
        (lambda: MatchConfig(ratio=1.5), "--ratio"),
        (lambda: VerifyConfig(confidence=0.0), "--confidence"),
        (lambda: PoseCheckConfig(max_disagreeing=1.5), "--max-disagreeing"),
        (lambda: ColmapConfig(max_num_features=0), "--max-num-features"),
    ],
)
def test_a_config_validates_itself_for_python_callers_too(make, flag: str) -> None:
    with pytest.raises(WildsplatError, match=re.escape(flag)):
        make()


def test_a_flag_that_means_the_same_in_several_commands_has_one_help() -> None:
    """The commands' own flags (their docstrings' Args): one text per flag, except those whose
    meaning is the command's (what its input or output is, what its iterations count; pointmap's
    --clean and bench's --train are switches, run's --clean.* and --train.* the stages' settings)."""
    import docstring_parser

    own_meaning = {
        "input",
        "out",
        "run_dir",
        "masks",
        "method",
        "iterations",
        "until",
        "views",
        "poses",
        "preset",
        "clean",
        "train",
    }
    texts: dict[str, dict[str, str]] = {}
    for name, command in cli.COMMANDS.items():
        for param in docstring_parser.parse(command.__doc__ or "").params:
            texts.setdefault(param.arg_name, {})[name] = " ".join((param.description or "").split())
    differing = {
        flag: per
        for flag, per in texts.items()
        if flag not in own_meaning and len(set(per.values()) - {texts["workers"]["bench"]}) > 1
    }
    assert differing == {}
    assert len([flag for flag, per in texts.items() if len(per) > 1]) >= 15
