"""Source JSON: streamed files read the NaN and Infinity tokens Python's json writes, and bad files name themselves."""

from __future__ import annotations

import io
import json
import math

import ijson
import pytest
from hypothesis import given, settings, strategies as st

from handdata.io.errors import HanddataError
from handdata.io.jsonfiles import NonFiniteAsNull, read_json, streaming

tricky_text = st.lists(st.sampled_from(list('aN"\\I -é{}[],:') + ["NaN", "Infinity", "-Infinity", "\\\\"]),
                       max_size=8).map("".join)
leaf = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), tricky_text,
                 st.booleans(), st.none())
values = st.recursive(leaf, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                   st.dictionaries(tricky_text, inner, max_size=4)), max_leaves=20)


def _finite_or_none(value):
    """What reading through the filter must give: non-finite floats as None, everything else as it was."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    return value


@pytest.mark.slow  # one of the quick suite's longest (seconds on 2 cores): CI runs it
@settings(max_examples=400, deadline=None)
@given(value=values, chunk=st.integers(1, 24), ascii_only=st.booleans())
def test_non_finite_tokens_read_as_null_and_strings_are_untouched(value, chunk, ascii_only):
    source = json.dumps({"v": value}, ensure_ascii=ascii_only).encode()
    filtered = io.BufferedReader(NonFiniteAsNull(io.BytesIO(source), chunk=chunk)).read()
    assert json.loads(filtered) == {"v": _finite_or_none(json.loads(source)["v"])}
    assert list(ijson.items(io.BytesIO(filtered), "v", use_float=True)) == [json.loads(filtered)["v"]]


def test_streaming_reads_a_file_with_nan(tmp_path):
    path = tmp_path / "a.json"
    path.write_text(json.dumps({"videos": [{"fps": float("nan"), "name": "NaN and Infinity"}, {"fps": 30.0}]}))
    with streaming(path) as f:
        assert list(ijson.items(f, "videos.item", use_float=True)) == [
            {"fps": None, "name": "NaN and Infinity"}, {"fps": 30.0}]


@pytest.mark.parametrize("content, message", [
    (b"\xff\xfe{}", r"not UTF-8 text \(byte 0\)"),
    (b'{"a": [1, 2', "malformed JSON"),
    (b"[" * 100000 + b"]" * 100000, "JSON nested more than 256 levels deep"),
])
def test_bad_files_are_one_line_naming_them(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_bytes(content)
    with pytest.raises(HanddataError, match=message) as whole:
        read_json(path)
    assert str(path) in str(whole.value) and "\n" not in str(whole.value)
    if content.startswith(b"["):
        return
    with pytest.raises(HanddataError) as streamed:
        with streaming(path) as f:
            list(ijson.items(f, "a.item"))
    assert str(path) in str(streamed.value) and "\n" not in str(streamed.value)


def test_a_folder_is_not_a_file(tmp_path):
    with pytest.raises(HanddataError, match="is a folder"):
        read_json(tmp_path)
