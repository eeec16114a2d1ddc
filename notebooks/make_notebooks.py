"""Writes the two notebooks from the cells below (run: python notebooks/make_notebooks.py). They read the folder
`handdata demo` writes: $HANDDATA_DEMO, else ../demo (the README's `handdata demo` run from the repository)."""

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).resolve().parent

SETUP = """\
import json, os  # noqa: F401 (json: the audit notebook)
from pathlib import Path

import numpy as np
import matplotlib.pyplot as plt  # figures inline (Jupyter's backend) and saved beside the notebook

import handdata

DEMO = Path(os.environ.get("HANDDATA_DEMO", "../demo")).resolve()
assert (DEMO / "arctic_p2" / "manifest.json").exists(), f"run `handdata demo` first (looked in {DEMO})"
"""

EXPLORE = [
    new_markdown_cell("# Exploring handdata shards\n\nEvery dataset `handdata demo` wrote is a folder of Parquet shards "
                      "with one column contract (DESIGN.md §5): mano21 joints, metres, camera frame, stored-image "
                      "pixels. This notebook reads them with handdata, pandas, DuckDB and Hugging Face `datasets`, "
                      "draws joints on images and a hand (and ARCTIC's object) in 3D with trimesh."),
    new_code_cell(SETUP),
    new_markdown_cell("## handdata: map-style rows, numpy arrays"),
    new_code_cell("""\
ds = handdata.open(DEMO / "arctic_p2")
print(ds)
row = ds[0]
print(row["sample_id"], row["image"].shape, row["right_joints_3d"].shape, row["intrinsics"])
print({k: v for k, v in ds.info().items() if k in ("rows", "shards", "bytes")})"""),
    new_markdown_cell("## pandas: the label columns of every dataset"),
    new_code_cell("""\
import pandas as pd

names = ["arctic_p2", "assemblyhands", "visor", "ego4d", "h2o", "egoexo4d", "epichands"]
frames = pd.concat([handdata.open(DEMO / n).to_pandas(columns=["sample_id", "dataset", "split", "right_valid", "left_valid"])
                    for n in names])
summary = frames.groupby("dataset")[["right_valid", "left_valid"]].sum().astype(int)
summary["frames"] = frames.groupby("dataset").size()
summary"""),
    new_markdown_cell("## DuckDB: SQL straight over the shard files"),
    new_code_cell("""\
import duckdb

shards = [str(p) for n in names for p in sorted((DEMO / n / "shards").glob("*.parquet"))]
con = duckdb.connect()
sql = \"\"\"
SELECT dataset, count(*) AS frames,
       sum(CASE WHEN right_joints_3d IS NOT NULL THEN 1 ELSE 0 END) AS right_3d,
       round(avg(image_width), 1) AS mean_width
FROM read_parquet($files) GROUP BY dataset ORDER BY dataset\"\"\"
by_sql = con.execute(sql, {"files": shards}).df()
assert by_sql.set_index("dataset")["frames"].to_dict() == summary["frames"].to_dict()
by_sql"""),
    new_markdown_cell("## Hugging Face `datasets`: the folder's card names its configs"),
    new_code_cell("""\
import datasets

hf = datasets.load_dataset("parquet", data_files=str(DEMO / "assemblyhands" / "shards" / "*.parquet"), split="train")
sample = hf.with_format("numpy")[0]
print(len(hf), sample["right_joints_3d"].shape, hf.features["image"])"""),
    new_markdown_cell("## Joints on the stored images"),
    new_code_cell("""\
from handdata.core.joints import SKELETON_EDGES

def draw(ax, row, title):
    image = row["image"]
    ax.imshow(image, cmap="gray" if image.ndim == 2 else None)
    for side, color in (("right", "tab:red"), ("left", "tab:blue")):
        if not row[f"{side}_valid"]:
            continue
        uv = row[f"{side}_joints_2d"]
        for a, b in SKELETON_EDGES:
            if np.isfinite(uv[[a, b]]).all():
                ax.plot(uv[[a, b], 0], uv[[a, b], 1], color=color, lw=1)
        if row[f"{side}_mask"] is not None:
            from handdata.core import masks
            ax.contour(masks.decode(row[f"{side}_mask"]), levels=[0.5], colors=[color], linewidths=1)
    ax.set_title(title, fontsize=8)
    ax.axis("off")

fig, axes = plt.subplots(1, 5, figsize=(16, 3.4))
for ax, name in zip(axes, ["arctic_p2", "assemblyhands", "h2o", "egoexo4d", "visor"]):
    data = handdata.open(DEMO / name)
    draw(ax, data[0], name)
fig.tight_layout()
fig.savefig("joints_on_images.png", dpi=80)"""),
    new_markdown_cell("## A hand in 3D (trimesh), with ARCTIC's object from its template\n\nJoints are spheres, "
                      "bones cylinders; the object is `meta/object_vtemplates/<name>/mesh.obj` posed with the row's "
                      "`meta[\"object\"]` (articulation, camera-frame rotation and translation). The scene is saved "
                      "as GLB beside the notebook and drawn here with matplotlib."),
    new_code_cell("""\
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from handdata.tools.scene import row_scene

arctic_root = DEMO / "raw" / "arctic" / "arctic_data" / "data"
row = next(r for r in handdata.open(DEMO / "arctic_p2", decode=False) if r["right_valid"] and r["left_valid"])
print(row["sample_id"], json.loads(row["meta"])["object"])  # meta is its JSON text
scene = row_scene(row, arctic_root)
scene.export("arctic_row.glb")
assert Path("arctic_row.glb").stat().st_size > 0

fig = plt.figure(figsize=(6, 6))
ax = fig.add_subplot(projection="3d")
for name, mesh in scene.geometry.items():
    ax.add_collection3d(Poly3DCollection(mesh.vertices[mesh.faces], facecolor=mesh.visual.face_colors[:, :3] / 255,
                                         alpha=0.35 if name == "object" else 1.0, linewidth=0))
lo, hi = scene.bounds
centre, half = (lo + hi) / 2, (hi - lo).max() / 2
ax.set(xlim=(centre[0] - half, centre[0] + half), ylim=(centre[1] - half, centre[1] + half),
       zlim=(centre[2] - half, centre[2] + half), xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
ax.view_init(elev=-70, azim=-90)  # looking down the camera's z axis, y down as in the image
fig.savefig("arctic_row_3d.png", dpi=80)
print(len(scene.geometry), "meshes; GLB:", Path("arctic_row.glb").resolve())"""),
    new_markdown_cell("## Label layers: Hands23 pseudo-labels joined to the rows"),
    new_code_cell("""\
from handdata.labels.hands23 import GRASPS

visor = handdata.open(DEMO / "visor", layers=["hands23"], decode=False)
table = visor.to_pandas(columns=["sample_id", "right_valid", "right_grasp", "right_det_score", "right_match_iou"])
table["right_grasp_name"] = table["right_grasp"].map(lambda g: None if pd.isna(g) else GRASPS[int(g)])
table.head()"""),
]

