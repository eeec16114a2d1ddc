"""OUT on a real S3 endpoint: moto's server on loopback (`moto_server`, started and stopped here), which pyarrow's
S3FileSystem talks to over HTTP (`endpoint_override`, credentials from the environment). A conversion, one killed
midway and resumed, a label layer, all read back through pyarrow's S3 client: the bytes a local run writes.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

import handdata
from handdata.converters import arctic
from handdata.converters import convert
from test_run import KILLER  # a run killed inside its second unit; here its OUT is an s3:// URI

pytest.importorskip("moto")
pafs = pytest.importorskip("pyarrow.fs")
pytestmark = pytest.mark.slow
BUCKET = "handdata-test"


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    """(the URI query that reaches the endpoint, an S3FileSystem on it) with the bucket made."""
    server = shutil.which("moto_server") or str(Path(sys.executable).parent / "moto_server")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = open(tmp_path_factory.mktemp("moto") / "moto.log", "wb")
    proc = subprocess.Popen([server, "-H", "127.0.0.1", "-p", str(port)], stdout=log, stderr=subprocess.STDOUT)
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_EC2_METADATA_DISABLED": "true"}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError("moto_server did not start")
                time.sleep(0.2)
        fs = pafs.S3FileSystem(endpoint_override=f"127.0.0.1:{port}", scheme="http", region="us-east-1",
                               allow_bucket_creation=True)
        fs.create_dir(BUCKET)
        yield f"endpoint_override=127.0.0.1:{port}&scheme=http&region=us-east-1", fs, env
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        log.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _objects(fs, prefix: str) -> dict[str, bytes]:
    infos = fs.get_file_info(pafs.FileSelector(prefix, recursive=True))
    out = {}
    for info in infos:
        if info.type == pafs.FileType.File:
            with fs.open_input_stream(info.path) as f:
                out[info.path[len(prefix) + 1:]] = f.read()
    return out


def _local(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}




def test_convert_kill_resume_and_label_on_s3_are_the_local_bytes(s3, arctic_sample, tmp_path):
    query, fs, env = s3
    local = tmp_path / "local"
    convert("arctic", arctic_sample.root, local, arctic.Options(protocol="p1"), workers=1, row_group_bytes=1)
    uri = f"s3://{BUCKET}/arctic?{query}"
    proc = subprocess.run([sys.executable, "-c", KILLER, str(arctic_sample.root), uri], capture_output=True,
                          env={**os.environ, **env}, timeout=120)
    assert proc.returncode == 137, proc.stderr.decode()
    after_kill = _objects(fs, f"{BUCKET}/arctic")
    assert "manifest.json" not in after_kill and not any(k.endswith(".partial") for k in after_kill)
    summary = convert("arctic", arctic_sample.root, uri, arctic.Options(protocol="p1"), workers=1, row_group_bytes=1)
    assert (summary.converted, summary.resumed) == (1, 1)
    remote = _objects(fs, f"{BUCKET}/arctic")
    assert remote == _local(local)  # shards, manifest and card: the same bytes; no lock, no _work left
    table = handdata.open(local).to_table()
    import pyarrow.parquet as pq

    read_back = pq.read_table(f"{BUCKET}/arctic/shards", filesystem=fs)  # any pyarrow reader takes it as it is
    assert read_back.column("sample_id").to_pylist() == table.column("sample_id").to_pylist()
    again = convert("arctic", arctic_sample.root, uri, arctic.Options(protocol="p1"), workers=1, row_group_bytes=1)
    assert again.converted == 0 and _objects(fs, f"{BUCKET}/arctic") == remote  # nothing to do: nothing changed


def test_a_label_layer_on_s3_and_validate_of_its_download(s3, tmp_path):
    from handdata.labels.hands23 import label_hands23
    from handdata.samples.hands23 import write_hands23_result
    from handdata.samples.visor import write_visor_sample

    query, fs, _ = s3
    root = tmp_path / "visor"
    write_visor_sample(root, videos={"train": ["P01_01"]}, zipped=False)
    local = tmp_path / "local"
    convert("visor", root, local, workers=1)
    uri = f"s3://{BUCKET}/visor?{query}"
    convert("visor", root, uri, workers=1)
    detections = write_hands23_result(local, tmp_path / "det")
    label_hands23(local, detections.result)
    label_hands23(uri, detections.result)
    assert _objects(fs, f"{BUCKET}/visor") == _local(local)
    download = tmp_path / "download"
    pafs.copy_files(f"{BUCKET}/visor", str(download), source_filesystem=fs,
                    destination_filesystem=pafs.LocalFileSystem())
    report = handdata.open(download, layers=["hands23"]).validate(workers=1)
    assert report.ok, report.problems


@pytest.mark.parametrize("prefix", ["safe/../victim", "safe/./victim", "safe//victim", "safe/%2E%2E/victim"])
def test_an_out_uri_with_dot_dot_or_empty_segments_writes_nothing(s3, arctic_sample, cli, prefix):
    """Issue 30 item 3: `s3://bkt/safe/../victim` wrote under the foreign prefix `victim/` (exit 3). Every URI
    whose path has a `..`, `.` or empty segment is refused before anything is written, exit 2 naming it."""
    query, fs, _ = s3
    before = _objects(fs, BUCKET)
    result = cli("convert", "arctic", arctic_sample.root, f"s3://{BUCKET}/{prefix}?{query}", "--workers", "1")
    assert result.exit_code == 2, result.output
    assert "segment" in result.output and prefix.split("/")[0] in result.output
    assert _objects(fs, BUCKET) == before  # neither victim/ nor safe/ got an object


# ------------------------------------------------------------------------- datasets read where they are (S3)

@pytest.fixture(scope="module")
def on_s3(s3, demo_dir):
    """(query, fs, {name: uri}) with the demo's visor (a label layer) and h2o uploaded as they are."""
    query, fs, _ = s3
    uris = {}
    for name in ("visor", "h2o"):
        pafs.copy_files(str(demo_dir / name), f"{BUCKET}/demo/{name}", source_filesystem=pafs.LocalFileSystem(),
                        destination_filesystem=fs)
        uris[name] = f"s3://{BUCKET}/demo/{name}?{query}"
    return query, fs, uris


