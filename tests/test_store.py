"""Where a dataset lives (handdata.dataset.store): URIs name one place, read or written."""

from __future__ import annotations

import numpy as np
import pytest
from test_rows_stable import table_digest

from handdata.dataset import store
from handdata.io.errors import HanddataError


@pytest.mark.parametrize("uri", ["file:///tmp/a/../b", "file:///tmp/a/%2E%2E/b", "file:///tmp//b", "file:///tmp/./b",
                                 "mock:///a/../b", "file:///"])
def test_a_uri_path_with_dot_dot_dot_or_empty_segments_is_refused(uri):
    with pytest.raises(HanddataError, match="segment"):
        store.open_store(uri)


def test_a_trailing_slash_is_the_same_place(tmp_path):
    assert store.open_store(f"file://{tmp_path}/").path == tmp_path


def test_the_path_the_store_is_asked_for_never_leaves_it(object_store, tmp_path):
    out = store.open_store(f"test://{tmp_path}/out")
    for rel in ("../x", "a/../../x", "a//b", "./x"):
        with pytest.raises(HanddataError, match="segment"):
            out.read_bytes(rel)


# ------------------------------------------------------------------ a dataset read where it is, through a store
# `test://` (conftest's object_store) is pyarrow's SubTreeFileSystem over this disk: the path a dataset on S3 or
# GCS takes (ranged reads through pyarrow.fs, image pages from the offset index), against the same folder read
# locally. tests/test_s3.py does the same against a real S3 endpoint.

def _same_rows(local, remote):
    assert len(local) == len(remote) and local.column_names == remote.column_names
    for i in np.random.default_rng(0).permutation(len(local)):  # random access, in no order
        a, b = local[int(i)], remote[int(i)]
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], np.ndarray):
                np.testing.assert_array_equal(a[key], b[key])
            else:
                assert a[key] == b[key], key


def test_a_dataset_on_an_object_store_reads_as_the_folder(object_store, demo_dir):
    import handdata

    for name, layers in (("visor", ["hands23"]), ("hot3d", [])):
        local = handdata.open(demo_dir / name, layers=layers, decode=False)
        remote = handdata.open(f"test://{demo_dir / name}", layers=layers, decode=False)
        assert type(remote.store).__name__ == "ArrowStore"
        assert remote._shard_file(0).image_places(0)  # images by their pages, not the row group's column
        _same_rows(local, remote)
        whole, there = local.to_table(), remote.to_table()
        assert table_digest(there) == table_digest(whole)  # NaN-aware, every column
        assert there.column("image").to_pylist() == whole.column("image").to_pylist()  # the bytes too
        shuffled = remote.shuffle(seed=1)
        assert shuffled.to_table(["sample_id"]).equals(local.shuffle(seed=1).to_table(["sample_id"]))
    # decoded images too (numpy: the Python 3.10 leg has no torch; the torch form of a row is test_api's)
    decoded = handdata.open(f"test://{demo_dir / 'visor'}").with_format("numpy")
    np.testing.assert_array_equal(decoded[3]["image"], handdata.open(demo_dir / "visor").with_format("numpy")[3]["image"])


def test_info_validate_and_export_of_a_dataset_on_an_object_store(object_store, demo_dir, tmp_path, cli):
    import json

    uri = f"test://{demo_dir / 'visor'}"
    local, remote = (json.loads(cli("info", d, "--json").output) for d in (demo_dir / "visor", uri))
    assert remote.pop("dataset") == uri and local.pop("dataset") == str(demo_dir / "visor")
    assert remote == local
    result = cli("validate", uri, "--workers", "1")
    assert result.exit_code == 0, result.output
    assert result.output.replace(uri, "D") == cli("validate", demo_dir / "visor", "--workers", "1").output.replace(
        str(demo_dir / "visor"), "D")
    for where, folder in ((uri, tmp_path / "remote"), (demo_dir / "visor", tmp_path / "local")):
        assert cli("export-images", where, folder).exit_code == 0
    files = sorted(p.name for p in (tmp_path / "local").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "remote").iterdir())
    assert all((tmp_path / "local" / f).read_bytes() == (tmp_path / "remote" / f).read_bytes() for f in files)
