"""`--executor ray`: on a local Ray (2 CPUs, shared by this module) the shards are the local executor's bytes,
also after a run killed midway and resumed; OUT as a file system URI; extracts shipped to the tasks."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

from handdata.dataset import store as store_module
from handdata.converters import arctic, assemblyhands
from handdata.io.errors import HanddataError
from handdata.converters import convert
from handdata.samples.assemblyhands import write_assemblyhands_sample
from handdata.dataset.manifest import read_manifest

ray = pytest.importorskip("ray")  # the [ray] extra; CI installs it (the README's test command)
# a Ray cluster per module (seconds to start): CI runs it, the quick suite leaves it out; no other Ray meanwhile
pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("ray_alone")]


@pytest.fixture(scope="module")
def cluster():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)  # a new local instance
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def shard_bytes(out) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "shards").glob("*.parquet"))}


@pytest.fixture(scope="module")
def local_reference(arctic_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "out"
    convert("arctic", arctic_sample.root, out, arctic.Options(protocol="p1"), workers=2, row_group_bytes=1)
    return out


@pytest.mark.parametrize("in_place", [True, False], ids=["head-node", "other-node"])
def test_ray_output_is_the_local_executors(cluster, arctic_sample, local_reference, tmp_path, monkeypatch, in_place):
    """On the head's node a task writes into the head's folder; elsewhere its files come back as bytes."""
    from handdata.execution import cluster as cluster_module

    monkeypatch.setattr(cluster_module, "WRITE_IN_PLACE_ON_HEAD_NODE", in_place)
    summary = convert("arctic", arctic_sample.root, tmp_path / "ray", arctic.Options(protocol="p1"), executor="ray",
                      row_group_bytes=1)
    assert summary.converted == 2 and len(shard_bytes(tmp_path / "ray")) == 2
    assert shard_bytes(tmp_path / "ray") == shard_bytes(local_reference)
    assert read_manifest(tmp_path / "ray") == read_manifest(local_reference)
    assert not (tmp_path / "ray" / "_work").exists()


KILLED_DRIVER = textwrap.dedent("""
    import os, sys
    import ray
    from handdata.execution import convert as run
    from handdata.converters import arctic
    real_place = run.place_shards
    placed = []

    def place_then_die(store, shards):  # the head dies as the second unit's result comes back
        if placed:
            os._exit(137)
        placed.append(shards)
        real_place(store, shards)

    run.place_shards = place_then_die
    ray.init(address=sys.argv[3], log_to_driver=False)
    run.convert(arctic, sys.argv[1], sys.argv[2], arctic.Options(protocol="p1"), executor="ray", row_group_bytes=1)
