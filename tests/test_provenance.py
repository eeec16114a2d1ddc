"""Provenance: the manifest records every source file a conversion read, hashed while read; `validate --source`
names the units whose inputs changed, and only those."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pytest

from handdata.dataset.manifest import read_manifest
from handdata.converters import convert
from handdata.quality.validate import validate
from handdata.samples.h2o import write_h2o_sample


@pytest.fixture
def h2o(tmp_path):
    root = tmp_path / "h2o"
    write_h2o_sample(root)
    convert("h2o", root, tmp_path / "out", workers=2)
    return root, tmp_path / "out"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_manifest_records_what_each_unit_read(h2o):
    root, out = h2o
    manifest = read_manifest(out)
    assert manifest["provenance"]["discovery"]["files"]["label_split/pose_val.txt"]["sha256"] == \
        _sha256(root / "label_split" / "pose_val.txt")
    for unit in manifest["units"]:
        files = unit["inputs"]["files"]
        assert files and all(e["sha256"] == _sha256(root / rel) and e["size"] == (root / rel).stat().st_size
                             for rel, e in files.items())
        images = unit["inputs"]["images"]
        rows = unit["counts"]["frames"]
        pngs = _unit_images(root, files)
        assert images["count"] == rows == len(pngs)  # one PNG per row, read once
        assert images["bytes"] == sum((root / rel).stat().st_size for rel in pngs)
        lines = "".join(f"{rel}:{(root / rel).stat().st_size}:{(root / rel).stat().st_mtime_ns}\n" for rel in pngs)
        assert images["stat_digest"] == hashlib.sha256(lines.encode()).hexdigest()
        # embedded in the rows: the shard's sha256 covers their bytes, provenance hashes none of them
        assert images["content"] == "embedded" and "content_digest" not in images


def _unit_images(root: Path, files: dict) -> list[str]:
    """The PNG paths (under ROOT) of a unit's frames: one per pose file it read, sorted."""
    return sorted(f"{unit_take(files)}/rgb/{Path(p).stem}.png" for p in files if "/hand_pose/" in p)


def _content_digest(root: Path, images: list[str]) -> str:
    """An images record's `content_digest` as handdata wrote it before embedded images were their own record:
    sha256 over "path:size:sha256" lines, sorted by path."""
    lines = "".join(f"{rel}:{(root / rel).stat().st_size}:{_sha256(root / rel)}\n" for rel in sorted(images))
    return hashlib.sha256(lines.encode()).hexdigest()


def unit_take(files: dict) -> str:
    return next(p for p in files if p.endswith("cam_intrinsics.txt")).rsplit("/", 1)[0]


def test_a_changed_source_file_names_its_unit_alone(h2o):
    root, out = h2o
    assert validate(out, source=root).ok
    manifest = read_manifest(out)
    unit = manifest["units"][0]
    pose = next(root / rel for rel in unit["inputs"]["files"] if "/hand_pose/" in rel)
    text = pose.read_text()
    pose.write_text(text.replace("0.", "1.", 1))  # the same size, another content
    problems = validate(out, source=root).problems
    assert len(problems) == 1 and f"unit {unit['id']}" in problems[0] and str(pose) in problems[0]
    pose.write_text(text)  # back as it was (a new mtime, the same bytes): not a change
    assert validate(out, source=root).ok


def test_a_touched_file_is_not_a_change_and_an_image_change_is(h2o):
    root, out = h2o
    manifest = read_manifest(out)
    other = manifest["units"][-1]
    intrinsics = next(root / rel for rel in other["inputs"]["files"] if rel.endswith("cam_intrinsics.txt"))
    os.utime(intrinsics, ns=(1, 1))
    assert validate(out, source=root).ok
    image = root / f"{unit_take(other['inputs']['files'])}/rgb"
    first = sorted(image.glob("*.png"))[0]
    data = bytearray(first.read_bytes())
    data[-20] ^= 0xFF
    first.write_bytes(bytes(data))
    problems = validate(out, source=root).problems
    rel = first.relative_to(root).as_posix()
    assert problems == [f"unit {other['id']}: image {rel}: content changed (not the bytes embedded in the rows) "
                        "since the conversion"]


