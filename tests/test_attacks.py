"""The second attack round (issue 21): each reproduction, from a copy of the demo's folder, as a test.

Outside the folder: manifest paths that leave the dataset, links planted at the names a command writes, OUT
whose own folders are links. Data loss: re-runs of a finished, labelled dataset, --limit on it, output at a
node that is not a file. Bugs: bad inputs that must be exit 2 with one line naming the file.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import stat
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cli_checks import one_line_exit_2 as _one_line_exit_2
import handdata
from handdata.io.errors import HanddataError


@pytest.fixture
def demo(demo_dir, tmp_path) -> Path:
    """A copy of the session's demo folder, free to damage."""
    copy = tmp_path / "demo"
    shutil.copytree(demo_dir, copy, symlinks=True)
    return copy


def _edit_manifest(folder: Path, change) -> None:
    manifest = json.loads((folder / "manifest.json").read_text())
    change(manifest)
    (folder / "manifest.json").write_text(json.dumps(manifest))


# ------------------------------------------------------------------------------------- outside the folder


def test_a_manifest_path_out_of_the_dataset_is_refused_by_every_reader(demo, tmp_path, cli):
    outside = tmp_path / "x.parquet"
    shutil.copy(next((demo / "h2o" / "shards").glob("*.parquet")), outside)  # a readable file out there

    def escape(manifest):
        manifest["shards"][0]["path"] = "../../x.parquet"

    _edit_manifest(demo / "h2o", escape)
    with pytest.raises(HanddataError, match="leaves the dataset root"):
        handdata.open(demo / "h2o")
    _one_line_exit_2(cli("eval", demo / "h2o", demo / "eval" / "h2o_mean_hand.parquet"), "leaves the dataset root")
    _one_line_exit_2(cli("export-images", demo / "h2o", tmp_path / "images"), "leaves the dataset root")
    _one_line_exit_2(cli("overlap", demo / "h2o", "--against", demo / "assemblyhands_val", "--out",
                         tmp_path / "o.parquet"), "leaves the dataset root")
    _one_line_exit_2(cli("label", "hands23", demo / "h2o", "--detections", demo / "raw/hands23/visor/result.json"),
                     "leaves the dataset root")
    # inside as written, outside once resolved: a shard file that is a link out of the folder
    shard = demo / "visor" / handdata.open(demo / "visor").shards[0]["path"]  # the one row 0 is in
    shard.unlink()
    shard.symlink_to(outside)
    with pytest.raises(HanddataError, match="outside the folder"):
        handdata.open(demo / "visor", decode=False)[0]


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_links_planted_at_every_name_a_command_writes_are_never_followed(demo, tmp_path, cli):
    """A link at the output or temporary name, pointing at a file of the user's: the file is never written."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")

    def plant(path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_symlink() or path.exists():
            path.unlink()
        path.symlink_to(victim)

    images = tmp_path / "images"
    for name in ("image_list.txt", "sample_ids.tsv"):
        plant(images / name)
    _one_line_exit_2(cli("export-images", demo / "h2o", images), "not empty")  # links are not an export
    ids = handdata.open(demo / "h2o").to_table(columns=["sample_id"]).column("sample_id").to_pylist()
    from handdata.tools.export import export_names

    shutil.rmtree(images)
    for extension in (".jpg", ".png"):
        plant(images / (export_names(ids)[ids[0]] + extension))
    (images / "sample_ids.tsv").write_text("".join(f"{export_names(ids)[ids[0]]}{e}\t{ids[0]}\n" for e in (".jpg", ".png")))
    result = cli("export-images", demo / "h2o", images)  # an earlier export holding links: they are removed, not followed
    assert result.exit_code == 0 and not any(p.is_symlink() for p in images.iterdir())
    assert victim.read_text() == "precious"
    plant(tmp_path / "report.json")
    _one_line_exit_2(cli("eval", demo / "h2o", demo / "eval" / "h2o_mean_hand.parquet", "--json",
                         tmp_path / "report.json"), "symbolic link")
    plant(tmp_path / "overlap.parquet")
    _one_line_exit_2(cli("overlap", demo / "h2o", "--against", demo / "assemblyhands_val", "--out",
                         tmp_path / "overlap.parquet"), "symbolic link")
    plant(tmp_path / "sub.json")
    _one_line_exit_2(cli("submit", "egoexo4d", demo / "egoexo4d", demo / "eval" / "egoexo4d_mean_hand.parquet",
                         "--out", tmp_path / "sub.json"), "symbolic link")
    for name in ("flags.parquet", "summary.json", "report.html"):
        plant(tmp_path / "audit" / name)
    result = cli("epichands", "audit", demo / "epichands", "--report", tmp_path / "audit")
    _one_line_exit_2(result, "not an earlier audit report")
    plant(demo / "visor" / "README.md")  # the card, rewritten by a label stage
    _one_line_exit_2(cli("label", "hands23", demo / "visor", "--detections", demo / "raw/hands23/visor/result.json"))
    assert victim.read_text() == "precious"


def test_an_out_whose_own_folders_are_links_is_refused(demo, tmp_path, cli):
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(demo / "h2o" / "shards", elsewhere)
    shutil.rmtree(demo / "h2o" / "shards")
    (demo / "h2o" / "shards").symlink_to(elsewhere)
    result = cli("convert", "h2o", demo / "raw" / "h2o", demo / "h2o", "--overwrite")
    _one_line_exit_2(result, "shards", "symbolic link")
    assert sorted(p.name for p in elsewhere.iterdir())  # nothing deleted in the link's target


# ---------------------------------------------------------------------------------------------- data loss


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_rerun_of_a_finished_labelled_dataset_changes_nothing(demo, cli):
    manifest = json.loads((demo / "visor" / "manifest.json").read_text())
    assert manifest["layers"]
    source = manifest["source"]
    before = _tree(demo / "visor")
    result = cli("convert", "visor", source["root"], demo / "visor", "--split", source["options"]["split"])
    assert result.exit_code == 0, result.output
    assert _tree(demo / "visor") == before  # layers, manifest and card as they were
    result = cli("convert", "visor", source["root"], demo / "visor", "--split", source["options"]["split"],
                 "--limit", "1")
    assert result.exit_code == 0, result.output
    assert _tree(demo / "visor") == before
    assert handdata.open(demo / "visor", layers=["hands23"]).validate().ok


def test_output_at_a_node_that_is_not_a_file_is_refused_and_left_alone(demo, tmp_path, cli):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    predictions = demo / "eval" / "h2o_mean_hand.parquet"
    _one_line_exit_2(cli("eval", demo / "h2o", predictions, "--json", fifo), "FIFO")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    _one_line_exit_2(cli("eval", demo / "h2o", predictions, "--json", "/dev/full"), "/dev/full")
    assert stat.S_ISCHR(os.lstat("/dev/full").st_mode)
    _one_line_exit_2(cli("eval", demo / "h2o", predictions, "--json", tmp_path / "missing" / "r.json"), "folder")
    (tmp_path / "a_file").write_text("x")
    _one_line_exit_2(cli("eval", demo / "h2o", predictions, "--json", tmp_path / "a_file" / "r.json"),
                     "a_file: is a file, not a folder")
    _one_line_exit_2(cli("eval", demo / "h2o", predictions, "--json", tmp_path), "folder")


# --------------------------------------------------------------------------------------------------- bugs


def test_damaged_label_inputs_are_one_line_errors(demo, tmp_path, cli):
    masks = tmp_path / "masks.npz"
    with zipfile.ZipFile(masks, "w") as archive:  # a member whose .npy header numpy cannot parse
        archive.writestr("x.npy", b"\x93NUMPY\x01\x00\x20\x00{'descr': '<f4', 'fortran_order': Fa" + b" " * 10 + b"\n")
    grasp = tmp_path / "grasp.pkl"
    grasp.write_bytes(pickle.dumps({"x.jpg": {"right_bbox": None, "left_bbox": None, "right_grasp": None,
                                              "left_grasp": None}}))
    result = cli("label", "wildhands", demo / "visor", "--grasp", grasp, "--masks", masks)
    assert result.exit_code in (0, 2) and "Traceback" not in result.output and "internal error" not in result.output
    from handdata.io.safepickle import SafeNpz

    with pytest.raises(HanddataError, match="damaged member"):
        SafeNpz(masks)["x"]
    name = handdata.open(demo / "visor").to_table(columns=["image"]).column("image")[0].as_py()["path"]
    grasp.write_bytes(pickle.dumps({Path(name).name: {"right_bbox": np.array([100.0, 100, 0, 0]), "left_bbox": None,
                                                      "right_grasp": "Pow-Pris", "left_grasp": None}}))
    _one_line_exit_2(cli("label", "wildhands", demo / "visor", "--grasp", grasp), "x0 <= x1")
    detections = json.loads((demo / "raw/hands23/visor/result.json").read_text())
    detections["images"][0]["predictions"][0]["hand_pred_score"] = "1e300"
    (tmp_path / "result.json").write_text(json.dumps(detections))
    _one_line_exit_2(cli("label", "hands23", demo / "visor", "--detections", tmp_path / "result.json"),
                     "result.json", "<= 1.0")


def test_huge_predictions_are_refused_not_scored(demo, tmp_path, cli):
    table = pq.read_table(demo / "eval" / "h2o_mean_hand.parquet")
    column = table.column("right_joints_3d").to_pylist()
    first = next(i for i, v in enumerate(column) if v is not None)
    column[first] = (np.ones((21, 3)) * 1e308).tolist()
    pq.write_table(table.set_column(table.column_names.index("right_joints_3d"), "right_joints_3d",
                                    pa.array(column, table.column("right_joints_3d").type)), tmp_path / "p.parquet")
    _one_line_exit_2(cli("eval", demo / "h2o", tmp_path / "p.parquet", "--protocol", "all"), "beyond")


def test_a_dataset_that_is_not_a_folder_or_is_damaged_is_one_line(demo, tmp_path, cli):
    _one_line_exit_2(cli("info", demo / "h2o" / "manifest.json"), "manifest.json")
    (demo / "assemblyhands_val" / "manifest.json").write_text("{not json")
    for args in (("eval", demo / "assemblyhands_val", demo / "eval" / "assemblyhands_val_mean_hand.parquet"),
                 ("export-images", demo / "assemblyhands_val", tmp_path / "i"),
                 ("overlap", demo / "assemblyhands_val", "--against", demo / "h2o"),
                 ("label", "hands23", demo / "assemblyhands_val", "--detections",
                  demo / "raw/hands23/visor/result.json"),
                 ("epichands", "audit", demo / "assemblyhands_val", "--report", tmp_path / "r"),
                 ("validate", demo / "assemblyhands_val"), ("info", demo / "assemblyhands_val")):
        _one_line_exit_2(cli(*args), "malformed JSON")
    shard = next((demo / "epichands" / "shards").glob("*.parquet"))
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])  # truncated
    for args in (("eval", demo / "epichands", demo / "eval" / "epichands_mean_hand.parquet"),
                 ("export-images", demo / "epichands", tmp_path / "j"),
                 ("overlap", demo / "epichands", "--against", demo / "h2o"),
                 ("epichands", "audit", demo / "epichands", "--report", tmp_path / "s")):
        _one_line_exit_2(cli(*args), str(shard.name))


def test_two_layers_with_the_same_columns_are_named_not_a_keyerror(demo):
    from handdata.samples.wildhands import write_wildhands_files

    files = write_wildhands_files(demo / "visor", demo / "wh")
    from handdata.labels.wildhands import label_wildhands

    label_wildhands(demo / "visor", files.grasp, files.masks)
    with pytest.raises(HanddataError, match="hands23 and wildhands both have the column"):
        handdata.open(demo / "visor", layers=["hands23", "wildhands"])
    both = handdata.open(demo / "visor", layers=["hands23"])[0], handdata.open(demo / "visor", layers=["wildhands"])[0]
    assert all("right_grasp" in row for row in both)


def test_an_image_smaller_than_its_row_says_is_an_error_not_a_black_crop(demo):
    from handdata.loaders.crops import HandCrops

    crops = HandCrops([demo / "h2o"])
    dataset, row, side = crops.index[0]
    data = handdata.open(demo / "h2o", decode=False)
    small = np.zeros((8, 8, 3), np.uint8)
    import cv2

    ok, encoded = cv2.imencode(".jpg", small)
    crops.datasets[dataset].image_bytes = lambda value: encoded.tobytes()  # the stored image: 8x8
    with pytest.raises(HanddataError, match="8x8.*image_width"):
        crops[0]
    del data


def test_a_loader_state_from_another_dataset_is_refused(demo):
    pytest.importorskip("torch")
    from handdata.loaders.torch import FrameStream

    one = FrameStream([demo / "h2o"], batch_size=2, seed=0)
    other = FrameStream([demo / "assemblyhands_val"], batch_size=2, seed=0)
    with pytest.raises(HanddataError, match="another dataset"):
        other.load_state_dict(one.state_dict(0))
    one.load_state_dict(FrameStream([demo / "h2o"], batch_size=2, seed=0).state_dict(0))  # its own: fine


def test_usage_errors_are_one_line(cli, tmp_path):
    _one_line_exit_2(cli("convert", "h2o", tmp_path, tmp_path / "o", "--executor", "dask"), "dask")
    _one_line_exit_2(cli("nope"), "nope")
    _one_line_exit_2(cli("info"), "dataset")


def test_a_dead_ray_address_is_an_error_in_seconds(demo, tmp_path, cli):
    pytest.importorskip("ray")
    import time

    start = time.monotonic()
    result = cli("convert", "h2o", demo / "raw" / "h2o", tmp_path / "o", "--executor", "ray", "--ray-address",
                 "127.0.0.1:1")
    _one_line_exit_2(result, "127.0.0.1:1")
    result = cli("label", "hands23", demo / "visor", "--detections", demo / "raw/hands23/visor/result.json",
                 "--executor", "ray", "--ray-address", "127.0.0.1:1")
    _one_line_exit_2(result, "127.0.0.1:1")
    assert time.monotonic() - start < 30


def test_a_refused_connection_names_rays_token_file(tmp_path, monkeypatch):
    """Ray 2.60's `ray start` turns token authentication on where ~/.ray/auth_token exists and RAY_AUTH_MODE is
    unset (ray/_private/authentication/authentication_token_setup.py, maybe_enable_token_auth_if_token_available);
    a driver connecting by address is then refused. The error says what to set."""
    from handdata.execution.cluster import _auth_hint

    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("RAY_AUTH_MODE", raising=False)
    assert _auth_hint() == ""
    (tmp_path / ".ray").mkdir()
    (tmp_path / ".ray" / "auth_token").write_text("x" * 64)
    assert "RAY_AUTH_MODE=token" in _auth_hint() and "~/.ray/auth_token" in _auth_hint()
    monkeypatch.setenv("RAY_AUTH_MODE", "token")
    assert _auth_hint() == ""


def test_a_uri_shaped_out_is_never_a_local_folder(demo, tmp_path, cli, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = cli("convert", "h2o", demo / "raw" / "h2o", "nosuchscheme://bucket/x")
    _one_line_exit_2(result, "nosuchscheme://bucket/x")
    assert not (tmp_path / "nosuchscheme:").exists()


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_duplicate_sample_ids_are_refused_by_the_writer(tmp_path):
    from handdata.samples.epichands import write_epichands_sample
    from handdata.converters import epichands
    from handdata.converters import convert

    sample = write_epichands_sample(tmp_path, frames_per_video=3)
    with open(tmp_path / "epic_hands" / "hands_5000.pkl", "rb") as f:
        keypoints = pickle.load(f)
    key = next(iter(keypoints))
    keypoints[f"elsewhere/{key}"] = keypoints[key]  # the same frame, named by another path
    with open(tmp_path / "epic_hands" / "hands_5000.pkl", "wb") as f:
        pickle.dump(keypoints, f)
    with pytest.raises(HanddataError, match="sample_id .* twice"):  # the converter's own check, or the writer's
        convert("epichands", tmp_path / "visor", tmp_path / "out",
                epichands.Options(keypoints=tmp_path / "epic_hands" / "hands_5000.pkl"), workers=1)
    del sample


def test_random_access_over_many_shards_keeps_few_files_open(demo, tmp_path):
    """Under `ulimit -n 64`, every row of a dataset of more shards than that reads (an LRU of open files)."""
    out = tmp_path / "many"
    handdata.convert("h2o", demo / "raw" / "h2o", out, workers=1, row_group_bytes=1, file_bytes=1)
    shards = len(handdata.open(out).shards)
    assert shards >= 8
    code = f"""
import resource, handdata
resource.setrlimit(resource.RLIMIT_NOFILE, (48, 48))
import handdata.dataset.open as o
o.OPEN_FILES = 4
ds = handdata.open({str(out)!r})
for i in list(range(len(ds))) * 3:
    ds[i]
print(len(ds))
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
