"""`handdata eval` at scale: predictions streamed in the dataset's order (or spilled when out of it), worker
processes, the columns each protocol declares, and the vectorized arithmetic (Horn's quaternion rotation, bins by
arithmetic, one-sum finiteness), each checked against an independent computation written here."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evaluation_fixture import write_folder
from handdata.core.options import RunOptions
from handdata.core.schema import SIDES
from handdata.evaluation import PROTOCOLS, evaluate, metrics
from handdata.io.errors import HanddataError

ROWS, CHUNK = 3000, 1000


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A 3-shard H2O-like dataset folder, its predictions folder (one file per shard, in the dataset's order) and
    the arrays they were written from."""
    return write_folder(tmp_path_factory.mktemp("scale") / "dataset", ROWS, chunk=CHUNK, missing=True)


def _umeyama_loop(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per hand, the mean PA error (mm) over its valid joints, one SVD per hand (the official scripts' shape)."""
    out = np.full(len(gt), np.nan)
    for i in range(len(gt)):
        v = valid[i]
        if v.sum() < 3 or not np.isfinite(pred[i]).all():
            continue
        g, p = gt[i][v], pred[i][v]
        g0, p0 = g - g.mean(0), p - p.mean(0)
        u, s, vt = np.linalg.svd(g0.T @ p0)
        d = np.diag([1.0] * (g.shape[1] - 1) + [np.sign(np.linalg.det(u @ vt))])
        rotation = u @ d @ vt
        scale = np.trace(d @ np.diag(s)) / (p0 ** 2).sum()
        out[i] = np.linalg.norm(scale * p0 @ rotation.T + g.mean(0) - g, axis=1).mean() * 1000
    return out


def _independent_pa_mpjpe(arrays: list[dict]) -> float:
    """PA-MPJPE over every scored hand of the folder, from the arrays it was written from (GT and predictions as
    stored: float32)."""
    means = []
    for fx in arrays:
        for side in SIDES:
            h = fx[side]
            gt = h["joints_3d"].astype(np.float32).astype(np.float64)
            pred = h["pred_3d"].astype(np.float32).astype(np.float64)
            valid = h["joints_valid"] & h["present"][:, None] & np.isfinite(gt).all(-1)
            means.append(_umeyama_loop(pred, gt, valid))
    values = np.concatenate(means)
    return float(np.nanmean(values))


def test_streamed_folder_scores_as_a_per_hand_loop(folder):
    dataset, predictions, arrays = folder
    report = evaluate(dataset, predictions, run=RunOptions(workers=1))
    assert report["metrics"]["pa_mpjpe_mm"]["all"] == pytest.approx(_independent_pa_mpjpe(arrays), rel=1e-9)
    predicted = sum(int((fx[s]["present"] & np.isfinite(fx[s]["pred_3d"][:, 0, 0])).sum())
                    for fx in arrays for s in SIDES)
    assert report["counts"]["hands_3d_predicted"] == predicted


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_workers_give_the_numbers_of_one_process(folder, monkeypatch):
    import handdata.evaluation.protocol as protocol

    dataset, predictions, arrays = folder
    names = ("handdata", "wildhands", "freihand", "hamer")  # (egoexo4d refuses a GT hand without a prediction)
    alone = [evaluate(dataset, predictions, protocol=name, by="sequence", run=RunOptions(workers=1)) for name in names]
    monkeypatch.setattr(protocol, "PARALLEL_MIN_ROWS", 1)
    monkeypatch.setattr(protocol, "JOB_ROWS", CHUNK)  # one job per shard: three jobs on two workers
    jobs = []
    real = protocol._in_workers
    monkeypatch.setattr(protocol, "_in_workers", lambda *a: jobs.append(1) or real(*a))
    together = [evaluate(dataset, predictions, protocol=name, by="sequence", run=RunOptions(workers=2))
                for name in names]
    assert len(jobs) == len(names), "the workers' path did not run"
    assert json.dumps(together, sort_keys=True) == json.dumps(alone, sort_keys=True)
    pa_mpjpe = together[0]["metrics"]["pa_mpjpe_mm"]["all"]  # and both are the per-hand loop's number
    assert pa_mpjpe == pytest.approx(_independent_pa_mpjpe(arrays), rel=1e-9)


def _shuffled(predictions: Path, out: Path, files: int, seed: int = 3) -> Path:
    table = pq.read_table(predictions)
    order = np.random.default_rng(seed).permutation(table.num_rows)
    out.mkdir()
    for k, part in enumerate(np.array_split(order, files)):
        pq.write_table(table.take(pa.array(part)), out / f"part-{k}.parquet", row_group_size=400)
    return out


def test_predictions_in_any_order_score_the_same_and_leave_no_scratch(folder, tmp_path, monkeypatch):
    import tempfile

    import handdata.evaluation.predictions as predictions_module

    dataset, predictions, arrays = folder
    in_order = evaluate(dataset, predictions, by="sequence")
    assert in_order["metrics"]["pa_mpjpe_mm"]["all"] == pytest.approx(_independent_pa_mpjpe(arrays), rel=1e-9)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    monkeypatch.setattr(predictions_module, "BUCKET_ROWS", 700)  # buckets that cut across batches and shards
    spilled = []
    real = predictions_module.Spill.__init__
    monkeypatch.setattr(predictions_module.Spill, "__init__", lambda self, p: spilled.append(1) or real(self, p))
    assert evaluate(dataset, predictions, by="sequence") == in_order and not spilled  # in order: no spill
    for files in (1, 3):
        shuffled = _shuffled(predictions, tmp_path / f"shuffled{files}", files)
        report = evaluate(dataset, shuffled, by="sequence")
        assert {k: v for k, v in report.items() if k != "predictions"} == \
            {k: v for k, v in in_order.items() if k != "predictions"}
    assert len(spilled) == 2 and not list(scratch.iterdir())  # the buckets are gone


def test_a_bad_value_deep_in_the_predictions_names_its_sample(folder, tmp_path, monkeypatch):
    import handdata.evaluation.predictions as predictions_module

    dataset, predictions, _ = folder
    table = pq.read_table(predictions)
    row = 2500  # past the first pieces of the first file
    column = table.column("right_joints_3d").combine_chunks()
    values = np.asarray(column.values.values.to_numpy(zero_copy_only=False)).reshape(-1, 21, 3).copy()
    values[row] = 0.1
    values[row, 4, 1] = np.nan
    broken = pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), 3), 21)
    table = table.set_column(table.column_names.index("right_joints_3d"), "right_joints_3d", broken)
    sample = table.column("sample_id")[row].as_py()
    path = tmp_path / "bad.parquet"
    pq.write_table(table, path, row_group_size=700)
    with pytest.raises(HanddataError, match=f"sample_id {sample}: right_joints_3d: NaN for some joints"):
        evaluate(dataset, path)
    monkeypatch.setattr(predictions_module, "BUCKET_ROWS", 700)
    shuffled = _shuffled(path, tmp_path / "bad_shuffled", 2)
    with pytest.raises(HanddataError, match=f"sample_id {sample}: right_joints_3d: NaN for some joints"):
        evaluate(dataset, shuffled)


