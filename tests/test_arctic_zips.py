"""ARCTIC read straight from the release zips (`cropped_images_zips/<sid>/<seq>.zip`, members `<view>/<n>.jpg`):
the same shards, byte for byte, as from the extracted tree; zips in another folder; damage named."""

from __future__ import annotations

import shutil
import zipfile

import pytest

from handdata.converters import arctic
from handdata.converters import convert
from handdata.io.errors import HanddataError
from handdata.samples.arctic import write_arctic_sample, zip_images


@pytest.fixture(scope="module")
def trees(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("arctic_zips")
    extracted = tmp / "extracted" / "arctic_data" / "data"
    write_arctic_sample(extracted, num_frames=24, protocols=("p1", "p2"), image_sets=("cropped",))
    zipped = tmp / "zipped" / "arctic_data" / "data"
    shutil.copytree(extracted, zipped)
    archives = zip_images(zipped)
    assert archives and not any((zipped / "cropped_images").glob("*/*/*"))  # nothing left extracted
    return tmp, extracted, zipped


def _damageable_copy(zipped, tmp_path):
    """A copy of the zipped tree, free to damage, and its first image archive."""
    root = tmp_path / "arctic_data" / "data"
    shutil.copytree(zipped, root)
    return root, sorted((root / "cropped_images_zips").rglob("*.zip"))[0]


@pytest.mark.parametrize("protocol", ["p1", "p2"])
def test_the_zips_give_the_extracted_trees_rows(trees, protocol):
    tmp, extracted, zipped = trees
    a = convert("arctic", extracted, tmp / f"a_{protocol}", arctic.Options(protocol=protocol), workers=1)
    b = convert("arctic", zipped, tmp / f"b_{protocol}", arctic.Options(protocol=protocol), workers=2)
    assert a.manifest["counts"] == b.manifest["counts"] and a.manifest["counts"]["frames"] > 0
    assert [s["sha256"] for s in a.manifest["shards"]] == [s["sha256"] for s in b.manifest["shards"]]


def test_zips_in_the_download_folder(trees, tmp_path):
    tmp, extracted, zipped = trees
    root = tmp_path / "unpack" / "arctic_data" / "data"  # unzip_download.py's layout: small zips unpacked here,
    shutil.copytree(zipped, root, ignore=shutil.ignore_patterns("cropped_images_zips"))  # images left in downloads/
    downloads = tmp_path / "downloads" / "data"
    shutil.copytree(zipped / "cropped_images_zips", downloads / "cropped_images_zips")
    b = convert("arctic", root, tmp_path / "b", arctic.Options(protocol="p2", image_zips=downloads), workers=1)
    a = convert("arctic", extracted, tmp_path / "a", arctic.Options(protocol="p2"), workers=1)
    assert [s["sha256"] for s in a.manifest["shards"]] == [s["sha256"] for s in b.manifest["shards"]]
    with pytest.raises(HanddataError) as caught:  # without --image-zips the images are nowhere
        convert("arctic", root, tmp_path / "c", arctic.Options(protocol="p2"), workers=1)
    assert "cropped_images" in str(caught.value)


def test_a_damaged_member_is_named(trees, tmp_path):
    _, _, zipped = trees
    root, archive = _damageable_copy(zipped, tmp_path)
    with zipfile.ZipFile(archive) as source:
        members = {n: source.read(n) for n in source.namelist()}
    name = sorted(members)[0]
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_STORED) as out:
        for n, data in members.items():
            out.writestr(n, data[: len(data) // 4] if n == name else data)
    with pytest.raises(HanddataError) as caught:
        convert("arctic", root, tmp_path / "out", arctic.Options(protocol="p2"), workers=1)
    assert str(archive) in str(caught.value) and name in str(caught.value)
    with pytest.raises(HanddataError) as caught:  # a zip cannot be referenced in place
        convert("arctic", root, tmp_path / "ref", arctic.Options(protocol="p2"), workers=1, images="reference")
    assert "--images embed" in str(caught.value)


def test_an_encrypted_member_is_an_item_error(trees, tmp_path):
    from zips import mark_encrypted

    _, _, zipped = trees
    root, archive = _damageable_copy(zipped, tmp_path)
    with zipfile.ZipFile(archive) as source:
        name = sorted(n for n in source.namelist() if n.split("/")[-2] == "0")[0]  # an egocentric (p2) image
    mark_encrypted(archive, name)
    with pytest.raises(HanddataError, match="encrypted zip member"):
        convert("arctic", root, tmp_path / "out", arctic.Options(protocol="p2"), workers=1)
    whole = convert("arctic", zipped, tmp_path / "whole", arctic.Options(protocol="p2"), workers=1)
    skipped = convert("arctic", root, tmp_path / "skip", arctic.Options(protocol="p2"), workers=1, on_error="skip")
    assert skipped.manifest["counts"]["frames"] == whole.manifest["counts"]["frames"] - 1
    assert len(skipped.errors) == 1 and skipped.errors[0]["file"] == str(archive)
    assert "encrypted" in skipped.errors[0]["reason"] and name.split("/", 1)[-1] in skipped.errors[0]["item"]
