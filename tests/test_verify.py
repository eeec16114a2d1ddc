"""handdata verify: the real ARCTIC list parsed whole and mapped to what the converter reads; planted damage on a
sample download named file by file; the cache; Ego-Exo4D's sizes; discovery where a release publishes nothing."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import pytest

from handdata.quality.verify import read_checksums, verify
from handdata.samples.arctic import write_arctic_sample, zip_images


def test_arctics_real_list_is_read_whole(real_dir, tmp_path):
    kind, expected = read_checksums(real_dir / "arctic" / "checksum.json")
    assert kind == "arctic" and len(expected) == 688
    assert all(e.algorithm == "sha256" and len(e.digest) == 64 and not e.rel.startswith("/") for e in expected)
    report = verify("arctic", tmp_path, real_dir / "arctic" / "checksum.json")  # an empty download folder
    assert report.purposes == {"images, --image-set cropped (read as zips or extracted)": 339,
                               "images, --image-set full (read as zips or extracted)": 339,
                               "meta/misc.json: cameras and offsets (needed)": 1,
                               "splits/{p1,p2}_{train,val}.npy (needed, or --processed)": 1,
                               "splits_json/ (with --processed)": 1,
                               "raw_seqs/ (ARCTIC's process_seqs.py input; not read)": 1,
                               "not read by the converter": 6}
    assert len(report.problems) == 688 and {p["status"] for p in report.problems} == {"missing"}


@pytest.fixture
def download(tmp_path, monkeypatch):
    """ARCTIC's downloads/data as the release ships it (zips), and its checksum.json written the way ARCTIC's
    own checksum.py computes one (sha256 of each whole zip; keys with a leading /)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    tree = tmp_path / "tree" / "arctic_data" / "data"
    write_arctic_sample(tree, num_frames=24, protocols=("p2",), image_sets=("cropped",))
    zip_images(tree)
    downloads = tmp_path / "downloads"
    shutil.copytree(tree / "cropped_images_zips", downloads / "data" / "cropped_images_zips")
    for name in ("meta", "splits"):
        shutil.make_archive(str(downloads / "data" / name), "zip", tree, name)
    listed = {"/" + p.relative_to(downloads).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
              for p in sorted(downloads.rglob("*.zip"))}
    (tmp_path / "checksum.json").write_text(json.dumps(listed, indent=4))
    return downloads, tmp_path / "checksum.json"


