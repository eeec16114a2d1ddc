"""Fuzzing the other inputs: a label stage's detector file, a predictions file, a dataset's manifest. Seeded
mutations (test_fuzz.mutate for JSON; column-level damage for Parquet); each run must end in a result or one
HanddataError whose message is one line, never another exception. Each surface has a budget of runs (test_fuzz.Budget:
on until every kind of damage has been tried; HANDDATA_FUZZ_RUNS for a longer search)."""

from __future__ import annotations

import json
import random
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import handdata
from handdata.io.errors import HanddataError
from test_fuzz import KINDS, Budget, kind_of, mutate

pytestmark = pytest.mark.slow
RUNS = 12  # per surface (the seeded sequence is the same at any count: HANDDATA_FUZZ_RUNS=200 runs its first 200)


def _ends_well(call, what: str):
    try:
        return call()
    except HanddataError as exc:
        assert str(exc) and "\n" not in str(exc), (what, str(exc))
        return exc
    except Exception as exc:  # noqa: BLE001 - the point of the test
        raise AssertionError(f"{what}: {type(exc).__name__}: {exc}") from exc


@pytest.fixture(scope="module")
def visor(demo_dir, tmp_path_factory):
    copy = tmp_path_factory.mktemp("fuzz_surfaces") / "visor"
    shutil.copytree(demo_dir / "visor", copy)
    return copy