def test_a_predictions_folder_of_mixed_columns_or_a_damaged_file_is_refused(folder, tmp_path):
    dataset, predictions, _ = folder
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    files = sorted(predictions.iterdir())
    pq.write_table(pq.read_table(files[0]), mixed / "a.parquet")
    pq.write_table(pq.read_table(files[1]).drop_columns(["left_joints_2d"]), mixed / "b.parquet")
    with pytest.raises(HanddataError, match=r"b\.parquet: columns .* differ from a\.parquet's"):
        evaluate(dataset, mixed)
    damaged = tmp_path / "damaged.parquet"
    data = bytearray(files[0].read_bytes())
    middle = len(data) // 2
    data[middle : middle + 4096] = os.urandom(4096)  # inside the column chunks; the footer intact
    damaged.write_bytes(bytes(data))
    with pytest.raises(HanddataError, match=r"damaged\.parquet: (row group \d+: unreadable|sample_id)"):
        evaluate(dataset, damaged)


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
def test_each_protocol_reads_every_column_it_uses(demo_dir, monkeypatch):
    """The columns a protocol declares (Protocol.reads) are all it needs: its report is the same as with every
    column read, on each demo dataset it applies to (predictions: the GT moved)."""
    import handdata
    import handdata.evaluation.inputs as inputs
    from handdata.core.schema import fixed_list_to_numpy
    from handdata.evaluation import write_predictions

    checked = set()
    for name in ("h2o", "assemblyhands_val", "egoexo4d", "hot3d", "hint", "epichands", "arctic_p2", "dexycb", "ho3d",
                 "interhand", "freihand"):
        folder = demo_dir / name
        table = handdata.open(folder, decode=False).to_table(
            columns=["sample_id"] + [f"{s}_joints_{k}" for s in SIDES for k in ("3d", "2d")])
        given = {}
        for s in SIDES:
            for kind, shift in (("3d", 0.01), ("2d", 5.0)):
                values = fixed_list_to_numpy(table.column(f"{s}_joints_{kind}")).astype(np.float64)
                known = np.isfinite(values).all(-1)
                with np.errstate(invalid="ignore"):
                    centre = np.nan_to_num(np.nansum(np.where(known[..., None], values, 0.0), 1) /
                                           known.sum(1, keepdims=True))
                moved = np.where(known[..., None], values, centre[:, None]) + shift  # a hand with any joint: all 21
                moved[~known.any(1)] = np.nan  # none: no prediction
                given[f"{s}_joints_{kind}"] = moved
        path = write_predictions(demo_dir.parent / f"reads_{name}.parquet", table.column("sample_id").to_pylist(),
                                 **given)
        for protocol in evaluate(folder, path, protocol="all")["protocols"]:  # each alone: "all" reads the union
            declared = evaluate(folder, path, protocol=protocol)
            with monkeypatch.context() as patch:
                patch.setattr(inputs, "columns_for", lambda fields, real=inputs.columns_for: real(None))
                everything = evaluate(folder, path, protocol=protocol)
            assert json.dumps(declared, sort_keys=True) == json.dumps(everything, sort_keys=True), (name, protocol)
            checked.add(protocol)
    assert checked == set(PROTOCOLS)