""")


@pytest.mark.slow
def test_a_killed_ray_run_resumes_to_identical_shards(cluster, arctic_sample, local_reference, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.run([sys.executable, "-c", KILLED_DRIVER, str(arctic_sample.root), str(out), cluster],
                          capture_output=True, timeout=300)
    assert proc.returncode == 137, proc.stderr.decode()[-2000:]
    assert len(list((out / "shards").glob("*.parquet"))) == 1 and not (out / "manifest.json").exists()
    summary = convert("arctic", arctic_sample.root, out, arctic.Options(protocol="p1"), executor="ray",
                      row_group_bytes=1)
    assert (summary.converted, summary.resumed) == (1, 1)
    assert shard_bytes(out) == shard_bytes(local_reference)
    assert read_manifest(out) == read_manifest(local_reference)


def test_out_as_a_file_uri(cluster, arctic_sample, local_reference, tmp_path):
    summary = convert("arctic", f"file://{arctic_sample.root}", f"file://{tmp_path / 'uri'}",
                      arctic.Options(protocol="p1"), executor="ray", row_group_bytes=1)
    assert summary.out == tmp_path / "uri" and shard_bytes(tmp_path / "uri") == shard_bytes(local_reference)


def test_out_on_another_file_system_with_a_stale_lock(cluster, object_store, arctic_sample, local_reference, tmp_path):
    out = tmp_path / "bucket" / "out"
    out.joinpath("_work").mkdir(parents=True)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    host = __import__("socket").gethostname()
    (out / "_work" / "lock").write_text(f'{{"host": "{host}", "pid": {int(dead.stdout)}}}')  # a killed run's lock
    summary = convert("arctic", arctic_sample.root, f"test://{out}", arctic.Options(protocol="p1"), executor="ray",
                      row_group_bytes=1)
    assert summary.out == f"test://{out}" and shard_bytes(out) == shard_bytes(local_reference)
    assert read_manifest(out) == read_manifest(local_reference) and not (out / "_work").exists()
    assert not list(out.rglob("*.partial"))
    again = convert("arctic", arctic_sample.root, f"test://{out}", arctic.Options(protocol="p1"), workers=1,
                    row_group_bytes=1)  # the local executor into the same remote OUT: nothing left to do
    assert (again.converted, again.resumed) == (0, 2)
    (out / "_work").mkdir()
    (out / "_work" / "lock").write_text('{"host": "another-node", "pid": 1}')
    with pytest.raises(HanddataError, match="another handdata run .*another-node"):
        convert("arctic", arctic_sample.root, f"test://{out}", arctic.Options(protocol="p1"), workers=1)


def test_discovery_extracts_travel_with_the_tasks(cluster, tmp_path):
    """AssemblyHands units read per-unit extracts written at discovery: the tasks get them in their arguments."""
    sample = write_assemblyhands_sample(tmp_path / "ah")
    convert("assemblyhands", sample.root, tmp_path / "local", assemblyhands.Options(), workers=1)
    convert("assemblyhands", sample.root, tmp_path / "ray", assemblyhands.Options(), executor="ray")
    assert shard_bytes(tmp_path / "ray") == shard_bytes(tmp_path / "local") != {}


def test_a_root_uri_must_be_a_mounted_folder():
    with pytest.raises(HanddataError, match="every worker can read"):
        store_module.local_root("mock:///arctic_data/data")
    assert store_module.local_root("file:///tmp/x") == store_module.Path("/tmp/x")
    assert os.fspath(store_module.local_root("/tmp/y")) == "/tmp/y"


@pytest.mark.slow
def test_a_killed_cli_run_leaves_no_ray_process_and_resumes(arctic_sample, tmp_path):
    """Without --ray-address the run starts its own Ray head (handdata.execution.raykeeper): a kill -9 of the run takes
    every process of that Ray with it; the rerun resumes."""
    import signal
    import time

    out = tmp_path / "cli"
    command = [sys.executable, "-m", "handdata.cli", "convert", "arctic", str(arctic_sample.root), str(out),
               "--protocol", "p1", "--executor", "ray"]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    keeper = f"handdata.execution.raykeeper {proc.pid}"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if any((out / "_work").glob("scratch")) and subprocess.run(["pgrep", "-f", keeper]).returncode == 0:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 30
    while time.time() < deadline and subprocess.run(["pgrep", "-f", keeper], capture_output=True).returncode == 0:
        time.sleep(0.2)
    assert subprocess.run(["pgrep", "-f", keeper], capture_output=True).returncode == 1  # the keeper and its Ray: gone
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    convert("arctic", arctic_sample.root, tmp_path / "local", arctic.Options(protocol="p1"), workers=2)
    assert shard_bytes(out) == shard_bytes(tmp_path / "local") and len(shard_bytes(out)) == 2
    assert not list(Path(tempfile.gettempdir()).glob("handdata-ray-*"))  # the heads' folders went with them


def test_ship_and_land_carry_scratch_files_only(tmp_path):
    from dataclasses import dataclass

    from handdata.execution.cluster import _Shipped, land, ship

    @dataclass(frozen=True)
    class Payload:
        root: Path
        extract: Path
        parts: tuple

    scratch = tmp_path / "scratch"
    scratch.mkdir()
    (scratch / "a.npz").write_bytes(b"A" * 10)
    (scratch / "b.npz").write_bytes(b"B")
    payload = Payload(tmp_path / "root", scratch / "a.npz", (scratch / "b.npz", 3))
    shipped, files = ship(payload, scratch)
    assert files == {"a.npz": b"A" * 10, "b.npz": b"B"}
    assert shipped.root == tmp_path / "root" and isinstance(shipped.extract, _Shipped)
    assert isinstance(shipped.parts[0], _Shipped) and shipped.parts[1] == 3
    landed = land(shipped, files, tmp_path / "elsewhere")
    assert landed.extract == tmp_path / "elsewhere" / "a.npz" and landed.extract.read_bytes() == b"A" * 10
    assert landed.parts[0].read_bytes() == b"B" and payload.extract == scratch / "a.npz"  # the original untouched


def test_label_stages_on_ray_write_the_local_layers(cluster, tmp_path, monkeypatch):
    import shutil

    from handdata.execution import cluster as cluster_module

    monkeypatch.setattr(cluster_module, "WRITE_IN_PLACE_ON_HEAD_NODE", False)  # the layer files come back as bytes
    from handdata.labels.hands23 import label_hands23
    from handdata.labels.wildhands import label_wildhands
    from handdata.samples.hands23 import write_hands23_result
    from handdata.samples.visor import write_visor_sample
    from handdata.samples.wildhands import write_wildhands_files

    write_visor_sample(tmp_path / "visor", videos={"train": ["P01_01", "P02_03"]}, zipped=False)
    convert("visor", tmp_path / "visor", tmp_path / "a", workers=1)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    detections = write_hands23_result(tmp_path / "a", tmp_path / "det")
    wildhands = write_wildhands_files(tmp_path / "a", tmp_path / "wh")
    for out, executor in ((tmp_path / "a", "local"), (tmp_path / "b", "ray")):
        label_hands23(out, detections.result, executor=executor, workers=2)
        label_wildhands(out, wildhands.grasp, wildhands.masks, executor=executor, workers=2)
    for layer in ("hands23", "wildhands"):
        a = {p.name: p.read_bytes() for p in (tmp_path / "a" / "labels" / layer).glob("*.parquet")}
        b = {p.name: p.read_bytes() for p in (tmp_path / "b" / "labels" / layer).glob("*.parquet")}
        assert a == b and len(a) == 2
    assert read_manifest(tmp_path / "a")["layers"] == read_manifest(tmp_path / "b")["layers"]
    assert read_manifest(tmp_path / "b")["layers"]["wildhands"]["counts"]["right_labels"] > 0


@pytest.mark.slow
def test_ray_address_and_the_environment_variable_run_on_that_cluster(arctic_sample, tmp_path):
    """A real `ray start --head` on a port; `--ray-address` to it, then $RAY_ADDRESS alone: each run is one more
    driver on that cluster (its core-driver log) and starts no Ray head of its own."""
    from handdata.execution.cluster import _LocalHead

    head = _LocalHead()  # `ray start --head --block --port=P --temp-dir=T`, kept by handdata's keeper process
    logs = Path(head.temp)
    try:
        def drivers() -> int:
            return len(list(logs.glob("session_latest/logs/python-core-driver-*")))

        def own_heads() -> set[str]:
            return {p.name for p in Path(tempfile.gettempdir()).glob("handdata-ray-*")} - {logs.name}

        env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
        command = [sys.executable, "-m", "handdata.cli", "--verbose", "convert", "arctic", str(arctic_sample.root)]
        local = subprocess.run(command + [str(tmp_path / "local"), "--workers", "1"], env=env, capture_output=True,
                               text=True, timeout=300)
        assert local.returncode == 0, local.stderr
        runs = [("flag", ["--ray-address", head.address], env),
                ("env", [], dict(env, RAY_ADDRESS=head.address))]
        for name, flags, run_env in runs:
            before, heads = drivers(), own_heads()
            proc = subprocess.run(command + [str(tmp_path / name), "--executor", "ray", *flags], env=run_env,
                                  capture_output=True, text=True, timeout=300)
            assert proc.returncode == 0, proc.stderr
            assert "started a local Ray head" not in proc.stderr and own_heads() == heads, name
            assert drivers() == before + 1, name  # it ran as a driver of this cluster
            assert shard_bytes(tmp_path / name) == shard_bytes(tmp_path / "local")
    finally:
        head.close()