def test_mutated_detector_files_end_in_a_layer_or_one_error(visor, demo_dir, tmp_path):
    from handdata.labels.hands23 import label_hands23

    original = (demo_dir / "raw/hands23/visor/result.json").read_bytes()
    result = tmp_path / "result.json"
    rng = random.Random("handdata-fuzz-hands23")
    outcomes = {"layer": 0, "refused": 0}
    budget = Budget(RUNS // 2, KINDS[".json"])
    for run in budget:
        result.write_bytes(original)
        what = mutate(result, rng)
        budget.saw(kind_of(what))
        for policy in ("fail", "skip"):
            got = _ends_well(lambda: label_hands23(visor, result, masks_dir=demo_dir / "raw/hands23/visor/masks",
                                                   on_error=policy, workers=1), f"run {run} {policy}: {what}")
            outcomes["refused" if isinstance(got, HanddataError) else "layer"] += 1
    assert outcomes["layer"] and outcomes["refused"], outcomes


PREDICTION_DAMAGE = ["drop", "rename", "nan", "inf", "huge", "shape", "type", "null_id", "duplicate", "foreign"]


def _damage(table: pa.Table, rng: random.Random) -> tuple[pa.Table, str]:
    """A damaged copy and what was done, "kind: detail" (kinds: PREDICTION_DAMAGE)."""
    kind = rng.choice(PREDICTION_DAMAGE)
    damaged, what = _damage_of_kind(table, kind, rng)
    return damaged, f"{kind}: {what}"


def _damage_of_kind(table: pa.Table, kind: str, rng: random.Random) -> tuple[pa.Table, str]:
    names = [c for c in table.column_names if c != "sample_id"]
    name = rng.choice(names)
    if kind == "drop":
        return table.drop([name]), f"drop {name}"
    if kind == "rename":
        return table.rename_columns([c + "x" if c == name else c for c in table.column_names]), f"rename {name}"
    if kind == "duplicate":
        return pa.concat_tables([table, table.slice(0, 1)]), "a repeated row"
    if kind == "foreign":
        ids = table.column("sample_id").to_pylist()
        ids[rng.randrange(len(ids))] = "elsewhere/x/0/1"
        return table.set_column(0, "sample_id", pa.array(ids)), "a foreign id"
    if kind == "null_id":
        ids = table.column("sample_id").to_pylist()
        ids[rng.randrange(len(ids))] = None
        return table.set_column(0, "sample_id", pa.array(ids, pa.string())), "a null id"
    values = table.column(name).to_pylist()
    rows = [i for i, v in enumerate(values) if v is not None]
    if not rows:
        return table, "nothing"
    i = rng.choice(rows)
    if kind == "type":
        column = pa.array([str(v) for v in values])
        return table.set_column(table.column_names.index(name), name, column), f"{name} as strings"
    if kind == "shape":
        values[i] = values[i][:-1]
    else:
        hand = np.array(values[i], float)
        hand.reshape(-1)[rng.randrange(hand.size)] = {"nan": np.nan, "inf": np.inf, "huge": 1e300}[kind]
        values[i] = hand.tolist()
    return table.set_column(table.column_names.index(name), name, pa.array(values)), f"{kind} in {name} row {i}"


def test_mutated_predictions_end_in_a_report_or_one_error(demo_dir, tmp_path):
    from handdata.evaluation import evaluate

    table = pq.read_table(demo_dir / "eval" / "h2o_mean_hand.parquet")
    rng = random.Random("handdata-fuzz-predictions")
    outcomes = {"report": 0, "refused": 0}
    budget = Budget(RUNS, set(PREDICTION_DAMAGE))
    for run in budget:
        damaged, what = _damage(table, rng)
        budget.saw(kind_of(what))
        path = tmp_path / f"p{run}.parquet"
        pq.write_table(damaged, path)
        got = _ends_well(lambda: evaluate(demo_dir / "h2o", path, protocol=rng.choice(["handdata", "all"])),
                         f"run {run}: {what}")
        outcomes["refused" if isinstance(got, HanddataError) else "report"] += 1
        path.unlink()
    assert outcomes["report"] and outcomes["refused"], outcomes


def test_mutated_manifests_open_or_are_refused(demo_dir, tmp_path):
    folder = tmp_path / "h2o"
    shutil.copytree(demo_dir / "h2o", folder)
    original = (folder / "manifest.json").read_bytes()
    rng = random.Random("handdata-fuzz-manifest")
    outcomes = {"read": 0, "refused": 0}
    budget = Budget(RUNS, KINDS[".json"])
    for run in budget:
        (folder / "manifest.json").write_bytes(original)
        what = mutate(folder / "manifest.json", rng)
        budget.saw(kind_of(what))

        def use():
            data = handdata.open(folder, decode=False)
            for i in range(min(len(data), 3)):
                data[i]
            data.info()
            return data.validate(workers=1)

        got = _ends_well(use, f"run {run}: {what}")
        outcomes["refused" if isinstance(got, HanddataError) else "read"] += 1
    (folder / "manifest.json").write_bytes(original)
    assert outcomes["read"] and outcomes["refused"], outcomes
    assert json.loads(original)  # the copy is restored


def test_mutated_hot3d_clip_members_convert_or_are_refused(tmp_path):
    """The JSON members of a HOT3D clip (cameras, hands, hand crops, info, hand shapes), mutated inside the tar."""
    import io
    import tarfile

    from handdata.converters import convert
    from handdata.samples.hot3d import write_hot3d_sample

    write_hot3d_sample(tmp_path / "clips", frames=2, clips=(("train", "aria", 1),))
    tar = tmp_path / "clips" / "train_aria" / "clip-000001.tar"
    with tarfile.open(tar) as archive:
        original = {m.name: archive.extractfile(m).read() for m in archive.getmembers()}
    names = [n for n in original if n.endswith(".json") or n.endswith("__")]
    rng = random.Random("handdata-fuzz-hot3d")
    outcomes = {"converted": 0, "refused": 0}
    budget = Budget(RUNS // 2, KINDS[".json"], names)
    for run in budget:
        name = names[run % len(names)]
        member = tmp_path / "member.json"
        member.write_bytes(original[name])
        what = mutate(member, rng)
        budget.saw(kind_of(what), name)
        with tarfile.open(tar, "w") as archive:
            for n, data in original.items():
                data = member.read_bytes() if n == name else data
                info = tarfile.TarInfo(n)
                info.size = len(data)
                archive.addfile(info, io.BytesIO(data))
        got = _ends_well(lambda: convert("hot3d", tmp_path / "clips", tmp_path / f"out{run}", workers=1),
                         f"run {run} {name}: {what}")
        outcomes["refused" if isinstance(got, HanddataError) else "converted"] += 1
        shutil.rmtree(tmp_path / f"out{run}", ignore_errors=True)
    assert outcomes["converted"] and outcomes["refused"], outcomes


def test_mutated_hint_annotations_convert_or_are_refused(tmp_path):
    from handdata.converters import hint
    from handdata.converters import convert
    from handdata.samples.hint import write_hint_sample

    sample = write_hint_sample(tmp_path / "hint", per_folder=2)
    files = sorted(sample.root.glob("TEST_*/*.json"))
    rng = random.Random("handdata-fuzz-hint")
    outcomes = {"converted": 0, "refused": 0}
    budget = Budget(RUNS // 2, KINDS[".json"], files)
    for run in budget:
        path = files[run % len(files)]
        original = path.read_bytes()
        what = mutate(path, rng)
        budget.saw(kind_of(what), path)
        for policy in ("fail", "skip"):
            got = _ends_well(lambda: convert("hint", sample.root, tmp_path / f"out{run}{policy}", hint.Options(),
                                             workers=1, on_error=policy), f"run {run} {policy}: {what}")
            outcomes["refused" if isinstance(got, HanddataError) else "converted"] += 1
            shutil.rmtree(tmp_path / f"out{run}{policy}", ignore_errors=True)
        path.write_bytes(original)
    assert outcomes["converted"] and outcomes["refused"], outcomes
