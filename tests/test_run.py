"""The runner: determinism, resume after a kill, the lock, options checks, shard sizing, image modes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

import handdata
from handdata.converters.arctic import Options
from handdata.io.errors import HanddataError
from handdata.dataset.outdir import OutputLock
from handdata.converters import convert
from handdata.dataset.shards import iter_batches
from handdata.dataset.manifest import read_manifest
from handdata.quality.validate import validate


def shard_bytes(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.parquet"))}


@pytest.fixture(scope="module")
def reference(arctic_sample, tmp_path_factory):
    """An uninterrupted p1 run (two units, 48 rows each) with small row groups."""
    out = tmp_path_factory.mktemp("reference") / "out"
    convert("arctic", arctic_sample.root, out, Options(protocol="p1"), workers=1, row_group_bytes=1)
    return out


def test_same_inputs_give_byte_identical_shards(arctic_sample, reference, tmp_path):
    out = tmp_path / "again"
    convert("arctic", arctic_sample.root, out, Options(protocol="p1"), workers=2, row_group_bytes=1)
    assert shard_bytes(out) == shard_bytes(reference) and len(shard_bytes(out)) == 2
    assert read_manifest(out) == read_manifest(reference)
    assert not (out / "_work").exists()


KILLER = textwrap.dedent("""
    import os, sys
    from handdata.converters import arctic
    from handdata.execution import convert as run
    real_assemble = run.assemble

    def dying(frames, ctx):  # dies abruptly inside the second unit, after writing part of it
        for batch in real_assemble(frames, ctx):
            for i in range(batch.num_rows):
                yield batch.slice(i, 1)
                if frames.sequence == "s01/laptop_use_02" and i == 2:
                    os._exit(137)

    run.assemble = dying
    run.convert(arctic, sys.argv[1], sys.argv[2], arctic.Options(protocol="p1"), workers=1, row_group_bytes=1)
