"""`handdata submit`: predictions written as the file a benchmark's own scorer or server takes, and checked.

One module per benchmark holds its writer and its check: `submit_egoexo4d` (EGO4D/ego-exo4d-egopose's
evaluate.py), `submit_assemblyhands` (HANDS23's two-hand JSON), `submit_arctic` (the leaderboard's zip of .pt
files), `submit_hot3d` (the hand tracking challenge's pose track), `submit_dexycb` (dex-ycb-toolkit's HPE result
.txt), `submit_ho3d` (HO-3D's pred.json), `submit_freihand` (FreiHAND's pred.json, the format HO-3D's re-purposes).
What they share is here:

- `submit(benchmark, dataset, predictions, out)` writes the file privately first and runs the benchmark's check
  on it, against the dataset, before `write_atomic` puts it at OUT: a file that `--check` would flag is never
  written (HanddataError: exit 2).
- `check(file, benchmark, dataset)` says what the scorer would refuse or misread: the structure, shapes and
  numbers it reads, units (the hands' median size), joint order (bone lengths) and, given the dataset (read: a
  dataset of another source is an error), every hand or frame the scorer needs, in the order it reads them.
  A problem is a line; no value a file holds ends in anything but a problem or a HanddataError.
"""

from __future__ import annotations

import importlib
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Callable, Union

import numpy as np

from handdata.io.atomic import write_atomic
from handdata.io.errors import HanddataError
from handdata.io.fields import Array, Invalid

BENCHMARKS = {"egoexo4d": "egoexo4d", "assemblyhands": "assemblyhands", "arctic": "arctic", "hot3d": "hot3d",
              "dexycb": "dexycb", "ho3d": "ho3d", "freihand": "freihand"}
"""benchmark -> the handdata source its datasets are converted from"""
HAND_SIZE_M = (0.01, 0.25)  # the hands' median size (hand_size_m), metres: outside it, the file is in another unit


@dataclass
class SubmitSummary:
    benchmark: str
    out: Path
    hands: int
    frames: int
    notes: list[str] = field(default_factory=list)


@dataclass
class CheckReport:
    benchmark: str
    file: Path
    problems: list[str]
    facts: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


def _module(benchmark: str):
    if benchmark not in BENCHMARKS:
        raise HanddataError(None, None, f"unknown benchmark {benchmark!r}; expected one of {', '.join(BENCHMARKS)}")
    return importlib.import_module(f"handdata.evaluation.submit_{benchmark}")


def submit(benchmark: str, dataset, predictions, out: str | Path, offset: bool = False) -> SubmitSummary:
    """Write `benchmark`'s submission of `predictions` for `dataset` to `out`, if its check finds nothing."""
    module = _module(benchmark)
    out = Path(out)

    def write_checked(data: bytes | Callable[[BinaryIO], None]) -> None:
        """The file written privately first and checked against the dataset; `out` is written only if it holds."""
        with tempfile.TemporaryDirectory(prefix="handdata-submit-") as folder:
            written = Path(folder) / out.name
            with open(written, "wb") as f:
                data(f) if callable(data) else f.write(data)
            report = check(written, benchmark, dataset, offset=offset if benchmark == "egoexo4d" else None)
            if report.problems:
                raise HanddataError(out, None, f"not written: its check finds {len(report.problems)} problem(s), "
                                    f"the first: {report.problems[0]}")
            write_atomic(out, written.read_bytes())

    return module.write(dataset, predictions, out, write_checked, offset=offset)


def check(file: str | Path, benchmark: str | None = None, dataset=None, offset: bool | None = None) -> CheckReport:
    """What a scorer would refuse or misread in `file` (see the module docstring)."""
    file = Path(file)
    if not file.is_file():
        raise HanddataError(file, None, "no such file" if not file.exists() else "not a regular file")
    benchmark = benchmark or _guess(file)
    module = _module(benchmark)
    data = open_dataset(dataset, BENCHMARKS[benchmark]) if dataset is not None else None
    problems, facts = module.check(file, data, offset=offset)
    if data is None:
        facts.append("coverage not checked (give the dataset)")
    return CheckReport(benchmark, file, problems, facts)


def open_dataset(dataset, source: str):
    """The dataset (a folder or an open Dataset) a submission is for; HanddataError when it is of another source."""
    from handdata.dataset.open import Dataset

    data = dataset if isinstance(dataset, Dataset) else Dataset(dataset, decode=False)
    found = data.metadata.source.dataset
    if found != source:
        raise HanddataError(data.path, None, f"a {found} dataset: {source} submissions are made and checked against "
                            f"a converted {source} dataset")
    return data


