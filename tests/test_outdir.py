"""The output folder: foreign folders untouched, overwrite deletes only handdata's files, environment failures are
exit 2 and resume, a killed run leaves no process behind, a failed discovery locks no options."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from handdata.dataset import shards
from handdata.converters.arctic import Options
from handdata.io.errors import EnvironmentFailure, HanddataError
from handdata.converters import convert


def tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else b"<dir>" for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize("layout", [
    {"notes.txt": b"keep me"},
    {"shards/x.parquet": b"PAR1 not ours"},  # a stray shard would be adopted by a later run
    {"_work/other.txt": b"someone's scratch"},  # a _work folder that is not ours
    {"manifest.json": b'{"format": "other"}'},
])
@pytest.mark.parametrize("overwrite", [False, True])
def test_a_folder_that_is_not_ours_is_never_changed(arctic_sample, tmp_path, cli, layout, overwrite):
    out = tmp_path / "theirs"
    for rel, data in layout.items():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        (out / rel).write_bytes(data)
    before = tree(out)
    result = cli("convert", "arctic", arctic_sample.root, out, *(["--overwrite"] if overwrite else []))
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1
    assert tree(out) == before  # not even a lock file


def test_overwrite_deletes_only_what_the_manifest_lists(arctic_sample, tmp_path):
    out = tmp_path / "out"
    convert("arctic", arctic_sample.root, out, Options(protocol="p1"), workers=1)
    (out / "notes.txt").write_text("mine")
    (out / "labels").mkdir()
    (out / "labels" / "mine.txt").write_text("also mine")
    summary = convert("arctic", arctic_sample.root, out, Options(protocol="p2"), workers=1, overwrite=True)
    assert summary.counts["frames"] == 12
    assert (out / "notes.txt").read_text() == "mine" and (out / "labels" / "mine.txt").read_text() == "also mine"
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["s01_box_grab_01_p2-00000.parquet",
                                                                  "s01_laptop_use_02_p2-00000.parquet"]


def test_a_stray_file_in_a_datasets_shards_is_refused(arctic_sample, tmp_path):
    out = tmp_path / "out"
    convert("arctic", arctic_sample.root, out, workers=1)
    (out / "shards" / "extra.parquet").write_bytes(b"x")
    with pytest.raises(HanddataError, match="holds files the manifest does not list .extra.parquet"):
        convert("arctic", arctic_sample.root, out, workers=1)


def test_a_manifest_listing_paths_outside_is_not_followed(arctic_sample, tmp_path):
    out = tmp_path / "out"
    convert("arctic", arctic_sample.root, out, workers=1)
    victim = tmp_path / "victim.txt"
    victim.write_text("do not delete")
    manifest = json.loads((out / "manifest.json").read_text())
    manifest["shards"].append({**manifest["shards"][0], "path": "../victim.txt"})
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(HanddataError, match="leaves the dataset root"):
        convert("arctic", arctic_sample.root, out, workers=1, overwrite=True)
    assert victim.read_text() == "do not delete"


def test_a_failed_discovery_locks_no_options(arctic_sample, tmp_path):
    """No split files and a wrong --processed: discovery fails; the corrected command then runs in the same OUT."""
    import shutil

    root = tmp_path / "root"
    shutil.copytree(arctic_sample.root, root)
    shutil.rmtree(root / "splits")
    with pytest.raises(HanddataError, match="missing processed sequence"):
        convert("arctic", root, tmp_path / "fresh", Options(processed=tmp_path / "nowhere"), workers=1)
    fixed = convert("arctic", root, tmp_path / "fresh", Options(processed=root / "processed"), workers=1)
    assert fixed.counts["frames"] == 12


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS, errno.EACCES])
def test_a_write_failure_is_exit_2_and_a_rerun_resumes(arctic_sample, tmp_path, monkeypatch, cli, code):
    out = tmp_path / "out"
    real_write = shards._HashingFile.write
    calls = {"n": 0}

    def failing(self, data):  # the second unit's file cannot be written
        if "laptop" in str(self._file.name):
            raise OSError(code, os.strerror(code), str(self._file.name))
        calls["n"] += 1
        return real_write(self, data)

    monkeypatch.setattr(shards._HashingFile, "write", failing)
    result = cli("convert", "arctic", arctic_sample.root, out, "--workers", "1", "--on-error", "skip")
    assert result.exit_code == 2 and os.strerror(code) in result.stderr and "laptop_use_02" in result.stderr
    assert "rerun" not in result.stderr.lower() or "run the same command again to resume" in result.stderr
    with pytest.raises(EnvironmentFailure):
        convert("arctic", arctic_sample.root, tmp_path / "api", workers=1)
    monkeypatch.setattr(shards._HashingFile, "write", real_write)
    summary = convert("arctic", arctic_sample.root, out, workers=1)
    assert (summary.converted, summary.resumed) == (1, 1) and summary.counts["frames"] == 12


def test_out_under_a_file_or_unwritable(arctic_sample, tmp_path, monkeypatch, cli):
    (tmp_path / "file").write_text("x")
    result = cli("convert", "arctic", arctic_sample.root, tmp_path / "file")
    assert result.exit_code == 2 and "is a file, not a folder" in result.stderr
    result = cli("convert", "arctic", arctic_sample.root, tmp_path / "file" / "under")
    assert result.exit_code == 2 and "cannot create the output folder" in result.stderr
    real_open = os.open

    def refusing(path, *args, **kwargs):  # as root every folder is writable: stand in for a read-only one
        if str(path).endswith("_work/lock"):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", refusing)
    result = cli("convert", "arctic", arctic_sample.root, tmp_path / "ro")
    assert result.exit_code == 2 and "cannot write here (Permission denied)" in result.stderr


def _descendants(pid: int) -> set[int]:
    found, frontier = set(), [pid]
    while frontier:
        parent = frontier.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
            frontier += [c for c in children if c not in found]
            found.update(children)
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG) is Linux's")
def test_kill_9_of_the_main_process_leaves_no_process_and_places_nothing(tmp_path):
    from handdata.samples.arctic import write_arctic_sample

    root = tmp_path / "arctic"
    # 8 units of 60 frames: the run is killed while a worker writes its first shard, 7 units still to go
    write_arctic_sample(root, num_frames=80, splits={"train": [f"s01/box_grab_{i:02d}" for i in range(8)], "val": [],
                                                     "test": []}, protocols=("p2",), image_sets=("cropped",))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "handdata.cli", "convert", "arctic", str(root), str(out),
                             "--workers", "2"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline, helpers = time.time() + 60, set()
    while time.time() < deadline and proc.poll() is None:
        helpers |= _descendants(proc.pid)
        if any((out / "_work" / "tmp").glob("*.parquet")):  # a worker is writing
            break
        time.sleep(0.005)
    helpers |= _descendants(proc.pid)
    assert proc.poll() is None and len(helpers) >= 3  # fork server, resource tracker, workers
    os.kill(proc.pid, signal.SIGKILL)  # the main process alone
    proc.wait()
    placed = sorted(p.name for p in (out / "shards").glob("*")) if (out / "shards").exists() else []
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(p) for p in helpers):
        time.sleep(0.05)
    assert not [p for p in helpers if _alive(p)], "helper processes outlived the run"
    assert not (out / "manifest.json").exists()
    time.sleep(0.5)
    assert (sorted(p.name for p in (out / "shards").glob("*")) if (out / "shards").exists() else []) == placed


def test_a_run_that_finished_nothing_leaves_nothing(arctic_copy, tmp_path):
    (arctic_copy / "meta" / "misc.json").write_text("{")
    out = tmp_path / "new" / "out"
    with pytest.raises(HanddataError, match="misc.json: malformed JSON"):
        convert("arctic", arctic_copy, out, workers=1)
    assert not out.exists()
    existing = tmp_path / "existing"
    existing.mkdir()
    with pytest.raises(HanddataError):
        convert("arctic", arctic_copy, existing, workers=1)
    assert existing.is_dir() and not any(existing.iterdir())  # ours to leave, not to delete


def test_a_refused_second_writer_leaves_the_first_ones_work(arctic_sample, tmp_path):
    from handdata.dataset.outdir import OutputLock

    out = tmp_path / "out"
    out.mkdir()
    with OutputLock(out):
        (out / "_work" / "units").mkdir()
        with pytest.raises(HanddataError, match="another handdata run"):
            convert("arctic", arctic_sample.root, out, workers=1)
        assert (out / "_work" / "lock").exists() and (out / "_work" / "units").is_dir()
