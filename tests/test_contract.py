"""The contract every converter in the registry meets: schema, counts, determinism, resume, a corrupted file."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import pytest

from handdata.converters import CONVERTERS, arctic, assemblyhands, ego4d, egoexo4d, epichands, h2o, hint, hot3d, visor
from handdata.converters import dexycb, ho3d
from handdata.io.errors import HanddataError
from handdata.converters import convert
from handdata.samples.arctic import write_arctic_sample
from handdata.samples.assemblyhands import write_assemblyhands_sample
from handdata.samples.ego4d import write_ego4d_sample
from handdata.samples.egoexo4d import write_egoexo4d_sample
from handdata.samples.epichands import write_epichands_sample
from handdata.samples.h2o import write_h2o_sample
from handdata.samples.hint import write_hint_sample
from handdata.samples.hot3d import write_hot3d_sample
from handdata.samples.visor import write_visor_sample
from handdata.samples.dexycb import write_dexycb_sample
from handdata.samples.ho3d import write_ho3d_sample
from handdata.dataset.manifest import read_manifest
from handdata.quality.validate import validate


@dataclass(frozen=True)
class Case:
    write: Callable[[Path], Any]  # writes a sample tree at the given root
    options: Any  # the source's Options, or a function of the root giving them
    corrupt: Callable[[Path], Path]  # damages one source file of the tree, returns it
    root: Callable[[Path], Path] = lambda r: r  # the converter's ROOT within the written tree


def _truncate(path: Path) -> Path:
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 3])
    return path


def _cooking_video(root: Path) -> Path:
    videos = json.loads((root / "ego4d.json").read_text())["videos"]
    uid = next(v["video_uid"] for v in videos if "Cooking" in v["scenarios"])
    return root / "full_scale" / f"{uid}.mp4"


CASES = {
    "arctic": Case(lambda r: write_arctic_sample(r, num_frames=24, protocols=("p2",), image_sets=("cropped",)),
                   arctic.Options(), lambda r: _truncate(next((r / "cropped_images" / "s01").rglob("*.jpg")))),
    "assemblyhands": Case(write_assemblyhands_sample, assemblyhands.Options(),
                          lambda r: _truncate(next((r / "images").rglob("*.jpg")))),
    "visor": Case(lambda r: write_visor_sample(r, zipped=False), visor.Options(),
                  lambda r: _truncate(next((r / "GroundTruth-SparseAnnotations" / "rgb_frames").rglob("*.jpg")))),
    "ego4d": Case(write_ego4d_sample, ego4d.Options(scenarios=("Car mechanic", "Cooking"), every=1.0),
                  lambda r: _truncate(_cooking_video(r))),
    "epichands": Case(lambda r: write_epichands_sample(r, frames_per_video=4),
                      lambda r: epichands.Options(keypoints=r.parent / "epic_hands" / "hands_5000.pkl",
                                                  detections=r.parent / "hands23" / "result.json"),
                      lambda r: _truncate(next((r / "GroundTruth-SparseAnnotations" / "rgb_frames").rglob("*.jpg"))),
                      root=lambda r: r / "visor"),
    "h2o": Case(lambda r: write_h2o_sample(r, frames_per_take=3), h2o.Options(),
                lambda r: _truncate(next((r / "subject3_ego").rglob("rgb/*.png")))),
    "egoexo4d": Case(write_egoexo4d_sample, egoexo4d.Options(),
                     lambda r: _truncate(next((r / "image" / "undistorted").rglob("*.jpg")))),
    "hint": Case(write_hint_sample, hint.Options(), lambda r: _truncate(next((r / "TEST_epick_img").glob("*.jpg")))),
    "hot3d": Case(lambda r: write_hot3d_sample(r, frames=4), hot3d.Options(),
                  lambda r: _truncate(r / "train_quest3" / "clip-000002.tar")),
    "dexycb": Case(lambda r: write_dexycb_sample(r, cameras=dexycb.SERIALS[:1]),  # one camera: 41 rows
                   dexycb.Options(split="val", cameras=dexycb.SERIALS[:1]),
                   lambda r: _truncate(next((r / "20200709-subject-01").rglob("color_000000.jpg")))),
    "ho3d": Case(write_ho3d_sample, ho3d.Options(), lambda r: _truncate(r / "train" / "ABF10" / "rgb" / "0002.jpg")),
}


def _options(case: Case, root: Path):
    return case.options(root) if callable(case.options) else case.options


def test_every_registered_converter_has_a_case():
    assert set(CASES) == set(CONVERTERS)


@pytest.fixture(scope="module", params=sorted(CASES))
def tree(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param) / "root"
    CASES[request.param].write(root)
    return request.param, CASES[request.param].root(root)


def test_contract(tree, tmp_path):
    source, root = tree
    case = CASES[source]
    first = convert(source, root, tmp_path / "a", _options(case, root), workers=2)
    manifest = first.manifest
    assert manifest["counts"]["frames"] > 0 and not first.errors
    assert manifest["source"]["dataset"] == source and manifest["joint_convention"] == "mano21"
    report = validate(tmp_path / "a", workers=1)  # schema, checksums, images, ids, finite joints
    assert report.ok, report.problems
    assert report.rows == manifest["counts"]["frames"] == sum(s["rows"] for s in manifest["shards"])
    second = convert(source, root, tmp_path / "b", _options(case, root), workers=1)  # determinism across worker counts
    assert [s["sha256"] for s in second.manifest["shards"]] == [s["sha256"] for s in manifest["shards"]]
    again = convert(source, root, tmp_path / "a", _options(case, root), workers=2)  # resume: nothing left to do
    assert again.converted == 0 and read_manifest(tmp_path / "a") == manifest


def test_a_corrupted_file_is_named(tree, tmp_path):
    import shutil

    source, root = tree
    case = CASES[source]
    copy = tmp_path / "tree" / root.name
    shutil.copytree(root.parent, copy.parent)
    damaged = case.corrupt(copy)
    with pytest.raises(HanddataError) as failure:
        convert(source, copy, tmp_path / "a", _options(case, copy), workers=1)
    assert str(damaged) in str(failure.value)
    skipped = convert(source, copy, tmp_path / "b", _options(case, copy), workers=1, on_error="skip")
    assert skipped.errors and skipped.errors[0]["file"] == str(damaged)


def test_every_registered_converter_has_the_protocols_parts():
    """handdata.core.converter.Converter: what the runner, the CLI and the card read of a converter module."""
    import typing

    from handdata.core.converter import Converter
    from handdata.core.options import SourceOptions

    wanted = set(typing.get_type_hints(Converter)) | {"units", "convert"}
    assert wanted == {"DATASET", "ROOT_HELP", "LICENSE", "Options", "units", "convert"}
    for name, module in CONVERTERS.items():
        missing = sorted(a for a in wanted if not hasattr(module, a))
        assert not missing, (name, missing)
        assert module.DATASET == name and issubclass(module.Options, SourceOptions)
        assert module.ROOT_HELP and module.LICENSE and callable(module.units) and callable(module.convert)