# ------------------------------------------------------------------------------------------ the arithmetic


def _svd_rotation(cov: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(cov)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def test_quaternion_rotations_are_umeyamas_and_hard_cases_go_to_the_svd():
    rng = np.random.default_rng(0)
    covs = rng.normal(size=(3000, 3, 3)) * rng.lognormal(0, 3, (3000, 1, 1))
    planar = rng.normal(size=(500, 21, 3)) * [0.05, 0.03, 0.0]  # a flat hand (rank-2 cov)
    covs = np.concatenate([covs, np.einsum("njk,njl->nkl", planar, planar + rng.normal(0, 0.01, planar.shape))])
    rotation, done = metrics.quaternion_rotation(covs)
    assert done.mean() > 0.99
    expected = np.stack([_svd_rotation(c) for c in covs[done]])
    assert np.abs(rotation[done] - expected).max() < 1e-9
    assert np.abs(np.linalg.det(rotation[done]) - 1).max() < 1e-12
    hard = np.stack([np.zeros((3, 3)), np.outer([1.0, 2, 3], [1.0, 0, 0]), np.diag([1.0, 1, -1]), -np.eye(3),
                     np.diag([2.0, 1, -0.5]), np.diag([1.0, 1e-3, 0])])
    _, done = metrics.quaternion_rotation(hard)
    assert done.tolist() == [False, False, False, False, True, True]  # not unique: zero, rank 1, degenerate
    assert np.abs(metrics.best_rotation(hard)[2:] - np.stack([_svd_rotation(c) for c in hard[2:]])).max() < 1e-12


def test_similarity_align_is_a_per_hand_umeyama():
    rng = np.random.default_rng(1)
    n = 9000  # more than two blocks
    gt = rng.normal(size=(n, 21, 3)) * 0.05 + [0.1, 0.0, 0.5]
    pred = gt @ np.linalg.qr(rng.normal(size=(3, 3)))[0] * 1.3 + rng.normal(0, 0.01, (n, 21, 3))
    valid = rng.random((n, 21)) > 0.3
    valid[:50, 3:] = False  # exactly 3 joints
    valid[50:100, 2:] = False  # too few
    gt[100:150, :, 2] = 0.4  # planar GT
    pred[150:200] = np.nan  # no prediction
    valid[150:200] = False
    expected = _umeyama_loop(pred, gt, valid) / 1000
    errors = metrics.similarity_errors(pred, gt, valid)
    got = metrics.hand_means(errors, valid)
    assert np.array_equal(np.isnan(got), np.isnan(expected)) and np.isnan(got[50:100]).all()
    assert np.nanmax(np.abs(got - expected)) < 1e-12
    aligned = metrics.similarity_align(pred, gt, valid)
    assert np.nanmax(np.abs(np.linalg.norm(aligned - gt, axis=-1) - errors)) < 1e-15
    flat = metrics.similarity_errors(pred[:300, :, :2], gt[:300, :, :2], valid[:300])  # 2D: the SVD's path
    expected = _umeyama_loop(pred[:300, :, :2], gt[:300, :, :2], valid[:300]) / 1000
    assert np.nanmax(np.abs(metrics.hand_means(flat, valid[:300]) - expected)) < 1e-12


def test_threshold_bins_are_searchsorted():
    thresholds = np.linspace(0.0, 50.0, 100)
    rng = np.random.default_rng(2)
    errors = np.concatenate([rng.uniform(-1, 60, 200_000), thresholds, np.nextafter(thresholds, 100),
                             np.nextafter(thresholds, -100), [0.0, 50.0, 1e9]])
    assert np.array_equal(metrics.threshold_bins(errors, thresholds), np.searchsorted(thresholds, errors))
    uneven = np.array([0.0, 1.0, 5.0, 20.0])
    assert np.array_equal(metrics.threshold_bins(errors, uneven), np.searchsorted(uneven, errors))


def test_finite_and_bool_lists_match_numpy_and_arrow():
    from handdata.core.schema import fixed_list_to_numpy

    rng = np.random.default_rng(3)
    points = rng.normal(size=(500, 21, 3))
    points[rng.random(points.shape) < 0.01] = np.nan
    points[rng.random(points.shape) < 0.01] = np.inf
    points[7, 3] = [np.inf, -np.inf, 1.0]
    assert np.array_equal(metrics.finite(points), np.isfinite(points).all(-1))
    assert np.array_equal(metrics.finite(points, 2), np.isfinite(points).all((1, 2)))
    flags = rng.random((300, 21)) < 0.5
    column = pa.FixedSizeListArray.from_arrays(pa.array(flags.reshape(-1)), 21)
    for start, length in ((0, 300), (7, 200), (123, 1)):
        part = column.slice(start, length)
        expected = np.array(part.to_pylist(), bool).reshape(-1)  # Arrow's own conversion, value by value
        assert np.array_equal(fixed_list_to_numpy(part).reshape(-1), expected)  # from the bitmap
        assert np.array_equal(expected, flags[start : start + length].reshape(-1))


def test_orthogonal_factor_is_u_vt_reflections_included():
    """FreiHAND's orthogonal_procrustes: U V^T of the SVD, no det constraint (a reflection where det < 0)."""
    rng = np.random.default_rng(4)
    m = rng.normal(size=(5000, 3, 3)) * rng.lognormal(0, 2, (5000, 1, 1))
    m[:5] = 0.0
    m[5:10] = np.outer([1.0, 2, 3], [1.0, 0, 0])
    m[10:15] = np.diag([1.0, 1, -1])
    u, _, vt = np.linalg.svd(m)
    got = metrics.orthogonal_factor(m)
    assert np.abs(got - u @ vt).max() < 1e-12
    assert (np.linalg.det(got[15:]) < 0).sum() == (np.linalg.det(m[15:]) < 0).sum() > 1000  # reflections kept