def test_a_clean_download_passes_and_planted_damage_is_named(download, cli):
    downloads, checksums = download
    result = cli("verify", "arctic", downloads, "--checksums", checksums)
    assert result.exit_code == 0 and "all hold" in result.output
    zips = sorted((downloads / "data" / "cropped_images_zips").rglob("*.zip"))
    assert len(zips) >= 3
    zips[0].unlink()  # missing
    zips[1].write_bytes(zips[1].read_bytes()[:-200])  # truncated (its central directory is gone)
    data = bytearray(zips[2].read_bytes())
    data[len(data) // 2] ^= 0x01  # one flipped bit
    zips[2].write_bytes(bytes(data))
    (downloads / "data" / "notes.txt").write_text("mine")  # extra
    result = cli("verify", "arctic", downloads, "--checksums", checksums)
    assert result.exit_code == 1
    rel = lambda p: p.relative_to(downloads).as_posix()  # noqa: E731
    assert f"missing: {rel(zips[0])}" in result.output
    assert f"truncated: {rel(zips[1])}" in result.output
    assert f"different: {rel(zips[2])}" in result.output
    assert "extra: data/notes.txt" in result.output
    assert "1 different, 1 extra, 1 missing, 1 truncated" in result.output


def test_a_second_run_reads_no_file_again(download, tmp_path):
    downloads, checksums = download
    first = verify("arctic", downloads, checksums)
    assert first.ok and first.hashed_bytes > 0 and first.cached == 0
    second = verify("arctic", downloads, checksums)
    assert second.ok and second.hashed_bytes == 0 and second.cached == first.listed
    zip_path = sorted(downloads.rglob("*.zip"))[0]
    data = bytearray(zip_path.read_bytes())
    data[40] ^= 0x01
    time.sleep(0.01)
    zip_path.write_bytes(bytes(data))  # a change moves its mtime (and so its cache key): hashed again
    third = verify("arctic", downloads, checksums)
    assert third.hashed_bytes == zip_path.stat().st_size and [p["status"] for p in third.problems] == ["different"]


def test_egoexo4d_manifest_sizes(tmp_path):
    (tmp_path / "dl" / "takes" / "t1").mkdir(parents=True)
    (tmp_path / "dl" / "takes" / "t1" / "a.mp4").write_bytes(b"x" * 100)
    (tmp_path / "dl" / "takes" / "t1" / "b.mp4").write_bytes(b"x" * 40)
    manifest = [{"uid": "t1", "paths": [{"relative_path": "takes/t1/a.mp4", "size": 100},
                                        {"relative_path": "takes/t1/b.mp4", "size": 50},
                                        {"relative_path": "takes/t1/c.mp4", "size": 10}]}]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    report = verify("egoexo4d", tmp_path / "dl", tmp_path / "manifest.json")
    assert report.kind == "egoexo4d" and report.listed == 3
    assert {(p["path"], p["status"]) for p in report.problems} == {("takes/t1/b.mp4", "truncated"),
                                                                   ("takes/t1/c.mp4", "missing")}


def test_without_a_list_the_converters_discovery_reports_what_is_missing(tmp_path):
    from handdata.samples.h2o import write_h2o_sample

    write_h2o_sample(tmp_path / "h2o")
    clean = verify("h2o", tmp_path / "h2o")
    assert clean.ok and clean.kind == "discovery" and clean.listed > 0
    line = (tmp_path / "h2o" / "label_split" / "pose_val.txt").read_text().splitlines()[0]  # a listed frame's take
    subject, rest = line.split("/cam4/")[0].split("/", 1)
    take = next(p for p in (tmp_path / "h2o" / f"{subject}{suffix}" / rest / "cam4" for suffix in ("", "_ego")) if p.is_dir())
    shutil.rmtree(take)
    damaged = verify("h2o", tmp_path / "h2o")
    assert not damaged.ok and any(f"{rest}/cam4" in p["path"] and "missing" in p["detail"] for p in damaged.problems)


def test_a_list_of_another_shape_is_refused(tmp_path):
    from handdata.io.errors import HanddataError

    (tmp_path / "list.json").write_text(json.dumps({"files": [1, 2]}))
    with pytest.raises(HanddataError) as caught:
        read_checksums(tmp_path / "list.json")
    assert "not a checksum list" in str(caught.value)


def test_oakink_and_hot3d_lists(tmp_path, monkeypatch):
    """OakInk's docs/checksum.json ({relpath: sha256}, no leading /) and HOT3D's download-URL JSON (SHA-1 of the
    archives as downloaded, <sequence>/<filename>)."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    dl = tmp_path / "dl"
    (dl / "image" / "stream_zipped").mkdir(parents=True)
    part = dl / "image" / "stream_zipped" / "oakink_image_v2.z01"
    part.write_bytes(b"part one")
    (tmp_path / "oakink.json").write_text(json.dumps({"image/stream_zipped/oakink_image_v2.z01":
                                                      hashlib.sha256(b"part one").hexdigest()}))
    report = verify("oakink", dl, tmp_path / "oakink.json")
    assert report.kind == "oakink" and report.ok
    hot3d = tmp_path / "hot3d_dl"
    (hot3d / "P0003_c701bd11").mkdir(parents=True)
    (hot3d / "P0003_c701bd11" / "hand_pose.zip").write_bytes(b"hands")
    cdn = {"sequences": {"P0003_c701bd11": {"mano_hand_pose_trajectory": {
        "download_url": "https://example.invalid/x", "filename": "hand_pose.zip",
        "sha1sum": hashlib.sha1(b"hands").hexdigest()}, "umetrack_hand_pose_trajectory": {
        "download_url": "https://example.invalid/y", "filename": "umetrack.zip", "sha1sum": "0" * 40}}},
        "sequence_config": {}}
    (tmp_path / "cdn.json").write_text(json.dumps(cdn))
    report = verify("hot3d", hot3d, tmp_path / "cdn.json")
    assert report.kind == "hot3d" and report.listed == 2
    assert [(p["path"], p["status"]) for p in report.problems] == [("P0003_c701bd11/umetrack.zip", "missing")]


def test_a_list_cannot_make_verify_read_outside_the_download(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    (tmp_path / "secret.txt").write_text("not yours")
    (tmp_path / "dl").mkdir()
    (tmp_path / "dl" / "link.zip").symlink_to(tmp_path / "secret.txt")
    listed = {"/../secret.txt": "0" * 64, "/link.zip": "0" * 64}
    (tmp_path / "list.json").write_text(json.dumps(listed))
    report = verify("arctic", tmp_path / "dl", tmp_path / "list.json")
    assert {(p["path"], p["status"]) for p in report.problems} == {("../secret.txt", "refused"), ("link.zip", "refused")}
    assert report.hashed_bytes == 0


@pytest.mark.parametrize("listed,needle", [
    ('{"sequences": {"P0003": ["hand_pose.zip"]}}', "sequences.P0003: expected {type: {filename, sha1sum}}"),
    ('{"sequences": {"P0003": "hand_pose.zip"}}', "sequences.P0003: expected {type: {filename, sha1sum}}"),
    ('{"sequences": {"P0003": {"mano": {"filename": 5, "sha1sum": "%s"}}}}' % ("0" * 40),
     "sequences.P0003.mano: filename: expected a string"),
    ('[{"uid": "t1", "paths": [{"relative_path": "a.mp4", "size": 1e999}]}]', "paths[0]: size: expected a whole"),
    ('[{"uid": "t1", "paths": [{"relative_path": "a.mp4", "size": NaN}]}]', "paths[0]: size: expected a whole"),
    ('[{"uid": "t1", "paths": [{"relative_path": "a.mp4", "size": 1%s}]}]' % ("0" * 400), "size: expected a whole"),
    ('[{"uid": "t1", "paths": ["a.mp4"]}]', "paths[0]: expected an object"),
], ids=["types-list", "types-string", "filename-int", "size-1e999", "size-nan", "size-400-digits", "path-string"])
def test_a_list_entry_of_another_shape_is_named(tmp_path, cli, listed, needle):
    (tmp_path / "dl").mkdir()
    (tmp_path / "list.json").write_text(listed)
    result = cli("verify", "hot3d", tmp_path / "dl", "--checksums", tmp_path / "list.json")
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1, result.output
    assert "list.json" in result.stderr and needle in result.stderr, result.stderr


def test_a_damaged_cache_is_rebuilt(download, cli):
    """The cache under XDG_CACHE_HOME/handdata/verify (the fixture's tmp dir) is only saved work: a damaged one is
    ignored, and rewritten whole."""
    root, listed = download
    assert cli("verify", "arctic", root, "--checksums", listed).exit_code == 0
    cache = next(Path(os.environ["XDG_CACHE_HOME"]).glob("handdata/verify/*.json"))
    for damage in (b"{not json", b"[" * 100000, b"[1, 2]", b"\xff\xfe"):
        cache.write_bytes(damage)
        result = cli("verify", "arctic", root, "--checksums", listed)
        assert result.exit_code == 0 and ", 0 from the cache" in result.output, (damage[:8], result.output)
        assert isinstance(json.loads(cache.read_text()), dict)
    assert ", 0 from the cache" not in cli("verify", "arctic", root, "--checksums", listed).output


@pytest.mark.parametrize("source,says", [("hot3d", "finds nothing of hot3d here, in any split"),
                                         ("hint", "finds nothing of hint here, in any split"),
                                         ("h2o", "label_split/pose_train.txt (split train: missing")])
def test_an_empty_folder_does_not_hold(tmp_path, cli, source, says):
    (tmp_path / "empty").mkdir()
    result = cli("verify", source, tmp_path / "empty")
    assert result.exit_code == 1 and "all hold" not in result.output and says in result.stderr
