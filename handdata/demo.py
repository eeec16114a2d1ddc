"""`handdata demo`: write sample ARCTIC, AssemblyHands and VISOR trees, convert, validate, draw the shards.

The preview overlays each row's stored 2D joints and mask outlines (from the shards, not from the sample
writers) on its decoded image; on a correct conversion they sit on what the sample image shows.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

from handdata import masks
from handdata.joints import SKELETON_EDGES
from handdata.media import decode
from handdata.run import RunSummary, convert
from handdata.samples.arctic import write_arctic_sample
from handdata.samples.assemblyhands import write_assemblyhands_sample
from handdata.samples.visor import write_visor_sample
from handdata.schema import SIDES, fixed_list_to_numpy
from handdata.shards import shard_paths
from handdata.validate import ValidationReport, validate

PREVIEW_TILE = 320


@dataclass
class DemoResult:
    raw: Path
    runs: dict[str, RunSummary]
    reports: dict[str, ValidationReport]
    previews: dict[str, Path]


def run_demo(directory: str | Path, workers: int | None = None, progress: bool = False) -> DemoResult:
    from handdata.converters import arctic, assemblyhands, visor

    directory = Path(directory)
    raw = directory / "raw"
    arctic_root = raw / "arctic" / "arctic_data" / "data"
    if not (arctic_root / "meta" / "misc.json").exists():
        write_arctic_sample(arctic_root, num_frames=30, image_sets=("cropped",))
    assembly_root = raw / "assemblyhands"
    if not (assembly_root / "annotations").exists():
        write_assemblyhands_sample(assembly_root)
    visor_root = raw / "visor"
    if not (visor_root / "GroundTruth-SparseAnnotations").exists():
        write_visor_sample(visor_root)
    jobs = {
        "arctic_p2": ("arctic", arctic_root, arctic.Options(protocol="p2")),
        "arctic_p1": ("arctic", arctic_root, arctic.Options(protocol="p1")),
        "assemblyhands": ("assemblyhands", assembly_root, assemblyhands.Options()),
        "visor": ("visor", visor_root, visor.Options()),
    }
    runs, reports, previews = {}, {}, {}
    for name, (source, root, options) in jobs.items():
        out = directory / name
        runs[name] = convert(source, root, out, options, workers=workers, progress=progress)
        reports[name] = validate(out, workers=workers)
        previews[name] = draw_preview(out, directory / f"{name}_preview.jpg")
    return DemoResult(raw, runs, reports, previews)


def draw_preview(dataset: Path, path: Path, count: int = 8) -> Path:
    """A grid of the first `count` rows with the stored 2D joints drawn over the stored image."""
    table = pq.read_table(shard_paths(dataset)[0]).slice(0, count)
    tiles = []
    for row in range(table.num_rows):
        image = decode(table.column("image")[row]["bytes"].as_py())
        scale = PREVIEW_TILE / max(image.shape[:2])
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        for side, color in zip(SIDES, ((0, 255, 255), (255, 0, 255))):
            if not table.column(f"{side}_valid")[row].as_py():
                continue
            rle = table.column(f"{side}_mask")[row].as_py()
            if rle is not None:  # the mask's outline
                mask = cv2.resize(masks.decode(rle), (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
                contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
                cv2.drawContours(image, contours, -1, color, 2)
            uv = fixed_list_to_numpy(table.column(f"{side}_joints_2d").slice(row, 1))[0] * scale
            for a, b in SKELETON_EDGES:
                if not np.isfinite(uv[[a, b]]).all():  # no joints (VISOR, Ego4D) or not given for this bone
                    continue
                cv2.line(image, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[b]).astype(int)), color, 1)
        tile = np.zeros((PREVIEW_TILE, PREVIEW_TILE, 3), np.uint8)
        tile[: image.shape[0], : image.shape[1]] = image
        tiles.append(tile)
    while len(tiles) % 4:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.vstack([np.hstack(tiles[i : i + 4]) for i in range(0, len(tiles), 4)])
    cv2.imwrite(str(path), grid)
    return path
