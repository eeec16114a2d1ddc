"""Fuzzing the converters: seeded mutations of each source's annotation files, each run under --on-error fail and
skip. Every run must end as exit 0, 1 or 2 would: a summary, or one HanddataError naming a file, never another
exception (a traceback), a crash or a hang. The runs are in-process through the library, a few through the CLI.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

from handdata.converters import arctic, assemblyhands, ego4d, egoexo4d, freihand, h2o, interhand, visor
from handdata.io.errors import HanddataError
from handdata.converters import convert

pytestmark = pytest.mark.slow  # CI runs it (the README's command runs every test); `-m 'not slow'` leaves it out

# Runs per source, each under both policies (and on until every kind of mutation and every annotation file has been
# tried: Budget). The seeded sequence is the same at any count: HANDDATA_FUZZ_RUNS=200 runs the first 200 of it.
RUNS_PER_SOURCE = 12


@dataclass
class Target:
    write: Callable[[Path], Any]
    files: Callable[[Path], list[Path]]  # the annotation files to mutate
    options: Callable[[Path], Any]
    source: str | None = None  # the converter, when the key names a variant


def _arctic(root: Path) -> None:
    from handdata.samples.arctic import write_arctic_sample

    write_arctic_sample(root, num_frames=22, splits={"train": ["s01/box_grab_01"], "val": [], "test": []},
                        protocols=("p2",), image_sets=("cropped",))


def _assemblyhands(root: Path) -> None:
    from handdata.samples.assemblyhands import write_assemblyhands_sample

    write_assemblyhands_sample(root, frames_per_sequence=2)


def _visor(root: Path) -> None:
    from handdata.samples.visor import write_visor_sample

    write_visor_sample(root, videos={"train": ["P01_01"]}, zipped=False)
    (root / "correct.json").write_text(json.dumps({"P01_01_frame_0000000140.jpg": {"left hand": "abc"}}))


def _ego4d(root: Path) -> None:
    from handdata.samples.ego4d import write_ego4d_sample

    write_ego4d_sample(root, videos=[(["Cooking"], (64, 48), 30, 30, (64, 48), [(0.2, 0.4)])])
    uid = json.loads((root / "ego4d.json").read_text())["videos"][0]["video_uid"]
    (root / "frames.csv").write_text(f"video_uid,frame\n{uid},3\n{uid},20\n")


def _h2o(root: Path) -> None:
    from handdata.samples.h2o import write_h2o_sample

    write_h2o_sample(root, frames_per_take=2)


def _egoexo4d(root: Path) -> None:
    from handdata.samples.egoexo4d import write_egoexo4d_sample

    write_egoexo4d_sample(root)


def _egoexo4d_raw(root: Path) -> None:
    _egoexo4d(root)
    (root / "annotation/manual/ego_pose_gt_anno_val_public.json").unlink()


def _interhand(root: Path) -> None:
    from handdata.samples.interhand import write_interhand_sample

    write_interhand_sample(root, "train", frames_per_sequence=1)


def _freihand(root: Path) -> None:
    from handdata.samples.freihand import write_freihand_sample

    write_freihand_sample(root, training=2, evaluation=1)


TARGETS = {
    "arctic": Target(_arctic, lambda r: [r / "meta/misc.json", r / "splits/p2_train.npy"], lambda r: arctic.Options()),
    "assemblyhands": Target(_assemblyhands, lambda r: sorted((r / "annotations/train").glob("*.json")),
                            lambda r: assemblyhands.Options()),
    "visor": Target(_visor, lambda r: [*sorted(r.glob("GroundTruth-SparseAnnotations/annotations/train/*.json")),
                                       r / "correct.json"], lambda r: visor.Options(correct=r / "correct.json")),
    "ego4d": Target(_ego4d, lambda r: [r / "ego4d.json", r / "frames.csv"],
                    lambda r: ego4d.Options(frames=r / "frames.csv")),
    "h2o": Target(_h2o, lambda r: [r / "label_split/pose_val.txt", *sorted((r / "subject3_ego/k2/0/cam4").glob("*/*.txt")),
                                   r / "subject3_ego/k2/0/cam4/cam_intrinsics.txt"],
                  lambda r: h2o.Options(split=h2o.Split.val)),
    "egoexo4d": Target(_egoexo4d, lambda r: [r / "takes.json", r / "annotation/manual/ego_pose_gt_anno_val_public.json",
                                             *sorted((r / "annotations/ego_pose/val/camera_pose").glob("*.json"))],
                       lambda r: egoexo4d.Options()),
    "egoexo4d_raw": Target(_egoexo4d_raw, lambda r: [*sorted((r / "annotations/ego_pose/val").rglob("*.json")),
                                                     r / "annotations/splits.json"],
                           lambda r: egoexo4d.Options(), source="egoexo4d"),
    "interhand": Target(_interhand, lambda r: sorted((r / "annotations/train").glob("*.json")),
                        lambda r: interhand.Options()),
    "freihand": Target(_freihand, lambda r: [r / f"training_{kind}.json" for kind in ("K", "xyz", "mano")],
                       lambda r: freihand.Options(versions="gs")),
}

REPLACEMENTS = [None, "abc", "None", "", float("nan"), float("inf"), -1, 0, 1e300, 2**70, -(2**70), 1e11, [], {},
                [1, 2, 3, 4, 5], [[1, 2]] * 3, True, "x" * 5000, [[[[[[1]]]]]], {"a": None}, 0.5, "../../x.jpg"]


def _nodes(value: Any, path: tuple = ()) -> list[tuple]:
    """Every (path) of a nested value, up to a bound."""
    out = [path]
    if isinstance(value, dict):
        for key, child in list(value.items())[:12]:
            out += _nodes(child, path + (key,))
    elif isinstance(value, (list, tuple)):
        for i, child in enumerate(value[:6]):
            out += _nodes(child, path + (i,))
    elif isinstance(value, np.ndarray) and value.dtype != object and value.size:
        out.append(path + ("<array>",))
    return out


def _replace(value: Any, path: tuple, new: Any) -> Any:
    if not path:
        return new
    head, rest = path[0], path[1:]
    if head == "<array>":
        return new
    if isinstance(value, tuple):
        value = list(value)
    if isinstance(value, (dict, list)):
        if new is _DELETE and not rest:
            del value[head]
        else:
            value[head] = _replace(value[head], rest, new)
    return value


_DELETE = object()


def _array_mutation(rng: random.Random, array: np.ndarray) -> tuple[Any, str]:
    """A damaged array and the kind of damage."""
    choice = rng.randrange(6)
    if choice == 0:
        return array.reshape(-1)[: max(1, array.size // 2)], "array-shape"  # a wrong shape
    if choice == 1:
        damaged = array.astype(np.float64).copy()
        damaged.reshape(-1)[rng.randrange(damaged.size)] = rng.choice([np.nan, np.inf, 1e30])
        return damaged, "array-non-finite"
    if choice == 2:
        return array.astype(str), "array-strings"
    if choice == 3:
        return np.zeros((0,) + array.shape[1:]), "array-empty"
    if choice == 4:
        return (array[..., :-1] if array.ndim else array), "array-cut"
    return rng.choice(REPLACEMENTS), "array-replaced"


# The kinds of damage mutate() does, by file type; each description starts with its kind ("kind: detail")
KINDS = {
    ".csv": {"truncate", "invalid-utf8", "csv-line"},
    ".txt": {"truncate", "invalid-utf8", "token-delete", "token-insert", "token-replace"},
    ".json": {"truncate", "invalid-utf8", "node-delete", "node-replace"},
    ".npy": {"truncate", "invalid-utf8", "node-delete", "node-replace", "array-shape", "array-non-finite",
             "array-strings", "array-empty", "array-cut", "array-replaced"},
}


def kind_of(what: str) -> str:
    return what.split(":", 1)[0]


def kinds_for(paths) -> set[str]:
    return set().union(*(KINDS[Path(p).suffix] for p in paths))


def mutate(path: Path, rng: random.Random) -> str:
    """Damage one file in place; returns what was done, "kind: detail" (kinds: KINDS), for the failure message."""
    data = path.read_bytes()
    roll = rng.random()
    if roll < 0.12:
        cut = rng.randrange(len(data))
        path.write_bytes(data[:cut])
        return f"truncate: at byte {cut}"
    if roll < 0.2:
        at = rng.randrange(len(data))
        path.write_bytes(data[:at] + b"\xff\xfe\xc3" + data[at:])
        return f"invalid-utf8: at byte {at}"
    if path.suffix == ".csv":
        lines = data.decode().splitlines()
        i = rng.randrange(len(lines))
        lines[i] = rng.choice(["", "x", "a,b,c", ",", "uid,-5", "uid,99999999999999999999", "\x00,1", "a," + "9" * 40])
        path.write_text("\n".join(lines))
        return f"csv-line: line {i} -> {lines[i]!r}"
    if path.suffix == ".txt":  # whitespace-separated numbers (H2O)
        tokens = data.decode().split()
        i = rng.randrange(len(tokens))
        roll = rng.random()
        if roll < 0.2:
            del tokens[i]
            kind = "token-delete"
        elif roll < 0.3:
            tokens.insert(i, "7")
            kind = "token-insert"
        else:
            tokens[i] = rng.choice(["nan", "inf", "-inf", "abc", "1e400", "0x10", "1,5", "2", "-1", "\x00", "../x"])
            kind = "token-replace"
        path.write_text(" ".join(tokens) + rng.choice(["", "\n", "\r\n"]))
        return f"{kind}: token {i} of {len(tokens)}"
    if path.suffix == ".npy":
        value = np.load(path, allow_pickle=True).item()  # our own sample file, read to be damaged
    else:
        value = json.loads(data)
    nodes = _nodes(value)
    where = rng.choice(nodes)
    current: Any = value
    for key in where:
        current = current if key == "<array>" else current[key]
    if isinstance(current, np.ndarray) and current.dtype != object:
        new, kind = _array_mutation(rng, current)
    elif rng.random() < 0.15 and where:
        new, kind = _DELETE, "node-delete"
    else:
        new, kind = rng.choice(REPLACEMENTS), "node-replace"
    value = _replace(value, where, new)
    if path.suffix == ".npy":
        np.save(path, value, allow_pickle=True)
    else:
        path.write_text(json.dumps(value))  # NaN and Infinity as Python's json writes them
    shown = "deleted" if new is _DELETE else (repr(new)[:40] if not isinstance(new, np.ndarray) else f"array {new.shape}")
    return f"{kind}: {'.'.join(map(str, where)) or '<root>'} -> {shown}"


class Budget:
    """How many seeded runs a fuzz test makes on one surface: at least `runs` (HANDDATA_FUZZ_RUNS for a longer
    search), and on until every kind of mutation and every input has been tried once (at most `cap` x more)."""

    def __init__(self, runs: int, kinds: set[str], inputs=(), cap: int = 20):
        self.runs = int(os.environ.get("HANDDATA_FUZZ_RUNS", runs))
        self.kinds, self.inputs, self.cap = set(kinds), set(map(str, inputs)), cap
        self.kinds_seen: set[str] = set()
        self.inputs_seen: set[str] = set()
        self.done = 0

    def __iter__(self):
        while self.done < self.runs or not self.covered():
            if self.done >= self.cap * max(self.runs, 1):
                raise AssertionError(f"after {self.done} runs, kinds never tried: {sorted(self.kinds - self.kinds_seen)}, "
                                     f"inputs never damaged: {sorted(self.inputs - self.inputs_seen)}")
            yield self.done
            self.done += 1

    def saw(self, kind: str, input: Any = None) -> None:
        self.kinds_seen.add(kind)
        if input is not None:
            self.inputs_seen.add(str(input))

    def covered(self) -> bool:
        return self.kinds <= self.kinds_seen and self.inputs <= self.inputs_seen


def _names_a_source_file(named: str | None, root: Path) -> bool:
    """An error's file is one of ROOT's (an annotation, an image, a video; not a scratch copy, not None)."""
    if not named:
        return False
    path = Path(named)
    return path.resolve().is_relative_to(root.resolve()) and "_work" not in path.parts


@pytest.fixture(scope="module", params=sorted(TARGETS))
def target(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"fuzz_{request.param}") / "root"
    TARGETS[request.param].write(root)
    return request.param, root


def test_mutated_annotations_end_in_a_summary_or_one_named_error(target, tmp_path):
    name, root = target
    spec = TARGETS[name]
    source = spec.source or name
    rng = random.Random(f"handdata-fuzz-{name}-{os.environ.get('HANDDATA_FUZZ_SEED', '')}")
    outcomes = {"done": 0, "skipped items": 0, "refused": 0}
    budget = Budget(RUNS_PER_SOURCE, kinds_for(spec.files(root)), spec.files(root))
    for run in budget:
        path = rng.choice(spec.files(root))
        original = path.read_bytes()
        try:
            what = mutate(path, rng)
            budget.saw(kind_of(what), path)
            for policy in ("fail", "skip"):
                out = tmp_path / f"out_{run}_{policy}"
                try:
                    summary = convert(source, root, out, spec.options(root), workers=1, on_error=policy)
                except HanddataError as exc:
                    message = str(exc)
                    assert message and not any(bad in message for bad in ("\n", "\\n", "(right here)", ": )")), \
                        f"{source} run {run} ({path.name}: {what}): {message!r}"
                    assert _names_a_source_file(exc.path, root), f"{source} run {run} ({path.name}: {what}): " \
                        f"the error names no file of ROOT: {message!r}"
                    outcomes["refused"] += 1
                except Exception as exc:  # noqa: BLE001 - the point of the test
                    raise AssertionError(f"{source} run {run}, --on-error {policy} ({path.name}: {what}): "
                                         f"{type(exc).__name__}: {exc}") from exc
                else:
                    outcomes["skipped items" if summary.errors else "done"] += 1
                    assert policy == "skip" or not summary.errors
                    for error in summary.errors:  # each recorded item names the file it came from
                        assert _names_a_source_file(error["file"], root), (source, run, what, error)
                shutil.rmtree(out, ignore_errors=True)
        finally:
            path.write_bytes(original)
    print(f"\n  {source}: {2 * budget.done} runs, kinds {sorted(budget.kinds_seen)}: {outcomes}")
    assert sum(outcomes.values()) == 2 * budget.done and outcomes["refused"] and outcomes["done"]


@pytest.mark.parametrize("seed", range(3))
def test_mutated_annotations_through_the_cli(target, tmp_path, cli, seed):
    name, root = target
    spec = TARGETS[name]
    source = spec.source or name
    rng = random.Random(f"handdata-cli-{source}-{seed}")
    path = rng.choice(spec.files(root))
    original = path.read_bytes()
    try:
        what = mutate(path, rng)
        options = {"visor": ["--correct", root / "correct.json"], "ego4d": ["--frames", root / "frames.csv"]}
        for policy in ("fail", "skip"):
            result = cli("convert", source, root, tmp_path / policy, "--on-error", policy, *options.get(source, []))
            assert result.exit_code in (0, 1, 2), (what, result.output)
            assert "Traceback" not in result.output and "internal error" not in result.output, (what, result.output)
            if result.exit_code == 2:
                assert len(result.stderr.strip().splitlines()) == 1, (what, result.stderr)
    finally:
        path.write_bytes(original)


def test_the_mutations_cover_every_kind():
    """The mutator reaches truncation, invalid UTF-8, type swaps, nulls, NaN and huge numbers (seeded), and every
    kind KINDS names for each file type."""
    rng = random.Random(0)
    seen, kinds = set(), set()
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "a.json"
        for _ in range(400):
            path.write_text(json.dumps({"images": [{"id": 1, "w": 2.5, "name": "x"}], "n": 3}))
            what = mutate(path, rng)
            kinds.add(kind_of(what))
            seen.add(what.split("-> ")[-1])
        assert kinds == KINDS[".json"]
        for suffix, text in ((".csv", "video_uid,frame\nab,3\nab,20\n"), (".txt", "1 0.5 0.25 7 8\n")):
            path = Path(tmp) / f"a{suffix}"
            found = set()
            for _ in range(60):
                path.write_text(text)
                found.add(kind_of(mutate(path, rng)))
            assert found == KINDS[suffix], suffix
        path = Path(tmp) / "a.npy"
        found = set()
        for _ in range(150):
            np.save(path, {"data": {"a": np.arange(6.0).reshape(2, 3), "b": [np.ones(3)]}, "names": ["x"]},
                    allow_pickle=True)
            found.add(kind_of(mutate(path, rng)))
        assert found == KINDS[".npy"]
    assert {"None", "'abc'", "nan", "1e+300", "deleted"} <= seen
    assert any(math.isfinite(float(s)) and abs(float(s)) > 1e20 for s in seen if s.lstrip("-").isdigit())


def test_a_budget_runs_on_until_every_kind_is_tried():
    budget = Budget(2, {"a", "b"}, ["x"])
    order = iter(["a", "a", "a", "b"])
    runs = [budget.saw(next(order), "x") or run for run in budget]
    assert runs == [0, 1, 2, 3] and budget.covered()
    stuck = Budget(1, {"never"}, cap=3)
    with pytest.raises(AssertionError, match="kinds never tried: \\['never'\\]"):
        for _ in stuck:
            stuck.saw("other")
