"""Discovery is cheap to repeat: a resume or a --limit run extracts only the units it converts."""

from __future__ import annotations

import time

import pytest

from handdata.execution import convert as run
from handdata.converters import arctic, assemblyhands
from handdata.converters import convert
from handdata.samples.arctic import write_arctic_sample
from handdata.samples.assemblyhands import write_assemblyhands_sample

SEQUENCES = [f"s01/box_grab_{i:02d}" for i in range(10)]


class Crash(BaseException):
    """Stands for a kill: not an error the runner handles."""


@pytest.fixture(scope="module")
def ten_sequences(tmp_path_factory):
    root = tmp_path_factory.mktemp("arctic10") / "arctic_data" / "data"
    write_arctic_sample(root, num_frames=24, splits={"train": SEQUENCES, "val": [], "test": []}, protocols=("p2",),
                        image_sets=("cropped",))
    return root


def _count_calls(monkeypatch, module, name) -> list:
    calls = []
    real = getattr(module, name)

    def counting(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, counting)
    return calls


def _crash_in(monkeypatch, sequence: str) -> None:
    real = run.assemble

    def crashing(frames, ctx):
        if frames.sequence == sequence:
            raise Crash
        yield from real(frames, ctx)

    monkeypatch.setattr(run, "assemble", crashing)


def test_a_resume_at_90_percent_extracts_10_percent(ten_sequences, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    extracted = _count_calls(monkeypatch, arctic, "extract_sequence")
    assemble = run.assemble
    _crash_in(monkeypatch, SEQUENCES[-1])
    start = time.perf_counter()
    with pytest.raises(Crash):
        convert("arctic", ten_sequences, out, arctic.Options(), workers=1)
    first = time.perf_counter() - start
    assert len(extracted) == 10 and len(list((out / "_work" / "units").glob("*.json"))) == 9
    monkeypatch.setattr(run, "assemble", assemble)
    extracted.clear()
    start = time.perf_counter()
    summary = convert("arctic", ten_sequences, out, arctic.Options(), workers=1)
    resumed = time.perf_counter() - start
    assert (summary.converted, summary.resumed) == (1, 9)
    assert len(extracted) == 1 and extracted[0][2].endswith(SEQUENCES[-1])  # only the unit left to do
    with capsys.disabled():
        print(f"\n  resume after 9 of 10 units: {resumed:.3f} s against {first:.3f} s for the crashed run "
              f"({resumed / first:.2f})")


def test_limit_extracts_only_the_units_it_converts(ten_sequences, tmp_path, monkeypatch):
    extracted = _count_calls(monkeypatch, arctic, "extract_sequence")
    summary = convert("arctic", ten_sequences, tmp_path / "out", arctic.Options(), workers=1, limit=2)
    assert summary.converted == 2 and len(extracted) == 2
    assert [u["id"] for u in summary.manifest["units"]] == ["s01_box_grab_00_p2", "s01_box_grab_01_p2"]


def test_assemblyhands_resume_reads_calibration_and_joints_for_the_rest(tmp_path, monkeypatch):
    root = tmp_path / "assembly"
    write_assemblyhands_sample(root)
    out = tmp_path / "out"
    calib = _count_calls(monkeypatch, assemblyhands, "_read_calibration")
    joints = _count_calls(monkeypatch, assemblyhands, "_read_joints")
    first = convert("assemblyhands", root, out, workers=1, limit=7)
    assert first.converted == 7 and len(calib[0][1]) == 7 and len(joints[0][1]) == 7
    summary = convert("assemblyhands", root, out, workers=1)
    assert (summary.converted, summary.resumed) == (1, 7)
    assert len(calib[1][1]) == 1 and len(joints[1][1]) == 1  # the one unit left, nothing else
