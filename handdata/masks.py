"""Masks as COCO RLE: polygons -> RLE, RLE -> array, area, box, IoU (pycocotools underneath).

An RLE is `{"size": [h, w], "counts": str}` (compressed counts, column-major, as COCO stores it). Polygons
are lists of [x, y] vertices in pixels; pycocotools rasterises them (its subpixel scanline), so a mask is
encoded once per hand without a dense intermediate.
"""

from __future__ import annotations

import numpy as np
from pycocotools import mask as coco_mask


def polygons_to_rle(polygons: list, height: int, width: int, scale: tuple[float, float] = (1.0, 1.0)
                    ) -> tuple[dict | None, int]:
    """The union of `polygons` ([[x, y], ...] each, scaled by (sx, sy)) as one RLE at (height, width).

    Returns (rle or None when no polygon has 3 points, number of polygons dropped for having fewer than 3).
    """
    flat, dropped = [], 0
    for polygon in polygons:
        points = np.asarray(polygon, dtype=np.float64).reshape(-1, 2) if len(polygon) else np.zeros((0, 2))
        if len(points) < 3 or not np.isfinite(points).all():
            dropped += 1
            continue
        flat.append((points * np.asarray(scale)).reshape(-1).tolist())
    if not flat:
        return None, dropped
    rle = coco_mask.merge(coco_mask.frPyObjects(flat, height, width))
    return _to_json(rle), dropped


def encode(mask: np.ndarray) -> dict:
    """A binary (h, w) array -> RLE."""
    return _to_json(coco_mask.encode(np.asfortranarray(mask.astype(np.uint8))))


def decode(rle: dict) -> np.ndarray:
    """RLE -> (h, w) uint8 array of 0/1."""
    return coco_mask.decode(_to_coco(rle))


def area(rle: dict) -> int:
    return int(coco_mask.area(_to_coco(rle)))


def bbox(rle: dict) -> np.ndarray | None:
    """x0, y0, x1, y1 in pixels of the mask's pixel edges (x1 = last column + 1), or None when empty."""
    if area(rle) == 0:
        return None
    x, y, w, h = coco_mask.toBbox(_to_coco(rle))
    return np.array([x, y, x + w, y + h], dtype=np.float64)


def iou(a: dict, b: dict) -> float:
    return float(coco_mask.iou([_to_coco(a)], [_to_coco(b)], [0])[0, 0])


def _to_json(rle: dict) -> dict:
    counts = rle["counts"]
    return {"size": [int(rle["size"][0]), int(rle["size"][1])],
            "counts": counts.decode("ascii") if isinstance(counts, bytes) else counts}


def _to_coco(rle: dict) -> dict:
    counts = rle["counts"]
    return {"size": list(rle["size"]), "counts": counts.encode("ascii") if isinstance(counts, str) else counts}