""")


def test_a_killed_run_resumes_to_identical_shards(arctic_sample, reference, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.run([sys.executable, "-c", KILLER, str(arctic_sample.root), str(out)], capture_output=True)
    assert proc.returncode == 137, proc.stderr.decode()
    # Nothing half-written is visible: one finished unit in shards/, the partial file only under _work/.
    assert sorted(p.name for p in (out / "shards").iterdir()) == ["s01_box_grab_01_p1-00000.parquet"]
    assert list((out / "_work" / "tmp").iterdir())  # the dead unit's partial file
    assert not (out / "manifest.json").exists()
    summary = convert("arctic", arctic_sample.root, out, Options(protocol="p1"), workers=1, row_group_bytes=1)
    assert (summary.converted, summary.resumed) == (1, 1)
    assert shard_bytes(out) == shard_bytes(reference)
    assert read_manifest(out) == read_manifest(reference)


@pytest.mark.slow
def test_sigkill_of_the_cli_then_rerun(arctic_sample, tmp_path):
    def command(out: Path) -> list[str]:
        return [sys.executable, "-m", "handdata.cli", "convert", "arctic", str(arctic_sample.root), str(out),
                "--protocol", "p1", "--workers", "2"]

    uninterrupted = subprocess.run(command(tmp_path / "whole"), capture_output=True, text=True)
    assert uninterrupted.returncode == 0, uninterrupted.stderr
    out = tmp_path / "sigkill"
    proc = subprocess.Popen(command(out), start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        if any((out / "_work" / "tmp").glob("*")) or any((out / "_work" / "units").glob("*.json")):
            break
        time.sleep(0.002)
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its pool workers, mid-run
    proc.wait()
    assert proc.returncode == -signal.SIGKILL and not (out / "manifest.json").exists()  # the kill landed mid-run
    assert (out / "_work").is_dir()
    for path in (out / "shards").glob("*.parquet"):  # whatever is visible is a whole file
        assert pq.ParquetFile(path).metadata.num_rows == 48
    rerun = subprocess.run(command(out), capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert shard_bytes(out) == shard_bytes(tmp_path / "whole")
    assert read_manifest(out)["shards"] == read_manifest(tmp_path / "whole")["shards"]


def test_a_finished_run_is_not_redone(arctic_sample, reference, tmp_path):
    out = tmp_path / "twice"
    convert("arctic", arctic_sample.root, out, workers=1)
    before = shard_bytes(out)
    summary = convert("arctic", arctic_sample.root, out, workers=1)
    assert (summary.converted, summary.resumed) == (0, 2) and shard_bytes(out) == before


def test_a_second_writer_is_refused(arctic_sample, tmp_path, cli):
    out = tmp_path / "locked"
    out.mkdir()
    with OutputLock(out):
        result = cli("convert", "arctic", arctic_sample.root, out)
    assert result.exit_code == 2 and "another handdata run (pid" in result.stderr
    assert cli("convert", "arctic", arctic_sample.root, out).exit_code == 0  # released with its holder


def test_other_options_are_refused_until_overwrite(arctic_sample, tmp_path, cli):
    out = tmp_path / "out"
    assert cli("convert", "arctic", arctic_sample.root, out, "--workers", "1").exit_code == 0
    result = cli("convert", "arctic", arctic_sample.root, out, "--protocol", "p1")
    assert result.exit_code == 2 and "protocol: 'p2' there, 'p1' now" in result.stderr
    result = cli("convert", "arctic", arctic_sample.root, out, "--protocol", "p1", "--overwrite")
    assert result.exit_code == 0
    manifest = read_manifest(out)
    assert manifest["source"]["options"]["protocol"] == "p1" and manifest["counts"]["frames"] == 96
    assert len(list((out / "shards").iterdir())) == 2  # the p2 shards are gone


def test_a_foreign_folder_is_not_touched(arctic_sample, tmp_path, cli):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    for extra in ([], ["--overwrite"]):
        result = cli("convert", "arctic", arctic_sample.root, out, *extra)
        assert result.exit_code == 2 and "not empty and not a handdata dataset" in result.stderr
    assert (out / "notes.txt").read_text() == "keep me"


def test_row_groups_and_files_are_sized_in_bytes(arctic_sample, tmp_path):
    out = tmp_path / "small"
    convert("arctic", arctic_sample.root, out, Options(protocol="p1"), workers=1,
            row_group_bytes=200_000, file_bytes=600_000)
    manifest = read_manifest(out)
    names = [Path(s["path"]).name for s in manifest["shards"]]
    assert "s01_box_grab_01_p1-00001.parquet" in names  # a unit rolled over into a second file
    for shard in manifest["shards"]:
        parquet = pq.ParquetFile(out / shard["path"])
        assert parquet.metadata.num_rows == shard["rows"] and (out / shard["path"]).stat().st_size == shard["bytes"]
        if shard["bytes"] > 600_000:
            assert parquet.num_row_groups > 1
        column = parquet.metadata.row_group(0).column(parquet.schema_arrow.get_field_index("image"))
        assert column.compression == "UNCOMPRESSED" and not column.is_stats_set  # image bytes as they are
    assert sum(s["rows"] for s in manifest["shards"]) == 96
    ids = [i for b in iter_batches(out, columns=["sample_id"]) for i in b.column(0).to_pylist()]
    assert len(ids) == len(set(ids)) == 96
    assert validate(out, workers=1).ok


def test_reference_images(arctic_sample, tmp_path, cli):
    out = tmp_path / "ref"
    assert cli("convert", "arctic", arctic_sample.root, out, "--images", "reference").exit_code == 0
    table = pq.read_table(sorted((out / "shards").iterdir())[0])
    image = table.column("image")[0].as_py()
    assert image["bytes"] is None and (arctic_sample.root / image["path"]).is_file()
    assert table.column("image_width")[0].as_py() == 840
    assert validate(out, workers=1).ok  # reads the referenced files from the source root


def test_limit_and_unknown_executor(arctic_sample, tmp_path, cli, monkeypatch):
    result = cli("convert", "arctic", arctic_sample.root, tmp_path / "one", "--limit", "1")
    assert result.exit_code == 0 and json.loads((tmp_path / "one" / "manifest.json").read_text())["counts"]["frames"] == 6
    result = cli("convert", "arctic", arctic_sample.root, tmp_path / "dask", "--executor", "dask")
    flat = " ".join(result.stderr.replace("│", " ").split())  # typer's usage box, unwrapped
    assert result.exit_code == 2 and "'dask' is not one of 'local', 'ray'" in flat
    with pytest.raises(HanddataError, match="--executor: 'dask' is not one of local, ray"):
        handdata.convert("arctic", arctic_sample.root, tmp_path / "dask", executor="dask")
    monkeypatch.setitem(sys.modules, "ray", None)  # the extra not installed: import ray raises ImportError
    result = cli("convert", "arctic", arctic_sample.root, tmp_path / "ray", "--executor", "ray")
    assert result.exit_code == 2 and "pip install 'handdata[ray]'" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "ray").exists()
