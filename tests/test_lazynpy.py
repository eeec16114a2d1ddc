"""LazyNpy reads np.save'd pickled dicts like np.load, without reading arrays it is not asked for."""

import pickle
import tracemalloc

import numpy as np
import pytest

from handdata.io.errors import HanddataError
from handdata.io.lazynpy import LazyArray, LazyNpy


def sample_object(rng):
    return {
        "data_dict": {"s01/box_grab_01": {
            "cam_coord": {"joints.right": rng.normal(size=(40, 10, 21, 3)).astype(np.float32),
                          "is_valid": rng.integers(0, 2, (40, 9)), "big": np.ones((300, 1000), np.float64)},
            "params": {"K_ego": np.asfortranarray(rng.normal(size=(3, 3))), "tiny": np.arange(3, dtype=np.int8)},
            "bbox": rng.normal(size=(40, 9, 3)).astype(np.float32)}},
        "imgnames": [f"./arctic_data/data/images/s01/box_grab_01/0/{i:05d}.jpg" for i in range(500)],
        "objects": np.array(["a", None, 3], dtype=object),
    }


def save_npy(path, obj, protocol: int) -> None:
    """np.save of an object with a chosen pickle protocol (numpy before 1.17 wrote 3; numpy 2 writes 4)."""
    array = np.empty((), dtype=object)
    array[()] = obj
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": ()})
        pickle.dump(array, f, protocol=protocol)


@pytest.mark.parametrize("protocol", [2, 3, 4])
def test_same_values_as_np_load(tmp_path, protocol):
    obj = sample_object(np.random.default_rng(0))
    path = tmp_path / "split.npy"
    save_npy(path, obj, protocol)
    reference = np.load(path, allow_pickle=True).item()
    with LazyNpy(path) as lazy:
        value = lazy.value
        assert value["imgnames"] == reference["imgnames"]
        for group in ("cam_coord", "params"):
            for key, array in value["data_dict"]["s01/box_grab_01"][group].items():
                assert isinstance(array, LazyArray)
                got = lazy.materialize(array)
                expected = reference["data_dict"]["s01/box_grab_01"][group][key]
                assert got.dtype == expected.dtype and got.flags.f_contiguous == expected.flags.f_contiguous
                np.testing.assert_array_equal(got, expected)
        np.testing.assert_array_equal(lazy.materialize(value["objects"]), reference["objects"])


def test_arrays_that_are_not_asked_for_are_not_read(tmp_path):
    big = {"data_dict": {"s": {"huge": np.zeros((50, 1 << 20), np.uint8), "small": np.arange(10)}}}
    path = tmp_path / "big.npy"
    np.save(path, big, allow_pickle=True)
    tracemalloc.start()
    with LazyNpy(path) as lazy:
        small = lazy.materialize(lazy.value["data_dict"]["s"]["small"])
        peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert small.tolist() == list(range(10))
    assert peak < 5 << 20  # the 50 MB array stayed in the file


def test_not_an_object_array(tmp_path):
    np.save(tmp_path / "plain.npy", np.zeros(3))
    with pytest.raises(HanddataError, match="plain.npy: not a readable .npy file .*not a pickled object array"):
        LazyNpy(tmp_path / "plain.npy")
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(HanddataError, match="bad.npy: not a readable .npy file"):
        LazyNpy(tmp_path / "bad.npy")


class _RunsCode:
    """Unpickling this calls os.system (a malicious split file)."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_a_pickle_that_would_run_code_is_refused(tmp_path, arctic_copy, cli):
    marker = tmp_path / "ran"
    np.save(tmp_path / "evil.npy", {"data_dict": {}, "imgnames": [], "x": _RunsCode(marker)}, allow_pickle=True)
    with pytest.raises(HanddataError, match="refused to unpickle posix.system"):
        LazyNpy(tmp_path / "evil.npy")
    assert not marker.exists()
    # the same file as an ARCTIC split, through the CLI: exit 2 naming the file and the global, nothing ran
    split = arctic_copy / "splits" / "p2_train.npy"
    split.write_bytes((tmp_path / "evil.npy").read_bytes())
    result = cli("convert", "arctic", arctic_copy, tmp_path / "out")
    assert result.exit_code == 2 and f"{split}: refused to unpickle posix.system" in result.stderr
    assert not marker.exists()


def test_the_whole_file_unpickler_refuses_code_too(tmp_path):
    from handdata.io import safepickle

    marker = tmp_path / "ran"
    (tmp_path / "grasp.pkl").write_bytes(pickle.dumps({"a.jpg": _RunsCode(marker)}))
    with pytest.raises(HanddataError, match="grasp.pkl: refused to unpickle posix.system"):
        safepickle.load_path(tmp_path / "grasp.pkl")
    assert not marker.exists()
    plain = {"a.jpg": {"right_bbox": (1.0, 2.0, 3.0, 4.0), "right_grasp": "Pow-Pris", "left_grasp": None},
             "b.jpg": {"mask": np.zeros((4, 3), np.uint8)}}
    (tmp_path / "ok.pkl").write_bytes(pickle.dumps(plain, protocol=4))
    loaded = safepickle.load_path(tmp_path / "ok.pkl")
    assert loaded["a.jpg"] == plain["a.jpg"] and loaded["b.jpg"]["mask"].shape == (4, 3)
