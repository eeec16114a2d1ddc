"""`handdata demo` end to end: its printed table against the manifests and layer files, the reports it names,
a re-run that finds everything done, and both notebooks executed against its output (nbclient)."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import pytest

from handdata.dataset.manifest import read_manifest

REPO = Path(__file__).resolve().parents[1]
NAMES = ["arctic_p2", "assemblyhands", "assemblyhands_val", "visor", "ego4d", "h2o", "egoexo4d", "hot3d", "hint", "epichands",
         "dexycb", "ho3d"]


@pytest.fixture(scope="module")
def demo(demo_run):
    return demo_run  # the session's one `handdata demo` run (conftest.py)


def _table(stdout: str) -> dict[str, dict]:
    rows = {}
    for line in stdout.splitlines():
        parts = line.split()
        if parts and parts[0] in NAMES and len(parts) >= 9 and re.fullmatch(r"\d+", parts[1]):
            rows[parts[0]] = dict(zip(["frames", "hands", "with_3d", "with_mask", "with_grasp"], map(int, parts[1:6])),
                                  MB=float(parts[6]), validate=parts[8])
    return rows


def test_the_table_counts_are_the_manifests(demo):
    directory, stdout = demo
    table = _table(stdout)
    assert sorted(table) == sorted(NAMES)
    for name, row in table.items():
        manifest = read_manifest(directory / name)
        counts = manifest["counts"]
        assert row["frames"] == counts["frames"] == sum(s["rows"] for s in manifest["shards"]) > 0
        assert row["hands"] == counts["right"]["valid"] + counts["left"]["valid"]
        assert row["with_3d"] == counts["right"]["with_3d"] + counts["left"]["with_3d"]
        assert row["with_mask"] == counts["right"]["with_mask"] + counts["left"]["with_mask"]
        grasp = 0  # hands with a grasp in a layer file, read with pyarrow alone
        if manifest["layers"]:
            layer_rows = [pq.read_table(directory / name / s["path"]).to_pylist()
                          for s in manifest["layers"]["hands23"]["shards"]]
            grasp = sum(r[f"{side}_grasp"] is not None for rows in layer_rows for r in rows for side in ("right", "left"))
        assert row["with_grasp"] == grasp
        assert row["validate"] == "ok"
        size = sum(s["bytes"] for s in manifest["shards"]) + sum(s["bytes"] for layer in manifest["layers"].values()
                                                                for s in layer["shards"])
        assert abs(row["MB"] - size / 1e6) < 0.051
    assert table["visor"]["with_grasp"] > 0 and table["ego4d"]["with_grasp"] > 0  # the Hands23 stage ran on both
    assert table["arctic_p2"]["with_3d"] > 0 and table["visor"]["with_mask"] > 0


def test_the_reports_it_names_exist(demo):
    directory, stdout = demo
    report = directory / "epichands_audit" / "report.html"
    assert f"EpicHands audit report: {report}" in stdout and report.stat().st_size > 1000
    for name in ("h2o", "assemblyhands_val", "egoexo4d", "epichands", "epichands_unflagged"):
        result = json.loads((directory / "eval" / f"{name}_mean_hand.json").read_text())
        assert str(directory / "eval" / f"{name}_mean_hand.json") in stdout
        metric = "mpjpe_mm" if name in ("h2o", "assemblyhands_val", "egoexo4d") else "l2_crop224_px"
        value = result["protocols"]["handdata"]["metrics"][metric]["all"]
        assert value > 0 and f"{metric} {value:.1f}" in stdout
        pix = result["protocols"]["wildhands"]["metrics"]["pix_err/h"]  # WildHands' own 2D measure, beside it
        assert pix > 0 and f"wildhands pix_err {pix:.2f}" in stdout
    if importlib.util.find_spec("torch"):  # the test extras include torch
        assert "torch loader: 3 batches of 8 crops 224x224" in stdout
    else:  # CI's Python 3.10 leg (no torch wheel for it): the demo says how to add the step
        assert re.search(r"torch loader: .*torch is not installed.*\[torch\]", stdout), stdout
    challenge = json.loads((directory / "eval" / "hot3d_mean_hand.json").read_text())["protocols"]["hot3d"]
    assert challenge["counts"]["scored"] == challenge["counts"]["entries"] > 0  # every entry has its baseline hand
    assert f"hot3d MPJPE {challenge['metrics']['MPJPE']:.1f}, PCK-AUC {challenge['metrics']['PCK_AUC']:.1f}" in stdout
    hint = json.loads((directory / "eval" / "hint_mean_hand.json").read_text())["protocols"]["hamer"]["metrics"]
    assert f"hamer PCK@0.1 {hint['ALL']['kpAvg_pck_0.1']:.3f}" in stdout
    shared = pq.read_table(directory / "overlap" / "hint.parquet").to_pylist()  # the planted frames, by identity
    for train in ("visor", "ego4d"):
        rows = {r["eval_sample_id"] for r in shared if r["kind"] == "identity" and Path(r["train_dataset"]).name == train}
        assert rows and f"hint <- {train}: {len(rows)} of " in stdout
    for name in NAMES:
        preview = cv2.imread(str(directory / "previews" / f"{name}.jpg"))  # made by handdata preview
        tiles = json.loads((directory / "previews" / f"{name}.json").read_text())["tiles"]
        assert preview is not None and preview.shape[1] == 1600 and len(tiles) == min(8, read_manifest(directory / name)["counts"]["frames"])


@pytest.mark.slow
def test_a_second_run_finds_everything_done(demo):
    directory, first = demo
    before = {p: p.read_bytes() for name in NAMES for p in sorted((directory / name / "shards").glob("*.parquet"))}
    again = subprocess.run([sys.executable, "-m", "handdata.cli", "demo", str(directory)], capture_output=True,
                           text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert {p: p.read_bytes() for p in before} == before
    assert _table(again.stdout) == {k: dict(v) for k, v in _table(first).items()}


@pytest.mark.slow
@pytest.mark.parametrize("notebook", ["explore_shards.ipynb", "audit_epichands.ipynb"])
def test_the_notebooks_run_on_the_demo_output(demo, notebook, tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    directory, _ = demo
    monkeypatch.setenv("HANDDATA_DEMO", str(directory))  # the kernel inherits it
    nb = nbformat.read(REPO / "notebooks" / notebook, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    errors = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors
    figures = sorted(p.name for p in tmp_path.glob("*.png"))
    if notebook == "explore_shards.ipynb":
        assert figures == ["arctic_row_3d.png", "joints_on_images.png"]
        import trimesh

        glb = trimesh.load(tmp_path / "arctic_row.glb")
        assert "object" in glb.geometry and len(glb.geometry) == 1 + 2 * 41
    else:
        assert figures == ["audit_checks.png", "audit_flagged.png", "audit_values.png"]


def test_dexycb_and_ho3d_share_ycb_objects_not_frames(demo):
    directory, stdout = demo
    objects = []
    for name in ("dexycb", "ho3d"):  # the objects named in each dataset's rows, read with pyarrow alone
        manifest = read_manifest(directory / name)
        metas = [m for s in manifest["shards"] for m in pq.read_table(directory / name / s["path"]).column("meta").to_pylist()]
        objects.append({json.loads(m)["object"] for m in metas if "object" in json.loads(m)})
    shared = sorted(objects[0] & objects[1])
    assert shared  # the sample trees plant common YCB objects
    rows = pq.read_table(directory / "overlap" / "ho3d.parquet").num_rows
    assert rows == 0 and (f"YCB objects, not frames: ho3d <- dexycb: 0 of 10 frames shared (none); objects in both: "
                          f"{', '.join(shared)}") in stdout
    for name, protocol, key in (("dexycb", "dexycb", ("procrustes", "mpjpe_mm")),
                                ("ho3d", "ho3d", ("xyz_procrustes_al_mean3d",))):
        value = json.loads((directory / "eval" / f"{name}_mean_hand.json").read_text())["protocols"][protocol]["metrics"]
        for k in key:
            value = value[k]
        assert value > 0 and f"{protocol} {'PA-MPJPE mm' if protocol == 'dexycb' else 'PA err cm'} {value:.2f}" in stdout
