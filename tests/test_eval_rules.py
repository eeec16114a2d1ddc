"""`handdata eval` never gives an empty or partial result with exit 0, and `--protocol all` reports what it can
(issue 30, items 17-19), on the demo's datasets and predictions."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cli_checks import one_line as _one_line
from evaluation_fixture import batch, hands
from handdata.evaluation import PROTOCOLS, write_predictions


def _egoexo_without_one_hand(demo_dir, tmp_path):
    table = pq.read_table(demo_dir / "eval/egoexo4d_mean_hand.parquet").to_pydict()
    first = next(i for i, v in enumerate(table["right_joints_3d"]) if v is not None and np.isfinite(v).all())
    table["right_joints_3d"][first] = None  # "no prediction" for one GT hand
    pq.write_table(pa.table(table), tmp_path / "p.parquet")
    return tmp_path / "p.parquet", table["sample_id"][first]


def test_all_reports_every_protocol_that_scores_and_names_the_one_that_cannot(demo_dir, tmp_path, cli):
    pred, sample = _egoexo_without_one_hand(demo_dir, tmp_path)
    result = cli("eval", demo_dir / "egoexo4d", pred, "--protocol", "all", "--json", tmp_path / "r.json")
    assert result.exit_code == 1, result.output  # done, but a protocol that applies could not score them
    assert "egoexo4d       not scored: no right hand prediction: Ego-Exo4D's evaluate.py scores every GT hand" \
        in result.output
    report = json.loads((tmp_path / "r.json").read_text())
    assert "handdata" in report["protocols"] and "egoexo4d" not in report["protocols"]
    assert set(report["not_scored"]) == {"egoexo4d"} and "hot3d" in report["not_applicable"]
    _one_line(cli("eval", demo_dir / "egoexo4d", pred, "--protocol", "egoexo4d"), 2, "p.parquet",
              f"sample_id {sample}: no right hand prediction")


def test_predictions_leaving_gt_hands_without_a_row_are_refused(demo_dir, tmp_path, cli):
    write_predictions(tmp_path / "empty.parquet", [], right_joints_3d=np.zeros((0, 21, 3)))
    _one_line(cli("eval", demo_dir / "h2o", tmp_path / "empty.parquet"), 2, "empty.parquet",
              "the predictions have rows for 0 of the dataset's 8 samples and leave out 8 with a GT hand")
    pq.write_table(pq.read_table(demo_dir / "eval/h2o_mean_hand.parquet").slice(0, 1), tmp_path / "one.parquet")
    _one_line(cli("eval", demo_dir / "h2o", tmp_path / "one.parquet"), 2, "one.parquet",
              "rows for 1 of the dataset's 8 samples and leave out 7 with a GT hand")


def test_predictions_for_none_of_the_hands_score_nothing_and_say_so(demo_dir, tmp_path, cli):
    ids = pq.read_table(demo_dir / "eval/h2o_mean_hand.parquet").column("sample_id").to_pylist()
    write_predictions(tmp_path / "nan.parquet", ids, right_joints_3d=[None] * len(ids))
    _one_line(cli("eval", demo_dir / "h2o", tmp_path / "nan.parquet"), 2, "nan.parquet",
              "no GT hand this protocol scores has both a prediction and the joints it needs: nothing scored")
    _one_line(cli("eval", demo_dir / "h2o", tmp_path / "nan.parquet", "--protocol", "all"), 2, "nothing scored")


def test_an_unknown_exclude_flags_reason_is_refused(demo_dir, cli):
    _one_line(cli("eval", demo_dir / "epichands", demo_dir / "eval/epichands_mean_hand.parquet", "--exclude-flags",
                  "temporal_jmp"), 2, "--exclude-flags: unknown reason 'temporal_jmp' (did you mean temporal_jump?)")


def test_egoexo4d_names_its_departure_for_hands_under_two_valid_joints():
    """evaluate.py (EGO4D/ego-exo4d-egopose@2494c0d1), run out of tree on one GT hand: with 1 valid 3D joint
    p_mpjpe raised numpy.linalg.LinAlgError ('SVD did not converge'); with 0 both means were nan; with 2 it
    scored. Here the hand's MPJPE is its one joint's error and PA-MPJPE leaves it out, and the record says so."""
    fixture = hands(0, missing=False)
    right = fixture["right"]
    i = int(np.flatnonzero(right["present"] & (right["joints_valid"].sum(1) >= 2))[0])
    right["joints_valid"][i] = np.arange(21) == 5
    protocol = PROTOCOLS["egoexo4d"]
    values = protocol.rows(batch(fixture, "egoexo4d"))
    expected = np.linalg.norm(right["pred_3d"][i, 5] - right["joints_3d"][i, 5]) * 1000.0
    assert values["right_mpjpe"][i] == pytest.approx(expected, rel=1e-9) and np.isnan(values["right_pa"][i])
    few = sum(int((fixture[s]["present"] & (fixture[s]["joints_valid"].sum(1) < 2)).sum()) for s in ("right", "left"))
    counts = protocol.reduce(values, np.ones(len(right["present"]), bool))["counts"]
    assert counts["hands_under_2_valid_joints"] == few >= 1
    assert any("LinAlgError" in d and "hands_under_2_valid_joints" in d for d in protocol.record()["departs"])
    assert any("all 21" in d for d in PROTOCOLS["freihand"].record()["departs"])


@pytest.mark.parametrize("values,needle", [
    (np.full((2, 21, 3), 1e39), "right_joints_3d: values beyond 1e\\+06"),  # float32 would make it inf
    ([[["a", "b", "c"]] * 21, None], "right_joints_3d: expected 2 hands of 21 x 3 numbers"),
    ([[[0.1, 0.2, 0.3]] * 20 + [[0.1]], None], "right_joints_3d: expected 2 hands of 21 x 3 numbers"),
    ([np.full((21, 3), np.inf), None], "sample_id a: right_joints_3d: infinite values"),
], ids=["over-float32", "strings", "ragged", "inf"])
def test_write_predictions_refuses_what_eval_would(tmp_path, values, needle):
    from handdata.io.errors import HanddataError

    with pytest.raises(HanddataError, match=needle):
        write_predictions(tmp_path / "p.parquet", ["a", "b"], right_joints_3d=values)
    with pytest.raises(HanddataError, match="sample_id a: given more than once"):
        write_predictions(tmp_path / "p.parquet", ["a", "b", "a"], right_joints_3d=np.zeros((3, 21, 3)))
    assert not (tmp_path / "p.parquet").exists()
