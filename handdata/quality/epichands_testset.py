"""EpicHands, built and audited: the converter (converters/epichands.py) plus the Hands23 layer of its detections.

`build` converts the annotated VISOR val frames with the paper's filter and, with detections, writes the
`hands23` layer of the detections the filter matched (only for the hands it kept). `filter_counts` reads the
filter's numbers back from a manifest: per side, hands annotated, removed by each rule, and remaining.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from handdata.core.options import RunOptions
from handdata.execution.convert import RunSummary, convert
from handdata.core.schema import SIDES
from handdata.dataset.manifest import Manifest, read_manifest


def build(out: str | Path, keypoints: str | Path, visor: str | Path, detections: str | Path | None = None,
          min_visible: int | None = None, min_iou: float = 0.3, correct: str | Path | None = None,
          run: RunOptions | None = None, **run_options) -> RunSummary:
    """EpicHands at `out` (`run`, or RunOptions fields as keywords: how the conversion and the layer run)."""
    from handdata.converters import epichands
    from handdata.labels.hands23 import label_hands23

    min_visible = epichands.MIN_VISIBLE if min_visible is None else min_visible
    options = epichands.Options(keypoints=keypoints, detections=detections, min_visible=min_visible, min_iou=min_iou,
                                correct=correct)
    run = RunOptions.of(run, run_options)
    summary = convert(epichands, visor, out, options, run)
    if detections is not None:  # the detections that kept each hand, as a layer (never one for a removed hand)
        label_hands23(out, detections, name="hands23", min_iou=min_iou, assign_without_gt=False,
                      run=dataclasses.replace(run, overwrite=False, limit=None))
        summary.manifest = read_manifest(out)
    return summary


def filter_counts(manifest: Manifest | dict) -> dict[str, dict[str, int]]:
    """side -> {annotated, no_annotation, removed_<rule>..., remaining} from an EpicHands manifest."""
    recorded = Manifest(manifest).counts
    observed = recorded.observed
    out = {}
    for side in SIDES:
        counts = {k[len(side) + 1 :]: v for k, v in observed.items() if k.startswith(f"{side}_")}
        counts.setdefault("annotated", 0)
        counts.setdefault("no_annotation", 0)
        counts["remaining"] = recorded.side(side).valid
        out[side] = dict(sorted(counts.items()))
    return out