def open_joints_3d(dataset, predictions, benchmark: str):
    """(the dataset, its aligned predictions) for a benchmark that scores 3D joints: open_dataset, then
    evaluation.protocol.open_inputs; HanddataError (the predictions closed) when they hold no 3D joints."""
    from handdata.evaluation.protocol import open_inputs

    data, pred = open_inputs(open_dataset(dataset, benchmark), predictions)
    if "3d" not in pred.kinds:
        pred.close()
        raise HanddataError(pred.source, None, f"{benchmark} scores 3D joints: the predictions have no "
                            "{right,left}_joints_3d")
    return data, pred


def _guess(file: Path) -> str:
    if file.suffix == ".zip":
        return "arctic"
    if file.name.endswith((".tar.gz", ".tar")):
        return "hot3d"
    if file.suffix == ".txt":
        return "dexycb"
    value = load_json(file)
    if isinstance(value, dict) and set(value) == {"annotations"}:
        return "assemblyhands"
    if isinstance(value, list):
        if not (len(value) == 2 and all(isinstance(v, list) for v in value)):
            return "hot3d"
        first = numbers(value[0][0], (21, 3)) if value[0] else "empty"  # [xyz_list, verts_list]
        in_front = not isinstance(first, str) and bool((first[:, 2] > 0).all())
        return "freihand" if in_front else "ho3d"  # FreiHAND's camera frame has z > 0, HO-3D's OpenGL one z < 0
    return "egoexo4d"


def load_json(file: Path) -> Any:
    from handdata.io.jsonfiles import read_json

    return read_json(file, "submission")


def numbers(value: Any, shape: tuple[int, ...]) -> np.ndarray | str:
    """`value` as a float64 array of `shape`, or what is wrong with it (a JSON value: lists of numbers)."""
    try:
        return Array((shape,))(value)
    except Invalid as exc:
        return exc.reason


def hand_size_m(hand: np.ndarray) -> float:
    """A hand's size that one wild joint does not change: the median distance of its joints from their median point
    (about 0.05 m for an adult hand)."""
    return float(np.median(np.linalg.norm(hand - np.median(hand, 0), axis=1)))


def units_problem(hands: list[np.ndarray], unit: float, expected: str) -> list[str]:
    """A problem when the hands' median size (hand_size_m of each, / `unit` for metres) is outside HAND_SIZE_M."""
    if not hands:
        return []
    size = float(np.median([hand_size_m(h) for h in hands])) / unit
    if HAND_SIZE_M[0] <= size <= HAND_SIZE_M[1]:
        return []
    return [f"the hands' median size is {size:.3g} m ({expected} expected, where a hand is about 0.05): another unit?"]


def bone_order_problem(hands: list[np.ndarray], own: np.ndarray, other: np.ndarray, own_name: str,
                       other_name: str) -> list[str]:
    """Read with the right skeleton, a hand's bones are shortest: a problem when `other`'s are, on average."""
    def total(parents):
        return float(np.mean([np.linalg.norm(h[1:] - h[parents[1:]], axis=1).sum() for h in hands]))
    if hands and total(own) > total(other):
        return [f"the joints look like {other_name} order, not {own_name}: their bones are shorter read that way"]
    return []


def xyz_verts_problems(value: Any, frame_problem: Callable[[np.ndarray, np.ndarray], str | None]
                       ) -> tuple[list[str], int]:
    """(problems, entries) of a pred.json = [xyz_list, verts_list] (FreiHAND's eval.py:186-197, HO-3D's copy of
    it): pairs of 21 x 3 joints and N x 3 points, in metres; `frame_problem(joints, points)` says when an entry is
    not in the benchmark's camera frame."""
    if not (isinstance(value, list) and len(value) == 2 and all(isinstance(v, list) for v in value)):
        return ["expected [xyz_list, verts_list] (eval.py:194)"], 0
    xyz, verts = value
    problems = [] if len(xyz) == len(verts) else [f"{len(xyz)} xyz entries but {len(verts)} verts entries"]
    hands = []
    for k, (joints, points) in enumerate(zip(xyz, verts)):
        joints, points = numbers(joints, (21, 3)), numbers(points, (None, 3))
        if isinstance(joints, str) or isinstance(points, str) or not len(points):
            why = joints if isinstance(joints, str) else points if isinstance(points, str) else "no vertices"
            problems.append(f"entry {k}: expected 21 x 3 joints and N x 3 vertices: {why}")
            continue
        frame = frame_problem(joints, points)
        if frame:
            problems.append(f"entry {k}: {frame}")
        hands.append(joints)
    return problems + units_problem(hands, 1.0, "metres"), len(xyz)


def ordered_entries(entries: dict[int, Any], missing: Callable[[int], HanddataError]) -> list:
    """entries[0], entries[1], ...: a pred.json's list in its scorer's order; `missing(k)` is raised for the first
    index without one."""
    gaps = sorted(set(range(max(entries, default=-1) + 1)) - set(entries))
    if gaps:
        raise missing(gaps[0])
    return [entries[k] for k in range(len(entries))]


WriteChecked = Callable[[Union[bytes, Callable[[BinaryIO], None]]], None]  # submit's: OUT written if its check holds