AUDIT = [
    new_markdown_cell("# Auditing EpicHands' 2D keypoints\n\n`handdata demo` built EpicHands from its VISOR val "
                      "sample with the paper's filter (at least 3 visible joints and a detector box) and ran "
                      "`handdata epichands audit`. Here: the filter's numbers, every check's counts, the flagged "
                      "hands and their joints."),
    new_code_cell(SETUP),
    new_code_cell("""\
import pandas as pd
from handdata.quality.epichands_testset import filter_counts
from handdata.dataset.manifest import read_manifest

audit_dir = DEMO / "epichands_audit"
summary = json.loads((audit_dir / "summary.json").read_text())
print(summary["hands"], "hands audited,", summary["hands_flagged"], "flagged; report:", audit_dir / "report.html")
pd.DataFrame(filter_counts(read_manifest(DEMO / "epichands"))).T"""),
    new_markdown_cell("## Per check"),
    new_code_cell("""\
checks = pd.DataFrame({code: {"hands": c["hands"], "joints": c["joints"], "meaning": c["meaning"]}
                       for code, c in summary["checks"].items()}).T
flags = pd.read_parquet(audit_dir / "flags.parquet")
assert flags.groupby("code")["sample_id"].nunique().to_dict() == {k: v for k, v in checks["hands"].items() if v}
fig, ax = plt.subplots(figsize=(8, 3))
checks["hands"].astype(int).plot.bar(ax=ax, color="tab:orange")
ax.set_ylabel("hands flagged")
fig.tight_layout()
fig.savefig("audit_checks.png", dpi=80)
checks"""),
    new_markdown_cell("## The values behind each check"),
    new_code_cell("""\
codes = sorted(flags["code"].unique())
fig, axes = plt.subplots(1, max(len(codes), 1), figsize=(3 * max(len(codes), 1), 2.6), squeeze=False)
for ax, code in zip(axes[0], codes):
    ax.hist(flags.loc[flags["code"] == code, "value"].dropna(), bins=10, color="tab:blue")
    ax.set_title(code, fontsize=8)
fig.tight_layout()
fig.savefig("audit_values.png", dpi=80)"""),
    new_markdown_cell("## Flagged hands, with their joints and the flagged ones circled"),
    new_code_cell("""\
from handdata.core.joints import SKELETON_EDGES

data = handdata.open(DEMO / "epichands")
row_of = {sid: i for i, sid in enumerate(data.to_table(columns=["sample_id"]).column("sample_id").to_pylist())}
flagged = flags.drop_duplicates(["sample_id", "side"]).head(6)
fig, axes = plt.subplots(1, len(flagged), figsize=(3 * len(flagged), 3), squeeze=False)
for ax, (_, hit) in zip(axes[0], flagged.iterrows()):
    row = data[row_of[hit.sample_id]]
    uv, valid = row[f"{hit.side}_joints_2d"], row[f"{hit.side}_joints_valid"]
    box = row[f"{hit.side}_eval_box"] if row[f"{hit.side}_eval_box"] is not None else row[f"{hit.side}_bbox"]
    ax.imshow(row["image"])
    for a, b in SKELETON_EDGES:
        if valid[a] and valid[b]:
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], lw=1, color="lime")
    bad = flags[(flags.sample_id == hit.sample_id) & (flags.side == hit.side) & (flags.joint >= 0)].joint.to_numpy()
    ax.scatter(uv[bad, 0], uv[bad, 1], s=60, facecolors="none", edgecolors="red")
    ax.set_xlim(box[0], box[2]); ax.set_ylim(box[3], box[1])
    ax.set_title(f"{hit.code} ({hit.side})", fontsize=8); ax.axis("off")
fig.tight_layout()
fig.savefig("audit_flagged.png", dpi=80)"""),
]


def write(name: str, cells: list) -> None:
    notebook = new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                                  "language": "python"}})
    nbformat.write(notebook, HERE / name)


if __name__ == "__main__":
    write("explore_shards.ipynb", EXPLORE)
    write("audit_epichands.ipynb", AUDIT)
