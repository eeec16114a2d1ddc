"""Where a dataset lives (handdata.dataset.store): URIs name one place, read or written."""

from __future__ import annotations

import pytest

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
