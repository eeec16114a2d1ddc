"""Hugging Face `datasets` reads the shards as they are: decoded images, (21, 3) joints (the `hf` extra)."""

import datasets
import numpy as np
import pyarrow.parquet as pq

from handdata.converters.arctic import Options
from handdata.converters import convert
from handdata.dataset.shards import shard_paths


def test_load_dataset_parquet(arctic_sample, tmp_path):
    out = tmp_path / "hf"
    convert("arctic", arctic_sample.root, out, Options(), workers=1)
    files = [str(p) for p in shard_paths(out)]
    ds = datasets.load_dataset("parquet", data_files=files, split="train", cache_dir=str(tmp_path / "cache"))
    assert len(ds) == 12
    assert isinstance(ds.features["image"], datasets.Image)
    row = ds[0]
    assert row["image"].size == (840, 600)  # a decoded PIL image
    first = pq.read_table(files[0]).slice(0, 1).to_pylist()[0]
    assert row["sample_id"] == first["sample_id"]
    as_numpy = ds.with_format("numpy")[0]
    assert as_numpy["right_joints_3d"].shape == (21, 3) and as_numpy["right_joints_3d"].dtype == np.float32
    assert as_numpy["left_joints_2d"].shape == (21, 2)
    np.testing.assert_array_equal(as_numpy["right_joints_3d"], np.array(first["right_joints_3d"], np.float32))
    assert as_numpy["intrinsics"].shape == (4,)