def test_a_missing_or_resized_embedded_image_names_its_unit(h2o):
    root, out = h2o
    unit = read_manifest(out)["units"][0]
    first = root / _unit_images(root, unit["inputs"]["files"])[0]
    data = first.read_bytes()
    first.write_bytes(data + b"\0")  # one byte more, at the end (a PNG decoders still read)
    problems = validate(out, source=root).problems
    assert len(problems) == 1 and problems[0].startswith(f"unit {unit['id']}: image ") and "changed" in problems[0]
    first.unlink()
    rel = first.relative_to(root).as_posix()
    assert validate(out, source=root).problems == [f"unit {unit['id']}: image {rel}: missing since the conversion"]
    first.write_bytes(data)  # back, with a new mtime: the same bytes as the rows'
    assert validate(out, source=root).ok


def test_a_manifest_with_content_digests_is_honoured(h2o):
    """As handdata wrote it before embedded images were their own record: each unit's images with a content_digest
    of their sha256es. A touched image is not a change; another content is."""
    root, out = h2o
    manifest = json.loads((out / "manifest.json").read_text())
    for unit in manifest["units"]:
        images = unit["inputs"]["images"]
        del images["content"]
        images["content_digest"] = _content_digest(root, _unit_images(root, unit["inputs"]["files"]))
    (out / "manifest.json").write_text(json.dumps(manifest))
    unit = manifest["units"][0]
    first = root / _unit_images(root, unit["inputs"]["files"])[0]
    os.utime(first, ns=(1, 1))
    assert validate(out, source=root).ok
    data = bytearray(first.read_bytes())
    data[-20] ^= 0xFF
    first.write_bytes(bytes(data))
    assert validate(out, source=root).problems == [
        f"unit {unit['id']}: image content changed (sha256) since the conversion"]


def test_reference_images_are_judged_by_their_stats(tmp_path):
    """--images reference: the bytes are not in the rows and only the images' headers were read, so the record is
    their stats (content "headers"): a moved size or mtime is named as such, never as a content change."""
    root = tmp_path / "h2o"
    write_h2o_sample(root)
    convert("h2o", root, tmp_path / "out", workers=1, images="reference")
    manifest = read_manifest(tmp_path / "out")
    unit = manifest["units"][0]
    images = unit["inputs"]["images"]
    pngs = _unit_images(root, unit["inputs"]["files"])
    lines = "".join(f"{rel}:{(root / rel).stat().st_size}:{(root / rel).stat().st_mtime_ns}\n" for rel in pngs)
    assert images["stat_digest"] == hashlib.sha256(lines.encode()).hexdigest()
    assert images["content"] == "headers" and "content_digest" not in images
    assert validate(tmp_path / "out", source=root).ok
    first = root / pngs[0]
    os.utime(first, ns=(1, 1))
    assert validate(tmp_path / "out", source=root).problems == [
        f"unit {unit['id']}: images modified (only their headers were read: judged by size and mtime) since the "
        "conversion"]


def test_a_discovery_file_concerns_every_unit(h2o):
    root, out = h2o
    listing = root / "label_split" / "pose_val.txt"
    listing.write_text(listing.read_text() + "\n")
    problems = validate(out, source=root).problems
    assert len(problems) == 1 and "every unit depends on it" in problems[0] and str(listing) in problems[0]


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_a_source_version_is_recorded(tmp_path):
    from handdata.converters import ego4d
    from handdata.samples.ego4d import write_ego4d_sample

    sample = write_ego4d_sample(tmp_path / "ego4d")
    summary = convert("ego4d", sample.root, tmp_path / "out", ego4d.Options(scenarios=("Cooking",), every=1.0),
                      workers=1)
    assert summary.manifest["provenance"]["version"] == json.loads((sample.root / "ego4d.json").read_text())["version"]
    # ego4d.json is streamed at discovery: hashed as it streams
    recorded = summary.manifest["provenance"]["discovery"]["files"]["ego4d.json"]
    assert recorded["sha256"] == _sha256(sample.root / "ego4d.json")
