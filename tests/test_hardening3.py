"""The third attack round (issue 30), items 1-12 but 3: each reproduction on the demo's folders, as a test.

Out of the folder and data loss: a linked labels/, embed reads through links out of ROOT, a layer name that is a
path, outputs that replaced files the command did not write, validate --source through a linked folder. Bounded
work: deep JSON and long numbers, FIFOs and devices, manifest claims, a full disk. Each test copies only the demo
folders it changes (the session's demo run is shared, read only).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
from pathlib import Path

import ijson
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings, strategies as st

from cli_checks import one_line_exit_2 as _one_line_exit_2
import handdata
from handdata.io import paths
from handdata.io.errors import HanddataError
from handdata.io.jsonfiles import MAX_DEPTH, MAX_DIGITS, Bounds, parse, streaming


def _copy(demo_dir: Path, tmp_path: Path, name: str) -> Path:
    copy = tmp_path / name.replace("/", "_")
    shutil.copytree(demo_dir / name, copy, symlinks=True)
    return copy


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _edit_manifest(folder: Path, change) -> None:
    manifest = json.loads((folder / "manifest.json").read_text())
    change(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture
def no_hang():
    """A test that would block on a FIFO fails after 60 s instead of hanging the suite (SIGALRM interrupts open)."""
    def expire(signum, frame):
        raise TimeoutError("blocked: a FIFO or a device was opened")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


# ------------------------------------------------------------------------------------- out of the folder


def test_1_a_linked_labels_folder_is_refused_by_audit_and_label(demo_dir, tmp_path, cli):
    visor = _copy(demo_dir, tmp_path, "visor")
    mine = tmp_path / "mine"
    (mine / "audit").mkdir(parents=True)
    (mine / "audit" / "precious.txt").write_text("precious")
    shutil.rmtree(visor / "labels")
    (visor / "labels").symlink_to(mine)
    report = tmp_path / "rep"
    _one_line_exit_2(cli("audit", visor, "--report", report), "labels: is a symbolic link")
    _one_line_exit_2(cli("label", "hands23", visor, "--detections", demo_dir / "raw/hands23/visor/result.json"),
                     "labels: is a symbolic link")
    assert _tree(mine) == {"audit/precious.txt": b"precious"} and not report.exists()  # no report without its layer
    (visor / "labels").unlink()  # labels/ a folder, labels/audit a link: the same
    (visor / "labels").mkdir()
    (visor / "labels" / "audit").symlink_to(mine / "audit")
    _one_line_exit_2(cli("audit", visor, "--report", report), "labels/audit: is a symbolic link")
    assert _tree(mine) == {"audit/precious.txt": b"precious"}


def test_2_embed_mode_never_reads_through_a_link_out_of_root(demo_dir, tmp_path, cli):
    root = _copy(demo_dir, tmp_path, "raw/assemblyhands")
    outside = tmp_path / "outside.jpg"
    images = sorted(root.rglob("*.jpg"))
    outside.write_bytes(images[0].read_bytes() + b"\x00" * 7)  # the same picture, other bytes
    images[0].unlink()
    images[0].symlink_to(outside)
    result = cli("convert", "assemblyhands", root, tmp_path / "a", "--on-error", "skip", "--workers", "1")
    assert result.exit_code == 1, result.output
    assert f"{images[0]}: resolves to {outside}, outside the folder" in result.output
    table = handdata.open(tmp_path / "a", decode=False).to_table(columns=["image"])
    assert outside.read_bytes() not in table.column("image").combine_chunks().field("bytes").to_pylist()
    # a linked folder inside ROOT: every file under it is refused, not only links at the file
    folder = images[1].parent
    shutil.move(folder, tmp_path / "moved")
    folder.symlink_to(tmp_path / "moved")
    _one_line_exit_2(cli("convert", "assemblyhands", root, tmp_path / "b", "--workers", "1"),
                     "outside the folder")


def test_2_every_reader_of_a_root_opens_its_files_as_the_paths_rule_says(tmp_path):
    """The one helper under JSON, zips (ARCTIC's, VISOR's) and images: a link out of ROOT is refused wherever it is
    on the way, a link inside ROOT is followed, a file the user named elsewhere is read as it is."""
    from handdata.io.jsonfiles import read_json
    from handdata.io.media import ZipArchive, load_images
    from handdata.core.options import ImageMode
    import zipfile

    root, elsewhere = tmp_path / "root", tmp_path / "elsewhere"
    (root / "inside").mkdir(parents=True)
    elsewhere.mkdir()
    (elsewhere / "a.json").write_text('{"a": 1}')
    with zipfile.ZipFile(elsewhere / "s.zip", "w") as archive:
        archive.writestr("0/00010.jpg", b"x")
    (root / "inside" / "real.json").write_text('{"b": 2}')
    (root / "link.json").symlink_to(elsewhere / "a.json")
    (root / "s.zip").symlink_to(elsewhere / "s.zip")
    (root / "folder").symlink_to(elsewhere)
    (root / "near.json").symlink_to(root / "inside" / "real.json")
    with paths.confined(root):
        for path in (root / "link.json", root / "folder" / "a.json"):
            with pytest.raises(HanddataError, match=f"resolves to {elsewhere / 'a.json'}, outside the folder {root}"):
                read_json(path)
        with pytest.raises(HanddataError, match="outside the folder"):
            ZipArchive(root / "s.zip", by_path=True)
        loaded = load_images([(root / "folder" / "s.zip", "s.zip")], ImageMode.embed)
        assert not loaded.ok[0] and "outside the folder" in str(loaded.errors[0])
        assert read_json(root / "near.json") == {"b": 2}  # a link that stays inside ROOT
        assert read_json(elsewhere / "a.json") == {"a": 1}  # a file named outside ROOT (an option's)


def test_4_a_layer_named_as_a_path_never_leaves_out(demo_dir, tmp_path, cli):
    h2o = _copy(demo_dir, tmp_path, "h2o")
    victim = tmp_path / "victim"
    victim.mkdir()  # empty: what clear() once removed with rmdir

    def path_as_name(manifest):
        manifest["layers"] = {"../../victim": {"schema": "labels", "schema_version": 4, "shards": []}}

    _edit_manifest(h2o, path_as_name)
    source = json.loads((h2o / "manifest.json").read_text())["source"]
    _one_line_exit_2(cli("convert", "h2o", source["root"], h2o, "--split", source["options"]["split"],
                         "--overwrite"), "manifest.json: layer '../../victim': a layer name is lowercase")
    assert victim.is_dir() and (h2o / "shards").is_dir()


def test_5_preview_never_replaces_a_json_it_did_not_write(demo_dir, tmp_path, cli):
    h2o = _copy(demo_dir, tmp_path, "h2o")
    before = _tree(h2o)
    _one_line_exit_2(cli("preview", h2o, "--out", h2o / "manifest.png"),
                     f"{h2o / 'manifest.json'}: exists and is not an earlier preview's tile list: not replaced")
    assert _tree(h2o) == before
    earlier = tmp_path / "sheet.json"  # what a preview wrote before tile lists had a format: replaced
    earlier.write_text(json.dumps({"dataset": "x", "layers": [], "tiles": []}))
    assert cli("preview", h2o, "--out", tmp_path / "sheet.png", "--n", "2").exit_code == 0
    listing = json.loads(earlier.read_text())
    assert listing["format"] == "handdata-preview-tiles" and len(listing["tiles"]) == 2


def test_6_audit_reports_go_only_to_a_new_empty_or_earlier_report_folder(demo_dir, tmp_path, cli):
    h2o = _copy(demo_dir, tmp_path, "h2o")
    before = _tree(h2o)
    _one_line_exit_2(cli("audit", h2o, "--report", h2o / "shards"), "shards: is not empty and not an earlier audit "
                     "report (holds subject3_k2_0-00000.parquet")
    _one_line_exit_2(cli("audit", h2o, "--report", h2o, "--no-layer"), "not an earlier audit report")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.html").write_text("mine")
    _one_line_exit_2(cli("epichands", "audit", h2o, "--report", mine), "mine: is not empty and not an earlier")
    assert _tree(h2o) == before and (mine / "report.html").read_text() == "mine"
    report = tmp_path / "report"  # an earlier report (as written before summaries had a format) is replaced
    report.mkdir()
    for name in ("flags.parquet", "report.html"):
        (report / name).write_text("old")
    (report / "summary.json").write_text(json.dumps({"dataset": "x", "hands": 1, "hands_flagged": 0, "checks": {}}))
    result = cli("audit", h2o, "--report", report, "--no-layer")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in report.iterdir()) == ["flags.parquet", "report.html", "summary.json"]
    assert pq.read_table(report / "flags.parquet").column_names[0] == "sample_id"
    assert json.loads((report / "summary.json").read_text())["format"] == "handdata-audit-report"


def test_7_validate_source_never_follows_a_linked_folder_out_of_root(demo_dir, tmp_path, cli):
    h2o = _copy(demo_dir, tmp_path, "h2o")
    root = _copy(demo_dir, tmp_path, "raw/h2o")
    take = root / "subject3_ego" / "k2"
    outside = tmp_path / "outside_k2"
    shutil.move(take, outside)
    for text in outside.rglob("*.txt"):  # if these were read, they would be "content changed"
        text.write_text(text.read_text() + " ")
    take.symlink_to(outside)
    result = cli("validate", h2o, "--source", root)
    assert result.exit_code == 1, result.output
    lines = [line for line in result.stderr.splitlines() if "subject3_ego/k2/" in line]
    assert lines and all("outside the folder" in line and "changed" not in line for line in lines), lines


# ------------------------------------------------------------------------------------------ bounded work


def _nested(depth: int, leaf: bytes = b"1") -> bytes:
    return b"[" * depth + leaf + b"]" * depth


def _reference_bounds(text: bytes) -> bool:
    """Within MAX_DEPTH and MAX_DIGITS, by a plain walk over a valid JSON text (strings and escapes skipped)."""
    depth = deepest = run = longest = 0
    in_string = escaped = False
    for byte in text:
        char = chr(byte)
        if in_string:
            escaped, in_string = (False, True) if escaped else (char == "\\", char != '"')
            continue
        run = run + 1 if char.isdigit() else 0
        longest = max(longest, run)
        in_string = char == '"'
        depth += (char in "[{") - (char in "]}")
        deepest = max(deepest, depth)
    return deepest <= MAX_DEPTH and longest <= MAX_DIGITS


strings = st.text(alphabet=st.sampled_from(list('[]{}"\\0123456789a')), max_size=12)
json_values = st.recursive(st.one_of(st.integers(-10**30, 10**30), strings, st.none()),
                           lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                   st.dictionaries(strings, inner, max_size=3)), max_leaves=12)


@settings(max_examples=80, deadline=None)
@given(value=json_values, depth=st.integers(0, MAX_DEPTH + 2), digits=st.sampled_from([0, MAX_DIGITS, MAX_DIGITS + 1]),
       piece=st.sampled_from([1, 3, 17, 256, 1 << 20]))
def test_8_bounds_agree_with_a_plain_walk_in_any_pieces(value, depth, digits, piece):
    text = b"[" * depth + json.dumps(value).encode() + (b", " + b"7" * digits if digits else b"") + b"]" * depth
    piece = max(piece, 64) if digits else piece  # one-byte pieces of a 4,300-digit run: slow, and no other path
    bounds = Bounds("x.json")
    try:
        for start in range(0, len(text), piece):
            bounds.feed(text[start : start + piece])
        within = True
    except HanddataError:
        within = False
    assert within == _reference_bounds(text)


def test_8_10_deep_json_and_long_numbers_are_one_line_wherever_json_is_read(demo_dir, tmp_path, cli):
    deep = b'{"videos": [' + _nested(20000) + b"]}"
    long_number = b'{"videos": [' + b"1" * (MAX_DIGITS + 1) + b"]}"
    for content, reason in ((deep, "nested more than 256 levels deep"), (long_number, "number of more than 4300 digits")):
        (tmp_path / "x.json").write_bytes(content)
        with streaming(tmp_path / "x.json") as f:  # ijson never sees it (it crashed on the long number)
            with pytest.raises(HanddataError, match=f"x.json: JSON {reason}"):
                list(ijson.items(f, "videos.item"))
        with pytest.raises(HanddataError, match=reason):
            parse(content, "x.json")
    # the readers of the issue: streamed (HInt's --ego4d-metadata, AssemblyHands' annotations), whole (HOT3D's
    # clip_splits.json, Hands23's result.json, verify lists, manifest.json)
    hint_metadata = tmp_path / "ego4d.json"
    hint_metadata.write_bytes(deep)
    _one_line_exit_2(cli("convert", "hint", demo_dir / "raw/hint", tmp_path / "h", "--folders", "all",
                         "--ego4d-metadata", hint_metadata), "ego4d.json: JSON nested more than 256")
    assembly = _copy(demo_dir, tmp_path, "raw/assemblyhands")
    (assembly / "annotations/train/assemblyhands_train_ego_data_v1-1.json").write_bytes(deep)
    _one_line_exit_2(cli("convert", "assemblyhands", assembly, tmp_path / "a"), "ego_data_v1-1.json: JSON nested")
    hot3d = tmp_path / "hot3d"
    shutil.copytree(demo_dir / "raw/hot3d", hot3d, symlinks=True)
    (hot3d / "clip_splits.json").write_bytes(b'{"train": [' + b"9" * 5000 + b"]}")
    _one_line_exit_2(cli("convert", "hot3d", hot3d, tmp_path / "o"), "clip_splits.json: JSON number of more than")
    hint = _copy(demo_dir, tmp_path, "raw/hint")  # a HInt annotation under --on-error skip: that frame skipped
    annotation = sorted(hint.glob("TEST_epick_img/*.json"))[0]
    annotation.write_bytes(b"[" + b"1" * 5000 + b"]")
    result = cli("convert", "hint", hint, tmp_path / "hi", "--source", "epick", "--on-error", "skip", "--workers", "1")
    assert result.exit_code == 1, result.output
    assert f"{annotation}: JSON number of more than {MAX_DIGITS} digits: refused" in result.output
    detections = tmp_path / "result.json"
    detections.write_bytes(b'{"images": [{"hand_id": ' + b"1" * 5000 + b"}]}")
    _one_line_exit_2(cli("label", "hands23", demo_dir / "visor", "--detections", detections), "result.json: JSON number")
    (tmp_path / "checksum.json").write_bytes(deep)
    _one_line_exit_2(cli("verify", "arctic", tmp_path, "--checksums", tmp_path / "checksum.json"), "checksum.json")
    h2o = _copy(demo_dir, tmp_path, "h2o")
    (h2o / "manifest.json").write_bytes(b'{"format": "handdata", "x": ' + _nested(20000) + b"}")
    for args in (("info", h2o), ("validate", h2o), ("export-images", h2o, tmp_path / "e")):
        _one_line_exit_2(cli(*args), "manifest.json: JSON nested more than 256 levels deep")


def test_9_fifos_and_devices_are_never_opened(demo_dir, tmp_path, cli, no_hang):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    downloads = tmp_path / "downloads"
    (downloads / "data").mkdir(parents=True)
    os.mkfifo(downloads / "data" / "meta.zip")
    listing = tmp_path / "checksum.json"
    listing.write_text(json.dumps({"/data/meta.zip": "a" * 64}))
    result = cli("verify", "arctic", downloads, "--checksums", listing)
    assert result.exit_code == 1 and "refused: data/meta.zip (is not a regular file" in result.output, result.output
    _one_line_exit_2(cli("verify", "arctic", downloads, "--checksums", fifo), "fifo: is not a regular file")
    h2o = _copy(demo_dir, tmp_path, "h2o")
    shard = h2o / json.loads((h2o / "manifest.json").read_text())["shards"][0]["path"]
    shard.unlink()
    os.mkfifo(shard)
    _one_line_exit_2(cli("eval", h2o, demo_dir / "eval/h2o_mean_hand.parquet"), f"{shard.name}: is not a regular")
    _one_line_exit_2(cli("export-images", h2o, tmp_path / "e"), f"{shard.name}: is not a regular")
    (h2o / "manifest.json").unlink()
    os.mkfifo(h2o / "manifest.json")
    _one_line_exit_2(cli("info", h2o), "manifest.json: is not a regular file")
    hint = _copy(demo_dir, tmp_path, "raw/hint")
    annotation = sorted(hint.glob("TEST_epick_img/*.json"))[0]
    annotation.unlink()
    os.mkfifo(annotation)
    image = sorted(hint.glob("TEST_newdays_img/*.jpg"))[0]
    image.unlink()
    os.mkfifo(image)
    result = cli("convert", "hint", hint, tmp_path / "h", "--folders", "img", "--on-error", "skip", "--workers", "1",
                 "--ego4d-metadata", demo_dir / "raw/ego4d/ego4d.json")
    assert result.exit_code == 1, result.output
    for path in (annotation, image):
        assert f"{path}: is not a regular file (a FIFO, a socket or a device): not read" in result.output
    dev = _copy(demo_dir, tmp_path / "dev", "h2o")
    _edit_manifest(dev, lambda m: m["provenance"]["discovery"]["files"].update(
        {"dev/zero": {"size": 0, "mtime_ns": 0, "sha256": "0" * 64}}))
    result = cli("validate", dev, "--source", "/")
    assert result.exit_code == 1 and "/dev/zero: is not a regular file" in result.stderr, result.output


def test_11_manifest_claims_never_size_or_index_anything(demo_dir, tmp_path, cli):
    predictions = demo_dir / "eval/h2o_mean_hand.parquet"
    other_schema = next((demo_dir / "visor/labels/hands23").glob("*.parquet"))
    cases = [
        (lambda m: m["shards"][0].update(rows=1 << 47), "rows, manifest says 140737488355328: not the file"),
        (lambda m: m["shards"][0].update(rows=m["shards"][0]["rows"] + 5), "rows, manifest says"),
        (lambda m: m["shards"][0].update(row_groups=[1, m["shards"][0]["rows"] - 1]), "row groups of"),
        (lambda m: m.update(units={}), "manifest.json: units: expected a list"),
        (lambda m: m.update(provenance=[]), "manifest.json: provenance: expected an object"),
        (lambda m: m.update(layers={"x": 5}), "manifest.json: layers.x: expected an object, got 5"),
    ]
    for k, (change, needle) in enumerate(cases):
        folder = _copy(demo_dir, tmp_path / str(k), "h2o")
        _edit_manifest(folder, change)
        for args in (("eval", folder, predictions), ("preview", folder, "--out", tmp_path / f"{k}.png")):
            _one_line_exit_2(cli(*args), needle)
        if "manifest.json" in needle:
            for args in (("info", folder), ("validate", folder, "--source", demo_dir / "raw/h2o")):
                _one_line_exit_2(cli(*args), needle)
        else:
            with pytest.raises(HanddataError, match=needle):
                handdata.open(folder)[0]
    folder = _copy(demo_dir, tmp_path / "schema", "h2o")
    shard = folder / json.loads((folder / "manifest.json").read_text())["shards"][0]["path"]
    shutil.copy(other_schema, shard)
    for args in (("eval", folder, predictions), ("export-images", folder, tmp_path / "e"),
                 ("preview", folder, "--out", tmp_path / "s.png")):
        _one_line_exit_2(cli(*args), f"{shard.name}: schema differs from frame v4 in dataset, split, sequence, camera "
                                     "and ")


@pytest.fixture
def full_disk(tmp_path, monkeypatch):
    """A folder whose file system is full: every file synced there fails with ENOSPC, as on a full disk (where the
    write or the sync fails, the same path in handdata.io.atomic)."""
    disk = tmp_path / "full"
    disk.mkdir()
    sync = os.fsync

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").startswith(f"{disk}/"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return sync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return disk


def test_12_a_full_disk_is_one_line_and_leaves_nothing(demo_dir, tmp_path, cli, full_disk):
    h2o = _copy(demo_dir, tmp_path, "h2o")
    before = _tree(h2o)
    nothing_written = "cannot write (No space left on device): nothing was replaced"
    runs = [("audit", h2o, "--report", full_disk / "report" / "h2o"),
            ("eval", h2o, demo_dir / "eval/h2o_mean_hand.parquet", "--json", full_disk / "r.json"),
            ("submit", "egoexo4d", demo_dir / "egoexo4d", demo_dir / "eval/egoexo4d_mean_hand.parquet", "--out",
             full_disk / "s.json"),
            ("preview", h2o, "--out", full_disk / "p.png", "--n", "2"),
            ("overlap", h2o, "--against", demo_dir / "egoexo4d", "--out", full_disk / "o.parquet", "--workers", "1"),
            ("epichands", "audit", h2o, "--report", full_disk / "e")]
    for args in runs:
        _one_line_exit_2(cli(*args), str(full_disk), nothing_written)
        assert not list(full_disk.iterdir()), args  # no partial file, no folder made for it
    assert _tree(h2o) == before  # the audit layer was not written either
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for args in (("audit", h2o, "--report", a_file / "r"), ("preview", h2o, "--out", a_file / "p.png"),
                 ("overlap", h2o, "--against", demo_dir / "egoexo4d", "--out", a_file / "o.parquet")):
        _one_line_exit_2(cli(*args), f"{a_file}: is a file, not a folder")
    assert a_file.read_text() == "x"