def test_a_dataset_on_s3_opens_with_the_folders_rows_and_image_bytes(on_s3, demo_dir):
    import numpy as np

    _, _, uris = on_s3
    local = handdata.open(demo_dir / "visor", layers=["hands23"], decode=False)
    remote = handdata.open(uris["visor"], layers=["hands23"], decode=False)
    assert remote._shard_file(0).image_places(0)  # each image by a ranged read of its page
    for i in np.random.default_rng(0).permutation(len(local)):
        a, b = local[int(i)], remote[int(i)]
        for key in a:
            if isinstance(a[key], np.ndarray):
                np.testing.assert_array_equal(a[key], b[key])
            else:
                assert a[key] == b[key], key
    decoded = handdata.open(uris["visor"]).with_format("numpy")[2]["image"]
    np.testing.assert_array_equal(decoded, handdata.open(demo_dir / "visor").with_format("numpy")[2]["image"])


def test_the_streaming_loader_streams_from_s3_as_from_the_folder(on_s3, demo_dir):
    pytest.importorskip("torch")
    import numpy as np

    from handdata.loaders.torch import FrameStream

    _, _, uris = on_s3
    local = list(FrameStream(demo_dir / "h2o", batch_size=4, seed=1, prefetch=4))
    remote = list(FrameStream(uris["h2o"], batch_size=4, seed=1, prefetch=4))
    assert [s["sample_id"] for s in remote] == [s["sample_id"] for s in local]
    for a, b in zip(local, remote):
        np.testing.assert_array_equal(a["image"], b["image"])
        np.testing.assert_array_equal(a["joints_2d"], b["joints_2d"])


def test_info_validate_eval_preview_export_and_overlap_take_an_s3_uri(on_s3, demo_dir, cli, tmp_path):
    import json

    _, _, uris = on_s3
    for name in ("visor", "h2o"):
        local, remote = (json.loads(cli("info", d, "--json").output) for d in (demo_dir / name, uris[name]))
        local.pop("dataset"), remote.pop("dataset")
        assert remote == local
        there, here = cli("validate", uris[name], "--workers", "1"), cli("validate", demo_dir / name, "--workers", "1")
        assert there.exit_code == here.exit_code == 0, there.output
        assert there.output.replace(uris[name], "D") == here.output.replace(str(demo_dir / name), "D")
    predictions = demo_dir / "eval" / "h2o_mean_hand.parquet"
    for where, out in ((uris["h2o"], tmp_path / "remote.json"), (demo_dir / "h2o", tmp_path / "local.json")):
        result = cli("eval", where, predictions, "--protocol", "all", "--json", out)
        assert result.exit_code == 0, result.output
    remote, local = (json.loads(p.read_text()) for p in (tmp_path / "remote.json", tmp_path / "local.json"))
    assert remote["protocols"] == local["protocols"] and remote["dataset"].startswith("s3://")
    for where, out in ((uris["visor"], tmp_path / "r.png"), (demo_dir / "visor", tmp_path / "l.png")):
        assert cli("preview", where, "--out", out, "--n", "4", "--layers", "hands23").exit_code == 0
    assert (tmp_path / "r.png").read_bytes() == (tmp_path / "l.png").read_bytes()
    for where, out in ((uris["visor"], tmp_path / "re"), (demo_dir / "visor", tmp_path / "le")):
        assert cli("export-images", where, out).exit_code == 0
    assert {p.name: p.read_bytes() for p in (tmp_path / "re").iterdir()} == \
        {p.name: p.read_bytes() for p in (tmp_path / "le").iterdir()}
    remote = cli("overlap", uris["visor"], "--against", uris["h2o"], "--workers", "1")
    local = cli("overlap", demo_dir / "visor", "--against", demo_dir / "h2o", "--workers", "1")
    assert remote.exit_code == local.exit_code and remote.output.splitlines()[-1] == local.output.splitlines()[-1]
