"""Masks as COCO RLE: polygons -> RLE, RLE -> array, area, box, IoU (pycocotools underneath).

An RLE is `{"size": [h, w], "counts": str}` (compressed counts, column-major, as COCO stores it). Polygons
are lists of [x, y] vertices in pixels; pycocotools rasterises them (its subpixel scanline), so a mask is
encoded once per hand without a dense intermediate.
"""

from __future__ import annotations

from numbers import Real

import numpy as np
from pycocotools import mask as coco_mask

MARGIN = 1.0  # polygon vertices may lie up to one image size outside the image, no further
MAX_PIXELS = 1 << 28  # a mask larger than this is not a hand (a damaged header): refused before any C call


class BadPolygon(ValueError):
    """A polygon that is not [[x, y], ...] of finite numbers near the image (the message says what)."""


def polygons_to_rle(polygons: list, height: int, width: int, scale: tuple[float, float] = (1.0, 1.0)
                    ) -> tuple[dict | None, int]:
    """The union of `polygons` ([[x, y], ...] each, scaled by (sx, sy)) as one RLE at (height, width).

    Returns (rle or None when no polygon has 3 points, number of polygons dropped for having fewer than 3).
    Raises BadPolygon for anything else that is not a polygon: pycocotools is a C library and crashes on
    vertices at 1e9 or masks of 10^10 pixels, so every value is checked here first.
    """
    if not 0 < height * width <= MAX_PIXELS:
        raise BadPolygon(f"mask of {width}x{height} pixels is out of range")
    if not isinstance(polygons, (list, tuple)):
        raise BadPolygon(f"segments is not a list of polygons: {str(polygons)[:40]}")
    flat, dropped = [], 0
    lo = np.array([-MARGIN * width, -MARGIN * height])
    hi = np.array([(1 + MARGIN) * width, (1 + MARGIN) * height])
    for polygon in polygons:
        points = _points(polygon)
        if len(points) < 3:
            dropped += 1
            continue
        points = points * np.asarray(scale, dtype=np.float64)
        if not ((points >= lo) & (points <= hi)).all():
            far = points[~((points >= lo) & (points <= hi)).all(1)][0]
            raise BadPolygon(f"polygon vertex ({far[0]:.6g}, {far[1]:.6g}) is far outside the {width}x{height} image")
        flat.append(points.reshape(-1).tolist())
    if not flat:
        return None, dropped
    rle = coco_mask.merge(coco_mask.frPyObjects(flat, height, width))
    return _to_json(rle), dropped


def _points(polygon) -> np.ndarray:
    """(k, 2) float64 vertices of one polygon given as [[x, y], ...]."""
    if not isinstance(polygon, (list, tuple)):
        raise BadPolygon(f"a polygon is not a list of [x, y] points: {str(polygon)[:40]}")
    for vertex in polygon:
        if (not isinstance(vertex, (list, tuple)) or len(vertex) != 2
                or not all(isinstance(v, Real) and not isinstance(v, bool) for v in vertex)):
            raise BadPolygon(f"a polygon vertex is not [x, y] of two numbers: {str(vertex)[:40]}")
    points = np.array(polygon, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(points).all():
        raise BadPolygon("a polygon vertex is not finite (NaN or infinite)")
    return points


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
