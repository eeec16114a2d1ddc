"""The converter registry: source name -> converter module (see handdata/core/converter.py for the protocol).

A source's module is `handdata.converters.<name>`, imported when that source is first asked for (`get`, or
`CONVERTERS[name]`), not when the registry is: the names and one-line summaries below are what `handdata --help`
and `handdata convert --help` need, and every converter module loads OpenCV, pyarrow and its own readers.
A new converter adds its line here (tests/test_cli_startup.py checks each module's DATASET and docstring
against it, and that no module of this folder is left out).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from types import ModuleType

from handdata.io.errors import HanddataError

SUMMARIES: dict[str, str] = {  # name -> the first paragraph of its module's docstring, on one line
    "arctic": "ARCTIC (Fan et al., CVPR 2023) into frame rows: one row per (image, view), both hands, 2D + 3D + "
              "MANO.",
    "assemblyhands": "AssemblyHands (Ohkawa et al., CVPR 2023), egocentric: one row per image, both hands, 2D + 3D "
                     "joints.",
    "visor": "EPIC-KITCHENS VISOR sparse annotations into frame rows: hand masks (gloves merged), contact, class "
             "names.",
    "ego4d": "Ego4D frames from the canonical videos: pixels only (hands absent, no intrinsics), for "
             "pseudo-labelling.",
    "epichands": "EpicHands (WildHands, ECCV 2024): 21-joint 2D annotations on EPIC-KITCHENS VISOR val frames, the "
                 "2D test set.",
    "h2o": "H2O (Kwon et al., ICCV 2021), the egocentric camera cam4: one row per listed frame, both hands, 3D + 2D.",
    "egoexo4d": "Ego-Exo4D hand pose (Grauman et al., CVPR 2024), the Aria (egocentric) view: one row per annotated "
                "frame.",
    "hint": "HInt (HaMeR's in-the-wild 2D benchmark): one row per image, 21 2D keypoints with occlusion labels.",
    "hot3d": "HOT3D-Clips (Aria and Quest 3, fisheye cameras): one row per (clip, stream, frame), UmeTrack joints.",
    "dexycb": "DexYCB (Chao et al., CVPR 2021): one row per (sequence, camera, frame) of a setup's split, one hand, "
              "3D + 2D.",
    "ho3d": "HO-3D v2/v3 (Hampali et al., CVPR 2020) and H2O-3D (CVPR 2022, the same format with two hands): one row "
            "per listed frame, 3D joints in the OpenCV camera frame, 2D by projection with the frame's camMat.",
    "interhand": "InterHand2.6M (Moon et al., ECCV 2020), release v1.0: one row per annotated image, both hands, "
                 "2D + 3D, MANO.",
    "freihand": "FreiHAND (Zimmermann et al., ICCV 2019), FreiHAND_pub_v2 with the released evaluation annotations: "
                "one right hand per 224x224 image, 3D joints, K, MANO.",
}


class _Converters(Mapping):
    """name -> converter module, in SUMMARIES' order; a module is imported when its name is first looked up. A
    converter of another package registers itself by assignment (`CONVERTERS["mine"] = module`), after these."""

    def __init__(self):
        self._added: dict[str, ModuleType] = {}

    def __getitem__(self, name: str) -> ModuleType:
        if name in self._added:
            return self._added[name]
        if name not in SUMMARIES:
            raise KeyError(name)
        return importlib.import_module(f"{__name__}.{name}")

    def __setitem__(self, name: str, module: ModuleType) -> None:
        if name in SUMMARIES:
            raise ValueError(f"{name!r} is handdata's own converter: a converter of another package takes another name")
        self._added[name] = module

    def __iter__(self) -> Iterator[str]:
        yield from SUMMARIES
        yield from self._added

    def __len__(self) -> int:
        return len(SUMMARIES) + len(self._added)


CONVERTERS: Mapping[str, ModuleType] = _Converters()


def get(name: str) -> ModuleType:
    """The converter for `name`; a miss lists the known names."""
    try:
        return CONVERTERS[name]
    except KeyError:
        raise HanddataError(None, None, f"unknown source {name!r}; known sources: {', '.join(CONVERTERS)}") from None


def convert(source: str, root, out, options=None, run=None, **run_options):
    """Convert the `source` dataset at `root` into a handdata dataset at `out`: the runner
    (handdata.execution.convert.convert) with the converter of that name; its arguments and result."""
    from handdata.execution.convert import convert as run_converter

    return run_converter(get(source), root, out, options, run, **run_options)
