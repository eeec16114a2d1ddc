"""The frame contract: DESIGN.md §5 names and types, HF metadata, building and checking batches."""

import json

import numpy as np
import pyarrow as pa
import pytest

from handdata.io.errors import HanddataError
from handdata.core.schema import fixed_list_to_numpy, frame_schema, given

# DESIGN.md §5, in order: training code depends on these names.
PER_SIDE = ["valid", "joints_2d", "joints_3d", "joints_valid", "bbox", "mano_pose", "mano_shape", "mask", "contact"]
DESIGN_COLUMNS = (
    ["sample_id", "dataset", "split", "sequence", "camera", "frame", "image", "image_width", "image_height",
     "intrinsics", "distortion", "distortion_model"]
    + [f"right_{c}" for c in PER_SIDE] + [f"left_{c}" for c in PER_SIDE] + ["meta"]
    + ["right_eval_box", "left_eval_box"]  # EpicHands only, after meta as DESIGN.md §5 lists them
    # v3 (DESIGN.md §5 contract notes): 2D validity where it differs from 3D (Ego-Exo4D), HInt's occlusion
    # labels, and the camera model (pinhole, or HOT3D's fisheye624 with its parameters)
    + ["right_joints_2d_valid", "left_joints_2d_valid", "right_joints_occluded", "left_joints_occluded",
       "camera_model", "camera_params"]
)


def test_columns_are_the_design_contract():
    assert frame_schema().names == DESIGN_COLUMNS


def test_types():
    arrow = frame_schema().arrow
    assert arrow.field("image").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert arrow.field("right_joints_3d").type == pa.list_(pa.list_(pa.float32(), 3), 21)
    assert arrow.field("left_joints_2d").type == pa.list_(pa.list_(pa.float32(), 2), 21)
    assert arrow.field("right_joints_valid").type == pa.list_(pa.bool_(), 21)
    assert arrow.field("intrinsics").type == pa.list_(pa.float32(), 4)
    assert arrow.field("right_mano_pose").type == pa.list_(pa.float32(), 48)
    # v4: the mask's size a variable list (a null struct holding a fixed-size list does not read back on pyarrow
    # <= 25), occlusion labels int8 (1, 0, -1 = no label: a fixed-size list holds no null)
    assert arrow.field("right_mask").type == pa.struct([("size", pa.list_(pa.int32())), ("counts", pa.string())])
    assert arrow.field("left_joints_occluded").type == pa.list_(pa.int8(), 21)
    assert arrow.field("frame").type == pa.int64() and arrow.field("image_width").type == pa.int32()
    assert all(f.nullable for f in arrow)  # HF keeps its features only for nullable fields


def test_huggingface_features_metadata():
    features = json.loads(frame_schema().arrow.metadata[b"huggingface"])["info"]["features"]
    assert features["image"] == {"_type": "Image"}
    assert features["right_joints_3d"] == {
        "feature": {"feature": {"dtype": "float32", "_type": "Value"}, "_type": "Sequence", "length": 3},
        "_type": "Sequence", "length": 21}
    assert features["left_mask"]["counts"] == {"dtype": "string", "_type": "Value"}
    assert list(features) == DESIGN_COLUMNS


def _minimal_columns(n: int) -> dict:
    return {
        "sample_id": [f"x/s/0/{i}" for i in range(n)], "dataset": ["x"] * n, "split": ["train"] * n,
        "sequence": ["s"] * n, "camera": ["0"] * n, "frame": np.arange(n), "image": [{"bytes": b"j", "path": "p"}] * n,
        "image_width": np.full(n, 4, np.int32), "image_height": np.full(n, 3, np.int32), "meta": ["{}"] * n, "camera_model": ["pinhole"] * n,
        **{f"{s}_{c}": v for s in ("right", "left") for c, v in (
            ("valid", np.zeros(n, bool)), ("joints_2d", np.full((n, 21, 2), np.nan, np.float32)),
            ("joints_valid", np.zeros((n, 21), bool)))},
    }


def test_batch_round_trip_without_nulls_in_fixed_size_lists():
    n = 3
    columns = _minimal_columns(n)
    joints = np.arange(n * 63, dtype=np.float32).reshape(n, 21, 3)
    columns["right_joints_3d"] = [joints[0], None, joints[2]]
    columns["intrinsics"] = np.array([[1, 2, 3, 4]] * n, np.float32)
    columns["left_bbox"] = pa.array([[1, 2, 3, 4], None, None], pa.list_(pa.float32(), 4))  # an Arrow null too
    batch = frame_schema().batch(columns, n)
    frame_schema().check(batch, "test")
    fixed = [f.name for f in frame_schema().arrow if pa.types.is_fixed_size_list(f.type)]
    assert {name: batch.column(name).null_count for name in fixed} == dict.fromkeys(fixed, 0)
    out = fixed_list_to_numpy(batch.column("right_joints_3d"))
    np.testing.assert_array_equal(out[0], joints[0])
    np.testing.assert_array_equal(out[2], joints[2])
    assert np.isnan(out[1]).all()  # no value: NaN, never zeros
    assert np.isnan(fixed_list_to_numpy(batch.column("left_bbox"))[1:]).all()
    assert given(batch.column("right_joints_3d")).tolist() == [True, False, True]
    assert given(batch.column("left_mano_pose")).tolist() == [False] * n  # left out: NaN throughout
    assert (fixed_list_to_numpy(batch.column("right_joints_occluded")) == -1).all()  # left out: "no label"
    assert not given(batch.column("right_joints_occluded")).any()
    assert batch.column("left_mask").null_count == n  # a struct of variable lists may be null: no mask
    assert np.isnan(fixed_list_to_numpy(batch.column("right_joints_2d"))).all()


def test_given_reads_another_writers_nulls_as_no_value():
    column = pa.array([[1.0, 2.0, 3.0, 4.0], None, [np.nan] * 4], pa.list_(pa.float32(), 4))
    assert given(column).tolist() == [True, False, False]


def test_batch_rejects_wrong_shapes_and_missing_required_columns():
    columns = _minimal_columns(2)
    columns["right_joints_2d"] = np.zeros((2, 21, 3), np.float32)
    with pytest.raises(ValueError, match="right_joints_2d: expected shape"):
        frame_schema().batch(columns, 2)
    columns = _minimal_columns(2)
    del columns["sample_id"]
    with pytest.raises(ValueError, match="required column sample_id"):
        frame_schema().batch(columns, 2)


def test_check_names_the_offending_column():
    schema = frame_schema()
    batch = schema.batch(_minimal_columns(2), 2)
    bad_type = batch.set_column(batch.schema.get_field_index("frame"), "frame", pa.array([1, 2], pa.int32()))
    with pytest.raises(HanddataError, match="frame: type int32"):
        schema.check(bad_type, "unit u")
    nulls = batch.set_column(0, "sample_id", pa.array([None, "a"], pa.string()))
    with pytest.raises(HanddataError, match="sample_id: 1 null"):
        schema.check(nulls, "unit u")
    box = pa.array([None, [1, 2, 3, 4]], pa.list_(pa.float32(), 4))  # pyarrow <= 25 could not read it back
    with pytest.raises(HanddataError, match="right_bbox: 1 null value.*fixed-size list"):
        schema.check(batch.set_column(batch.schema.get_field_index("right_bbox"), "right_bbox", box), "unit u")
    with pytest.raises(HanddataError, match="missing \\['meta'\\]"):
        schema.check(batch.drop_columns(["meta"]), "unit u")
